"""Known-answer tests for grounding.transforms and grounding.end_effector."""

import hashlib

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from scipy.spatial.transform import Rotation

from novaplan_drake.grounding import GroundingError
from novaplan_drake.grounding.end_effector import (
    camera_motions_to_world, end_effector_path_from_hand_motion,
    end_effector_path_from_object_motion, end_effector_poses, frame_times,
    object_frame_from_points, world_object_poses)
from novaplan_drake.grounding.rigid import inverse_rigid
from novaplan_drake.grounding.transforms import (
    absolute_to_relative_transforms, array_to_rigid_transforms,
    camera_deltas_to_world, load_relative_ee_frame_indices,
    load_relative_ee_transforms, relative_to_absolute_transforms,
    rigid_transforms_to_array, save_relative_ee_frame_indices,
    save_relative_ee_transforms, sha256_of_file,
    validate_relative_transforms, world_poses_from_camera_deltas,
    world_poses_to_camera_deltas)

X_WC = RigidTransform(RollPitchYaw(-2.2, 0.1, 1.4), [0.6, -0.3, 0.9])


def _random_poses(count, seed=0):
    """count random camera-frame poses as a count x 4 x 4 array."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.random(count, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.uniform(-0.5, 0.5, size=(count, 3)) + [0, 0, 1]
    return poses


def test_absolute_relative_absolute_round_trip():
    """absolute -> relative -> absolute returns the poses to 1e-12."""
    poses = _random_poses(41)
    deltas = absolute_to_relative_transforms(poses)
    back = relative_to_absolute_transforms(deltas, T_first=poses[0])
    assert np.max(np.abs(back - poses)) < 1e-12
    from_identity = relative_to_absolute_transforms(deltas)
    expected = poses @ inverse_rigid(poses[0])
    assert np.max(np.abs(from_identity - expected)) < 1e-12


def test_relative_convention_entry_zero_and_left_multiplication():
    """delta[0] = I and delta[k] T[k-1] = T[k] (interop 2.2)."""
    poses = _random_poses(5, seed=1)
    deltas = absolute_to_relative_transforms(poses)
    np.testing.assert_array_equal(deltas[0], np.eye(4))
    for k in range(1, 5):
        np.testing.assert_allclose(deltas[k] @ poses[k - 1], poses[k],
                                   atol=1e-12)
        np.testing.assert_allclose(deltas[k],
                                   poses[k] @ np.linalg.inv(poses[k - 1]),
                                   atol=1e-12)
    # A delta maps the points of frame k-1 onto frame k.
    p_0 = np.array([0.1, 0.2, 0.3, 1.0])
    p_body = np.linalg.inv(poses[0]) @ p_0
    np.testing.assert_allclose(deltas[1] @ p_0, poses[1] @ p_body,
                               atol=1e-12)


def test_entry_zero_must_be_identity():
    """A first delta that is not the identity is refused, naming entry 0."""
    deltas = absolute_to_relative_transforms(_random_poses(3, seed=2))
    deltas[0, 0, 3] = 0.01
    with pytest.raises(GroundingError,
                       match=r"relative_ee_transforms\[0\] must be the "
                             r"identity"):
        relative_to_absolute_transforms(deltas)
    with pytest.raises(GroundingError, match=r"\[0\] must be the identity"):
        validate_relative_transforms(deltas)


def test_non_rigid_and_empty_inputs_are_refused():
    """Scaled rotations, reflections, NaN and empty arrays raise."""
    deltas = absolute_to_relative_transforms(_random_poses(3, seed=3))
    scaled = deltas.copy()
    scaled[2, :3, :3] *= 1.1
    with pytest.raises(GroundingError, match=r"relative_ee_transforms\[2\] "
                                             r"is not a rigid transform"):
        validate_relative_transforms(scaled)
    mirrored = deltas.copy()
    mirrored[1, :3, :3] = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(GroundingError, match=r"\[1\] is not a rigid"):
        validate_relative_transforms(mirrored)
    with pytest.raises(GroundingError, match="T_absolute is empty"):
        absolute_to_relative_transforms(np.zeros((0, 4, 4)))
    broken = deltas.copy()
    broken[1, 0, 0] = np.nan
    with pytest.raises(GroundingError, match=r"\[1\] is not finite"):
        validate_relative_transforms(broken)
    with pytest.raises(GroundingError, match="K x 4 x 4"):
        absolute_to_relative_transforms(np.zeros((3, 3, 3)))


def test_save_load_round_trip_and_sha256(tmp_path):
    """The .npy round-trips exactly; the SHA-256 is of the file's bytes."""
    deltas = absolute_to_relative_transforms(_random_poses(41, seed=4))
    path = tmp_path / "relative_ee_transforms.npy"
    digest = save_relative_ee_transforms(path, deltas)
    assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
    assert digest == sha256_of_file(path)
    loaded = load_relative_ee_transforms(path)
    assert loaded.dtype == np.float64 and loaded.shape == (41, 4, 4)
    np.testing.assert_array_equal(loaded, deltas)
    raw = np.load(path, allow_pickle=False)
    assert raw.dtype == np.float64
    indices_path = tmp_path / "relative_ee_frame_indices.npy"
    save_relative_ee_frame_indices(indices_path, np.arange(0, 82, 2))
    indices = load_relative_ee_frame_indices(indices_path)
    assert indices.dtype == np.int64
    np.testing.assert_array_equal(indices, np.arange(0, 82, 2))


def test_save_and_load_refuse_bad_files(tmp_path):
    """Bad deltas are never written; pickled or missing files are refused."""
    deltas = absolute_to_relative_transforms(_random_poses(3, seed=5))
    deltas[0] = deltas[1]
    path = tmp_path / "relative_ee_transforms.npy"
    with pytest.raises(GroundingError, match="identity"):
        save_relative_ee_transforms(path, deltas)
    assert not path.exists()
    np.save(path, np.array([{"not": "numbers"}], dtype=object),
            allow_pickle=True)
    with pytest.raises(GroundingError, match="not a plain numeric"):
        load_relative_ee_transforms(path)
    with pytest.raises(GroundingError, match="not found"):
        load_relative_ee_transforms(tmp_path / "missing.npy")
    with pytest.raises(GroundingError, match="strictly increasing"):
        save_relative_ee_frame_indices(tmp_path / "i.npy", [0, 2, 2])


def test_rigid_transform_conversions():
    """RigidTransform lists and 4x4 arrays convert both ways exactly."""
    poses = _random_poses(4, seed=6)
    transforms = array_to_rigid_transforms(poses)
    assert all(isinstance(pose, RigidTransform) for pose in transforms)
    np.testing.assert_allclose(rigid_transforms_to_array(transforms), poses,
                               atol=1e-15)
    with pytest.raises(GroundingError, match=r"poses\[1\] must be 4 x 4"):
        rigid_transforms_to_array([np.eye(4), np.eye(3)])


def test_camera_deltas_to_world_match_world_motion():
    """Executing deltas from X_WE(0) gives X_WC T_0k X_CW X_WE(0)."""
    poses = _random_poses(10, seed=7)
    deltas = absolute_to_relative_transforms(poses)
    X_WE_start = RigidTransform(RotationMatrix.MakeZRotation(0.3),
                                [0.4, 0.1, 0.3])
    executed = world_poses_from_camera_deltas(deltas, X_WC, X_WE_start)
    motions_C = poses @ inverse_rigid(poses[0])
    expected = end_effector_path_from_hand_motion(motions_C, X_WC,
                                                  X_WE_start)
    for got, want in zip(executed, expected):
        np.testing.assert_allclose(got.GetAsMatrix4(), want.GetAsMatrix4(),
                                   atol=1e-12)
    deltas_W = camera_deltas_to_world(deltas, X_WC)
    np.testing.assert_allclose(deltas_W[0], np.eye(4), atol=1e-15)


def test_world_path_to_camera_deltas_and_back():
    """An X_WE path -> camera deltas -> executed from X_WE(0) round-trips."""
    X_WE = array_to_rigid_transforms(_random_poses(12, seed=8))
    deltas_C = world_poses_to_camera_deltas(X_WE, X_WC)
    np.testing.assert_array_equal(deltas_C[0], np.eye(4))
    back = world_poses_from_camera_deltas(deltas_C, X_WC, X_WE[0])
    for got, want in zip(back, X_WE):
        np.testing.assert_allclose(got.GetAsMatrix4(), want.GetAsMatrix4(),
                                   atol=1e-12)


def test_object_path_known_answer_and_grasp_offset_independence():
    """X_WE = X_WO X_OE; deltas carry it without knowing X_OE."""
    # The object slides 0.1 m along camera z and turns 30 deg about camera x.
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_rotvec([np.deg2rad(30), 0, 0]).as_matrix()
    motion[:3, 3] = [0.0, 0.0, 0.1]
    motions_C = np.stack([np.eye(4), motion])
    X_WO_initial = RigidTransform([0.5, 0.0, 0.05])
    X_OE = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0.0, 0.0, 0.12])
    X_WO = world_object_poses(motions_C, X_WC, X_WO_initial)
    X_WC_matrix = X_WC.GetAsMatrix4()
    expected_X_WO_1 = (X_WC_matrix @ motion @ np.linalg.inv(X_WC_matrix)
                       @ X_WO_initial.GetAsMatrix4())
    np.testing.assert_allclose(X_WO[1].GetAsMatrix4(), expected_X_WO_1,
                               atol=1e-12)
    np.testing.assert_allclose(X_WO[0].GetAsMatrix4(),
                               X_WO_initial.GetAsMatrix4(), atol=1e-12)
    X_WE = end_effector_path_from_object_motion(motions_C, X_WC,
                                                X_WO_initial, X_OE)
    for pose_WO, pose_WE in zip(X_WO, X_WE):
        np.testing.assert_allclose(pose_WE.GetAsMatrix4(),
                                   pose_WO.multiply(X_OE).GetAsMatrix4(),
                                   atol=1e-12)
    assert end_effector_poses(X_WO, X_OE)[1].IsExactlyEqualTo(X_WE[1])
    # Interop 2.4: the deltas, executed from X_WE(0), give the same path.
    executed = world_poses_from_camera_deltas(
        absolute_to_relative_transforms(motions_C), X_WC, X_WE[0])
    np.testing.assert_allclose(executed[1].GetAsMatrix4(),
                               X_WE[1].GetAsMatrix4(), atol=1e-12)
    # A pure camera-frame translation becomes R_WC times it in the world.
    slide = np.eye(4)
    slide[:3, 3] = [0.0, 0.0, 0.1]
    world = camera_motions_to_world(np.stack([np.eye(4), slide]), X_WC)
    np.testing.assert_allclose(world[1, :3, 3],
                               X_WC.rotation().matrix() @ [0.0, 0.0, 0.1],
                               atol=1e-12)


def test_object_frame_and_frame_times():
    """The object frame sits at the centroid; times are index / fps."""
    X_WO = object_frame_from_points([[0, 0, 0], [2, 0, 0], [1, 3, np.nan],
                                     [1, 3, 0]])
    np.testing.assert_allclose(X_WO.translation(), [1.0, 1.0, 0.0])
    np.testing.assert_allclose(frame_times([4, 6, 12], 16.0),
                               [0.0, 0.125, 0.5])
    with pytest.raises(GroundingError, match="strictly increasing"):
        frame_times([0, 0, 1], 16.0)
    with pytest.raises(GroundingError, match="p_WQ is empty"):
        object_frame_from_points(np.zeros((0, 3)))
