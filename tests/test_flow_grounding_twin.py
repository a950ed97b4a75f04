"""The grounding stage on the twin video model's videos (small sizes).

The benchmark's scene (diagrams/grounding_bench.yaml) at 640x360 and 41
frames, with the embedded perception backends and the FR3's control model:
a scripted block path with a known answer, a hand carrying a block, and a
one-finger push.
"""

import math

import numpy as np
import pytest

from novaplan_drake.bench.grounding import (
    BLOCKS, _Scene, _errors_of, _fingertip_error, block_model_points,
    scripted_block_path)
from novaplan_drake.flow_grounding import (
    FlowGroundingConfig, GroundingBackends, ground_reference_video,
    run_grounding)
from novaplan_drake.types import (
    Action, GeneratedVideo, GroundingMode, MotionSourceKind, ReferenceVideo)

NUM_FRAMES = 41


@pytest.fixture(scope="module")
def scene():
    """The benchmark scene with a 640x360, 41-frame twin."""
    return _Scene(640, 360, NUM_FRAMES)


@pytest.fixture(scope="module")
def backends():
    return GroundingBackends.embedded(0)


@pytest.fixture(scope="module")
def scripted(scene, backends):
    """A scripted carry of the red block and its grounding."""
    rng = np.random.default_rng(4)
    start = scene.block_pose("block_red")
    others = [scene.block_pose(name).translation() for name in BLOCKS
              if name != "block_red"]
    path, _ = scripted_block_path(start, scene.observation.X_WC.translation(),
                                  others, rng, NUM_FRAMES)
    video = scene.twin.render_object_path(scene.observation, "block_red",
                                          path)
    reference = ReferenceVideo(
        id=11, video=video, action=Action("move the red block",
                                          "block_red"),
        observation=scene.observation)
    result = run_grounding(reference, backends, arm_model=scene.arm_model)
    return dict(path=path, video=video, reference=reference, result=result)


def test_scripted_path_is_grounded_by_object_flow(scene, scripted):
    """A scripted carry grounds through object flow to a few millimetres."""
    result = scripted["result"]
    motion = result.motion
    assert motion.valid, motion.rejection_reason
    assert motion.id == 11 and motion.source == MotionSourceKind.OBJECT
    add, rotation = _errors_of(result.object_motions_C[-1],
                               scene.observation.X_WC, scripted["path"],
                               block_model_points())
    assert add < 0.005 and rotation < 4.0
    # The grasp passed the arm's inverse kinematics along the path.
    assert motion.quality["grasp"]["success"]
    assert motion.X_WE[0].rotation().matrix()[2, 2] < -0.4


def test_grounding_never_reads_the_video_metadata(scene, scripted, backends):
    """Grounding reads no GeneratedVideo.metadata (the honesty boundary)."""

    class Forbidden(dict):
        def __getitem__(self, key):
            raise AssertionError(f"metadata[{key!r}] was read")

        def get(self, key, default=None):
            raise AssertionError(f"metadata.get({key!r}) was read")

    video = scripted["video"]
    sealed = GeneratedVideo(frames=video.frames, fps=video.fps,
                            prompt=video.prompt, seed=video.seed,
                            backend=video.backend, hidden=video.hidden,
                            metadata=Forbidden(video.metadata))
    reference = ReferenceVideo(id=12, video=sealed,
                               action=scripted["reference"].action,
                               observation=scene.observation)
    motion = ground_reference_video(reference, backends)
    assert motion.valid, motion.rejection_reason


def test_video_without_hidden_channels_is_rejected(scene, scripted,
                                                   backends):
    """Embedded perception on a video without its channels: rejected."""
    video = scripted["video"]
    bare = GeneratedVideo(frames=video.frames, fps=video.fps, prompt="",
                          seed=0, backend="remote")
    motion = ground_reference_video(
        ReferenceVideo(id=13, video=bare,
                       action=scripted["reference"].action,
                       observation=scene.observation), backends)
    assert not motion.valid
    assert "MissingHiddenChannelError" in motion.rejection_reason


def test_hand_carry_gives_a_hand_flow(scene, backends):
    """A hand carrying a block: a valid motion and a calibrated fingertip."""
    action = Action("put the red block on the green block", "block_red",
                    verb="pick_place", object="block_red",
                    target="block_green", relation="on")
    video = scene.twin.generate(scene.observation, action, seed=3)[0]
    result = run_grounding(
        ReferenceVideo(id=14, video=video, action=action,
                       observation=scene.observation), backends,
        FlowGroundingConfig(compute_hand_flow="always"),
        arm_model=scene.arm_model)
    assert result.motion.valid, result.motion.rejection_reason
    assert result.hand_flow is not None and result.hand_flow.valid, (
        result.hand_flow.rejection_reason)
    assert result.motion.quality["hand_interval"]["source"] == "tracks"
    assert _fingertip_error(result, video) < 0.03


def test_push_is_grounded_as_a_closed_gripper_push(scene, backends):
    """A non-prehensile step pushes with the closed gripper (hand flow)."""
    action = Action("push the blue block toward the red block", "block_blue",
                    verb="push", object="block_blue", target="block_red",
                    relation="toward")
    video = scene.twin.generate(scene.observation, action, seed=0,
                                contact_finger="index")[0]
    motion = ground_reference_video(
        ReferenceVideo(id=15, video=video, action=action,
                       observation=scene.observation,
                       mode=GroundingMode.NON_PREHENSILE,
                       contact_finger="index"), backends,
        arm_model=scene.arm_model)
    assert motion.valid, motion.rejection_reason
    assert motion.source == MotionSourceKind.HAND and motion.X_OE is None
    assert motion.gripper.opening_at(0.0) == 0.0
    assert motion.quality["switch"]["switch_to_hand"] is True
    # The push moves the gripper towards the red block.
    carried = [k for k, frame in enumerate(
        motion.quality["path_frame_indices"]) if frame >= 0]
    shift = (motion.X_WE[carried[-1]].translation()
             - motion.X_WE[carried[0]].translation())
    red = scene.block_pose("block_red").translation()
    blue = scene.block_pose("block_blue").translation()
    direction = (red - blue)[:2] / np.linalg.norm((red - blue)[:2])
    assert float(shift[:2] @ direction) > 0.02
    assert math.isfinite(motion.quality["support_height_m"])
