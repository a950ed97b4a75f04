"""Tests of the embedded twin video model."""

import json
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import cv2
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded.hand_model import (
    hand_box_penetration,
    keypoints_W,
)
from novaplan_drake.backends.embedded.twin_video import (
    ARTIFACTS,
    PlantSnapshotSource,
    TwinVideoConfig,
    TwinVideoGenerator,
    plan_rollout,
)
from novaplan_drake.backends.protocols import VideoGenerator
from novaplan_drake.imagine import station_observation
from novaplan_drake.language import parse_action_text
from novaplan_drake.scenario import load_scenario
from novaplan_drake.station import station_plant
from novaplan_drake.types import Action, fingertip_index

SMALL = dict(width=160, height=90, num_frames=9)


class TwinFixture(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.scenario = load_scenario(filename="scenarios.yaml",
                                     scenario_name="PickPlace")
        cls.station, cls.context, cls.observation = station_observation(
            cls.scenario)
        cls.source = PlantSnapshotSource(station_plant(cls.station))
        cls.source.attach(cls.context)
        cls.action = parse_action_text("put the red block on the blue block",
                                       ["block_red", "block_blue"])

    def make(self, **overrides):
        config = TwinVideoConfig(**{**SMALL, "severity": "clean",
                                    **overrides})
        return TwinVideoGenerator(self.scenario.directives, self.source,
                                  config)

    def objects(self, generator):
        intrinsics = self.observation.intrinsics.scaled_to(
            generator.config.width, generator.config.height)
        scene = generator._scene(intrinsics, self.observation.X_WC)
        scene.pose_snapshot(self.source())
        return scene.objects()


class TestPlans(TwinFixture):
    def test_clean_severity_draws_no_artifact(self):
        """At severity clean no rollout draws an artifact; default does."""
        generator = self.make(num_frames=41)
        objects = self.objects(generator)
        for seed in range(40):
            plan = plan_rollout(self.action, objects, self.observation.X_WC,
                                TwinVideoConfig(severity="clean"),
                                np.random.default_rng(seed))
            self.assertEqual(plan.artifacts, [])
        drawn = set()
        for seed in range(200):
            drawn.update(plan_rollout(
                self.action, objects, self.observation.X_WC,
                TwinVideoConfig(severity="default"),
                np.random.default_rng(seed)).artifacts)
        self.assertEqual(drawn, set(ARTIFACTS))

    def test_hand_does_not_cut_into_the_held_object(self):
        """While holding, the hand's fingers and palm stay within 5 mm."""
        generator = self.make(num_frames=41)
        objects = self.objects(generator)
        half = objects["block_red"].half_extents
        for seed in range(10):
            plan = plan_rollout(self.action, objects, self.observation.X_WC,
                                TwinVideoConfig(severity="clean"),
                                np.random.default_rng(seed))
            for X_WH, posture, X_WO in zip(plan.X_WH, plan.postures,
                                           plan.X_WO):
                if X_WH is None:
                    continue
                self.assertLess(hand_box_penetration(X_WH, posture, X_WO,
                                                     half), 0.005)

    def test_object_ends_on_the_target(self):
        """A clean rollout puts the red block on top of the blue block."""
        generator = self.make(num_frames=41)
        objects = self.objects(generator)
        plan = plan_rollout(self.action, objects, self.observation.X_WC,
                            TwinVideoConfig(severity="clean"),
                            np.random.default_rng(0))
        blue = objects["block_blue"].X_WO.translation()
        final = plan.X_WO[-1].translation()
        np.testing.assert_allclose(final[:2], blue[:2], atol=0.003)
        self.assertAlmostEqual(final[2], blue[2] + 0.0508, delta=1e-3)
        self.assertIsNone(plan.X_WH[0])  # frame 0 is the real image

    def test_hand_touches_before_the_object_moves(self):
        """The object starts moving only once the fingertips touch it."""
        generator = self.make(num_frames=41)
        objects = self.objects(generator)
        plan = plan_rollout(self.action, objects, self.observation.X_WC,
                            TwinVideoConfig(severity="clean"),
                            np.random.default_rng(1))
        start = objects["block_red"].X_WO.translation()
        first_moving = next(k for k, X in enumerate(plan.X_WO)
                            if np.linalg.norm(X.translation() - start) > 1e-4)
        tip = keypoints_W(plan.X_WH[first_moving - 1],
                          plan.postures[first_moving - 1])[
            fingertip_index("index")]
        self.assertLess(np.linalg.norm(tip - start), 0.06)

    def test_wrong_object_and_telekinesis(self):
        """The artifacts do what they say: another object, no contact."""
        generator = self.make(num_frames=41)
        objects = self.objects(generator)
        wrong = plan_rollout(self.action, objects, self.observation.X_WC,
                             TwinVideoConfig(
                                 severity="custom",
                                 artifact_probabilities={"wrong_object": 1}),
                             np.random.default_rng(0))
        self.assertEqual(wrong.moved_object, "block_blue")
        tele = plan_rollout(self.action, objects, self.observation.X_WC,
                            TwinVideoConfig(
                                severity="custom",
                                artifact_probabilities={"telekinesis": 1}),
                            np.random.default_rng(0))
        distances = [np.min(np.linalg.norm(
            keypoints_W(X_WH, posture) - X_WO.translation(), axis=1))
            for X_WH, posture, X_WO in zip(tele.X_WH, tele.postures,
                                           tele.X_WO) if X_WH is not None]
        self.assertGreater(min(distances), 0.05)

    def test_bad_actions_are_named(self):
        """Unknown objects, targets and severities raise naming them."""
        generator = self.make()
        objects = self.objects(generator)
        with self.assertRaisesRegex(ValueError, "block_pink"):
            plan_rollout(Action("x", "block_pink"), objects,
                         self.observation.X_WC, TwinVideoConfig(),
                         np.random.default_rng(0))
        with self.assertRaisesRegex(ValueError, "bin_green"):
            plan_rollout(Action("x", "block_red", target="bin_green"),
                         objects, self.observation.X_WC, TwinVideoConfig(),
                         np.random.default_rng(0))
        with self.assertRaisesRegex(ValueError, "severity"):
            TwinVideoGenerator([], self.source,
                               TwinVideoConfig(severity="medium"))
        with self.assertRaisesRegex(ValueError, "placement_error_range_m"):
            TwinVideoConfig(placement_error_range_m=[0.03, 0.01])
        # A scenario file sets fields after construction: the generator
        # checks again.
        config = TwinVideoConfig()
        config.placement_error_range_m = [0.01]
        with self.assertRaisesRegex(ValueError, "placement_error_range_m"):
            TwinVideoGenerator([], self.source, config)


class TestRendering(TwinFixture):
    def test_protocol_and_shapes(self):
        """The twin is a VideoGenerator; videos have the configured shape."""
        generator = self.make()
        self.assertIsInstance(generator, VideoGenerator)
        (video,) = generator.generate(self.observation, self.action, seed=3)
        self.assertEqual(video.frames.shape, (9, 90, 160, 3))
        self.assertEqual(video.fps, 16.0)
        self.assertEqual(video.backend, "twin")
        hidden.validate_hidden_channels(video)
        self.assertEqual(video.metadata["artifacts"], [])

    def test_same_seed_same_video(self):
        """The same seed gives the same frames; another seed does not."""
        generator = self.make(severity="default")
        a = generator.generate(self.observation, self.action, seed=7,
                               num_rollouts=2)
        b = generator.generate(self.observation, self.action, seed=7,
                               num_rollouts=2)
        for video_a, video_b in zip(a, b):
            np.testing.assert_array_equal(video_a.frames, video_b.frames)
            self.assertEqual(video_a.seed, video_b.seed)
            self.assertEqual(video_a.metadata["artifacts"],
                             video_b.metadata["artifacts"])
        self.assertNotEqual(a[0].seed, a[1].seed)
        (c,) = generator.generate(self.observation, self.action, seed=8)
        self.assertFalse(np.array_equal(a[0].frames, c.frames))

    def test_first_frame_is_the_scene_and_hand_appears(self):
        """Frame 0 shows no hand; later frames do, in the hidden mask too."""
        generator = self.make()
        (video,) = generator.generate(self.observation, self.action)
        mask = video.hidden[hidden.HAND_MASK]
        self.assertEqual(mask[0].sum(), 0)
        self.assertGreater(mask[4].sum(), 20)
        # Visible keypoints project onto (or right next to) the hand.
        visible = video.hidden[hidden.HAND_VISIBLE][4]
        px = np.round(video.hidden[hidden.HAND_KEYPOINTS_PX][4][visible])
        dilated = cv2.dilate(mask[4].astype(np.uint8), np.ones((5, 5)))
        hits = [dilated[int(v), int(u)] for u, v in px]
        self.assertGreater(np.mean(hits), 0.8)

    def test_scripted_mode_renders_the_given_path(self):
        """render_object_path moves the object exactly along the path."""
        generator = self.make(width=320, height=180)
        start = np.array([0.5, -0.15, 0.0254])
        path = [RigidTransform(RotationMatrix.MakeZRotation(0.05 * k),
                               start + [0.01 * k, 0.005 * k, 0.0])
                for k in range(6)]
        video = generator.render_object_path(self.observation, "block_red",
                                             path)
        intrinsics = video.hidden[hidden.INTRINSICS]
        X_CW = video.hidden[hidden.X_WC].inverse()
        names = video.hidden[hidden.LABEL_NAMES]
        red_labels = [i for i, n in names.items() if n == "block_red"]
        for k, X_WO in enumerate(path):
            mask = np.isin(video.hidden[hidden.LABELS][k], red_labels)
            v, u = np.nonzero(mask)
            p_C = X_CW @ X_WO.translation()
            expected = intrinsics.matrix() @ p_C
            expected = expected[:2] / expected[2]
            # The mask's centroid is the projected centre (within 2 px:
            # the centroid of a cube's silhouette is not its projection).
            self.assertLess(np.linalg.norm([u.mean(), v.mean()] - expected),
                            2.5)
            depth = video.hidden[hidden.DEPTH][k][mask]
            self.assertAlmostEqual(np.median(depth), p_C[2], delta=0.03)

    def test_first_last_frame_aims_at_the_target_frame(self):
        """A first-last-frame request ends at the pose in its last frame."""
        generator = self.make()
        (video,) = generator.generate(self.observation, self.action, seed=1)
        push = Action("push the red block", "block_red", verb="push")
        (recovery,) = generator.generate(self.observation, push, seed=2,
                                         last_frame=video.frames[-1])
        self.assertEqual(len(recovery.conditioning_frames), 2)
        with self.assertRaisesRegex(ValueError, "last frame"):
            generator.generate(self.observation, push,
                               last_frame=np.zeros_like(video.frames[-1]))

    def test_imagining_from_an_imagined_frame(self):
        """From its own final frame the twin starts in the imagined state."""
        from novaplan_drake.planner import imagined_observation
        generator = self.make()
        (first,) = generator.generate(self.observation, self.action, seed=4)
        state = imagined_observation(self.observation, first.frames[-1])
        lift = Action("pick up the blue block", "block_blue", verb="lift")
        (second,) = generator.generate(state, lift, seed=5)

        def centroid(video, frame):
            names = video.hidden[hidden.LABEL_NAMES]
            ids = [i for i, n in names.items() if n == "block_red"]
            v, u = np.nonzero(np.isin(video.hidden[hidden.LABELS][frame],
                                      ids))
            return np.array([u.mean(), v.mean()])

        # (The first video's last frame may still show the retreating hand
        # over part of the block, which shifts its centroid a little.)
        np.testing.assert_allclose(centroid(second, 0), centroid(first, -1),
                                   atol=4.0)
        self.assertGreater(np.linalg.norm(centroid(second, 0)
                                          - centroid(first, 0)), 5.0)

    def test_observation_is_required(self):
        """A bare image is refused: the twin needs the camera pose."""
        with self.assertRaisesRegex(TypeError, "Observation"):
            self.make().generate(self.observation.rgb, self.action)


class TestImagineCommand(unittest.TestCase):
    def test_imagine_writes_videos_and_a_contact_sheet(self):
        """`novaplan imagine` writes mp4s and a sheet, one JSON line each."""
        with tempfile.TemporaryDirectory() as temp:
            override = ("{backends: {video: !TwinVideoConfig {width: 160, "
                        "height: 90, num_frames: 9}}}")
            completed = subprocess.run(
                [sys.executable, "-m", "novaplan_drake.cli", "imagine",
                 "--scenario-text", override, "--action",
                 "put the red block on the blue block", "--rollouts", "2",
                 "--out", temp], capture_output=True, text=True, timeout=300)
            self.assertEqual(completed.returncode, 0, completed.stderr)
            lines = [json.loads(line) for line in
                     completed.stdout.strip().splitlines()]
            self.assertEqual(len(lines), 2)
            for line in lines:
                self.assertIn("artifacts", line)
                self.assertGreater(line["seconds"], 0)
                capture = cv2.VideoCapture(line["file"])
                self.assertEqual(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)),
                                 9)
            sheet = cv2.imread(str(Path(temp) / "contact_sheet.png"))
            self.assertEqual(sheet.shape[0], 2 * 180)

    def test_unknown_object_in_action_is_named(self):
        """An action about an object not in the scene exits 2, named."""
        completed = subprocess.run(
            [sys.executable, "-m", "novaplan_drake.cli", "imagine",
             "--action", "put the pink block on the blue block", "--out",
             "/tmp/unused"], capture_output=True, text=True, timeout=300)
        self.assertEqual(completed.returncode, 2)
        self.assertIn("pink block", completed.stderr)


if __name__ == "__main__":
    unittest.main()
