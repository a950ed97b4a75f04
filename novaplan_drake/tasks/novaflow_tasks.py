"""NovaFlow's rigid and articulated tasks (tasks.md section 3): mug
hanging, block insertion, cup on saucer, drawer opening and plant watering.

NovaFlow publishes neither object sizes nor success criteria; the ones here
are this project's, stated per task. Each starts with the object to move in
the near half of the workspace and the target in the far half, in seeded
positions (the cabinet of drawer opening is welded; its drawers start
seeded a little ajar).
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
    segment_crosses_box,
    tilt_degrees,
)
from novaplan_drake.tasks.search import DRAWER_OPEN
from novaplan_drake.types import Action


def _yawed(x, y, z, yaw) -> RigidTransform:
    return RigidTransform(RotationMatrix.MakeZRotation(yaw), [x, y, z])


def cylinder_lowest_z(X_WO: RigidTransform, radius: float,
                      height: float) -> float:
    """The lowest world z of an upright-modelled cylinder (axis +z from the
    origin at the centre of its bottom face) in any pose."""
    axis = X_WO.rotation().matrix()[:, 2]
    spread = radius * np.sqrt(max(0.0, 1.0 - axis[2] ** 2))
    bottom = X_WO.translation()[2]
    top = bottom + height * axis[2]
    return float(min(bottom, top) - spread)


# ----- mug hanging ---------------------------------------------------------

# The mug (models/author_models.py MUG_*): radius, height, and the handle's
# opening in the mug frame (x across the handle, y outward, z up).
MUG_RADIUS = 0.035
MUG_HEIGHT = 0.085
MUG_HANDLE_OPENING = ((-0.006, 0.035, 0.024), (0.006, 0.057, 0.066))


@dc.dataclass
class HangMugTask(Task):
    """Hang the red mug on the blue rack by its handle.

    Success: the rack's arm (the segment between its arm_root and arm_tip
    frames) passes through the mug handle's opening, the mug is at least
    1 cm clear of the table and the gripper has let go. Progress 0.5 when
    the arm is through the handle but the mug is still held or touches the
    table; 0.25 when the mug is only lifted off the table.
    """

    name: str = "hang_mug"
    scenario_name: str = "HangMug"
    instruction: str = "Hang the red mug on the blue rack."
    mug: str = "mug_red"
    rack: str = "rack_blue"
    table_clearance: float = 0.01

    def initial_poses(self, seed: int) -> dict:
        g = np.random.default_rng([seed, 7930])
        return {
            self.rack: _yawed(g.uniform(0.58, 0.64), g.uniform(0.08, 0.18),
                              0.0, g.uniform(-np.radians(15),
                                             np.radians(15))),
            self.mug: _yawed(g.uniform(0.40, 0.48), g.uniform(-0.2, -0.08),
                             0.0, g.uniform(-np.radians(30), np.radians(30))),
        }

    def oracle_plan(self, seed: int | None = None) -> list:
        return [Action(text="hang the red mug on the blue rack",
                       track_object=self.mug, verb="hang", object=self.mug,
                       target=self.rack, relation="on")]

    def state(self, X_WM, X_W_root, X_W_tip):
        """(arm through the handle, lowest z of the mug's body)."""
        X_MW = X_WM.inverse()
        through = segment_crosses_box(X_MW @ X_W_root.translation(),
                                      X_MW @ X_W_tip.translation(),
                                      *MUG_HANDLE_OPENING)
        return bool(through), cylinder_lowest_z(X_WM, MUG_RADIUS,
                                                MUG_HEIGHT)

    def progress(self, plant, plant_context) -> Progress:
        X_WM = body_pose(plant, plant_context, self.mug)
        through, lowest = self.state(
            X_WM, frame_pose(plant, plant_context, self.rack, "arm_root"),
            frame_pose(plant, plant_context, self.rack, "arm_tip"))
        held = held_by_gripper(plant, plant_context, self.mug)
        lifted = lowest >= self.table_clearance
        hung = through and lifted and not held
        score = 1.0 if hung else 0.5 if through else 0.25 if lifted else 0.0
        return Progress(success=hung, progress=score, details={
            "through_handle": through, "lowest_z": lowest, "held": held})


# ----- block insertion -----------------------------------------------------

# The shape-sorter box (author_models.py SORTER_*): its inside (half-sizes
# and floor/lid heights in the box frame) and the lid's hole.
SORTER_INSIDE_HALF = 0.064
SORTER_FLOOR_TOP = 0.005
SORTER_LID_BOTTOM = 0.082
SORTER_TOP = 0.09
SORTER_HOLE_HALF = 0.027


@dc.dataclass
class InsertionTask(Task):
    """Insert the yellow block through the square hole (54 mm, 1.6 mm a
    side) of the purple box's lid.

    Success: the block's centre is inside the box (under the lid) and the
    gripper has let go. Progress 0.5 when the block is in the hole (centre
    over the hole, bottom below the lid's top) but not through.
    """

    name: str = "insertion"
    scenario_name: str = "Insertion"
    instruction: str = "Insert the yellow block into the purple box."
    block: str = "block_yellow"
    box: str = "box_purple"

    def initial_poses(self, seed: int) -> dict:
        g = np.random.default_rng([seed, 7931])
        return {
            self.box: _yawed(g.uniform(0.58, 0.64), g.uniform(-0.05, 0.15),
                             0.0, g.uniform(-np.radians(20), np.radians(20))),
            self.block: _yawed(g.uniform(0.36, 0.44), g.uniform(-0.22, -0.12),
                               BLOCK_SIZE / 2,
                               g.uniform(-np.pi / 4, np.pi / 4)),
        }

    def oracle_plan(self, seed: int | None = None) -> list:
        return [Action(text="insert the yellow block into the purple box",
                       track_object=self.block, verb="pick_place",
                       object=self.block, target=self.box, relation="in")]

    @staticmethod
    def state(X_WB, X_WX):
        """(inside the box, in the hole) of a block at X_WB."""
        p = (X_WX.inverse() @ X_WB).translation()
        inside = bool(np.all(np.abs(p[:2]) <= SORTER_INSIDE_HALF)
                      and SORTER_FLOOR_TOP < p[2] < SORTER_LID_BOTTOM)
        in_hole = bool(np.all(np.abs(p[:2]) <= SORTER_HOLE_HALF)
                       and p[2] - BLOCK_SIZE / 2 < SORTER_TOP)
        return inside, in_hole

    def progress(self, plant, plant_context) -> Progress:
        inside, in_hole = self.state(
            body_pose(plant, plant_context, self.block),
            body_pose(plant, plant_context, self.box))
        held = held_by_gripper(plant, plant_context, self.block)
        success = inside and not held
        score = 1.0 if success else 0.5 if (inside or in_hole) else 0.0
        return Progress(success=success, progress=score, details={
            "inside": inside, "in_hole": in_hole, "held": held})


# ----- cup on saucer -------------------------------------------------------

CUP_RADIUS = 0.03
SAUCER_RADIUS = 0.07
SAUCER_TOP = 0.01


@dc.dataclass
class CupSaucerTask(Task):
    """Put the green cup on the yellow saucer.

    Success: the cup stands (tilt under 10 degrees) with its bottom within
    8 mm above the saucer's top, its axis within 4 cm of the saucer's
    centre (so the whole cup is on the saucer) and the gripper has let go.
    Progress 0.5 when the upright cup overlaps the saucer (axis within
    7 cm) or sits on it still held.
    """

    name: str = "cup_saucer"
    scenario_name: str = "CupSaucer"
    instruction: str = "Put the green cup on the yellow saucer."
    cup: str = "cup_green"
    saucer: str = "saucer_yellow"
    xy_tolerance: float = SAUCER_RADIUS - CUP_RADIUS
    tilt_tolerance_deg: float = 10.0

    def initial_poses(self, seed: int) -> dict:
        g = np.random.default_rng([seed, 7932])
        return {
            self.saucer: _yawed(g.uniform(0.56, 0.64), g.uniform(-0.05, 0.18),
                                0.0, g.uniform(-np.pi, np.pi)),
            self.cup: _yawed(g.uniform(0.37, 0.45), g.uniform(-0.22, -0.08),
                             0.0, g.uniform(-np.pi, np.pi)),
        }

    def oracle_plan(self, seed: int | None = None) -> list:
        return [Action(text="put the green cup on the yellow saucer",
                       track_object=self.cup, verb="pick_place",
                       object=self.cup, target=self.saucer, relation="on")]

    def state(self, X_WC, X_WS):
        """(on the saucer, overlapping it upright) for a cup at X_WC."""
        p = (X_WS.inverse() @ X_WC).translation()
        distance = float(np.linalg.norm(p[:2]))
        upright = tilt_degrees(X_WC) <= self.tilt_tolerance_deg
        on = bool(upright and distance <= self.xy_tolerance
                  and -0.003 <= p[2] - SAUCER_TOP <= 0.008)
        return on, bool(upright and distance <= SAUCER_RADIUS)

    def progress(self, plant, plant_context) -> Progress:
        on, near = self.state(body_pose(plant, plant_context, self.cup),
                              body_pose(plant, plant_context, self.saucer))
        held = held_by_gripper(plant, plant_context, self.cup)
        success = on and not held
        score = 1.0 if success else 0.5 if (on or near) else 0.0
        return Progress(success=success, progress=score, details={
            "on_saucer": on, "over_saucer": near, "held": held})


# ----- drawer opening ------------------------------------------------------

@dc.dataclass
class OpenDrawerTask(Task):
    """Open the right drawer of the cabinet (NovaFlow: "grasps the black
    drawer handle and smoothly pulls it out").

    Success: the drawer is open by at least 0.08 m (of 0.13); progress is
    the opening over 0.08 m. The seed sets both drawers ajar by up to 1 cm
    and a distractor block on the cabinet's top.
    """

    name: str = "open_drawer"
    scenario_name: str = "OpenDrawer"
    instruction: str = "Open the right drawer."
    drawer: str = "drawer_right"
    drawers: tuple = ("drawer_left", "drawer_right")
    distractor: str = "block_orange"
    open_distance: float = DRAWER_OPEN

    def initial_poses(self, seed: int) -> dict:
        g = np.random.default_rng([seed, 7933])
        return {self.distractor: _yawed(
            g.uniform(0.33, 0.47), g.uniform(-0.13, 0.13),
            0.10 + BLOCK_SIZE / 2, g.uniform(-np.pi / 4, np.pi / 4))}

    def initial_joint_positions(self, seed: int) -> dict:
        g = np.random.default_rng([seed, 7934])
        return {f"{d}_slide": float(g.uniform(0.0, 0.01))
                for d in self.drawers}

    def oracle_plan(self, seed: int | None = None) -> list:
        return [Action(text="open the right drawer", track_object=self.drawer,
                       verb="open", object=self.drawer)]

    def progress(self, plant, plant_context) -> Progress:
        opening = joint_position(plant, plant_context, f"{self.drawer}_slide")
        return Progress(success=opening >= self.open_distance,
                        progress=float(np.clip(opening / self.open_distance,
                                               0.0, 1.0)),
                        details={"opening": opening})


# ----- plant watering ------------------------------------------------------

@dc.dataclass
class WaterPlantTask(Task):
    """Water the plant: hold the can tilted with its spout over the pot for
    a while. Judged over time, so this task observes the episode.

    Pouring, at an observation: the can is pitched forward (its +x, the
    spout's side, down) by at least 30 degrees, and its spout tip is within
    6 cm (the pot's radius + 5 mm) of the pot's axis horizontally and 0 to
    25 cm above its rim. Success: pouring for 1 s in total. Progress: 0.25
    once the can was lifted 3 cm off the table, 0.5 once the spout was over
    the pot, then 0.5 + 0.5 * (pouring time / 1 s). Without observations
    only the final state is judged (0.5 if pouring at the end).
    """

    name: str = "water_plant"
    scenario_name: str = "WaterPlant"
    instruction: str = "Water the plant with the blue watering can."
    can: str = "can_blue"
    plant_name: str = "plant"
    observes: bool = True
    pour_pitch_deg: float = 30.0
    spout_radius: float = 0.06
    spout_height: tuple = (0.0, 0.25)
    lift_height: float = 0.03
    required_pour_time: float = 1.0
    # What observe() recorded this episode.
    pour_time: float = 0.0
    was_lifted: bool = False
    was_over: bool = False
    last_time: float | None = None
    last_pouring: bool = False
    observed: bool = False

    def initial_poses(self, seed: int) -> dict:
        g = np.random.default_rng([seed, 7935])
        return {
            self.plant_name: _yawed(g.uniform(0.58, 0.64),
                                    g.uniform(0.02, 0.16), 0.0,
                                    g.uniform(-np.pi, np.pi)),
            # The spout (the can's +x) toward the plant's side (+y), give
            # or take 20 degrees: a pour then tilts the can across the
            # camera's view, not toward it.
            self.can: _yawed(g.uniform(0.40, 0.46), g.uniform(-0.2, -0.1),
                             0.0, g.uniform(np.radians(70),
                                            np.radians(110))),
        }

    def oracle_plan(self, seed: int | None = None) -> list:
        return [Action(text="pick up the blue watering can and pour water "
                            "over the plant", track_object=self.can,
                       verb="pour", object=self.can, target=self.plant_name,
                       relation="over")]

    def pour_state(self, X_WC, p_W_tip, p_W_rim):
        """(lifted, spout over the pot, pouring) for a can at X_WC."""
        pitch = np.degrees(np.arcsin(np.clip(
            -X_WC.rotation().matrix()[2, 0], -1.0, 1.0)))
        offset = np.asarray(p_W_tip) - np.asarray(p_W_rim)
        over = bool(np.linalg.norm(offset[:2]) <= self.spout_radius
                    and self.spout_height[0] <= offset[2]
                    <= self.spout_height[1])
        lifted = bool(X_WC.translation()[2] >= self.lift_height)
        return lifted, over, bool(over and pitch >= self.pour_pitch_deg)

    def _measure(self, plant, plant_context):
        return self.pour_state(
            body_pose(plant, plant_context, self.can),
            frame_pose(plant, plant_context, self.can,
                       "spout_tip").translation(),
            frame_pose(plant, plant_context, self.plant_name,
                       "pot_rim_centre").translation())

    def reset(self):
        self.pour_time = 0.0
        self.was_lifted = self.was_over = False
        self.last_time = None
        self.last_pouring = False
        self.observed = False

    def observe(self, plant, plant_context, time: float):
        lifted, over, pouring = self._measure(plant, plant_context)
        if (self.last_time is not None and pouring and self.last_pouring):
            # Count the interval when it pours at both ends (a gap in the
            # observations longer than two periods counts as two).
            self.pour_time += min(time - self.last_time,
                                  2 * self.observation_period)
        self.was_lifted |= lifted
        self.was_over |= over
        self.last_time, self.last_pouring = time, pouring
        self.observed = True

    def progress(self, plant, plant_context) -> Progress:
        lifted, over, pouring = self._measure(plant, plant_context)
        was_lifted = self.was_lifted or lifted
        was_over = self.was_over or over
        fraction = min(1.0, self.pour_time / self.required_pour_time)
        if self.pour_time > 0 or was_over:
            score = 0.5 + 0.5 * fraction
        elif was_lifted:
            score = 0.25
        else:
            score = 0.0
        return Progress(
            success=self.pour_time >= self.required_pour_time - 1e-9,
            progress=score, details={
                "pour_time": self.pour_time, "pouring_now": pouring,
                "was_lifted": was_lifted, "was_over": was_over,
                "observed": self.observed})
