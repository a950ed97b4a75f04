"""Tests of the embedded depth estimator (relative depth from the twin's)."""

import unittest

import numpy as np
from pydrake.math import RigidTransform

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded.depth_estimator import (
    EmbeddedDepthConfig, EmbeddedDepthEstimator, depth_discontinuity_mask)
from novaplan_drake.backends.protocols import DepthEstimator
from novaplan_drake.grounding.depth import calibrate_depth_affine
from novaplan_drake.types import CameraIntrinsics, GeneratedVideo, Observation

WIDTH, HEIGHT, NUM_FRAMES = 160, 120, 6
INTRINSICS = CameraIntrinsics(WIDTH, HEIGHT, 150.0, 150.0, 79.5, 59.5)


def scene_depth(num_frames=NUM_FRAMES):
    """A tilted table plane (0.8 to 1.3 m) with a box in front of it
    (0.7 m) that slides right: T x H x W float32 metres."""
    rows = np.arange(HEIGHT, dtype=np.float32)[:, None]
    plane = np.broadcast_to(1.3 - 0.5 * rows / HEIGHT, (HEIGHT, WIDTH))
    depth = np.empty((num_frames, HEIGHT, WIDTH), np.float32)
    for t in range(num_frames):
        depth[t] = plane
        depth[t, 40:80, 50 + 4 * t:90 + 4 * t] = 0.7
    return depth


def make_video(depth=None, seed=7, **hidden_channels):
    depth = scene_depth() if depth is None else depth
    frames = np.full(depth.shape + (3,), 128, np.uint8)
    channels = {hidden.DEPTH: depth, hidden.INTRINSICS: INTRINSICS}
    channels.update(hidden_channels)
    return GeneratedVideo(frames=frames, fps=16.0, prompt="slide the box",
                          seed=seed, backend="embedded_twin",
                          hidden=channels)


def sensor_observation(metric_depth, seed=0):
    """The real frame the video was conditioned on: frame 0's depth with
    D455-like noise (2 mm) and a few holes."""
    generator = np.random.default_rng(seed)
    depth = metric_depth + generator.normal(0.0, 0.002, metric_depth.shape)
    depth[generator.random(depth.shape) < 0.01] = np.nan
    rgb = np.zeros(metric_depth.shape + (3,), np.uint8)
    return Observation(rgb=rgb, depth=depth.astype(np.float32),
                       intrinsics=INTRINSICS, X_WC=RigidTransform())


class EmbeddedDepthEstimatorTest(unittest.TestCase):

    def test_satisfies_the_protocol(self):
        """The estimator is a DepthEstimator (runtime_checkable)."""
        self.assertIsInstance(EmbeddedDepthEstimator(), DepthEstimator)

    def test_depth_is_relative_float32_with_the_video_grid(self):
        """The result is T x H x W float32, not metric, not the metric
        depth, and carries the video's intrinsics."""
        video = make_video()
        result = EmbeddedDepthEstimator().estimate_depth(video)
        self.assertFalse(result.is_metric)
        self.assertEqual(result.depth.shape, (NUM_FRAMES, HEIGHT, WIDTH))
        self.assertEqual(result.depth.dtype, np.float32)
        self.assertEqual(result.intrinsics, INTRINSICS)
        metric = video.hidden[hidden.DEPTH]
        error = np.nanmedian(np.abs(result.depth - metric))
        self.assertGreater(error, 0.01)

    def test_calibration_recovers_metric_depth_within_a_centimetre(self):
        """The frame-0 RANSAC affine fit against sensor depth brings every
        frame back to metres: median error < 1 cm, bias < 2 mm."""
        video = make_video()
        metric = video.hidden[hidden.DEPTH]
        relative = EmbeddedDepthEstimator().estimate_depth(video).depth
        observation = sensor_observation(metric[0])
        calibration = calibrate_depth_affine(relative[0], observation.depth)
        calibrated = calibration.apply(relative)
        error = calibrated - metric
        for frame in range(NUM_FRAMES):
            finite = np.isfinite(error[frame])
            self.assertLess(np.median(np.abs(error[frame][finite])), 0.01)
            self.assertLess(abs(np.median(error[frame][finite])), 0.002)

    def test_noise_free_distortion_is_exactly_affine(self):
        """Without noise and holes the calibration recovers the depth to
        a millimetre, so the distortion is one affine map per video."""
        config = EmbeddedDepthConfig(noise_fraction=0.0,
                                     random_hole_fraction=0.0)
        video = make_video()
        metric = video.hidden[hidden.DEPTH]
        relative = EmbeddedDepthEstimator(config).estimate_depth(video).depth
        calibration = calibrate_depth_affine(relative[0], metric[0])
        error = np.abs(calibration.apply(relative) - metric)
        self.assertLess(np.nanmax(error), 0.001)

    def test_distortion_differs_between_videos_and_repeats_per_seed(self):
        """The same video gives the same depth; another video seed gives
        another scale and offset."""
        estimator = EmbeddedDepthEstimator()
        first = estimator.estimate_depth(make_video(seed=1)).depth
        again = estimator.estimate_depth(make_video(seed=1)).depth
        other = estimator.estimate_depth(make_video(seed=2)).depth
        np.testing.assert_array_equal(first, again)
        self.assertGreater(np.nanmedian(np.abs(first - other)), 0.01)

    def test_holes_are_random_and_at_discontinuities(self):
        """About random_hole_fraction of the flat pixels are NaN, and the
        box's silhouette is NaN in every frame."""
        video = make_video()
        relative = EmbeddedDepthEstimator().estimate_depth(video).depth
        flat = relative[:, 90:, :]  # the plane only, below the box
        self.assertAlmostEqual(np.mean(np.isnan(flat)), 0.02, delta=0.01)
        for t in range(NUM_FRAMES):
            left_edge = 50 + 4 * t
            self.assertTrue(np.all(np.isnan(relative[t, 45:75, left_edge])))
            self.assertTrue(np.all(np.isnan(
                relative[t, 45:75, left_edge - 1])))

    def test_discontinuity_mask_marks_both_sides_and_widens(self):
        """A jump marks one pixel each side, width_px widens the band."""
        depth = np.ones((5, 10), np.float32)
        depth[:, 5:] = 2.0
        narrow = depth_discontinuity_mask(depth, 0.05, 1)
        self.assertEqual(sorted(np.flatnonzero(narrow[2])), [4, 5])
        wide = depth_discontinuity_mask(depth, 0.05, 2)
        self.assertEqual(sorted(np.flatnonzero(wide[2])), [3, 4, 5, 6])
        self.assertFalse(depth_discontinuity_mask(depth, 0.05, 0).any())

    def test_relative_depth_stays_positive(self):
        """The offset is capped below the nearest depth, so no valid
        relative depth is <= 0 even for a near scene."""
        config = EmbeddedDepthConfig(offset_min=0.3, offset_max=0.3)
        depth = scene_depth() - 0.45  # nearest 0.25 m
        relative = EmbeddedDepthEstimator(config).estimate_depth(
            make_video(depth)).depth
        self.assertTrue(np.all(relative[np.isfinite(relative)] > 0.0))

    def test_missing_depth_channel_is_named(self):
        """A bare frames array or a video without depth raises
        MissingHiddenChannelError naming 'depth'."""
        estimator = EmbeddedDepthEstimator()
        frames = np.zeros((3, HEIGHT, WIDTH, 3), np.uint8)
        with self.assertRaisesRegex(hidden.MissingHiddenChannelError,
                                    "'depth'"):
            estimator.estimate_depth(frames)
        remote = GeneratedVideo(frames=frames, fps=16.0, prompt="", seed=0,
                                backend="remote_wan")
        with self.assertRaisesRegex(hidden.MissingHiddenChannelError,
                                    "remote_wan"):
            estimator.estimate_depth(remote)

    def test_mismatched_depth_shape_is_named(self):
        """A depth channel of the wrong size is refused, naming it."""
        video = make_video()
        bad = GeneratedVideo(
            frames=video.frames[:, :, :100], fps=16.0, prompt="", seed=0,
            backend="embedded_twin",
            hidden={hidden.DEPTH: video.hidden[hidden.DEPTH]})
        with self.assertRaisesRegex(ValueError, r"hidden\['depth'\]"):
            EmbeddedDepthEstimator().estimate_depth(bad)

    def test_bad_frames_are_named(self):
        """Frames that are not T x H x W x 3 uint8 are refused."""
        with self.assertRaisesRegex(ValueError, "frames"):
            EmbeddedDepthEstimator().estimate_depth(
                np.zeros((3, 4, 5), np.uint8))

    def test_bad_config_is_named(self):
        """An inverted scale range is refused, naming the fields."""
        with self.assertRaisesRegex(ValueError, "scale_min"):
            EmbeddedDepthConfig(scale_min=2.0, scale_max=1.0)


if __name__ == "__main__":
    unittest.main()
