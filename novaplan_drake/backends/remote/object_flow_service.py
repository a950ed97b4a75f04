"""A client of NovaPlan's object-flow service (MoGe2 + SAM3 + TAPIP3D, 7001).

Speaks the contract of `remote_object_flow/object_flow_server.py` as
novaplan-interop.md section 3 describes it, in the order NovaPlan's own
client uses it (section 3.5):

1. `GET /docs` once, accepting 200 or 404, as a reachability probe: the
   README's `GET /health` is not served (section 10 item 1).
2. `POST /jobs/depth_estimation` (section 3.2): the video as base64 MP4,
   the conditioning frame's sensor depth as a base64 16-bit PNG
   (`depth_prior_base64`, `depth_factor` metres per unit) and the
   intrinsics `[fx, fy, cx, cy]` in the video's pixel grid. The service
   runs MoGe2 (+ CVD) and fits metric = s * pred + t on frame 0; the depth
   stays cached in the service's worker.
3. `POST /jobs/flow_extraction` (section 3.3) with `depth_source_job_id`
   (what NovaPlan always does) or, when the caller brings its own metric
   depth, `depth_npy_base64`; plus the SAM3 `mask_prompt`.
4. `GET /status/{id}` every 2 s until `completed` or `failed` (404 means
   the job is unknown, section 10 item 4).
5. `GET /result/{id}/<name>`: raw `np.save` bytes, loaded with
   `allow_pickle=False` (section 3.4); `coords_3d` and `visibilities` are
   required, the auxiliary arrays are fetched when the status flags them
   (`has_depths`, ...). Result fetches retry 4 x with 3 s sleeps.

One service run yields depth, masks and tracks at once, so one client
serves three protocol roles from one run (cached per video, conditioning
frame and prompt, so a grounding stage that asks for all three pays once):

- DepthEstimator.estimate_depth -> the flow job's `depths` (metric, at the
  tracker's inference resolution, with its `intrinsics`); depth alone
  still needs a flow job, whose prompt is `depth_role_mask_prompt`.
- Segmenter.segment -> `mask_orig` (video resolution) > 0.5.
- PointTracker3D.track_points_3d -> `coords_3d` / `visibilities` (camera
  frame of the video, metres; extrinsics are identity). The service samples
  its own query points on the SAM3 mask (`query_grid_size`), so explicit
  query points are refused.
Every role needs the conditioning observation (sensor depth for the
calibration, intrinsics for the lifting). There is no 2D tracker here.
"""

# N.B. Mutable dataclass defaults are fine here: yaml_load_typed deep-copies.
# ruff: noqa: RUF009

import collections
import dataclasses as dc
import hashlib
import time

import cv2
import numpy as np

from novaplan_drake.backends.protocols import (
    BackendJobFailedError,
    BackendResponseError,
    BackendTimeoutError,
    DepthResult,
    SegmentationResult,
    Track3DResult,
)
from novaplan_drake.backends.remote import media
from novaplan_drake.backends.remote.http import HttpConfig, ServiceHttpClient
from novaplan_drake.types import CameraIntrinsics, Observation

SERVICE_NAME = "object-flow service"

# The optional result arrays and the status flag that announces each.
_AUXILIARY_ARRAYS = ("query_points", "depths", "intrinsics", "extrinsics",
                     "mask_orig", "mask_scaled")

# DepthResult.metadata keys that let a later flow job reuse the service's
# cached depth instead of uploading it.
DEPTH_JOB_ID_KEY = "object_flow_depth_job_id"
SERVICE_URL_KEY = "object_flow_service_url"


@dc.dataclass
class ObjectFlowServiceConfig:
    """How to reach and drive the object-flow service (interop section 3)."""

    # The service's root URL (NovaPlan: NOVAPLAN_OBJECT_FLOW_SERVER_URL).
    base_url: str = "http://127.0.0.1:7001"
    # Timeouts and retries; 600 s per reply as NovaPlan's client.
    http: HttpConfig = dc.field(
        default_factory=lambda: HttpConfig(request_timeout_s=600.0))
    # The reachability probe before the first job ("" = none). /docs is
    # FastAPI's page, which NovaPlan's client probes (200 or 404 is fine).
    probe_path: str = "/docs"
    # Status polling interval and the longest a job may take, s.
    poll_interval_s: float = 2.0
    max_wait_s: float = 3600.0
    # Attempts (and the sleep between them, s) to fetch a result that the
    # status says exists but that is not served yet.
    result_fetch_attempts: int = 4
    result_fetch_retry_s: float = 3.0
    # The frame rate written into the MP4 sent to the service.
    video_fps: float = 16.0
    # --- depth job (interop 3.2) ---
    # Metres per unit of the 16-bit depth-prior PNG (`depth_factor`).
    depth_prior_metres_per_unit: float = 0.001
    # Temporal refinement (CVD) of the MoGe2 depth; NovaPlan's default on.
    enable_cvd: bool = True
    # The colourised depth MP4 (debug only; slower).
    return_depth_video: bool = False
    # The sensor depth band trusted for the calibration, m. The service
    # fails a job with fewer than `min_calib_pixels` pixels inside it, so a
    # close-range camera (< 0.6 m) needs a lower minimum (interop 3.2).
    valid_depth_min_m: float = 0.6
    valid_depth_max_m: float = 6.0
    min_calib_pixels: int = 500
    # The affine solver ("ransac" or "irls") and RANSAC's inlier band, m.
    affine_method: str = "ransac"
    inlier_threshold_m: float = 0.15
    # --- flow job (interop 3.3) ---
    # TAPIP3D's inference size factor, query grid and visibility threshold.
    resolution_factor: int = 2
    query_grid_size: int = 32
    vis_threshold: float = 0.9
    # The rotation threshold of the service's own object-flow evaluation.
    flow_switch_theta_deg: float = 45.0
    # The static trajectory overlay PNG (a debug picture).
    return_flow_image: bool = True
    # The SAM3 prompt of a flow job run only to get depth (DepthEstimator
    # role without a prompt); NovaPlan's --mask_prompt fallback.
    depth_role_mask_prompt: str = "object"
    # How many service runs the client remembers (see the module notes).
    cache_size: int = 4

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field. yaml_load_typed sets
        fields after construction, so the clients call this again."""
        if self.affine_method not in ("ransac", "irls"):
            raise ValueError(f"ObjectFlowServiceConfig.affine_method must be "
                             f"'ransac' or 'irls', got "
                             f"{self.affine_method!r}")
        if not self.valid_depth_min_m < self.valid_depth_max_m:
            raise ValueError(
                f"ObjectFlowServiceConfig.valid_depth_min_m "
                f"({self.valid_depth_min_m}) must be below valid_depth_max_m "
                f"({self.valid_depth_max_m})")


@dc.dataclass(frozen=True)
class ObjectFlowServiceResult:
    """Everything one flow job returned (interop 3.4), as arrays."""

    flow_job_id: str
    depth_job_id: str | None  # None when the depth was uploaded
    mask_prompt: str
    video_intrinsics: CameraIntrinsics  # what was sent, in the video grid
    coords_3d: np.ndarray  # T x N x 3 float32, metres, camera frame
    visibilities: np.ndarray  # T x N bool
    query_points: np.ndarray | None  # N x 4 (frame index, x, y, z)
    depths: np.ndarray | None  # T x h x w float32 metres (inference grid)
    intrinsics: np.ndarray | None  # T x 3 x 3 (inference grid)
    extrinsics: np.ndarray | None  # T x 4 x 4, identity
    mask_orig: np.ndarray | None  # T x H x W float32 in [0, 1], video grid
    mask_scaled: np.ndarray | None  # T x h x w float32 (inference grid)
    flow_image: np.ndarray | None  # H x W x 3 uint8 RGB
    object_flow_evaluation: dict | None
    status: dict

    def job_metadata(self) -> dict:
        return {"flow_job_id": self.flow_job_id,
                DEPTH_JOB_ID_KEY: self.depth_job_id,
                "mask_prompt": self.mask_prompt}

    def to_track_3d(self) -> Track3DResult:
        if self.query_points is None:
            raise BackendResponseError(
                SERVICE_NAME, "GET /result/<job_id>/query_points",
                "the job returned no query_points, so the query frames of "
                "the tracks are unknown", job_id=self.flow_job_id)
        query_frames = np.rint(self.query_points[:, 0]).astype(np.int64)
        metadata = self.job_metadata()
        metadata.update(object_flow_evaluation=self.object_flow_evaluation,
                        query_points=self.query_points,
                        flow_image=self.flow_image)
        return Track3DResult(points_C=self.coords_3d,
                             visibility=self.visibilities,
                             query_frame_indices=query_frames,
                             metadata=metadata)

    def to_depth_result(self, service_url: str) -> DepthResult:
        if self.depths is None:
            raise BackendResponseError(
                SERVICE_NAME, "GET /result/<job_id>/depths",
                "the job returned no depths", job_id=self.flow_job_id)
        depth = self.depths.astype(np.float32, copy=True)
        depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
        height, width = depth.shape[1:]
        if self.intrinsics is not None:
            K = self.intrinsics[0]
            intrinsics = CameraIntrinsics(width, height, float(K[0, 0]),
                                          float(K[1, 1]), float(K[0, 2]),
                                          float(K[1, 2]))
        else:
            # The depth is resized from the video grid [inferred].
            intrinsics = self.video_intrinsics.scaled_to(width, height)
        metadata = self.job_metadata()
        metadata[SERVICE_URL_KEY] = service_url
        return DepthResult(depth=depth, is_metric=True,
                           intrinsics=intrinsics, metadata=metadata)

    def to_segmentation(self) -> SegmentationResult:
        if self.mask_orig is None:
            raise BackendResponseError(
                SERVICE_NAME, "GET /result/<job_id>/mask_orig",
                "the job returned no mask_orig", job_id=self.flow_job_id)
        return SegmentationResult(masks=self.mask_orig > 0.5,
                                  prompt=self.mask_prompt,
                                  metadata=self.job_metadata())


def _digest(*arrays) -> str:
    digest = hashlib.sha1()
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(str((array.shape, array.dtype.str)).encode())
        digest.update(array.data)
    return digest.hexdigest()


def _intrinsics_list(intrinsics: CameraIntrinsics) -> list:
    """[fx, fy, cx, cy], the services' intrinsics field."""
    return [intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy]


def _intrinsics_for_video(observation: Observation,
                          frames: np.ndarray) -> CameraIntrinsics:
    # The service reads the intrinsics in the video's pixel grid and never
    # rescales them (interop 1.6, 3.2), so scale them here.
    height, width = frames.shape[1:3]
    intrinsics = observation.intrinsics
    if (intrinsics.width, intrinsics.height) == (width, height):
        return intrinsics
    return intrinsics.scaled_to(width, height)


def _run_keys(frames: np.ndarray, observation: Observation):
    """The video intrinsics and the cache keys of a video and of the
    conditioning frame a service run depends on."""
    intrinsics = _intrinsics_for_video(observation, frames)
    conditioning_key = _digest(observation.depth,
                               np.array(_intrinsics_list(intrinsics)))
    return intrinsics, _digest(frames), conditioning_key


class RemoteObjectFlowClient:
    """DepthEstimator, Segmenter and PointTracker3D served by NovaPlan's
    object-flow service (interop section 3); see the module notes."""

    def __init__(self, config: ObjectFlowServiceConfig | None = None, *,
                 sleep=time.sleep):
        self.config = config or ObjectFlowServiceConfig()
        self.config.validate()
        self.config.http.validate()
        self._sleep = sleep
        self._http = ServiceHttpClient(SERVICE_NAME, self.config.base_url,
                                       self.config.http, sleep=sleep)
        self._probed = False
        # (video, conditioning) -> depth job id.
        self._depth_jobs = collections.OrderedDict()
        # (video, conditioning, depth source, prompt) -> result.
        self._results = collections.OrderedDict()

    def close(self) -> None:
        self._http.close()

    # ---- the contract, one call each ----

    def probe(self) -> None:
        """Checks once that the service answers (interop 3.5)."""
        if self._probed or not self.config.probe_path:
            return
        self._http.request("GET", self.config.probe_path,
                           accept_statuses=(404,))
        self._probed = True

    def build_depth_request(self, video_mp4: bytes, depth_prior_png: bytes,
                            intrinsics: CameraIntrinsics) -> dict:
        """A DepthEstimationRequest (interop 3.2)."""
        config = self.config
        return {
            "task": "depth_estimation",
            "video_mp4_base64": media.to_base64(video_mp4),
            "depth_prior_base64": media.to_base64(depth_prior_png),
            "intrinsics": _intrinsics_list(intrinsics),
            "depth_factor": config.depth_prior_metres_per_unit,
            "return_depth_video": config.return_depth_video,
            "enable_cvd": config.enable_cvd,
            "valid_depth_min": config.valid_depth_min_m,
            "valid_depth_max": config.valid_depth_max_m,
            "min_calib_pixels": config.min_calib_pixels,
            "affine_method": config.affine_method,
            "inlier_threshold": config.inlier_threshold_m,
        }

    def build_flow_request(self, video_mp4: bytes,
                           intrinsics: CameraIntrinsics, mask_prompt: str,
                           *, depth_source_job_id: str | None = None,
                           depth_npy: bytes | None = None) -> dict:
        """A FlowExtractionRequest with exactly one depth source (3.3)."""
        if (depth_source_job_id is None) == (depth_npy is None):
            raise ValueError("give exactly one of depth_source_job_id and "
                             "depth_npy")
        config = self.config
        request = {
            "task": "flow_extraction",
            "video_mp4_base64": media.to_base64(video_mp4),
            "intrinsics": _intrinsics_list(intrinsics),
            "mask_prompt": mask_prompt,
            "resolution_factor": config.resolution_factor,
            "query_grid_size": config.query_grid_size,
            "vis_threshold": config.vis_threshold,
            "flow_switch_theta_deg": config.flow_switch_theta_deg,
            "return_flow_image": config.return_flow_image,
            # The protocol roles need depths, masks and query points, which
            # the service only returns with the auxiliary arrays.
            "return_auxiliary_arrays": True,
        }
        if depth_source_job_id is not None:
            request["depth_source_job_id"] = depth_source_job_id
            request["start_index"] = 0
        else:
            request["depth_npy_base64"] = media.to_base64(depth_npy)
            request["depth_scale"] = 1.0
        return request

    def submit(self, path: str, request: dict) -> str:
        """POSTs a job request; returns the job id."""
        self.probe()
        reply = self._http.post_json(path, request)
        return self._http.require_field(reply, "job_id", f"POST {path}", str)

    def wait_for_job(self, job_id: str) -> dict:
        """Polls GET /status/{id} until the job completes; raises
        BackendJobFailedError with the service's error text if it fails."""
        endpoint = "GET /status/<job_id>"
        deadline = time.monotonic() + self.config.max_wait_s
        while True:
            status = self._http.get_json(f"/status/{job_id}",
                                         endpoint=endpoint, job_id=job_id)
            state = self._http.require_field(status, "status", endpoint,
                                             str, job_id=job_id)
            if state == "completed":
                return status
            if state == "failed":
                raise BackendJobFailedError(
                    SERVICE_NAME, endpoint,
                    f"job failed: {status.get('error') or '(no error text)'}",
                    job_id=job_id)
            if time.monotonic() + self.config.poll_interval_s > deadline:
                raise BackendTimeoutError(
                    SERVICE_NAME, endpoint,
                    f"job not finished within {self.config.max_wait_s} s",
                    job_id=job_id)
            self._sleep(self.config.poll_interval_s)

    def fetch_result(self, job_id: str, name: str) -> bytes:
        """GET /result/{id}/{name} of a result the job says it has; a 404
        or empty reply is retried (NovaPlan retries 4 x), then an error."""
        endpoint = f"GET /result/<job_id>/{name}"
        attempts = max(self.config.result_fetch_attempts, 1)
        for attempt in range(attempts):
            response = self._http.request(
                "GET", f"/result/{job_id}/{name}", accept_statuses=(404,),
                endpoint=endpoint, job_id=job_id)
            if response.status_code != 404 and response.content:
                return response.content
            if attempt + 1 < attempts:
                self._sleep(self.config.result_fetch_retry_s)
        raise BackendResponseError(
            SERVICE_NAME, endpoint,
            f"result '{name}' is missing although the job completed",
            status=response.status_code, job_id=job_id)

    def fetch_array(self, job_id: str, name: str) -> np.ndarray:
        """A result array, loaded without pickle."""
        data = self.fetch_result(job_id, name)
        try:
            return media.load_npy(data)
        except ValueError as e:
            raise BackendResponseError(SERVICE_NAME,
                                       f"GET /result/<job_id>/{name}",
                                       f"result '{name}': {e}",
                                       job_id=job_id) from None

    def fetch_flow_results(self, job_id: str, status: dict, *,
                           depth_job_id: str | None, mask_prompt: str,
                           video_intrinsics: CameraIntrinsics
                           ) -> ObjectFlowServiceResult:
        """Downloads and checks the arrays of a completed flow job."""
        coords = self.fetch_array(job_id, "coords_3d")
        visibilities = self.fetch_array(job_id, "visibilities")
        if not (coords.ndim == 3 and coords.shape[2] == 3):
            raise BackendResponseError(
                SERVICE_NAME, "GET /result/<job_id>/coords_3d",
                f"result 'coords_3d' should be T x N x 3, got "
                f"{coords.shape}", job_id=job_id)
        if visibilities.shape != coords.shape[:2]:
            raise BackendResponseError(
                SERVICE_NAME, "GET /result/<job_id>/visibilities",
                f"result 'visibilities' has shape {visibilities.shape}, but "
                f"coords_3d has T x N = {coords.shape[:2]}", job_id=job_id)
        if visibilities.dtype != np.bool_:
            # The service thresholds already (at vis_threshold); a numeric
            # reply is read with the pipeline's 0.5 rule.
            visibilities = visibilities > 0.5
        # The status flags each auxiliary result the job holds (interop
        # 3.1); an unflagged one is absent, not worth a request.
        auxiliary = {
            name: (self.fetch_array(job_id, name)
                   if status.get(f"has_{name}") else None)
            for name in _AUXILIARY_ARRAYS}
        num_frames, num_points = coords.shape[:2]
        # Sizes per axis (None: any) from interop 3.4.
        expected_shapes = {
            "query_points": (num_points, 4),
            "depths": (num_frames, None, None),
            "intrinsics": (num_frames, 3, 3),
            "extrinsics": (num_frames, 4, 4),
            "mask_orig": (num_frames, None, None),
            "mask_scaled": (num_frames, None, None),
        }
        for name, array in auxiliary.items():
            expected = expected_shapes[name]
            if array is not None and (array.ndim != len(expected) or any(
                    size is not None and size != actual
                    for size, actual in zip(expected, array.shape))):
                raise BackendResponseError(
                    SERVICE_NAME, f"GET /result/<job_id>/{name}",
                    f"result '{name}' has shape {array.shape}, expected "
                    f"{tuple('*' if n is None else n for n in expected)}",
                    job_id=job_id)
        flow_image = None
        if status.get("has_flow_image"):
            png = self.fetch_result(job_id, "flow")
            try:
                flow_image = media.decode_image_rgb(png)
            except ValueError as e:
                raise BackendResponseError(
                    SERVICE_NAME, "GET /result/<job_id>/flow",
                    f"flow image: {e}", job_id=job_id) from None
        return ObjectFlowServiceResult(
            flow_job_id=job_id, depth_job_id=depth_job_id,
            mask_prompt=mask_prompt, video_intrinsics=video_intrinsics,
            coords_3d=coords.astype(np.float32, copy=False),
            visibilities=visibilities, flow_image=flow_image,
            object_flow_evaluation=status.get("object_flow_evaluation"),
            status=status, **auxiliary)

    # ---- one whole service run, cached ----

    def run_object_flow(self, frames: np.ndarray, mask_prompt: str, *,
                        conditioning_observation: Observation,
                        depth: DepthResult | None = None
                        ) -> ObjectFlowServiceResult:
        """The depth job (unless `depth` is given) and the flow job of one
        video, as NovaPlan runs them (interop 3.5)."""
        # A GeneratedVideo is accepted as its frames (the embedded
        # backends read its hidden channels; a service reads pixels).
        frames = media.video_frames(frames)
        media.require_rgb_video(frames)
        if not isinstance(conditioning_observation, Observation):
            raise ValueError(
                "conditioning_observation (the real RGB-D frame the video "
                "was conditioned on) is required by the object-flow service")
        if not mask_prompt.strip():
            raise ValueError("mask_prompt must not be empty")
        intrinsics, video_key, conditioning_key = _run_keys(
            frames, conditioning_observation)
        reused_job_id = self._reusable_depth_job(depth)
        if depth is None or reused_job_id is not None:
            depth_key = "service"
        else:
            depth_key = _digest(depth.depth)
        result_key = (video_key, conditioning_key, depth_key, mask_prompt)
        if result_key in self._results:
            self._results.move_to_end(result_key)
            return self._results[result_key]

        video_mp4 = media.encode_mp4(frames, self.config.video_fps)
        if depth_key == "service":
            result = self._run_with_service_depth(
                video_mp4, conditioning_observation, intrinsics, mask_prompt,
                depth_job_key=(video_key, conditioning_key),
                known_depth_job_id=reused_job_id)
        else:
            depth_npy = media.npy_bytes(self._depth_for_upload(depth, frames))
            job_id = self.submit(
                "/jobs/flow_extraction",
                self.build_flow_request(video_mp4, intrinsics, mask_prompt,
                                        depth_npy=depth_npy))
            status = self.wait_for_job(job_id)
            result = self.fetch_flow_results(
                job_id, status, depth_job_id=None, mask_prompt=mask_prompt,
                video_intrinsics=intrinsics)
        self._remember(self._results, result_key, result)
        return result

    def _run_with_service_depth(self, video_mp4, observation, intrinsics,
                                mask_prompt, *, depth_job_key,
                                known_depth_job_id):
        depth_job_id = known_depth_job_id or self._depth_jobs.get(
            depth_job_key)
        fresh_depth = False
        while True:
            if depth_job_id is None:
                depth_png = media.encode_depth_png(
                    observation.depth, self.config.depth_prior_metres_per_unit)
                depth_job_id = self.submit(
                    "/jobs/depth_estimation",
                    self.build_depth_request(video_mp4, depth_png,
                                             intrinsics))
                self.wait_for_job(depth_job_id)
                self._remember(self._depth_jobs, depth_job_key, depth_job_id)
                fresh_depth = True
            job_id = self.submit(
                "/jobs/flow_extraction",
                self.build_flow_request(video_mp4, intrinsics, mask_prompt,
                                        depth_source_job_id=depth_job_id))
            try:
                status = self.wait_for_job(job_id)
            except BackendJobFailedError as e:
                # The depth lives in the service worker's memory; a restart
                # loses it and the service names the job it cannot find.
                # Re-run a remembered depth job once; never a fresh one.
                if fresh_depth or depth_job_id not in e.reason:
                    raise
                self._depth_jobs.pop(depth_job_key, None)
                depth_job_id = None
                continue
            return self.fetch_flow_results(
                job_id, status, depth_job_id=depth_job_id,
                mask_prompt=mask_prompt, video_intrinsics=intrinsics)

    def _reusable_depth_job(self, depth: DepthResult | None) -> str | None:
        if depth is None:
            return None
        if not depth.is_metric:
            raise ValueError(
                "depth must be metric for the object-flow service "
                "(DepthResult.is_metric is False); pass depth=None to let "
                "the service estimate and calibrate it")
        if depth.metadata.get(SERVICE_URL_KEY) == self.config.base_url:
            return depth.metadata.get(DEPTH_JOB_ID_KEY)
        return None

    @staticmethod
    def _depth_for_upload(depth: DepthResult,
                          frames: np.ndarray) -> np.ndarray:
        """The depth as `depth_npy_base64` wants it: T x H x W float32 metres
        in the video's grid (the service allows T to differ by one)."""
        height, width = frames.shape[1:3]
        values = depth.depth
        if values.shape[1:] != (height, width):
            # Nearest, so no value is invented across depth edges; the
            # service's own prior resize is nearest too [inferred].
            values = np.stack([
                cv2.resize(image, (width, height),
                           interpolation=cv2.INTER_NEAREST)
                for image in values])
        # Holes as 0, the sensors' "no return"; how the service treats NaN
        # is not documented [unread].
        return np.where(np.isfinite(values), values, 0.0).astype(np.float32)

    def _remember(self, cache: collections.OrderedDict, key, value) -> None:
        cache[key] = value
        cache.move_to_end(key)
        while len(cache) > max(self.config.cache_size, 1):
            cache.popitem(last=False)

    # ---- the protocol roles ----

    def estimate_depth(self, frames: np.ndarray, *,
                       conditioning_observation: Observation | None = None
                       ) -> DepthResult:
        """DepthEstimator: metric depth calibrated on the conditioning
        frame, at the tracker's inference resolution."""
        # A GeneratedVideo is accepted as its frames (the embedded
        # backends read its hidden channels; a service reads pixels).
        frames = media.video_frames(frames)
        media.require_rgb_video(frames)
        if not isinstance(conditioning_observation, Observation):
            raise ValueError(
                "conditioning_observation is required: the object-flow "
                "service calibrates depth against its sensor depth")
        result = self._any_cached_service_run(frames, conditioning_observation)
        if result is None:
            result = self.run_object_flow(
                frames, self.config.depth_role_mask_prompt,
                conditioning_observation=conditioning_observation)
        return result.to_depth_result(self.config.base_url)

    def segment(self, frames: np.ndarray, prompt: str, *,
                conditioning_observation: Observation | None = None
                ) -> SegmentationResult:
        """Segmenter: SAM3's mask of `prompt` at the video's resolution."""
        # A GeneratedVideo is accepted as its frames (the embedded
        # backends read its hidden channels; a service reads pixels).
        frames = media.video_frames(frames)
        if conditioning_observation is None:
            raise ValueError(
                "conditioning_observation is required: the object-flow "
                "service segments only within a whole depth+flow run")
        result = self.run_object_flow(
            frames, prompt, conditioning_observation=conditioning_observation)
        return result.to_segmentation()

    def track_points_3d(self, frames: np.ndarray, *, object_prompt: str,
                        conditioning_observation: Observation,
                        depth: DepthResult | None = None,
                        query_points_px: np.ndarray | None = None,
                        query_frame_index: int = 0) -> Track3DResult:
        """PointTracker3D: TAPIP3D tracks of points the service samples on
        the SAM3 mask of `object_prompt`."""
        # A GeneratedVideo is accepted as its frames (the embedded
        # backends read its hidden channels; a service reads pixels).
        frames = media.video_frames(frames)
        if query_points_px is not None:
            raise ValueError(
                "query_points_px must be None: the object-flow service "
                "samples its own query points on the SAM3 mask "
                "(query_grid_size, interop 3.3)")
        result = self.run_object_flow(
            frames, object_prompt,
            conditioning_observation=conditioning_observation, depth=depth)
        return result.to_track_3d()

    def _any_cached_service_run(self, frames, observation):
        _, video_key, conditioning_key = _run_keys(frames, observation)
        key_prefix = (video_key, conditioning_key, "service")
        for key, result in reversed(self._results.items()):
            if key[:3] == key_prefix and result.depths is not None:
                return result
        return None
