"""The motion source: collision-free transit, then tracking of X_WE(t).

On an execute command with a new valid GroundedMotion, `MotionSource`
  1. transit: plans a collision-free joint-space path from the measured
     configuration to an approach configuration (the first pose backed off
     along the tool axis), with the gripper at the schedule's first
     opening: OMPL RRTConnect against its own collision model, shortcut and
     timed within the FR3's joint limits (planning/transit.py);
  2. approach: moves the TCP straight to the first pose X_WE[0];
  3. track: follows the grounded X_WE(t) and the gripper schedule;
  4. retreat: lifts the TCP along world z, then holds;
  5. return (only with `return_configuration`): a collision-free transit
     back to that configuration (the ready pose), so that the arm is out of
     the camera's view for the next observation (it would park over an
     opened drawer and hide what lies in it).
A motion that fails once the arm has moved (approach, track, retreat) is,
with `return_configuration`, followed by a back-off (release, then the TCP
straight back along its z axis) and the return before the failure is
reported, for the same reason: the next observation must see what the
motion failed on, not the arm in front of it.
Steps 2-4 run Drake's differential IK through a DifferentialIkTrajectorySource
that this system drives as a component (its own context, its forced update),
so the per-step IK, its limits and its failure detection are that system's.

Honesty (shared/DESIGN.md section 5): the source reads its input ports only.
Its collision model is a separate plant parsed from the scenario's model
files; it knows the static scene and the obstacle boxes it is given, never
the simulator's state.

Planning happens inside the update event: simulated time stands still while
it deliberates, as the real arm holds its pose meanwhile.
"""

import copy
import dataclasses as dc
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import EventStatus, LeafSystem

from novaplan_drake.controllers import ArmControlModel
from novaplan_drake.diff_ik_source import (
    FR3_MAX_ROTATIONAL_SPEED,
    FR3_MAX_TRANSLATIONAL_SPEED,
    DifferentialIkConfig,
    DifferentialIkTrajectorySource,
    StepCommand,
    TrackingState,
    check_trajectory_speeds,
    commanded_state,
    pose_error,
    search_report,
    solve_pose_ik,
)
from novaplan_drake.planning.transit import (
    FailureKind,
    TransitCollisionModel,
    TransitConfig,
    TransitPlan,
    minimum_jerk_scaling,
    plan_transit_to_configuration,
    solve_collision_free_ik,
)
from novaplan_drake.types import (
    GripperSchedule,
    GroundedMotion,
    MotionStatus,
    PoseTrajectory,
)


class MotionPhase:
    """The phases of one motion, as reported."""

    IDLE = "idle"
    # Checking and planning a new motion (inside one update event): a
    # failure here means nothing moved.
    PLANNING = "planning"
    TRANSIT = "transit"
    APPROACH = "approach"
    TRACK = "track"
    RETREAT = "retreat"
    # After a failure: release and back straight off, before the return.
    BACKOFF = "backoff"
    RETURN = "return"
    DONE = "done"
    FAILED = "failed"


@dc.dataclass
class MotionSourceConfig:
    """Settings of the motion source."""

    # The transit planner (seed, time budget, clearance, joint limits).
    transit: TransitConfig = dc.field(default_factory=TransitConfig)
    # The differential IK of the approach, track and retreat phases; its
    # period is the source's update period.
    ik: DifferentialIkConfig = dc.field(default_factory=DifferentialIkConfig)
    # The transit ends this far from the first pose, backed off along the
    # TCP's z axis, and the approach moves in straight (0 goes directly):
    # a joint-space path that ends at a grasp could sweep the fingers
    # through the very object they are to grasp, which the collision model
    # does not know.
    approach_distance: float = 0.08  # m
    # Peak TCP speed of the approach and the retreat, m/s.
    approach_speed: float = 0.15
    # The retreat lifts the TCP this far along world z (0 skips it), m.
    retreat_height: float = 0.10
    # Shortest duration of the approach and the retreat, s.
    min_straight_move_duration: float = 0.5
    # The arm must be within this of the transit goal before the approach
    # starts (rad, any joint), and may take this long after the
    # trajectory's end to get there (s).
    transit_goal_tolerance: float = 0.02
    transit_settle_time: float = 1.0
    # Check each commanded configuration of the approach, track and
    # retreat against the static scene, allowing this much penetration (m):
    # grasps and placements bring the fingers within millimetres of the
    # table by design.
    check_tracking_collisions: bool = True
    tracking_collision_tolerance: float = 0.005
    # Poses of the grounded path checked with full IK (and for collisions)
    # before anything moves (0 checks only the first pose).
    reachability_samples: int = 5
    # A phase that runs this long past its planned duration has failed, s.
    timeout_margin: float = 5.0
    # After the retreat, transit back to these joint positions (rad; empty:
    # stay where the retreat ended). A return that cannot be planned ends
    # the motion where it is, with a note: the step itself is done.
    return_configuration: list[float] = dc.field(default_factory=list)
    # With `return_configuration`, a motion that fails after the arm has
    # moved (approach, track, retreat) is not reported where it stopped:
    # the source opens the gripper to the motion's widest opening, waits
    # `release_time`, backs the TCP off this far along its z axis (out of
    # the grasp, up from a peg, away from a drawer handle) and returns to
    # the ready pose; then it reports the failure, with what it did in the
    # notes. 0 reports the failure where the arm stopped. A held object is
    # let go where the motion failed, in view, rather than carried to the
    # ready pose, where the next motion's open gripper would drop it
    # unseen.
    failure_backoff_distance: float = 0.06  # m
    release_time: float = 0.8  # s (the 2F-85 opens fully in ~0.6 s)
    # A retreat that stops (out of reach, stuck, a collision ahead) ends
    # the motion done, with the stop in its notes: the track, whose work
    # the step is, finished. False reports it as the motion's failure.
    retreat_failure_ends_done: bool = True


@dc.dataclass(frozen=True)
class MotionReport:
    """What the source did with the latest motion, for the planner and logs.

    `timings` are wall seconds of deliberation (ik, reachability, planning,
    shortcut, parameterization, validation, total); `phase_durations` are
    simulated seconds per executed phase.
    """

    motion_id: int = 0
    status: MotionStatus = MotionStatus.IDLE
    phase: str = MotionPhase.IDLE
    reason: str = ""
    failure_kind: str = ""
    failed_phase: str = ""
    timings: dict = dc.field(default_factory=dict)
    phase_durations: dict = dc.field(default_factory=dict)
    transit: TransitPlan | None = None
    notes: tuple = ()

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


@dc.dataclass
class MotionSourceState:
    """The abstract state of the source.

    Treated as immutable in its parts: an event copies the top level and
    replaces fields, never mutates them in place, so the copy Drake makes
    at each event can be shallow.
    """

    status: MotionStatus = MotionStatus.IDLE
    phase: str = MotionPhase.IDLE
    reason: str = ""
    failure_kind: str = ""
    failed_phase: str = ""
    motion_id: int = 0
    last_started_id: int = 0
    phase_start_time: float = 0.0
    # The transit's plan (its trajectory is the command during transit).
    transit: TransitPlan | None = None
    # The pose path of the current differential-IK phase, and the planned
    # grounded path, approach and retreat.
    phase_trajectory: PoseTrajectory = dc.field(
        default_factory=PoseTrajectory.empty)
    track: PoseTrajectory = dc.field(default_factory=PoseTrajectory.empty)
    approach: PoseTrajectory | None = None
    # The differential-IK component's state: outside the transit, its q and
    # v are the command (and the held posture when idle, done or failed).
    tracking: TrackingState = dc.field(default_factory=TrackingState)
    gripper_opening: float = 0.085
    timings: dict = dc.field(default_factory=dict)
    phase_durations: dict = dc.field(default_factory=dict)
    notes: tuple = ()
    # Backing off and returning after a failure (status RUNNING, and
    # reason, failure_kind and failed_phase already the failure's, which
    # is reported when the return ends or stops).
    after_failure: bool = False
    # The body pairs in contact at the back-off's first check (None before
    # it): the back-off may leave them, not make new ones.
    backoff_contacts: tuple | None = None

    def __deepcopy__(self, memo):
        return copy.copy(self)


def straight_pose_trajectory(X_WA: RigidTransform, X_WB: RigidTransform,
                             duration: float, trajectory_id: int,
                             gripper_opening: float,
                             sample_period: float = 0.02) -> PoseTrajectory:
    """X_WA to X_WB with minimum-jerk timing and a constant opening."""
    steps = max(int(np.ceil(duration / sample_period)), 1)
    fractions = np.arange(steps + 1) / steps
    q_a = X_WA.rotation().ToQuaternion()
    q_b = X_WB.rotation().ToQuaternion()
    poses = []
    for s in minimum_jerk_scaling(fractions)[0]:
        p = (1 - s) * X_WA.translation() + s * X_WB.translation()
        poses.append(RigidTransform(
            RotationMatrix(q_a.slerp(float(s), q_b)), p))
    return PoseTrajectory(
        id=trajectory_id, times=duration * fractions, X_WE=tuple(poses),
        gripper=GripperSchedule(np.zeros(1), np.array([gripper_opening])))


def grounded_pose_trajectory(motion: GroundedMotion) -> PoseTrajectory:
    """The motion as a PoseTrajectory, times (and schedule) from zero.

    Raises ValueError naming the problem for a malformed motion.
    """
    if not motion.valid:
        raise ValueError(f"grounded motion {motion.id} was rejected: "
                         f"{motion.rejection_reason}")
    if len(motion.X_WE) == 0:
        raise ValueError(f"grounded motion {motion.id} has no poses")
    times = np.asarray(motion.times, dtype=float)
    start = float(times[0])
    gripper = motion.gripper
    if gripper is not None and start != 0.0:
        gripper = GripperSchedule(np.asarray(gripper.times) - start,
                                  np.asarray(gripper.openings))
    window = motion.quality.get("insertion_search_window_s")
    if window is not None:
        window = (float(window[0]) - start, float(window[1]) - start)
    return PoseTrajectory(id=motion.id, times=times - start,
                          X_WE=tuple(motion.X_WE), gripper=gripper,
                          search_window=window)


def _classify_tracking_failure(reason: str) -> str:
    """The FailureKind of a DifferentialIkTrajectorySource failure."""
    if "does not follow" in reason:
        return FailureKind.COLLISION
    if "position limit" in reason:
        return FailureKind.JOINT_LIMIT
    if "Cartesian limit" in reason:
        return FailureKind.LIMIT
    if ("unreachable" in reason
            or "differential IK found no solution" in reason):
        return FailureKind.IK
    if "not reached" in reason:
        return FailureKind.TIMEOUT
    return FailureKind.TRACKING


def _kind_of(reason: str) -> str:
    for kind in (FailureKind.IK, FailureKind.PLANNING,
                 FailureKind.COLLISION, FailureKind.JOINT_LIMIT,
                 FailureKind.TIMEOUT, FailureKind.REJECTED,
                 FailureKind.LIMIT):
        if reason.startswith(kind):
            return kind
    return FailureKind.TRACKING


class MotionSource(LeafSystem):
    """Executes GroundedMotions: transit, approach, track, retreat.

    Input ports:
      - `grounded_motion` (abstract GroundedMotion): a motion whose id
        differs from the last one started is started on EXECUTE; a rejected
        one fails with its rejection reason and never moves the arm.
      - `step_command` (1-vector): StepCommand.EXECUTE or HOLD (HOLD starts
        nothing; a running motion runs on).
      - `robot_state` (2n-vector): measured arm positions and velocities.
    Output ports (the DifferentialIkTrajectorySource's names, so it can
    replace that source in front of the JointImpedanceController):
      - `q_desired`, `v_desired`, `a_desired` (n-vectors).
      - `gripper_opening` (1-vector, metres between the pads).
      - `motion_status` (1-vector, a MotionStatus value).
      - `motion_report` (abstract MotionReport): status, reason, failure
        kind, phase, timings, the transit plan.
    """

    def __init__(self, model: ArmControlModel,
                 collision_model: TransitCollisionModel,
                 config: MotionSourceConfig = MotionSourceConfig(),
                 initial_gripper_opening: float = 0.085):
        super().__init__()
        self._model = model
        self._collision_model = collision_model
        self._config = config
        self._period = config.ik.period
        self._num_joints = model.num_joints
        if config.return_configuration and len(
                config.return_configuration) != self._num_joints:
            raise ValueError(
                f"MotionSourceConfig.return_configuration must have "
                f"{self._num_joints} joint positions, got "
                f"{len(config.return_configuration)}")
        for name in ("failure_backoff_distance", "release_time"):
            value = getattr(config, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"MotionSourceConfig.{name} must be finite "
                                 f"and non-negative, got {value}")
        self._plant = model.plant
        self._plant_context = self._plant.CreateDefaultContext()
        self._check_models_agree(model, collision_model)

        # The differential-IK component. The reachability check runs here
        # before the transit (so nothing moves for an unreachable motion),
        # not again at each phase's start.
        self._tracker = DifferentialIkTrajectorySource(
            model, dc.replace(config.ik, reachability_samples=0),
            initial_gripper_opening=initial_gripper_opening)
        self._tracker_context = self._tracker.CreateDefaultContext()
        self._tracker_scratch = self._tracker_context.Clone()
        self._tracker_trajectory = None

        self._grounded_motion = self.DeclareAbstractInputPort(
            "grounded_motion", AbstractValue.Make(GroundedMotion.empty()))
        self._command = self.DeclareVectorInputPort("step_command", 1)
        self._robot_state = self.DeclareVectorInputPort(
            "robot_state", 2 * self._num_joints)
        initial = MotionSourceState(
            gripper_opening=initial_gripper_opening,
            tracking=TrackingState(gripper_opening=initial_gripper_opening))
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(initial))
        state_ticket = {self.abstract_state_ticket(self._state_index)}
        timed = {self.time_ticket()} | state_ticket
        self.DeclareVectorOutputPort(
            "q_desired", self._num_joints, self._calc_q_desired,
            prerequisites_of_calc=timed | {self._robot_state.ticket()})
        self.DeclareVectorOutputPort("v_desired", self._num_joints,
                                     self._calc_v_desired,
                                     prerequisites_of_calc=timed)
        self.DeclareVectorOutputPort("a_desired", self._num_joints,
                                     self._calc_a_desired,
                                     prerequisites_of_calc=timed)
        self.DeclareVectorOutputPort("gripper_opening", 1,
                                     self._calc_gripper_opening,
                                     prerequisites_of_calc=state_ticket)
        self.DeclareVectorOutputPort("motion_status", 1, self._calc_status,
                                     prerequisites_of_calc=state_ticket)
        self.DeclareAbstractOutputPort(
            "motion_report", lambda: AbstractValue.Make(MotionReport()),
            self._calc_report, prerequisites_of_calc=state_ticket)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0,
                                                    self._update)
        # The same handler on a forced trigger, for tests.
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)

    @staticmethod
    def _check_models_agree(model, collision_model):
        # The IK model and the collision model come from the same files;
        # a TCP that differs between them would plan for the wrong pose.
        q = np.clip(np.zeros(model.num_joints), *model.position_limits())
        plant = model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, q)
        X_WE_ik = model.tcp_frame().CalcPoseInWorld(context)
        X_WE_collision = collision_model.tcp_pose(q)
        translation, rotation = pose_error(X_WE_ik, X_WE_collision)
        if translation > 1e-3 or rotation > 1e-2:
            raise ValueError(
                f"MotionSource: the arm model's TCP and the collision "
                f"model's TCP disagree by {translation * 1000:.1f} mm and "
                f"{np.rad2deg(rotation):.1f} deg; build both from the same "
                f"scenario")

    @property
    def collision_model(self) -> TransitCollisionModel:
        return self._collision_model

    @property
    def config(self) -> MotionSourceConfig:
        return self._config

    # ----- events -----

    def _state(self, context) -> MotionSourceState:
        return context.get_abstract_state(self._state_index).get_value()

    def _initialize(self, context, state):
        new = copy.copy(self._state(context))
        q_measured = np.array(
            self._robot_state.Eval(context)[:self._num_joints])
        new.tracking = dc.replace(
            new.tracking, q=q_measured, v=np.zeros(self._num_joints),
            v_previous=np.zeros(self._num_joints),
            sample_time=context.get_time())
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    def _update(self, context, state):
        new = copy.copy(self._state(context))
        now = context.get_time()
        robot_state = np.array(self._robot_state.Eval(context))
        q_measured = robot_state[:self._num_joints]
        if new.tracking.q.size == 0:
            new.tracking = dc.replace(
                new.tracking, q=q_measured.copy(),
                v=np.zeros(self._num_joints),
                v_previous=np.zeros(self._num_joints), sample_time=now)
        motion = self._grounded_motion.Eval(context)
        command = int(round(self._command.Eval(context)[0]))
        if (command == StepCommand.EXECUTE and motion.id != 0
                and motion.id != new.last_started_id
                and new.status != MotionStatus.RUNNING):
            # From the command the controller holds, not from where the arm
            # sags to under it (pressing on an object it can be a centimetre
            # off): a transit planned from the measured position made the
            # command jump by that much, which the safety filter refuses
            # and then keeps refusing as the transit runs on without it.
            q_start = (commanded_state(new.tracking, now, self._period)[0]
                       if new.tracking.q.size else q_measured)
            self._start(new, motion, q_start, now)
        if new.phase in (MotionPhase.TRANSIT, MotionPhase.RETURN):
            self._step_transit(new, q_measured, now)
        if new.phase in (MotionPhase.APPROACH, MotionPhase.TRACK,
                         MotionPhase.RETREAT, MotionPhase.BACKOFF):
            self._step_tracking(new, robot_state, now)
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    # ----- starting a motion -----

    def _start(self, new: MotionSourceState, motion: GroundedMotion,
               q_start: np.ndarray, now: float):
        started = time.perf_counter()
        new.last_started_id = motion.id
        new.motion_id = motion.id
        new.status = MotionStatus.RUNNING
        new.reason = new.failure_kind = new.failed_phase = ""
        new.transit = None
        new.approach = None
        new.track = PoseTrajectory.empty()
        new.timings, new.phase_durations, new.notes = {}, {}, ()
        new.after_failure = False
        new.phase = MotionPhase.PLANNING
        new.phase_start_time = now
        timings = {}
        try:
            self._prepare(new, motion, q_start, now, timings)
        finally:
            timings["total"] = time.perf_counter() - started
            new.timings = timings

    def _prepare(self, new, motion, q_start, now, timings):
        config = self._config
        collision_model = self._collision_model
        if not motion.valid:
            self._fail(new, now, f"{FailureKind.REJECTED}: grounded motion "
                                 f"{motion.id} was rejected: "
                                 f"{motion.rejection_reason}")
            return
        try:
            track = grounded_pose_trajectory(motion)
        except ValueError as error:
            self._fail(new, now, f"{FailureKind.REJECTED}: {error}")
            return
        reason = check_trajectory_speeds(track, FR3_MAX_TRANSLATIONAL_SPEED,
                                         FR3_MAX_ROTATIONAL_SPEED)
        if reason:
            self._fail(new, now, f"{FailureKind.LIMIT}: grounded motion "
                                 f"{motion.id} refused: {reason}")
            return
        new.track = track
        opening = (track.gripper.opening_at(0.0) if track.gripper is not None
                   else new.gripper_opening)
        tolerance = -config.tracking_collision_tolerance

        # The first pose: a collision-free IK solution near the start.
        clock = time.perf_counter()
        with collision_model.padding_as(tolerance):
            first = solve_collision_free_ik(
                self._model, collision_model, track.X_WE[0], q_start,
                opening, config.transit)
        timings["ik"] = time.perf_counter() - clock
        if not first.success:
            self._fail(new, now, first.reason)
            return

        # The rest of the grounded path, before anything moves.
        clock = time.perf_counter()
        reason = self._check_track(track, first.q)
        timings["reachability"] = time.perf_counter() - clock
        if reason:
            self._fail(new, now, reason)
            return

        # The approach configuration, near the first pose's solution.
        clock = time.perf_counter()
        q_goal, new.approach, note = self._plan_approach(track, first.q,
                                                         opening, motion.id)
        timings["ik"] += time.perf_counter() - clock
        if note:
            new.notes = new.notes + (note,)

        plan = plan_transit_to_configuration(
            self._model, collision_model, q_start, q_goal, opening,
            config.transit)
        for key, value in plan.timings.items():
            timings[key] = timings.get(key, 0.0) + value
        new.transit = plan
        if not plan.success:
            self._fail(new, now, plan.reason)
            return
        if plan.padding < config.transit.padding:
            new.notes = new.notes + (
                f"transit clearance relaxed to {plan.padding:.3f} m (an end "
                f"is closer than {config.transit.padding:.3f} m to the "
                f"scene)",)
        new.gripper_opening = opening
        new.tracking = dc.replace(new.tracking, gripper_opening=opening)
        new.phase = MotionPhase.TRANSIT
        new.phase_start_time = now

    def _check_track(self, track: PoseTrajectory, q_first) -> str:
        """Full IK at sampled poses of the path, each collision-checked."""
        samples = self._config.reachability_samples
        if samples <= 0 or len(track.X_WE) < 2:
            return ""
        collision_model = self._collision_model
        indices = np.unique(np.linspace(0, len(track.X_WE) - 1,
                                        samples).round().astype(int))[1:]
        q_guess = q_first
        tolerance = -self._config.tracking_collision_tolerance
        for index in indices:
            X_WE = track.X_WE[index]
            time_s = float(track.times[index])
            q = solve_pose_ik(self._model, X_WE, q_guess)
            p = np.round(X_WE.translation(), 3).tolist()
            if q is None:
                return (f"{FailureKind.IK}: grounded motion {track.id} "
                        f"refused: unreachable pose at t={time_s:.3f} s "
                        f"(TCP at {p} m)")
            opening = (track.gripper.opening_at(time_s)
                       if track.gripper is not None else None)
            if self._config.check_tracking_collisions:
                with collision_model.padding_as(tolerance):
                    if not collision_model.is_collision_free(q, opening):
                        pairs = collision_model.describe_collisions(
                            q, opening)
                        return (f"{FailureKind.COLLISION}: grounded motion "
                                f"{track.id} refused: the pose at "
                                f"t={time_s:.3f} s (TCP at {p} m) "
                                f"collides: {pairs}")
            q_guess = q
        return ""

    def _plan_approach(self, track, q_first, opening, motion_id):
        """(transit goal, approach trajectory or None, note)."""
        config = self._config
        distance = config.approach_distance
        if distance <= 0:
            return q_first, None, ""
        collision_model = self._collision_model
        X_WE_first = track.X_WE[0]
        X_WE_back = X_WE_first @ RigidTransform([0.0, 0.0, -distance])
        approach_config = dc.replace(config.transit,
                                     num_ik_seeds=min(
                                         4, config.transit.num_ik_seeds))
        with collision_model.padding_as(config.transit.padding):
            back = solve_collision_free_ik(
                self._model, collision_model, X_WE_back, q_first, opening,
                approach_config, what="the approach pose")
        if not back.success:
            return q_first, None, (f"approach skipped: {back.reason}")
        # The approach must be a small joint motion (the same IK branch)
        # whose straight joint-space edge is free.
        jump = float(np.max(np.abs(back.q - q_first)))
        with collision_model.padding_as(
                -config.tracking_collision_tolerance):
            edge_free = collision_model.is_edge_collision_free(
                back.q, q_first, opening)
        if jump > 0.5 or not edge_free:
            return q_first, None, (
                f"approach skipped: the approach pose is {jump:.2f} rad "
                f"away in joint space"
                + ("" if edge_free else " and the way in collides"))
        X_WE_start = self._tcp_pose(back.q)
        duration = max(config.min_straight_move_duration,
                       1.875 * distance / config.approach_speed)
        approach = straight_pose_trajectory(X_WE_start, X_WE_first,
                                            duration, motion_id, opening)
        return back.q, approach, ""

    # ----- running a motion -----

    def _hold(self, new: MotionSourceState, q, now: float):
        new.tracking = dc.replace(
            new.tracking, q=np.array(q, dtype=float),
            v=np.zeros(self._num_joints),
            v_previous=np.zeros(self._num_joints), sample_time=now)

    def _fail(self, new: MotionSourceState, now: float, reason: str,
              hold_q=None):
        if (new.phase == MotionPhase.RETREAT and not new.after_failure
                and self._config.retreat_failure_ends_done):
            self._end_retreat_early(new, now, reason, hold_q)
            return
        failed_phase = new.phase
        self._end_phase(new, now)
        new.phase = MotionPhase.FAILED
        if hold_q is not None:
            self._hold(new, hold_q, now)
        else:
            new.tracking = dc.replace(new.tracking,
                                      v=np.zeros(self._num_joints),
                                      v_previous=np.zeros(self._num_joints))
        if new.after_failure:
            new.notes = new.notes + (
                f"after the failure: the {failed_phase} stopped: {reason}",)
            # A back-off that cannot move (a pull that ended stuck at a
            # joint limit stays stuck going on the same way) still leaves
            # the transit, which needs no straight line: try the return
            # from here. Otherwise report the first failure, where the arm
            # is now.
            if not (failed_phase == MotionPhase.BACKOFF
                    and self._begin_return(new, now)):
                self._report_failure(new)
            return
        new.status = MotionStatus.FAILED
        new.reason = reason
        new.failure_kind = _kind_of(reason)
        new.failed_phase = failed_phase
        config = self._config
        if (failed_phase in (MotionPhase.APPROACH, MotionPhase.TRACK,
                             MotionPhase.RETREAT)
                and config.return_configuration
                and config.failure_backoff_distance > 0):
            self._begin_backoff(new, now)

    def _end_retreat_early(self, new: MotionSourceState, now: float,
                           reason: str, hold_q=None):
        """The retreat stopped: the motion's work (the track, to its last
        gripper command) is done, so the step is reported done, with the
        stop in the notes, from where the arm is (then the return, if
        any). Reported failed, the step was never verified: open_drawer
        seed 9 on 2026-12-21 pulled the drawer out 10.6 cm, its retreat
        stuck (differential IK, kStuck), and the retries were judged
        against a drawer already open."""
        self._end_phase(new, now)
        if hold_q is not None:
            # A collision ahead: hold the last command that was free.
            self._hold(new, hold_q, now)
        else:
            new.tracking = dc.replace(
                new.tracking, v=np.zeros(self._num_joints),
                v_previous=np.zeros(self._num_joints))
        new.notes = new.notes + (f"the retreat stopped: {reason}",)
        if self._config.return_configuration and self._begin_return(new,
                                                                    now):
            return
        self._finish(new)

    def _begin_backoff(self, new: MotionSourceState, now: float):
        """Release and back off (then return) before reporting a failure."""
        new.after_failure = True
        new.status = MotionStatus.RUNNING
        new.backoff_contacts = None
        self._begin_tracking_phase(new, MotionPhase.BACKOFF,
                                   self._backoff_trajectory(new), now)

    def _report_failure(self, new: MotionSourceState):
        """Ends the back-off and return: the failure kept in `new`."""
        new.after_failure = False
        new.status = MotionStatus.FAILED
        new.phase = MotionPhase.FAILED

    def _end_phase(self, new: MotionSourceState, now: float):
        if new.phase in (MotionPhase.TRANSIT, MotionPhase.APPROACH,
                         MotionPhase.TRACK, MotionPhase.RETREAT,
                         MotionPhase.BACKOFF, MotionPhase.RETURN):
            new.phase_durations = {**new.phase_durations,
                                   new.phase: now - new.phase_start_time}

    def _step_transit(self, new: MotionSourceState, q_measured, now: float):
        config = self._config
        trajectory = new.transit.trajectory
        elapsed = now - new.phase_start_time
        q_command = trajectory.position(elapsed)
        following = np.abs(q_measured - q_command)
        worst = int(np.argmax(following))
        names = self._model.joint_names()
        if following[worst] > config.ik.max_joint_following_error:
            # Blocked: hold where the arm is rather than push on.
            self._fail(new, now, (
                f"{FailureKind.COLLISION}: the arm does not follow the "
                f"transit of motion {new.motion_id}: {names[worst]} is "
                f"{following[worst]:.3f} rad away at t={elapsed:.2f} s "
                f"(blocked?)"), hold_q=q_measured)
            return
        if elapsed < trajectory.duration:
            return
        error = np.abs(q_measured - new.transit.q_goal)
        worst = int(np.argmax(error))
        if error[worst] <= config.transit_goal_tolerance:
            self._end_phase(new, now)
            self._hold(new, new.transit.q_goal, now)
            if new.phase == MotionPhase.RETURN:
                self._finish(new)
            elif new.approach is not None:
                self._begin_tracking_phase(new, MotionPhase.APPROACH,
                                           new.approach, now)
            else:
                self._begin_tracking_phase(new, MotionPhase.TRACK, new.track,
                                           now)
        elif elapsed > trajectory.duration + config.transit_settle_time:
            self._fail(new, now, (
                f"{FailureKind.TIMEOUT}: the arm did not reach the transit "
                f"goal of motion {new.motion_id} within "
                f"{config.transit_settle_time:.1f} s of the trajectory's end "
                f"({names[worst]} is {error[worst]:.3f} rad away)"),
                hold_q=new.transit.q_goal)

    def _begin_tracking_phase(self, new: MotionSourceState, phase: str,
                              trajectory: PoseTrajectory, now: float):
        new.phase = phase
        new.phase_start_time = now
        new.phase_trajectory = trajectory
        # A fresh start of the component from the current command.
        new.tracking = dc.replace(new.tracking, status=MotionStatus.IDLE,
                                  reason="", last_started_id=0,
                                  sample_time=now)

    def _step_tracking(self, new: MotionSourceState, robot_state, now: float):
        config = self._config
        phase = new.phase
        tracking = self._step_tracker(new.tracking, new.phase_trajectory,
                                      robot_state, now)
        new.tracking = tracking
        new.gripper_opening = tracking.gripper_opening
        elapsed = now - new.phase_start_time
        if tracking.status != MotionStatus.RUNNING:
            report = search_report(tracking)
            if report:
                new.notes = new.notes + (report,)
        if tracking.status == MotionStatus.FAILED:
            kind = _classify_tracking_failure(tracking.reason)
            self._fail(new, now, f"{kind}: {phase} of motion "
                                 f"{new.motion_id}: {tracking.reason}")
            return
        if tracking.status == MotionStatus.RUNNING:
            if config.check_tracking_collisions:
                self._check_command_collision(new, now, elapsed)
                if (new.status == MotionStatus.FAILED
                        or new.phase != phase):  # failed, maybe backing off
                    return
            limit = (new.phase_trajectory.duration + config.ik.settle_time
                     + config.timeout_margin + tracking.search_seconds)
            if elapsed > limit:
                self._fail(new, now, (
                    f"{FailureKind.TIMEOUT}: {phase} of motion "
                    f"{new.motion_id} ran {elapsed:.1f} s, more than "
                    f"{limit:.1f} s"))
            return
        # The component finished this phase.
        self._end_phase(new, now)
        if phase == MotionPhase.BACKOFF:
            new.notes = new.notes + (
                f"after the failure: released and backed off "
                f"{config.failure_backoff_distance:.2f} m",)
        if phase == MotionPhase.APPROACH:
            self._begin_tracking_phase(new, MotionPhase.TRACK, new.track,
                                       now)
        elif phase == MotionPhase.TRACK and config.retreat_height > 0:
            self._begin_tracking_phase(new, MotionPhase.RETREAT,
                                       self._retreat_trajectory(new), now)
        elif config.return_configuration and self._begin_return(
                new, now):
            return
        else:
            self._finish(new)

    def _finish(self, new: MotionSourceState):
        if new.after_failure:
            if new.phase == MotionPhase.RETURN:
                new.notes = new.notes + (
                    "after the failure: returned to the ready pose",)
            self._report_failure(new)
            return
        new.phase = MotionPhase.DONE
        new.status = MotionStatus.DONE
        durations = ", ".join(f"{name} {seconds:.2f} s" for name, seconds
                              in new.phase_durations.items())
        new.reason = f"motion {new.motion_id} done ({durations})"

    def _begin_return(self, new: MotionSourceState, now: float) -> bool:
        """Plans the transit back to `return_configuration`; False (with a
        note) when there is none."""
        q_goal = np.asarray(self._config.return_configuration, dtype=float)
        q_now = new.tracking.q
        if np.max(np.abs(q_now - q_goal)) <= \
                self._config.transit_goal_tolerance:
            return False
        plan = plan_transit_to_configuration(
            self._model, self._collision_model, q_now, q_goal,
            new.gripper_opening, self._config.transit)
        if not plan.success:
            new.notes = new.notes + (f"no return to the ready pose: "
                                     f"{plan.reason}",)
            return False
        new.transit = plan
        new.approach = None
        new.phase = MotionPhase.RETURN
        new.phase_start_time = now
        return True

    def _check_command_collision(self, new, now, elapsed):
        collision_model = self._collision_model
        q_now = new.tracking.q
        # The command one period ahead, where it now heads: a collision
        # there holds the command where it is, free and where the safety
        # filter last saw it. (Held one period back instead, the command
        # jumped a period's motion back in one filter step, which the
        # filter refused, and then kept refusing, each held where the other
        # was not: the back-off and the return after it never moved,
        # search seed 9 and hang_mug seed 3, 2026-12-24.)
        q = commanded_state(new.tracking, now + self._period,
                            self._period)[0]
        backing_off = new.phase == MotionPhase.BACKOFF
        with collision_model.padding_as(
                -self._config.tracking_collision_tolerance):
            if backing_off and new.backoff_contacts is None:
                # The back-off starts where the failed motion pressed the
                # fingers into something (a peg's fingers into the board):
                # it goes straight back up the tool axis, out of those
                # contacts, which must not stop it; contacts it did not
                # start in still do. (Stopped at its first step, the arm
                # stayed in the board and every later motion's transit
                # started in collision: assembly_jammed seed 0,
                # 2026-12-21.)
                new.backoff_contacts = collision_model.colliding_pairs(
                    q, new.gripper_opening)
                if new.backoff_contacts:
                    new.notes = new.notes + (
                        "after the failure: backing off out of contact ("
                        + ", ".join(f"{a} with {b}" for a, b in
                                    new.backoff_contacts) + ")",)
            if collision_model.is_collision_free(q, new.gripper_opening):
                return
            if backing_off and set(collision_model.colliding_pairs(
                    q, new.gripper_opening)) <= set(new.backoff_contacts):
                return
            pairs = collision_model.describe_collisions(q,
                                                        new.gripper_opening)
        # Hold the command that is free, not the one that is not.
        self._fail(new, now, (
            f"{FailureKind.COLLISION}: {new.phase} of motion "
            f"{new.motion_id} at t={elapsed:.2f} s would collide: {pairs}"),
            hold_q=q_now)

    def _tcp_pose(self, q) -> RigidTransform:
        """X_WE at joint positions q, on the source's own plant."""
        self._plant.SetPositions(self._plant_context, q)
        return self._model.tcp_frame().CalcPoseInWorld(self._plant_context)

    def _retreat_trajectory(self, new: MotionSourceState) -> PoseTrajectory:
        config = self._config
        X_WE_end = self._tcp_pose(new.tracking.q)
        X_WE_up = RigidTransform(
            X_WE_end.rotation(),
            X_WE_end.translation() + [0.0, 0.0, config.retreat_height])
        duration = max(config.min_straight_move_duration,
                       1.875 * config.retreat_height / config.approach_speed)
        return straight_pose_trajectory(X_WE_end, X_WE_up, duration,
                                        new.motion_id, new.gripper_opening)

    def _backoff_trajectory(self, new: MotionSourceState) -> PoseTrajectory:
        """Open, hold `release_time`, then straight back along the TCP's
        -z by `failure_backoff_distance`, from the held command."""
        config = self._config
        X_WE_now = self._tcp_pose(new.tracking.q)
        X_WE_back = X_WE_now @ RigidTransform(
            [0.0, 0.0, -config.failure_backoff_distance])
        opening = new.gripper_opening
        if new.track.gripper is not None:
            opening = max(opening, float(np.max(new.track.gripper.openings)))
        duration = max(config.min_straight_move_duration,
                       1.875 * config.failure_backoff_distance
                       / config.approach_speed)
        straight = straight_pose_trajectory(X_WE_now, X_WE_back, duration,
                                            new.motion_id, opening)
        release = config.release_time
        if release <= 0.0:
            return straight
        return PoseTrajectory(
            id=new.motion_id,
            times=np.concatenate([[0.0], straight.times + release]),
            X_WE=(X_WE_now,) + straight.X_WE, gripper=straight.gripper)

    def _step_tracker(self, tracking: TrackingState,
                      trajectory: PoseTrajectory, robot_state,
                      now: float) -> TrackingState:
        """One forced update of the differential-IK component."""
        tracker, context = self._tracker, self._tracker_context
        context.SetTime(now)
        if self._tracker_trajectory is not trajectory:
            tracker.GetInputPort("trajectory").FixValue(context, trajectory)
            self._tracker_trajectory = trajectory
        tracker.GetInputPort("step_command").FixValue(
            context, [float(StepCommand.EXECUTE)])
        tracker.GetInputPort("robot_state").FixValue(context, robot_state)
        context.SetAbstractState(0, tracking)
        scratch = self._tracker_scratch
        tracker.CalcForcedUnrestrictedUpdate(
            context=context, state=scratch.get_mutable_state())
        return scratch.get_abstract_state(0).get_value()

    # ----- outputs -----

    def _calc_q_desired(self, context, output):
        state = self._state(context)
        if state.phase in (MotionPhase.TRANSIT, MotionPhase.RETURN):
            output.SetFromVector(state.transit.trajectory.position(
                context.get_time() - state.phase_start_time))
            return
        tracking = state.tracking
        if tracking.q.size == 0:
            output.SetFromVector(self._robot_state.Eval(context)[
                :self._num_joints])
            return
        # As the differential-IK source does: between updates the command
        # ramps to the step's velocity.
        output.SetFromVector(commanded_state(tracking, context.get_time(),
                                             self._period)[0])

    def _calc_v_desired(self, context, output):
        state = self._state(context)
        if state.phase in (MotionPhase.TRANSIT, MotionPhase.RETURN):
            output.SetFromVector(state.transit.trajectory.velocity(
                context.get_time() - state.phase_start_time))
            return
        tracking = state.tracking
        if tracking.v.size == 0:
            output.SetFromVector(np.zeros(self._num_joints))
            return
        output.SetFromVector(commanded_state(tracking, context.get_time(),
                                             self._period)[1])

    def _calc_a_desired(self, context, output):
        state = self._state(context)
        if state.phase in (MotionPhase.TRANSIT, MotionPhase.RETURN):
            output.SetFromVector(state.transit.trajectory.acceleration(
                context.get_time() - state.phase_start_time))
            return
        tracking = state.tracking
        if tracking.v.size == 0 or state.status != MotionStatus.RUNNING:
            # Holding (done, failed, idle): no feed-forward acceleration.
            output.SetFromVector(np.zeros(self._num_joints))
            return
        output.SetFromVector(commanded_state(tracking, context.get_time(),
                                             self._period)[2])

    def _calc_gripper_opening(self, context, output):
        output.SetAtIndex(0, self._state(context).gripper_opening)

    def _calc_status(self, context, output):
        output.SetAtIndex(0, float(int(self._state(context).status)))

    def _calc_report(self, context, output):
        state = self._state(context)
        output.set_value(MotionReport(
            motion_id=state.motion_id, status=MotionStatus(state.status),
            phase=state.phase, reason=state.reason,
            failure_kind=state.failure_kind,
            failed_phase=state.failed_phase, timings=dict(state.timings),
            phase_durations=dict(state.phase_durations),
            transit=state.transit, notes=state.notes))
