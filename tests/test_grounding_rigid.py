"""Known-answer tests for novaplan_drake.grounding.rigid."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from novaplan_drake.grounding import GroundingError
from novaplan_drake.grounding.rigid import (
    adjacent_rotation_angles, fit_rigid_transform_ransac, inverse_rigid,
    kabsch, max_adjacent_rotation_angle, object_poses_from_flow,
    refine_rigid_transform_icp, rotation_angle)
from novaplan_drake.types import ObjectFlow


def _rotation_error_deg(R_estimated, R_true):
    return float(np.rad2deg(rotation_angle(R_estimated @ R_true.T)))


def _box_points(rng, count, size=(0.15, 0.10, 0.08), centre=(0.1, 0, 0.9)):
    """Points on the surface of a box, as a tracker would sample them."""
    half = np.asarray(size) / 2
    points = rng.uniform(-half, half, size=(count, 3))
    face = rng.integers(0, 3, size=count)
    sign = rng.choice([-1.0, 1.0], size=count)
    points[np.arange(count), face] = sign * half[face]
    return points + np.asarray(centre)


def test_kabsch_exact_data():
    """Kabsch recovers R and t from exact correspondences to 1e-9."""
    rng = np.random.default_rng(0)
    R_true = Rotation.random(random_state=1).as_matrix()
    t_true = np.array([0.3, -0.2, 0.5])
    p = rng.normal(size=(30, 3))
    R, t = kabsch(p, p @ R_true.T + t_true)
    assert np.max(np.abs(R - R_true)) < 1e-9
    assert np.max(np.abs(t - t_true)) < 1e-9


def test_kabsch_noisy_data():
    """Kabsch stays within a fraction of a degree under 1 mm noise."""
    rng = np.random.default_rng(1)
    R_true = Rotation.random(random_state=2).as_matrix()
    t_true = np.array([0.05, 0.02, -0.1])
    p = _box_points(rng, 200)
    q = p @ R_true.T + t_true + rng.normal(0, 0.001, size=p.shape)
    R, t = kabsch(p, q)
    assert _rotation_error_deg(R, R_true) < 0.3
    assert np.linalg.norm(t - t_true) < 0.003


def test_kabsch_reflection_case():
    """Mirrored or planar data still give a proper rotation (det +1)."""
    rng = np.random.default_rng(2)
    p = rng.normal(size=(20, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    R, _ = kabsch(p, p @ mirror.T)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    # Coplanar points: H has a zero singular value and the sign of the
    # third axis is free; the determinant fix must pick the rotation.
    planar = np.column_stack([rng.normal(size=(15, 2)), np.zeros(15)])
    R_true = Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix()
    R, t = kabsch(planar, planar @ R_true.T + [0.1, 0.0, 0.0])
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.max(np.abs(R - R_true)) < 1e-9


def test_weighted_kabsch_ignores_zero_weight_outliers():
    """Zero-weight outliers do not move a weighted Kabsch fit."""
    rng = np.random.default_rng(3)
    R_true = Rotation.from_rotvec([0.0, 0.5, 0.1]).as_matrix()
    p = rng.normal(size=(40, 3))
    q = p @ R_true.T
    q[:10] += rng.normal(0, 1.0, size=(10, 3))
    weights = np.ones(40)
    weights[:10] = 0.0
    R, t = kabsch(p, q, weights)
    assert np.max(np.abs(R - R_true)) < 1e-9
    assert np.max(np.abs(t)) < 1e-9


def test_ransac_rejects_forty_percent_planted_outliers():
    """RANSAC with 40% gross outliers finds the motion and flags them."""
    rng = np.random.default_rng(4)
    R_true = Rotation.from_rotvec([0.1, -0.3, 0.25]).as_matrix()
    t_true = np.array([0.04, 0.01, -0.02])
    p = _box_points(rng, 100)
    q = p @ R_true.T + t_true + rng.normal(0, 0.001, size=p.shape)
    outliers = rng.permutation(100)[:40]
    q[outliers] += rng.uniform(0.08, 0.2, size=(40, 3)) * rng.choice(
        [-1, 1], size=(40, 3))
    result = fit_rigid_transform_ransac(p, q, rng=0)
    assert result.success
    assert _rotation_error_deg(result.R, R_true) < 0.5
    assert np.linalg.norm(result.t - t_true) < 0.005
    truth = np.ones(100, dtype=bool)
    truth[outliers] = False
    np.testing.assert_array_equal(result.inlier_mask, truth)
    assert result.inlier_ratio == pytest.approx(0.6)
    assert result.residual_rms < 0.005
    again = fit_rigid_transform_ransac(p, q, rng=0)
    np.testing.assert_array_equal(again.R, result.R)


def test_ransac_needs_six_visible_points():
    """Five visible points (visibility > 0.5) give a failure with reason."""
    rng = np.random.default_rng(5)
    p = rng.normal(size=(12, 3)) + [0, 0, 2]
    visibility = np.zeros(12)
    visibility[:5] = 0.9
    visibility[5:8] = 0.5  # at the threshold: not visible
    result = fit_rigid_transform_ransac(p, p, visibility)
    assert not result.success
    assert "only 5 visible points" in result.reason
    assert "at least 6" in result.reason
    np.testing.assert_array_equal(result.R, np.eye(3))
    visibility[5] = 0.51
    assert fit_rigid_transform_ransac(p, p, visibility).success


def test_ransac_ignores_zero_and_nan_points():
    """Points at the origin or NaN (lost tracks) are not usable."""
    rng = np.random.default_rng(6)
    p = rng.normal(size=(10, 3)) + [0, 0, 2]
    q = p.copy()
    q[:3] = 0.0
    q[3:5] = np.nan
    result = fit_rigid_transform_ransac(p, q)
    assert not result.success and "only 5 visible points" in result.reason


def _rotating_flow(rng, num_frames=20, num_points=200, noise=0.001,
                   dropout=0.15):
    """Object flow of a box turning 3 deg/frame about a tilted axis."""
    p_C0 = _box_points(rng, num_points)
    centre = p_C0.mean(axis=0)
    axis = np.array([0.2, 1.0, 0.3]) / np.linalg.norm([0.2, 1.0, 0.3])
    motions = []
    points = np.empty((num_frames, num_points, 3))
    for frame in range(num_frames):
        R = Rotation.from_rotvec(np.deg2rad(3.0 * frame) * axis).as_matrix()
        t = centre - R @ centre + np.array([0.004, -0.002, 0.003]) * frame
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = R, t
        motions.append(X)
        points[frame] = p_C0 @ R.T + t + rng.normal(0, noise, (num_points, 3))
    visibility = (rng.random((num_frames, num_points)) > dropout).astype(float)
    visibility[0] = 1.0
    return ObjectFlow(points_C=points, visibility=visibility), np.array(
        motions)


def test_object_poses_from_flow_rotating_translating_box():
    """A rotating, translating box with noise and dropouts: < 0.5 deg."""
    rng = np.random.default_rng(7)
    flow, motions_true = _rotating_flow(rng)
    # Gross tracking failures on a few points, and lost (zero) tracks.
    flow.points_C[5:, :8] += 0.1
    flow.points_C[10:, 8:12] = 0.0
    estimate = object_poses_from_flow(flow)
    assert estimate.all_valid
    assert estimate.methods[0] == "identity"
    assert set(estimate.methods[1:]) == {"direct"}
    np.testing.assert_array_equal(estimate.motions[0], np.eye(4))
    for frame in range(flow.points_C.shape[0]):
        assert _rotation_error_deg(estimate.motions[frame, :3, :3],
                                   motions_true[frame, :3, :3]) < 0.5
        assert np.linalg.norm(estimate.motions[frame, :3, 3]
                              - motions_true[frame, :3, 3]) < 0.005
    assert np.all((estimate.inlier_ratios[5:] > 0.9)
                  & (estimate.inlier_ratios[5:] < 0.98))
    assert np.all(estimate.residuals_rms[1:] < 0.006)
    angles = np.rad2deg(adjacent_rotation_angles(estimate.motions))
    np.testing.assert_allclose(angles, 3.0, atol=0.5)
    assert estimate.quality()["object_flow_valid"] is True


def test_object_poses_from_flow_chains_when_frame_zero_points_are_lost():
    """Frames sharing no points with frame 0 are chained through others."""
    rng = np.random.default_rng(8)
    flow, motions_true = _rotating_flow(rng, noise=0.0005, dropout=0.0)
    visibility = flow.visibility.copy()
    # Points 0-99 are seen in frames 0-10; points 100-199 from frame 5 on.
    visibility[11:, :100] = 0.0
    visibility[:5, 100:] = 0.0
    flow = ObjectFlow(points_C=flow.points_C, visibility=visibility)
    estimate = object_poses_from_flow(flow)
    assert estimate.all_valid
    assert estimate.methods[10] == "direct"
    assert estimate.methods[15] == "chained"
    for frame in (10, 15, 19):
        assert _rotation_error_deg(estimate.motions[frame, :3, :3],
                                   motions_true[frame, :3, :3]) < 0.5


def test_object_poses_from_flow_marks_a_lost_frame_invalid():
    """A frame with no visible points is invalid and holds the last pose."""
    rng = np.random.default_rng(9)
    flow, _ = _rotating_flow(rng, num_frames=6, dropout=0.0)
    visibility = flow.visibility.copy()
    visibility[3] = 0.0
    estimate = object_poses_from_flow(
        ObjectFlow(points_C=flow.points_C, visibility=visibility))
    assert not estimate.all_valid
    assert estimate.failed_frames == [3]
    assert estimate.methods[3] == "failed"
    assert "frame 3" in estimate.reasons[3]
    np.testing.assert_array_equal(estimate.motions[3], estimate.motions[2])
    assert estimate.valid[4]


def test_rotation_angles_known_answers():
    """Adjacent rotation angles of 10 and 50 degree steps, and the max."""
    motions = np.tile(np.eye(4), (3, 1, 1))
    for frame, degrees in ((1, 10.0), (2, 60.0)):
        motions[frame, :3, :3] = Rotation.from_rotvec(
            [0.0, 0.0, np.deg2rad(degrees)]).as_matrix()
    np.testing.assert_allclose(np.rad2deg(adjacent_rotation_angles(motions)),
                               [10.0, 50.0], atol=1e-9)
    assert np.rad2deg(max_adjacent_rotation_angle(motions)) == pytest.approx(
        50.0)
    assert max_adjacent_rotation_angle(motions[:1]) == 0.0
    assert rotation_angle(np.diag([1.0, -1.0, -1.0])) == pytest.approx(np.pi)


def test_inverse_rigid_is_exact():
    """inverse_rigid(X) X is the identity to machine precision."""
    X = np.eye(4)
    X[:3, :3] = Rotation.random(random_state=3).as_matrix()
    X[:3, 3] = [1.0, -2.0, 3.0]
    np.testing.assert_allclose(inverse_rigid(X) @ X, np.eye(4), atol=1e-15)


def test_icp_refines_a_perturbed_pose_amid_clutter():
    """ICP pulls a 3 deg / 1 cm perturbed pose back onto the object."""
    rng = np.random.default_rng(10)
    model = _box_points(rng, 800, centre=(0, 0, 0))
    R_true = Rotation.from_rotvec([0.1, 0.4, -0.2]).as_matrix()
    t_true = np.array([0.1, 0.0, 0.9])
    observed = model @ R_true.T + t_true + rng.normal(0, 0.0005, (800, 3))
    clutter = rng.uniform([-0.3, -0.3, 1.0], [0.3, 0.3, 1.2], size=(400, 3))
    observed = np.vstack([observed, clutter])
    R_initial = Rotation.from_rotvec([0.03, 0.0, 0.03]).as_matrix() @ R_true
    result = refine_rigid_transform_icp(
        model, observed, R_initial, t_true + [0.01, -0.005, 0.0])
    assert result.success
    assert _rotation_error_deg(result.R, R_true) < 0.2
    assert np.linalg.norm(result.t - t_true) < 0.001
    assert result.residual_rms < 0.002
    far = refine_rigid_transform_icp(model, observed, np.eye(3),
                                     [5.0, 5.0, 5.0])
    assert not far.success and "correspondences" in far.reason


def test_bad_rigid_inputs_name_the_field():
    """Mismatched, empty or too-small inputs raise GroundingError."""
    with pytest.raises(GroundingError, match="p_source shape"):
        kabsch(np.ones((5, 3)), np.ones((4, 3)))
    with pytest.raises(GroundingError, match="p_source is empty"):
        fit_rigid_transform_ransac(np.ones((0, 3)), np.ones((0, 3)))
    with pytest.raises(GroundingError, match="at least 3 point pairs"):
        kabsch(np.ones((2, 3)), np.ones((2, 3)))
    with pytest.raises(GroundingError, match="p_target has 1 non-finite"):
        kabsch(np.ones((3, 3)), [[1, 1, 1], [1, 1, 1], [np.nan, 1, 1]])
    with pytest.raises(GroundingError, match="weights has 2 entries"):
        kabsch(np.eye(3), np.eye(3), weights=[1.0, 1.0])
    with pytest.raises(GroundingError, match="visibility has 2 entries"):
        fit_rigid_transform_ransac(np.eye(3), np.eye(3), [1.0, 1.0])
    with pytest.raises(GroundingError, match="ObjectFlow.points_C is empty"):
        object_poses_from_flow(ObjectFlow(points_C=np.zeros((0, 5, 3)),
                                          visibility=np.zeros((0, 5))))
