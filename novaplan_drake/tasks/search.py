"""NovaPlan's hidden-object search: find the object in the drawers, then
place it (conditional branching: what to do next depends on what an opened
drawer shows).

The scene is the two-drawer cabinet (models/scene/cabinet.sdf, welded at x
0.40, front at x 0.51 facing the camera) with drawer_left (+y) and
drawer_right (-y) on prismatic slides, 0 closed .. 0.13 m open. The seed
hides the blue block in one of them, near its front, so that the block is
out from under the cabinet's top once the drawer is open by 0.08 m.
"""

import dataclasses as dc

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.tasks.base import BLOCK_SIZE, Progress, Task
from novaplan_drake.tasks.geometry import (
    body_pose,
    frame_pose,
    held_by_gripper,
    joint_position,
)
from novaplan_drake.types import Action

# Cabinet geometry (models/author_models.py CABINET_*, DRAWER_*).
DRAWER_FRONT_X = 0.51  # the closed drawers' front face, world x
DRAWER_FRONT_THICKNESS = 0.012
DRAWER_Y = {"drawer_left": 0.0875, "drawer_right": -0.0875}
DRAWER_FLOOR_TOP = 0.018  # world z of the drawers' floor
# The drawer's inside about its `floor_centre` frame: half depth (x), half
# width (y), and the height above the floor that still counts as inside.
DRAWER_INSIDE_HALF = (0.091, 0.0745)
DRAWER_INSIDE_HEIGHT = 0.07
# The cabinet's top about its `top_centre` frame (half depth, half width).
CABINET_TOP_HALF = (0.11, 0.18)
DRAWER_OPEN = 0.08  # m: a drawer open this far shows its hidden object


def drawer_opening(plant, plant_context, drawer: str) -> float:
    return joint_position(plant, plant_context, f"{drawer}_slide")


def in_drawer(X_WO: RigidTransform, X_WF: RigidTransform) -> bool:
    """Whether an object's centre is inside a drawer whose floor centre
    frame is X_WF."""
    p = (X_WF.inverse() @ X_WO).translation()
    return bool(abs(p[0]) <= DRAWER_INSIDE_HALF[0]
                and abs(p[1]) <= DRAWER_INSIDE_HALF[1]
                and 0.0 < p[2] < DRAWER_INSIDE_HEIGHT)


def on_cabinet_top(X_WO: RigidTransform, X_WT: RigidTransform,
                   half_height: float, z_tolerance: float = 0.01) -> bool:
    """Whether an object (centre X_WO, `half_height` above its bottom)
    rests on the cabinet's top whose centre frame is X_WT."""
    p = (X_WT.inverse() @ X_WO).translation()
    return bool(abs(p[0]) <= CABINET_TOP_HALF[0]
                and abs(p[1]) <= CABINET_TOP_HALF[1]
                and -0.005 <= p[2] - half_height <= z_tolerance)


@dc.dataclass
class SearchTask(Task):
    """The blue block is hidden in one of the drawers; put it on top of the
    cabinet.

    Progress: 0.5 once the drawer that hid the object is open by 0.08 m (or
    the object is out of every drawer), 1.0 when the object rests on the
    cabinet's top and the gripper has let go.
    """

    name: str = "search"
    scenario_name: str = "Search"
    instruction: str = ("Find the blue block hidden in one of the drawers "
                        "and put it on top of the cabinet.")
    target: str = "block_blue"
    place_target: str = "cabinet"
    # After opening a drawer the arm would hover over it and hide what it
    # holds from the front camera.
    return_to_ready: bool = True
    drawers: tuple = ("drawer_left", "drawer_right")
    # The drawer that hid the object this episode (set by
    # apply_initial_poses; None: judged from the state alone).
    hidden_in: str | None = None

    def hidden_drawer(self, seed: int) -> str:
        generator = np.random.default_rng([seed, 7921])
        return self.drawers[int(generator.integers(len(self.drawers)))]

    def initial_poses(self, seed: int) -> dict:
        drawer = self.hidden_drawer(seed)
        generator = np.random.default_rng([seed, 7922])
        # Centre 35..45 mm behind the front's inner face, near the middle.
        depth = generator.uniform(0.035, 0.045)
        x = DRAWER_FRONT_X - DRAWER_FRONT_THICKNESS - depth
        y = DRAWER_Y[drawer] + generator.uniform(-0.01, 0.01)
        yaw = generator.uniform(-np.radians(15), np.radians(15))
        return {self.target: RigidTransform(
            RotationMatrix.MakeZRotation(yaw),
            [x, y, DRAWER_FLOOR_TOP + BLOCK_SIZE / 2])}

    def initial_joint_positions(self, seed: int) -> dict:
        return {f"{d}_slide": 0.0 for d in self.drawers}

    def reset(self):
        self.hidden_in = None

    def apply_initial_poses(self, plant, plant_context, seed: int):
        super().apply_initial_poses(plant, plant_context, seed)
        self.hidden_in = self.hidden_drawer(seed)

    def oracle_plan(self, seed: int | None = None) -> list:
        drawers = self.drawers if seed is None else (self.hidden_drawer(seed),)
        plan = [Action(text=f"open the {d.split('_')[1]} drawer",
                       track_object=d, verb="open", object=d)
                for d in drawers]
        plan.append(Action(
            text="put the blue block on top of the cabinet",
            track_object=self.target, verb="pick_place", object=self.target,
            target=self.place_target, relation="on"))
        return plan

    def progress(self, plant, plant_context) -> Progress:
        X_WO = body_pose(plant, plant_context, self.target)
        openings = {d: drawer_opening(plant, plant_context, d)
                    for d in self.drawers}
        inside = [d for d in self.drawers if in_drawer(
            X_WO, frame_pose(plant, plant_context, d, "floor_centre"))]
        held = held_by_gripper(plant, plant_context, self.target)
        placed = (not held and on_cabinet_top(
            X_WO, frame_pose(plant, plant_context, self.place_target,
                             "top_centre"), BLOCK_SIZE / 2))
        hidden_in = self.hidden_in or (inside[0] if inside else None)
        found = (not inside or (hidden_in is not None
                                and openings[hidden_in] >= DRAWER_OPEN))
        score = 1.0 if placed else 0.5 if found else 0.0
        return Progress(success=placed, progress=score, details={
            "hidden_in": hidden_in, "in_drawer": inside[0] if inside else "",
            "openings": openings, "found": found, "placed": placed,
            "held": held})
