"""The task interface and the registry, with the block-stacking task.

Ground truth: `Task.progress(plant, plant_context)` reads the simulated
plant directly. It is for the benchmark's success predicates only; nothing
above the station may call it (tests/test_honesty.py checks by imports).
"""

import dataclasses as dc

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.types import Action

BLOCK_SIZE = 0.0508  # NovaPlan's 2-inch blocks (tasks.md section 2)


class TaskError(ValueError):
    """An unknown task or a task that cannot be set up."""


@dc.dataclass(frozen=True)
class Progress:
    """How far an episode got, from ground truth."""

    success: bool
    progress: float  # 0..1
    details: dict


@dc.dataclass
class Task:
    """One benchmark task (subclasses fill in the behaviour)."""

    name: str = ""
    scenario_file: str = "tasks.yaml"
    scenario_name: str = ""
    instruction: str = ""

    def initial_poses(self, seed: int) -> dict:
        """{body name: X_WO} of the seeded initial scene."""
        raise NotImplementedError

    def oracle_plan(self) -> list:
        """NovaFlow's decomposition: the list of Actions, in order."""
        raise NotImplementedError

    def progress(self, plant, plant_context) -> Progress:
        """Success and partial progress, from the plant's ground truth."""
        raise NotImplementedError

    def apply_initial_poses(self, plant, plant_context, seed: int):
        for name, X_WO in self.initial_poses(seed).items():
            plant.SetFreeBodyPose(plant_context, plant.GetBodyByName(name),
                                  X_WO)


def sample_separated_positions(generator, count, lower, upper,
                               min_distance, max_tries=10000):
    """`count` xy positions in a box, pairwise at least min_distance apart."""
    positions = []
    for _ in range(max_tries):
        candidate = generator.uniform(lower, upper)
        if all(np.linalg.norm(candidate - p) >= min_distance
               for p in positions):
            positions.append(candidate)
            if len(positions) == count:
                return positions
    raise TaskError(f"cannot place {count} objects {min_distance} m apart "
                    f"in {lower}..{upper}")


@dc.dataclass
class StackingTask(Task):
    """Four-layer block stacking in an order given by the instruction.

    Progress is the number of layers correctly stacked from the bottom: the
    bottom block on the table counts as the first layer once the second is
    on it (a lone block is no stack), so progress runs 0, 2, 3, 4 layers.
    """

    name: str = "stacking"
    scenario_name: str = "Stacking"
    order: tuple = ("block_red", "block_green", "block_blue",
                    "block_yellow")
    instruction: str = ("Stack the red, green, blue and yellow blocks in "
                        "that order from the bottom.")
    # A layer counts when its block's centre is within this of the one
    # below (horizontally) and at the right height.
    xy_tolerance: float = 0.02
    z_tolerance: float = 0.01
    workspace_lower: tuple = (0.40, -0.22)
    workspace_upper: tuple = (0.62, 0.22)

    def initial_poses(self, seed: int) -> dict:
        generator = np.random.default_rng([seed, 7919])
        positions = sample_separated_positions(
            generator, len(self.order), np.array(self.workspace_lower),
            np.array(self.workspace_upper), 0.11)
        poses = {}
        for name, xy in zip(self.order, positions):
            yaw = generator.uniform(-np.pi / 4, np.pi / 4)
            poses[name] = RigidTransform(RotationMatrix.MakeZRotation(yaw),
                                         [xy[0], xy[1], BLOCK_SIZE / 2])
        return poses

    def oracle_plan(self) -> list:
        plan = []
        for below, above in zip(self.order[:-1], self.order[1:]):
            colour_above = above.split("_")[1]
            colour_below = below.split("_")[1]
            plan.append(Action(
                text=f"put the {colour_above} block on the {colour_below} "
                     f"block", track_object=above, verb="pick_place",
                object=above, target=below, relation="on"))
        return plan

    def layers(self, X_WO: dict) -> int:
        bottom = X_WO[self.order[0]].translation()
        if abs(bottom[2] - BLOCK_SIZE / 2) > self.z_tolerance:
            return 0
        count = 1
        for level, name in enumerate(self.order[1:], start=1):
            p = X_WO[name].translation()
            below = X_WO[self.order[level - 1]].translation()
            if (np.linalg.norm(p[:2] - below[:2]) > self.xy_tolerance
                    or abs(p[2] - (level + 0.5) * BLOCK_SIZE)
                    > self.z_tolerance):
                break
            count += 1
        return count if count >= 2 else 0

    def progress(self, plant, plant_context) -> Progress:
        X_WO = {name: plant.EvalBodyPoseInWorld(
            plant_context, plant.GetBodyByName(name)) for name in self.order}
        layers = self.layers(X_WO)
        return Progress(success=layers == len(self.order),
                        progress=layers / len(self.order),
                        details={"layers": layers})


_TASKS = {"stacking": StackingTask}


def task_names() -> list:
    return sorted(_TASKS)


def get_task(name: str) -> Task:
    if name not in _TASKS:
        raise TaskError(f"unknown task {name!r}; known tasks: "
                        f"{task_names()}")
    return _TASKS[name]()
