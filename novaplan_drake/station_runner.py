"""Runs the station alone, holding the arm still (hardware_sim's `run`).

The arm gets the impedance controller with its own measured start as the
set point, so a scenario can be smoke-tested as a whole program with a tiny
`simulation_duration`.
"""

import time

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

from novaplan_drake.control_stack import AddArmControlStack
from novaplan_drake.scenario import ScenarioError, load_scenario
from novaplan_drake.station import MakeStation
from novaplan_drake.types import PoseTrajectory


def run(*, scenario, graphviz=None, meshcat=None) -> dict:
    """Builds the station (+ a holding control stack) and simulates it."""
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station",
                                     MakeStation(scenario, meshcat))
    if station.HasInputPort(f"{scenario.arm_model}.actuation"):
        stack = AddArmControlStack(builder, station, scenario)
        source = stack.trajectory_source
        hold = builder.AddNamedSystem("hold_trajectory", ConstantValueSource(
            AbstractValue.Make(PoseTrajectory.empty())))
        builder.Connect(hold.get_output_port(),
                        source.GetInputPort("trajectory"))
        command = builder.AddNamedSystem("hold_command",
                                         ConstantVectorSource([0.0]))
        builder.Connect(command.get_output_port(),
                        source.GetInputPort("step_command"))
    elif station.HasInputPort("gripper.position"):
        opening = builder.AddNamedSystem(
            "gripper_command",
            ConstantVectorSource([scenario.initial_gripper_opening]))
        builder.Connect(opening.get_output_port(),
                        station.GetInputPort("gripper.position"))
    diagram = builder.Build()
    if graphviz:
        with open(graphviz, "w", encoding="utf-8") as f:
            f.write(diagram.GetGraphvizString(
                options={"plant/split": "I/O"}))
    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    diagram.SetRandomContext(simulator.get_mutable_context(),
                             RandomGenerator(scenario.random_seed))
    duration = scenario.simulation_duration
    if not np.isfinite(duration):
        raise ScenarioError("simulation_duration is infinite; set it in the "
                            "scenario or with --scenario-text")
    wall_start = time.perf_counter()
    if scenario.hardware:
        # Start everything from the robot's measured state, not the empty
        # status before the first LCM message.
        from novaplan_drake.hardware_station import (
            InitializeWithMeasuredState,
        )
        InitializeWithMeasuredState(simulator, station)
    simulator.AdvanceTo(duration)
    return {"sim_seconds": duration,
            "wall_seconds": time.perf_counter() - wall_start,
            "num_cameras": len(scenario.cameras)}


def run_station(*, scenario_file, scenario_name, scenario_text,
                graphviz=None) -> dict:
    scenario = load_scenario(filename=scenario_file,
                             scenario_name=scenario_name,
                             scenario_text=scenario_text)
    return run(scenario=scenario, graphviz=graphviz)
