"""Known-answer tests of the grounding stage (novaplan_drake.flow_grounding).

Most tests use a synthetic scene that needs no renderer: a camera straight
above a table looks at a textured 5 cm block, whose top face moves rigidly
in the table's plane, so every frame is an exact image warp with known
depth. The real Lucas-Kanade tracker runs on its pixels; depth, masks and
grasps come from fakes with known answers.
"""

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from novaplan_drake.backends.embedded.point_tracker import (
    EmbeddedPointTracker)
from novaplan_drake.backends.protocols import (
    BackendUnavailableError, DepthResult, GraspCandidate, SegmentationResult)
from novaplan_drake.flow_grounding import (
    FlowGrounding, FlowGroundingConfig, GraspChoice, GroundingBackends,
    check_pose_sequence, count_points_in_gripper, grasp_carry_path,
    ground_reference_video, grounded_motion_from_relative_ee_transforms,
    check_hold_across_middle, select_grasp,
    grounded_motion_to_relative_ee_transforms, follow_hidden_carry,
    mask_rest_after,
    hand_depth_scale,
    motion_interval_from_tracks,
    object_motions_to_relative_transforms, push_onto_object, push_path,
    straightened_push,
    relative_transforms_to_object_motions, run_grounding,
    smooth_depth_in_masks, smooth_poses)
from novaplan_drake.grounding import GroundingError
from novaplan_drake.grounding.rigid import inverse_rigid, rotation_angle
from novaplan_drake.grounding.transforms import (
    load_relative_ee_transforms, save_relative_ee_transforms)
from novaplan_drake.types import (
    Action, CameraIntrinsics, GeneratedVideo, GroundedMotion, GroundingMode,
    HandTrack, MotionSourceKind, Observation, ReferenceVideo)

# ---------------------------------------------------------------------------
# The synthetic scene.

WIDTH, HEIGHT = 160, 120
INTRINSICS = CameraIntrinsics(WIDTH, HEIGHT, 600.0, 600.0, 79.5, 59.5)
CAMERA_HEIGHT = 0.7
HALF_BLOCK = 0.025
TOP_Z = 2 * HALF_BLOCK
# Straight down: x_C = -y_W, y_C = -x_W, z_C = -z_W.
X_WC = RigidTransform(RotationMatrix(np.column_stack(
    [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])),
    [0.5, 0.0, CAMERA_HEIGHT])
# The fake depth estimator's distortion: D_gen = (D - b) / s.
DEPTH_SCALE, DEPTH_OFFSET = 1.3, 0.1


def _texture(seed, size, low, high):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 1, (size, size)).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), 1.2)
    noise = (noise - noise.min()) / (noise.max() - noise.min())
    return (low + (high - low) * noise).astype(np.float32)


OBJECT_TEXTURE = _texture(1, 96, 20, 120)
TABLE_TEXTURE = _texture(2, 256, 140, 230)


def block_path(num_frames=11, shift=(0.015, -0.01), yaw_deg=15.0):
    """The block's poses: still for two frames, then a smooth move."""
    poses = []
    for k in range(num_frames):
        s = np.clip((k - 2) / max(num_frames - 4, 1), 0.0, 1.0)
        s = s ** 3 * (10 - 15 * s + 6 * s * s)
        poses.append(RigidTransform(
            RotationMatrix.MakeZRotation(math.radians(yaw_deg) * s),
            [0.5 + shift[0] * s, shift[1] * s, HALF_BLOCK]))
    return poses


def render(X_WO: RigidTransform):
    """(grey image, depth, mask) of the block at X_WO seen from above."""
    u, v = np.meshgrid(np.arange(WIDTH, dtype=np.float64),
                       np.arange(HEIGHT, dtype=np.float64))
    image = np.zeros((HEIGHT, WIDTH), np.float32)
    depth = np.zeros((HEIGHT, WIDTH), np.float32)

    def on_plane(z_W):
        z_C = CAMERA_HEIGHT - z_W
        x_C = (u - INTRINSICS.cx) * z_C / INTRINSICS.fx
        y_C = (v - INTRINSICS.cy) * z_C / INTRINSICS.fy
        return 0.5 - y_C, -x_C, z_C

    x, y, z_C = on_plane(0.0)
    table = cv2.remap(TABLE_TEXTURE, ((x - 0.3) / 0.4 * 255).astype(
        np.float32), ((y + 0.2) / 0.4 * 255).astype(np.float32),
        cv2.INTER_LINEAR)
    image[:] = table
    depth[:] = z_C
    x, y, z_C = on_plane(TOP_Z)
    R_OW = X_WO.rotation().inverse().matrix()
    dx, dy = x - X_WO.translation()[0], y - X_WO.translation()[1]
    a = R_OW[0, 0] * dx + R_OW[0, 1] * dy
    b = R_OW[1, 0] * dx + R_OW[1, 1] * dy
    mask = (np.abs(a) <= HALF_BLOCK) & (np.abs(b) <= HALF_BLOCK)
    top = cv2.remap(OBJECT_TEXTURE, ((a / HALF_BLOCK + 1) / 2 * 95).astype(
        np.float32), ((b / HALF_BLOCK + 1) / 2 * 95).astype(np.float32),
        cv2.INTER_LINEAR)
    image[mask] = top[mask]
    depth[mask] = z_C
    return image, depth, mask


def make_scene(path, textured=True):
    """(video, observation, true depth T x H x W, masks T x H x W)."""
    images, depths, masks = zip(*(render(X) for X in path))
    frames = np.stack([np.repeat(np.clip(image, 0, 255).astype(
        np.uint8)[..., None], 3, axis=2) for image in images])
    if not textured:
        frames[np.stack(masks)] = 60
    video = GeneratedVideo(frames=frames, fps=16.0, prompt="move the block",
                           seed=0, backend="synthetic")
    observation = Observation(rgb=frames[0].copy(),
                              depth=depths[0].astype(np.float32),
                              intrinsics=INTRINSICS, X_WC=X_WC)
    return video, observation, np.stack(depths), np.stack(masks)


class FakeDepth:
    """Relative depth D_gen = (D - b) / s of known depth (or given)."""

    def __init__(self, depth, is_metric=False, intrinsics=None):
        self.depth = depth
        self.is_metric = is_metric
        self.intrinsics = intrinsics

    def estimate_depth(self, frames, *, conditioning_observation=None):
        depth = self.depth if self.is_metric else (
            (self.depth - DEPTH_OFFSET) / DEPTH_SCALE)
        return DepthResult(depth=depth.astype(np.float32),
                           is_metric=self.is_metric,
                           intrinsics=self.intrinsics)


class FakeSegmenter:
    def __init__(self, masks):
        self.masks = masks

    def segment(self, frames, prompt, *, conditioning_observation=None):
        return SegmentationResult(masks=self.masks, prompt=prompt)


# A top-down grasp 2 cm below the top face's centre (O is at the centroid
# of the seen points, the top face): closing along world y.
TOP_DOWN = RotationMatrix(np.column_stack(
    [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]))


class FakeGrasp:
    def __init__(self, candidates=None):
        self.candidates = candidates if candidates is not None else [
            GraspCandidate(X_OG=RigidTransform(TOP_DOWN, [0.0, 0.0, -0.02]),
                           score=0.9, opening=0.05,
                           metadata={"pregrasp_opening": 0.06})]

    def propose_grasps(self, object_points_F, scene_points_F=None, *,
                       X_FO=None, max_grasps=10):
        return list(self.candidates)


class FailingDepth:
    def estimate_depth(self, frames, *, conditioning_observation=None):
        raise BackendUnavailableError("object-flow service", "POST /depth",
                                      "connection refused")


def backends_for(depth, masks, grasp=None, depth_backend=None):
    return GroundingBackends(
        depth=depth_backend or FakeDepth(depth),
        segmenter=FakeSegmenter(masks), tracker=EmbeddedPointTracker(),
        grasp=grasp or FakeGrasp(), hand=None)


ACTION = Action(text="move the block", track_object="block")


def reference_for(video, observation, id=7, mode=GroundingMode.AUTO):
    return ReferenceVideo(id=id, video=video, action=ACTION,
                          observation=observation, mode=mode)


def _motion_W(motion_C):
    X = X_WC.GetAsMatrix4()
    return X @ motion_C @ inverse_rigid(X)


@pytest.fixture(scope="module")
def synthetic():
    """The synthetic scene and its grounding (computed once)."""
    path = block_path()
    video, observation, depth, masks = make_scene(path)
    backends = backends_for(depth, masks)
    reference = reference_for(video, observation)
    result = run_grounding(reference, backends)
    return dict(path=path, video=video, observation=observation,
                depth=depth, masks=masks, backends=backends,
                reference=reference, result=result)


# ---------------------------------------------------------------------------
# The pipeline on the synthetic scene.


def test_synthetic_motion_is_recovered(synthetic):
    """The block's final motion is recovered to a millimetre and 0.5 deg."""
    result = synthetic["result"]
    motion = result.motion
    assert motion.valid, motion.rejection_reason
    assert motion.id == 7
    assert motion.source == MotionSourceKind.OBJECT
    path = synthetic["path"]
    true_W = path[-1].GetAsMatrix4() @ inverse_rigid(path[0].GetAsMatrix4())
    estimated_W = _motion_W(result.object_motions_C[-1])
    corners = np.array([[x, y, z] for x in (0.475, 0.525)
                        for y in (-0.025, 0.025) for z in (0.0, 0.05)])
    error = np.linalg.norm(corners @ estimated_W[:3, :3].T
                           + estimated_W[:3, 3]
                           - (corners @ true_W[:3, :3].T + true_W[:3, 3]),
                           axis=1)
    assert np.mean(error) < 0.001
    assert math.degrees(float(rotation_angle(
        estimated_W[:3, :3] @ true_W[:3, :3].T))) < 0.5


def test_depth_calibration_recovers_the_distortion(synthetic):
    """The affine fit undoes the fake estimator's D = 1.3 D_gen + 0.1."""
    calibration = synthetic["result"].depth_calibration
    assert calibration.scale == pytest.approx(DEPTH_SCALE, abs=1e-4)
    assert calibration.offset == pytest.approx(DEPTH_OFFSET, abs=1e-4)
    assert synthetic["result"].motion.quality["depth_calibration"][
        "method"] == "ransac_affine"


def test_end_effector_path_follows_the_grasp(synthetic):
    """X_WE carries the grasp along the path, from a pre-grasp above it."""
    motion = synthetic["result"].motion
    quality = motion.quality
    path_frames = np.array(quality["path_frame_indices"])
    grasp_index = int(np.flatnonzero(path_frames >= 0)[0])
    X_WE_grasp = motion.X_WE[grasp_index]
    # Pre-grasp: 8 cm back along the approach (straight down): above.
    np.testing.assert_allclose(
        motion.X_WE[0].translation(),
        X_WE_grasp.translation() + [0.0, 0.0, 0.08], atol=1e-9)
    # The grasp: 2 cm below the top face's centre, pointing down.
    np.testing.assert_allclose(X_WE_grasp.translation(), [0.5, 0.0, 0.03],
                               atol=0.002)
    assert X_WE_grasp.rotation().matrix()[2, 2] == pytest.approx(-1.0,
                                                                abs=1e-3)
    # The last carried pose is the grasp moved as the block moved.
    path = synthetic["path"]
    last = int(np.flatnonzero(path_frames >= 0)[-1])
    expected = (path[path_frames[last]].multiply(
        path[path_frames[grasp_index]].inverse())).multiply(X_WE_grasp)
    np.testing.assert_allclose(motion.X_WE[last].translation(),
                               expected.translation(), atol=0.0015)
    assert np.all(np.diff(motion.times) > 0) and motion.times[0] == 0.0
    assert motion.X_OE is not None


def test_gripper_opens_closes_and_opens(synthetic):
    """The gripper is open at the approach, closed in the carry, open after."""
    motion = synthetic["result"].motion
    gripper = motion.gripper
    path_frames = np.array(motion.quality["path_frame_indices"])
    carried = np.flatnonzero(path_frames >= 0)
    t_grasp, t_release = motion.times[carried[0]], motion.times[carried[-1]]
    assert gripper.opening_at(0.0) == pytest.approx(0.06)
    assert gripper.opening_at(t_grasp + 0.01) == 0.0
    assert gripper.opening_at(t_release + 0.01) == pytest.approx(0.06)
    # The pose holds while the gripper closes (a dwell).
    dwell = carried[0] + 1
    assert motion.times[dwell] - motion.times[carried[0]] == pytest.approx(
        0.8)
    np.testing.assert_allclose(motion.X_WE[dwell].translation(),
                               motion.X_WE[carried[0]].translation())


def test_carry_is_slower_than_the_video_by_the_time_scale(synthetic):
    """Carried poses are the video's frame times times time_scale apart."""
    motion = synthetic["result"].motion
    quality = motion.quality
    assert quality["time_scale"] == pytest.approx(2.5)
    path_frames = np.array(quality["path_frame_indices"])
    carried = np.flatnonzero(path_frames >= 0)[1:]
    frame_gaps = np.diff(path_frames[carried]) / 16.0
    np.testing.assert_allclose(np.diff(motion.times[carried]),
                               2.5 * frame_gaps, atol=1e-9)
    # The static lead-in is trimmed: the carry starts at the last frame
    # before the block has turned 1.5 degrees (frame 4 turns it by 2.2).
    assert quality["frame_indices"][0] == 3


def test_quality_is_json_with_the_switching_decision(synthetic):
    """The quality figures are JSON and say which flow was chosen and why."""
    quality = synthetic["result"].motion.quality
    json.dumps(quality, allow_nan=False)
    assert quality["switch"]["selected_flow"] == "object"
    assert quality["switch"]["switch_to_hand"] is False
    assert "theta_max 45.0" in quality["switch"]["reason"]
    assert quality["selected_flow"] == "object"
    assert set(quality["reanchor"]["methods"][1:]) == {"reanchored"}


def test_novaflow_mode_uses_object_flow(synthetic):
    """OBJECT_FLOW_ONLY grounds the same object motion (NovaFlow)."""
    reference = reference_for(synthetic["video"], synthetic["observation"],
                              id=8, mode=GroundingMode.OBJECT_FLOW_ONLY)
    motion = ground_reference_video(reference, synthetic["backends"])
    assert motion.valid and motion.source == MotionSourceKind.OBJECT
    assert motion.id == 8
    assert "never switching" in motion.quality["switch"]["reason"]


def test_same_input_gives_the_same_motion(synthetic):
    """Grounding is deterministic: the same reference, the same poses."""
    again = ground_reference_video(synthetic["reference"],
                                   synthetic["backends"])
    first = synthetic["result"].motion
    np.testing.assert_array_equal(again.times, first.times)
    for X_a, X_b in zip(again.X_WE, first.X_WE):
        np.testing.assert_array_equal(X_a.GetAsMatrix4(), X_b.GetAsMatrix4())


def test_no_grasp_is_a_rejection(synthetic):
    """No grasp along the path: rejected with the reason, not a crash."""
    side = RigidTransform(RotationMatrix.MakeXRotation(math.pi / 2),
                          [0.0, 0.0, -0.02])
    backends = backends_for(synthetic["depth"], synthetic["masks"],
                            grasp=FakeGrasp([GraspCandidate(
                                X_OG=side, score=1.0, opening=0.05)]))
    motion = ground_reference_video(synthetic["reference"], backends)
    assert not motion.valid
    assert "no reachable, collision-free grasp" in motion.rejection_reason
    assert motion.quality["grasp"]["rejections"]
    empty = ground_reference_video(
        synthetic["reference"], backends_for(
            synthetic["depth"], synthetic["masks"], grasp=FakeGrasp([])))
    assert "no grasp" in empty.rejection_reason


def test_flip_switches_to_hand_flow():
    """A 60 degree turn between two frames makes the rule ask for hands."""
    path = block_path()
    path = path[:6] + [RigidTransform(
        X.rotation() @ RotationMatrix.MakeZRotation(math.radians(60)),
        X.translation()) for X in path[6:]]
    video, observation, depth, masks = make_scene(path)
    backends = backends_for(depth, masks)
    motion = ground_reference_video(reference_for(video, observation),
                                    backends)
    assert not motion.valid
    assert motion.quality["switch"]["switch_to_hand"] is True
    assert "object flow invalid" in motion.rejection_reason
    assert "hand flow invalid" in motion.rejection_reason
    novaflow = ground_reference_video(
        reference_for(video, observation, mode=GroundingMode.OBJECT_FLOW_ONLY),
        backends)
    assert not novaflow.valid
    assert "object flow only" in novaflow.rejection_reason
    assert "hand" not in novaflow.rejection_reason.split(":")[0]


# ---------------------------------------------------------------------------
# Bad input: rejections (or clear errors), never a crash.


def test_empty_reference_gives_the_empty_motion():
    """The reference with id 0 grounds to GroundedMotion.empty()."""
    motion = ground_reference_video(ReferenceVideo.empty(),
                                    GroundingBackends(None, None, None, None))
    assert motion.id == 0 and not motion.valid


def test_empty_mask_is_rejected(synthetic):
    """An empty frame-0 mask is a rejection that says so."""
    masks = np.zeros_like(synthetic["masks"])
    motion = ground_reference_video(
        synthetic["reference"], backends_for(synthetic["depth"], masks))
    assert not motion.valid and motion.id == 7
    assert "empty mask" in motion.rejection_reason


def test_one_frame_video_is_rejected(synthetic):
    """A one-frame video has no motion to ground."""
    video = synthetic["video"]
    single = GeneratedVideo(frames=video.frames[:1], fps=16.0, prompt="",
                            seed=0, backend="synthetic")
    motion = ground_reference_video(
        reference_for(single, synthetic["observation"]),
        backends_for(synthetic["depth"][:1], synthetic["masks"][:1]))
    assert not motion.valid and "1 frame" in motion.rejection_reason


def test_all_nan_depth_is_rejected(synthetic):
    """Depth without one valid pixel fails the calibration, by count."""
    depth = np.full_like(synthetic["depth"], np.nan)
    motion = ground_reference_video(
        synthetic["reference"], backends_for(depth, synthetic["masks"]))
    assert not motion.valid
    assert "depth calibration failed" in motion.rejection_reason
    assert "found 0" in motion.rejection_reason


def test_mismatched_image_size_and_intrinsics_is_rejected(synthetic):
    """A video whose shape does not fit the observation's camera: rejected."""
    square = GeneratedVideo(
        frames=np.zeros((3, 100, 100, 3), np.uint8), fps=16.0, prompt="",
        seed=0, backend="synthetic")
    motion = ground_reference_video(
        reference_for(square, synthetic["observation"]),
        backends_for(np.ones((3, 100, 100)), np.ones((3, 100, 100), bool)))
    assert not motion.valid and "aspect ratio" in motion.rejection_reason
    wrong = CameraIntrinsics(80, 80, 100.0, 100.0, 40.0, 40.0)
    motion = ground_reference_video(
        synthetic["reference"], backends_for(
            synthetic["depth"], synthetic["masks"],
            depth_backend=FakeDepth(synthetic["depth"], intrinsics=wrong)))
    assert not motion.valid and "bad input" in motion.rejection_reason
    assert "intrinsics" in motion.rejection_reason


def test_untextured_object_is_rejected(synthetic):
    """No trackable points on the object: rejected with the count."""
    video, observation, depth, masks = make_scene(synthetic["path"],
                                                  textured=False)
    motion = ground_reference_video(reference_for(video, observation),
                                    backends_for(depth, masks))
    assert not motion.valid
    assert "trackable points" in motion.rejection_reason


def test_failing_backend_is_a_rejection(synthetic):
    """A backend that is down gives a rejection naming the service."""
    motion = ground_reference_video(
        synthetic["reference"], backends_for(
            synthetic["depth"], synthetic["masks"],
            depth_backend=FailingDepth()))
    assert not motion.valid
    assert "object-flow service" in motion.rejection_reason


def test_bad_config_names_the_field():
    """A bad config value raises ValueError naming the field."""
    with pytest.raises(ValueError, match="compute_hand_flow"):
        FlowGroundingConfig(compute_hand_flow="sometimes")
    with pytest.raises(ValueError, match="time_scale"):
        FlowGroundingConfig(time_scale=0.0)
    with pytest.raises(ValueError, match="reanchor_gap_min_seen"):
        FlowGroundingConfig(reanchor_gap_min_seen=1.5)
    with pytest.raises(ValueError, match="reanchor_grid_max_points"):
        FlowGroundingConfig(reanchor_grid_max_points=-1)
    with pytest.raises(ValueError, match="carry_sweep_verbs"):
        FlowGroundingConfig(carry_sweep_verbs="hang")
    with pytest.raises(ValueError, match="carry_sweep_verbs"):
        FlowGroundingConfig(carry_sweep_verbs=("hang", ""))
    with pytest.raises(ValueError, match="set_down_cell_m"):
        FlowGroundingConfig(set_down_cell_m=0.0)
    with pytest.raises(ValueError, match="set_down_min_cover"):
        FlowGroundingConfig(set_down_min_cover=1.5)
    with pytest.raises(ValueError, match="set_down_clearance_m"):
        FlowGroundingConfig(set_down_clearance_m=-0.001)
    for name in ("reanchor_static_min_iou", "hand_contact_search_frames",
                 "top_only_extrusion_m",
                 "reanchor_first_pass_forward_backward_px"):
        with pytest.raises(ValueError, match=name):
            FlowGroundingConfig(**{name: -1})


# ---------------------------------------------------------------------------
# The LeafSystem, through Drake's harness.


def test_system_ports_and_empty_reference():
    """FlowGrounding has its ports and grounds the empty reference to empty."""
    system = FlowGrounding(GroundingBackends(None, None, None, None))
    assert isinstance(system, LeafSystem)
    assert system.num_input_ports() == 1 and system.num_output_ports() == 1
    context = system.CreateDefaultContext()
    system.GetInputPort("reference_video").FixValue(context,
                                                    ReferenceVideo.empty())
    motion = system.GetOutputPort("grounded_motion").Eval(context)
    assert isinstance(motion, GroundedMotion)
    assert motion.id == 0 and not motion.valid
    assert system.num_groundings == 0


def test_system_grounds_once_per_reference(synthetic):
    """Repeated evaluations of one reference run the pipeline once."""
    system = FlowGrounding(synthetic["backends"])
    context = system.CreateDefaultContext()
    port = system.GetInputPort("reference_video")
    port.FixValue(context, synthetic["reference"])
    output = system.GetOutputPort("grounded_motion")
    first = output.Eval(context)
    assert first.valid and first.id == synthetic["reference"].id
    np.testing.assert_array_equal(first.times,
                                  synthetic["result"].motion.times)
    # A fresh context (as after a re-fix of the same reference) hits the
    # system's cache too.
    other = system.CreateDefaultContext()
    port.FixValue(other, synthetic["reference"])
    assert output.Eval(other) is first
    port.FixValue(context, synthetic["reference"])
    assert output.Eval(context) is first
    assert system.num_groundings == 1
    assert system.grounding_result(synthetic["reference"]) is not None


def test_system_grounds_a_new_reference_again(synthetic):
    """A new reference id is grounded anew, and its id is kept."""
    masks = np.zeros_like(synthetic["masks"])
    system = FlowGrounding(backends_for(synthetic["depth"], masks))
    context = system.CreateDefaultContext()
    port = system.GetInputPort("reference_video")
    for reference_id in (3, 4):
        port.FixValue(context, reference_for(
            synthetic["video"], synthetic["observation"], id=reference_id))
        motion = system.GetOutputPort("grounded_motion").Eval(context)
        assert motion.id == reference_id and not motion.valid
        assert "empty mask" in motion.rejection_reason
    assert system.num_groundings == 2


# ---------------------------------------------------------------------------
# NovaPlan's relative_ee_transforms convention.


def test_relative_ee_transforms_round_trip(synthetic, tmp_path):
    """GroundedMotion -> relative_ee_transforms.npy -> GroundedMotion."""
    motion = synthetic["result"].motion
    deltas, indices = grounded_motion_to_relative_ee_transforms(
        motion, X_WC)
    np.testing.assert_allclose(deltas[0], np.eye(4), atol=1e-12)
    assert indices.dtype == np.int64 and np.all(np.diff(indices) > 0)
    path = tmp_path / "relative_ee_transforms.npy"
    save_relative_ee_transforms(path, deltas)
    loaded = load_relative_ee_transforms(path)
    path_frames = np.array(motion.quality["path_frame_indices"])
    carried = np.flatnonzero(path_frames >= 0)
    back = grounded_motion_from_relative_ee_transforms(
        loaded, indices, X_WC, motion.X_WE[carried[0]], id=motion.id,
        fps=16.0, time_scale=2.5)
    assert len(back.X_WE) == carried.size
    for X_back, k in zip(back.X_WE, carried):
        np.testing.assert_allclose(X_back.GetAsMatrix4(),
                                   motion.X_WE[k].GetAsMatrix4(), atol=1e-9)
    # The dwell while closing is not a video frame: only carried frames
    # keep their time offsets.
    np.testing.assert_allclose(
        back.times[1:] - back.times[1],
        motion.times[carried[1:]] - motion.times[carried[1]], atol=1e-9)
    every, every_index = grounded_motion_to_relative_ee_transforms(
        motion, X_WC, video_frames_only=False)
    assert every.shape[0] == len(motion.X_WE)
    np.testing.assert_array_equal(every_index, np.arange(len(motion.X_WE)))


def test_object_motion_deltas_round_trip(synthetic):
    """Object motions to adjacent deltas and back, exactly."""
    motions = synthetic["result"].object_motions_C
    deltas = object_motions_to_relative_transforms(motions)
    np.testing.assert_allclose(relative_transforms_to_object_motions(deltas),
                               motions, atol=1e-12)


def test_rejected_motion_has_no_relative_transforms():
    """A rejected motion cannot be written as relative transforms."""
    with pytest.raises(GroundingError, match="rejected"):
        grounded_motion_to_relative_ee_transforms(
            GroundedMotion.rejected(5, "no grasp"), X_WC)


# ---------------------------------------------------------------------------
# The pieces.


def test_smoothed_depth_keeps_a_plane_and_the_silhouette():
    """Averaging a slanted plane changes nothing; off the mask is NaN."""
    u, v = np.meshgrid(np.arange(40.0), np.arange(30.0))
    plane = (0.6 + 0.001 * u + 0.0005 * v).astype(np.float32)[None]
    mask = np.zeros((1, 30, 40), bool)
    mask[0, 5:25, 5:35] = True
    smoothed = smooth_depth_in_masks(plane, mask, radius_px=3, erosion_px=0)
    inner = np.zeros_like(mask)
    inner[0, 8:22, 8:32] = True
    np.testing.assert_allclose(smoothed[inner], plane[inner], atol=1e-6)
    assert np.all(np.isnan(smoothed[~mask]))
    noisy = plane + np.random.default_rng(0).normal(
        0, 0.005, plane.shape).astype(np.float32)
    denoised = smooth_depth_in_masks(noisy, mask, radius_px=3, erosion_px=0)
    assert np.std((denoised - plane)[inner]) < 0.3 * np.std(
        (noisy - plane)[inner])


def test_motion_interval_from_tracks():
    """Still, then moving from frame 5 to 12, then still: (5, 12)."""
    positions = np.zeros(20)
    positions[5:13] = np.cumsum(np.full(8, 3.0))
    positions[13:] = positions[12]
    tracks = np.zeros((20, 10, 2))
    tracks[..., 0] = positions[:, None] + np.linspace(0, 9, 10)
    visible = np.ones((20, 10), bool)
    assert motion_interval_from_tracks(tracks, visible) == (4, 12)
    assert motion_interval_from_tracks(np.zeros((20, 10, 2)),
                                       visible) is None


def _carry_into_a_box(rest_mask_pixels=0, tracks_return=False,
                      steps=(0, 0, 20, 20, 20, 20, 20, 20, 15, 2, 1, 2, 30,
                             30), object_stops=9):
    """A hand carrying an object 20 px/frame from frame 2; the object's 10
    tracks run out at frame 7 as it goes into a box; the hand stops at
    frame 9 and withdraws from frame 12. The object's mask (10 x 10 px)
    moves with the hand until `object_stops`; from frame 8 it shows
    `rest_mask_pixels` of it."""
    num_frames = 15
    visibility = np.zeros((num_frames, 10), bool)
    visibility[:8] = True
    if tracks_return:
        visibility[12:] = True
    u = np.concatenate([[0.0], np.cumsum(steps)])
    masks = np.zeros((num_frames, 40, 400), bool)
    for k in range(num_frames):
        left = int(u[min(k, object_stops)])
        width = 10 if k < 8 else rest_mask_pixels // 10
        masks[k, 10:20, left:left + width] = True
    pixels = np.zeros((num_frames, 21, 2))
    pixels[:, :, 0] = u[:, None] + np.arange(21)[None, :]
    track = HandTrack(keypoints_C=np.ones((num_frames, 21, 3)),
                      keypoints_px=pixels,
                      valid=np.ones(num_frames, dtype=bool))
    return visibility, masks, track


def test_follow_hidden_carry_runs_to_where_the_hand_stops():
    """The tracks end at frame 7 with the object moving: the interval
    runs on to the hand's stop (frame 9), released hidden; an object back
    in view there is not hidden; tracks that come back or a hand already
    still keep the tracks' interval."""
    config = FlowGroundingConfig()
    visibility, masks, track = _carry_into_a_box()
    assert follow_hidden_carry((1, 7), visibility, masks, track,
                               config) == ((1, 9), True)
    visibility, masks, track = _carry_into_a_box(rest_mask_pixels=60)
    assert follow_hidden_carry((1, 7), visibility, masks, track,
                               config) == ((1, 9), False)
    visibility, masks, track = _carry_into_a_box(tracks_return=True)
    assert follow_hidden_carry((1, 7), visibility, masks, track,
                               config) is None
    visibility, masks, track = _carry_into_a_box()
    assert follow_hidden_carry((1, 10), visibility, masks, track,
                               config) is None
    # A hand whose jitter (11-12 px) never falls to half its carrying
    # speed rests at its slowest before it withdraws at 50 px/frame
    # (sorting seed 7's yellow block had been let go where its tracks
    # ended, in the air).
    jittery = (0, 0, 20, 20, 20, 20, 20, 20, 15, 12, 11, 12, 50, 50)
    visibility, masks, track = _carry_into_a_box(steps=jittery)
    assert follow_hidden_carry((1, 7), visibility, masks, track,
                               config) == ((1, 9), True)
    assert follow_hidden_carry(
        (1, 7), visibility, masks, track,
        FlowGroundingConfig(hand_withdraw_speed_factor=3.0)) is None
    # A hand still where the tracks end (it closed on the object there)
    # rests where it stops after the carry, not there (assembly_jammed
    # seed 9's lying peg was let go before it was lifted).
    closes_then_carries = (0, 0, 20, 20, 20, 20, 20, 2, 1, 2, 20, 20, 2, 1)
    visibility, masks, track = _carry_into_a_box(steps=closes_then_carries)
    assert follow_hidden_carry((1, 7), visibility, masks, track,
                               config) == ((1, 12), True)
    # Tracks that end as the hand closes on the object (5-6 px/frame):
    # the lift and the carry (25) are faster than the withdrawal's
    # threshold too; the object is let go where the hand slows between
    # them and its leaving (40), not where the tracks end.
    grasp_then_carry = (0, 6, 5, 6, 5, 6, 5, 6, 25, 25, 25, 9, 8, 40)
    visibility, masks, track = _carry_into_a_box(steps=grasp_then_carry)
    assert follow_hidden_carry((1, 7), visibility, masks, track,
                               config) == ((1, 11), True)
    with pytest.raises(ValueError, match="hand_rest_speed_fraction"):
        FlowGroundingConfig(hand_rest_speed_fraction=0.0)
    with pytest.raises(ValueError, match="hand_withdraw_speed_factor"):
        FlowGroundingConfig(hand_withdraw_speed_factor=1.0)


def test_follow_hidden_carry_ends_where_the_seen_object_stops():
    """Without its tracks but still seen, the object is let go where its
    mask stops (frame 11), though the hand seems to pause at frame 9 (a
    carry along the view: search seed 9's block was let go at the top of
    its arc); a mask lost on the way leaves it to the hand."""
    config = FlowGroundingConfig()
    visibility, masks, track = _carry_into_a_box(rest_mask_pixels=60,
                                                 object_stops=11)
    assert mask_rest_after(masks, 7, speed_fraction=0.1,
                           min_area_fraction=0.5) == 11
    assert follow_hidden_carry((1, 7), visibility, masks, track,
                               config) == ((1, 11), False)
    visibility, masks, track = _carry_into_a_box(rest_mask_pixels=30,
                                                 object_stops=11)
    assert mask_rest_after(masks, 7, speed_fraction=0.1,
                           min_area_fraction=0.5) is None
    assert follow_hidden_carry((1, 7), visibility, masks, track,
                               config) == ((1, 9), True)
    with pytest.raises(ValueError, match="hand_follow_mask_rest_fraction"):
        FlowGroundingConfig(hand_follow_mask_rest_fraction=0.0)


def test_a_mask_still_where_the_tracks_end_has_not_yet_come_to_rest():
    """A 10 x 10 px mask that holds still for two frames where its tracks
    end (frame 4, the start of a lift), then moves 10 px a frame, comes
    to rest at frame 9, not at 4; one that never moves on has no rest."""
    u = [0, 5, 10, 15, 20, 20, 20, 30, 40, 50, 50, 50, 50]
    masks = np.zeros((len(u), 20, 80), bool)
    for k, left in enumerate(u):
        masks[k, 5:15, left:left + 10] = True
    assert mask_rest_after(masks, 4, speed_fraction=0.1,
                           min_area_fraction=0.5) == 9
    still = masks.copy()
    still[5:] = masks[4]
    assert mask_rest_after(still, 4, speed_fraction=0.1,
                           min_area_fraction=0.5) is None


def test_smooth_poses_keeps_curves_and_the_ends():
    """A quadratic path stays exact; noise shrinks; the ends are kept."""
    frames = np.arange(12)
    X = np.tile(np.eye(4), (12, 1, 1))
    X[:, :3, 3] = np.stack([0.01 * frames, 0.002 * frames ** 2,
                            np.zeros(12)], axis=1)
    np.testing.assert_allclose(smooth_poses(X, frames, 2.0), X, atol=1e-12)
    noisy = X.copy()
    noisy[:, :3, 3] += np.random.default_rng(1).normal(0, 0.003, (12, 3))
    smoothed = smooth_poses(noisy, frames, 2.0)
    np.testing.assert_array_equal(smoothed[[0, -1]], noisy[[0, -1]])
    assert (np.linalg.norm(smoothed[1:-1, :3, 3] - X[1:-1, :3, 3])
            < np.linalg.norm(noisy[1:-1, :3, 3] - X[1:-1, :3, 3]))


def test_gripper_boxes():
    """Fingers and palm occupy their boxes; between the pads is free."""
    config = FlowGroundingConfig()
    points = np.array([[0.0, 0.0, 0.0],  # between the pads
                       [0.0, 0.04, 0.0],  # in a finger, 5 cm opening
                       [0.0, 0.0, -0.08],  # in the palm
                       [0.0, 0.2, 0.0]])  # far away
    assert count_points_in_gripper(points[:1], 0.05, config) == 0
    assert count_points_in_gripper(points[1:2], 0.05, config) == 1
    assert count_points_in_gripper(points[2:3], 0.05, config) == 1
    assert count_points_in_gripper(points, 0.05, config) == 2


def test_pose_checks_name_the_problem():
    """Tilt, the support and the reach each reject with their reason."""
    config = FlowGroundingConfig()
    down = RigidTransform(TOP_DOWN, [0.5, 0.0, 0.05])
    assert check_pose_sequence([down], [0.05], None, None, 0.0,
                               config) == ""
    sideways = RigidTransform(RotationMatrix.MakeXRotation(math.pi / 2)
                              @ TOP_DOWN, [0.5, 0.0, 0.1])
    assert "from straight down" in check_pose_sequence(
        [sideways], [0.05], None, None, 0.0, config)
    low = RigidTransform(TOP_DOWN, [0.5, 0.0, 0.01])
    assert "below the support" in check_pose_sequence(
        [low], [0.05], None, None, 0.0, config)
    far = RigidTransform(TOP_DOWN, [1.2, 0.0, 0.1])
    assert "from the shoulder" in check_pose_sequence(
        [far], [0.05], None, None, 0.0, config)


def _handle_grasp_rotation(tilt_deg=64.0):
    """A TCP that approaches a drawer's bar handle from the front (toward
    -x, tilted tilt_deg from straight down) and closes up and down across
    the bar (its y axis nearly vertical): search seed 7's left drawer."""
    a = math.radians(tilt_deg)
    return RotationMatrix(np.column_stack([
        [0.0, -1.0, 0.0], [-math.cos(a), 0.0, math.sin(a)],
        [-math.sin(a), 0.0, -math.cos(a)]]))


def test_the_next_grasps_are_checked_only_when_the_first_all_fail():
    """Search seed 7: the proposer's 20 best grasps of the left drawer's
    bar all approached near-horizontally, beyond the tilt limit; its 30th
    came from above. The next ones (to max_grasp_candidates_fallback) are
    checked only when none of the first works, so a grasp that worked
    before is still the one taken."""
    X_WO_path = [RigidTransform([0.55 + 0.1 * s, 0.09, 0.05])
                 for s in np.linspace(0.0, 1.0, 8)]
    sideways = RigidTransform(_handle_grasp_rotation(85.0), [0, 0, 0])
    from_above = RigidTransform(_handle_grasp_rotation(30.0), [0, 0, 0])

    class Proposer:
        def __init__(self, good):
            self.good = set(good)
            self.asked = None

        def propose_grasps(self, object_points_W, scene_points_W, X_FO,
                           max_grasps):
            self.asked = max_grasps
            return [GraspCandidate(from_above if k in self.good
                                   else sideways, 1.0 - 0.01 * k,
                                   opening=0.012)
                    for k in range(max_grasps)]

    bar_W = np.array([[0.55, y, z] for y in np.linspace(0.04, 0.14, 11)
                      for z in (0.044, 0.05, 0.056)])
    table_W = np.array([[x, y, 0.0] for x in np.linspace(0.3, 0.9, 31)
                        for y in np.linspace(-0.2, 0.4, 31)])
    config = FlowGroundingConfig()
    late = Proposer(good=[29])
    grasp = select_grasp(bar_W, table_W, X_WO_path, late, config,
                         carry_sweep=False)
    assert late.asked == config.max_grasp_candidates_fallback == 40
    assert grasp.success, grasp.reason
    assert grasp.score == pytest.approx(1.0 - 0.29)
    # Good ones at 12 and 29: the 12th, as with 20 candidates alone.
    both = select_grasp(bar_W, table_W, X_WO_path, Proposer(good=[12, 29]),
                        config, carry_sweep=False)
    assert both.score == pytest.approx(1.0 - 0.12)
    only_twenty = dataclasses.replace(config,
                                      max_grasp_candidates_fallback=20)
    refused = select_grasp(bar_W, table_W, X_WO_path, Proposer(good=[29]),
                           only_twenty, carry_sweep=False)
    assert not refused.success
    assert "(20 candidates; first: grasp 0: pose 0: approach axis 85 deg" \
        in refused.reason, refused.reason


def test_an_insertion_s_grasp_holds_the_peg_across_its_middle():
    """Assembly seed 3: the carry sweep's preference for grasps near a
    peg's top took one that held the 70 mm green peg by its top 22 mm,
    and it swung out of the fingers. For an insertion a grasp whose
    fingertips end above the peg's middle is rejected; the deeper one is
    taken. Without the check the top one (the proposer's best) is."""
    peg_W = np.array([[0.5 + 0.018 * math.cos(a), 0.018 * math.sin(a), z]
                      for a in np.linspace(0.0, 2 * math.pi, 24)
                      for z in np.linspace(0.0, 0.07, 15)])
    X_WO_path = [RigidTransform([0.5, 0.0, 0.035 + 0.08 * s])
                 for s in np.linspace(0.0, 1.0, 6)]
    # TCPs 1 mm and 25 mm below the top, approaching straight down (in the
    # object's frame, whose origin is the peg's middle).
    by_the_top = RigidTransform(TOP_DOWN, [0.0, 0.0, 0.034])
    across = RigidTransform(TOP_DOWN, [0.0, 0.0, 0.010])

    class Proposer:
        def propose_grasps(self, object_points_W, scene_points_W, X_FO,
                           max_grasps):
            return [GraspCandidate(by_the_top, 0.9, opening=0.036),
                    GraspCandidate(across, 0.8, opening=0.036)]

    table_W = np.array([[x, y, 0.0] for x in np.linspace(0.3, 0.7, 21)
                        for y in np.linspace(-0.2, 0.2, 21)])
    config = FlowGroundingConfig()
    held = select_grasp(peg_W, table_W, X_WO_path, Proposer(), config,
                        carry_sweep=False, hold_across_middle=True)
    assert held.success, held.reason
    assert held.score == pytest.approx(0.8)
    assert any("short of the object's middle" in r
               for r in held.rejections), held.rejections
    unchecked = select_grasp(peg_W, table_W, X_WO_path, Proposer(), config,
                             carry_sweep=False)
    assert unchecked.score == pytest.approx(0.9)
    assert check_hold_across_middle(
        X_WO_path[0].multiply(across), peg_W, config) == ""
    with pytest.raises(ValueError, match="hold_across_middle_verbs"):
        FlowGroundingConfig(hold_across_middle_verbs="insert")


def test_a_first_pose_reached_only_loosely_is_rejected():
    """The pre-grasp of assembly seed 0's second motion (2026-12-21): the
    path check's IK (1 mm, 1 degree) reached it at the edge of its box,
    the motion source's (0.2 mm, 0.2 degree) did not, and the motion failed
    before it moved. The first pose is now checked as the source solves
    it; a comfortable pre-grasp still passes."""
    from novaplan_drake.station import MakeArmControlModel, MakeStation
    from novaplan_drake.tasks import get_task
    scenario = get_task("assembly").load_scenario()
    arm_model = MakeArmControlModel(scenario, MakeStation(scenario))
    edge = RigidTransform(np.array([
        [-0.7462889560892894, 0.5073497071634898, -0.4308701296913956,
         0.6722934204079464],
        [0.6124254152262818, 0.7769491890475706, -0.1458940314860035,
         0.10617881627015306],
        [0.2607449036972265, -0.37275492254220266, -0.8905424543032636,
         0.13124003302627046],
        [0.0, 0.0, 0.0, 1.0]]))
    comfortable = RigidTransform(TOP_DOWN, [0.5, 0.0, 0.15])
    config = FlowGroundingConfig()
    loose = dataclasses.replace(config, check_first_pose_strictly=False)
    for first in (edge, comfortable):
        assert check_pose_sequence([first, first], [0.05] * 2, None, None,
                                   0.0, loose, arm_model) == ""
    assert check_pose_sequence([comfortable, comfortable], [0.05] * 2, None,
                               None, 0.0, config, arm_model) == ""
    why = check_pose_sequence([edge, edge], [0.05] * 2, None, None, 0.0,
                              config, arm_model)
    assert "cannot reach the first pose" in why, why


def test_carry_slows_down_to_the_speed_limit():
    """A carry faster than the limit gets a larger time scale."""
    config = FlowGroundingConfig(max_translational_speed=0.1)
    poses = [RigidTransform(TOP_DOWN, [0.5 + 0.02 * k, 0.0, 0.1])
             for k in range(5)]
    grasp = GraspChoice(True, "", width=0.05, pregrasp_opening=0.06)
    times, X_WE, gripper, frames, scale = grasp_carry_path(
        poses, np.arange(5), 16.0, grasp, config)
    # 2 cm per 1/16 s is 0.32 m/s: 3.2 times slower gives 0.1 m/s.
    assert scale == pytest.approx(3.2)
    carried = [k for k, frame in enumerate(frames) if frame >= 0]
    speeds = [np.linalg.norm(X_WE[b].translation() - X_WE[a].translation())
              / (times[b] - times[a]) for a, b in zip(carried[1:],
                                                      carried[2:])]
    assert max(speeds) == pytest.approx(0.1)
    assert len(X_WE) == len(times) == len(frames)


def test_fractional_carry_frames_keep_their_times_but_are_no_video_frames():
    """A refitted insertion's own pace: fractional frames time the carry
    (at the time scale) and label no video frame."""
    config = FlowGroundingConfig()
    poses = [RigidTransform(TOP_DOWN, [0.5 + 0.002 * k, 0.0, 0.1])
             for k in range(4)]
    grasp = GraspChoice(True, "", width=0.05, pregrasp_opening=0.06)
    carry_frames = np.array([10.0, 10.25, 10.5, 11.0])
    times, X_WE, gripper, frames, scale = grasp_carry_path(
        poses, carry_frames, 16.0, grasp, config)
    # The grasp, the dwell while the gripper closes, then the carry.
    start = frames.index(10) + 1
    assert frames[start + 1:start + 4] == [-1, -1, 11]
    assert [times[start + k] - times[start] for k in (1, 3)] == (
        pytest.approx([config.time_scale * 0.25 / 16.0,
                       config.time_scale * 1.0 / 16.0]))


def test_push_points_the_closed_gripper_along_the_push():
    """The push keeps the gripper closed, x along the push, F on the tip."""
    config = FlowGroundingConfig()
    tips = np.array([[0.5 + 0.01 * k, 0.0, 0.03] for k in range(6)])
    times, X_WE, gripper, frames, _ = push_path(tips, np.arange(6), 16.0,
                                                0.0, config)
    assert gripper.opening_at(0.0) == 0.0
    first = frames.index(0)
    R = X_WE[first].rotation().matrix()
    np.testing.assert_allclose(R[:, 0], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, -1.0], atol=1e-12)
    # F, 12 mm ahead of the TCP, sits 11 mm behind the fingertip.
    p_F = X_WE[first].multiply([0.0, 0.0, 0.012])
    np.testing.assert_allclose(p_F, tips[0] - [0.011, 0.0, 0.0],
                               atol=1e-12)
    # The pre-contact pose is behind and above the first contact.
    assert X_WE[0].translation()[0] < X_WE[first].translation()[0]
    assert X_WE[0].translation()[2] > X_WE[first].translation()[2]


def test_push_runs_low_on_the_pushed_object():
    """With the object's lowest visible point known, the fingertips run 6
    mm above it, however high on the face the imagined fingertip touched
    (a top-edge push tips a cube), and never below the support's
    clearance; a fingertip already lower keeps its height."""
    config = FlowGroundingConfig()
    tips_below_F = config.fingertip_ahead_of_tcp_m - \
        config.push_point_ahead_of_tcp_m
    top_edge = np.array([[0.5 + 0.01 * k, 0.0, 0.150] for k in range(6)])
    _, X_WE, _, frames, _ = push_path(top_edge, np.arange(6), 16.0, 0.0,
                                      config, object_bottom=0.1016)
    for k in range(6):
        p_F = X_WE[frames.index(k)].multiply([0.0, 0.0, 0.012])
        assert p_F[2] - tips_below_F == pytest.approx(0.1016 + 0.006)
    low = top_edge - [0.0, 0.0, 0.045]  # 105 mm: under the 107.6 mm aim
    _, X_WE, _, frames, _ = push_path(low, np.arange(6), 16.0, 0.0, config,
                                      object_bottom=0.1016)
    p_F = X_WE[frames.index(0)].multiply([0.0, 0.0, 0.012])
    assert p_F[2] == pytest.approx(0.105)
    # On the table: the support's clearance is the floor.
    _, X_WE, _, frames, _ = push_path(top_edge, np.arange(6), 16.0, 0.0,
                                      config, object_bottom=-0.01)
    p_F = X_WE[frames.index(0)].multiply([0.0, 0.0, 0.012])
    assert p_F[2] - tips_below_F == pytest.approx(
        config.min_support_clearance_m)
    with pytest.raises(ValueError, match="push_tip_above_object_bottom_m"):
        FlowGroundingConfig(push_tip_above_object_bottom_m=-0.01)


def test_a_wandering_fingertip_becomes_one_straight_push():
    """Stacking seed 9's fingertip: 2 mm on, a 75 mm sweep sideways and
    back, 21 mm net. The push runs straight along the net push, never
    back, and no point leaves the segment."""
    tips = np.array([[0.5505, -0.1759, 0.08], [0.5524, -0.1737, 0.08],
                     [0.5778, -0.1516, 0.08], [0.5899, -0.1113, 0.08],
                     [0.5769, -0.1302, 0.08], [0.5561, -0.1587, 0.08],
                     [0.5509, -0.1546, 0.08]])
    straight = straightened_push(tips)
    np.testing.assert_allclose(straight[[0, -1]], tips[[0, -1]])
    span = tips[-1, :2] - tips[0, :2]
    along = (straight[:, :2] - tips[0, :2]) @ span / (span @ span)
    assert np.all(np.diff(along) >= -1e-12)
    assert along.min() >= 0.0 and along.max() <= 1.0 + 1e-12
    across = np.cross(np.append(span, 0.0) / np.linalg.norm(span),
                      np.c_[straight[:, :2] - tips[0, :2],
                            np.zeros(len(tips))])[:, 2]
    np.testing.assert_allclose(across, 0.0, atol=1e-12)
    travel = np.linalg.norm(np.diff(straight[:, :2], axis=0), axis=1).sum()
    assert travel == pytest.approx(np.linalg.norm(span))
    # A straight path is kept as it is.
    line = np.array([[0.5 + 0.01 * k, 0.0, 0.03] for k in range(6)])
    np.testing.assert_allclose(straightened_push(line), line)


def _cube_points(centre_xy, bottom=0.0508, side=0.0508, step=0.004):
    """A cube's top face and sides as points (world axes)."""
    h = side / 2
    axis = np.linspace(-h, h, int(round(side / step)) + 1)
    top = np.array([[x, y, bottom + side] for x in axis for y in axis])
    sides = np.array([[x, s * h, z] for x in axis for s in (-1, 1)
                      for z in bottom + h + axis])
    points = np.vstack([top, sides, sides[:, [1, 0, 2]]])
    points[:, :2] += centre_xy
    return points


def test_a_push_is_laid_onto_the_object_it_pushes():
    """Stacking seed 9: the hand flow's contact 34 mm inside the green
    block and 21 mm of fingertip travel; the object flow moved the block
    12 mm along +y. The push starts 5 mm short of the block's near side,
    through its middle, and runs the block's 12 mm plus the gap."""
    config = FlowGroundingConfig()
    block = _cube_points(np.array([0.55, -0.18]))
    tips = np.array([[0.545, -0.181 + 0.004 * k, 0.07] for k in range(6)])
    path, summary = push_onto_object(tips, block, np.array([0.0, 0.012,
                                                            0.0]), config)
    assert summary["source"] == "object_flow"
    near_side = -0.18 - 0.0254
    assert path[0, 1] == pytest.approx(near_side - 0.005, abs=0.001)
    assert path[-1, 1] - path[0, 1] == pytest.approx(0.012 + 0.005)
    np.testing.assert_allclose(path[:, 0], 0.55, atol=0.001)
    np.testing.assert_allclose(path[:, 2], tips[:, 2])
    assert np.all(np.diff(path[:, 1]) >= 0)
    # Without the object's shift, the fingertip's own 20 mm, from the side.
    path, summary = push_onto_object(tips, block, None, config)
    assert summary["source"] == "fingertip"
    assert path[0, 1] == pytest.approx(near_side - 0.005, abs=0.001)
    assert path[-1, 1] - path[0, 1] == pytest.approx(0.020)
    # Too small a shift reads as noise: the fingertip's travel again.
    _, summary = push_onto_object(tips, block, np.array([0.001, 0.0, 0.0]),
                                  config)
    assert summary["source"] == "fingertip"


def test_hand_depth_scale_recovers_the_relative_scale():
    """Keypoints at half scale meet the hand's depth at a scale of 2."""
    rng = np.random.default_rng(3)
    p_C = np.stack([rng.uniform(-0.05, 0.05, (4, 21)),
                    rng.uniform(-0.05, 0.05, (4, 21)),
                    rng.uniform(0.55, 0.65, (4, 21))], axis=2)
    pixels = p_C[..., :2] / p_C[..., 2:] * 600.0 + [79.5, 59.5]
    depth = np.full((4, HEIGHT, WIDTH), np.nan, np.float32)
    mask = np.zeros((4, HEIGHT, WIDTH), bool)
    for frame in range(4):
        u, v = np.round(pixels[frame]).astype(int).T
        depth[frame, v, u] = p_C[frame, :, 2] - 0.01  # the skin
        mask[frame, v, u] = True
    track = HandTrack(keypoints_C=0.5 * p_C, keypoints_px=pixels,
                      valid=np.ones(4, bool), hand_mask=mask)
    scale, samples = hand_depth_scale(track, depth, range(4), 0.01,
                                      min_samples=20)
    assert samples >= 60
    assert scale == pytest.approx(2.0, rel=1e-6)
    without_mask = dataclasses.replace(track, hand_mask=None)
    assert hand_depth_scale(without_mask, depth, range(4), 0.01) == (None, 0)
