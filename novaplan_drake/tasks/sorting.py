"""NovaPlan's colour sorting: every block into the container of its colour.

The red and blue containers are the open bins (inner 0.15 m square); the
yellow one is `slot_yellow`, a low-tolerance square pocket 54 mm wide for
the 50.8 mm block (1.6 mm a side, tasks.md section 2: "the yellow block is
a tight fit"), 22 mm deep. A block counts as in a bin when its centre is
over the bin's floor, inside the walls and below the rim (resting on the
floor or leaning on a wall); in the slot only when it is seated: its bottom
within 3 mm of the slot's floor and tilted less than 5 degrees (a block on
the rim sits 22 mm too high).
"""

import dataclasses as dc

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.tasks.base import (
    BLOCK_SIZE,
    Progress,
    Task,
    sample_separated_positions,
)
from novaplan_drake.tasks.geometry import (
    body_pose,
    cube_tilt_degrees,
    held_by_gripper,
)
from novaplan_drake.types import Action

# Container geometry (models/author_models.py BIN_* and SLOT_*): the
# floor's top above the model origin, the inner half-width, the rim height.
BIN_FLOOR_TOP = 0.005
BIN_INNER_HALF = 0.075
BIN_RIM = 0.065
SLOT_FLOOR_TOP = 0.005
SLOT_POCKET_HALF = 0.027
SLOT_RIM = 0.027


@dc.dataclass
class SortingTask(Task):
    """Three blocks into the red bin, the blue bin and the yellow slot.

    Progress is the fraction of blocks in their matching container;
    success is all three.
    """

    name: str = "sorting"
    scenario_name: str = "Sorting"
    instruction: str = ("Put each block into the container of the matching "
                        "color.")
    blocks: tuple = ("block_red", "block_blue", "block_yellow")
    containers: dict = dc.field(default_factory=lambda: {
        "block_red": "bin_red", "block_blue": "bin_blue",
        "block_yellow": "slot_yellow"})
    # A seated block in the slot: bottom height and tilt tolerances.
    slot_z_tolerance: float = 0.003
    slot_tilt_tolerance_deg: float = 5.0
    # The blocks start in the near half of the workspace, the containers in
    # a row along y in the far half (in a seeded order).
    blocks_lower: tuple = (0.36, -0.2)
    blocks_upper: tuple = (0.46, 0.2)
    containers_x: tuple = (0.60, 0.64)
    container_rows_y: tuple = (-0.21, 0.0, 0.21)

    def initial_poses(self, seed: int) -> dict:
        generator = np.random.default_rng([seed, 7920])
        poses = {}
        order = generator.permutation(len(self.container_rows_y))
        names = [self.containers[b] for b in self.blocks]
        for name, row in zip(names, order):
            x = generator.uniform(*self.containers_x)
            y = self.container_rows_y[row] + generator.uniform(-0.01, 0.01)
            yaw = generator.uniform(-np.radians(8), np.radians(8))
            poses[name] = RigidTransform(RotationMatrix.MakeZRotation(yaw),
                                         [x, y, 0.0])
        positions = sample_separated_positions(
            generator, len(self.blocks), np.array(self.blocks_lower),
            np.array(self.blocks_upper), 0.10)
        for name, xy in zip(self.blocks, positions):
            yaw = generator.uniform(-np.pi / 4, np.pi / 4)
            poses[name] = RigidTransform(RotationMatrix.MakeZRotation(yaw),
                                         [xy[0], xy[1], BLOCK_SIZE / 2])
        return poses

    def oracle_plan(self, seed: int | None = None) -> list:
        plan = []
        for block in self.blocks:
            container = self.containers[block]
            colour = block.split("_")[1]
            kind = container.split("_")[0]
            plan.append(Action(
                text=f"put the {colour} block into the {colour} {kind}",
                track_object=block, verb="pick_place", object=block,
                target=container, relation="in"))
        return plan

    def block_in_container(self, X_WB: RigidTransform,
                           X_WC: RigidTransform, container: str) -> bool:
        """Whether a block at X_WB is in the container at X_WC."""
        p_CB = (X_WC.inverse() @ X_WB).translation()
        if container.startswith("slot_"):
            bottom = p_CB[2] - BLOCK_SIZE / 2
            tilt = cube_tilt_degrees(X_WC.inverse() @ X_WB)
            return bool(np.all(np.abs(p_CB[:2]) <= SLOT_POCKET_HALF)
                        and abs(bottom - SLOT_FLOOR_TOP)
                        <= self.slot_z_tolerance
                        and tilt <= self.slot_tilt_tolerance_deg)
        return bool(np.all(np.abs(p_CB[:2]) <= BIN_INNER_HALF)
                    and BIN_FLOOR_TOP < p_CB[2] < BIN_RIM)

    def sorted_blocks(self, X_WO: dict, held=()) -> list:
        """The blocks in their containers (and not held by the gripper)."""
        return [b for b in self.blocks if b not in held
                and self.block_in_container(X_WO[b], X_WO[self.containers[b]],
                                            self.containers[b])]

    def progress(self, plant, plant_context) -> Progress:
        names = list(self.blocks) + [self.containers[b] for b in self.blocks]
        X_WO = {n: body_pose(plant, plant_context, n) for n in names}
        held = [b for b in self.blocks
                if held_by_gripper(plant, plant_context, b)]
        done = self.sorted_blocks(X_WO, held)
        return Progress(success=len(done) == len(self.blocks),
                        progress=len(done) / len(self.blocks),
                        details={"sorted": done, "held": held})
