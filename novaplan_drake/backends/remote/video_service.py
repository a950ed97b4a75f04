"""A client of NovaPlan's video-generation service (Wan 2.2, port 7000).

Speaks the contract of `remote_video_generation/video_generation_server.py`
as novaplan-interop.md section 4 describes it:

- `GET /health` -> `contract_version` (>= 3 required) and the capability
  flags `wan_full_inline_flow` (checked before `full` mode) and
  `flow_only_available` (checked before `flow_only`), as NovaPlan's own
  client does once per client (section 4.4).
- `POST /submit` with a `JobRequest` (section 4.2) -> `{"job_id"}`; one job
  per rollout (`num_videos` 1), rollout i seeded `seed + 17 i` (4.4).
- `GET /status/{job_id}` polled with a growing sleep (0.5 s x 1.5 up to
  1 s) until `completed` or `failed`; an unknown id is HTTP 200 with
  `{"status": "not_found"}` (section 10 item 4).
- `full` mode (image-to-video plus the inline SAM3/CoTracker3 selection-flow
  image): `GET /result/{id}/all` (base64 videos and flow PNGs), falling
  back to `GET /result/{id}/flow` for the image; a rollout without its flow
  image is dropped, as NovaPlan drops it. `generate_only` mode (and every
  first-last-frame request, as NovaPlan's recovery does): `GET
  /result/{id}/binary`, one `video/mp4` or a `multipart/mixed` of several.
- `flow_only` mode: the selection-flow image of an existing video.

The selection flow is a picture (frame 0 with coloured track polylines,
section 4.3); the service returns no numeric 2D tracks, so it cannot serve
as a PointTracker. The picture rides along in each GeneratedVideo's
metadata under "selection_flow_image" for the rollout ranking.

Configured by `VideoServiceConfig`; what the interop notes mark unknown or
inferred (the output size rule, the first-last-frame mode) is a field.
"""

# N.B. Mutable dataclass defaults are fine here: yaml_load_typed deep-copies.
# ruff: noqa: RUF009

import dataclasses as dc
import re
import time

import numpy as np

from novaplan_drake.backends.protocols import (
    BackendError,
    BackendJobFailedError,
    BackendResponseError,
    BackendTimeoutError,
    BackendUnavailableError,
)
from novaplan_drake.backends.remote import media
from novaplan_drake.backends.remote.http import HttpConfig, ServiceHttpClient
from novaplan_drake.types import Action, GeneratedVideo, Observation

SERVICE_NAME = "video service"

# Job modes of the JobRequest (interop 4.2).
MODE_FULL = "full"
MODE_GENERATE_ONLY = "generate_only"
MODE_FLOW_ONLY = "flow_only"


@dc.dataclass
class VideoServiceConfig:
    """How to reach and drive the video service (interop section 4)."""

    # The service's root URL (NovaPlan: NOVAPLAN_VIDEO_SERVER_URL).
    base_url: str = "http://127.0.0.1:7000"
    # Timeouts and retries; 60 s per reply as NovaPlan's Wan client.
    http: HttpConfig = dc.field(
        default_factory=lambda: HttpConfig(request_timeout_s=60.0))
    # The lowest `contract_version` of /health this client speaks.
    min_contract_version: int = 3
    # Ask for the selection-flow image with image-to-video rollouts
    # ("full" mode; the ranking uses it). First-last-frame rollouts use
    # `first_last_frame_mode` instead.
    request_selection_flow: bool = True
    # The mode of first-last-frame (recovery) requests. NovaPlan sends
    # generate_only there [code]; whether the server's full mode pairs a
    # flow image with a first-last-frame video is not documented.
    first_last_frame_mode: str = MODE_GENERATE_ONLY
    # The SAM3 text prompt of the selection flow; empty means the action's
    # track object.
    mask_prompt: str = ""
    # Frames per rollout and their rate (NovaPlan: --segment_T 41, --fps 16).
    frames: int = 41
    fps: int = 16
    # The size of the generated video. None sends the conditioning frame's
    # own size, so the video stays in the camera's pixel grid and its
    # intrinsics hold (interop 1.6); NovaPlan sends 1280 x 720. How the
    # service treats a frame of another size is not documented [unread].
    width: int | None = None
    height: int | None = None
    # Wan's 4-step LightX2V sampling (true) or 20-step sampling (false).
    fast_mode: bool = True
    # Sampler; empty leaves the server's default (euler).
    sample_solver: str = "euler"
    # Overrides of the sampler's steps (>= 2) and guidance (> 0); None
    # leaves the mode's own values.
    sampling_steps: int | None = None
    guide_scale: float | None = None
    # None leaves the server's default negative prompt (a Chinese list).
    negative_prompt: str | None = None
    # The conditioning frames travel as JPEG of this quality (NovaPlan: 95).
    jpeg_quality: int = 95
    # Rollout i is generated with seed + rollout_seed_stride * i.
    rollout_seed_stride: int = 17
    # Status polling: the first sleep, its growth factor and its cap, s.
    poll_initial_s: float = 0.5
    poll_growth: float = 1.5
    poll_max_s: float = 1.0
    # How long a batch of jobs may take before the client gives up, s.
    max_wait_s: float = 3600.0
    # GeneratedVideo.backend of the rollouts.
    backend_name: str = "wan2.2-remote"

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field. yaml_load_typed sets
        fields after construction, so the clients call this again."""
        if self.first_last_frame_mode not in (MODE_FULL, MODE_GENERATE_ONLY):
            raise ValueError(
                f"VideoServiceConfig.first_last_frame_mode must be "
                f"'{MODE_FULL}' or '{MODE_GENERATE_ONLY}', got "
                f"{self.first_last_frame_mode!r}")
        if (self.width is None) != (self.height is None):
            raise ValueError("VideoServiceConfig.width and height must both "
                             "be set or both be None")


@dc.dataclass
class VideoJobOutput:
    """What one finished job returned."""

    job_id: str
    videos_mp4: list  # bytes per video
    flow_images_png: list  # bytes per selection-flow image
    status: dict


def _split_multipart(body: bytes, boundary: str) -> list[bytes]:
    """The part bodies of a multipart/mixed payload (RFC 2046)."""
    delimiter = b"--" + boundary.encode("latin-1")
    parts = []
    for chunk in body.split(delimiter)[1:]:
        if chunk.startswith(b"--"):  # the closing delimiter
            break
        header_end = chunk.find(b"\r\n\r\n")
        if header_end < 0:
            continue
        content = chunk[header_end + 4:]
        if content.endswith(b"\r\n"):
            content = content[:-2]
        if content:
            parts.append(content)
    return parts


class VideoServiceClient:
    """The video service's endpoints, one method each (interop 4.1)."""

    def __init__(self, config: VideoServiceConfig | None = None, *,
                 sleep=time.sleep):
        self.config = config or VideoServiceConfig()
        self.config.validate()
        self.config.http.validate()
        self._sleep = sleep
        self._http = ServiceHttpClient(SERVICE_NAME, self.config.base_url,
                                       self.config.http, sleep=sleep)
        self._verified_modes = set()

    def close(self) -> None:
        self._http.close()

    def health(self) -> dict:
        """The /health reply."""
        return self._http.get_json("/health")

    def ensure_contract(self, mode: str) -> None:
        """Checks once per mode that the service speaks the contract this
        client needs, as NovaPlan's client does before full and flow_only
        jobs (interop 4.4)."""
        if mode in self._verified_modes or mode == MODE_GENERATE_ONLY:
            return
        endpoint = "GET /health"
        health = self.health()
        version = health.get("contract_version", 0)
        if not isinstance(version, int) or isinstance(version, bool):
            raise BackendResponseError(
                SERVICE_NAME, endpoint,
                f"field 'contract_version' should be int, got "
                f"{type(version).__name__}")
        if version < self.config.min_contract_version:
            raise BackendResponseError(
                SERVICE_NAME, endpoint,
                f"contract_version {version} is older than the "
                f"{self.config.min_contract_version} this client speaks; "
                f"deploy the current video service")
        if mode == MODE_FULL and not health.get("wan_full_inline_flow"):
            raise BackendResponseError(
                SERVICE_NAME, endpoint,
                "field 'wan_full_inline_flow' is not true: the service "
                "cannot pair rollouts with their selection-flow image")
        if mode == MODE_FLOW_ONLY and health.get(
                "flow_only_available") is False:
            raise BackendResponseError(
                SERVICE_NAME, endpoint,
                "field 'flow_only_available' is false")
        self._verified_modes.add(mode)

    def submit(self, job_request: dict) -> str:
        """POSTs a JobRequest and returns its job id."""
        endpoint = "POST /submit"
        reply = self._http.post_json("/submit", job_request)
        job_id = self._http.require_field(reply, "job_id", endpoint, str)
        return job_id

    def status(self, job_id: str) -> dict:
        """The raw job dict of GET /status/{job_id}."""
        endpoint = "GET /status/<job_id>"
        reply = self._http.get_json(f"/status/{job_id}", endpoint=endpoint,
                                    job_id=job_id)
        self._http.require_field(reply, "status", endpoint, str,
                                 job_id=job_id)
        return reply

    def wait_for_jobs(self, job_ids: list) -> dict:
        """Polls every job until each is completed or failed.

        Returns {job_id: status dict or BackendError}: a failed, lost or
        timed-out job maps to the error that explains it, so that one bad
        rollout does not discard a batch (NovaPlan keeps partial batches).
        """
        outcomes = {}
        pending = list(job_ids)
        deadline = time.monotonic() + self.config.max_wait_s
        sleep_s = self.config.poll_initial_s
        while pending:
            for job_id in list(pending):
                try:
                    status = self.status(job_id)
                except BackendError as e:
                    outcomes[job_id] = e
                    pending.remove(job_id)
                    continue
                state = status["status"]
                if state == "completed":
                    outcomes[job_id] = status
                elif state == "failed":
                    error = status.get("error") or "(no error text)"
                    outcomes[job_id] = BackendJobFailedError(
                        SERVICE_NAME, "GET /status/<job_id>",
                        f"job failed: {error}", job_id=job_id)
                elif state == "not_found":
                    outcomes[job_id] = BackendResponseError(
                        SERVICE_NAME, "GET /status/<job_id>",
                        "the service does not know the job (restarted?)",
                        job_id=job_id)
                else:  # queued, processing
                    continue
                pending.remove(job_id)
            if not pending:
                break
            if time.monotonic() + sleep_s > deadline:
                for job_id in pending:
                    outcomes[job_id] = BackendTimeoutError(
                        SERVICE_NAME, "GET /status/<job_id>",
                        f"job not finished within {self.config.max_wait_s} s",
                        job_id=job_id)
                break
            self._sleep(sleep_s)
            sleep_s = min(self.config.poll_max_s,
                          sleep_s * self.config.poll_growth)
        return outcomes

    def fetch_all(self, job_id: str) -> tuple[list, list]:
        """GET /result/{id}/all: (MP4 bytes per video, PNG bytes per flow
        image), the images falling back to GET /result/{id}/flow."""
        endpoint = "GET /result/<job_id>/all"
        reply = self._http.get_json(f"/result/{job_id}/all",
                                    endpoint=endpoint, job_id=job_id)
        videos = self._decode_entries(reply, "videos", endpoint, job_id,
                                      required=True)
        flow_images = self._decode_entries(reply, "flow_images", endpoint,
                                           job_id, required=False)
        if not flow_images:
            image = self.fetch_flow_image(job_id)
            if image is not None:
                flow_images = [image]
        return videos, flow_images

    def fetch_flow_image(self, job_id: str) -> bytes | None:
        """GET /result/{id}/flow: the first flow PNG, None if there is none
        (404)."""
        response = self._http.request(
            "GET", f"/result/{job_id}/flow", accept_statuses=(404,),
            endpoint="GET /result/<job_id>/flow", job_id=job_id)
        if response.status_code == 404 or not response.content:
            return None
        return response.content

    def fetch_binary(self, job_id: str) -> list:
        """GET /result/{id}/binary: the MP4 bytes of the job's videos."""
        endpoint = "GET /result/<job_id>/binary"
        response = self._http.request("GET", f"/result/{job_id}/binary",
                                      endpoint=endpoint, job_id=job_id)
        content_type = response.headers.get("content-type", "").lower()
        if content_type.startswith("multipart/mixed"):
            # The boundary is case-sensitive: read it from the raw header.
            match = re.search(r'boundary="?([^";]+)"?',
                              response.headers["content-type"],
                              flags=re.IGNORECASE)
            if not match:
                raise BackendResponseError(
                    SERVICE_NAME, endpoint,
                    "multipart reply without a boundary", job_id=job_id)
            boundary = match.group(1).strip()
            videos = _split_multipart(response.content, boundary)
        elif (content_type.startswith("video/")
              or content_type.startswith("application/octet-stream")):
            videos = [response.content] if response.content else []
        else:
            raise BackendResponseError(
                SERVICE_NAME, endpoint,
                f"unexpected content-type {content_type!r}", job_id=job_id)
        if not videos:
            raise BackendResponseError(SERVICE_NAME, endpoint,
                                       "reply holds no video", job_id=job_id)
        return videos

    def _decode_entries(self, reply: dict, field: str, endpoint: str,
                        job_id: str, *, required: bool) -> list:
        if field not in reply and not required:
            return []
        entries = self._http.require_field(reply, field, endpoint, list,
                                           job_id=job_id)
        decoded = []
        for index, entry in enumerate(entries):
            label = f"{field}[{index}].data_base64"
            text = self._http.require_field(entry, label, endpoint, str,
                                            job_id=job_id)
            try:
                decoded.append(media.from_base64(text))
            except ValueError as e:
                raise BackendResponseError(
                    SERVICE_NAME, endpoint,
                    f"field '{label}' is not base64: {e}",
                    job_id=job_id) from None
        return decoded

    def run_jobs(self, job_requests: list) -> list:
        """Submits every request, waits, and fetches each result.

        Returns one VideoJobOutput or BackendError per request, in order.
        Submission stops at the first unreachable-service error (the rest
        would only wait out the same retries).
        """
        job_ids = []
        outcomes = [None] * len(job_requests)
        for index, job_request in enumerate(job_requests):
            try:
                job_ids.append((index, self.submit(job_request)))
            except (BackendUnavailableError, BackendTimeoutError) as e:
                for rest in range(index, len(job_requests)):
                    outcomes[rest] = e
                break
            except BackendError as e:
                outcomes[index] = e
        statuses = self.wait_for_jobs([job_id for _, job_id in job_ids])
        for index, job_id in job_ids:
            status = statuses[job_id]
            if isinstance(status, BackendError):
                outcomes[index] = status
                continue
            mode = job_requests[index]["mode"]
            try:
                if mode == MODE_GENERATE_ONLY:
                    videos, flow_images = self.fetch_binary(job_id), []
                else:
                    videos, flow_images = self.fetch_all(job_id)
            except BackendError as e:
                outcomes[index] = e
                continue
            outcomes[index] = VideoJobOutput(job_id, videos, flow_images,
                                             status)
        return outcomes

    def extract_selection_flow(self, frames: np.ndarray,
                               mask_prompt: str) -> np.ndarray:
        """The selection-flow image (H x W x 3 uint8 RGB) of a video made
        elsewhere (e.g. Veo), by a flow_only job (interop 4.1, 4.3)."""
        media.require_rgb_video(frames)
        if not mask_prompt.strip():
            raise ValueError("mask_prompt must not be empty")
        self.ensure_contract(MODE_FLOW_ONLY)
        job_request = {
            "mode": MODE_FLOW_ONLY,
            "video_base64": media.to_base64(
                media.encode_mp4(frames, self.config.fps)),
            "mask_prompt": mask_prompt,
            "num_videos": 1,
        }
        (outcome,) = self.run_jobs([job_request])
        if isinstance(outcome, BackendError):
            raise outcome
        if not outcome.flow_images_png:
            raise BackendResponseError(
                SERVICE_NAME, "GET /result/<job_id>/all",
                "flow_only job returned no flow image", job_id=outcome.job_id)
        return _decode_image(outcome.flow_images_png[0], outcome.job_id)


def _decode_image(data: bytes, job_id: str) -> np.ndarray:
    try:
        return media.decode_image_rgb(data)
    except ValueError as e:
        raise BackendResponseError(SERVICE_NAME, "GET /result/<job_id>/all",
                                   f"flow image: {e}", job_id=job_id) from None


class RemoteVideoGenerator:
    """A VideoGenerator served by NovaPlan's video service (interop 4).

    Image-to-video rollouts use `full` mode when the config asks for the
    selection flow (the default, as NovaPlan's planner), else
    `generate_only`; first-last-frame rollouts use
    `config.first_last_frame_mode`.
    """

    def __init__(self, config: VideoServiceConfig | None = None, *,
                 sleep=time.sleep):
        self.config = config or VideoServiceConfig()
        self.config.validate()
        self.config.http.validate()
        self.client = VideoServiceClient(self.config, sleep=sleep)

    def close(self) -> None:
        self.client.close()

    def build_job_request(self, first_frame_rgb: np.ndarray, *, prompt: str,
                          seed: int, mode: str, mask_prompt: str,
                          last_frame_rgb: np.ndarray | None = None) -> dict:
        """The JobRequest of one rollout (interop 4.2, NovaPlan's fields)."""
        config = self.config
        if config.width is None:
            height, width = first_frame_rgb.shape[:2]
        else:
            width, height = config.width, config.height
        request = {
            "mode": mode,
            "prompt": prompt,
            "first_frame_base64": media.to_base64(
                media.encode_jpeg(first_frame_rgb, config.jpeg_quality)),
            "fast_mode": bool(config.fast_mode),
            "seed": int(seed),
            "frames": int(config.frames),
            "fps": int(config.fps),
            "width": int(width),
            "height": int(height),
            # One video per job; rollouts are separate jobs so that the
            # service spreads them over its workers (interop 4.4).
            "num_videos": 1,
        }
        if last_frame_rgb is not None:
            request["last_frame_base64"] = media.to_base64(
                media.encode_jpeg(last_frame_rgb, config.jpeg_quality))
        if config.negative_prompt is not None:
            request["negative_prompt"] = config.negative_prompt
        if config.sampling_steps is not None:
            request["sampling_steps"] = int(config.sampling_steps)
        if config.guide_scale is not None:
            request["guide_scale"] = float(config.guide_scale)
        if config.sample_solver:
            request["sample_solver"] = config.sample_solver
        if mode == MODE_FULL:
            request["mask_prompt"] = mask_prompt
        return request

    def generate(self, first_frame: Observation | np.ndarray,
                 action: Action, *, prompt: str = "",
                 num_rollouts: int = 1, seed: int = 0,
                 last_frame: np.ndarray | None = None
                 ) -> list[GeneratedVideo]:
        """See VideoGenerator.generate."""
        first_rgb = (first_frame.rgb if isinstance(first_frame, Observation)
                     else first_frame)
        media.require_rgb_video(first_rgb[np.newaxis], "first_frame")
        if last_frame is not None:
            media.require_rgb_video(last_frame[np.newaxis], "last_frame")
        if num_rollouts < 1:
            raise ValueError(f"num_rollouts must be >= 1, got {num_rollouts}")
        config = self.config
        prompt = prompt or action.text
        mask_prompt = config.mask_prompt or action.track_object
        if last_frame is not None:
            mode = config.first_last_frame_mode
        else:
            mode = (MODE_FULL if config.request_selection_flow
                    else MODE_GENERATE_ONLY)
        self.client.ensure_contract(mode)

        seeds = [int(seed) + config.rollout_seed_stride * index
                 for index in range(num_rollouts)]
        requests = [
            self.build_job_request(first_rgb, prompt=prompt, seed=rollout_seed,
                                   mode=mode, mask_prompt=mask_prompt,
                                   last_frame_rgb=last_frame)
            for rollout_seed in seeds]
        outcomes = self.client.run_jobs(requests)

        decoded, failures, first_error = {}, {}, None
        for index, outcome in enumerate(outcomes):
            if not isinstance(outcome, BackendError):
                try:
                    decoded[index] = self._decode_output(outcome, index=index,
                                                         mode=mode)
                    continue
                except BackendError as e:
                    outcome = e
            failures[index] = str(outcome)
            first_error = first_error or outcome
        if not decoded:
            reason = "; ".join(f"rollout {i}: {text}"
                               for i, text in failures.items())
            raise type(first_error)(
                first_error.service, first_error.endpoint,
                f"no rollout succeeded ({reason})",
                status=first_error.status, job_id=first_error.job_id)
        conditioning = ((first_rgb,) if last_frame is None
                        else (first_rgb, last_frame))
        # Each video says which of its siblings failed, so a partial batch
        # loses nothing.
        return [
            GeneratedVideo(
                frames=frames, fps=float(config.fps), prompt=prompt,
                seed=seeds[index], backend=config.backend_name,
                conditioning_frames=conditioning,
                metadata={**metadata, "batch_failures": dict(failures)})
            for index, (frames, metadata) in decoded.items()]

    def _decode_output(self, output: VideoJobOutput, *, index: int,
                       mode: str) -> tuple[np.ndarray, dict]:
        """The frames and metadata of one finished rollout job."""
        endpoint = ("GET /result/<job_id>/binary" if mode == MODE_GENERATE_ONLY
                    else "GET /result/<job_id>/all")
        if not output.videos_mp4:
            raise BackendResponseError(SERVICE_NAME, endpoint,
                                       "reply holds no video",
                                       job_id=output.job_id)
        metadata = {
            "job_id": output.job_id,
            "rollout_index": index,
            "mode": mode,
            "timing": output.status.get("timing"),
            "videos_in_job": len(output.videos_mp4),
        }
        if mode == MODE_FULL:
            # NovaPlan drops a full-mode rollout without its flow image: the
            # ranking cannot judge it (interop 4.4).
            if not output.flow_images_png:
                raise BackendResponseError(
                    SERVICE_NAME, endpoint,
                    "full-mode job returned no selection-flow image",
                    job_id=output.job_id)
            metadata["selection_flow_image"] = _decode_image(
                output.flow_images_png[0], output.job_id)
        try:
            frames, container_fps = media.decode_mp4(output.videos_mp4[0])
        except ValueError as e:
            raise BackendResponseError(SERVICE_NAME, endpoint,
                                       f"video: {e}",
                                       job_id=output.job_id) from None
        metadata["container_fps"] = container_fps
        return frames, metadata
