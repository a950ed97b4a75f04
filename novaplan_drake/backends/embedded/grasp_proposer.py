"""The embedded GraspProposer: antipodal grasps for a parallel gripper.

A real algorithm on any point cloud (no model, no mesh), for the project's
Robotiq 2F-85 (hardware.md section 4, models/robotiq_2f85): stroke 0 to
0.085 m between the pads, pads 22 mm wide by 18.75 mm tall.

The grasp frame G (the project's TCP frame, robotiq_tcp): origin at the pad
centre midway between the two pads, z the approach direction pointing from
the gripper into the object (out of the flange), y the closing axis (the
pads sit at +y and -y), x = y cross z along the pads' width. Because the
gripper is symmetric, G and G turned half a turn about z are the same grasp;
the proposer reports one of the two.

The algorithm:
1. Clean the object cloud (finite rows, voxel downsampling) and estimate
   normals by PCA of the k nearest neighbours (scipy cKDTree), oriented
   away from the cloud's centroid (fine for the convex-ish objects of the
   tasks; a cloud seen from one side has its back missing, and its normals
   still point out of the visible surface).
2. Antipodal pairs: for randomly sampled points p1, the partner p2 is the
   point whose connecting line lies inside both friction cones (half-angle
   atan(mu), 26.6 deg for mu = 0.5) and is best aligned with both normals,
   at a distance the stroke allows. A cloud seen by one camera lacks the
   far side, so a sampled point without a partner may still be a
   SINGLE-VIEW contact: the closing axis is -n1, and the far contact is
   taken at the object's extent along it between the fingers, from the
   pads' level back to the palm (a block seen from the front and above
   shows its depth on its top face). These get no antipodality credit and
   only the near pad's coverage, so grasps across two seen surfaces win.
3. Approaches: for each pair, `num_approach_samples` directions evenly
   around the closing axis, plus the one closest to the preferred approach
   (world -z by default: top-down).
4. For each candidate, in G: the object points in the pads' footprint
   (|x| <= pad width / 2, |z| <= pad height / 2) decide the width the pads
   close to (their extent along y; the TCP is re-centred between them), which
   must leave `opening_margin_m` of clearance each side within the stroke.
   The gripper's boxes for the pre-grasp opening (width + 2 margins): two
   fingers (pad and tip plate and the linkage stand-in, from the fingertip
   0.0213 m ahead of the TCP back to the housing 0.0565 m behind it,
   robotiq_2f85.urdf) and the palm (housing, with the wrist and the straight
   approach path behind it, `approach_clearance_m` long) must contain no
   point of the object or the scene. Scene points within
   `object_exclusion_m` of the object cloud count as the object (a scene
   cloud may include the object itself; the contact region between the
   pads is allowed to be occupied).
5. Score in [0, 1], a weighted sum (weights in the config):
   antipodality (1 - worst normal angle / cone angle), approach preference
   ((1 + cos of the angle to the preferred approach) / 2), centring
   (exp(-(d / centring_scale_m)^2), d the TCP's distance to the centre of
   the object's extent along the world axes), pad coverage (the share of
   a 4 x 4 grid over each pad that touches the object, the smaller of the
   two pads), clearance (the scene's distance to the gripper's boxes,
   capped at clearance_cap_m).
6. Non-maximum suppression (translation and rotation, up to the half-turn
   symmetry), best first, where grasps whose closing line passes more than
   `max_gravity_lever_m` from the object's centre (horizontally, across
   the closing axis: the object would swing down about the pads) come
   after all others; X_OG in the object frame O (X_FO, default O = F).

Each GraspCandidate's `opening` is the width between the pads at contact;
its metadata holds "pregrasp_opening" (the opening to approach with: the
width plus the margins, within the stroke), "single_view", "split_at_gap"
(a single-view contact whose far contact ends where a gap wider than a
finger opens, e.g. behind a bar handle: both readings are tried),
"antipodal_angle_deg" (None for single-view contacts), "scene_clearance_m"
and the score's terms ("score_terms").

Returns an empty list (not an error) when the cloud is too small or no
candidate survives (e.g. an object wider than the stroke); malformed input
raises ValueError naming the argument. Deterministic for a seed.
"""

import dataclasses as dc
import math

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from scipy.spatial import cKDTree

from novaplan_drake.backends.protocols import GraspCandidate

BACKEND_NAME = "AntipodalGraspProposer"
_PAD_GRID = 4  # cells per side of the pad-coverage grid


@dc.dataclass
class AntipodalGraspConfig:
    """The gripper's geometry and the sampling and scoring of grasps."""

    # Seed of the pair sampling.
    seed: int = 0
    # --- gripper (Robotiq 2F-85, hardware.md section 4, robotiq_2f85.urdf)
    # The widest opening between the pads (the stroke), m.
    max_opening_m: float = 0.085
    # Free space left between each pad and the object before closing, m:
    # the pre-grasp opening is the width plus twice this.
    opening_margin_m: float = 0.005
    # Objects thinner than this are not grasped, m.
    min_width_m: float = 0.004
    # Pad size across the fingers (G x) and along the approach (G z), m.
    pad_width_m: float = 0.022
    pad_height_m: float = 0.01875
    # A finger's extent outward from its pad face (pad, tip plate and the
    # linkage stand-in), m.
    finger_thickness_m: float = 0.032
    # The fingertip lies this far ahead of the TCP along the approach, and
    # the housing (palm) this far behind it, m.
    fingertip_ahead_of_tcp_m: float = 0.0213
    palm_behind_tcp_m: float = 0.0565
    # The housing's half-size across the fingers (G x) and along the
    # closing axis (G y), m (0.06 x 0.09 housing; the open fingers' 0.1486
    # width is covered by the finger boxes).
    palm_half_width_x_m: float = 0.035
    palm_half_width_y_m: float = 0.045
    # How far behind the housing the wrist and the approach path are kept
    # free, m.
    approach_clearance_m: float = 0.10
    # --- sampling
    # Coulomb friction coefficient at the pads; the cone half-angle is
    # atan(mu).
    friction_coefficient: float = 0.5
    # Voxel size of the object and scene clouds, m.
    object_voxel_m: float = 0.003
    scene_voxel_m: float = 0.004
    # At most this many object points after downsampling (random subset).
    max_object_points: int = 2000
    # Fewer object points than this give no grasps.
    min_object_points: int = 20
    # Neighbours for the PCA normals.
    normal_neighbours: int = 12
    # First points p1 sampled for antipodal pairs.
    num_pair_samples: int = 400
    # Approach directions per pair, evenly around the closing axis (plus
    # the one nearest the preferred approach).
    num_approach_samples: int = 12
    # The preferred approach direction in the world frame (top-down).
    preferred_approach_W: list[float] = dc.field(
        default_factory=lambda: [0.0, 0.0, -1.0])
    # Candidates whose approach is more than this from the preferred one
    # are dropped, degrees (180 keeps all).
    max_approach_angle_deg: float = 180.0
    # Scene points this close to the object cloud count as the object, m.
    object_exclusion_m: float = 0.003
    # Points within this of a pad's face count as touching it, m.
    contact_tolerance_m: float = 0.003
    # Colliding points tolerated (for noisy clouds).
    max_colliding_points: int = 0
    # Single-view contacts: a sampled point with no antipodal partner (the
    # far side of an object seen by one camera is missing) may still be
    # grasped across -n1, taking the far contact at the object's extent
    # between the fingers (see the module notes). At most this many such
    # points are tried (0 turns them off).
    max_single_view_samples: int = 150
    # Paired points are also read as single-view contacts, keeping only
    # the grasps split at a gap behind the near surface (a bar handle
    # before its drawer front): at most this many (0 turns them off).
    max_split_samples: int = 60
    # --- scoring (weights are normalised to sum to 1)
    weight_antipodal: float = 0.25
    weight_approach: float = 0.35
    weight_centring: float = 0.2
    weight_coverage: float = 0.1
    weight_clearance: float = 0.1
    centring_scale_m: float = 0.02
    clearance_cap_m: float = 0.01
    # Pads hold an object like a hinge (a small contact patch resists
    # little torque about the closing axis): a grasp whose closing line
    # passes further than this from the object's centre, seen along
    # gravity, lets it swing down in the fingers. Such grasps are ranked
    # after every grasp within it (0 turns the rule off).
    max_gravity_lever_m: float = 0.006
    # --- non-maximum suppression
    nms_distance_m: float = 0.01
    nms_angle_deg: float = 20.0

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field."""
        positive = ("max_opening_m", "pad_width_m", "pad_height_m",
                    "finger_thickness_m", "palm_behind_tcp_m",
                    "object_voxel_m", "scene_voxel_m", "centring_scale_m",
                    "clearance_cap_m", "friction_coefficient")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"AntipodalGraspConfig.{name} must be "
                                 f"positive, got {getattr(self, name)}")
        if not (0.0 <= self.min_width_m
                < self.max_opening_m - 2.0 * self.opening_margin_m):
            raise ValueError(
                f"AntipodalGraspConfig: need 0 <= min_width_m < "
                f"max_opening_m - 2 opening_margin_m, got min_width_m="
                f"{self.min_width_m}, max_opening_m={self.max_opening_m}, "
                f"opening_margin_m={self.opening_margin_m}")
        if len(self.preferred_approach_W) != 3 or not np.linalg.norm(
                self.preferred_approach_W) > 0.0:
            raise ValueError(
                f"AntipodalGraspConfig.preferred_approach_W must be a "
                f"non-zero 3-vector, got {self.preferred_approach_W}")
        if self.num_pair_samples < 1 or self.num_approach_samples < 1:
            raise ValueError(
                f"AntipodalGraspConfig: num_pair_samples and "
                f"num_approach_samples must be >= 1, got "
                f"{self.num_pair_samples}, {self.num_approach_samples}")
        if self.normal_neighbours < 3:
            raise ValueError(f"AntipodalGraspConfig.normal_neighbours must "
                             f"be >= 3, got {self.normal_neighbours}")
        for name in ("max_single_view_samples", "max_split_samples"):
            if getattr(self, name) < 0:
                raise ValueError(f"AntipodalGraspConfig.{name} must be >= 0, "
                                 f"got {getattr(self, name)}")

    @property
    def friction_cone_half_angle(self) -> float:
        """Radians."""
        return math.atan(self.friction_coefficient)

    @property
    def max_width_m(self) -> float:
        """The widest object the pads can close on, with the margins."""
        return self.max_opening_m - 2.0 * self.opening_margin_m


def _cloud_array(points, name: str) -> np.ndarray:
    try:
        cloud = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be numeric N x 3, got "
                         f"{type(points).__name__}: {error}")
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise ValueError(f"{name} must be N x 3, got shape {cloud.shape}")
    return cloud[np.all(np.isfinite(cloud), axis=1)]


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel (the mean of its points), in voxel
    order, so the result does not depend on the input order."""
    if points.shape[0] == 0:
        return points
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True,
                                   return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def estimate_normals(points: np.ndarray, num_neighbours: int = 12,
                     viewpoint: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (N x 3) by PCA of each point's k nearest neighbours.

    The normal is the direction of least spread of the neighbourhood. It is
    oriented away from the cloud's centroid, or towards `viewpoint` when
    given (e.g. the camera's origin for a cloud seen from one side).
    """
    points = np.asarray(points, dtype=np.float64)
    count = min(num_neighbours, points.shape[0])
    _, neighbours = cKDTree(points).query(points, k=count)
    neighbours = np.asarray(neighbours).reshape(points.shape[0], count)
    local = points[neighbours] - points[neighbours].mean(axis=1,
                                                          keepdims=True)
    covariance = np.einsum("nki,nkj->nij", local, local)
    _, vectors = np.linalg.eigh(covariance)
    normals = vectors[:, :, 0]
    if viewpoint is None:
        outward = points - points.mean(axis=0)
    else:
        outward = np.asarray(viewpoint, dtype=np.float64) - points
    flip = np.einsum("ni,ni->n", normals, outward) < 0.0
    normals[flip] *= -1.0
    return normals


def _perpendicular_basis(axis: np.ndarray):
    """Two unit vectors completing `axis` (unit) to an orthonormal basis."""
    helper = np.array([1.0, 0.0, 0.0])
    if abs(axis[0]) > 0.9:
        helper = np.array([0.0, 1.0, 0.0])
    first = np.cross(axis, helper)
    first /= np.linalg.norm(first)
    return first, np.cross(axis, first)


def _in_candidate_frames(points: np.ndarray,
                         rotations: np.ndarray) -> np.ndarray:
    """Points (N x 3) expressed in K frames R_FG (K x 3 x 3): K x N x 3.

    One matrix product (BLAS) instead of an einsum, which is several times
    slower for these shapes.
    """
    count = rotations.shape[0]
    stacked = rotations.transpose(1, 0, 2).reshape(3, 3 * count)
    return (points @ stacked).reshape(points.shape[0], count, 3).transpose(
        1, 0, 2)


def _first_run_end(y: np.ndarray, mask: np.ndarray, start: np.ndarray,
                   gap: float) -> np.ndarray:
    """Per row k: the largest y[k] of the masked values reached from
    start[k] upward without a step wider than `gap` (inf where none)."""
    ends = np.full(y.shape[0], np.inf)
    for k in range(y.shape[0]):
        values = np.sort(y[k][mask[k]])
        values = values[values >= start[k]]
        if values.size == 0:
            continue
        steps = np.flatnonzero(np.diff(values) > gap)
        ends[k] = values[steps[0]] if steps.size else values[-1]
    return ends


def _rotation_distance(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle between two grasp rotations, up to the half turn about z
    that maps a symmetric parallel gripper onto itself."""
    relative = R_a.T @ R_b
    angle = math.acos(np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0))
    flipped = relative @ np.diag([-1.0, -1.0, 1.0])
    angle_flipped = math.acos(
        np.clip((np.trace(flipped) - 1.0) / 2.0, -1.0, 1.0))
    return min(angle, angle_flipped)


class AntipodalGraspProposer:
    """GraspProposer by antipodal sampling on the point cloud.

    `X_WF` is the pose of the clouds' frame F in the world (None: F is the
    world), used only to express the preferred approach direction in F;
    change it with `set_cloud_frame` when the clouds come in the camera
    frame. See the module notes for the algorithm and the grasp frame.
    """

    def __init__(self, config: AntipodalGraspConfig | None = None, *,
                 X_WF: RigidTransform | None = None):
        self.config = config or AntipodalGraspConfig()
        self.config.validate()
        self.set_cloud_frame(X_WF)

    def set_cloud_frame(self, X_WF: RigidTransform | None) -> None:
        """Sets the pose of the clouds' frame F in the world."""
        if X_WF is not None and not isinstance(X_WF, RigidTransform):
            raise ValueError(f"X_WF must be a RigidTransform or None, got "
                             f"{type(X_WF).__name__}")
        self.X_WF = X_WF if X_WF is not None else RigidTransform()

    def preferred_approach_F(self) -> np.ndarray:
        """The preferred approach direction (unit) in the clouds' frame."""
        a_W = np.asarray(self.config.preferred_approach_W, dtype=np.float64)
        a_F = self.X_WF.rotation().inverse().multiply(a_W / np.linalg.norm(
            a_W))
        return np.asarray(a_F).reshape(3)

    def propose_grasps(self, object_points_F: np.ndarray,
                       scene_points_F: np.ndarray | None = None, *,
                       X_FO: RigidTransform | None = None,
                       max_grasps: int = 10) -> list[GraspCandidate]:
        config = self.config
        if max_grasps < 1:
            raise ValueError(f"max_grasps must be >= 1, got {max_grasps}")
        if X_FO is not None and not isinstance(X_FO, RigidTransform):
            raise ValueError(f"X_FO must be a RigidTransform or None, got "
                             f"{type(X_FO).__name__}")
        generator = np.random.default_rng(config.seed)
        objects = voxel_downsample(
            _cloud_array(object_points_F, "object_points_F"),
            config.object_voxel_m)
        if objects.shape[0] > config.max_object_points:
            keep = generator.choice(objects.shape[0],
                                    config.max_object_points, replace=False)
            objects = objects[np.sort(keep)]
        if objects.shape[0] < config.min_object_points:
            return []
        scene = np.zeros((0, 3))
        if scene_points_F is not None:
            scene = voxel_downsample(
                _cloud_array(scene_points_F, "scene_points_F"),
                config.scene_voxel_m)
        object_tree = cKDTree(objects)
        if scene.shape[0]:
            # Scene points on the object are the object: they may lie
            # between the pads.
            distances, _ = object_tree.query(scene, k=1)
            scene = scene[distances > config.object_exclusion_m]
        scene_tree = cKDTree(scene) if scene.shape[0] else None
        normals = estimate_normals(objects, config.normal_neighbours)

        pairs, unpaired = self._antipodal_pairs(objects, normals, generator)
        contacts = []  # (centre, closing axis, worst angle or None)
        for first, second, worst_angle in pairs:
            closing = objects[second] - objects[first]
            contacts.append((0.5 * (objects[first] + objects[second]),
                             closing / np.linalg.norm(closing), worst_angle,
                             False))
        # Single-view contacts: the points with no partner; and the paired
        # ones read as seen, split at a gap only: normals oriented away
        # from the centroid pair a bar handle's front with the drawer front
        # behind it (whose normal is turned away from the camera), and the
        # bar is then grasped across its own depth (`_evaluate_pair`).
        for first in unpaired[:config.max_single_view_samples]:
            contacts.append((objects[first], -normals[first], None, False))
        paired_firsts = np.array(sorted({first for first, _, _ in pairs}),
                                 dtype=int)
        if paired_firsts.size > config.max_split_samples:
            # An even draw over the object (the pairs are in index order),
            # from its own generator so the rest stays as it was.
            paired_firsts = np.sort(np.random.default_rng(
                [config.seed, 1]).choice(paired_firsts,
                                         config.max_split_samples,
                                         replace=False))
        for first in paired_firsts:
            contacts.append((objects[first], -normals[first], None, True))
        candidates = []
        centroid = self._object_centre_F(objects, normals)
        radius = self._gripper_radius()
        approach_F = self.preferred_approach_F()
        for centre, closing, worst_angle, split_only in contacts:
            local_objects = objects[object_tree.query_ball_point(centre,
                                                                 radius)]
            local_scene = (scene[scene_tree.query_ball_point(centre, radius)]
                           if scene_tree is not None else np.zeros((0, 3)))
            found = self._evaluate_pair(
                centre, closing, worst_angle, local_objects, local_scene,
                centroid, approach_F)
            candidates.extend(c for c in found
                              if c["split_at_gap"] or not split_only)
        kept = self._non_maximum_suppression(candidates, max_grasps)
        X_OF = (X_FO.inverse() if X_FO is not None else RigidTransform())
        return [GraspCandidate(X_OG=X_OF @ candidate.pop("X_FG"),
                               score=candidate.pop("score"),
                               opening=candidate["width"],
                               metadata={"backend": BACKEND_NAME,
                                         **candidate})
                for candidate in kept]

    def _object_centre_F(self, objects_F: np.ndarray,
                         normals_F: np.ndarray | None = None) -> np.ndarray:
        """The middle of the object's extent along the world axes.

        The box centre (between the 1st and 99th percentiles, to ignore
        stray points) rather than the centroid: a cloud seen from one side
        and above is dense on its top face, which would pull the centroid
        and so the grasp up towards the top edge. Horizontally, where the
        cloud has an upward-facing top (at least 20 points whose normals are
        within 25 degrees of up), the centroid of that top instead: a camera
        that looks down at an angle sees a box's top whole, while the side
        faces it sees (and the noise of its grazing view of the top) shift
        the extent's middle by a centimetre, which is the lever gravity
        has to swing the object about the pads.
        """
        R_WF = self.X_WF.rotation().matrix()
        objects_W = objects_F @ R_WF.T
        low, high = np.percentile(objects_W, [1.0, 99.0], axis=0)
        centre_W = 0.5 * (low + high)
        if normals_F is not None and len(normals_F) == len(objects_F):
            up = (normals_F @ R_WF.T)[:, 2] > math.cos(math.radians(25.0))
            top = objects_W[up]
            if top.shape[0] >= 20:
                # The top surface: upward-facing points near the highest.
                level = np.percentile(top[:, 2], 90)
                top = top[top[:, 2] >= level - 0.01]
                if top.shape[0] >= 20:
                    centre_W[:2] = top[:, :2].mean(axis=0)
        return R_WF.T @ centre_W

    def _gripper_radius(self) -> float:
        """A sphere about the TCP that holds all the gripper's boxes."""
        config = self.config
        back = (config.palm_behind_tcp_m + config.approach_clearance_m)
        along = max(back, config.fingertip_ahead_of_tcp_m)
        across_y = max(config.palm_half_width_y_m,
                       config.max_opening_m / 2 + config.finger_thickness_m)
        across_x = max(config.palm_half_width_x_m, config.pad_width_m / 2)
        return float(np.linalg.norm([along, across_y, across_x]))

    def _antipodal_pairs(self, points, normals, generator):
        """([(first, second, worst normal angle)] index pairs, deduplicated;
        [sampled points with no antipodal partner])."""
        config = self.config
        cos_cone = math.cos(config.friction_cone_half_angle)
        count = points.shape[0]
        samples = generator.choice(count, min(config.num_pair_samples,
                                              count), replace=False)
        pairs = {}
        unpaired = []
        for first in samples:
            offsets = points - points[first]
            distances = np.linalg.norm(offsets, axis=1)
            usable = ((distances >= max(config.min_width_m, 1e-9))
                      & (distances <= config.max_width_m))
            if not np.any(usable):
                unpaired.append(int(first))
                continue
            directions = offsets[usable] / distances[usable, None]
            # The line from p1 to p2 must run into the object at p1 (against
            # n1) and out of it at p2 (along n2), inside both cones.
            cos_first = -directions @ normals[first]
            cos_second = np.einsum("ni,ni->n", directions,
                                   normals[usable])
            worst = np.minimum(cos_first, cos_second)
            best = int(np.argmax(worst))
            if worst[best] < cos_cone:
                unpaired.append(int(first))
                continue
            second = int(np.flatnonzero(usable)[best])
            key = (min(first, second), max(first, second))
            angle = math.acos(min(1.0, float(worst[best])))
            if key not in pairs or pairs[key][2] > angle:
                pairs[key] = (int(first), second, angle)
        return [pairs[key] for key in sorted(pairs)], unpaired

    def _evaluate_pair(self, centre, closing, worst_angle, local_objects,
                       local_scene, centroid, approach_F):
        """The collision-free candidates of one contact pair, scored.

        `centre` is the pair's midpoint, or for a single-view contact
        (worst_angle None) the observed contact itself, with the closing
        axis into the object. All approach directions are evaluated at
        once: the points are expressed in each candidate frame G (K x N x
        3).
        """
        single_view = worst_angle is None
        config = self.config
        first_axis, second_axis = _perpendicular_basis(closing)
        angles = (2.0 * np.pi * np.arange(config.num_approach_samples)
                  / config.num_approach_samples)
        approaches = [np.cos(a) * first_axis + np.sin(a) * second_axis
                      for a in angles]
        projected = approach_F - (approach_F @ closing) * closing
        if np.linalg.norm(projected) > 1e-3:
            approaches.append(projected / np.linalg.norm(projected))
        approaches = np.array(approaches)
        min_alignment = math.cos(math.radians(config.max_approach_angle_deg))
        approaches = approaches[approaches @ approach_F
                                >= min_alignment - 1e-12]
        if approaches.shape[0] == 0:
            return []
        x_axes = np.cross(closing[np.newaxis, :], approaches)
        # R_FG per candidate, columns x, y (closing), z (approach).
        rotations = np.stack(
            [x_axes, np.broadcast_to(closing, approaches.shape), approaches],
            axis=2)

        # The pads' footprint decides the width and the centring along y.
        objects_G = _in_candidate_frames(local_objects - centre, rotations)
        half_pad_x = config.pad_width_m / 2.0
        half_pad_z = config.pad_height_m / 2.0
        in_footprint = ((np.abs(objects_G[..., 0]) <= half_pad_x)
                        & (np.abs(objects_G[..., 2]) <= half_pad_z)
                        & (np.abs(objects_G[..., 1])
                           <= config.max_opening_m / 2.0))
        y = objects_G[..., 1]
        y_low = np.where(in_footprint, y, np.inf).min(axis=1)
        if single_view:
            # The far contact is unseen: take the object's extent along
            # the closing axis between the fingers, from the pads' level
            # back to the palm (e.g. the top face of a block seen from
            # the front).
            in_footprint |= ((np.abs(objects_G[..., 0]) <= half_pad_x)
                             & (objects_G[..., 2] <= half_pad_z)
                             & (objects_G[..., 2]
                                >= -config.palm_behind_tcp_m)
                             & (y >= 0.0) & (y <= config.max_opening_m))
        y_high = np.where(in_footprint, y, -np.inf).max(axis=1)
        split = np.zeros(y_high.shape, bool)
        if single_view:
            # The extent may run across a gap the far finger fits into (a
            # bar handle stands proud of its drawer front): also try the
            # far contact at the end of the first run of points, the
            # points beyond the gap then being obstacles like any other.
            run_end = _first_run_end(y, in_footprint, y_low,
                                     config.finger_thickness_m
                                     + config.opening_margin_m)
            gapped = np.flatnonzero(run_end < y_high - 1e-9)
            if gapped.size:
                rotations = np.concatenate([rotations, rotations[gapped]])
                objects_G = np.concatenate([objects_G, objects_G[gapped]])
                in_footprint = np.concatenate([
                    in_footprint, in_footprint[gapped]
                    & (y[gapped] <= run_end[gapped, None])])
                y_low = np.concatenate([y_low, y_low[gapped]])
                y_high = np.concatenate([y_high, run_end[gapped]])
                split = np.concatenate([split, np.ones(gapped.size, bool)])
        with np.errstate(invalid="ignore"):
            widths = y_high - y_low
            usable = ((np.count_nonzero(in_footprint, axis=1) >= 2)
                      & (widths >= config.min_width_m)
                      & (widths <= config.max_width_m))
        if not np.any(usable):
            return []
        rotations = rotations[usable]
        objects_G = objects_G[usable]
        in_footprint = in_footprint[usable]
        split = split[usable]
        widths = widths[usable]
        shifts = 0.5 * (y_low[usable] + y_high[usable])
        objects_G[..., 1] -= shifts[:, None]
        centres = centre + shifts[:, None] * rotations[:, :, 1]
        openings = widths + 2.0 * config.opening_margin_m

        # Collisions: object points outside the footprint region and scene
        # points must stay out of the fingers and the palm.
        collides = (self._count_in_gripper(objects_G, openings)
                    > config.max_colliding_points)
        if local_scene.shape[0]:
            scene_G = _in_candidate_frames(local_scene - centre, rotations)
            # The TCPs were re-centred by `shifts` along their y axes.
            scene_G[..., 1] -= shifts[:, None]
            collides |= (self._count_in_gripper(scene_G, openings)
                         > config.max_colliding_points)
        if np.all(collides):
            return []
        keep = ~collides
        rotations, objects_G, in_footprint, split = (
            rotations[keep], objects_G[keep], in_footprint[keep],
            split[keep])
        widths, centres, openings = widths[keep], centres[keep], openings[keep]
        if local_scene.shape[0]:
            clearances = self._gripper_distance(scene_G[keep], openings)
        else:
            clearances = np.full(widths.shape, config.clearance_cap_m)

        weights = {"antipodal": config.weight_antipodal,
                   "approach": config.weight_approach,
                   "centring": config.weight_centring,
                   "coverage": config.weight_coverage,
                   "clearance": config.weight_clearance}
        total_weight = sum(weights.values()) or 1.0
        # A single-view contact's far normal is unknown: no antipodality
        # credit, and only the observed (near, -y) pad's coverage counts.
        antipodal = (0.0 if single_view else
                     1.0 - worst_angle / config.friction_cone_half_angle)
        sides = (-1.0,) if single_view else (-1.0, 1.0)
        results = []
        for k in range(widths.size):
            footprint = objects_G[k][in_footprint[k]]
            coverage = min(self._pad_coverage(footprint, side * widths[k]
                                              / 2.0)
                           for side in sides)
            R_FG = rotations[k]
            terms = {
                "antipodal": float(antipodal),
                "approach": 0.5 * (1.0 + float(R_FG[:, 2] @ approach_F)),
                "centring": math.exp(-(np.linalg.norm(centres[k] - centroid)
                                       / config.centring_scale_m) ** 2),
                "coverage": coverage,
                "clearance": min(float(clearances[k]),
                                 config.clearance_cap_m)
                / config.clearance_cap_m,
            }
            score = sum(weights[key] * terms[key]
                        for key in terms) / total_weight
            results.append({
                "X_FG": RigidTransform(
                    RotationMatrix(self._canonical_rotation(R_FG)),
                    centres[k]),
                "score": float(score), "width": float(widths[k]),
                "pregrasp_opening": float(min(openings[k],
                                              config.max_opening_m)),
                "antipodal_angle_deg": (None if single_view
                                        else math.degrees(worst_angle)),
                "single_view": single_view,
                "split_at_gap": bool(split[k]),
                "scene_clearance_m": float(clearances[k]),
                "gravity_lever_m": self._gravity_lever(centroid - centres[k],
                                                       R_FG[:, 1]),
                "score_terms": terms})
        return results

    def _gravity_lever(self, r_F: np.ndarray, closing_F: np.ndarray) -> float:
        """The lever arm of gravity about the closing line: the centre's
        offset `r_F` from the TCP across the closing axis, horizontally."""
        R_WF = self.X_WF.rotation().matrix()
        r_W, closing_W = R_WF @ r_F, R_WF @ closing_F
        return float(abs(r_W @ np.cross([0.0, 0.0, 1.0], closing_W)))

    def _finger_and_palm_extents(self, openings):
        """Per candidate, the boxes' bounds in G (symmetric about x and y):
        fingers |x| <= half_x, inner <= |y| <= outer, z_palm <= z <= z_tip;
        palm |x| <= palm_x, |y| <= palm_y, z_back <= z <= z_palm."""
        config = self.config
        inner = openings / 2.0
        outer = inner + config.finger_thickness_m
        return dict(
            half_x=config.pad_width_m / 2.0, inner=inner, outer=outer,
            z_tip=config.fingertip_ahead_of_tcp_m,
            z_palm=-config.palm_behind_tcp_m,
            palm_x=max(config.palm_half_width_x_m, config.pad_width_m / 2.0),
            palm_y=np.maximum(config.palm_half_width_y_m, outer),
            z_back=-config.palm_behind_tcp_m - config.approach_clearance_m)

    def _count_in_gripper(self, points_G, openings):
        """Points (K x N x 3, per candidate frame) inside the gripper's
        boxes, per candidate (K)."""
        e = self._finger_and_palm_extents(openings)
        x = np.abs(points_G[..., 0])
        y = np.abs(points_G[..., 1])
        z = points_G[..., 2]
        in_fingers = ((x <= e["half_x"]) & (y >= e["inner"][:, None])
                      & (y <= e["outer"][:, None]) & (z >= e["z_palm"])
                      & (z <= e["z_tip"]))
        in_palm = ((x <= e["palm_x"]) & (y <= e["palm_y"][:, None])
                   & (z >= e["z_back"]) & (z <= e["z_palm"]))
        return np.count_nonzero(in_fingers | in_palm, axis=1)

    def _gripper_distance(self, points_G, openings):
        """The smallest distance of the points (K x N x 3) to the gripper's
        boxes, per candidate (K)."""
        e = self._finger_and_palm_extents(openings)
        x = np.abs(points_G[..., 0])
        y = np.abs(points_G[..., 1])
        z = points_G[..., 2]
        finger = np.sqrt(
            np.maximum(x - e["half_x"], 0.0) ** 2
            + np.maximum(np.maximum(e["inner"][:, None] - y,
                                    y - e["outer"][:, None]), 0.0) ** 2
            + np.maximum(np.maximum(e["z_palm"] - z, z - e["z_tip"]),
                         0.0) ** 2)
        palm = np.sqrt(
            np.maximum(x - e["palm_x"], 0.0) ** 2
            + np.maximum(y - e["palm_y"][:, None], 0.0) ** 2
            + np.maximum(np.maximum(e["z_back"] - z, z - e["z_palm"]),
                         0.0) ** 2)
        return np.minimum(finger, palm).min(axis=1)

    def _pad_coverage(self, points_G: np.ndarray, face_y: float) -> float:
        """Share of a pad's grid cells that touch the object at face_y."""
        config = self.config
        touching = points_G[
            (np.abs(points_G[:, 1] - face_y) <= config.contact_tolerance_m)
            & (np.abs(points_G[:, 0]) <= config.pad_width_m / 2.0)
            & (np.abs(points_G[:, 2]) <= config.pad_height_m / 2.0)]
        if touching.shape[0] == 0:
            return 0.0
        u = (touching[:, 0] / config.pad_width_m + 0.5) * _PAD_GRID
        v = (touching[:, 2] / config.pad_height_m + 0.5) * _PAD_GRID
        cells = set(zip(np.clip(u.astype(int), 0, _PAD_GRID - 1),
                        np.clip(v.astype(int), 0, _PAD_GRID - 1)))
        return len(cells) / float(_PAD_GRID * _PAD_GRID)

    @staticmethod
    def _canonical_rotation(R_FG: np.ndarray) -> np.ndarray:
        """Of G and G turned a half turn about z, the one whose closing axis
        points to positive F x (then y, then z): a deterministic choice."""
        closing = R_FG[:, 1]
        for component in closing:
            if abs(component) > 1e-6:
                if component < 0.0:
                    return R_FG @ np.diag([-1.0, -1.0, 1.0])
                break
        return R_FG

    def _non_maximum_suppression(self, candidates, max_grasps: int):
        config = self.config
        limit = config.max_gravity_lever_m
        ordered = sorted(candidates, key=lambda c: (
            limit > 0 and c["gravity_lever_m"] > limit, -c["score"]))
        kept = []
        max_angle = math.radians(config.nms_angle_deg)
        for candidate in ordered:
            X = candidate["X_FG"]
            duplicate = False
            for other in kept:
                Y = other["X_FG"]
                if (np.linalg.norm(X.translation() - Y.translation())
                        < config.nms_distance_m
                        and _rotation_distance(
                            X.rotation().matrix(),
                            Y.rotation().matrix()) < max_angle):
                    duplicate = True
                    break
            if not duplicate:
                kept.append(candidate)
                if len(kept) == max_grasps:
                    break
        return kept
