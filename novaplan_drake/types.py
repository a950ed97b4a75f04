"""The data contracts that flow through abstract ports and between backends.

These follow shared/DESIGN.md section 3. They are plain dataclasses,
immutable by convention: a system that wants a changed copy makes one with
`dataclasses.replace`. Arrays keep the units and frames their field names
say (metres, seconds, camera frame C, world frame W), and monogram notation
is used for poses (`X_WC` is the pose of the camera frame C in the world W).

Validation lives in `__post_init__` so that a malformed value fails where it
is made, with the field named, instead of deep inside a consumer.
"""

import dataclasses as dc
import enum

import numpy as np
from pydrake.math import RigidTransform


class _Immutable:
    """Copies of an immutable value are the value itself.

    Drake clones abstract state and port values (Value[object] deep-copies)
    at every event; a trajectory of hundreds of poses or a video of 41
    frames would be copied thousands of times per episode. These contracts
    are immutable by convention, so sharing is safe.
    """

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dc.dataclass(frozen=True)
class CameraIntrinsics(_Immutable):
    """A pinhole model: focal lengths and principal point in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        _require(self.width > 0 and self.height > 0,
                 f"CameraIntrinsics: width and height must be positive, got "
                 f"{self.width}x{self.height}")
        _require(self.fx > 0 and self.fy > 0,
                 f"CameraIntrinsics: fx and fy must be positive, got "
                 f"fx={self.fx}, fy={self.fy}")

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx],
                         [0.0, self.fy, self.cy],
                         [0.0, 0.0, 1.0]])

    def scaled_to(self, width: int, height: int) -> "CameraIntrinsics":
        """The same camera at another resolution (same field of view).

        Pixel centres map as (c + 0.5) s - 0.5, so the principal point stays
        on the same ray.
        """
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(width, height, self.fx * sx, self.fy * sy,
                                (self.cx + 0.5) * sx - 0.5,
                                (self.cy + 0.5) * sy - 0.5)


@dc.dataclass(frozen=True)
class Observation(_Immutable):
    """One RGB-D frame of the real (or simulated) sensor, with its pose."""

    rgb: np.ndarray  # H x W x 3 uint8
    depth: np.ndarray  # H x W float32 metres, NaN for holes
    intrinsics: CameraIntrinsics
    X_WC: RigidTransform  # the camera's optical frame in the world
    time: float = 0.0
    camera_name: str = ""

    def __post_init__(self):
        _require(self.rgb.ndim == 3 and self.rgb.shape[2] == 3
                 and self.rgb.dtype == np.uint8,
                 f"Observation.rgb must be HxWx3 uint8, got shape "
                 f"{self.rgb.shape} dtype {self.rgb.dtype}")
        _require(self.depth.shape == self.rgb.shape[:2],
                 f"Observation.depth shape {self.depth.shape} does not "
                 f"match rgb shape {self.rgb.shape[:2]}")
        _require(self.depth.dtype == np.float32,
                 f"Observation.depth must be float32 metres, got "
                 f"{self.depth.dtype}")
        height, width = self.depth.shape
        _require((self.intrinsics.width, self.intrinsics.height)
                 == (width, height),
                 f"Observation.intrinsics are for "
                 f"{self.intrinsics.width}x{self.intrinsics.height} but the "
                 f"images are {width}x{height}")


# What the embedded backends take a side relation (left_of, right_of,
# in_front_of, behind) of an Action to mean: the object on the table beside
# the reference, this much table between their footprints (room for the
# fingers that set it down). At 2 cm the robot's finger beside a 4 cm peg
# reached into the assembly board's end as it set the peg down (the jammed
# take-out, seed 1; the finger's outer face is about 4.6 cm from a gripped
# peg's axis).
SIDE_GAP_M = 0.05


@dc.dataclass(frozen=True)
class Action(_Immutable):
    """One sub-goal in language, with the fields embedded backends may read.

    `text` is what a real video or language model sees. The structured
    fields restate it for the embedded backends (which cannot read prose
    reliably); `verb` is one of pick_place, push, poke, open, close, pour,
    insert, hang, or another word a backend documents.
    """

    text: str
    track_object: str
    verb: str = "pick_place"
    object: str = ""
    target: str = ""
    relation: str = ""  # on, in, inside, beside, ...

    def __post_init__(self):
        _require(bool(self.text.strip()), "Action.text must not be empty")
        _require(bool(self.track_object.strip()),
                 "Action.track_object must not be empty")


@dc.dataclass(frozen=True)
class GeneratedVideo(_Immutable):
    """A rollout of a video model.

    `hidden` carries the declared side channels that only embedded
    perception backends may read (e.g. "depth", "labels", "hand_keypoints");
    a remote model leaves it empty.
    """

    frames: np.ndarray  # T x H x W x 3 uint8
    fps: float
    prompt: str
    seed: int
    backend: str
    conditioning_frames: tuple = ()  # the first (and last) frame given
    hidden: dict = dc.field(default_factory=dict)
    metadata: dict = dc.field(default_factory=dict)

    def __post_init__(self):
        _require(self.frames.ndim == 4 and self.frames.shape[3] == 3
                 and self.frames.dtype == np.uint8,
                 f"GeneratedVideo.frames must be TxHxWx3 uint8, got shape "
                 f"{self.frames.shape} dtype {self.frames.dtype}")
        _require(self.fps > 0, f"GeneratedVideo.fps must be positive, got "
                               f"{self.fps}")

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def times(self) -> np.ndarray:
        return np.arange(self.num_frames) / self.fps


@dc.dataclass(frozen=True)
class ObjectFlow(_Immutable):
    """3D tracks of points on the track object, in the camera frame."""

    points_C: np.ndarray  # T x M x 3 metres
    visibility: np.ndarray  # T x M in [0, 1]

    def __post_init__(self):
        _require(self.points_C.ndim == 3 and self.points_C.shape[2] == 3,
                 f"ObjectFlow.points_C must be TxMx3, got "
                 f"{self.points_C.shape}")
        _require(self.visibility.shape == self.points_C.shape[:2],
                 f"ObjectFlow.visibility shape {self.visibility.shape} does "
                 f"not match points {self.points_C.shape[:2]}")


# The 21-keypoint hand layout: the wrist, then MCP, PIP, DIP and tip of each
# finger from thumb to little finger (the MANO / HaMeR order).
HAND_FINGERS = ("thumb", "index", "middle", "ring", "little")
HAND_JOINTS = ("mcp", "pip", "dip", "tip")
HAND_KEYPOINT_NAMES = ("wrist",) + tuple(
    f"{finger}_{joint}" for finger in HAND_FINGERS for joint in HAND_JOINTS)


def fingertip_index(finger: str) -> int:
    """The keypoint index of a finger's tip (e.g. "index" -> 8)."""
    if finger not in HAND_FINGERS:
        raise ValueError(f"Unknown finger '{finger}'; expected one of "
                         f"{HAND_FINGERS}")
    return HAND_KEYPOINT_NAMES.index(f"{finger}_tip")


@dc.dataclass(frozen=True)
class HandTrack(_Immutable):
    """A hand's 21 keypoints per frame, in 3D (camera frame) and in pixels."""

    keypoints_C: np.ndarray  # T x 21 x 3 metres (relative scale allowed)
    keypoints_px: np.ndarray  # T x 21 x 2 pixels (u, v)
    valid: np.ndarray  # T bool: the estimator found a hand in the frame
    hand_mask: np.ndarray | None = None  # T x H x W bool, if available

    def __post_init__(self):
        _require(self.keypoints_C.ndim == 3
                 and self.keypoints_C.shape[1:] == (21, 3),
                 f"HandTrack.keypoints_C must be Tx21x3, got "
                 f"{self.keypoints_C.shape}")
        num_frames = self.keypoints_C.shape[0]
        _require(self.keypoints_px.shape == (num_frames, 21, 2),
                 f"HandTrack.keypoints_px must be {num_frames}x21x2, got "
                 f"{self.keypoints_px.shape}")
        _require(self.valid.shape == (num_frames,),
                 f"HandTrack.valid must have {num_frames} entries, got "
                 f"{self.valid.shape}")


class MotionSourceKind(str, enum.Enum):
    OBJECT = "object"
    HAND = "hand"
    NONE = "none"


@dc.dataclass(frozen=True)
class GripperSchedule(_Immutable):
    """Gripper openings (metres between the pads) over time.

    The opening holds its value from each time until the next; before the
    first time it is the first value.
    """

    times: np.ndarray  # K seconds, non-decreasing
    openings: np.ndarray  # K metres

    def __post_init__(self):
        _require(self.times.shape == self.openings.shape
                 and self.times.ndim == 1 and self.times.size >= 1,
                 f"GripperSchedule: times {self.times.shape} and openings "
                 f"{self.openings.shape} must be equal-length 1-D arrays")
        _require(bool(np.all(np.diff(self.times) >= 0)),
                 "GripperSchedule.times must be non-decreasing")

    def opening_at(self, time: float) -> float:
        index = int(np.searchsorted(self.times, time, side="right")) - 1
        return float(self.openings[max(index, 0)])


@dc.dataclass(frozen=True)
class PoseTrajectory(_Immutable):
    """An end-effector pose path X_WE(t) with a gripper schedule.

    This is what the differential-IK trajectory source tracks. `id` tells a
    new trajectory from a repeated one on an abstract port; 0 means "none".
    The times are relative to the start of execution.
    """

    id: int
    times: np.ndarray  # N seconds, strictly increasing, times[0] == 0
    X_WE: tuple  # N RigidTransform
    gripper: GripperSchedule | None = None
    # (from, to) seconds: a descent into a tight opening, where the
    # differential-IK source searches for the opening by touch if the
    # descent stalls (DifferentialIkConfig.search_*); None: no search.
    search_window: tuple | None = None

    def __post_init__(self):
        _require(self.times.ndim == 1 and len(self.X_WE) == self.times.size,
                 f"PoseTrajectory: {self.times.size} times but "
                 f"{len(self.X_WE)} poses")
        if self.search_window is not None:
            window = tuple(float(t) for t in self.search_window)
            _require(len(window) == 2 and 0.0 <= window[0] < window[1],
                     f"PoseTrajectory.search_window must be (from, to) "
                     f"with 0 <= from < to, got {self.search_window}")
        if self.times.size:
            _require(abs(float(self.times[0])) < 1e-12,
                     f"PoseTrajectory.times must start at 0, got "
                     f"{self.times[0]}")
            _require(bool(np.all(np.diff(self.times) > 0)),
                     "PoseTrajectory.times must be strictly increasing")

    @property
    def duration(self) -> float:
        return float(self.times[-1]) if self.times.size else 0.0

    @staticmethod
    def empty() -> "PoseTrajectory":
        return PoseTrajectory(id=0, times=np.zeros(0), X_WE=())


@dc.dataclass(frozen=True)
class GroundedMotion(_Immutable):
    """A reference video grounded into robot motion, or the reason it wasn't.

    `X_OE` is the grasp (end-effector frame E in the track object's frame O)
    fixed at grasp selection; it is None for hand flow and for rejections.
    `quality` holds figures such as inlier ratios and residuals.
    """

    id: int
    source: MotionSourceKind
    valid: bool
    times: np.ndarray  # N seconds from the start of the motion
    X_WE: tuple  # N RigidTransform
    gripper: GripperSchedule | None = None
    X_OE: RigidTransform | None = None
    quality: dict = dc.field(default_factory=dict)
    rejection_reason: str = ""

    def __post_init__(self):
        _require(len(self.X_WE) == self.times.size,
                 f"GroundedMotion: {self.times.size} times but "
                 f"{len(self.X_WE)} poses")
        _require(self.valid or bool(self.rejection_reason),
                 "GroundedMotion: a rejected motion must say why "
                 "(rejection_reason)")

    @staticmethod
    def rejected(id: int, reason: str, source=MotionSourceKind.NONE,
                 quality=None) -> "GroundedMotion":
        return GroundedMotion(id=id, source=MotionSourceKind(source),
                              valid=False, times=np.zeros(0), X_WE=(),
                              quality=dict(quality or {}),
                              rejection_reason=reason)

    @staticmethod
    def empty() -> "GroundedMotion":
        return GroundedMotion.rejected(0, "no motion grounded yet")

    def to_pose_trajectory(self) -> PoseTrajectory:
        if not self.valid:
            raise ValueError(f"GroundedMotion {self.id} was rejected: "
                             f"{self.rejection_reason}")
        start = float(self.times[0])
        times = np.asarray(self.times, dtype=float) - start
        gripper = self.gripper
        if gripper is not None:
            # The schedule shares the motion's clock: shift it too.
            gripper = GripperSchedule(gripper.times - start, gripper.openings)
        return PoseTrajectory(id=self.id, times=times, X_WE=tuple(self.X_WE),
                              gripper=gripper)


class FailureMode(str, enum.Enum):
    NONE = "none"
    NO_CHANGE = "no_change"
    WRONG_OBJECT = "wrong_object"
    SLIPPAGE = "slippage"
    PARTIAL_INSERTION = "partial_insertion"
    MISALIGNMENT = "misalignment"
    OTHER = "other"


@dc.dataclass(frozen=True)
class Verdict(_Immutable):
    """The critic's judgement of one executed step."""

    success: bool
    reason: str
    failure_mode: FailureMode = FailureMode.NONE

    def __post_init__(self):
        object.__setattr__(self, "failure_mode",
                           FailureMode(self.failure_mode))


class RecoveryMode(str, enum.Enum):
    RETRY = "retry"
    GRASP = "grasp"
    NON_PREHENSILE = "non_prehensile"
    REPLAN = "replan"


@dc.dataclass(frozen=True)
class RecoveryChoice(_Immutable):
    """What to do after a failed step."""

    mode: RecoveryMode
    prompt: str = ""
    contact_pixel: tuple | None = None  # (u, v) for non-prehensile
    contact_finger: str | None = None  # one of HAND_FINGERS
    reason: str = ""

    def __post_init__(self):
        object.__setattr__(self, "mode", RecoveryMode(self.mode))
        if self.mode == RecoveryMode.NON_PREHENSILE:
            _require(self.contact_pixel is not None,
                     "RecoveryChoice: non_prehensile needs a contact_pixel")
            _require(self.contact_finger in HAND_FINGERS,
                     f"RecoveryChoice.contact_finger must be one of "
                     f"{HAND_FINGERS}, got {self.contact_finger!r}")


class MotionStatus(enum.IntEnum):
    """The motion source's status, as a number on a vector port."""

    IDLE = 0
    RUNNING = 1
    DONE = 2
    FAILED = 3


class GroundingMode(str, enum.Enum):
    """How the grounding stage may turn a video into motion."""

    AUTO = "auto"  # object flow, switching to hand flow by the rule
    OBJECT_FLOW_ONLY = "object_flow_only"  # NovaFlow
    NON_PREHENSILE = "non_prehensile"  # hand flow of one finger (recovery)


@dc.dataclass(frozen=True)
class ReferenceVideo(_Immutable):
    """The rollout the planner chose for execution, with its context.

    `observation` is the real RGB-D frame the video was conditioned on (the
    grounding calibrates depth against it); `id` tells a new reference from
    a repeated one on an abstract port (0 means none).
    """

    id: int
    video: GeneratedVideo | None
    action: Action | None
    observation: Observation | None
    mode: GroundingMode = GroundingMode.AUTO
    contact_finger: str = "index"
    contact_pixel: tuple | None = None

    def __post_init__(self):
        object.__setattr__(self, "mode", GroundingMode(self.mode))
        if self.id != 0:
            _require(self.video is not None and self.action is not None
                     and self.observation is not None,
                     "ReferenceVideo: a reference with an id needs its "
                     "video, action and observation")

    @staticmethod
    def empty() -> "ReferenceVideo":
        return ReferenceVideo(id=0, video=None, action=None, observation=None)
