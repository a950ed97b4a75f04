"""Safety: a command filter and a watchdog in front of the station.

Two LeafSystems sit between the control stack and the station, in
simulation and on hardware alike (control_stack.AddArmControlStack wires
them; `safety.enabled: false` opts out in simulation):

    trajectory source --q_d, v_d, a_d--> CommandSafetyFilter --> controller
        --> TorqueSafetyFilter --> station fr3.actuation
    (position mode: CommandSafetyFilter --q_d--> station fr3.position)

`CommandSafetyFilter` refuses a joint command that is not finite, leaves
the joint position limits (less a margin), exceeds the joint velocity limits
(as declared, or as implied by the step from the last safe command), lies
too far from the measured position, moves the TCP faster than the FR3's
Cartesian limits (3 m/s, 2.5 rad/s) or takes the TCP out of the scenario's
workspace box. It then holds the last safe position with zero velocity. Its
watchdog holds position in the same way when the upstream's heartbeat has
not advanced for longer than `safety.watchdog_timeout`.

`TorqueSafetyFilter` refuses torques that are not finite, beyond the
effort limits, or changing faster than the FR3's 1000 N m/s. For a torque,
holding the last safe command means: the last safe torque, moved toward the
(clipped) request by at most the rate limit. A torque frozen on a moving arm
is not safe, and this is what FCI's own rate limiter does.

Every refusal is counted on a `refusal_count` output port and logged with
python logging at WARNING, naming the limit, the joint (or the TCP) and the
value. A run of identical refusals (the same limits on the same joints, one
per period while a command is held) logs its first line, then one line a
second with the count, so that a hold does not flood the log.

The checks are plain functions of `ArmSafetyLimits`; the systems are thin
adapters around them.
"""

import copy
import dataclasses as dc
import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import EventStatus, LeafSystem

from novaplan_drake.controllers import ArmControlModel
from novaplan_drake.diff_ik_source import TrackingState
from novaplan_drake.scenario import SafetyConfig, ScenarioError

_logger = logging.getLogger(__name__)

# A run of identical refusals logs again after this long (s of diagram
# time), with the count.
_REPEAT_LOG_INTERVAL = 1.0


class FilterMode:
    """The values of a filter's `mode` output port."""

    PASS = 0  # the command went through unchanged
    REFUSED = 1  # a limit refused it; the last safe command is held
    WATCHDOG = 2  # the upstream stalled; position is held
    NOT_READY = 3  # no valid measurement yet (hardware before its status)


@dc.dataclass(frozen=True)
class Refusal:
    """One limit that a command would exceed."""

    limit: str  # e.g. "position", "velocity", "TCP speed", "torque rate"
    where: str  # a joint name, "TCP" or "upstream"
    value: float
    bound: str  # the allowed range or maximum, as text with its unit
    unit: str

    def describe(self) -> str:
        return (f"{self.where} {self.limit} {self.value:.4f} {self.unit} "
                f"is beyond {self.bound}")


def describe_refusals(refusals) -> str:
    """One line naming every refused limit, joint and value."""
    return "; ".join(refusal.describe() for refusal in refusals)


def check_safety_config(config: SafetyConfig) -> None:
    """Raises ScenarioError naming the first bad field of `config`."""
    positive = ("period", "max_position_deviation",
                "max_tcp_translational_speed", "max_tcp_rotational_speed",
                "max_torque_rate", "watchdog_timeout")
    for name in positive:
        value = getattr(config, name)
        if not (np.isfinite(value) and value > 0):
            raise ScenarioError(f"safety.{name} must be positive and "
                                f"finite, got {value}")
    if not 0 < config.joint_velocity_fraction <= 1:
        raise ScenarioError(f"safety.joint_velocity_fraction must be in "
                            f"(0, 1], got {config.joint_velocity_fraction}")
    if not 0 <= config.joint_position_margin < 0.5:
        raise ScenarioError(f"safety.joint_position_margin must be in "
                            f"[0, 0.5) rad, got "
                            f"{config.joint_position_margin}")
    lower = np.asarray(config.workspace.lower, dtype=float)
    upper = np.asarray(config.workspace.upper, dtype=float)
    for name, corner in (("lower", lower), ("upper", upper)):
        if corner.shape != (3,):
            raise ScenarioError(f"safety.workspace.{name} must have 3 "
                                f"entries (x, y, z), got {corner.tolist()}")
    if not np.all(lower < upper):
        raise ScenarioError(f"safety.workspace.lower {lower.tolist()} must "
                            f"be below safety.workspace.upper "
                            f"{upper.tolist()} on every axis")


def _range_text(lower: float, upper: float, unit: str) -> str:
    return f"[{lower:.4f}, {upper:.4f}] {unit}"


class ArmSafetyLimits:
    """The FR3's limits as the filters check them (pure functions).

    Joint limits come from the arm control model (the URDF), the Cartesian
    limits, margins and workspace from the scenario's SafetyConfig. The TCP
    is the control model's TCP frame, so the checks see the same tool point
    the trajectory sources track.
    """

    def __init__(self, model: ArmControlModel, config: SafetyConfig):
        check_safety_config(config)
        self.config = config
        self.joint_names = model.joint_names()
        lower, upper = model.position_limits()
        margin = config.joint_position_margin
        self.position_lower = lower + margin
        self.position_upper = upper - margin
        _, velocity_upper = model.velocity_limits()
        self.velocity_max = config.joint_velocity_fraction * velocity_upper
        self.effort_max = model.effort_limits()
        self.workspace_lower = np.asarray(config.workspace.lower, float)
        self.workspace_upper = np.asarray(config.workspace.upper, float)
        self._plant = model.plant
        self._plant_context = self._plant.CreateDefaultContext()
        self._tcp = model.tcp_frame()

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def tcp_pose(self, q: np.ndarray):
        """X_WT, the TCP pose for joint positions q."""
        self._plant.SetPositions(self._plant_context, q)
        return self._plant.CalcRelativeTransform(
            self._plant_context, self._plant.world_frame(), self._tcp)

    def tcp_velocity(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """V_WT = [w; v], the TCP's spatial velocity in the world."""
        self._plant.SetPositions(self._plant_context, q)
        J_WT = self._plant.CalcJacobianSpatialVelocity(
            self._plant_context, JacobianWrtVariable.kV, self._tcp,
            np.zeros(3), self._plant.world_frame(),
            self._plant.world_frame())
        return J_WT @ v

    def check_joint_command(self, q: np.ndarray, v: np.ndarray,
                            q_previous: np.ndarray, q_measured: np.ndarray,
                            dt: float) -> list[Refusal]:
        """The limits that the command (q, v) would exceed, if any.

        `q_previous` is the last safe command, `dt` the time since it.
        """
        config = self.config
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            bad = int(np.flatnonzero(~(np.isfinite(q) & np.isfinite(v)))[0])
            value = q[bad] if not np.isfinite(q[bad]) else v[bad]
            return [Refusal("command value", self.joint_names[bad],
                            float(value), "finite values", "")]
        refusals = []
        for i, name in enumerate(self.joint_names):
            lower, upper = self.position_lower[i], self.position_upper[i]
            if not lower <= q[i] <= upper:
                refusals.append(Refusal("position", name, float(q[i]),
                                        _range_text(lower, upper, "rad"),
                                        "rad"))
            speed_max = self.velocity_max[i]
            if abs(v[i]) > speed_max:
                refusals.append(Refusal("velocity", name, float(v[i]),
                                        f"{speed_max:.4f} rad/s", "rad/s"))
            # A small tolerance for the round-off of integrated commands.
            step_speed = abs(q[i] - q_previous[i]) / dt
            if step_speed > speed_max * (1 + 1e-6) + 1e-9:
                refusals.append(Refusal(
                    "velocity of the step from the last safe command", name,
                    float(step_speed), f"{speed_max:.4f} rad/s", "rad/s"))
            deviation = abs(q[i] - q_measured[i])
            if deviation > config.max_position_deviation:
                refusals.append(Refusal(
                    "distance from the measured position", name,
                    float(deviation),
                    f"{config.max_position_deviation:.4f} rad", "rad"))
        X_WT = self.tcp_pose(q)
        p_WT = X_WT.translation()
        for axis, name in enumerate("xyz"):
            lower = self.workspace_lower[axis]
            upper = self.workspace_upper[axis]
            if not lower <= p_WT[axis] <= upper:
                refusals.append(Refusal(
                    f"position {name} (workspace box)", "TCP",
                    float(p_WT[axis]), _range_text(lower, upper, "m"), "m"))
        V_WT = self.tcp_velocity(q, v)
        X_WT_previous = self.tcp_pose(q_previous)
        step_translation = np.linalg.norm(
            p_WT - X_WT_previous.translation()) / dt
        step_rotation = (X_WT_previous.rotation().inverse()
                         @ X_WT.rotation()).ToAngleAxis().angle() / dt
        speeds = (
            ("translational speed", np.linalg.norm(V_WT[3:]),
             config.max_tcp_translational_speed, "m/s"),
            ("rotational speed", np.linalg.norm(V_WT[:3]),
             config.max_tcp_rotational_speed, "rad/s"),
            ("translational speed of the step from the last safe command",
             step_translation, config.max_tcp_translational_speed, "m/s"),
            ("rotational speed of the step from the last safe command",
             step_rotation, config.max_tcp_rotational_speed, "rad/s"),
        )
        for limit, value, maximum, unit in speeds:
            if value > maximum * (1 + 1e-6):
                refusals.append(Refusal(limit, "TCP", float(value),
                                        f"{maximum:.4f} {unit}", unit))
        return refusals

    def limit_torque(self, tau: np.ndarray, tau_previous: np.ndarray,
                     dt: float):
        """(the torque to send, the refusals) for a requested torque.

        The torque sent is the last safe one moved toward the request,
        clipped to the effort limits, by at most the rate limit.
        """
        if not np.all(np.isfinite(tau)):
            bad = int(np.flatnonzero(~np.isfinite(tau))[0])
            return (np.array(tau_previous), [Refusal(
                "torque value", self.joint_names[bad], float(tau[bad]),
                "finite values", "N m")])
        refusals = []
        for i, name in enumerate(self.joint_names):
            if abs(tau[i]) > self.effort_max[i]:
                refusals.append(Refusal("torque", name, float(tau[i]),
                                        f"{self.effort_max[i]:.4f} N m",
                                        "N m"))
        target = np.clip(tau, -self.effort_max, self.effort_max)
        max_step = self.config.max_torque_rate * dt
        rate = np.abs(tau - tau_previous) / dt
        for i, name in enumerate(self.joint_names):
            if rate[i] > self.config.max_torque_rate * (1 + 1e-6):
                refusals.append(Refusal(
                    "torque rate", name, float(rate[i]),
                    f"{self.config.max_torque_rate:.4f} N m/s", "N m/s"))
        sent = tau_previous + np.clip(target - tau_previous, -max_step,
                                      max_step)
        return sent, refusals


@dc.dataclass
class _LogState:
    """Bookkeeping that keeps a run of identical refusals to few lines."""

    key: tuple = ()
    run: int = 0
    last_time: float = -np.inf


def _log_refusal(log: _LogState, system_name: str, time: float,
                 refusals, action: str) -> _LogState:
    key = tuple((refusal.limit, refusal.where) for refusal in refusals)
    new = copy.copy(log)
    if key != log.key:
        new.key, new.run, new.last_time = key, 1, time
        _logger.warning(f"{system_name} refused the command at t={time:.3f}"
                        f" s: {describe_refusals(refusals)}; {action}")
        return new
    new.run += 1
    if time - log.last_time >= _REPEAT_LOG_INTERVAL:
        new.last_time = time
        _logger.warning(f"{system_name} still refusing at t={time:.3f} s "
                        f"({new.run} periods in a row): "
                        f"{describe_refusals(refusals)}; {action}")
    return new


def _log_accepting(log: _LogState, system_name: str,
                   time: float) -> _LogState:
    if log.key:
        _logger.warning(f"{system_name} accepts commands again at "
                        f"t={time:.3f} s after {log.run} refused periods")
    return _LogState()


@dc.dataclass(frozen=True)
class CommandDecision:
    """What the command filter sends, and why."""

    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    mode: int = FilterMode.PASS
    refusals: tuple = ()


@dc.dataclass
class CommandFilterState:
    """The abstract state of the command filter."""

    q_safe: np.ndarray = dc.field(default_factory=lambda: np.zeros(0))
    heartbeat: float = np.nan
    heartbeat_time: float = 0.0
    refusal_count: int = 0
    log: _LogState = dc.field(default_factory=_LogState)


class CommandSafetyFilter(LeafSystem):
    """Refuses unsafe joint commands and holds position instead.

    Input ports:
      - `q_desired`, `v_desired`, `a_desired` (n): the upstream command.
      - `state_estimated` (2n): the measured arm state.
      - `heartbeat` (1, optional): any value the upstream advances while it
        is alive (e.g. its sample time, via TrackingHeartbeat). Unconnected,
        the watchdog is off.
      - `robot_ready` (1, optional): 0 while the measurement is not valid
        (the hardware station's `fr3.status_ok`); the filter then holds the
        measured position and counts nothing.
    Output ports:
      - `q_desired`, `v_desired`, `a_desired` (n): the command or the hold.
      - `refusal_count` (1): refused periods since the start.
      - `mode` (1): a FilterMode value.
      - `decision` (abstract CommandDecision): the refusals, for tests.

    The outputs feed through from the inputs (no delay); a periodic update
    at `config.period` latches the last safe command, tracks the heartbeat,
    counts and logs refusals. The step checks assume the outputs are read
    on that period's grid, as the plant step and the command publisher do.
    """

    def __init__(self, model: ArmControlModel,
                 config: SafetyConfig = SafetyConfig()):
        super().__init__()
        self._limits = ArmSafetyLimits(model, config)
        self._config = config
        n = model.num_joints
        self._num_joints = n
        self._q = self.DeclareVectorInputPort("q_desired", n)
        self._v = self.DeclareVectorInputPort("v_desired", n)
        self._a = self.DeclareVectorInputPort("a_desired", n)
        self._state = self.DeclareVectorInputPort("state_estimated", 2 * n)
        self._heartbeat = self.DeclareVectorInputPort("heartbeat", 1)
        self._ready = self.DeclareVectorInputPort("robot_ready", 1)
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(CommandFilterState()))
        zero = np.zeros(n)
        self._decision = self.DeclareAbstractOutputPort(
            "decision",
            lambda: AbstractValue.Make(CommandDecision(zero, zero, zero)),
            self._calc_decision)
        for name, field in (("q_desired", "q"), ("v_desired", "v"),
                            ("a_desired", "a")):
            self.DeclareVectorOutputPort(
                name, n, lambda context, output, field=field:
                output.SetFromVector(getattr(
                    self._decision.Eval(context), field)))
        self.DeclareVectorOutputPort(
            "refusal_count", 1, self._calc_refusal_count,
            prerequisites_of_calc={
                self.abstract_state_ticket(self._state_index)})
        self.DeclareVectorOutputPort(
            "mode", 1, lambda context, output: output.SetAtIndex(
                0, float(self._decision.Eval(context).mode)))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0,
                                                    self._update)
        # The same handler on a forced trigger, for tests.
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)

    def limits(self) -> ArmSafetyLimits:
        return self._limits

    def _filter_state(self, context) -> CommandFilterState:
        return context.get_abstract_state(self._state_index).get_value()

    def _initialize(self, context, state):
        new = copy.copy(self._filter_state(context))
        new.q_safe = np.array(
            self._state.Eval(context)[:self._num_joints])
        new.heartbeat = np.nan
        new.heartbeat_time = context.get_time()
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    def _hold(self, q_hold: np.ndarray, q_measured: np.ndarray, mode: int,
              refusals) -> CommandDecision:
        # A hold far from the measured position (the arm was pushed away,
        # or the hold dates from before the first valid measurement) would
        # itself be a large step: hold where the arm is instead.
        if (q_hold.size != q_measured.size or np.any(
                np.abs(q_hold - q_measured)
                > self._config.max_position_deviation)):
            q_hold = q_measured
        zero = np.zeros(self._num_joints)
        return CommandDecision(np.array(q_hold), zero, zero, mode,
                               tuple(refusals))

    def _calc_decision(self, context, output):
        output.set_value(self._decide(context))

    def _decide(self, context) -> CommandDecision:
        filter_state = self._filter_state(context)
        q_measured = np.array(self._state.Eval(context)[:self._num_joints])
        q_safe = filter_state.q_safe
        if q_safe.size != self._num_joints:
            q_safe = q_measured
        if self._ready.HasValue(context) and self._ready.Eval(context)[0] < 0.5:
            return self._hold(q_measured, q_measured, FilterMode.NOT_READY,
                              ())
        if self._heartbeat.HasValue(context):
            heartbeat = self._heartbeat.Eval(context)[0]
            age = (0.0 if heartbeat != filter_state.heartbeat
                   else context.get_time() - filter_state.heartbeat_time)
            if age > self._config.watchdog_timeout:
                refusal = Refusal(
                    "heartbeat age (watchdog)", "upstream", age,
                    f"{self._config.watchdog_timeout:.4f} s", "s")
                return self._hold(q_safe, q_measured, FilterMode.WATCHDOG,
                                  [refusal])
        q = np.array(self._q.Eval(context))
        v = np.array(self._v.Eval(context))
        a = np.array(self._a.Eval(context))
        refusals = self._limits.check_joint_command(
            q, v, q_safe, q_measured, self._config.period)
        if refusals:
            return self._hold(q_safe, q_measured, FilterMode.REFUSED,
                              refusals)
        if not np.all(np.isfinite(a)):
            a = np.zeros(self._num_joints)
        return CommandDecision(q, v, a, FilterMode.PASS, ())

    def _update(self, context, state):
        decision = self._decision.Eval(context)
        old = self._filter_state(context)
        new = copy.copy(old)
        new.q_safe = np.array(decision.q)
        now = context.get_time()
        if self._heartbeat.HasValue(context):
            heartbeat = self._heartbeat.Eval(context)[0]
            if heartbeat != old.heartbeat:
                new.heartbeat, new.heartbeat_time = heartbeat, now
        if decision.mode in (FilterMode.REFUSED, FilterMode.WATCHDOG):
            new.refusal_count = old.refusal_count + 1
            action = ("holding position" if decision.mode
                      == FilterMode.WATCHDOG else
                      "holding the last safe position")
            new.log = _log_refusal(old.log, self.get_name(), now,
                                   decision.refusals, action)
        elif decision.mode == FilterMode.PASS:
            new.log = _log_accepting(old.log, self.get_name(), now)
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    def _calc_refusal_count(self, context, output):
        output.SetAtIndex(0, float(self._filter_state(context).refusal_count))


@dc.dataclass(frozen=True)
class TorqueDecision:
    """What the torque filter sends, and why."""

    tau: np.ndarray
    mode: int = FilterMode.PASS
    refusals: tuple = ()


@dc.dataclass
class TorqueFilterState:
    """The abstract state of the torque filter."""

    tau_safe: np.ndarray = dc.field(default_factory=lambda: np.zeros(0))
    refusal_count: int = 0
    log: _LogState = dc.field(default_factory=_LogState)


class TorqueSafetyFilter(LeafSystem):
    """Keeps joint torques within the effort and torque-rate limits.

    Input ports: `actuation_requested` (n, the controller's torque),
    `robot_ready` (1, optional; see CommandSafetyFilter). Output ports:
    `actuation` (n), `refusal_count` (1), `mode` (1), `decision`
    (abstract TorqueDecision). The output feeds through; a periodic update
    at `config.period` latches the torque sent, counts and logs.
    """

    def __init__(self, model: ArmControlModel,
                 config: SafetyConfig = SafetyConfig()):
        super().__init__()
        self._limits = ArmSafetyLimits(model, config)
        self._config = config
        n = model.num_joints
        self._num_joints = n
        self._request = self.DeclareVectorInputPort("actuation_requested", n)
        self._ready = self.DeclareVectorInputPort("robot_ready", 1)
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(TorqueFilterState()))
        self._decision = self.DeclareAbstractOutputPort(
            "decision", lambda: AbstractValue.Make(
                TorqueDecision(np.zeros(n))), self._calc_decision)
        self.DeclareVectorOutputPort(
            "actuation", n, lambda context, output: output.SetFromVector(
                self._decision.Eval(context).tau))
        self.DeclareVectorOutputPort(
            "refusal_count", 1, self._calc_refusal_count,
            prerequisites_of_calc={
                self.abstract_state_ticket(self._state_index)})
        self.DeclareVectorOutputPort(
            "mode", 1, lambda context, output: output.SetAtIndex(
                0, float(self._decision.Eval(context).mode)))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0,
                                                    self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)

    def _filter_state(self, context) -> TorqueFilterState:
        return context.get_abstract_state(self._state_index).get_value()

    def _clipped_request(self, context) -> np.ndarray:
        tau = np.array(self._request.Eval(context))
        tau[~np.isfinite(tau)] = 0.0
        return np.clip(tau, -self._limits.effort_max,
                       self._limits.effort_max)

    def _initialize(self, context, state):
        # Start from the first request, so that the holding torque at t = 0
        # (gravity, in simulation) is not ramped up from zero.
        new = copy.copy(self._filter_state(context))
        new.tau_safe = self._clipped_request(context)
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    def _calc_decision(self, context, output):
        filter_state = self._filter_state(context)
        if (filter_state.tau_safe.size != self._num_joints
                or (self._ready.HasValue(context)
                    and self._ready.Eval(context)[0] < 0.5)):
            # Nothing is sent before the measurement is valid; the first
            # valid torque is latched without a rate limit from garbage.
            output.set_value(TorqueDecision(self._clipped_request(context),
                                            FilterMode.NOT_READY))
            return
        tau, refusals = self._limits.limit_torque(
            np.array(self._request.Eval(context)), filter_state.tau_safe,
            self._config.period)
        mode = FilterMode.REFUSED if refusals else FilterMode.PASS
        output.set_value(TorqueDecision(tau, mode, tuple(refusals)))

    def _update(self, context, state):
        decision = self._decision.Eval(context)
        old = self._filter_state(context)
        new = copy.copy(old)
        new.tau_safe = np.array(decision.tau)
        now = context.get_time()
        if decision.mode == FilterMode.REFUSED:
            new.refusal_count = old.refusal_count + 1
            new.log = _log_refusal(
                old.log, self.get_name(), now, decision.refusals,
                "sending the last safe torque moved toward the request "
                "within the limits")
        elif decision.mode == FilterMode.PASS:
            new.log = _log_accepting(old.log, self.get_name(), now)
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    def _calc_refusal_count(self, context, output):
        output.SetAtIndex(0, float(self._filter_state(context).refusal_count))


class TrackingHeartbeat(LeafSystem):
    """The trajectory source's sample time, as the watchdog's heartbeat.

    Input port `tracking` (abstract TrackingState of a
    DifferentialIkTrajectorySource); output port `heartbeat` (1). The
    source advances its sample time at every IK step, idle or not, so the
    heartbeat stops only when the source does.
    """

    def __init__(self):
        super().__init__()
        self._tracking = self.DeclareAbstractInputPort(
            "tracking", AbstractValue.Make(TrackingState()))
        self.DeclareVectorOutputPort(
            "heartbeat", 1, lambda context, output: output.SetAtIndex(
                0, self._tracking.Eval(context).sample_time))
