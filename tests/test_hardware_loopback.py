"""Loopback tests in the style of Drake's hardware_sim: the hardware
diagram against a simulated FR3, gripper and camera that speak the same LCM
messages, in one process over memq:// (never a network address).

    hardware station + control stack  <--memq-->  MakeSimulatedHardware

The ground truth is the simulated robot's plant, read only to score.
"""

import copy
import logging
import unittest

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm, DrakeLcmParams
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmInterfaceSystem
from pydrake.systems.primitives import (
    ConstantValueSource,
    ConstantVectorSource,
    LogVectorOutput,
)

from novaplan_drake.control_stack import AddArmControlStack
from novaplan_drake.controllers import JointImpedanceController
from novaplan_drake.demos.pick_place import keyframe_trajectory
from novaplan_drake.diff_ik_source import (
    StepCommand,
    solve_pose_ik,
)
from novaplan_drake.hardware_station import (
    InitializeWithMeasuredState,
    MakeHardwareStation,
    controller_compensates_gravity,
)
from novaplan_drake.safety import (
    CommandSafetyFilter,
    FilterMode,
    TorqueSafetyFilter,
)
from novaplan_drake.scenario import (
    JointImpedanceDriver,
    load_scenario,
)
from novaplan_drake.simulated_hardware import MakeSimulatedHardware
from novaplan_drake.station import MakeArmControlModel, station_plant
from novaplan_drake.types import MotionStatus

# A 17 cm TCP move in 1 s (minimum jerk) while the gripper closes to 40 mm.
MOVE = [0.1, 0.1, -0.1]
MOVE_DURATION = 1.0


def loopback_scenario(name="FR3Hardware", cameras=False):
    """A hardware.yaml scenario on memq://, not waiting at start-up."""
    scenario = load_scenario(filename="hardware.yaml", scenario_name=name)
    # N.B. Never the scenario's udpm:// bus: the tests stay in-process.
    scenario.lcm_buses = {"default": DrakeLcmParams(lcm_url="memq://")}
    interface = scenario.hardware_interface
    interface.arm.status_wait_timeout = 0.0
    interface.gripper.status_wait_timeout = 0.0
    for camera in interface.cameras.values():
        camera.wait_timeout = 0.0
    if not cameras:
        scenario.cameras = {}
        interface.cameras = {}
    return scenario


class ScriptedJointCommand(LeafSystem):
    """A test upstream: q_desired(t) from a function, and a heartbeat (its
    time) that freezes at `stall_time`, as a stalled publisher's would."""

    def __init__(self, function, stall_time=np.inf):
        super().__init__()
        self._function = function
        self._stall_time = stall_time
        for name in ("q_desired", "v_desired", "a_desired"):
            self.DeclareVectorOutputPort(
                name, 7, lambda context, output, name=name:
                output.SetFromVector(self._command(context)[name]))
        self.DeclareVectorOutputPort(
            "heartbeat", 1, lambda context, output: output.SetAtIndex(
                0, min(context.get_time(), self._stall_time)))

    def _command(self, context):
        q, v = self._function(context.get_time())
        return {"q_desired": q, "v_desired": v, "a_desired": np.zeros(7)}


class StatusRelay(LeafSystem):
    """Re-publishes the simulated robot's status from one channel to
    another until `stall_time`, then stops: a stalled status publisher."""

    def __init__(self, lcm, source, destination, period, stall_time):
        super().__init__()
        self._lcm = lcm
        self._destination = destination
        self._stall_time = stall_time
        self._latest = None
        self._subscription = lcm.Subscribe(channel=source,
                                           handler=self._on_message)
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)

    def _on_message(self, data):
        self._latest = data

    def _publish(self, context):
        if self._latest is not None and context.get_time() < self._stall_time:
            self._lcm.Publish(channel=self._destination, buffer=self._latest)


class Loopback:
    """The hardware diagram and the simulated robot on one memq bus."""

    def __init__(self, scenario, robot_scenario=None, upstream=None,
                 trajectory_offset=None, status_stall_time=None,
                 log_period=0.001):
        self.scenario = scenario
        robot_scenario = robot_scenario or scenario
        if status_stall_time is not None:
            robot_scenario = copy.deepcopy(robot_scenario)
            robot_scenario.hardware_interface.arm.status_channel = (
                "SIMULATED_PANDA_STATUS")
        self.lcm = DrakeLcm("memq://")
        builder = DiagramBuilder()
        builder.AddNamedSystem("lcm_interface", LcmInterfaceSystem(self.lcm))
        # N.B. The stamp tolerance is loose: on a loaded test machine the
        # wall clock runs far ahead of the simulation between two steps.
        self.robot = builder.AddNamedSystem(
            "simulated_hardware", MakeSimulatedHardware(
                robot_scenario, self.lcm, stamp_tolerance=2.0))
        self.station = builder.AddNamedSystem(
            "station", MakeHardwareStation(scenario, lcm=self.lcm))
        self.relay = None
        if status_stall_time is not None:
            arm = scenario.hardware_interface.arm
            self.relay = builder.AddNamedSystem("status_relay", StatusRelay(
                self.lcm, "SIMULATED_PANDA_STATUS", arm.status_channel,
                arm.command_period, status_stall_time))
        self.model = MakeArmControlModel(scenario, self.station)
        self.stack = None
        if upstream is None:
            self._add_stack(builder, trajectory_offset)
        else:
            self._add_filtered_upstream(builder, upstream)
        state = self.station.GetOutputPort("fr3.state_estimated")
        self.truth_log = LogVectorOutput(
            self.robot.GetOutputPort("fr3.state_estimated"), builder,
            log_period)
        self.measured_log = LogVectorOutput(state, builder, log_period)
        self.command_log = LogVectorOutput(self.q_desired, builder,
                                           log_period)
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()

    def _add_stack(self, builder, offset):
        stack = AddArmControlStack(builder, self.station, self.scenario,
                                   model=self.model)
        self.stack = stack
        self.safety_filter = stack.safety_filter
        self.q_desired = stack.trajectory_source.GetOutputPort("q_desired")
        plant = self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, self.scenario.initial_arm_positions)
        X_start = plant.CalcRelativeTransform(context, plant.world_frame(),
                                              self.model.tcp_frame())
        self.X_goal = X_start
        if offset is not None:
            self.X_goal = RigidTransform(X_start.rotation(),
                                         X_start.translation() + offset)
        trajectory = keyframe_trajectory([(0.0, X_start, 0.085),
                                          (MOVE_DURATION, self.X_goal, 0.04)])
        source = builder.AddSystem(ConstantValueSource(
            AbstractValue.Make(trajectory)))
        command = builder.AddSystem(ConstantVectorSource(
            [float(StepCommand.EXECUTE if offset is not None
                   else StepCommand.HOLD)]))
        builder.Connect(source.get_output_port(),
                        stack.trajectory_source.GetInputPort("trajectory"))
        builder.Connect(command.get_output_port(),
                        stack.trajectory_source.GetInputPort("step_command"))

    def _add_filtered_upstream(self, builder, upstream):
        # The stack's lower half (filters, controller) under a scripted
        # upstream, so that a test can inject commands.
        scenario, model = self.scenario, self.model
        upstream = builder.AddNamedSystem("upstream", upstream)
        state = self.station.GetOutputPort("fr3.state_estimated")
        ready = self.station.GetOutputPort("fr3.status_ok")
        safety = builder.AddNamedSystem(
            "fr3.safety_filter", CommandSafetyFilter(model, scenario.safety))
        for name in ("q_desired", "v_desired", "a_desired", "heartbeat"):
            builder.Connect(upstream.GetOutputPort(name),
                            safety.GetInputPort(name))
        builder.Connect(state, safety.GetInputPort("state_estimated"))
        builder.Connect(ready, safety.GetInputPort("robot_ready"))
        controller = builder.AddNamedSystem(
            "fr3.impedance_controller", JointImpedanceController(
                model, JointImpedanceDriver(),
                compensate_gravity=controller_compensates_gravity(scenario)))
        builder.Connect(state, controller.GetInputPort("state_estimated"))
        for name in ("q_desired", "v_desired", "a_desired"):
            builder.Connect(safety.GetOutputPort(name),
                            controller.GetInputPort(name))
        torque = builder.AddNamedSystem(
            "fr3.torque_filter", TorqueSafetyFilter(model, scenario.safety))
        builder.Connect(controller.GetOutputPort("actuation"),
                        torque.GetInputPort("actuation_requested"))
        builder.Connect(ready, torque.GetInputPort("robot_ready"))
        builder.Connect(torque.GetOutputPort("actuation"),
                        self.station.GetInputPort("fr3.actuation"))
        builder.Connect(ConstantVectorSource_(builder, [0.085]),
                        self.station.GetInputPort("gripper.position"))
        self.safety_filter = safety
        self.q_desired = upstream.GetOutputPort("q_desired")

    def start(self):
        """Lets the simulated robot publish its first status, then starts
        the diagram from the measured state."""
        robot_context = self.robot.GetMyContextFromRoot(self.context)
        self.robot.ForcedPublish(robot_context)
        if self.relay is not None:
            self.lcm.HandleSubscriptions(0)
            self.relay.ForcedPublish(
                self.relay.GetMyContextFromRoot(self.context))
        InitializeWithMeasuredState(self.simulator, self.station,
                                    timeout=5.0)

    def run(self, duration):
        self.start()
        self.simulator.AdvanceTo(duration)

    def log(self, logger):
        """(times, data) of a log, one sample per time (initialization
        logs t = 0 more than once)."""
        log = logger.FindLog(self.context)
        times, data = log.sample_times(), log.data()
        keep = np.r_[times[1:] != times[:-1], True]
        return times[keep], data[:, keep]

    def true_q(self):
        return self.log(self.truth_log)[1][:7]

    def true_tcp(self):
        """The simulated robot's TCP position (ground truth)."""
        plant = station_plant(self.robot.GetSubsystemByName("station"))
        plant_context = plant.GetMyContextFromRoot(self.context)
        frame = plant.GetFrameByName("robotiq_tcp")
        return plant.CalcRelativeTransform(
            plant_context, plant.world_frame(), frame).translation()

    def model_tcp(self, q):
        plant = self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, q)
        return plant.CalcRelativeTransform(
            context, plant.world_frame(), self.model.tcp_frame()).translation()

    def output(self, system, name):
        return system.GetOutputPort(name).Eval(
            system.GetMyContextFromRoot(self.context))


def ConstantVectorSource_(builder, value):
    return builder.AddSystem(ConstantVectorSource(value)).get_output_port()


def _quiet():
    # The torque filter's rate-limit warnings are expected in every run.
    logging.getLogger("novaplan_drake.safety").setLevel(logging.ERROR)


def _loud():
    logging.getLogger("novaplan_drake.safety").setLevel(logging.NOTSET)


class TestTrajectoryThroughLcm(unittest.TestCase):
    def setUp(self):
        _quiet()

    def tearDown(self):
        _loud()

    def _follow(self, name):
        loopback = Loopback(loopback_scenario(name), trajectory_offset=MOVE)
        loopback.run(MOVE_DURATION + 0.5)
        tracking = loopback.output(loopback.stack.trajectory_source,
                                   "tracking")
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        times, commanded = loopback.log(loopback.command_log)
        _, truth = loopback.log(loopback.truth_log)
        _, measured = loopback.log(loopback.measured_log)
        joint_error = np.max(np.abs(commanded - truth[:7]))
        tcp_error = np.linalg.norm(loopback.true_tcp()
                                   - loopback.X_goal.translation())
        return loopback, joint_error, tcp_error, truth, measured

    def test_torque_mode_follows_the_trajectory(self):
        """Torque mode: the arm follows a 17 cm TCP move through the LCM
        path as closely as the simulated station does without LCM."""
        loopback, joint_error, tcp_error, truth, measured = self._follow(
            "FR3Hardware")
        # Measured: 5.9 mrad peak (the same move without LCM: 5.6 mrad);
        # the TCP ends within 0.01 mm of the goal.
        self.assertLess(joint_error, 0.008)
        self.assertLess(tcp_error, 5e-4)
        # The station measures the robot one status period (1 ms) late.
        np.testing.assert_allclose(measured[:, 2:], truth[:, 1:-1],
                                   atol=1e-12)
        # Every command's wall-clock stamp was accepted by the driver.
        driver = loopback.robot.GetSubsystemByName("fr3.driver")
        self.assertEqual(loopback.output(driver, "expired_count")[0], 0)
        # The gripper closed to 40 mm over the Schunk WSG messages.
        for system in (loopback.station, loopback.robot):
            opening = loopback.output(system, "gripper.state")[0]
            self.assertAlmostEqual(opening, 0.04, delta=1e-3)
        self.assertEqual(
            loopback.output(loopback.safety_filter, "refusal_count")[0], 0)

    def test_position_mode_follows_the_trajectory(self):
        """Position mode: FCI's joint impedance (simulated) tracks the
        filtered joint positions sent over LCM."""
        loopback, joint_error, tcp_error, _, _ = self._follow(
            "FR3HardwarePosition")
        self.assertIsNone(loopback.stack.controller)
        self.assertFalse(loopback.station.HasInputPort("fr3.actuation"))
        # Measured: 6.4 mrad peak; the TCP ends within 0.02 mm.
        self.assertLess(joint_error, 0.008)
        self.assertLess(tcp_error, 5e-4)


class TestRefusalsThroughLcm(unittest.TestCase):
    def setUp(self):
        self.scenario = loopback_scenario()
        self.q0 = np.array(self.scenario.initial_arm_positions)

    def test_out_of_limit_command_is_refused(self):
        """A one-period spike beyond fr3_joint4's limit is refused and
        logged, and the robot never goes there."""
        q0 = self.q0
        spike = q0.copy()
        spike[3] = 0.3  # fr3_joint4's upper limit is -0.1518 rad

        def command(time):
            q = spike if 0.1 <= time < 0.1005 else q0
            return q, np.zeros(7)

        loopback = Loopback(self.scenario,
                            upstream=ScriptedJointCommand(command))
        with self.assertLogs("novaplan_drake.safety", "WARNING") as logs:
            loopback.run(0.3)
        self.assertTrue(any("fr3_joint4 position 0.3000 rad is beyond" in line
                            for line in logs.output), logs.output)
        self.assertGreaterEqual(
            loopback.output(loopback.safety_filter, "refusal_count")[0], 1)
        # Without the filter the 0.45 rad step would have kicked the joint.
        self.assertLess(np.max(np.abs(loopback.true_q()[3] - q0[3])), 1e-3)

    def test_command_into_the_table_stops_at_the_workspace_floor(self):
        """A joint-space ramp toward a TCP 10 cm below the table top is
        refused where the TCP leaves the workspace box; the robot holds
        there."""
        loopback_model = MakeArmControlModel(
            self.scenario, MakeHardwareStation(self.scenario,
                                               lcm=DrakeLcm("memq://")))
        plant = loopback_model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, self.q0)
        X_start = plant.CalcRelativeTransform(context, plant.world_frame(),
                                              loopback_model.tcp_frame())
        p_below = X_start.translation().copy()
        p_below[2] = -0.1
        q_below = solve_pose_ik(loopback_model,
                                RigidTransform(X_start.rotation(), p_below),
                                self.q0)
        self.assertIsNotNone(q_below)
        start, duration = 0.05, 1.0

        def command(time):
            s = np.clip((time - start) / duration, 0.0, 1.0)
            v = (q_below - self.q0) / duration if 0 < s < 1 else np.zeros(7)
            return self.q0 + s * (q_below - self.q0), v

        loopback = Loopback(self.scenario,
                            upstream=ScriptedJointCommand(command))
        with self.assertLogs("novaplan_drake.safety", "WARNING") as logs:
            loopback.run(start + duration + 0.1)
        floor = self.scenario.safety.workspace.lower[2]
        self.assertTrue(any("TCP position z (workspace box)" in line
                            for line in logs.output), logs.output)
        tcp_heights = [loopback.model_tcp(q)[2] for q in
                       loopback.true_q().T]
        # The command went on to z = -0.1 m at about 0.5 m/s; the robot
        # stopped at the floor (measured: 2.1 mm below it at the worst).
        self.assertGreater(min(tcp_heights), floor - 0.004)
        self.assertLess(loopback.true_tcp()[2], floor + 0.005)
        mode = loopback.output(loopback.safety_filter, "mode")[0]
        self.assertEqual(mode, FilterMode.REFUSED)


class TestWatchdogThroughLcm(unittest.TestCase):
    def setUp(self):
        _quiet()

    def tearDown(self):
        _loud()

    def test_stalled_upstream_trips_the_watchdog(self):
        """The upstream's heartbeat freezes at 0.3 s while its command keeps
        moving: the watchdog holds the robot."""
        scenario = loopback_scenario()
        q0 = np.array(scenario.initial_arm_positions)
        speed = 0.3  # rad/s on fr3_joint1

        def command(time):
            v = np.zeros(7)
            v[0] = speed
            return q0 + v * time, v

        loopback = Loopback(scenario, upstream=ScriptedJointCommand(
            command, stall_time=0.3))
        loopback.run(0.8)
        times, _ = loopback.log(loopback.truth_log)
        q1 = loopback.true_q()[0]
        self.assertEqual(loopback.output(loopback.safety_filter, "mode")[0],
                         FilterMode.WATCHDOG)
        # It trips after the 50 ms timeout; from then on the robot holds
        # (measured: it stops within 4 mrad) while the command moves on.
        tripped = q1[np.searchsorted(times, 0.36)]
        self.assertLess(np.max(np.abs(q1[times > 0.36] - tripped)), 0.01)
        self.assertAlmostEqual(q1[-1], q0[0] + speed * 0.35, delta=0.01)
        # The stale command ended 0.13 rad further on.
        self.assertGreater(q0[0] + speed * 0.8 - q1[-1], 0.1)

    def test_stalled_status_stops_commands(self):
        """The robot's status stops at 0.3 s: the station stops sending
        commands, the driver's command expiry takes over and the robot
        stops moving."""
        scenario = loopback_scenario()
        loopback = Loopback(scenario, trajectory_offset=MOVE,
                            status_stall_time=0.3)
        with self.assertLogs("novaplan_drake.hardware_station",
                             "WARNING") as logs:
            loopback.run(0.9)
        self.assertIn("no new PANDA_STATUS", logs.output[0])
        self.assertEqual(loopback.output(loopback.station,
                                         "fr3.status_ok")[0], 0)
        times, truth = loopback.log(loopback.truth_log)
        q = truth[:7]
        # Measured: the driver's damping stops the arm within 0.1 s, after
        # 0.02 rad more at most, far from the goal it was moving to.
        speed = np.max(np.abs(truth[7:, times > 0.5]))
        self.assertLess(speed, 0.05)
        moved_after_stall = np.max(np.abs(q[:, -1] - q[:, np.searchsorted(
            times, 0.3)]))
        self.assertLess(moved_after_stall, 0.05)
        self.assertGreater(np.linalg.norm(loopback.true_tcp()
                                          - loopback.X_goal.translation()),
                           0.05)
        # The stop reached the driver as an expired command.
        driver = loopback.robot.GetSubsystemByName("fr3.driver")
        self.assertGreaterEqual(loopback.output(driver, "expired_count")[0],
                                1)


class TestGravityCompensatedOnce(unittest.TestCase):
    def setUp(self):
        _quiet()

    def tearDown(self):
        _loud()

    def _hold_error(self, station_removes, driver_removes):
        scenario = loopback_scenario()
        # Arm stretched out, where gravity loads the shoulder and elbow.
        scenario.initial_arm_positions = [0.0, 0.4, 0.0, -1.6, 0.0, 2.0,
                                          0.785]
        scenario.hardware_interface.arm.driver_removes_gravity = (
            station_removes)
        robot_scenario = copy.deepcopy(scenario)
        robot_scenario.hardware_interface.arm.driver_removes_gravity = (
            driver_removes)
        loopback = Loopback(scenario, robot_scenario=robot_scenario)
        loopback.run(0.6)
        # The driver was being commanded to the end (its fallback, gravity
        # compensation and damping, would hold the arm as well).
        driver = loopback.robot.GetSubsystemByName("fr3.driver")
        received, _, receipt_time, _ = driver.GetMyContextFromRoot(
            loopback.context).get_discrete_state(0).get_value()
        self.assertEqual(received, 1.0)
        self.assertGreater(receipt_time, 0.6 - 0.005)
        q = loopback.true_q()
        return np.max(np.abs(q[:, -1] - np.array(
            scenario.initial_arm_positions)))

    def test_gravity_is_compensated_exactly_once(self):
        """Holding still: with the driver adding gravity (FCI) or removing
        its estimate first, the arm holds; compensating twice does not."""
        # Measured: 0 rad (the models agree exactly) in both cases.
        self.assertLess(self._hold_error(False, False), 1e-3)
        self.assertLess(self._hold_error(True, True), 1e-3)
        # The controller adds gravity and so does FCI: the arm is pushed
        # away by g / K (measured: 0.069 rad).
        self.assertGreater(self._hold_error(True, False), 0.01)


class TestCameraThroughLcm(unittest.TestCase):
    def test_images_and_calibration_arrive(self):
        """The simulated camera's RGB-D frames arrive over lcmt_image_array
        unchanged (depth aligned, NaN holes kept), and body_pose_in_world is
        the YAML's hand-eye calibration."""
        scenario = loopback_scenario(cameras=True)
        camera = scenario.cameras["scene_camera"].camera
        camera.width, camera.height = 160, 90
        loopback = Loopback(scenario)
        _quiet()
        try:
            loopback.run(0.15)  # frames at 0 and 0.1 s
        finally:
            _loud()
        for name in ("rgb_image", "depth_image"):
            sent = loopback.output(loopback.robot, f"scene_camera.{name}")
            received = loopback.output(loopback.station,
                                       f"scene_camera.{name}")
            self.assertEqual((received.width(), received.height()), (160, 90))
            np.testing.assert_array_equal(received.data, sent.data)
        depth = loopback.output(loopback.station, "scene_camera.depth_image")
        self.assertTrue(np.any(np.isnan(depth.data)))
        X_WC = loopback.output(loopback.station,
                               "scene_camera.body_pose_in_world")
        expected = scenario.hardware_interface.cameras[
            "scene_camera"].X_WC.GetDeterministicValue()
        np.testing.assert_allclose(X_WC.GetAsMatrix4(),
                                   expected.GetAsMatrix4())
        np.testing.assert_allclose(
            np.rad2deg(RollPitchYaw(X_WC.rotation()).vector()),
            [-119.0, 0.0, 56.3], atol=1e-9)


if __name__ == "__main__":
    unittest.main()
