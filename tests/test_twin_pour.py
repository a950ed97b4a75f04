"""The twin imagines pouring: the can's spout over the pot, held tilted.

Known answers from the task's own predicate (WaterPlantTask.pour_state),
with the models' frames (spout_tip, pot_rim_centre) read from the SDFs.
"""

import unittest

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from novaplan_drake.backends.embedded.twin_video import (
    POUR_PITCH,
    SceneObject,
    TwinVideoConfig,
    _named_frames,
    goal_pose,
    is_pour,
    plan_rollout,
    pour_poses,
)
from novaplan_drake.resources import configure_parser, models_dir
from novaplan_drake.tasks.novaflow_tasks import WaterPlantTask
from novaplan_drake.types import Action


def _model_frames(name):
    plant = MultibodyPlant(0.0)
    parser = configure_parser(Parser(plant))
    (instance,) = parser.AddModels(str(models_dir() / "scene" /
                                       f"{name}.sdf"))
    return _named_frames(plant, instance, plant.GetBodyByName(name,
                                                             instance))


FRAMES = {name: _model_frames(name) for name in ("can_blue", "plant")}


def _scene(can_yaw=0.4, plant_xy=(0.61, 0.09)):
    can = SceneObject(
        "can_blue", RigidTransform(RotationMatrix.MakeZRotation(can_yaw),
                                   [0.43, -0.15, 0.0]),
        np.array([-0.04, -0.04, 0.0]), np.array([0.145, 0.04, 0.14]),
        frames_O=FRAMES["can_blue"])
    plant = SceneObject(
        "plant", RigidTransform([*plant_xy, 0.0]),
        np.array([-0.07, -0.07, 0.0]), np.array([0.07, 0.07, 0.2]),
        frames_O=FRAMES["plant"])
    return {"can_blue": can, "plant": plant}


POUR = Action(text="pick up the blue watering can and pour water over the "
                   "plant", track_object="can_blue", verb="pour",
              object="can_blue", target="plant", relation="over")


def _pour_state(objects, X_WC):
    task = WaterPlantTask()
    tip = X_WC @ FRAMES["can_blue"]["spout_tip"].translation()
    rim = objects["plant"].frame_W("pot_rim_centre")
    return task.pour_state(X_WC, tip, rim)


class PourPosesTest(unittest.TestCase):
    def test_frames_come_from_the_models(self):
        self.assertIn("spout_tip", FRAMES["can_blue"])
        self.assertIn("pot_rim_centre", FRAMES["plant"])

    def test_the_pour_pose_pours_and_the_others_do_not(self):
        for can_yaw, plant_xy in ((0.4, (0.61, 0.09)), (-2.0, (0.6, 0.16)),
                                  (3.0, (0.63, 0.02))):
            objects = _scene(can_yaw, plant_xy)
            self.assertTrue(is_pour(POUR, objects))
            X_pre, X_pour, X_down = pour_poses(objects["can_blue"],
                                               objects["plant"])
            lifted, over, pouring = _pour_state(objects, X_pour)
            self.assertTrue(lifted and over and pouring, can_yaw)
            self.assertFalse(_pour_state(objects, X_pre)[2])
            # Pitched by POUR_PITCH with the spout toward the plant.
            x_W = X_pour.rotation().matrix()[:, 0]
            self.assertAlmostEqual(np.degrees(np.arcsin(-x_W[2])),
                                   np.degrees(POUR_PITCH))
            towards = np.subtract(plant_xy, [0.43, -0.15])
            self.assertGreater(float(x_W[:2] @ towards), 0.0)
            # Set down upright on the table, where the pre-pour pose was.
            self.assertAlmostEqual(X_down.translation()[2], 0.0)
            np.testing.assert_allclose(X_down.translation()[:2],
                                       X_pre.translation()[:2])
            rpy = RollPitchYaw(X_down.rotation())
            self.assertAlmostEqual(rpy.pitch_angle(), 0.0)
            self.assertTrue(goal_pose(POUR, objects, "can_blue").IsExactlyEqualTo(
                X_down))

    def test_a_can_that_faces_the_plant_keeps_its_yaw(self):
        # The task starts the can with its spout toward the plant's side:
        # the pour then only lifts and tilts it. One facing away turns.
        for can_yaw, kept in ((1.4, True), (-2.0, False)):
            objects = _scene(can_yaw)
            _, X_pour, _ = pour_poses(objects["can_blue"], objects["plant"])
            yaw = RollPitchYaw(X_pour.rotation()).yaw_angle()
            self.assertEqual(abs(yaw - can_yaw) < 1e-9, kept, can_yaw)

    def test_not_a_pour_without_a_spout(self):
        objects = _scene()
        objects["can_blue"] = SceneObject(
            "can_blue", objects["can_blue"].X_WO, objects["can_blue"].lower_O,
            objects["can_blue"].upper_O)
        self.assertFalse(is_pour(POUR, objects))


class PourRolloutTest(unittest.TestCase):
    def test_the_video_holds_the_pour(self):
        objects = _scene()
        config = TwinVideoConfig(severity="clean")
        plan = plan_rollout(POUR, objects, RigidTransform([1.1, 0.0, 0.5]),
                            config, np.random.default_rng(5),
                            draw_artifacts=False)
        states = [_pour_state(objects, X) for X in plan.X_WO]
        pouring = [state[2] for state in states]
        self.assertFalse(pouring[0] or pouring[-1])
        # Pouring frames are one run, long enough to water the plant once
        # the robot executes it at the grounding's time scale (2.5).
        first = pouring.index(True)
        run = len(pouring) - first - pouring[::-1].index(True)
        self.assertTrue(all(pouring[first:first + run]))
        self.assertGreaterEqual(run / config.fps * 2.5,
                                WaterPlantTask().required_pour_time)
        # Then the can is set down upright where it started its pour from.
        self.assertAlmostEqual(plan.X_WO[-1].translation()[2], 0.0)
        # The hand holds the can through the pour (it moves with it) and
        # lets go only at the end.
        X_HO = [plan.X_WH[k].inverse() @ plan.X_WO[k]
                for k in range(first, first + run)]
        for X in X_HO[1:]:
            self.assertTrue(X.IsNearlyEqualTo(X_HO[0], 1e-9))
        self.assertEqual(plan.postures[first + run], plan.postures[first])


if __name__ == "__main__":
    unittest.main()
