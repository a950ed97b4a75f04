"""The gripper over LCM, speaking Drake's Schunk WSG message pair.

The station's gripper interface is two ports, the same in simulation and on
hardware: `gripper.position` (the commanded opening between the pads, m)
and `gripper.state` (the measured opening, m, and its rate, m/s). On
hardware they travel as Drake's existing gripper messages:

  - `lcmt_schunk_wsg_command` {utime, target_position_mm, force}: the
    opening between the pads in mm and the grip force limit in N;
  - `lcmt_schunk_wsg_status` {utime, actual_position_mm, actual_force,
    actual_speed_mm_per_s}: the measured opening in mm, the grip force in
    N and the opening rate in mm/s.

Drake's SchunkWsgCommandSender / SchunkWsgStatusReceiver turn the ports into
messages on the diagram's side (`AddLcmGripperClient`); the robot's side
(`AddLcmGripperBridge`, used by the simulated hardware) does the reverse.

What a bridge on the robot's computer must do for the Robotiq 2F-85 (the
functions below are that mapping, linear, to be calibrated per gripper):

  - command: clamp target_position_mm to the stroke [0, 85] mm and send
    the position request rPR = robotiq_position_request(opening) (0 is
    open, 255 closed: the register counts closing); send the force request
    rFR = robotiq_force_request(force) (the 2F-85 grips with 20-235 N over
    0-255) and a speed request rSP (robotiq_speed_request; 20-150 mm/s);
    set rACT = 1 and rGTO = 1 so that the gripper moves;
  - status: publish at a steady rate (20 ms here) the opening from the
    position echo gPO (opening_from_robotiq_position), its rate by finite
    difference in mm/s, and a force estimate (the motor current gCU times
    the gripper's current-to-force constant, or 0 when unknown);
  - utime: the command's utime is the diagram's time; the bridge orders
    commands by arrival and needs no clock.
"""

import numpy as np
from drake import lcmt_schunk_wsg_command, lcmt_schunk_wsg_status
from pydrake.manipulation import (
    SchunkWsgCommandReceiver,
    SchunkWsgCommandSender,
    SchunkWsgStatusReceiver,
    SchunkWsgStatusSender,
)
from pydrake.systems.lcm import LcmPublisherSystem, LcmSubscriberSystem
from pydrake.systems.primitives import Saturation

from novaplan_drake.scenario import GripperDriver, LcmGripper

# Robotiq 2F-85 ranges (hardware.md section 4).
ROBOTIQ_2F85_STROKE = 0.085  # m
ROBOTIQ_2F85_FORCE_RANGE = (20.0, 235.0)  # N
ROBOTIQ_2F85_SPEED_RANGE = (0.020, 0.150)  # m/s


def robotiq_position_request(opening: float,
                             stroke: float = ROBOTIQ_2F85_STROKE) -> int:
    """The 2F-85 position register (0 open .. 255 closed) for an opening."""
    opening = float(np.clip(opening, 0.0, stroke))
    return int(round(255 * (1 - opening / stroke)))


def opening_from_robotiq_position(register: int,
                                  stroke: float = ROBOTIQ_2F85_STROKE):
    """The opening (m) for a 2F-85 position register or echo."""
    return stroke * (1 - float(np.clip(register, 0, 255)) / 255)


def _register_in_range(value: float, value_range) -> int:
    low, high = value_range
    fraction = (float(np.clip(value, low, high)) - low) / (high - low)
    return int(round(255 * fraction))


def robotiq_force_request(force: float) -> int:
    """The 2F-85 force register (0..255) for a grip force in N."""
    return _register_in_range(force, ROBOTIQ_2F85_FORCE_RANGE)


def robotiq_speed_request(speed: float) -> int:
    """The 2F-85 speed register (0..255) for an opening speed in m/s."""
    return _register_in_range(speed, ROBOTIQ_2F85_SPEED_RANGE)


def AddLcmGripperClient(builder, *, config: LcmGripper,
                        driver: GripperDriver, lcm, prefix: str = "gripper"):
    """Adds the diagram's side of the LCM gripper to `builder`.

    Returns (the opening command input port, the state output port, the
    force output port), for the caller to export as `<prefix>.position`,
    `<prefix>.state` and `<prefix>.force`. The force limit sent is the
    driver's `max_force`; the command is clamped to the driver's stroke.
    """
    clamp = builder.AddNamedSystem(
        f"{prefix}.opening_clamp",
        Saturation(min_value=[0.0], max_value=[driver.max_opening]))
    sender = builder.AddNamedSystem(
        f"{prefix}.command_sender",
        SchunkWsgCommandSender(default_force_limit=driver.max_force))
    publisher = builder.AddNamedSystem(
        f"{prefix}.command_publisher", LcmPublisherSystem.Make(
            channel=config.command_channel,
            lcm_type=lcmt_schunk_wsg_command, lcm=lcm,
            publish_period=config.period, use_cpp_serializer=True))
    builder.Connect(clamp.get_output_port(), sender.get_position_input_port())
    builder.Connect(sender.get_command_output_port(),
                    publisher.get_input_port())
    subscriber = builder.AddNamedSystem(
        f"{prefix}.status_subscriber", LcmSubscriberSystem.Make(
            channel=config.status_channel, lcm_type=lcmt_schunk_wsg_status,
            lcm=lcm, use_cpp_serializer=True,
            wait_for_message_on_initialization_timeout=(
                config.status_wait_timeout)))
    receiver = builder.AddNamedSystem(f"{prefix}.status_receiver",
                                      SchunkWsgStatusReceiver())
    builder.Connect(subscriber.get_output_port(),
                    receiver.get_status_input_port())
    return (clamp.get_input_port(), receiver.get_state_output_port(),
            receiver.get_force_output_port())


def AddLcmGripperBridge(builder, *, config: LcmGripper,
                        driver: GripperDriver, lcm, opening_command_input,
                        gripper_state_output, initial_opening: float,
                        prefix: str = "gripper"):
    """Adds the robot's side of the LCM gripper (for simulated hardware).

    Commands drive `opening_command_input` (a simulated gripper's
    `gripper.position`); `gripper_state_output` (its `gripper.state`) is
    published as the status. The commanded force limit is not applied: the
    simulated gripper's force limit is its driver's `max_force`.
    """
    subscriber = builder.AddNamedSystem(
        f"{prefix}.command_subscriber", LcmSubscriberSystem.Make(
            channel=config.command_channel,
            lcm_type=lcmt_schunk_wsg_command, lcm=lcm,
            use_cpp_serializer=True))
    receiver = builder.AddNamedSystem(
        f"{prefix}.command_receiver",
        SchunkWsgCommandReceiver(initial_position=initial_opening,
                                 initial_force=driver.max_force))
    builder.Connect(subscriber.get_output_port(), receiver.get_input_port())
    builder.Connect(receiver.get_position_output_port(),
                    opening_command_input)
    sender = builder.AddNamedSystem(f"{prefix}.status_sender",
                                    SchunkWsgStatusSender())
    builder.Connect(gripper_state_output, sender.get_state_input_port())
    publisher = builder.AddNamedSystem(
        f"{prefix}.status_publisher", LcmPublisherSystem.Make(
            channel=config.status_channel, lcm_type=lcmt_schunk_wsg_status,
            lcm=lcm, publish_period=config.period, use_cpp_serializer=True))
    builder.Connect(sender.get_output_port(), publisher.get_input_port())
