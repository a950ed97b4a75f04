"""Tests of the hardware station's parts (hardware_station.py,
lcm_gripper.py) and of the FR3 hardware scenarios, in-process on memq://.
The loopback against a simulated robot is in test_hardware_loopback.py."""

import time
import unittest
import zlib

import numpy as np
from drake import (
    lcmt_image,
    lcmt_image_array,
    lcmt_panda_command,
    lcmt_panda_status,
)
from pydrake.lcm import DrakeLcm, DrakeLcmParams
from pydrake.math import RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.lcm import LcmSubscriberSystem
from pydrake.systems.sensors import (
    ImageDepth32F,
    ImageRgba8U,
    LcmImageArrayToImages,
)

from novaplan_drake.hardware_station import (
    InitializeWithMeasuredState,
    MakeHardwareStation,
    PandaCommandPublisher,
    PandaStatusMonitor,
    RgbdImageCheck,
    controller_compensates_gravity,
)
from novaplan_drake.lcm_gripper import (
    opening_from_robotiq_position,
    robotiq_force_request,
    robotiq_position_request,
    robotiq_speed_request,
)
from novaplan_drake.scenario import ScenarioError, load_scenario
from novaplan_drake.station import MakeArmControlModel, MakeStation


def hardware_scenario(name="FR3Hardware", text="{}"):
    """A hardware.yaml scenario whose buses are memq:// (no network)."""
    scenario = load_scenario(filename="hardware.yaml", scenario_name=name,
                             scenario_text=text)
    scenario.lcm_buses = {"default": DrakeLcmParams(lcm_url="memq://")}
    scenario.hardware_interface.arm.status_wait_timeout = 0.0
    scenario.hardware_interface.gripper.status_wait_timeout = 0.0
    for camera in scenario.hardware_interface.cameras.values():
        camera.wait_timeout = 0.0
    return scenario


class TestHardwareScenarios(unittest.TestCase):
    def test_scenarios_load(self):
        """Both FR3 scenarios load, with hardware: true and their modes."""
        for name, mode in (("FR3Hardware", "torque"),
                           ("FR3HardwarePosition", "position")):
            scenario = load_scenario(filename="hardware.yaml",
                                     scenario_name=name)
            self.assertTrue(scenario.hardware)
            self.assertEqual(scenario.hardware_interface.arm.control_mode,
                             mode)
            self.assertEqual(
                scenario.hardware_interface.gripper.status_wait_timeout, 5.0)
            self.assertTrue(scenario.safety.enabled)

    def test_real_bus_is_only_in_the_yaml(self):
        """The YAML names the robot's udpm bus; the tests replace it."""
        scenario = load_scenario(filename="hardware.yaml",
                                 scenario_name="FR3Hardware")
        self.assertTrue(
            scenario.lcm_buses["default"].lcm_url.startswith("udpm://"))
        self.assertEqual(hardware_scenario().lcm_buses["default"].lcm_url,
                         "memq://")

    def test_calibration_matches_the_model(self):
        """The YAML's nominal X_WC is the camera's pose in the station's
        models (a constants-vs-model check, as hardware_sim's tests do)."""
        scenario = hardware_scenario()
        scenario.hardware = False
        station = MakeStation(scenario)
        X_WC_model = station.GetOutputPort(
            "scene_camera.body_pose_in_world").Eval(
                station.CreateDefaultContext())
        X_WC_yaml = scenario.hardware_interface.cameras[
            "scene_camera"].X_WC.GetDeterministicValue()
        np.testing.assert_allclose(X_WC_yaml.translation(),
                                   X_WC_model.translation(), atol=1e-6)
        angle = (X_WC_yaml.rotation().inverse()
                 @ X_WC_model.rotation()).ToAngleAxis().angle()
        self.assertLess(angle, np.deg2rad(0.01))

    def test_bad_control_mode_is_named(self):
        """An unknown control mode names the field and the value."""
        scenario = hardware_scenario(
            text="{hardware_interface: {arm: {control_mode: velocity}}}")
        with self.assertRaisesRegex(ScenarioError,
                                    "control_mode.*'velocity'"):
            MakeHardwareStation(scenario, lcm=DrakeLcm("memq://"))

    def test_camera_without_calibration_is_named(self):
        """A scenario camera with no hardware entry (no X_WC) is named."""
        scenario = hardware_scenario()
        scenario.hardware_interface.cameras = {}
        with self.assertRaisesRegex(ScenarioError,
                                    r"cameras \['scene_camera'\] have no"):
            MakeHardwareStation(scenario, lcm=DrakeLcm("memq://"))

    def test_safety_cannot_be_disabled_on_hardware(self):
        """safety.enabled: false is refused with hardware: true."""
        scenario = hardware_scenario(text="{safety: {enabled: false}}")
        with self.assertRaisesRegex(ScenarioError, "safety.enabled"):
            MakeHardwareStation(scenario, lcm=DrakeLcm("memq://"))

    def test_unknown_bus_is_named(self):
        """An LCM bus name that lcm_buses lacks is named."""
        scenario = hardware_scenario(
            text="{hardware_interface: {arm: {lcm_bus: robot}}}")
        with self.assertRaisesRegex(ScenarioError, "LCM bus 'robot'"):
            MakeHardwareStation(scenario)


class TestHardwareStation(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.scenario = hardware_scenario()
        cls.station = MakeHardwareStation(cls.scenario,
                                          lcm=DrakeLcm("memq://"))

    def test_same_port_names_as_the_simulated_station(self):
        """Every port of the simulated station the stack and planner use
        exists on the hardware station."""
        sim_scenario = hardware_scenario()
        sim_scenario.hardware = False
        sim = MakeStation(sim_scenario)
        ground_truth = {"query_object", "body_poses"}
        for i in range(sim.num_input_ports()):
            name = sim.get_input_port(i).get_name()
            self.assertTrue(self.station.HasInputPort(name), name)
        for i in range(sim.num_output_ports()):
            name = sim.get_output_port(i).get_name()
            if name not in ground_truth:
                self.assertTrue(self.station.HasOutputPort(name), name)
                self.assertEqual(
                    self.station.GetOutputPort(name).get_data_type(),
                    sim.GetOutputPort(name).get_data_type(), name)
        for name in ground_truth:
            self.assertFalse(self.station.HasOutputPort(name), name)
        self.assertFalse(self.station.HasSubsystemNamed("plant"))

    def test_make_station_dispatches_on_hardware(self):
        """MakeStation builds the hardware station when hardware: true."""
        station = MakeStation(self.scenario)
        self.assertTrue(station.HasSubsystemNamed("fr3.command_publisher"))
        self.assertTrue(station.HasOutputPort("fr3.status_ok"))

    def test_position_mode_takes_positions(self):
        """In position mode the station's arm input is fr3.position."""
        station = MakeHardwareStation(hardware_scenario("FR3HardwarePosition"),
                                      lcm=DrakeLcm("memq://"))
        self.assertTrue(station.HasInputPort("fr3.position"))
        self.assertFalse(station.HasInputPort("fr3.actuation"))

    def test_control_model_without_a_plant(self):
        """The controller's model comes from the directives on hardware and
        equals the simulated station's."""
        sim_scenario = hardware_scenario()
        sim_scenario.hardware = False
        hardware = MakeArmControlModel(self.scenario, self.station)
        simulated = MakeArmControlModel(sim_scenario,
                                        MakeStation(sim_scenario))
        contexts = [model.plant.CreateDefaultContext()
                    for model in (hardware, simulated)]
        for model, context in zip((hardware, simulated), contexts):
            model.plant.SetPositions(context,
                                     self.scenario.initial_arm_positions)
        np.testing.assert_allclose(
            hardware.plant.CalcMassMatrix(contexts[0]),
            simulated.plant.CalcMassMatrix(contexts[1]), atol=1e-12)

    def test_gravity_is_left_to_fci_in_torque_mode(self):
        """The controller adds gravity in simulation, not on hardware,
        unless the driver removes its own estimate."""
        sim_scenario = hardware_scenario()
        sim_scenario.hardware = False
        self.assertTrue(controller_compensates_gravity(sim_scenario))
        self.assertFalse(controller_compensates_gravity(self.scenario))
        removes = hardware_scenario(text=(
            "{hardware_interface: {arm: {driver_removes_gravity: true}}}"))
        self.assertTrue(controller_compensates_gravity(removes))

    def test_no_status_times_out_with_a_clear_error(self):
        """Starting with no driver on the bus fails, naming the port."""
        builder = DiagramBuilder()
        builder.AddNamedSystem("station", MakeHardwareStation(
            self.scenario, lcm=DrakeLcm("memq://")))
        diagram = builder.Build()
        station = diagram.GetSubsystemByName("station")
        context = diagram.CreateDefaultContext()
        for name, size in (("fr3.actuation", 7), ("gripper.position", 1)):
            station.GetInputPort(name).FixValue(
                station.GetMyMutableContextFromRoot(context), np.zeros(size))
        simulator = Simulator(diagram, context)
        with self.assertRaisesRegex(RuntimeError, "fr3.status_ok"):
            InitializeWithMeasuredState(simulator, station, timeout=0.05)


class TestPandaCommandPublisher(unittest.TestCase):
    def setUp(self):
        self.lcm = DrakeLcm("memq://")
        self.received = []
        self.subscription = self.lcm.Subscribe(
            channel="PANDA_COMMAND", handler=lambda data:
            self.received.append(lcmt_panda_command.decode(data)))
        self.dut = PandaCommandPublisher(lcm=self.lcm,
                                         channel="PANDA_COMMAND",
                                         control_mode="torque", period=0.001)
        self.context = self.dut.CreateDefaultContext()
        self.tau = np.arange(7, dtype=float)
        self.dut.GetInputPort("torque").FixValue(self.context, self.tau)

    def _publish(self, status_ok):
        self.dut.GetInputPort("status_ok").FixValue(self.context,
                                                    [status_ok])
        self.dut.ForcedPublish(self.context)
        self.lcm.HandleSubscriptions(0)

    def test_command_is_stamped_with_the_wall_clock(self):
        """The torque command carries the wall clock, not diagram time
        (drake-franka-driver drops commands off its clock)."""
        self.context.SetTime(0.5)
        before = time.time() * 1e6
        self._publish(1.0)
        after = time.time() * 1e6
        (message,) = self.received
        self.assertTrue(before <= message.utime <= after)
        self.assertEqual(message.control_mode_expected,
                         lcmt_panda_status.CONTROL_MODE_TORQUE)
        self.assertEqual((message.num_joint_position,
                          message.num_joint_velocity,
                          message.num_joint_torque), (0, 0, 7))
        np.testing.assert_allclose(message.joint_torque, self.tau)

    def test_nothing_before_a_status_then_a_stop_when_it_goes_stale(self):
        """No command without a fresh status; after commanding, a stale
        status sends one expired command (utime 0) so the driver drops its
        last command at once."""
        self._publish(0.0)
        self.assertEqual(self.received, [])
        self._publish(1.0)
        self._publish(0.0)
        self.assertEqual(len(self.received), 2)
        stop = self.received[1]
        self.assertEqual(stop.utime, 0)
        self.assertEqual(stop.num_joint_torque, 7)
        np.testing.assert_allclose(stop.joint_torque, np.zeros(7))

    def test_non_finite_command_is_not_sent(self):
        """A NaN torque never reaches the bus."""
        bad = self.tau.copy()
        bad[2] = np.nan
        self.dut.GetInputPort("torque").FixValue(self.context, bad)
        with self.assertLogs("novaplan_drake.hardware_station", "ERROR"):
            self._publish(1.0)
        self.assertEqual(self.received, [])


class TestPandaStatusMonitor(unittest.TestCase):
    def test_status_freshness(self):
        """status_ok is 0 before a status, 1 while new ones arrive, 0 once
        none has arrived for max_age."""
        dut = PandaStatusMonitor(period=0.001, max_age=0.01)
        context = dut.CreateDefaultContext()
        status = lcmt_panda_status()

        def step(time, utime=None):
            if utime is not None:
                status.num_joints, status.utime = 7, utime
            dut.GetInputPort("status").FixValue(context, status)
            context.SetTime(time)
            dut.ExecuteForcedEvents(context, publish=False)
            return dut.GetOutputPort("status_ok").Eval(context)[0]

        self.assertEqual(step(0.0), 0.0)
        self.assertEqual(step(0.001, utime=5), 1.0)
        self.assertEqual(step(0.005), 1.0)
        with self.assertLogs("novaplan_drake.hardware_station", "WARNING"):
            self.assertEqual(step(0.012), 0.0)
        self.assertEqual(step(0.013, utime=6), 1.0)


class TestImages(unittest.TestCase):
    def _check(self, color_size, depth_size):
        dut = RgbdImageCheck(camera_name="scene_camera", channel="IMAGES",
                             width=4, height=3)
        context = dut.CreateDefaultContext()
        depth = ImageDepth32F(*depth_size)
        depth.mutable_data[:] = 1.0
        if depth_size[0]:
            depth.mutable_data[0, 0, 0] = 0.0
        dut.GetInputPort("color").FixValue(context, ImageRgba8U(*color_size))
        dut.GetInputPort("depth").FixValue(context, depth)
        return dut, context

    def test_holes_become_nan(self):
        """A RealSense hole (depth 0) is NaN, as in simulation."""
        dut, context = self._check((4, 3), (4, 3))
        depth = dut.GetOutputPort("depth_image").Eval(context).data
        self.assertTrue(np.isnan(depth[0, 0, 0]))
        self.assertEqual(np.count_nonzero(np.isnan(depth)), 1)

    def test_before_the_first_frame(self):
        """Before any frame: black RGB and all-NaN depth of the right size."""
        dut, context = self._check((0, 0), (0, 0))
        rgb = dut.GetOutputPort("rgb_image").Eval(context)
        depth = dut.GetOutputPort("depth_image").Eval(context)
        self.assertEqual((rgb.width(), rgb.height()), (4, 3))
        self.assertTrue(np.all(np.isnan(depth.data)))

    def test_unaligned_depth_is_named(self):
        """Depth of another size than the colour image raises, naming the
        camera and both sizes."""
        dut, context = self._check((4, 3), (8, 6))
        with self.assertRaisesRegex(RuntimeError,
                                    "scene_camera.*4x3 and depth 8x6"):
            dut.GetOutputPort("depth_image").Eval(context)

    def test_depth_must_be_compressed(self):
        """Drake 1.51.1's LcmImageArrayToImages decodes zlib depth right and
        uncompressed depth wrongly: why the camera bridge must compress.
        (If the uncompressed half fails, Drake fixed it.)"""
        lcm = DrakeLcm("memq://")
        builder = DiagramBuilder()
        subscriber = builder.AddSystem(LcmSubscriberSystem.Make(
            channel="IMAGES", lcm_type=lcmt_image_array, lcm=lcm,
            use_cpp_serializer=True))
        decoder = builder.AddSystem(LcmImageArrayToImages())
        builder.Connect(subscriber.get_output_port(),
                        decoder.image_array_t_input_port())
        diagram = builder.Build()
        depth = np.linspace(0.5, 2.0, 12, dtype=np.float32)

        def decoded(compress):
            image = lcmt_image()
            image.width, image.height, image.row_stride = 4, 3, 16
            image.pixel_format = lcmt_image.PIXEL_FORMAT_DEPTH
            image.channel_type = lcmt_image.CHANNEL_TYPE_FLOAT32
            image.compression_method = (
                lcmt_image.COMPRESSION_METHOD_ZLIB if compress
                else lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED)
            image.data = (zlib.compress(depth.tobytes()) if compress
                          else depth.tobytes())
            image.size = len(image.data)
            message = lcmt_image_array()
            message.num_images, message.images = 1, [image]
            lcm.Publish(channel="IMAGES", buffer=message.encode())
            lcm.HandleSubscriptions(0)
            simulator = Simulator(diagram)
            simulator.AdvanceTo(0.001)
            return decoder.depth_image_output_port().Eval(
                decoder.GetMyContextFromRoot(
                    simulator.get_context())).data.reshape(-1)

        np.testing.assert_allclose(decoded(True), depth)
        self.assertFalse(np.allclose(decoded(False), depth))


class TestRobotiqMapping(unittest.TestCase):
    def test_position_register(self):
        """Open is 0, closed 255, and the mapping inverts."""
        self.assertEqual(robotiq_position_request(0.085), 0)
        self.assertEqual(robotiq_position_request(0.0), 255)
        self.assertEqual(robotiq_position_request(0.2), 0)  # clamped
        for opening in (0.0, 0.02, 0.05, 0.085):
            register = robotiq_position_request(opening)
            self.assertAlmostEqual(opening_from_robotiq_position(register),
                                   opening, delta=0.085 / 255)

    def test_force_and_speed_registers(self):
        """Force 20-235 N and speed 20-150 mm/s span 0-255."""
        self.assertEqual(robotiq_force_request(20.0), 0)
        self.assertEqual(robotiq_force_request(235.0), 255)
        self.assertEqual(robotiq_force_request(5.0), 0)
        self.assertEqual(robotiq_speed_request(0.15), 255)
        self.assertEqual(robotiq_speed_request(0.02), 0)


if __name__ == "__main__":
    unittest.main()
