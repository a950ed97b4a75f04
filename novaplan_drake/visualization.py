"""Meshcat during an episode: what the planner thinks, beside the scene.

`EpisodeVisualizer` draws, on a periodic publish:
  - /novaplan/phase: a panel with the planner's phase, step, attempts and
    recoveries (text rendered into a texture);
  - /novaplan/reference_final_frame: the chosen rollout's final frame (what
    the step should achieve), as a picture beside the table;
  - /novaplan/ee_path: the grounded end-effector path as a line.
It only reads ports; it redraws only what changed (its memory of what it
drew is undeclared state, which is fine for a publisher that only draws).
"""

import os
import tempfile

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Mesh, Rgba
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.framework import LeafSystem

from novaplan_drake.types import GroundedMotion, ReferenceVideo

PREFIX = "/novaplan"


def _write_panel(folder: str, name: str, image_rgb: np.ndarray,
                 width_m: float) -> str:
    """An OBJ quad textured with the image; returns the OBJ path."""
    height_px, width_px = image_rgb.shape[:2]
    height_m = width_m * height_px / width_px
    cv2.imwrite(os.path.join(folder, f"{name}.png"),
                cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    with open(os.path.join(folder, f"{name}.mtl"), "w") as f:
        f.write(f"newmtl panel\nKa 1 1 1\nKd 1 1 1\nmap_Kd {name}.png\n")
    path = os.path.join(folder, f"{name}.obj")
    with open(path, "w") as f:
        f.write(f"mtllib {name}.mtl\n"
                f"v 0 0 0\nv {width_m} 0 0\nv {width_m} 0 {height_m}\n"
                f"v 0 0 {height_m}\n"
                "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl panel\n"
                "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    return path


def text_image(lines, width_px=512, line_height=34) -> np.ndarray:
    image = np.full((line_height * len(lines) + 12, width_px, 3), 250,
                    np.uint8)
    for index, line in enumerate(lines):
        cv2.putText(image, line, (10, 28 + line_height * index),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.8, (20, 20, 20), 2,
                    cv2.LINE_AA)
    return image


class EpisodeVisualizer(LeafSystem):
    """Draws the planner's phase, reference frame and grounded path.

    Input ports: `planner_state` (PlannerState), `reference_video`
    (ReferenceVideo), `grounded_motion` (GroundedMotion).
    """

    def __init__(self, meshcat, period: float = 0.25,
                 X_WPanel=RigidTransform(RollPitchYaw(0, 0, 2.55),
                                         [1.15, 0.45, 0.35])):
        super().__init__()
        from novaplan_drake.planner import PlannerState
        self._meshcat = meshcat
        self._folder = tempfile.mkdtemp(prefix="novaplan_meshcat_")
        self._X_WPanel = X_WPanel
        self._state = self.DeclareAbstractInputPort(
            "planner_state", AbstractValue.Make(PlannerState()))
        self._reference = self.DeclareAbstractInputPort(
            "reference_video", AbstractValue.Make(ReferenceVideo.empty()))
        self._motion = self.DeclareAbstractInputPort(
            "grounded_motion", AbstractValue.Make(GroundedMotion.empty()))
        self._drawn = {"text": None, "reference": None, "motion": None}
        self._count = 0
        self.DeclarePeriodicPublishEvent(period, 0.0, self._draw)
        self.DeclareForcedPublishEvent(self._draw)

    def _panel(self, path, image, width_m, X_WP):
        self._count += 1
        obj = _write_panel(self._folder, f"panel_{self._count}", image,
                           width_m)
        self._meshcat.SetObject(path, Mesh(obj), Rgba(1, 1, 1, 1))
        self._meshcat.SetTransform(path, X_WP)

    def _draw(self, context):
        state = self._state.Eval(context)
        lines = [f"NovaPlan  t = {context.get_time():.1f} s",
                 f"phase: {state.phase.value}",
                 f"step {state.step}  attempts {state.attempts}  "
                 f"recoveries {state.recoveries}"]
        if state.current_action is not None:
            lines.append(state.current_action.text[:40])
        text = tuple(lines[1:])
        if text != self._drawn["text"]:
            self._panel(f"{PREFIX}/phase", text_image(lines), 0.5,
                        self._X_WPanel)
            self._drawn["text"] = text
        reference = self._reference.Eval(context)
        if reference.id and reference.id != self._drawn["reference"]:
            frame = reference.video.frames[-1]
            self._panel(f"{PREFIX}/reference_final_frame", frame, 0.5,
                        self._X_WPanel @ RigidTransform([0, 0, 0.2]))
            self._drawn["reference"] = reference.id
        motion = self._motion.Eval(context)
        if motion.id and motion.id != self._drawn["motion"]:
            if motion.valid and len(motion.X_WE) > 1:
                points = np.array([X.translation() for X in motion.X_WE]).T
                color = (Rgba(0.1, 0.8, 0.2, 1) if motion.source.value
                         == "object" else Rgba(0.9, 0.5, 0.1, 1))
                self._meshcat.SetLine(f"{PREFIX}/ee_path", points, 3.0,
                                      color)
            else:
                self._meshcat.Delete(f"{PREFIX}/ee_path")
            self._drawn["motion"] = motion.id
