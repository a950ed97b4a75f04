"""The embedded point trackers: pyramidal Lucas-Kanade on the real pixels.

`EmbeddedPointTracker` (the PointTracker role) tracks query pixels with
OpenCV's pyramidal Lucas-Kanade (cv2.calcOpticalFlowPyrLK, 21 px window, 3
pyramid levels) on the grayscale frames, chained frame to frame from each
point's query frame: forwards to the last frame and backwards to the first.
It reads pixels only, so it works on any video, the twin's or a real
model's.

Each step starts at the point's constant-velocity prediction (its last
step repeated) on a shallow pyramid, and falls back to a search from
scratch on the full pyramid; a small object moving fast over a static
background is lost otherwise. Each step is then checked: the point tracked
from frame t to t+1 is tracked back to t, and if it lands more than
`forward_backward_threshold_px` from where it started, or the two LK
windows differ by more than `max_patch_error` grey levels on average, or
LK reports failure, or it leaves the image, the point is LOST from t+1 on:
its pixel is NaN and its visibility False.

A lost point is never re-seeded: a new feature detected later would
silently give its identity to another surface point. With
`reacquire_lost_points` (off by default) it may come back as ITSELF: in
each later frame its position is predicted by a 2D similarity (rotation,
uniform scale, translation; cv2.estimateAffinePartial2D with RANSAC)
fitted from the query-frame positions of its nearest surviving neighbours
to their current positions, which carries its identity as long as the
neighbourhood moves rigidly in the image. The prediction is kept as the
tracker's best guess with visibility False (TrackResult's convention for
an occluded point); it becomes visible again only when LK from the query
frame's appearance, started at the prediction, lands within
`reacquire_radius_px` of it and passes the same forward-backward and patch
checks against the query pixel. With no surviving neighbours nothing can
come back.

`select_query_points` picks query pixels on an object: the strongest
Shi-Tomasi corners (cv2.goodFeaturesToTrack) inside the eroded mask, since
LK needs texture under its window. `EmbeddedPointTracker3D` (the
PointTracker3D role) segments the object, picks query points, tracks them in
2D, hides points that leave the object's mask (covered by the hand, or
drifted onto the background, which a forward-backward check cannot see),
and lifts the tracks with metric depth (bilinear sampling,
grounding/depth.py) to the video's camera frame.

Empty results, not errors: an empty mask gives no query points (a 0 x 2
array), and the 3D tracker then returns a Track3DResult with no points and
the reason in metadata["reason"]; the grounding rejects it for having too
few points, which is its job (protocols.py).
"""

import dataclasses as dc

import cv2
import numpy as np
from scipy.spatial import cKDTree

from novaplan_drake.backends.embedded._video_input import as_video
from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded.depth_estimator import (
    EmbeddedDepthConfig, EmbeddedDepthEstimator)
from novaplan_drake.backends.embedded.segmenter import (
    EmbeddedSegmenter, EmbeddedSegmenterConfig, erode_masks)
from novaplan_drake.backends.protocols import (
    DepthResult, Track3DResult, TrackResult)
from novaplan_drake.grounding.depth import (
    calibrate_depth_affine, lift_pixels_from_depth_image)
from novaplan_drake.types import CameraIntrinsics, Observation

BACKEND_NAME = "EmbeddedPointTracker"
BACKEND_NAME_3D = "EmbeddedPointTracker3D"


@dc.dataclass
class LucasKanadeConfig:
    """The pyramidal Lucas-Kanade tracker and its consistency checks."""

    # The LK search window, pixels (odd).
    window_size_px: int = 21
    # Pyramid levels above the full image (3: down to 1/8 resolution).
    max_pyramid_level: int = 3
    # Iterations and convergence threshold (pixels) per pyramid level.
    max_iterations: int = 30
    epsilon_px: float = 0.01
    # OpenCV's minimum eigenvalue of the window's gradient matrix (divided
    # by the window area): untextured windows below it fail.
    min_eigen_threshold: float = 1e-4
    # Start each step's LK at the point's constant-velocity prediction
    # (its last step's motion repeated): fast objects then move a few
    # pixels relative to the guess instead of tens, which LK's pyramid
    # cannot recover on a small object over a static background.
    predict_motion: bool = True
    # Pyramid levels searched around a prediction (the failures are
    # retried from scratch on all max_pyramid_level levels).
    predicted_max_pyramid_level: int = 1
    # Forward-backward error above which a step loses the point, pixels.
    forward_backward_threshold_px: float = 1.0
    # A step fails when the matched LK windows differ by more than this
    # mean absolute grey level (0..255): rendered and real matches stay
    # under ~5, a consistent match of unrelated texture is 20 or more
    # (0 disables the check).
    max_patch_error: float = 15.0
    # Let lost points come back as themselves (see the module notes).
    reacquire_lost_points: bool = False
    # Surviving neighbours used to predict a lost point (at least 3).
    reacquire_neighbours: int = 8
    # How far LK may land from the prediction for the point to be seen
    # again, pixels.
    reacquire_radius_px: float = 2.0

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field."""
        if self.window_size_px < 3 or self.window_size_px % 2 == 0:
            raise ValueError(f"LucasKanadeConfig.window_size_px must be odd "
                             f"and >= 3, got {self.window_size_px}")
        if self.max_pyramid_level < 0 or self.max_iterations < 1:
            raise ValueError(
                f"LucasKanadeConfig: max_pyramid_level must be >= 0 and "
                f"max_iterations >= 1, got {self.max_pyramid_level} and "
                f"{self.max_iterations}")
        if self.forward_backward_threshold_px <= 0.0:
            raise ValueError(
                f"LucasKanadeConfig.forward_backward_threshold_px must be "
                f"positive, got {self.forward_backward_threshold_px}")
        if self.reacquire_neighbours < 3:
            raise ValueError(f"LucasKanadeConfig.reacquire_neighbours must "
                             f"be >= 3, got {self.reacquire_neighbours}")


def to_grayscale(frame: np.ndarray) -> np.ndarray:
    """An H x W uint8 grayscale image of an RGB (or already gray) frame."""
    frame = np.asarray(frame)
    if frame.ndim == 2:
        return np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.ndim == 3 and frame.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(frame, dtype=np.uint8),
                            cv2.COLOR_RGB2GRAY)
    raise ValueError(f"frame must be H x W x 3 RGB or H x W gray, got shape "
                     f"{frame.shape}")


def select_query_points(frame: np.ndarray, mask: np.ndarray,
                        num_points: int, min_distance: float = 5.0,
                        erosion: int = 4, *,
                        quality_level: float = 0.01) -> np.ndarray:
    """Up to `num_points` query pixels (u, v) on an object, strongest first.

    Shi-Tomasi corners (cv2.goodFeaturesToTrack) of the grayscale `frame`
    at least `min_distance` pixels apart and with a corner response of at
    least `quality_level` times the strongest, inside `mask` (H x W bool)
    eroded by `erosion` pixels (so that LK windows sit on the object, not on
    its silhouette). An empty (or fully eroded) mask, or an untextured
    object, gives a 0 x 2 array rather than an error.
    """
    gray = to_grayscale(frame)
    mask = np.asarray(mask)
    if mask.shape != gray.shape:
        raise ValueError(f"mask shape {mask.shape} does not match the "
                         f"frame's {gray.shape}")
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if erosion < 0:
        raise ValueError(f"erosion must be >= 0, got {erosion}")
    eroded = erode_masks(mask.astype(bool)[np.newaxis], erosion)[0]
    if not np.any(eroded):
        return np.zeros((0, 2))
    corners = cv2.goodFeaturesToTrack(
        gray, maxCorners=int(num_points), qualityLevel=float(quality_level),
        minDistance=float(min_distance), mask=eroded.astype(np.uint8))
    if corners is None:
        return np.zeros((0, 2))
    return corners.reshape(-1, 2).astype(np.float64)


def _inside_image(points: np.ndarray, width: int, height: int) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return (np.all(np.isfinite(points), axis=1)
                & (points[:, 0] >= 0.0) & (points[:, 0] <= width - 1.0)
                & (points[:, 1] >= 0.0) & (points[:, 1] <= height - 1.0))


class EmbeddedPointTracker:
    """PointTracker by pyramidal Lucas-Kanade with forward-backward checks.

    See the module notes. `track_points(frames, query_points_px,
    query_frame_indices)` accepts a GeneratedVideo or a T x H x W x 3 uint8
    array as `frames` and returns float32 tracks.
    """

    def __init__(self, config: LucasKanadeConfig | None = None):
        self.config = config or LucasKanadeConfig()
        self.config.validate()

    def _lk_parameters(self) -> dict:
        config = self.config
        return dict(
            winSize=(config.window_size_px, config.window_size_px),
            maxLevel=config.max_pyramid_level,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                      config.max_iterations, config.epsilon_px),
            minEigThreshold=config.min_eigen_threshold)

    def _lk(self, image_from, image_to, points, initial=None,
            max_level=None):
        """LK of points (N x 2) from one image to another.

        Returns (result N x 2, ok N, patch error N): ok is OpenCV's status,
        the error the mean absolute grey-level difference of the windows.
        """
        parameters = self._lk_parameters()
        if max_level is not None:
            parameters["maxLevel"] = int(max_level)
        start = points.astype(np.float32).reshape(-1, 1, 2)
        if initial is not None:
            guess = initial.astype(np.float32).reshape(-1, 1, 2)
            parameters["flags"] = cv2.OPTFLOW_USE_INITIAL_FLOW
        else:
            guess = None
        result, status, error = cv2.calcOpticalFlowPyrLK(
            image_from, image_to, start, guess, **parameters)
        return (result.reshape(-1, 2).astype(np.float64),
                status.reshape(-1).astype(bool),
                error.reshape(-1).astype(np.float64))

    def _consistent_step(self, image_from, image_to, points, motion=None,
                         max_level=None):
        """LK one step with the forward-backward check: (points, ok).

        `motion` (N x 2, or None) is the expected displacement: the
        forward pass starts at points + motion, and the backward pass at
        its result - motion, the same prediction run backwards. (Starting
        the backward pass at the original points would let a spurious
        forward match pass the check by converging back to where it began.)
        A step also fails when the matched windows differ by more than
        `max_patch_error` grey levels on average: a consistent match of
        unrelated texture.
        """
        config = self.config
        forward_guess = None if motion is None else points + motion
        forward, ok_forward, patch_error = self._lk(
            image_from, image_to, points, initial=forward_guess,
            max_level=max_level)
        backward_guess = None if motion is None else forward - motion
        backward, ok_backward, _ = self._lk(
            image_to, image_from, forward, initial=backward_guess,
            max_level=max_level)
        error = np.linalg.norm(backward - points, axis=1)
        height, width = image_to.shape
        ok = (ok_forward & ok_backward
              & (error <= config.forward_backward_threshold_px)
              & _inside_image(forward, width, height))
        if config.max_patch_error > 0.0:
            ok &= patch_error <= config.max_patch_error
        return forward, ok

    def _step(self, image_from, image_to, points, velocities):
        """One frame-to-frame step of live points: (points, ok).

        With `predict_motion`, LK first starts at the constant-velocity
        prediction and searches only `predicted_max_pyramid_level` levels
        (the residual motion is small, and the coarse levels of a small
        object are mostly background, which drags it to a stop); the
        points that fail are retried without a guess on the full pyramid.
        """
        config = self.config
        if not config.predict_motion:
            return self._consistent_step(image_from, image_to, points)
        moved, ok = self._consistent_step(
            image_from, image_to, points, velocities,
            max_level=min(config.predicted_max_pyramid_level,
                          config.max_pyramid_level))
        if np.any(~ok):
            again, ok_again = self._consistent_step(image_from, image_to,
                                                    points[~ok])
            moved[~ok] = again
            ok[~ok] = ok_again
        return moved, ok

    def track_points(self, frames, query_points_px: np.ndarray,
                     query_frame_indices: np.ndarray | int = 0
                     ) -> TrackResult:
        video = as_video(frames)
        num_frames, height, width = video.frames.shape[:3]
        queries = np.asarray(query_points_px, dtype=np.float64)
        if queries.ndim != 2 or queries.shape[1] != 2:
            raise ValueError(f"query_points_px must be N x 2 (u, v), got "
                             f"shape {queries.shape}")
        if not np.all(np.isfinite(queries)):
            raise ValueError("query_points_px has non-finite values")
        num_points = queries.shape[0]
        query_frames = np.asarray(query_frame_indices)
        if query_frames.ndim == 0:
            query_frames = np.full(num_points, int(query_frames))
        if query_frames.shape != (num_points,) or not np.issubdtype(
                query_frames.dtype, np.integer):
            raise ValueError(
                f"query_frame_indices must be one integer or {num_points} "
                f"integers, got {np.asarray(query_frame_indices)!r}")
        query_frames = query_frames.astype(np.int64)
        if num_points and (query_frames.min() < 0
                           or query_frames.max() >= num_frames):
            raise ValueError(
                f"query_frame_indices must lie in [0, {num_frames}), got "
                f"{query_frames.min()}..{query_frames.max()}")

        tracks = np.full((num_frames, num_points, 2), np.nan)
        visibility = np.zeros((num_frames, num_points), dtype=bool)
        grays = [to_grayscale(frame) for frame in video.frames]
        for query_frame in np.unique(query_frames):
            chosen = np.flatnonzero(query_frames == query_frame)
            self._track_from(grays, int(query_frame), queries[chosen],
                             chosen, tracks, visibility)
        return TrackResult(
            tracks_px=tracks.astype(np.float32), visibility=visibility,
            query_points_px=queries, query_frame_indices=query_frames,
            metadata={"backend": BACKEND_NAME,
                      "reacquire_lost_points":
                          self.config.reacquire_lost_points})

    def _track_from(self, grays, query_frame, queries, columns, tracks,
                    visibility):
        """Tracks one query frame's points forwards and backwards."""
        height, width = grays[0].shape
        inside = _inside_image(queries, width, height)
        tracks[query_frame, columns[inside]] = queries[inside]
        visibility[query_frame, columns[inside]] = True
        num_frames = len(grays)
        for direction in (+1, -1):
            positions = np.where(inside[:, None], queries, np.nan)
            velocities = np.zeros_like(positions)
            alive = inside.copy()
            frame = query_frame
            while 0 <= frame + direction < num_frames:
                following = frame + direction
                stepped = np.full_like(positions, np.nan)
                if np.any(alive):
                    moved, ok = self._step(grays[frame], grays[following],
                                           positions[alive],
                                           velocities[alive])
                    indices = np.flatnonzero(alive)
                    alive[indices[~ok]] = False
                    stepped[indices[ok]] = moved[ok]
                    velocities = np.where(alive[:, None],
                                          stepped - positions, 0.0)
                seen = alive.copy()
                if self.config.reacquire_lost_points:
                    stepped, seen = self._reacquire(
                        grays[query_frame], grays[following], queries,
                        stepped, alive)
                    alive = seen.copy()
                positions = stepped
                tracks[following, columns] = positions
                visibility[following, columns] = seen
                frame = following

    def _reacquire(self, query_gray, gray, queries, positions, alive):
        """Predicts lost points from their neighbours; LK confirms them.

        Returns (positions, seen): predictions fill the lost points'
        positions (best guesses, not seen); a point whose LK refinement
        from the query frame agrees with its prediction is seen again.
        """
        positions = positions.copy()
        seen = alive.copy()
        lost = np.flatnonzero(~alive)
        survivors = np.flatnonzero(alive)
        if lost.size == 0 or survivors.size < 3:
            return positions, seen
        config = self.config
        tree = cKDTree(queries[survivors])
        count = min(config.reacquire_neighbours, survivors.size)
        _, neighbours = tree.query(queries[lost], k=count)
        neighbours = np.asarray(neighbours).reshape(lost.size, count)
        predicted = np.full((lost.size, 2), np.nan)
        for row, point in enumerate(lost):
            chosen = survivors[neighbours[row]]
            similarity, _ = cv2.estimateAffinePartial2D(
                queries[chosen].astype(np.float32),
                positions[chosen].astype(np.float32),
                method=cv2.RANSAC, ransacReprojThreshold=2.0)
            if similarity is not None:
                predicted[row] = similarity[:, :2] @ queries[point] + (
                    similarity[:, 2])
        has_prediction = np.all(np.isfinite(predicted), axis=1)
        positions[lost[has_prediction]] = predicted[has_prediction]
        height, width = gray.shape
        candidates = has_prediction & _inside_image(predicted, width, height)
        if np.any(candidates):
            points = lost[candidates]
            refined, ok, patch_error = self._lk(
                query_gray, gray, queries[points],
                initial=predicted[candidates])
            # The backward pass runs the same prediction backwards (see
            # _consistent_step).
            motion = predicted[candidates] - queries[points]
            back, ok_back, _ = self._lk(gray, query_gray, refined,
                                        initial=refined - motion)
            agree = (
                ok & ok_back
                & (np.linalg.norm(refined - predicted[candidates], axis=1)
                   <= config.reacquire_radius_px)
                & (np.linalg.norm(back - queries[points], axis=1)
                   <= config.forward_backward_threshold_px)
                & ((config.max_patch_error <= 0.0)
                   | (patch_error <= config.max_patch_error))
                & _inside_image(refined, width, height))
            positions[points[agree]] = refined[agree]
            seen[points[agree]] = True
        return positions, seen


def visible_only_in_masks(tracks: TrackResult, masks: np.ndarray,
                          tolerance_px: int = 2) -> TrackResult:
    """The tracks, visible only where they fall on the masks (T x H x W
    bool, each dilated by `tolerance_px`); positions are kept."""
    masks = np.asarray(masks, dtype=bool)
    num_frames = tracks.tracks_px.shape[0]
    if masks.ndim != 3 or masks.shape[0] != num_frames:
        raise ValueError(f"masks must be {num_frames} x H x W, got shape "
                         f"{masks.shape}")
    if tolerance_px > 0:
        size = 2 * tolerance_px + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        masks = np.stack([cv2.dilate(mask.astype(np.uint8), kernel).astype(
            bool) for mask in masks])
    height, width = masks.shape[1:]
    visibility = tracks.visibility.copy()
    for frame in range(num_frames):
        pixels = tracks.tracks_px[frame]
        seen = np.flatnonzero(visibility[frame])
        columns = np.clip(np.round(pixels[seen, 0]).astype(int), 0,
                          width - 1)
        rows = np.clip(np.round(pixels[seen, 1]).astype(int), 0, height - 1)
        visibility[frame, seen] = masks[frame, rows, columns]
    return dc.replace(tracks, visibility=visibility)


def lift_tracks_to_3d(tracks: TrackResult, metric_depth: np.ndarray,
                      depth_intrinsics: CameraIntrinsics,
                      image_size: tuple) -> Track3DResult:
    """2D tracks lifted to camera-frame points with per-frame metric depth.

    `metric_depth` is T x h x w (metres, NaN holes) on the grid that
    `depth_intrinsics` describe; the tracks are pixels of images of
    `image_size` = (W, H), rescaled to the depth grid (pixel centres map to
    pixel centres) before the bilinear sampling. A point is visible where
    it was tracked visibly and has valid depth; points without depth are
    NaN (an occluded point keeps its lifted best guess).
    """
    depth = np.asarray(metric_depth)
    num_frames, num_points = tracks.tracks_px.shape[:2]
    if depth.ndim != 3 or depth.shape[0] != num_frames:
        raise ValueError(f"metric_depth must be {num_frames} x h x w, got "
                         f"shape {depth.shape}")
    width, height = image_size
    scale_u = depth_intrinsics.width / float(width)
    scale_v = depth_intrinsics.height / float(height)
    points_C = np.full((num_frames, num_points, 3), np.nan)
    for frame in range(num_frames):
        pixels = tracks.tracks_px[frame].astype(np.float64)
        pixels_depth = np.stack([(pixels[:, 0] + 0.5) * scale_u - 0.5,
                                 (pixels[:, 1] + 0.5) * scale_v - 0.5],
                                axis=1)
        points_C[frame] = lift_pixels_from_depth_image(
            pixels_depth, depth[frame], depth_intrinsics)
    has_depth = np.all(np.isfinite(points_C), axis=2)
    return Track3DResult(
        points_C=points_C.astype(np.float32),
        visibility=tracks.visibility & has_depth,
        query_frame_indices=tracks.query_frame_indices,
        metadata=dict(tracks.metadata))


@dc.dataclass
class EmbeddedPointTracker3DConfig:
    """How the embedded 3D tracker picks, tracks and lifts points."""

    # Query points sampled on the object's mask in the query frame.
    num_query_points: int = 256
    query_min_distance_px: float = 4.0
    # The mask is eroded by this much before picking query points, pixels.
    query_mask_erosion_px: int = 4
    query_quality_level: float = 0.01
    # A tracked point is visible only where it lies on the object's mask
    # (dilated by mask_tolerance_px): this hides points covered by the
    # hand and catches LK drifting onto the background, which the
    # forward-backward check cannot see (a static match is consistent).
    require_in_mask: bool = True
    mask_tolerance_px: int = 2
    # The 2D tracker.
    lucas_kanade: LucasKanadeConfig = dc.field(
        default_factory=LucasKanadeConfig)
    # The segmenter that finds the object for the query points.
    segmenter: EmbeddedSegmenterConfig = dc.field(
        default_factory=EmbeddedSegmenterConfig)
    # The relative depth used when the caller gives no depth.
    depth: EmbeddedDepthConfig = dc.field(default_factory=EmbeddedDepthConfig)
    # The frame-0 affine calibration of relative depth against the
    # conditioning observation's sensor depth (grounding/depth.py; the
    # object-flow service's defaults, interop 3.2).
    calibration_inlier_threshold_m: float = 0.15
    calibration_valid_depth_min_m: float = 0.6
    calibration_valid_depth_max_m: float = 6.0
    calibration_min_valid_pixels: int = 500
    calibration_seed: int = 0

    def validate(self) -> None:
        """Raises ValueError naming a bad field."""
        if self.num_query_points < 1:
            raise ValueError(f"EmbeddedPointTracker3DConfig.num_query_points"
                             f" must be >= 1, got {self.num_query_points}")
        self.lucas_kanade.validate()
        self.segmenter.validate()
        self.depth.validate()


def _resize_nearest(image: np.ndarray, width: int, height: int):
    if image.shape == (height, width):
        return image
    return cv2.resize(image, (width, height),
                      interpolation=cv2.INTER_NEAREST)


class EmbeddedPointTracker3D:
    """PointTracker3D: segment, pick corners, LK in 2D, lift with depth.

    `track_points_3d(frames, object_prompt=, conditioning_observation=,
    depth=None, query_points_px=None, query_frame_index=0)`:
    - the object's query points are Shi-Tomasi corners of its mask in the
      query frame (EmbeddedSegmenter), unless `query_points_px` are given;
    - 2D tracks come from EmbeddedPointTracker, visible only on the
      object's mask (`require_in_mask`);
    - `depth` None estimates relative depth with EmbeddedDepthEstimator
      (which needs the twin's hidden DEPTH channel, so `frames` must then be
      the twin's GeneratedVideo); relative depth is calibrated on frame 0
      against `conditioning_observation.depth` (the sensor depth resized by
      nearest neighbour to the depth grid, as the object-flow service does)
      by calibrate_depth_affine; metric depth is used as given;
    - the depth grid's intrinsics are `depth.intrinsics`, else those of the
      conditioning observation scaled to the depth grid.
    metadata holds the calibration ("depth_calibration", None for metric
    input), the query pixels ("query_points_px"), the 2D tracks
    ("tracks_2d", a TrackResult), the query frame and the prompt.
    Track3DResult.to_object_flow() gives the grounding's ObjectFlow.
    """

    def __init__(self, config: EmbeddedPointTracker3DConfig | None = None):
        self.config = config or EmbeddedPointTracker3DConfig()
        self.config.validate()
        self.tracker = EmbeddedPointTracker(self.config.lucas_kanade)
        self.segmenter = EmbeddedSegmenter(self.config.segmenter)
        self.depth_estimator = EmbeddedDepthEstimator(self.config.depth)

    def track_points_3d(self, frames, *, object_prompt: str,
                        conditioning_observation: Observation,
                        depth: DepthResult | None = None,
                        query_points_px: np.ndarray | None = None,
                        query_frame_index: int = 0) -> Track3DResult:
        video = as_video(frames)
        num_frames, height, width = video.frames.shape[:3]
        if not isinstance(conditioning_observation, Observation):
            raise ValueError(
                f"conditioning_observation must be the Observation the "
                f"video was conditioned on (its depth calibrates the "
                f"video's depth, its intrinsics lift the tracks), got "
                f"{type(conditioning_observation).__name__}")
        if not 0 <= int(query_frame_index) < num_frames:
            raise ValueError(f"query_frame_index must lie in [0, "
                             f"{num_frames}), got {query_frame_index}")
        query_frame = int(query_frame_index)
        metadata = {"backend": BACKEND_NAME_3D, "prompt": object_prompt,
                    "query_frame_index": query_frame}
        config = self.config
        masks = None
        if query_points_px is None:
            masks = self.segmenter.segment(
                video, object_prompt,
                conditioning_observation=conditioning_observation).masks
            queries = select_query_points(
                video.frames[query_frame], masks[query_frame],
                config.num_query_points, config.query_min_distance_px,
                config.query_mask_erosion_px,
                quality_level=config.query_quality_level)
        else:
            queries = np.asarray(query_points_px, dtype=np.float64)
            if config.require_in_mask:
                try:
                    masks = self.segmenter.segment(
                        video, object_prompt,
                        conditioning_observation=(
                            conditioning_observation)).masks
                except ValueError as error:
                    # Explicit queries need no mask; without one the
                    # in-mask check is skipped, and the metadata says why.
                    metadata["mask_check_skipped"] = str(error)
        if queries.shape[0] == 0:
            metadata["reason"] = (
                f"no query points on '{object_prompt}' in frame "
                f"{query_frame} (empty or untextured mask)")
            return Track3DResult(
                points_C=np.zeros((num_frames, 0, 3), np.float32),
                visibility=np.zeros((num_frames, 0), bool),
                query_frame_indices=np.zeros(0, np.int64),
                metadata=metadata)
        tracks = self.tracker.track_points(video, queries, query_frame)
        if config.require_in_mask and masks is not None:
            tracks = visible_only_in_masks(tracks, masks,
                                           config.mask_tolerance_px)
        metric_depth, depth_intrinsics, calibration = self._metric_depth(
            video, conditioning_observation, depth)
        if metric_depth.shape[0] != num_frames:
            raise ValueError(f"depth has {metric_depth.shape[0]} frames but "
                             f"the video has {num_frames}")
        result = lift_tracks_to_3d(tracks, metric_depth, depth_intrinsics,
                                   (width, height))
        metadata["depth_calibration"] = calibration
        metadata["num_query_points"] = int(queries.shape[0])
        metadata["query_points_px"] = queries
        metadata["tracks_2d"] = tracks
        return Track3DResult(points_C=result.points_C,
                             visibility=result.visibility,
                             query_frame_indices=result.query_frame_indices,
                             metadata=metadata)

    def _metric_depth(self, video, observation: Observation,
                      depth: DepthResult | None):
        """(metric depth T x h x w, its intrinsics, calibration or None)."""
        if depth is None:
            depth = self.depth_estimator.estimate_depth(
                video, conditioning_observation=observation)
        if not isinstance(depth, DepthResult):
            raise ValueError(f"depth must be a DepthResult or None, got "
                             f"{type(depth).__name__}")
        depth_height, depth_width = depth.depth.shape[1:]
        intrinsics = depth.intrinsics
        if intrinsics is None:
            intrinsics = video.hidden.get(hidden.INTRINSICS)
        if intrinsics is None or (intrinsics.width, intrinsics.height) != (
                depth_width, depth_height):
            intrinsics = observation.intrinsics.scaled_to(depth_width,
                                                          depth_height)
        if depth.is_metric:
            return depth.depth, intrinsics, None
        config = self.config
        sensor = _resize_nearest(observation.depth, depth_width,
                                 depth_height)
        calibration = calibrate_depth_affine(
            depth.depth[0], sensor,
            min_valid_pixels=config.calibration_min_valid_pixels,
            valid_depth_min=config.calibration_valid_depth_min_m,
            valid_depth_max=config.calibration_valid_depth_max_m,
            inlier_threshold=config.calibration_inlier_threshold_m,
            rng=config.calibration_seed)
        metric = calibration.apply(depth.depth).astype(np.float32)
        return metric, intrinsics, calibration
