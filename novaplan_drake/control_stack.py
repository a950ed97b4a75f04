"""Wires the arm's control stack to a station.

    trajectory source (differential IK) -> command safety filter
        -> joint impedance controller -> torque safety filter
        -> station fr3.actuation;  source gripper_opening -> gripper.position

On a hardware station in position mode (no fr3.actuation input; FCI's joint
impedance tracks the positions) the filtered positions go to fr3.position
and there is no controller. `safety.enabled: false` leaves the filters out
(simulation only). The stack reads only the station's exported ports
(measured state), never its plant, so it is the same against the simulated
or the real station.
"""

import dataclasses as dc

from pydrake.systems.framework import Diagram, DiagramBuilder

from novaplan_drake.controllers import ArmControlModel, JointImpedanceController
from novaplan_drake.diff_ik_source import (
    DifferentialIkConfig,
    DifferentialIkTrajectorySource,
)
from novaplan_drake.hardware_station import controller_compensates_gravity
from novaplan_drake.safety import (
    CommandSafetyFilter,
    TorqueSafetyFilter,
    TrackingHeartbeat,
)
from novaplan_drake.scenario import JointImpedanceDriver, Scenario
from novaplan_drake.station import MakeArmControlModel


@dc.dataclass
class ArmControlStack:
    """The systems of the stack, as added to a builder."""

    model: ArmControlModel
    # None on a hardware station in position mode.
    controller: JointImpedanceController | None
    trajectory_source: DifferentialIkTrajectorySource
    # None with safety.enabled false; the torque filter is also None
    # without a controller.
    safety_filter: CommandSafetyFilter | None = None
    torque_filter: TorqueSafetyFilter | None = None


@dc.dataclass
class CommandChain:
    """What AddCommandChain added between a command source and a station."""

    controller: JointImpedanceController | None
    safety_filter: CommandSafetyFilter | None
    torque_filter: TorqueSafetyFilter | None


def AddCommandChain(builder: DiagramBuilder, station: Diagram,
                    scenario: Scenario, model: ArmControlModel, command: dict,
                    gripper_opening=None, heartbeat=None) -> CommandChain:
    """Wires a joint command to the station, through the safety filters.

        command (q/v/a_desired ports) -> CommandSafetyFilter
          -> JointImpedanceController -> TorqueSafetyFilter -> fr3.actuation
        (position mode: the filtered q_desired -> fr3.position)

    `heartbeat` (a port) feeds the safety filter's watchdog; without one the
    watchdog is not connected. `gripper_opening` (a port) goes to the
    station's gripper.position.
    """
    prefix = scenario.arm_model
    driver = scenario.model_drivers.get(prefix)
    if not isinstance(driver, JointImpedanceDriver):
        driver = JointImpedanceDriver()
    state = station.GetOutputPort(f"{prefix}.state_estimated")
    # A hardware station says when its measurement is valid.
    ready_name = f"{prefix}.status_ok"
    ready = (station.GetOutputPort(ready_name)
             if station.HasOutputPort(ready_name) else None)

    safety_filter = None
    if scenario.safety.enabled:
        safety_filter = builder.AddNamedSystem(
            f"{prefix}.safety_filter",
            CommandSafetyFilter(model, scenario.safety))
        for name, port in command.items():
            builder.Connect(port, safety_filter.GetInputPort(name))
        builder.Connect(state, safety_filter.GetInputPort("state_estimated"))
        if heartbeat is not None:
            builder.Connect(heartbeat, safety_filter.GetInputPort("heartbeat"))
        if ready is not None:
            builder.Connect(ready, safety_filter.GetInputPort("robot_ready"))
        command = {name: safety_filter.GetOutputPort(name)
                   for name in command}

    controller = None
    torque_filter = None
    if station.HasInputPort(f"{prefix}.actuation"):
        controller = builder.AddNamedSystem(
            f"{prefix}.impedance_controller",
            JointImpedanceController(
                model, driver,
                compensate_gravity=controller_compensates_gravity(scenario)))
        builder.Connect(state, controller.GetInputPort("state_estimated"))
        for name, port in command.items():
            builder.Connect(port, controller.GetInputPort(name))
        actuation = controller.GetOutputPort("actuation")
        if scenario.safety.enabled:
            torque_filter = builder.AddNamedSystem(
                f"{prefix}.torque_filter",
                TorqueSafetyFilter(model, scenario.safety))
            builder.Connect(actuation,
                            torque_filter.GetInputPort("actuation_requested"))
            if ready is not None:
                builder.Connect(ready,
                                torque_filter.GetInputPort("robot_ready"))
            actuation = torque_filter.GetOutputPort("actuation")
        builder.Connect(actuation,
                        station.GetInputPort(f"{prefix}.actuation"))
    else:
        builder.Connect(command["q_desired"],
                        station.GetInputPort(f"{prefix}.position"))
    if gripper_opening is not None and station.HasInputPort(
            "gripper.position"):
        builder.Connect(gripper_opening,
                        station.GetInputPort("gripper.position"))
    return CommandChain(controller, safety_filter, torque_filter)


def ik_config_for(scenario: Scenario,
                  ik_config: DifferentialIkConfig | None = None
                  ) -> DifferentialIkConfig:
    """`ik_config` (the defaults if None) with its command turn-rate limit
    (max_command_rotational_speed) at most the scenario's safety filter's
    `safety.max_tcp_rotational_speed`: a command the filter refuses for
    its turn rate holds the arm."""
    ik_config = ik_config or DifferentialIkConfig()
    if not scenario.safety.enabled:
        return ik_config
    return dc.replace(ik_config, max_command_rotational_speed=min(
        ik_config.max_command_rotational_speed,
        scenario.safety.max_tcp_rotational_speed))


def AddArmControlStack(builder: DiagramBuilder, station: Diagram,
                       scenario: Scenario,
                       ik_config: DifferentialIkConfig | None = None,
                       model: ArmControlModel | None = None
                       ) -> ArmControlStack:
    """Adds trajectory source, safety filters and controller; leaves
    `trajectory` and `step_command` of the source unconnected for the
    caller."""
    prefix = scenario.arm_model
    model = model or MakeArmControlModel(scenario, station)
    source = builder.AddNamedSystem(
        f"{prefix}.trajectory_source",
        DifferentialIkTrajectorySource(
            model, ik_config_for(scenario, ik_config),
            initial_gripper_opening=scenario.initial_gripper_opening))
    state = station.GetOutputPort(f"{prefix}.state_estimated")
    builder.Connect(state, source.GetInputPort("robot_state"))
    command = {name: source.GetOutputPort(name)
               for name in ("q_desired", "v_desired", "a_desired")}
    heartbeat = None
    if scenario.safety.enabled:
        heartbeat_system = builder.AddNamedSystem(
            f"{prefix}.source_heartbeat", TrackingHeartbeat())
        builder.Connect(source.GetOutputPort("tracking"),
                        heartbeat_system.GetInputPort("tracking"))
        heartbeat = heartbeat_system.GetOutputPort("heartbeat")
    chain = AddCommandChain(builder, station, scenario, model, command,
                            source.GetOutputPort("gripper_opening"),
                            heartbeat)
    controller, safety_filter, torque_filter = (
        chain.controller, chain.safety_filter, chain.torque_filter)
    return ArmControlStack(model=model, controller=controller,
                           trajectory_source=source,
                           safety_filter=safety_filter,
                           torque_filter=torque_filter)


@dc.dataclass
class MotionSourceStack:
    """The systems AddMotionSourceStack added, and the models they use."""

    model: ArmControlModel
    collision_model: object  # planning.transit.TransitCollisionModel
    motion_source: object  # motion_source.MotionSource
    controller: JointImpedanceController | None
    safety_filter: CommandSafetyFilter | None = None
    torque_filter: TorqueSafetyFilter | None = None


def AddMotionSourceStack(builder: DiagramBuilder, station: Diagram,
                         scenario: Scenario, model: ArmControlModel,
                         config=None, collision_model=None
                         ) -> MotionSourceStack:
    """MotionSource -> the command chain (see AddCommandChain).

    The same stack as AddArmControlStack with the collision-free motion
    source in place of the differential-IK source. The collision model is
    built from the scenario's model files unless given; `grounded_motion`
    and `step_command` of the source are left for the caller. The safety
    filter's watchdog stays unconnected: the source runs inside this
    diagram, so it cannot stall apart from the command publisher.
    """
    from novaplan_drake.motion_source import (
        MotionSource,
        MotionSourceConfig,
    )
    from novaplan_drake.planning.transit import make_transit_collision_model
    config = config or MotionSourceConfig()
    config = dc.replace(config, ik=ik_config_for(scenario, config.ik))
    prefix = scenario.arm_model
    collision_model = collision_model or make_transit_collision_model(
        scenario, padding=config.transit.padding,
        edge_step_size=config.transit.edge_step_size)
    source = builder.AddNamedSystem(
        f"{prefix}.motion_source",
        MotionSource(model, collision_model, config,
                     initial_gripper_opening=scenario.initial_gripper_opening))
    builder.Connect(station.GetOutputPort(f"{prefix}.state_estimated"),
                    source.GetInputPort("robot_state"))
    chain = AddCommandChain(
        builder, station, scenario, model,
        {name: source.GetOutputPort(name)
         for name in ("q_desired", "v_desired", "a_desired")},
        source.GetOutputPort("gripper_opening"))
    return MotionSourceStack(model=model, collision_model=collision_model,
                             motion_source=source,
                             controller=chain.controller,
                             safety_filter=chain.safety_filter,
                             torque_filter=chain.torque_filter)
