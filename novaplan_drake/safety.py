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
value. Repeats of a refusal (the same limit on the same joint, e.g. one per
period while a command is held) log at most one line a second, which
carries their count and peak value, so that a hold does not flood the log.

The checks are plain functions of `ArmSafetyLimits`; the systems are thin
adapters around them.
"""

import dataclasses as dc
import logging
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import EventStatus, LeafSystem

from novaplan_drake.controllers import ArmControlModel
from novaplan_drake.diff_ik_source import TrackingState
from novaplan_drake.scenario import SafetyConfig, ScenarioError

_logger = logging.getLogger(__name__)

# Repeats of a refusal log again after this long (s of diagram time), with
# their count.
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
        self._step_speed_max = self.velocity_max * (1 + 1e-6) + 1e-9
        self.effort_max = model.effort_limits()
        self.workspace_lower = np.asarray(config.workspace.lower, float)
        self.workspace_upper = np.asarray(config.workspace.upper, float)
        self._plant = model.plant
        self._plant_context = self._plant.CreateDefaultContext()
        self._tcp = model.tcp_frame()
        # The last command checked and its TCP pose (a memo: the next
        # check's previous command is usually this one).
        self._last_q = np.full(self.num_joints, np.nan)
        self._last_X_WT = None

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def tcp_pose(self, q: np.ndarray):
        """X_WT, the TCP pose for joint positions q."""
        self._plant.SetPositions(self._plant_context, q)
        return self._plant.CalcRelativeTransform(
            self._plant_context, self._plant.world_frame(), self._tcp)

    def _tcp_pose_and_velocity(self, q: np.ndarray, v: np.ndarray):
        """(X_WT, V_WT = [w; v] in the world) for positions q, velocities v.
        """
        plant, plant_context = self._plant, self._plant_context
        plant.SetPositions(plant_context, q)
        X_WT = plant.CalcRelativeTransform(plant_context, plant.world_frame(),
                                           self._tcp)
        J_WT = plant.CalcJacobianSpatialVelocity(
            plant_context, JacobianWrtVariable.kV, self._tcp, np.zeros(3),
            plant.world_frame(), plant.world_frame())
        return X_WT, J_WT @ v

    def _joint_refusals(self, flags, values, limit, bounds, unit):
        return [Refusal(limit, self.joint_names[i], float(values[i]),
                        bounds[i], unit) for i in np.flatnonzero(flags)]

    def check_joint_command(self, q: np.ndarray, v: np.ndarray,
                            q_previous: np.ndarray, q_measured: np.ndarray,
                            dt: float) -> list[Refusal]:
        """The limits that the command (q, v) would exceed, if any.

        `q_previous` is the last safe command, `dt` the time since it.
        """
        config = self.config
        finite = np.isfinite(q) & np.isfinite(v)
        if not np.all(finite):
            bad = int(np.flatnonzero(~finite)[0])
            value = q[bad] if not np.isfinite(q[bad]) else v[bad]
            return [Refusal("command value", self.joint_names[bad],
                            float(value), "finite values", "")]
        refusals = []
        lower, upper = self.position_lower, self.position_upper
        step_speed = np.abs(q - q_previous) / dt
        deviation = np.abs(q - q_measured)
        # One test for the common case that every joint is fine; a small
        # tolerance on the step allows the round-off of integrated commands.
        if ((q < lower) | (q > upper) | (np.abs(v) > self.velocity_max)
                | (step_speed > self._step_speed_max)
                | (deviation > config.max_position_deviation)).any():
            n = self.num_joints
            outside = (q < lower) | (q > upper)
            too_fast = np.abs(v) > self.velocity_max
            step_too_fast = step_speed > self._step_speed_max
            too_far = deviation > config.max_position_deviation
            refusals += self._joint_refusals(
                outside, q, "position",
                [_range_text(lower[i], upper[i], "rad") for i in range(n)],
                "rad")
            speed_text = [f"{x:.4f} rad/s" for x in self.velocity_max]
            refusals += self._joint_refusals(too_fast, v, "velocity",
                                             speed_text, "rad/s")
            refusals += self._joint_refusals(
                step_too_fast, step_speed,
                "velocity of the step from the last safe command",
                speed_text, "rad/s")
            refusals += self._joint_refusals(
                too_far, deviation, "distance from the measured position",
                [f"{config.max_position_deviation:.4f} rad"] * n, "rad")
        X_WT, V_WT = self._tcp_pose_and_velocity(q, v)
        # The previous command's pose is usually the last one computed.
        if not np.array_equal(q_previous, self._last_q):
            self._last_X_WT = self.tcp_pose(q_previous)
        X_WT_previous = self._last_X_WT
        self._last_q, self._last_X_WT = np.array(q), X_WT
        p_WT = X_WT.translation()
        outside_box = ((p_WT < self.workspace_lower)
                       | (p_WT > self.workspace_upper))
        for axis in np.flatnonzero(outside_box):
            name = "xyz"[axis]
            refusals.append(Refusal(
                f"position {name} (workspace box)", "TCP",
                float(p_WT[axis]),
                _range_text(self.workspace_lower[axis],
                            self.workspace_upper[axis], "m"), "m"))
        dp = p_WT - X_WT_previous.translation()
        step_translation = math.sqrt(dp @ dp) / dt
        # The angle of R_previous^T R, from its trace.
        cosine = 0.5 * (np.sum(X_WT_previous.rotation().matrix()
                               * X_WT.rotation().matrix()) - 1.0)
        step_rotation = math.acos(min(1.0, max(-1.0, cosine))) / dt
        w, v_tcp = V_WT[:3], V_WT[3:]
        speeds = (
            ("translational speed", math.sqrt(v_tcp @ v_tcp),
             config.max_tcp_translational_speed, "m/s"),
            ("rotational speed", math.sqrt(w @ w),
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
        finite = np.isfinite(tau)
        if not np.all(finite):
            bad = int(np.flatnonzero(~finite)[0])
            return (np.array(tau_previous), [Refusal(
                "torque value", self.joint_names[bad], float(tau[bad]),
                "finite values", "N m")])
        max_rate = self.config.max_torque_rate
        over = np.abs(tau) > self.effort_max
        rate = np.abs(tau - tau_previous) / dt
        too_fast = rate > max_rate * (1 + 1e-6)
        refusals = []
        if np.any(over | too_fast):
            n = self.num_joints
            refusals += self._joint_refusals(
                over, tau, "torque",
                [f"{x:.4f} N m" for x in self.effort_max], "N m")
            if self.config.report_torque_rate:
                refusals += self._joint_refusals(
                    too_fast, rate, "torque rate",
                    [f"{max_rate:.4f} N m/s"] * n, "N m/s")
        target = np.clip(tau, -self.effort_max, self.effort_max)
        max_step = max_rate * dt
        sent = tau_previous + np.clip(target - tau_previous, -max_step,
                                      max_step)
        return sent, refusals


class _RefusalLog:
    """Logs refusals at WARNING, at most one line a second per limit.

    The first refusal of a (limit, joint) logs at once; later ones within
    a second are counted and reported, with their peak value, on the next
    line for that limit. This bookkeeping lives outside the Context: it
    changes no output, only how often the log speaks.
    """

    def __init__(self):
        self._last_time = {}  # (limit, where) -> time of its last line
        self._suppressed = {}  # (limit, where) -> (count, peak value)

    def report(self, system_name: str, time: float, refusals, action: str):
        shown = []
        for refusal in refusals:
            key = (refusal.limit, refusal.where)
            last = self._last_time.get(key)
            if last is not None and time - last < _REPEAT_LOG_INTERVAL:
                count, peak = self._suppressed.get(key, (0, 0.0))
                self._suppressed[key] = (count + 1,
                                         max(peak, abs(refusal.value)))
                continue
            text = refusal.describe()
            count, peak = self._suppressed.pop(key, (0, 0.0))
            if count:
                text += (f" (and {count} similar refusals in the last "
                         f"{time - last:.1f} s, peak {peak:.4f} "
                         f"{refusal.unit})")
            self._last_time[key] = time
            shown.append(text)
        if shown:
            _logger.warning(f"{system_name} refused the command at "
                            f"t={time:.3f} s: {'; '.join(shown)}; {action}")


class _LatchingFilter(LeafSystem):
    """A filter whose periodic update latches what it sent.

    The state is a discrete vector, but the periodic event is an
    unrestricted update: the plant's step is one too, so the latch is
    computed from the same context as the command the plant receives (and
    reuses its cached decision) rather than from the state after the step.
    A forced update runs the same handler, for tests.
    """

    def _declare_periodic_update(self, period: float):
        def update(context, state):
            return self._update(context, state.get_mutable_discrete_state())
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, update)
        self.DeclareForcedUnrestrictedUpdateEvent(update)


@dc.dataclass(frozen=True)
class CommandDecision:
    """What the command filter sends, and why."""

    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    mode: int = FilterMode.PASS
    refusals: tuple = ()


class CommandSafetyFilter(_LatchingFilter):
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
        self._log = _RefusalLog()
        n = model.num_joints
        self._num_joints = n
        self._q = self.DeclareVectorInputPort("q_desired", n)
        self._v = self.DeclareVectorInputPort("v_desired", n)
        self._a = self.DeclareVectorInputPort("a_desired", n)
        self._state = self.DeclareVectorInputPort("state_estimated", 2 * n)
        self._heartbeat = self.DeclareVectorInputPort("heartbeat", 1)
        self._ready = self.DeclareVectorInputPort("robot_ready", 1)
        # State: [q_safe (n), heartbeat, the time it last changed, refused
        # periods].
        self._state_index = self.DeclareDiscreteState(
            np.concatenate([np.zeros(n), [np.nan, 0.0, 0.0]]))
        for name, field in (("q_desired", "q"), ("v_desired", "v"),
                            ("a_desired", "a")):
            self.DeclareVectorOutputPort(
                name, n, lambda context, output, field=field:
                output.SetFromVector(getattr(
                    self._decision.Eval(context), field)))
        self.DeclareVectorOutputPort(
            "refusal_count", 1, lambda context, output: output.SetAtIndex(
                0, self._discrete(context)[n + 2]),
            prerequisites_of_calc={
                self.discrete_state_ticket(self._state_index)})
        self.DeclareVectorOutputPort(
            "mode", 1, lambda context, output: output.SetAtIndex(
                0, float(self._decision.Eval(context).mode)))
        zero = np.zeros(n)
        self._decision = self.DeclareAbstractOutputPort(
            "decision",
            lambda: AbstractValue.Make(CommandDecision(zero, zero, zero)),
            self._calc_decision)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self._declare_periodic_update(config.period)

    def limits(self) -> ArmSafetyLimits:
        return self._limits

    def _discrete(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state_index).get_value()

    def _initialize(self, context, discrete_state):
        x = np.array(self._discrete(context))
        n = self._num_joints
        x[:n] = self._state.Eval(context)[:n]
        x[n], x[n + 1] = np.nan, context.get_time()
        discrete_state.get_mutable_vector(self._state_index).SetFromVector(x)
        return EventStatus.Succeeded()

    def _hold(self, q_hold: np.ndarray, q_measured: np.ndarray, mode: int,
              refusals) -> CommandDecision:
        # A hold far from the measured position (the arm was pushed away,
        # or the hold dates from before the first valid measurement) would
        # itself be a large step: hold where the arm is instead.
        if np.any(np.abs(q_hold - q_measured)
                  > self._config.max_position_deviation):
            q_hold = q_measured
        zero = np.zeros(self._num_joints)
        return CommandDecision(np.array(q_hold), zero, zero, mode,
                               tuple(refusals))

    def _calc_decision(self, context, output):
        n = self._num_joints
        output.set_value(self._decide(
            context.get_time(), self._discrete(context),
            self._state.Eval(context)[:n], self._q.Eval(context),
            self._v.Eval(context), self._a.Eval(context),
            *(port.Eval(context) if port.HasValue(context) else None
              for port in (self._ready, self._heartbeat))))

    def _decide(self, time, x, q_measured, q, v, a, ready,
                heartbeat) -> CommandDecision:
        n = self._num_joints
        q_safe = np.array(x[:n])
        heartbeat_last, heartbeat_time = x[n], x[n + 1]
        q_measured = np.array(q_measured)
        if ready is not None and ready[0] < 0.5:
            return self._hold(q_measured, q_measured, FilterMode.NOT_READY,
                              ())
        if heartbeat is not None:
            age = (0.0 if heartbeat[0] != heartbeat_last
                   else time - heartbeat_time)
            if age > self._config.watchdog_timeout:
                refusal = Refusal(
                    "heartbeat age (watchdog)", "upstream", age,
                    f"{self._config.watchdog_timeout:.4f} s", "s")
                return self._hold(q_safe, q_measured, FilterMode.WATCHDOG,
                                  [refusal])
        q, v, a = np.array(q), np.array(v), np.array(a)
        refusals = self._limits.check_joint_command(
            q, v, q_safe, q_measured, self._config.period)
        if refusals:
            return self._hold(q_safe, q_measured, FilterMode.REFUSED,
                              refusals)
        if not np.all(np.isfinite(a)):
            a = np.zeros(n)
        return CommandDecision(q, v, a, FilterMode.PASS, ())

    def _update(self, context, discrete_state):
        n = self._num_joints
        decision = self._decision.Eval(context)
        x = np.array(self._discrete(context))
        now = context.get_time()
        x[:n] = decision.q
        if self._heartbeat.HasValue(context):
            heartbeat = self._heartbeat.Eval(context)[0]
            if heartbeat != x[n]:
                x[n], x[n + 1] = heartbeat, now
        if decision.mode in (FilterMode.REFUSED, FilterMode.WATCHDOG):
            x[n + 2] += 1
            self._log.report(
                self.get_name(), now, decision.refusals,
                "holding position" if decision.mode == FilterMode.WATCHDOG
                else "holding the last safe position")
        discrete_state.get_mutable_vector(self._state_index).SetFromVector(x)
        return EventStatus.Succeeded()


@dc.dataclass(frozen=True)
class TorqueDecision:
    """What the torque filter sends, and why."""

    tau: np.ndarray
    mode: int = FilterMode.PASS
    refusals: tuple = ()


class TorqueSafetyFilter(_LatchingFilter):
    """Keeps joint torques within the effort and torque-rate limits.

    Input ports: `actuation_requested` (n, the controller's torque),
    `robot_ready` (1, optional; see CommandSafetyFilter). Output ports:
    `actuation` (n), `refusal_count` (1), `mode` (1), `decision`
    (abstract TorqueDecision). The output feeds through; a periodic update
    at `config.period` latches the torque sent, counts and logs. Before
    the measurement is valid nothing is limited (nothing is sent), so the
    first valid torque is not rate-limited from garbage.
    """

    def __init__(self, model: ArmControlModel,
                 config: SafetyConfig = SafetyConfig()):
        super().__init__()
        self._limits = ArmSafetyLimits(model, config)
        self._config = config
        self._log = _RefusalLog()
        n = model.num_joints
        self._num_joints = n
        self._request = self.DeclareVectorInputPort("actuation_requested", n)
        self._ready = self.DeclareVectorInputPort("robot_ready", 1)
        # State: [tau_safe (n), refused periods].
        self._state_index = self.DeclareDiscreteState(np.zeros(n + 1))
        self.DeclareVectorOutputPort(
            "actuation", n, lambda context, output: output.SetFromVector(
                self._decision.Eval(context).tau))
        self.DeclareVectorOutputPort(
            "refusal_count", 1, lambda context, output: output.SetAtIndex(
                0, self._discrete(context)[n]),
            prerequisites_of_calc={
                self.discrete_state_ticket(self._state_index)})
        self.DeclareVectorOutputPort(
            "mode", 1, lambda context, output: output.SetAtIndex(
                0, float(self._decision.Eval(context).mode)))
        self._decision = self.DeclareAbstractOutputPort(
            "decision", lambda: AbstractValue.Make(
                TorqueDecision(np.zeros(n))), self._calc_decision)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self._declare_periodic_update(config.period)

    def _discrete(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state_index).get_value()

    def _clipped_request(self, context) -> np.ndarray:
        tau = np.array(self._request.Eval(context))
        tau[~np.isfinite(tau)] = 0.0
        return np.clip(tau, -self._limits.effort_max,
                       self._limits.effort_max)

    def _initialize(self, context, discrete_state):
        # Start from the first request, so that the holding torque at t = 0
        # (gravity, in simulation) is not ramped up from zero.
        x = np.array(self._discrete(context))
        x[:self._num_joints] = self._clipped_request(context)
        discrete_state.get_mutable_vector(self._state_index).SetFromVector(x)
        return EventStatus.Succeeded()

    def _calc_decision(self, context, output):
        if (self._ready.HasValue(context)
                and self._ready.Eval(context)[0] < 0.5):
            output.set_value(TorqueDecision(self._clipped_request(context),
                                            FilterMode.NOT_READY))
            return
        tau_safe = np.array(self._discrete(context)[:self._num_joints])
        tau, refusals = self._limits.limit_torque(
            np.array(self._request.Eval(context)), tau_safe,
            self._config.period)
        mode = FilterMode.REFUSED if refusals else FilterMode.PASS
        output.set_value(TorqueDecision(tau, mode, tuple(refusals)))

    def _update(self, context, discrete_state):
        n = self._num_joints
        decision = self._decision.Eval(context)
        x = np.array(self._discrete(context))
        x[:n] = decision.tau
        if decision.mode == FilterMode.REFUSED:
            x[n] += 1
            self._log.report(
                self.get_name(), context.get_time(), decision.refusals,
                "sending the last safe torque moved toward the request "
                "within the limits")
        discrete_state.get_mutable_vector(self._state_index).SetFromVector(x)
        return EventStatus.Succeeded()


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
