"""The insertion fit: a carry that ends in a tight opening is refitted to
end upright in the opening the observation shows.

A 50.8 mm block stands on a table; a lid 90 mm up has a 54 mm square hole
(1.6 mm a side, the purple box's), turned 17 degrees. The video's carry
ends 30 mm off the hole, turned 25 degrees from its sides and tilted 12
degrees, its bottom 40 mm below the lid's top. Known answers, no
renderer; the clouds carry a little noise. And the grasp for it: closing
across two faces (a block's, a hexagon's flats) about the fitted centre;
and the smoothed cloud the footprint is outlined from.
"""

import dataclasses
import math

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from novaplan_drake.flow_grounding import FlowGroundingConfig
from novaplan_drake.grounding.insertion import (
    Footprint, across_faces, closes_across_faces, face_axes, fit_footprint,
    hexagon_flat_normals,
    footprint_of, insertion_fit, insertion_path, rim_crossings, top_band)

HALF = 0.0254
START = np.array([0.42, -0.17, 0.0])          # the block's bottom centre
HOLE = np.array([0.60, 0.10])
HOLE_HALF = 0.027
HOLE_YAW = math.radians(-17.0)
LID_TOP = 0.09


def _grid(x, y, z):
    return np.array(np.meshgrid(x, y, z, indexing="ij")).reshape(3, -1).T


def _block_points(seed=0, yaw=math.radians(-2.0)):
    """Top face and two sides of the upright block, with 1 mm of noise."""
    face = np.linspace(-HALF, HALF, 26)
    local = np.vstack([_grid(face, face, [2 * HALF]),
                       _grid([HALF], face, np.linspace(0, 2 * HALF, 26)),
                       _grid(face, [HALF], np.linspace(0, 2 * HALF, 26))])
    R = RotationMatrix.MakeZRotation(yaw).matrix()
    points = local @ R.T + START
    return points + np.random.default_rng(seed).normal(0, 0.001,
                                                       points.shape)


def _lid(hole_half=HOLE_HALF, extent=0.07, step=0.0015, seed=1):
    """The lid's top around the hole, in the hole's frame turned by
    HOLE_YAW, with the hole's floor far below."""
    axis = np.arange(-extent, extent + 1e-9, step)
    local = _grid(axis, axis, [LID_TOP])
    hole = np.all(np.abs(local[:, :2]) <= hole_half, axis=1)
    local[hole, 2] = 0.005
    c, s = math.cos(HOLE_YAW), math.sin(HOLE_YAW)
    xy = local[:, :2] @ np.array([[c, s], [-s, c]]) + HOLE
    points = np.column_stack([xy, local[:, 2]])
    points[:, 2] += np.random.default_rng(seed).normal(0, 0.0005,
                                                       len(points))
    return points


def _carry(end_xy, end_bottom, yaw_deg=25.0 + math.degrees(HOLE_YAW),
           tilt_deg=12.0, samples=21):
    """Object poses (frame at the start's cloud centre, world axes) up,
    across and down to the given end, turning and tilting on the way."""
    X_WO0 = RigidTransform(START + [0.0, 0.0, HALF])
    end = np.array([end_xy[0], end_xy[1], end_bottom + HALF])
    path = []
    for k in range(samples):
        s = k / (samples - 1)
        p = (1 - s) * X_WO0.translation() + s * end
        p[2] += 0.05 * math.sin(math.pi * s)
        R = RotationMatrix(RollPitchYaw(math.radians(tilt_deg) * s, 0.0,
                                        math.radians(yaw_deg) * s))
        path.append(RigidTransform(R, p))
    return path


def _block_in_hole_frame(X_WO_path, k=-1):
    """The true block's bottom centre and yaw in the hole's frame at pose
    k, moved with the path."""
    X_WB0 = RigidTransform(RotationMatrix.MakeZRotation(math.radians(-2.0)),
                           START)
    X_WB = X_WO_path[k] @ X_WO_path[0].inverse() @ X_WB0
    X_WH = RigidTransform(RotationMatrix.MakeZRotation(HOLE_YAW),
                          [HOLE[0], HOLE[1], 0.0])
    X_HB = X_WH.inverse() @ X_WB
    return X_HB.translation(), X_HB.rotation()


def _fit(path, obstacles=None, config=None, points=None):
    """(path, summary) of insertion_fit (its times checked here)."""
    path, times, summary = insertion_fit(_block_points() if points is None else points,
                         _lid() if obstacles is None else obstacles, path,
                         0.0, config or FlowGroundingConfig())
    assert (times is None) == (not (summary["applied"]
                                    or summary.get("over_rim", False)))
    if times is not None:
        assert len(times) == len(path) and np.all(np.diff(times) > 0)
    return path, summary


def test_a_carry_ending_off_the_hole_is_refitted_into_it():
    off = HOLE + [0.018, -0.024]        # 30 mm off
    path, summary = _fit(_carry(off, LID_TOP - 0.04))
    assert summary["applied"], summary
    p, R = _block_in_hole_frame(path)
    assert np.all(np.abs(p[:2]) < 0.001), p
    # Upright, its sides along the hole's (a square repeats every 90 deg).
    assert abs(R.matrix()[2, 2] - 1.0) < 1e-9
    yaw = math.degrees(RollPitchYaw(R).yaw_angle())
    assert abs((yaw + 45.0) % 90.0 - 45.0) < 1.0, yaw
    # Released insert_depth_m (15 mm) into the opening.
    assert p[2] == pytest.approx(LID_TOP - 0.015, abs=0.002)
    assert summary["tilt_removed_deg"] == pytest.approx(12.0, abs=0.5)


def test_the_refitted_path_lifts_crosses_over_the_rim_and_descends():
    original = _carry(HOLE + [0.02, 0.0], LID_TOP - 0.04)
    path, summary = _fit(original)
    assert summary["applied"]
    start = _block_in_hole_frame(path, 0)[0]
    bottoms = np.array([_block_in_hole_frame(path, k)[0][2]
                        for k in range(len(path))])
    assert bottoms[0] == pytest.approx(0.0, abs=1e-9)
    assert start == pytest.approx(_block_in_hole_frame(original, 0)[0])
    # Straight up, across over the rim (its top plus the entry clearance),
    # straight down.
    end = _block_in_hole_frame(path)[0]
    for k in range(len(path)):
        p = _block_in_hole_frame(path, k)[0]
        if (np.linalg.norm(p[:2] - start[:2]) > 0.001
                and np.linalg.norm(p[:2] - end[:2]) > 0.001):
            assert bottoms[k] >= LID_TOP + 0.015 - 0.002, (k, bottoms[k])
    assert np.all(np.diff(bottoms[-4:]) <= 1e-12)
    assert np.all(np.diff(bottoms[:4]) >= -1e-12)
    # Each leg starts and ends at rest: the first and last steps are
    # short beside the longest.
    centres = np.array([X.translation() for X in path])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert steps[0] < 0.5 * steps.max() and steps[-1] < 0.5 * steps.max()
    # It waits over the opening before it goes down.
    assert np.sum(steps < 1e-9) >= 2


def test_a_wide_bin_is_not_a_tight_opening():
    lid = _lid(hole_half=0.075, extent=0.1)
    path, summary = _fit(_carry(HOLE + [0.02, 0.0], LID_TOP - 0.04), lid)
    assert not summary["applied"]
    assert path[-1].translation()[0] == pytest.approx(
        _carry(HOLE + [0.02, 0.0], LID_TOP - 0.04)[-1].translation()[0])


BIN_INNER_HALF = 0.075
BIN_TOP = 0.065


def _bin_walls(step=0.002):
    """An open bin's four walls (5 mm thick, 65 mm tall) around HOLE:
    their tops and faces; its floor, 5 mm up, inside."""
    axis = np.arange(-BIN_INNER_HALF - 0.005, BIN_INNER_HALF + 0.005 + 1e-9,
                     step)
    local = _grid(axis, axis, np.arange(0.0, BIN_TOP + 1e-9, step))
    ring = np.max(np.abs(local[:, :2]), axis=1) > BIN_INNER_HALF
    floor = _grid(axis, axis, [0.005])
    floor = floor[np.max(np.abs(floor[:, :2]), axis=1) <= BIN_INNER_HALF]
    points = np.vstack([local[ring], floor])
    points[:, :2] += HOLE
    return points


def _diagonal_into_bin(entry_distance):
    """Up to 90 mm, across at that height, then one straight diagonal
    line down to the bin's floor at its centre from `entry_distance` (m)
    off it along -x."""
    start = START + [0.0, 0.0, HALF]
    up = start + [0.0, 0.0, 0.09]
    above = np.array([HOLE[0] - entry_distance, HOLE[1], 0.09 + HALF])
    end = np.array([HOLE[0], HOLE[1], 0.005 + HALF])
    points = [start]
    for a, b in ((start, up), (up, above), (above, end)):
        points += [a + k / 10 * (b - a) for k in range(1, 11)]
    return [RigidTransform(p) for p in points]


def test_a_carry_through_a_bins_wall_comes_over_the_rim():
    """Sorting seed 2: the video's descent into the blue bin cut its
    wall. The place is kept (a bin takes the block anywhere on its floor),
    reached over the rim and straight down, through no wall."""
    original = _diagonal_into_bin(0.12)
    walls = _bin_walls()
    path, summary = _fit(original, walls)
    assert not summary["applied"] and summary["over_rim"], summary
    assert summary["rim_crossings"] > 0
    np.testing.assert_allclose(path[-1].translation(),
                               original[-1].translation(), atol=1e-9)
    footprint = footprint_of(top_band(_block_points(), 0.003))
    centre0 = _block_points().mean(axis=0)
    centre = np.array([*footprint.centroid(), centre0[2]])
    local = footprint.moved(0.0, -footprint.centroid())
    near = walls[walls[:, 2] > 0.005 + 0.006]
    assert rim_crossings(original, centre, 0.0, 2 * HALF, local, near) > 0
    assert rim_crossings(path, centre, 0.0, 2 * HALF, local, near) == 0
    bottoms = np.array([X.translation()[2] - HALF for X in path])
    assert bottoms.max() >= BIN_TOP + 0.015 - 1e-9


def test_a_pour_through_a_rim_is_left_alone():
    """Plant watering seed 0: the can tilted 44 degrees on the way and
    was righted at the end, and the carry came over the pot's rim as a
    loose opening's would: level, so that it never poured. A path that
    tilts the object past insert_max_tilt_deg on the way is left as the
    video has it; the same carry kept level comes over the rim."""
    level = _diagonal_into_bin(0.12)
    poured = []
    for k, X in enumerate(level):
        s = k / (len(level) - 1)
        poured.append(RigidTransform(
            RotationMatrix.MakeXRotation(math.radians(50.0)
                                         * math.sin(math.pi * s)),
            X.translation()))
    walls = _bin_walls()
    path, summary = _fit(poured, walls)
    assert summary["rim_crossings"] > 0
    assert summary["max_tilt_deg"] == pytest.approx(50.0, abs=1.0)
    assert summary["tilt_deg"] < 1.0
    assert not summary.get("over_rim") and "a pour" in summary[
        "over_rim_skipped"], summary
    assert path is poured
    _, level_summary = _fit(level, walls)
    assert level_summary["over_rim"], level_summary


def test_a_carry_over_a_bins_rim_is_left_alone():
    """Into the bin from above the rim (no wall crossed): the video's
    carry as it is."""
    original = _diagonal_into_bin(0.0)
    path, summary = _fit(original, _bin_walls())
    assert not summary["applied"] and not summary.get("over_rim"), summary
    assert summary["rim_crossings"] == 0
    assert path is original


def test_a_carry_ending_above_everything_is_left_alone():
    # Onto a tower: nothing near is higher than the object's final bottom.
    path, summary = _fit(_carry(HOLE, LID_TOP + 0.01))
    assert not summary["applied"]
    assert summary["skipped"] == "no rim above the object's final bottom"


def test_a_pour_is_left_alone():
    path, summary = _fit(_carry(HOLE, LID_TOP - 0.04, tilt_deg=60.0))
    assert not summary["applied"]
    assert summary["skipped"] == "the path tilts the object"


def test_a_bar_beside_the_end_is_not_an_opening():
    # A rack's arm through a mug's handle: the rim on two sides only.
    bar = _grid(np.arange(0.5, 0.7, 0.0015), [HOLE[1]], [LID_TOP])
    path, summary = _fit(_carry(HOLE, LID_TOP - 0.04), bar)
    assert not summary["applied"]
    assert summary["skipped"] == "no opening around the object's end"


def test_an_opening_smaller_than_the_object_is_refused():
    lid = _lid(hole_half=0.018)
    path, summary = _fit(_carry(HOLE, LID_TOP - 0.04), lid)
    assert not summary["applied"]
    assert "rim points" in summary["skipped"]


def test_the_fit_can_be_turned_off():
    config = dataclasses.replace(FlowGroundingConfig(), insert_fit=False)
    original = _carry(HOLE + [0.02, 0.0], LID_TOP - 0.04)
    path, summary = _fit(original, config=config)
    assert path is original and summary["skipped"] == "off"


def test_the_footprint_ignores_the_noisy_clouds_outliers():
    points = top_band(_block_points(), 0.003)
    footprint = footprint_of(points)
    # The true block's corners and mid-sides lie on its outline, to the
    # noise's millimetre or two.
    R = RotationMatrix.MakeZRotation(math.radians(-2.0)).matrix()[:2, :2]
    outline = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1], [1, 0],
                        [0, 1], [-1, 0], [0, -1]]) * HALF
    distance = footprint.outside(outline @ R.T + START[:2])
    assert np.all(np.abs(distance) < 0.003), distance
    assert footprint.centroid() == pytest.approx(START[:2], abs=0.001)
    # Its outside distances: the centre is inside by about a half-side.
    assert footprint.outside(START[np.newaxis, :2])[0] == pytest.approx(
        -HALF, abs=0.002)


def test_footprint_moves_and_turns():
    square = Footprint(np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0],
                                 [0.0, -1.0]]), np.full(4, 0.01))
    moved = square.moved(math.radians(45.0), (0.1, 0.0))
    corner = np.array([[0.1 + 0.01 * math.sqrt(2), 0.0]])
    assert moved.outside(corner)[0] == pytest.approx(0.0, abs=1e-12)
    assert moved.centroid() == pytest.approx([0.1, 0.0])


def test_fit_footprint_centres_a_square_in_a_turned_square_hole():
    square = Footprint(np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0],
                                 [0.0, -1.0]]), np.full(4, HALF))
    rim = _lid()[:, :2]
    rim = rim[np.linalg.norm(_lid()[:, 2:] - LID_TOP, axis=1) < 0.01]
    shift, turn, cost, intrusion = fit_footprint(
        square, rim - (HOLE + [0.02, 0.01]), max_shift=0.045, margin=0.005)
    assert shift == pytest.approx([-0.02, -0.01], abs=0.0008)
    assert abs((math.degrees(turn - HOLE_YAW) + 45.0) % 90.0 - 45.0) < 0.8
    assert intrusion == 0


def test_insertion_path_keeps_the_object_frames_offset():
    # A frame away from the followed centre turns about that centre.
    X_WO0 = RigidTransform([0.4, 0.0, 0.05])
    centre = np.array([0.41, 0.0, 0.03])
    path, times = insertion_path(X_WO0, centre, np.array([0.6, 0.1, 0.05]),
                                 math.pi / 2, 0.0, 0.1,
                                 FlowGroundingConfig())
    assert len(times) == len(path) and np.all(np.diff(times) > 0)
    X_end = path[-1]
    moved_centre = X_end.multiply(X_WO0.inverse().multiply(centre))
    assert moved_centre == pytest.approx([0.6, 0.1, 0.05])
    assert path[0].translation() == pytest.approx(X_WO0.translation())


@pytest.mark.parametrize("field, value", [
    ("insert_cell_m", 0.0), ("insert_min_sectors", 9),
    ("insert_max_shift_m", -0.01), ("insert_max_gap_m", -1.0)])
def test_bad_insertion_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(FlowGroundingConfig(), **{field: value})


def test_face_axes_are_the_blocks_face_normals():
    centre, axes = face_axes(top_band(_block_points(), 0.003))
    assert centre == pytest.approx(START[:2], abs=0.0015)
    normal = np.array([math.cos(math.radians(-2.0)),
                       math.sin(math.radians(-2.0))])
    angle = math.degrees(math.acos(np.max(np.abs(axes @ normal))))
    assert angle < 1.5


def test_a_grasp_turned_across_the_faces_approaches_down_and_closes_level():
    axes = np.array([[1.0, 0.0], [0.0, 1.0]])
    # Closing 33 degrees off the x face normal, tilted 20 degrees.
    R_WE = (RotationMatrix.MakeZRotation(math.radians(33.0))
            @ RotationMatrix.MakeXRotation(math.radians(160.0))).matrix()
    assert not closes_across_faces(R_WE, axes, 8.0)
    R = across_faces(R_WE, axes)
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) > 0
    assert R[:, 2] == pytest.approx([0.0, 0.0, -1.0])
    assert closes_across_faces(R, axes, 1e-6)
    # The nearer face normal, the same way round.
    assert abs(R[:, 1] @ R_WE[:, 1]) > 0.75


def test_the_grasp_for_a_refitted_insertion_closes_across_the_faces():
    from novaplan_drake.flow_grounding import select_grasp
    from novaplan_drake.backends.protocols import GraspCandidate

    points = _block_points()
    path = _carry(HOLE, LID_TOP - 0.04, tilt_deg=0.0)
    X_WO0 = path[0]
    # One candidate, from above but 33 degrees off the faces, 2 mm off
    # the centre along its closing axis.
    R_WE = (RotationMatrix.MakeZRotation(math.radians(33.0))
            @ RotationMatrix.MakeXRotation(math.pi))
    p_WE = START + [0.0, 0.0, 0.035] + R_WE.col(1) * 0.002

    class Proposer:
        def propose_grasps(self, object_points_F, scene_points_F=None, *,
                           X_FO=None, max_grasps=20):
            X_OG = X_WO0.inverse() @ RigidTransform(R_WE, p_WE)
            return [GraspCandidate(X_OG=X_OG, score=1.0, opening=0.06)]

    table = _grid(np.arange(0.3, 0.55, 0.005), np.arange(-0.3, -0.05, 0.005),
                  [0.0])
    faces = face_axes(top_band(points, 0.003))
    choice = select_grasp(points, table, path, Proposer(),
                          FlowGroundingConfig(), face_axes_W=faces)
    assert choice.success, choice.reason
    R = (X_WO0 @ choice.X_OE).rotation().matrix()
    assert closes_across_faces(R, faces[1], 1.0)
    p = (X_WO0 @ choice.X_OE).translation()
    assert abs(R[:2, 1] @ (p[:2] - START[:2])) < 0.0015


def test_the_smoothed_object_cloud_has_under_half_the_noise():
    from novaplan_drake.flow_grounding import smoothed_object_cloud
    from novaplan_drake.types import CameraIntrinsics, Observation

    # A camera 0.8 m above a flat top, looking straight down (optical z
    # along world -z); the object's mask a 40 x 40 pixel square.
    intrinsics = CameraIntrinsics(width=160, height=120, fx=300.0, fy=300.0,
                                  cx=80.0, cy=60.0)
    depth = np.full((120, 160), 0.8, np.float32)
    noisy = depth + np.random.default_rng(3).normal(
        0, 0.003, depth.shape).astype(np.float32)
    noisy[0, 0] = np.nan
    X_WC = RigidTransform(RotationMatrix.MakeXRotation(math.pi),
                          [0.5, 0.0, 0.8])
    observation = Observation(rgb=np.zeros((120, 160, 3), np.uint8),
                              depth=noisy, intrinsics=intrinsics, X_WC=X_WC)
    mask = np.zeros((120, 160), bool)
    mask[40:80, 60:100] = True
    points = smoothed_object_cloud(observation, mask)
    assert points.shape == (1600, 3)
    assert np.mean(points[:, 2]) == pytest.approx(0.0, abs=0.001)
    assert np.std(points[:, 2]) < 0.003 / 2.0
    # Only the mask's pixels, at their own places.
    assert np.all(np.abs(points[:, 0] - 0.5) < 0.8 * 21 / 300.0)


def _angle_to_nearest_deg(axis, directions_deg, symmetry_deg):
    """Degrees from `axis` (either way) to the nearest of `directions_deg`
    repeated every `symmetry_deg`."""
    a = math.degrees(math.atan2(axis[1], axis[0]))
    return min(abs(((a - d - symmetry_deg * k + 90.0) % 180.0) - 90.0)
               for d in directions_deg
               for k in range(int(round(180.0 / symmetry_deg))))


def _seen_top(sides, inradius, turn_deg, seed, spacing=0.0023,
              noise=0.0004, corner_cut=0.001):
    """A filled regular polygon's top as a camera sees it (a 2.3 mm pixel
    lattice at a random turn and offset, 0.4 mm noise, its corners
    rounded off by `corner_cut`); sides 0: a disc of that radius. Its
    flats' normals lie at turn_deg + k 360/sides."""
    rng = np.random.default_rng(seed)
    grid = np.arange(-0.03, 0.03, spacing)
    points = (np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2)
              + rng.uniform(0.0, spacing, 2))
    points = points @ RotationMatrix.MakeZRotation(
        rng.uniform(0.0, math.pi)).matrix()[:2, :2].T
    radius = np.linalg.norm(points, axis=1)
    if sides == 0:
        keep = radius <= inradius
    else:
        normals = np.radians(np.arange(sides) * 360.0 / sides + turn_deg)
        normals = np.stack([np.cos(normals), np.sin(normals)], axis=1)
        keep = (np.all(points @ normals.T <= inradius, axis=1)
                & (radius <= inradius / math.cos(math.pi / sides)
                   - corner_cut))
    points = points[keep] + rng.normal(0.0, noise, (int(keep.sum()), 2))
    return np.column_stack([points + [0.5, 0.1],
                            np.full(len(points), 0.07)])


def test_a_hexagon_is_closed_across_its_flats():
    # A regular hexagon's outline, 37 mm across the flats, one pair of
    # flats facing along x: the normals of all three pairs.
    flats = 0.0185
    angles = np.radians(np.arange(6) * 60.0 + 30.0)
    corners = np.stack([np.cos(angles), np.sin(angles)], axis=1) * (
        flats / math.cos(math.radians(30.0)))
    edge = np.concatenate([np.linspace(corners[k], corners[(k + 1) % 6], 40)
                           for k in range(6)])
    points = np.column_stack([edge + [0.5, 0.1], np.full(len(edge), 0.07)])
    centre, axes = face_axes(points)
    assert centre == pytest.approx([0.5, 0.1], abs=0.0005)
    assert axes.shape == (3, 2)
    for axis in axes:
        assert _angle_to_nearest_deg(axis, [0.0], 60.0) < 0.5
    assert max(abs(axes @ [1.0, 0.0])) == pytest.approx(1.0, abs=1e-3)


def test_a_seen_hexagon_is_not_closed_across_its_corners():
    # Seen from the camera, the corners rounded off by the pixels: the
    # smallest rectangle around this top is 36.3 by 38.1 mm, within 5%,
    # and its two axes include one 27 degrees off every flat's normal
    # (across the corners). The hexagon's flats are read from its widths.
    points = _seen_top(6, 0.0185, 13.0, seed=2)
    xy = np.float32(points[:, :2])
    (_, _), (w, h), angle = cv2.minAreaRect(xy)
    rectangle_axes = [[math.cos(math.radians(angle)),
                       math.sin(math.radians(angle))],
                      [-math.sin(math.radians(angle)),
                       math.cos(math.radians(angle))]]
    assert max(w, h) <= 1.05 * min(w, h)
    assert max(_angle_to_nearest_deg(a, [13.0], 60.0)
               for a in rectangle_axes) > 20.0
    _, axes = face_axes(points)
    assert axes.shape == (3, 2)
    for axis in axes:
        assert _angle_to_nearest_deg(axis, [13.0], 60.0) < 3.0


@pytest.mark.parametrize("sides, inradius", [(4, 0.018), (4, 0.0127),
                                             (0, 0.0198)])
def test_square_and_round_tops_are_not_read_as_hexagons(sides, inradius):
    for seed in range(6):
        for turn in (0.0, 13.0, 31.0, 44.0):
            for noise in (0.0004, 0.001):
                points = _seen_top(sides, inradius, turn, seed, noise=noise)
                assert hexagon_flat_normals(points) is None, (seed, turn)
                # The smallest rectangle's axes, as before.
                assert face_axes(points)[1].shape[0] <= 2
