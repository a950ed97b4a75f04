"""Wires the arm's control stack to a station.

    trajectory source (differential IK) -> joint impedance controller
        -> station fr3.actuation;  source gripper_opening -> gripper.position

The stack reads only the station's exported ports (measured state), never
its plant, so it is the same against the simulated or the real station.
"""

import dataclasses as dc

from pydrake.systems.framework import Diagram, DiagramBuilder

from novaplan_drake.controllers import ArmControlModel, JointImpedanceController
from novaplan_drake.diff_ik_source import (
    DifferentialIkConfig,
    DifferentialIkTrajectorySource,
)
from novaplan_drake.scenario import JointImpedanceDriver, Scenario
from novaplan_drake.station import MakeArmControlModel


@dc.dataclass
class ArmControlStack:
    """The systems of the stack, as added to a builder."""

    model: ArmControlModel
    controller: JointImpedanceController
    trajectory_source: DifferentialIkTrajectorySource


def AddArmControlStack(builder: DiagramBuilder, station: Diagram,
                       scenario: Scenario,
                       ik_config: DifferentialIkConfig | None = None,
                       model: ArmControlModel | None = None
                       ) -> ArmControlStack:
    """Adds controller + trajectory source; leaves `trajectory` and
    `step_command` of the source unconnected for the caller."""
    prefix = scenario.arm_model
    driver = scenario.model_drivers.get(prefix)
    if not isinstance(driver, JointImpedanceDriver):
        driver = JointImpedanceDriver()
    model = model or MakeArmControlModel(scenario, station)
    controller = builder.AddNamedSystem(
        f"{prefix}.impedance_controller",
        JointImpedanceController(model, driver))
    source = builder.AddNamedSystem(
        f"{prefix}.trajectory_source",
        DifferentialIkTrajectorySource(
            model, ik_config or DifferentialIkConfig(),
            initial_gripper_opening=scenario.initial_gripper_opening))
    state = station.GetOutputPort(f"{prefix}.state_estimated")
    builder.Connect(state, controller.GetInputPort("state_estimated"))
    builder.Connect(state, source.GetInputPort("robot_state"))
    for name in ("q_desired", "v_desired", "a_desired"):
        builder.Connect(source.GetOutputPort(name),
                        controller.GetInputPort(name))
    builder.Connect(controller.GetOutputPort("actuation"),
                    station.GetInputPort(f"{prefix}.actuation"))
    if station.HasInputPort("gripper.position"):
        builder.Connect(source.GetOutputPort("gripper_opening"),
                        station.GetInputPort("gripper.position"))
    return ArmControlStack(model=model, controller=controller,
                           trajectory_source=source)
