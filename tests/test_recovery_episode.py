"""A recovery exercised on purpose, through the whole episode diagram.

The twin video model is made to misplace the block (its placement_error
artifact, 1.7-2.0 cm, forced on the step's own rollouts); the arm executes
the grounded video faithfully, so the green block lands off the red one's
centre; the critic must say false (misalignment), the recovery policy must
choose a non-prehensile poke (one fingertip, a first-last-frame video,
grounded through hand flow), and the poke must bring the block within
tolerance, which the critic then confirms. Ground truth is read here, by
the test, never by the planner. About two minutes on two cores.
"""

import json
import tempfile
import unittest
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

from novaplan_drake.episode import build_episode
from novaplan_drake.planner import Phase
from novaplan_drake.station import station_plant
from novaplan_drake.tasks import get_task

# The twin at the task's resolution, every rollout misplaced by 1.7-2 cm.
MISPLACING_TWIN = (
    "{backends: {video: !TwinVideoConfig {width: 848, height: 480, "
    "severity: custom, artifact_probabilities: {placement_error: 1.0}, "
    "placement_error_range_m: [0.017, 0.02]}}}")


def _offset(plant, plant_context) -> float:
    """Ground truth: the green block's horizontal offset from the red's."""
    green, red = (plant.EvalBodyPoseInWorld(
        plant_context, plant.GetBodyByName(name)).translation()
        for name in ("block_green", "block_red"))
    return float(np.linalg.norm(green[:2] - red[:2]))


class TestPokeRecovery(unittest.TestCase):
    def test_placement_error_is_poked_into_place(self):
        task = get_task("stacking")
        scenario = task.load_scenario(MISPLACING_TWIN)
        run_dir = Path(tempfile.mkdtemp(prefix="poke_recovery_"))
        episode = build_episode(
            scenario=scenario, task=task, seed=0, run_dir=run_dir,
            planner_overrides=dict(planning_mode="greedy",
                                   execution_candidates=2, num_candidates=1))
        # The forced artifact is for the step's own rollouts only: once they
        # are made, the twin imagines cleanly again (the recovery's poke).
        video = episode.video
        generate = video.generate
        artifacts = []

        def generate_then_clean(*args, **kwargs):
            videos = generate(*args, **kwargs)
            artifacts.append([v.metadata["artifacts"] for v in videos])
            video.config.severity = "clean"
            return videos

        video.generate = generate_then_clean
        simulator = Simulator(episode.diagram)
        ApplySimulatorConfig(scenario.simulator_config, simulator)
        root = simulator.get_mutable_context()
        plant = station_plant(episode.station)
        plant_context = plant.GetMyMutableContextFromRoot(root)
        task.apply_initial_poses(plant, plant_context, 0)
        episode.snapshot_source.attach(root)
        planner_context = episode.planner.GetMyContextFromRoot(root)
        simulator.Initialize()
        offset_before_poke = None
        state = None
        while root.get_time() < 45.0:
            simulator.AdvanceTo(root.get_time() + 0.25)
            state = episode.planner.GetOutputPort("planner_state").Eval(
                planner_context)
            if state.recoveries >= 1 and offset_before_poke is None:
                offset_before_poke = _offset(plant, plant_context)
            if state.step >= 1 or state.phase in (Phase.DONE, Phase.FAILED):
                break
        step = run_dir / "step_000"
        first = json.loads((step / "verdict_1.json").read_text())
        recovery = json.loads((step / "recovery_1.json").read_text())
        self.assertEqual(artifacts[0], [["placement_error"]] * 2)
        # The misplacement the twin imagined is what the arm did.
        self.assertIsNotNone(offset_before_poke)
        self.assertGreater(offset_before_poke, 0.012)
        self.assertLess(offset_before_poke, 0.025)
        # The critic says false, the policy pokes.
        self.assertFalse(first["success"])
        self.assertEqual(first["failure_mode"], "misalignment")
        self.assertEqual(recovery["mode"], "non_prehensile")
        self.assertIsNotNone(recovery["contact_pixel"])
        grounded = json.loads((step / "grounded_motion_2.json").read_text())
        self.assertEqual(grounded["quality"]["grounding_mode"],
                         "non_prehensile")
        self.assertTrue(grounded["valid"], grounded["rejection_reason"])
        # The poke brings it within tolerance, and the critic agrees.
        second = json.loads((step / "verdict_2.json").read_text())
        self.assertTrue(second["success"], second["reason"])
        self.assertEqual(state.step, 1)
        self.assertLess(_offset(plant, plant_context), 0.01)
        self.assertLess(_offset(plant, plant_context),
                        offset_before_poke - 0.005)


if __name__ == "__main__":
    unittest.main()
