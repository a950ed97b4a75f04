"""Known-answer tests for novaplan_drake.grounding.depth."""

import numpy as np
import pytest

from novaplan_drake.grounding import GroundingError
from novaplan_drake.grounding.depth import (
    apply_depth_calibration, calibrate_depth_affine,
    calibrate_depth_median_scale, depth_image_pixels,
    depth_image_to_point_cloud, lift_pixels, lift_pixels_from_depth_image,
    project_points, sample_depth_bilinear)
from novaplan_drake.types import CameraIntrinsics

INTRINSICS = CameraIntrinsics(width=64, height=48, fx=60.0, fy=62.0,
                              cx=31.7, cy=23.2)


def _scene_depth(rng, height=120, width=160):
    """A metric depth image: a tilted floor plus a few boxes (0.8-3.5 m)."""
    rows, columns = np.mgrid[0:height, 0:width]
    depth = 1.0 + 2.0 * rows / height + 0.3 * columns / width
    for _ in range(4):
        top, left = rng.integers(0, height - 30), rng.integers(0, width - 30)
        depth[top:top + 25, left:left + 25] = rng.uniform(0.8, 2.0)
    return depth


def test_lift_project_round_trip():
    """Lifting pixels at depths then projecting returns the pixels."""
    rng = np.random.default_rng(1)
    pixels = rng.uniform([0, 0], [64, 48], size=(200, 2))
    depths = rng.uniform(0.3, 5.0, size=200)
    p_CQ = lift_pixels(pixels, depths, INTRINSICS)
    np.testing.assert_allclose(p_CQ[:, 2], depths, atol=0)
    np.testing.assert_allclose(project_points(p_CQ, INTRINSICS), pixels,
                               atol=1e-12)


def test_project_points_behind_camera_is_nan():
    """Points with z <= 0 or NaN have no pixel (NaN), others project."""
    pixels = project_points([[0.1, 0.0, -1.0], [0.0, 0.0, 0.0],
                             [np.nan, 0, 1], [0.0, 0.0, 2.0]], INTRINSICS)
    assert np.all(np.isnan(pixels[:3]))
    np.testing.assert_allclose(pixels[3], [INTRINSICS.cx, INTRINSICS.cy])


def test_bilinear_sampling_is_exact_on_an_affine_ramp():
    """Bilinear interpolation reproduces an affine depth ramp exactly."""
    rows, columns = np.mgrid[0:48, 0:64]
    depth = 1.0 + 0.01 * columns + 0.02 * rows
    rng = np.random.default_rng(2)
    pixels = rng.uniform([0, 0], [63, 47], size=(500, 2))
    expected = 1.0 + 0.01 * pixels[:, 0] + 0.02 * pixels[:, 1]
    np.testing.assert_allclose(sample_depth_bilinear(depth, pixels),
                               expected, atol=1e-12)


def test_bilinear_sampling_ignores_nan_holes():
    """NaN and zero neighbours are dropped and the weights renormalised."""
    depth = np.array([[1.0, 2.0, 5.0], [np.nan, 4.0, 0.0],
                      [np.nan, np.nan, 7.0]])
    # Centre of the top-left 2x2 cell: weights 1/4 each, the NaN dropped.
    np.testing.assert_allclose(
        sample_depth_bilinear(depth, [[0.5, 0.5]]), [(1 + 2 + 4) / 3])
    # (0.25, 0): weights 0.75 on 1.0 and 0.25 on 2.0; row 1 has weight 0.
    np.testing.assert_allclose(
        sample_depth_bilinear(depth, [[0.25, 0.0]]), [1.25])
    # The right column's 0 is a hole too: only 2, 4 and 5 remain.
    np.testing.assert_allclose(
        sample_depth_bilinear(depth, [[1.5, 0.5]]), [(2 + 5 + 4) / 3])
    # A pixel centre on a hole, with every positive-weight neighbour a hole.
    assert np.isnan(sample_depth_bilinear(depth, [[0.0, 2.0]])[0])
    # Three holes around the cell centre: the one valid value remains.
    np.testing.assert_allclose(
        sample_depth_bilinear(depth, [[0.5, 1.5]]), [4.0])


def test_bilinear_sampling_all_nan_or_outside_is_nan():
    """No valid neighbour, or a pixel outside the image, gives NaN."""
    depth = np.full((4, 4), np.nan)
    assert np.all(np.isnan(sample_depth_bilinear(depth, [[1.2, 1.7]])))
    ones = np.ones((4, 4))
    samples = sample_depth_bilinear(ones, [[-0.6, 1.0], [1.0, 3.6],
                                           [-0.4, 3.4], [np.nan, 1.0]])
    assert np.isnan(samples[0]) and np.isnan(samples[1])
    assert samples[2] == pytest.approx(1.0)
    assert np.isnan(samples[3])


def test_lift_from_depth_image_on_a_plane():
    """Pixels on a fronto-parallel plane lift to points at its depth."""
    depth = np.full((48, 64), 2.5, dtype=np.float32)
    depth[10, 10] = np.nan
    pixels = np.array([[3.3, 4.4], [10.0, 10.0], [40.5, 20.25]])
    p_CQ = lift_pixels_from_depth_image(pixels, depth, INTRINSICS)
    np.testing.assert_allclose(p_CQ[[0, 2], 2], 2.5)
    np.testing.assert_allclose(
        project_points(p_CQ[[0, 2]], INTRINSICS), pixels[[0, 2]],
        atol=1e-12)
    assert np.all(np.isnan(p_CQ[1]))


def test_depth_image_to_point_cloud_skips_holes_and_respects_mask():
    """The cloud has one point per valid masked pixel, reprojecting to it."""
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 3.0, size=(48, 64))
    depth[rng.random((48, 64)) < 0.2] = np.nan
    depth[0, :] = 0.0
    mask = np.zeros((48, 64), dtype=bool)
    mask[5:30, 10:50] = True
    cloud = depth_image_to_point_cloud(depth, INTRINSICS, mask=mask)
    expected_count = np.count_nonzero(mask & np.isfinite(depth) & (depth > 0))
    assert cloud.shape == (expected_count, 3)
    pixels = depth_image_pixels(depth, mask=mask)
    np.testing.assert_allclose(project_points(cloud, INTRINSICS), pixels,
                               atol=1e-10)
    thinned = depth_image_to_point_cloud(depth, INTRINSICS, stride=4)
    assert thinned.shape[0] < cloud.shape[0]


def test_depth_image_must_match_intrinsics():
    """A depth image of another size than the intrinsics is refused."""
    with pytest.raises(GroundingError, match="scaled_to"):
        depth_image_to_point_cloud(np.ones((10, 10)), INTRINSICS)


def test_affine_calibration_recovers_scale_and_offset_with_outliers():
    """RANSAC recovers s and b under noise, holes and 30% outliers."""
    rng = np.random.default_rng(4)
    metric = _scene_depth(rng)
    true_scale, true_offset = 1.7, 0.35
    generated = (metric - true_offset) / true_scale
    sensor = metric + rng.normal(0.0, 0.005, size=metric.shape)
    outliers = rng.random(metric.shape) < 0.30
    sensor[outliers] = rng.uniform(0.7, 5.5, size=np.count_nonzero(outliers))
    sensor[rng.random(metric.shape) < 0.05] = np.nan
    result = calibrate_depth_affine(generated, sensor, inlier_threshold=0.03,
                                    rng=7)
    assert result.scale == pytest.approx(true_scale, rel=0.005)
    assert result.offset == pytest.approx(true_offset, abs=0.005)
    assert 0.65 < result.inlier_fraction < 0.8
    assert result.residual_rms < 0.01
    assert result.num_valid == np.count_nonzero(np.isfinite(sensor))
    again = calibrate_depth_affine(generated, sensor, inlier_threshold=0.03,
                                   rng=7)
    assert again == result
    np.testing.assert_allclose(
        apply_depth_calibration(generated, result), metric, atol=0.01)


def test_median_baseline_scale_and_its_offset_bias():
    """The median ratio recovers a pure scale but not an affine offset."""
    rng = np.random.default_rng(5)
    metric = _scene_depth(rng)
    generated = metric / 2.5
    result = calibrate_depth_median_scale(generated, metric)
    assert result.scale == pytest.approx(2.5, rel=1e-12)
    assert result.offset == 0.0 and result.method == "median_scale"
    assert result.inlier_fraction == pytest.approx(1.0)
    shifted = (metric - 0.5) / 2.5
    biased = calibrate_depth_median_scale(shifted, metric)
    affine = calibrate_depth_affine(shifted, metric)
    assert abs(biased.scale - 2.5) > 0.3
    assert affine.scale == pytest.approx(2.5, rel=1e-9)
    assert affine.offset == pytest.approx(0.5, abs=1e-9)


def test_too_few_valid_pixels_names_the_count():
    """Fewer than 500 sensor pixels in (0.6, 6) m raises with the count."""
    rng = np.random.default_rng(6)
    generated = rng.uniform(0.1, 1.0, size=(40, 40))
    sensor = np.full((40, 40), 0.3)  # too close for the service window
    sensor.reshape(-1)[:499] = 1.5
    with pytest.raises(GroundingError, match=r"at least 500 .* found 499"):
        calibrate_depth_affine(generated, sensor)
    with pytest.raises(GroundingError, match="found 499"):
        calibrate_depth_median_scale(generated, sensor)
    result = calibrate_depth_affine(generated, sensor, valid_depth_min=0.2,
                                    min_valid_pixels=500)
    assert result.num_valid == 1600


def test_nan_only_sensor_depth_raises():
    """A sensor depth of only NaN holes raises, naming sensor_depth."""
    with pytest.raises(GroundingError, match="sensor_depth.*found 0"):
        calibrate_depth_affine(np.ones((30, 30)),
                               np.full((30, 30), np.nan))


def test_bad_calibration_inputs_name_the_field():
    """Mismatched shapes, empty arrays, flat or inverted depth are refused."""
    with pytest.raises(GroundingError, match="generated_depth shape"):
        calibrate_depth_affine(np.ones((30, 30)), np.ones((30, 31)))
    with pytest.raises(GroundingError, match="generated_depth is empty"):
        calibrate_depth_affine(np.ones((0, 30)), np.ones((0, 30)))
    with pytest.raises(GroundingError, match="mask shape"):
        calibrate_depth_affine(np.ones((30, 30)), np.ones((30, 30)),
                               mask=np.ones((3, 3), dtype=bool))
    with pytest.raises(GroundingError, match="no variation"):
        calibrate_depth_affine(np.ones((30, 30)), np.full((30, 30), 2.0))
    rng = np.random.default_rng(8)
    generated = rng.uniform(1.0, 2.0, size=(30, 30))
    with pytest.raises(GroundingError, match="inverted"):
        calibrate_depth_affine(generated, 5.0 - generated)
    with pytest.raises(GroundingError, match="pixels_uv must have shape"):
        sample_depth_bilinear(np.ones((4, 4)), np.ones((3, 3)))
    with pytest.raises(GroundingError, match="depths has 2 entries"):
        lift_pixels(np.ones((3, 2)), np.ones(2), INTRINSICS)
    with pytest.raises(GroundingError, match="depth_image is empty"):
        sample_depth_bilinear(np.ones((0, 4)), [[0.0, 0.0]])
