"""The end-effector path from a grounded motion: X_WE(t) = X_WO(t) X_OE.

Object flow gives the track object's motion in the camera frame relative to
frame 0, T_0t = X_CO(t) X_CO(0)^-1 (rigid.object_poses_from_flow). With the
camera's pose X_WC and the object's pose at frame 0, X_WO(0) (perceived from
the real RGB-D frame), the object's world pose follows as

    X_WO(t) = X_WC X_CO(t) = X_WC T_0t X_CW X_WO(0),

and with the grasp X_OE fixed at grasp selection (the object rigidly held)
the end effector's is X_WE(t) = X_WO(t) X_OE (DESIGN.md section 6). Hand
flow carries the end effector directly: X_WE(t) = X_WC T_0t X_CW X_WE(0).

RigidTransform at the boundary; 4x4 numpy inside.
"""

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.grounding._validation import (
    as_float_array, require_finite, require_nonempty, require_shape)
from novaplan_drake.grounding.errors import GroundingError
from novaplan_drake.grounding.rigid import inverse_rigid
from novaplan_drake.grounding.transforms import (
    array_to_rigid_transforms, check_rigid_transforms)


def camera_motions_to_world(motions_C, X_WC: RigidTransform) -> np.ndarray:
    """Motions of space in C re-expressed in W: X_WC T X_CW (T x 4 x 4)."""
    motions = check_rigid_transforms(motions_C, "motions_C")
    X_WC_matrix = X_WC.GetAsMatrix4()
    return X_WC_matrix[np.newaxis] @ motions @ inverse_rigid(
        X_WC_matrix)[np.newaxis]


def world_body_poses(motions_C, X_WC: RigidTransform,
                     X_WB_initial: RigidTransform) -> tuple:
    """X_WB(t) = X_WC T_0t X_CW X_WB(0) for a body B carried by the motion.

    motions_C: T x 4 x 4 motions relative to frame 0 (motions_C[0] = I for
    object flow; any first entry is honoured). Returns T RigidTransforms.
    """
    motions_W = camera_motions_to_world(motions_C, X_WC)
    return array_to_rigid_transforms(
        motions_W @ X_WB_initial.GetAsMatrix4()[np.newaxis])


def world_object_poses(object_motions_C, X_WC: RigidTransform,
                       X_WO_initial: RigidTransform) -> tuple:
    """The track object's world poses X_WO(t) from its camera-frame motion."""
    return world_body_poses(object_motions_C, X_WC, X_WO_initial)


def end_effector_poses(X_WO, X_OE: RigidTransform) -> tuple:
    """X_WE(t) = X_WO(t) X_OE for a sequence of object poses."""
    return tuple(pose.multiply(X_OE) for pose in X_WO)


def end_effector_path_from_object_motion(
        object_motions_C, X_WC: RigidTransform, X_WO_initial: RigidTransform,
        X_OE: RigidTransform) -> tuple:
    """X_WE(t) = X_WC T_0t X_CW X_WO(0) X_OE, one RigidTransform per frame."""
    return end_effector_poses(
        world_object_poses(object_motions_C, X_WC, X_WO_initial), X_OE)


def end_effector_path_from_hand_motion(
        hand_motions_C, X_WC: RigidTransform,
        X_WE_initial: RigidTransform) -> tuple:
    """X_WE(t) = X_WC T_0t X_CW X_WE(0) for hand flow (no grasp offset).

    hand_motions_C are HandFlowResult.motions (relative to the onset pose);
    X_WE_initial is the end effector's pose at the onset (its contact
    pose). The hand's own frame never enters: only its motion does.
    """
    return world_body_poses(hand_motions_C, X_WC, X_WE_initial)


def object_frame_from_points(p_WQ) -> RigidTransform:
    """A track-object frame O at the centroid of its points, axes as W's.

    The object frame only has to be fixed at frame 0 and shared by grasp
    selection (X_OE) and the path (X_WO); the centroid of the perceived
    cloud, with world-aligned axes, is the simplest such choice.
    """
    points = as_float_array(p_WQ, "p_WQ")
    require_shape(points, "p_WQ", (None, 3))
    require_nonempty(points, "p_WQ")
    points = points[np.all(np.isfinite(points), axis=1)]
    if points.shape[0] == 0:
        raise GroundingError("p_WQ has no finite point")
    return RigidTransform(RotationMatrix(), np.mean(points, axis=0))


def min_jerk(s):
    """The minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 of a fraction s in
    [0, 1] of a motion from rest to rest (a float or an array)."""
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def frame_times(frame_indices, fps: float) -> np.ndarray:
    """Seconds of imagined motion for video frame indices, from the first.

    NovaPlan's time base is frame index / fps (interop 2.2); the first kept
    frame is time 0 so the result can feed GroundedMotion.times directly.
    """
    indices = as_float_array(frame_indices, "frame_indices").reshape(-1)
    require_nonempty(indices, "frame_indices")
    require_finite(indices, "frame_indices")
    if not fps > 0:
        raise GroundingError(f"fps must be positive, got {fps}")
    if np.any(np.diff(indices) <= 0):
        raise GroundingError("frame_indices must be strictly increasing")
    return (indices - indices[0]) / float(fps)
