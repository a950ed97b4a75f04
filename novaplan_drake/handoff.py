"""NovaPlan's observation handoff: this project as NovaPlan's robot side.

    novaplan handoff --run-dir RUN [--observation-dir OBS] \\
        [--scenario FILE] [--scenario-name NAME]

The public NovaPlan planner plans but commands no robot. In its `online`
execution context it hands every step to an "external system" through files
(shared/facts/novaplan-interop.md sections 1 and 2, the contract this
module follows): it writes `<RUN>/step_NNN/observation_request*.json`,
naming a `relative_ee_transforms.npy` and its SHA-256, then waits for an
RGB-D bundle and a READY marker echoing the request's `request_id` in
`<OBS>/<observation_id>/`. This module is that external system, driving
the project's Drake diagram (the simulated station by default, the FR3 over
LCM with a hardware scenario):

1. Initial observation. At start-up it captures the camera and writes
   NovaPlan's input sample (interop 1.5): `<SAMPLE>/step_001/start.png`,
   `start_depth.png` (uint16, depth / depth_scale, 0 = no depth) and
   `config.json` (intrinsics + depth_scale). Run NovaPlan with
   `--input_frame <SAMPLE>/step_001/start.png --sample_root <SAMPLE>`.
2. Requests. It polls `<RUN>/step_*/observation_request*.json` (normal
   `observation_request.json` and recovery
   `observation_request_<id>.json`) and serves those with status
   `awaiting_external_execution` that it has not answered yet.
3. Checks. The transforms file must exist and match the request's SHA-256
   (checked again for `transforms_grace_seconds` before giving up, in case
   it is still being written) and follow the convention of interop 2.2
   (float64 K x 4 x 4, entry 0 the identity).
4. Grounding to the robot (interop 2.4). The camera-frame deltas become
   base-frame (here world-frame W: the FR3's base is the world origin) end
   effector poses X_WE[k] = X_WC delta[k] X_CW X_WE[k-1], with X_WC the
   camera pose the station reports (on hardware the scenario's hand-eye
   calibration). Frame indices (relative_ee_frame_indices.npy) / fps give
   the times, stretched where needed to stay under `max_tcp_speed` and
   `max_tcp_rotational_speed`.
5. The grasp policy (NovaPlan emits no gripper signal, interop 2.2/10.9).
   When `execution_step.json` says `selected_flow: object` (or hand flow
   not in `non_prehensile` mode, whose motion after contact is the
   object's), the deltas are the track object's motion, so the gripper
   must hold it first: the handoff segments the current RGB frame by the
   colour named in `metadata.track_object` (EmbeddedSegmenter colour mode,
   e.g. "red block"), lifts the masked depth to a cloud in W, proposes
   antipodal grasps (AntipodalGraspProposer; grasp frame = the gripper's
   TCP frame) and takes the top-scored grasp that is reachable: a
   collision-free IK solution at the grasp and IK at samples of the whole
   path from it (of the two equivalent half-turn grasps, the one nearer the
   current wrist angle first). The motion is then: transit and approach to
   the grasp with the gripper open to the object's width plus
   `approach_margin` a side (a grasp seen from one view is off by
   millimetres), close (hold `close_dwell` s), follow the flow, open
   (hold `open_dwell` s), lift `retreat_height` m. In `non_prehensile`
   hand flow the closed gripper follows the fingertip: the path starts at
   the first hand pose's contact point (hand_pose_track.npz) with the
   current TCP orientation. Without an
   execution_step.json (or a track to use) the path starts at the current
   TCP pose with the gripper unchanged, as interop 2.4 describes.
6. Execution. The GroundedMotion goes to the diagram's MotionSource
   (collision-free transit, approach, tracking); the driver advances the
   simulator until the source reports done or failed, lets the arm settle
   and the camera take fresh frames, then captures.
7. The bundle (interop 1.3), every file written to a temporary name and
   renamed: `rgb.png` (8-bit RGB), `depth.npy` (float32 metres, H x W,
   0 where the sensor has no depth), `config.json` (`intrinsics` {fx, fy,
   cx, cy, width, height}, `depth_scale`, and extras NovaPlan ignores:
   camera pose, capture time), a `handoff_report.json` (what was done, for
   people and tests), and last `READY`: {"request_id": <echoed>,
   "observation_id", "status", "reason", ...}.

Errors never strand the planner. A request whose JSON does not parse is
retried at the next polls (NovaPlan writes it non-atomically) with one log
line. One without a usable `request_id` or `observation_id` cannot be
answered (READY must echo the id) and is logged once. A missing or
mismatched transforms file, a malformed transforms array, or no reachable
grasp is answered (`on_error="answer"`, the default) with the unchanged
current observation and READY status "not_executed" with the reason: the
contract has no failure form, READY's other keys are ignored by NovaPlan,
and an honest unchanged observation lets its verification and recovery go
on instead of waiting out --observation_wait_seconds. `on_error="skip"`
logs and leaves the request unanswered instead. A motion the MotionSource
refuses or that fails midway is answered with status "failed" and the
observation as it is. Requests already answered (their inbox's READY
echoes their id), consumed (`observation_consumed`), or superseded (an
awaiting request with a later `requested_at` exists: NovaPlan waits on one
request at a time) are skipped with a log line; `max_request_age`
makes old awaiting requests (of a planner that has given up) stale.

The motion stack (control_stack.AddMotionSourceStack) is MotionSource
plus what the hardware needs: the safety filters, gravity compensated once,
position mode. Perception, grasp selection and the source's planning run between
(or inside) diagram steps: on hardware the driver holds the arm meanwhile.
"""

import dataclasses as dc
import datetime
import json
import logging
import os
import re
import threading
import time
from pathlib import Path

import cv2
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder

from novaplan_drake.control_stack import AddMotionSourceStack
from novaplan_drake.diff_ik_source import (
    StepCommand,
    pose_error,
    solve_pose_ik,
)
from novaplan_drake.grounding.errors import GroundingError
from novaplan_drake.grounding.transforms import (
    RELATIVE_EE_FRAME_INDICES_FILENAME,
    camera_deltas_to_world,
    load_relative_ee_transforms,
    sha256_of_file,
)
from novaplan_drake.motion_source import MotionReport, MotionSourceConfig
from novaplan_drake.planning.transit import solve_collision_free_ik
from novaplan_drake.scenario import Scenario
from novaplan_drake.types import (
    GripperSchedule,
    GroundedMotion,
    MotionSourceKind,
    MotionStatus,
    Observation,
)

_logger = logging.getLogger(__name__)

# ----- the contract's names (interop sections 1 and 2) -----

REQUEST_FILENAME = "observation_request.json"
REQUEST_GLOB = "step_*/observation_request*.json"
AWAITING_STATUS = "awaiting_external_execution"
CONSUMED_STATUS = "observation_consumed"
RGB_FILENAME = "rgb.png"
DEPTH_FILENAME = "depth.npy"
CONFIG_FILENAME = "config.json"
READY_FILENAME = "READY"
REPORT_FILENAME = "handoff_report.json"
EXECUTION_STEP_FILENAME = "execution_step.json"
DEFAULT_OBSERVATION_DIRNAME = "external_observations"
DEFAULT_SAMPLE_DIRNAME = "handoff_sample"
START_RGB_FILENAME = "start.png"
START_DEPTH_FILENAME = "start_depth.png"
# NovaPlan's DEFAULT_OBSERVATION_DEPTH_SCALE_M: metres per depth PNG unit.
DEPTH_SCALE_M = 0.001
# Ids may hold these characters only (interop 1.1).
_ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]+$")
# step_NNN or step_NNN_recovery_AAA.
_OBSERVATION_ID_PATTERN = re.compile(r"^step_(\d+)(?:_recovery_(\d+))?$")

# What READY's "status" says.
EXECUTED = "executed"  # the motion ran to its end
FAILED = "failed"  # the motion source refused or aborted it
NOT_EXECUTED = "not_executed"  # the request could not be executed
OBSERVED = "observed"  # nothing to execute (no transforms named)


class HandoffError(Exception):
    """A request that cannot be executed, with the reason (answered as
    not_executed)."""


class RequestNotReadable(HandoffError):
    """The request file is not (yet) a JSON object: retried later."""


class MalformedRequest(HandoffError):
    """A request with a bad field; `request_id` and `inbox` are set when
    they are usable, so that it can still be answered."""

    def __init__(self, message, request_id=None, observation_id=None,
                 inbox=None, status=None):
        super().__init__(message)
        self.request_id = request_id
        self.observation_id = observation_id
        self.inbox = inbox
        self.status = status


class TransformsNotReady(HandoffError):
    """The transforms file is missing or does not match its SHA-256 (it may
    still be arriving: retried for the grace period)."""


# ----- requests -----


@dc.dataclass(frozen=True)
class ObservationRequest:
    """One parsed observation_request*.json (interop 1.2)."""

    path: Path
    status: str
    step: int
    observation_id: str
    request_id: str
    relative_ee_transforms: Path | None
    relative_ee_transforms_sha256: str | None
    write_bundle_to: Path
    requested_at: str
    raw: dict

    @property
    def is_recovery(self) -> bool:
        return "_recovery_" in self.observation_id

    def requested_at_seconds(self) -> float:
        """requested_at as POSIX seconds (the file's mtime if unparsable)."""
        try:
            return datetime.datetime.fromisoformat(
                self.requested_at).timestamp()
        except (TypeError, ValueError):
            return self.path.stat().st_mtime


def _expected_request_filename(observation_id: str) -> str:
    match = _OBSERVATION_ID_PATTERN.match(observation_id)
    if match and match.group(2) is None:
        return REQUEST_FILENAME
    return f"observation_request_{observation_id}.json"


def parse_observation_request(path, observation_root=None
                              ) -> ObservationRequest:
    """Reads and checks one request file.

    Raises RequestNotReadable when the file is not a JSON object (NovaPlan
    writes it non-atomically: try again later) and MalformedRequest naming
    the bad field otherwise. `observation_root` (OBS) supplies the inbox
    when `write_bundle_to` is missing.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise RequestNotReadable(f"{path}: not readable JSON yet ({error})")
    if not isinstance(data, dict):
        raise RequestNotReadable(f"{path}: holds a {type(data).__name__}, "
                                 f"not a JSON object")
    request_id = data.get("request_id")
    if not isinstance(request_id, str) or not request_id.strip():
        raise MalformedRequest(f"{path}: request_id must be a non-empty "
                               f"string, got {request_id!r}")
    observation_id = data.get("observation_id")
    if not (isinstance(observation_id, str)
            and _ID_PATTERN.match(observation_id)):
        raise MalformedRequest(
            f"{path}: observation_id must be a string of [A-Za-z0-9_-], got "
            f"{observation_id!r}", request_id=request_id)
    inbox_text = data.get("write_bundle_to")
    if isinstance(inbox_text, str) and inbox_text.strip():
        inbox = Path(inbox_text)
    elif observation_root is not None:
        inbox = Path(observation_root) / observation_id
    else:
        inbox = None

    status = data.get("status")

    def malformed(message):
        return MalformedRequest(f"{path}: {message}", request_id=request_id,
                                observation_id=observation_id, inbox=inbox,
                                status=status)

    if inbox is None:
        raise malformed("write_bundle_to is missing and no observation "
                        "directory is known")
    expected = _expected_request_filename(observation_id)
    if path.name != expected:
        raise malformed(f"observation_id {observation_id!r} belongs in a "
                        f"file named {expected}, not {path.name}")
    if not isinstance(status, str):
        raise malformed(f"status must be a string, got {status!r}")
    step = data.get("step")
    if isinstance(step, bool) or not isinstance(step, int) or step < 1:
        raise malformed(f"step must be a positive integer, got {step!r}")
    match = _OBSERVATION_ID_PATTERN.match(observation_id)
    if match and int(match.group(1)) != step:
        raise malformed(f"observation_id {observation_id!r} does not "
                        f"belong to step {step}")
    transforms = data.get("relative_ee_transforms")
    digest = data.get("relative_ee_transforms_sha256")
    if transforms is not None and not (isinstance(transforms, str)
                                       and transforms.strip()):
        raise malformed(f"relative_ee_transforms must be a path or null, "
                        f"got {transforms!r}")
    if transforms is not None:
        if not (isinstance(digest, str)
                and re.fullmatch(r"[0-9a-fA-F]{64}", digest)):
            raise malformed(f"relative_ee_transforms_sha256 must be 64 hex "
                            f"digits, got {digest!r}")
        transforms = Path(transforms)
        if not transforms.is_absolute():
            # The contract says absolute; a relative one is read from the
            # request's folder rather than from wherever we were started.
            transforms = path.parent / transforms
    return ObservationRequest(
        path=path, status=status, step=step, observation_id=observation_id,
        request_id=request_id, relative_ee_transforms=transforms,
        relative_ee_transforms_sha256=(digest.lower() if transforms
                                       else None),
        write_bundle_to=inbox, requested_at=str(data.get("requested_at",
                                                         "")),
        raw=data)


def find_request_files(run_dir) -> list:
    """The request files under RUN (normal and recovery), sorted."""
    return sorted(Path(run_dir).glob(REQUEST_GLOB))


def read_ready_marker(inbox) -> dict | None:
    """The inbox's READY as a dict, or None when missing or unparsable."""
    try:
        data = json.loads((Path(inbox) / READY_FILENAME).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


# ----- the execution step -----


@dc.dataclass(frozen=True)
class ExecutionStep:
    """What to execute for a request (interop section 2)."""

    deltas_C: np.ndarray  # K x 4 x 4, camera frame, delta[0] = I
    frame_indices: np.ndarray  # K int64, strictly increasing
    selected_flow: str  # "object", "hand" or "unknown"
    track_object: str
    grounding_mode: str
    hand_poses_C: np.ndarray | None  # K x 4 x 4 absolute hand poses
    summary_path: Path | None
    notes: tuple = ()

    @property
    def grasps_track_object(self) -> bool:
        """The policy of the module notes (step 5)."""
        if self.selected_flow == "object":
            return True
        return (self.selected_flow == "hand"
                and self.grounding_mode != "non_prehensile")


def check_transforms_file(request: ObservationRequest) -> None:
    """Raises TransformsNotReady when the file is missing or its SHA-256
    differs from the request's."""
    path = request.relative_ee_transforms
    if not path.is_file():
        raise TransformsNotReady(
            f"relative_ee_transforms file not found: {path}")
    digest = sha256_of_file(path)
    if digest != request.relative_ee_transforms_sha256:
        raise TransformsNotReady(
            f"SHA-256 mismatch for {path}: the request says "
            f"{request.relative_ee_transforms_sha256}, the file is {digest}")


def _load_json_object(path: Path):
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise HandoffError(f"{path} is not readable JSON: {error}")
    if not isinstance(data, dict):
        raise HandoffError(f"{path} is not a JSON object")
    return data


def load_execution_step(request: ObservationRequest) -> ExecutionStep:
    """The checked transforms, frame indices and step summary.

    Call check_transforms_file first. The frame indices and
    execution_step.json are read from the transforms file's folder (the
    execution_step folder, wherever the request points); both are
    optional. Raises HandoffError naming the problem.
    """
    path = request.relative_ee_transforms
    try:
        deltas = load_relative_ee_transforms(path)
    except GroundingError as error:
        raise HandoffError(f"malformed relative_ee_transforms: {error}")
    count = deltas.shape[0]
    notes = []
    folder = path.parent
    frame_indices = np.arange(count, dtype=np.int64)
    indices_path = folder / RELATIVE_EE_FRAME_INDICES_FILENAME
    if indices_path.is_file():
        try:
            indices = np.load(indices_path, allow_pickle=False)
        except ValueError as error:
            indices = None
            notes.append(f"ignored {indices_path.name}: {error}")
        if indices is not None:
            indices = np.asarray(indices).reshape(-1)
            if (indices.size == count and np.all(np.isfinite(indices))
                    and np.all(np.diff(indices) > 0)):
                frame_indices = indices.astype(np.int64)
            else:
                notes.append(f"ignored {indices_path.name}: shape "
                             f"{indices.shape} is not {count} increasing "
                             f"indices")
    else:
        notes.append("no frame indices: one frame per entry")
    summary_path = folder / EXECUTION_STEP_FILENAME
    selected_flow, track_object, mode, hand_poses = "unknown", "", "", None
    if summary_path.is_file():
        summary = _load_json_object(summary_path)
        flow = summary.get("selected_flow")
        selected_flow = flow if flow in ("object", "hand") else "unknown"
        metadata = summary.get("metadata")
        metadata = metadata if isinstance(metadata, dict) else {}
        track_object = str(metadata.get("track_object") or "").strip()
        mode = str(metadata.get("grounding_mode") or "").strip()
        if selected_flow == "hand":
            hand_poses = _load_hand_poses(summary, count, notes)
    else:
        summary_path = None
        notes.append("no execution_step.json: the path starts at the "
                     "current TCP pose")
    return ExecutionStep(
        deltas_C=deltas, frame_indices=frame_indices,
        selected_flow=selected_flow, track_object=track_object,
        grounding_mode=mode, hand_poses_C=hand_poses,
        summary_path=summary_path, notes=tuple(notes))


def _load_hand_poses(summary: dict, count: int, notes: list):
    """hand_pose_track.npz's `hand_poses` when it matches the deltas."""
    paths = summary.get("artifact_paths")
    paths = paths if isinstance(paths, dict) else {}
    name = paths.get("hand_poses_input")
    if not isinstance(name, str) or not Path(name).is_file():
        notes.append("no hand pose track: the path starts at the current "
                     "TCP pose")
        return None
    try:
        with np.load(name, allow_pickle=False) as archive:
            poses = np.asarray(archive["hand_poses"], dtype=np.float64)
    except (OSError, KeyError, ValueError) as error:
        notes.append(f"ignored the hand pose track {name}: {error}")
        return None
    if poses.shape != (count, 4, 4) or not np.all(np.isfinite(poses)):
        notes.append(f"ignored the hand pose track {name}: shape "
                     f"{poses.shape}, expected {(count, 4, 4)}")
        return None
    return poses


# ----- the motion -----


@dc.dataclass
class HandoffConfig:
    """Settings of the handoff (protocol, timing, grasping)."""

    # How often the run directory is polled, wall seconds.
    poll_seconds: float = 0.25
    # NovaPlan's --fps: a frame index over it is seconds of the video.
    fps: float = 16.0
    # The flow's path is slowed down (never sped up) to stay under these.
    max_tcp_speed: float = 0.15  # m/s
    max_tcp_rotational_speed: float = 0.8  # rad/s
    # Holds at the grasp while the gripper closes, and at the end while it
    # opens, s; then the TCP lifts this far along world z, m.
    close_dwell: float = 1.0
    open_dwell: float = 0.8
    retreat_height: float = 0.10
    retreat_speed: float = 0.1  # m/s (average)
    # The commanded opening when holding (the driver's force limit does the
    # squeezing), m.
    closed_opening: float = 0.0
    # After the motion, let the arm settle and the camera deliver fresh
    # frames before capturing, s of diagram time.
    settle_time: float = 0.4
    # A motion that is not done or failed this long past its duration is
    # abandoned (the arm holds where it is), s of diagram time.
    motion_timeout_margin: float = 30.0
    # A missing or mismatched transforms file is checked again this long
    # before the request is answered as not executed, wall seconds.
    transforms_grace_seconds: float = 2.0
    # "answer": a request that cannot be executed is answered with the
    # current observation and READY status not_executed; "skip": logged
    # and left unanswered.
    on_error: str = "answer"
    # Requests older than this (requested_at) are stale and skipped, s
    # (None: no limit).
    max_request_age: float | None = None
    # Grasping: fewer masked pixels with depth than this is "not seen".
    min_object_pixels: int = 30
    # Candidates the proposer returns (best first) and path poses checked
    # with IK for each.
    max_grasp_candidates: int = 10
    reachability_samples: int = 5
    # The masks are eroded by this many pixels (depth at silhouettes mixes
    # object and background).
    mask_erosion_px: int = 2
    # Stride of the scene cloud's pixels (the grasp's collision check).
    scene_stride: int = 2
    # The gripper approaches with at least this much free space on each
    # side of the object (more than the proposer's pre-grasp margin, within
    # the stroke): a grasp estimated from one view is off by millimetres,
    # and a pad that lands on the object's edge pushes it away. Closing
    # then centres the object between the pads, m.
    approach_margin: float = 0.012
    max_opening: float = 0.085

    def validate(self) -> None:
        if self.on_error not in ("answer", "skip"):
            raise ValueError(f"HandoffConfig.on_error must be 'answer' or "
                             f"'skip', got {self.on_error!r}")
        for name in ("poll_seconds", "fps", "max_tcp_speed",
                     "max_tcp_rotational_speed", "retreat_speed",
                     "open_dwell"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HandoffConfig.{name} must be positive, "
                                 f"got {getattr(self, name)}")
        if not self.close_dwell >= 0.2:
            # The gripper is told to close 0.1 s into the hold.
            raise ValueError(f"HandoffConfig.close_dwell must be at least "
                             f"0.2 s, got {self.close_dwell}")


def _as_rigid_transform(matrix: np.ndarray) -> RigidTransform:
    # Products of many deltas drift off SO(3) by rounding; project back.
    return RigidTransform(RotationMatrix.ProjectToRotationMatrix(
        matrix[:3, :3]), matrix[:3, 3])


def _retime(times: np.ndarray, poses, config: HandoffConfig) -> np.ndarray:
    """Stretches `times` (from 0) so the pose path stays under the speeds."""
    stretch = 1.0
    for i in range(1, len(poses)):
        dt = times[i] - times[i - 1]
        translation, rotation = pose_error(poses[i - 1], poses[i])
        stretch = max(stretch, translation / (dt * config.max_tcp_speed),
                      rotation / (dt * config.max_tcp_rotational_speed))
    return times * stretch


@dc.dataclass(frozen=True)
class GraspChoice:
    """The grasp the handoff selected, and how it chose."""

    X_WG: RigidTransform  # the TCP's pose at the grasp
    pregrasp_opening: float
    width: float
    score: float
    candidate_index: int
    num_candidates: int
    num_object_pixels: int
    rejected: tuple = ()  # why better-scored candidates were not taken

    def to_dict(self) -> dict:
        return {"X_WG": _pose_dict(self.X_WG),
                "pregrasp_opening_m": self.pregrasp_opening,
                "width_m": self.width, "score": self.score,
                "candidate_index": self.candidate_index,
                "num_candidates": self.num_candidates,
                "num_object_pixels": self.num_object_pixels,
                "rejected": list(self.rejected)}


def build_grounded_motion(motion_id: int, step: ExecutionStep,
                          X_WC: RigidTransform, X_WE_start: RigidTransform,
                          config: HandoffConfig, *,
                          grasp: GraspChoice | None = None,
                          gripper_opening: float = 0.085,
                          source=MotionSourceKind.OBJECT
                          ) -> GroundedMotion:
    """The GroundedMotion of a step, from X_WE_start (the grasp's X_WG when
    grasping).

    X_WE[k] = X_WC delta[k] X_CW X_WE[k-1] (interop 2.4). With a grasp:
    hold while closing, the flow, hold while opening, lift; otherwise the
    flow alone at a constant opening.
    """
    deltas_W = camera_deltas_to_world(step.deltas_C, X_WC)
    path = [X_WE_start.GetAsMatrix4()]
    for delta_W in deltas_W[1:]:
        path.append(delta_W @ path[-1])
    path = [_as_rigid_transform(matrix) for matrix in path]
    # Frame index / fps is the video's time; slowed where it is too fast.
    times = _retime((step.frame_indices - step.frame_indices[0]).astype(
        float) / config.fps, path, config)
    if grasp is None:
        gripper = GripperSchedule(np.zeros(1), np.array([gripper_opening]))
        return GroundedMotion(
            id=motion_id, source=MotionSourceKind(source), valid=True,
            times=times, X_WE=tuple(path), gripper=gripper,
            quality={"flow_duration": float(times[-1])})
    # Close at the grasp (a tenth of a second in, so the transit and the
    # approach see the pre-grasp opening), hold, then follow the flow.
    all_times = [0.0]
    all_poses = [path[0]]
    start = config.close_dwell
    for time_k, pose in zip(times, path):
        all_times.append(start + time_k)
        all_poses.append(pose)
    release = all_times[-1]
    all_times.append(release + config.open_dwell)
    all_poses.append(path[-1])
    if config.retreat_height > 0:
        lift_duration = max(config.retreat_height / config.retreat_speed,
                            0.5)
        steps = max(int(np.ceil(lift_duration / 0.05)), 1)
        p_end = path[-1].translation()
        for i in range(1, steps + 1):
            f = i / steps
            s = f ** 3 * (10 - 15 * f + 6 * f ** 2)  # minimum jerk
            all_times.append(all_times[-1] + lift_duration / steps)
            all_poses.append(RigidTransform(
                path[-1].rotation(),
                p_end + [0.0, 0.0, s * config.retreat_height]))
    gripper = GripperSchedule(
        np.array([0.0, 0.1, release]),
        np.array([grasp.pregrasp_opening, config.closed_opening,
                  grasp.pregrasp_opening]))
    return GroundedMotion(
        id=motion_id, source=MotionSourceKind(source), valid=True,
        times=np.array(all_times), X_WE=tuple(all_poses), gripper=gripper,
        quality={"flow_duration": float(times[-1]),
                 "flow_start_time": float(start),
                 "release_time": float(release)})


# ----- the diagram -----


@dc.dataclass(frozen=True)
class ExecutionOutcome:
    """What the diagram did with one GroundedMotion."""

    status: MotionStatus
    reason: str
    report: MotionReport
    X_WE_before: RigidTransform  # measured TCP before the motion
    X_WE_after: RigidTransform  # measured TCP after it (and the settling)
    sim_seconds: float
    wall_seconds: float
    # Measured samples while it ran: (time from the start, phase, gripper
    # opening, TCP position), one per chunk.
    trace: tuple = ()


class HandoffStation:
    """The Drake diagram the handoff drives: station + motion source stack.

    Simulated by default; a scenario with `hardware: true` builds the
    hardware station, runs in real time and initializes from the measured
    state (InitializeWithMeasuredState). Everything here reads the
    station's exported ports only (measured state, images, camera pose).

    For loopback tests in the style of Drake's hardware_sim, `lcm` (e.g.
    DrakeLcm("memq://")) replaces the hardware scenario's buses and is
    pumped by this diagram, and `simulated_hardware=True` adds the
    simulated FR3, gripper and camera that speak the same LCM messages
    (simulated_hardware.MakeSimulatedHardware, the subsystem
    "simulated_hardware", ground truth for tests only); the diagram then
    runs as fast as it can unless `realtime_rate` says otherwise.
    """

    def __init__(self, scenario: Scenario, *, camera_name: str | None = None,
                 motion_config: MotionSourceConfig | None = None,
                 meshcat=None, status_timeout: float = 10.0, lcm=None,
                 simulated_hardware: bool = False,
                 realtime_rate: float | None = None):
        # Imported here: the station modules pull in rendering and LCM.
        from novaplan_drake.hardware_station import (
            InitializeWithMeasuredState,
        )
        from novaplan_drake.sensors import camera_intrinsics
        from novaplan_drake.station import MakeArmControlModel, MakeStation
        if not scenario.cameras:
            raise HandoffError("the scenario has no camera: the handoff "
                               "must return RGB-D observations")
        self.camera_name = camera_name or next(iter(scenario.cameras))
        if self.camera_name not in scenario.cameras:
            raise HandoffError(f"no camera named {self.camera_name!r}; "
                               f"cameras: {sorted(scenario.cameras)}")
        self.scenario = scenario
        self.is_hardware = bool(scenario.hardware)
        self.intrinsics = camera_intrinsics(
            scenario.cameras[self.camera_name].camera)
        self.camera_period = 1.0 / scenario.cameras[
            self.camera_name].camera.fps
        # The handoff adds its own lift after a release (per motion), so the
        # source's retreat is off.
        motion_config = motion_config or MotionSourceConfig(
            retreat_height=0.0)
        builder = DiagramBuilder()
        self.simulated_hardware = None
        if lcm is not None:
            from pydrake.systems.lcm import LcmInterfaceSystem

            from novaplan_drake.hardware_station import MakeHardwareStation
            if not self.is_hardware:
                raise HandoffError("an lcm interface is for hardware "
                                   "scenarios only")
            builder.AddNamedSystem("lcm_interface", LcmInterfaceSystem(lcm))
            station = MakeHardwareStation(scenario, meshcat, lcm=lcm)
            if simulated_hardware:
                from novaplan_drake.simulated_hardware import (
                    MakeSimulatedHardware,
                )
                # The stamp tolerance is loose: faster than real time, the
                # wall clock runs ahead of the diagram between two steps.
                self.simulated_hardware = builder.AddNamedSystem(
                    "simulated_hardware", MakeSimulatedHardware(
                        scenario, lcm, stamp_tolerance=2.0))
        else:
            if simulated_hardware:
                raise HandoffError("simulated_hardware needs an lcm "
                                   "interface to talk over")
            station = MakeStation(scenario, meshcat)
        self.station = builder.AddNamedSystem("station", station)
        model = MakeArmControlModel(scenario, self.station)
        self.stack = AddMotionSourceStack(builder, self.station, scenario,
                                          model, motion_config)
        self.model = model
        self.collision_model = self.stack.collision_model
        source = self.stack.motion_source
        builder.ExportInput(source.GetInputPort("grounded_motion"),
                            "grounded_motion")
        builder.ExportInput(source.GetInputPort("step_command"),
                            "step_command")
        self.diagram = builder.Build()
        self.diagram.set_name("novaplan_handoff")
        self.simulator = Simulator(self.diagram)
        ApplySimulatorConfig(scenario.simulator_config, self.simulator)
        if realtime_rate is None:
            realtime_rate = (
                1.0 if self.is_hardware and not simulated_hardware
                else scenario.simulator_config.target_realtime_rate)
        self.simulator.set_target_realtime_rate(realtime_rate)
        self.context = self.simulator.get_mutable_context()
        self.diagram.GetInputPort("grounded_motion").FixValue(
            self.context, GroundedMotion.empty())
        self.diagram.GetInputPort("step_command").FixValue(
            self.context, [float(StepCommand.EXECUTE)])
        self._station_context = self.station.GetMyContextFromRoot(
            self.context)
        self._source_context = source.GetMyContextFromRoot(self.context)
        if self.simulated_hardware is not None:
            # Its first status, so that initialization finds one.
            self.simulated_hardware.ForcedPublish(
                self.simulated_hardware.GetMyContextFromRoot(self.context))
        InitializeWithMeasuredState(self.simulator, self.station,
                                    timeout=status_timeout)
        self._next_motion_id = 1
        # The camera's first frames (its holds sample at the frame rate).
        self.advance(2.0 * self.camera_period)

    # ----- time -----

    def now(self) -> float:
        return self.context.get_time()

    def advance(self, seconds: float) -> None:
        self.simulator.AdvanceTo(self.context.get_time() + seconds)

    def idle(self, seconds: float) -> None:
        """Waits between polls: on hardware the diagram keeps running (the
        arm needs its commands); a simulated world stands still."""
        if self.is_hardware:
            self.advance(seconds)
        else:
            time.sleep(seconds)

    # ----- measurements -----

    def measured_q(self) -> np.ndarray:
        prefix = self.scenario.arm_model
        return np.array(self.station.GetOutputPort(
            f"{prefix}.state_estimated").Eval(self._station_context)[
                :self.model.num_joints])

    def measured_tcp_pose(self) -> RigidTransform:
        """X_WE from the measured joints and the controller's model."""
        plant = self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, self.measured_q())
        return self.model.tcp_frame().CalcPoseInWorld(context)

    def measured_gripper_opening(self) -> float:
        if not self.station.HasOutputPort("gripper.state"):
            return self.scenario.initial_gripper_opening
        return float(self.station.GetOutputPort("gripper.state").Eval(
            self._station_context)[0])

    def observe(self) -> Observation:
        """The camera's latest frame (no ground truth)."""
        from novaplan_drake.sensors import depth_from_image, rgb_from_image
        name = self.camera_name
        rgb = rgb_from_image(self.station.GetOutputPort(
            f"{name}.rgb_image").Eval(self._station_context))
        depth = depth_from_image(self.station.GetOutputPort(
            f"{name}.depth_image").Eval(self._station_context))
        X_WC = self.station.GetOutputPort(f"{name}.body_pose_in_world").Eval(
            self._station_context)
        return Observation(rgb=rgb, depth=depth, intrinsics=self.intrinsics,
                           X_WC=X_WC, time=self.now(), camera_name=name)

    # ----- motions -----

    def new_motion_id(self) -> int:
        motion_id = self._next_motion_id
        self._next_motion_id += 1
        return motion_id

    def execute(self, motion: GroundedMotion, *, settle_time: float = 0.4,
                timeout_margin: float = 30.0,
                chunk: float = 0.25) -> ExecutionOutcome:
        """Runs one motion to done or failed, then settles."""
        source = self.stack.motion_source
        wall_start = time.perf_counter()
        start = self.now()
        X_WE_before = self.measured_tcp_pose()
        self.diagram.GetInputPort("grounded_motion").FixValue(self.context,
                                                              motion)
        duration = float(motion.times[-1] - motion.times[0]) if (
            motion.valid and motion.times.size) else 0.0
        deadline = start + duration + timeout_margin
        trace = []
        while True:
            self.advance(chunk)
            report = source.GetOutputPort("motion_report").Eval(
                self._source_context)
            trace.append((round(self.now() - start, 3), report.phase,
                          round(self.measured_gripper_opening(), 5),
                          np.round(self.measured_tcp_pose().translation(),
                                   5).tolist()))
            if report.motion_id == motion.id and report.status in (
                    MotionStatus.DONE, MotionStatus.FAILED):
                break
            if self.now() > deadline:
                break
        status = (report.status if report.motion_id == motion.id
                  else MotionStatus.FAILED)
        reason = report.reason
        if status == MotionStatus.RUNNING:
            status = MotionStatus.FAILED
            reason = (f"timeout: motion {motion.id} still {report.phase} "
                      f"after {self.now() - start:.1f} s")
        self.advance(max(settle_time, 2.0 * self.camera_period))
        return ExecutionOutcome(
            status=MotionStatus(status), reason=reason, report=report,
            X_WE_before=X_WE_before, X_WE_after=self.measured_tcp_pose(),
            sim_seconds=self.now() - start,
            wall_seconds=time.perf_counter() - wall_start,
            trace=tuple(trace))

    # ----- grasping -----

    def select_grasp(self, observation: Observation, track_object: str,
                     step: ExecutionStep, config: HandoffConfig
                     ) -> GraspChoice:
        """The top-scored reachable antipodal grasp of the track object.

        See the module notes (step 5). Raises HandoffError with the reason
        when the object is not seen or no grasp is reachable.
        """
        from novaplan_drake.backends.embedded.grasp_proposer import (
            AntipodalGraspProposer,
        )
        from novaplan_drake.backends.embedded.segmenter import (
            EmbeddedSegmenter,
            EmbeddedSegmenterConfig,
        )
        from novaplan_drake.grounding.depth import (
            depth_image_to_point_cloud,
        )
        if not track_object:
            raise HandoffError("the step is object flow but "
                               "execution_step.json names no track_object "
                               "to grasp")
        segmenter = EmbeddedSegmenter(EmbeddedSegmenterConfig(
            mode="colour", erosion_px=config.mask_erosion_px,
            colour_largest_region_only=True))
        try:
            mask = segmenter.segment(observation.rgb[np.newaxis],
                                     track_object).masks[0]
        except ValueError as error:
            raise HandoffError(f"cannot segment the track object "
                               f"{track_object!r}: {error}")
        depth = observation.depth
        seen = mask & np.isfinite(depth) & (depth > 0)
        num_pixels = int(np.count_nonzero(seen))
        if num_pixels < config.min_object_pixels:
            raise HandoffError(
                f"the track object {track_object!r} is not seen: "
                f"{num_pixels} masked pixels with depth (need "
                f"{config.min_object_pixels})")
        X_WC = observation.X_WC
        p_CO = depth_image_to_point_cloud(depth, observation.intrinsics,
                                          mask=seen)
        p_CS = depth_image_to_point_cloud(depth, observation.intrinsics,
                                          stride=config.scene_stride)
        p_WO = X_WC.multiply(p_CO.T).T
        p_WS = X_WC.multiply(p_CS.T).T
        candidates = AntipodalGraspProposer().propose_grasps(
            p_WO, p_WS, max_grasps=config.max_grasp_candidates)
        if not candidates:
            raise HandoffError(
                f"no antipodal grasp of {track_object!r} from "
                f"{p_WO.shape[0]} object points")
        candidates = sorted(candidates, key=lambda c: -c.score)
        X_WE_now = self.measured_tcp_pose()
        q_now = self.measured_q()
        deltas_W = camera_deltas_to_world(step.deltas_C, X_WC)
        rejected = []
        flip = RigidTransform(RotationMatrix.MakeZRotation(np.pi))
        for index, candidate in enumerate(candidates):
            width = float(candidate.opening or 0.0)
            opening = min(config.max_opening, max(
                float(candidate.metadata.get("pregrasp_opening", width)),
                width + 2.0 * config.approach_margin))
            variants = [candidate.X_OG, candidate.X_OG @ flip]
            # The symmetric twin nearer the current wrist angle first.
            variants.sort(key=lambda X_WG: pose_error(X_WE_now, X_WG)[1])
            for X_WG in variants:
                reason = self._check_grasp_path(X_WG, deltas_W, q_now,
                                                opening, config)
                if not reason:
                    return GraspChoice(
                        X_WG=X_WG, pregrasp_opening=opening, width=width,
                        score=float(candidate.score),
                        candidate_index=index,
                        num_candidates=len(candidates),
                        num_object_pixels=num_pixels,
                        rejected=tuple(rejected))
            rejected.append(f"candidate {index} (score "
                            f"{candidate.score:.3f}): {reason}")
        raise HandoffError(f"none of the {len(candidates)} grasps of "
                           f"{track_object!r} is reachable: "
                           + "; ".join(rejected[:3]))

    def _check_grasp_path(self, X_WG, deltas_W, q_now, opening,
                          config: HandoffConfig) -> str:
        """'' if the grasp and samples of the path from it are reachable."""
        from novaplan_drake.planning.transit import TransitConfig
        transit = TransitConfig(num_ik_seeds=4)
        with self.collision_model.padding_as(-0.005):
            first = solve_collision_free_ik(
                self.model, self.collision_model, X_WG, q_now, opening,
                transit, what="the grasp")
        if not first.success:
            return first.reason
        poses = [X_WG.GetAsMatrix4()]
        for delta_W in deltas_W[1:]:
            poses.append(delta_W @ poses[-1])
        indices = np.unique(np.linspace(
            0, len(poses) - 1, max(config.reachability_samples, 2)).round()
            .astype(int))[1:]
        q_guess = first.q
        for index in indices:
            q = solve_pose_ik(self.model, _as_rigid_transform(poses[index]),
                              q_guess)
            if q is None:
                p = np.round(poses[index][:3, 3], 3).tolist()
                return f"the path's pose {index} (TCP at {p} m) is unreachable"
            q_guess = q
        return ""


# ----- files -----


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat()


def _pose_dict(X: RigidTransform) -> dict:
    return {"matrix": np.round(X.GetAsMatrix4(), 9).tolist()}


def _replace_atomically(path: Path, write) -> None:
    """Writes through `write(temporary_path)`, then renames onto `path`
    (readers see the old file or the whole new one, never a part)."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}-"
                               f"{threading.get_ident()}")
    try:
        write(temporary)
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()


def _write_json(path: Path, data: dict) -> None:
    def write(temporary):
        with open(temporary, "w") as stream:
            json.dump(data, stream, indent=2, sort_keys=True)
            stream.write("\n")
            stream.flush()
            os.fsync(stream.fileno())
    _replace_atomically(path, write)


def _write_png(path: Path, image: np.ndarray) -> None:
    def write(temporary):
        # cv2 picks the format from the extension: keep ".png" last.
        target = temporary.with_name(temporary.name + ".png")
        if image.ndim == 3:
            ok = cv2.imwrite(str(target), cv2.cvtColor(image,
                                                       cv2.COLOR_RGB2BGR))
        else:
            ok = cv2.imwrite(str(target), image)
        if not ok:
            raise OSError(f"cannot write {path}")
        os.replace(target, temporary)
    _replace_atomically(path, write)


def _write_npy(path: Path, array: np.ndarray) -> None:
    def write(temporary):
        with open(temporary, "wb") as stream:
            np.save(stream, array, allow_pickle=False)
    _replace_atomically(path, write)


def depth_in_metres(depth: np.ndarray) -> np.ndarray:
    """float32 metres with holes (NaN, inf, <= 0) as 0 (interop 1.3: NaN
    handling in NovaPlan's uint16 re-encoding is undefined)."""
    depth = np.array(depth, dtype=np.float32, copy=True)
    depth[~np.isfinite(depth) | (depth <= 0)] = 0.0
    return depth


def camera_config_dict(observation: Observation) -> dict:
    """config.json: intrinsics + depth_scale (interop 1.3), and extras."""
    intrinsics = observation.intrinsics
    return {
        "intrinsics": {"fx": intrinsics.fx, "fy": intrinsics.fy,
                       "cx": intrinsics.cx, "cy": intrinsics.cy,
                       "width": intrinsics.width,
                       "height": intrinsics.height},
        "depth_scale": DEPTH_SCALE_M,
        # Not read by NovaPlan: for people and other tools.
        "depth_units": "meters (depth.npy); depth_scale applies to PNG depth",
        "invalid_depth_value": 0.0,
        "camera_name": observation.camera_name,
        "X_WC": _pose_dict(observation.X_WC),
        "camera_frame": "OpenCV: x right, y down, z forward",
        "captured_at": _utc_now(),
        "diagram_time": observation.time,
    }


def write_initial_sample(sample_root, observation: Observation) -> dict:
    """NovaPlan's input sample (interop 1.5) under `sample_root`/step_001.

    Returns the paths written. Nothing is written at the sample root
    itself: NovaPlan's object-flow client would prefer a root-level
    start_depth.png over step_001's.
    """
    folder = Path(sample_root) / "step_001"
    folder.mkdir(parents=True, exist_ok=True)
    depth = depth_in_metres(observation.depth)
    depth_units = np.clip(np.round(depth / DEPTH_SCALE_M), 0,
                          np.iinfo(np.uint16).max).astype(np.uint16)
    paths = {"rgb": folder / START_RGB_FILENAME,
             "depth": folder / START_DEPTH_FILENAME,
             "config": folder / CONFIG_FILENAME}
    _write_png(paths["rgb"], observation.rgb)
    _write_png(paths["depth"], depth_units)
    _write_json(paths["config"], camera_config_dict(observation))
    return paths


def write_observation_bundle(inbox, observation: Observation, ready: dict,
                             report: dict | None = None) -> dict:
    """rgb.png, depth.npy, config.json (and the report), then READY.

    Each file is renamed into place whole; READY comes last, so NovaPlan
    never reads a bundle that is still being written. A READY left by an
    earlier request is removed first.
    """
    inbox = Path(inbox)
    inbox.mkdir(parents=True, exist_ok=True)
    ready_path = inbox / READY_FILENAME
    if ready_path.exists():
        ready_path.unlink()
    paths = {"rgb": inbox / RGB_FILENAME, "depth": inbox / DEPTH_FILENAME,
             "config": inbox / CONFIG_FILENAME}
    _write_png(paths["rgb"], observation.rgb)
    _write_npy(paths["depth"], depth_in_metres(observation.depth))
    config = camera_config_dict(observation)
    config["request_id"] = ready.get("request_id")
    _write_json(paths["config"], config)
    if report is not None:
        paths["report"] = inbox / REPORT_FILENAME
        _write_json(paths["report"], report)
    paths["ready"] = ready_path
    _write_json(ready_path, ready)
    return paths


# ----- the protocol loop -----


@dc.dataclass(frozen=True)
class HandoffResult:
    """One answered (or deliberately unanswered) request."""

    observation_id: str
    request_id: str
    status: str
    reason: str
    inbox: Path | None
    answered: bool
    report: dict

    def to_dict(self) -> dict:
        return {"observation_id": self.observation_id,
                "request_id": self.request_id, "status": self.status,
                "reason": self.reason, "answered": self.answered,
                "inbox": str(self.inbox) if self.inbox else None}


class ObservationHandoff:
    """The external system of NovaPlan's filesystem observation provider.

    `robot` is a HandoffStation (or anything with its methods: observe,
    measured_tcp_pose, measured_gripper_opening, new_motion_id, execute,
    select_grasp, idle, is_hardware). See the module notes for the
    protocol; `poll_once` serves what is pending, `serve` loops.
    """

    def __init__(self, run_dir, robot, *, observation_dir=None,
                 sample_root=None, config: HandoffConfig | None = None):
        self.config = config or HandoffConfig()
        self.config.validate()
        self.run_dir = Path(run_dir).resolve()
        self.observation_dir = (
            Path(observation_dir).resolve() if observation_dir
            else self.run_dir / DEFAULT_OBSERVATION_DIRNAME)
        self.sample_root = (Path(sample_root).resolve() if sample_root
                            else self.run_dir / DEFAULT_SAMPLE_DIRNAME)
        self.robot = robot
        self.results = []
        # (request file, request_id) pairs answered or given up on.
        self._done = set()
        # Log lines already emitted for a file state, so polls stay quiet.
        self._logged = set()
        # When a missing or mismatched transforms file was first seen.
        self._first_seen = {}

    # ----- start-up -----

    def serve_initial_observation(self) -> dict:
        """Captures the camera and writes NovaPlan's input sample."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.observation_dir.mkdir(parents=True, exist_ok=True)
        observation = self.robot.observe()
        paths = write_initial_sample(self.sample_root, observation)
        intrinsics = observation.intrinsics
        if (intrinsics.width, intrinsics.height) != (1280, 720):
            _logger.warning(
                "the camera delivers %dx%d; NovaPlan renders videos at "
                "--wan_size (default 1280*720) and uses these intrinsics "
                "unchanged (interop 1.6): pass --wan_size %d*%d or use a "
                "1280x720 camera", intrinsics.width, intrinsics.height,
                intrinsics.width, intrinsics.height)
        _logger.info("initial observation written to %s", paths["rgb"])
        return paths

    def novaplan_arguments(self) -> list:
        """The NovaPlan command-line options that match this handoff."""
        return ["--execution_context", "online",
                "--input_frame",
                str(self.sample_root / "step_001" / START_RGB_FILENAME),
                "--sample_root", str(self.sample_root),
                "--output_dir", str(self.run_dir),
                "--observation_dir", str(self.observation_dir),
                "--observation_wait_seconds", "3600"]

    # ----- polling -----

    def _log_once(self, key, level, message, *args):
        if key in self._logged:
            return
        self._logged.add(key)
        _logger.log(level, message, *args)

    def pending_requests(self) -> list:
        """Awaiting, unanswered requests, newest last; logs the rest."""
        requests = []
        for path in find_request_files(self.run_dir):
            try:
                stat = path.stat()
            except OSError:
                continue
            state_key = (str(path), stat.st_mtime_ns, stat.st_size)
            try:
                request = parse_observation_request(path,
                                                    self.observation_dir)
            except RequestNotReadable as error:
                self._log_once(("unreadable",) + state_key, logging.WARNING,
                               "%s (will retry)", error)
                continue
            except MalformedRequest as error:
                self._handle_malformed(error, state_key)
                continue
            key = (str(path), request.request_id)
            if key in self._done:
                continue
            if request.status != AWAITING_STATUS:
                self._log_once(("status",) + key, logging.INFO,
                               "%s: status %r, nothing to do", path,
                               request.status)
                continue
            ready = read_ready_marker(request.write_bundle_to)
            if ready is not None and ready.get("request_id") == (
                    request.request_id):
                self._log_once(("answered",) + key, logging.INFO,
                               "%s: request %s is already answered in %s",
                               path, request.request_id,
                               request.write_bundle_to)
                self._done.add(key)
                continue
            age = time.time() - request.requested_at_seconds()
            if (self.config.max_request_age is not None
                    and age > self.config.max_request_age):
                _logger.warning("%s: stale request %s (requested %.0f s "
                                "ago, more than max_request_age); skipped",
                                path, request.request_id, age)
                self._done.add(key)
                continue
            requests.append(request)
        requests.sort(key=lambda r: (r.requested_at_seconds(), r.step,
                                     r.observation_id))
        # NovaPlan waits on one request at a time: older awaiting ones are
        # leftovers of earlier runs.
        for old in requests[:-1]:
            _logger.warning("%s: request %s (%s) is superseded by a later "
                            "request; skipped", old.path, old.request_id,
                            old.observation_id)
            self._done.add((str(old.path), old.request_id))
        self._warn_about_unexpected_inbox(requests[-1:])
        return requests[-1:]

    def _warn_about_unexpected_inbox(self, requests) -> None:
        for request in requests:
            expected = self.observation_dir / request.observation_id
            if request.write_bundle_to.resolve() != expected:
                self._log_once(
                    ("inbox", request.request_id), logging.WARNING,
                    "%s: the planner's inbox %s is not %s (is NovaPlan's "
                    "--observation_dir %s?); writing where the planner "
                    "reads", request.path, request.write_bundle_to,
                    expected, self.observation_dir)

    def _handle_malformed(self, error: MalformedRequest, state_key):
        if error.request_id is None or error.inbox is None:
            self._log_once(("malformed",) + state_key, logging.ERROR,
                           "cannot answer a malformed request: %s", error)
            return
        key = (state_key[0], error.request_id)
        if key in self._done:
            return
        if error.status not in (AWAITING_STATUS, None):
            # Not (or no longer) waiting for an answer.
            self._log_once(("malformed",) + state_key, logging.WARNING,
                           "ignoring a malformed request with status %r: "
                           "%s", error.status, error)
            return
        ready = read_ready_marker(error.inbox)
        if ready is not None and ready.get("request_id") == error.request_id:
            self._done.add(key)
            return
        _logger.error("malformed request: %s", error)
        self._answer_without_motion(
            observation_id=error.observation_id or "", request_id=(
                error.request_id), inbox=error.inbox, key=key,
            status=NOT_EXECUTED, reason=f"malformed request: {error}")

    def poll_once(self) -> list:
        """Serves every pending request; returns their HandoffResults."""
        results = []
        for request in self.pending_requests():
            result = self.serve_request(request)
            if result is not None:
                results.append(result)
        return results

    def serve(self, *, stop_event: threading.Event | None = None,
              max_requests: int | None = None,
              exit_after_idle: float | None = None, on_result=None) -> list:
        """Polls until stopped, `max_requests` answered, or idle too long.

        `on_result(result)` is called for each HandoffResult.
        """
        served = []
        last_activity = time.monotonic()
        while stop_event is None or not stop_event.is_set():
            results = self.poll_once()
            for result in results:
                served.append(result)
                if on_result is not None:
                    on_result(result)
            if results or self._first_seen:
                last_activity = time.monotonic()
            answered = sum(1 for result in served if result.answered)
            if max_requests is not None and answered >= max_requests:
                break
            if (exit_after_idle is not None
                    and time.monotonic() - last_activity > exit_after_idle):
                break
            self.robot.idle(self.config.poll_seconds)
        return served

    # ----- serving one request -----

    def serve_request(self, request: ObservationRequest):
        """Executes and answers one request (None: try again later)."""
        key = (str(request.path), request.request_id)
        _logger.info("serving %s (request %s)", request.observation_id,
                     request.request_id)
        if request.relative_ee_transforms is None:
            return self._answer_without_motion(
                observation_id=request.observation_id,
                request_id=request.request_id,
                inbox=request.write_bundle_to, key=key, status=OBSERVED,
                reason="the request names no relative_ee_transforms: "
                       "observed without moving", request=request)
        try:
            check_transforms_file(request)
        except TransformsNotReady as error:
            first = self._first_seen.setdefault(key, time.monotonic())
            if time.monotonic() - first < self.config.transforms_grace_seconds:
                self._log_once(("grace",) + key, logging.INFO,
                               "%s (checking again for %.1f s)", error,
                               self.config.transforms_grace_seconds)
                return None
            self._first_seen.pop(key, None)
            _logger.error("%s: %s", request.path, error)
            return self._answer_without_motion(
                observation_id=request.observation_id,
                request_id=request.request_id,
                inbox=request.write_bundle_to, key=key, status=NOT_EXECUTED,
                reason=str(error), request=request)
        self._first_seen.pop(key, None)
        try:
            step = load_execution_step(request)
        except HandoffError as error:
            _logger.error("%s: %s", request.path, error)
            return self._answer_without_motion(
                observation_id=request.observation_id,
                request_id=request.request_id,
                inbox=request.write_bundle_to, key=key, status=NOT_EXECUTED,
                reason=str(error), request=request)
        return self._execute_and_answer(request, step, key)

    def _base_report(self, request_id, observation_id, request=None) -> dict:
        robot = self.robot
        report = {
            "request_id": request_id, "observation_id": observation_id,
            "mode": "hardware" if robot.is_hardware else "simulation",
            "handoff_started_answer_at": _utc_now()}
        if request is not None:
            report["request_path"] = str(request.path)
            report["relative_ee_transforms"] = str(
                request.relative_ee_transforms)
        return report

    def _answer_without_motion(self, *, observation_id, request_id, inbox,
                               key, status, reason, request=None):
        report = self._base_report(request_id, observation_id, request)
        report.update(status=status, reason=reason)
        if status == NOT_EXECUTED and self.config.on_error == "skip":
            _logger.warning("%s: not answered (on_error=skip): %s",
                            observation_id, reason)
            self._done.add(key)
            result = HandoffResult(observation_id, request_id, status,
                                   reason, inbox, False, report)
            self.results.append(result)
            return result
        observation = self.robot.observe()
        report["X_WE_measured"] = _pose_dict(self.robot.measured_tcp_pose())
        return self._answer(observation_id, request_id, inbox, key, status,
                            reason, observation, report)

    def _answer(self, observation_id, request_id, inbox, key, status,
                reason, observation, report):
        ready = {"request_id": request_id, "observation_id": observation_id,
                 "status": status, "reason": reason,
                 "written_at": _utc_now(),
                 "provenance": ("novaplan_drake handoff ("
                                + ("hardware" if self.robot.is_hardware
                                   else "simulation") + ")")}
        report["files"] = {name: str(path) for name, path in {
            "rgb": Path(inbox) / RGB_FILENAME,
            "depth": Path(inbox) / DEPTH_FILENAME,
            "config": Path(inbox) / CONFIG_FILENAME,
            "ready": Path(inbox) / READY_FILENAME}.items()}
        write_observation_bundle(inbox, observation, ready, report)
        self._done.add(key)
        log = _logger.info if status in (EXECUTED, OBSERVED) else (
            _logger.warning)
        log("answered %s (request %s): %s%s", observation_id, request_id,
            status, f": {reason}" if reason else "")
        result = HandoffResult(observation_id, request_id, status, reason,
                               Path(inbox), True, report)
        self.results.append(result)
        return result

    def _execute_and_answer(self, request, step: ExecutionStep, key):
        config = self.config
        robot = self.robot
        report = self._base_report(request.request_id,
                                   request.observation_id, request)
        report.update(selected_flow=step.selected_flow,
                      track_object=step.track_object,
                      grounding_mode=step.grounding_mode,
                      num_transforms=int(step.deltas_C.shape[0]),
                      frame_indices=step.frame_indices.tolist(),
                      notes=list(step.notes))
        observation = robot.observe()
        X_WC = observation.X_WC
        report["X_WC"] = _pose_dict(X_WC)
        X_WE_now = robot.measured_tcp_pose()
        if step.deltas_C.shape[0] < 2:
            return self._answer(
                request.observation_id, request.request_id,
                request.write_bundle_to, key, OBSERVED,
                "a single (identity) transform: nothing to move",
                observation, report)
        grasp = None
        source = (MotionSourceKind.OBJECT if step.selected_flow == "object"
                  else MotionSourceKind.HAND)
        motion_id = robot.new_motion_id()
        try:
            if step.grasps_track_object:
                grasp = robot.select_grasp(observation, step.track_object,
                                           step, config)
                report["grasp"] = grasp.to_dict()
                motion = build_grounded_motion(
                    motion_id, step, X_WC, grasp.X_WG, config, grasp=grasp,
                    source=source)
            else:
                X_WE_start, opening, how = self._start_without_grasp(
                    step, X_WC, X_WE_now)
                report["start"] = how
                motion = build_grounded_motion(
                    motion_id, step, X_WC, X_WE_start, config,
                    gripper_opening=opening, source=source)
        except HandoffError as error:
            reason = str(error)
            _logger.error("%s: %s", request.observation_id, reason)
            if config.on_error == "skip":
                return self._answer_without_motion(
                    observation_id=request.observation_id,
                    request_id=request.request_id,
                    inbox=request.write_bundle_to, key=key,
                    status=NOT_EXECUTED, reason=reason, request=request)
            report["X_WE_measured"] = _pose_dict(X_WE_now)
            return self._answer(request.observation_id, request.request_id,
                                request.write_bundle_to, key, NOT_EXECUTED,
                                reason, observation, report)
        report["motion"] = {
            "id": motion.id, "duration_s": float(motion.times[-1]),
            "X_WE_first": _pose_dict(motion.X_WE[0]),
            "X_WE_last": _pose_dict(motion.X_WE[-1]), **motion.quality}
        outcome = robot.execute(motion, settle_time=config.settle_time,
                                timeout_margin=config.motion_timeout_margin)
        status = EXECUTED if outcome.status == MotionStatus.DONE else FAILED
        report["execution"] = {
            "status": outcome.status.name.lower(),
            "reason": outcome.reason,
            "phase_durations": dict(outcome.report.phase_durations),
            "notes": list(outcome.report.notes),
            "X_WE_before": _pose_dict(outcome.X_WE_before),
            "X_WE_after": _pose_dict(outcome.X_WE_after),
            "diagram_seconds": outcome.sim_seconds,
            "wall_seconds": outcome.wall_seconds,
            "trace": [{"time": t, "phase": phase, "gripper_opening": opening,
                       "p_WE": p_WE}
                      for t, phase, opening, p_WE in outcome.trace]}
        observation = robot.observe()
        return self._answer(request.observation_id, request.request_id,
                            request.write_bundle_to, key, status,
                            "" if status == EXECUTED else outcome.reason,
                            observation, report)

    def _start_without_grasp(self, step: ExecutionStep, X_WC, X_WE_now):
        """(X_WE_start, opening, description) for a step with no grasp."""
        if (step.selected_flow == "hand"
                and step.grounding_mode == "non_prehensile"):
            opening = self.config.closed_opening
            if step.hand_poses_C is not None:
                p_WH = X_WC.multiply(step.hand_poses_C[0][:3, 3])
                return (RigidTransform(X_WE_now.rotation(), p_WH), opening,
                        "the first hand pose's contact point, current TCP "
                        "orientation, gripper closed")
            return (X_WE_now, opening,
                    "the current TCP pose (no hand pose track), gripper "
                    "closed")
        return (X_WE_now, self.robot.measured_gripper_opening(),
                "the current TCP pose, gripper unchanged")


# ----- the command -----


def _default_scenario_name(filename: str) -> str | None:
    """PickPlace when the file defines it, else the file's first scenario
    (None: the whole file is one scenario)."""
    from novaplan_drake.resources import find_scenario_file
    names = re.findall(r"^([A-Za-z_][A-Za-z0-9_]*):",
                       Path(find_scenario_file(filename)).read_text(),
                       flags=re.MULTILINE)
    scenario_fields = {field.name for field in dc.fields(Scenario)}
    names = [name for name in names if name not in scenario_fields]
    if "PickPlace" in names:
        return "PickPlace"
    return names[0] if names else None


def run_handoff_command(args) -> int:
    """The body of `novaplan handoff` (arguments: see cli.py)."""
    import sys

    from novaplan_drake.scenario import load_scenario
    scenario_name = args.scenario_name or _default_scenario_name(
        args.scenario)
    scenario = load_scenario(filename=args.scenario,
                             scenario_name=scenario_name,
                             scenario_text=args.scenario_text)
    try:
        config = HandoffConfig(poll_seconds=args.poll_seconds, fps=args.fps,
                               on_error=args.on_error,
                               max_request_age=args.max_request_age)
        config.validate()
        # RuntimeError: no robot status within the timeout (hardware).
        robot = HandoffStation(scenario, camera_name=args.camera)
    except (HandoffError, ValueError, RuntimeError) as error:
        print(f"novaplan handoff: error: {error}", file=sys.stderr)
        return 2
    handoff = ObservationHandoff(args.run_dir, robot,
                                 observation_dir=args.observation_dir,
                                 sample_root=args.sample_root, config=config)
    paths = handoff.serve_initial_observation()
    print(json.dumps({
        "initial_observation": {name: str(path)
                                for name, path in paths.items()},
        "scenario": scenario_name,
        "mode": "hardware" if robot.is_hardware else "simulation",
        "novaplan_arguments": handoff.novaplan_arguments()},
        sort_keys=True), flush=True)
    try:
        handoff.serve(max_requests=args.max_requests,
                      exit_after_idle=args.exit_after_idle,
                      on_result=lambda result: print(
                          json.dumps(result.to_dict(), sort_keys=True),
                          flush=True))
    except KeyboardInterrupt:
        # Ctrl-C is how a session ends; the arm holds its last command.
        print("novaplan handoff: stopped", file=sys.stderr)
    return 0
