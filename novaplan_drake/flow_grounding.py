"""Geometric grounding: a reference video becomes robot motion.

`FlowGrounding` is the LeafSystem of the grounding stage (shared/DESIGN.md
sections 2 and 6): it reads the planner's `reference_video` (the chosen
rollout, its action, the real RGB-D observation it was conditioned on, with
the camera pose X_WC, and the grounding mode) and writes `grounded_motion`,
the end-effector path X_WE(t) with a gripper schedule, or a rejection with
its reason. The work is `ground_reference_video(reference, backends,
config)`, a function of its inputs (and of the perception backends); the
system only caches its answer per reference.

The pipeline, stage by stage (each a plain function below):

1. Depth. The depth backend's per-frame depth of the video; relative depth
   is calibrated to metres on frame 0 against the observation's sensor
   depth by the affine RANSAC fit D = s D_gen + b (grounding/depth.py),
   leaving out every pixel where frame 0 disagrees with the observation's
   image (a hand, or a generation artifact: neither is in the real frame).
   The object's depth is then averaged over its own pixels (the
   estimator's per-pixel noise is about 1% of the depth).
2. Object flow. The segmenter's mask of `action.track_object`, query
   points in its eroded frame-0 mask, 2D tracks from the point tracker
   (visible only on the mask), lifted with the calibrated depth at
   sub-pixel positions: an ObjectFlow. Per-frame rigid motion relative to
   frame 0 by 3-point RANSAC (1000 iterations, 2 cm) and Kabsch with at
   least 6 visible points (grounding/rigid.py).
3. Re-anchoring. Chained 2D tracks drift (a few pixels over 40 frames,
   which is degrees of rotation on a 5 cm block), so every frame is then
   re-registered against frame 0 itself: frame 0's object pixels are
   warped into frame t with the current motion estimate (a synthesised
   view of the frame-0 appearance), Lucas-Kanade measures the residual
   misalignment of the frame-0 points between that view and frame t, and
   the motion is re-fit to the frame-0 points, a few times. The error no
   longer accumulates: each frame's motion is measured against frame 0.
   A frame counts as valid only when this registration confirms it (half
   of the frame-0 points expected in view agree): an object that jumps
   between frames (an implausible flip) cannot be registered, while a
   hand covering part of it only takes points out of view; frames the
   tracks lost under a hand can be recovered the same way. A frame that
   cannot be registered but shows the object's mask and depth as they
   were in the last registered frame keeps that frame's motion
   ("static": the registration of a small object is fragile to the
   video's per-frame grain, an unchanged view is not).
4. Switching (grounding/switching.py): hand flow when the object flow is
   invalid or an adjacent-frame rotation exceeds theta_max (45 degrees);
   OBJECT_FLOW_ONLY (NovaFlow) never switches; NON_PREHENSILE always uses
   the hand.
5. Hand flow (grounding/hand.py): the hand estimator's keypoints; the
   interaction interval from the object's motion in the 2D tracks
   (NovaPlan's motion onset, interop 7.3; the object-mask change where
   there are no tracks; a hand that covers the object on its way drags
   those tracks early, so the touch is looked for up to
   `hand_contact_search_frames` after the onset); the contact fingertip
   (NovaPlan's largest-scale rule) and its scale by the dual-anchor
   calibration, with the surface
   moved a finger radius towards the camera (the keypoints are the
   fingers' centres); where the object hides the contact fingertip (a
   push from the far side), the fingertip is scaled by the hand's own
   depth instead; translation from the fingertip, rotation from the palm;
   the poses smoothed over time by a local quadratic fit (the estimator
   jitters, the hand moves fast).
6. Grasp selection on the REAL frame: the track object's points in the
   observation's depth (its pixels are the video's frame-0 mask, since the
   video starts from that frame) go to the grasp proposer with the scene
   cloud (an object seen from its top alone, a block low in an open drawer,
   is first extruded down towards its support: `complete_top_only_cloud`);
   each candidate, best first, is checked along the whole object path (see
   `check_grasp_along_path`): approach tilt, clearance above the support,
   the arm's reach, inverse kinematics with the arm's model when one is
   given, and the gripper's boxes against the scene cloud. Hand flow that
   carries the object uses the same grasp selection, along the object path
   the hand's motion implies.
7. The end-effector path: pre-grasp above the grasp (X_WE[0], where the
   motion source's transit ends), approach, dwell while the gripper closes,
   the carry X_WE(t) = X_WO(t) X_OE along the video's moving frames (the
   static lead-in and tail are trimmed), release and retreat. Execution is
   `time_scale` times slower than the video, and slower still where the
   carry would exceed the configured Cartesian speeds.
   GroundedMotion.quality["path_frame_indices"] gives each pose's video
   frame (-1 for the poses the grounding adds), which is what the
   relative_ee_transforms conversion below exports.

Non-prehensile pushes have no grasp: the closed gripper acts as the finger.
Its pushing point F is on the TCP's z axis `push_point_ahead_of_tcp_m` ahead
of the TCP (the closed fingertips; the pads meet at the TCP and the
fingertips reach 0.0213 m beyond it), and F follows the calibrated contact
fingertip, set back along the push by the closed fingers' half-width
(`push_face_half_width_m`), with the gripper pointing down and its x axis
(the fingers' broad edge) along the push.

The honesty boundary (DESIGN.md section 5): only the input port is read.
The hidden channels of an embedded video reach the grounding only through
the embedded perception backends; GeneratedVideo.metadata is never read.
"""

import collections
import dataclasses as dc
import math
import time
import warnings

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from novaplan_drake.backends.embedded.point_tracker import (
    select_query_points,
    to_grayscale,
    visible_only_in_masks,
)
from novaplan_drake.backends.embedded.segmenter import erode_masks
from novaplan_drake.backends.protocols import (
    BackendError,
    DepthResult,
    PointTracker,
    PointTracker3D,
)
from novaplan_drake.grounding.depth import (
    DepthCalibration,
    calibrate_depth_affine,
    calibrate_depth_median_scale,
    depth_image_to_point_cloud,
    lift_pixels,
    sample_depth_bilinear,
)
from novaplan_drake.grounding.end_effector import (
    min_jerk,
    object_frame_from_points,
    world_body_poses,
)
from novaplan_drake.grounding.errors import GroundingError
from novaplan_drake.grounding.hand import (
    HandFlowResult,
    first_quiet_run,
    hand_flow_poses,
    hand_pixel_speeds,
    hand_rest_after,
    running_median3,
)
from novaplan_drake.grounding.insertion import (
    across_faces, closes_across_faces, face_axes, insertion_fit, top_band)
from novaplan_drake.grounding.rigid import (
    ObjectMotionEstimate,
    homogeneous,
    inverse_rigid,
    kabsch,
    object_poses_from_flow,
    rotation_angle,
)
from novaplan_drake.grounding.switching import (
    FlowSwitchDecision,
    choose_motion_source_for_estimate,
)
from novaplan_drake.grounding.transforms import (
    relative_to_absolute_transforms,
    world_poses_from_camera_deltas,
    world_poses_to_camera_deltas,
)
from novaplan_drake.types import (
    CameraIntrinsics,
    GripperSchedule,
    GroundedMotion,
    GroundingMode,
    HandTrack,
    MotionSourceKind,
    ObjectFlow,
    Observation,
    ReferenceVideo,
    fingertip_index,
)

# The FR3's ready posture (scenario.FR3_Q_READY), the first guess of the
# inverse-kinematics checks.
_Q_NOMINAL = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0,
                       math.pi / 2, math.pi / 4])


# ---------------------------------------------------------------------------
# Configuration and backends.


@dc.dataclass
class FlowGroundingConfig:
    """Settings of the grounding stage; the defaults are the method's."""

    # --- switching (DESIGN.md section 6, interop 7.1)
    theta_max_deg: float = 45.0
    # Compute the hand flow only when the rule asks for it ("when_needed")
    # or always ("always", for diagnostics and benchmarks; the choice of
    # flow is the same).
    compute_hand_flow: str = "when_needed"
    hand_flow_enabled: bool = True
    # The hand flow's interaction interval: "tracks_then_masks" (the
    # object's motion in the 2D tracks, NovaPlan's motion onset, interop
    # 7.3; the mask change where there are no tracks) or "masks" (the
    # object-mask change alone, interop 7.2).
    hand_interval: str = "tracks_then_masks"

    # --- depth calibration (interop 3.2)
    # "ransac_affine" (NovaPlan) or "median_scale" (NovaFlow's baseline).
    depth_calibration: str = "ransac_affine"
    calibration_inlier_threshold_m: float = 0.15
    calibration_iterations: int = 1000
    valid_depth_min_m: float = 0.6
    valid_depth_max_m: float = 6.0
    min_valid_depth_pixels: int = 500
    # Frame-0 pixels whose grey level differs from the observation's by
    # more than this are left out of the calibration (a hand or a
    # generation artifact in frame 0: neither is in the real frame),
    # 0..255 (0 disables).
    frame0_consistency_threshold: float = 40.0
    # Also leave out the segmenter's mask of this prompt in frame 0 (e.g.
    # "hand"; empty: only the consistency check above, which already
    # removes a hand, at no extra segmentation of the whole video).
    calibration_exclude_prompt: str = ""
    seed: int = 0

    # --- object flow
    num_query_points: int = 256
    query_min_distance_px: float = 4.0
    query_mask_erosion_px: int = 4
    query_quality_level: float = 0.01
    # A tracked point counts only on the object's mask dilated by this.
    mask_tolerance_px: int = 2
    # The object's depth is averaged over its own valid pixels in a
    # (2r+1)^2 window before lifting (the estimator's per-pixel noise is
    # about 1% of the depth, 6 mm at 0.6 m); the mask is eroded by
    # depth_mask_erosion_px first so the background stays out.
    depth_smoothing_radius_px: int = 3
    depth_mask_erosion_px: int = 1
    ransac_iterations: int = 1000
    ransac_inlier_threshold_m: float = 0.02
    min_visible_points: int = 6
    visibility_threshold: float = 0.5

    # --- re-anchoring on frame 0 (module notes, stage 3)
    reanchor: bool = True
    reanchor_iterations: int = 2
    # A frame-0 point is seen in frame t when the frame-t depth at its
    # predicted pixel agrees with its predicted depth to this, m.
    reanchor_depth_tolerance_m: float = 0.005
    reanchor_inlier_threshold_m: float = 0.005
    reanchor_window_px: int = 21
    reanchor_pyramid_levels: int = 2
    reanchor_forward_backward_px: float = 0.5
    # ... except in the first pass, when the strict bound leaves too few
    # points to fit: then this one moves the estimate (the support is
    # still counted at the strict bound, in the passes after it).
    reanchor_first_pass_forward_backward_px: float = 2.0
    # Extra frame-0 points on a grid over the eroded mask (pixels between
    # them; 0 uses the query points only): a block 40 px wide has only a
    # score of corners to track, too few to register it under a hand.
    reanchor_grid_stride_px: int = 3
    # ... at most about this many of them (the stride grows on a large
    # mask: each point costs the registration of every frame).
    reanchor_grid_max_points: int = 150
    # Stop iterating when an update moves less than this (m + rad).
    reanchor_convergence: float = 1e-4
    # A registration counts when this share of the frame-0 points expected
    # in view are inliers; with reanchor_required a frame that cannot be
    # registered is invalid (the object flow then is), else it keeps the
    # flow's fit.
    reanchor_min_support: float = 0.5
    reanchor_required: bool = True
    # A frame that cannot be registered but shows the object as it was in
    # the last registered frame (masks overlapping by this IoU, median
    # depth change on the overlap at most this) keeps that frame's motion
    # ("static"; 0 turns it off). Against the last registered frame, not
    # the previous one, so that a slow motion cannot creep through.
    reanchor_static_min_iou: float = 0.95
    reanchor_static_max_depth_change_m: float = 0.002
    # Occlusion gaps (a hand over the object while it places it): a frame
    # after a run of unregistered frames is re-acquired from the last
    # registered motion (held, and moved so the object's points fall on
    # the frame's mask), up to this many frames after it (0: never).
    reanchor_max_gap_frames: int = 16
    # A gap between two registered frames is bridged (the motion
    # interpolated, the frames valid) when the object turned at most this
    # much and moved at most this much per frame across it (1.3 m/s at 16
    # fps: a hand's carry), and in every gap frame the segmenter still sees
    # it where the interpolation puts it (at least reanchor_gap_min_seen of
    # its moved frame-0 points on its mask dilated by
    # reanchor_gap_mask_margin_px): a carry under the hand, not a jump or an
    # object that went through the table, which the switching rule must
    # see.
    reanchor_gap_max_rotation_deg: float = 30.0
    reanchor_gap_max_speed_m_per_frame: float = 0.08
    reanchor_gap_min_seen: float = 0.2
    reanchor_gap_mask_margin_px: int = 15
    # ... and its mask keeps at least this share of its area in the two
    # registered frames around the gap (a hand hides part of it; an
    # object sinking through its support loses most of it).
    reanchor_gap_min_area_fraction: float = 0.4
    # An object that vanishes at the end of the video (into what receives
    # it: a box through its lid's hole, a peg into its board, under the
    # hand that sets it down) is held at its last registered pose for the
    # rest, when at least `reanchor_tail_min_valid_fraction` of the frames
    # before registered and in every frame after it shows less than
    # `reanchor_tail_max_area_fraction` of its frame-0 mask area (it is
    # gone from view, not seen and failing to fit), and it was coming to
    # rest: its last two registered frames moved it at most
    # `reanchor_tail_max_speed_m_per_frame` a frame (one hidden mid-carry
    # is not held where it was last seen). 0 turns it off.
    reanchor_tail_min_valid_fraction: float = 0.5
    reanchor_tail_max_area_fraction: float = 0.5
    reanchor_tail_max_speed_m_per_frame: float = 0.004

    # --- hand flow (interop 7.2)
    hand_epsilon: float = 0.9
    hand_projection_radius_px: float = 15.0
    hand_scale_min: float = 0.2
    hand_scale_max: float = 5.0
    hand_max_outside_fraction: float = 0.30
    # The contact finger: "largest_scale" (NovaPlan's rule: of the
    # fingertips near the object, the one whose scale is largest, i.e. the
    # one in front, which the camera sees touching) or "nearest".
    hand_selection_rule: str = "largest_scale"
    # The keypoints are the fingers' centres, not their skin: the surface
    # a fingertip is anchored to is moved this far towards the camera.
    fingertip_radius_m: float = 0.010
    # The hand estimator's keypoints jitter from frame to frame (more so
    # where occluded): the hand flow's poses are smoothed over time by a
    # Gaussian of this many frames (0: not at all).
    hand_smoothing_sigma_frames: float = 2.0
    # Where no fingertip touches the object at the interval's onset, the
    # touch is looked for in up to this many frames after it (a hand that
    # covers the object on its way moves the 2D tracks before it touches).
    hand_contact_search_frames: int = 10
    # An object whose 2D tracks run out while it still moves (it went into
    # a box or a hole under the hand, or the hand covers it) has not been
    # let go where its tracks end: the interaction interval then runs on
    # to where the hand comes to rest (its image speed below
    # `hand_rest_speed_fraction` of its speed while carrying), the place a
    # hand stops to let go; an object still hidden there is released
    # there. False ends the interval with the tracks. A hand whose
    # jitter never lets it come that slow (a short, slow carry) rests at
    # its slowest before it withdraws faster than
    # `hand_withdraw_speed_factor` x its carrying speed (sorting seed 7:
    # the yellow block's tracks ran out as it was lifted, no rest was
    # found, and it was let go in the air where they ended); the
    # withdrawal is its last stretch that fast (tracks that end at the
    # grasp make the lift as fast: sorting seed 9).
    hand_follow_hidden_carry: bool = True
    hand_rest_speed_fraction: float = 0.5
    hand_withdraw_speed_factor: float = 2.0
    # Where the object is still seen without its tracks (its mask shows
    # at least `reanchor_tail_max_area_fraction` of its frame-0 area, in
    # view to anchor the release on), it comes to rest where its mask's
    # centroid moves less than `hand_follow_mask_rest_fraction` x its
    # frame-0 size per frame: the hand's image speed is no measure of
    # the object's where the carry runs along the view (search seed 9:
    # the block was let go at the top of its arc, where it seemed to
    # pause, 5 cm over the cabinet).
    hand_follow_mask_rest_fraction: float = 0.1

    # --- grasp selection
    # An object seen only from the top (a flat horizontal patch at most
    # top_only_max_height_m high) is extruded this far down (or to its
    # support) before grasps are proposed on it; 0 turns it off.
    top_only_extrusion_m: float = 0.03
    top_only_max_height_m: float = 0.012
    # ... in steps of this (the grasp proposer's voxel).
    top_only_step_m: float = 0.003
    max_grasp_candidates: int = 20
    # When none of those works, the proposer's next best, up to this many
    # in all, are checked: its best-scored grasps of a drawer's bar handle
    # close up and down across the bar (the camera sees its front and top,
    # not its back) and approach it near-horizontally, beyond the tilt
    # limit or the arm's reach (search seed 7: all 20; the 30th closes
    # across the bar from above, 30 degrees from straight down).
    max_grasp_candidates_fallback: int = 40
    # The pre-grasp pose is this far back along the approach axis, m.
    approach_distance_m: float = 0.08
    retreat_distance_m: float = 0.08
    # The approach axis (TCP z) may tilt this far from straight down.
    max_approach_tilt_deg: float = 65.0
    # The gripper's lowest point stays this far above the support, m.
    min_support_clearance_m: float = 0.002
    # The support height (world z, m); None estimates it from the
    # observation's cloud around the object.
    support_height_m: float | None = None
    # The arm's shoulder (FR3 joint 2 axis) in the world, and its reach:
    # the TCP within reach_max_m of it and at least reach_min_m from the
    # base's vertical axis.
    arm_shoulder_W: list[float] = dc.field(
        default_factory=lambda: [0.0, 0.0, 0.333])
    reach_max_m: float = 0.80
    reach_min_m: float = 0.20
    # With an arm model, full IK at every `ik_stride`-th pose of the path;
    # consecutive solutions may differ by at most this much in any joint.
    ik_stride: int = 3
    max_ik_joint_step_rad: float = 1.2
    # The first pose (the pre-grasp) is the one the motion source reaches by
    # full IK before it moves (solve_collision_free_ik): it is checked to the
    # motion source's tolerances and joint-limit margin (TransitConfig's
    # defaults), not the path's 1 mm and 1 degree. A pre-grasp the arm
    # reached only to 1.7 mm and 1.0 degree, the edge of the loose box,
    # passed here and failed the motion before it moved (assembly seed 0,
    # 2026-12-21: "no collision-free configuration for the first pose").
    check_first_pose_strictly: bool = True
    # Scene points within this of the object's own cloud count as the
    # object (they move with it), m.
    object_exclusion_m: float = 0.01
    # Colliding scene points tolerated (sensor noise).
    max_colliding_points: int = 5
    # The carry sweep (carry_obstacles): scene points within this of the
    # object's final cloud, or under it, are what it is set on, m.
    carry_exclusion_m: float = 0.005
    # The actions whose grasp choice prefers a clean carry sweep: those
    # that bring the object beside something at its goal (a mug onto a
    # rack's arm; a peg into a board, whose top is beside the fingers when
    # the peg is in: a grasp at the peg's middle drives them into it, one
    # near its top does not). For placing on something it was measured to
    # hurt (stacking seed 0: 0 layers with it, 4 without; it preferred
    # wider grasps that slipped).
    carry_sweep_verbs: tuple = ("hang", "insert")
    # The actions whose grasp must hold the object across its middle (the
    # fingertips below the mid-height of its points, seen along the
    # approach): the carry sweep's preference for grasps near a peg's top
    # took one that held the 70 mm green peg by its top 22 mm, its middle
    # 12 mm below the fingertips, and the peg swung out of the fingers in
    # the carry (assembly seed 3). Not for a mug, held by its rim.
    hold_across_middle_verbs: tuple = ("insert",)
    # Scene cloud voxel size, m.
    scene_voxel_m: float = 0.005
    # The set-down (set_down_correction): a path that ends with the
    # object's bottom more than `set_down_tolerance_m` inside what the
    # observation shows under it (a solid surface under at least
    # `set_down_min_cover` of its footprint's interior cells,
    # `set_down_cell_m` square) is raised to end `set_down_clearance_m`
    # above that surface, the raise growing with the carry's progress
    # toward its end. A hand
    # flow whose release depth was 4 cm off put a block into the top of the
    # cabinet it was to be set on (search seed 6, 2026-12-18 and -21: every
    # such motion refused, the fingers in the cabinet). A negative
    # tolerance turns the correction off.
    set_down_tolerance_m: float = 0.006
    set_down_clearance_m: float = 0.004
    set_down_cell_m: float = 0.005
    set_down_min_cover: float = 0.5
    # Paths that turn the object more than this (a pour) are left alone.
    set_down_max_turn_deg: float = 30.0
    # The insertion fit (grounding/insertion.py): a carry that ends with
    # the object's bottom below a rim around its footprint (points higher
    # than the bottom by `insert_rim_tolerance_m`, lower than its top
    # plus `insert_rim_above_m`, in `insert_min_sectors` of eight sectors)
    # is refitted to end upright in the opening: moved up to
    # `insert_max_shift_m` and turned up to 45 degrees where the rim keeps
    # `insert_margin_m` clear (rim points binned in `insert_cell_m`
    # cells), carried `insert_entry_clearance_m` over the rim and released
    # `insert_depth_m` into the opening. A hand flow ended 31 mm off a
    # 1.6 mm-a-side hole, tilted 13 degrees (insertion seed 0,
    # 2026-12-24). Paths that tilt the object more than
    # `insert_max_tilt_deg` (a pour) are left alone (the hand flow's own
    # tilt at a release reached 25.5 degrees: insertion seed 9), as are
    # fits that leave more than `insert_max_intrusion` rim points deeper
    # than `insert_intrusion_depth_m` in the footprint.
    insert_fit: bool = True
    insert_rim_tolerance_m: float = 0.006
    insert_rim_above_m: float = 0.03
    insert_min_sectors: int = 7
    insert_max_shift_m: float = 0.045
    insert_margin_m: float = 0.005
    insert_cell_m: float = 0.0015
    insert_entry_clearance_m: float = 0.015
    insert_depth_m: float = 0.015
    insert_max_tilt_deg: float = 35.0
    insert_max_intrusion: int = 5
    insert_intrusion_depth_m: float = 0.003
    # A tight opening: the rim within this of the fitted footprint on
    # `insert_min_sectors` sides (the sorting's bins leave 50 mm).
    insert_max_gap_m: float = 0.006
    # A loose opening (a bin) the video's carry passes through the rim of
    # (the object's footprint over rim points between its bottom and top
    # on the way in) keeps the video's place but comes over the rim: the
    # fit's lift, transfer and straight descent to it (sorting seed 2: a
    # diagonal descent clipped the blue bin's wall and the block fell
    # outside). False leaves such carries as the video has them.
    insert_over_open_rim: bool = True
    # The footprint's outline: the object's points within this of its top.
    insert_top_band_m: float = 0.003
    # For a refitted insertion, grasps closing level across two faces
    # (within this) come first: at an angle, closing turns the object in
    # the hand.
    insert_grasp_alignment_deg: float = 8.0
    # The refitted path's pace (insertion_path): mean speeds of its legs
    # (each from rest to rest), the wait over the opening, and how often
    # it is sampled, all in execution time.
    insert_lift_speed_m_s: float = 0.08
    insert_transfer_speed_m_s: float = 0.12
    insert_descent_speed_m_s: float = 0.015
    insert_dwell_s: float = 1.0
    insert_sample_s: float = 0.1

    # --- the gripper (Robotiq 2F-85, models/robotiq_2f85; as the grasp
    # proposer's AntipodalGraspConfig)
    max_opening_m: float = 0.085
    opening_margin_m: float = 0.005
    gripper_closed_opening_m: float = 0.0
    pad_width_m: float = 0.022
    finger_thickness_m: float = 0.032
    fingertip_ahead_of_tcp_m: float = 0.0213
    palm_behind_tcp_m: float = 0.0565
    palm_half_width_x_m: float = 0.035
    palm_half_width_y_m: float = 0.045
    wrist_clearance_m: float = 0.10

    # --- timing of the executed motion
    # Execution is this many times slower than the video.
    time_scale: float = 2.5
    approach_duration_s: float = 1.5
    close_duration_s: float = 0.8
    open_duration_s: float = 0.6
    retreat_duration_s: float = 1.0
    approach_samples: int = 8
    # The carry is slowed further if it would exceed these.
    max_translational_speed: float = 0.5
    max_rotational_speed: float = 1.5
    # Frames before the object first moves this much (m, deg) are the
    # static lead-in, trimmed (likewise the static tail).
    static_translation_m: float = 0.003
    static_rotation_deg: float = 1.5

    # --- non-prehensile pushes (module notes)
    push_point_ahead_of_tcp_m: float = 0.012
    push_face_half_width_m: float = 0.011
    push_pre_contact_back_m: float = 0.05
    push_pre_contact_up_m: float = 0.06
    # The push's fingertips run this far above the pushed object's lowest
    # visible point (m), wherever on its face the imagined fingertip
    # touched: pushed at its top edge a cube tips (a push at height h
    # tips a cube of side b before it slides once h > b / (2 mu), mu 0.7
    # here), and on stacking seed 0 a top-edge poke tipped the whole
    # column. None follows the imagined fingertip's height.
    push_tip_above_object_bottom_m: float | None = 0.006
    # The push laid onto the object the observation shows (push_onto_object):
    # it starts this short of the object's near side and runs the object
    # flow's shift of the object (at least this much, else the fingertip's
    # own travel) plus the gap. False follows the hand flow's fingertip.
    push_onto_object: bool = True
    push_contact_gap_m: float = 0.005
    push_min_object_shift_m: float = 0.003

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field."""
        if self.compute_hand_flow not in ("when_needed", "always"):
            raise ValueError(
                f"FlowGroundingConfig.compute_hand_flow must be "
                f"'when_needed' or 'always', got {self.compute_hand_flow!r}")
        if self.hand_interval not in ("tracks_then_masks", "masks"):
            raise ValueError(
                f"FlowGroundingConfig.hand_interval must be "
                f"'tracks_then_masks' or 'masks', got "
                f"{self.hand_interval!r}")
        if self.hand_selection_rule not in ("largest_scale", "nearest"):
            raise ValueError(
                f"FlowGroundingConfig.hand_selection_rule must be "
                f"'largest_scale' or 'nearest', got "
                f"{self.hand_selection_rule!r}")
        if self.depth_calibration not in ("ransac_affine", "median_scale"):
            raise ValueError(
                f"FlowGroundingConfig.depth_calibration must be "
                f"'ransac_affine' or 'median_scale', got "
                f"{self.depth_calibration!r}")
        for name in ("theta_max_deg", "time_scale", "approach_distance_m",
                     "max_translational_speed", "max_rotational_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FlowGroundingConfig.{name} must be "
                                 f"positive, got {getattr(self, name)}")
        if self.num_query_points < 1 or self.min_visible_points < 3:
            raise ValueError(
                f"FlowGroundingConfig: num_query_points must be >= 1 and "
                f"min_visible_points >= 3, got {self.num_query_points} and "
                f"{self.min_visible_points}")
        for name in ("push_contact_gap_m", "push_min_object_shift_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"FlowGroundingConfig.{name} must be >= 0, "
                                 f"got {getattr(self, name)}")
        if self.push_tip_above_object_bottom_m is not None and not (
                self.push_tip_above_object_bottom_m >= 0):
            raise ValueError(
                f"FlowGroundingConfig.push_tip_above_object_bottom_m must be "
                f">= 0 or None, got {self.push_tip_above_object_bottom_m}")
        if self.reanchor_max_gap_frames < 0:
            raise ValueError(
                f"FlowGroundingConfig.reanchor_max_gap_frames must be >= 0, "
                f"got {self.reanchor_max_gap_frames}")
        if not 0.0 < self.hand_rest_speed_fraction < 1.0:
            raise ValueError(
                f"FlowGroundingConfig.hand_rest_speed_fraction must be in "
                f"(0, 1), got {self.hand_rest_speed_fraction}")
        if not 0.0 < self.hand_follow_mask_rest_fraction < 1.0:
            raise ValueError(
                f"FlowGroundingConfig.hand_follow_mask_rest_fraction must "
                f"be in (0, 1), got {self.hand_follow_mask_rest_fraction}")
        if not self.hand_withdraw_speed_factor > 1.0:
            raise ValueError(
                f"FlowGroundingConfig.hand_withdraw_speed_factor must be "
                f"> 1, got {self.hand_withdraw_speed_factor}")
        for name in ("reanchor_gap_min_seen",
                     "reanchor_gap_min_area_fraction",
                     "reanchor_tail_min_valid_fraction",
                     "reanchor_tail_max_area_fraction",
                     "reanchor_static_min_iou", "set_down_min_cover"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"FlowGroundingConfig.{name} must be in "
                                 f"[0, 1], got {getattr(self, name)}")
        for name in ("reanchor_gap_mask_margin_px", "reanchor_grid_stride_px",
                     "reanchor_grid_max_points", "carry_exclusion_m",
                     "reanchor_tail_max_speed_m_per_frame",
                     "reanchor_static_max_depth_change_m",
                     "hand_contact_search_frames",
                     "top_only_extrusion_m", "top_only_max_height_m",
                     "top_only_step_m", "set_down_clearance_m",
                     "set_down_max_turn_deg", "insert_rim_tolerance_m",
                     "insert_rim_above_m", "insert_max_shift_m",
                     "insert_margin_m", "insert_entry_clearance_m",
                     "insert_depth_m", "insert_max_tilt_deg",
                     "insert_max_intrusion", "insert_intrusion_depth_m",
                     "insert_top_band_m", "insert_max_gap_m",
                     "insert_grasp_alignment_deg", "insert_dwell_s",
                     "reanchor_first_pass_forward_backward_px"):
            if getattr(self, name) < 0:
                raise ValueError(f"FlowGroundingConfig.{name} must be >= 0, "
                                 f"got {getattr(self, name)}")
        for name in ("insert_lift_speed_m_s", "insert_transfer_speed_m_s",
                     "insert_descent_speed_m_s", "insert_sample_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FlowGroundingConfig.{name} must be > 0, "
                                 f"got {getattr(self, name)}")
        if not self.insert_cell_m > 0:
            raise ValueError(f"FlowGroundingConfig.insert_cell_m must be "
                             f"> 0, got {self.insert_cell_m}")
        if not 1 <= self.insert_min_sectors <= 8:
            raise ValueError(f"FlowGroundingConfig.insert_min_sectors must "
                             f"be in [1, 8], got {self.insert_min_sectors}")
        if not self.set_down_cell_m > 0:
            raise ValueError(f"FlowGroundingConfig.set_down_cell_m must be "
                             f"> 0, got {self.set_down_cell_m}")
        for name in ("carry_sweep_verbs", "hold_across_middle_verbs"):
            verbs = getattr(self, name)
            if isinstance(verbs, str) or not all(
                    isinstance(verb, str) and verb.strip() for verb in verbs):
                # (A bare string would match its substrings: "hang" would
                # sweep-check an "an" verb.)
                raise ValueError(
                    f"FlowGroundingConfig.{name} must be a sequence of "
                    f"verbs (non-empty strings), got {verbs!r}")
        if self.reanchor_window_px < 3 or self.reanchor_window_px % 2 == 0:
            raise ValueError(
                f"FlowGroundingConfig.reanchor_window_px must be odd and "
                f">= 3, got {self.reanchor_window_px}")


@dc.dataclass
class GroundingBackends:
    """The model roles the grounding uses (backends/protocols.py).

    `tracker` is a PointTracker (2D tracks, lifted here) or a
    PointTracker3D (e.g. NovaPlan's object-flow service, given the
    calibrated depth). `hand` may be None (no hand flow).
    """

    depth: object  # DepthEstimator
    segmenter: object  # Segmenter
    tracker: object  # PointTracker or PointTracker3D
    grasp: object  # GraspProposer
    hand: object | None = None  # HandPoseEstimator

    @staticmethod
    def embedded(seed: int = 0) -> "GroundingBackends":
        """The embedded (CPU, no weights) perception, seeded."""
        from novaplan_drake.backends.embedded.depth_estimator import (
            EmbeddedDepthConfig, EmbeddedDepthEstimator)
        from novaplan_drake.backends.embedded.grasp_proposer import (
            AntipodalGraspConfig, AntipodalGraspProposer)
        from novaplan_drake.backends.embedded.hand_pose import (
            EmbeddedHandPoseConfig, EmbeddedHandPoseEstimator)
        from novaplan_drake.backends.embedded.point_tracker import (
            EmbeddedPointTracker)
        from novaplan_drake.backends.embedded.segmenter import (
            EmbeddedSegmenter)
        return GroundingBackends(
            depth=EmbeddedDepthEstimator(EmbeddedDepthConfig(seed=seed)),
            segmenter=EmbeddedSegmenter(),
            tracker=EmbeddedPointTracker(),
            grasp=AntipodalGraspProposer(AntipodalGraspConfig(seed=seed)),
            hand=EmbeddedHandPoseEstimator(EmbeddedHandPoseConfig(
                seed=seed)))

    @staticmethod
    def from_config(config) -> "GroundingBackends":
        """The roles a scenario's BackendsConfig selects."""
        from novaplan_drake.backends import config as backends_config
        return GroundingBackends(
            depth=backends_config.make_depth_estimator(config),
            segmenter=backends_config.make_segmenter(config),
            tracker=backends_config.make_point_tracker(config),
            grasp=backends_config.make_grasp_proposer(config),
            hand=backends_config.make_hand_estimator(config))


class GroundingRejection(Exception):
    """A video that cannot be grounded (internal: becomes a rejection)."""

    def __init__(self, reason: str, source=MotionSourceKind.NONE):
        super().__init__(reason)
        self.reason = reason
        self.source = MotionSourceKind(source)


# ---------------------------------------------------------------------------
# Results.


@dc.dataclass
class GroundingResult:
    """The grounded motion with the intermediate results behind it.

    Everything but `motion` is for tests, diagnostics and benchmarks:
    `object_motions_C` (T x 4 x 4, the track object's motion from frame 0
    in the camera frame, after re-anchoring) and `object_estimate` (the
    per-frame fit), `hand_flow`, `decision`, the calibration, the grasp
    and `X_WO_initial` (the object frame O at frame 0 in the world).
    """

    motion: GroundedMotion
    intrinsics: CameraIntrinsics | None = None
    depth_calibration: DepthCalibration | None = None
    object_estimate: ObjectMotionEstimate | None = None
    object_motions_C: np.ndarray | None = None
    flow_motions_C: np.ndarray | None = None
    decision: FlowSwitchDecision | None = None
    hand_flow: HandFlowResult | None = None
    hand_track: HandTrack | None = None
    X_WO_initial: RigidTransform | None = None
    X_OE: RigidTransform | None = None
    seconds: dict = dc.field(default_factory=dict)


# ---------------------------------------------------------------------------
# Small helpers.


def _resize_nearest(image: np.ndarray, width: int, height: int):
    if image.shape[:2] == (height, width):
        return image
    return cv2.resize(image, (width, height),
                      interpolation=cv2.INTER_NEAREST)


def _mask_box(mask: np.ndarray, margin: int):
    """(r0, r1, c0, c1) of the mask's bounding box grown by margin, or None.
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    columns = np.flatnonzero(mask.any(axis=0))
    height, width = mask.shape
    return (max(int(rows[0]) - margin, 0),
            min(int(rows[-1]) + margin + 1, height),
            max(int(columns[0]) - margin, 0),
            min(int(columns[-1]) + margin + 1, width))


class _CroppedDepth:
    """An object-only depth image cropped to its finite pixels.

    Sampling the crop gives what sampling the whole image would (outside
    the crop it is all holes), at the cost of the crop: the grounding
    samples each frame's depth many times, and a 720p frame is 0.9 M
    pixels that sample_depth_bilinear would otherwise convert and scan.
    """

    def __init__(self, depth_image: np.ndarray, margin: int = 2):
        finite = np.isfinite(depth_image)
        box = _mask_box(finite, margin)
        if box is None:
            self.box = None
            self.image = None
        else:
            r0, r1, c0, c1 = box
            self.box = box
            self.image = np.asarray(depth_image[r0:r1, c0:c1],
                                    dtype=np.float64)

    def sample(self, pixels_uv: np.ndarray) -> np.ndarray:
        pixels = np.asarray(pixels_uv, dtype=np.float64).reshape(-1, 2)
        if self.box is None:
            return np.full(pixels.shape[0], np.nan)
        r0, _, c0, _ = self.box
        return sample_depth_bilinear(self.image, pixels - [c0, r0])


def _project(points_C: np.ndarray, intrinsics: CameraIntrinsics):
    """Pixels of points (N x 3) with z > 0 (others NaN)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(points_C[:, 2] > 1e-9, points_C[:, 2], np.nan)
        return np.stack([intrinsics.fx * points_C[:, 0] / z + intrinsics.cx,
                         intrinsics.fy * points_C[:, 1] / z + intrinsics.cy],
                        axis=1)


def _transform_points(X: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ X[:3, :3].T + X[:3, 3]


def _voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel (the first), keeping input order."""
    if points.shape[0] == 0 or voxel <= 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


class _Stopwatch:
    """Adds the seconds spent in a `with` block to seconds[key]."""

    def __init__(self, seconds: dict | None, key: str):
        self._seconds = seconds
        self._key = key

    def __enter__(self):
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exception):
        if self._seconds is not None:
            self._seconds[self._key] = (self._seconds.get(self._key, 0.0)
                                        + time.perf_counter() - self._start)
        return False


def _json_float(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def json_compatible(value):
    """`value` with numpy scalars and arrays as Python numbers and lists,
    and non-finite floats as None (GroundedMotion.quality is written as
    JSON by the run recorder, and NaN is not JSON)."""
    if isinstance(value, dict):
        return {str(key): json_compatible(item)
                for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_compatible(item) for item in value]
    if isinstance(value, np.ndarray):
        return json_compatible(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _json_float(value)
    if value is None or isinstance(value, str):
        return value
    return str(value)


def _pose_summary(X: RigidTransform) -> dict:
    return {"translation": [float(x) for x in X.translation()],
            "rotation": [[float(x) for x in row]
                         for row in X.rotation().matrix()]}


# ---------------------------------------------------------------------------
# Stage 1: depth.


def video_intrinsics(video, observation: Observation) -> CameraIntrinsics:
    """The video's camera: the observation's, scaled to the video's grid.

    A video is conditioned on the observation's frame, so it shows the
    same camera; a different aspect ratio would need a crop the grounding
    cannot know, and is refused (GroundingError).
    """
    height, width = video.frames.shape[1:3]
    source = observation.intrinsics
    ratio_video = width / float(height)
    ratio_observation = source.width / float(source.height)
    if abs(ratio_video / ratio_observation - 1.0) > 0.01:
        raise GroundingError(
            f"the video is {width}x{height} but the observation's "
            f"intrinsics are for {source.width}x{source.height}: a "
            f"different aspect ratio, so the intrinsics do not describe "
            f"the video")
    return source.scaled_to(width, height)


def calibration_mask(video, observation: Observation,
                     hand_mask_frame0: np.ndarray | None,
                     threshold: float) -> np.ndarray:
    """Frame-0 pixels fit for depth calibration (H x W bool, video grid).

    The moving hand is left out (its depth is not the scene's), and so is
    any pixel whose grey level differs from the observation's by more than
    `threshold`: frame 0 should reproduce the observation, and where it
    does not, the sensor depth says nothing about the generated one.
    """
    height, width = video.frames.shape[1:3]
    keep = np.ones((height, width), dtype=bool)
    if hand_mask_frame0 is not None:
        keep &= ~np.asarray(hand_mask_frame0, dtype=bool)
    if threshold > 0:
        frame0 = to_grayscale(video.frames[0]).astype(np.int16)
        real = to_grayscale(_resize_nearest(observation.rgb, width,
                                            height)).astype(np.int16)
        keep &= np.abs(frame0 - real) <= threshold
    return keep


def metric_depth_of_video(video, observation: Observation, depth_backend,
                          intrinsics: CameraIntrinsics, mask: np.ndarray,
                          config: FlowGroundingConfig,
                          seconds: dict | None = None):
    """(metric depth T x H x W float32 on the video grid, calibration).

    Relative depth is calibrated on frame 0 against the observation's
    sensor depth (resized by nearest neighbour to the video grid) over
    `mask`; metric depth is used as given (calibration None). Raises
    GroundingError when the depth is unusable (too few valid pixels,
    all-NaN, the wrong number of frames).
    """
    num_frames, height, width = video.frames.shape[:3]
    with _Stopwatch(seconds, "backend_depth"):
        result = depth_backend.estimate_depth(
            video, conditioning_observation=observation)
    if not isinstance(result, DepthResult):
        raise GroundingError(f"the depth backend returned "
                             f"{type(result).__name__}, not a DepthResult")
    if result.depth.shape[0] != num_frames:
        raise GroundingError(
            f"the depth backend returned {result.depth.shape[0]} frames for "
            f"a {num_frames}-frame video")
    depth = result.depth
    if depth.shape[1:] != (height, width):
        # Another grid (e.g. a service's inference resolution) with the
        # same field of view: back onto the video's pixels.
        depth = np.stack([_resize_nearest(frame, width, height)
                          for frame in depth])
    if result.is_metric:
        return depth.astype(np.float32), None
    sensor = _resize_nearest(observation.depth, width, height)
    arguments = dict(
        mask=mask, min_valid_pixels=config.min_valid_depth_pixels,
        valid_depth_min=config.valid_depth_min_m,
        valid_depth_max=config.valid_depth_max_m,
        inlier_threshold=config.calibration_inlier_threshold_m)
    if config.depth_calibration == "median_scale":
        calibration = calibrate_depth_median_scale(depth[0], sensor,
                                                   **arguments)
    else:
        calibration = calibrate_depth_affine(
            depth[0], sensor, num_iterations=config.calibration_iterations,
            rng=config.seed, **arguments)
    # In float32 and in place: a 41-frame 720p video is 38 M pixels, and
    # DepthCalibration.apply would make a float64 copy of them.
    metric = np.multiply(depth, np.float32(calibration.scale),
                         dtype=np.float32)
    metric += np.float32(calibration.offset)
    return metric, calibration


def smooth_depth_in_masks(depth: np.ndarray, masks: np.ndarray,
                          radius_px: int, erosion_px: int = 1,
                          min_support: float = 0.3) -> np.ndarray:
    """The object's own depth, denoised: T x H x W float32, NaN elsewhere.

    Each pixel of the (eroded) mask gets the mean of the valid depth of
    the mask's pixels in its (2r+1)^2 window (holes are filled where at
    least `min_support` of the window is valid). Only the object's pixels
    are averaged, so its silhouette does not pick up the background's
    depth; the mean of a plane over a centred window is the plane at the
    centre, so flat faces are not biased.
    """
    depth = np.asarray(depth, dtype=np.float32)
    masks = np.asarray(masks, dtype=bool)
    eroded = erode_masks(masks, erosion_px) if erosion_px > 0 else masks
    result = np.full(depth.shape, np.nan, dtype=np.float32)
    size = 2 * int(radius_px) + 1
    for frame in range(depth.shape[0]):
        box = _mask_box(eroded[frame], size)
        if box is None:
            continue
        r0, r1, c0, c1 = box
        values = depth[frame, r0:r1, c0:c1]
        mask = eroded[frame, r0:r1, c0:c1]
        with np.errstate(invalid="ignore"):
            usable = mask & np.isfinite(values) & (values > 0)
        if radius_px <= 0:
            result[frame, r0:r1, c0:c1] = np.where(usable, values, np.nan)
            continue
        sums = cv2.boxFilter(np.where(usable, values, 0.0).astype(
            np.float32), -1, (size, size), normalize=False,
            borderType=cv2.BORDER_CONSTANT)
        counts = cv2.boxFilter(usable.astype(np.float32), -1, (size, size),
                               normalize=False,
                               borderType=cv2.BORDER_CONSTANT)
        enough = mask & (counts >= min_support * size * size)
        result[frame, r0:r1, c0:c1] = np.where(
            enough, sums / np.maximum(counts, 1.0), np.nan)
    return result


# ---------------------------------------------------------------------------
# Stage 2: object flow.


def object_flow_from_tracks(tracks_px: np.ndarray, visibility: np.ndarray,
                            object_depth: np.ndarray,
                            intrinsics: CameraIntrinsics) -> ObjectFlow:
    """2D tracks lifted with per-frame metric depth (bilinear, sub-pixel).

    A point is visible where it was tracked visibly and has depth there.
    """
    num_frames, num_points = tracks_px.shape[:2]
    points = np.full((num_frames, num_points, 3), np.nan)
    for frame in range(num_frames):
        pixels = tracks_px[frame].astype(np.float64)
        points[frame] = lift_pixels(
            pixels, _CroppedDepth(object_depth[frame]).sample(pixels),
            intrinsics)
    visible = np.asarray(visibility, dtype=bool) & np.all(
        np.isfinite(points), axis=2)
    return ObjectFlow(points_C=points, visibility=visible.astype(np.float32))


def _local_normalise(gray: np.ndarray, valid: np.ndarray,
                     radius: int = 7) -> np.ndarray:
    """Zero-mean, unit-contrast local grey levels as uint8 (128 = mean).

    Lucas-Kanade assumes constant brightness; a face that turns changes
    its shading, so both images are normalised over a window first. Pixels
    outside `valid` become 128 (no gradient, no pull).
    """
    size = (2 * radius + 1, 2 * radius + 1)
    values = gray.astype(np.float32)
    weights = valid.astype(np.float32)
    counts = cv2.boxFilter(weights, -1, size, normalize=False)
    safe = np.maximum(counts, 1e-6)
    mean = cv2.boxFilter(values * weights, -1, size, normalize=False) / safe
    mean_square = cv2.boxFilter(values * values * weights, -1, size,
                                normalize=False) / safe
    deviation = np.sqrt(np.maximum(mean_square - mean * mean, 4.0))
    normalised = 128.0 + 40.0 * (values - mean) / deviation
    normalised = np.where(valid, normalised, 128.0)
    return np.clip(normalised, 0.0, 255.0).astype(np.uint8)


def _robust_kabsch(p_source: np.ndarray, p_target: np.ndarray,
                   X_initial: np.ndarray, threshold: float,
                   min_points: int):
    """(X, number of inliers, inlier RMS) of target ~ X source, or None.

    The start is already close, so no sampling is needed: the inliers are
    the pairs within a shrinking bound of the current fit (three times the
    median residual, then `threshold`), each round refit by Kabsch.
    """
    usable = np.all(np.isfinite(p_source), axis=1) & np.all(
        np.isfinite(p_target), axis=1)
    source, target = p_source[usable], p_target[usable]
    if source.shape[0] < min_points:
        return None
    X = X_initial
    residual = np.linalg.norm(_transform_points(X, source) - target, axis=1)
    bound = max(3.0 * float(np.median(residual)), threshold)
    for round_bound in (bound, threshold, threshold):
        inliers = residual < round_bound
        if np.count_nonzero(inliers) < min_points:
            return None
        R, t = kabsch(source[inliers], target[inliers])
        X = homogeneous(R, t)
        residual = np.linalg.norm(_transform_points(X, source) - target,
                                  axis=1)
    inliers = residual < threshold
    if np.count_nonzero(inliers) < min_points:
        return None
    return X, int(np.count_nonzero(inliers)), float(
        np.sqrt(np.mean(residual[inliers] ** 2)))


@dc.dataclass(frozen=True)
class ReanchoredMotions:
    """The object's motion re-registered against frame 0, per frame.

    `methods[t]` is "identity" (frame 0), "reanchored" (the flow's fit,
    re-registered), "recovered" (the flow had no fit; re-registered from
    the previous frame), "static" (not registered, but the object's mask
    and depth are those of the last registered frame: its motion is kept),
    "interpolated" (bridged across an occlusion gap), "held" (vanished at
    the end, held where last registered), "unconfirmed" (the registration
    failed: with reanchor_required the frame is invalid) or "failed"
    (neither). `support[t]` is the share of the frame-0 points expected in
    view that the registration confirmed.
    """

    motions: np.ndarray  # T x 4 x 4
    valid: np.ndarray  # T bool
    num_points: np.ndarray  # T int
    support: np.ndarray  # T
    residuals_rms: np.ndarray  # T metres
    methods: tuple

    def quality(self) -> dict:
        return {"methods": list(self.methods),
                "num_points": [int(x) for x in self.num_points],
                "support": [_json_float(x) for x in self.support],
                "residuals_rms_m": [_json_float(x)
                                    for x in self.residuals_rms]}


class _FrameRegistration:
    """Registers frames against frame 0 through warped views of frame 0.

    See reanchor_object_motions. Holds frame 0 (its grey levels and the
    object's depth) and the frame-0 points.
    """

    def __init__(self, gray_frames, object_depth, masks, intrinsics,
                 p_C0_points, config):
        self.gray_frames = gray_frames
        self.object_depth = object_depth
        self.masks = masks
        self.intrinsics = intrinsics
        self.points = p_C0_points
        self.config = config
        self.gray0 = gray_frames[0].astype(np.float32)
        self.depth0 = _CroppedDepth(object_depth[0])
        window = config.reanchor_window_px
        self.margin = window + 8
        self.lk = dict(
            winSize=(window, window),
            maxLevel=config.reanchor_pyramid_levels,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30,
                      0.01),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)

    def register(self, frame: int, X_estimate: np.ndarray):
        """(X, inliers, support, rms) for frame t from a start, or None."""
        config = self.config
        intrinsics = self.intrinsics
        box = _mask_box(self.masks[frame], self.margin)
        if box is None:
            return None
        r0, r1, c0, c1 = box
        depth_t = self.object_depth[frame, r0:r1, c0:c1]
        rows, columns = np.nonzero(np.isfinite(depth_t))
        if rows.size < config.min_visible_points:
            return None
        pixels_t = np.stack([columns + c0, rows + r0], axis=1).astype(
            np.float64)
        p_Ct = lift_pixels(pixels_t, depth_t[rows, columns], intrinsics)
        image_t = _local_normalise(self.gray_frames[frame][r0:r1, c0:c1],
                                   np.ones(depth_t.shape, bool))
        cropped_t = _CroppedDepth(self.object_depth[frame])
        answer = None
        for iteration in range(config.reanchor_iterations):
            # The start may be off by a centimetre along the camera's rays
            # (where 2D tracks say little): the first pass accepts depth
            # disagreements three times larger.
            tolerance = config.reanchor_depth_tolerance_m * (
                3.0 if iteration == 0 else 1.0)
            # The warped view: frame 0's grey level at each frame-t object
            # pixel, where frame 0 saw the same surface point.
            p_C0 = _transform_points(inverse_rigid(X_estimate), p_Ct)
            pixels_0 = _project(p_C0, intrinsics)
            z0 = self.depth0.sample(pixels_0)
            with np.errstate(invalid="ignore"):
                seen = np.abs(z0 - p_C0[:, 2]) < tolerance
            if np.count_nonzero(seen) < config.min_visible_points:
                break
            map_u = np.full(depth_t.shape, -1.0, np.float32)
            map_v = np.full(depth_t.shape, -1.0, np.float32)
            map_u[rows[seen], columns[seen]] = pixels_0[seen, 0]
            map_v[rows[seen], columns[seen]] = pixels_0[seen, 1]
            warped = cv2.remap(self.gray0, map_u, map_v, cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            warped_valid = np.zeros(depth_t.shape, bool)
            warped_valid[rows[seen], columns[seen]] = True
            image_warped = _local_normalise(warped, warped_valid)
            # Where the frame-0 points should be in frame t, and which of
            # them frame t shows (its depth there agrees).
            p_Ct_predicted = _transform_points(X_estimate, self.points)
            predicted = _project(p_Ct_predicted, intrinsics)
            z_t = cropped_t.sample(predicted)
            local = predicted - [c0, r0]
            with np.errstate(invalid="ignore"):
                usable = ((np.abs(z_t - p_Ct_predicted[:, 2]) < tolerance)
                          & (local[:, 0] >= 0) & (local[:, 1] >= 0)
                          & (local[:, 0] <= c1 - c0 - 1)
                          & (local[:, 1] <= r1 - r0 - 1))
            chosen = np.flatnonzero(usable)
            if chosen.size:
                rounded = np.round(local[chosen]).astype(np.int64)
                chosen = chosen[warped_valid[rounded[:, 1], rounded[:, 0]]]
            if chosen.size < config.min_visible_points:
                break
            start = local[chosen].astype(np.float32).reshape(-1, 1, 2)
            found, ok, _ = cv2.calcOpticalFlowPyrLK(
                image_warped, image_t, start, start.copy(), **self.lk)
            back, ok_back, _ = cv2.calcOpticalFlowPyrLK(
                image_t, image_warped, found, start.copy(), **self.lk)
            found = found.reshape(-1, 2).astype(np.float64)
            converged = (ok.reshape(-1).astype(bool)
                         & ok_back.reshape(-1).astype(bool))
            round_trip = np.linalg.norm(back.reshape(-1, 2)
                                        - start.reshape(-1, 2), axis=1)
            bounds = [config.reanchor_forward_backward_px]
            loose = config.reanchor_first_pass_forward_backward_px
            if iteration == 0 and loose > bounds[0]:
                # A start a few pixels off warps frame 0 slightly wrong,
                # and few offsets then survive the strict round trip; the
                # looser bound only moves the estimate, the next pass
                # judges it at the strict one.
                bounds.append(loose)
            fit = None
            for bound in bounds:
                good = converged & (round_trip <= bound)
                pixels_found = found[good] + [c0, r0]
                p_Ct_found = lift_pixels(pixels_found,
                                         cropped_t.sample(pixels_found),
                                         intrinsics)
                fit = _robust_kabsch(
                    self.points[chosen[good]], p_Ct_found, X_estimate,
                    config.reanchor_inlier_threshold_m,
                    config.min_visible_points)
                if fit is not None:
                    break
            if fit is None:
                break
            X_fit, inliers, rms = fit
            support = inliers / float(chosen.size)
            step = inverse_rigid(X_estimate) @ X_fit
            X_estimate = X_fit
            answer = (X_fit, inliers, support, rms)
            if (float(rotation_angle(step[:3, :3]))
                    + float(np.linalg.norm(step[:3, 3]))
                    < config.reanchor_convergence):
                break
        if answer is None or answer[2] < config.reanchor_min_support:
            return None
        return answer


def reanchor_object_motions(
        gray_frames, object_depth: np.ndarray, masks: np.ndarray,
        intrinsics: CameraIntrinsics, p_C0_points: np.ndarray,
        motions: np.ndarray, valid: np.ndarray,
        config: FlowGroundingConfig) -> ReanchoredMotions:
    """Re-registers each frame's motion against frame 0 (module stage 3).

    gray_frames: T grayscale images; object_depth: the object's smoothed
    metric depth (T x H x W, NaN off the object); p_C0_points: frame-0
    points on the object (M x 3, camera frame); motions/valid: the object
    flow's fit.

    Frame t starts from frame t-1's registered motion times the flow's own
    step t-1 -> t (a short step, so the start is close); failing that (or
    where the flow has no fit) from frame t-1's motion continued at its
    velocity, or held, or from the flow's own fit.
    Then, `reanchor_iterations` times: frame 0's object pixels are warped
    into frame t by the estimate (each frame-t object pixel is lifted with
    its depth, moved back to frame 0 and looked up there, where frame 0
    saw that surface point), Lucas-Kanade finds each frame-0 point's
    residual offset between the warped view and frame t (both locally
    normalised), the offsets are lifted with frame t's depth, and the
    motion is re-fit to the frame-0 points (Kabsch on a shrinking inlier
    set). The registration counts when at least `reanchor_min_support` of
    the frame-0 points expected in view are inliers: a video whose object
    jumps (an implausible flip) cannot be registered, while a hand that
    covers part of the object only removes points from view.
    """
    num_frames = motions.shape[0]
    valid = np.asarray(valid, dtype=bool)
    refined = motions.copy()
    refined_valid = np.zeros(num_frames, dtype=bool)
    refined_valid[0] = True
    num_points = np.zeros(num_frames, dtype=np.int64)
    support = np.full(num_frames, np.nan)
    support[0] = 1.0
    residuals = np.full(num_frames, np.nan)
    residuals[0] = 0.0
    methods = ["identity"]
    registration = _FrameRegistration(gray_frames, object_depth, masks,
                                      intrinsics, p_C0_points, config)
    last_registered = 0
    surface_0 = _object_surface(object_depth[0], masks[0], intrinsics)
    for frame in range(1, num_frames):
        # Starts, best first: the previous registration carried by the
        # flow's own step; by its velocity; held still; the flow's fit.
        previous_ok = refined_valid[frame - 1]
        # Starts are made only when the ones before them fail to register
        # (the surface alignment is an ICP: most frames never need it).
        def aligned_from(X_from, frame=frame):
            """X_from moved by aligning the object's visible surfaces."""
            if surface_0 is None:
                return None
            surface_t = _object_surface(object_depth[frame], masks[frame],
                                        intrinsics)
            if surface_t is None:
                return None
            return _surface_aligned_start(X_from, surface_0, surface_t)

        starts = []
        if (not previous_ok and frame - last_registered
                <= config.reanchor_max_gap_frames):
            # After an occlusion gap the chained tracks are gone: start
            # again from the last registered motion, moved so the object's
            # surfaces align, or held.
            held = refined[last_registered]
            starts.append(lambda held=held: aligned_from(held))
            starts.append(lambda held=held: held.copy())
        if valid[frame] and valid[frame - 1] and previous_ok:
            starts.append(lambda: refined[frame - 1] @ inverse_rigid(
                motions[frame - 1]) @ motions[frame])
        if previous_ok:
            if frame >= 2 and refined_valid[frame - 2]:
                starts.append(lambda: refined[frame - 1] @ inverse_rigid(
                    refined[frame - 2]) @ refined[frame - 1])
            starts.append(lambda: refined[frame - 1].copy())
        if valid[frame]:
            starts.append(lambda: motions[frame].copy())
        if previous_ok:
            # Last: the previous registration moved by aligning the
            # object's surfaces (where it moved fast, the chained tracks
            # and the velocity are centimetres off).
            starts.append(lambda: aligned_from(refined[frame - 1]))
        if not starts:
            methods.append("failed")
            refined[frame] = refined[frame - 1]
            continue
        answer = None
        for make_start in starts:
            start = make_start()
            if start is None:
                continue
            answer = registration.register(frame, start)
            if answer is not None:
                break
        if answer is not None:
            X, inliers, share, rms = answer
            refined[frame] = X
            refined_valid[frame] = True
            num_points[frame] = inliers
            support[frame] = share
            residuals[frame] = rms
            methods.append("reanchored" if valid[frame] else "recovered")
            last_registered = frame
        elif valid[frame] and not config.reanchor_required:
            refined_valid[frame] = True
            methods.append("flow")
            last_registered = frame
        elif refined_valid[frame - 1] and _unchanged_in_view(
                object_depth, masks, last_registered, frame, config):
            # The same mask and depth as where it was last registered: it
            # has not moved (appearance registration of a small object is
            # fragile to the video's per-frame noise; what it sees is not).
            refined[frame] = refined[last_registered]
            refined_valid[frame] = True
            support[frame] = support[last_registered]
            methods.append("static")
        else:
            refined[frame] = motions[frame] if valid[frame] else (
                refined[frame - 1])
            methods.append("unconfirmed" if valid[frame] else "failed")
    _bridge_gaps(refined, refined_valid, methods, config, masks,
                 intrinsics, p_C0_points)
    _hold_vanished_tail(refined, refined_valid, methods, config, masks)
    return ReanchoredMotions(refined, refined_valid, num_points, support,
                             residuals, tuple(methods))


def _unchanged_in_view(object_depth: np.ndarray, masks: np.ndarray,
                       reference: int, frame: int,
                       config: FlowGroundingConfig) -> bool:
    """Whether the object's mask in `frame` overlaps the one in
    `reference` by at least reanchor_static_min_iou and its depth on the
    overlap differs by at most reanchor_static_max_depth_change_m (median):
    then it has not moved between them, to about a pixel and a few mm."""
    if config.reanchor_static_min_iou <= 0:
        return False
    a, b = masks[reference], masks[frame]
    union = np.count_nonzero(a | b)
    both = a & b
    if union == 0 or np.count_nonzero(both) < config.min_visible_points:
        return False
    if np.count_nonzero(both) / union < config.reanchor_static_min_iou:
        return False
    change = np.abs(object_depth[frame][both] - object_depth[reference][both])
    change = change[np.isfinite(change)]
    return bool(change.size >= config.min_visible_points and float(
        np.median(change)) <= config.reanchor_static_max_depth_change_m)


def _object_surface(object_depth_t: np.ndarray, mask_t: np.ndarray,
                    intrinsics: CameraIntrinsics, max_points: int = 1500):
    """The object's visible surface in one frame (camera frame), at most
    `max_points` of it evenly chosen, or None where under 20 pixels."""
    rows, columns = np.nonzero(mask_t & np.isfinite(object_depth_t))
    if rows.size < 20:
        return None
    step = max(1, rows.size // max_points)
    rows, columns = rows[::step], columns[::step]
    pixels = np.stack([columns, rows], axis=1).astype(np.float64)
    return lift_pixels(pixels, object_depth_t[rows, columns], intrinsics)


def _surface_aligned_start(X_held: np.ndarray, surface_0: np.ndarray,
                           surface_t: np.ndarray, iterations: int = 12):
    """A start for re-acquiring the object after a gap: X_held moved by a
    trimmed ICP of frame 0's visible surface onto frame t's.

    Both surfaces are what the camera saw of the object, so where it
    turned little they overlap and their alignment is the motion to a few
    millimetres; the registration against frame 0 then refines it (and
    refuses it, where the alignment is wrong).
    """
    source = _transform_points(X_held, surface_0)
    correction = np.eye(4)
    correction[:3, 3] = surface_t.mean(axis=0) - source.mean(axis=0)
    tree = cKDTree(surface_t)
    for iteration in range(iterations):
        moved = _transform_points(correction, source)
        distance, index = tree.query(moved)
        keep = distance <= (0.02 if iteration < 4 else 0.008)
        if np.count_nonzero(keep) < 10:
            return None
        R, p = kabsch(moved[keep], surface_t[index[keep]])
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = R, p
        correction = step @ correction
    return correction @ X_held


def _interpolate_motion(X_a: np.ndarray, X_b: np.ndarray, s: float):
    """The motion a fraction s of the way from X_a to X_b (slerp, and a
    straight line: end velocities from single frames are too noisy to
    bend it usefully)."""
    relative = Rotation.from_matrix(X_a[:3, :3].T @ X_b[:3, :3]).as_rotvec()
    X = np.eye(4)
    X[:3, :3] = X_a[:3, :3] @ Rotation.from_rotvec(s * relative).as_matrix()
    X[:3, 3] = (1.0 - s) * X_a[:3, 3] + s * X_b[:3, 3]
    return X


def _hold_vanished_tail(motions: np.ndarray, valid: np.ndarray,
                        methods: list, config: FlowGroundingConfig,
                        masks: np.ndarray) -> None:
    """Holds the last registered motion over a final run of frames in
    which the object has vanished from view, in place (see
    FlowGroundingConfig.reanchor_tail_min_valid_fraction). Its frames
    become valid and "held"; an object still in view whose fit fails, one
    that vanishes early in the video or one hidden while it still moves
    stays invalid."""
    if config.reanchor_tail_min_valid_fraction <= 0 or valid[-1]:
        return
    registered = np.flatnonzero(valid)
    if registered.size == 0:
        return
    last = int(registered[-1])
    T = valid.shape[0]
    if (last + 1) < config.reanchor_tail_min_valid_fraction * T or (
            np.count_nonzero(valid[:last + 1])
            < config.reanchor_tail_min_valid_fraction * T):
        return
    previous = registered[-3] if registered.size >= 3 else registered[0]
    speed = float(np.linalg.norm(motions[last][:3, 3]
                                 - motions[previous][:3, 3])) / max(
        last - int(previous), 1)
    if speed > config.reanchor_tail_max_speed_m_per_frame:
        return
    area_0 = np.count_nonzero(masks[0])
    if area_0 == 0:
        return
    if any(np.count_nonzero(masks[frame])
           >= config.reanchor_tail_max_area_fraction * area_0
           for frame in range(last + 1, T)):
        return
    for frame in range(last + 1, T):
        motions[frame] = motions[last]
        valid[frame] = True
        methods[frame] = "held"


def _bridge_gaps(motions: np.ndarray, valid: np.ndarray, methods: list,
                 config: FlowGroundingConfig, masks: np.ndarray,
                 intrinsics: CameraIntrinsics,
                 p_C0_points: np.ndarray) -> None:
    """Interpolates the motion across plausible occlusion gaps, in place.

    A run of invalid frames between two valid ones, at most
    `reanchor_max_gap_frames` long, across which the object turned at most
    `reanchor_gap_max_rotation_deg` and moved at most
    `reanchor_gap_max_speed_m_per_frame` per frame, and in each of whose
    frames the object's mask is where the interpolation puts it and keeps
    most of its area (see the config), becomes valid and "interpolated". A
    flip, a jump or an object that vanishes (through its support) is not
    bridged: its frames stay invalid for the switching rule.
    """
    if config.reanchor_max_gap_frames <= 0:
        return
    margin = config.reanchor_gap_mask_margin_px
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    height, width = masks.shape[1:3]
    registered = np.flatnonzero(valid)
    for before, after in zip(registered[:-1], registered[1:]):
        gap = int(after - before)
        if gap <= 1 or gap - 1 > config.reanchor_max_gap_frames:
            continue
        X_a, X_b = motions[before], motions[after]
        turn = math.degrees(float(rotation_angle(X_a[:3, :3].T
                                                 @ X_b[:3, :3])))
        speed = float(np.linalg.norm(X_b[:3, 3] - X_a[:3, 3])) / gap
        if (turn > config.reanchor_gap_max_rotation_deg
                or speed > config.reanchor_gap_max_speed_m_per_frame):
            continue
        bridged = {}
        area = 0.5 * (np.count_nonzero(masks[before])
                      + np.count_nonzero(masks[after]))
        for frame in range(before + 1, after):
            if (np.count_nonzero(masks[frame])
                    < config.reanchor_gap_min_area_fraction * area):
                bridged = None
                break
            X = _interpolate_motion(X_a, X_b, (frame - before) / gap)
            pixels = np.round(_project(_transform_points(X, p_C0_points),
                                       intrinsics)).astype(np.int64)
            inside = ((pixels[:, 0] >= 0) & (pixels[:, 0] < width)
                      & (pixels[:, 1] >= 0) & (pixels[:, 1] < height))
            grown = cv2.dilate(masks[frame].astype(np.uint8), kernel) > 0
            seen = np.count_nonzero(grown[pixels[inside, 1],
                                          pixels[inside, 0]])
            if seen < config.reanchor_gap_min_seen * len(p_C0_points):
                bridged = None
                break
            bridged[frame] = X
        if not bridged:
            continue
        for frame, X in bridged.items():
            motions[frame] = X
            valid[frame] = True
            methods[frame] = "interpolated"


def motion_interval_from_tracks(tracks_px: np.ndarray,
                                visibility: np.ndarray, *,
                                baseline_steps: int = 3,
                                mad_factor: float = 6.0,
                                consecutive_steps: int = 3,
                                min_threshold_px: float = 0.5):
    """(onset, end) video frames of the object's motion from 2D tracks.

    NovaPlan's motion onset (interop 7.3): per step, the 90th percentile
    of the visible points' displacement; the threshold is the median of
    the first `baseline_steps` steps plus mad_factor x 1.4826 x their
    MAD (at least `min_threshold_px`: three quiet steps have a MAD of
    almost nothing); the onset is the frame before the first run of
    `consecutive_steps` steps above it (the last frame at rest), the end
    the frame after the last such run. None when the object never moves.
    """
    tracks = np.asarray(tracks_px, dtype=np.float64)
    visible = np.asarray(visibility, dtype=bool)
    if tracks.shape[0] < baseline_steps + consecutive_steps + 1:
        return None
    steps = np.linalg.norm(tracks[1:] - tracks[:-1], axis=2)
    both = visible[1:] & visible[:-1] & np.isfinite(steps)
    per_step = np.full(steps.shape[0], np.nan)
    for k in range(steps.shape[0]):
        if np.any(both[k]):
            per_step[k] = np.percentile(steps[k, both[k]], 90)
    baseline = per_step[:baseline_steps]
    baseline = baseline[np.isfinite(baseline)]
    if baseline.size == 0:
        return None
    median = float(np.median(baseline))
    mad = float(np.median(np.abs(baseline - median)))
    threshold = max(median + mad_factor * 1.4826 * mad, min_threshold_px)
    with np.errstate(invalid="ignore"):
        above = per_step > threshold
    runs = [k for k in range(above.size - consecutive_steps + 1)
            if np.all(above[k:k + consecutive_steps])]
    if not runs:
        return None
    onset = runs[0]
    end = runs[-1] + consecutive_steps
    return int(onset), int(min(end, tracks.shape[0] - 1))


def _trim_static(motions: np.ndarray, valid_frames: np.ndarray,
                 config: FlowGroundingConfig):
    """(first, last) video frames of the carry: the static lead-in and tail
    (within static_translation_m and static_rotation_deg of the first and
    last pose) are cut, keeping one static frame at each end."""
    frames = np.asarray(valid_frames, dtype=np.int64)
    translation_limit = config.static_translation_m
    rotation_limit = math.radians(config.static_rotation_deg)

    def moved(X_a, X_b):
        step = X_a @ inverse_rigid(X_b)
        return (np.linalg.norm(step[:3, 3]) > translation_limit
                or float(rotation_angle(step[:3, :3])) > rotation_limit)

    first_index = 0
    for index in range(1, frames.size):
        if moved(motions[index], motions[0]):
            first_index = max(index - 1, 0)
            break
    else:
        return int(frames[0]), int(frames[-1])
    last_index = frames.size - 1
    for index in range(frames.size - 2, -1, -1):
        if moved(motions[index], motions[-1]):
            last_index = min(index + 1, frames.size - 1)
            break
    return int(frames[first_index]), int(frames[last_index])


# ---------------------------------------------------------------------------
# Stage 6: grasp selection.


@dc.dataclass(frozen=True)
class GraspChoice:
    """The selected grasp, or why none works."""

    success: bool
    reason: str
    X_OE: RigidTransform | None = None
    width: float = 0.0
    pregrasp_opening: float = 0.0
    score: float = 0.0
    candidates_checked: int = 0
    rejections: tuple = ()


def _gripper_corners_E(opening: float, config: FlowGroundingConfig):
    """The fingers' outer corners in E (8 x 3), for the support check."""
    outer = opening / 2.0 + config.finger_thickness_m
    half_x = config.pad_width_m / 2.0
    return np.array([[x, y, z] for x in (-half_x, half_x)
                     for y in (-outer, outer)
                     for z in (config.fingertip_ahead_of_tcp_m,
                               -config.palm_behind_tcp_m)])


def count_points_in_gripper(points_E: np.ndarray, opening: float,
                            config: FlowGroundingConfig) -> int:
    """Points (N x 3, in the TCP frame E) inside the gripper's boxes.

    The boxes: two fingers beside the pads (from the fingertips to the
    housing, `opening` apart), the housing, and the wrist behind it out to
    `wrist_clearance_m`. The space between the pads is free (the object).
    """
    if points_E.shape[0] == 0:
        return 0
    x = np.abs(points_E[:, 0])
    y = np.abs(points_E[:, 1])
    z = points_E[:, 2]
    inner = opening / 2.0
    outer = inner + config.finger_thickness_m
    in_fingers = ((x <= config.pad_width_m / 2.0) & (y >= inner)
                  & (y <= outer) & (z >= -config.palm_behind_tcp_m)
                  & (z <= config.fingertip_ahead_of_tcp_m))
    palm_y = max(config.palm_half_width_y_m, outer)
    in_palm = ((x <= config.palm_half_width_x_m) & (y <= palm_y)
               & (z < -config.palm_behind_tcp_m)
               & (z >= -config.palm_behind_tcp_m - config.wrist_clearance_m))
    return int(np.count_nonzero(in_fingers | in_palm))


def complete_top_only_cloud(object_points_W: np.ndarray,
                            scene_points_W: np.ndarray,
                            config: FlowGroundingConfig):
    """(points, what was done) for an object the camera sees only the
    top of.

    A block low in an open drawer shows the camera its top face alone (the
    drawer's front hides its sides): a flat horizontal patch, on which no
    two points face each other and every surface normal points up, so no
    grasp can be proposed. An object resting on a support fills the space
    under its visible top (or that space is hidden from the camera), so
    such a patch is extruded straight down, by top_only_extrusion_m or to
    the support if that is nearer, in steps of top_only_step_m: its
    sides then stand where the fingers will meet them. A patch counts as
    flat when its height (1st-99th percentile) is at most
    top_only_max_height_m and at most a third of its smaller horizontal
    extent. Anything else is returned as it is, with "" for what was done.
    """
    points = np.asarray(object_points_W, dtype=np.float64)
    if config.top_only_extrusion_m <= 0 or points.shape[0] < 20:
        return points, ""
    low, high = np.percentile(points, [1.0, 99.0], axis=0)
    height = float(high[2] - low[2])
    horizontal = points[:, :2] - points[:, :2].mean(axis=0)
    # The patch's extents along its own principal axes (a yawed block).
    _, _, axes = np.linalg.svd(horizontal, full_matrices=False)
    along = horizontal @ axes.T
    spans = np.percentile(along, 99.0, axis=0) - np.percentile(
        along, 1.0, axis=0)
    if height > config.top_only_max_height_m or height > min(spans) / 3.0:
        return points, ""
    top = float(low[2])
    depth = config.top_only_extrusion_m
    support = estimate_support_height(points, scene_points_W)
    if support < top - config.top_only_step_m:
        # (Without a support in view the estimate is the patch itself:
        # then only the extrusion's own bound applies.)
        depth = min(depth, top - support - 0.002)
    if depth <= config.top_only_step_m:
        return points, ""
    steps = np.arange(1, int(depth / config.top_only_step_m) + 1)
    below = points[np.newaxis] - np.outer(
        steps * config.top_only_step_m, [0.0, 0.0, 1.0])[:, np.newaxis]
    return np.vstack([points, below.reshape(-1, 3)]), (
        f"seen from the top only (a patch {height * 1000:.0f} mm high, "
        f"{spans[0] * 1000:.0f} x {spans[1] * 1000:.0f} mm): extruded "
        f"{depth * 1000:.0f} mm down")


def estimate_support_height(object_points_W: np.ndarray,
                            scene_points_W: np.ndarray) -> float:
    """The height of the surface the object stands on (world z, m).

    The median height of the scene in a ring around the object's footprint
    (2 to 12 cm beyond its extent), where the support shows; the object's
    lowest point when the ring is empty.
    """
    centre = np.median(object_points_W[:, :2], axis=0)
    extent = float(np.max(np.linalg.norm(object_points_W[:, :2] - centre,
                                         axis=1)))
    if scene_points_W.shape[0]:
        distance = np.linalg.norm(scene_points_W[:, :2] - centre, axis=1)
        ring = ((distance > extent + 0.02) & (distance < extent + 0.12)
                & (scene_points_W[:, 2] < np.min(object_points_W[:, 2])
                   + 0.02))
        if np.count_nonzero(ring) >= 20:
            return float(np.median(scene_points_W[ring, 2]))
    return float(np.percentile(object_points_W[:, 2], 1))


def _approach_tilt(X_WE: RigidTransform) -> float:
    """Angle (rad) between the TCP's approach axis and straight down."""
    z_E = X_WE.rotation().matrix()[:, 2]
    return float(math.acos(np.clip(-z_E[2], -1.0, 1.0)))


def check_pose_sequence(poses, openings, scene_tree, scene_points_W,
                        support_height: float, config: FlowGroundingConfig,
                        arm_model=None, check_collisions=None) -> str:
    """'' when the arm can follow the TCP poses, else the reason.

    `openings[k]` is the gripper opening at pose k (for the boxes);
    `check_collisions[k]` whether pose k is checked against the scene
    (default all). See `check_grasp_along_path` for the checks.
    """
    shoulder = np.asarray(config.arm_shoulder_W, dtype=np.float64)
    max_tilt = math.radians(config.max_approach_tilt_deg)
    radius = float(np.linalg.norm([
        config.palm_behind_tcp_m + config.wrist_clearance_m,
        config.max_opening_m / 2 + config.finger_thickness_m,
        config.palm_half_width_x_m]))
    for k, (X_WE, opening) in enumerate(zip(poses, openings)):
        tilt = _approach_tilt(X_WE)
        if tilt > max_tilt + 1e-9:
            return (f"pose {k}: approach axis {math.degrees(tilt):.0f} deg "
                    f"from straight down (limit "
                    f"{config.max_approach_tilt_deg:.0f} deg)")
        corners_W = X_WE.multiply(_gripper_corners_E(opening, config).T).T
        lowest = float(np.min(corners_W[:, 2]))
        if lowest < support_height + config.min_support_clearance_m:
            return (f"pose {k}: the gripper reaches "
                    f"{1000 * (support_height - lowest):.0f} mm below the "
                    f"support (clearance "
                    f"{1000 * config.min_support_clearance_m:.0f} mm)")
        p = X_WE.translation()
        reach = float(np.linalg.norm(p - shoulder))
        if reach > config.reach_max_m:
            return (f"pose {k}: the TCP is {reach:.2f} m from the shoulder "
                    f"(reach {config.reach_max_m:.2f} m)")
        if float(np.linalg.norm(p[:2] - shoulder[:2])) < config.reach_min_m:
            return (f"pose {k}: the TCP is within {config.reach_min_m:.2f} "
                    f"m of the arm's base axis")
        if scene_tree is not None and (check_collisions is None
                                       or check_collisions[k]):
            nearby = scene_tree.query_ball_point(p, radius)
            if nearby:
                points_E = X_WE.inverse().multiply(
                    scene_points_W[nearby].T).T
                count = count_points_in_gripper(points_E, opening, config)
                if count > config.max_colliding_points:
                    return (f"pose {k}: the gripper collides with {count} "
                            f"scene points")
    if arm_model is not None:
        from novaplan_drake.diff_ik_source import solve_pose_ik
        stride = max(int(config.ik_stride), 1)
        indices = sorted(set(range(0, len(poses), stride))
                         | {len(poses) - 1})
        q_previous = _Q_NOMINAL.copy()
        if q_previous.size != arm_model.num_joints:
            q_previous = np.zeros(arm_model.num_joints)
        for count, k in enumerate(indices):
            q = solve_pose_ik(arm_model, poses[k], q_previous)
            if q is None:
                return f"pose {k}: no inverse-kinematics solution"
            if k == 0 and config.check_first_pose_strictly:
                why = _first_pose_unreachable(arm_model, poses[0], q,
                                              q_previous)
                if why:
                    return why
            step = float(np.max(np.abs(q - q_previous)))
            if count > 0 and step > config.max_ik_joint_step_rad:
                return (f"pose {k}: the arm would swing a joint by "
                        f"{step:.2f} rad between path samples")
            q_previous = q
    return ""


def _first_pose_unreachable(arm_model, X_WE: RigidTransform, q_loose,
                            q_guess) -> str:
    """'' when the motion source's IK of the first pose (TransitConfig's
    tolerances, inside the joint limits less its margin) converges from
    the nominal posture or from the path check's looser solution `q_loose`;
    else why not."""
    from novaplan_drake.planning.transit import (
        TransitConfig,
        solve_pose_ik_within_limits,
    )
    transit = TransitConfig()
    lower, upper = arm_model.position_limits()
    lower = lower + transit.joint_limit_margin
    upper = upper - transit.joint_limit_margin
    for seed in (q_guess, q_loose):
        if solve_pose_ik_within_limits(
                arm_model, X_WE, seed, lower, upper,
                transit.ik_position_tolerance,
                transit.ik_rotation_tolerance) is not None:
            return ""
    return (f"pose 0: the motion source cannot reach the first pose "
            f"(inverse kinematics to "
            f"{1000 * transit.ik_position_tolerance:.1f} mm and "
            f"{np.degrees(transit.ik_rotation_tolerance):.1f} deg within "
            f"the joint limits less {transit.joint_limit_margin} rad)")


def _approach_pose(X_WE: RigidTransform, distance: float) -> RigidTransform:
    """X_WE moved `distance` back along its approach axis (TCP -z)."""
    return X_WE.multiply(RigidTransform([0.0, 0.0, -distance]))


def check_grasp_along_path(X_OE: RigidTransform, X_WO_path, width: float,
                           pregrasp_opening: float, scene_tree,
                           scene_points_W, support_height: float,
                           config: FlowGroundingConfig,
                           arm_model=None) -> str:
    """'' when the grasp works along the whole object path, else why.

    The poses: the pre-grasp (approach_distance_m back along the approach
    axis), the grasp, every carried pose X_WO(t) X_OE, and the retreat
    from the last. Each must have its approach axis within
    max_approach_tilt_deg of straight down (the FR3's comfortable wrist),
    keep the gripper's fingers above the support, keep the TCP within the
    arm's reach (and, with an arm model, have an inverse-kinematics
    solution without a joint swinging between samples), and keep the
    gripper's boxes clear of the scene cloud. The scene check covers the
    approach and the first carried poses, where the scene is as observed;
    later in the carry the object may be set down onto another one (the
    video's own business), so only the support and reach are checked there.
    """
    X_WE_grasp = X_WO_path[0].multiply(X_OE)
    poses = [_approach_pose(X_WE_grasp, config.approach_distance_m),
             _approach_pose(X_WE_grasp, 0.5 * config.approach_distance_m),
             X_WE_grasp]
    openings = [pregrasp_opening] * 3
    collide = [True] * 3
    for index, X_WO in enumerate(X_WO_path[1:]):
        poses.append(X_WO.multiply(X_OE))
        openings.append(width)
        # While the object is near where it was seen, the scene around it
        # is the observed one.
        near_start = np.linalg.norm(
            X_WO.translation() - X_WO_path[0].translation()) < 0.03
        collide.append(bool(near_start))
    poses.append(_approach_pose(poses[-1], config.retreat_distance_m))
    openings.append(pregrasp_opening)
    collide.append(False)
    return check_pose_sequence(poses, openings, scene_tree, scene_points_W,
                               support_height, config, arm_model, collide)


def set_down_correction(object_points_W: np.ndarray,
                        obstacles_W: np.ndarray, X_WO_path,
                        bottom_height: float,
                        config: FlowGroundingConfig):
    """(X_WO_path, summary): the path raised where it would end with the
    object inside what it is set on, else unchanged.

    The object's final footprint is its observed cloud moved to the path's
    end, binned in `set_down_cell_m` cells; a cell is covered where the
    observation (`obstacles_W`, the scene less the object) has a point in it
    above the object's final bottom (`bottom_height` at the start, moved
    with the path) by more than `set_down_tolerance_m` and below its final
    top. With at least `set_down_min_cover` of the footprint's interior
    cells covered (those whose four neighbours are in it), the
    surface is their points' median height, and the path is raised by how
    far the bottom is under it plus `set_down_clearance_m`, in proportion
    to the carry's horizontal progress (the start stays where it is). A peg
    over its hole, a handle around a rack's arm, or an object set down
    from above cover few cells and are left alone.
    """
    summary = {"raised_m": 0.0}
    tolerance = config.set_down_tolerance_m
    if (tolerance < 0 or len(X_WO_path) < 2 or object_points_W.shape[0] == 0
            or obstacles_W.shape[0] == 0):
        return X_WO_path, summary
    X_WO0, X_WO_end = X_WO_path[0], X_WO_path[-1]
    turn = (X_WO0.rotation().inverse() @ X_WO_end.rotation()).ToAngleAxis()
    if math.degrees(turn.angle()) > config.set_down_max_turn_deg:
        summary["skipped"] = "the path turns the object"
        return X_WO_path, summary
    X_end_start = X_WO_end.multiply(X_WO0.inverse())
    final_W = X_end_start.multiply(object_points_W.T).T
    rise = X_WO_end.translation()[2] - X_WO0.translation()[2]
    bottom = bottom_height + rise
    top = float(np.max(final_W[:, 2]))
    cell = config.set_down_cell_m
    cells_of_object = {tuple(c) for c in np.floor(
        final_W[:, :2] / cell).astype(np.int64)}
    # The footprint's interior: cells whose four neighbours are in it too.
    # A boundary cell also holds what is just beside the object (a board's
    # top around the hole its peg goes into).
    footprint = {(i, j) for i, j in cells_of_object
                 if {(i + 1, j), (i - 1, j), (i, j + 1),
                     (i, j - 1)} <= cells_of_object}
    between = ((obstacles_W[:, 2] > bottom + tolerance)
               & (obstacles_W[:, 2] < top))
    inside = obstacles_W[between]
    summary.update(bottom_m=bottom, cells=len(footprint))
    if inside.shape[0] == 0 or not footprint:
        summary["covered_cells"] = 0
        return X_WO_path, summary
    cells = np.floor(inside[:, :2] / cell).astype(np.int64)
    in_footprint = np.array([tuple(c) in footprint for c in cells])
    covered = {tuple(c) for c in cells[in_footprint]}
    summary["covered_cells"] = len(covered)
    if len(covered) < config.set_down_min_cover * len(footprint):
        return X_WO_path, summary
    surface = float(np.median(inside[in_footprint, 2]))
    raise_m = surface - bottom + config.set_down_clearance_m
    summary.update(surface_m=surface, raised_m=raise_m)
    start_xy = X_WO0.translation()[:2]
    travel = float(np.linalg.norm(X_WO_end.translation()[:2] - start_xy))
    raised = []
    for index, X_WO in enumerate(X_WO_path):
        if travel > 0.02:
            progress = float(np.linalg.norm(X_WO.translation()[:2]
                                            - start_xy)) / travel
        else:
            progress = index / (len(X_WO_path) - 1)
        raised.append(RigidTransform(
            X_WO.rotation(), X_WO.translation()
            + [0.0, 0.0, raise_m * min(progress, 1.0)]))
    return raised, summary


def carry_obstacles(object_points_W: np.ndarray, obstacles_W: np.ndarray,
                    X_WO_start: RigidTransform, X_WO_end: RigidTransform,
                    config: FlowGroundingConfig) -> np.ndarray:
    """The obstacles the gripper must also miss while it carries the object
    to where the path ends.

    The observed obstacles beside the object at its goal, at the heights
    it occupies there (a bin's walls, the rack's arm beside a mug): not
    what lies below its final bottom (what it is set on, whatever the
    placement's offset: the fingers reach at most a fingertip below the
    object, and the first check covers the start), nor what is within
    `carry_exclusion_m` of its final cloud (a rack's arm through a
    handle).
    """
    if obstacles_W.shape[0] == 0 or object_points_W.shape[0] == 0:
        return obstacles_W
    X_end_start = X_WO_end.multiply(X_WO_start.inverse())
    final_W = X_end_start.multiply(object_points_W.T).T
    under = obstacles_W[:, 2] <= (np.min(final_W[:, 2])
                                  + config.carry_exclusion_m)
    distance, _ = cKDTree(final_W).query(obstacles_W, k=1)
    return obstacles_W[~under & (distance > config.carry_exclusion_m)]


def check_carry_collisions(X_OE: RigidTransform, X_WO_path, width: float,
                           carry_tree, carry_points_W,
                           config: FlowGroundingConfig) -> str:
    """'' when the closed gripper misses `carry_points_W` (see
    carry_obstacles) at every carried pose away from the start, else why.
    """
    if carry_tree is None:
        return ""
    radius = float(np.linalg.norm([
        config.palm_behind_tcp_m + config.wrist_clearance_m,
        width / 2 + config.finger_thickness_m, config.palm_half_width_x_m]))
    for k, X_WO in enumerate(X_WO_path[1:], start=1):
        if np.linalg.norm(X_WO.translation()
                          - X_WO_path[0].translation()) < 0.03:
            continue  # the first check covered it, against everything
        X_WE = X_WO.multiply(X_OE)
        nearby = carry_tree.query_ball_point(X_WE.translation(), radius)
        if nearby:
            points_E = X_WE.inverse().multiply(carry_points_W[nearby].T).T
            count = count_points_in_gripper(points_E, width, config)
            if count > config.max_colliding_points:
                return (f"carried pose {k}: the gripper sweeps through "
                        f"{count} scene points")
    return ""


def observation_object_cloud(observation: Observation,
                             object_mask_video: np.ndarray) -> np.ndarray:
    """The track object's points in the world, from the REAL depth.

    Frame 0 of the video reproduces the observation, so its object mask
    (resized to the observation's grid) marks the object's pixels there.
    """
    intrinsics = observation.intrinsics
    mask = _resize_nearest(object_mask_video.astype(np.uint8),
                           intrinsics.width, intrinsics.height).astype(bool)
    mask = erode_masks(mask[np.newaxis], 1)[0]
    p_C = depth_image_to_point_cloud(observation.depth, intrinsics,
                                     mask=mask)
    if p_C.shape[0] == 0:
        return p_C
    return observation.X_WC.multiply(p_C.T).T


def observation_scene_cloud(observation: Observation, centre_W: np.ndarray,
                            radius: float, voxel: float,
                            stride: int = 2) -> np.ndarray:
    """The observation's depth as world points within `radius` of centre."""
    p_C = depth_image_to_point_cloud(observation.depth,
                                     observation.intrinsics, stride=stride)
    if p_C.shape[0] == 0:
        return p_C
    p_W = observation.X_WC.multiply(p_C.T).T
    p_W = p_W[np.linalg.norm(p_W - centre_W, axis=1) < radius]
    return _voxel_downsample(p_W, voxel)


def support_height(object_points_W: np.ndarray, scene_points_W: np.ndarray,
                   config: FlowGroundingConfig) -> float:
    """config.support_height_m, or estimate_support_height's."""
    if config.support_height_m is not None:
        return config.support_height_m
    return estimate_support_height(object_points_W, scene_points_W)


def scene_less_object(object_points_W: np.ndarray,
                      scene_points_W: np.ndarray,
                      config: FlowGroundingConfig) -> np.ndarray:
    """The scene points farther than object_exclusion_m from the object's
    cloud: those on the object move with it, they are not obstacles."""
    if scene_points_W.shape[0] == 0 or object_points_W.shape[0] == 0:
        return scene_points_W
    distance, _ = cKDTree(object_points_W).query(scene_points_W, k=1)
    return scene_points_W[distance > config.object_exclusion_m]


def check_hold_across_middle(X_WE: RigidTransform, object_points_W,
                             config: FlowGroundingConfig) -> str:
    """'' when the fingertips of a gripper at X_WE reach past the middle
    of the object's points along its approach axis (the pads then hold
    the object across its middle), else why."""
    if object_points_W.shape[0] == 0:
        return ""
    z_E = X_WE.inverse().multiply(object_points_W.T)[2]
    middle = 0.5 * (float(np.min(z_E)) + float(np.max(z_E)))
    short = middle - config.fingertip_ahead_of_tcp_m
    if short <= 0.0:
        return ""
    return (f"the fingertips end {1000 * short:.0f} mm short of the "
            f"object's middle (held by its top, it may swing out)")


def select_grasp(object_points_W: np.ndarray, scene_points_W: np.ndarray,
                 X_WO_path, proposer, config: FlowGroundingConfig,
                 arm_model=None, seconds: dict | None = None,
                 carry_sweep: bool = True,
                 face_axes_W=None,
                 hold_across_middle: bool = False) -> GraspChoice:
    """The best grasp that works along the whole object path.

    The proposer's candidates (best first), each also tried turned half a
    turn about its approach axis (the gripper is symmetric, and the turn
    may suit the wrist better), are checked with check_grasp_along_path;
    the first that passes is taken. With `face_axes_W` (an insertion's:
    face_axes' (centre, axes) of the object seen from above), each
    candidate turned to approach straight down and close across two faces
    about that centre (across_faces) is tried before them all, and of the
    rest those that close level across faces (closes_across_faces, within
    `insert_grasp_alignment_deg`) come first. The first
    `max_grasp_candidates` are checked; only when none of them works are
    the proposer's next ones, up to `max_grasp_candidates_fallback`. With
    `hold_across_middle`, a grasp that holds the object only above its
    middle is rejected (check_hold_across_middle).
    """
    X_WO0 = X_WO_path[0]
    first_round = config.max_grasp_candidates
    with _Stopwatch(seconds, "backend_grasp"):
        candidates = list(proposer.propose_grasps(
            object_points_W, scene_points_W, X_FO=X_WO0,
            max_grasps=max(first_round,
                           config.max_grasp_candidates_fallback)))
    if not candidates:
        return GraspChoice(False, "the grasp proposer found no grasp on the "
                                  "object's points")
    head = candidates[:first_round]
    if face_axes_W is not None:
        head = _across_faces(head, X_WO0, face_axes_W) + head
    rest = candidates[first_round:]
    rounds = [list(enumerate(head)),
              [(len(head) + k, c) for k, c in enumerate(rest)]]
    support = support_height(object_points_W, scene_points_W, config)
    obstacles = scene_less_object(object_points_W, scene_points_W, config)
    obstacle_tree = cKDTree(obstacles) if obstacles.shape[0] else None
    carry_points = (carry_obstacles(object_points_W, obstacles, X_WO0,
                                    X_WO_path[-1], config) if carry_sweep
                    else np.zeros((0, 3)))
    carry_tree = cKDTree(carry_points) if carry_points.shape[0] else None
    rejections = []
    half_turn = RigidTransform(RotationMatrix.MakeZRotation(math.pi))
    checked = 0
    for round_candidates in rounds:
        # The geometric checks first, for every candidate (they are cheap);
        # then inverse kinematics, in order of preference: the grasps whose
        # closed fingers also miss what the object is brought beside at its
        # goal (check_carry_collisions), then the others. The sweep
        # prefers, never rejects: its obstacles are the ones seen before the
        # object moved, which the video may move out of the way.
        clean, swept = [], []
        for index, candidate in round_candidates:
            width = float(candidate.opening if candidate.opening is not None
                          else candidate.metadata.get("width", 0.05))
            pregrasp = float(candidate.metadata.get(
                "pregrasp_opening", width + 2 * config.opening_margin_m))
            pregrasp = min(max(pregrasp, width), config.max_opening_m)
            for X_OE in (candidate.X_OG,
                         candidate.X_OG.multiply(half_turn)):
                checked += 1
                why = check_grasp_along_path(
                    X_OE, X_WO_path, width, pregrasp, obstacle_tree,
                    obstacles, support, config, arm_model=None)
                if not why and hold_across_middle:
                    why = check_hold_across_middle(X_WO0.multiply(X_OE),
                                                   object_points_W, config)
                if why:
                    rejections.append(f"grasp {index}: {why}")
                    continue
                sweep = check_carry_collisions(X_OE, X_WO_path, width,
                                               carry_tree, carry_points,
                                               config)
                if sweep:
                    rejections.append(f"grasp {index}: passed over: {sweep}")
                (swept if sweep else clean).append(
                    (index, candidate, X_OE, width, pregrasp, sweep))
        order = clean + swept
        if face_axes_W is not None:
            R_WO0 = X_WO0.rotation()
            order.sort(key=lambda item: not closes_across_faces(
                (R_WO0 @ item[2].rotation()).matrix(), face_axes_W[1],
                config.insert_grasp_alignment_deg))
        for index, candidate, X_OE, width, pregrasp, sweep in order:
            why = "" if arm_model is None else check_grasp_along_path(
                X_OE, X_WO_path, width, pregrasp, None, obstacles, support,
                config, arm_model)
            if why:
                rejections.append(f"grasp {index}: {why}")
                continue
            return GraspChoice(
                True, (f"no grasp's closed fingers miss everything along the "
                       f"carry ({sweep}); the first otherwise valid one"
                       if sweep else ""),
                X_OE=X_OE, width=width, pregrasp_opening=pregrasp,
                score=float(candidate.score), candidates_checked=checked,
                rejections=tuple(rejections))
    if not rejections:
        rejections.append("no candidate")
    return GraspChoice(
        False, f"no reachable, collision-free grasp along the object path "
               f"({len(head) + len(rest)} candidates; first: "
               f"{rejections[0]})",
        candidates_checked=checked, rejections=tuple(rejections))


def _across_faces(candidates, X_WO0: RigidTransform, faces) -> list:
    """The candidates turned by across_faces and moved along their closing
    axis to the faces' centre (the pads close symmetrically about the TCP:
    off the centre, closing pushes the object aside by as much); scores
    and widths kept. `faces` is face_axes' (centre, axes)."""
    centre_xy, axes = faces
    turned = []
    for candidate in candidates:
        X_WE = X_WO0.multiply(candidate.X_OG)
        R_WE = across_faces(X_WE.rotation().matrix(), axes)
        p_WE = X_WE.translation()
        closing = R_WE[:, 1]
        p_WE = p_WE + float(closing[:2] @ (centre_xy - p_WE[:2])) * closing
        turned.append(dc.replace(candidate, X_OG=X_WO0.inverse().multiply(
            RigidTransform(RotationMatrix(R_WE), p_WE))))
    return turned


# ---------------------------------------------------------------------------
# Stage 7: the end-effector path.


@dc.dataclass
class _PathBuilder:
    """Accumulates poses, their times and their video frames (-1: none)."""

    times: list = dc.field(default_factory=list)
    poses: list = dc.field(default_factory=list)
    frames: list = dc.field(default_factory=list)

    def add(self, time_s: float, X_WE: RigidTransform, frame: int = -1):
        if self.times and time_s <= self.times[-1] + 1e-9:
            time_s = self.times[-1] + 1e-3
        self.times.append(float(time_s))
        self.poses.append(X_WE)
        self.frames.append(int(frame))

    def add_segment(self, X_from: RigidTransform, X_to: RigidTransform,
                    duration: float, samples: int):
        """Minimum-jerk samples from X_from (excluded) to X_to."""
        start = self.times[-1]
        quaternion_from = X_from.rotation().ToQuaternion()
        quaternion_to = X_to.rotation().ToQuaternion()
        for k in range(1, samples + 1):
            s = min_jerk(k / samples)
            p = (1 - s) * X_from.translation() + s * X_to.translation()
            R = RotationMatrix(quaternion_from.slerp(s, quaternion_to))
            self.add(start + duration * k / samples, RigidTransform(R, p))


def carry_time_scale(poses, frame_times, config: FlowGroundingConfig):
    """The time scale of the carry: config.time_scale, or slower where the
    video's motion would exceed the configured Cartesian speeds."""
    scale = config.time_scale
    for k in range(len(poses) - 1):
        dt = frame_times[k + 1] - frame_times[k]
        if dt <= 0:
            continue
        X_a, X_b = poses[k], poses[k + 1]
        translation = float(np.linalg.norm(X_b.translation()
                                           - X_a.translation()))
        rotation = float(rotation_angle((X_b.rotation().matrix()
                                         @ X_a.rotation().matrix().T)))
        scale = max(scale, translation / (dt * config.max_translational_speed),
                    rotation / (dt * config.max_rotational_speed))
    return float(scale)


def grasp_carry_path(X_WE_carry, carry_frames, fps: float, grasp: GraspChoice,
                     config: FlowGroundingConfig):
    """(times, X_WE, gripper schedule, path frames, time scale) of a grasp.

    X_WE_carry[k] is the TCP at video frame carry_frames[k]; the first is
    the grasp. Pre-grasp (t = 0, gripper open), approach, dwell while the
    gripper closes, the carry at the video's pace times the time scale,
    dwell while it opens, retreat. A fractional carry frame (a refitted
    insertion's own pace) is no video frame: its path frame is -1.
    """
    X_WE_grasp = X_WE_carry[0]
    X_WE_pre = _approach_pose(X_WE_grasp, config.approach_distance_m)
    frame_times = np.asarray(carry_frames, dtype=np.float64) / fps
    scale = carry_time_scale(X_WE_carry, frame_times, config)
    path = _PathBuilder()
    path.add(0.0, X_WE_pre)
    path.add_segment(X_WE_pre, X_WE_grasp, config.approach_duration_s,
                     config.approach_samples)
    path.frames[-1] = int(carry_frames[0])
    close_time = path.times[-1]
    carry_start = close_time + config.close_duration_s
    path.add(carry_start, X_WE_grasp)
    for k in range(1, len(X_WE_carry)):
        frame = float(carry_frames[k])
        path.add(carry_start + scale * (frame_times[k] - frame_times[0]),
                 X_WE_carry[k], int(frame) if frame.is_integer() else -1)
    open_time = path.times[-1]
    path.add(open_time + config.open_duration_s, X_WE_carry[-1])
    path.add_segment(X_WE_carry[-1],
                     _approach_pose(X_WE_carry[-1],
                                    config.retreat_distance_m),
                     config.retreat_duration_s, 4)
    gripper = GripperSchedule(
        times=np.array([0.0, close_time, open_time]),
        openings=np.array([grasp.pregrasp_opening,
                           config.gripper_closed_opening_m,
                           grasp.pregrasp_opening]))
    return (np.array(path.times), tuple(path.poses), gripper, path.frames,
            scale)


def push_orientation(push_direction_W: np.ndarray) -> RotationMatrix:
    """The TCP pointing down with its x axis along the (horizontal) push."""
    x = np.array([push_direction_W[0], push_direction_W[1], 0.0])
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return RotationMatrix(np.column_stack([x, y, z]))


def straightened_push(p_W_tips: np.ndarray) -> np.ndarray:
    """The fingertip path as one straight push from its first point to
    its last (heights kept): each point moved onto that segment, at its
    progress along it, never going back. A poke is one straight push (what
    the recovery's prompt asks for); the hand flow's fingertip wanders with
    the hand pose's noise and scale: on stacking seed 9 it swept 75 mm out
    and back for a 21 mm push and shoved the green block off the red."""
    p_W_tips = np.asarray(p_W_tips, dtype=np.float64)
    start, end = p_W_tips[0, :2], p_W_tips[-1, :2]
    span = end - start
    length_squared = float(span @ span)
    if length_squared < 1e-12:
        return p_W_tips.copy()
    progress = (p_W_tips[:, :2] - start) @ span / length_squared
    progress = np.clip(np.maximum.accumulate(progress), 0.0, 1.0)
    result = p_W_tips.copy()
    result[:, :2] = start + progress[:, None] * span
    result[-1, :2] = end
    return result


def _object_shift_W(estimate, X_WC: RigidTransform,
                    object_points_W: np.ndarray):
    """How far the object flow moved the object's centroid in the video
    by its last valid frame (world, m), or None without a valid one."""
    if estimate is None or not np.any(estimate.valid[1:]):
        return None
    last = int(np.flatnonzero(estimate.valid)[-1])
    centroid = np.mean(object_points_W, axis=0)
    X_WO = world_body_poses(estimate.motions[[0, last]], X_WC,
                            RigidTransform(centroid))[-1]
    return X_WO.translation() - centroid


def push_onto_object(p_W_tips: np.ndarray, object_points_W: np.ndarray,
                     object_shift_W: np.ndarray | None,
                     config: FlowGroundingConfig):
    """(fingertip path K x 3, summary): the hand flow's push laid onto the
    object the observation shows. Along the push (the object flow's shift
    of the object in the video, or the straightened fingertip path's): from
    `push_contact_gap_m` short of the object's near side (its top face's
    points' 1st percentile along the push) for the object's shift plus
    that gap (the fingertip's own travel where the shift is under
    `push_min_object_shift_m` or unknown); across it, through the top
    face's median; each point at its progress along the straightened
    path, its height kept. The hand flow's fingertip is off by centimetres
    where the hand's scale is (stacking seed 9: its contact 34 mm inside
    the green block, which the approach shoved off the red one); the
    object's own points and motion are not."""
    straight = straightened_push(p_W_tips)
    span = straight[-1, :2] - straight[0, :2]
    hand_travel = float(np.linalg.norm(span))
    shift = (None if object_shift_W is None
             else np.asarray(object_shift_W, dtype=np.float64)[:2])
    from_object = shift is not None and float(np.linalg.norm(shift)) >= \
        config.push_min_object_shift_m
    if from_object:
        direction = shift / np.linalg.norm(shift)
        travel = float(np.linalg.norm(shift)) + config.push_contact_gap_m
    elif hand_travel > 1e-6:
        direction, travel = span / hand_travel, hand_travel
    else:
        return straight, {"source": "fingertip", "reason": "no push"}
    across = np.array([-direction[1], direction[0]])
    # Its top face: the sides the camera sees would pull the middle toward
    # the camera, and a push off the middle turns the object.
    z = object_points_W[:, 2]
    xy = object_points_W[z > float(np.percentile(z, 98)) - 0.01, :2]
    near_side = float(np.percentile(xy @ direction, 1))
    start = ((near_side - config.push_contact_gap_m) * direction
             + float(np.median(xy @ across)) * across)
    progress = (np.ones(len(straight)) if hand_travel <= 1e-6 else
                (straight[:, :2] - straight[0, :2]) @ span / hand_travel ** 2)
    progress[0], progress[-1] = 0.0, 1.0
    result = straight.copy()
    result[:, :2] = start + (progress * travel)[:, None] * direction
    return result, {
        "source": "object_flow" if from_object else "fingertip",
        "travel_m": travel, "fingertip_travel_m": hand_travel,
        "start_moved_m": float(np.linalg.norm(start - straight[0, :2]))}


def push_path(p_W_tips: np.ndarray, tip_frames, fps: float,
              support_height: float, config: FlowGroundingConfig,
              object_bottom: float | None = None):
    """(times, X_WE, gripper, path frames, time scale) of a one-finger push.

    The closed gripper's pushing point F (module notes) follows the
    fingertip path p_W_tips (K x 3 at video frames tip_frames) made one
    straight push (`straightened_push`), set back by the closed fingers'
    half-width along the push and kept high enough that the fingertips
    clear the support. With `object_bottom` (the
    pushed object's lowest visible point, world z) and
    `push_tip_above_object_bottom_m` set, F is lowered so that the
    fingertips run that far above it: low on the face, where a push slides
    the object instead of tipping it. Pre-contact: back along the push and
    up; then down to the first contact; the push; retreat up.
    """
    push = p_W_tips[-1] - p_W_tips[0]
    push[2] = 0.0
    R_WE = push_orientation(push)
    x_push = R_WE.matrix()[:, 0]
    p_W_tips = straightened_push(p_W_tips)
    # F is on the TCP's z axis ahead of the TCP; z points down, so the TCP
    # sits push_point_ahead_of_tcp_m above F.
    p_EF = np.array([0.0, 0.0, config.push_point_ahead_of_tcp_m])
    # F is this far above the fingertips' lowest point.
    tips_below_F = (config.fingertip_ahead_of_tcp_m
                    - config.push_point_ahead_of_tcp_m)
    lowest_F = (support_height + config.min_support_clearance_m
                + tips_below_F)
    low_F = math.inf
    if object_bottom is not None and \
            config.push_tip_above_object_bottom_m is not None:
        low_F = (object_bottom + config.push_tip_above_object_bottom_m
                 + tips_below_F)
    poses = []
    for p_tip in p_W_tips:
        p_F = p_tip - config.push_face_half_width_m * x_push
        p_F[2] = max(min(p_F[2], low_F), lowest_F)
        poses.append(RigidTransform(R_WE, p_F - R_WE.matrix() @ p_EF))
    frame_times = np.asarray(tip_frames, dtype=np.float64) / fps
    scale = carry_time_scale(poses, frame_times, config)
    X_pre = RigidTransform(R_WE, poses[0].translation()
                           - config.push_pre_contact_back_m * x_push
                           + [0.0, 0.0, config.push_pre_contact_up_m])
    X_behind = RigidTransform(R_WE, poses[0].translation()
                              - config.push_pre_contact_back_m * x_push)
    path = _PathBuilder()
    path.add(0.0, X_pre)
    path.add_segment(X_pre, X_behind, config.approach_duration_s,
                     config.approach_samples)
    path.add_segment(X_behind, poses[0], config.approach_duration_s / 2,
                     config.approach_samples // 2 or 1)
    path.frames[-1] = int(tip_frames[0])
    start = path.times[-1]
    for k in range(1, len(poses)):
        path.add(start + scale * (frame_times[k] - frame_times[0]), poses[k],
                 int(tip_frames[k]))
    path.add_segment(poses[-1], RigidTransform(
        R_WE, poses[-1].translation() + [0.0, 0.0,
                                         config.retreat_distance_m]),
        config.retreat_duration_s, 4)
    closed = config.gripper_closed_opening_m
    gripper = GripperSchedule(times=np.array([0.0]),
                              openings=np.array([closed]))
    return np.array(path.times), tuple(path.poses), gripper, path.frames, \
        scale


# ---------------------------------------------------------------------------
# The pipeline.


def _object_flow_stage(video, prompt, intrinsics, masks, object_depth,
                       backends, observation, metric_depth, config, quality,
                       seconds=None):
    """(ObjectMotionEstimate or None, frame-0 points, 2D tracks, reason).

    The 2D tracker's tracks lifted here, or a 3D tracker's tracks (then
    there are no 2D tracks: None)."""
    frame0 = video.frames[0]
    queries = select_query_points(
        frame0, masks[0], config.num_query_points,
        config.query_min_distance_px, config.query_mask_erosion_px,
        quality_level=config.query_quality_level)
    quality["num_query_points"] = int(queries.shape[0])
    if queries.shape[0] < config.min_visible_points:
        return None, None, None, (
            f"only {queries.shape[0]} trackable points on the object's "
            f"eroded frame-0 mask; need at least {config.min_visible_points}")
    tracker = backends.tracker
    tracks = None
    if isinstance(tracker, PointTracker):
        with _Stopwatch(seconds, "backend_tracker"):
            tracks = tracker.track_points(video, queries, 0)
        if tracks.tracks_px.shape[:2] != (video.num_frames,
                                          queries.shape[0]):
            raise GroundingError(
                f"the point tracker returned tracks of shape "
                f"{tracks.tracks_px.shape} for {queries.shape[0]} queries "
                f"in {video.num_frames} frames")
        tracks = visible_only_in_masks(tracks, masks,
                                       config.mask_tolerance_px)
        flow = object_flow_from_tracks(tracks.tracks_px, tracks.visibility,
                                       object_depth, intrinsics)
    elif isinstance(tracker, PointTracker3D):
        depth = DepthResult(depth=metric_depth.astype(np.float32),
                            is_metric=True, intrinsics=intrinsics)
        with _Stopwatch(seconds, "backend_tracker"):
            result = tracker.track_points_3d(
                video, object_prompt=prompt,
                conditioning_observation=observation, depth=depth,
                query_points_px=queries, query_frame_index=0)
        flow = result.to_object_flow()
    else:
        raise GroundingError(f"the tracker {type(tracker).__name__} is "
                             f"neither a PointTracker nor a PointTracker3D")
    estimate = object_poses_from_flow(
        flow, visibility_threshold=config.visibility_threshold,
        min_visible_points=config.min_visible_points,
        num_iterations=config.ransac_iterations,
        inlier_threshold=config.ransac_inlier_threshold_m, rng=config.seed)
    p_C0 = np.asarray(flow.points_C[0], dtype=np.float64)
    visible0 = (np.asarray(flow.visibility[0]) > config.visibility_threshold
                ) & np.all(np.isfinite(p_C0), axis=1)
    p_C0 = p_C0[visible0]
    if config.reanchor_grid_stride_px > 0:
        eroded = erode_masks(masks[:1], config.query_mask_erosion_px)[0]
        stride = max(config.reanchor_grid_stride_px, int(math.ceil(math.sqrt(
            np.count_nonzero(eroded)
            / max(config.reanchor_grid_max_points, 1)))))
        grid = np.zeros_like(eroded)
        grid[::stride, ::stride] = eroded[::stride, ::stride]
        rows, columns = np.nonzero(grid)
        pixels = np.stack([columns, rows], axis=1).astype(np.float64)
        extra = lift_pixels(
            pixels, _CroppedDepth(object_depth[0]).sample(pixels), intrinsics)
        extra = extra[np.all(np.isfinite(extra), axis=1)]
        p_C0 = np.vstack([p_C0, extra])
    return estimate, p_C0, tracks, ""


def smooth_poses(X: np.ndarray, frames: np.ndarray,
                 sigma_frames: float) -> np.ndarray:
    """Poses (K x 4 x 4 at video frames) averaged over neighbouring frames.

    A Gaussian of `sigma_frames` (within 3 sigma) over the poses' frames:
    translations by a weighted local quadratic fit (a mean where fewer
    than four poses are near), rotations by the weighted chordal mean
    (the rotation nearest the weighted sum of matrices, by SVD). Near the
    ends the window is one-sided; the ends themselves are kept, since they
    are the anchors of the calibration.
    """
    X = np.asarray(X, dtype=np.float64)
    frames = np.asarray(frames, dtype=np.float64)
    if sigma_frames <= 0 or X.shape[0] < 3:
        return X
    smoothed = X.copy()
    reach = 3.0 * sigma_frames
    for k in range(1, X.shape[0] - 1):
        near = np.flatnonzero(np.abs(frames - frames[k]) <= reach)
        weights = np.exp(-0.5 * ((frames[near] - frames[k])
                                 / sigma_frames) ** 2)
        weights /= weights.sum()
        # A weighted local quadratic, not a mean: the hand moves fast
        # (2-3 cm per frame) and along curves, which a mean would cut.
        offsets = frames[near] - frames[k]
        basis = np.stack([np.ones_like(offsets), offsets, offsets ** 2],
                         axis=1)
        if near.size >= 4:
            weighted = basis * weights[:, None]
            coefficients = np.linalg.lstsq(weighted.T @ basis,
                                           weighted.T @ X[near, :3, 3],
                                           rcond=None)[0]
            smoothed[k, :3, 3] = coefficients[0]
        else:
            smoothed[k, :3, 3] = weights @ X[near, :3, 3]
        U, _, Vt = np.linalg.svd(np.einsum("k,kij->ij", weights,
                                           X[near, :3, :3]))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
        smoothed[k, :3, :3] = U @ D @ Vt
    return smoothed


def hand_depth_scale(track: HandTrack, metric_depth: np.ndarray, frames,
                     radius: float, min_samples: int = 50):
    """(scale, samples) making the hand's keypoints meet its own depth.

    For every keypoint of `frames` whose pixel shows the hand (its mask),
    the ratio (depth there + radius) / keypoint z: the visible skin is a
    finger radius in front of the keypoint. The median ratio is the scale
    about the camera's centre that the estimator's relative keypoints
    miss (a monocular estimate's ambiguity, which leaves every projection
    unchanged). None when the hand has no mask or too few samples.
    """
    if track.hand_mask is None:
        return None, 0
    height, width = track.hand_mask.shape[1:]
    ratios = []
    for frame in frames:
        if not track.valid[frame]:
            continue
        pixels = np.round(track.keypoints_px[frame]).astype(np.int64)
        z = track.keypoints_C[frame, :, 2]
        inside = ((pixels[:, 0] >= 0) & (pixels[:, 0] < width)
                  & (pixels[:, 1] >= 0) & (pixels[:, 1] < height) & (z > 0))
        index = np.flatnonzero(inside)
        on_hand = track.hand_mask[frame, pixels[index, 1], pixels[index, 0]]
        index = index[on_hand]
        depth = metric_depth[frame, pixels[index, 1], pixels[index, 0]]
        usable = np.isfinite(depth) & (depth > 0)
        ratios.extend((depth[usable] + radius) / z[index[usable]])
    if len(ratios) < min_samples:
        return None, len(ratios)
    return float(np.median(ratios)), len(ratios)


def _contact_fingertip_hidden(result: HandFlowResult, track: HandTrack,
                              masks: np.ndarray) -> bool:
    """Whether the object hides the contact fingertip at the onset anchor.

    The onset anchor puts the fingertip on the object's visible surface at
    its pixel; when the video shows the object there and not the hand, the
    fingertip is behind that surface (a push from the far side), and the
    anchor's depth is the object's thickness off.
    """
    contact = result.calibration.onset_contact if (
        result.calibration is not None) else None
    if contact is None or track.hand_mask is None:
        return False
    frame = contact.frame
    u, v = np.round(track.keypoints_px[frame, fingertip_index(
        result.contact_finger)]).astype(np.int64)
    height, width = masks.shape[1:]
    if not (0 <= u < width and 0 <= v < height):
        return False
    return bool(masks[frame, v, u]) and not bool(track.hand_mask[frame, v, u])


def mask_rest_after(masks: np.ndarray, start_frame: int, *,
                    speed_fraction: float, min_area_fraction: float,
                    min_rest_steps: int = 2) -> int | None:
    """The first frame after `start_frame` from which the object's mask
    stays put once it has moved on from there, or None; None too where
    the mask is lost on the way (once the object is seen again, the hand
    has let go and left it). A mask still at `start_frame` has not yet
    come anywhere: the object is still moving where its tracks ended
    (follow_hidden_carry's premise), so a rest there is a pause, not
    where it arrived.

    The mask is seen where it shows at least `min_area_fraction` of its
    frame-0 area; it stays put where its centroid moves less than
    `speed_fraction` x its frame-0 size (the square root of that area)
    per frame, a running median of three steps against the
    segmentation's flicker, for at least `min_rest_steps` steps.
    """
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise GroundingError(f"masks must be (T, H, W), got shape "
                             f"{masks.shape}")
    areas = masks.reshape(masks.shape[0], -1).sum(axis=1)
    if areas[0] == 0:
        return None
    centroids = np.full((masks.shape[0], 2), np.nan)
    for k in np.flatnonzero(areas >= min_area_fraction * areas[0]):
        rows, columns = np.nonzero(masks[k])
        centroids[k] = columns.mean(), rows.mean()
    steps = np.linalg.norm(np.diff(centroids, axis=0), axis=1)
    seen = np.isfinite(steps)
    with np.errstate(invalid="ignore"):
        resting = seen & (running_median3(steps)
                          < speed_fraction * math.sqrt(float(areas[0])))
    start = max(int(start_frame), 0)
    lost = np.flatnonzero(~seen[start:])
    stop = start + int(lost[0]) if lost.size else steps.shape[0]
    rest = first_quiet_run(resting[:stop], start, min_rest_steps,
                           moved_first=True)
    return None if rest is None else rest[0]


def follow_hidden_carry(interval, visibility: np.ndarray, masks: np.ndarray,
                        hand_track: HandTrack, config: FlowGroundingConfig):
    """((onset, end), release_hidden) when the object's tracks ran out
    while it still moved, else None (see
    FlowGroundingConfig.hand_follow_hidden_carry).

    The tracks ran out when, after the interval's end, fewer than
    `min_visible_points` of them are visible in every frame; the object
    was still moving when the hand was (its speed at the end at least
    half its carrying speed, the 90th percentile over the interval). The
    new end is where the object, still seen, comes to rest
    (mask_rest_after with `hand_follow_mask_rest_fraction`, where its
    mask shows at least `reanchor_tail_max_area_fraction` of its frame-0
    area); where it is not seen to, the first frame of the hand's first
    rest after the old end (hand_rest_after, with the withdrawal
    fallback: where it arrived; later, its fingers open, which moves the
    fingertips the hand flow follows). Either rest comes once the object
    or the hand has moved on from the old end: still there, it has not
    yet arrived anywhere. The withdrawal is the hand's last fast
    stretch: where the tracks end as the hand closes on the object (a
    lying peg on assembly_jammed seed 9), the carrying speed is the
    grasp's and the lift is fast too; taken as the withdrawal, it had
    let the peg go before it was lifted.
    `release_hidden` when the object's mask there is smaller than
    `reanchor_tail_max_area_fraction` of its frame-0 mask (it is not in
    view to anchor the release on).
    """
    onset, end = int(interval[0]), int(interval[1])
    visible = np.asarray(visibility, dtype=bool)
    if end >= visible.shape[0] - 1 or np.any(
            np.count_nonzero(visible[end + 1:], axis=1)
            >= config.min_visible_points):
        return None
    speeds = hand_pixel_speeds(hand_track.keypoints_px, hand_track.valid)
    carrying = speeds[onset:end]
    carrying = carrying[np.isfinite(carrying)]
    if carrying.size == 0:
        return None
    moving_speed = float(np.percentile(carrying, 90))
    at_end = speeds[max(end - 1, 0):end + 1]
    at_end = at_end[np.isfinite(at_end)]
    if moving_speed <= 0 or at_end.size == 0 or float(np.max(at_end)) < (
            0.5 * moving_speed):
        return None
    new_end = mask_rest_after(
        masks, end, speed_fraction=config.hand_follow_mask_rest_fraction,
        min_area_fraction=config.reanchor_tail_max_area_fraction)
    if new_end is None:
        rest = hand_rest_after(
            hand_track.keypoints_px, hand_track.valid, end,
            moving_speed_px=moving_speed,
            rest_fraction=config.hand_rest_speed_fraction,
            withdraw_factor=config.hand_withdraw_speed_factor,
            moved_first=True)
        if rest is None:
            return None
        new_end = int(rest[0])
    area_0 = np.count_nonzero(masks[0])
    hidden = bool(np.count_nonzero(masks[new_end])
                  < config.reanchor_tail_max_area_fraction * area_0)
    return (onset, new_end), hidden


def _hand_flow_stage(video, intrinsics, masks, object_depth, reference,
                     backends, config, quality, seconds=None, tracks=None,
                     metric_depth=None):
    """(HandFlowResult or None, HandTrack or None, reason).

    The interaction interval is the object's motion in the 2D tracks when
    there are tracks and hand_interval is "tracks_then_masks" (the
    frames where the hand holds the object and moves it), else the
    object-mask change (epsilon rule, grounding/hand.py). Where the object
    hides the contact fingertip at the onset, the fingertip's positions are
    scaled by the hand's own depth instead (hand_depth_scale)."""
    if backends.hand is None or not config.hand_flow_enabled:
        return None, None, "no hand estimator (hand flow disabled)"
    with _Stopwatch(seconds, "backend_hand"):
        track = backends.hand.estimate_hand_track(video,
                                                  intrinsics=intrinsics)
    if not isinstance(track, HandTrack) or track.keypoints_C.shape[0] != (
            video.num_frames):
        raise GroundingError("the hand estimator returned no HandTrack for "
                             "every frame of the video")
    non_prehensile = reference.mode == GroundingMode.NON_PREHENSILE
    interval = None
    if tracks is not None and config.hand_interval == "tracks_then_masks":
        interval = motion_interval_from_tracks(tracks.tracks_px,
                                               tracks.visibility)
    quality["hand_interval"] = (
        {"source": "tracks", "onset": interval[0], "end": interval[1]}
        if interval is not None else {"source": "masks"})
    release_hidden = False
    if interval is not None and config.hand_follow_hidden_carry:
        followed = follow_hidden_carry(
            interval, tracks.visibility, masks, track, config)
        if followed is not None:
            interval, release_hidden = followed
            quality["hand_interval"].update(
                followed_hand_to=interval[1], release_hidden=release_hidden)
    # The anchors put a fingertip keypoint on the object's surface; the
    # keypoint is the finger's centre, a finger radius in front of it.
    anchor_depth = object_depth - np.float32(config.fingertip_radius_m)
    result = hand_flow_poses(
        track, masks, anchor_depth, intrinsics, interval=interval,
        selection_rule=config.hand_selection_rule,
        mode="non_prehensile" if non_prehensile else "grasp",
        contact_finger=reference.contact_finger if non_prehensile else None,
        contact_pixel=reference.contact_pixel if non_prehensile else None,
        epsilon=config.hand_epsilon,
        projection_radius_px=config.hand_projection_radius_px,
        scale_bounds=(config.hand_scale_min, config.hand_scale_max),
        max_outside_fraction=config.hand_max_outside_fraction,
        contact_search_frames=(0 if non_prehensile
                               else config.hand_contact_search_frames),
        release_hidden=release_hidden)
    quality["hand_scale_source"] = "contact"
    if (result.valid and metric_depth is not None
            and _contact_fingertip_hidden(result, track, masks)):
        scale, samples = hand_depth_scale(track, metric_depth,
                                          result.frame_indices,
                                          config.fingertip_radius_m)
        if scale is not None:
            X_CH = result.X_CH.copy()
            X_CH[:, :3, 3] = scale * np.asarray(track.keypoints_C)[
                result.frame_indices, fingertip_index(result.contact_finger)]
            result = dc.replace(result, X_CH=X_CH)
            quality["hand_scale_source"] = "hand_depth"
            quality["hand_depth_scale"] = scale
            quality["hand_depth_samples"] = samples
    if result.valid:
        X_CH = smooth_poses(result.X_CH, result.frame_indices,
                            config.hand_smoothing_sigma_frames)
        result = dc.replace(
            result, X_CH=X_CH,
            motions=X_CH @ inverse_rigid(X_CH[0])[np.newaxis])
    quality["hand_flow"] = {
        "valid": result.valid, "reason": result.rejection_reason,
        "contact_finger": result.contact_finger,
        "frame_indices": [int(k) for k in result.frame_indices],
        **{key: value for key, value in result.quality.items()
           if isinstance(value, (bool, int, float, str, type(None)))}}
    return result, track, result.rejection_reason


def run_grounding(reference: ReferenceVideo, backends: GroundingBackends,
                  config: FlowGroundingConfig | None = None, *,
                  arm_model=None) -> GroundingResult:
    """Grounds a reference video, keeping the intermediate results.

    A video that cannot be grounded gives a rejected GroundedMotion with
    the reason (bad input too: an empty mask, a one-frame video, all-NaN
    depth, intrinsics that do not fit the images, a backend that fails);
    `ground_reference_video` returns just the motion.
    """
    config = config or FlowGroundingConfig()
    if reference is None or reference.id == 0:
        return GroundingResult(GroundedMotion.empty())
    result = GroundingResult(GroundedMotion.empty())
    quality = {"grounding_mode": reference.mode.value,
               "track_object": reference.action.track_object,
               "theta_max_deg": config.theta_max_deg,
               "seconds": result.seconds}
    start = time.perf_counter()
    try:
        motion = _ground(reference, backends, config, arm_model, result,
                         quality)
    except GroundingRejection as rejection:
        motion = GroundedMotion.rejected(reference.id, rejection.reason,
                                         rejection.source, quality)
    except (GroundingError, BackendError, ValueError) as error:
        # Bad input or a backend that refused it: a rejection that names
        # the cause, never a crash of the diagram.
        motion = GroundedMotion.rejected(
            reference.id, f"bad input: {type(error).__name__}: {error}",
            quality=quality)
    result.seconds["total"] = time.perf_counter() - start
    result.seconds["backends"] = sum(
        value for key, value in result.seconds.items()
        if key.startswith("backend_"))
    result.motion = dc.replace(motion,
                               quality=json_compatible(motion.quality))
    return result


def ground_reference_video(reference: ReferenceVideo,
                           backends: GroundingBackends,
                           config: FlowGroundingConfig | None = None, *,
                           arm_model=None) -> GroundedMotion:
    """The grounded motion of a reference video (see the module notes).

    A function of the reference (video, action, observation, mode) and of
    the backends: the same input gives the same motion. `arm_model` (an
    ArmControlModel) enables the inverse-kinematics check of the grasps.
    The motion's id is the reference's.
    """
    return run_grounding(reference, backends, config,
                         arm_model=arm_model).motion


def _timed(seconds: dict, key: str, start: float) -> float:
    now = time.perf_counter()
    seconds[key] = seconds.get(key, 0.0) + now - start
    return now


def _ground(reference, backends, config, arm_model, result, quality):
    video, observation = reference.video, reference.observation
    seconds = result.seconds
    if video.num_frames < 2:
        raise GroundingRejection(
            f"the video has {video.num_frames} frame(s); grounding needs at "
            f"least 2 (a motion)")
    intrinsics = video_intrinsics(video, observation)
    result.intrinsics = intrinsics
    height, width = video.frames.shape[1:3]
    clock = time.perf_counter()

    # Segmentation of the track object (and the hand, for calibration).
    with _Stopwatch(seconds, "backend_segmenter"):
        masks = backends.segmenter.segment(
            video, reference.action.track_object,
            conditioning_observation=observation).masks
    if masks.shape != (video.num_frames, height, width):
        raise GroundingRejection(
            f"the segmenter's masks are {masks.shape}, not "
            f"{video.num_frames}x{height}x{width}")
    hand_mask0 = None
    if config.calibration_exclude_prompt:
        try:
            with _Stopwatch(seconds, "backend_segmenter"):
                hand_mask0 = backends.segmenter.segment(
                    video, config.calibration_exclude_prompt,
                    conditioning_observation=observation).masks[0]
            if hand_mask0.shape != (height, width):
                hand_mask0 = None
        except ValueError:
            pass  # a segmenter that knows no hand: the consistency check
            # alone remains
    clock = _timed(seconds, "segmentation", clock)
    if not np.any(masks[0]):
        raise GroundingRejection(
            f"empty mask: the segmenter found no "
            f"'{reference.action.track_object}' in frame 0")

    # Depth, calibrated on frame 0 against the real sensor.
    mask = calibration_mask(video, observation, hand_mask0,
                            config.frame0_consistency_threshold)
    try:
        metric_depth, calibration = metric_depth_of_video(
            video, observation, backends.depth, intrinsics, mask, config,
            seconds)
    except GroundingError as error:
        raise GroundingRejection(f"depth calibration failed: {error}")
    result.depth_calibration = calibration
    if calibration is not None:
        quality["depth_calibration"] = {
            "method": calibration.method, "scale": calibration.scale,
            "offset_m": calibration.offset,
            "inlier_fraction": calibration.inlier_fraction,
            "residual_rms_m": calibration.residual_rms,
            "num_valid": calibration.num_valid}
    object_depth = smooth_depth_in_masks(
        metric_depth, masks, config.depth_smoothing_radius_px,
        config.depth_mask_erosion_px)
    clock = _timed(seconds, "depth", clock)
    if not np.any(np.isfinite(object_depth[0])):
        raise GroundingRejection(
            "no valid depth on the object's frame-0 mask")

    # Object flow (for a push only its 2D tracks matter: they time the
    # hand flow's interaction).
    non_prehensile = reference.mode == GroundingMode.NON_PREHENSILE
    motions_C = None
    estimate, p_C0, tracks, object_reason = _object_flow_stage(
        video, reference.action.track_object, intrinsics, masks,
        object_depth, backends, observation, metric_depth, config, quality,
        seconds)
    clock = _timed(seconds, "object_flow", clock)
    if estimate is not None:
        quality["object_flow"] = estimate.quality()
        motions_C = estimate.motions
        result.flow_motions_C = estimate.motions
        if (config.reanchor and not non_prehensile
                and p_C0.shape[0] >= config.min_visible_points):
            grays = [to_grayscale(frame) for frame in video.frames]
            reanchored = reanchor_object_motions(
                grays, object_depth, masks, intrinsics, p_C0,
                estimate.motions, estimate.valid, config)
            motions_C = reanchored.motions
            quality["reanchor"] = reanchored.quality()
            # The switching rule judges the motion that would be
            # executed, and its validity: a frame counts when it was
            # registered against frame 0.
            estimate = dc.replace(estimate, motions=motions_C,
                                  valid=reanchored.valid)
            clock = _timed(seconds, "reanchor", clock)
    # A push is the hand flow's, but how far the object went in the video
    # is the object flow's (push_onto_object).
    push_estimate = estimate
    if non_prehensile:
        object_reason = "non-prehensile step: hand flow forced"
        estimate = None
    result.object_estimate = estimate
    result.object_motions_C = motions_C

    # The switching rule, and the hand flow when it is needed.
    if estimate is not None:
        decision = choose_motion_source_for_estimate(
            estimate, theta_max_deg=config.theta_max_deg)
    else:
        decision = None
    needs_hand = (reference.mode == GroundingMode.NON_PREHENSILE
                  or (reference.mode == GroundingMode.AUTO
                      and (decision is None or decision.switch_to_hand)))
    hand, hand_reason = None, "not needed"
    if needs_hand or (config.compute_hand_flow == "always"
                      and reference.mode != GroundingMode.OBJECT_FLOW_ONLY):
        hand, result.hand_track, hand_reason = _hand_flow_stage(
            video, intrinsics, masks, object_depth, reference, backends,
            config, quality, seconds, tracks, metric_depth)
        clock = _timed(seconds, "hand_flow", clock)
    result.hand_flow = hand
    hand_valid = hand is not None and hand.valid

    if reference.mode == GroundingMode.NON_PREHENSILE:
        quality["switch"] = {"selected_flow": "hand", "switch_to_hand": True,
                             "reason": "non-prehensile step: hand flow "
                                       "forced"}
        if not hand_valid:
            raise GroundingRejection(f"hand flow rejected: {hand_reason}",
                                     MotionSourceKind.HAND)
        return _push_motion(reference, hand, masks[0], push_estimate,
                            config, arm_model, quality)
    if decision is None:
        quality["switch"] = {
            "selected_flow": "hand" if hand_valid else "none",
            "switch_to_hand": True, "object_flow_valid": False,
            "reason": f"object flow invalid ({object_reason})"}
        if reference.mode == GroundingMode.OBJECT_FLOW_ONLY or not hand_valid:
            raise GroundingRejection(
                f"object flow invalid: {object_reason}"
                + ("" if reference.mode == GroundingMode.OBJECT_FLOW_ONLY
                   else f"; hand flow invalid: {hand_reason}"))
        source = MotionSourceKind.HAND
    else:
        if reference.mode == GroundingMode.OBJECT_FLOW_ONLY:
            # NovaFlow: object flow only, never switching.
            final = decision
            if not decision.object_flow_valid:
                quality["switch"] = decision.to_dict()
                raise GroundingRejection(
                    f"object flow invalid (object flow only): "
                    f"{decision.reason}", MotionSourceKind.OBJECT)
            source = MotionSourceKind.OBJECT
            quality["switch"] = {**decision.to_dict(),
                                 "selected_flow": "object",
                                 "switch_to_hand": False,
                                 "rule_would_switch": decision.switch_to_hand,
                                 "reason": "object flow only (NovaFlow), "
                                           "never switching; the rule: "
                                           + decision.reason}
        else:
            final = choose_motion_source_for_estimate(
                estimate, theta_max_deg=config.theta_max_deg,
                hand_flow_valid=(hand_valid if decision.switch_to_hand
                                 else None))
            quality["switch"] = final.to_dict()
            if final.choice == MotionSourceKind.NONE:
                raise GroundingRejection(
                    f"{final.reason} (hand flow: {hand_reason})")
            source = final.choice
        result.decision = final
    quality["selected_flow"] = source.value
    return _grasp_motion(reference, source, estimate, hand, masks,
                         backends.grasp, config, arm_model, quality, result)


def _grasp_motion(reference, source, estimate, hand, masks, proposer,
                  config, arm_model, quality, result):
    """The grasp-carry-release motion along the selected flow's path."""
    video, observation = reference.video, reference.observation
    clock = time.perf_counter()
    X_WC = observation.X_WC
    if source == MotionSourceKind.OBJECT:
        frames = np.flatnonzero(estimate.valid)
        motions = result.object_motions_C[frames]
    else:
        # The hand carries the object: its motion from the onset moves the
        # object's frame-0 pose (the object is still at rest at the onset,
        # having just been touched).
        frames = hand.frame_indices
        motions = hand.motions
    first, last = _trim_static(motions, frames, config)
    keep = (frames >= first) & (frames <= last)
    frames, motions = frames[keep], motions[keep]
    # Relative to the first carried frame (the grasp).
    motions = motions @ inverse_rigid(motions[0])[np.newaxis]
    object_points_W = observation_object_cloud(observation, masks[0])
    if object_points_W.shape[0] < 20:
        raise GroundingRejection(
            f"only {object_points_W.shape[0]} points of the object in the "
            f"observation's depth; too few to grasp", source)
    X_WO0 = object_frame_from_points(object_points_W)
    result.X_WO_initial = X_WO0
    X_WO_path = world_body_poses(motions, X_WC, X_WO0)
    path_span = max(float(np.linalg.norm(X.translation()
                                         - X_WO0.translation()))
                    for X in X_WO_path)
    scene_points_W = observation_scene_cloud(
        observation, X_WO0.translation(), path_span + 0.3,
        config.scene_voxel_m)
    grasp_points_W, completed = complete_top_only_cloud(
        object_points_W, scene_points_W, config)
    if completed:
        quality["object_cloud_completion"] = completed
    video_frames = frames
    X_WO_path, times_s, face_axes_W = _insertion_fit(
        observation, masks[0], object_points_W, scene_points_W, X_WO_path,
        config, quality)
    if times_s is not None:
        # The refitted path keeps its own pace: as (fractional) frames at
        # the video's rate, which the carry plays config.time_scale slower.
        frames = frames[0] + times_s * video.fps / config.time_scale
    if face_axes_W is None:
        X_WO_path = _set_down(object_points_W, scene_points_W, X_WO_path,
                              config, quality)
    grasp = select_grasp(
        grasp_points_W, scene_points_W, X_WO_path, proposer, config,
        arm_model, result.seconds,
        carry_sweep=reference.action.verb in config.carry_sweep_verbs,
        face_axes_W=face_axes_W,
        hold_across_middle=(reference.action.verb
                            in config.hold_across_middle_verbs))
    _timed(result.seconds, "grasp", clock)
    quality["grasp"] = {
        "success": grasp.success, "reason": grasp.reason,
        "score": grasp.score, "width_m": grasp.width,
        "pregrasp_opening_m": grasp.pregrasp_opening,
        "candidates_checked": grasp.candidates_checked,
        "rejections": list(grasp.rejections[:10])}
    if not grasp.success:
        raise GroundingRejection(grasp.reason, source)
    result.X_OE = grasp.X_OE
    quality["grasp"]["X_OE"] = _pose_summary(grasp.X_OE)
    X_WE_carry = [X_WO.multiply(grasp.X_OE) for X_WO in X_WO_path]
    times, X_WE, gripper, path_frames, scale = grasp_carry_path(
        X_WE_carry, frames, video.fps, grasp, config)
    quality.update({
        "frame_indices": [int(k) for k in video_frames],
        "path_frame_indices": path_frames, "time_scale": scale,
        "fps": float(video.fps)})
    fit = quality.get("insertion_fit", {})
    if "descent_s" in fit:  # (only a refitted path's summary has it)
        # The descent in the motion's clock: the carry plays the refitted
        # path's times scale / time_scale slower and ends where the gripper
        # opens.
        stretch = scale / config.time_scale
        release = float(gripper.times[-1])
        quality["insertion_search_window_s"] = [
            release - stretch * (float(times_s[-1]) - fit["descent_s"][0]),
            release]
    return GroundedMotion(
        id=reference.id, source=source, valid=True, times=times, X_WE=X_WE,
        gripper=gripper, X_OE=grasp.X_OE, quality=quality)


def _start_bottom(object_points_W, scene_points_W, config) -> float:
    """The object's bottom at the start: the surface it stands on (its
    cloud, seen from above, often stops short of its bottom)."""
    return min(support_height(object_points_W, scene_points_W, config),
               float(np.percentile(object_points_W[:, 2], 1)))


def smoothed_object_cloud(observation: Observation,
                          object_mask_video: np.ndarray) -> np.ndarray:
    """The track object's points in the world from the REAL depth, each
    pixel's depth the median of its 3 x 3 neighbours on the object (under
    half the noise, for outlining its top; the mask is not eroded, and
    what it holds of the table beside lies far below the top)."""
    intrinsics = observation.intrinsics
    mask = _resize_nearest(object_mask_video.astype(np.uint8),
                           intrinsics.width, intrinsics.height).astype(bool)
    rows, columns = np.nonzero(mask)
    if rows.size == 0:
        return np.zeros((0, 3))
    depth = np.where(mask, observation.depth, np.nan).astype(np.float64)
    padded = np.pad(depth, 1, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (3, 3))
    smoothed = np.full_like(depth, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows
        smoothed[rows, columns] = np.nanmedian(
            windows[rows, columns].reshape(rows.size, 9), axis=1)
    p_C = depth_image_to_point_cloud(smoothed.astype(np.float32),
                                     intrinsics)
    if p_C.shape[0] == 0:
        return p_C
    return observation.X_WC.multiply(p_C.T).T


def _insertion_fit(observation, object_mask_video, object_points_W,
                   scene_points_W, X_WO_path, config, quality):
    """(path, times_s or None, (centre, face axes) or None) after
    insertion_fit, with its summary in quality; times_s where the path was
    refitted or brought over a loose opening's rim, the centre and axes
    only where it was refitted, for a grasp that keeps the object as it
    stands. The rim is
    the observation at full resolution near the path's end (the scene
    cloud's 5 mm voxels are coarser than the opening's clearance)."""
    if not config.insert_fit or scene_points_W.shape[0] == 0:
        return X_WO_path, None, None
    bottom = _start_bottom(object_points_W, scene_points_W, config)
    end = X_WO_path[-1].translation()
    rim_W = observation_scene_cloud(observation, end, 0.15, 0.0, stride=1)
    rim_W = scene_less_object(object_points_W, rim_W, config)
    top_W = top_band(smoothed_object_cloud(observation, object_mask_video),
                     config.insert_top_band_m)
    X_WO_path, times_s, summary = insertion_fit(
        object_points_W, rim_W, X_WO_path, bottom, config,
        top_points_W=top_W)
    quality["insertion_fit"] = json_compatible(summary)
    if not summary["applied"]:
        # Over a loose opening's rim (times_s set) or as the video has it.
        return X_WO_path, times_s, None
    # The grasp closes about the centre the fit placed, so that the pads
    # put the object there in the hand.
    _, axes = face_axes(top_W)
    return X_WO_path, times_s, (np.array(summary["footprint_centroid"]),
                                axes)


def _set_down(object_points_W, scene_points_W, X_WO_path, config,
              quality):
    """The path after set_down_correction, with its summary in quality."""
    if scene_points_W.shape[0] == 0:
        return X_WO_path
    bottom = _start_bottom(object_points_W, scene_points_W, config)
    X_WO_path, summary = set_down_correction(
        object_points_W,
        scene_less_object(object_points_W, scene_points_W, config),
        X_WO_path, bottom, config)
    quality["set_down"] = json_compatible(summary)
    return X_WO_path


def _push_motion(reference, hand, object_mask, estimate, config,
                 arm_model, quality):
    """The one-finger push of a non-prehensile step (`object_mask`: the
    pushed object's frame-0 mask, for where and how low on it to push;
    `estimate`: its object flow in the video, or None)."""
    observation = reference.observation
    X_WC = observation.X_WC
    frames = hand.frame_indices
    p_C_tips = hand.X_CH[:, :3, 3]
    p_W_tips = X_WC.multiply(p_C_tips.T).T
    if config.support_height_m is not None:
        support = config.support_height_m
    else:
        scene = observation_scene_cloud(observation, p_W_tips[0], 0.25,
                                        config.scene_voxel_m)
        below = scene[scene[:, 2] < p_W_tips[0][2]] if scene.shape[0] else (
            scene)
        support = (float(np.percentile(below[:, 2], 50)) if below.shape[0]
                   >= 20 else float(p_W_tips[:, 2].min()) - 0.02)
    object_points_W = observation_object_cloud(observation, object_mask)
    object_bottom = None
    if object_points_W.shape[0] >= 20:
        # The lowest visible point: the top of what the object stands on
        # where its foot shows (a stack's block below; the table).
        object_bottom = float(np.percentile(object_points_W[:, 2], 2))
        if config.push_onto_object:
            p_W_tips, quality["push_contact"] = push_onto_object(
                p_W_tips, object_points_W,
                _object_shift_W(estimate, X_WC, object_points_W), config)
    times, X_WE, gripper, path_frames, scale = push_path(
        p_W_tips, frames, reference.video.fps, support, config,
        object_bottom=object_bottom)
    why = check_pose_sequence(X_WE, [0.0] * len(X_WE), None, None, support,
                              config, arm_model)
    if why:
        raise GroundingRejection(f"the push cannot be executed: {why}",
                                 MotionSourceKind.HAND)
    quality.update({
        "selected_flow": "hand", "frame_indices": [int(k) for k in frames],
        "path_frame_indices": path_frames, "time_scale": scale,
        "fps": float(reference.video.fps), "support_height_m": support,
        "push_point_ahead_of_tcp_m": config.push_point_ahead_of_tcp_m,
        "pushed_object_bottom_m": object_bottom})
    return GroundedMotion(
        id=reference.id, source=MotionSourceKind.HAND, valid=True,
        times=times, X_WE=X_WE, gripper=gripper, X_OE=None, quality=quality)


# ---------------------------------------------------------------------------
# NovaPlan's relative_ee_transforms.npy convention (interop 2.2).


def grounded_motion_to_relative_ee_transforms(
        motion: GroundedMotion, X_WC: RigidTransform, *,
        video_frames_only: bool = True):
    """(deltas K x 4 x 4, frame indices K) of a grounded motion.

    NovaPlan's file holds the camera-frame, left-multiplicative adjacent
    deltas of the path from the start of execution (entry 0 identity).
    With `video_frames_only` the poses are those of video frames (the
    carry, at quality["path_frame_indices"] >= 0; the approach, dwell and
    retreat the grounding adds have no frame) and the indices are their
    video frames; otherwise every pose, indexed 0..N-1.
    """
    if not motion.valid:
        raise GroundingError(f"GroundedMotion {motion.id} was rejected: "
                             f"{motion.rejection_reason}")
    poses = list(motion.X_WE)
    if video_frames_only:
        path_frames = np.asarray(motion.quality.get("path_frame_indices",
                                                    []), dtype=np.int64)
        if path_frames.size != len(poses):
            raise GroundingError(
                "GroundedMotion.quality has no path_frame_indices for its "
                "poses; use video_frames_only=False")
        chosen = np.flatnonzero(path_frames >= 0)
        indices = path_frames[chosen]
        poses = [poses[k] for k in chosen]
    else:
        indices = np.arange(len(poses), dtype=np.int64)
    if indices.size == 0 or np.any(np.diff(indices) <= 0):
        raise GroundingError(
            f"the motion's video frame indices {indices.tolist()} are not "
            f"strictly increasing")
    deltas = world_poses_to_camera_deltas(
        np.array([X.GetAsMatrix4() for X in poses]), X_WC)
    return deltas, indices.astype(np.int64)


def grounded_motion_from_relative_ee_transforms(
        deltas, frame_indices, X_WC: RigidTransform,
        X_WE_start: RigidTransform, *, id: int,
        source=MotionSourceKind.OBJECT, fps: float = 16.0,
        time_scale: float = 1.0, gripper: GripperSchedule | None = None,
        quality: dict | None = None) -> GroundedMotion:
    """A GroundedMotion from NovaPlan's relative_ee_transforms.

    The path is executed from X_WE_start (interop 2.4: X_WE[k] =
    X_WC delta[k] X_CW X_WE[k-1]); the times are the frame indices over
    `fps`, from the first, times `time_scale`.
    """
    indices = np.asarray(frame_indices, dtype=np.float64).reshape(-1)
    array = np.asarray(deltas, dtype=np.float64)
    if array.ndim != 3 or array.shape[0] != indices.size:
        raise GroundingError(
            f"{array.shape[0] if array.ndim == 3 else array.shape} deltas "
            f"but {indices.size} frame indices")
    if np.any(np.diff(indices) <= 0):
        raise GroundingError("frame_indices must be strictly increasing")
    poses = world_poses_from_camera_deltas(array, X_WC, X_WE_start)
    times = (indices - indices[0]) / float(fps) * float(time_scale)
    quality = dict(quality or {})
    quality.setdefault("frame_indices", [int(k) for k in indices])
    return GroundedMotion(id=id, source=MotionSourceKind(source), valid=True,
                          times=times, X_WE=tuple(poses), gripper=gripper,
                          quality=quality)


def object_motions_to_relative_transforms(motions_C) -> np.ndarray:
    """Adjacent deltas of object motions T_0t (execution_step.npz's
    object_motion_relative_transforms): delta[t] = T_0t T_0(t-1)^-1."""
    motions = np.asarray(motions_C, dtype=np.float64)
    deltas = np.empty_like(motions)
    deltas[0] = np.eye(4)
    deltas[1:] = motions[1:] @ inverse_rigid(motions[:-1])
    return deltas


def relative_transforms_to_object_motions(deltas) -> np.ndarray:
    """The inverse of object_motions_to_relative_transforms (T_00 = I)."""
    return relative_to_absolute_transforms(deltas)


# ---------------------------------------------------------------------------
# The system.


def _same_reference(a: ReferenceVideo, b: ReferenceVideo) -> bool:
    """True when two references with the same id carry the same request
    (the contracts are immutable, so shared objects mean equal content)."""
    return a is b or (
        a.id == b.id and a.video is b.video
        and a.observation is b.observation and a.action == b.action
        and a.mode == b.mode and a.contact_finger == b.contact_finger
        and a.contact_pixel == b.contact_pixel)


class FlowGrounding(LeafSystem):
    """The grounding stage: a reference video in, a grounded motion out.

    Input port `reference_video` (abstract ReferenceVideo: the chosen
    rollout, its action, the real observation it was conditioned on, whose
    X_WC is the camera pose, and the grounding mode). Output port
    `grounded_motion` (abstract GroundedMotion, with the reference's id):
    GroundedMotion.empty() for the empty reference (id 0), else the result
    of ground_reference_video, valid or rejected with its reason.

    Grounding a video takes seconds, so the answer is cached by reference
    (the last `cache_size` ids): repeated evaluations for the same
    reference, in any context, are free. `arm_model` (an ArmControlModel,
    e.g. station.MakeArmControlModel) enables the inverse-kinematics check
    of the grasps. `num_groundings` counts the pipeline runs (for tests).
    """

    def __init__(self, backends: GroundingBackends,
                 config: FlowGroundingConfig | None = None, *,
                 arm_model=None, cache_size: int = 8):
        super().__init__()
        self._backends = backends
        self._config = config or FlowGroundingConfig()
        self._config.validate()
        self._arm_model = arm_model
        self._cache_size = max(int(cache_size), 1)
        self._cache = collections.OrderedDict()
        self.num_groundings = 0
        self._reference = self.DeclareAbstractInputPort(
            "reference_video", AbstractValue.Make(ReferenceVideo.empty()))
        self.DeclareAbstractOutputPort(
            "grounded_motion",
            lambda: AbstractValue.Make(GroundedMotion.empty()),
            self._calc_grounded_motion,
            prerequisites_of_calc={self._reference.ticket()})

    @property
    def config(self) -> FlowGroundingConfig:
        return self._config

    def grounding_result(self, reference: ReferenceVideo):
        """The cached GroundingResult of a reference (None if not seen)."""
        entry = self._cache.get(reference.id)
        if entry is not None and _same_reference(entry[0], reference):
            return entry[1]
        return None

    def _calc_grounded_motion(self, context, output):
        reference = self._reference.Eval(context)
        if not isinstance(reference, ReferenceVideo):
            raise TypeError(f"FlowGrounding: reference_video must be a "
                            f"ReferenceVideo, got "
                            f"{type(reference).__name__}")
        if reference.id == 0:
            output.set_value(GroundedMotion.empty())
            return
        result = self.grounding_result(reference)
        if result is None:
            result = run_grounding(reference, self._backends, self._config,
                                   arm_model=self._arm_model)
            self.num_groundings += 1
            self._cache[reference.id] = (reference, result)
            self._cache.move_to_end(reference.id)
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        output.set_value(result.motion)
