"""The insertion fit: a carry that ends in a tight opening, fitted to the
opening the observation shows.

A video shows where an object goes, never to the millimetre: a hand flow
put the yellow block 31 mm off the purple box's hole, tilted 13 degrees
and turned 26 degrees from the hole's sides (insertion seed 0,
2026-12-24), and the hole leaves 1.6 mm a side. Where the carry ends with
the object's bottom below a rim that surrounds its footprint (a hole in a
lid, a pocket, a board's hole), the opening is in the observation, seen
before the motion: the rim's cells. The fit moves and turns the object's
upright footprint (its observed cloud at the start, seen from above) to
where it keeps clear of the rim (`fit_footprint`), and the path becomes a
lift to above the rim, a transfer there, a wait while the arm settles, and
a slow straight descent into the opening, at its own pace
(`insertion_path`); the object is released part way in, where the
opening's walls guide it. The grasp for it closes across two of the
object's faces about the centre the fit placed (`face_axes`,
`across_faces`): closing at an angle to them turns the object in the hand.

Pure functions of the observation's points and the path; the grounding
calls `insertion_fit` before its set-down check, and leaves the set-down
out where the fit applies.
"""

import dataclasses as dc
import math

import cv2
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.grounding.end_effector import min_jerk

# The footprint's turns tried in the coarse search, radians either way:
# a square's sides repeat every 90 degrees.
_MAX_TURN = math.radians(45.0)


def _yaw_of(R: np.ndarray) -> float:
    """The turn about the vertical closest to rotation matrix R."""
    return math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])


def _tilt_of(R: np.ndarray) -> float:
    """The angle R turns the vertical by, radians."""
    return math.acos(float(np.clip(R[2, 2], -1.0, 1.0)))


@dc.dataclass
class Footprint:
    """A convex footprint seen from above: the points p with
    normals[k] . p <= reach[k] for every k (unit normals, metres)."""

    normals: np.ndarray   # (K, 2)
    reach: np.ndarray     # (K,)

    def vertices(self) -> np.ndarray:
        """Where adjacent edges' lines cross, counter-clockwise (some may
        coincide)."""
        n1, n2 = self.normals, np.roll(self.normals, -1, axis=0)
        r1, r2 = self.reach, np.roll(self.reach, -1)
        determinant = n1[:, 0] * n2[:, 1] - n1[:, 1] * n2[:, 0]
        return np.stack([(r1 * n2[:, 1] - r2 * n1[:, 1]) / determinant,
                         (n1[:, 0] * r2 - n2[:, 0] * r1) / determinant],
                        axis=1)

    def centroid(self) -> np.ndarray:
        return _polygon_centroid(self.vertices())

    def moved(self, turn: float, shift) -> "Footprint":
        """Turned by `turn` about the origin, then moved by `shift`."""
        c, s = math.cos(turn), math.sin(turn)
        normals = self.normals @ np.array([[c, s], [-s, c]])
        return Footprint(normals, self.reach + normals @ np.asarray(shift))

    def outside(self, points_xy: np.ndarray) -> np.ndarray:
        """Each point's distance outside the footprint (negative inside;
        outside a corner, the larger edge distance)."""
        return np.max(points_xy @ self.normals.T - self.reach, axis=1)


def footprint_of(top_points_W: np.ndarray, quantile: float = 99.5,
                 directions: int = 36) -> Footprint:
    """The object's footprint seen from above: its edge in each of
    `directions` at the `quantile` percentile of the points' reach that
    way (the noisy cloud's own hull overreaches by its outliers: 7 mm on
    the yellow block's side toward the camera)."""
    angles = np.arange(directions) * (2 * math.pi / directions)
    normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    reach = np.percentile(top_points_W[:, :2] @ normals.T, quantile, axis=0)
    return Footprint(normals, reach)


def top_band(object_points_W: np.ndarray, band: float) -> np.ndarray:
    """The points within `band` of the object's top (the median height of
    its highest tenth): an upright block's or peg's top face and the top
    of its sides, whose outline is its footprint; lower down, the sides
    the camera sees spread outward with the depth noise."""
    z = object_points_W[:, 2]
    top = float(np.median(z[z >= np.percentile(z, 90)]))
    return object_points_W[np.abs(z - top) <= band]


def _polygon_centroid(vertices: np.ndarray) -> np.ndarray:
    x, y = vertices[:, 0], vertices[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    area = 0.5 * np.sum(cross)
    if abs(area) < 1e-12:
        return vertices.mean(axis=0)
    return np.array([np.sum((x + np.roll(x, -1)) * cross),
                     np.sum((y + np.roll(y, -1)) * cross)]) / (6.0 * area)


def _fit_costs(rim_xy, footprint: Footprint, turns, shifts, margin,
               intrusion_depth=0.0):
    """The cost of each (turn, shift) placement of `footprint` (turned
    about the origin, then moved): the sum of squared shortfalls of the
    rim points' distances outside it from `margin`. Returns
    (len(turns), len(shifts)) costs and intrusions (rim points more than
    `intrusion_depth` inside)."""
    costs = np.empty((len(turns), len(shifts)))
    intrusions = np.empty((len(turns), len(shifts)), dtype=np.int64)
    for i, turn in enumerate(turns):
        placed = footprint.moved(turn, (0.0, 0.0))
        # n . (p - shift) - reach for every shift, rim point and edge.
        along_rim = rim_xy @ placed.normals.T - placed.reach      # (M, K)
        along_shift = shifts @ placed.normals.T                    # (S, K)
        distance = np.max(along_rim[np.newaxis]
                          - along_shift[:, np.newaxis], axis=-1)    # (S, M)
        shortfall = np.clip(margin - distance, 0.0, None)
        costs[i] = np.sum(shortfall * shortfall, axis=1)
        intrusions[i] = np.sum(distance < -intrusion_depth, axis=1)
    return costs, intrusions


def fit_footprint(footprint: Footprint, rim_xy: np.ndarray, *,
                  max_shift: float, margin: float,
                  turn_step: float = math.radians(4.0),
                  shift_step: float = 0.004, intrusion_depth: float = 0.0):
    """(shift (2,), turn, cost, intrusion): the placement of `footprint`
    (about the origin; turned by `turn`, then moved by `shift`) that
    keeps clearest of the rim points `rim_xy`.

    A coarse grid over turns within 45 degrees and shifts within
    `max_shift`, then a grid a sixth as fine around its best; the cost is
    the sum of squared shortfalls of each rim point's distance outside
    the footprint from `margin`, so the rim on every side pushes, and a
    footprint a little wider than its opening still ends centred in it.
    Intrusion is the number of rim points more than `intrusion_depth`
    inside the fitted footprint.
    """
    reach = float(np.max(np.linalg.norm(footprint.vertices(), axis=1))
                  ) + margin
    rim = rim_xy[np.linalg.norm(rim_xy, axis=1) < reach + max_shift]
    if rim.shape[0] == 0:
        return np.zeros(2), 0.0, 0.0, 0

    def grid(half, step):
        count = int(round(half / step))
        return np.arange(-count, count + 1) * step

    def search(points, turns, shift_centre, half, step, depth=0.0):
        offsets = grid(half, step)
        shifts = shift_centre + np.stack(np.meshgrid(
            offsets, offsets, indexing="ij"), axis=-1).reshape(-1, 2)
        shifts = shifts[np.linalg.norm(shifts, axis=1) <= max_shift + 1e-9]
        costs, intrusions = _fit_costs(points, footprint, turns, shifts,
                                       margin, depth)
        i, j = np.unravel_index(np.argmin(costs), costs.shape)
        return shifts[j], float(turns[i]), float(costs[i, j]), int(
            intrusions[i, j])

    # The coarse search on one rim point per `shift_step` cell (a coarse
    # grid needs no finer rim), the fine one on every point within reach
    # of where the coarse one put the footprint.
    cells = np.floor(rim / shift_step).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    shift, turn, _, _ = search(rim[first], grid(_MAX_TURN, turn_step),
                               np.zeros(2), max_shift, shift_step)
    near = rim[np.linalg.norm(rim - shift, axis=1) < reach + shift_step]
    near = near if near.shape[0] else rim
    # Twice finer by six: a square block in a 1.6 mm-a-side square hole
    # fits turned by at most 3.6 degrees.
    for refinement in (6, 36):
        step = turn_step / refinement
        turns = turn + grid(6 * step, step)
        shift, turn, cost, intrusion = search(
            near, turns, shift, shift_step * 6 / refinement,
            shift_step / refinement, intrusion_depth)
    return shift, turn, cost, intrusion


def insertion_path(X_WO0: RigidTransform, object_centre_W: np.ndarray,
                   final_centre_W: np.ndarray, final_yaw: float,
                   bottom_height: float, transfer_bottom: float, config):
    """(poses, times_s): the object lifted straight up from X_WO0 until
    its bottom is at `transfer_bottom`, carried there to above
    `final_centre_W` while it turns by `final_yaw` about the vertical,
    held there `insert_dwell_s`, and lowered straight down to it; each
    moving leg at its own mean speed (`insert_lift_speed_m_s`,
    `insert_transfer_speed_m_s`, a turn counted at 0.1 m a radian;
    `insert_descent_speed_m_s`, slowly into the opening) from rest to
    rest (a minimum-jerk profile), sampled every `insert_sample_s` of
    execution time. The path leaves the video's pace: off its frames,
    the yellow block's transfer reached 0.5 m/s and its descent, straight
    off it, met the hole's edge 2 mm off, turned 1.5 degrees, and the
    block turned in the hand (insertion seed 2); with no dwell, the arm
    had not settled over the opening.

    `object_centre_W` is the object's centre (a point fixed in it) at the
    start, whose bottom is at `bottom_height`.
    """
    lift = max(transfer_bottom - bottom_height, 0.0)
    above_start = object_centre_W + [0.0, 0.0, lift]
    above_goal = np.array([final_centre_W[0], final_centre_W[1],
                           above_start[2]])
    transfer = math.hypot(float(np.linalg.norm(above_goal[:2]
                                               - above_start[:2])),
                          0.1 * final_yaw)
    descent = max(float(above_goal[2] - final_centre_W[2]), 0.0)
    # Legs: lift, transfer, dwell (no motion), descent.
    points = [object_centre_W, above_start, above_goal, above_goal,
              final_centre_W]
    turns = [(0.0, 0.0), (0.0, final_yaw), (final_yaw, final_yaw),
             (final_yaw, final_yaw)]
    durations = [lift / config.insert_lift_speed_m_s,
                 transfer / config.insert_transfer_speed_m_s,
                 config.insert_dwell_s,
                 descent / config.insert_descent_speed_m_s]
    samples, times = [(0, 0.0)], [0.0]
    for leg, duration in enumerate(durations):
        if duration <= 0.0:
            continue
        n = max(int(math.ceil(duration / config.insert_sample_s)), 2)
        start = times[-1]
        for k in range(1, n + 1):
            samples.append((leg, min_jerk(k / n)))
            times.append(start + duration * k / n)
    poses = []
    for leg, s in samples:
        centre = (1.0 - s) * points[leg] + s * points[leg + 1]
        turned = (1.0 - s) * turns[leg][0] + s * turns[leg][1]
        R = RotationMatrix.MakeZRotation(turned) @ X_WO0.rotation()
        # The object frame's origin where the turned centre puts it.
        origin = centre + R.multiply(
            X_WO0.rotation().inverse().multiply(
                X_WO0.translation() - object_centre_W))
        poses.append(RigidTransform(R, origin))
    return poses, np.array(times)


def hexagon_flat_normals(top_points_W: np.ndarray,
                         min_harmonic: float = 0.02,
                         quantile: float = 99.5):
    """The unit horizontal normals (3, 2) of a hexagonal top's three pairs
    of flats, or None where the top, seen from above, is not a hexagon.

    The top's width across each direction (between the `quantile`
    percentiles of the points' spread, each degree) repeats every 60
    degrees on a hexagon, narrowest across its flats; its Fourier
    harmonics over the half turn say which shape it is: a hexagon's third
    (period 60 degrees) stands above the first (an elongated top) and the
    second (a square's, period 90: a square's third is nil, a round
    top's are all noise) and above `min_harmonic` of the mean width, and
    its phase puts the flats. Observed green peg tops (37 mm across the
    flats, 212-218 points, assembly seeds 0 and 4) read 0.032 and 0.040,
    their second harmonics 0.014 and 0.030; round tops read 0.009 and
    0.006, square ones 0.002. The phase uses every direction's width, so
    it is within about 2 degrees of the flats where the smallest
    rectangle's sides were 7-9 off."""
    xy = np.asarray(top_points_W, dtype=np.float64)[:, :2]
    if xy.shape[0] < 6:
        return None
    angles = np.radians(np.arange(0.0, 180.0, 1.0))
    along = xy @ np.stack([np.cos(angles), np.sin(angles)], axis=1).T
    width = (np.percentile(along, quantile, axis=0)
             - np.percentile(along, 100.0 - quantile, axis=0))
    mean_width = float(np.mean(width))
    if mean_width <= 0.0:
        return None
    # width ~ mean + sum_k 2|c_k| cos(2k angle + arg c_k).
    harmonics = {k: np.mean(width * np.exp(-2j * k * angles))
                 for k in (1, 2, 3)}
    amplitude = {k: 2.0 * abs(c) for k, c in harmonics.items()}
    if not (amplitude[3] > max(amplitude[1], amplitude[2])
            and amplitude[3] > min_harmonic * mean_width):
        return None
    # Narrowest where the third harmonic's cosine is -1.
    flat = (math.pi - float(np.angle(harmonics[3]))) / 6.0
    normals = flat + np.radians([0.0, 60.0, 120.0])
    return np.stack([np.cos(normals), np.sin(normals)], axis=1)


def face_axes(top_points_W: np.ndarray, elongation: float = 0.05):
    """(centre (2,), axes (K, 2)): the centre of the smallest rectangle
    around the object's top seen from above, and the unit horizontal axes
    to close along: both of its axes (a block's or a square peg's face
    normals; for a round peg any two), or where one side is longer by
    more than `elongation`, only the axis across the narrow way; for a
    hexagonal top, the normals of its three pairs of flats
    (`hexagon_flat_normals`). A hexagon is 37 mm across its flats and 43
    across its corners, and its smallest rectangle has nearly the same
    area at every turn: seen from the camera, with its corners rounded
    off by the pixels, the rectangle was 37 by 38.7 mm, within
    `elongation`, and gave both of its axes, one of them across the
    corners; the pads closed there (assembly seed 4), held edges, and the
    pressed peg slid 16 mm up between them."""
    xy = np.ascontiguousarray(top_points_W[:, :2], dtype=np.float32)
    (cx, cy), (w, h), angle = cv2.minAreaRect(xy)
    centre = np.array([cx, cy], dtype=np.float64)
    flats = hexagon_flat_normals(top_points_W)
    if flats is not None:
        return centre, flats
    a = math.radians(angle)
    # OpenCV's w is the extent along (cos a, sin a), h across it.
    axes = np.array([[math.cos(a), math.sin(a)],
                     [-math.sin(a), math.cos(a)]])
    if max(w, h) > (1.0 + elongation) * min(w, h):
        axes = axes[[0 if w < h else 1]]
    return centre, axes


def closes_across_faces(R_WE: np.ndarray, axes: np.ndarray,
                        tolerance_deg: float) -> bool:
    """Whether a gripper at R_WE closes (its y axis) level and within
    `tolerance_deg` of one of `axes`: its pads then meet two faces flat
    and leave the object where it stood; closing at an angle to them
    turns the object in the hand (insertion seed 0: 33 degrees off a face
    normal) and the fit no longer holds."""
    closing = R_WE[:, 1]
    level = math.degrees(math.asin(min(abs(float(closing[2])), 1.0)))
    if level > tolerance_deg:
        return False
    horizontal = closing[:2] / max(np.linalg.norm(closing[:2]), 1e-12)
    best = float(np.max(np.abs(axes @ horizontal)))
    return math.degrees(math.acos(min(best, 1.0))) <= tolerance_deg


def across_faces(R_WE: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """The gripper rotation nearest R_WE that approaches straight down and
    closes along the one of `axes` (either way) nearest its closing axis
    (the y axis; x = y cross z)."""
    closing = R_WE[:, 1]
    along = axes @ closing[:2]
    k = int(np.argmax(np.abs(along)))
    y = np.array([axes[k, 0], axes[k, 1], 0.0]) * (1.0 if along[k] >= 0
                                                   else -1.0)
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([np.cross(y, z), y, z])


def _sectors(points_xy: np.ndarray, centre_xy: np.ndarray) -> int:
    """In how many of eight 45-degree sectors around centre_xy points lie."""
    if points_xy.shape[0] == 0:
        return 0
    angles = np.arctan2(points_xy[:, 1] - centre_xy[1],
                        points_xy[:, 0] - centre_xy[0])
    return len(np.unique(np.floor((angles + math.pi) / (math.pi / 4))
                         .astype(int) % 8))


def rim_crossings(X_WO_path, object_centre_W: np.ndarray,
                  bottom_height: float, top_height: float,
                  footprint: Footprint, rim_W: np.ndarray,
                  samples_per_step: int = 4) -> int:
    """How many of the carry's poses (and of `samples_per_step` points on
    each step between them) put the object through the rim: rim points
    inside its footprint (`footprint`: about the object's centre, as it
    ends) between its bottom and top there. `object_centre_W` is the
    centre at the start, whose bottom and top are at `bottom_height` and
    `top_height`."""
    if rim_W.shape[0] == 0 or len(X_WO_path) < 2:
        return 0
    X_OW0 = X_WO_path[0].inverse()
    centres = np.array([X.multiply(X_OW0.multiply(object_centre_W))
                        for X in X_WO_path])
    fractions = np.arange(samples_per_step) / samples_per_step
    points = [(1.0 - f) * a + f * b for a, b in zip(centres[:-1],
                                                   centres[1:])
              for f in fractions] + [centres[-1]]
    count = 0
    for point in points[1:]:
        rise = float(point[2] - object_centre_W[2])
        between = rim_W[(rim_W[:, 2] > bottom_height + rise)
                        & (rim_W[:, 2] < top_height + rise)]
        if between.shape[0] and bool(np.any(
                footprint.outside(between[:, :2] - point[:2]) < 0.0)):
            count += 1
    return count


def _transfer_bottom(X_WO_path, object_centre_W, bottom_height: float,
                     rim_top: float, config) -> float:
    """The bottom height to carry the object at: `insert_entry_clearance_m`
    over the rim, and no lower than the video carried it."""
    X_OW0 = X_WO_path[0].inverse()
    highest = max(float(X.multiply(X_OW0.multiply(object_centre_W))[2])
                  for X in X_WO_path) - object_centre_W[2] + bottom_height
    return max(rim_top + config.insert_entry_clearance_m, highest)


def insertion_fit(object_points_W: np.ndarray, obstacles_W: np.ndarray,
                  X_WO_path, bottom_height: float, config,
                  top_points_W: np.ndarray | None = None):
    """(X_WO_path, times_s, summary): the path refitted to end in the
    opening the observation shows around its end, with its own execution
    times (seconds from the grasp; insertion_path), else unchanged with
    times_s None (and why in summary["skipped"]).

    `object_points_W` is the object's observed cloud at the path's start
    (whose bottom is at `bottom_height`), `obstacles_W` the observation
    less the object, and `config` a FlowGroundingConfig (its `insert_*`
    fields); the footprint is outlined by `top_points_W` (default: the
    cloud's `top_band` within `insert_top_band_m`; less noisy points of
    the same, where the caller has them). The object's move from start to end, its tilt taken out
    (the object arrives upright, as it stood), puts its footprint at the
    end; the rim is the observed points within reach of it higher than
    its final bottom by `insert_rim_tolerance_m` (and below its final top
    plus `insert_rim_above_m`: not the arm). A fit is made only when the
    rim surrounds the footprint (points in at least `insert_min_sectors`
    of eight sectors around it) and the move tilts the object at most
    `insert_max_tilt_deg`; it is kept when at most `insert_max_intrusion`
    rim points are left more than `insert_intrusion_depth_m` inside the
    fitted footprint (the depth noise puts a few a little way in) and the
    rim hugs it: points within `insert_max_gap_m` outside it in at least
    `insert_min_sectors` sectors (a tight opening, not a bin). A loose
    opening whose rim the carry passes through (`rim_crossings`) keeps the
    video's place and yaw but is reached over the rim by insertion_path
    (summary["over_rim"], with times_s; `insert_over_open_rim`), unless
    the path tilts the object more than `insert_max_tilt_deg` on the way
    (a pour that rights the can at its end). A refitted path's
    summary["descent_s"] is its descent into the opening (from, to) in
    times_s.
    """
    summary = {"applied": False}
    if not config.insert_fit or len(X_WO_path) < 2:
        summary["skipped"] = "off" if not config.insert_fit else "one pose"
        return X_WO_path, None, summary
    if object_points_W.shape[0] < 3 or obstacles_W.shape[0] == 0:
        summary["skipped"] = "no points"
        return X_WO_path, None, summary
    X_WO0, X_WO_end = X_WO_path[0], X_WO_path[-1]
    R_start_inverse = X_WO0.rotation().inverse()
    R_move = (X_WO_end.rotation() @ R_start_inverse).matrix()
    # The tilt from the start at each pose: at the end, and the most on
    # the way (a pour tilts and rights the can, its end level with its
    # start).
    tilts = [math.degrees(_tilt_of((X.rotation() @ R_start_inverse).matrix()))
             for X in X_WO_path]
    tilt, max_tilt = tilts[-1], max(tilts)
    summary["tilt_deg"] = tilt
    summary["max_tilt_deg"] = max_tilt
    if tilt > config.insert_max_tilt_deg:
        summary["skipped"] = "the path tilts the object"
        return X_WO_path, None, summary
    if top_points_W is None:
        top_points_W = top_band(object_points_W, config.insert_top_band_m)
    if top_points_W.shape[0] < 3:
        summary["skipped"] = "no top face"
        return X_WO_path, None, summary
    footprint = footprint_of(top_points_W)
    centroid = footprint.centroid()
    summary["footprint_centroid"] = [float(centroid[0]), float(centroid[1])]
    # The point of the object followed: over its footprint's centroid (the
    # cloud's mean leans toward the sides the camera sees).
    centre = np.array([centroid[0], centroid[1],
                       float(np.mean(object_points_W[:, 2]))])
    final_centre = X_WO_end.multiply(X_WO0.inverse().multiply(centre))
    video_yaw = _yaw_of(R_move)
    rise = float(final_centre[2] - centre[2])
    bottom = bottom_height + rise
    top = float(np.max(object_points_W[:, 2])) + rise
    # The footprint turned as the video turns it, about its centroid.
    turned = footprint.moved(0.0, -centroid).moved(video_yaw, (0.0, 0.0))
    radius = float(np.max(np.linalg.norm(turned.vertices(), axis=1)))
    centre_xy = final_centre[:2]
    summary.update(bottom_m=bottom, video_yaw_deg=math.degrees(video_yaw))
    reach = radius + config.insert_max_shift_m + config.insert_margin_m
    near = obstacles_W[
        (np.linalg.norm(obstacles_W[:, :2] - centre_xy, axis=1) < reach)
        & (obstacles_W[:, 2] > bottom + config.insert_rim_tolerance_m)
        & (obstacles_W[:, 2] < top + config.insert_rim_above_m)]
    summary["rim_points"] = int(near.shape[0])
    if near.shape[0] == 0:
        summary["skipped"] = "no rim above the object's final bottom"
        return X_WO_path, None, summary
    # One point per cell seen from above: a hole's far wall, seen through
    # it, would otherwise push harder than its near rim.
    cells = np.floor(near[:, :2] / config.insert_cell_m).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    rim = near[first]
    sectors = _sectors(rim[:, :2], centre_xy)
    summary["sectors"] = sectors
    if sectors < config.insert_min_sectors:
        summary["skipped"] = "no opening around the object's end"
        return X_WO_path, None, summary
    shift, turn, cost, intrusion = fit_footprint(
        turned, rim[:, :2] - centre_xy,
        max_shift=config.insert_max_shift_m, margin=config.insert_margin_m,
        intrusion_depth=config.insert_intrusion_depth_m)
    summary.update(shift_m=[float(shift[0]), float(shift[1])],
                   turn_deg=math.degrees(turn), cost=cost,
                   intrusion=intrusion)
    if intrusion > config.insert_max_intrusion:
        summary["skipped"] = (f"the fitted footprint still holds "
                              f"{intrusion} rim points")
        return X_WO_path, None, summary
    # An opening holds the fitted footprint closely on every side; in a
    # wide bin, or beside a lone obstacle, the fit drifts to where nothing
    # is near.
    fitted = turned.moved(turn, shift)
    outside = fitted.outside(rim[:, :2] - centre_xy)
    hugging = rim[(outside > -config.insert_intrusion_depth_m)
                  & (outside < config.insert_max_gap_m)]
    hug_sectors = _sectors(hugging[:, :2], centre_xy + shift)
    summary["hug_sectors"] = hug_sectors
    if hug_sectors < config.insert_min_sectors:
        summary["skipped"] = (f"no tight opening: the rim is within "
                              f"{config.insert_max_gap_m * 1000:.0f} mm of "
                              f"the fitted footprint in {hug_sectors} of 8 "
                              f"directions")
        # All the rim's points (`rim` keeps one height per cell).
        crossings = rim_crossings(X_WO_path, centre, bottom_height,
                                  top - rise, turned, near)
        summary["rim_crossings"] = crossings
        if not (config.insert_over_open_rim and crossings):
            return X_WO_path, None, summary
        if max_tilt > config.insert_max_tilt_deg:
            # A pour over a pot, not a set-down into a bin: the lift,
            # transfer and descent would carry the can level and never
            # tilt it (plant watering seed 0: 43.7 degrees on the way,
            # 0.9 at the end, and no water poured).
            summary["over_rim_skipped"] = (
                f"the path tilts the object {max_tilt:.0f} degrees on the "
                f"way (a pour)")
            return X_WO_path, None, summary
        # A loose opening the carry cuts the rim of: the video's place,
        # reached over the rim (its highest points) and straight down.
        rim_top = float(np.percentile(near[:, 2], 95))
        transfer_bottom = _transfer_bottom(X_WO_path, centre, bottom_height,
                                           rim_top, config)
        path, times = insertion_path(X_WO0, centre, final_centre, video_yaw,
                                     bottom_height, transfer_bottom, config)
        summary.update(over_rim=True, rim_top_m=rim_top,
                       transfer_bottom_m=transfer_bottom)
        return path, times, summary
    # The rim's top where the footprint meets it.
    distance = np.linalg.norm(rim[:, :2] - (centre_xy + shift), axis=1)
    ring = rim[distance < radius + 2 * config.insert_margin_m]
    rim_top = float(np.median(ring[:, 2])) if ring.shape[0] else float(
        np.median(rim[:, 2]))
    final_bottom = max(bottom, rim_top - config.insert_depth_m)
    goal = np.array([centre_xy[0] + shift[0], centre_xy[1] + shift[1],
                     centre[2] + final_bottom - bottom_height])
    transfer_bottom = _transfer_bottom(X_WO_path, centre, bottom_height,
                                       rim_top, config)
    path, times = insertion_path(X_WO0, centre, goal, video_yaw + turn,
                                 bottom_height, transfer_bottom, config)
    # The descent into the opening (insertion_path's last leg), for the
    # search by touch that the motion source makes when it stalls there.
    descent = (transfer_bottom - final_bottom) / config.insert_descent_speed_m_s
    summary.update(applied=True, rim_top_m=rim_top,
                   descent_s=[float(times[-1] - descent), float(times[-1])],
                   final_bottom_m=final_bottom,
                   transfer_bottom_m=transfer_bottom,
                   tilt_removed_deg=tilt)
    return path, times, summary
