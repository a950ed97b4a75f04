"""Tests of scenario loading and of the station built from scenarios."""

import json
import math
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator

from novaplan_drake.resources import diagrams_dir, find_scenario_file
from novaplan_drake.scenario import (
    FR3_Q_READY,
    CameraDriver,
    GripperDriver,
    JointImpedanceDriver,
    ScenarioError,
    load_scenario,
)
from novaplan_drake.station import MakeStation, station_plant

TEST_SCENARIOS = str(diagrams_dir() / "test_scenarios.yaml")


class TestLoading(unittest.TestCase):
    def test_defaults_load(self):
        """`Defaults: {}` gives the schema's defaults."""
        scenario = load_scenario(filename=TEST_SCENARIOS,
                                 scenario_name="Defaults")
        self.assertEqual(scenario.directives, [])
        self.assertEqual(scenario.plant_config.discrete_contact_approximation,
                         "sap")

    def test_one_of_everything_loads_typed(self):
        """Tagged drivers and cameras come back as their dataclasses."""
        scenario = load_scenario(filename=TEST_SCENARIOS,
                                 scenario_name="OneOfEverything")
        self.assertIsInstance(scenario.model_drivers["fr3"],
                              JointImpedanceDriver)
        self.assertIsInstance(scenario.model_drivers["robotiq_2f85"],
                              GripperDriver)
        self.assertIsInstance(scenario.cameras["scene_camera"], CameraDriver)
        self.assertEqual(scenario.model_drivers["robotiq_2f85"].max_force,
                         40.0)

    def test_override_text_applies_last(self):
        """The YAML override string wins over the file."""
        scenario = load_scenario(filename="scenarios.yaml",
                                 scenario_name="Station",
                                 scenario_text="{random_seed: 42}")
        self.assertEqual(scenario.random_seed, 42)

    def test_unknown_key_is_named(self):
        """A typo'd key fails with the key in the message."""
        with self.assertRaisesRegex(ScenarioError, "simulaton_duration"):
            load_scenario(filename="scenarios.yaml", scenario_name="Station",
                          scenario_text="{simulaton_duration: 1.0}")

    def test_unknown_scenario_file_is_named(self):
        """A scenario file that does not exist is named in the error."""
        with self.assertRaisesRegex(FileNotFoundError, "no_such_file"):
            load_scenario(filename="no_such_file.yaml")

    def test_ready_posture_matches_the_facts(self):
        """FR3_Q_READY is libfranka's q_ready (hardware.md section 6)."""
        np.testing.assert_allclose(
            FR3_Q_READY, [0, -math.pi / 4, 0, -3 * math.pi / 4, 0,
                          math.pi / 2, math.pi / 4])

    def test_camera_default_is_the_d455_profile(self):
        """A camera given only its name and mount is a 1280x720 D455."""
        scenario = load_scenario(filename="scenarios.yaml",
                                 scenario_name="StationHighRes")
        camera = scenario.cameras["scene_camera"].camera
        self.assertEqual((camera.width, camera.height, camera.fps),
                         (1280, 720, 30.0))
        self.assertEqual(camera.focal.x, 87.0)
        self.assertTrue(camera.depth)

    def test_scenario_files_are_found_by_name(self):
        """Scenario files resolve by bare name, with or without .yaml."""
        self.assertEqual(find_scenario_file("scenarios"),
                         find_scenario_file("scenarios.yaml"))


class TestStationBuild(unittest.TestCase):
    def test_defaults_build(self):
        """The schema's defaults always build (an empty world)."""
        scenario = load_scenario(filename=TEST_SCENARIOS,
                                 scenario_name="Defaults")
        station = MakeStation(scenario)
        self.assertFalse(station.HasInputPort("fr3.actuation"))

    def test_station_ports(self):
        """The station exports the port names of shared/DESIGN.md section 2."""
        scenario = load_scenario(filename="scenarios.yaml",
                                 scenario_name="Station")
        station = MakeStation(scenario)
        for name in ("fr3.actuation", "gripper.position"):
            self.assertTrue(station.HasInputPort(name), name)
        for name in ("fr3.state_estimated", "fr3.position_measured",
                     "fr3.velocity_estimated", "gripper.state",
                     "scene_camera.rgb_image", "scene_camera.depth_image",
                     "scene_camera.body_pose_in_world"):
            self.assertTrue(station.HasOutputPort(name), name)
        self.assertEqual(station.GetOutputPort("fr3.state_estimated").size(),
                         14)
        self.assertTrue(station.HasSubsystemNamed("scene_camera.rgbd_sensor"))
        self.assertTrue(station.HasSubsystemNamed("gripper.driver"))

    def test_initial_positions_applied(self):
        """The arm starts at initial_arm_positions, the gripper open."""
        scenario = load_scenario(filename="scenarios.yaml",
                                 scenario_name="Station")
        station = MakeStation(scenario)
        context = station.CreateDefaultContext()
        x = station.GetOutputPort("fr3.state_estimated").Eval(context)
        np.testing.assert_allclose(x[:7], FR3_Q_READY)
        opening = station.GetOutputPort("gripper.state").Eval(context)[0]
        self.assertAlmostEqual(opening, 0.085, places=6)

    def test_camera_images(self):
        """The camera renders RGB and noisy metric depth with NaN holes."""
        scenario = load_scenario(filename="scenarios.yaml",
                                 scenario_name="Station")
        station = MakeStation(scenario)
        context = station.CreateDefaultContext()
        station.GetInputPort("fr3.actuation").FixValue(context, np.zeros(7))
        station.GetInputPort("gripper.position").FixValue(context, [0.085])
        simulator = Simulator(station, context)
        simulator.AdvanceTo(0.001)  # one camera update at t = 0
        rgb = station.GetOutputPort("scene_camera.rgb_image").Eval(context)
        depth = station.GetOutputPort("scene_camera.depth_image").Eval(context)
        self.assertEqual((rgb.width(), rgb.height()), (640, 360))
        valid = np.isfinite(depth.data)
        # The table and the arm fill about half the view; the sky is a hole.
        self.assertGreater(valid.mean(), 0.3)
        self.assertLess(valid.mean(), 0.9)
        self.assertTrue(np.all(depth.data[valid] >= 0.52 - 0.1))
        self.assertGreater(rgb.data[:, :, :3].std(), 5.0)

    def test_station_starts_without_contact(self):
        """At the ready posture nothing touches (arm, gripper, table)."""
        scenario = load_scenario(filename="scenarios.yaml",
                                 scenario_name="Station",
                                 scenario_text="{cameras: {}}")
        station = MakeStation(scenario)
        context = station.CreateDefaultContext()
        query = station.GetOutputPort("query_object").Eval(context)
        inspector = query.inspector()
        pairs = [(inspector.GetName(p.id_A), inspector.GetName(p.id_B))
                 for p in query.ComputePointPairPenetration()]
        self.assertEqual(pairs, [])

    def test_gripper_force_limit_and_gains(self):
        """The gripper's PD actuator gets the driver's gains and force limit."""
        scenario = load_scenario(filename=TEST_SCENARIOS,
                                 scenario_name="OneOfEverything")
        plant = station_plant(MakeStation(scenario))
        gripper = plant.GetModelInstanceByName("robotiq_2f85")
        (index,) = plant.GetJointActuatorIndices(gripper)
        actuator = plant.get_joint_actuator(index)
        self.assertEqual(actuator.joint().name(), "left_finger_joint")
        self.assertEqual(actuator.effort_limit(), 40.0)
        self.assertEqual(actuator.get_controller_gains().p, 2000.0)
        self.assertTrue(actuator.has_controller())

    def test_gripper_closes_to_the_command(self):
        """A closing command moves both fingers together, rate-limited."""
        scenario = load_scenario(filename="scenarios.yaml",
                                 scenario_name="Station",
                                 scenario_text="{cameras: {}}")
        station = MakeStation(scenario)
        context = station.CreateDefaultContext()
        plant = station_plant(station)
        station.GetInputPort("fr3.actuation").FixValue(context, np.zeros(7))
        station.GetInputPort("gripper.position").FixValue(context, [0.03])
        simulator = Simulator(station, context)
        simulator.AdvanceTo(0.2)
        opening = station.GetOutputPort("gripper.state").Eval(context)[0]
        # 0.15 m/s for 0.2 s: not yet at 0.03 (from 0.085).
        self.assertGreater(opening, 0.085 - 0.15 * 0.2 - 0.002)
        simulator.AdvanceTo(0.8)
        opening = station.GetOutputPort("gripper.state").Eval(context)[0]
        self.assertAlmostEqual(opening, 0.03, delta=1e-3)
        q = plant.GetPositions(plant.GetMyContextFromRoot(context),
                               plant.GetModelInstanceByName("robotiq_2f85"))
        self.assertAlmostEqual(q[0], q[1], delta=1e-4)

    def test_joint_position_out_of_limits_is_named(self):
        """An initial arm position beyond a limit names the joint."""
        scenario = load_scenario(
            filename="scenarios.yaml", scenario_name="Station",
            scenario_text="{initial_arm_positions: [0, 0, 0, 0.5, 0, 1.5, 0]}")
        with self.assertRaisesRegex(ScenarioError, "fr3_joint4"):
            MakeStation(scenario)

    def test_missing_model_file_is_named(self):
        """A directive with a missing model file names the file."""
        scenario = load_scenario(
            filename="scenarios.yaml", scenario_name="Station",
            scenario_text="""{directives: [{add_model: {name: ghost,
                file: "package://novaplan_models/scene/ghost.sdf"}}]}""")
        with self.assertRaisesRegex(ScenarioError, "ghost.sdf"):
            MakeStation(scenario)


class TestWholeProgram(unittest.TestCase):
    def _run(self, scenario_name):
        command = [sys.executable, "-m", "novaplan_drake.cli", "station",
                   "run", "--scenario-file", TEST_SCENARIOS,
                   "--scenario-name", scenario_name, "--scenario-text",
                   "{simulation_duration: 0.0625}", "--json"]
        with tempfile.TemporaryDirectory() as temp:
            graphviz = Path(temp) / "station.dot"
            completed = subprocess.run(command + ["--graphviz",
                                                  str(graphviz)],
                                       capture_output=True, text=True,
                                       timeout=300)
            self.assertEqual(completed.returncode, 0, completed.stderr)
            result = json.loads(completed.stdout.strip().splitlines()[-1])
            self.assertEqual(result["sim_seconds"], 0.0625)
            return graphviz.read_text()

    def test_defaults_program(self):
        """`novaplan station run` runs the Defaults scenario."""
        self._run("Defaults")

    def test_one_of_everything_program(self):
        """`novaplan station run` runs OneOfEverything and dumps Graphviz."""
        dot = self._run("OneOfEverything")
        for name in ("fr3.impedance_controller", "scene_camera.depth_model",
                     "gripper.driver"):
            self.assertIn(name, dot)


if __name__ == "__main__":
    unittest.main()
