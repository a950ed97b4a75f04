"""Tracks an end-effector pose trajectory with Drake's differential IK.

The algorithms (trajectory interpolation, the per-step IK, the checks) are
plain functions; `DifferentialIkTrajectorySource` is the LeafSystem around
them. It integrates its own commanded joint positions (as Drake's
DifferentialInverseKinematicsIntegrator does) and compares them with the
measured ones, so it stops and says why instead of drifting when a pose is
out of reach, a limit would be crossed or the arm stops following.
"""

import copy
import dataclasses as dc
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsParameters,
    DifferentialInverseKinematicsStatus,
    DoDifferentialInverseKinematics,
    InverseKinematics,
)
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.solvers import Solve
from pydrake.systems.framework import EventStatus, LeafSystem

from novaplan_drake.controllers import ArmControlModel
from novaplan_drake.types import MotionStatus, PoseTrajectory

# FR3 Cartesian limits (hardware.md section 2; Franka's docs and libfranka's
# rate_limiting.h agree).
FR3_MAX_TRANSLATIONAL_SPEED = 3.0  # m/s
FR3_MAX_ROTATIONAL_SPEED = 2.5  # rad/s


class StepCommand:
    """The values of a `step_command` port."""

    HOLD = 0
    EXECUTE = 1


@dc.dataclass
class DifferentialIkConfig:
    """Settings of the differential-IK trajectory source."""

    # The period of the IK loop, s.
    period: float = 0.005
    # The end-effector speed limits used inside the IK (at most the FR3's
    # Cartesian limits; lower keeps the tracking error small).
    max_translational_speed: float = 1.0
    max_rotational_speed: float = 2.0
    # The TCP turn rate no command exceeds, rad/s (ANGULAR_SPEED_CAP of it;
    # the QP's own limit above is not a hard bound): the command safety
    # filter's limit, which control_stack.ik_config_for sets (in both
    # stacks) from the scenario's `safety.max_tcp_rotational_speed`.
    max_command_rotational_speed: float = FR3_MAX_ROTATIONAL_SPEED
    # Fraction of the joint velocity limits the IK may use.
    joint_velocity_fraction: float = 0.8
    # N.B. No joint acceleration limit inside the IK: with one, stopping
    # (v = 0) is no longer always feasible and the QP fails when the path
    # turns. The trajectories are smooth (minimum jerk) instead.
    # Pull toward the nominal posture in the Jacobian's null space. The
    # nominal posture is the one the trajectory started from: the FR3 has
    # one redundant joint, and without a fixed posture to pull toward the
    # elbow drifts along the null space while the TCP holds still (video
    # noise). Near the shoulder singularity (joints 1 and 3 aligned, joint
    # 2 near zero) that drift grew until the joint velocity limits
    # capped the step and the command lagged a 0.2 m/s carry by 23 mm.
    joint_centering_gain: float = 1.0
    # Distance kept from the joint position limits, rad.
    joint_limit_margin: float = 0.02
    # The commanded pose may lag the desired one by at most this much
    # before the motion fails as unreachable (m, rad).
    max_pose_error: float = 0.01
    max_rotation_error: float = np.deg2rad(5.0)
    # For this many consecutive IK steps.
    max_error_steps: int = 20
    # The path's clock slows while the command lags: at `slow_down_error`
    # of the lag limits (a fraction of max_pose_error and of
    # max_rotation_error) it starts slowing, and at the limits it runs at
    # `min_time_scale` of real time, so a path that needs more joint speed
    # than the limits allow (near the shoulder singularity, joints 1 and 3
    # aligned) is followed more slowly instead of failing. A lag that
    # persists with the clock slowed is still unreachable. The clock slows
    # only while full IK reaches the path's pose `slow_down_lookahead`
    # seconds (of the path) ahead (each sample solved once): toward a pose
    # out of reach it would only creep on until the arm stood stretched out
    # and stuck, where even the back-off is stuck.
    slow_down_error: float = 0.3
    min_time_scale: float = 0.25
    # The path may fall at most this far behind real time, s, before the
    # motion fails as unreachable (the motion source's timeout allows
    # MotionSourceConfig.timeout_margin beyond the path's duration).
    max_time_behind: float = 3.0
    slow_down_lookahead: float = 0.25
    # The measured joints may lag the commanded ones by at most this (rad):
    # more means the arm is blocked (collision) or a controller failed.
    max_joint_following_error: float = 0.25
    # After the last pose, wait until the commanded pose has converged.
    settle_time: float = 0.3
    settle_tolerance: float = 1e-3
    # Check the trajectory's poses with full IK before moving (number of
    # evenly spaced samples, 0 to skip).
    reachability_samples: int = 5
    # The search by touch, in a trajectory's search_window (the descent
    # into a tight opening). A camera puts the opening 1-2 mm off (at 0.7
    # m a pixel is 1.6 mm); a peg 1.2 mm off a hole with 0.75 mm clearance
    # a side rested on its chamfer, the descent pressed it with 25 N and
    # tipped it 4 degrees in the fingers, the gripper opened on schedule
    # and the peg fell in tilted 12.5 degrees and wedged (assembly seed 1).
    # When the measured TCP stands `search_stall_m` above the command
    # there (world z: it rests on something), the path's clock stops (the
    # release waits), the command presses `search_press_m` below the
    # measured TCP and the measured TCP circles out on a spiral about
    # where it stalled (`search_pitch_m` more radius a turn, at
    # `search_speed` m/s) until it is `search_entry_m` below where it
    # stalled: in. The rest of the path keeps the command's offset. Past
    # `search_max_radius_m` the search gives up, and the path goes on
    # from the offset it had (a jump back to the path turned the TCP at
    # 5.8 rad/s, past the safety filter's limit, and threw the peg).
    # The spiral is the measured TCP's: pressed on a rim, the joint
    # impedance pushes the TCP sideways (1.6 mm off the command on
    # assembly seed 0, away from the hole, which the spiral about the
    # command then never reached), so the command adds an integral of
    # the measured TCP's lateral error (`search_lateral_gain` per second,
    # at most `search_max_lateral_correction_m`).
    # While it circles, the command also turns back and forth about the
    # vertical through the TCP (a full swing each `search_turn_period` s,
    # a quarter of `search_turn_rad` either way at first, all of it after
    # `search_turn_ramp_s`; the turn it went in at is kept too): no shift
    # mends a turn, and a 36 mm square peg with 0.75 mm a side goes in
    # only within 2.4 degrees of its hole's sides when centred (0.8 at
    # 0.5 mm off), where the fit brought it 2.6 degrees off and the peg
    # then turned 3 degrees in the fingers on the rim (assembly seed 2;
    # 4 degrees either way never reached it). Small turns first: a peg
    # nearly square to its hole goes in with little turning. 0 turns it
    # not at all.
    # In is a fall: the TCP goes `search_entry_m` down within
    # `search_entry_time_s` (a square peg fell 6 mm in 0.1 s into its
    # hole, assembly seed 2). Pressed on a rim, a held object can slide
    # up between the pads instead, and the TCP sinks slowly (a hexagonal
    # peg 16 mm over 3 s, 3 mm in about 0.3 s, and the sinking read as
    # in; the path let go and the peg fell over, assembly seed 4): a slow
    # sink moves where the search stalled down with it, and past
    # `search_max_slide_m` of it the motion fails (the object is no
    # longer where the grasp put it).
    # A quick drop of `search_catch_m` is the object caught in the
    # opening's mouth (its chamfer): the spiral and the turn stop there
    # and the press goes on for `search_catch_hold_s`, then the spiral
    # goes on from there. A hexagonal peg dropped 1.2 mm 1.3 mm off its
    # hole, turned 1 degree from its flats; the circling went on and
    # dragged the pads 4 mm across the caught peg, which tilted, slid 8
    # mm up between them fast enough to read as in, and fell over when
    # let go (assembly seed 1).
    search_enabled: bool = True
    search_stall_m: float = 0.0015
    search_press_m: float = 0.002
    search_pitch_m: float = 0.0005
    search_speed: float = 0.006
    search_max_radius_m: float = 0.003
    search_entry_m: float = 0.003
    search_turn_rad: float = math.radians(8.0)
    search_turn_period: float = 1.5
    search_turn_ramp_s: float = 3.0
    search_lateral_gain: float = 4.0
    search_max_lateral_correction_m: float = 0.004
    search_entry_time_s: float = 0.15
    search_max_slide_m: float = 0.006
    search_catch_m: float = 0.001
    search_catch_hold_s: float = 0.6

    def __post_init__(self):
        if not 0.0 < self.min_time_scale <= 1.0:
            raise ValueError(f"DifferentialIkConfig.min_time_scale must be "
                             f"in (0, 1], got {self.min_time_scale}")
        if not 0.0 <= self.slow_down_error < 1.0:
            raise ValueError(f"DifferentialIkConfig.slow_down_error must be "
                             f"in [0, 1), got {self.slow_down_error}")
        if not 0.0 < self.max_command_rotational_speed <= \
                FR3_MAX_ROTATIONAL_SPEED:
            raise ValueError(
                f"DifferentialIkConfig.max_command_rotational_speed must be "
                f"in (0, {FR3_MAX_ROTATIONAL_SPEED}] rad/s (the FR3's "
                f"limit), got {self.max_command_rotational_speed}")
        for name in ("max_time_behind", "slow_down_lookahead"):
            if getattr(self, name) < 0:
                raise ValueError(f"DifferentialIkConfig.{name} must be >= 0, "
                                 f"got {getattr(self, name)}")
        for name in ("search_stall_m", "search_press_m", "search_pitch_m",
                     "search_speed", "search_max_radius_m",
                     "search_entry_m", "search_turn_period",
                     "search_turn_ramp_s",
                     "search_lateral_gain",
                     "search_max_lateral_correction_m",
                     "search_entry_time_s", "search_max_slide_m",
                     "search_catch_m", "search_catch_hold_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DifferentialIkConfig.{name} must be > 0, "
                                 f"got {getattr(self, name)}")
        if not self.search_catch_m < self.search_entry_m:
            raise ValueError(f"DifferentialIkConfig.search_catch_m must be "
                             f"below search_entry_m "
                             f"({self.search_entry_m}), got "
                             f"{self.search_catch_m}")
        if not 0.0 <= self.search_turn_rad <= math.pi / 4:
            raise ValueError(f"DifferentialIkConfig.search_turn_rad must be "
                             f"in [0, pi/4], got {self.search_turn_rad}")


@dc.dataclass
class TrackingState:
    """The abstract state of the source."""

    status: MotionStatus = MotionStatus.IDLE
    reason: str = ""
    trajectory: PoseTrajectory = dc.field(
        default_factory=PoseTrajectory.empty)
    last_started_id: int = 0
    start_time: float = 0.0
    # Commanded joint positions/velocities at `sample_time`.
    q: np.ndarray = dc.field(default_factory=lambda: np.zeros(0))
    v: np.ndarray = dc.field(default_factory=lambda: np.zeros(0))
    v_previous: np.ndarray = dc.field(default_factory=lambda: np.zeros(0))
    sample_time: float = 0.0
    error_steps: int = 0
    gripper_opening: float = 0.085
    peak_pose_error: float = 0.0
    # The commanded posture when the trajectory started: the null space
    # pulls toward it (DifferentialIkConfig.joint_centering_gain).
    q_nominal: np.ndarray = dc.field(default_factory=lambda: np.zeros(0))
    # Path samples up to this index were found reachable by full IK (while
    # slowing: DifferentialIkConfig.slow_down_error); the first sample
    # found out of reach (-1: none yet).
    reachable_through: int = 0
    unreachable_index: int = -1
    # The path's own clock (seconds along the trajectory, at the last
    # step) and how far it has fallen behind real time: it runs slower
    # while the command lags (DifferentialIkConfig.slow_down_error).
    path_time: float = 0.0
    time_behind: float = 0.0
    # The search by touch (DifferentialIkConfig.search_*): "" before it,
    # then "searching", "entered" or "given up"; where it stalled (the
    # measured TCP's height and position, and the path's time), the
    # spiral's angle, the lateral correction of the command, the command's
    # offset from the path and its turn about the vertical (both kept
    # after the search), the measured TCP's offset from where it stalled,
    # the seconds the path's clock was held, and how far it then skipped
    # ahead (to where the path is as low as the TCP that went in); the
    # measured TCP's recent heights (the last search_entry_time_s) and
    # how far it sank slowly (a slide in the fingers); the seconds the
    # turn has swung (it holds while caught); when (in search seconds,
    # -1: not now) and where the object was last caught in the mouth, and
    # how often.
    search_phase: str = ""
    search_stall_z: float = 0.0
    search_stall_time: float = 0.0
    search_stall_xy: np.ndarray = dc.field(
        default_factory=lambda: np.zeros(2))
    search_angle: float = 0.0
    search_correction: np.ndarray = dc.field(
        default_factory=lambda: np.zeros(2))
    search_offset: np.ndarray = dc.field(default_factory=lambda: np.zeros(3))
    search_turn: float = 0.0
    search_moved: np.ndarray = dc.field(default_factory=lambda: np.zeros(2))
    search_seconds: float = 0.0
    search_skipped: float = 0.0
    search_recent_z: tuple = ()
    search_slid: float = 0.0
    search_turn_seconds: float = 0.0
    search_caught_at: float = -1.0
    search_caught_xy: np.ndarray = dc.field(
        default_factory=lambda: np.zeros(2))
    search_catches: int = 0


def path_clock(tracking: TrackingState, elapsed: float) -> float:
    """The path's time after `elapsed` seconds of execution: real time
    less what slowing has lost and the search by touch held, plus what the
    search skipped (exactly real time while none of them did)."""
    return (elapsed - tracking.time_behind - tracking.search_seconds
            + tracking.search_skipped)


def search_report(tracking: TrackingState) -> str:
    """What the search by touch did, for the motion's notes ('' if none
    was made)."""
    if not tracking.search_phase:
        return ""
    offset = 1000 * float(np.linalg.norm(tracking.search_moved))
    slid = (f"; the TCP sank {1000 * tracking.search_slid:.1f} mm slowly "
            f"(a slide in the fingers)" if tracking.search_slid > 0 else "")
    if tracking.search_catches:
        slid += (f"; caught in the mouth {tracking.search_catches} "
                 f"time{'s' if tracking.search_catches > 1 else ''}")
    if tracking.search_phase == "entered":
        return (f"the descent stalled at t={tracking.search_stall_time:.2f} "
                f"s; searched by touch {tracking.search_seconds:.1f} s and "
                f"went in {offset:.1f} mm and "
                f"{math.degrees(tracking.search_turn):.1f} deg from where it "
                f"stalled{slid}")
    return (f"the descent stalled at t={tracking.search_stall_time:.2f} "
            f"s; searched by touch {tracking.search_seconds:.1f} s out to "
            f"{offset:.1f} mm ({tracking.search_phase}){slid}")


def spiral_offset(angle: float, pitch: float) -> np.ndarray:
    """The search spiral's point (x, y, 0) at `angle` (rad): an
    Archimedean spiral whose radius grows `pitch` a turn."""
    radius = pitch * angle / (2.0 * math.pi)
    return np.array([radius * math.cos(angle), radius * math.sin(angle),
                     0.0])


def advance_spiral(angle: float, distance: float, pitch: float) -> float:
    """The spiral's angle after moving `distance` along it (near the
    centre, at least as fast as a circle of radius pitch / 2 pi)."""
    radius = max(pitch * angle / (2.0 * math.pi), pitch / (2.0 * math.pi))
    return angle + distance / radius


def search_turn(seconds: float, config: "DifferentialIkConfig") -> float:
    """The search's turn about the vertical (rad) after `seconds` of it: a
    sine of period `search_turn_period` whose amplitude grows from a
    quarter of `search_turn_rad` to all of it over `search_turn_ramp_s`."""
    amplitude = config.search_turn_rad * min(
        1.0, 0.25 + 0.75 * seconds / config.search_turn_ramp_s)
    return amplitude * math.sin(2.0 * math.pi * seconds
                                / config.search_turn_period)


def resume_time(trajectory: PoseTrajectory, start: float, end: float,
                height: float) -> float:
    """The first trajectory time in [start, end] whose TCP is at most
    `height` high (the descent goes on from where the TCP got to), else
    `end`."""
    for time, X_WE in zip(trajectory.times, trajectory.X_WE):
        if start <= time <= end and X_WE.translation()[2] <= height:
            return float(time)
    return float(end)


def commanded_state(tracking: "TrackingState", time: float, period: float):
    """(q, v, a) of the command at `time` between IK steps.

    Over one period after each step the commanded velocity ramps from the
    previous step's value to the new one (and the position follows it), so
    the controller sees a continuous velocity and a bounded acceleration
    instead of a staircase; its torque then changes smoothly (the FR3's
    torque-rate limit is 1000 N m/s). After the period it moves on at the
    new velocity.
    """
    dt = max(time - tracking.sample_time, 0.0)
    tau = min(dt, period)
    v_previous = (tracking.v_previous if tracking.v_previous.size
                  else tracking.v)
    acceleration = (tracking.v - v_previous) / period
    q = (tracking.q + v_previous * tau + 0.5 * acceleration * tau ** 2
         + tracking.v * (dt - tau))
    v = v_previous + acceleration * tau
    a = acceleration if dt < period else np.zeros_like(acceleration)
    return q, v, a


def interpolate_pose(trajectory: PoseTrajectory, time: float):
    """X_WE at `time` (clamped): linear in translation, slerp in rotation."""
    times = trajectory.times
    if time <= times[0]:
        return trajectory.X_WE[0]
    if time >= times[-1]:
        return trajectory.X_WE[-1]
    index = int(np.searchsorted(times, time, side="right")) - 1
    fraction = (time - times[index]) / (times[index + 1] - times[index])
    X_a, X_b = trajectory.X_WE[index], trajectory.X_WE[index + 1]
    p = (1 - fraction) * X_a.translation() + fraction * X_b.translation()
    quaternion = X_a.rotation().ToQuaternion().slerp(
        fraction, X_b.rotation().ToQuaternion())
    return RigidTransform(RotationMatrix(quaternion), p)


def pose_error(X_current: RigidTransform, X_desired: RigidTransform):
    """(translation error m, rotation error rad) between two poses."""
    translation = np.linalg.norm(X_desired.translation()
                                 - X_current.translation())
    R_error = X_current.rotation().inverse() @ X_desired.rotation()
    return float(translation), float(R_error.ToAngleAxis().angle())


def spatial_velocity_to(X_current: RigidTransform, X_desired: RigidTransform,
                        dt: float) -> np.ndarray:
    """V_WE = [w; v] (in W) that moves X_current to X_desired in `dt`."""
    angle_axis = (X_desired.rotation()
                  @ X_current.rotation().inverse()).ToAngleAxis()
    w = angle_axis.axis() * angle_axis.angle() / dt
    v = (X_desired.translation() - X_current.translation()) / dt
    return np.concatenate([w, v])


def time_scale(translation_lag: float, rotation_lag: float,
               config: "DifferentialIkConfig") -> float:
    """How fast the path's clock runs (1 = real time) for a commanded pose
    that lags the path's current pose by these amounts (m, rad).

    1 up to `slow_down_error` of the lag limits, then down linearly to
    `min_time_scale` at the limits (max_pose_error, max_rotation_error).
    """
    lag = max(translation_lag / config.max_pose_error,
              rotation_lag / config.max_rotation_error)
    start = config.slow_down_error
    if lag <= start:
        return 1.0
    fraction = min((lag - start) / max(1.0 - start, 1e-9), 1.0)
    return float(1.0 - fraction * (1.0 - config.min_time_scale))


def check_trajectory_speeds(trajectory: PoseTrajectory,
                            max_translational_speed: float,
                            max_rotational_speed: float) -> str:
    """An empty string if the trajectory stays within the speed limits,
    else the reason it does not (with the time and the speed)."""
    for i in range(len(trajectory.X_WE) - 1):
        dt = trajectory.times[i + 1] - trajectory.times[i]
        translation, rotation = pose_error(trajectory.X_WE[i],
                                           trajectory.X_WE[i + 1])
        if translation / dt > max_translational_speed + 1e-9:
            return (f"the trajectory moves at {translation / dt:.2f} m/s at "
                    f"t={trajectory.times[i]:.3f} s, above the Cartesian "
                    f"limit of {max_translational_speed:.2f} m/s")
        if rotation / dt > max_rotational_speed + 1e-9:
            return (f"the trajectory turns at {rotation / dt:.2f} rad/s at "
                    f"t={trajectory.times[i]:.3f} s, above the Cartesian "
                    f"limit of {max_rotational_speed:.2f} rad/s")
    return ""


# The fraction of DifferentialIkConfig.max_command_rotational_speed (the
# safety filter's TCP turn-rate limit) that a command never exceeds.
ANGULAR_SPEED_CAP = 0.95


def differential_ik_step(q, v_last, V_WE_desired, J_WE, parameters,
                         retry_scales=(0.9, 0.5)):
    """(DoDifferentialInverseKinematics' result, the scale of
    `V_WE_desired` it was solved for): where the QP reports no solution,
    it is solved again for the same spatial velocity scaled down by each
    of `retry_scales` in turn. Its solver fails on isolated inputs that
    are feasible (v = 0 always is, inside the position limits): on
    sorting seed 6 (2026-12-24) a carry's step had no solution at 1.0 of
    its velocity and one at 0.95 and at 1.05, and the motion failed."""
    result = DoDifferentialInverseKinematics(q, v_last, V_WE_desired, J_WE,
                                             parameters)
    if result.status != DifferentialInverseKinematicsStatus.kNoSolutionFound:
        return result, 1.0
    for scale in retry_scales:
        retry = DoDifferentialInverseKinematics(
            q, v_last, scale * np.asarray(V_WE_desired), J_WE, parameters)
        if retry.status == DifferentialInverseKinematicsStatus.kSolutionFound:
            return retry, float(scale)
    return result, 1.0


def solve_pose_ik(model: ArmControlModel, X_WE: RigidTransform,
                  q_guess: np.ndarray, position_tolerance: float = 1e-3,
                  rotation_tolerance: float = np.deg2rad(1.0)):
    """Full inverse kinematics for one TCP pose within the joint limits.

    Returns the joint positions, or None when the pose is out of reach.
    """
    ik = InverseKinematics(model.plant)
    frame = model.tcp_frame()
    p = X_WE.translation()
    ik.AddPositionConstraint(frame, np.zeros(3), model.plant.world_frame(),
                             p - position_tolerance, p + position_tolerance)
    ik.AddOrientationConstraint(frame, RotationMatrix(),
                                model.plant.world_frame(), X_WE.rotation(),
                                rotation_tolerance)
    program = ik.get_mutable_prog()
    q = ik.q()
    program.AddQuadraticErrorCost(np.eye(len(q_guess)), q_guess, q)
    program.SetInitialGuess(q, q_guess)
    result = Solve(program)
    if not result.is_success():
        return None
    return result.GetSolution(q)


class DifferentialIkTrajectorySource(LeafSystem):
    """Follows a PoseTrajectory of the TCP on an execute command.

    Input ports:
      - `trajectory` (abstract PoseTrajectory): the pose path X_WE(t), with
        times relative to the start of execution and a gripper schedule.
      - `step_command` (1-vector): StepCommand.EXECUTE starts a trajectory
        whose id differs from the last one started; HOLD does nothing.
      - `robot_state` (2n-vector): measured arm positions and velocities.
    Output ports:
      - `q_desired`, `v_desired`, `a_desired` (n-vectors).
      - `gripper_opening` (1-vector, metres between the pads).
      - `motion_status` (1-vector, a MotionStatus value).
      - `tracking` (abstract TrackingState) for logs and tests: the status,
        its reason, the peak pose error.
    """

    @property
    def config(self) -> DifferentialIkConfig:
        return self._config

    def __init__(self, model: ArmControlModel,
                 config: DifferentialIkConfig = DifferentialIkConfig(),
                 initial_gripper_opening: float = 0.085):
        super().__init__()
        self._model = model
        self._config = config
        self._plant = model.plant
        self._plant_context = self._plant.CreateDefaultContext()
        # (The measured posture's, for the search by touch.)
        self._measured_context = self._plant.CreateDefaultContext()
        self._frame = model.tcp_frame()
        num_joints = model.num_joints
        self._num_joints = num_joints
        lower, upper = model.position_limits()
        v_lower, v_upper = model.velocity_limits()
        parameters = DifferentialInverseKinematicsParameters(
            num_positions=num_joints, num_velocities=num_joints)
        parameters.set_time_step(config.period)
        margin = config.joint_limit_margin
        parameters.set_joint_position_limits((lower + margin,
                                              upper - margin))
        fraction = config.joint_velocity_fraction
        parameters.set_joint_velocity_limits((fraction * v_lower,
                                              fraction * v_upper))
        speed = min(config.max_translational_speed,
                    FR3_MAX_TRANSLATIONAL_SPEED)
        parameters.set_end_effector_translational_velocity_limits(
            [-speed] * 3, [speed] * 3)
        parameters.set_end_effector_angular_speed_limit(
            min(config.max_rotational_speed, FR3_MAX_ROTATIONAL_SPEED))
        parameters.set_joint_centering_gain(
            config.joint_centering_gain * np.eye(num_joints))
        self._parameters = parameters
        self._lower, self._upper = lower, upper

        self._trajectory = self.DeclareAbstractInputPort(
            "trajectory", AbstractValue.Make(PoseTrajectory.empty()))
        self._command = self.DeclareVectorInputPort("step_command", 1)
        self._robot_state = self.DeclareVectorInputPort("robot_state",
                                                        2 * num_joints)
        initial = TrackingState(gripper_opening=initial_gripper_opening)
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(initial))
        state_ticket = {self.abstract_state_ticket(self._state_index)}
        self.DeclareVectorOutputPort(
            "q_desired", num_joints, self._calc_q_desired,
            prerequisites_of_calc={self.time_ticket(),
                                   self._robot_state.ticket()} | state_ticket)
        self.DeclareVectorOutputPort(
            "v_desired", num_joints, self._calc_v_desired,
            prerequisites_of_calc={self.time_ticket()} | state_ticket)
        self.DeclareVectorOutputPort(
            "a_desired", num_joints, self._calc_a_desired,
            prerequisites_of_calc={self.time_ticket()} | state_ticket)
        self.DeclareVectorOutputPort("gripper_opening", 1,
                                     self._calc_gripper_opening,
                                     prerequisites_of_calc=state_ticket)
        self.DeclareVectorOutputPort("motion_status", 1, self._calc_status,
                                     prerequisites_of_calc=state_ticket)
        self.DeclareStateOutputPort("tracking", self._state_index)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0,
                                                    self._update)
        # The same handler on a forced trigger, for tests.
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)

    # ----- events -----

    def _initialize(self, context, state):
        new = copy.copy(self._tracking(context))
        q_measured = self._robot_state.Eval(context)[:self._num_joints]
        new.q = np.array(q_measured)
        new.v = np.zeros(self._num_joints)
        new.v_previous = np.zeros(self._num_joints)
        new.sample_time = context.get_time()
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    def _update(self, context, state):
        old = self._tracking(context)
        new = copy.copy(old)
        now = context.get_time()
        if new.q.size == 0:
            new.q = np.array(self._robot_state.Eval(context)[
                :self._num_joints])
            new.v = np.zeros(self._num_joints)
            new.v_previous = np.zeros(self._num_joints)
        # Advance the commanded position to now before deciding anything.
        new.q = self._commanded_position(new, now)
        new.sample_time = now
        new.v_previous = new.v
        new.v = np.zeros(self._num_joints)

        trajectory = self._trajectory.Eval(context)
        command = int(round(self._command.Eval(context)[0]))
        if (command == StepCommand.EXECUTE and trajectory.id != 0
                and trajectory.id != new.last_started_id
                and new.status != MotionStatus.RUNNING):
            self._start(new, trajectory, now)
        if new.status == MotionStatus.RUNNING:
            self._track(new, context, now)
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    def _start(self, new: TrackingState, trajectory: PoseTrajectory,
               now: float):
        new.last_started_id = trajectory.id
        new.trajectory = trajectory
        new.start_time = now
        new.error_steps = 0
        new.peak_pose_error = 0.0
        new.status = MotionStatus.RUNNING
        new.reason = ""
        new.q_nominal = np.array(new.q)
        new.path_time = 0.0
        new.time_behind = 0.0
        new.reachable_through = 0
        new.unreachable_index = -1
        # Each trajectory searches afresh: every search_* field as a new
        # state has it.
        fresh = TrackingState()
        for field in dc.fields(TrackingState):
            if field.name.startswith("search_"):
                setattr(new, field.name, getattr(fresh, field.name))
        if trajectory.times.size == 0:
            self._fail(new, f"trajectory {trajectory.id} has no poses")
            return
        reason = check_trajectory_speeds(
            trajectory, FR3_MAX_TRANSLATIONAL_SPEED, FR3_MAX_ROTATIONAL_SPEED)
        if reason:
            self._fail(new, f"trajectory {trajectory.id} refused: {reason}")
            return
        samples = self._config.reachability_samples
        if samples > 0:
            indices = np.unique(np.linspace(
                0, trajectory.times.size - 1, samples).round().astype(int))
            q_guess = new.q
            for index in indices:
                X_WE = trajectory.X_WE[index]
                q_solution = solve_pose_ik(self._model, X_WE, q_guess)
                if q_solution is None:
                    p = np.round(X_WE.translation(), 3).tolist()
                    self._fail(new, (
                        f"trajectory {trajectory.id} refused: unreachable "
                        f"pose at t={trajectory.times[index]:.3f} s "
                        f"(TCP position {p} m in the world)"))
                    return
                q_guess = q_solution

    def _reachable_ahead(self, new: TrackingState) -> bool:
        """Whether full IK reaches the path's first sample at least
        `slow_down_lookahead` after `path_time` (each sample solved at most
        once per trajectory)."""
        times = new.trajectory.times
        index = min(int(np.searchsorted(
            times, new.path_time + self._config.slow_down_lookahead,
            side="left")), times.size - 1)
        if 0 <= new.unreachable_index <= index:
            return False
        if index <= new.reachable_through:
            return True
        if solve_pose_ik(self._model, new.trajectory.X_WE[index],
                         new.q) is None:
            new.unreachable_index = index
            return False
        new.reachable_through = index
        return True

    def _fail(self, new: TrackingState, reason: str):
        new.status = MotionStatus.FAILED
        new.reason = reason
        new.v = np.zeros(self._num_joints)

    def _track(self, new: TrackingState, context, now: float):
        config = self._config
        trajectory = new.trajectory
        elapsed = now - new.start_time
        q_measured = self._robot_state.Eval(context)[:self._num_joints]
        following = np.abs(q_measured - new.q)
        if np.max(following) > config.max_joint_following_error:
            joint = self._model.joint_names()[int(np.argmax(following))]
            self._fail(new, (
                f"the arm does not follow the command: {joint} is "
                f"{np.max(following):.3f} rad away (blocked or collision?)"))
            return

        plant, plant_context = self._plant, self._plant_context
        plant.SetPositions(plant_context, new.q)
        X_WE_now = plant.CalcRelativeTransform(
            plant_context, plant.world_frame(), self._frame)
        # (The search may hold or skip the clock: read it again after.)
        X_WE_search = self._search_target(new, q_measured, X_WE_now,
                                          path_clock(new, elapsed))
        if new.status == MotionStatus.FAILED:
            return
        path_time = path_clock(new, elapsed)
        new.path_time = path_time
        scale = 1.0
        if X_WE_search is None:
            scale = time_scale(*pose_error(
                X_WE_now, self._path_pose(new, path_time)), config)
        # Past the path's end the settle time is the wait, not slowing.
        if scale < 1.0 and (path_time > trajectory.duration
                            or not self._reachable_ahead(new)):
            scale = 1.0
        new.gripper_opening = (trajectory.gripper.opening_at(path_time)
                               if trajectory.gripper is not None
                               else new.gripper_opening)
        if new.time_behind > config.max_time_behind:
            self._fail(new, (
                f"unreachable path at t={path_time:.3f} s of trajectory "
                f"{trajectory.id}: slowed to follow it, the command fell "
                f"{new.time_behind:.1f} s behind its schedule"))
            return
        X_WE_next = (X_WE_search if X_WE_search is not None
                     else self._path_pose(new, path_time
                                          + scale * config.period))
        new.time_behind += (1.0 - scale) * config.period
        translation_error, rotation_error = pose_error(X_WE_now, X_WE_next)
        new.peak_pose_error = max(new.peak_pose_error, translation_error)

        if path_time > trajectory.duration:
            if (translation_error < config.settle_tolerance
                    and rotation_error < 10 * config.settle_tolerance):
                new.status = MotionStatus.DONE
                new.reason = (f"trajectory {trajectory.id} done in "
                              f"{elapsed:.2f} s")
                return
            if path_time > trajectory.duration + config.settle_time:
                self._fail(new, (
                    f"trajectory {trajectory.id}: the final pose was not "
                    f"reached ({translation_error * 1000:.1f} mm, "
                    f"{np.rad2deg(rotation_error):.1f} deg away after the "
                    f"settle time)"))
                return

        J_WE = plant.CalcJacobianSpatialVelocity(
            plant_context, JacobianWrtVariable.kV, self._frame, np.zeros(3),
            plant.world_frame(), plant.world_frame())
        V_WE_desired = spatial_velocity_to(X_WE_now, X_WE_next, config.period)
        self._parameters.set_nominal_joint_position(
            new.q_nominal if new.q_nominal.size else new.q)
        # The position limits (less the margin) widened to the command
        # where it already lies beyond them (a start inside the margin,
        # or a step's overshoot): no velocity within the limits brings
        # such a joint back inside in one step, and the QP has no
        # solution at all (kNoSolutionFound), where the widened bound
        # lets it go no further out.
        margin = config.joint_limit_margin
        self._parameters.set_joint_position_limits((
            np.minimum(self._lower + margin, new.q),
            np.maximum(self._upper - margin, new.q)))
        result, _ = differential_ik_step(
            new.q, new.v_previous, V_WE_desired, J_WE, self._parameters)
        if result.status != DifferentialInverseKinematicsStatus.kSolutionFound:
            # kStuck: no joint velocity moves the TCP toward the path at
            # all (the edge of the reach, a joint limit, a singularity).
            self._fail(new, (
                f"differential IK found no solution at t={path_time:.3f} s of "
                f"trajectory {trajectory.id} ({result.status})"))
            return
        new.v = np.array(result.joint_velocities).reshape(-1)
        # The QP's angular speed limit is not a hard bound (a fast turn
        # with a translation came out at 3.6 rad/s for a 2 rad/s limit;
        # 2.56 on assembly seed 7, above the safety filter's 2.5, which
        # then held the arm): a command that would turn the TCP faster
        # than ANGULAR_SPEED_CAP of the filter's limit is scaled down along
        # the same joint direction. (Capped at the QP's own 2 rad/s, the
        # pours of plant watering slowed and seeds 0 and 1 failed.)
        angular_speed = float(np.linalg.norm(J_WE[:3] @ new.v))
        angular_limit = (ANGULAR_SPEED_CAP
                         * config.max_command_rotational_speed)
        if angular_speed > angular_limit:
            new.v = new.v * (angular_limit / angular_speed)
        q_next = new.q + 0.5 * (new.v_previous + new.v) * config.period
        plant.SetPositions(plant_context, q_next)
        X_WE_reached = plant.CalcRelativeTransform(
            plant_context, plant.world_frame(), self._frame)
        translation_error, rotation_error = pose_error(X_WE_reached,
                                                       X_WE_next)
        if (translation_error > config.max_pose_error
                or rotation_error > config.max_rotation_error):
            new.error_steps += 1
        else:
            new.error_steps = 0
        if new.error_steps > config.max_error_steps:
            near_limit = (np.minimum(q_next - self._lower,
                                     self._upper - q_next)
                          < 2 * config.joint_limit_margin)
            detail = ""
            if np.any(near_limit):
                names = [self._model.joint_names()[i]
                         for i in np.flatnonzero(near_limit)]
                detail = f"; at the position limit of {', '.join(names)}"
            self._fail(new, (
                f"unreachable pose at t={path_time:.3f} s of trajectory "
                f"{trajectory.id}: the TCP lags the path by "
                f"{translation_error * 1000:.1f} mm and "
                f"{np.rad2deg(rotation_error):.1f} deg{detail}"))

    def _path_pose(self, new: TrackingState, path_time: float):
        """The trajectory's pose at `path_time`, moved by the offset and
        turned by the turn a search by touch ended with."""
        X_WE = interpolate_pose(new.trajectory, path_time)
        if new.search_phase not in ("entered", "given up"):
            return X_WE
        return RigidTransform(
            RotationMatrix.MakeZRotation(new.search_turn) @ X_WE.rotation(),
            X_WE.translation() + new.search_offset)

    def _search_target(self, new: TrackingState, q_measured, X_WE_now,
                       path_time: float):
        """The command's next pose while the search by touch runs, else
        None (DifferentialIkConfig.search_*). Starts, advances and ends the
        search in `new`."""
        config = self._config
        window = new.trajectory.search_window
        if (not config.search_enabled or window is None
                or new.search_phase in ("entered", "given up")):
            return None
        if not new.search_phase and not window[0] <= path_time <= window[1]:
            return None
        plant, context = self._plant, self._measured_context
        plant.SetPositions(context, q_measured)
        p_measured = plant.CalcRelativeTransform(
            context, plant.world_frame(), self._frame).translation()
        z_measured = float(p_measured[2])
        if not new.search_phase:
            if z_measured - X_WE_now.translation()[2] < config.search_stall_m:
                return None
            new.search_phase = "searching"
            new.search_stall_z = z_measured
            new.search_stall_time = path_time
            new.search_stall_xy = np.array(p_measured[:2])
            new.search_angle = 0.0
            # The command's lead over the measured TCP, so that the first
            # command is where the last one was.
            new.search_correction = (X_WE_now.translation()[:2]
                                     - p_measured[:2])
        new.search_moved = p_measured[:2] - new.search_stall_xy
        # The heights over the last search_entry_time_s, this one last.
        keep = max(1, int(round(config.search_entry_time_s
                                / config.period)))
        new.search_recent_z = (new.search_recent_z + (z_measured,))[
            -(keep + 1):]
        fell = max(new.search_recent_z) - z_measured
        self._fall_or_slide(new, z_measured, fell, window[1])
        if (new.search_phase == "entered"
                or new.status == MotionStatus.FAILED):
            return None
        caught = self._caught_in_the_mouth(new, z_measured, fell,
                                           p_measured[:2])
        spiral = spiral_offset(new.search_angle, config.search_pitch_m)[:2]
        if float(np.linalg.norm(spiral)) > config.search_max_radius_m:
            new.search_phase = "given up"
            return None
        # Where the measured TCP should be, and the integral of how far it
        # is from there (the command leads it by that much).
        target = (new.search_caught_xy if caught
                  else new.search_stall_xy + spiral)
        correction = new.search_correction + (
            config.search_lateral_gain * config.period
            * (target - p_measured[:2]))
        norm = float(np.linalg.norm(correction))
        limit = config.search_max_lateral_correction_m
        new.search_correction = (correction if norm <= limit
                                 else correction * (limit / norm))
        new.search_seconds += config.period
        if not caught:
            new.search_angle = advance_spiral(
                new.search_angle, config.search_speed * config.period,
                config.search_pitch_m)
            new.search_turn_seconds += config.period
            new.search_turn = search_turn(new.search_turn_seconds, config)
        X_stall = interpolate_pose(new.trajectory, new.search_stall_time)
        p = np.array(X_stall.translation())
        p[:2] = (new.search_caught_xy if caught else new.search_stall_xy
                 + spiral_offset(new.search_angle, config.search_pitch_m)[:2]
                 ) + new.search_correction
        new.search_offset = np.append(p[:2] - X_stall.translation()[:2],
                                      0.0)
        p[2] = min(z_measured, new.search_stall_z) - config.search_press_m
        # Turned about the vertical through the TCP (the held object's
        # axis, near enough), not about the world's origin.
        return RigidTransform(RotationMatrix.MakeZRotation(
            new.search_turn) @ X_stall.rotation(), p)

    def _fall_or_slide(self, new: TrackingState, z_measured: float,
                       fell: float, window_end: float):
        """Past search_entry_m below where it stalled, the TCP that fell
        that far within search_entry_time_s is in (the path goes on from
        where it is as low as the TCP, the search's offset kept); one that
        sank slowly is the object sliding in the fingers: where it stalled
        moves down with the TCP, and past search_max_slide_m the motion
        fails."""
        config = self._config
        if z_measured >= new.search_stall_z - config.search_entry_m:
            return
        if fell >= config.search_entry_m:
            new.search_phase = "entered"
            resume = resume_time(new.trajectory, new.search_stall_time,
                                 window_end, z_measured)
            new.search_skipped = resume - new.search_stall_time
        elif fell < 0.5 * config.search_entry_m:
            new.search_slid += new.search_stall_z - z_measured
            new.search_stall_z = z_measured
            if new.search_slid > config.search_max_slide_m:
                self._fail(new, (
                    f"the held object slid in the fingers, pressed on the "
                    f"opening's rim (a fall in goes "
                    f"{1000 * config.search_entry_m:.0f} mm in "
                    f"{config.search_entry_time_s:.2f} s): "
                    f"{search_report(new)}"))

    def _caught_in_the_mouth(self, new: TrackingState, z_measured: float,
                             fell: float, xy_measured) -> bool:
        """Whether the search holds still, pressing, where the object was
        caught in the opening's mouth (DifferentialIkConfig.search_catch_m,
        search_catch_hold_s). A hold that ends without the fall in makes
        the catch's height the stall's, so that only a further drop
        catches again."""
        config = self._config
        if new.search_caught_at >= 0.0:
            if (new.search_seconds - new.search_caught_at
                    < config.search_catch_hold_s):
                return True
            new.search_caught_at = -1.0
            new.search_stall_z = min(new.search_stall_z, z_measured)
            return False
        if (z_measured < new.search_stall_z - config.search_catch_m
                and fell >= config.search_catch_m):
            new.search_caught_at = new.search_seconds
            new.search_caught_xy = np.array(xy_measured)
            new.search_catches += 1
            return True
        return False

    # ----- outputs -----

    def _tracking(self, context) -> TrackingState:
        return context.get_abstract_state(self._state_index).get_value()

    def _commanded_position(self, tracking: TrackingState, time: float):
        return commanded_state(tracking, time, self._config.period)[0]

    def _calc_q_desired(self, context, output):
        tracking = self._tracking(context)
        if tracking.q.size == 0:
            output.SetFromVector(self._robot_state.Eval(context)[
                :self._num_joints])
            return
        output.SetFromVector(self._commanded_position(tracking,
                                                      context.get_time()))

    def _calc_v_desired(self, context, output):
        tracking = self._tracking(context)
        if tracking.v.size == 0:
            output.SetFromVector(np.zeros(self._num_joints))
            return
        output.SetFromVector(commanded_state(
            tracking, context.get_time(), self._config.period)[1])

    def _calc_a_desired(self, context, output):
        tracking = self._tracking(context)
        if tracking.v.size == 0:
            output.SetFromVector(np.zeros(self._num_joints))
            return
        output.SetFromVector(commanded_state(
            tracking, context.get_time(), self._config.period)[2])

    def _calc_gripper_opening(self, context, output):
        output.SetAtIndex(0, self._tracking(context).gripper_opening)

    def _calc_status(self, context, output):
        output.SetAtIndex(0, float(int(self._tracking(context).status)))
