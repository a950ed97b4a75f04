"""NovaFlow's tasks: mug hanging, block insertion, cup on saucer and plant
watering, on hand-made states and (where physics decides) in simulation."""

import unittest
from unittest import mock

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from novaplan_drake.tasks import get_task
from novaplan_drake.tasks.base import BLOCK_SIZE
from novaplan_drake.tasks.geometry import held_by_gripper
from test_tasks_scenarios import build, hold_arm

HELD = "novaplan_drake.tasks.novaflow_tasks.held_by_gripper"


class _Scene(unittest.TestCase):
    task_name = ""

    @classmethod
    def setUpClass(cls):
        cls.task = get_task(cls.task_name)
        cls.station, cls.plant, _, _ = build(cls.task)

    def setUp(self):
        self.context = self.station.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.task.apply_initial_poses(self.plant, self.plant_context, 2)
        self.X = self.task.initial_poses(2)

    def pose(self, name, X_WO):
        self.plant.SetFreeBodyPose(self.plant_context,
                                   self.plant.GetBodyByName(name), X_WO)

    def frame(self, model, frame):
        instance = self.plant.GetModelInstanceByName(model)
        return self.plant.GetFrameByName(frame, instance)

    def progress(self):
        return self.task.progress(self.plant, self.plant_context)


class TestHangMug(_Scene):
    task_name = "hang_mug"

    def hung_pose(self, along=0.6, dz=0.0):
        """The mug with the rack's arm through the middle of its handle's
        opening, `along` of the way from the arm's root to its tip."""
        root = self.frame("rack_blue", "arm_root").CalcPoseInWorld(
            self.plant_context)
        tip = self.frame("rack_blue", "arm_tip").CalcPoseInWorld(
            self.plant_context)
        p = (1 - along) * root.translation() + along * tip.translation()
        R = self.X["rack_blue"].rotation()
        X_MO = self.frame("mug_red", "handle_opening").GetFixedPoseInBodyFrame()
        return RigidTransform(R, p + [0, 0, dz] - R @ X_MO.translation())

    def test_hung_is_success(self):
        """The arm through the handle, the mug in the air, released: success."""
        self.pose("mug_red", self.hung_pose())
        result = self.progress()
        self.assertTrue(result.success, result.details)
        self.assertEqual(result.progress, 1.0)

    def test_partial_states(self):
        """Still held: 0.5; lifted beside the arm: 0.25; on the table: 0."""
        self.pose("mug_red", self.hung_pose())
        with mock.patch(HELD, return_value=True):
            self.assertEqual(self.progress().progress, 0.5)
        self.pose("mug_red", self.hung_pose() @ RigidTransform([0, 0.04, 0]))
        result = self.progress()
        self.assertFalse(result.details["through_handle"])
        self.assertEqual(result.progress, 0.25)
        self.pose("mug_red", self.X["mug_red"])
        self.assertEqual(self.progress().progress, 0.0)

    def test_released_mug_stays_hung(self):
        """Let go with its handle resting on the arm, the mug swings on the
        arm and still hangs 2 s later."""
        station, plant, simulator, plant_context = build(self.task)
        self.task.apply_initial_poses(plant, plant_context, 2)
        plant.SetFreeBodyPose(plant_context, plant.GetBodyByName("mug_red"),
                              self.hung_pose(dz=-0.0155))
        hold_arm(station, plant, simulator, plant_context)
        simulator.AdvanceTo(2.0)
        result = self.task.progress(plant, plant_context)
        self.assertTrue(result.success, result.details)

    def test_held_by_gripper_reads_contact(self):
        """An object pressed into a pad counts as held; apart it does not."""
        pad = self.plant.GetBodyByName("left_finger")
        X_WF = self.plant.EvalBodyPoseInWorld(self.plant_context, pad)
        self.assertFalse(held_by_gripper(self.plant, self.plant_context,
                                         "mug_red"))
        self.pose("mug_red", X_WF @ RigidTransform([0, 0.03, -0.04]))
        self.assertTrue(held_by_gripper(self.plant, self.plant_context,
                                        "mug_red"))


class TestInsertion(_Scene):
    task_name = "insertion"

    def in_box(self, xyz, rpy=(0, 0, 0)):
        self.pose("block_yellow", self.X["box_purple"]
                  @ RigidTransform(RollPitchYaw(*rpy), xyz))

    def test_inside_is_success(self):
        """The block on the box's floor, or lying tilted inside, is in."""
        for xyz, rpy in (((0, 0, 0.005 + BLOCK_SIZE / 2), (0, 0, 0.3)),
                         ((0.03, -0.02, 0.04), (0.5, 0.2, 0))):
            self.in_box(xyz, rpy)
            result = self.progress()
            self.assertTrue(result.success, result.details)

    def test_partial_and_false_states(self):
        """Half through the lid's hole: 0.5; on the lid beside the hole or
        on the table: 0."""
        self.in_box((0, 0, 0.08 + BLOCK_SIZE / 2))
        result = self.progress()
        self.assertEqual((result.success, result.progress), (False, 0.5))
        self.in_box((0.045, 0, 0.09 + BLOCK_SIZE / 2))
        self.assertEqual(self.progress().progress, 0.0)
        self.pose("block_yellow", self.X["block_yellow"])
        self.assertEqual(self.progress().progress, 0.0)

    def drop(self, offset):
        station, plant, simulator, plant_context = build(self.task)
        self.task.apply_initial_poses(plant, plant_context, 2)
        plant.SetFreeBodyPose(
            plant_context, plant.GetBodyByName("block_yellow"),
            self.X["box_purple"] @ RigidTransform(
                [offset, 0, 0.09 + BLOCK_SIZE / 2 + 0.002]))
        hold_arm(station, plant, simulator, plant_context)
        simulator.AdvanceTo(1.0)
        return self.task.progress(plant, plant_context)

    def test_hole_tolerance_in_simulation(self):
        """Released 1 mm off centre over the 54 mm hole, the block drops in;
        4 mm off, it catches on the lid."""
        self.assertTrue(self.drop(0.001).success)
        self.assertFalse(self.drop(0.004).success)


class TestCupSaucer(_Scene):
    task_name = "cup_saucer"

    def on_saucer(self, xyz, rpy=(0, 0, 0)):
        self.pose("cup_green", self.X["saucer_yellow"]
                  @ RigidTransform(RollPitchYaw(*rpy), xyz))

    def test_on_saucer_is_success(self):
        """Standing on the saucer within 4 cm of its centre: success; still
        held: 0.5."""
        self.on_saucer((0.03, -0.02, 0.01))
        self.assertTrue(self.progress().success)
        with mock.patch(HELD, return_value=True):
            self.assertEqual(self.progress().progress, 0.5)

    def test_partial_and_false_states(self):
        """Overhanging the rim (5.5 cm off): 0.5; tilted 20 degrees: not
        success; on the table away from it: 0."""
        self.on_saucer((0.055, 0, 0.01))
        result = self.progress()
        self.assertEqual((result.success, result.progress), (False, 0.5))
        self.on_saucer((0, 0, 0.02), (np.radians(20), 0, 0))
        self.assertFalse(self.progress().success)
        self.pose("cup_green", self.X["cup_green"])
        self.assertEqual(self.progress().progress, 0.0)

    def test_cup_set_down_on_saucer_stays(self):
        """Released 3 mm above the saucer, 2 cm off centre, the cup comes to
        rest on it: success."""
        station, plant, simulator, plant_context = build(self.task)
        self.task.apply_initial_poses(plant, plant_context, 2)
        plant.SetFreeBodyPose(plant_context, plant.GetBodyByName("cup_green"),
                              self.X["saucer_yellow"]
                              @ RigidTransform([0.02, 0, 0.013]))
        hold_arm(station, plant, simulator, plant_context)
        simulator.AdvanceTo(1.0)
        self.assertTrue(self.task.progress(plant, plant_context).success)


class TestWaterPlant(_Scene):
    task_name = "water_plant"

    def can_pose(self, pitch_deg, tip_offset=(0.01, 0.0, 0.08)):
        """The can pitched forward with its spout tip at an offset from the
        pot's rim centre."""
        rim = self.frame("plant", "pot_rim_centre").CalcPoseInWorld(
            self.plant_context).translation()
        p_CT = self.frame("can_blue", "spout_tip").GetFixedPoseInBodyFrame(
        ).translation()
        R = (RotationMatrix.MakeZRotation(0.4)
             @ RotationMatrix.MakeYRotation(np.radians(pitch_deg)))
        return RigidTransform(R, rim + tip_offset - R @ p_CT)

    def observe_poses(self, poses_by_time):
        self.task.reset()
        for time, X in poses_by_time:
            self.pose("can_blue", X)
            self.task.observe(self.plant, self.plant_context, time)
        return self.progress()

    def test_pouring_for_a_second_is_success(self):
        """Pitched 45 degrees with the spout over the pot, observed at 20 Hz
        for 1.2 s: success."""
        times = np.arange(0, 1.21, 0.05)
        result = self.observe_poses([(t, self.can_pose(45)) for t in times])
        self.assertTrue(result.success, result.details)
        self.assertEqual(result.progress, 1.0)

    def test_interrupted_pouring_counts_its_parts(self):
        """Pouring 0.5 s, a pause, 0.35 s more: 0.85 s, no success."""
        times = np.arange(0, 1.21, 0.05)
        poses = [(t, self.can_pose(45 if (t < 0.52 or t > 0.83) else 0))
                 for t in times]
        result = self.observe_poses(poses)
        self.assertFalse(result.success)
        self.assertAlmostEqual(result.details["pour_time"], 0.85, delta=1e-6)
        self.assertAlmostEqual(result.progress, 0.5 + 0.5 * 0.85, delta=1e-6)

    def test_partial_states(self):
        """Over the pot but level: 0.5; tilted away from the plant in the
        air: 0.25; untouched: 0; pouring at the end but unobserved: 0.5."""
        level = self.observe_poses([(t, self.can_pose(0))
                                    for t in (0, 0.05, 0.1)])
        self.assertEqual(level.progress, 0.5)
        away = self.observe_poses([(0.0,
                                    self.can_pose(45, (0.2, 0.0, 0.1)))])
        self.assertEqual(away.progress, 0.25)
        self.task.reset()
        self.pose("can_blue", self.X["can_blue"])
        self.assertEqual(self.progress().progress, 0.0)
        self.pose("can_blue", self.can_pose(45))
        result = self.progress()
        self.assertEqual((result.success, result.progress), (False, 0.5))
        self.assertTrue(result.details["pouring_now"])


if __name__ == "__main__":
    unittest.main()
