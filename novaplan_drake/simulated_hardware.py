"""A simulated FR3, gripper and camera that speak the hardware's LCM.

The idea of Drake's examples/hardware_sim: a simulator for the hardware
station, with no controller of the diagram's in it. It listens for the
commands the real drivers listen for and publishes the status and images
they publish, so the hardware station cannot tell it from the real robot:

  PANDA_COMMAND (lcmt_panda_command) -> PandaCommandReceiver ->
      FrankaDriverEmulator (drake-franka-driver + FCI) -> simulated FR3
  simulated FR3 -> PandaStatusSender -> PANDA_STATUS (lcmt_panda_status)
  gripper: lcm_gripper.AddLcmGripperBridge (lcmt_schunk_wsg_*)
  cameras: rendered RGB-D -> ImageToLcmImageArrayT (zlib) -> lcmt_image_array

The loopback tests run it in one process with the hardware station, both
on one DrakeLcm("memq://").
"""

import copy
import logging
import time

import numpy as np
from drake import (
    lcmt_image_array,
    lcmt_panda_command,
    lcmt_panda_status,
)
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcmParams
from pydrake.manipulation import (
    PandaCommandReceiver,
    PandaStatusSender,
    kPandaArmNumJoints,
)
from pydrake.systems.framework import (
    Diagram,
    DiagramBuilder,
    EventStatus,
    LeafSystem,
)
from pydrake.systems.lcm import (
    ApplyLcmBusConfig,
    LcmPublisherSystem,
    LcmSubscriberSystem,
)
from pydrake.systems.primitives import (
    ConstantVectorSource,
    StateInterpolatorWithDiscreteDerivative,
)
from pydrake.systems.sensors import ImageToLcmImageArrayT, PixelType

from novaplan_drake.controllers import ArmControlModel
from novaplan_drake.hardware_station import (
    CONTROL_MODES,
    camera_channel,
    check_hardware_scenario,
)
from novaplan_drake.lcm_gripper import AddLcmGripperBridge
from novaplan_drake.scenario import (
    GripperDriver,
    JointImpedanceDriver,
    Scenario,
)
from novaplan_drake.station import (
    GRIPPER_PORT_PREFIX,
    MakeArmControlModel,
    MakeStation,
    _find_driver,
)

_logger = logging.getLogger(__name__)

# How long after its capture the simulated camera publishes a frame, s.
CAMERA_TRANSFER_DELAY = 0.001

# drake-franka-driver's damping when it has no valid torque command
# (SetGainsForJointStiffnessErrorToTorque), N m s / rad.
FRANKA_DRIVER_FALLBACK_DAMPING = np.array([37.5, 50.0, 37.5, 25.0, 5.0,
                                           3.75, 2.5])


class FrankaDriverEmulator(LeafSystem):
    """drake-franka-driver and FCI, as the simulated FR3's controller.

    Input ports:
      - `state` (2n): the simulated arm's positions and velocities.
      - `command_message` (abstract lcmt_panda_command, Python serializer):
        for the driver's checks and its command expiry.
      - `commanded_torque` (n, torque mode) or `commanded_state` (2n,
        position mode: the PandaCommandReceiver's position and its
        derivative).
    Output ports: `actuation` (n), the torque the motors apply, FCI's
    gravity compensation included; `torque_commanded` (n), the driver's
    command without it (for the status); `expired_count` (1).

    Torque mode: the command's torque, plus gravity unless the driver
    removes its own estimate first (then the two cancel). Without a fresh
    command (none yet, or none within `expire_sec` of diagram time, or one
    whose wall-clock stamp is off by more than `stamp_tolerance`) the driver
    falls back to damping and FCI still adds gravity. Position mode: FCI's
    joint impedance, modelled with the scenario's stiffness and damping
    plus gravity and Coriolis terms, tracks the latched command.
    Messages are checked as the driver checks them (the control mode and
    the array sizes); a mismatch raises, as the driver's control loop does.
    """

    def __init__(self, model: ArmControlModel, *, control_mode: str,
                 driver_removes_gravity: bool, period: float,
                 impedance: JointImpedanceDriver = JointImpedanceDriver(),
                 expire_sec: float = 0.1, stamp_tolerance: float = 0.1):
        super().__init__()
        n = model.num_joints
        self._num_joints = n
        self._mode = control_mode
        self._removes_gravity = driver_removes_gravity
        self._expire_sec = expire_sec
        self._stamp_tolerance = stamp_tolerance
        self._stiffness = np.asarray(impedance.stiffness, float)
        self._damping = np.asarray(impedance.damping, float)
        self._effort = model.effort_limits()
        self._plant = model.plant
        self._plant_context = self._plant.CreateDefaultContext()
        self._state = self.DeclareVectorInputPort("state", 2 * n)
        self._message = self.DeclareAbstractInputPort(
            "command_message", AbstractValue.Make(lcmt_panda_command()))
        if control_mode == "torque":
            self._command = self.DeclareVectorInputPort("commanded_torque",
                                                        n)
        else:
            self._command = self.DeclareVectorInputPort("commanded_state",
                                                        2 * n)
        # State: [fresh command received, its utime, diagram time of its
        # receipt, count of commands dropped for their stamps].
        self._state_index = self.DeclareDiscreteState([0.0, -1.0, 0.0, 0.0])
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareVectorOutputPort("actuation", n, self._calc_actuation)
        self.DeclareVectorOutputPort("torque_commanded", n,
                                     self._calc_torque_commanded)
        self.DeclareVectorOutputPort(
            "expired_count", 1, lambda context, output: output.SetAtIndex(
                0, context.get_discrete_state(
                    self._state_index).get_value()[3]))

    def _check_message(self, message):
        expected = (lcmt_panda_status.CONTROL_MODE_TORQUE
                    if self._mode == "torque"
                    else lcmt_panda_status.CONTROL_MODE_POSITION)
        sizes = (message.num_joint_position, message.num_joint_velocity,
                 message.num_joint_torque)
        wanted = ((0, 0, self._num_joints) if self._mode == "torque"
                  else (self._num_joints, 0, 0))
        if message.control_mode_expected != expected or sizes != wanted:
            raise RuntimeError(
                f"drake-franka-driver (--control_mode={self._mode}) would "
                f"throw on this command: control_mode_expected="
                f"{message.control_mode_expected} (wants {expected}), "
                f"(position, velocity, torque) sizes {sizes} (wants "
                f"{wanted})")

    def _update(self, context, discrete_state):
        received, last_utime, receipt_time, expired = (
            context.get_discrete_state(self._state_index).get_value())
        message = self._message.Eval(context)
        # The default (empty) message before the first one has no arrays.
        arrived = (message.num_joint_position + message.num_joint_velocity
                   + message.num_joint_torque) > 0
        if arrived and message.utime != last_utime:
            self._check_message(message)
            last_utime = message.utime
            age = abs(time.time() * 1e6 - message.utime) / 1e6
            if age > self._stamp_tolerance:
                # The driver compares the stamp with its system clock.
                expired += 1
                received = 0.0
                _logger.warning(f"simulated driver: a command stamped "
                                f"{age:.3f} s from the wall clock has "
                                f"expired; dropping the last command")
            else:
                received, receipt_time = 1.0, context.get_time()
        discrete_state.get_mutable_vector(self._state_index).SetFromVector(
            [received, last_utime, receipt_time, expired])
        return EventStatus.Succeeded()

    def _fresh(self, context) -> bool:
        received, _, receipt_time, _ = context.get_discrete_state(
            self._state_index).get_value()
        return bool(received) and (context.get_time() - receipt_time
                                   <= self._expire_sec)

    def _torques(self, context):
        """(the driver's command, FCI's gravity compensation)."""
        n = self._num_joints
        x = self._state.Eval(context)
        q, v = x[:n], x[n:]
        plant, plant_context = self._plant, self._plant_context
        plant.SetPositions(plant_context, q)
        plant.SetVelocities(plant_context, v)
        gravity = -plant.CalcGravityGeneralizedForces(plant_context)
        if self._mode == "torque":
            if not self._fresh(context):
                return -FRANKA_DRIVER_FALLBACK_DAMPING * v, gravity
            tau = np.array(self._command.Eval(context))
            if self._removes_gravity:
                tau = tau - gravity
            return tau, gravity
        desired = self._command.Eval(context)
        tau = (self._stiffness * (desired[:n] - q)
               + self._damping * (desired[n:] - v)
               + plant.CalcBiasTerm(plant_context))
        return tau, gravity

    def _calc_actuation(self, context, output):
        tau, gravity = self._torques(context)
        output.SetFromVector(np.clip(tau + gravity, -self._effort,
                                     self._effort))

    def _calc_torque_commanded(self, context, output):
        output.SetFromVector(self._torques(context)[0])


def _sim_scenario(scenario: Scenario) -> Scenario:
    # The simulated station inside must not open the hardware's buses.
    result = copy.deepcopy(scenario)
    result.hardware = False
    result.lcm_buses = {name: DrakeLcmParams(lcm_url="memq://null")
                        for name in scenario.lcm_buses}
    return result


def _add_arm(builder, scenario, station, model, lcm, *, expire_sec,
             stamp_tolerance):
    config = scenario.hardware_interface.arm
    prefix = scenario.arm_model
    n = kPandaArmNumJoints
    mode = config.control_mode
    subscriber = builder.AddNamedSystem(
        f"{prefix}.command_subscriber", LcmSubscriberSystem.Make(
            channel=config.command_channel, lcm_type=lcmt_panda_command,
            lcm=lcm, use_cpp_serializer=True))
    receiver = builder.AddNamedSystem(
        f"{prefix}.command_receiver",
        PandaCommandReceiver(n, CONTROL_MODES[mode]))
    builder.Connect(subscriber.get_output_port(),
                    receiver.get_message_input_port())
    builder.Connect(station.GetOutputPort(f"{prefix}.position_measured"),
                    receiver.get_position_measured_input_port())
    monitor = builder.AddNamedSystem(
        f"{prefix}.command_monitor_subscriber", LcmSubscriberSystem.Make(
            channel=config.command_channel, lcm_type=lcmt_panda_command,
            lcm=lcm, use_cpp_serializer=False))
    driver = scenario.model_drivers.get(prefix)
    if not isinstance(driver, JointImpedanceDriver):
        driver = JointImpedanceDriver()
    emulator = builder.AddNamedSystem(
        f"{prefix}.driver", FrankaDriverEmulator(
            model, control_mode=mode,
            driver_removes_gravity=config.driver_removes_gravity,
            period=config.command_period, impedance=driver,
            expire_sec=expire_sec, stamp_tolerance=stamp_tolerance))
    builder.Connect(station.GetOutputPort(f"{prefix}.state_estimated"),
                    emulator.GetInputPort("state"))
    builder.Connect(monitor.get_output_port(),
                    emulator.GetInputPort("command_message"))
    if mode == "torque":
        builder.Connect(receiver.get_commanded_torque_output_port(),
                        emulator.GetInputPort("commanded_torque"))
    else:
        # The driver differentiates the position commands, as FCI needs a
        # desired velocity too.
        interpolator = builder.AddNamedSystem(
            f"{prefix}.command_interpolator",
            StateInterpolatorWithDiscreteDerivative(
                n, config.command_period, suppress_initial_transient=True))
        builder.Connect(receiver.get_commanded_position_output_port(),
                        interpolator.get_input_port())
        builder.Connect(interpolator.get_output_port(),
                        emulator.GetInputPort("commanded_state"))
    builder.Connect(emulator.GetOutputPort("actuation"),
                    station.GetInputPort(f"{prefix}.actuation"))
    status = builder.AddNamedSystem(f"{prefix}.status_sender",
                                    PandaStatusSender(n))
    builder.Connect(station.GetOutputPort(f"{prefix}.position_measured"),
                    status.get_position_measured_input_port())
    builder.Connect(station.GetOutputPort(f"{prefix}.velocity_estimated"),
                    status.get_velocity_measured_input_port())
    builder.Connect(emulator.GetOutputPort("torque_commanded"),
                    status.get_torque_commanded_input_port())
    builder.Connect(emulator.GetOutputPort("actuation"),
                    status.get_torque_measured_input_port())
    zero = builder.AddNamedSystem(f"{prefix}.zero_external_torque",
                                  ConstantVectorSource(np.zeros(n)))
    builder.Connect(zero.get_output_port(),
                    status.get_torque_external_input_port())
    if mode == "position":
        builder.Connect(receiver.get_commanded_position_output_port(),
                        status.get_position_commanded_input_port())
    publisher = builder.AddNamedSystem(
        f"{prefix}.status_publisher", LcmPublisherSystem.Make(
            channel=config.status_channel, lcm_type=lcmt_panda_status,
            lcm=lcm, publish_period=config.command_period,
            use_cpp_serializer=True))
    builder.Connect(status.get_output_port(), publisher.get_input_port())


def _add_camera(builder, scenario, station, name, lcm):
    camera = scenario.cameras[name].camera
    config = scenario.hardware_interface.cameras[name]
    # The depth is zlib-compressed: Drake 1.51.1's LcmImageArrayToImages
    # decodes uncompressed depth images wrongly.
    encoder = builder.AddNamedSystem(f"{name}.image_encoder",
                                     ImageToLcmImageArrayT(do_compress=True))
    color = encoder.DeclareImageInputPort[PixelType.kRgba8U]("color")
    depth = encoder.DeclareImageInputPort[PixelType.kDepth32F]("depth")
    builder.Connect(station.GetOutputPort(f"{name}.rgb_image"), color)
    builder.Connect(station.GetOutputPort(f"{name}.depth_image"), depth)
    # A publish event at the capture time would still see the previous
    # frame (publishing precedes the updates at the same time), so each
    # frame goes out shortly after its capture, as a camera's transfer.
    publisher = builder.AddNamedSystem(
        f"{name}.image_publisher", LcmPublisherSystem.Make(
            channel=camera_channel(name, config.channel),
            lcm_type=lcmt_image_array, lcm=lcm,
            publish_period=1.0 / camera.fps,
            publish_offset=camera.capture_offset + CAMERA_TRANSFER_DELAY,
            use_cpp_serializer=True))
    builder.Connect(encoder.image_array_t_msg_output_port(),
                    publisher.get_input_port())


def MakeSimulatedHardware(scenario: Scenario, lcm=None, *,
                          expire_sec: float = 0.1,
                          stamp_tolerance: float = 0.1) -> Diagram:
    """The simulated robot that a hardware `scenario`'s station talks to.

    `lcm` as in MakeHardwareStation (the caller pumps it); without it the
    scenario's `lcm_buses` are applied. `expire_sec` and `stamp_tolerance`
    are the driver's --expire_sec, applied to the command's arrival in
    diagram time and to its wall-clock stamp respectively. The simulated
    station is the subsystem "station" (its plant is the ground truth); its
    output ports are exported under their own names.
    """
    check_hardware_scenario(scenario)
    interface = scenario.hardware_interface
    builder = DiagramBuilder()
    sim_scenario = _sim_scenario(scenario)
    station = builder.AddNamedSystem("station", MakeStation(sim_scenario))
    if lcm is None:
        lcm_buses = ApplyLcmBusConfig(lcm_buses=scenario.lcm_buses,
                                      builder=builder)

        def find_bus(bus, what):
            return lcm_buses.Find(what, bus)
    else:
        def find_bus(bus, what):
            return lcm

    if station.HasInputPort(f"{scenario.arm_model}.actuation"):
        model = MakeArmControlModel(sim_scenario, station)
        _add_arm(builder, scenario, station, model,
                 find_bus(interface.arm.lcm_bus, "hardware_interface.arm"),
                 expire_sec=expire_sec, stamp_tolerance=stamp_tolerance)
    _, gripper_driver = _find_driver(scenario, GripperDriver)
    if gripper_driver is not None:
        AddLcmGripperBridge(
            builder, config=interface.gripper, driver=gripper_driver,
            lcm=find_bus(interface.gripper.lcm_bus,
                         "hardware_interface.gripper"),
            opening_command_input=station.GetInputPort(
                f"{GRIPPER_PORT_PREFIX}.position"),
            gripper_state_output=station.GetOutputPort(
                f"{GRIPPER_PORT_PREFIX}.state"),
            initial_opening=scenario.initial_gripper_opening)
    for name in scenario.cameras:
        _add_camera(builder, scenario, station, name, find_bus(
            interface.cameras[name].lcm_bus,
            f"hardware_interface.cameras.{name}"))
    # The simulated robot's own outputs (its true state, images and ground
    # truth), for tests and visualisers; nothing of the hardware station's
    # side reads them.
    for index in range(station.num_output_ports()):
        port = station.get_output_port(index)
        builder.ExportOutput(port, port.get_name())
    diagram = builder.Build()
    diagram.set_name("simulated_hardware")
    return diagram
