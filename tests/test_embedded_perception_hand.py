"""Tests of the embedded hand pose estimator (the twin's hand keypoints)."""

import unittest

import numpy as np

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded.hand_pose import (
    EmbeddedHandPoseConfig, EmbeddedHandPoseEstimator)
from novaplan_drake.backends.protocols import HandPoseEstimator
from novaplan_drake.grounding.depth import project_points
from novaplan_drake.grounding.hand import hand_out_of_view_fractions
from novaplan_drake.types import CameraIntrinsics, GeneratedVideo

WIDTH, HEIGHT = 160, 120
INTRINSICS = CameraIntrinsics(WIDTH, HEIGHT, 150.0, 150.0, 79.5, 59.5)
ABSENT_FRAME = 4  # the hand is behind the camera's view
EXITING_FRAME = 5  # the hand is half out of the image


def hand_keypoints(centre):
    """A plausible 21-keypoint hand (wrist, then 4 joints per finger)
    around a centre, in the camera frame."""
    points = [np.zeros(3)]
    for finger in range(5):
        direction = np.array([np.cos(0.4 * finger - 0.8),
                              -np.sin(0.4 * finger - 0.8) - 1.0, 0.0])
        direction /= np.linalg.norm(direction)
        for joint in range(4):
            points.append(direction * (0.04 + 0.025 * joint)
                          + np.array([0.0, 0.0, 0.005 * joint]))
    return np.array(points) + centre


def make_video(num_frames=8, seed=5):
    """A hand moving right and back at 0.6 m; absent in one frame and half
    out of view in another."""
    keypoints_C = np.empty((num_frames, 21, 3))
    for t in range(num_frames):
        keypoints_C[t] = hand_keypoints(np.array([-0.1 + 0.02 * (t % 6),
                                                  0.05, 0.6]))
    keypoints_C[EXITING_FRAME] += np.array([0.3, 0.0, 0.0])
    keypoints_px = np.stack([project_points(k, INTRINSICS)
                             for k in keypoints_C])
    inside = ((keypoints_px[..., 0] >= 0) & (keypoints_px[..., 0] < WIDTH)
              & (keypoints_px[..., 1] >= 0)
              & (keypoints_px[..., 1] < HEIGHT))
    visible = inside.copy()
    visible[ABSENT_FRAME] = False
    mask = np.zeros((num_frames, HEIGHT, WIDTH), bool)
    mask[:, 40:80, 30:70] = True
    mask[ABSENT_FRAME] = False
    return GeneratedVideo(
        frames=np.zeros((num_frames, HEIGHT, WIDTH, 3), np.uint8), fps=16.0,
        prompt="pick up the block", seed=seed, backend="embedded_twin",
        hidden={hidden.HAND_KEYPOINTS_C: keypoints_C,
                hidden.HAND_KEYPOINTS_PX: keypoints_px,
                hidden.HAND_VISIBLE: visible, hidden.HAND_MASK: mask,
                hidden.INTRINSICS: INTRINSICS})


def fit_scale(estimated, true):
    """The least-squares scale s of estimated ~ s * true."""
    return float(np.sum(estimated * true) / np.sum(true * true))


class EmbeddedHandPoseEstimatorTest(unittest.TestCase):

    def test_satisfies_the_protocol(self):
        """The estimator is a HandPoseEstimator (runtime_checkable)."""
        self.assertIsInstance(EmbeddedHandPoseEstimator(), HandPoseEstimator)

    def test_keypoints_are_a_noisy_scaled_copy(self):
        """3D keypoints are the twin's times one per-video scale in
        [0.7, 1.3] plus ~3 mm noise; pixels carry ~1.5 px noise."""
        config = EmbeddedHandPoseConfig(keypoint_dropout_rate=0.0)
        video = make_video(num_frames=60)
        track = EmbeddedHandPoseEstimator(config).estimate_hand_track(video)
        frames = [t for t in range(60) if t not in (ABSENT_FRAME,
                                                    EXITING_FRAME)]
        true_C = video.hidden[hidden.HAND_KEYPOINTS_C][frames]
        estimated_C = track.keypoints_C[frames]
        scale = fit_scale(estimated_C, true_C)
        self.assertTrue(0.7 <= scale <= 1.3, scale)
        residual = estimated_C / scale - true_C
        self.assertAlmostEqual(np.std(residual), 0.003, delta=0.0005)
        pixel_error = (track.keypoints_px[frames]
                       - video.hidden[hidden.HAND_KEYPOINTS_PX][frames])
        self.assertAlmostEqual(np.std(pixel_error), 1.5, delta=0.2)

    def test_scaling_about_the_camera_keeps_the_projections(self):
        """The relative scale is about the camera origin, so noise-free
        keypoints project to the twin's pixels."""
        config = EmbeddedHandPoseConfig(noise_3d_m=0.0, noise_2d_px=0.0)
        video = make_video()
        track = EmbeddedHandPoseEstimator(config).estimate_hand_track(video)
        for t in np.flatnonzero(track.valid):
            np.testing.assert_allclose(
                project_points(track.keypoints_C[t], INTRINSICS),
                video.hidden[hidden.HAND_KEYPOINTS_PX][t], atol=1e-9)

    def test_absent_hand_is_invalid_and_nan(self):
        """A frame with no visible keypoint has valid False, NaN keypoints
        and an empty hand mask; the others are valid."""
        track = EmbeddedHandPoseEstimator().estimate_hand_track(make_video())
        expected = np.ones(8, bool)
        expected[ABSENT_FRAME] = False
        np.testing.assert_array_equal(track.valid, expected)
        self.assertTrue(np.all(np.isnan(track.keypoints_C[ABSENT_FRAME])))
        self.assertTrue(np.all(np.isnan(track.keypoints_px[ABSENT_FRAME])))
        self.assertFalse(track.hand_mask[ABSENT_FRAME].any())
        self.assertTrue(track.hand_mask[0].any())

    def test_out_of_view_keypoints_stay_for_the_rejection(self):
        """A hand half out of view keeps its outside keypoints, so the
        grounding's out-of-view fraction sees them."""
        video = make_video()
        track = EmbeddedHandPoseEstimator().estimate_hand_track(video)
        self.assertTrue(track.valid[EXITING_FRAME])
        fractions = hand_out_of_view_fractions(track.keypoints_px, WIDTH,
                                               HEIGHT)
        true_fractions = hand_out_of_view_fractions(
            video.hidden[hidden.HAND_KEYPOINTS_PX], WIDTH, HEIGHT)
        self.assertGreater(true_fractions[EXITING_FRAME], 0.3)
        self.assertAlmostEqual(fractions[EXITING_FRAME],
                               true_fractions[EXITING_FRAME], delta=0.1)
        self.assertTrue(np.all(np.isfinite(
            track.keypoints_px[EXITING_FRAME])))

    def test_dropouts_hide_keypoints_and_miss_frames(self):
        """keypoint_dropout_rate hides about that share of the visible
        keypoints; frame_dropout_rate 1 misses every frame."""
        video = make_video(num_frames=60)
        config = EmbeddedHandPoseConfig(keypoint_dropout_rate=0.3)
        _, visible = EmbeddedHandPoseEstimator(
            config).estimate_hand_track_and_visibility(video)
        was_visible = video.hidden[hidden.HAND_VISIBLE]
        hidden_share = 1.0 - visible[was_visible].mean()
        self.assertAlmostEqual(hidden_share, 0.3, delta=0.05)
        self.assertFalse(np.any(visible & ~was_visible))
        missed = EmbeddedHandPoseEstimator(EmbeddedHandPoseConfig(
            frame_dropout_rate=1.0)).estimate_hand_track(video)
        self.assertFalse(missed.valid.any())

    def test_seeded_per_video(self):
        """The same video gives the same track; another seed another
        scale."""
        estimator = EmbeddedHandPoseEstimator()
        first = estimator.estimate_hand_track(make_video(seed=1))
        again = estimator.estimate_hand_track(make_video(seed=1))
        other = estimator.estimate_hand_track(make_video(seed=2))
        np.testing.assert_array_equal(first.keypoints_C, again.keypoints_C)
        true_C = make_video().hidden[hidden.HAND_KEYPOINTS_C][:4]
        self.assertNotAlmostEqual(
            fit_scale(first.keypoints_C[:4], true_C),
            fit_scale(other.keypoints_C[:4], true_C), places=2)

    def test_missing_channels_are_named(self):
        """Bare frames raise MissingHiddenChannelError naming
        'hand_keypoints_C'; a video without HAND_VISIBLE names it."""
        estimator = EmbeddedHandPoseEstimator()
        frames = np.zeros((3, HEIGHT, WIDTH, 3), np.uint8)
        with self.assertRaisesRegex(hidden.MissingHiddenChannelError,
                                    "'hand_keypoints_C'"):
            estimator.estimate_hand_track(frames)
        video = make_video()
        channels = dict(video.hidden)
        del channels[hidden.HAND_VISIBLE]
        partial = GeneratedVideo(frames=video.frames, fps=16.0, prompt="",
                                 seed=0, backend="embedded_twin",
                                 hidden=channels)
        with self.assertRaisesRegex(hidden.MissingHiddenChannelError,
                                    "'hand_visible'"):
            estimator.estimate_hand_track(partial)

    def test_mismatched_shapes_are_named(self):
        """Keypoints of the wrong shape and intrinsics of another grid are
        refused, naming them."""
        video = make_video()
        channels = dict(video.hidden)
        channels[hidden.HAND_KEYPOINTS_C] = channels[
            hidden.HAND_KEYPOINTS_C][:, :20]
        bad = GeneratedVideo(frames=video.frames, fps=16.0, prompt="",
                             seed=0, backend="embedded_twin",
                             hidden=channels)
        with self.assertRaisesRegex(ValueError, "hand_keypoints_C"):
            EmbeddedHandPoseEstimator().estimate_hand_track(bad)
        with self.assertRaisesRegex(ValueError, "intrinsics"):
            EmbeddedHandPoseEstimator().estimate_hand_track(
                video, intrinsics=INTRINSICS.scaled_to(320, 240))

    def test_bad_config_is_named(self):
        """A dropout rate outside [0, 1] is refused, naming it."""
        with self.assertRaisesRegex(ValueError, "keypoint_dropout_rate"):
            EmbeddedHandPoseConfig(keypoint_dropout_rate=1.5)


if __name__ == "__main__":
    unittest.main()
