"""Colour sorting: the predicate on hand-made states, and the yellow slot's
low tolerance in simulation."""

import unittest

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from novaplan_drake.tasks import get_task
from novaplan_drake.tasks.base import BLOCK_SIZE
from test_tasks_scenarios import build, hold_arm

SEATED = 0.005 + BLOCK_SIZE / 2  # centre of a block on a container floor


class TestSortingPredicate(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.task = get_task("sorting")
        cls.station, cls.plant, _, _ = build(cls.task)

    def setUp(self):
        self.context = self.station.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.task.apply_initial_poses(self.plant, self.plant_context, 3)
        self.X = self.task.initial_poses(3)

    def put(self, block, container, offset=(0, 0, 0), rpy=(0, 0, 0)):
        """Poses a block in a container's frame."""
        X_WC = self.X[container]
        X_CB = RigidTransform(RollPitchYaw(*rpy),
                              np.add([0, 0, SEATED], offset))
        self.plant.SetFreeBodyPose(self.plant_context,
                                   self.plant.GetBodyByName(block),
                                   X_WC @ X_CB)

    def progress(self):
        return self.task.progress(self.plant, self.plant_context)

    def test_all_sorted(self):
        """Each block in its own container is success."""
        for block, container in self.task.containers.items():
            self.put(block, container, (0.002, -0.001, 0), (0, 0, 0.02))
        result = self.progress()
        self.assertTrue(result.success)
        self.assertEqual(result.progress, 1.0)

    def test_partial_and_wrong_container(self):
        """Two of three is 2/3; a block in the wrong bin does not count."""
        self.put("block_red", "bin_red")
        self.put("block_yellow", "slot_yellow")
        self.put("block_blue", "bin_red", (0.0, 0.0, BLOCK_SIZE))
        result = self.progress()
        self.assertFalse(result.success)
        self.assertAlmostEqual(result.progress, 2 / 3)
        self.assertEqual(result.details["sorted"],
                         ["block_red", "block_yellow"])

    def test_slot_needs_a_seated_block(self):
        """On the slot's rim (22 mm high), tilted 8 degrees or off the
        pocket the yellow block is not in; flipped onto another face it is."""
        for offset, rpy in (((0, 0, 0.022), (0, 0, 0)),
                            ((0, 0, 0.002), (np.radians(8), 0, 0)),
                            ((0.03, 0, 0), (0, 0, 0))):
            self.put("block_yellow", "slot_yellow", offset, rpy)
            self.assertNotIn("block_yellow", self.progress().details["sorted"])
        self.put("block_yellow", "slot_yellow", (0, 0, 0), (np.pi / 2, 0, 0))
        self.assertIn("block_yellow", self.progress().details["sorted"])

    def test_bin_accepts_a_leaning_block(self):
        """A block leaning on a bin's wall is in the bin; above the rim or
        outside the walls it is not."""
        self.put("block_red", "bin_red", (0.05, 0, 0.01), (0, 0.4, 0))
        self.assertIn("block_red", self.progress().details["sorted"])
        self.put("block_red", "bin_red", (0, 0, 0.05))
        self.assertNotIn("block_red", self.progress().details["sorted"])
        self.put("block_red", "bin_red", (0.09, 0, 0))
        self.assertNotIn("block_red", self.progress().details["sorted"])

    def test_held_blocks_do_not_count(self):
        """A block the gripper still holds is not sorted."""
        for block, container in self.task.containers.items():
            self.put(block, container)
        X_WO = {n: self.plant.EvalBodyPoseInWorld(
            self.plant_context, self.plant.GetBodyByName(n))
            for n in self.X}
        self.assertEqual(self.task.sorted_blocks(X_WO, held=["block_blue"]),
                         ["block_red", "block_yellow"])

    def test_initial_layout(self):
        """Blocks start on the table in the near half, containers in a row
        in the far half, in an order that changes with the seed."""
        orders = set()
        for seed in range(6):
            X = self.task.initial_poses(seed)
            for block in self.task.blocks:
                self.assertLess(X[block].translation()[0], 0.47)
                self.assertAlmostEqual(X[block].translation()[2],
                                       BLOCK_SIZE / 2)
            rows = sorted(self.task.containers.values(),
                          key=lambda c: X[c].translation()[1])
            orders.add(tuple(rows))
            for container in rows:
                self.assertGreater(X[container].translation()[0], 0.59)
        self.assertGreater(len(orders), 1)

    def test_oracle_plan(self):
        """One pick-and-place into each matching container."""
        plan = self.task.oracle_plan()
        self.assertEqual([(a.object, a.target, a.relation) for a in plan],
                         [("block_red", "bin_red", "in"),
                          ("block_blue", "bin_blue", "in"),
                          ("block_yellow", "slot_yellow", "in")])
        self.assertEqual(plan[2].text,
                         "put the yellow block into the yellow slot")


class TestSlotTolerance(unittest.TestCase):
    def drop(self, offset, yaw):
        """Releases the yellow block 2 mm above the slot's rim at an offset
        from the pocket's centre; returns its height above the slot origin
        after 1 s and the task's verdict."""
        task = get_task("sorting")
        station, plant, simulator, plant_context = build(task)
        task.apply_initial_poses(plant, plant_context, 0)
        X_WS = task.initial_poses(0)["slot_yellow"]
        X_SB = RigidTransform(RotationMatrix.MakeZRotation(yaw),
                              [offset, 0, 0.027 + BLOCK_SIZE / 2 + 0.002])
        plant.SetFreeBodyPose(plant_context,
                              plant.GetBodyByName("block_yellow"), X_WS @ X_SB)
        hold_arm(station, plant, simulator, plant_context)
        simulator.AdvanceTo(1.0)
        X_WB = plant.EvalBodyPoseInWorld(plant_context,
                                         plant.GetBodyByName("block_yellow"))
        sorted_ = task.progress(plant, plant_context).details["sorted"]
        return (X_WS.inverse() @ X_WB).translation()[2], (
            "block_yellow" in sorted_)

    def test_aligned_block_drops_in(self):
        """Within 1 mm and 1 degree the block slides into the pocket."""
        z, seated = self.drop(0.001, np.radians(1))
        self.assertAlmostEqual(z, SEATED, delta=1e-3)
        self.assertTrue(seated)

    def test_misaligned_block_jams_on_the_rim(self):
        """3 mm off (clearance 1.6 mm) or 5 degrees yawed, it stays on the
        rim."""
        for offset, yaw in ((0.003, 0.0), (0.0, np.radians(5))):
            with self.subTest(offset=offset, yaw=yaw):
                z, seated = self.drop(offset, yaw)
                self.assertGreater(z, SEATED + 0.005)
                self.assertFalse(seated)


if __name__ == "__main__":
    unittest.main()
