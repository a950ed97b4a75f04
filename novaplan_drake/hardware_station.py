"""The hardware station: the real FR3, gripper and cameras over LCM.

`MakeHardwareStation(scenario, meshcat, lcm)` is the station that
`station.MakeStation` builds when `scenario.hardware` is true. It exports
the simulated station's port names, so everything above the station
(planner, grounding, motion source, controller) is unchanged:

  inputs:  fr3.actuation (torque mode) or fr3.position (position mode),
           gripper.position (pad opening, m)
  outputs: fr3.state_estimated, fr3.position_measured,
           fr3.velocity_estimated, gripper.state (opening m, rate m/s),
           <camera>.rgb_image, <camera>.depth_image,
           <camera>.body_pose_in_world
  and, on hardware only: fr3.status_ok (1 while the status is fresh),
           fr3.torque_measured, fr3.torque_external, gripper.force.

The arm speaks RobotLocomotion/drake-franka-driver's `lcmt_panda_status`
and `lcmt_panda_command`. Commands are stamped with the wall clock when
they are published, because the driver drops commands whose utime differs
from its system clock by more than --expire_sec (Drake's PandaCommandSender
stamps the diagram's time; shared/facts/drake-notes.md gotcha 9). None is
sent before a status has arrived or while the status is older than
`max_status_age` (a command computed from a stale state is not safe); when
the status goes stale the publisher sends expired commands instead, so that
the driver drops its last command at once rather than applying it until
--expire_sec: it then holds the last position (position mode) or falls back
to gravity compensation and damping (torque mode).

Gravity is compensated exactly once: in torque mode FCI adds gravity to
every command, so the stack's JointImpedanceController runs with
compensate_gravity=False, unless the driver runs with
--remove_gravity_compensation (`driver_removes_gravity: true`), which
subtracts the driver's estimate first; see controller_compensates_gravity.

Cameras arrive as `lcmt_image_array` (one colour and one depth image taken
together, the depth aligned to the colour camera), decoded by Drake's
LcmImageArrayToImages. The intrinsics are the scenario camera's
CameraConfig, which the images must match; the hand-eye calibration X_WC
from `hardware_interface.cameras` is the constant `body_pose_in_world`.
N.B. The depth image must be zlib-compressed: in Drake 1.51.1
LcmImageArrayToImages decodes an uncompressed depth image wrongly (it copies
width x height bytes, not pixels; tests/test_hardware_station.py shows it).

The gripper is behind lcm_gripper.py's interface (Drake's Schunk WSG
messages; that module says what the Robotiq-side bridge must do).

A diagram holding a hardware station starts with InitializeWithMeasuredState
rather than Simulator.Initialize, so that the systems above the station
initialize from the measured state and not from the empty status that
precedes the first message. (Without it nothing unsafe happens, but nothing
moves either: the command filter holds the measured position, and the
trajectory source fails its first motion from the empty state.)
"""

import logging
import time

import numpy as np
from drake import lcmt_image_array, lcmt_panda_command, lcmt_panda_status
from pydrake.common.value import AbstractValue
from pydrake.manipulation import (
    PandaControlMode,
    PandaStatusReceiver,
    kPandaArmNumJoints,
)
from pydrake.systems.framework import (
    Diagram,
    DiagramBuilder,
    EventStatus,
    LeafSystem,
)
from pydrake.systems.lcm import ApplyLcmBusConfig, LcmSubscriberSystem
from pydrake.systems.primitives import ConstantValueSource, Multiplexer
from pydrake.systems.sensors import (
    ImageDepth32F,
    ImageRgba8U,
    LcmImageArrayToImages,
)

from novaplan_drake.lcm_gripper import AddLcmGripperClient
from novaplan_drake.scenario import (
    GripperDriver,
    JointImpedanceDriver,
    Scenario,
    ScenarioError,
)
from novaplan_drake.sensors import camera_intrinsics
from novaplan_drake.station import (
    GRIPPER_PORT_PREFIX,
    MakeModelPlant,
    _find_driver,
)

_logger = logging.getLogger(__name__)

# drake-franka-driver's --control_mode values and their Drake bits.
CONTROL_MODES = {"position": PandaControlMode.kPosition,
                 "torque": PandaControlMode.kTorque}


def controller_compensates_gravity(scenario: Scenario) -> bool:
    """Whether the stack's impedance controller adds the gravity torque.

    In simulation nobody else does. On hardware in torque mode FCI adds
    gravity to every command, so the controller must not, unless the
    driver removes its own estimate first (--remove_gravity_compensation).
    """
    if not scenario.hardware:
        return True
    return scenario.hardware_interface.arm.driver_removes_gravity


def camera_channel(name: str, channel: str) -> str:
    """The camera's LCM channel (Drake's default name when empty)."""
    return channel or f"DRAKE_RGBD_CAMERA_IMAGES_{name}"


def check_hardware_scenario(scenario: Scenario) -> None:
    """Raises ScenarioError naming the first field a hardware station
    cannot be built from."""
    interface = scenario.hardware_interface
    arm = interface.arm
    if arm.control_mode not in CONTROL_MODES:
        raise ScenarioError(
            f"hardware_interface.arm.control_mode must be one of "
            f"{sorted(CONTROL_MODES)}, got '{arm.control_mode}'")
    for name, value in (
            ("arm.command_period", arm.command_period),
            ("arm.max_status_age", arm.max_status_age),
            ("gripper.period", interface.gripper.period)):
        if not (np.isfinite(value) and value > 0):
            raise ScenarioError(f"hardware_interface.{name} must be "
                                f"positive, got {value}")
    if not scenario.safety.enabled:
        raise ScenarioError("safety.enabled is false, which only "
                            "simulation allows (hardware: true)")
    unknown = sorted(set(interface.cameras) - set(scenario.cameras))
    if unknown:
        raise ScenarioError(f"hardware_interface.cameras names {unknown}, "
                            f"which are not in cameras "
                            f"{sorted(scenario.cameras)}")
    missing = sorted(set(scenario.cameras) - set(interface.cameras))
    if missing:
        raise ScenarioError(f"cameras {missing} have no entry in "
                            f"hardware_interface.cameras (the channel and "
                            f"the hand-eye calibration X_WC)")


class PandaStatusMonitor(LeafSystem):
    """Says whether the FR3's status is fresh.

    Input port `status` (abstract lcmt_panda_status, from a subscriber with
    the Python serializer). Output port `status_ok` (1): 1 once a status has
    arrived and while a new one (a new utime) arrived within `max_age` s of
    diagram time, else 0. Logs a WARNING when the status goes stale.
    """

    def __init__(self, *, period: float, max_age: float,
                 channel: str = "PANDA_STATUS"):
        super().__init__()
        self._max_age = max_age
        self._channel = channel
        self._status = self.DeclareAbstractInputPort(
            "status", AbstractValue.Make(lcmt_panda_status()))
        # State: [received, last utime, diagram time it changed, ok].
        self._state_index = self.DeclareDiscreteState(
            [0.0, -1.0, 0.0, 0.0])
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        # At initialization too, after the subscribers latch their messages
        # (InitializeWithMeasuredState relies on it).
        self.DeclareInitializationDiscreteUpdateEvent(self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)
        self.DeclareVectorOutputPort("status_ok", 1, self._calc_ok)

    def _is_ok(self, received, change_time, now) -> bool:
        return bool(received) and now - change_time <= self._max_age

    def _update(self, context, discrete_state):
        received, last_utime, change_time, was_ok = (
            context.get_discrete_state(self._state_index).get_value())
        message = self._status.Eval(context)
        now = context.get_time()
        if message.num_joints > 0 and (not received
                                       or message.utime != last_utime):
            received, last_utime, change_time = 1.0, message.utime, now
        ok = self._is_ok(received, change_time, now)
        if was_ok and not ok:
            _logger.warning(
                f"no new {self._channel} for {now - change_time:.3f} s "
                f"(limit {self._max_age:.3f} s) at t={now:.3f} s: commands "
                f"stop and the driver is told to drop its last one")
        elif ok and not was_ok and received and change_time != now:
            _logger.warning(f"{self._channel} is fresh again at "
                            f"t={now:.3f} s")
        discrete_state.get_mutable_vector(self._state_index).SetFromVector(
            [received, last_utime, change_time, float(ok)])
        return EventStatus.Succeeded()

    def _calc_ok(self, context, output):
        received, _, change_time, _ = (
            context.get_discrete_state(self._state_index).get_value())
        output.SetAtIndex(0, float(self._is_ok(received, change_time,
                                               context.get_time())))


def wall_clock_utime() -> int:
    """Microseconds since the epoch, as drake-franka-driver's clock."""
    return int(time.time() * 1e6)


class PandaCommandPublisher(LeafSystem):
    """Publishes lcmt_panda_command for drake-franka-driver.

    Input ports: `position` (position mode) or `torque` (torque mode), n
    each; `status_ok` (1). Every `period` s it publishes the command with
    utime = the wall clock at that moment. While `status_ok` is 0 (no
    status yet, or a stale one) it sends no command; if it had been
    commanding, it sends a stop every period instead: a command stamped
    utime = 0, which the driver's --expire_sec check rejects at once,
    dropping its last command (torque mode: gravity compensation and damping; position mode:
    it holds the last position). Otherwise the driver would go on applying
    the last torque, computed from a stale state, until it expires. A
    command that is not finite is not sent either (logged as an error).
    """

    def __init__(self, *, lcm, channel: str, control_mode: str,
                 period: float, num_joints: int = kPandaArmNumJoints):
        super().__init__()
        if control_mode not in CONTROL_MODES:
            raise ScenarioError(f"control_mode must be one of "
                                f"{sorted(CONTROL_MODES)}, got "
                                f"'{control_mode}'")
        self._lcm = lcm
        self._channel = channel
        self._control_mode = control_mode
        self._num_joints = num_joints
        # Whether a command went out since the status was last fresh (a
        # side effect's bookkeeping, like the LCM traffic itself; it is not
        # in the Context).
        self._commanding = False
        self._command = self.DeclareVectorInputPort(control_mode, num_joints)
        self._status_ok = self.DeclareVectorInputPort("status_ok", 1)
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)

    def make_message(self, context, utime=None) -> lcmt_panda_command:
        """The message for the current inputs, stamped now (or `utime`)."""
        values = [float(x) for x in self._command.Eval(context)]
        message = lcmt_panda_command()
        message.utime = wall_clock_utime() if utime is None else utime
        if self._control_mode == "position":
            message.control_mode_expected = (
                lcmt_panda_status.CONTROL_MODE_POSITION)
            message.num_joint_position = self._num_joints
            message.joint_position = values
        else:
            message.control_mode_expected = (
                lcmt_panda_status.CONTROL_MODE_TORQUE)
            message.num_joint_torque = self._num_joints
            message.joint_torque = values
        return message

    def _send(self, message):
        self._lcm.Publish(channel=self._channel, buffer=message.encode())

    def _stop(self, context):
        if self._commanding:
            # Well-formed (the driver checks the mode and sizes first), but
            # expired; the values are never used.
            message = self.make_message(context, utime=0)
            if self._control_mode == "position":
                message.joint_position = [0.0] * self._num_joints
            else:
                message.joint_torque = [0.0] * self._num_joints
            self._send(message)

    def _publish(self, context):
        if self._status_ok.Eval(context)[0] < 0.5:
            self._stop(context)
            return EventStatus.DidNothing()
        if not np.all(np.isfinite(self._command.Eval(context))):
            _logger.error(f"{self.get_name()}: not sending a non-finite "
                          f"{self._control_mode} command at "
                          f"t={context.get_time():.3f} s; stopping")
            self._stop(context)
            return EventStatus.DidNothing()
        self._send(self.make_message(context))
        self._commanding = True
        return EventStatus.Succeeded()


class RgbdImageCheck(LeafSystem):
    """Checks and converts one camera's decoded LCM images.

    Input ports `color` (ImageRgba8U) and `depth` (ImageDepth32F), from
    LcmImageArrayToImages. Output ports `rgb_image` and `depth_image`, the
    same images with RealSense holes (depth 0) as NaN, as in simulation.
    Before the first frame the outputs are a black image and an all-NaN
    depth of the configured size. A frame whose colour and depth sizes
    differ from each other or from the intrinsics raises, naming the
    camera: the depth would not be aligned to the colour pixels.
    """

    def __init__(self, *, camera_name: str, channel: str, width: int,
                 height: int):
        super().__init__()
        self._name = camera_name
        self._channel = channel
        self._size = (width, height)
        self._color = self.DeclareAbstractInputPort(
            "color", AbstractValue.Make(ImageRgba8U()))
        self._depth = self.DeclareAbstractInputPort(
            "depth", AbstractValue.Make(ImageDepth32F()))
        self.DeclareAbstractOutputPort(
            "rgb_image", lambda: AbstractValue.Make(ImageRgba8U(width,
                                                                height)),
            self._calc_rgb)
        self.DeclareAbstractOutputPort(
            "depth_image", lambda: AbstractValue.Make(ImageDepth32F(width,
                                                                    height)),
            self._calc_depth)

    def _check(self, context):
        color = self._color.Eval(context)
        depth = self._depth.Eval(context)
        sizes = {(color.width(), color.height()),
                 (depth.width(), depth.height())}
        if sizes == {(0, 0)}:
            return None, None
        if sizes != {self._size}:
            raise RuntimeError(
                f"camera '{self._name}' on {self._channel}: colour "
                f"{color.width()}x{color.height()} and depth "
                f"{depth.width()}x{depth.height()} images do not both match "
                f"the intrinsics' {self._size[0]}x{self._size[1]} (the "
                f"depth must be aligned to the colour camera)")
        return color, depth

    def _calc_rgb(self, context, output):
        color, _ = self._check(context)
        image = output.get_mutable_value()
        if color is None:
            image.resize(*self._size)
            image.mutable_data[:] = 0
            image.mutable_data[:, :, 3] = 255
            return
        output.set_value(color)

    def _calc_depth(self, context, output):
        _, depth = self._check(context)
        image = output.get_mutable_value()
        image.resize(*self._size)
        if depth is None:
            image.mutable_data[:] = np.nan
            return
        values = np.array(depth.data, dtype=np.float32, copy=True)
        values[values == 0] = np.nan
        image.mutable_data[:] = values


def _add_arm(builder, scenario: Scenario, lcm) -> None:
    config = scenario.hardware_interface.arm
    prefix = scenario.arm_model
    num_joints = kPandaArmNumJoints
    # The status, decoded by Drake's receiver into the station's ports.
    status_subscriber = builder.AddNamedSystem(
        f"{prefix}.status_subscriber", LcmSubscriberSystem.Make(
            channel=config.status_channel, lcm_type=lcmt_panda_status,
            lcm=lcm, use_cpp_serializer=True,
            wait_for_message_on_initialization_timeout=(
                config.status_wait_timeout)))
    status_receiver = builder.AddNamedSystem(f"{prefix}.status_receiver",
                                             PandaStatusReceiver(num_joints))
    builder.Connect(status_subscriber.get_output_port(),
                    status_receiver.get_input_port())
    state = builder.AddNamedSystem(f"{prefix}.state_mux",
                                   Multiplexer([num_joints, num_joints]))
    builder.Connect(status_receiver.get_position_measured_output_port(),
                    state.get_input_port(0))
    builder.Connect(status_receiver.get_velocity_measured_output_port(),
                    state.get_input_port(1))
    builder.ExportOutput(state.get_output_port(), f"{prefix}.state_estimated")
    builder.ExportOutput(status_receiver.get_position_measured_output_port(),
                         f"{prefix}.position_measured")
    builder.ExportOutput(status_receiver.get_velocity_measured_output_port(),
                         f"{prefix}.velocity_estimated")
    builder.ExportOutput(status_receiver.get_torque_measured_output_port(),
                         f"{prefix}.torque_measured")
    builder.ExportOutput(status_receiver.get_torque_external_output_port(),
                         f"{prefix}.torque_external")
    # The status's utime, in Python, tells whether the status is fresh.
    monitor_subscriber = builder.AddNamedSystem(
        f"{prefix}.status_monitor_subscriber", LcmSubscriberSystem.Make(
            channel=config.status_channel, lcm_type=lcmt_panda_status,
            lcm=lcm, use_cpp_serializer=False))
    monitor = builder.AddNamedSystem(
        f"{prefix}.status_monitor", PandaStatusMonitor(
            period=config.command_period, max_age=config.max_status_age,
            channel=config.status_channel))
    builder.Connect(monitor_subscriber.get_output_port(),
                    monitor.GetInputPort("status"))
    builder.ExportOutput(monitor.GetOutputPort("status_ok"),
                         f"{prefix}.status_ok")
    # The command, stamped with the wall clock.
    publisher = builder.AddNamedSystem(
        f"{prefix}.command_publisher", PandaCommandPublisher(
            lcm=lcm, channel=config.command_channel,
            control_mode=config.control_mode, period=config.command_period,
            num_joints=num_joints))
    builder.Connect(monitor.GetOutputPort("status_ok"),
                    publisher.GetInputPort("status_ok"))
    input_name = ("actuation" if config.control_mode == "torque"
                  else "position")
    builder.ExportInput(publisher.GetInputPort(config.control_mode),
                        f"{prefix}.{input_name}")


def _add_camera(builder, scenario: Scenario, name: str, lcm) -> None:
    camera = scenario.cameras[name].camera
    config = scenario.hardware_interface.cameras[name]
    channel = camera_channel(name, config.channel)
    intrinsics = camera_intrinsics(camera)
    subscriber = builder.AddNamedSystem(
        f"{name}.image_subscriber", LcmSubscriberSystem.Make(
            channel=channel, lcm_type=lcmt_image_array, lcm=lcm,
            use_cpp_serializer=True,
            wait_for_message_on_initialization_timeout=config.wait_timeout))
    decoder = builder.AddNamedSystem(f"{name}.image_decoder",
                                     LcmImageArrayToImages())
    builder.Connect(subscriber.get_output_port(),
                    decoder.image_array_t_input_port())
    check = builder.AddNamedSystem(
        f"{name}.image_check", RgbdImageCheck(
            camera_name=name, channel=channel, width=intrinsics.width,
            height=intrinsics.height))
    builder.Connect(decoder.color_image_output_port(),
                    check.GetInputPort("color"))
    builder.Connect(decoder.depth_image_output_port(),
                    check.GetInputPort("depth"))
    builder.ExportOutput(check.GetOutputPort("rgb_image"),
                         f"{name}.rgb_image")
    builder.ExportOutput(check.GetOutputPort("depth_image"),
                         f"{name}.depth_image")
    calibration = builder.AddNamedSystem(
        f"{name}.hand_eye_calibration", ConstantValueSource(
            AbstractValue.Make(config.X_WC.GetDeterministicValue())))
    builder.ExportOutput(calibration.get_output_port(),
                         f"{name}.body_pose_in_world")


def MakeHardwareStation(scenario: Scenario, meshcat=None,
                        lcm=None) -> Diagram:
    """Builds the hardware station (LCM to the real robot) of `scenario`.

    `lcm` replaces the scenario's `lcm_buses` with one LCM interface (the
    loopback tests pass DrakeLcm("memq://")); the caller then pumps it,
    e.g. with an LcmInterfaceSystem in the parent diagram. Without it the
    station applies `lcm_buses`, which pumps each bus itself. `meshcat` is
    not used yet: on hardware nothing is drawn.
    """
    check_hardware_scenario(scenario)
    interface = scenario.hardware_interface
    builder = DiagramBuilder()

    # The scenario's models (never simulated): which models exist.
    plant = MakeModelPlant(scenario)
    _, arm_driver = _find_driver(scenario, JointImpedanceDriver)
    has_arm = arm_driver is not None or plant.HasModelInstanceNamed(
        scenario.arm_model)
    if has_arm and plant.num_positions(
            plant.GetModelInstanceByName(scenario.arm_model)) != (
                kPandaArmNumJoints):
        raise ScenarioError(f"arm_model '{scenario.arm_model}' does not have "
                            f"the FR3's {kPandaArmNumJoints} joints")
    _, gripper_driver = _find_driver(scenario, GripperDriver)

    # LCM buses: one given interface, or the scenario's buses.
    if lcm is None:
        lcm_buses = ApplyLcmBusConfig(lcm_buses=scenario.lcm_buses,
                                      builder=builder)

        def find_bus(bus, what):
            if bus not in scenario.lcm_buses:
                raise ScenarioError(f"{what} names the LCM bus '{bus}', "
                                    f"which lcm_buses does not define "
                                    f"(known: {sorted(scenario.lcm_buses)})")
            return lcm_buses.Find(what, bus)
    else:
        def find_bus(bus, what):
            return lcm

    # The arm: status in, commands out.
    if has_arm:
        _add_arm(builder, scenario, find_bus(interface.arm.lcm_bus,
                                             "hardware_interface.arm"))

    # The gripper, behind its LCM interface.
    if gripper_driver is not None:
        command, state, force = AddLcmGripperClient(
            builder, config=interface.gripper, driver=gripper_driver,
            lcm=find_bus(interface.gripper.lcm_bus,
                         "hardware_interface.gripper"),
            prefix=GRIPPER_PORT_PREFIX)
        builder.ExportInput(command, f"{GRIPPER_PORT_PREFIX}.position")
        builder.ExportOutput(state, f"{GRIPPER_PORT_PREFIX}.state")
        builder.ExportOutput(force, f"{GRIPPER_PORT_PREFIX}.force")

    # Cameras.
    for name in scenario.cameras:
        _add_camera(builder, scenario, name, find_bus(
            interface.cameras[name].lcm_bus,
            f"hardware_interface.cameras.{name}"))

    if meshcat is not None:
        _logger.info("MakeHardwareStation: Meshcat shows nothing on "
                     "hardware yet")

    diagram = builder.Build()
    diagram.set_name("station")
    return diagram


def InitializeWithMeasuredState(simulator, station: Diagram, *,
                                timeout: float = 10.0,
                                poll_interval: float = 0.01) -> None:
    """Simulator.Initialize for a diagram that may hold a hardware station.

    Initialization events all read the state from before initialization,
    so on hardware the systems above the station (the trajectory source,
    the filters) would start from the empty status that precedes the first
    message. This initializes until the station's subscribers have latched
    a status (its `fr3.status_ok` reads 1), polling every `poll_interval`
    s of wall-clock time, then once more, so that everything starts from
    the measured state. Diagram time does not advance and no command is
    sent meanwhile. A simulated station just initializes. Raises
    RuntimeError after `timeout` wall-clock seconds without a status.
    """
    simulator.Initialize()
    ok_ports = [station.get_output_port(i)
                for i in range(station.num_output_ports())
                if station.get_output_port(i).get_name().endswith(
                    ".status_ok")]
    if not ok_ports:
        return
    station_context = station.GetMyContextFromRoot(
        simulator.get_mutable_context())
    deadline = time.monotonic() + timeout
    # Each initialization latches the messages received (LCM is handled
    # at the end of the previous one, or while a subscriber waits).
    while any(port.Eval(station_context)[0] < 0.5 for port in ok_ports):
        if time.monotonic() > deadline:
            names = [port.get_name() for port in ok_ports]
            raise RuntimeError(f"no robot status within {timeout} s ({names} "
                               f"stayed 0): is the driver running, on the "
                               f"scenario's LCM bus and channel?")
        time.sleep(poll_interval)
        simulator.Initialize()
    simulator.Initialize()
