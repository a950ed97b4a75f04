"""NovaPlan's relative_ee_transforms.npy convention, both ways.

The convention (novaplan-interop.md section 2.2, the truth for this file):
a float64 array of shape [K, 4, 4] of homogeneous SE(3) matrices in the
metric camera frame C of the video, where

    delta[0] = identity,
    delta[k] = T[k] inv(T[k-1])    for k >= 1,

T[k] being the absolute pose (object motion from frame 0, or hand pose) at
the k-th kept frame. delta[k] is an adjacent, left-multiplicative delta: it
maps points at frame k-1 to frame k, so T[k] = delta[k] T[k-1]. The frame
indices go to relative_ee_frame_indices.npy (int64 [K], strictly
increasing; gaps allowed).

Mapping to the robot base (interop 2.4): with X_WC the camera's pose,
delta_W[k] = X_WC delta[k] X_CW and X_WE[k] = delta_W[k] X_WE[k-1], from
the end effector's pose at the start of execution. Because the delta is a
left-multiplied motion of space, the grasp offset between the end effector
and the object (or hand) is not needed for this update.

Files are written with np.save and read with allow_pickle=False; the
observation request carries the SHA-256 of the file's bytes.
"""

import hashlib
import os

import numpy as np
from pydrake.math import RigidTransform

from novaplan_drake.grounding._validation import as_float_array
from novaplan_drake.grounding.errors import GroundingError
from novaplan_drake.grounding.rigid import inverse_rigid

RELATIVE_EE_TRANSFORMS_FILENAME = "relative_ee_transforms.npy"
RELATIVE_EE_FRAME_INDICES_FILENAME = "relative_ee_frame_indices.npy"


def rigid_transforms_to_array(poses) -> np.ndarray:
    """K x 4 x 4 float64 from RigidTransforms, 4x4 arrays, or a K x 4 x 4."""
    if isinstance(poses, np.ndarray):
        array = as_float_array(poses, "poses")
    else:
        matrices = []
        for index, pose in enumerate(poses):
            matrix = (pose.GetAsMatrix4() if isinstance(pose, RigidTransform)
                      else as_float_array(pose, f"poses[{index}]"))
            if matrix.shape != (4, 4):
                raise GroundingError(
                    f"poses[{index}] must be 4 x 4, got {matrix.shape}")
            matrices.append(matrix)
        array = (np.stack(matrices) if matrices else np.zeros((0, 4, 4)))
    if array.ndim != 3 or array.shape[1:] != (4, 4):
        raise GroundingError(
            f"poses must have shape K x 4 x 4, got {array.shape}")
    return array


def array_to_rigid_transforms(transforms) -> tuple:
    """A tuple of RigidTransform from K x 4 x 4 homogeneous matrices."""
    array = rigid_transforms_to_array(transforms)
    return tuple(RigidTransform(matrix) for matrix in array)


def check_rigid_transforms(transforms, name: str = "transforms", *,
                           atol: float = 1e-6) -> np.ndarray:
    """Validates K x 4 x 4 SE(3) matrices and returns them as float64.

    Checks finiteness, the bottom row [0 0 0 1] and that each rotation block
    is orthonormal with determinant +1 (to `atol`), naming the first entry
    that fails.
    """
    array = rigid_transforms_to_array(transforms)
    if array.shape[0] == 0:
        raise GroundingError(f"{name} is empty (shape {array.shape})")
    finite = np.all(np.isfinite(array), axis=(1, 2))
    if not np.all(finite):
        raise GroundingError(
            f"{name}[{int(np.flatnonzero(~finite)[0])}] is not finite")
    bottom_error = np.max(np.abs(array[:, 3, :] - [0.0, 0.0, 0.0, 1.0]),
                          axis=1)
    R = array[:, :3, :3]
    orthonormal_error = np.max(np.abs(
        R @ np.swapaxes(R, 1, 2) - np.eye(3)), axis=(1, 2))
    determinant = np.linalg.det(R)
    bad = ((bottom_error > atol) | (orthonormal_error > atol)
           | (determinant <= 0.0))
    if np.any(bad):
        first = int(np.flatnonzero(bad)[0])
        raise GroundingError(
            f"{name}[{first}] is not a rigid transform (bottom row error "
            f"{bottom_error[first]:.2g}, orthonormality error "
            f"{orthonormal_error[first]:.2g}, det "
            f"{determinant[first]:.6g})")
    return array


def validate_relative_transforms(deltas, *, atol: float = 1e-9
                                 ) -> np.ndarray:
    """Checks the relative_ee_transforms convention; returns float64 array.

    Besides being rigid transforms (check_rigid_transforms), entry 0 must
    be the identity (to `atol`): interop 2.2 makes it so, and a consumer
    that executes delta[0] from the current pose relies on it.
    """
    array = check_rigid_transforms(deltas, "relative_ee_transforms")
    entry_zero_error = float(np.max(np.abs(array[0] - np.eye(4))))
    if entry_zero_error > atol:
        raise GroundingError(
            f"relative_ee_transforms[0] must be the identity (interop 2.2); "
            f"it differs by {entry_zero_error:.3g}")
    return array


def absolute_to_relative_transforms(T_absolute) -> np.ndarray:
    """Adjacent left-multiplicative deltas of absolute poses (interop 2.2).

    T_absolute: K >= 1 poses (K x 4 x 4 or RigidTransforms), each in the
    camera frame. Returns delta with delta[0] = I and
    delta[k] = T[k] inv(T[k-1]).
    """
    T = check_rigid_transforms(T_absolute, "T_absolute")
    deltas = np.empty_like(T)
    deltas[0] = np.eye(4)
    deltas[1:] = T[1:] @ inverse_rigid(T[:-1])
    return deltas


def relative_to_absolute_transforms(deltas, T_first=None) -> np.ndarray:
    """Absolute poses from adjacent deltas: T[0] = T_first, T[k] = d[k] T[k-1].

    T_first defaults to the identity (the poses are then the motion from
    the first kept frame). Raises GroundingError if delta[0] is not the
    identity.
    """
    array = validate_relative_transforms(deltas)
    T = np.empty_like(array)
    T[0] = (np.eye(4) if T_first is None
            else rigid_transforms_to_array([T_first])[0])
    for k in range(1, array.shape[0]):
        T[k] = array[k] @ T[k - 1]
    return T


def camera_deltas_to_world(deltas_C, X_WC: RigidTransform) -> np.ndarray:
    """delta_W[k] = X_WC delta_C[k] X_CW (interop 2.4), K x 4 x 4.

    A motion of space expressed in C becomes the same motion expressed in
    W by conjugation; entry 0 stays the identity.
    """
    array = check_rigid_transforms(deltas_C, "deltas_C")
    X_WC_matrix = X_WC.GetAsMatrix4()
    return X_WC_matrix[np.newaxis] @ array @ inverse_rigid(
        X_WC_matrix)[np.newaxis]


def world_poses_from_camera_deltas(deltas_C, X_WC: RigidTransform,
                                   X_WB_start: RigidTransform) -> tuple:
    """Body poses X_WB[k] = delta_W[k] X_WB[k-1], from X_WB[0] = X_WB_start.

    This is how a controller executes relative_ee_transforms from the end
    effector's current pose (interop 2.4); B is any body that moves with
    the flow (the end effector, the object). Returns RigidTransforms.
    """
    deltas_W = camera_deltas_to_world(validate_relative_transforms(deltas_C),
                                      X_WC)
    poses = np.empty_like(deltas_W)
    poses[0] = deltas_W[0] @ X_WB_start.GetAsMatrix4()
    for k in range(1, deltas_W.shape[0]):
        poses[k] = deltas_W[k] @ poses[k - 1]
    return array_to_rigid_transforms(poses)


def world_poses_to_camera_deltas(X_WB, X_WC: RigidTransform) -> np.ndarray:
    """The inverse of world_poses_from_camera_deltas: camera-frame deltas.

    delta_C[k] = X_CW X_WB[k] X_WB[k-1]^-1 X_WC, delta_C[0] = I. With it a
    GroundedMotion's X_WE path is written as relative_ee_transforms.npy;
    executing the file from X_WE[0] gives the path back (to rounding).
    """
    poses = check_rigid_transforms(X_WB, "X_WB")
    deltas_W = absolute_to_relative_transforms(poses)
    X_WC_matrix = X_WC.GetAsMatrix4()
    deltas_C = inverse_rigid(X_WC_matrix)[np.newaxis] @ deltas_W @ \
        X_WC_matrix[np.newaxis]
    deltas_C[0] = np.eye(4)
    return deltas_C


def sha256_of_file(path) -> str:
    """Lowercase hex SHA-256 of a file's bytes (observation request field
    relative_ee_transforms_sha256)."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_relative_ee_transforms(path, deltas) -> str:
    """Writes relative_ee_transforms.npy (float64 [K,4,4]); returns SHA-256.

    The array is validated first, so a file that breaks the convention is
    never written. `path` is the file (conventionally named
    RELATIVE_EE_TRANSFORMS_FILENAME); its folder must exist.
    """
    array = np.ascontiguousarray(validate_relative_transforms(deltas),
                                 dtype=np.float64)
    with open(path, "wb") as stream:
        np.save(stream, array, allow_pickle=False)
    return sha256_of_file(path)


def load_relative_ee_transforms(path, *, validate: bool = True
                                ) -> np.ndarray:
    """Reads relative_ee_transforms.npy (allow_pickle=False) as float64."""
    if not os.path.isfile(path):
        raise GroundingError(f"relative_ee_transforms file not found: {path}")
    try:
        array = np.load(path, allow_pickle=False)
    except ValueError as error:
        raise GroundingError(
            f"{path} is not a plain numeric .npy array: {error}")
    if array.ndim != 3 or array.shape[1:] != (4, 4):
        raise GroundingError(
            f"{path} holds shape {array.shape}, expected K x 4 x 4")
    array = array.astype(np.float64)
    return validate_relative_transforms(array) if validate else array


def save_relative_ee_frame_indices(path, frame_indices) -> str:
    """Writes relative_ee_frame_indices.npy (int64 [K]); returns SHA-256."""
    indices = np.asarray(frame_indices)
    if indices.ndim != 1 or indices.size == 0:
        raise GroundingError(
            f"frame_indices must be a non-empty 1-D array, got shape "
            f"{indices.shape}")
    if not np.all(np.equal(np.mod(indices, 1), 0)):
        raise GroundingError("frame_indices must be integers")
    indices = indices.astype(np.int64)
    if np.any(np.diff(indices) <= 0) or indices[0] < 0:
        raise GroundingError(
            "frame_indices must be non-negative and strictly increasing")
    with open(path, "wb") as stream:
        np.save(stream, indices, allow_pickle=False)
    return sha256_of_file(path)


def load_relative_ee_frame_indices(path) -> np.ndarray:
    """Reads relative_ee_frame_indices.npy (allow_pickle=False) as int64."""
    if not os.path.isfile(path):
        raise GroundingError(f"frame indices file not found: {path}")
    indices = np.load(path, allow_pickle=False)
    if indices.ndim != 1:
        raise GroundingError(
            f"{path} holds shape {indices.shape}, expected K")
    return indices.astype(np.int64)
