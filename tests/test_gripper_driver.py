"""Tests of the gripper's position driver through Drake's harness."""

import unittest

import numpy as np

from novaplan_drake.gripper import (
    GripperPositionDriver,
    finger_position_for_opening,
    opening_for_finger_positions,
)
from novaplan_drake.scenario import GripperDriver


class TestGripperPositionDriver(unittest.TestCase):
    def _make(self, initial_opening=0.085):
        config = GripperDriver(max_speed=0.1)
        dut = GripperPositionDriver(config, initial_opening, period=0.001)
        context = dut.CreateDefaultContext()
        dut.GetInputPort("finger_state").FixValue(context,
                                                  [0.01, 0.01, 0.0, 0.0])
        return dut, context

    def test_opening_conversions(self):
        """Open is q = 0, closed is q = 0.0425, and the two maps invert."""
        self.assertAlmostEqual(finger_position_for_opening(0.085, 0.085), 0)
        self.assertAlmostEqual(finger_position_for_opening(0.0, 0.085),
                               0.0425)
        q = finger_position_for_opening(0.03, 0.085)
        self.assertAlmostEqual(opening_for_finger_positions(q, q, 0.085),
                               0.03)
        # Commands beyond the stroke are clipped to it.
        self.assertAlmostEqual(finger_position_for_opening(0.2, 0.085), 0)

    def test_state_output_reports_opening(self):
        """gripper_state is the opening from the finger positions."""
        dut, context = self._make()
        opening, rate = dut.GetOutputPort("gripper_state").Eval(context)
        self.assertAlmostEqual(opening, 0.065)
        self.assertAlmostEqual(rate, 0.0)

    def test_setpoint_is_rate_limited(self):
        """One update moves the set point by at most max_speed/2 * period."""
        dut, context = self._make()
        dut.GetInputPort("opening_command").FixValue(context, [0.0])
        update = dut.EvalUniquePeriodicDiscreteUpdate(context)
        q_desired, v_desired = update.get_vector(0).get_value()
        self.assertAlmostEqual(q_desired, 0.5 * 0.1 * 0.001)
        self.assertAlmostEqual(v_desired, 0.05)

    def test_setpoint_reaches_the_command(self):
        """Repeated updates reach the commanded opening and stop there."""
        dut, context = self._make()
        dut.GetInputPort("opening_command").FixValue(context, [0.05])
        for _ in range(600):
            update = dut.EvalUniquePeriodicDiscreteUpdate(context)
            context.SetDiscreteState(update.get_vector(0).get_value())
        q_desired, v_desired = context.get_discrete_state_vector().get_value()
        self.assertAlmostEqual(q_desired, 0.0175)
        self.assertAlmostEqual(v_desired, 0.0)

    def test_bad_initial_opening_is_named(self):
        """An initial opening beyond the stroke is refused with its value."""
        with self.assertRaisesRegex(ValueError, "0.1 m is outside"):
            GripperPositionDriver(GripperDriver(), 0.1)

    def test_nan_command_is_refused(self):
        """A NaN opening command raises instead of moving the fingers."""
        dut, context = self._make()
        dut.GetInputPort("opening_command").FixValue(context, [np.nan])
        with self.assertRaisesRegex(ValueError, "nan"):
            dut.EvalUniquePeriodicDiscreteUpdate(context)


if __name__ == "__main__":
    unittest.main()
