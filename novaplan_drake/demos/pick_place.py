"""A scripted pick-and-place through the real control stack.

The script knows where it put the block (it sets the seeded initial pose
itself, as a task's scene randomisation would) and scripts a TCP path:
above the block, down, close, lift, carry, down, open, up. The path goes
through the differential-IK source, the joint impedance controller and the
plant, and the block is held by friction alone. Ground truth is read only
after the run, to score the placement.
"""

import dataclasses as dc
import time
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    ConstantValueSource,
    ConstantVectorSource,
    LogVectorOutput,
)

from novaplan_drake.control_stack import AddArmControlStack
from novaplan_drake.diff_ik_source import StepCommand
from novaplan_drake.scenario import Scenario, load_scenario
from novaplan_drake.station import MakeStation, station_plant
from novaplan_drake.types import GripperSchedule, MotionStatus, PoseTrajectory


@dc.dataclass
class PickPlacePlan:
    """Where the block starts and where it should go (its centre)."""

    block_model: str = "block_red"
    block_half_size: float = 0.0254
    X_WO_start: RigidTransform = dc.field(
        default_factory=lambda: RigidTransform([0.5, -0.15, 0.0254]))
    X_WO_goal: RigidTransform = dc.field(
        default_factory=lambda: RigidTransform([0.5, 0.15, 0.0254]))


def seeded_plan(seed: int, block_model: str = "block_red") -> PickPlacePlan:
    """A block start and goal drawn from the seed (the demo's scene)."""
    generator = np.random.default_rng(seed)
    start_xy = np.array([0.5, -0.15]) + generator.uniform(-0.05, 0.05, 2)
    goal_xy = np.array([0.5, 0.15]) + generator.uniform(-0.05, 0.05, 2)
    start_yaw = generator.uniform(-np.pi / 6, np.pi / 6)
    half = 0.0254
    return PickPlacePlan(
        block_model=block_model, block_half_size=half,
        X_WO_start=RigidTransform(RotationMatrix.MakeZRotation(start_yaw),
                                  [*start_xy, half]),
        X_WO_goal=RigidTransform([*goal_xy, half]))


def minimum_jerk(fraction: np.ndarray) -> np.ndarray:
    """The minimum-jerk time scaling s(f) = 10 f^3 - 15 f^4 + 6 f^5."""
    f = np.clip(fraction, 0.0, 1.0)
    return f ** 3 * (10 - 15 * f + 6 * f ** 2)


def _interpolate(X_a: RigidTransform, X_b: RigidTransform, s: float):
    p = (1 - s) * X_a.translation() + s * X_b.translation()
    q = X_a.rotation().ToQuaternion().slerp(s, X_b.rotation().ToQuaternion())
    return RigidTransform(RotationMatrix(q), p)


def keyframe_trajectory(keyframes, trajectory_id: int = 1,
                        sample_period: float = 0.02) -> PoseTrajectory:
    """A PoseTrajectory through (duration, X_WE, opening) keyframes.

    Each keyframe is reached after its duration with minimum-jerk timing;
    the gripper opening switches when the keyframe is reached.
    """
    times, poses = [0.0], [keyframes[0][1]]
    gripper_times, openings = [0.0], [keyframes[0][2]]
    t = 0.0
    for (_, X_a, _), (duration, X_b, opening) in zip(keyframes[:-1],
                                                       keyframes[1:]):
        steps = max(int(np.ceil(duration / sample_period)), 1)
        for s in minimum_jerk(np.arange(1, steps + 1) / steps):
            poses.append(_interpolate(X_a, X_b, float(s)))
        times.extend(t + duration * np.arange(1, steps + 1) / steps)
        t += duration
        gripper_times.append(t)
        openings.append(opening)
    return PoseTrajectory(
        id=trajectory_id, times=np.asarray(times), X_WE=tuple(poses),
        gripper=GripperSchedule(np.asarray(gripper_times),
                                np.asarray(openings)))


def grasp_orientation(X_WO: RigidTransform) -> RotationMatrix:
    """TCP pointing down, fingers closing across the block's faces.

    Of the four yaws that do so, the one nearest the arm's ready posture
    (fingers along world y) keeps the wrist away from its limits.
    """
    yaw = RollPitchYaw(X_WO.rotation()).yaw_angle()
    yaw = (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
    return RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(
        np.pi)


def pick_place_trajectory(X_WE_start: RigidTransform, plan: PickPlacePlan,
                          open_width: float = 0.085,
                          closed_width: float = 0.0,
                          approach_height: float = 0.12,
                          place_clearance: float = 0.003) -> PoseTrajectory:
    """The scripted TCP path: approach, grasp, lift, carry, place, retreat."""
    R_grasp = grasp_orientation(plan.X_WO_start)
    R_place = grasp_orientation(plan.X_WO_goal)
    p_start = plan.X_WO_start.translation()
    p_goal = plan.X_WO_goal.translation() + [0, 0, place_clearance]
    up = np.array([0.0, 0.0, approach_height])
    above_block = RigidTransform(R_grasp, p_start + up)
    at_block = RigidTransform(R_grasp, p_start)
    above_goal = RigidTransform(R_place, p_goal + up)
    at_goal = RigidTransform(R_place, p_goal)
    keyframes = [
        (0.0, X_WE_start, open_width),
        (2.0, above_block, open_width),
        (1.2, at_block, open_width),
        (0.8, at_block, closed_width),  # close and let the grip settle
        (1.2, above_block, closed_width),
        (2.0, above_goal, closed_width),
        (1.2, at_goal, closed_width),
        (0.8, at_goal, open_width),  # open
        (1.2, above_goal, open_width),
    ]
    return keyframe_trajectory(keyframes)


@dc.dataclass
class PickPlaceResult:
    success: bool
    placement_error_m: float
    sim_seconds: float
    wall_seconds: float
    motion_status: str
    motion_reason: str
    peak_command_error_m: float
    lifted_height_m: float

    def as_dict(self):
        return dc.asdict(self)


@dc.dataclass
class PickPlaceDiagram:
    """The built demo and the handles a caller may inspect afterwards."""

    diagram: object
    station: object
    stack: object
    trajectory: PoseTrajectory
    state_log: object  # VectorLogSink of the measured arm state
    command_log: object  # VectorLogSink of q_desired


def build_pick_place(scenario: Scenario, plan: PickPlacePlan, meshcat=None,
                     log_period: float = 0.01) -> PickPlaceDiagram:
    """The station, the control stack and the scripted trajectory."""
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeStation(scenario,
                                                            meshcat))
    stack = AddArmControlStack(builder, station, scenario)
    model = stack.model
    context = model.plant.CreateDefaultContext()
    model.plant.SetPositions(context, scenario.initial_arm_positions)
    X_WE_start = model.plant.CalcRelativeTransform(
        context, model.plant.world_frame(), model.tcp_frame())
    trajectory = pick_place_trajectory(X_WE_start, plan)
    trajectory_source = builder.AddNamedSystem(
        "scripted_trajectory",
        ConstantValueSource(AbstractValue.Make(trajectory)))
    command = builder.AddNamedSystem(
        "step_command", ConstantVectorSource([float(StepCommand.EXECUTE)]))
    builder.Connect(trajectory_source.get_output_port(),
                    stack.trajectory_source.GetInputPort("trajectory"))
    builder.Connect(command.get_output_port(),
                    stack.trajectory_source.GetInputPort("step_command"))
    state_log = LogVectorOutput(
        station.GetOutputPort(f"{scenario.arm_model}.state_estimated"),
        builder, log_period)
    command_log = LogVectorOutput(
        stack.trajectory_source.GetOutputPort("q_desired"), builder,
        log_period)
    return PickPlaceDiagram(diagram=builder.Build(), station=station,
                            stack=stack, trajectory=trajectory,
                            state_log=state_log, command_log=command_log)


def simulate_pick_place(scenario: Scenario, plan: PickPlacePlan,
                        meshcat=None, realtime_rate: float = 0.0,
                        tolerance: float = 0.01):
    """Runs the demo to the end of the trajectory and scores it.

    Returns (PickPlaceResult, PickPlaceDiagram, simulator).
    """
    built = build_pick_place(scenario, plan, meshcat)
    simulator = Simulator(built.diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    simulator.set_target_realtime_rate(realtime_rate)
    root_context = simulator.get_mutable_context()
    plant = station_plant(built.station)
    plant_context = plant.GetMyMutableContextFromRoot(root_context)
    block = plant.GetBodyByName(plan.block_model)
    plant.SetFreeBodyPose(plant_context, block, plan.X_WO_start)
    source = built.stack.trajectory_source
    source_context = source.GetMyContextFromRoot(root_context)
    if meshcat is not None:
        meshcat.StartRecording(set_visualizations_while_recording=False)
    wall_start = time.perf_counter()
    simulator.Initialize()
    lifted = 0.0
    end_time = built.trajectory.duration + 1.0
    # The moment the block should be highest: at the end of the lift.
    lift_time = float(built.trajectory.gripper.times[4])
    while root_context.get_time() < end_time:
        next_time = root_context.get_time() + 0.25
        if root_context.get_time() < lift_time < next_time:
            simulator.AdvanceTo(lift_time)
            lifted = (plant.EvalBodyPoseInWorld(plant_context, block)
                      .translation()[2] - plan.X_WO_start.translation()[2])
        simulator.AdvanceTo(min(next_time, end_time))
        tracking = source.GetOutputPort("tracking").Eval(source_context)
        if tracking.status in (MotionStatus.DONE, MotionStatus.FAILED):
            break
    # Let the released block come to rest.
    simulator.AdvanceTo(root_context.get_time() + 0.3)
    wall_seconds = time.perf_counter() - wall_start
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    tracking = source.GetOutputPort("tracking").Eval(source_context)
    # Ground truth, for the score only.
    X_WO_final = plant.EvalBodyPoseInWorld(plant_context, block)
    error = float(np.linalg.norm(X_WO_final.translation()
                                 - plan.X_WO_goal.translation()))
    result = PickPlaceResult(
        success=bool(tracking.status == MotionStatus.DONE
                     and error < tolerance),
        placement_error_m=error,
        sim_seconds=float(root_context.get_time()),
        wall_seconds=wall_seconds,
        motion_status=MotionStatus(tracking.status).name.lower(),
        motion_reason=tracking.reason,
        peak_command_error_m=float(tracking.peak_pose_error),
        lifted_height_m=float(lifted))
    return result, built, simulator


def run_pick_place(scenario: Scenario, plan: PickPlacePlan, meshcat=None,
                   realtime_rate: float = 0.0,
                   tolerance: float = 0.01) -> PickPlaceResult:
    """Runs the demo and returns its scored result."""
    result, _, _ = simulate_pick_place(scenario, plan, meshcat,
                                       realtime_rate, tolerance)
    return result


def main_pick_place(*, scenario_file: str = "scenarios.yaml",
                    scenario_name: str = "PickPlace",
                    scenario_text: str = "{}", seed: int = 0,
                    headless: bool = True, record: str | None = None):
    """The body of `novaplan demo pick-place`; returns the result dict."""
    scenario = load_scenario(filename=scenario_file,
                             scenario_name=scenario_name,
                             scenario_text=scenario_text)
    scenario.random_seed = seed
    for camera in scenario.cameras.values():
        camera.depth_noise.seed = seed
    meshcat = None
    if record or not headless:
        meshcat = Meshcat()
        if not headless:
            print(f"Meshcat is at {meshcat.web_url()}", flush=True)
    plan = seeded_plan(seed)
    result = run_pick_place(scenario, plan, meshcat,
                            realtime_rate=0.0 if headless else 1.0)
    if record:
        path = Path(record)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(meshcat.StaticHtml())
    return result
