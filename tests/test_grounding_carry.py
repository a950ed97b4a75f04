"""The grasp choice looks at the whole carry: of the grasps that work, the
one whose closed fingers miss what the object is brought beside wins.

A 5 cm cube is carried 20 cm along world y and set down beside a wall (a
rack's post, a bin's side); the fingers of a grasp closing along world x
would sweep through the wall at the goal, those of one closing along y
would not. Known answers, no renderer.

And the end of a carry: an object that vanishes from view at the end of
the video (into a box, a peg into its board) is held at its last
registered pose, where one that stays in view is not.
"""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.backends.protocols import GraspCandidate
from novaplan_drake.flow_grounding import (
    FlowGroundingConfig, carry_obstacles, check_carry_collisions,
    select_grasp)

HALF = 0.025
START = np.array([0.5, 0.0, HALF])
GOAL = np.array([0.5, 0.2, HALF])
# TCP frames E (z: approach, down; y: the fingers' closing direction).
CLOSE_ALONG_Y = RotationMatrix(np.column_stack(
    [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]))
CLOSE_ALONG_X = RotationMatrix.MakeZRotation(np.pi / 2) @ CLOSE_ALONG_Y


def _grid(x, y, z):
    return np.array(np.meshgrid(x, y, z, indexing="ij")).reshape(3, -1).T


def _cube_points(centre):
    face = np.linspace(-HALF, HALF, 11)
    points = np.vstack([_grid(face, face, [HALF]),
                        _grid([-HALF, HALF], face, face),
                        _grid(face, [-HALF, HALF], face)])
    return points + centre


def _table():
    return _grid(np.arange(0.35, 0.651, 0.005),
                 np.arange(-0.1, 0.301, 0.005), [0.0])


def _wall_beside_goal_in_x():
    # 2 cm beyond the cube's +x face at the goal, 6 cm long in y.
    return _grid([GOAL[0] + 0.045], np.arange(0.17, 0.231, 0.005),
                 np.arange(0.01, 0.15, 0.005))


def _wall_beside_goal_in_y():
    return _grid(np.arange(0.47, 0.531, 0.005), [GOAL[1] + 0.045],
                 np.arange(0.01, 0.15, 0.005))


def _path():
    # Lift, carry level, set down.
    poses = [RigidTransform(START)]
    for s in np.linspace(0, 1, 6)[1:]:
        poses.append(RigidTransform(START + [0, 0, 0.06 * s]))
    for s in np.linspace(0, 1, 12)[1:]:
        poses.append(RigidTransform(START + [0, 0.2 * s, 0.06]))
    for s in np.linspace(0, 1, 6)[1:]:
        poses.append(RigidTransform(GOAL + [0, 0, 0.06 * (1 - s)]))
    return poses


def _candidate(R, score):
    # The TCP 1 cm above the cube's centre (O: the centre, world-aligned).
    return GraspCandidate(X_OG=RigidTransform(R, [0.0, 0.0, 0.01]),
                          score=score, opening=2 * HALF,
                          metadata={"pregrasp_opening": 2 * HALF + 0.02})


class Proposer:
    def __init__(self, candidates):
        self.candidates = candidates

    def propose_grasps(self, object_points_F, scene_points_F=None, *,
                       X_FO=None, max_grasps=10):
        return list(self.candidates)


CONFIG = FlowGroundingConfig()
PROPOSER = Proposer([_candidate(CLOSE_ALONG_X, 0.9),
                     _candidate(CLOSE_ALONG_Y, 0.5)])


def test_the_grasp_that_misses_the_wall_at_the_goal_wins():
    scene = np.vstack([_table(), _wall_beside_goal_in_x()])
    choice = select_grasp(_cube_points(START), scene, _path(), PROPOSER,
                          CONFIG)
    assert choice.success, choice.reason
    assert choice.reason == ""
    closing_W = choice.X_OE.rotation().matrix()[:, 1]
    assert abs(closing_W[1]) == pytest.approx(1.0)  # closes along y
    # The better-scored grasp was passed over for its sweep.
    assert any("sweeps through" in r for r in choice.rejections)


def test_the_sweep_applies_to_hanging_and_inserting_by_default():
    # Placing on something keeps the proposer's order (the sweep was
    # measured to hurt stacking); hanging and inserting prefer the clean
    # sweep.
    assert FlowGroundingConfig().carry_sweep_verbs == ("hang", "insert")
    scene = np.vstack([_table(), _wall_beside_goal_in_x()])
    choice = select_grasp(_cube_points(START), scene, _path(), PROPOSER,
                          CONFIG, carry_sweep=False)
    assert choice.success and choice.score == pytest.approx(0.9)
    assert not any("sweeps" in r for r in choice.rejections)


def test_without_the_wall_the_best_grasp_is_kept():
    choice = select_grasp(_cube_points(START), _table(), _path(), PROPOSER,
                          CONFIG)
    assert choice.success and choice.reason == ""
    closing_W = choice.X_OE.rotation().matrix()[:, 1]
    assert abs(closing_W[0]) == pytest.approx(1.0)
    assert choice.score == pytest.approx(0.9)


def test_when_every_grasp_sweeps_the_best_is_kept_and_says_so():
    scene = np.vstack([_table(), _wall_beside_goal_in_x(),
                       _wall_beside_goal_in_y()])
    choice = select_grasp(_cube_points(START), scene, _path(), PROPOSER,
                          CONFIG)
    assert choice.success
    assert choice.score == pytest.approx(0.9)
    assert "carry" in choice.reason and "sweeps through" in choice.reason


def test_what_the_object_is_set_on_is_not_an_obstacle():
    # A block under the goal (the object is stacked on it) and the table:
    # neither is in the carry's obstacles; the wall beside the goal is.
    below = _cube_points(GOAL - [0, 0, 2 * HALF + 0.001])
    wall = _wall_beside_goal_in_x()
    obstacles = np.vstack([_table(), below, wall])
    kept = carry_obstacles(_cube_points(START), obstacles,
                           RigidTransform(START), RigidTransform(GOAL),
                           CONFIG)
    assert not np.any(kept[:, 2] < 0.005)
    # Set down 2 cm off the block below (a placement's offset): the
    # block's edge outside the footprint is still below, not beside.
    offset_goal = RigidTransform(GOAL + [0.02, 0.0, 0.0])
    assert len(carry_obstacles(_cube_points(START), below,
                               RigidTransform(START), offset_goal,
                               CONFIG)) == 0
    assert len(kept) >= len(wall)
    assert {tuple(p) for p in wall} <= {tuple(p) for p in kept}
    # And a grasp's closed fingers beside the stacked block don't count it.
    tree_points = carry_obstacles(_cube_points(START),
                                  np.vstack([_table(), below]),
                                  RigidTransform(START),
                                  RigidTransform(GOAL), CONFIG)
    from scipy.spatial import cKDTree
    why = check_carry_collisions(
        _candidate(CLOSE_ALONG_X, 1.0).X_OG, _path(), 2 * HALF,
        cKDTree(tree_points), tree_points, CONFIG)
    assert why == ""


# ---------------------------------------------------------------------------
# An object that vanishes at the end (into a box, a board's hole): held.

from novaplan_drake.flow_grounding import _hold_vanished_tail  # noqa: E402


def _tail_case(last_valid, tail_area, T=20, final_speed=0.001):
    # Moving 1 cm a frame, slowing to final_speed over the last three
    # registered frames.
    motions = np.tile(np.eye(4), (T, 1, 1))
    x = 0.0
    for k in range(T):
        motions[k, :3, 3] = [x, 0.0, 0.0]
        x += final_speed if k >= last_valid - 2 else 0.01
    valid = np.arange(T) <= last_valid
    masks = np.zeros((T, 20, 20), dtype=bool)
    masks[:, 5:15, 5:15] = True  # 100 px
    masks[last_valid + 1:] = False
    masks[last_valid + 1:, 5:5 + tail_area // 10, 5:15] = True
    methods = ["reanchored"] * T
    return motions, valid, masks, methods


def test_a_vanished_tail_is_held_at_the_last_registered_pose():
    motions, valid, masks, methods = _tail_case(13, 20)
    last = motions[13].copy()
    _hold_vanished_tail(motions, valid, methods, CONFIG, masks)
    assert valid.all()
    assert methods[14:] == ["held"] * 6 and methods[13] == "reanchored"
    for k in range(14, 20):
        np.testing.assert_array_equal(motions[k], last)


@pytest.mark.parametrize("last_valid, tail_area, why", [
    (13, 60, "still in view: its fit failed, it did not vanish"),
    (6, 0, "vanished early: too little of the video registered"),
])
def test_a_tail_that_did_not_vanish_late_stays_invalid(last_valid, tail_area,
                                                       why):
    motions, valid, masks, methods = _tail_case(last_valid, tail_area)
    before = motions.copy()
    _hold_vanished_tail(motions, valid, methods, CONFIG, masks)
    assert not valid[last_valid + 1:].any(), why
    np.testing.assert_array_equal(motions, before)


def test_an_object_hidden_while_it_moves_is_not_held():
    # A hand covers it mid-carry: holding it there would set it down short.
    motions, valid, masks, methods = _tail_case(13, 0, final_speed=0.01)
    before = motions.copy()
    _hold_vanished_tail(motions, valid, methods, CONFIG, masks)
    assert not valid[14:].any()
    np.testing.assert_array_equal(motions, before)


def test_the_tail_hold_can_be_turned_off():
    import dataclasses
    motions, valid, masks, methods = _tail_case(13, 0)
    _hold_vanished_tail(motions, valid, methods, dataclasses.replace(
        CONFIG, reanchor_tail_min_valid_fraction=0.0), masks)
    assert not valid[14:].any()


# ---------------------------------------------------------------------------
# A frame that cannot be registered but shows the object unchanged keeps
# the last registered motion ("static"); one that shows it moved does not.

from novaplan_drake.flow_grounding import (  # noqa: E402
    _unchanged_in_view, reanchor_object_motions)
from novaplan_drake.grounding.depth import lift_pixels  # noqa: E402
from novaplan_drake.types import CameraIntrinsics  # noqa: E402

STATIC_INTRINSICS = CameraIntrinsics(80, 60, 100.0, 100.0, 39.5, 29.5)


def _static_case(T=8, depth_step_from=None, depth_step=0.0):
    masks = np.zeros((T, 60, 80), dtype=bool)
    masks[:, 20:40, 30:50] = True
    depth = np.full((T, 60, 80), np.nan, dtype=np.float32)
    depth[:, 20:40, 30:50] = 0.7
    if depth_step_from is not None:
        depth[depth_step_from:, 20:40, 30:50] += depth_step
    generator = np.random.default_rng(3)
    texture = generator.uniform(0, 255, (60, 80)).astype(np.uint8)
    # Every later frame is flat grey: Lucas-Kanade has no gradient to
    # follow, so nothing can be registered against frame 0's appearance
    # (as where a small object's texture is lost in a video's grain).
    grays = [texture] + [np.full((60, 80), 128, np.uint8)
                         for _ in range(T - 1)]
    rows, columns = np.mgrid[22:38:3, 32:48:3]
    pixels = np.stack([columns.ravel(), rows.ravel()], 1).astype(float)
    p_C0 = lift_pixels(pixels, np.full(len(pixels), 0.7), STATIC_INTRINSICS)
    motions = np.tile(np.eye(4), (T, 1, 1))
    return grays, depth, masks, p_C0, motions


def test_unchanged_in_view_compares_mask_and_depth():
    _, depth, masks, _, _ = _static_case(depth_step_from=2,
                                         depth_step=0.005)
    assert _unchanged_in_view(depth, masks, 0, 1, CONFIG)
    assert not _unchanged_in_view(depth, masks, 0, 2, CONFIG), (
        "5 mm nearer is a motion")
    shifted = masks.copy()
    shifted[1] = np.roll(masks[1], 3, axis=1)  # IoU 0.74
    assert not _unchanged_in_view(depth, shifted, 0, 1, CONFIG)
    import dataclasses
    assert not _unchanged_in_view(depth, masks, 0, 1, dataclasses.replace(
        CONFIG, reanchor_static_min_iou=0.0))


def test_unregistered_frames_showing_the_object_unchanged_are_static():
    grays, depth, masks, p_C0, motions = _static_case()
    result = reanchor_object_motions(
        grays, depth, masks, STATIC_INTRINSICS, p_C0, motions,
        np.ones(len(grays), bool), CONFIG)
    assert result.methods[1:] == ("static",) * (len(grays) - 1)
    assert result.valid.all()
    np.testing.assert_array_equal(result.motions, motions)


def test_unregistered_frames_showing_it_moved_stay_invalid():
    grays, depth, masks, p_C0, motions = _static_case(depth_step_from=4,
                                                      depth_step=0.01)
    result = reanchor_object_motions(
        grays, depth, masks, STATIC_INTRINSICS, p_C0, motions,
        np.ones(len(grays), bool), CONFIG)
    assert result.methods[1:4] == ("static",) * 3
    assert set(result.methods[4:]) == {"unconfirmed"}
    assert not result.valid[4:].any()


# ---------------------------------------------------------------------------
# An object seen from its top alone (a block low in an open drawer) is
# extruded down before grasps are proposed on it.

from novaplan_drake.flow_grounding import complete_top_only_cloud  # noqa
from novaplan_drake.backends.embedded.grasp_proposer import (  # noqa: E402
    AntipodalGraspProposer)


def _top_patch(z=0.068, yaw_deg=10.0):
    R = RotationMatrix.MakeZRotation(np.radians(yaw_deg)).matrix()
    u, v = np.meshgrid(np.arange(-0.024, 0.0241, 0.003),
                       np.arange(-0.024, 0.0241, 0.003))
    patch = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1) @ R.T
    noise = np.random.default_rng(0).normal(0.0, 0.001, patch.shape)
    return patch + [0.56, -0.08, z] + noise * [0, 0, 1]


def test_a_top_only_patch_is_extruded_down_and_can_be_grasped():
    patch = _top_patch()
    completed, what = complete_top_only_cloud(patch, np.zeros((0, 3)),
                                              CONFIG)
    assert "seen from the top only" in what and "extruded 30 mm" in what
    assert completed.shape[0] > patch.shape[0]
    assert completed[:, 2].min() == pytest.approx(patch[:, 2].min() - 0.030,
                                                  abs=0.004)
    candidates = AntipodalGraspProposer().propose_grasps(completed)
    assert candidates
    # The best closes across the block's sides (horizontally), 5 cm wide.
    best = candidates[0]
    assert abs(best.X_OG.rotation().matrix()[2, 1]) < 0.2
    assert best.opening == pytest.approx(0.048, abs=0.006)


def test_the_extrusion_stops_at_the_support():
    patch = _top_patch(z=0.030)
    floor = np.stack(np.meshgrid(np.arange(0.40, 0.72, 0.01),
                                 np.arange(-0.24, 0.08, 0.01)), -1).reshape(
        -1, 2)
    floor = np.column_stack([floor, np.full(len(floor), 0.012)])
    completed, what = complete_top_only_cloud(patch, floor, CONFIG)
    # Down to 2 mm above the floor (the patch's lowest point is 28 mm up).
    assert "extruded 14 mm" in what
    assert completed[:, 2].min() >= 0.012


def test_an_object_seen_from_the_side_is_left_as_it_is():
    patch = _top_patch()
    front = np.stack(np.meshgrid(np.arange(-0.024, 0.025, 0.003),
                                 np.arange(0.0, 0.05, 0.003)), -1).reshape(
        -1, 2)
    front = np.column_stack([np.full(len(front), 0.585), front[:, 0] - 0.08,
                             0.018 + front[:, 1]])
    cloud = np.vstack([patch, front])
    completed, what = complete_top_only_cloud(cloud, np.zeros((0, 3)),
                                              CONFIG)
    assert what == "" and completed.shape == cloud.shape
    import dataclasses
    off, what = complete_top_only_cloud(patch, np.zeros((0, 3)),
                                        dataclasses.replace(
                                            CONFIG, top_only_extrusion_m=0))
    assert what == "" and off.shape == patch.shape


def test_a_peg_inserted_into_a_board_is_held_near_its_top():
    """A 7 cm peg goes 3 cm deep into a hole of a board beside it: a grasp
    at its middle would drive the fingertips (21 mm ahead of the TCP) into
    the board's top; the lower-scored grasp 2 cm from its top misses it."""
    radius, height, depth = 0.02, 0.07, 0.03
    start = np.array([0.45, 0.0, 0.0])  # the peg's bottom centre
    hole = np.array([0.6, 0.0, 0.035 - depth])
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    side = np.array([[radius * np.cos(a), radius * np.sin(a), z]
                     for a in angles for z in np.arange(0, height, 0.005)])
    top = _grid(np.linspace(-0.014, 0.014, 5), np.linspace(-0.014, 0.014, 5),
                [height])
    peg = np.vstack([side, top]) + start
    board = _grid(np.arange(0.52, 0.68, 0.005), np.arange(-0.08, 0.081,
                                                          0.005), [0.035])
    board = board[np.linalg.norm(board[:, :2] - hole[:2], axis=1)
                  > radius + 0.001]
    scene = np.vstack([_table(), board])
    lift = [start + [0, 0, 0.1 * s] for s in np.linspace(0, 1, 6)]
    carry = [start + [0.15 * s, 0, 0.1] for s in np.linspace(0, 1, 11)[1:]]
    down = [hole + [0, 0, (0.1 - hole[2]) * (1 - s)]
            for s in np.linspace(0, 1, 11)[1:]]
    path = [RigidTransform(p) for p in lift + carry + down]

    def candidate(tcp_height, score):
        return GraspCandidate(X_OG=RigidTransform(CLOSE_ALONG_Y,
                                                  [0.0, 0.0, tcp_height]),
                              score=score, opening=2 * radius,
                              metadata={"pregrasp_opening": 2 * radius
                                        + 0.02})
    proposer = Proposer([candidate(0.035, 0.9), candidate(0.055, 0.5)])
    choice = select_grasp(peg, scene, path, proposer, CONFIG)
    assert choice.success and choice.reason == "", choice.reason
    assert choice.X_OE.translation()[2] == pytest.approx(0.055)
    assert any("sweeps through" in r for r in choice.rejections)
    # Without the sweep (a plain placement) the middle grasp is kept.
    plain = select_grasp(peg, scene, path, proposer, CONFIG,
                         carry_sweep=False)
    assert plain.X_OE.translation()[2] == pytest.approx(0.035)


# ---------------------------------------------------------------------------
# The set-down: a path that ends with the object inside what it is set on.

def _cube_top(centre, half=HALF):
    """A cube's top face as a camera above sees it."""
    face = np.linspace(-half, half, 21)
    return _grid(centre[0] + face, centre[1] + face, [centre[2] + half])


def _slab(x_range, y_range, height, step=0.004):
    """The top of a solid (a cabinet, a block below) at `height`."""
    return _grid(np.arange(*x_range, step), np.arange(*y_range, step),
                 [height])


def _carry(start, goal, samples=21):
    """A lift-carry-lower path of the object frame from start to goal."""
    poses = []
    for s in np.linspace(0.0, 1.0, samples):
        p = (1 - s) * start + s * goal + [0.0, 0.0, 0.08 * np.sin(np.pi * s)]
        poses.append(RigidTransform(p))
    return poses


TOP_HEIGHT = 0.10  # the cabinet's top


def _set_down(goal_centre_z, obstacles, config=None, start=START):
    from novaplan_drake.flow_grounding import set_down_correction
    goal = np.array([0.4, 0.0, goal_centre_z])
    path = _carry(start, goal)
    return path, *set_down_correction(_cube_top(start), obstacles, path,
                                      start[2] - HALF,
                                      config or FlowGroundingConfig())


def test_a_path_ending_inside_the_surface_is_raised_onto_it():
    """The block's path ends 4 cm into the cabinet top: it is raised to end
    with its bottom just above the top, the start left where it is."""
    cabinet = _slab((0.29, 0.51), (-0.18, 0.18), TOP_HEIGHT)
    path, raised, summary = _set_down(TOP_HEIGHT + HALF - 0.04, cabinet)
    assert summary["covered_cells"] >= 0.5 * summary["cells"] > 0
    assert summary["raised_m"] == pytest.approx(0.044, abs=1e-6)
    bottom_end = raised[-1].translation()[2] - HALF
    assert bottom_end == pytest.approx(TOP_HEIGHT + 0.004, abs=1e-6)
    np.testing.assert_allclose(raised[0].translation(), path[0].translation())
    # The raise grows along the carry: half way, about half of it.
    middle = len(path) // 2
    lift = raised[middle].translation()[2] - path[middle].translation()[2]
    assert 0.3 * 0.044 < lift < 0.7 * 0.044


@pytest.mark.parametrize("into", [0.0, 0.004])
def test_a_path_ending_on_the_surface_or_within_tolerance_is_kept(into):
    cabinet = _slab((0.29, 0.51), (-0.18, 0.18), TOP_HEIGHT)
    path, raised, summary = _set_down(TOP_HEIGHT + HALF - into, cabinet)
    assert summary["raised_m"] == 0.0
    assert raised is path


def test_a_peg_over_its_hole_is_not_raised():
    """The board's top around the hole lies in the footprint's boundary
    cells only; the interior is the hole (nothing seen above the peg's
    bottom): the insertion is kept."""
    board_top = 0.03
    x, y = np.meshgrid(np.arange(0.30, 0.50, 0.002),
                       np.arange(-0.10, 0.10, 0.002), indexing="ij")
    x, y = x.ravel(), y.ravel()
    outside_hole = np.hypot(x - 0.4, y) > HALF + 0.001
    board = np.column_stack([x[outside_hole], y[outside_hole],
                             np.full(np.count_nonzero(outside_hole),
                                     board_top)])
    # The peg's final bottom 2 cm under the board's top: in its hole.
    path, raised, summary = _set_down(board_top - 0.02 + HALF, board)
    assert summary["raised_m"] == 0.0
    assert raised is path


def test_a_bar_through_the_footprint_is_not_a_surface():
    """A rack's arm through the handle crosses a few cells: kept."""
    bar = _grid(np.arange(0.3, 0.5, 0.002), np.arange(-0.004, 0.005, 0.002),
                [0.11])
    path, raised, summary = _set_down(0.10, bar)
    assert 0 < summary["covered_cells"] < 0.5 * summary["cells"]
    assert raised is path


def test_the_set_down_correction_can_be_turned_off():
    cabinet = _slab((0.29, 0.51), (-0.18, 0.18), TOP_HEIGHT)
    config = FlowGroundingConfig(set_down_tolerance_m=-1.0)
    path, raised, summary = _set_down(TOP_HEIGHT + HALF - 0.04, cabinet,
                                      config)
    assert raised is path and summary["raised_m"] == 0.0


def test_a_turning_path_is_left_alone():
    """A pour turns the object: its bottom is no longer where it was."""
    from novaplan_drake.flow_grounding import set_down_correction
    cabinet = _slab((0.29, 0.51), (-0.18, 0.18), TOP_HEIGHT)
    path = _carry(START, np.array([0.4, 0.0, TOP_HEIGHT]))
    path[-1] = RigidTransform(RotationMatrix.MakeXRotation(0.8),
                              path[-1].translation())
    raised, summary = set_down_correction(
        _cube_top(START), cabinet, path, 0.0, FlowGroundingConfig())
    assert raised is path and "turns" in summary["skipped"]
