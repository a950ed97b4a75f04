"""The run directory: every step of an episode, written as it happens.

    RUN/
      run.json                      instruction, method, seed, config
      step_000/
        proposals.json              candidate actions and their scores
        reference_<id>.mp4          each reference video sent to grounding
        grounded_motion_<id>.npz    times, X_WE, gripper schedule, quality
        relative_ee_transforms.npy  NovaPlan's convention (camera frame)
        verdict.json, recovery.json, timings.json
      summary.json                  written at the end

Every file is written to a temporary name and renamed, so a crash leaves
whole files only and loses at most the step in flight.
"""

import dataclasses as dc
import enum
import json
import os
from pathlib import Path

import numpy as np

from novaplan_drake.types import GroundedMotion
from novaplan_drake.video_io import write_mp4


def _jsonable(value):
    if dc.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name))
                for f in dc.fields(value)
                if not isinstance(getattr(value, f.name), np.ndarray)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


def atomic_write_bytes(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    with open(temporary, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


def atomic_write_json(path: Path, value):
    atomic_write_bytes(path, (json.dumps(_jsonable(value), indent=2,
                                         sort_keys=True) + "\n").encode())


class RunRecorder:
    """Writes an episode's run directory; `None` root records nothing."""

    def __init__(self, root: str | os.PathLike | None):
        self.root = Path(root) if root is not None else None
        if self.root is not None:
            self.root.mkdir(parents=True, exist_ok=True)

    def _step_dir(self, step: int) -> Path:
        return self.root / f"step_{step:03d}"

    def write_json(self, step: int | None, name: str, value):
        if self.root is None:
            return
        folder = self.root if step is None else self._step_dir(step)
        atomic_write_json(folder / name, value)

    def write_video(self, step: int, name: str, frames: np.ndarray,
                    fps: float):
        if self.root is None:
            return
        folder = self._step_dir(step)
        folder.mkdir(parents=True, exist_ok=True)
        temporary = folder / f".{name}.tmp.mp4"
        write_mp4(temporary, frames, fps)
        os.replace(temporary, folder / name)

    def write_grounded_motion(self, step: int, motion: GroundedMotion,
                              X_WC=None):
        if self.root is None:
            return
        folder = self._step_dir(step)
        folder.mkdir(parents=True, exist_ok=True)
        X_WE = np.array([X.GetAsMatrix4() for X in motion.X_WE]) if (
            motion.X_WE) else np.zeros((0, 4, 4))
        arrays = {"times": np.asarray(motion.times), "X_WE": X_WE,
                  "valid": np.array(motion.valid),
                  "source": np.array(motion.source.value)}
        if motion.gripper is not None:
            arrays["gripper_times"] = motion.gripper.times
            arrays["gripper_openings"] = motion.gripper.openings
        temporary = folder / f".grounded_motion_{motion.id}.tmp.npz"
        with open(temporary, "wb") as f:
            np.savez(f, **arrays)
        os.replace(temporary, folder / f"grounded_motion_{motion.id}.npz")
        self.write_json(step, f"grounded_motion_{motion.id}.json", {
            "id": motion.id, "valid": motion.valid,
            "source": motion.source.value,
            "rejection_reason": motion.rejection_reason,
            "quality": motion.quality})
        if motion.valid and X_WC is not None and len(motion.X_WE) > 1:
            from novaplan_drake.grounding.transforms import (
                save_relative_ee_transforms,
                world_poses_to_camera_deltas,
            )
            deltas = world_poses_to_camera_deltas(list(motion.X_WE), X_WC)
            save_relative_ee_transforms(
                folder / "relative_ee_transforms.npy", deltas)
