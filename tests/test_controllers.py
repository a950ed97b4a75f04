"""Tests of the joint impedance controller through Drake's harness."""

import unittest

import numpy as np
from arm_fixtures import make_model
from novaplan_drake.controllers import JointImpedanceController
from novaplan_drake.scenario import FR3_Q_READY, JointImpedanceDriver

class TestArmControlModel(unittest.TestCase):
    def test_model(self):
        """The control plant has the 7 arm joints, limits and a TCP frame."""
        model = make_model()
        self.assertEqual(model.num_joints, 7)
        self.assertEqual(model.joint_names(),
                         [f"fr3_joint{i}" for i in range(1, 8)])
        np.testing.assert_allclose(model.effort_limits(),
                                   [87, 87, 87, 87, 12, 12, 12])
        plant = model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, FR3_Q_READY)
        X_WT = plant.CalcRelativeTransform(context, plant.world_frame(),
                                           model.tcp_frame())
        # The flange is at (0.3069, 0, 0.5903) pointing down; the TCP is
        # 0.154 m further along it.
        np.testing.assert_allclose(X_WT.translation(),
                                   [0.3069, 0, 0.5903 - 0.154], atol=1e-3)


class TestJointImpedanceController(unittest.TestCase):
    def setUp(self):
        self.model = make_model()
        self.dut = JointImpedanceController(self.model, JointImpedanceDriver(
            feedforward_acceleration=False))
        self.context = self.dut.CreateDefaultContext()
        self.q = np.array(FR3_Q_READY)

    def _fix(self, q, v, q_desired, v_desired):
        dut, context = self.dut, self.context
        dut.GetInputPort("state_estimated").FixValue(context,
                                                     np.concatenate([q, v]))
        dut.GetInputPort("q_desired").FixValue(context, q_desired)
        dut.GetInputPort("v_desired").FixValue(context, v_desired)

    def _gravity_compensation(self, q):
        plant = self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, q)
        return -plant.CalcGravityGeneralizedForces(context)

    def test_at_rest_on_target_outputs_gravity_compensation(self):
        """With q = q_d and v = v_d = 0 the torque is exactly -tau_g(q)."""
        zeros = np.zeros(7)
        self._fix(self.q, zeros, self.q, zeros)
        tau = self.dut.GetOutputPort("actuation").Eval(self.context)
        np.testing.assert_allclose(tau, self._gravity_compensation(self.q),
                                   atol=1e-9)
        # Gravity matters at the ready posture (shoulder, elbow).
        self.assertGreater(np.abs(tau[1]), 1.0)

    def test_stiffness_and_damping_terms(self):
        """A position and a velocity error add K dq and D dv."""
        config = JointImpedanceDriver()
        zeros = np.zeros(7)
        dq = np.full(7, 0.01)
        dv = np.full(7, 0.02)
        self._fix(self.q, zeros, self.q + dq, dv)
        # With v = 0 the Coriolis term vanishes.
        tau = self.dut.GetOutputPort("actuation").Eval(self.context)
        expected = (np.array(config.stiffness) * dq
                    + np.array(config.damping) * dv
                    + self._gravity_compensation(self.q))
        np.testing.assert_allclose(tau, expected, atol=1e-9)

    def test_coriolis_term(self):
        """With a velocity, the bias term C(q, v) v is added."""
        v = np.full(7, 0.5)
        self._fix(self.q, v, self.q, v)
        tau = self.dut.GetOutputPort("actuation").Eval(self.context)
        plant = self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, self.q)
        plant.SetVelocities(context, v)
        expected = (plant.CalcBiasTerm(context)
                    + self._gravity_compensation(self.q))
        np.testing.assert_allclose(tau, expected, atol=1e-9)

    def test_torque_is_clipped_to_effort_limits(self):
        """A huge error saturates at the model's effort limits."""
        zeros = np.zeros(7)
        self._fix(self.q, zeros, self.q + 1.0, zeros)
        tau = self.dut.GetOutputPort("actuation").Eval(self.context)
        np.testing.assert_allclose(tau, [87, 87, 87, 87, 12, 12, 12])
        unclipped = self.dut.GetOutputPort("torque_unclipped").Eval(
            self.context)
        self.assertGreater(unclipped[0], 87)

    def test_acceleration_feedforward(self):
        """With feed-forward on, M(q) a_d is added."""
        dut = JointImpedanceController(self.model, JointImpedanceDriver())
        context = dut.CreateDefaultContext()
        zeros = np.zeros(7)
        dut.GetInputPort("state_estimated").FixValue(
            context, np.concatenate([self.q, zeros]))
        dut.GetInputPort("q_desired").FixValue(context, self.q)
        dut.GetInputPort("v_desired").FixValue(context, zeros)
        a = np.linspace(0.1, 0.7, 7)
        dut.GetInputPort("a_desired").FixValue(context, a)
        tau = dut.GetOutputPort("actuation").Eval(context)
        plant = self.model.plant
        plant_context = plant.CreateDefaultContext()
        plant.SetPositions(plant_context, self.q)
        expected = (plant.CalcMassMatrix(plant_context) @ a
                    + self._gravity_compensation(self.q))
        np.testing.assert_allclose(tau, expected, atol=1e-9)

    def test_gravity_off_for_torque_mode_hardware(self):
        """compensate_gravity=False leaves gravity to the robot (FCI)."""
        dut = JointImpedanceController(self.model, JointImpedanceDriver(),
                                       compensate_gravity=False)
        context = dut.CreateDefaultContext()
        zeros = np.zeros(7)
        dut.GetInputPort("state_estimated").FixValue(
            context, np.concatenate([self.q, zeros]))
        dut.GetInputPort("q_desired").FixValue(context, self.q)
        dut.GetInputPort("v_desired").FixValue(context, zeros)
        np.testing.assert_allclose(
            dut.GetOutputPort("actuation").Eval(context), zeros, atol=1e-12)

    def test_wrong_gain_count_is_named(self):
        """Six stiffness values for a seven-joint arm are refused by name."""
        with self.assertRaisesRegex(ValueError, "stiffness has 6"):
            JointImpedanceController(self.model, JointImpedanceDriver(
                stiffness=[1.0] * 6))

    def test_ports(self):
        """The controller has the documented ports and feedthrough."""
        self.assertEqual(self.dut.GetInputPort("state_estimated").size(), 14)
        self.assertEqual(self.dut.GetOutputPort("actuation").size(), 7)
        self.assertTrue(self.dut.HasAnyDirectFeedthrough())


if __name__ == "__main__":
    unittest.main()
