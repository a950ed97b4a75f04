"""The twin imagines a drawer opening: a body on a slide, pulled by its
handle, and what lies in it rides along.

On the twin's own TwinScene of the Search scenario (the cabinet's drawers
on prismatic joints, the blue block hidden in one of them by the task's
seed); known answers from the tasks' predicates.
"""

import dataclasses
import unittest

import numpy as np
from pydrake.math import RigidTransform

from novaplan_drake.backends.embedded.twin_video import (
    DRAWER_LEAD_OUT_CLEARANCE,
    SLIDE_OPEN_FRACTION,
    TwinScene,
    TwinVideoConfig,
    drawer_lead_out,
    goal_pose,
    plan_rollout,
)
from novaplan_drake.scenario import load_scenario
from novaplan_drake.tasks import get_task
from novaplan_drake.tasks.search import DRAWER_OPEN, in_drawer
from novaplan_drake.types import Action, CameraIntrinsics

X_WCAMERA = RigidTransform([1.1, 0.0, 0.5])


class DrawerTwinTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.task = get_task("search")
        scenario = load_scenario(filename=cls.task.scenario_file,
                                 scenario_name=cls.task.scenario_name)
        cls.scene = TwinScene(scenario.directives,
                              CameraIntrinsics(160, 90, 80.0, 80.0, 79.5,
                                               44.5), X_WCAMERA)
        cls.seed = 0
        cls.hidden = cls.task.hidden_drawer(cls.seed)
        cls.X_W_block = cls.task.initial_poses(cls.seed)[cls.task.target]

    def setUp(self):
        self.scene.set_object_pose(self.task.target, self.X_W_block)
        for drawer in self.task.drawers:
            self.scene.set_object_pose(
                drawer, self.scene.objects()[drawer].slid_to(0.0))

    def action(self, verb="open"):
        return Action(text=f"{verb} the drawer", track_object=self.hidden,
                      verb=verb, object=self.hidden)

    def test_drawers_are_objects_on_slides(self):
        objects = self.scene.objects()
        for drawer in self.task.drawers:
            obj = objects[drawer]
            self.assertTrue(obj.slides)
            self.assertFalse(obj.movable)
            np.testing.assert_allclose(obj.slide_axis_W, [1.0, 0.0, 0.0],
                                       atol=1e-12)
            self.assertEqual(obj.slide_limits, (0.0, 0.13))
            self.assertIn("handle_centre", obj.frames_O)
        self.assertFalse(objects["block_blue"].slides)

    def test_setting_a_pose_moves_the_joint(self):
        drawer = self.scene.objects()[self.hidden]
        self.scene.set_object_pose(self.hidden, drawer.slid_to(0.05))
        self.assertAlmostEqual(self.scene.objects()[self.hidden]
                               .slide_position, 0.05)
        # Beyond the travel: clamped at the joint's limit.
        self.scene.set_object_pose(self.hidden, drawer.slid_to(0.5))
        self.assertAlmostEqual(self.scene.objects()[self.hidden]
                               .slide_position, 0.13)

    def test_opening_pulls_the_drawer_and_its_contents(self):
        objects = self.scene.objects()
        drawer = objects[self.hidden]
        goal = goal_pose(self.action(), objects, self.hidden)
        travel = (goal.translation() - drawer.X_WO.translation())[0]
        self.assertAlmostEqual(travel, SLIDE_OPEN_FRACTION * 0.13)
        self.assertGreaterEqual(travel, DRAWER_OPEN)
        plan = plan_rollout(self.action(), objects, X_WCAMERA,
                            TwinVideoConfig(severity="clean"),
                            np.random.default_rng(1), draw_artifacts=False)
        self.assertEqual(set(plan.riders), {self.task.target})
        # The drawer only slides: every frame is on its axis, no turn.
        for X in plan.X_WO:
            offset = X.translation() - drawer.X_WO.translation()
            self.assertAlmostEqual(float(np.linalg.norm(offset[1:])), 0.0)
            np.testing.assert_allclose(X.rotation().matrix(),
                                       drawer.X_WO.rotation().matrix(),
                                       atol=1e-12)
        self.assertAlmostEqual(plan.X_WO[-1].translation()[0]
                               - drawer.X_WO.translation()[0], travel)
        # The block rides in it: still inside the opened drawer, moved by
        # the same travel.
        last = len(plan.X_WO) - 1
        X_W_block_end = plan.rider_pose(self.task.target, last)
        np.testing.assert_allclose(
            X_W_block_end.translation() - self.X_W_block.translation(),
            [travel, 0.0, 0.0], atol=1e-9)
        X_W_floor = plan.X_WO[-1] @ drawer.frames_O["floor_centre"]
        self.assertTrue(in_drawer(X_W_block_end, X_W_floor))
        # The hand holds the handle through the pull.
        X_W_handle = [X @ drawer.frames_O["handle_centre"]
                      for X in plan.X_WO]
        hand_to_handle = [np.linalg.norm(X_WH.translation()
                                         - X_H.translation())
                          for X_WH, X_H in zip(plan.X_WH, X_W_handle)
                          if X_WH is not None]
        self.assertLess(min(hand_to_handle), 0.15)

    def test_posing_a_frame_moves_the_drawer_and_its_contents(self):
        from novaplan_drake.backends.embedded.twin_video import (
            TwinVideoGenerator)
        objects = self.scene.objects()
        plan = plan_rollout(self.action(), objects, X_WCAMERA,
                            TwinVideoConfig(severity="clean"),
                            np.random.default_rng(1), draw_artifacts=False)
        for k in range(len(plan.X_WO)):
            TwinVideoGenerator._pose_frame(self.scene, plan, k)
        moved = self.scene.objects()
        self.assertGreater(moved[self.hidden].slide_position, DRAWER_OPEN)
        np.testing.assert_allclose(
            moved[self.task.target].X_WO.translation(),
            plan.rider_pose(self.task.target,
                            len(plan.X_WO) - 1).translation())

    def test_only_open_and_close(self):
        objects = self.scene.objects()
        with self.assertRaisesRegex(ValueError, "only opens or closes"):
            plan_rollout(Action(text="lift the drawer",
                                track_object=self.hidden, verb="lift",
                                object=self.hidden), objects, X_WCAMERA,
                         TwinVideoConfig(), np.random.default_rng(0))
        closed = goal_pose(self.action("close"), objects, self.hidden)
        self.assertTrue(closed.IsNearlyEqualTo(objects[self.hidden].X_WO,
                                               1e-12))

    def test_a_block_comes_straight_up_out_of_the_drawer_and_over_the_front(
            self):
        """Taken from the open drawer to the cabinet's top, the block rises
        straight up until its bottom clears the cabinet's top, and never
        passes through the cabinet's front; on the table it has no
        lead-out."""
        drawer = self.scene.objects()[self.hidden]
        opening = 0.107  # what search seed 9's first motion opened
        self.scene.set_object_pose(self.hidden, drawer.slid_to(opening))
        self.scene.set_object_pose(self.task.target, RigidTransform(
            self.X_W_block.rotation(),
            self.X_W_block.translation() + [opening, 0.0, 0.0]))
        objects = self.scene.objects()
        block, cabinet = objects[self.task.target], objects["cabinet"]
        retrieve = Action(text="put the blue block on top of the cabinet",
                          track_object=self.task.target, verb="pick_place",
                          object=self.task.target, target="cabinet",
                          relation="on")
        goal = goal_pose(retrieve, objects, self.task.target)
        X_out = drawer_lead_out(block, objects, goal)
        np.testing.assert_allclose(X_out.translation()[:2],
                                   block.X_WO.translation()[:2])
        bottom_below_origin = block.X_WO.translation()[2] - block.bottom_z()
        self.assertAlmostEqual(
            X_out.translation()[2] - bottom_below_origin,
            cabinet.top_z() + DRAWER_LEAD_OUT_CLEARANCE, places=9)
        plan = plan_rollout(retrieve, objects, X_WCAMERA,
                            TwinVideoConfig(severity="clean"),
                            np.random.default_rng(4), draw_artifacts=False)
        p = np.array([X.translation() for X in plan.X_WO])
        start = block.X_WO.translation()
        sideways = np.linalg.norm(p[:, :2] - start[:2], axis=1)
        risen = np.flatnonzero(p[:, 2] >= X_out.translation()[2] - 1e-9)
        self.assertTrue(risen.size)
        self.assertTrue(np.all(sideways[:risen[0]] < 1e-9))
        # The block's rear face (its half-diagonal behind its centre)
        # is behind the cabinet's front only above the cabinet's top.
        front_x = cabinet.X_WO.translation()[0] + cabinet.upper_O[0]
        half_diagonal = float(np.linalg.norm(block.half_extents[:2]))
        behind = p[:, 0] - half_diagonal < front_x
        self.assertTrue(np.any(behind))
        self.assertTrue(np.all(p[behind, 2] - bottom_below_origin
                               >= cabinet.top_z() - 1e-9))
        self.assertGreater(sideways[-1], 0.1)
        # Back on the table (no drawer holds it): none.
        on_table = dataclasses.replace(block, X_WO=RigidTransform(
            [0.6, 0.3, bottom_below_origin]))
        objects[self.task.target] = on_table
        self.assertIsNone(drawer_lead_out(on_table, objects, goal))


if __name__ == "__main__":
    unittest.main()
