"""One episode of a task: the whole NovaPlan (or NovaFlow) diagram.

    station (FR3 + gripper + camera)
      -> NovaPlanPlanner (VLM + video backends)  -> reference_video
      -> FlowGrounding (perception backends)     -> grounded_motion
      -> MotionSource (transit + differential IK) -> q/v/a desired, gripper
      -> JointImpedanceController                 -> fr3.actuation

`build_episode` reads top to bottom as the recipe of that diagram;
`run_episode` simulates it until the planner is done (or the budget is
spent) and scores it with the task's ground-truth predicate.
"""

import dataclasses as dc
import json
import logging
import shutil
import sys
import time
from pathlib import Path

from pydrake.geometry import Meshcat
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder

from novaplan_drake.backends.config import (
    make_video_generator,
    make_vision_language_model,
)
from novaplan_drake.backends.embedded.twin_video import PlantSnapshotSource
from novaplan_drake.flow_grounding import (
    FlowGrounding,
    FlowGroundingConfig,
    GroundingBackends,
)
from novaplan_drake.control_stack import AddMotionSourceStack
from novaplan_drake.planner import NovaPlanPlanner, Phase, PlannerConfig
from novaplan_drake.run_recorder import RunRecorder, atomic_write_json
from novaplan_drake.scenario import Scenario, load_scenario
from novaplan_drake.sensors import camera_intrinsics
from novaplan_drake.station import (
    MakeArmControlModel,
    MakeStation,
    station_plant,
)
from novaplan_drake.tasks import get_task
from novaplan_drake.tasks.base import install_observer
from novaplan_drake.visualization import EpisodeVisualizer

LOGGER = logging.getLogger(__name__)

METHODS = ("novaplan", "novaflow", "novaplan-no-hand-flow",
           "novaplan-no-recovery", "novaplan-greedy")


def planner_config_for(method: str, seed: int, base: PlannerConfig | None = None,
                       **overrides) -> PlannerConfig:
    """The planner settings of a method or ablation, on top of `base` (the
    scenario's planner settings; the defaults without one)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; methods: {METHODS}")
    settings = dict(seed=seed)
    if method == "novaflow":
        settings["method"] = "novaflow"
    elif method == "novaplan-no-hand-flow":
        settings["hand_flow_enabled"] = False
    elif method == "novaplan-no-recovery":
        settings["recovery_enabled"] = False
    elif method == "novaplan-greedy":
        settings["planning_mode"] = "greedy"
    settings.update(overrides)
    return dc.replace(base or PlannerConfig(), **settings)


@dc.dataclass
class Episode:
    diagram: object
    station: object
    planner: NovaPlanPlanner
    grounding: FlowGrounding
    motion_stack: object
    snapshot_source: PlantSnapshotSource
    task: object
    scenario: Scenario
    # The video backend the planner imagines with.
    video: object = None


def build_episode(*, scenario: Scenario, task, method: str = "novaplan",
                  seed: int = 0, meshcat=None, run_dir=None,
                  planner_overrides=None) -> Episode:
    """Builds the episode's diagram (see the module docstring)."""
    builder = DiagramBuilder()
    camera_name = next(iter(scenario.cameras))
    config = planner_config_for(method, seed, scenario.planner,
                                **(planner_overrides or {}))

    # The station, simulated from the scenario.
    station = builder.AddNamedSystem("station", MakeStation(scenario,
                                                            meshcat))

    # The model backends. Only the twin video model gets the snapshot
    # source (the honesty boundary); it is attached after the simulator
    # exists.
    snapshot_source = PlantSnapshotSource(station_plant(station))
    backends = scenario.backends
    video = make_video_generator(backends, scenario.directives,
                                 snapshot_source)
    vlm = make_vision_language_model(backends)

    # The planner.
    intrinsics = camera_intrinsics(scenario.cameras[camera_name].camera)
    recorder = RunRecorder(run_dir)
    planner = builder.AddNamedSystem("planner", NovaPlanPlanner(
        goal=task.instruction, vlm=vlm, video=video, intrinsics=intrinsics,
        config=config, recorder=recorder, camera_name=camera_name,
        oracle_plan=(task.oracle_plan(seed=seed) if method == "novaflow"
                     else None)))

    # The grounding of reference videos into motion.
    arm_model = MakeArmControlModel(scenario, station)
    grounding = builder.AddNamedSystem("flow_grounding", FlowGrounding(
        GroundingBackends.from_config(backends),
        FlowGroundingConfig(hand_flow_enabled=config.hand_flow_enabled,
                            seed=seed),
        arm_model=arm_model))

    # The motion source, then the safety filters and the joint impedance
    # controller (the same command chain as every other stack).
    motion_config = None
    if task.return_to_ready and scenario.initial_arm_positions:
        from novaplan_drake.motion_source import MotionSourceConfig
        motion_config = MotionSourceConfig(return_configuration=list(
            scenario.initial_arm_positions))
    motion = AddMotionSourceStack(builder, station, scenario, arm_model,
                                  config=motion_config)
    source = motion.motion_source

    # Wiring: ports only.
    arm_state = station.GetOutputPort(f"{scenario.arm_model}.state_estimated")
    builder.Connect(station.GetOutputPort(f"{camera_name}.rgb_image"),
                    planner.GetInputPort("rgb_image"))
    builder.Connect(station.GetOutputPort(f"{camera_name}.depth_image"),
                    planner.GetInputPort("depth_image"))
    builder.Connect(
        station.GetOutputPort(f"{camera_name}.body_pose_in_world"),
        planner.GetInputPort("camera_pose"))
    builder.Connect(arm_state, planner.GetInputPort("robot_state"))
    builder.Connect(planner.GetOutputPort("reference_video"),
                    grounding.GetInputPort("reference_video"))
    builder.Connect(grounding.GetOutputPort("grounded_motion"),
                    planner.GetInputPort("grounded_motion"))
    builder.Connect(grounding.GetOutputPort("grounded_motion"),
                    source.GetInputPort("grounded_motion"))
    builder.Connect(planner.GetOutputPort("step_command"),
                    source.GetInputPort("step_command"))
    builder.Connect(source.GetOutputPort("motion_status"),
                    planner.GetInputPort("motion_status"))
    builder.Connect(source.GetOutputPort("motion_report"),
                    planner.GetInputPort("motion_report"))

    # What the planner thinks, beside the scene in Meshcat.
    if meshcat is not None:
        visualizer = builder.AddNamedSystem("episode_visualizer",
                                            EpisodeVisualizer(meshcat))
        builder.Connect(planner.GetOutputPort("planner_state"),
                        visualizer.GetInputPort("planner_state"))
        builder.Connect(planner.GetOutputPort("reference_video"),
                        visualizer.GetInputPort("reference_video"))
        builder.Connect(grounding.GetOutputPort("grounded_motion"),
                        visualizer.GetInputPort("grounded_motion"))

    diagram = builder.Build()
    diagram.set_name(f"{method}_{task.name}")
    return Episode(diagram=diagram, station=station, planner=planner,
                   grounding=grounding, motion_stack=motion,
                   snapshot_source=snapshot_source, task=task,
                   scenario=scenario, video=video)


def run_episode(*, task_name: str = "stacking", method: str = "novaplan",
                seed: int = 0, severity: str | None = None,
                run_dir=None, record=None, headless: bool = True,
                max_sim_seconds: float = 900.0, progress: bool = False,
                scenario_text: str = "{}", planner_overrides=None) -> dict:
    """Runs one episode and returns its result (ground-truth success)."""
    task = get_task(task_name)
    scenario = load_scenario(filename=task.scenario_file,
                             scenario_name=task.scenario_name,
                             scenario_text=scenario_text)
    scenario.random_seed = seed
    for camera in scenario.cameras.values():
        camera.depth_noise.seed = seed
    if severity is not None and hasattr(scenario.backends.video,
                                        "severity"):
        scenario.backends.video.severity = severity
    if run_dir is None:
        run_dir = Path("runs") / f"{task_name}_{method}_{seed}"
    run_dir = Path(run_dir)
    if run_dir.exists():
        # A rerun of the same episode replaces its old record, so the folder
        # never mixes two runs' steps.
        shutil.rmtree(run_dir)
    meshcat = Meshcat() if (record or not headless) else None
    if meshcat is not None and not headless:
        print(f"Meshcat is at {meshcat.web_url()}", flush=True)
    episode = build_episode(scenario=scenario, task=task, method=method,
                            seed=seed, meshcat=meshcat, run_dir=run_dir,
                            planner_overrides=planner_overrides)
    atomic_write_json(run_dir / "run.json", {
        "task": task_name, "instruction": task.instruction,
        "method": method, "seed": seed,
        "severity": getattr(scenario.backends.video, "severity", None)})
    simulator = Simulator(episode.diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    simulator.set_target_realtime_rate(0.0 if headless else 1.0)
    root = simulator.get_mutable_context()
    plant = station_plant(episode.station)
    plant_context = plant.GetMyMutableContextFromRoot(root)
    task.apply_initial_poses(plant, plant_context, seed)
    episode.snapshot_source.attach(root)
    # Tasks judged over time (the watering can's pour, the assembly order)
    # watch the ground truth through a simulator monitor.
    install_observer(simulator, task, plant)
    planner_context = episode.planner.GetMyContextFromRoot(root)
    if meshcat is not None:
        meshcat.StartRecording(set_visualizations_while_recording=False)
    wall_start = time.perf_counter()
    simulator.Initialize()
    state = None
    last_line = ""
    while root.get_time() < max_sim_seconds:
        simulator.AdvanceTo(root.get_time() + 0.5)
        state = episode.planner.GetOutputPort("planner_state").Eval(
            planner_context)
        if progress:
            line = (f"[{time.perf_counter() - wall_start:6.1f} s wall, "
                    f"t={root.get_time():6.1f}] phase {state.phase.value:<12}"
                    f" step {state.step} attempts {state.attempts} "
                    f"recoveries {state.recoveries}")
            if line != last_line:
                print(line, file=sys.stderr, flush=True)
                last_line = line
        if state.phase in (Phase.DONE, Phase.FAILED):
            break
    # Let the scene come to rest before scoring.
    simulator.AdvanceTo(root.get_time() + 0.5)
    wall_seconds = time.perf_counter() - wall_start
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
        if record:
            Path(record).parent.mkdir(parents=True, exist_ok=True)
            Path(record).write_text(meshcat.StaticHtml())
    # Ground truth, for the score only.
    outcome = task.progress(plant, plant_context)
    steps = max(state.step, 1) if state is not None else 1
    timings = dict(state.timings) if state else {}
    # Deliberation: the planner's updates (its model calls included) and
    # the grounding (its own system: perception backends and geometry).
    # Framework overhead: the planner's updates less its model calls (the
    # state, the observation, the run directory).
    deliberation = (timings.get("planner_update", 0.0)
                    + timings.get("grounding", 0.0))
    overhead = timings.get("planner_update", 0.0) - sum(
        timings.get(key, 0.0) for key in ("video", "ranking", "vlm"))
    result = {
        "task": task_name, "method": method, "seed": seed,
        "severity": getattr(scenario.backends.video, "severity", None),
        "success": bool(outcome.success), "progress": outcome.progress,
        **outcome.details,
        "steps": state.step if state else 0,
        "recoveries": state.recoveries if state else 0,
        "planner_phase": state.phase.value if state else "none",
        "planner_reason": state.reason if state else "",
        "sim_seconds": root.get_time(), "wall_seconds": wall_seconds,
        "deliberation_seconds_per_step": deliberation / steps,
        "framework_overhead_seconds_per_step": max(overhead, 0.0) / steps,
        "timings": timings,
        "run_dir": str(run_dir),
    }
    atomic_write_json(run_dir / "summary.json", result)
    return result


def print_result(result: dict):
    print(json.dumps(result, sort_keys=True))
