"""Known-answer tests for novaplan_drake.grounding.hand."""

import dataclasses as dc

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from novaplan_drake.grounding import GroundingError
from novaplan_drake.grounding.depth import lift_pixels, project_points
from novaplan_drake.grounding.hand import (
    calibrate_hand_scale, canonical_finger, check_hand_in_view,
    contact_interval_from_masks, critical_frames,
    fingertip_contact_candidates, hand_flow_poses,
    hand_out_of_view_fractions, hand_pixel_speeds, hand_rest_after,
    keep_fingertip_on_surface, palm_rotations, select_contact_fingertip)
from novaplan_drake.grounding.rigid import rotation_angle
from novaplan_drake.types import (
    CameraIntrinsics, HandTrack, fingertip_index)

INTRINSICS = CameraIntrinsics(width=160, height=120, fx=150.0, fy=150.0,
                              cx=80.0, cy=60.0)
INDEX_TIP = fingertip_index("index")

# The hand at frame 0: (u, v, z) per keypoint, wrist then thumb to little,
# each MCP, PIP, DIP, tip. The index tip rests on the object's left edge.
HAND_PIXELS_AND_DEPTHS = np.array([
    [12, 78, 0.80],
    [18, 72, 0.82], [24, 70, 0.83], [29, 68, 0.84], [33, 66, 0.85],
    [24, 62, 0.84], [33, 59, 0.86], [42, 57, 0.88], [51, 55, 0.90],
    [22, 57, 0.84], [28, 53, 0.85], [31, 50, 0.86], [32, 47, 0.87],
    [20, 53, 0.84], [25, 49, 0.85], [28, 46, 0.86], [31, 43, 0.87],
    [18, 49, 0.83], [21, 46, 0.84], [23, 43, 0.85], [25, 40, 0.86]])
OBJECT_DEPTH, BACKGROUND_DEPTH = 0.90, 1.20
SHIFT_PX, TURN_DEG = 3, 1.0


@dc.dataclass
class Scene:
    hand_track: HandTrack
    masks: np.ndarray
    depths: np.ndarray
    keypoints_true: np.ndarray  # T x 21 x 3 metres


def _make_scene(num_frames=12, scale=2.0) -> Scene:
    """A hand pushing a box rightwards 3 px/frame, turning 1 deg/frame.

    The hand track is the true hand divided by `scale` (a relative-scale
    estimate; its pixels are unchanged by the scaling).
    """
    keypoints_0 = lift_pixels(HAND_PIXELS_AND_DEPTHS[:, :2],
                              HAND_PIXELS_AND_DEPTHS[:, 2], INTRINSICS)
    tip_0 = keypoints_0[INDEX_TIP]
    keypoints = np.empty((num_frames, 21, 3))
    masks = np.zeros((num_frames, 120, 160), dtype=bool)
    depths = np.full((num_frames, 120, 160), BACKGROUND_DEPTH)
    for frame in range(num_frames):
        shift = SHIFT_PX * frame
        R = Rotation.from_rotvec(
            [0.0, 0.0, np.deg2rad(TURN_DEG * frame)]).as_matrix()
        tip_t = lift_pixels([[51 + shift, 55]], [OBJECT_DEPTH], INTRINSICS)[0]
        keypoints[frame] = (keypoints_0 - tip_0) @ R.T + tip_t
        masks[frame, 40:70, 50 + shift:80 + shift] = True
    depths[masks] = OBJECT_DEPTH
    pixels = np.stack([project_points(k, INTRINSICS) for k in keypoints])
    track = HandTrack(keypoints_C=keypoints / scale, keypoints_px=pixels,
                      valid=np.ones(num_frames, dtype=bool))
    return Scene(track, masks, depths, keypoints)


def test_palm_frame_is_a_rotation_that_moves_with_the_hand():
    """The palm frame is orthonormal, right-handed and turns with the hand."""
    scene = _make_scene()
    R_CP = palm_rotations(scene.keypoints_true)
    np.testing.assert_allclose(R_CP @ np.swapaxes(R_CP, 1, 2),
                               np.tile(np.eye(3), (12, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R_CP), 1.0, atol=1e-12)
    turns = np.rad2deg(rotation_angle(R_CP @ R_CP[0].T))
    np.testing.assert_allclose(turns, TURN_DEG * np.arange(12), atol=1e-9)
    # Scale does not change the palm frame.
    np.testing.assert_allclose(
        palm_rotations(scene.hand_track.keypoints_C), R_CP, atol=1e-12)
    collinear = np.zeros((1, 21, 3))
    collinear[0, :, 0] = np.arange(21)
    assert np.all(np.isnan(palm_rotations(collinear)))


def test_contact_onset_on_synthetic_masks():
    """Onset is the first frame whose new-support ratio reaches 0.9."""
    scene = _make_scene()
    interval = contact_interval_from_masks(scene.masks)
    # A 30 px wide box moving 3 px/frame: ratio 3t/30 reaches 0.9 at t = 9.
    assert interval.found
    assert (interval.onset_frame, interval.end_frame) == (9, 11)
    np.testing.assert_allclose(interval.new_support_ratios[:4],
                               [0.0, 0.1, 0.2, 0.3])
    early = contact_interval_from_masks(scene.masks, epsilon=0.25)
    assert early.onset_frame == 3
    # A mask shrinking under occlusion is not motion.
    shrinking = np.repeat(scene.masks[:1], 5, axis=0).copy()
    for frame in range(5):
        shrinking[frame, 40:40 + 5 * frame] = False
    never = contact_interval_from_masks(shrinking)
    assert not never.found and never.onset_frame == -1
    assert "never reached epsilon 0.90" in never.reason
    with pytest.raises(GroundingError, match=r"object_masks\[0\] is empty"):
        contact_interval_from_masks(np.zeros((3, 4, 4), dtype=bool))
    with pytest.raises(GroundingError, match="object_masks must be"):
        contact_interval_from_masks(np.zeros((4, 4), dtype=bool))


def test_contact_fingertip_is_the_one_nearest_the_object():
    """The fingertip on the mask is chosen; scale = depth / relative z."""
    scene = _make_scene()
    track = scene.hand_track
    candidates = fingertip_contact_candidates(
        track.keypoints_C[0], track.keypoints_px[0], scene.masks[0],
        scene.depths[0], INTRINSICS)
    assert [c.finger for c in candidates.contacts] == ["index"]
    assert "17.0 px from the object mask" in candidates.rejections["thumb"]
    contact = select_contact_fingertip(candidates)
    assert contact.finger == "index" and contact.pixel_distance < 1e-9
    assert contact.scale == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(contact.p_C_surface,
                               scene.keypoints_true[0, INDEX_TIP], atol=1e-12)
    # Move the thumb tip to 5 px from the mask: it becomes a candidate, the
    # nearest rule keeps the index, NovaPlan's largest-scale rule the thumb.
    pixels = track.keypoints_px[0].copy()
    pixels[fingertip_index("thumb")] = [45.0, 66.0]
    both = fingertip_contact_candidates(
        track.keypoints_C[0], pixels, scene.masks[0], scene.depths[0],
        INTRINSICS)
    assert {c.finger for c in both.contacts} == {"index", "thumb"}
    assert select_contact_fingertip(both).finger == "index"
    assert select_contact_fingertip(
        both, selection_rule="largest_scale").finger == "thumb"
    assert select_contact_fingertip(
        both, requested_finger="thumb").finger == "thumb"
    assert select_contact_fingertip(both, requested_finger="ring") is None


def test_scale_bounds_reject_out_of_range_scales():
    """A hand at 1/6 scale is rejected (bound 5.0); at 1/4.9 accepted."""
    too_small = _make_scene(scale=6.0)
    result = hand_flow_poses(too_small.hand_track, too_small.masks,
                             too_small.depths, INTRINSICS, interval=(1, 10))
    assert not result.valid
    assert "no valid contact fingertip/scale at onset frame 1" in \
        result.rejection_reason
    assert "index: scale 6.000 outside [0.2, 5]" in result.rejection_reason
    inside = _make_scene(scale=4.9)
    accepted = hand_flow_poses(inside.hand_track, inside.masks,
                               inside.depths, INTRINSICS, interval=(1, 10))
    assert accepted.valid
    assert accepted.calibration.scale == pytest.approx(4.9)
    widened = hand_flow_poses(too_small.hand_track, too_small.masks,
                              too_small.depths, INTRINSICS, interval=(1, 10),
                              scale_bounds=(0.2, 8.0))
    assert widened.valid


def test_hand_flow_recovers_the_metric_fingertip_path_and_palm_rotation():
    """Hand flow poses match the true fingertip and palm motion."""
    scene = _make_scene()
    result = hand_flow_poses(scene.hand_track, scene.masks, scene.depths,
                             INTRINSICS, interval=(1, 10))
    assert result.valid, result.rejection_reason
    assert result.contact_finger == "index"
    np.testing.assert_array_equal(result.frame_indices, np.arange(1, 11))
    np.testing.assert_allclose(result.X_CH[:, :3, 3],
                               scene.keypoints_true[1:11, INDEX_TIP],
                               atol=1e-9)
    np.testing.assert_allclose(result.motions[0], np.eye(4), atol=1e-12)
    turns = np.rad2deg(rotation_angle(result.motions[:, :3, :3]))
    np.testing.assert_allclose(turns, TURN_DEG * np.arange(10), atol=1e-9)
    # The relative motion moves the onset fingertip onto later ones.
    tip_1 = np.append(scene.keypoints_true[1, INDEX_TIP], 1.0)
    np.testing.assert_allclose((result.motions @ tip_1)[:, :3],
                               scene.keypoints_true[1:11, INDEX_TIP],
                               atol=1e-9)
    assert result.quality["contact_finger"] == "index"
    # With the mask-derived interval the onset is frame 9.
    from_masks = hand_flow_poses(scene.hand_track, scene.masks, scene.depths,
                                 INTRINSICS)
    assert from_masks.valid
    np.testing.assert_array_equal(from_masks.frame_indices, [9, 10, 11])


def test_release_anchor_corrects_depth_drift():
    """A 5% relative-depth drift late in the track is ramped out by release."""
    scene = _make_scene()
    drifting = scene.hand_track.keypoints_C.copy()
    drifting[6:] *= 1.05
    track = dc.replace(scene.hand_track, keypoints_C=drifting)
    calibration = calibrate_hand_scale(track, scene.masks, scene.depths,
                                       INTRINSICS, 1, 10)
    assert calibration.valid, calibration.reason
    assert calibration.release_frame == 10
    tips = calibration.calibrated_fingertips(track)
    truth = scene.keypoints_true[:, INDEX_TIP]
    np.testing.assert_allclose(tips[1], truth[1], atol=1e-9)
    np.testing.assert_allclose(tips[10], truth[10], atol=1e-9)
    np.testing.assert_allclose(calibration.drift, -0.05 * truth[10],
                               atol=1e-9)
    # Before the correction frame the onset anchor alone holds.
    assert 6 <= calibration.correction_frame < 10
    before = calibration.correction_frame
    np.testing.assert_allclose(calibration.offsets[:before + 1],
                               calibration.offsets[:1].repeat(before + 1, 0),
                               atol=1e-12)
    step = np.linalg.norm(np.diff(calibration.offsets[before:11], axis=0),
                          axis=1)
    np.testing.assert_allclose(step, step[0], rtol=1e-9)


def test_out_of_view_rule_29_vs_31_percent():
    """More than 30% out of view in a critical frame rejects; 29% does not."""
    assert not check_hand_in_view([0.31], [0]).accepted
    assert check_hand_in_view([0.29], [0]).accepted
    assert check_hand_in_view([0.30], [0]).accepted
    rejected = check_hand_in_view([0.0, 0.31, 1.0], [0, 1],
                                  [True, True, True])
    assert rejected.worst_frame == 1 and "31% of the hand" in rejected.reason
    skipped = check_hand_in_view([0.0, 0.9], [0, 1], [True, False])
    assert skipped.accepted


def _with_keypoints_out_of_view(scene: Scene, frame: int, count: int):
    pixels = scene.hand_track.keypoints_px.copy()
    # Ring and little keypoints (not the contact tip) leave the image.
    pixels[frame, 13:13 + count] = [-50.0, 60.0]
    return dc.replace(scene.hand_track, keypoints_px=pixels)


def test_hand_rejected_when_seven_of_21_keypoints_leave_the_view():
    """7/21 (33%) out of view at a critical frame rejects, 6/21 (29%) not."""
    scene = _make_scene()
    six = _with_keypoints_out_of_view(scene, 4, 6)
    assert hand_out_of_view_fractions(
        six.keypoints_px, 160, 120)[4] == pytest.approx(6 / 21)
    assert hand_flow_poses(six, scene.masks, scene.depths, INTRINSICS,
                           interval=(2, 8)).valid
    seven = _with_keypoints_out_of_view(scene, 4, 7)
    result = hand_flow_poses(seven, scene.masks, scene.depths, INTRINSICS,
                             interval=(2, 8))
    assert not result.valid
    assert "33% of the hand is out of view at critical frame 4" in \
        result.rejection_reason
    # Frames before onset - 2 and after release are not critical.
    np.testing.assert_array_equal(critical_frames(2, 8, 12), np.arange(0, 9))
    np.testing.assert_array_equal(critical_frames(5, 9, 20), np.arange(3, 10))
    late = _with_keypoints_out_of_view(scene, 11, 8)
    assert hand_flow_poses(late, scene.masks, scene.depths, INTRINSICS,
                           interval=(4, 8)).valid
    early = _with_keypoints_out_of_view(scene, 2, 8)
    assert not hand_flow_poses(early, scene.masks, scene.depths, INTRINSICS,
                               interval=(4, 8)).valid


def test_no_fingertip_near_the_object_rejects_the_track():
    """A hand 40 px away from the object at onset has no valid contact."""
    scene = _make_scene()
    pixels = scene.hand_track.keypoints_px.copy()
    pixels[:, :, 0] -= 40.0
    track = dc.replace(scene.hand_track, keypoints_px=pixels)
    result = hand_flow_poses(track, scene.masks, scene.depths, INTRINSICS,
                             interval=(1, 10))
    assert not result.valid
    assert "no valid contact fingertip/scale" in result.rejection_reason
    assert "index: 39.0 px from the object mask" in result.rejection_reason


def test_the_touch_is_looked_for_after_an_early_onset():
    """A hand that reaches the object 3 frames after the interval's onset
    (its tracks were dragged by the approaching hand) is anchored where it
    touches, when asked to search; not otherwise."""
    scene = _make_scene()
    pixels = scene.hand_track.keypoints_px.copy()
    pixels[:4, :, 1] -= 35.0  # frames 0-3: still on its way, above
    track = dc.replace(scene.hand_track, keypoints_px=pixels)
    without = hand_flow_poses(track, scene.masks, scene.depths, INTRINSICS,
                              interval=(1, 10))
    assert not without.valid
    assert "at onset frame 1: " in without.rejection_reason
    searched = hand_flow_poses(track, scene.masks, scene.depths, INTRINSICS,
                               interval=(1, 10), contact_search_frames=5)
    assert searched.valid, searched.rejection_reason
    assert searched.frame_indices[0] == 4
    too_short = hand_flow_poses(track, scene.masks, scene.depths,
                                INTRINSICS, interval=(1, 10),
                                contact_search_frames=2)
    assert not too_short.valid
    assert ("at onset frame 1 (nor in the next frames to 3)"
            in too_short.rejection_reason)
    with pytest.raises(GroundingError, match="contact_search_frames"):
        calibrate_hand_scale(track, scene.masks, scene.depths, INTRINSICS,
                             1, 10, contact_search_frames=-1)


def test_onset_only_contact_is_rejected():
    """A fingertip that leaves the object right after onset is rejected."""
    scene = _make_scene()
    keypoints = scene.hand_track.keypoints_C.copy()
    keypoints[2:, :, 1] -= 0.1  # 0.2 m up in metric terms: off the object
    track = dc.replace(scene.hand_track, keypoints_C=keypoints)
    result = hand_flow_poses(track, scene.masks, scene.depths, INTRINSICS,
                             interval=(1, 10))
    assert not result.valid
    assert "no object contact at release" in result.rejection_reason
    assert "onset-only contact" in result.rejection_reason


def test_hidden_release_runs_the_hand_flow_on_past_the_last_contact():
    """An object that vanishes under the hand at frame 7 (into a box):
    without release_hidden the flow ends at its last contact, with it the
    flow runs on to the requested end with the hand, the correction
    measured at that contact held."""
    scene = _make_scene()
    masks = scene.masks.copy()
    masks[8:] = False
    plain = hand_flow_poses(scene.hand_track, masks, scene.depths,
                            INTRINSICS, interval=(1, 10))
    assert plain.valid, plain.rejection_reason
    assert plain.frame_indices[-1] == 7
    hidden = hand_flow_poses(scene.hand_track, masks, scene.depths,
                             INTRINSICS, interval=(1, 10),
                             release_hidden=True)
    assert hidden.valid, hidden.rejection_reason
    np.testing.assert_array_equal(hidden.frame_indices, np.arange(1, 11))
    assert hidden.quality["release_frame"] == 10
    assert hidden.quality["release_anchor_frame"] == 7
    np.testing.assert_allclose(hidden.X_CH[:, :3, 3],
                               scene.keypoints_true[1:11, INDEX_TIP],
                               atol=1e-9)


def _resting_hand_pixels(speeds_px):
    """21 keypoints moving together along u by the given steps."""
    u = np.concatenate([[0.0], np.cumsum(speeds_px)])
    pixels = np.zeros((u.size, 21, 2))
    pixels[:, :, 0] = u[:, None] + np.arange(21)[None, :]
    return pixels


def test_hand_rest_is_the_first_quiet_run_after_the_start():
    """Carry at 20 px/frame, one noisy slow step, a real stop at frame 7
    (steps 7-9 quiet), then the retreat."""
    speeds = [20, 20, 20, 20, 3, 20, 20, 2, 1, 2, 20, 20]
    pixels = _resting_hand_pixels(speeds)
    valid = np.ones(pixels.shape[0], dtype=bool)
    np.testing.assert_allclose(hand_pixel_speeds(pixels, valid), speeds)
    assert hand_rest_after(pixels, valid, 1, moving_speed_px=20.0) == (7, 10)
    # Starting inside the rest gives the rest from there.
    assert hand_rest_after(pixels, valid, 8, moving_speed_px=20.0) == (8, 10)
    # No stop after the retreat has begun.
    assert hand_rest_after(pixels, valid, 10, moving_speed_px=20.0) is None
    # A frame without a hand breaks the speeds around it.
    valid[8] = False
    assert np.isnan(hand_pixel_speeds(pixels, valid)[[7, 8]]).all()
    with pytest.raises(GroundingError, match="rest_fraction"):
        hand_rest_after(pixels, valid, 0, moving_speed_px=20.0,
                        rest_fraction=1.5)
    with pytest.raises(GroundingError, match="moving_speed_px"):
        hand_rest_after(pixels, valid, 0, moving_speed_px=0.0)


def test_a_jittery_hand_rests_at_its_slowest_before_it_withdraws():
    """A slow carry at 12 px/frame whose hand never comes below half of
    that (an estimator's jitter of 8-9 px): no rest by the threshold;
    with a withdraw factor the rest is the slowest step before the hand
    moves off at 30 px/frame (of three steps' running median), and None
    when it never moves off faster."""
    speeds = [12, 12, 12, 11, 10, 8, 7, 8, 9, 30, 40, 30]
    pixels = _resting_hand_pixels(speeds)
    valid = np.ones(pixels.shape[0], dtype=bool)
    assert hand_rest_after(pixels, valid, 2, moving_speed_px=12.0) is None
    assert hand_rest_after(pixels, valid, 2, moving_speed_px=12.0,
                           withdraw_factor=2.0) == (5, 9)
    assert hand_rest_after(pixels, valid, 2, moving_speed_px=12.0,
                           withdraw_factor=4.0) is None
    # Moved first: a rest that begins at the start does not count.
    assert hand_rest_after(pixels, valid, 5, moving_speed_px=12.0,
                           withdraw_factor=2.0) == (5, 9)
    assert hand_rest_after(pixels, valid, 5, moving_speed_px=12.0,
                           rest_fraction=0.7) == (5, 8)
    assert hand_rest_after(pixels, valid, 5, moving_speed_px=12.0,
                           rest_fraction=0.7, moved_first=True) is None
    # A hand that does stop keeps the first quiet run.
    quiet = _resting_hand_pixels([12, 12, 12, 2, 1, 2, 30, 30])
    assert hand_rest_after(quiet, np.ones(9, dtype=bool), 1,
                           moving_speed_px=12.0,
                           withdraw_factor=2.0) == (3, 6)
    with pytest.raises(GroundingError, match="withdraw_factor"):
        hand_rest_after(pixels, valid, 2, moving_speed_px=12.0,
                        withdraw_factor=1.0)


def test_a_hand_that_carries_faster_than_it_grasped_rests_before_it_leaves():
    """Tracks that end at a grasp (5 px/frame) give a slow carrying
    speed: the lift and the carry (20-25) are faster than the withdraw
    factor too. The rest is the slowest step between them and the hand
    leaving (40), where the object was put down, not before the lift;
    a hand that never leaves after the carry has no rest there."""
    speeds = [5, 5, 5, 20, 25, 25, 20, 9, 8, 7, 9, 40, 40, 40]
    pixels = _resting_hand_pixels(speeds)
    valid = np.ones(pixels.shape[0], dtype=bool)
    # Running medians 9, 8, 8, 9 over steps 7-10: the first 8 is step 8.
    assert hand_rest_after(pixels, valid, 3, moving_speed_px=5.0,
                           withdraw_factor=2.0, moved_first=True) == (8, 11)
    stays = _resting_hand_pixels(speeds[:11])
    assert hand_rest_after(stays, np.ones(12, dtype=bool), 3,
                           moving_speed_px=5.0, withdraw_factor=2.0,
                           moved_first=True) is None


def test_non_prehensile_prompted_contact_keeps_the_tip_on_the_surface():
    """A prompted index contact is anchored and pressed 2 mm into the push."""
    scene = _make_scene()
    result = hand_flow_poses(scene.hand_track, scene.masks, scene.depths,
                             INTRINSICS, mode="non_prehensile",
                             contact_finger="index", contact_pixel=(51, 55),
                             interval=(0, 10))
    assert result.valid, result.rejection_reason
    assert result.contact_finger == "index"
    push = np.array([1.0, 0.0, 0.0])  # the box moves along +x at one depth
    np.testing.assert_allclose(result.X_CH[:, :3, 3],
                               scene.keypoints_true[:11, INDEX_TIP]
                               + 0.002 * push, atol=1e-6)
    assert result.quality["surface_contact_frames"] == 11
    assert result.quality["grounding_mode"] == "non_prehensile"
    off_object = hand_flow_poses(
        scene.hand_track, scene.masks, scene.depths, INTRINSICS,
        mode="non_prehensile", contact_finger="index",
        contact_pixel=(10, 100), interval=(0, 10))
    assert not off_object.valid
    assert "from the object surface" in off_object.rejection_reason


def test_keep_fingertip_on_surface_known_answer():
    """Near tips snap to the surface plus the penetration; far ones stay."""
    grid = np.mgrid[-0.05:0.05:21j, -0.05:0.05:21j].reshape(2, -1).T
    plane = np.column_stack([grid, np.full(grid.shape[0], 1.0)])
    tips = np.array([[0.0, 0.0, 0.99], [0.0, 0.0, 0.995], [0.0, 0.0, 0.5]])
    corrected, snapped = keep_fingertip_on_surface(
        tips, [plane, plane, plane], push_direction_C=[0.0, 0.0, 1.0])
    np.testing.assert_allclose(corrected[0], [0.0, 0.0, 1.002], atol=1e-12)
    np.testing.assert_allclose(corrected[1], [0.0, 0.0, 1.002], atol=1e-12)
    np.testing.assert_array_equal(corrected[2], tips[2])
    np.testing.assert_array_equal(snapped, [True, True, False])


def test_finger_names_and_bad_hand_inputs():
    """Aliases map to HAND_FINGERS; malformed inputs name the field."""
    assert canonical_finger("pinky") == "little"
    assert canonical_finger("Index_Tip") == "index"
    with pytest.raises(GroundingError, match="contact_finger must be one"):
        canonical_finger("toe")
    scene = _make_scene()
    with pytest.raises(GroundingError, match="object_masks has 3 frames"):
        hand_flow_poses(scene.hand_track, scene.masks[:3], scene.depths,
                        INTRINSICS)
    with pytest.raises(GroundingError, match="metric_depths shape"):
        hand_flow_poses(scene.hand_track, scene.masks,
                        scene.depths[:, :10], INTRINSICS)
    with pytest.raises(GroundingError, match="mode must be one of"):
        hand_flow_poses(scene.hand_track, scene.masks, scene.depths,
                        INTRINSICS, mode="kick")
    with pytest.raises(GroundingError, match="contact_pixel needs"):
        hand_flow_poses(scene.hand_track, scene.masks, scene.depths,
                        INTRINSICS, contact_pixel=(1, 2), interval=(0, 5))
    with pytest.raises(GroundingError, match="onset_frame 5 and end_frame 2"):
        calibrate_hand_scale(scene.hand_track, scene.masks, scene.depths,
                             INTRINSICS, 5, 2)
    with pytest.raises(GroundingError, match="intrinsics are for"):
        hand_flow_poses(scene.hand_track, scene.masks, scene.depths,
                        INTRINSICS.scaled_to(80, 60))
