"""The task interface and the registry, with the block-stacking task.

Ground truth: `Task.progress(plant, plant_context)` reads the simulated
plant directly. It is for the benchmark's success predicates only; nothing
above the station may call it (tests/test_honesty.py checks by imports).

An episode with a task, as the runner drives it:

1. `task.apply_initial_poses(plant, plant_context, seed)` sets the seeded
   scene (free bodies from `initial_poses`, joints such as drawer slides
   from `initial_joint_positions`) and `reset()`s what the task observed.
2. Tasks whose predicate depends on the episode's history, not only on its
   final state, have `observes = True` (plant watering: the spout over the
   plant *for a while*; assembly: the order of the insertions). The runner
   calls `task.observe(plant, plant_context, time)` about every
   `observation_period` seconds of simulated time; `install_observer` does
   it with a Simulator monitor. A pose log can be replayed the same way:
   set the logged positions on a plant context and call `observe` per entry.
3. `task.progress(plant, plant_context)` at the end gives success and
   partial progress; a task that observes reads what it recorded as well as
   the final state (without observations it judges the final state alone).

`oracle_plan(seed)` is NovaFlow's decomposition. Where the right plan
depends on the seeded scene (which drawer hides the object), the seed
selects it; without a seed such a task returns a plan that works on every
seed (open every drawer, then retrieve).
"""

import dataclasses as dc

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import EventStatus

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
    # Whether progress() needs observe() calls during the episode.
    observes: bool = False
    # How often (simulated s) the runner should call observe().
    observation_period: float = 0.05
    # Whether the arm goes back to its ready pose after each step, out of
    # the camera's view (MotionSourceConfig.return_configuration): where
    # it would otherwise park over what the next observation must see. A
    # step whose motion fails after the arm moved then also lets go and
    # backs off before the return (failure_backoff_distance).
    return_to_ready: bool = False

    def load_scenario(self, scenario_text: str = "{}"):
        """The task's scenario, with a YAML override (e.g. "{cameras: {}}")."""
        from novaplan_drake.scenario import load_scenario
        return load_scenario(filename=self.scenario_file,
                             scenario_name=self.scenario_name,
                             scenario_text=scenario_text)

    def initial_poses(self, seed: int) -> dict:
        """{body name: X_WO} of the seeded initial scene."""
        raise NotImplementedError

    def initial_joint_positions(self, seed: int) -> dict:
        """{joint name: position} of the seeded scene's articulated
        objects (drawer slides); joints not named keep their defaults."""
        return {}

    def oracle_plan(self, seed: int | None = None) -> list:
        """NovaFlow's decomposition: the list of Actions, in order."""
        raise NotImplementedError

    def progress(self, plant, plant_context) -> Progress:
        """Success and partial progress, from the plant's ground truth."""
        raise NotImplementedError

    def reset(self):
        """Forgets what observe() recorded (a new episode starts)."""

    def observe(self, plant, plant_context, time: float):
        """Records what the predicate needs from the episode's history."""

    def apply_initial_poses(self, plant, plant_context, seed: int):
        self.reset()
        for name, X_WO in self.initial_poses(seed).items():
            plant.SetFreeBodyPose(plant_context, plant.GetBodyByName(name),
                                  X_WO)
        joints = self.initial_joint_positions(seed)
        if joints:
            q = plant.GetPositions(plant_context).copy()
            for name, value in joints.items():
                q[plant.GetJointByName(name).position_start()] = value
            plant.SetPositions(plant_context, q)


def install_observer(simulator, task: Task, plant):
    """Calls task.observe(plant, plant_context, t) from a Simulator monitor
    about every task.observation_period s (after the first step at or past
    each period), chaining any monitor already installed. Does nothing for
    a task that does not observe."""
    if not task.observes:
        return
    previous = simulator.get_monitor()
    next_time = [-np.inf]

    def monitor(root_context):
        time = root_context.get_time()
        if time >= next_time[0]:
            task.observe(plant, plant.GetMyContextFromRoot(root_context),
                         time)
            next_time[0] = time + task.observation_period
        if previous is not None:
            return previous(root_context)
        return EventStatus.DidNothing()

    simulator.set_monitor(monitor)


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

    def oracle_plan(self, seed: int | None = None) -> list:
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


# The task modules import this one (Task, Progress, ...); they are imported
# here, after those names exist, to fill the registry.
from novaplan_drake.tasks.assembly import (  # noqa: E402
    AssemblyJammedTask,
    AssemblyTask,
)
from novaplan_drake.tasks.novaflow_tasks import (  # noqa: E402
    CupSaucerTask,
    HangMugTask,
    InsertionTask,
    OpenDrawerTask,
    WaterPlantTask,
)
from novaplan_drake.tasks.search import SearchTask  # noqa: E402
from novaplan_drake.tasks.sorting import SortingTask  # noqa: E402

_TASKS = {
    "stacking": StackingTask,
    "sorting": SortingTask,
    "search": SearchTask,
    "assembly": AssemblyTask,
    "assembly_jammed": AssemblyJammedTask,
    "hang_mug": HangMugTask,
    "insertion": InsertionTask,
    "cup_saucer": CupSaucerTask,
    "open_drawer": OpenDrawerTask,
    "water_plant": WaterPlantTask,
}


def task_names() -> list:
    return sorted(_TASKS)


def get_task(name: str) -> Task:
    if name not in _TASKS:
        raise TaskError(f"unknown task {name!r}; known tasks: "
                        f"{task_names()}")
    return _TASKS[name]()
