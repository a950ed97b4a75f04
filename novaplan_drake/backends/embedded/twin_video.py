"""The embedded video model: a digital twin that imagines with a human hand.

No video model runs here, so `TwinVideoGenerator` imagines futures in a
second plant and scene graph loaded with the scenario's own models, posed
from a snapshot of the scene, in which a kinematic human hand (see
`hand_model`) reaches, grasps, carries and releases the track object, or
pushes it, and renders the result from the scene camera.

The honesty boundary (shared/DESIGN.md section 5): this is the only module
outside the benchmark's success predicates that reads simulator state, and
only through a `SceneSnapshot` handed to it by a snapshot source the
diagram builder wires in. What it writes for others is the video and its
declared hidden channels (`hidden`); the artifacts it drew are recorded in
`GeneratedVideo.metadata["artifacts"]` for tests and benchmarks, and the
planner must not read them.

The motion is built by pure functions (`plan_rollout`) from the snapshot,
the Action's structured fields and a seeded generator; rendering is a thin
layer over Drake's RgbdSensor.
"""

import collections
import dataclasses as dc
import hashlib
import time

import cv2
import numpy as np
from pydrake.geometry import (
    Box,
    Capsule,
    ClippingRange,
    ColorRenderCamera,
    Convex,
    Cylinder,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    Mesh,
    RenderCameraCore,
    RenderEngineVtkParams,
    Sphere,
)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.parsing import (
    ModelDirectives,
    Parser,
    ProcessModelDirectives,
)
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import (
    BodyIndex,
    ModelInstanceIndex,
    PrismaticJoint,
)
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded.hand_model import (
    FINGER_BY_NAME,
    HAND_MODEL_NAME,
    PALM_SIZE,
    HandPosture,
    add_hand_to_plant,
    aim_finger,
    hand_body_poses,
    keypoints_W,
    solve_finger_angles,
)
from novaplan_drake.resources import configure_parser
from novaplan_drake.types import (
    Action,
    CameraIntrinsics,
    GeneratedVideo,
    SIDE_GAP_M,
    Observation,
    _Immutable,
    fingertip_index,
)

PUSH_VERBS = ("push", "poke", "nudge", "slide")
# The widest half-width the twin's hand pinches (its thumb reaches 41-106
# mm from its base).
MAX_PINCH_HALF_WIDTH = 0.06

ARTIFACTS = ("placement_error", "wrong_object", "telekinesis",
             "temporal_jitter", "geometric_warp", "hand_out_of_view",
             "implausible_motion")

# The chance that a rollout draws each artifact, by severity. "default" is
# tuned so that about half the rollouts are clean, as with a good video
# model; "hard" leaves about one in ten clean.
SEVERITY_PROBABILITIES = {
    "clean": dict.fromkeys(ARTIFACTS, 0.0),
    "default": {"placement_error": 0.15, "wrong_object": 0.06,
                "telekinesis": 0.06, "temporal_jitter": 0.08,
                "geometric_warp": 0.06, "hand_out_of_view": 0.06,
                "implausible_motion": 0.05},
    "hard": {"placement_error": 0.35, "wrong_object": 0.15,
             "telekinesis": 0.15, "temporal_jitter": 0.2,
             "geometric_warp": 0.15, "hand_out_of_view": 0.15,
             "implausible_motion": 0.12},
}


@dc.dataclass
class TwinVideoConfig:
    """Settings of the twin video model (scenario-configurable)."""

    num_frames: int = 41
    fps: float = 16.0
    # The video's resolution; the camera's intrinsics are scaled to it.
    width: int = 640
    height: int = 360
    # clean | default | hard, or "custom" with `artifact_probabilities`.
    severity: str = "default"
    artifact_probabilities: dict[str, float] = dc.field(default_factory=dict)
    # Render depth and labels for the hidden channels (embedded perception
    # needs them; a pure pixel consumer can turn them off).
    render_hidden: bool = True
    # Carry path: the object is lifted this high above its straight path.
    lift_height: float = 0.08
    # Clean rollouts still differ: the goal varies by up to this much (m).
    goal_jitter: float = 0.002
    # How many final frames to remember for first-last-frame requests.
    memory_size: int = 256
    # The placement_error artifact moves the goal this far (m, uniform;
    # twice the upper bound at the hard severity).
    placement_error_range_m: list[float] = dc.field(
        default_factory=lambda: [0.012, 0.03])

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field (a scenario file sets the
        fields after construction: the generator validates again)."""
        bounds = list(self.placement_error_range_m)
        if len(bounds) != 2 or not 0.0 <= bounds[0] <= bounds[1]:
            raise ValueError(
                f"TwinVideoConfig.placement_error_range_m must be [low, high] "
                f"with 0 <= low <= high (metres), got "
                f"{self.placement_error_range_m}")

    def probabilities(self) -> dict:
        if self.severity == "custom":
            unknown = set(self.artifact_probabilities) - set(ARTIFACTS)
            if unknown:
                raise ValueError(f"TwinVideoConfig.artifact_probabilities: "
                                 f"unknown artifacts {sorted(unknown)}")
            return {name: float(self.artifact_probabilities.get(name, 0.0))
                    for name in ARTIFACTS}
        if self.severity not in SEVERITY_PROBABILITIES:
            raise ValueError(f"TwinVideoConfig.severity must be one of "
                             f"{sorted(SEVERITY_PROBABILITIES) + ['custom']}"
                             f", got {self.severity!r}")
        return SEVERITY_PROBABILITIES[self.severity]


@dc.dataclass(frozen=True)
class SceneSnapshot(_Immutable):
    """The configuration of every model in the scene, by model name."""

    positions_by_model: dict
    time: float = 0.0


class PlantSnapshotSource:
    """Takes snapshots of a station plant in a (root) context.

    The diagram builder makes one and calls `attach(root_context)` once the
    simulator exists; the twin calls it while imagining. Nothing else should
    hold one.
    """

    def __init__(self, plant):
        self._plant = plant
        self._root_context = None

    def attach(self, root_context):
        self._root_context = root_context

    def __call__(self) -> SceneSnapshot:
        if self._root_context is None:
            raise RuntimeError("PlantSnapshotSource: attach(root_context) "
                               "was never called")
        plant = self._plant
        context = plant.GetMyContextFromRoot(self._root_context)
        positions = {}
        for index in range(plant.num_model_instances()):
            instance = ModelInstanceIndex(index)
            if plant.num_positions(instance):
                positions[plant.GetModelInstanceName(instance)] = np.array(
                    plant.GetPositions(context, instance))
        return SceneSnapshot(positions, self._root_context.get_time())


# ----- geometry of the scene's objects -----------------------------------


def _shape_corners(shape) -> np.ndarray:
    """Points whose bounding box is the shape's (in the geometry frame)."""
    if isinstance(shape, Box):
        half = np.array([shape.width(), shape.depth(), shape.height()]) / 2
    elif isinstance(shape, Sphere):
        half = np.full(3, shape.radius())
    elif isinstance(shape, Cylinder):
        half = np.array([shape.radius(), shape.radius(),
                         shape.length() / 2])
    elif isinstance(shape, Capsule):
        half = np.array([shape.radius(), shape.radius(),
                         shape.length() / 2 + shape.radius()])
    elif isinstance(shape, (Mesh, Convex)):
        import trimesh
        mesh = trimesh.load(str(shape.source().path()), force="mesh")
        return np.asarray(mesh.bounds) * shape.scale3()
    else:
        return np.zeros((1, 3))
    return np.array([-half, half])


def body_bounding_box(plant, scene_graph_inspector, body):
    """(lower, upper) corners of the body's collision geometry in its frame."""
    points = []
    for geometry_id in plant.GetCollisionGeometriesForBody(body):
        X_BG = scene_graph_inspector.GetPoseInFrame(geometry_id)
        corners = _shape_corners(scene_graph_inspector.GetShape(geometry_id))
        lower, upper = corners.min(axis=0), corners.max(axis=0)
        for x in (lower[0], upper[0]):
            for y in (lower[1], upper[1]):
                for z in (lower[2], upper[2]):
                    points.append(X_BG @ np.array([x, y, z]))
    if not points:
        return np.zeros(3), np.zeros(3)
    points = np.array(points)
    return points.min(axis=0), points.max(axis=0)


@dc.dataclass(frozen=True)
class SceneObject:
    name: str  # model instance name (and body name)
    X_WO: RigidTransform
    lower_O: np.ndarray  # bounding box in the object frame
    upper_O: np.ndarray
    movable: bool = True  # a free body (welded objects are targets only)
    # The model's named frames (a rack's arm_root/arm_tip, a mug's
    # handle_opening), as poses in the object frame.
    frames_O: dict = dc.field(default_factory=dict)
    # A body on a prismatic joint to the world (a drawer): the joint's
    # axis in the world, its position and its limits (m); None otherwise.
    slide_axis_W: np.ndarray | None = None
    slide_position: float = 0.0
    slide_limits: tuple = (0.0, 0.0)

    @property
    def slides(self) -> bool:
        return self.slide_axis_W is not None

    def slid_to(self, position: float) -> RigidTransform:
        """Its pose with the joint at `position` (clamped to the limits)."""
        position = float(np.clip(position, *self.slide_limits))
        return RigidTransform(self.X_WO.rotation(), self.X_WO.translation()
                              + (position - self.slide_position)
                              * self.slide_axis_W)

    def frame_W(self, name: str) -> np.ndarray:
        """The world position of one of the object's named frames."""
        if name not in self.frames_O:
            raise ValueError(f"object {self.name!r} has no frame {name!r} "
                             f"(frames: {sorted(self.frames_O)})")
        return self.X_WO @ self.frames_O[name].translation()

    @property
    def half_extents(self) -> np.ndarray:
        return 0.5 * (self.upper_O - self.lower_O)

    def top_z(self) -> float:
        corners = np.array([[x, y, z] for x in (self.lower_O[0],
                                                self.upper_O[0])
                            for y in (self.lower_O[1], self.upper_O[1])
                            for z in (self.lower_O[2], self.upper_O[2])])
        return float(np.max((self.X_WO @ corners.T)[2]))

    def bottom_z(self) -> float:
        corners = np.array([[x, y, z] for x in (self.lower_O[0],
                                                self.upper_O[0])
                            for y in (self.lower_O[1], self.upper_O[1])
                            for z in (self.lower_O[2], self.upper_O[2])])
        return float(np.min((self.X_WO @ corners.T)[2]))

    def center_W(self) -> np.ndarray:
        return self.X_WO @ (0.5 * (self.lower_O + self.upper_O))


# ----- the imagined motion ------------------------------------------------


@dc.dataclass
class RolloutPlan:
    """Per-frame poses of the hand and the moved object, and what was drawn.

    Frame 0 is the conditioning image: the hand is not yet in view.
    """

    moved_object: str
    X_WO: list  # per frame, the moved object's pose
    X_WH: list  # per frame, the hand's pose (None: not in the scene)
    postures: list  # per frame, HandPosture
    hand_rendered: list  # per frame, bool
    contact_finger: str
    artifacts: list
    frame_times: np.ndarray  # the imagined time each frame shows
    warp: np.ndarray | None = None  # per frame 2x3 affine, or None
    goal_X_WO: RigidTransform | None = None
    # Objects that ride along with the moved one (what lies in a drawer),
    # by name: their pose in the moved object's frame at frame 0.
    riders: dict = dc.field(default_factory=dict)

    def rider_pose(self, name: str, k: int) -> RigidTransform:
        return self.X_WO[k] @ self.riders[name]


def _min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s ** 2)


def _interpolate(X_a: RigidTransform, X_b: RigidTransform, s: float,
                 lift: float = 0.0) -> RigidTransform:
    p = (1 - s) * X_a.translation() + s * X_b.translation()
    p = p + np.array([0, 0, lift * np.sin(np.pi * s)])
    q = X_a.rotation().ToQuaternion().slerp(s, X_b.rotation().ToQuaternion())
    return RigidTransform(RotationMatrix(q), p)


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# Hanging: where along a rack's arm (from its root, as a fraction of the
# arm) the handle goes, and how far above the arm's axis the handle
# opening's middle is left when the hand lets go (the mug then drops a few
# millimetres until the opening's top bar rests on the arm).
HANG_ALONG_ARM = 0.55
HANG_DROP = 0.01
# How far beyond the arm's tip the handle lines up before it slides on.
HANG_LEAD_IN = 0.05
# The fraction of a carry with a lead-in (a hang, a hole) spent reaching it.
LEAD_IN_CARRY_SPLIT = 0.65


def is_hang(action: Action, objects: dict) -> bool:
    """Whether the action hangs a handled object on a target's arm."""
    target = objects.get(action.target)
    obj = objects.get(action.track_object)
    return (action.verb == "hang" and target is not None and obj is not None
            and {"arm_root", "arm_tip"} <= set(target.frames_O)
            and "handle_opening" in obj.frames_O)


def hang_goal_and_lead_in(obj: SceneObject, target: SceneObject):
    """(goal, lead-in) poses of a handled object hung on the target's arm.

    The object turns about z so that its x axis (across the handle) runs
    along the arm; of the two such yaws the one nearer its current yaw. At
    the goal the arm passes through the handle opening, HANG_DROP below the
    opening's middle; the lead-in pose is the goal moved along the arm to
    HANG_LEAD_IN beyond the tip, from where the handle slides on.
    """
    p_W_root, p_W_tip = target.frame_W("arm_root"), target.frame_W("arm_tip")
    along = p_W_tip - p_W_root
    arm_length = float(np.linalg.norm(along[:2]))
    if arm_length < 1e-6:
        raise ValueError(f"the arm of {target.name!r} is vertical; the twin "
                         f"hangs only on horizontal arms")
    u = np.append(along[:2] / arm_length, 0.0)
    arm_yaw = float(np.arctan2(u[1], u[0]))
    current_yaw = RollPitchYaw(obj.X_WO.rotation()).yaw_angle()
    yaw = min((arm_yaw, arm_yaw + np.pi), key=lambda candidate: abs(
        np.angle(np.exp(1j * (candidate - current_yaw)))))
    R_goal = RotationMatrix.MakeZRotation(yaw)
    p_W_hang = p_W_root + HANG_ALONG_ARM * along
    p_O_opening = obj.frames_O["handle_opening"].translation()
    p_goal = p_W_hang - R_goal @ p_O_opening + [0, 0, -HANG_DROP]
    lead = (1.0 - HANG_ALONG_ARM) * arm_length + HANG_LEAD_IN
    return (RigidTransform(R_goal, p_goal),
            RigidTransform(R_goal, p_goal + lead * u))


# Pouring: the vessel pitches its spout side (+x) down by POUR_PITCH with
# the spout's tip POUR_HEIGHT above the target's rim, turning about a
# point on its axis at POUR_PIVOT of its height (where a hand holds a can:
# the wrist, not the base, turns).
POUR_PITCH = np.radians(42.0)
POUR_HEIGHT = 0.07
POUR_PIVOT = 0.85
POUR_MAX_KEPT_YAW = np.radians(60.0)
# The frames of a pour video (fractions of the video): reach, close, move
# to the pre-pour pose, tilt, hold, tilt back, set down; the rest releases
# and retreats. The hold is what waters the plant.
POUR_PHASES = (0.22, 0.07, 0.17, 0.1, 0.22, 0.07, 0.1)


# Insertion into a hole: the receptacle names a frame hole_<object> at the
# hole's floor centre (a board's holes); the object's frame is its bottom
# centre. The object lines up HOLE_LEAD_IN above the floor, then goes
# straight down.
HOLE_LEAD_IN = 0.05


def hole_frame_name(action: Action, objects: dict, moved: str):
    """The target's frame for the moved object's hole, or None."""
    target = objects.get(action.target)
    name = f"hole_{moved}"
    if (target is not None and (action.relation or "in") == "in"
            and action.verb in ("insert", "pick_place", "put", "place")
            and name in target.frames_O):
        return name
    return None


# A part that starts in its hole (jammed in its mouth, half in) comes out
# straight up to the lead-in height first: carried on the arc at once it
# would be dragged sideways through the hole's wall. The fraction of the
# carry that the lift out takes:
LEAD_OUT_CARRY_SPLIT = 0.2
# How far off its hole's axis (the bottom centre) a part still counts as
# in it: a tilted part's bottom leans off by a few millimetres.
LEAD_OUT_AXIS_RADIUS = 0.01


def hole_lead_out(obj: SceneObject, objects: dict) -> RigidTransform | None:
    """The object's pose lifted straight up out of its own hole (some
    object's frame hole_<object>) to HOLE_LEAD_IN above the floor, keeping
    its orientation; None where it is not in its hole."""
    for other in objects.values():
        frame = other.frames_O.get(f"hole_{obj.name}")
        if other.name == obj.name or frame is None:
            continue
        p_WH = (other.X_WO @ frame).translation()
        p_WO = obj.X_WO.translation()
        if (np.linalg.norm(p_WO[:2] - p_WH[:2]) <= LEAD_OUT_AXIS_RADIUS
                and p_WO[2] < p_WH[2] + HOLE_LEAD_IN):
            return RigidTransform(obj.X_WO.rotation(), np.append(
                p_WO[:2], p_WH[2] + HOLE_LEAD_IN))
    return None


# An object that lies in a drawer comes straight up out of it first,
# until its bottom is this far above both the drawer's top and where it
# goes: carried on the arc at once, it would be dragged through the
# drawer's wall and, on its way to the cabinet's top, through the
# cabinet's front above the open drawer (search seed 9: the finger ran
# into the front, the block was let go in the drawer).
DRAWER_LEAD_OUT_CLEARANCE = 0.03


def drawer_lead_out(obj: SceneObject, objects: dict,
                    X_WO_goal: RigidTransform) -> RigidTransform | None:
    """The object's pose lifted straight up out of the drawer it lies in
    (a body on a slide whose box holds its centre) until its bottom is
    DRAWER_LEAD_OUT_CLEARANCE above the higher of the drawer's top and
    its bottom at X_WO_goal, keeping its orientation; None where it lies
    in no drawer or is that high already."""
    p_WO = obj.X_WO.translation()
    bottom_below_origin = p_WO[2] - obj.bottom_z()
    for other in objects.values():
        if not other.slides or obj.name not in _riders(other, objects):
            continue
        goal_bottom = X_WO_goal.translation()[2] - bottom_below_origin
        rise = (max(other.top_z(), goal_bottom)
                + DRAWER_LEAD_OUT_CLEARANCE - obj.bottom_z())
        if rise <= 0.0:
            return None
        return RigidTransform(obj.X_WO.rotation(), p_WO + [0.0, 0.0, rise])
    return None


def hole_goal(obj: SceneObject, target: SceneObject,
              frame: str) -> RigidTransform:
    """The object in its hole: its bottom centre on the hole's floor,
    turned about z to the hole's yaw or half a turn from it, whichever is
    nearer its own (the boards' profiles, round, square and hexagonal, all
    repeat every half turn)."""
    X_WH = target.X_WO @ target.frames_O[frame]
    hole_yaw = RollPitchYaw(X_WH.rotation()).yaw_angle()
    current_yaw = RollPitchYaw(obj.X_WO.rotation()).yaw_angle()
    yaw = min((hole_yaw, hole_yaw + np.pi), key=lambda candidate: abs(
        np.angle(np.exp(1j * (candidate - current_yaw)))))
    return RigidTransform(RotationMatrix.MakeZRotation(yaw),
                          X_WH.translation())


def is_pour(action: Action, objects: dict) -> bool:
    """Whether the action pours from a spouted object over a target's rim."""
    target = objects.get(action.target)
    obj = objects.get(action.track_object)
    return (action.verb == "pour" and target is not None and obj is not None
            and "pot_rim_centre" in target.frames_O
            and "spout_tip" in obj.frames_O)


def pour_poses(obj: SceneObject, target: SceneObject):
    """(pre-pour, pour, set-down) poses of a spouted object.

    The spout faces the target: the object keeps its yaw when its +x (the
    spout's side) is within POUR_MAX_KEPT_YAW of the direction to the
    target, else turns to face it. The pour pose pitches it
    by POUR_PITCH with the spout's tip POUR_HEIGHT above the target's rim
    centre; the pre-pour pose is upright with the pivot (on its axis, at
    POUR_PIVOT of its height) where the pour pose has it; the set-down pose
    is the pre-pour pose lowered onto the support it started on.
    """
    p_W_rim = target.frame_W("pot_rim_centre")
    towards = p_W_rim[:2] - obj.X_WO.translation()[:2]
    if np.linalg.norm(towards) < 1e-6:
        raise ValueError(f"{obj.name!r} stands on {target.name!r}'s rim; "
                         f"the twin cannot pour from there")
    yaw = float(np.arctan2(towards[1], towards[0]))
    current_yaw = RollPitchYaw(obj.X_WO.rotation()).yaw_angle()
    if abs(np.angle(np.exp(1j * (yaw - current_yaw)))) <= POUR_MAX_KEPT_YAW:
        # Lift and tilt, no turn: the pour stands where the spout, pointing
        # as it does, reaches over the rim.
        yaw = current_yaw
    R_upright = RotationMatrix.MakeZRotation(yaw)
    R_pour = R_upright @ RotationMatrix.MakeYRotation(POUR_PITCH)
    p_O_tip = obj.frames_O["spout_tip"].translation()
    p_W_tip = p_W_rim + [0.0, 0.0, POUR_HEIGHT]
    X_pour = RigidTransform(R_pour, p_W_tip - R_pour @ p_O_tip)
    p_O_pivot = np.array([0.0, 0.0, POUR_PIVOT * obj.upper_O[2]])
    p_W_pivot = X_pour @ p_O_pivot
    X_pre = RigidTransform(R_upright, p_W_pivot - R_upright @ p_O_pivot)
    X_down = RigidTransform(R_upright, np.append(
        X_pre.translation()[:2], obj.X_WO.translation()[2]))
    return X_pre, X_pour, X_down


def goal_pose(action: Action, objects: dict, moved: str) -> RigidTransform:
    """Where the action puts the moved object (its frame's pose)."""
    obj = objects[moved]
    if action.target and action.target not in objects:
        raise ValueError(f"Action.target {action.target!r} is not an object "
                         f"of the scene (known: {sorted(objects)})")
    target = objects.get(action.target)
    if obj.slides:
        return slide_goal(action, obj)
    if is_hang(action, objects) and moved == action.track_object:
        return hang_goal_and_lead_in(obj, target)[0]
    if is_pour(action, objects) and moved == action.track_object:
        return pour_poses(obj, target)[2]
    if hole_frame_name(action, objects, moved) is not None:
        return hole_goal(obj, target, hole_frame_name(action, objects,
                                                      moved))
    relation = action.relation or ("on" if target is not None else "")
    # Keep the object's orientation: the hand carries it without turning it
    # (a placement is judged by position; a turn would only add the
    # rotation a grounding must recover).
    yaw = RollPitchYaw(obj.X_WO.rotation()).yaw_angle()
    R_goal = RotationMatrix.MakeZRotation(yaw)
    center_offset_O = 0.5 * (obj.lower_O + obj.upper_O)
    half_height = obj.half_extents[2]
    if target is None:
        if action.verb in ("lift", "pick", "pick_up"):
            p = obj.center_W() + [0, 0, 0.12]
        else:
            raise ValueError(f"Action {action.text!r} has no target to move "
                             f"the object to")
    elif relation == "on":
        p = np.append(target.center_W()[:2], target.top_z() + half_height)
    elif relation == "in":
        floor = target.bottom_z() + 0.005
        p = np.append(target.center_W()[:2], floor + half_height)
        if target.name.partition("_")[0] == "slot":
            # A tight square pocket takes the object only square to it:
            # turned to the slot's yaw plus the quarter turn nearest its
            # own (a cube repeats every quarter turn).
            slot_yaw = RollPitchYaw(target.X_WO.rotation()).yaw_angle()
            yaw = min((slot_yaw + k * np.pi / 2 for k in range(4)),
                      key=lambda candidate: abs(np.angle(np.exp(
                          1j * (candidate - yaw)))))
            R_goal = RotationMatrix.MakeZRotation(yaw)
    elif relation in ("beside", "left_of", "right_of", "in_front_of",
                      "behind", "toward"):
        directions = {"left_of": [0, 1, 0], "right_of": [0, -1, 0],
                      "in_front_of": [1, 0, 0], "behind": [-1, 0, 0]}
        if relation in directions:
            direction = np.array(directions[relation], dtype=float)
        else:
            direction = obj.center_W() - target.center_W()
            direction[2] = 0
            direction = _unit(direction)
        gap = (target.half_extents[:2].max() + obj.half_extents[:2].max()
               + (0.0 if relation == "toward" else SIDE_GAP_M))
        p = target.center_W() + gap * direction
        p[2] = target.bottom_z() + half_height
    else:
        raise ValueError(f"Action.relation {relation!r} is not understood "
                         f"by the twin video model")
    p = np.asarray(p, dtype=float)
    # p is where the object's bounding-box centre goes.
    return RigidTransform(R_goal, p - R_goal @ center_offset_O)


def _pour_pose_at(k, keys, X_start, X_pre, X_pour, X_down, lift):
    """The object's pose at frame k of a pour's carry. keys: the frames
    that end the grasp, the move, the tilt, the hold, the tilt back and
    the set-down."""
    closed, moved, tilted, held, back, down = keys

    def fraction(a, b):
        return _min_jerk((k - a) / max(b - a, 1))

    if k <= moved:
        return _interpolate(X_start, X_pre, fraction(closed, moved), lift)
    if k <= tilted:
        return _interpolate(X_pre, X_pour, fraction(moved, tilted))
    if k <= held:
        return X_pour
    if k <= back:
        return _interpolate(X_pour, X_pre, fraction(held, back))
    return _interpolate(X_pre, X_down, fraction(back, down))


def _grasp_frame(obj: SceneObject, generator, X_WCamera: RigidTransform):
    """A top-down pinch grasp: hand frame axes and the contact geometry.

    The fingers point along one of the object's horizontal face normals,
    chosen among those across the camera's line of sight, so thumb and
    fingers hold the side faces and the face the camera sees stays in view
    (the point tracker needs it), with a seeded choice of side.
    """
    R_WO = obj.X_WO.rotation().matrix()
    normals = [R_WO[:, 0], -R_WO[:, 0], R_WO[:, 1], -R_WO[:, 1]]
    half = obj.half_extents

    def half_width(n):
        # The object's half-width along a horizontal direction.
        x = _unit(np.append(n[:2], 0.0))
        return (abs(np.dot(x, R_WO[:, 0])) * half[0]
                + abs(np.dot(x, R_WO[:, 1])) * half[1])

    view = obj.center_W() - X_WCamera.translation()
    view[2] = 0
    # Across the line of sight first, among the widths a hand can pinch (a
    # watering can is pinched across its tank, not along its spout).
    scores = [-abs(float(np.dot(_unit(n), _unit(view))))
              - (10.0 if half_width(n) > MAX_PINCH_HALF_WIDTH else 0.0)
              for n in normals]
    order = np.argsort(scores)[::-1]
    choice = order[0] if generator.random() < 0.5 else order[1]
    x_H = _unit(np.append(normals[choice][:2], 0.0))
    z_H = np.array([0.0, 0.0, -1.0])
    y_H = np.cross(z_H, x_H)
    R_WH = RotationMatrix(np.column_stack([x_H, y_H, z_H]))
    return R_WH, half_width(normals[choice])


def _grasp_posture_and_pose(obj: SceneObject, R_WH: RotationMatrix,
                            half_along: float, generator):
    """The hand pose and finger posture that pinch the object."""
    clearance = 0.03
    half_height = obj.half_extents[2]
    # Object centre in the hand frame: below the palm, the far face just
    # inside the MCP row.
    x_center = 0.086 - half_along - 0.004 + generator.uniform(-0.003, 0.003)
    z_center = PALM_SIZE[2] / 2 + clearance + half_height
    p_HO = np.array([x_center, 0.0, z_center])
    angles = {}
    # Fingertips high on the side faces: the lower half of each face stays
    # in view for the point tracker (a pinch at mid height hides it).
    grasp_height = z_center - 0.45 * half_height
    # Index and middle on the far face; ring and little higher on it,
    # clear of the top edge.
    for name, height in (("index", grasp_height), ("middle", grasp_height),
                         ("ring", z_center - 0.75 * half_height),
                         ("little", z_center - 0.9 * half_height)):
        finger = FINGER_BY_NAME[name]
        target = [x_center + half_along + finger.radius + 0.001,
                  finger.p_HBase[1], height]
        angles[name] = solve_finger_angles(finger, target, (0.9, 0.7))
    # The thumb on the near face, curling toward the object.
    thumb = FINGER_BY_NAME["thumb"]
    thumb_target = np.array([x_center - half_along - thumb.radius - 0.001,
                             0.012, grasp_height])
    thumb_plane, angles["thumb"] = aim_finger(
        thumb, thumb_target, bend_toward_H=[1.0, -0.3, 0.0])
    posture = HandPosture(angles, thumb_plane)
    X_WO_center = RigidTransform(obj.X_WO.rotation(), obj.center_W())
    X_WH = RigidTransform(R_WH, X_WO_center.translation()
                          - R_WH.matrix() @ p_HO)
    return X_WH, posture


def _push_posture_and_pose(obj: SceneObject, direction_W, finger: str):
    """A hand pointing one finger at the object's face opposite `direction`."""
    direction = _unit(np.append(np.asarray(direction_W)[:2], 0.0))
    # The finger points forward and 40 degrees down.
    x_H = _unit(direction * np.cos(0.7) + np.array([0, 0, -np.sin(0.7)]))
    y_H = _unit(np.cross([0.0, 0.0, 1.0], direction))
    z_H = np.cross(x_H, y_H)
    R_WH = RotationMatrix(np.column_stack([x_H, y_H, z_H]))
    angles = {name: (1.1, 1.3, 0.9) for name in FINGER_BY_NAME}
    angles[finger] = (0.05, 0.1, 0.07)
    if finger != "thumb":
        angles["thumb"] = (0.6, 0.6, 0.4)
    posture = HandPosture(angles)
    half = obj.half_extents
    R_WO = obj.X_WO.rotation().matrix()
    extent = abs(np.dot(direction, R_WO[:, 0])) * half[0] + abs(
        np.dot(direction, R_WO[:, 1])) * half[1]
    radius = FINGER_BY_NAME[finger].radius
    p_contact = obj.center_W() - (extent + radius) * direction
    tip_H = keypoints_W(RigidTransform(R_WH, np.zeros(3)), posture)[
        fingertip_index(finger)]
    X_WH = RigidTransform(R_WH, p_contact - tip_H)
    return X_WH, posture


def _phase_frames(T, phase_ends, X_WO_start, X_WO_goal, X_HO, hand_poses,
                  posture_open, posture_contact, carry_pose):
    """Per-frame (object poses, hand poses, postures, hand drawn) of a
    reach, close, carry, release and retreat.

    phase_ends: the last frames of the reach, the close, the carry and the
    release; hand_poses: the hand's start, pre-contact, contact, goal and
    end poses; carry_pose(k, s): the object's pose at carry frame k, s in
    [0, 1] the carry's min-jerk progress (the hand holds it by X_HO).
    Frame 0 is the conditioning image: no hand.
    """
    reach_end, close_end, carry_end, release_end = phase_ends
    X_WH_start, X_WH_pre, X_WH_contact, X_WH_goal, X_WH_end = hand_poses
    X_WO, X_WH, postures, rendered = [X_WO_start], [None], [posture_open], [
        False]
    for k in range(1, T):
        if k <= reach_end:
            s = _min_jerk((k - 1) / max(reach_end - 1, 1))
            hand = (_interpolate(X_WH_start, X_WH_pre, s / 0.75) if s < 0.75
                    else _interpolate(X_WH_pre, X_WH_contact,
                                      (s - 0.75) / 0.25))
            posture, object_pose = posture_open, X_WO_start
        elif k <= close_end:
            s = (k - reach_end) / (close_end - reach_end)
            hand, object_pose = X_WH_contact, X_WO_start
            posture = posture_open.interpolate(posture_contact, s)
        elif k <= carry_end:
            s = _min_jerk((k - close_end) / (carry_end - close_end))
            object_pose = carry_pose(k, s)
            hand, posture = object_pose @ X_HO.inverse(), posture_contact
        elif k <= release_end:
            s = (k - carry_end) / max(release_end - carry_end, 1)
            object_pose, hand = X_WO_goal, X_WH_goal
            posture = posture_contact.interpolate(posture_open, s)
        else:
            s = _min_jerk((k - release_end) / max(T - 1 - release_end, 1))
            object_pose, posture = X_WO_goal, posture_open
            hand = _interpolate(X_WH_goal, X_WH_end, s)
        X_WO.append(object_pose)
        X_WH.append(hand)
        postures.append(posture)
        rendered.append(True)
    return X_WO, X_WH, postures, rendered


def _temporal_jitter_order(T: int, generator) -> np.ndarray:
    """The frames the temporal_jitter artifact shows, in order: each frame
    index moved by a normal draw (1.2 frames), never going back, frame 0
    kept."""
    order = np.clip(np.round(np.arange(T) + generator.normal(
        0, 1.2, T)).astype(int), 0, T - 1)
    order = np.maximum.accumulate(order)
    order[0] = 0
    return order


def _geometric_warp(T: int, generator) -> np.ndarray:
    """Per-frame 2x3 affines of the geometric_warp artifact: a growing
    zoom of 2-5 % and a turn of up to 0.05 rad by the last frame."""
    warp = np.zeros((T, 2, 3))
    amplitude = generator.uniform(0.02, 0.05)
    angle = generator.uniform(-0.05, 0.05)
    for k in range(T):
        t = k / (T - 1)
        scale = 1.0 + amplitude * t
        c, d = np.cos(angle * t) * scale, np.sin(angle * t) * scale
        warp[k] = [[c, -d, 0.0], [d, c, 0.0]]
    return warp


# The kinds of object a target's name may call a container by: a
# vision-language model says "the yellow bin" for the yellow slot.
CONTAINER_KINDS = ("bin", "slot", "box", "container", "tray")


def resolve_scene_name(name: str, scene_names) -> str:
    """The scene's name for an action's object: itself when the scene has
    it, else for a container "<kind>_<colour>" the scene's one container
    of that colour under another kind; unchanged if there is none or more
    than one (the caller's error then names it)."""
    names = set(scene_names)
    if not name or name in names:
        return name
    kind, _, colour = name.partition("_")
    if kind not in CONTAINER_KINDS or not colour:
        return name
    matches = [other for other in names
               if other.partition("_")[0] in CONTAINER_KINDS
               and other.partition("_")[2] == colour]
    return matches[0] if len(matches) == 1 else name


def resolve_scene_names(action: Action, scene_names) -> Action:
    """The action with its target in the scene's names (the object it
    moves must be named exactly: the grounding segments it by name)."""
    target = resolve_scene_name(action.target, scene_names)
    if target == action.target:
        return action
    return dc.replace(action, target=target)


# A drawer opened by the twin slides to this share of its travel.
SLIDE_OPEN_FRACTION = 0.85
# The handle the hand pulls: the drawer's frame named so, and the size the
# hand pinches it at (half-extents in the drawer frame, m).
HANDLE_FRAME = "handle_centre"
HANDLE_HALF_EXTENTS = (0.008, 0.04, 0.008)


def slide_goal(action: Action, obj: SceneObject) -> RigidTransform:
    """Where opening or closing puts a body on a slide."""
    low, high = obj.slide_limits
    if action.verb == "open":
        return obj.slid_to(low + SLIDE_OPEN_FRACTION * (high - low))
    if action.verb == "close":
        return obj.slid_to(low)
    raise ValueError(f"Action.verb {action.verb!r}: the twin only opens or "
                     f"closes {obj.name!r} (it slides on a joint)")


def _riders(obj: SceneObject, objects: dict) -> dict:
    """The free objects whose centre is inside obj's bounding box (what a
    drawer holds), as poses in obj's frame."""
    X_OW = obj.X_WO.inverse()
    riders = {}
    for name, other in objects.items():
        if name == obj.name or not other.movable:
            continue
        p_O = X_OW @ other.center_W()
        if np.all(p_O >= obj.lower_O) and np.all(p_O <= obj.upper_O):
            riders[name] = X_OW @ other.X_WO
    return riders


def _plan_slide(action: Action, objects: dict, X_WCamera: RigidTransform,
                config: TwinVideoConfig, generator: np.random.Generator,
                goal_override, draw_artifacts) -> RolloutPlan:
    """A hand pulls (or pushes) a drawer along its slide by its handle.

    Of the artifacts, those that make sense for a body on a joint are
    drawn: a placement error changes how far it slides, the hand may
    leave the view, the frames may jitter, the image may warp; the others
    (a wrong object, telekinesis, an implausible turn) are not.
    """
    obj = objects[action.track_object]
    probabilities = config.probabilities()
    artifacts = []
    if draw_artifacts:
        for name in ARTIFACTS:
            if generator.random() < probabilities[name] and name in (
                    "placement_error", "hand_out_of_view", "temporal_jitter",
                    "geometric_warp"):
                artifacts.append(name)
    X_WO_goal = goal_override if goal_override is not None else (
        slide_goal(action, obj))
    travel = float((X_WO_goal.translation() - obj.X_WO.translation())
                   @ obj.slide_axis_W)
    if "placement_error" in artifacts:
        low, high = config.placement_error_range_m
        travel -= np.sign(travel or 1.0) * generator.uniform(low, 2 * high)
    X_WO_goal = obj.slid_to(obj.slide_position + travel)
    # The hand pinches the handle across its bar, fingers behind it (on the
    # drawer's side), thumb in front.
    X_O_handle = obj.frames_O.get(HANDLE_FRAME, RigidTransform(
        0.5 * (obj.lower_O + obj.upper_O)))
    half = np.asarray(HANDLE_HALF_EXTENTS)
    handle = SceneObject(HANDLE_FRAME, obj.X_WO @ X_O_handle, -half, half,
                         movable=False)
    x_H = -np.append(obj.slide_axis_W[:2], 0.0)
    x_H = _unit(x_H) if np.linalg.norm(x_H) > 1e-9 else np.array(
        [1.0, 0.0, 0.0])
    z_H = np.array([0.0, 0.0, -1.0])
    R_WH = RotationMatrix(np.column_stack([x_H, np.cross(z_H, x_H), z_H]))
    X_WH_contact, posture_contact = _grasp_posture_and_pose(
        handle, R_WH, half[0], generator)
    posture_open = HandPosture.open(0.1, posture_contact.thumb_plane)
    X_HO = X_WH_contact.inverse() @ obj.X_WO
    X_WH_goal = X_WO_goal @ X_HO.inverse()
    back = -x_H
    X_WH_start = RigidTransform(R_WH, X_WH_contact.translation()
                                + 0.15 * back + [0, 0, 0.2])
    X_WH_pre = RigidTransform(R_WH, X_WH_contact.translation()
                              + [0, 0, 0.05])
    X_WH_end = RigidTransform(R_WH, X_WH_goal.translation()
                              + 0.08 * back + [0, 0, 0.15])

    T = config.num_frames
    reach_end = int(round(T * generator.uniform(0.27, 0.33)))
    close_end = reach_end + max(2, int(round(T * 0.1)))
    carry_end = min(close_end + int(round(T * generator.uniform(0.37, 0.42))),
                    T - 4)
    release_end = min(carry_end + 3, T - 1)
    X_WO, X_WH, postures, rendered = _phase_frames(
        T, (reach_end, close_end, carry_end, release_end), obj.X_WO,
        X_WO_goal, X_HO, (X_WH_start, X_WH_pre, X_WH_contact, X_WH_goal,
                          X_WH_end), posture_open, posture_contact,
        lambda k, s: _interpolate(obj.X_WO, X_WO_goal, s))
    if "hand_out_of_view" in artifacts:
        for k in range(max(1, reach_end - 3), min(T, close_end + 4)):
            rendered[k] = False
    frame_times = np.arange(T) / config.fps
    if "temporal_jitter" in artifacts:
        order = _temporal_jitter_order(T, generator)
        X_WO, X_WH, postures, rendered = (
            [values[i] for i in order]
            for values in (X_WO, X_WH, postures, rendered))
        frame_times = frame_times[order]
    warp = (_geometric_warp(T, generator) if "geometric_warp" in artifacts
            else None)
    return RolloutPlan(moved_object=obj.name, X_WO=X_WO, X_WH=X_WH,
                       postures=postures, hand_rendered=rendered,
                       contact_finger="index", artifacts=artifacts,
                       frame_times=frame_times, warp=warp,
                       goal_X_WO=X_WO_goal, riders=_riders(obj, objects))


def plan_rollout(action: Action, objects: dict, X_WCamera: RigidTransform,
                 config: TwinVideoConfig, generator: np.random.Generator,
                 goal_override: RigidTransform | None = None,
                 contact_finger: str = "index",
                 draw_artifacts: bool = True) -> RolloutPlan:
    """The imagined motion of one rollout (pure; no rendering)."""
    if action.track_object not in objects or not (
            objects[action.track_object].movable
            or objects[action.track_object].slides):
        raise ValueError(
            f"Action.track_object {action.track_object!r} is not a movable "
            f"object of the scene (movable: "
            f"{sorted(n for n, o in objects.items() if o.movable)}; on "
            f"slides: {sorted(n for n, o in objects.items() if o.slides)})")
    if objects[action.track_object].slides:
        return _plan_slide(action, objects, X_WCamera, config, generator,
                           goal_override, draw_artifacts)
    probabilities = config.probabilities()
    artifacts = []
    if draw_artifacts:
        for name in ARTIFACTS:
            if generator.random() < probabilities[name]:
                artifacts.append(name)
    moved = action.track_object
    if "wrong_object" in artifacts:
        # The nearest other object the hand can pinch (a rack or a saucer
        # is wider than its thumb reaches).
        others = [name for name, other in objects.items()
                  if name != moved and other.movable
                  and min(other.half_extents[:2]) <= MAX_PINCH_HALF_WIDTH]
        if others:
            distances = [np.linalg.norm(objects[o].center_W()
                                        - objects[moved].center_W())
                         for o in others]
            moved = others[int(np.argmin(distances))]
        else:
            artifacts.remove("wrong_object")
    obj = objects[moved]
    if goal_override is not None:
        X_WO_goal = goal_override
    else:
        X_WO_goal = goal_pose(action, objects, action.track_object)
        jitter = generator.uniform(-config.goal_jitter, config.goal_jitter,
                                   2)
        X_WO_goal = RigidTransform(X_WO_goal.rotation(),
                                   X_WO_goal.translation()
                                   + np.append(jitter, 0.0))
        if moved != action.track_object:
            # The wrong object goes where the right one should have.
            X_WO_goal = RigidTransform(
                X_WO_goal.rotation(), X_WO_goal.translation()
                + [0, 0, obj.half_extents[2]
                   - objects[action.track_object].half_extents[2]])
    if "placement_error" in artifacts:
        scale = 2.0 if config.severity == "hard" else 1.0
        low, high = config.placement_error_range_m
        offset = generator.uniform(low, high * scale) * _unit(
            generator.normal(size=2))
        X_WO_goal = RigidTransform(
            X_WO_goal.rotation() @ RotationMatrix.MakeZRotation(
                generator.uniform(-0.15, 0.15)),
            X_WO_goal.translation() + np.append(offset, 0.0))

    T = config.num_frames
    pouring = (moved == action.track_object and action.verb not in
               PUSH_VERBS and is_pour(action, objects))
    # Phase boundaries as fractions of the video, jittered per rollout.
    reach_end = int(round(T * generator.uniform(0.27, 0.33)))
    close_end = reach_end + max(2, int(round(T * 0.1)))
    carry_end = close_end + int(round(T * generator.uniform(0.37, 0.42)))
    carry_end = min(carry_end, T - 4)
    release_end = min(carry_end + 3, T - 1)
    pour_keys = None
    if pouring:
        # The carry is longer (move, tilt, hold, tilt back, set down): the
        # reach and the release are quicker.
        bounds = np.round(T * np.cumsum(POUR_PHASES)).astype(int)
        reach_end, close_end = int(bounds[0]), int(bounds[1])
        pour_keys = [int(b) for b in bounds[1:]]  # ends of the carry's parts
        carry_end = min(pour_keys[-1], T - 2)
        pour_keys[-1] = carry_end
        release_end = min(carry_end + 1, T - 1)
        X_pre, X_pour, _ = pour_poses(obj, objects[action.target])
        # Whatever moved the goal (jitter, a placement error) moves the
        # whole pour with it.
        shift = X_WO_goal.translation() - goal_pose(
            action, objects, action.track_object).translation()
        X_pre = RigidTransform(X_pre.rotation(), X_pre.translation() + shift)
        X_pour = RigidTransform(X_pour.rotation(),
                                X_pour.translation() + shift)

    pushing = action.verb in PUSH_VERBS
    if pushing:
        direction = X_WO_goal.translation() - obj.X_WO.translation()
        direction[2] = 0
        if np.linalg.norm(direction) < 1e-6:
            direction = obj.center_W() - X_WCamera.translation()
        X_WH_contact, posture_contact = _push_posture_and_pose(
            obj, direction, contact_finger)
        # A push translates the object on its support; no lift, no turn.
        X_WO_goal = RigidTransform(obj.X_WO.rotation(),
                                   np.append(X_WO_goal.translation()[:2],
                                             obj.X_WO.translation()[2]))
        posture_open = posture_contact
        lift = 0.0
    else:
        R_WH, half_along = _grasp_frame(obj, generator, X_WCamera)
        X_WH_contact, posture_contact = _grasp_posture_and_pose(
            obj, R_WH, half_along, generator)
        posture_open = HandPosture.open(0.1, posture_contact.thumb_plane)
        lift = config.lift_height * generator.uniform(0.8, 1.2)
    if "implausible_motion" in artifacts:
        lift = -0.6 * config.lift_height  # through the table
    # A hang slides the handle onto the arm from beyond its tip, a peg
    # goes into its hole straight down from above it: the carry goes to a
    # lead-in pose first, then along the last stretch.
    X_WO_lead_in = None
    if (not pushing and moved == action.track_object
            and is_hang(action, objects)):
        # The offset, not the pose: it keeps what the goal drew (jitter,
        # a placement error).
        X_WO_hung, X_WO_hang_lead_in = hang_goal_and_lead_in(
            obj, objects[action.target])
        X_WO_lead_in = RigidTransform(
            X_WO_goal.rotation(), X_WO_goal.translation()
            + X_WO_hang_lead_in.translation() - X_WO_hung.translation())
    elif not pushing and hole_frame_name(action, objects, moved):
        X_WO_lead_in = RigidTransform(
            X_WO_goal.rotation(),
            X_WO_goal.translation() + [0.0, 0.0, HOLE_LEAD_IN])
    X_WO_lead_out = None
    if not pushing and pour_keys is None:
        X_WO_lead_out = hole_lead_out(obj, objects)
        if X_WO_lead_out is None:
            X_WO_lead_out = drawer_lead_out(obj, objects, X_WO_goal)
    X_HO = X_WH_contact.inverse() @ obj.X_WO
    X_WH_goal = X_WO_goal @ X_HO.inverse()
    # Approach from above and behind the grasp, outside the object.
    back = -X_WH_contact.rotation().matrix()[:, 0]
    X_WH_start = RigidTransform(
        X_WH_contact.rotation(),
        X_WH_contact.translation() + 0.18 * back + [0, 0, 0.22])
    X_WH_pre = RigidTransform(X_WH_contact.rotation(),
                              X_WH_contact.translation() + [0, 0, 0.05])
    X_WH_end = RigidTransform(X_WH_goal.rotation(),
                              X_WH_goal.translation() + 0.12 * back
                              + [0, 0, 0.16])

    def carry_pose(k, s):
        # Straight up out of the hole (or the drawer) first, then the rest
        # of the carry from there.
        X_WO_from = obj.X_WO
        lifting = X_WO_lead_out is not None and s < LEAD_OUT_CARRY_SPLIT
        if X_WO_lead_out is not None and not lifting:
            X_WO_from = X_WO_lead_out
            s = (s - LEAD_OUT_CARRY_SPLIT) / (1 - LEAD_OUT_CARRY_SPLIT)
        if lifting:
            pose = _interpolate(obj.X_WO, X_WO_lead_out,
                                s / LEAD_OUT_CARRY_SPLIT)
        elif pour_keys is not None:
            pose = _pour_pose_at(k, pour_keys, obj.X_WO, X_pre, X_pour,
                                 X_WO_goal, lift)
        elif X_WO_lead_in is None:
            pose = _interpolate(X_WO_from, X_WO_goal, s, lift)
        elif s < LEAD_IN_CARRY_SPLIT:
            # Up and over to the lead-in, ending level (no lift bump at
            # the arm), then along the last stretch.
            pose = _interpolate(X_WO_from, X_WO_lead_in,
                                s / LEAD_IN_CARRY_SPLIT)
        else:
            pose = _interpolate(
                X_WO_lead_in, X_WO_goal,
                (s - LEAD_IN_CARRY_SPLIT) / (1 - LEAD_IN_CARRY_SPLIT))
        if "implausible_motion" in artifacts:
            spin = RotationMatrix.MakeZRotation(2.2 * np.sin(np.pi * s))
            pose = RigidTransform(spin @ pose.rotation(), pose.translation())
        return pose

    X_WO, X_WH, postures, rendered = _phase_frames(
        T, (reach_end, close_end, carry_end, release_end), obj.X_WO,
        X_WO_goal, X_HO, (X_WH_start, X_WH_pre, X_WH_contact, X_WH_goal,
                          X_WH_end), posture_open, posture_contact,
        carry_pose)

    if "telekinesis" in artifacts:
        # The hand mimes the motion 12 cm above and behind: the object moves
        # with no contact.
        offset = 0.12 * back + [0, 0, 0.1]
        X_WH = [None if X is None else RigidTransform(
            X.rotation(), X.translation() + offset) for X in X_WH]
    if "hand_out_of_view" in artifacts:
        # The generator loses the hand around contact (drawn out of frame).
        for k in range(max(1, reach_end - 3), min(T, close_end + 4)):
            rendered[k] = False
    frame_times = np.arange(T) / config.fps
    if "temporal_jitter" in artifacts:
        # Frames repeat and skip, and the object shakes a few millimetres.
        order = _temporal_jitter_order(T, generator)
        X_WO = [RigidTransform(X_WO[i].rotation(), X_WO[i].translation()
                               + (generator.normal(0, 0.004, 3)
                                  if i > close_end else 0.0))
                for i in order]
        X_WH = [X_WH[i] for i in order]
        postures = [postures[i] for i in order]
        rendered = [rendered[i] for i in order]
        frame_times = frame_times[order]
    warp = (_geometric_warp(T, generator) if "geometric_warp" in artifacts
            else None)
    return RolloutPlan(moved_object=moved, X_WO=X_WO, X_WH=X_WH,
                       postures=postures, hand_rendered=rendered,
                       contact_finger=contact_finger if pushing else "index",
                       artifacts=artifacts, frame_times=frame_times,
                       warp=warp, goal_X_WO=X_WO_goal)


# ----- rendering ----------------------------------------------------------


def _slide_joint(plant, instance, body):
    """The prismatic joint that holds `body` to the world, or None."""
    for index in plant.GetJointIndices(instance):
        joint = plant.get_joint(index)
        if (isinstance(joint, PrismaticJoint)
                and joint.child_body().index() == body.index()
                and joint.parent_body().index()
                == plant.world_body().index()):
            return joint
    return None


def _named_frames(plant, instance, body) -> dict:
    """The model's own frames on `body` (not its body or model frames), as
    poses in the body frame."""
    frames = {}
    for index in plant.GetFrameIndices(instance):
        frame = plant.get_frame(index)
        if (frame.body().index() == body.index() and not frame.is_body_frame()
                and not frame.name().startswith("__")):
            frames[frame.name()] = frame.GetFixedPoseInBodyFrame()
    return frames


class TwinScene:
    """The twin plant, scene graph and a camera, posed and rendered."""

    def __init__(self, directives, intrinsics: CameraIntrinsics,
                 X_WC: RigidTransform, renderer_name: str = "twin_renderer"):
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        parser = configure_parser(Parser(plant))
        ProcessModelDirectives(ModelDirectives(directives=directives), plant,
                               parser)
        self.hand = add_hand_to_plant(plant)
        plant.Finalize()
        scene_graph.AddRenderer(renderer_name,
                                MakeRenderEngineVtk(RenderEngineVtkParams()))
        info = CameraInfo(intrinsics.width, intrinsics.height, intrinsics.fx,
                          intrinsics.fy, intrinsics.cx, intrinsics.cy)
        core = RenderCameraCore(renderer_name, info, ClippingRange(0.02, 10.0),
                                RigidTransform())
        self.sensor = builder.AddSystem(RgbdSensor(
            parent_id=scene_graph.world_frame_id(), X_PB=X_WC,
            color_camera=ColorRenderCamera(core, False),
            depth_camera=DepthRenderCamera(core, DepthRange(0.02, 9.5))))
        builder.Connect(scene_graph.get_query_output_port(),
                        self.sensor.query_object_input_port())
        self.diagram = builder.Build()
        self.plant, self.scene_graph = plant, scene_graph
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = plant.GetMyMutableContextFromRoot(self.context)
        self.sensor_context = self.sensor.GetMyContextFromRoot(self.context)
        self.intrinsics, self.X_WC = intrinsics, X_WC
        self._far_away = RigidTransform([0.0, 0.0, -50.0])
        inspector = scene_graph.model_inspector()
        self.objects_geometry = {}
        self.objects_frames = {}
        self.objects_slides = {}  # name -> its PrismaticJoint to the world
        for index in range(plant.num_model_instances()):
            instance = ModelInstanceIndex(index)
            name = plant.GetModelInstanceName(instance)
            bodies = plant.GetBodyIndices(instance)
            # Single-body models with collision geometry are the objects
            # (blocks, bins, the table): free ones can be moved, welded
            # ones are targets only.
            if (len(bodies) == 1 and name != HAND_MODEL_NAME
                    and plant.GetCollisionGeometriesForBody(
                        plant.get_body(bodies[0]))):
                body = plant.get_body(bodies[0])
                self.objects_geometry[name] = (body, *body_bounding_box(
                    plant, inspector, body))
                self.objects_frames[name] = _named_frames(plant, instance,
                                                          body)
                slide = _slide_joint(plant, instance, body)
                if slide is not None:
                    self.objects_slides[name] = slide
        # Labels: Drake's MultibodyPlant labels each body by its index.
        self.label_names = {}
        for index in range(plant.num_bodies()):
            body = plant.get_body(BodyIndex(index))
            self.label_names[int(index)] = plant.GetModelInstanceName(
                body.model_instance())
        self.hand_labels = [int(index) for index in plant.GetBodyIndices(
            self.hand.model_instance)]

    def pose_snapshot(self, snapshot: SceneSnapshot):
        plant = self.plant
        for name, q in snapshot.positions_by_model.items():
            if plant.HasModelInstanceNamed(name):
                instance = plant.GetModelInstanceByName(name)
                if plant.num_positions(instance) == len(q):
                    plant.SetPositions(self.plant_context, instance, q)

    def objects(self) -> dict:
        return {name: self.scene_object(name)
                for name in self.objects_geometry}

    def scene_object(self, name: str) -> SceneObject:
        """One object as posed now."""
        body, lower, upper = self.objects_geometry[name]
        slide = {}
        joint = self.objects_slides.get(name)
        if joint is not None:
            X_WF = joint.frame_on_parent().CalcPoseInWorld(self.plant_context)
            slide = dict(
                slide_axis_W=X_WF.rotation() @ joint.translation_axis(),
                slide_position=float(joint.get_translation(
                    self.plant_context)),
                slide_limits=(float(joint.position_lower_limits()[0]),
                              float(joint.position_upper_limits()[0])))
        return SceneObject(name, self.plant.EvalBodyPoseInWorld(
            self.plant_context, body), lower, upper,
            body.is_floating_base_body(), self.objects_frames[name], **slide)

    def set_object_pose(self, name: str, X_WO: RigidTransform):
        body = self.objects_geometry[name][0]
        joint = self.objects_slides.get(name)
        if joint is not None:
            # On its slide: the joint position that puts it nearest X_WO.
            obj = self.scene_object(name)
            position = obj.slide_position + float(
                (X_WO.translation() - obj.X_WO.translation())
                @ obj.slide_axis_W)
            joint.set_translation(self.plant_context, float(np.clip(
                position, *obj.slide_limits)))
            return
        if not body.is_floating_base_body():
            raise ValueError(f"the twin cannot move {name!r}: it is welded "
                             f"in the scene")
        self.plant.SetFreeBodyPose(self.plant_context, body, X_WO)

    def set_hand(self, X_WH: RigidTransform | None, posture: HandPosture):
        if X_WH is None:
            for body in [self.hand.palm, self.hand.forearm,
                         *self.hand.phalanges.values()]:
                self.plant.SetFreeBodyPose(self.plant_context, body,
                                           self._far_away)
            return
        for body, X_WB in hand_body_poses(self.hand, X_WH, posture).items():
            self.plant.SetFreeBodyPose(self.plant_context, body, X_WB)

    def render_rgb(self) -> np.ndarray:
        return self.sensor.color_image_output_port().Eval(
            self.sensor_context).data[:, :, :3].copy()

    def render_depth(self) -> np.ndarray:
        depth = self.sensor.depth_image_32F_output_port().Eval(
            self.sensor_context).data[:, :, 0].copy()
        depth[~np.isfinite(depth)] = np.nan
        return depth

    def render_labels(self) -> np.ndarray:
        return self.sensor.label_image_output_port().Eval(
            self.sensor_context).data[:, :, 0].astype(np.int32)


def _frame_key(frame: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(frame)).hexdigest()


def _scene_key(intrinsics: CameraIntrinsics, X_WC: RigidTransform):
    return (intrinsics, tuple(np.round(X_WC.GetAsMatrix34().ravel(), 9)))


class TwinVideoGenerator:
    """The embedded VideoGenerator (see the module docstring).

    `snapshot_source` is a callable returning the current SceneSnapshot
    (e.g. a PlantSnapshotSource); `directives` are the scenario's model
    directives, so the twin holds the same models as the scene.
    """

    def __init__(self, directives, snapshot_source,
                 config: TwinVideoConfig = TwinVideoConfig()):
        config.validate()
        config.probabilities()  # validates the severity now
        self._directives = list(directives)
        self._snapshot_source = snapshot_source
        self._config = config
        self._scenes = {}
        # Final object poses of the videos this model made, by a hash of
        # their last frame: first-last-frame requests aim at them.
        self._memory = collections.OrderedDict()

    @property
    def config(self) -> TwinVideoConfig:
        return self._config

    def _scene(self, intrinsics, X_WC) -> TwinScene:
        key = _scene_key(intrinsics, X_WC)
        if key not in self._scenes:
            self._scenes[key] = TwinScene(self._directives, intrinsics, X_WC)
        return self._scenes[key]

    def generate(self, first_frame, action: Action, *, prompt: str = "",
                 num_rollouts: int = 1, seed: int = 0,
                 last_frame: np.ndarray | None = None,
                 contact_finger: str = "index",
                 contact_pixel=None) -> list:
        if not isinstance(first_frame, Observation):
            raise TypeError("TwinVideoGenerator.generate needs an Observation "
                            "(the twin renders from the observation's "
                            "camera pose and intrinsics)")
        if num_rollouts < 1:
            raise ValueError(f"num_rollouts must be at least 1, got "
                             f"{num_rollouts}")
        config = self._config
        intrinsics = first_frame.intrinsics.scaled_to(config.width,
                                                      config.height)
        scene = self._scene(intrinsics, first_frame.X_WC)
        snapshot = self._snapshot_source()
        # The prompt's words for a target ("the yellow bin") may name the
        # scene's container by another kind ("slot_yellow").
        action = resolve_scene_names(action, scene.objects_geometry)
        # Imagining from one of its own final frames (a planner's beam
        # search looks ahead this way): start from the state it imagined.
        overrides = self._memory.get(_frame_key(first_frame.rgb), {})
        goal_override = None
        if last_frame is not None:
            goal_override = self._goal_from_last_frame(scene, snapshot,
                                                       action, last_frame)
            if (action.verb in PUSH_VERBS and action.target
                    and action.relation == "on"):
                # A corrective poke that names what the object must line
                # up with ("...so that it lines up with the red block") is
                # aimed there, at the height the last frame shows: the
                # last frame may be the very rollout whose placement was
                # off.
                scene.pose_snapshot(snapshot)
                for name, X_WO in overrides.items():
                    scene.set_object_pose(name, X_WO)
                goal_override = goal_pose(action, scene.objects(),
                                          action.track_object)
        videos = []
        for rollout in range(num_rollouts):
            rollout_seed = int(np.random.default_rng(
                [seed, rollout]).integers(1 << 31))
            start = time.perf_counter()
            video = self._render_rollout(
                scene, snapshot, action, prompt or action.text, rollout_seed,
                goal_override, contact_finger, first_frame, last_frame,
                overrides)
            video.metadata["seconds"] = time.perf_counter() - start
            videos.append(video)
        return videos

    def render_object_path(self, first_frame: Observation, object_name: str,
                           X_WO_path, *, seed: int = 0,
                           with_hand: bool = False) -> GeneratedVideo:
        """Scripted mode: renders a given object path exactly.

        The object follows `X_WO_path` (one pose per frame); no artifacts,
        no hand unless asked. Ground truth for the grounding benchmark.
        """
        config = self._config
        intrinsics = first_frame.intrinsics.scaled_to(config.width,
                                                      config.height)
        scene = self._scene(intrinsics, first_frame.X_WC)
        scene.pose_snapshot(self._snapshot_source())
        if object_name not in scene.objects_geometry:
            raise ValueError(f"render_object_path: {object_name!r} is not a "
                             f"free object of the scene (known: "
                             f"{sorted(scene.objects_geometry)})")
        T = len(X_WO_path)
        plan = RolloutPlan(
            moved_object=object_name, X_WO=list(X_WO_path),
            X_WH=[None] * T, postures=[HandPosture.open()] * T,
            hand_rendered=[False] * T, contact_finger="index", artifacts=[],
            frame_times=np.arange(T) / config.fps)
        if with_hand:
            raise NotImplementedError("scripted mode with a hand")
        return self._render_plan(scene, plan, f"scripted {object_name}",
                                 seed, first_frame, None,
                                 Action(text=f"move {object_name}",
                                        track_object=object_name),
                                 snapshot=self._snapshot_source())

    def _goal_from_last_frame(self, scene, snapshot, action, last_frame):
        remembered = self._memory.get(_frame_key(last_frame))
        if remembered is not None and action.track_object in remembered:
            return remembered[action.track_object]
        # An image this model did not make: find the object's pixels by its
        # colour in the target and in the current frame, and move it by the
        # pixel offset on its support plane.
        raise ValueError(
            "TwinVideoGenerator: the last frame is not one of this model's "
            "own final frames, so the target pose cannot be recovered (the "
            "twin aims first-last-frame videos at frames it rendered)")

    def _render_rollout(self, scene, snapshot, action, prompt, seed,
                        goal_override, contact_finger, first_frame,
                        last_frame, overrides=None):
        scene.pose_snapshot(snapshot)
        for name, X_WO in (overrides or {}).items():
            scene.set_object_pose(name, X_WO)
        generator = np.random.default_rng(seed)
        plan = plan_rollout(action, scene.objects(), first_frame.X_WC,
                            self._config, generator,
                            goal_override=goal_override,
                            contact_finger=contact_finger)
        video = self._render_plan(scene, plan, prompt, seed, first_frame,
                                  last_frame, action, overrides, snapshot)
        return video

    def _render_plan(self, scene: TwinScene, plan: RolloutPlan, prompt,
                     seed, first_frame, last_frame, action, overrides=None,
                     snapshot=None):
        config = self._config
        T = len(plan.X_WO)
        width, height = scene.intrinsics.width, scene.intrinsics.height
        frames = np.zeros((T, height, width, 3), dtype=np.uint8)
        keypoints_C = np.zeros((T, 21, 3))
        keypoints_px = np.zeros((T, 21, 2))
        X_CW = scene.X_WC.inverse()
        K = scene.intrinsics.matrix()
        original = scene.scene_object(plan.moved_object).X_WO
        for k in range(T):
            self._pose_frame(scene, plan, k)
            frames[k] = scene.render_rgb()
            if plan.X_WH[k] is not None:
                p_W = keypoints_W(plan.X_WH[k], plan.postures[k])
                p_C = (X_CW.rotation().matrix() @ p_W.T).T + (
                    X_CW.translation())
                keypoints_C[k] = p_C
                uv = (K @ p_C.T).T
                keypoints_px[k] = uv[:, :2] / uv[:, 2:3]
        # Put the moved object (and what rode on it) back where the scene
        # has it.
        scene.set_object_pose(plan.moved_object, original)
        for name in plan.riders:
            scene.set_object_pose(name, plan.rider_pose(name, 0))
        keypoints_px_image = keypoints_px
        if plan.warp is not None:
            frames, keypoints_px_image = _apply_warp_to_frames(
                plan.warp, frames, keypoints_px)
        hidden_channels = {}
        if config.render_hidden:
            eager = {hidden.LABEL_NAMES: dict(scene.label_names),
                     hidden.HAND_KEYPOINTS_C: keypoints_C,
                     hidden.HAND_KEYPOINTS_PX: keypoints_px_image,
                     hidden.INTRINSICS: scene.intrinsics,
                     hidden.X_WC: scene.X_WC}

            def render_depth_and_labels():
                return self._render_hidden(scene, plan, snapshot, overrides,
                                           keypoints_C, keypoints_px)

            # Depth and labels cost two more renders per frame; only the
            # rollouts that perception reads need them (the planner ranks
            # many, grounds one), so they are rendered on first access.
            hidden_channels = LazyHiddenChannels(
                eager, (hidden.DEPTH, hidden.LABELS, hidden.HAND_MASK,
                        hidden.HAND_VISIBLE), render_depth_and_labels)
        conditioning = (first_frame.rgb,) + (
            (last_frame,) if last_frame is not None else ())
        video = GeneratedVideo(
            frames=frames, fps=config.fps, prompt=prompt, seed=seed,
            backend="twin", conditioning_frames=conditioning,
            hidden=hidden_channels,
            metadata={"artifacts": list(plan.artifacts),
                      "moved_object": plan.moved_object,
                      "track_object": action.track_object,
                      "contact_finger": plan.contact_finger})
        self._remember(frames[-1], plan, overrides)
        return video

    @staticmethod
    def _pose_frame(scene, plan, k):
        scene.set_object_pose(plan.moved_object, plan.X_WO[k])
        for name in plan.riders:
            scene.set_object_pose(name, plan.rider_pose(name, k))
        scene.set_hand(plan.X_WH[k] if plan.hand_rendered[k] else None,
                       plan.postures[k])

    def _render_hidden(self, scene, plan, snapshot, overrides, keypoints_C,
                       keypoints_px):
        """Depth, labels, hand mask and keypoint visibility of a plan."""
        T = len(plan.X_WO)
        width, height = scene.intrinsics.width, scene.intrinsics.height
        if snapshot is not None:
            scene.pose_snapshot(snapshot)
        for name, X_WO in (overrides or {}).items():
            scene.set_object_pose(name, X_WO)
        original = scene.scene_object(plan.moved_object).X_WO
        depth = np.zeros((T, height, width), dtype=np.float32)
        labels = np.zeros((T, height, width), dtype=np.int32)
        visible = np.zeros((T, 21), dtype=bool)
        for k in range(T):
            self._pose_frame(scene, plan, k)
            depth[k] = scene.render_depth()
            labels[k] = scene.render_labels()
            if plan.hand_rendered[k] and plan.X_WH[k] is not None:
                visible[k] = self._keypoint_visibility(
                    keypoints_C[k], keypoints_px[k], depth[k])
        scene.set_object_pose(plan.moved_object, original)
        for name in plan.riders:
            scene.set_object_pose(name, plan.rider_pose(name, 0))
        hand_mask = np.isin(labels, scene.hand_labels)
        if plan.warp is not None:
            depth, labels, hand_mask = _apply_warp_to_hidden(
                plan.warp, depth, labels, hand_mask)
        return {hidden.DEPTH: depth, hidden.LABELS: labels,
                hidden.HAND_MASK: hand_mask, hidden.HAND_VISIBLE: visible}

    def _keypoint_visibility(self, p_C, px, depth_image):
        height, width = depth_image.shape
        u, v = np.round(px[:, 0]).astype(int), np.round(px[:, 1]).astype(int)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (
            p_C[:, 2] > 0)
        result = np.zeros(21, dtype=bool)
        for i in np.flatnonzero(inside):
            rendered = depth_image[v[i], u[i]]
            # A keypoint is inside its finger: visible when the surface seen
            # there is no more than ~2 cm in front of it.
            result[i] = (not np.isfinite(rendered)) or (
                rendered > p_C[i, 2] - 0.02)
        return result

    def _remember(self, last_frame, plan: RolloutPlan, overrides=None):
        self._memory[_frame_key(last_frame)] = {
            **(overrides or {}), plan.moved_object: plan.X_WO[-1],
            **{name: plan.rider_pose(name, len(plan.X_WO) - 1)
               for name in plan.riders}}
        while len(self._memory) > self._config.memory_size:
            self._memory.popitem(last=False)


def _centred_affines(warps, width, height):
    center = np.array([width / 2, height / 2])
    for A in warps:
        A = A.copy()
        A[:, 2] = center - A[:, :2] @ center
        yield A


def _apply_warp_to_frames(warps, frames, keypoints_px):
    """Per-frame affine warps about the image centre, on the pixels."""
    height, width = frames.shape[1:3]
    frames, keypoints_px = frames.copy(), keypoints_px.copy()
    for k, A in enumerate(_centred_affines(warps, width, height)):
        frames[k] = cv2.warpAffine(frames[k], A, (width, height),
                                   borderMode=cv2.BORDER_REPLICATE)
        keypoints_px[k] = keypoints_px[k] @ A[:, :2].T + A[:, 2]
    return frames, keypoints_px


def _apply_warp_to_hidden(warps, depth, labels, hand_mask):
    """The same warps on the hidden channels (nearest neighbour)."""
    height, width = depth.shape[1:3]
    depth, labels, hand_mask = depth.copy(), labels.copy(), hand_mask.copy()
    size = (width, height)
    for k, A in enumerate(_centred_affines(warps, width, height)):
        depth[k] = cv2.warpAffine(depth[k], A, size, flags=cv2.INTER_NEAREST,
                                  borderValue=np.nan)
        labels[k] = cv2.warpAffine(labels[k].astype(np.float32), A, size,
                                   flags=cv2.INTER_NEAREST,
                                   borderValue=-1).astype(np.int32)
        hand_mask[k] = cv2.warpAffine(hand_mask[k].astype(np.uint8), A, size,
                                      flags=cv2.INTER_NEAREST) > 0
    return depth, labels, hand_mask


class LazyHiddenChannels(dict):
    """Hidden channels, some of them computed on first access.

    Behaves as a dict whose `lazy_keys` are always present; reading any of
    them (or iterating) runs `compute` once and stores its results.
    """

    def __init__(self, eager: dict, lazy_keys, compute):
        super().__init__(eager)
        self._lazy_keys = frozenset(lazy_keys)
        self._compute = compute

    def _fill(self):
        if self._compute is not None:
            compute, self._compute = self._compute, None
            super().update(compute())

    def __getitem__(self, key):
        if key in self._lazy_keys:
            self._fill()
        return super().__getitem__(key)

    def get(self, key, default=None):
        if key in self._lazy_keys:
            self._fill()
        return super().get(key, default)

    def __contains__(self, key):
        return key in self._lazy_keys or super().__contains__(key)

    def __iter__(self):
        self._fill()
        return super().__iter__()

    def __len__(self):
        self._fill()
        return super().__len__()

    def keys(self):
        self._fill()
        return super().keys()

    def items(self):
        self._fill()
        return super().items()

    def values(self):
        self._fill()
        return super().values()


def observation_from_station(station, context, camera_name: str,
                             intrinsics: CameraIntrinsics) -> Observation:
    """An Observation from a station's camera ports (no ground truth)."""
    from novaplan_drake.sensors import depth_from_image, rgb_from_image
    rgb = rgb_from_image(station.GetOutputPort(
        f"{camera_name}.rgb_image").Eval(context))
    depth = depth_from_image(station.GetOutputPort(
        f"{camera_name}.depth_image").Eval(context))
    X_WC = station.GetOutputPort(f"{camera_name}.body_pose_in_world").Eval(
        context)
    return Observation(rgb=rgb, depth=depth, intrinsics=intrinsics, X_WC=X_WC,
                       time=context.get_time(), camera_name=camera_name)
