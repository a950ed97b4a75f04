"""Rigid motion from point correspondences: Kabsch, RANSAC, object flow, ICP.

The object-flow recipe is the method's (DESIGN.md section 6, interop 7.1):
per frame, a 3-point RANSAC (1000 iterations, 0.02 m inliers, seed 0)
followed by Kabsch on all inliers, with at least 6 points visible
(visibility > 0.5) in both frames. A point counts as usable when it is finite
and not at the origin in both frames (trackers write zeros for lost points)
and visible in both.

Transforms are numpy 4x4 homogeneous matrices here; the API boundary types
(RigidTransform) live in end_effector.py and transforms.py.
"""

import dataclasses as dc

import numpy as np
from scipy.spatial import cKDTree

from novaplan_drake.grounding._validation import (
    as_float_array, make_rng, require_finite, require_nonempty,
    require_shape)
from novaplan_drake.grounding.errors import GroundingError
from novaplan_drake.types import ObjectFlow


def homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 matrix [[R, t], [0, 1]]."""
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = np.asarray(t).reshape(3)
    return X


def inverse_rigid(X: np.ndarray) -> np.ndarray:
    """The inverse of 4x4 rigid transforms (... x 4 x 4), exactly.

    Uses R^T rather than a general matrix inverse, so that round trips stay
    at machine precision.
    """
    X = np.asarray(X, dtype=np.float64)
    R_T = np.swapaxes(X[..., :3, :3], -1, -2)
    inverse = np.zeros_like(X)
    inverse[..., :3, :3] = R_T
    inverse[..., :3, 3] = -np.einsum("...ij,...j->...i", R_T, X[..., :3, 3])
    inverse[..., 3, 3] = 1.0
    return inverse


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angles (radians, in [0, pi]) of rotation matrices (... x 3 x 3).

    atan2 of the sine and cosine parts is accurate near 0 and pi, where
    arccos of the trace loses half the digits.
    """
    R = np.asarray(R, dtype=np.float64)
    cosine = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    axis_times_sine = 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
         R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.arctan2(np.linalg.norm(axis_times_sine, axis=-1), cosine)


def _kabsch_batch(p: np.ndarray, q: np.ndarray, w: np.ndarray | None = None):
    """R (B x 3 x 3), t (B x 3) minimising sum w ||R p + t - q||^2 per batch.

    p and q are B x K x 3. The determinant fix keeps R a proper rotation when
    the best orthogonal map would be a reflection (noisy or planar data).
    """
    if w is None:
        w = np.ones(p.shape[:2])
    w = w / np.sum(w, axis=1, keepdims=True)
    p_mean = np.einsum("bk,bki->bi", w, p)
    q_mean = np.einsum("bk,bki->bi", w, q)
    p_centred = p - p_mean[:, None, :]
    q_centred = q - q_mean[:, None, :]
    # H = sum_k w_k p_k q_k^T; with H = U S V^T, R = V diag(1, 1, d) U^T.
    H = np.einsum("bk,bki,bkj->bij", w, p_centred, q_centred)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    d = np.where(d == 0.0, 1.0, d)
    D = np.tile(np.eye(3), (p.shape[0], 1, 1))
    D[:, 2, 2] = d
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    t = q_mean - np.einsum("bij,bj->bi", R, p_mean)
    return R, t


def _points_pair(p_source, p_target):
    source = as_float_array(p_source, "p_source")
    target = as_float_array(p_target, "p_target")
    require_shape(source, "p_source", (None, 3))
    require_shape(target, "p_target", (None, 3))
    require_nonempty(source, "p_source")
    if source.shape != target.shape:
        raise GroundingError(
            f"p_source shape {source.shape} does not match p_target shape "
            f"{target.shape}")
    return source, target


def kabsch(p_source, p_target, weights=None):
    """(R, t) minimising sum_i w_i ||R p_i + t - q_i||^2, R a rotation.

    p_source, p_target: N x 3 corresponding points (N >= 3, finite);
    weights: optional N non-negative weights, not all zero. Reflections are
    excluded (det R = +1). Raises GroundingError on bad input.
    """
    source, target = _points_pair(p_source, p_target)
    require_finite(source, "p_source")
    require_finite(target, "p_target")
    if source.shape[0] < 3:
        raise GroundingError(
            f"kabsch needs at least 3 point pairs, got {source.shape[0]}")
    w = None
    if weights is not None:
        w = as_float_array(weights, "weights").reshape(-1)
        if w.shape[0] != source.shape[0]:
            raise GroundingError(
                f"weights has {w.shape[0]} entries but p_source has "
                f"{source.shape[0]}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or np.sum(w) <= 0:
            raise GroundingError(
                "weights must be finite, non-negative and not all zero")
        w = w[np.newaxis, :]
    R, t = _kabsch_batch(source[np.newaxis], target[np.newaxis], w)
    return R[0], t[0]


@dc.dataclass(frozen=True)
class RigidFitResult:
    """A robust rigid fit q ~ R p + t, or the reason there is none.

    `inlier_mask` is over the input points (False for unusable ones);
    `inlier_ratio` is inliers / usable points; `residual_rms` is in metres
    over the inliers. On failure R = I, t = 0 and `reason` says why.
    """

    success: bool
    R: np.ndarray
    t: np.ndarray
    inlier_mask: np.ndarray
    num_usable: int
    num_inliers: int
    inlier_ratio: float
    residual_rms: float
    reason: str = ""

    @property
    def X(self) -> np.ndarray:
        """The fit as a 4x4 homogeneous matrix."""
        return homogeneous(self.R, self.t)

    @staticmethod
    def failure(num_points: int, num_usable: int, reason: str,
                inlier_mask=None) -> "RigidFitResult":
        mask = (np.zeros(num_points, dtype=bool) if inlier_mask is None
                else inlier_mask)
        return RigidFitResult(
            success=False, R=np.eye(3), t=np.zeros(3), inlier_mask=mask,
            num_usable=num_usable, num_inliers=0, inlier_ratio=0.0,
            residual_rms=float("nan"), reason=reason)


def usable_correspondences(p_source: np.ndarray, p_target: np.ndarray,
                           visibility=None,
                           visibility_threshold: float = 0.5) -> np.ndarray:
    """N bools: finite, away from the origin, and visible (if given)."""
    with np.errstate(invalid="ignore"):
        usable = (np.all(np.isfinite(p_source), axis=1)
                  & np.all(np.isfinite(p_target), axis=1)
                  & (np.linalg.norm(p_source, axis=1) > 1e-6)
                  & (np.linalg.norm(p_target, axis=1) > 1e-6))
    if visibility is not None:
        visible = as_float_array(visibility, "visibility").reshape(-1)
        if visible.shape[0] != p_source.shape[0]:
            raise GroundingError(
                f"visibility has {visible.shape[0]} entries but p_source has "
                f"{p_source.shape[0]}")
        with np.errstate(invalid="ignore"):
            usable &= visible > visibility_threshold
    return usable


def fit_rigid_transform_ransac(
        p_source, p_target, visibility=None, *,
        visibility_threshold: float = 0.5, min_visible_points: int = 6,
        num_iterations: int = 1000, inlier_threshold: float = 0.02,
        min_inliers: int = 3, rng=0) -> RigidFitResult:
    """3-point RANSAC for q ~ R p + t, then Kabsch on all inliers.

    `visibility` (N, floats or bools) marks points seen in both frames;
    points at or below `visibility_threshold` are not used. With fewer than
    max(3, min_visible_points) usable points the result is a failure whose
    reason gives the count. Hypotheses from near-collinear triples are
    skipped; the best hypothesis has the most inliers (distance below
    `inlier_threshold` metres), ties going to the lower inlier error. The
    inliers of the Kabsch refit are recomputed and refit once more, so the
    final inlier set is consistent with the returned transform.
    """
    source, target = _points_pair(p_source, p_target)
    if inlier_threshold <= 0.0:
        raise GroundingError(
            f"inlier_threshold must be positive, got {inlier_threshold}")
    num_points = source.shape[0]
    usable = usable_correspondences(source, target, visibility,
                                    visibility_threshold)
    num_usable = int(np.count_nonzero(usable))
    needed = max(3, int(min_visible_points))
    if num_usable < needed:
        return RigidFitResult.failure(
            num_points, num_usable,
            f"only {num_usable} visible points (visibility > "
            f"{visibility_threshold}) in both frames; need at least {needed}")
    indices = np.flatnonzero(usable)
    p, q = source[indices], target[indices]
    generator = make_rng(rng)

    samples = _distinct_triples(generator, num_iterations, num_usable)
    p_sample, q_sample = p[samples], q[samples]
    area_source = np.linalg.norm(np.cross(p_sample[:, 1] - p_sample[:, 0],
                                          p_sample[:, 2] - p_sample[:, 0]),
                                 axis=1)
    area_target = np.linalg.norm(np.cross(q_sample[:, 1] - q_sample[:, 0],
                                          q_sample[:, 2] - q_sample[:, 0]),
                                 axis=1)
    non_degenerate = (area_source > 1e-12) & (area_target > 1e-12)
    if not np.any(non_degenerate):
        return RigidFitResult.failure(
            num_points, num_usable,
            "all sampled point triples are collinear; rotation undetermined")
    R_all, t_all = _kabsch_batch(p_sample[non_degenerate],
                                 q_sample[non_degenerate])

    counts = np.empty(R_all.shape[0], dtype=np.int64)
    errors = np.empty(R_all.shape[0])
    chunk = max(1, int(2_000_000 // max(num_usable, 1)))
    threshold_sq = inlier_threshold ** 2
    for start in range(0, R_all.shape[0], chunk):
        stop = min(start + chunk, R_all.shape[0])
        predicted = (np.einsum("bij,nj->bni", R_all[start:stop], p)
                     + t_all[start:stop, None, :])
        squared = np.sum((predicted - q[None]) ** 2, axis=2)
        inside = squared < threshold_sq
        counts[start:stop] = np.count_nonzero(inside, axis=1)
        errors[start:stop] = np.sum(np.where(inside, squared, 0.0), axis=1)
    best = int(np.lexsort((errors, -counts))[0])
    R, t = R_all[best], t_all[best]

    inliers = np.zeros(num_usable, dtype=bool)
    for _ in range(2):
        candidate = np.sum((p @ R.T + t - q) ** 2, axis=1) < threshold_sq
        if np.count_nonzero(candidate) < 3:
            break
        inliers = candidate
        R, t = kabsch(p[inliers], q[inliers])
    squared = np.sum((p @ R.T + t - q) ** 2, axis=1)
    inliers = squared < threshold_sq
    num_inliers = int(np.count_nonzero(inliers))
    inlier_mask = np.zeros(num_points, dtype=bool)
    inlier_mask[indices[inliers]] = True
    needed_inliers = max(3, int(min_inliers))
    if num_inliers < needed_inliers:
        return RigidFitResult.failure(
            num_points, num_usable,
            f"only {num_inliers} inliers within {inlier_threshold} m; need "
            f"at least {needed_inliers}", inlier_mask)
    return RigidFitResult(
        success=True, R=R, t=t, inlier_mask=inlier_mask,
        num_usable=num_usable, num_inliers=num_inliers,
        inlier_ratio=num_inliers / num_usable,
        residual_rms=float(np.sqrt(np.mean(squared[inliers]))))


def _distinct_triples(generator: np.random.Generator, count: int,
                      population: int) -> np.ndarray:
    """count x 3 indices, distinct within each row, uniform over triples."""
    first = generator.integers(0, population, size=count)
    second = generator.integers(0, population - 1, size=count)
    second += second >= first
    third = generator.integers(0, population - 2, size=count)
    low, high = np.minimum(first, second), np.maximum(first, second)
    third += third >= low
    third += third >= high
    return np.stack([first, second, third], axis=1)


@dc.dataclass(frozen=True)
class ObjectMotionEstimate:
    """The track object's rigid motion in the camera frame, frame by frame.

    `motions[t]` is the 4x4 transform X_CO(t) X_CO(0)^-1: it maps the
    object's points at frame 0 to frame t, expressed in C (so motions[0] is
    the identity). A frame that could not be fit holds the previous frame's
    motion and is marked invalid. `methods[t]` is "identity" (frame 0),
    "direct" (fit against frame 0), "chained" (fit against an earlier valid
    frame and composed) or "failed".
    """

    motions: np.ndarray  # T x 4 x 4
    valid: np.ndarray  # T bool
    inlier_ratios: np.ndarray  # T
    residuals_rms: np.ndarray  # T metres
    num_usable_points: np.ndarray  # T int
    methods: tuple
    reasons: tuple

    @property
    def num_frames(self) -> int:
        return int(self.motions.shape[0])

    @property
    def all_valid(self) -> bool:
        return bool(np.all(self.valid))

    @property
    def failed_frames(self) -> list:
        return [int(index) for index in np.flatnonzero(~self.valid)]

    def quality(self) -> dict:
        """Figures for GroundedMotion.quality (JSON-compatible)."""
        return {
            "object_flow_valid": self.all_valid,
            "failed_frames": self.failed_frames,
            "inlier_ratios": [float(x) for x in self.inlier_ratios],
            "residuals_rms_m": [float(x) for x in self.residuals_rms],
            "num_usable_points": [int(x) for x in self.num_usable_points],
            "methods": list(self.methods),
            "max_adjacent_rotation_deg": float(np.rad2deg(
                max_adjacent_rotation_angle(self.motions))),
        }


def object_poses_from_flow(
        flow: ObjectFlow, *, visibility_threshold: float = 0.5,
        min_visible_points: int = 6, num_iterations: int = 1000,
        inlier_threshold: float = 0.02, max_chain_lookback: int = 5,
        rng=0) -> ObjectMotionEstimate:
    """Per-frame rigid motion of the track object relative to frame 0.

    Each frame t is fit directly against frame 0 with the points visible in
    both: errors do not accumulate along the video, unlike composing
    adjacent fits. Where too few points survive since frame 0 (occlusion,
    tracks lost) the frame is fit against the most recent valid frame k
    within `max_chain_lookback` frames and composed, T_0t = T_kt T_0k.
    Every random choice comes from one generator seeded by `rng`, so the
    answer is reproducible.
    """
    points = as_float_array(flow.points_C, "ObjectFlow.points_C")
    visibility = as_float_array(flow.visibility, "ObjectFlow.visibility")
    require_shape(points, "ObjectFlow.points_C", (None, None, 3))
    if points.shape[0] == 0 or points.shape[1] == 0:
        raise GroundingError(
            f"ObjectFlow.points_C is empty (shape {points.shape})")
    if visibility.shape != points.shape[:2]:
        raise GroundingError(
            f"ObjectFlow.visibility shape {visibility.shape} does not match "
            f"points {points.shape[:2]}")
    generator = make_rng(rng)
    num_frames = points.shape[0]
    motions = np.tile(np.eye(4), (num_frames, 1, 1))
    valid = np.zeros(num_frames, dtype=bool)
    valid[0] = True
    inlier_ratios = np.zeros(num_frames)
    inlier_ratios[0] = 1.0
    residuals = np.zeros(num_frames)
    num_usable = np.zeros(num_frames, dtype=np.int64)
    num_usable[0] = int(np.count_nonzero(usable_correspondences(
        points[0], points[0], visibility[0], visibility_threshold)))
    methods = ["identity"]
    reasons = [""]

    def fit(source_frame: int, target_frame: int) -> RigidFitResult:
        both_visible = np.minimum(visibility[source_frame],
                                  visibility[target_frame])
        return fit_rigid_transform_ransac(
            points[source_frame], points[target_frame], both_visible,
            visibility_threshold=visibility_threshold,
            min_visible_points=min_visible_points,
            num_iterations=num_iterations, inlier_threshold=inlier_threshold,
            rng=generator)

    for frame in range(1, num_frames):
        result = fit(0, frame)
        method = "direct"
        motion = result.X
        if not result.success:
            direct_reason = result.reason
            for earlier in range(frame - 1, max(0, frame - 1
                                                - max_chain_lookback), -1):
                if earlier == 0 or not valid[earlier]:
                    continue
                chained = fit(earlier, frame)
                if chained.success:
                    result, method = chained, "chained"
                    motion = chained.X @ motions[earlier]
                    break
            if not result.success:
                motions[frame] = motions[frame - 1]
                num_usable[frame] = result.num_usable
                residuals[frame] = np.nan
                methods.append("failed")
                reasons.append(f"frame {frame}: {direct_reason}")
                continue
        motions[frame] = motion
        valid[frame] = True
        inlier_ratios[frame] = result.inlier_ratio
        residuals[frame] = result.residual_rms
        num_usable[frame] = result.num_usable
        methods.append(method)
        reasons.append("")
    return ObjectMotionEstimate(
        motions=motions, valid=valid, inlier_ratios=inlier_ratios,
        residuals_rms=residuals, num_usable_points=num_usable,
        methods=tuple(methods), reasons=tuple(reasons))


def adjacent_rotation_angles(motions) -> np.ndarray:
    """Rotation angles (radians) between adjacent frames, T-1 values.

    For motions T_0t relative to frame 0 (T x 4 x 4) the adjacent rotation
    is R_t R_{t-1}^T, whose angle does not depend on the frame the motions
    are expressed in.
    """
    X = as_float_array(motions, "motions")
    require_shape(X, "motions", (None, 4, 4))
    if X.shape[0] < 2:
        return np.zeros(0)
    R = X[:, :3, :3]
    return rotation_angle(R[1:] @ np.swapaxes(R[:-1], 1, 2))


def max_adjacent_rotation_angle(motions) -> float:
    """The largest adjacent-frame rotation angle (radians); 0 for T < 2."""
    angles = adjacent_rotation_angles(motions)
    return float(np.max(angles)) if angles.size else 0.0


@dc.dataclass(frozen=True)
class IcpResult:
    """An ICP refinement of observed ~ R model + t."""

    success: bool
    R: np.ndarray
    t: np.ndarray
    num_iterations: int
    num_correspondences: int
    residual_rms: float
    converged: bool
    reason: str = ""

    @property
    def X(self) -> np.ndarray:
        return homogeneous(self.R, self.t)


def refine_rigid_transform_icp(
        model_points, observed_points, R_initial=None, t_initial=None, *,
        max_iterations: int = 30,
        max_correspondence_distance: float = 0.02,
        convergence_tolerance: float = 1e-7,
        min_correspondences: int = 6) -> IcpResult:
    """Point-to-point ICP refining (R, t) with observed ~ R model + t.

    Each iteration pairs every transformed model point with its nearest
    observed point (a cKDTree over the observed cloud, built once) and keeps
    the pairs closer than `max_correspondence_distance`: the observed cloud
    usually holds more than the model (table, other objects), so distant
    pairs are clutter, not signal. It stops when the update moves the model
    by less than `convergence_tolerance` (radians plus metres).
    """
    model = as_float_array(model_points, "model_points")
    observed = as_float_array(observed_points, "observed_points")
    require_shape(model, "model_points", (None, 3))
    require_shape(observed, "observed_points", (None, 3))
    require_nonempty(model, "model_points")
    require_nonempty(observed, "observed_points")
    model = model[np.all(np.isfinite(model), axis=1)]
    observed = observed[np.all(np.isfinite(observed), axis=1)]
    if model.shape[0] < 3 or observed.shape[0] < 3:
        raise GroundingError(
            f"ICP needs at least 3 finite points in each set, got "
            f"{model.shape[0]} model and {observed.shape[0]} observed")
    R = np.eye(3) if R_initial is None else as_float_array(
        R_initial, "R_initial").reshape(3, 3)
    t = np.zeros(3) if t_initial is None else as_float_array(
        t_initial, "t_initial").reshape(3)
    tree = cKDTree(observed)
    converged = False
    num_pairs = 0
    rms = float("nan")
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        moved = model @ R.T + t
        distances, nearest = tree.query(
            moved, distance_upper_bound=max_correspondence_distance)
        close = np.isfinite(distances)
        num_pairs = int(np.count_nonzero(close))
        if num_pairs < max(3, min_correspondences):
            return IcpResult(
                False, R, t, iteration, num_pairs, rms, False,
                f"only {num_pairs} correspondences within "
                f"{max_correspondence_distance} m; need at least "
                f"{max(3, min_correspondences)}")
        R_step, t_step = kabsch(moved[close], observed[nearest[close]])
        R, t = R_step @ R, R_step @ t + t_step
        step = float(rotation_angle(R_step)) + float(np.linalg.norm(t_step))
        if step < convergence_tolerance:
            converged = True
            break
    moved = model @ R.T + t
    distances, _ = tree.query(
        moved, distance_upper_bound=max_correspondence_distance)
    close = np.isfinite(distances)
    num_pairs = int(np.count_nonzero(close))
    rms = (float(np.sqrt(np.mean(distances[close] ** 2))) if num_pairs
           else float("nan"))
    return IcpResult(True, R, t, iteration, num_pairs, rms, converged)
