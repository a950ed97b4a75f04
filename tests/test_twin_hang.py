"""The twin imagines a hang (the handle slides onto a rack's arm) and an
insertion into a hole (the peg goes straight down into its board's hole).

Known answers from the task's own predicate (HangMugTask.state: the arm's
segment passes through the handle opening), on SceneObjects made by hand
with the models' frames (arm_root/arm_tip, handle_opening), and from the
twin's own TwinScene on the HangMug scenario (the frames come from the
SDFs).
"""

import unittest
from dataclasses import replace as dc_replace

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from novaplan_drake.backends.embedded.twin_video import (
    HANG_LEAD_IN,
    HOLE_LEAD_IN,
    hole_frame_name,
    hole_lead_out,
    _named_frames,
    SceneObject,
    TwinVideoConfig,
    goal_pose,
    hang_goal_and_lead_in,
    is_hang,
    plan_rollout,
)
from novaplan_drake.tasks.assembly import peg_insertion
from novaplan_drake.tasks.novaflow_tasks import HangMugTask
from novaplan_drake.types import Action

ROOT_R = np.array([-0.008, 0.0, 0.20])
TIP_R = np.array([-0.118, 0.0, 0.20])
OPENING_M = np.array([0.0, 0.046, 0.045])


def _scene(rack_yaw=0.3, mug_yaw=-0.4):
    rack = SceneObject(
        "rack_blue", RigidTransform(RotationMatrix.MakeZRotation(rack_yaw),
                                    [0.62, 0.12, 0.0]),
        np.array([-0.118, -0.07, 0.0]), np.array([0.07, 0.07, 0.262]),
        movable=False, frames_O={"arm_root": RigidTransform(ROOT_R),
                                 "arm_tip": RigidTransform(TIP_R)})
    mug = SceneObject(
        "mug_red", RigidTransform(RotationMatrix.MakeZRotation(mug_yaw),
                                  [0.44, -0.15, 0.0]),
        np.array([-0.035, -0.035, 0.0]), np.array([0.035, 0.065, 0.085]),
        frames_O={"handle_opening": RigidTransform(OPENING_M)})
    return {"rack_blue": rack, "mug_red": mug}


HANG = Action(text="hang the red mug on the blue rack",
              track_object="mug_red", verb="hang", object="mug_red",
              target="rack_blue", relation="on")


def _arm_W(objects):
    rack = objects["rack_blue"]
    return (RigidTransform(rack.frame_W("arm_root")),
            RigidTransform(rack.frame_W("arm_tip")))


class HangGoalTest(unittest.TestCase):
    def test_goal_puts_the_arm_through_the_handle(self):
        for rack_yaw, mug_yaw in ((0.3, -0.4), (-0.2, 2.9), (0.0, 1.4)):
            objects = _scene(rack_yaw, mug_yaw)
            self.assertTrue(is_hang(HANG, objects))
            X_WM = goal_pose(HANG, objects, "mug_red")
            through, lowest = HangMugTask().state(X_WM, *_arm_W(objects))
            self.assertTrue(through, (rack_yaw, mug_yaw))
            self.assertGreater(lowest, 0.05)
            # Upright, turned by the nearer of the two yaws along the arm.
            rpy = RollPitchYaw(X_WM.rotation())
            self.assertAlmostEqual(rpy.roll_angle(), 0.0)
            self.assertAlmostEqual(rpy.pitch_angle(), 0.0)
            turn = np.angle(np.exp(1j * (rpy.yaw_angle() - mug_yaw)))
            self.assertLessEqual(abs(turn), np.pi / 2 + 1e-9)
            # Dropped until the opening's top bar rests on the arm, it is
            # still through.
            X_rested = RigidTransform(X_WM.rotation(),
                                      X_WM.translation() + [0, 0, -0.011])
            self.assertTrue(HangMugTask().state(X_rested,
                                                *_arm_W(objects))[0])

    def test_lead_in_is_beyond_the_tip_along_the_arm(self):
        objects = _scene()
        X_goal, X_lead = hang_goal_and_lead_in(objects["mug_red"],
                                               objects["rack_blue"])
        X_root, X_tip = _arm_W(objects)
        along = X_tip.translation() - X_root.translation()
        offset = X_lead.translation() - X_goal.translation()
        # Parallel to the arm, pointing past the tip.
        self.assertAlmostEqual(
            float(np.linalg.norm(np.cross(offset, along))), 0.0, places=9)
        self.assertGreater(float(offset @ along), 0.0)
        p_opening = X_lead @ OPENING_M
        past_tip = (p_opening - X_tip.translation()) @ (
            along / np.linalg.norm(along))
        self.assertAlmostEqual(past_tip, HANG_LEAD_IN, places=6)
        self.assertFalse(HangMugTask().state(X_lead, X_root, X_tip)[0])

    def test_not_a_hang_without_the_frames(self):
        objects = _scene()
        bare = dict(objects)
        bare["rack_blue"] = SceneObject(
            "rack_blue", objects["rack_blue"].X_WO,
            objects["rack_blue"].lower_O, objects["rack_blue"].upper_O,
            movable=False)
        self.assertFalse(is_hang(HANG, bare))
        place = Action(text="put the red mug on the blue rack",
                       track_object="mug_red", verb="pick_place",
                       object="mug_red", target="rack_blue", relation="on")
        self.assertFalse(is_hang(place, objects))
        with self.assertRaisesRegex(ValueError, "no frame 'spout'"):
            objects["mug_red"].frame_W("spout")


class HangRolloutTest(unittest.TestCase):
    def test_a_wrong_object_is_one_the_hand_can_pinch(self):
        """A free rack is the mug's only neighbour but wider than the
        hand's thumb reaches: the wrong-object artifact is dropped, and the
        rollout moves the mug (it raised 'thumb cannot reach' before)."""
        import dataclasses as dc
        objects = _scene()
        objects["rack_blue"] = dc.replace(objects["rack_blue"],
                                          movable=True)
        plan = plan_rollout(HANG, objects, RigidTransform([1.1, 0.0, 0.5]),
                            TwinVideoConfig(severity="custom",
                                            artifact_probabilities={
                                                "wrong_object": 1}),
                            np.random.default_rng(3))
        self.assertEqual(plan.moved_object, "mug_red")
        self.assertNotIn("wrong_object", plan.artifacts)

    def test_the_handle_slides_onto_the_arm(self):
        objects = _scene()
        plan = plan_rollout(HANG, objects, RigidTransform([1.1, 0.0, 0.5]),
                            TwinVideoConfig(severity="clean"),
                            np.random.default_rng(3), draw_artifacts=False)
        X_root, X_tip = _arm_W(objects)
        a, b = X_root.translation(), X_tip.translation()
        u = (b - a) / np.linalg.norm(b - a)

        def off_arm(X_WM):
            # The opening's distance from the arm's (infinite) line.
            d = X_WM @ OPENING_M - a
            return float(np.linalg.norm(d - (d @ u) * u))

        distances = [off_arm(X) for X in plan.X_WO]
        # It starts far from the arm, ends on it (HANG_DROP below its axis)
        # and is hung at the last frame.
        self.assertGreater(distances[0], 0.1)
        self.assertLess(distances[-1], 0.011)
        self.assertTrue(HangMugTask().state(plan.X_WO[-1], X_root, X_tip)[0])
        # Once on the arm's line it stays there: the last stretch of the
        # carry is a slide along the arm, not a sweep through it.
        first_on_line = next(k for k, d in enumerate(distances) if d < 0.012)
        self.assertTrue(all(d < 0.012 for d in distances[first_on_line:]))
        along = [float((X @ OPENING_M - a) @ u)
                 for X in plan.X_WO[first_on_line:]]
        self.assertGreater(along[0], np.linalg.norm(b - a))  # past the tip
        self.assertTrue(np.all(np.diff(along) <= 1e-9))  # then slides in


class HoleGoalTest(unittest.TestCase):
    def setUp(self):
        from novaplan_drake.resources import configure_parser, models_dir
        plant = MultibodyPlant(0.0)
        parser = configure_parser(Parser(plant))
        (board,) = parser.AddModels(str(models_dir() / "scene" /
                                        "board_red.sdf"))
        frames = _named_frames(plant, board,
                               plant.GetBodyByName("board_red", board))
        self.objects = {
            "board_red": SceneObject(
                "board_red", RigidTransform(RotationMatrix.MakeZRotation(0.2),
                                            [0.6, 0.0, 0.0]),
                np.array([-0.06, -0.13, 0.0]), np.array([0.06, 0.13, 0.035]),
                movable=False, frames_O=frames),
            "peg_green": SceneObject(
                "peg_green", RigidTransform(RotationMatrix.MakeZRotation(2.0),
                                            [0.42, 0.15, 0.0]),
                np.array([-0.012, -0.012, 0.0]),
                np.array([0.012, 0.012, 0.07]))}
        self.action = Action(text="insert the green peg into the red board",
                             track_object="peg_green", verb="insert",
                             object="peg_green", target="board_red",
                             relation="in")

    def test_the_goal_is_in_the_pegs_own_hole(self):
        self.assertEqual(hole_frame_name(self.action, self.objects,
                                         "peg_green"), "hole_peg_green")
        board = self.objects["board_red"]
        X_WH = board.X_WO @ board.frames_O["hole_peg_green"]
        X_goal = goal_pose(self.action, self.objects, "peg_green")
        self.assertTrue(peg_insertion(X_WH.inverse() @ X_goal))
        # Half a turn from the hole's yaw is as good (the profiles repeat),
        # and nearer the peg's own yaw of 2 rad.
        yaw = RollPitchYaw(X_goal.rotation()).yaw_angle()
        self.assertAlmostEqual(abs(np.angle(np.exp(1j * (yaw - 0.2)))),
                               np.pi)

    def test_the_peg_goes_in_straight_down(self):
        plan = plan_rollout(self.action, self.objects,
                            RigidTransform([1.1, 0.0, 0.5]),
                            TwinVideoConfig(severity="clean"),
                            np.random.default_rng(2), draw_artifacts=False)
        board = self.objects["board_red"]
        X_WH = board.X_WO @ board.frames_O["hole_peg_green"]
        # (The imagined goal is within the twin's goal jitter of the hole.)
        p_goal = plan.goal_X_WO.translation()
        heights = [X.translation()[2] - p_goal[2] for X in plan.X_WO]
        offsets = [np.linalg.norm(X.translation()[:2] - p_goal[:2])
                   for X in plan.X_WO]
        # Above the hole from the lead-in height down: no sideways motion.
        above = [k for k, h in enumerate(heights)
                 if offsets[k] < 1e-6 and h <= HOLE_LEAD_IN + 1e-9]
        self.assertTrue(above)
        first = above[0]
        # (The lead-in falls between two frames.)
        self.assertGreater(heights[first], 0.6 * HOLE_LEAD_IN)
        self.assertTrue(all(o < 1e-6 for o in offsets[first:]))
        self.assertTrue(np.all(np.diff(heights[first:]) <= 1e-9))
        self.assertTrue(peg_insertion(X_WH.inverse() @ plan.X_WO[-1]))


    def _jammed(self):
        """The green peg jammed in its hole's mouth (the recovery
        variant's settled lean), and an action that takes it out to the
        table beside the board."""
        from novaplan_drake.tasks.assembly import JAMMED_X_HP
        board = self.objects["board_red"]
        X_WH = board.X_WO @ board.frames_O["hole_peg_green"]
        objects = dict(self.objects)
        objects["peg_green"] = dc_replace(self.objects["peg_green"],
                                          X_WO=X_WH @ JAMMED_X_HP)
        take_out = Action(text="place the green peg on the table to the "
                               "right of the red board",
                          track_object="peg_green", verb="pick_place",
                          object="peg_green", target="board_red",
                          relation="right_of")
        return objects, X_WH, take_out

    def test_a_jammed_peg_comes_straight_up_out_of_its_hole(self):
        objects, X_WH, take_out = self._jammed()
        X_start = objects["peg_green"].X_WO
        X_out = hole_lead_out(objects["peg_green"], objects)
        np.testing.assert_allclose(X_out.translation()[:2],
                                   X_start.translation()[:2])
        self.assertAlmostEqual(X_out.translation()[2],
                               X_WH.translation()[2] + HOLE_LEAD_IN)
        np.testing.assert_allclose(X_out.rotation().matrix(),
                                   X_start.rotation().matrix(), atol=1e-12)
        # Not in its hole: standing on the table, or in another's hole.
        self.assertIsNone(hole_lead_out(self.objects["peg_green"],
                                        self.objects))
        blue_hole = objects["board_red"].X_WO @ objects[
            "board_red"].frames_O["hole_peg_blue"]
        self.assertIsNone(hole_lead_out(dc_replace(
            objects["peg_green"], X_WO=blue_hole), objects))
        for action in (take_out, self.action):
            plan = plan_rollout(action, objects,
                                RigidTransform([1.1, 0.0, 0.5]),
                                TwinVideoConfig(severity="clean"),
                                np.random.default_rng(3),
                                draw_artifacts=False)
            p = np.array([X.translation() for X in plan.X_WO])
            sideways = np.linalg.norm(p[:, :2] - X_start.translation()[:2],
                                      axis=1)
            # It does not move sideways before its bottom is at the
            # lead-in height (out of the hole, 2 cm over the board).
            rise = X_out.translation()[2] - X_start.translation()[2]
            out = np.flatnonzero(p[:, 2] - X_start.translation()[2]
                                 >= rise - 1e-9)
            self.assertTrue(out.size, action.verb)
            self.assertTrue(np.all(sideways[:out[0]] < 1e-9), action.verb)
            # (The lead-out height falls between two frames.)
            self.assertGreater(p[out[0] - 1, 2] - X_start.translation()[2],
                               0.6 * rise)
            self.assertGreater(sideways[-1], 0.0 if action is self.action
                               else 0.05)

    def test_the_take_out_ends_upright_on_the_table(self):
        objects, _, take_out = self._jammed()
        X_goal = goal_pose(take_out, objects, "peg_green")
        self.assertAlmostEqual(X_goal.rotation().matrix()[2, 2], 1.0)
        self.assertAlmostEqual(X_goal.translation()[2], 0.0, places=6)


class NamedFramesTest(unittest.TestCase):
    def test_the_models_frames_reach_the_twin(self):
        from novaplan_drake.resources import configure_parser, models_dir
        plant = MultibodyPlant(0.0)
        parser = configure_parser(Parser(plant))
        frames = {}
        for name in ("rack_blue", "mug_red"):
            (instance,) = parser.AddModels(
                str(models_dir() / "scene" / f"{name}.sdf"))
            body = plant.GetBodyByName(name, instance)
            frames[name] = _named_frames(plant, instance, body)
        plant.Finalize()
        self.assertEqual(set(frames["rack_blue"]), {"arm_root", "arm_tip"})
        np.testing.assert_allclose(
            frames["rack_blue"]["arm_tip"].translation(), TIP_R, atol=1e-9)
        np.testing.assert_allclose(
            frames["mug_red"]["handle_opening"].translation(), OPENING_M,
            atol=1e-9)


if __name__ == "__main__":
    unittest.main()
