"""Loopback fakes of NovaPlan's three GPU services, for the client tests.

Each fake is a `http.server.ThreadingHTTPServer` on 127.0.0.1 with an
ephemeral port, run in a daemon thread, that implements the documented
contract (shared/facts/novaplan-interop.md sections 3-5) on small
synthetic data: a few-frame video of a few dozen pixels, a handful of
tracked points. Nothing here reaches the network.

Every fake records the requests it received (method, path, route, parsed
JSON body) so that a test can assert on field names and defaults, and can
be told to misbehave on a route with a `Fault`: an error status, a raw body
(malformed JSON, a missing field), a slow reply, or a dropped connection.
Each fake also has switches for contract-level failures (a failed job, a
lost job, a missing result).
"""

import base64
import dataclasses as dc
import http.server
import io
import json
import os
import re
import tempfile
import threading
import time
import uuid

import cv2
import numpy as np

# ---------------------------------------------------------------------------
# Synthetic media


def synthetic_frames(num_frames: int = 8, width: int = 64, height: int = 48,
                     seed: int = 0) -> np.ndarray:
    """A T x H x W x 3 RGB video: a seed-coloured background with a white
    square moving right, large flat regions so that lossy codecs keep the
    values close."""
    rng = np.random.default_rng(seed)
    background = rng.integers(40, 200, size=3).astype(np.uint8)
    frames = np.empty((num_frames, height, width, 3), dtype=np.uint8)
    frames[:] = background
    side = max(4, height // 4)
    for t in range(num_frames):
        left = min(width - side, 2 + 2 * t)
        frames[t, 8:8 + side, left:left + side] = 255
    return frames


def mp4_bytes(frames_rgb: np.ndarray, fps: float = 16.0) -> bytes:
    """MP4 (mp4v) bytes of an RGB video, written with cv2.VideoWriter."""
    height, width = frames_rgb.shape[1:3]
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "fake.mp4")
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                 (width, height))
        for frame in frames_rgb:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        with open(path, "rb") as f:
            return f.read()


def decode_mp4_frames(data: bytes) -> np.ndarray:
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "in.mp4")
        with open(path, "wb") as f:
            f.write(data)
        capture = cv2.VideoCapture(path)
        frames = []
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        capture.release()
    return np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)


def png_bytes(image_rgb: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".png", cv2.cvtColor(image_rgb,
                                                   cv2.COLOR_RGB2BGR))
    assert ok
    return buffer.tobytes()


def flow_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A stand-in for the selection-flow overlay: a seed-dependent colour."""
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[..., 0] = (37 * seed + 11) % 256
    image[..., 1] = 128
    image[:, : width // 2, 2] = 255
    return image


def npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


# ---------------------------------------------------------------------------
# The server machinery


@dc.dataclass
class Fault:
    """How a fake misbehaves on one route."""

    # Reply with this status (and `body`) instead of serving the request.
    status: int | None = None
    # The raw reply body; None gives {"detail": "injected fault"}. With
    # status None, the body replaces a normal 200 reply (malformed JSON,
    # a reply missing a field).
    body: bytes | None = None
    content_type: str = "application/json"
    # Seconds to wait before replying (a slow service).
    delay_s: float = 0.0
    # Close the connection without any reply.
    disconnect: bool = False
    # How many requests the fault applies to; None = every request.
    times: int | None = 1


@dc.dataclass
class RecordedRequest:
    method: str
    path: str
    route: str
    body: dict | None


class FakeService:
    """A loopback HTTP server that dispatches to `route_of` / `serve`."""

    def __init__(self):
        self.requests = []
        self._faults = {}
        self._lock = threading.Lock()
        self._server = None
        self._thread = None

    # ---- lifecycle ----

    def start(self) -> "FakeService":
        service = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                service._handle(self, "GET")

            def do_POST(self):
                service._handle(self, "POST")

            def log_message(self, *args):
                pass  # keep test output clean

        self._server = http.server.ThreadingHTTPServer(("127.0.0.1", 0),
                                                       Handler)
        self._server.daemon_threads = True
        # A client that timed out leaves the handler writing to a closed
        # socket; that is expected here, not worth a traceback.
        self._server.handle_error = lambda request, address: None
        self._thread = threading.Thread(target=self._server.serve_forever,
                                        kwargs={"poll_interval": 0.05},
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc_info):
        self.stop()

    @property
    def url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    # ---- test controls ----

    def inject(self, route: str, fault: Fault) -> None:
        with self._lock:
            self._faults[route] = fault

    def requests_to(self, route: str) -> list:
        with self._lock:
            return [r for r in self.requests if r.route == route]

    # ---- dispatch ----

    def route_of(self, method: str, path: str) -> tuple[str, dict]:
        raise NotImplementedError

    def serve(self, route: str, params: dict, body: dict | None):
        """Returns (status, content_type, body bytes[, extra headers])."""
        raise NotImplementedError

    def _take_fault(self, route: str) -> Fault | None:
        with self._lock:
            fault = self._faults.get(route)
            if fault is None:
                return None
            if fault.times is not None:
                fault.times -= 1
                if fault.times <= 0:
                    del self._faults[route]
            return fault

    def _handle(self, handler, method: str) -> None:
        length = int(handler.headers.get("Content-Length") or 0)
        raw = handler.rfile.read(length) if length else b""
        path = handler.path.split("?")[0]
        route, params = self.route_of(method, path)
        try:
            body = json.loads(raw) if raw else None
        except ValueError:
            body = None
        with self._lock:
            self.requests.append(RecordedRequest(method, path, route, body))
        fault = self._take_fault(route)
        if fault is not None:
            if fault.delay_s:
                time.sleep(fault.delay_s)
            if fault.disconnect:
                handler.close_connection = True
                return
            if fault.status is not None or fault.body is not None:
                payload = (fault.body if fault.body is not None else
                           json.dumps({"detail": "injected fault"}).encode())
                self._reply(handler, fault.status or 200,
                            fault.content_type, payload)
                return
        if route == "unknown":
            self._reply(handler, 404, "application/json",
                        json.dumps({"detail": "Not Found"}).encode())
            return
        if method == "POST" and body is None:
            self._reply(handler, 422, "application/json", json.dumps(
                {"detail": "body is not JSON"}).encode())
            return
        status, content_type, payload, *headers = self.serve(route, params,
                                                             body)
        self._reply(handler, status, content_type, payload,
                    headers[0] if headers else {})

    @staticmethod
    def _reply(handler, status: int, content_type: str, payload: bytes,
               headers: dict | None = None) -> None:
        try:
            handler.send_response(status)
            handler.send_header("Content-Type", content_type)
            handler.send_header("Content-Length", str(len(payload)))
            for key, value in (headers or {}).items():
                handler.send_header(key, value)
            handler.end_headers()
            handler.wfile.write(payload)
        except (BrokenPipeError, ConnectionResetError):
            pass


def _json(status: int, payload) -> tuple:
    return status, "application/json", json.dumps(payload).encode()


def _detail(status: int, detail) -> tuple:
    return _json(status, {"detail": detail})


def _missing(body: dict, *names) -> list:
    return [name for name in names if not body.get(name)]


def _validation_error(names) -> tuple:
    # FastAPI's 422 shape.
    return _detail(422, [{"loc": ["body", name], "msg": "Field required",
                          "type": "missing"} for name in names])


# ---------------------------------------------------------------------------
# Video service (interop section 4)


class FakeVideoService(FakeService):
    """The video service: /health, /submit, /status, /result/{id}/..."""

    def __init__(self):
        super().__init__()
        self.health_reply = {
            "status": "ok", "contract_version": 3,
            "wan_full_inline_flow": True, "flow_only_available": True,
            "worker_count": 1, "mode_aware_worker_affinity": True,
            "workers": []}
        # The states a job reports on successive polls; the last one holds.
        self.status_sequence = ["queued", "processing", "completed"]
        # Jobs with these seeds end "failed" instead.
        self.failing_seeds = set()
        # Forget jobs as soon as they are submitted (a restarted server).
        self.forget_jobs = False
        # Put the flow images into /result/{id}/all (else only /flow).
        self.flow_images_in_all = True
        # Serve /result/{id}/flow (else 404).
        self.serve_flow_endpoint = True
        # Videos per job in /result/{id}/binary (>1 gives multipart).
        self.binary_videos_per_job = 1
        self.jobs = {}

    def route_of(self, method, path):
        if method == "GET" and path == "/health":
            return "health", {}
        if method == "POST" and path == "/submit":
            return "submit", {}
        match = re.fullmatch(r"/status/([^/]+)", path)
        if method == "GET" and match:
            return "status", {"job_id": match.group(1)}
        match = re.fullmatch(r"/result/([^/]+)/(all|binary|flow)", path)
        if method == "GET" and match:
            return f"result_{match.group(2)}", {"job_id": match.group(1)}
        return "unknown", {}

    def video_for(self, request: dict) -> np.ndarray:
        return synthetic_frames(
            num_frames=int(request.get("frames", 41)),
            width=int(request.get("width", 1280)),
            height=int(request.get("height", 720)),
            seed=int(request.get("seed", 0)))

    def serve(self, route, params, body):
        if route == "health":
            return _json(200, self.health_reply)
        if route == "submit":
            return self._submit(body)
        job = self.jobs.get(params.get("job_id"))
        if route == "status":
            if job is None:
                return _json(200, {"status": "not_found"})
            with self._lock:
                state = self.status_sequence[min(
                    job["polls"], len(self.status_sequence) - 1)]
                job["polls"] += 1
            if state == "completed" and job["failing"]:
                return _json(200, {"status": "failed",
                                   "error": "CUDA out of memory"})
            job["completed"] = state == "completed"
            reply = {"status": state, "timing": {"total_s": 0.1}}
            if state == "completed":
                reply["video_outputs"] = [{"filename": "wan.mp4",
                                           "subfolder": "", "type": "output"}]
            return _json(200, reply)
        if job is None or not job["completed"]:
            return _detail(404, "job not ready")
        if route == "result_all":
            videos = [] if job["mode"] == "flow_only" else [
                {"filename": "wan.mp4", "subfolder": "",
                 "size_bytes": len(job["mp4"]),
                 "data_base64": base64.b64encode(job["mp4"]).decode()}]
            flows = [{"filename": "flow.png", "subfolder": "",
                      "size_bytes": len(job["png"]),
                      "data_base64": base64.b64encode(job["png"]).decode()}]
            return _json(200, {
                "job_id": params["job_id"], "videos": videos,
                "flow_images": flows if self.flow_images_in_all else []})
        if route == "result_flow":
            if not self.serve_flow_endpoint or job["mode"] == "generate_only":
                return _detail(404, "no flow image")
            return 200, "image/png", job["png"]
        if route == "result_binary":
            if self.binary_videos_per_job == 1:
                return 200, "video/mp4", job["mp4"]
            boundary = f"----VideoBoundary{params['job_id']}"
            parts = []
            for index in range(self.binary_videos_per_job):
                parts.append(
                    f"--{boundary}\r\nContent-Type: video/mp4\r\n"
                    f"Content-Disposition: inline; filename=video_{index}.mp4"
                    f"\r\nX-Video-Index: {index}\r\n\r\n".encode()
                    + job["mp4"] + b"\r\n")
            payload = b"".join(parts) + f"--{boundary}--\r\n".encode()
            return (200, f"multipart/mixed; boundary={boundary}", payload)
        raise AssertionError(route)

    def _submit(self, body):
        mode = body.get("mode", "full")
        if mode not in ("full", "generate_only", "flow_only"):
            return _detail(422, f"unknown mode {mode!r}")
        if mode in ("full", "generate_only") and not body.get(
                "first_frame_base64"):
            return _detail(422, "first_frame_base64 is required")
        if mode == "flow_only" and not (body.get("video_base64")
                                        or body.get("video_filename")):
            return _detail(422, "video_base64 or video_filename is required")
        job_id = uuid.uuid4().hex
        if mode == "flow_only":
            frames = decode_mp4_frames(base64.b64decode(body["video_base64"]))
            video = b""
        else:
            frames = self.video_for(body)
            video = mp4_bytes(frames, fps=float(body.get("fps", 16)))
        png = png_bytes(flow_image(frames.shape[2], frames.shape[1],
                                   int(body.get("seed", 0))))
        if not self.forget_jobs:
            with self._lock:
                self.jobs[job_id] = {
                    "mode": mode, "polls": 0, "completed": False,
                    "mp4": video, "png": png,
                    "failing": int(body.get("seed", 0)) in self.failing_seeds}
        return _json(200, {"job_id": job_id})


# ---------------------------------------------------------------------------
# Object-flow service (interop section 3)


def fake_coords_3d(num_frames: int, num_points: int = 6) -> np.ndarray:
    """Points on a 4 cm grid at 0.5 m that move +1 cm in x per frame."""
    grid = np.stack(np.meshgrid(np.arange(3), np.arange(2)), -1).reshape(-1, 2)
    base = np.zeros((num_points, 3), dtype=np.float32)
    base[:, 0] = 0.04 * grid[:num_points, 0]
    base[:, 1] = 0.04 * grid[:num_points, 1]
    base[:, 2] = 0.5
    steps = np.arange(num_frames, dtype=np.float32)[:, None, None]
    return base[None] + steps * np.array([0.01, 0.0, 0.0], np.float32)


class FakeObjectFlowService(FakeService):
    """The object-flow service: jobs/depth_estimation, jobs/flow_extraction,
    /status/{id}, /result/{id}/<name>, /docs."""

    NUM_POINTS = 6

    def __init__(self):
        super().__init__()
        # What GET /docs answers (NovaPlan accepts 200 or 404).
        self.docs_status = 200
        # Polls a job answers "queued" before it finishes.
        self.polls_before_done = 1
        # Fail jobs of this task ("depth_estimation", "flow_extraction").
        self.failing_tasks = {}
        # Result name -> raw bytes served instead of the real array.
        self.result_overrides = {}
        # Result names the job does not produce (404 + no status flag).
        self.omitted_results = set()
        self.jobs = {}
        # Depth-job ids whose depth is cached (lost on a "restart").
        self.depth_cache = set()

    def forget_depth_cache(self) -> None:
        """Simulates a service restart that loses the cached depths."""
        with self._lock:
            self.depth_cache.clear()

    def route_of(self, method, path):
        if method == "GET" and path == "/docs":
            return "docs", {}
        if method == "POST" and path == "/jobs/depth_estimation":
            return "depth_job", {}
        if method == "POST" and path == "/jobs/flow_extraction":
            return "flow_job", {}
        match = re.fullmatch(r"/status/([^/]+)", path)
        if method == "GET" and match:
            return "status", {"job_id": match.group(1)}
        match = re.fullmatch(r"/result/([^/]+)/([a-z_0-9]+)", path)
        if method == "GET" and match:
            return "result", {"job_id": match.group(1),
                              "name": match.group(2)}
        return "unknown", {}

    def serve(self, route, params, body):
        if route == "docs":
            return self.docs_status, "text/html", b"<html>docs</html>"
        if route == "depth_job":
            return self._submit_depth(body)
        if route == "flow_job":
            return self._submit_flow(body)
        job = self.jobs.get(params["job_id"])
        if route == "status":
            if job is None:
                return _detail(404, "Job not found")
            return _json(200, self._status(params["job_id"], job))
        if job is None or job["status"] != "completed":
            return _detail(404, "Not ready")
        data = job["results"].get(params["name"])
        if not data:
            return _detail(404, f"{params['name']} not available")
        content_type = ("image/png" if params["name"] == "flow"
                        else "application/octet-stream")
        return 200, content_type, data

    def _status(self, job_id, job):
        with self._lock:
            job["polls"] += 1
            if job["status"] == "queued" and (job["polls"]
                                              > self.polls_before_done):
                job["status"] = job["final_status"]
                if job["final_status"] == "completed" and job[
                        "task"] == "depth_estimation":
                    self.depth_cache.add(job_id)
        reply = {"status": job["status"], "timing": {"prepare_s": 0.0,
                                                     "total_s": 0.1},
                 "error": job.get("error")}
        if job["status"] == "completed":
            for name, data in job["results"].items():
                if data and name not in ("coords_3d", "visibilities"):
                    reply[f"has_{'flow_image' if name == 'flow' else name}"] \
                        = True
            if "coords_3d" in job["results"]:
                reply["has_coords_3d"] = True
                reply["object_flow_evaluation"] = {
                    "valid": True, "should_switch_to_hand": False,
                    "flow_switch_theta_deg": 45.0, "max_rotation_deg": 0.0,
                    "reason": "object flow valid"}
        return reply

    def _new_job(self, task, final_status="completed", error=None,
                 results=None):
        job_id = str(uuid.uuid4())
        with self._lock:
            self.jobs[job_id] = {"task": task, "status": "queued", "polls": 0,
                                 "final_status": final_status,
                                 "error": error, "results": results or {}}
        return _json(200, {"status": "queued", "job_id": job_id})

    def _submit_depth(self, body):
        missing = _missing(body, "video_mp4_base64", "depth_prior_base64",
                           "intrinsics")
        if missing:
            return _validation_error(missing)
        if len(body["intrinsics"]) != 4:
            return _detail(422, "intrinsics must have 4 values")
        if body.get("valid_depth_min", 0.6) >= body.get("valid_depth_max",
                                                        6.0):
            return _detail(422, "valid_depth_min must be less than "
                                "valid_depth_max")
        prior = cv2.imdecode(np.frombuffer(
            base64.b64decode(body["depth_prior_base64"]), np.uint8),
            cv2.IMREAD_UNCHANGED)
        self.last_depth_prior = prior
        if "depth_estimation" in self.failing_tasks:
            return self._new_job("depth_estimation", "failed",
                                 self.failing_tasks["depth_estimation"])
        results = {"depth_video": mp4_bytes(synthetic_frames(2))} if body.get(
            "return_depth_video", True) else {}
        return self._new_job("depth_estimation", results=results)

    def _submit_flow(self, body):
        missing = _missing(body, "video_mp4_base64", "intrinsics",
                           "mask_prompt")
        if missing:
            return _validation_error(missing)
        sources = [body.get(name) is not None for name in (
            "depth_npy_base64", "depth_source_job_id",
            "depth_video_mp4_base64")]
        if sum(sources) != 1:
            return _detail(422, [{"msg": "Value error, provide exactly one "
                                         "depth source"}])
        source_job = body.get("depth_source_job_id")
        if source_job is not None and source_job not in self.depth_cache:
            return self._new_job(
                "flow_extraction", "failed",
                f"Could not resolve depth. Job ID {source_job} not found in "
                f"cache. Run depth estimation first.")
        if "flow_extraction" in self.failing_tasks:
            return self._new_job("flow_extraction", "failed",
                                 self.failing_tasks["flow_extraction"])
        frames = decode_mp4_frames(base64.b64decode(body["video_mp4_base64"]))
        if body.get("depth_npy_base64") is not None:
            self.last_uploaded_depth = np.load(io.BytesIO(base64.b64decode(
                body["depth_npy_base64"])), allow_pickle=False)
        return self._new_job("flow_extraction",
                             results=self._flow_results(frames, body))

    def _flow_results(self, frames, body):
        num_frames, height, width = frames.shape[:3]
        fx, fy, cx, cy = body["intrinsics"]
        coords = fake_coords_3d(num_frames, self.NUM_POINTS)
        visibilities = np.ones((num_frames, self.NUM_POINTS), dtype=bool)
        visibilities[-1, 0] = False
        query_points = np.concatenate(
            [np.zeros((self.NUM_POINTS, 1), np.float32), coords[0]], axis=1)
        # The tracker's inference grid: half the video's size.
        small_h, small_w = height // 2, width // 2
        depths = np.full((num_frames, small_h, small_w), 0.5, np.float32)
        depths[:, 0, 0] = 0.0  # a hole
        K = np.array([[fx / 2, 0, cx / 2], [0, fy / 2, cy / 2], [0, 0, 1]],
                     np.float32)
        mask = np.zeros((num_frames, height, width), np.float32)
        mask[:, 8:20, 4:30] = 1.0
        results = {"coords_3d": npy(coords), "visibilities": npy(
            visibilities)}
        if body.get("return_auxiliary_arrays"):
            results.update(
                query_points=npy(query_points), depths=npy(depths),
                video_npy=npy(frames.astype(np.float32) / 255.0),
                intrinsics=npy(np.repeat(K[None], num_frames, axis=0)),
                extrinsics=npy(np.repeat(np.eye(4, dtype=np.float32)[None],
                                         num_frames, axis=0)),
                mask_orig=npy(mask),
                mask_scaled=npy(mask[:, ::2, ::2].copy()))
        if body.get("return_flow_image", True):
            results["flow"] = png_bytes(flow_image(width, height))
        for name in self.omitted_results:
            results.pop(name, None)
        results.update(self.result_overrides)
        return results


# ---------------------------------------------------------------------------
# Hand-flow service (interop section 5)

HAMER_FINGERS = ("thumb", "index", "middle", "ring", "pinky")
HAMER_JOINTS = ("mcp", "pip", "dip", "tip")


def fake_hand_keypoints(frame_index: int, hand_id: int = 0,
                        is_right: bool = True) -> np.ndarray:
    """21 x 3 keypoints in HaMeR's order, every one distinct: joint j sits
    at x = 0.01 j (+ a per-frame shift), in front of the camera."""
    joints = np.arange(21, dtype=np.float64)
    keypoints = np.stack([0.01 * joints + 0.002 * frame_index + 0.1 * hand_id,
                          0.005 * joints - 0.02,
                          0.5 + 0.001 * joints], axis=1)
    if not is_right:
        keypoints[:, 0] *= -1.0
    return keypoints


class FakeHandFlowService(FakeService):
    """The hand-flow service: GET /health, POST /predict."""

    def __init__(self):
        super().__init__()
        # frame index -> [(hand_id, is_right)]; the default is one right
        # hand in every frame.
        self.hands_for_frame = lambda frame_index: [(0, True)]
        # "keypoints_3d" (the server's reply) or "fingers" (only the named
        # joints, as older replies would be read).
        self.semantic_style = "keypoints_3d"
        self.health_ok = True
        self.last_frames = None

    def route_of(self, method, path):
        if method == "GET" and path == "/health":
            return "health", {}
        if method == "POST" and path == "/predict":
            return "predict", {}
        return "unknown", {}

    def serve(self, route, params, body):
        if route == "health":
            return _json(200, {"ok": self.health_ok,
                               "service": "novaplan-hand-flow",
                               "backend": "hamer", "hamer_dir": "/x",
                               "runtime_loaded": True,
                               "default_body_detector": "vitdet"})
        video = body.get("rgb_videob64") or body.get("rgb_video_b64")
        if not video:
            return _validation_error(["rgb_videob64"])
        if body.get("max_frames", -1) == 0:
            return _detail(422, "max_frames must be -1 or greater than 0")
        try:
            frames = np.load(io.BytesIO(base64.b64decode(video)),
                             allow_pickle=False)
        except Exception as e:
            return _detail(400, f"Could not decode rgb_videob64 as numpy "
                                f"array: {e}")
        if frames.ndim != 4 or frames.shape[-1] != 3:
            return _detail(400, f"Expected video shape (T,H,W,3), got "
                                f"{frames.shape}")
        self.last_frames = frames
        height, width = frames.shape[1:3]
        intrinsics = body.get("camera_intrinsics", body.get("intrinsics"))
        if intrinsics is None:
            focal = 0.8 * max(width, height)
            K = [[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]]
        elif np.shape(intrinsics) == (4,):
            fx, fy, cx, cy = intrinsics
            K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        else:
            return _detail(400, f"camera_intrinsics has unsupported shape: "
                                f"{np.shape(intrinsics)}")
        stride = int(body.get("stride", 1))
        local_frames = range(0, frames.shape[0], stride)
        if body.get("max_frames", -1) > 0:
            local_frames = list(local_frames)[:body["max_frames"]]
        meshes = []
        for frame_index in local_frames:
            for hand_id, is_right in self.hands_for_frame(frame_index):
                meshes.append(self._mesh(frame_index, hand_id, is_right, K))
        return _json(200, {
            "ok": True, "out_folder": body.get("out_folder"),
            "num_frames": int(frames.shape[0]),
            "real_meshes": meshes if body.get("return_mesh_arrays", True)
            else [],
            "timing": {"total_s": 0.01}})

    def _mesh(self, frame_index, hand_id, is_right, K):
        keypoints = fake_hand_keypoints(frame_index, hand_id, is_right)
        fingers = {
            finger: {joint: keypoints[1 + 4 * f + j].tolist()
                     for j, joint in enumerate(HAMER_JOINTS)}
            for f, finger in enumerate(HAMER_FINGERS)}
        semantic = {"frame": "cam", "wrist": keypoints[0].tolist(),
                    "fingers": fingers, "index_tip": keypoints[8].tolist()}
        if self.semantic_style == "keypoints_3d":
            semantic["keypoints_3d"] = keypoints.tolist()
        vertices = keypoints[:10] + 0.001
        return {
            "frame_idx": frame_index, "hand_id": hand_id,
            "is_right": is_right, "vertices": vertices.tolist(),
            "verts_cam": vertices.tolist(),
            "faces": [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5]],
            "semantic_xyz": semantic, "semantic_xyz_weak": semantic,
            "cam_t": [0.0, 0.0, 0.5], "t_pnp": [0.0, 0.0, 0.5],
            "t_weak": [0.0, 0.0, 0.5], "R_pnp": np.eye(3).tolist(),
            "ok_pnp": True, "pnp_reprojection_error": 0.5,
            "K_REAL": K, "K_WEAK": K}
