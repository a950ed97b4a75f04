"""The scripted pick-and-place as a user runs it, and its pure parts."""

import json
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.demos.pick_place import (
    PickPlacePlan,
    grasp_orientation,
    keyframe_trajectory,
    minimum_jerk,
    pick_place_trajectory,
    seeded_plan,
)


class TestTrajectory(unittest.TestCase):
    def test_minimum_jerk_endpoints(self):
        """s(0) = 0, s(1) = 1, s(1/2) = 1/2, monotone in between."""
        f = np.linspace(0, 1, 101)
        s = minimum_jerk(f)
        self.assertAlmostEqual(s[0], 0.0)
        self.assertAlmostEqual(s[-1], 1.0)
        self.assertAlmostEqual(s[50], 0.5)
        self.assertTrue(np.all(np.diff(s) >= 0))

    def test_keyframes_are_reached_on_time(self):
        """Each keyframe's pose is reached after its duration."""
        X_a = RigidTransform([0.4, 0, 0.3])
        X_b = RigidTransform([0.5, 0.1, 0.2])
        trajectory = keyframe_trajectory([(0.0, X_a, 0.085),
                                          (1.0, X_b, 0.0)])
        self.assertAlmostEqual(trajectory.duration, 1.0)
        np.testing.assert_allclose(trajectory.X_WE[-1].translation(),
                                   X_b.translation())
        self.assertEqual(trajectory.gripper.opening_at(0.5), 0.085)
        self.assertEqual(trajectory.gripper.opening_at(1.0), 0.0)

    def test_grasp_orientation_points_down_across_faces(self):
        """The TCP z axis points down and its y axis is along a block face."""
        X_WO = RigidTransform(RotationMatrix.MakeZRotation(0.5), [0.5, 0, 0])
        R = grasp_orientation(X_WO).matrix()
        np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)
        face_normals = X_WO.rotation().matrix()[:, :2]
        self.assertAlmostEqual(np.max(np.abs(face_normals.T @ R[:, 1])), 1.0)

    def test_seeded_plan_is_deterministic(self):
        """The same seed gives the same start and goal; another seed not."""
        a, b, c = seeded_plan(3), seeded_plan(3), seeded_plan(4)
        np.testing.assert_array_equal(a.X_WO_start.GetAsMatrix4(),
                                      b.X_WO_start.GetAsMatrix4())
        self.assertFalse(np.allclose(a.X_WO_start.translation(),
                                     c.X_WO_start.translation()))

    def test_trajectory_closes_at_the_block(self):
        """The gripper closes only once the TCP is at the block centre."""
        plan = PickPlacePlan()
        trajectory = pick_place_trajectory(RigidTransform([0.3, 0, 0.45]),
                                           plan)
        close_time = trajectory.gripper.times[
            np.flatnonzero(trajectory.gripper.openings == 0.0)[0]]
        index = int(np.searchsorted(trajectory.times, close_time - 0.8))
        np.testing.assert_allclose(trajectory.X_WE[index].translation(),
                                   plan.X_WO_start.translation(), atol=1e-3)


class TestDemoProgram(unittest.TestCase):
    def test_pick_place_command(self):
        """`novaplan demo pick-place --headless --json --record` succeeds."""
        with tempfile.TemporaryDirectory() as temp:
            record = Path(temp) / "out" / "pick_place.html"
            completed = subprocess.run(
                [sys.executable, "-m", "novaplan_drake.cli", "demo",
                 "pick-place", "--headless", "--seed", "0", "--record",
                 str(record), "--json"],
                capture_output=True, text=True, timeout=600)
            self.assertEqual(completed.returncode, 0, completed.stderr)
            result = json.loads(completed.stdout.strip().splitlines()[-1])
            self.assertTrue(result["success"], result)
            self.assertLess(result["placement_error_m"], 0.01)
            # The block was really lifted (held by friction, not dragged).
            self.assertGreater(result["lifted_height_m"], 0.08)
            for key in ("sim_seconds", "wall_seconds"):
                self.assertGreater(result[key], 0.0)
            html = record.read_text()
            self.assertIn("<html", html.lower())
            self.assertIn("meshcat", html.lower())
            self.assertGreater(len(html), 100_000)

    def test_unknown_scenario_key_exits_with_a_named_error(self):
        """A typo'd override key exits 2 and names the key."""
        completed = subprocess.run(
            [sys.executable, "-m", "novaplan_drake.cli", "demo",
             "pick-place", "--headless", "--scenario-text",
             "{random_sead: 1}"], capture_output=True, text=True,
            timeout=300)
        self.assertEqual(completed.returncode, 2)
        self.assertIn("random_sead", completed.stderr)


if __name__ == "__main__":
    unittest.main()
