"""Tests of the command filter, torque filter and watchdog (safety.py),
through Drake's harness: CreateDefaultContext, FixValue, Eval/CalcOutput
and forced events."""

import logging
import unittest

import numpy as np
from arm_fixtures import make_model
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from novaplan_drake.safety import (
    ArmSafetyLimits,
    CommandSafetyFilter,
    FilterMode,
    TorqueSafetyFilter,
    TrackingHeartbeat,
    check_safety_config,
)
from novaplan_drake.diff_ik_source import TrackingState
from novaplan_drake.scenario import (
    FR3_Q_READY,
    SafetyConfig,
    ScenarioError,
    WorkspaceBox,
)

Q_READY = np.array(FR3_Q_READY)
ZERO = np.zeros(7)


def _tcp_position(model, q):
    plant = model.plant
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    return plant.CalcRelativeTransform(context, plant.world_frame(),
                                       model.tcp_frame()).translation()


class TestSafetyConfig(unittest.TestCase):
    def test_defaults_are_valid(self):
        """The schema's defaults pass the checks."""
        check_safety_config(SafetyConfig())

    def test_bad_fields_are_named(self):
        """A bad value names its field and the value."""
        cases = [
            (SafetyConfig(period=0.0), "safety.period"),
            (SafetyConfig(joint_velocity_fraction=1.5),
             "safety.joint_velocity_fraction"),
            (SafetyConfig(workspace=WorkspaceBox(lower=[0, 0])),
             r"safety.workspace.lower must have 3"),
            (SafetyConfig(workspace=WorkspaceBox(lower=[0, 0, 2])),
             r"safety.workspace.lower \[0.0, 0.0, 2.0\] must be below"),
            (SafetyConfig(watchdog_timeout=-1), "safety.watchdog_timeout"),
        ]
        for config, pattern in cases:
            with self.assertRaisesRegex(ScenarioError, pattern):
                check_safety_config(config)


class TestArmSafetyLimits(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.model = make_model()
        cls.limits = ArmSafetyLimits(cls.model, SafetyConfig(
            report_torque_rate=True))

    def _check(self, q, v=ZERO, q_previous=None, q_measured=None):
        q = np.asarray(q, float)
        return self.limits.check_joint_command(
            q, np.asarray(v, float),
            q if q_previous is None else q_previous,
            q if q_measured is None else q_measured, 0.001)

    def test_ready_posture_at_rest_passes(self):
        """A still command at the ready posture breaks no limit."""
        self.assertEqual(self._check(Q_READY), [])

    def test_joint_position_limit_names_joint_and_value(self):
        """fr3_joint4 above its upper limit is refused by name and value."""
        q = Q_READY.copy()
        q[3] = -0.1
        refusals = self._check(q, q_previous=Q_READY, q_measured=Q_READY)
        position = [r for r in refusals if r.limit == "position"]
        self.assertEqual(len(position), 1)
        self.assertEqual(position[0].where, "fr3_joint4")
        self.assertIn("fr3_joint4 position -0.1000 rad is beyond [-3.0371, "
                      "-0.1568] rad", position[0].describe())

    def test_joint_velocity_limit(self):
        """A declared joint speed above the URDF limit is refused."""
        v = ZERO.copy()
        v[4] = 6.0  # fr3_joint5's limit is 5.26 rad/s
        refusals = self._check(Q_READY, v)
        self.assertIn(("velocity", "fr3_joint5"),
                      [(r.limit, r.where) for r in refusals])

    def test_step_from_last_safe_command(self):
        """A jump larger than v_max * dt is refused as a step velocity."""
        q = Q_READY.copy()
        q[0] += 0.01  # 10 rad/s over 1 ms
        refusals = self._check(q, q_previous=Q_READY, q_measured=Q_READY)
        limits = {(r.limit, r.where) for r in refusals}
        self.assertIn(("velocity of the step from the last safe command",
                       "fr3_joint1"), limits)

    def test_distance_from_measured_position(self):
        """A command far from where the arm is is refused."""
        q_measured = Q_READY.copy()
        q_measured[1] += 0.3
        refusals = self._check(Q_READY, q_measured=q_measured)
        self.assertEqual([(r.limit, r.where) for r in refusals],
                         [("distance from the measured position",
                           "fr3_joint2")])

    def test_tcp_speed_limit(self):
        """Joint velocities within their limits that move the TCP faster
        than 3 m/s are refused by the Cartesian limit."""
        plant = self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, Q_READY)
        J_WT = plant.CalcJacobianSpatialVelocity(
            context, JacobianWrtVariable.kV, self.model.tcp_frame(),
            np.zeros(3), plant.world_frame(), plant.world_frame())
        # Every joint at 99% of its limit, all pushing the TCP along y.
        v = 0.99 * plant.GetVelocityUpperLimits() * np.sign(J_WT[4])
        tcp_speed = np.linalg.norm(J_WT[3:] @ v)
        refusals = self._check(Q_READY, v)
        self.assertGreater(tcp_speed, 3.0)
        self.assertEqual({r.where for r in refusals}, {"TCP"})
        (translational,) = [r for r in refusals
                            if r.limit == "translational speed"]
        self.assertAlmostEqual(translational.value, tcp_speed)
        self.assertIn("rotational speed",
                      {r.limit for r in refusals})

    def test_workspace_box(self):
        """A TCP outside the workspace box is refused on that axis."""
        limits = ArmSafetyLimits(self.model, SafetyConfig(
            workspace=WorkspaceBox(lower=[-0.9, -0.9, 0.5],
                                   upper=[0.9, 0.9, 1.3])))
        refusals = limits.check_joint_command(Q_READY, ZERO, Q_READY,
                                              Q_READY, 0.001)
        self.assertEqual([(r.limit, r.where) for r in refusals],
                         [("position z (workspace box)", "TCP")])
        self.assertAlmostEqual(refusals[0].value,
                               _tcp_position(self.model, Q_READY)[2])

    def test_non_finite_command(self):
        """NaN in a command is refused before any other check."""
        q = Q_READY.copy()
        q[2] = np.nan
        (refusal,) = self._check(q, q_previous=Q_READY, q_measured=Q_READY)
        self.assertEqual((refusal.limit, refusal.where),
                         ("command value", "fr3_joint3"))

    def test_torque_limits_and_rate(self):
        """Torques are clipped to the effort limits and rate-limited."""
        previous = np.zeros(7)
        request = np.array([0.5, 100, 0, 0, 0, 0, -20.0])
        sent, refusals = self.limits.limit_torque(request, previous, 0.001)
        # 1000 N m/s over 1 ms: at most 1 N m per step.
        np.testing.assert_allclose(sent, [0.5, 1, 0, 0, 0, 0, -1])
        found = {(r.limit, r.where) for r in refusals}
        self.assertEqual(found, {("torque", "fr3_joint2"),
                                 ("torque", "fr3_joint7"),
                                 ("torque rate", "fr3_joint2"),
                                 ("torque rate", "fr3_joint7")})


class TestCommandSafetyFilter(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.model = make_model()

    def setUp(self):
        self.dut = CommandSafetyFilter(self.model, SafetyConfig())
        self.context = self.dut.CreateDefaultContext()

    def _fix(self, q, v=ZERO, q_measured=Q_READY, heartbeat=None,
             ready=None):
        dut, context = self.dut, self.context
        dut.GetInputPort("q_desired").FixValue(context, q)
        dut.GetInputPort("v_desired").FixValue(context, v)
        dut.GetInputPort("a_desired").FixValue(context, ZERO)
        dut.GetInputPort("state_estimated").FixValue(
            context, np.concatenate([q_measured, ZERO]))
        if heartbeat is not None:
            dut.GetInputPort("heartbeat").FixValue(context, [heartbeat])
        if ready is not None:
            dut.GetInputPort("robot_ready").FixValue(context, [ready])

    def _initialize(self):
        # The initialization event latches the measured position.
        self.dut.ExecuteInitializationEvents(self.context)

    def _step(self, time):
        self.context.SetTime(time)
        self.dut.ExecuteForcedEvents(self.context, publish=False)

    def _output(self, name):
        return self.dut.GetOutputPort(name).Eval(self.context)

    def test_ports(self):
        """The filter's ports have the sizes of the arm."""
        dut = self.dut
        self.assertEqual(dut.GetInputPort("state_estimated").size(), 14)
        for name in ("q_desired", "v_desired", "a_desired"):
            self.assertEqual(dut.GetInputPort(name).size(), 7)
            self.assertEqual(dut.GetOutputPort(name).size(), 7)
        self.assertEqual(dut.GetOutputPort("refusal_count").size(), 1)

    def test_safe_command_passes_through(self):
        """A safe command comes out unchanged, with no refusal."""
        self._fix(Q_READY)
        self._initialize()
        q = Q_READY + 1e-4
        v = np.full(7, 0.1)
        self._fix(q, v)
        output = self.dut.AllocateOutput()
        self.dut.CalcOutput(self.context, output)
        np.testing.assert_allclose(output.get_vector_data(0).get_value(), q)
        np.testing.assert_allclose(output.get_vector_data(1).get_value(), v)
        self.assertEqual(self._output("mode")[0], FilterMode.PASS)

    def test_refusal_holds_last_safe_and_is_counted_and_logged(self):
        """An out-of-limit command is refused, the last safe position is
        held with zero velocity, the refusal is counted and logged."""
        self._fix(Q_READY)
        self._initialize()
        q_safe = Q_READY + 1e-4
        self._fix(q_safe)
        self._step(0.001)
        bad = q_safe.copy()
        bad[3] = 0.2  # fr3_joint4 beyond its upper limit
        self._fix(bad, np.full(7, 0.1))
        with self.assertLogs("novaplan_drake.safety", "WARNING") as logs:
            self._step(0.002)
        np.testing.assert_allclose(self._output("q_desired"), q_safe)
        np.testing.assert_allclose(self._output("v_desired"), ZERO)
        self.assertEqual(self._output("mode")[0], FilterMode.REFUSED)
        self.assertEqual(self._output("refusal_count")[0], 1)
        self.assertIn("fr3_joint4 position 0.2000 rad is beyond",
                      logs.output[0])
        self.assertIn("holding the last safe position", logs.output[0])

    def test_repeated_refusals_are_counted_but_logged_once_a_second(self):
        """A held refusal counts every period but logs at most once a
        second, with the count of the repeats."""
        self._fix(Q_READY)
        self._initialize()
        bad = Q_READY.copy()
        bad[3] = 0.2
        self._fix(bad)
        with self.assertLogs("novaplan_drake.safety", "WARNING") as logs:
            for k in range(1, 1502):
                self._step(k * 0.001)
        self.assertEqual(self._output("refusal_count")[0], 1501)
        self.assertEqual(len(logs.output), 2)
        self.assertIn("similar refusals in the last 1.0 s", logs.output[1])

    def test_watchdog_holds_when_heartbeat_stalls(self):
        """With the heartbeat frozen past the timeout, position is held
        even though the command itself is safe."""
        self._fix(Q_READY, heartbeat=0.0)
        self._initialize()
        q = Q_READY.copy()
        for k in range(1, 11):  # the heartbeat advances: commands pass
            q = Q_READY + 1e-4 * k
            self._fix(q, heartbeat=k * 0.001)
            self._step(k * 0.001)
            self.assertEqual(self._output("mode")[0], FilterMode.PASS)
        with self.assertLogs("novaplan_drake.safety", "WARNING") as logs:
            for k in range(11, 80):  # frozen at 0.010 s
                q = q + 1e-4
                self.context.SetTime(k * 0.001)
                self._fix(q, heartbeat=0.010)
                if self._output("mode")[0] == FilterMode.PASS:
                    q_last_safe = q
                self.dut.ExecuteForcedEvents(self.context, publish=False)
        self.assertEqual(self._output("mode")[0], FilterMode.WATCHDOG)
        np.testing.assert_allclose(self._output("q_desired"), q_last_safe)
        # The command moved on by 19 steps since; the hold did not.
        self.assertAlmostEqual(q[0] - q_last_safe[0], 19e-4)
        self.assertIn("upstream heartbeat age (watchdog)", logs.output[0])
        # It trips when the age passes the 50 ms timeout.
        self.assertIn("t=0.061 s", logs.output[0])

    def test_not_ready_holds_measured_position_without_counting(self):
        """Before the hardware's status is valid the measured position is
        held and nothing counts as a refusal."""
        self._fix(np.zeros(7), ready=0.0)
        self._step(0.001)
        np.testing.assert_allclose(self._output("q_desired"), Q_READY)
        self.assertEqual(self._output("mode")[0], FilterMode.NOT_READY)
        self.assertEqual(self._output("refusal_count")[0], 0)

    def test_hold_far_from_measured_moves_to_measured(self):
        """A hold that is far from the measured position (e.g. latched
        from an empty status) becomes the measured position."""
        self._fix(np.zeros(7), q_measured=np.zeros(7))
        self._initialize()  # latches q = 0 as the last safe command
        self._fix(np.zeros(7))  # the arm really is at the ready posture
        self._step(0.001)
        self.assertEqual(self._output("mode")[0], FilterMode.REFUSED)
        np.testing.assert_allclose(self._output("q_desired"), Q_READY)

    def test_forced_update_into_scratch_state(self):
        """The latch update computes into a separate state, leaving the
        context unchanged."""
        self._fix(Q_READY)
        self._initialize()
        bad = Q_READY.copy()
        bad[0] = np.nan
        self._fix(bad)
        scratch = self.context.Clone()
        self.dut.CalcForcedUnrestrictedUpdate(
            context=self.context, state=scratch.get_mutable_state())
        self.assertEqual(self._output("refusal_count")[0], 0)
        self.assertEqual(scratch.get_discrete_state(0).get_value()[-1], 1)

    def test_periodic_timing_in_simulator(self):
        """In a Simulator the latch runs every period (1 kHz)."""
        builder = DiagramBuilder()
        dut = builder.AddSystem(CommandSafetyFilter(self.model,
                                                    SafetyConfig()))
        bad = Q_READY.copy()
        bad[3] = 0.2
        for name, value in (("q_desired", bad), ("v_desired", ZERO),
                            ("a_desired", ZERO),
                            ("state_estimated",
                             np.concatenate([Q_READY, ZERO]))):
            source = builder.AddSystem(ConstantVectorSource(value))
            builder.Connect(source.get_output_port(),
                            dut.GetInputPort(name))
        diagram = builder.Build()
        simulator = Simulator(diagram)
        logging.disable(logging.WARNING)
        try:
            simulator.AdvanceTo(0.0995)  # events at 0, 1, ..., 99 ms
        finally:
            logging.disable(logging.NOTSET)
        context = dut.GetMyContextFromRoot(simulator.get_context())
        self.assertEqual(dut.GetOutputPort("refusal_count").Eval(context)[0],
                         100)


class TestTorqueSafetyFilter(unittest.TestCase):
    def setUp(self):
        self.dut = TorqueSafetyFilter(make_model(), SafetyConfig(
            report_torque_rate=True))
        self.context = self.dut.CreateDefaultContext()

    def _request(self, tau):
        self.dut.GetInputPort("actuation_requested").FixValue(self.context,
                                                              tau)

    def _actuation(self):
        return self.dut.GetOutputPort("actuation").Eval(self.context)

    def test_first_request_latched_at_initialization(self):
        """The holding torque at t = 0 is not ramped up from zero."""
        gravity = np.array([0, -30, 0, 20, 0, 2, 0.0])
        self._request(gravity)
        self.dut.ExecuteInitializationEvents(self.context)
        np.testing.assert_allclose(self._actuation(), gravity)
        self.assertEqual(
            self.dut.GetOutputPort("mode").Eval(self.context)[0],
            FilterMode.PASS)

    def test_torque_step_is_rate_limited_counted_and_logged(self):
        """A 10 N m step goes out as 1 N m per millisecond."""
        self._request(ZERO)
        self.dut.ExecuteInitializationEvents(self.context)
        request = ZERO.copy()
        request[1] = 10.0
        self._request(request)
        sent = []
        with self.assertLogs("novaplan_drake.safety", "WARNING") as logs:
            for k in range(1, 13):
                self.context.SetTime(k * 0.001)
                sent.append(self._actuation()[1])
                self.dut.ExecuteForcedEvents(self.context, publish=False)
        np.testing.assert_allclose(sent[:10], np.arange(1, 11))
        self.assertEqual(sent[10:], [10.0, 10.0])
        self.assertEqual(
            self.dut.GetOutputPort("refusal_count").Eval(self.context)[0], 9)
        self.assertIn("fr3_joint2 torque rate 10000.0000 N m/s is beyond "
                      "1000.0000 N m/s", logs.output[0])

    def test_non_finite_torque_holds_last_safe(self):
        """A NaN torque is refused and the last safe torque is held."""
        tau = np.full(7, 2.0)
        self._request(tau)
        self.dut.ExecuteInitializationEvents(self.context)
        bad = tau.copy()
        bad[6] = np.nan
        self._request(bad)
        np.testing.assert_allclose(self._actuation(), tau)
        decision = self.dut.GetOutputPort("decision").Eval(self.context)
        self.assertEqual(decision.refusals[0].where, "fr3_joint7")

    def test_not_ready_passes_clipped_request(self):
        """Before the status is valid the request passes, clipped, and is
        latched without a rate limit."""
        self._request(ZERO)
        self.dut.ExecuteInitializationEvents(self.context)
        self.dut.GetInputPort("robot_ready").FixValue(self.context, [0.0])
        request = np.array([200, 5, 0, 0, 0, 0, 0.0])
        self._request(request)
        np.testing.assert_allclose(self._actuation(),
                                   [87, 5, 0, 0, 0, 0, 0])


class TestTrackingHeartbeat(unittest.TestCase):
    def test_heartbeat_is_the_sample_time(self):
        """The heartbeat is the trajectory source's sample time."""
        dut = TrackingHeartbeat()
        context = dut.CreateDefaultContext()
        dut.GetInputPort("tracking").FixValue(context,
                                              TrackingState(sample_time=1.25))
        self.assertEqual(dut.GetOutputPort("heartbeat").Eval(context)[0],
                         1.25)


if __name__ == "__main__":
    unittest.main()
