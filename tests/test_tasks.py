"""Tests of the tasks' seeded scenes and ground-truth predicates."""

import unittest

import numpy as np
from pydrake.math import RigidTransform

from novaplan_drake.tasks import TaskError, get_task
from novaplan_drake.tasks.base import BLOCK_SIZE


def stacked(order, count, offset=(0.0, 0.0)):
    poses = {}
    for level, name in enumerate(order):
        if level < count:
            p = [0.5 + (offset[0] if level == count - 1 else 0.0),
                 0.0 + (offset[1] if level == count - 1 else 0.0),
                 (level + 0.5) * BLOCK_SIZE]
        else:
            p = [0.4, -0.2 + 0.1 * level, BLOCK_SIZE / 2]
        poses[name] = RigidTransform(p)
    return poses


class TestStacking(unittest.TestCase):
    def setUp(self):
        self.task = get_task("stacking")

    def test_layers_on_hand_made_states(self):
        """Layers count correctly stacked blocks from the bottom."""
        order = self.task.order
        self.assertEqual(self.task.layers(stacked(order, 4)), 4)
        self.assertEqual(self.task.layers(stacked(order, 3)), 3)
        self.assertEqual(self.task.layers(stacked(order, 2)), 2)
        self.assertEqual(self.task.layers(stacked(order, 1)), 0)
        # The top block 3 cm off the one below does not count.
        self.assertEqual(self.task.layers(stacked(order, 4, (0.03, 0))), 3)
        # A wrong order does not count either.
        wrong = stacked(order, 4)
        wrong[order[1]], wrong[order[2]] = wrong[order[2]], wrong[order[1]]
        self.assertEqual(self.task.layers(wrong), 0)

    def test_initial_scene_is_seeded_and_separated(self):
        """Same seed, same scene; blocks at least 11 cm apart, on the table."""
        a = self.task.initial_poses(3)
        b = self.task.initial_poses(3)
        c = self.task.initial_poses(4)
        for name in a:
            np.testing.assert_array_equal(a[name].GetAsMatrix4(),
                                          b[name].GetAsMatrix4())
            self.assertAlmostEqual(a[name].translation()[2], BLOCK_SIZE / 2)
        self.assertFalse(all(np.allclose(a[n].translation(),
                                         c[n].translation()) for n in a))
        points = [a[n].translation()[:2] for n in a]
        for i in range(len(points)):
            for j in range(i):
                self.assertGreaterEqual(
                    np.linalg.norm(points[i] - points[j]), 0.11 - 1e-9)

    def test_oracle_plan(self):
        """NovaFlow's decomposition stacks each block on the one below."""
        plan = self.task.oracle_plan()
        self.assertEqual([(a.track_object, a.target) for a in plan],
                         [("block_green", "block_red"),
                          ("block_blue", "block_green"),
                          ("block_yellow", "block_blue")])
        self.assertEqual(plan[0].text, "put the green block on the red block")

    def test_unknown_task_is_named(self):
        """An unknown task name lists the known ones."""
        with self.assertRaisesRegex(TaskError, "stacking"):
            get_task("juggling")


if __name__ == "__main__":
    unittest.main()
