"""A kinematic human hand: posture -> 21 keypoints and phalanx poses.

The hand frame H has its origin at the wrist, x toward the fingers (wrist to
the middle finger's MCP), z out of the palm (the palm side), y = z x x
(toward the thumb for this right hand). Each finger is a planar chain in
the x-z plane of H at its own y offset; flexion bends it toward +z. The
thumb is a chain in a plane tilted toward the palm. Dimensions are an adult
hand's (about 19 cm long, 8.5 cm wide).

Everything here is pure geometry; `add_hand_to_plant` puts the hand's
visual geometry (skin coloured capsules and a palm) into a plant as free
bodies so a renderer can draw it.
"""

import dataclasses as dc

import numpy as np
from pydrake.geometry import Box, Capsule
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import SpatialInertia, UnitInertia
from scipy.optimize import least_squares

from novaplan_drake.types import HAND_FINGERS, HAND_KEYPOINT_NAMES

HAND_MODEL_NAME = "hand"
SKIN_RGBA = np.array([0.87, 0.67, 0.55, 1.0])


@dc.dataclass(frozen=True)
class FingerGeometry:
    name: str
    p_HBase: tuple  # the MCP (thumb: CMC) joint in H
    lengths: tuple  # proximal, middle, distal phalanx lengths, m
    radius: float
    # The plane of flexion: its in-plane "straight" direction and the
    # direction flexion bends toward, both in H.
    straight_H: tuple = (1.0, 0.0, 0.0)
    bend_H: tuple = (0.0, 0.0, 1.0)


def _unit(vector):
    vector = np.asarray(vector, dtype=float)
    return vector / np.linalg.norm(vector)


FINGERS = (
    FingerGeometry("thumb", (0.030, 0.032, 0.012), (0.046, 0.032, 0.028),
                   0.0105, straight_H=tuple(_unit([0.80, 0.50, 0.33])),
                   bend_H=tuple(_unit([0.10, -0.45, 0.89]))),
    FingerGeometry("index", (0.092, 0.026, 0.0), (0.046, 0.027, 0.022),
                   0.0090),
    FingerGeometry("middle", (0.095, 0.004, 0.0), (0.050, 0.030, 0.023),
                   0.0092),
    FingerGeometry("ring", (0.090, -0.016, 0.0), (0.046, 0.028, 0.022),
                   0.0087),
    FingerGeometry("little", (0.082, -0.034, 0.0), (0.037, 0.021, 0.020),
                   0.0078),
)
FINGER_BY_NAME = {finger.name: finger for finger in FINGERS}
PALM_SIZE = (0.095, 0.082, 0.026)  # x (length), y (width), z (thickness)
FOREARM_LENGTH = 0.26
FOREARM_RADIUS = 0.03


@dc.dataclass(frozen=True)
class HandPosture:
    """Flexion angles (radians) of each finger: (MCP, PIP, DIP).

    `thumb_plane` optionally replaces the thumb's plane of flexion
    (straight_H, bend_H): grasps aim the thumb at the object's near face.
    """

    angles: dict
    thumb_plane: tuple | None = None

    @staticmethod
    def open(spread: float = 0.15, thumb_plane=None) -> "HandPosture":
        return HandPosture({name: (spread, 0.2, 0.14)
                            for name in HAND_FINGERS}, thumb_plane)

    def interpolate(self, other: "HandPosture", s: float) -> "HandPosture":
        return HandPosture({name: tuple(
            (1 - s) * np.asarray(self.angles[name])
            + s * np.asarray(other.angles[name])) for name in HAND_FINGERS},
            other.thumb_plane or self.thumb_plane)

    def finger(self, name: str) -> FingerGeometry:
        finger = FINGER_BY_NAME[name]
        if name == "thumb" and self.thumb_plane is not None:
            straight, bend = self.thumb_plane
            finger = dc.replace(finger, straight_H=tuple(straight),
                                bend_H=tuple(bend))
        return finger


def finger_points_H(finger: FingerGeometry, angles) -> np.ndarray:
    """The 4 keypoints (MCP, PIP, DIP, tip) of a finger in H (4 x 3)."""
    straight, bend = np.asarray(finger.straight_H), np.asarray(finger.bend_H)
    points = [np.asarray(finger.p_HBase, dtype=float)]
    total = 0.0
    for angle, length in zip(angles, finger.lengths):
        total += angle
        direction = np.cos(total) * straight + np.sin(total) * bend
        points.append(points[-1] + length * direction)
    return np.array(points)


def keypoints_H(posture: HandPosture) -> np.ndarray:
    """All 21 keypoints in H, in HAND_KEYPOINT_NAMES order."""
    points = [np.zeros(3)]
    for name in HAND_FINGERS:
        points.extend(finger_points_H(posture.finger(name),
                                      posture.angles[name]))
    return np.array(points)


def keypoints_W(X_WH: RigidTransform, posture: HandPosture) -> np.ndarray:
    return (X_WH.rotation().matrix() @ keypoints_H(posture).T).T + (
        X_WH.translation())


def solve_finger_angles(finger: FingerGeometry, p_H_target,
                        initial=(0.4, 0.6)) -> tuple:
    """Flexion (MCP, PIP, DIP = 0.7 PIP) that puts the tip nearest a point.

    The DIP is coupled to the PIP as in a human finger, leaving two degrees
    of freedom; the angles stay within 0..1.7 rad.
    """
    target = np.asarray(p_H_target, dtype=float)

    def residual(x):
        angles = (x[0], x[1], 0.7 * x[1])
        return finger_points_H(finger, angles)[-1] - target

    solution = least_squares(residual, np.asarray(initial, dtype=float),
                             bounds=([-0.3, 0.0], [1.7, 1.7]))
    mcp, pip = solution.x
    return (float(mcp), float(pip), float(0.7 * pip))


def segment_pose(p_A, p_B) -> RigidTransform:
    """A frame at the middle of segment AB with its z axis along AB."""
    p_A, p_B = np.asarray(p_A), np.asarray(p_B)
    axis = p_B - p_A
    return RigidTransform(
        RotationMatrix.MakeFromOneVector(axis / np.linalg.norm(axis), 2),
        0.5 * (p_A + p_B))


@dc.dataclass
class HandBodies:
    """The hand's bodies in a plant, by part name."""

    model_instance: object
    palm: object
    forearm: object
    phalanges: dict  # (finger, index 0..2) -> body


def add_hand_to_plant(plant, name: str = HAND_MODEL_NAME) -> HandBodies:
    """Adds the hand's visual geometry as free bodies (before Finalize).

    The bodies have no collision geometry: the twin only renders them.
    """
    instance = plant.AddModelInstance(name)
    tiny = SpatialInertia(1e-3, np.zeros(3), UnitInertia.SolidSphere(0.01))

    def add_body(body_name, shape, X_BG=RigidTransform()):
        body = plant.AddRigidBody(body_name, instance, tiny)
        plant.RegisterVisualGeometry(body, X_BG, shape, body_name + "_visual",
                                     SKIN_RGBA)
        return body

    palm = add_body("palm", Box(*PALM_SIZE),
                    RigidTransform([PALM_SIZE[0] / 2, 0.0, 0.0]))
    forearm = add_body("forearm", Capsule(FOREARM_RADIUS, FOREARM_LENGTH))
    phalanges = {}
    for finger in FINGERS:
        for index, length in enumerate(finger.lengths):
            phalanges[(finger.name, index)] = add_body(
                f"{finger.name}_{index}",
                Capsule(finger.radius, max(length - finger.radius, 1e-3)))
    return HandBodies(instance, palm, forearm, phalanges)


def hand_body_poses(bodies: HandBodies, X_WH: RigidTransform,
                    posture: HandPosture) -> dict:
    """World poses of every hand body for a hand pose and posture."""
    points_W = keypoints_W(X_WH, posture)
    poses = {bodies.palm: X_WH}
    # The forearm leaves the wrist backwards and upwards (away from the
    # palm side), as an arm reaching over a table does.
    R_WH = X_WH.rotation().matrix()
    direction = _unit(R_WH @ np.array([-0.55, 0.0, -0.83]))
    p_start = X_WH.translation() + 0.01 * direction
    poses[bodies.forearm] = segment_pose(
        p_start, p_start + FOREARM_LENGTH * direction)
    for finger_index, name in enumerate(HAND_FINGERS):
        base = 1 + 4 * finger_index
        for index in range(3):
            poses[bodies.phalanges[(name, index)]] = segment_pose(
                points_W[base + index], points_W[base + index + 1])
    return poses


assert len(HAND_KEYPOINT_NAMES) == 21


def _box_signed_distance(p_B, half_extents):
    """Signed distance of points (N x 3, box frame) to a centred box."""
    q = np.abs(p_B) - half_extents
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(np.max(q, axis=1), 0.0)
    return outside + inside


def hand_box_penetration(X_WH: RigidTransform, posture: HandPosture,
                         X_WBox: RigidTransform, half_extents,
                         samples_per_segment: int = 12) -> float:
    """How deep (m) the hand's fingers and palm reach into a box; 0 if not.

    Fingers are capsules along their keypoint segments; the palm is its box,
    sampled on a grid. Used to check that imagined grasps touch, not cut.
    """
    half_extents = np.asarray(half_extents, dtype=float)
    X_BW = X_WBox.inverse()
    points_W = keypoints_W(X_WH, posture)
    depth = 0.0
    s = np.linspace(0.0, 1.0, samples_per_segment)[:, None]
    for finger_index, name in enumerate(HAND_FINGERS):
        radius = FINGER_BY_NAME[name].radius
        base = 1 + 4 * finger_index
        for i in range(3):
            a, b = points_W[base + i], points_W[base + i + 1]
            p_W = a + s * (b - a)
            p_B = (X_BW.rotation().matrix() @ p_W.T).T + X_BW.translation()
            distance = _box_signed_distance(p_B, half_extents)
            depth = max(depth, float(np.max(radius - distance)))
    grid = np.stack(np.meshgrid(np.linspace(0, PALM_SIZE[0], 10),
                                np.linspace(-PALM_SIZE[1] / 2,
                                            PALM_SIZE[1] / 2, 8),
                                [-PALM_SIZE[2] / 2, PALM_SIZE[2] / 2],
                                indexing="ij"), axis=-1).reshape(-1, 3)
    p_W = (X_WH.rotation().matrix() @ grid.T).T + X_WH.translation()
    p_B = (X_BW.rotation().matrix() @ p_W.T).T + X_BW.translation()
    depth = max(depth, float(np.max(-_box_signed_distance(p_B,
                                                          half_extents))))
    return max(depth, 0.0)


def aim_finger(finger: FingerGeometry, p_H_target, bend_toward_H):
    """A flexion plane and angles that put the fingertip exactly on a point.

    The curl is chosen so the tip lies at the target's distance from the
    finger base, then the plane is turned about the base so the tip lands
    on the target, bending toward `bend_toward_H`. Returns
    (plane (straight_H, bend_H), angles). Raises ValueError when the target
    is out of the finger's reach.
    """
    base = np.asarray(finger.p_HBase, dtype=float)
    offset = np.asarray(p_H_target, dtype=float) - base
    distance = np.linalg.norm(offset)

    def local_tip(curl):
        flat = dc.replace(finger, p_HBase=(0.0, 0.0, 0.0),
                          straight_H=(1.0, 0.0, 0.0), bend_H=(0.0, 1.0, 0.0))
        return finger_points_H(flat, (0.3 * curl, curl, 0.7 * curl))[-1]

    curls = np.linspace(0.0, 1.7, 171)
    reach = np.array([np.linalg.norm(local_tip(c)) for c in curls])
    if not reach.min() - 1e-9 <= distance <= reach.max() + 1e-9:
        raise ValueError(f"{finger.name} cannot reach a point "
                         f"{distance * 1000:.1f} mm from its base "
                         f"(reach {reach.min() * 1000:.1f}-"
                         f"{reach.max() * 1000:.1f} mm)")
    # Reach decreases as the finger curls.
    curl = float(np.interp(distance, reach[::-1], curls[::-1]))
    tip = local_tip(curl)
    phi = np.arctan2(tip[1], tip[0])
    u = offset / distance
    normal = np.cross(u, np.asarray(bend_toward_H, dtype=float))
    if np.linalg.norm(normal) < 1e-9:
        normal = np.cross(u, [0.0, 0.0, 1.0])
    normal = normal / np.linalg.norm(normal)
    v = np.cross(normal, u)
    straight = np.cos(phi) * u - np.sin(phi) * v
    bend = np.sin(phi) * u + np.cos(phi) * v
    return (tuple(straight), tuple(bend)), (0.3 * curl, curl, 0.7 * curl)
