"""A client of NovaPlan's hand-flow service (HaMeR, port 8080, /predict).

Speaks the contract of `remote_hand_flow/hand_flow_server.py` as
novaplan-interop.md section 5 describes it:

- `GET /health` -> `{ok: true, service: "novaplan-hand-flow", ...}`
  (checked once before the first prediction, when configured).
- `POST /predict`, synchronous (NovaPlan's client waits up to 3600 s).
  The video travels as base64 `np.save` bytes of a T x H x W x 3 uint8
  array in the field `rgb_videob64`, whose frames are BGR despite the name
  (section 10 item 3): this client converts from the project's RGB.
  `camera_intrinsics` is [fx, fy, cx, cy] in the sent frames' pixel grid;
  without it the service assumes a focal length of 0.8 max(W, H) and a
  centred principal point. `return_mesh_arrays` is always sent true: false
  makes the service reply with no meshes at all.
- The reply's `real_meshes` hold one record per detected hand per frame:
  `frame_idx` (index into the sent array; multiples of `stride`),
  `hand_id`, `is_right`, `vertices` (MANO, camera frame, HaMeR's scale,
  not metric-calibrated), `faces`, `semantic_xyz` with `keypoints_3d`
  (21 x 3), `K_REAL`, and PnP diagnostics (section 5.3).

The 21 keypoints come in the OpenPose/MANO order: the wrist, then MCP,
PIP, DIP and tip of thumb, index, middle, ring and pinky. That is the
order of types.HAND_KEYPOINT_NAMES, whose little finger HaMeR calls
"pinky"; the mapping below is built by name, so a change on either side
shows up in the tests instead of silently swapping fingers.

The HandTrack keeps one hand: by default the handedness with more records
(a tie goes to the right hand), and per frame its lowest `hand_id`, as
NovaPlan assembles its hand track (section 2.3). A reply without any hand
is a track with no valid frame, not an error: rejecting it is the
grounding's decision.
"""

# N.B. Mutable dataclass defaults are fine here: yaml_load_typed deep-copies.
# ruff: noqa: RUF009

import dataclasses as dc
import time

import numpy as np

from novaplan_drake.backends.protocols import BackendResponseError
from novaplan_drake.backends.remote import media
from novaplan_drake.backends.remote.http import HttpConfig, ServiceHttpClient
from novaplan_drake.types import (
    HAND_JOINTS,
    HAND_KEYPOINT_NAMES,
    CameraIntrinsics,
    HandTrack,
)

SERVICE_NAME = "hand-flow service"

# HaMeR's finger names, thumb to little finger, and its keypoint order.
HAMER_FINGERS = ("thumb", "index", "middle", "ring", "pinky")
HAMER_KEYPOINT_NAMES = ("wrist",) + tuple(
    f"{finger}_{joint}" for finger in HAMER_FINGERS for joint in HAND_JOINTS)

# The project's name of each HaMeR finger.
_PROJECT_FINGER = {"thumb": "thumb", "index": "index", "middle": "middle",
                   "ring": "ring", "pinky": "little"}


def _project_keypoint_name(hamer_name: str) -> str:
    if hamer_name == "wrist":
        return hamer_name
    finger, joint = hamer_name.split("_")
    return f"{_PROJECT_FINGER[finger]}_{joint}"


# HAMER_TO_PROJECT_ORDER[k] is the HaMeR index of the project's keypoint k,
# so keypoints_project = keypoints_hamer[HAMER_TO_PROJECT_ORDER].
HAMER_TO_PROJECT_ORDER = np.array([
    [_project_keypoint_name(name) for name in HAMER_KEYPOINT_NAMES].index(
        project_name)
    for project_name in HAND_KEYPOINT_NAMES])


@dc.dataclass
class HandFlowServiceConfig:
    """How to reach and drive the hand-flow service (interop section 5)."""

    # The service's root URL; NovaPlan's NOVAPLAN_HAND_FLOW_SERVER_URL is
    # this plus `predict_path`.
    base_url: str = "http://127.0.0.1:8080"
    predict_path: str = "/predict"
    # The health check before the first prediction ("" = none).
    health_path: str = "/health"
    # Timeouts and retries; /predict is synchronous and slow, 3600 s as
    # NovaPlan's client.
    http: HttpConfig = dc.field(
        default_factory=lambda: HttpConfig(request_timeout_s=3600.0))
    # HaMeR's batch size, crop rescale factor and frame stride (every
    # stride-th frame is processed; the others are invalid in the track).
    batch_size: int = 8
    rescale_factor: float = 2.0
    stride: int = 1
    # At most this many (strided) frames are processed; -1 = all.
    max_frames: int = -1
    # The person detector; the service refuses (409) one other than the
    # one it has loaded, and HAMER_BODY_DETECTOR on its side overrides it.
    body_detector: str = "vitdet"
    # None leaves the service's default (30); what it uses fps for is not
    # documented [unread].
    fps: float | None = None
    # Which hand the track follows: "auto" (the handedness with more
    # records, ties to the right, as NovaPlan), "right" or "left".
    handedness: str = "auto"

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field. yaml_load_typed sets
        fields after construction, so the clients call this again."""
        if self.handedness not in ("auto", "right", "left"):
            raise ValueError(f"HandFlowServiceConfig.handedness must be "
                             f"'auto', 'right' or 'left', got "
                             f"{self.handedness!r}")
        if self.body_detector not in ("vitdet", "regnety"):
            raise ValueError(f"HandFlowServiceConfig.body_detector must be "
                             f"'vitdet' or 'regnety', got "
                             f"{self.body_detector!r}")
        if self.stride < 1 or self.max_frames == 0 or self.max_frames < -1:
            raise ValueError(
                f"HandFlowServiceConfig: stride must be >= 1 and max_frames "
                f"-1 or > 0, got stride {self.stride}, max_frames "
                f"{self.max_frames}")


@dc.dataclass(frozen=True)
class HandMeshRecord:
    """One detected hand in one frame, as the service returned it."""

    frame_index: int
    hand_id: int
    is_right: bool
    keypoints_C: np.ndarray  # 21 x 3, types.HAND_KEYPOINT_NAMES order
    vertices_C: np.ndarray | None  # V x 3 MANO vertices, camera frame
    faces: np.ndarray | None  # F x 3 int
    K: np.ndarray | None  # 3 x 3, the intrinsics the service used
    pnp_ok: bool | None
    pnp_reprojection_error_px: float | None


@dc.dataclass(frozen=True)
class HandFlowPrediction:
    """A /predict reply: the hand track and every mesh record behind it."""

    track: HandTrack
    is_right: bool | None  # the tracked hand; None when no hand was seen
    meshes: tuple  # HandMeshRecord, every record returned
    num_frames: int
    timing: dict | None


def _default_service_intrinsics(width: int, height: int) -> np.ndarray:
    """The camera the service assumes without intrinsics (interop 5.2)."""
    focal = 0.8 * max(width, height)
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0],
                     [0.0, 0.0, 1.0]])


def _project(points_C: np.ndarray, K: np.ndarray) -> np.ndarray:
    pixels = np.full((points_C.shape[0], 2), np.nan)
    z = points_C[:, 2]
    in_front = np.isfinite(points_C).all(axis=1) & (z > 1e-9)
    pixels[in_front, 0] = K[0, 0] * points_C[in_front, 0] / z[in_front] \
        + K[0, 2]
    pixels[in_front, 1] = K[1, 1] * points_C[in_front, 1] / z[in_front] \
        + K[1, 2]
    return pixels


class RemoteHandPoseEstimator:
    """A HandPoseEstimator served by NovaPlan's hand-flow service
    (interop section 5); see the module notes."""

    def __init__(self, config: HandFlowServiceConfig | None = None, *,
                 sleep=time.sleep):
        self.config = config or HandFlowServiceConfig()
        self.config.validate()
        self.config.http.validate()
        self._http = ServiceHttpClient(SERVICE_NAME, self.config.base_url,
                                       self.config.http, sleep=sleep)
        self._healthy = False

    def close(self) -> None:
        self._http.close()

    def health(self) -> dict:
        return self._http.get_json(self.config.health_path)

    def ensure_healthy(self) -> None:
        """Checks once that /health says ok."""
        if self._healthy or not self.config.health_path:
            return
        endpoint = f"GET {self.config.health_path}"
        ok = self._http.require_field(self.health(), "ok", endpoint, bool)
        if not ok:
            raise BackendResponseError(SERVICE_NAME, endpoint,
                                       "health reply says ok: false")
        self._healthy = True

    def build_predict_request(self, frames: np.ndarray,
                              intrinsics: CameraIntrinsics | None) -> dict:
        """The /predict body (interop 5.2)."""
        config = self.config
        frames_bgr = frames[..., ::-1]  # the service reads BGR (10 item 3)
        request = {
            "rgb_videob64": media.to_base64(media.npy_bytes(frames_bgr)),
            "batch_size": config.batch_size,
            "rescale_factor": config.rescale_factor,
            "stride": config.stride,
            "max_frames": config.max_frames,
            "persist_outputs": False,
            "return_mesh_arrays": True,
            "body_detector": config.body_detector,
        }
        if intrinsics is not None:
            request["camera_intrinsics"] = [intrinsics.fx, intrinsics.fy,
                                            intrinsics.cx, intrinsics.cy]
        if config.fps is not None:
            request["fps"] = float(config.fps)
        return request

    def predict(self, frames: np.ndarray, *,
                intrinsics: CameraIntrinsics | None = None
                ) -> HandFlowPrediction:
        """One /predict call: the hand track and all mesh records."""
        # A GeneratedVideo is accepted as its frames (the embedded
        # backends read its hidden channels; a service reads pixels).
        frames = media.video_frames(frames)
        media.require_rgb_video(frames)
        num_frames, height, width = frames.shape[:3]
        if intrinsics is not None and (intrinsics.width,
                                       intrinsics.height) != (width, height):
            # The service reads them in the sent frames' grid (5.2).
            intrinsics = intrinsics.scaled_to(width, height)
        self.ensure_healthy()
        endpoint = f"POST {self.config.predict_path}"
        reply = self._http.post_json(
            self.config.predict_path,
            self.build_predict_request(frames, intrinsics))
        ok = self._http.require_field(reply, "ok", endpoint, bool)
        if not ok:
            raise BackendResponseError(SERVICE_NAME, endpoint,
                                       "reply says ok: false")
        replied_frames = reply.get("num_frames", num_frames)
        if replied_frames != num_frames:
            raise BackendResponseError(
                SERVICE_NAME, endpoint,
                f"field 'num_frames' is {replied_frames} but {num_frames} "
                f"frames were sent")
        records = self._http.require_field(reply, "real_meshes", endpoint,
                                           list)
        meshes = tuple(self._parse_record(record, index, num_frames,
                                          endpoint)
                       for index, record in enumerate(records))
        if intrinsics is not None:
            default_K = intrinsics.matrix()
        else:
            default_K = _default_service_intrinsics(width, height)
        track, is_right = self._assemble_track(meshes, num_frames, default_K)
        return HandFlowPrediction(track=track, is_right=is_right,
                                  meshes=meshes, num_frames=num_frames,
                                  timing=reply.get("timing"))

    def estimate_hand_track(self, frames: np.ndarray, *,
                            intrinsics: CameraIntrinsics | None = None
                            ) -> HandTrack:
        """HandPoseEstimator: see the module notes."""
        # A GeneratedVideo is accepted as its frames (the embedded
        # backends read its hidden channels; a service reads pixels).
        frames = media.video_frames(frames)
        return self.predict(frames, intrinsics=intrinsics).track

    def _parse_record(self, record, index: int, num_frames: int,
                      endpoint: str) -> HandMeshRecord:
        label = f"real_meshes[{index}]"
        field = self._http.require_field
        frame_index = field(record, f"{label}.frame_idx", endpoint, int)
        if not 0 <= frame_index < num_frames:
            raise BackendResponseError(
                SERVICE_NAME, endpoint,
                f"field '{label}.frame_idx' is {frame_index}, outside the "
                f"{num_frames} frames sent")
        is_right = field(record, f"{label}.is_right", endpoint, (bool, int))
        hand_id = record.get("hand_id", 0)
        semantic = field(record, f"{label}.semantic_xyz", endpoint, dict)
        keypoints = self._keypoints(semantic, f"{label}.semantic_xyz",
                                    endpoint)

        def optional_array(name, dtype, shape_check):
            if record.get(name) is None:
                return None
            try:
                value = np.asarray(record[name], dtype=dtype)
            except (TypeError, ValueError):
                value = None
            if value is None or not shape_check(value):
                raise BackendResponseError(
                    SERVICE_NAME, endpoint,
                    f"field '{label}.{name}' has an unusable shape")
            return value

        vertices = optional_array("vertices", np.float32,
                                  lambda a: a.ndim == 2 and a.shape[1] == 3)
        faces = optional_array("faces", np.int32,
                               lambda a: a.ndim == 2 and a.shape[1] == 3)
        K = optional_array("K_REAL", np.float64, lambda a: a.shape == (3, 3))
        reprojection = record.get("pnp_reprojection_error")
        return HandMeshRecord(
            frame_index=frame_index, hand_id=int(hand_id),
            is_right=bool(is_right), keypoints_C=keypoints,
            vertices_C=vertices, faces=faces, K=K,
            pnp_ok=record.get("ok_pnp"),
            pnp_reprojection_error_px=(None if reprojection is None
                                       else float(reprojection)))

    def _keypoints(self, semantic: dict, label: str,
                   endpoint: str) -> np.ndarray:
        """21 x 3 keypoints in HAND_KEYPOINT_NAMES order, from
        `keypoints_3d` or else from `wrist` + `fingers` (interop 5.3)."""
        if semantic.get("keypoints_3d") is not None:
            keypoints = np.asarray(semantic["keypoints_3d"], dtype=float)
            if keypoints.shape != (21, 3):
                raise BackendResponseError(
                    SERVICE_NAME, endpoint,
                    f"field '{label}.keypoints_3d' should be 21 x 3, got "
                    f"{keypoints.shape}")
            return keypoints[HAMER_TO_PROJECT_ORDER]
        field = self._http.require_field
        hamer_points = [field(semantic, f"{label}.wrist", endpoint, list)]
        fingers = field(semantic, f"{label}.fingers", endpoint, dict)
        for finger in HAMER_FINGERS:
            joints = field(fingers, f"{label}.fingers.{finger}", endpoint,
                           dict)
            for joint in HAND_JOINTS:
                hamer_points.append(field(
                    joints, f"{label}.fingers.{finger}.{joint}", endpoint,
                    list))
        keypoints = np.asarray(hamer_points, dtype=float)
        if keypoints.shape != (21, 3):
            raise BackendResponseError(
                SERVICE_NAME, endpoint,
                f"field '{label}' keypoints should be 3-D points, got "
                f"{keypoints.shape}")
        return keypoints[HAMER_TO_PROJECT_ORDER]

    def _assemble_track(self, meshes: tuple, num_frames: int,
                        default_K: np.ndarray):
        if self.config.handedness == "auto":
            num_right = sum(mesh.is_right for mesh in meshes)
            is_right = num_right >= len(meshes) - num_right
        else:
            is_right = self.config.handedness == "right"
        chosen = {}
        for mesh in meshes:
            if mesh.is_right != is_right:
                continue
            current = chosen.get(mesh.frame_index)
            if current is None or mesh.hand_id < current.hand_id:
                chosen[mesh.frame_index] = mesh
        keypoints_C = np.full((num_frames, 21, 3), np.nan)
        keypoints_px = np.full((num_frames, 21, 2), np.nan)
        valid = np.zeros(num_frames, dtype=bool)
        for frame_index, mesh in chosen.items():
            keypoints_C[frame_index] = mesh.keypoints_C
            K = mesh.K if mesh.K is not None else default_K
            keypoints_px[frame_index] = _project(mesh.keypoints_C, K)
            valid[frame_index] = True
        track = HandTrack(keypoints_C=keypoints_C, keypoints_px=keypoints_px,
                          valid=valid)
        return track, (is_right if chosen else None)
