"""The model roles of the method, one typing.Protocol each.

These are the seams where foundation models plug in (shared/DESIGN.md
section 4). The stage systems hold a backend only through one of these
protocols, so an embedded (CPU, no weights) implementation and a remote one
(NovaPlan's GPU services, see `novaplan_drake.backends.remote`) are
interchangeable by scenario configuration. The vision-language model's
protocol lives with its implementations in `novaplan_drake.backends.vlm`.

Every protocol is `runtime_checkable`, so `isinstance(backend, Segmenter)`
checks that the methods exist (not their signatures; the tests do that).

Conventions shared by all roles:
- `frames` is a video, T x H x W x 3 uint8 RGB (GeneratedVideo.frames).
- Pixels are (u, v) = (column, row), integer values at pixel centres; the
  camera frame C is OpenCV's (x right, y down, z forward), in metres
  (novaplan-interop.md section 2.2).
- A backend that needs the real RGB-D frame a video was conditioned on (for
  metric calibration or intrinsics) takes it as `conditioning_observation`
  and raises ValueError naming that argument when it is missing.
- Failures of the model or its service raise a `BackendError` subclass that
  names the service, the endpoint and the reason; bad arguments raise
  ValueError. A result that is merely poor (few visible points, no hand
  found) is returned, never raised: judging it is the grounding's job.

The result dataclasses validate their shapes in `__post_init__`, so a
malformed reply fails where it is made, with the field named.
"""

import dataclasses as dc
import typing

import numpy as np
from pydrake.math import RigidTransform

from novaplan_drake.types import (
    Action,
    CameraIntrinsics,
    GeneratedVideo,
    HandTrack,
    ObjectFlow,
    Observation,
)


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


# ---------------------------------------------------------------------------
# Errors


class BackendError(RuntimeError):
    """A model backend failed; says which service, which call and why.

    `service` is a short name ("video service", "object-flow service"),
    `endpoint` the call ("POST /submit", "GET /status/<id>"), `reason` what
    went wrong; `status` is the HTTP status when there was one and `job_id`
    the service's job when the call belonged to one. The message carries all
    of them so that a log line alone is enough to find the fault.
    """

    def __init__(self, service: str, endpoint: str, reason: str, *,
                 status: int | None = None, job_id: str | None = None):
        self.service = service
        self.endpoint = endpoint
        self.reason = reason
        self.status = status
        self.job_id = job_id
        details = []
        if status is not None:
            details.append(f"HTTP {status}")
        if job_id is not None:
            details.append(f"job {job_id}")
        suffix = f" ({', '.join(details)})" if details else ""
        super().__init__(f"{service} {endpoint}: {reason}{suffix}")


class BackendTimeoutError(BackendError):
    """The backend did not answer (or finish a job) within the time allowed."""


class BackendUnavailableError(BackendError):
    """The backend could not be reached, or said it cannot serve (503)."""


class BackendResponseError(BackendError):
    """The backend answered, but with an error status or an unusable reply
    (malformed JSON, a missing or mistyped field, undecodable data)."""


class BackendJobFailedError(BackendResponseError):
    """A job the backend accepted ended in its `failed` state; `reason`
    holds the service's own error text."""


# ---------------------------------------------------------------------------
# Result types


@dc.dataclass(frozen=True)
class DepthResult:
    """Depth per frame of a video, relative or metric.

    `is_metric` says which: True means metres along the camera z axis
    (already calibrated against the sensor, as the object-flow service
    does); False means an affine-ambiguous relative depth that the grounding
    must calibrate on frame 0 (D = s * D_gen + b, DESIGN.md section 6).
    Holes are NaN, as in Observation.depth. `intrinsics` describe the depth
    images' own pixel grid when the backend knows it (it may differ from
    the video's, e.g. the object-flow service works at the tracker's
    inference resolution); None means the video's grid.
    """

    depth: np.ndarray  # T x h x w float32
    is_metric: bool
    intrinsics: CameraIntrinsics | None = None
    metadata: dict = dc.field(default_factory=dict)

    def __post_init__(self):
        _require(self.depth.ndim == 3 and self.depth.dtype == np.float32,
                 f"DepthResult.depth must be T x h x w float32, got shape "
                 f"{self.depth.shape} dtype {self.depth.dtype}")
        if self.intrinsics is not None:
            height, width = self.depth.shape[1:]
            _require((self.intrinsics.width, self.intrinsics.height)
                     == (width, height),
                     f"DepthResult.intrinsics are for "
                     f"{self.intrinsics.width}x{self.intrinsics.height} but "
                     f"the depth images are {width}x{height}")

    @property
    def num_frames(self) -> int:
        return int(self.depth.shape[0])


@dc.dataclass(frozen=True)
class SegmentationResult:
    """A boolean mask of the prompted object in every frame."""

    masks: np.ndarray  # T x H x W bool
    prompt: str
    metadata: dict = dc.field(default_factory=dict)

    def __post_init__(self):
        _require(self.masks.ndim == 3 and self.masks.dtype == np.bool_,
                 f"SegmentationResult.masks must be T x H x W bool, got "
                 f"shape {self.masks.shape} dtype {self.masks.dtype}")

    @property
    def num_frames(self) -> int:
        return int(self.masks.shape[0])


@dc.dataclass(frozen=True)
class TrackResult:
    """2D point tracks: where each query point is in every frame.

    Point n was queried at pixel `query_points_px[n]` in frame
    `query_frame_indices[n]`; `tracks_px[t, n]` is its (u, v) in frame t and
    `visibility[t, n]` whether it is visible there (an occluded point keeps
    the tracker's best guess, a lost one is NaN).
    """

    tracks_px: np.ndarray  # T x N x 2 float32 (u, v)
    visibility: np.ndarray  # T x N bool
    query_points_px: np.ndarray  # N x 2 float (u, v)
    query_frame_indices: np.ndarray  # N int
    metadata: dict = dc.field(default_factory=dict)

    def __post_init__(self):
        _require(self.tracks_px.ndim == 3 and self.tracks_px.shape[2] == 2,
                 f"TrackResult.tracks_px must be T x N x 2, got "
                 f"{self.tracks_px.shape}")
        num_points = self.tracks_px.shape[1]
        _require(self.visibility.shape == self.tracks_px.shape[:2]
                 and self.visibility.dtype == np.bool_,
                 f"TrackResult.visibility must be bool "
                 f"{self.tracks_px.shape[:2]}, got shape "
                 f"{self.visibility.shape} dtype {self.visibility.dtype}")
        _require(self.query_points_px.shape == (num_points, 2),
                 f"TrackResult.query_points_px must be {num_points} x 2, "
                 f"got {self.query_points_px.shape}")
        _require(self.query_frame_indices.shape == (num_points,)
                 and np.issubdtype(self.query_frame_indices.dtype,
                                   np.integer),
                 f"TrackResult.query_frame_indices must be {num_points} "
                 f"integers, got shape {self.query_frame_indices.shape} "
                 f"dtype {self.query_frame_indices.dtype}")


@dc.dataclass(frozen=True)
class Track3DResult:
    """3D point tracks in the camera frame C of the video, in metres.

    `points_C[t, n]` is point n at frame t; `visibility[t, n]` whether it is
    visible there. `query_frame_indices[n]` is the frame point n was picked
    in. `metadata` keeps what the backend reports beside the tracks (e.g.
    the object-flow service's `object_flow_evaluation` and job ids).
    """

    points_C: np.ndarray  # T x N x 3 float32 metres
    visibility: np.ndarray  # T x N bool
    query_frame_indices: np.ndarray  # N int
    metadata: dict = dc.field(default_factory=dict)

    def __post_init__(self):
        _require(self.points_C.ndim == 3 and self.points_C.shape[2] == 3,
                 f"Track3DResult.points_C must be T x N x 3, got "
                 f"{self.points_C.shape}")
        _require(self.visibility.shape == self.points_C.shape[:2]
                 and self.visibility.dtype == np.bool_,
                 f"Track3DResult.visibility must be bool "
                 f"{self.points_C.shape[:2]}, got shape "
                 f"{self.visibility.shape} dtype {self.visibility.dtype}")
        num_points = self.points_C.shape[1]
        _require(self.query_frame_indices.shape == (num_points,)
                 and np.issubdtype(self.query_frame_indices.dtype,
                                   np.integer),
                 f"Track3DResult.query_frame_indices must be {num_points} "
                 f"integers, got shape {self.query_frame_indices.shape} "
                 f"dtype {self.query_frame_indices.dtype}")

    def to_object_flow(self) -> ObjectFlow:
        """The tracks as the grounding's ObjectFlow (visibility as 0/1)."""
        return ObjectFlow(points_C=self.points_C,
                          visibility=self.visibility.astype(np.float32))


@dc.dataclass(frozen=True)
class GraspCandidate:
    """One scored grasp: the gripper frame G in the object frame O.

    G is the project's gripper frame (defined with the gripper model);
    `opening` is the distance between the pads the grasp needs, in metres,
    when the proposer knows it. Higher `score` is better; its scale is the
    proposer's (documented by each implementation).
    """

    X_OG: RigidTransform
    score: float
    opening: float | None = None
    metadata: dict = dc.field(default_factory=dict)

    def __post_init__(self):
        _require(isinstance(self.X_OG, RigidTransform),
                 f"GraspCandidate.X_OG must be a RigidTransform, got "
                 f"{type(self.X_OG).__name__}")
        _require(bool(np.isfinite(self.score)),
                 f"GraspCandidate.score must be finite, got {self.score}")
        if self.opening is not None:
            _require(self.opening >= 0.0,
                     f"GraspCandidate.opening must be >= 0 m, got "
                     f"{self.opening}")


# ---------------------------------------------------------------------------
# Protocols


@typing.runtime_checkable
class VideoGenerator(typing.Protocol):
    """Imagines rollouts of an action from a start frame (image-to-video),
    or towards a given last frame (first-last-frame-to-video, used by
    recovery)."""

    def generate(self, first_frame: Observation | np.ndarray,
                 action: Action, *, prompt: str = "",
                 num_rollouts: int = 1, seed: int = 0,
                 last_frame: np.ndarray | None = None
                 ) -> list[GeneratedVideo]:
        """Generates up to `num_rollouts` videos of `action`.

        `first_frame` is the latest real observation (or its H x W x 3 uint8
        RGB image); `prompt` is the text the model sees (empty means
        `action.text`); `last_frame`, when given, is the frame the rollouts
        must end at. The same arguments and seed give the same videos when
        the model is deterministic; rollout i's own seed is recorded in
        `GeneratedVideo.seed`. A partial batch (some rollouts failed) is
        returned with the failures in each video's metadata; a batch with no
        video raises BackendError.
        """
        ...


@typing.runtime_checkable
class DepthEstimator(typing.Protocol):
    """Depth for every frame of a video."""

    def estimate_depth(self, frames: np.ndarray, *,
                       conditioning_observation: Observation | None = None
                       ) -> DepthResult:
        """Estimates depth per frame; `DepthResult.is_metric` says whether
        it is already in metres (calibrated against the conditioning
        observation's sensor depth) or relative."""
        ...


@typing.runtime_checkable
class Segmenter(typing.Protocol):
    """Text-prompted video segmentation."""

    def segment(self, frames: np.ndarray, prompt: str, *,
                conditioning_observation: Observation | None = None
                ) -> SegmentationResult:
        """A mask of the object `prompt` names, in every frame."""
        ...


@typing.runtime_checkable
class PointTracker(typing.Protocol):
    """2D point tracking through a video."""

    def track_points(self, frames: np.ndarray, query_points_px: np.ndarray,
                     query_frame_indices: np.ndarray | int = 0
                     ) -> TrackResult:
        """Tracks N query pixels (N x 2, (u, v)), each picked in its query
        frame (one index per point, or one for all)."""
        ...


@typing.runtime_checkable
class PointTracker3D(typing.Protocol):
    """3D tracking of points on a prompted object, in the camera frame."""

    def track_points_3d(self, frames: np.ndarray, *, object_prompt: str,
                        conditioning_observation: Observation,
                        depth: DepthResult | None = None,
                        query_points_px: np.ndarray | None = None,
                        query_frame_index: int = 0) -> Track3DResult:
        """Tracks points on the object `object_prompt` names.

        `depth` is metric depth for the frames when the caller already has
        it (None lets the backend estimate it); `query_points_px` (N x 2)
        are explicit query pixels in frame `query_frame_index`, or None to
        let the backend sample them on the object's mask. A backend that
        cannot honour explicit queries raises ValueError naming them.
        """
        ...


@typing.runtime_checkable
class HandPoseEstimator(typing.Protocol):
    """Per-frame 3D hand keypoints of the (one) acting hand."""

    def estimate_hand_track(self, frames: np.ndarray, *,
                            intrinsics: CameraIntrinsics | None = None
                            ) -> HandTrack:
        """The hand's 21 keypoints in every frame (types.HAND_KEYPOINT_NAMES
        order); frames without a detected hand have valid False and NaN
        keypoints. `intrinsics` are the camera's in the frames' pixel grid
        (None lets the backend assume a camera)."""
        ...


@typing.runtime_checkable
class GraspProposer(typing.Protocol):
    """Grasps on an object from its point cloud."""

    def propose_grasps(self, object_points_F: np.ndarray,
                       scene_points_F: np.ndarray | None = None, *,
                       X_FO: RigidTransform | None = None,
                       max_grasps: int = 10) -> list[GraspCandidate]:
        """Up to `max_grasps` grasps, best first.

        The clouds (N x 3 and M x 3, metres) are in one frame F (camera or
        world); the scene cloud lets the proposer reject grasps that collide
        with the rest of the scene. `X_FO` is the object frame O in F (None
        means O = F); the grasps are returned as X_OG.
        """
        ...
