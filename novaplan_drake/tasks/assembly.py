"""FMB-like multi-object multi-stage assembly, and its recovery variant.

Three pegs of different profiles (models/scene/peg_*.sdf: round 39.6 mm,
square 36 mm, hexagon 37 mm across the flats; 70 mm long, 1.5 mm bottom
chamfer) go into the three holes of the welded red board
(models/scene/board_red.sdf, at x 0.60, y 0; holes 30 mm deep with 0.75 mm
clearance a side; frames hole_<peg> at each hole's floor centre), in the
order the instruction states.

A peg is inserted when its bottom (its model origin) is within 5 mm of its
own hole's floor, its axis within 3 mm of the hole's axis and tilted less
than 5 degrees. Progress is the longest prefix of the order that is
inserted, over the number of pegs (like the stacking task's layers). The
task observes the episode: with observations, success also needs every peg
to have gone in after the ones before it in the order.

The recovery variant starts the first peg of the order jammed in the mouth
of its hole: tilted 18 degrees, its bottom 24 mm above the hole's floor
(only ~6 mm in), wedged between the hole's wall and its rim. The pose is a
settled state of the simulation (see tests/test_tasks_assembly.py): it
stays put, so the robot must pull the peg out and insert it again, or push
it upright and in.
"""

import dataclasses as dc

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from novaplan_drake.tasks.base import (
    Progress,
    Task,
    sample_separated_positions,
)
from novaplan_drake.tasks.geometry import frame_pose, held_by_gripper
from novaplan_drake.types import Action

BOARD = "board_red"
BOARD_X_W = RigidTransform([0.60, 0.0, 0.0])  # the scenarios' weld
# The holes' floor centres in the board frame (author_models.py
# BOARD_HOLES, BOARD_FLOOR), for placing pegs before a plant exists.
HOLE_IN_BOARD = {"peg_yellow": (0.0, 0.08, 0.005),
                 "peg_blue": (0.0, 0.0, 0.005),
                 "peg_green": (0.0, -0.08, 0.005)}
PEG_PROFILES = {"peg_yellow": "round", "peg_blue": "square",
                "peg_green": "hexagon"}
# The jammed peg's settled pose in its hole's frame, for a lean toward +y
# (found by dropping it tilted 10 degrees 6 mm into the hole; it settles
# here within 0.2 s and then moves < 0.03 mm in 1 s at any azimuth).
JAMMED_X_HP = RigidTransform(RollPitchYaw(0.3153, 0.0, 0.0),
                             [0.0, 0.00222, 0.02395])


def peg_insertion(X_HP: RigidTransform, xy_tolerance=0.003,
                  z_tolerance=0.005, tilt_tolerance_deg=5.0) -> bool:
    """Whether a peg whose bottom-centre frame is X_HP in its hole's floor
    frame H is inserted."""
    p = X_HP.translation()
    tilt = np.degrees(np.arccos(np.clip(X_HP.rotation().matrix()[2, 2],
                                        -1.0, 1.0)))
    return bool(np.linalg.norm(p[:2]) <= xy_tolerance
                and p[2] <= z_tolerance and tilt <= tilt_tolerance_deg)


@dc.dataclass
class AssemblyTask(Task):
    """Insert the yellow (round), blue (square) and green (hexagonal) pegs
    into the red board, in that order."""

    name: str = "assembly"
    scenario_name: str = "Assembly"
    instruction: str = ("Insert the yellow peg, then the blue peg and then "
                        "the green peg into the red board.")
    order: tuple = ("peg_yellow", "peg_blue", "peg_green")
    board: str = BOARD
    observes: bool = True
    xy_tolerance: float = 0.003
    z_tolerance: float = 0.005
    tilt_tolerance_deg: float = 5.0
    # Free pegs stand upright in the near half of the workspace.
    pegs_lower: tuple = (0.38, -0.2)
    pegs_upper: tuple = (0.48, 0.2)
    jammed: tuple = ()  # pegs that start jammed (the recovery variant)
    # After an insertion the arm would hover over the board, between the
    # front camera and the pegs that wait behind it. Also after a motion
    # that fails once the arm has moved: the source lets go, backs off and
    # returns (MotionSourceConfig.failure_backoff_distance); before that
    # it held where it stopped, which hid peg_blue on both methods' second
    # step on 2026-12-17.
    return_to_ready: bool = True
    # First simulated time each peg was seen inserted (observe()).
    first_inserted: dict = dc.field(default_factory=dict)
    observed: bool = False

    def jammed_pose(self, peg: str, seed: int) -> RigidTransform:
        """The jammed peg's pose: the settled lean, turned about the hole's
        axis to a seeded azimuth."""
        generator = np.random.default_rng([seed, 7924, self.order.index(peg)])
        azimuth = generator.uniform(-np.pi, np.pi)
        X_WH = BOARD_X_W @ RigidTransform(HOLE_IN_BOARD[peg])
        return (X_WH @ RigidTransform(RotationMatrix.MakeZRotation(azimuth))
                @ JAMMED_X_HP)

    def initial_poses(self, seed: int) -> dict:
        generator = np.random.default_rng([seed, 7923])
        free = [p for p in self.order if p not in self.jammed]
        positions = sample_separated_positions(
            generator, len(free), np.array(self.pegs_lower),
            np.array(self.pegs_upper), 0.09)
        poses = {}
        for name, xy in zip(free, positions):
            yaw = generator.uniform(-np.pi / 4, np.pi / 4)
            poses[name] = RigidTransform(RotationMatrix.MakeZRotation(yaw),
                                         [xy[0], xy[1], 0.0])
        for name in self.jammed:
            poses[name] = self.jammed_pose(name, seed)
        return poses

    def oracle_plan(self, seed: int | None = None) -> list:
        return [Action(text=f"insert the {peg.split('_')[1]} peg into the "
                            f"red board", track_object=peg, verb="insert",
                       object=peg, target=self.board, relation="in")
                for peg in self.order]

    def reset(self):
        self.first_inserted = {}
        self.observed = False

    def inserted_pegs(self, plant, plant_context) -> list:
        result = []
        for peg in self.order:
            X_WH = frame_pose(plant, plant_context, self.board, f"hole_{peg}")
            X_WP = plant.EvalBodyPoseInWorld(plant_context,
                                             plant.GetBodyByName(peg))
            if peg_insertion(X_WH.inverse() @ X_WP, self.xy_tolerance,
                             self.z_tolerance, self.tilt_tolerance_deg):
                result.append(peg)
        return result

    def observe(self, plant, plant_context, time: float):
        self.observed = True
        for peg in self.inserted_pegs(plant, plant_context):
            self.first_inserted.setdefault(peg, time)

    def in_order(self) -> bool:
        """Whether the observed insertions followed the order (pegs never
        seen inserted do not break it)."""
        times = [self.first_inserted[p] for p in self.order
                 if p in self.first_inserted]
        return all(a <= b for a, b in zip(times[:-1], times[1:]))

    def progress(self, plant, plant_context) -> Progress:
        inserted = [p for p in self.inserted_pegs(plant, plant_context)
                    if not held_by_gripper(plant, plant_context, p)]
        prefix = 0
        while prefix < len(self.order) and self.order[prefix] in inserted:
            prefix += 1
        in_order = self.in_order() if self.observed else True
        return Progress(
            success=prefix == len(self.order) and in_order,
            progress=prefix / len(self.order),
            details={"inserted": inserted, "in_order": in_order,
                     "observed": self.observed,
                     "first_inserted": dict(self.first_inserted)})


@dc.dataclass
class AssemblyJammedTask(AssemblyTask):
    """The assembly with the first peg of the order starting jammed."""

    name: str = "assembly_jammed"
    scenario_name: str = "AssemblyJammed"
    jammed: tuple = ("peg_yellow",)
