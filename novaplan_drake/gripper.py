"""The parallel gripper's position driver (inside the simulated station).

The command is the opening between the pads; the driver turns it into a
rate-limited finger set point for the plant's PD actuator, whose force the
plant clips to the driver's force limit (SAP's implicit PD). Its state
output reports the measured opening, as a real gripper's status does.
"""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from novaplan_drake.scenario import GripperDriver


def finger_position_for_opening(opening: float, max_opening: float):
    """Each finger's joint position for a pad opening (0 = fully open)."""
    opening = float(np.clip(opening, 0.0, max_opening))
    return 0.5 * (max_opening - opening)


def opening_for_finger_positions(q_left: float, q_right: float,
                                 max_opening: float) -> float:
    return max_opening - q_left - q_right


class GripperPositionDriver(LeafSystem):
    """Rate-limits an opening command into the finger PD set point.

    Input ports: `opening_command` (1, metres), `finger_state` (4: q_left,
    q_right, v_left, v_right). Output ports: `finger_desired_state` (2: q_d,
    v_d of the actuated finger), `gripper_state` (2: opening m, opening
    rate m/s).
    """

    def __init__(self, config: GripperDriver, initial_opening: float,
                 period: float = 0.001):
        super().__init__()
        if not 0.0 <= initial_opening <= config.max_opening:
            raise ValueError(
                f"initial_gripper_opening {initial_opening} m is outside "
                f"the gripper's stroke [0, {config.max_opening}] m")
        self._config = config
        self._period = period
        self._command = self.DeclareVectorInputPort("opening_command", 1)
        self._finger_state = self.DeclareVectorInputPort("finger_state", 4)
        # State: the finger set point and its rate.
        q0 = finger_position_for_opening(initial_opening, config.max_opening)
        self._setpoint = self.DeclareDiscreteState(BasicVector([q0, 0.0]))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareStateOutputPort("finger_desired_state", self._setpoint)
        self.DeclareVectorOutputPort("gripper_state", 2, self._calc_state)

    def _update(self, context, discrete_state):
        q_setpoint = context.get_discrete_state(self._setpoint).get_value()[0]
        opening = self._command.Eval(context)[0]
        if not np.isfinite(opening):
            raise ValueError(f"gripper opening command is {opening}")
        q_target = finger_position_for_opening(opening,
                                               self._config.max_opening)
        # The opening changes at most max_speed, so each finger moves at
        # half that.
        max_step = 0.5 * self._config.max_speed * self._period
        step = float(np.clip(q_target - q_setpoint, -max_step, max_step))
        discrete_state.get_mutable_vector(self._setpoint).SetFromVector(
            [q_setpoint + step, step / self._period])

    def _calc_state(self, context, output):
        q_left, q_right, v_left, v_right = self._finger_state.Eval(context)
        output.SetFromVector([
            opening_for_finger_positions(q_left, q_right,
                                         self._config.max_opening),
            -(v_left + v_right)])
