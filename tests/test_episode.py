"""The episode diagram builds with every stage wired through ports."""

import unittest

from novaplan_drake.episode import METHODS, build_episode, planner_config_for
from novaplan_drake.scenario import load_scenario
from novaplan_drake.tasks import get_task


class TestEpisode(unittest.TestCase):
    def test_build_stacking_episode(self):
        """Station, planner, grounding, motion source and filters are there."""
        task = get_task("stacking")
        scenario = load_scenario(filename=task.scenario_file,
                                 scenario_name=task.scenario_name)
        episode = build_episode(scenario=scenario, task=task, seed=0)
        for name in ("station", "planner", "flow_grounding",
                     "fr3.motion_source", "fr3.safety_filter",
                     "fr3.impedance_controller", "fr3.torque_filter"):
            self.assertTrue(episode.diagram.HasSubsystemNamed(name), name)

    def test_methods_and_ablations(self):
        """Each method maps to its planner settings; unknown ones fail."""
        self.assertEqual(planner_config_for("novaflow", 0).method,
                         "novaflow")
        self.assertFalse(planner_config_for("novaplan-no-recovery",
                                            0).recovery_enabled)
        self.assertFalse(planner_config_for("novaplan-no-hand-flow",
                                            0).hand_flow_enabled)
        self.assertEqual(planner_config_for("novaplan-greedy",
                                            0).planning_mode, "greedy")
        self.assertEqual(len(METHODS), 5)
        with self.assertRaisesRegex(ValueError, "pi0"):
            planner_config_for("pi0", 0)

    def test_scenario_planner_settings_reach_the_planner(self):
        """The scenario's `planner:` is the base; a method's ablation and
        the overrides apply on top."""
        scenario = load_scenario(filename="test_scenarios.yaml",
                                 scenario_name="OneOfEverything")
        self.assertEqual(scenario.planner.execution_candidates, 4)
        config = planner_config_for("novaplan-no-recovery", 3,
                                    scenario.planner, beam_width=2)
        self.assertEqual(config.planning_mode, "greedy")
        self.assertEqual(config.execution_candidates, 4)
        self.assertFalse(config.recovery_enabled)
        self.assertEqual((config.seed, config.beam_width), (3, 2))
        task = get_task("stacking")
        stacking = load_scenario(
            filename=task.scenario_file, scenario_name=task.scenario_name,
            scenario_text="{planner: {execution_candidates: 3}}")
        episode = build_episode(scenario=stacking, task=task, seed=0)
        self.assertEqual(episode.planner._config.execution_candidates, 3)
        with self.assertRaisesRegex(Exception, "beam_widht"):
            load_scenario(filename=task.scenario_file,
                          scenario_name=task.scenario_name,
                          scenario_text="{planner: {beam_widht: 3}}")

    def test_demo_command_offers_every_method(self):
        """`novaplan demo --method` accepts exactly episode.METHODS."""
        from novaplan_drake.cli import make_parser
        parser = make_parser()
        demo = parser._subparsers._group_actions[0].choices["demo"]
        (method,) = [a for a in demo._actions if a.dest == "method"]
        self.assertEqual(tuple(method.choices), METHODS)


if __name__ == "__main__":
    unittest.main()
