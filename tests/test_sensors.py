"""Tests of the D455-like depth model and its LeafSystem."""

import unittest

import numpy as np
from pydrake.systems.sensors import CameraConfig, ImageDepth32F

from novaplan_drake.scenario import DepthNoiseConfig
from novaplan_drake.sensors import (
    DepthSensorModel,
    apply_depth_model,
    camera_intrinsics,
    depth_noise_sigma,
)


class TestDepthModel(unittest.TestCase):
    def test_sigma_is_two_percent_at_four_metres(self):
        """The noise standard deviation is 2% of the depth at 4 m, 0.5% at 1 m."""
        config = DepthNoiseConfig()
        self.assertAlmostEqual(depth_noise_sigma(4.0, config), 0.08)
        self.assertAlmostEqual(depth_noise_sigma(1.0, config), 0.005)

    def test_measured_rms_grows_with_distance(self):
        """The sampled error's RMS matches sigma(z) at 1 m and 4 m."""
        config = DepthNoiseConfig(dropout_fraction=0.0)
        generator = np.random.default_rng(0)
        for z in (1.0, 4.0):
            depth = np.full((200, 200), z, dtype=np.float32)
            noisy = apply_depth_model(depth, config, generator)
            rms = np.sqrt(np.mean(np.square(noisy - z)))
            self.assertAlmostEqual(rms / depth_noise_sigma(z, config), 1.0,
                                   delta=0.03)

    def test_out_of_range_returns_are_holes(self):
        """Too close (0), too far (inf) and beyond 6 m become NaN."""
        config = DepthNoiseConfig(dropout_fraction=0.0)
        depth = np.array([[0.0, 0.3, 0.6, 5.9, 6.5, np.inf]],
                         dtype=np.float32)
        noisy = apply_depth_model(depth, config, np.random.default_rng(1))
        np.testing.assert_array_equal(np.isnan(noisy),
                                      [[True, True, False, False, True,
                                        True]])
        self.assertEqual(noisy.dtype, np.float32)

    def test_dropout_fraction(self):
        """About dropout_fraction of valid pixels are dropped."""
        config = DepthNoiseConfig(dropout_fraction=0.05)
        depth = np.full((300, 300), 1.0, dtype=np.float32)
        noisy = apply_depth_model(depth, config, np.random.default_rng(2))
        self.assertAlmostEqual(np.isnan(noisy).mean(), 0.05, delta=0.01)

    def test_disabled_is_ideal_with_holes(self):
        """With the model disabled only out-of-range pixels change."""
        config = DepthNoiseConfig(enabled=False)
        depth = np.array([[0.1, 1.0, 2.0]], dtype=np.float32)
        noisy = apply_depth_model(depth, config, np.random.default_rng(0))
        self.assertTrue(np.isnan(noisy[0, 0]))
        np.testing.assert_array_equal(noisy[0, 1:], [1.0, 2.0])

    def test_bad_shape_names_the_shape(self):
        """A 1-D depth array is refused with its shape in the message."""
        with self.assertRaisesRegex(ValueError, r"\(5,\)"):
            apply_depth_model(np.ones(5), DepthNoiseConfig(),
                              np.random.default_rng(0))

    def test_intrinsics_from_camera_config(self):
        """87 degrees horizontal FOV at 640 px gives fx = 320 / tan(43.5)."""
        config = CameraConfig(width=640, height=360)
        config.focal = CameraConfig.FovDegrees(x=87.0)
        intrinsics = camera_intrinsics(config)
        self.assertAlmostEqual(intrinsics.fx, 320 / np.tan(np.deg2rad(43.5)),
                               places=6)
        self.assertAlmostEqual(intrinsics.fx, intrinsics.fy, places=6)
        self.assertEqual((intrinsics.width, intrinsics.height), (640, 360))


class TestDepthSensorModelSystem(unittest.TestCase):
    def _make(self, seed=0):
        dut = DepthSensorModel(DepthNoiseConfig(seed=seed), 8, 6)
        context = dut.CreateDefaultContext()
        image = ImageDepth32F(8, 6)
        image.mutable_data[:, :, 0] = 1.5
        dut.get_input_port().FixValue(context, image)
        return dut, context

    def test_output_is_noisy_and_same_for_same_time(self):
        """The output is noisy, and repeatable for the same seed and time."""
        dut, context = self._make()
        context.SetTime(0.1)
        first = np.array(dut.get_output_port().Eval(context).data)
        dut2, context2 = self._make()
        context2.SetTime(0.1)
        second = dut2.get_output_port().Eval(context2).data
        np.testing.assert_array_equal(first, second)
        valid = np.isfinite(first)
        self.assertFalse(np.allclose(first[valid], 1.5, atol=1e-7))

    def test_output_changes_with_time_and_seed(self):
        """Another frame time or another seed draws other noise."""
        dut, context = self._make()
        context.SetTime(0.1)
        first = np.array(dut.get_output_port().Eval(context).data)
        context.SetTime(0.2)
        later = dut.get_output_port().Eval(context).data
        self.assertFalse(np.array_equal(first, later, equal_nan=True))
        dut3, context3 = self._make(seed=1)
        context3.SetTime(0.1)
        other = dut3.get_output_port().Eval(context3).data
        self.assertFalse(np.array_equal(first, other, equal_nan=True))


if __name__ == "__main__":
    unittest.main()
