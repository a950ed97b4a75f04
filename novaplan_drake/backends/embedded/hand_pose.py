"""The embedded HandPoseEstimator: the twin's hand keypoints, made imperfect.

HaMeR (NovaPlan's hand model) returns, per frame with a detected hand, all
21 keypoints of a MANO hand: in 3D in the camera frame but at an unknown
scale (the grounding calibrates it at contact onset, grounding/hand.py), and
in pixels. Occluded keypoints are still returned, as the model's guess. This
backend reproduces that from the twin's hidden channels HAND_KEYPOINTS_C,
HAND_KEYPOINTS_PX and HAND_VISIBLE (HAND_MASK is passed through when
present):

- relative scale: all 3D keypoints of a video are multiplied by one scale
  drawn uniformly from [scale_min, scale_max], about the camera origin. A
  scaling about the optical centre leaves every projection unchanged, which
  is exactly the ambiguity of a monocular estimate; the pixels are not
  scaled;
- noise: Gaussian, `noise_3d_m` per coordinate in 3D (applied before the
  scale, i.e. in the metric frame) and `noise_2d_px` in pixels; keypoints
  that are not visible get `occluded_noise_factor` times more (a guess);
- occlusion dropouts: each visible keypoint is marked occluded with
  probability `keypoint_dropout_rate` per frame (so gets the guess noise);
- detector misses: each frame with a hand is missed with probability
  `frame_dropout_rate`;
- absence: a frame where no keypoint is visible (the hand is out of view
  or hidden) has no detection.
Frames without a detection have valid False and NaN keypoints (the
protocol's convention). Keypoints out of view in a detected frame are
kept, so that the grounding's out-of-view rejection can count them.

HandTrack has no per-keypoint visibility field; `estimate_hand_track_and
_visibility` also returns the visibility after dropouts, for tests and
diagnostics.
"""

import dataclasses as dc

import numpy as np

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded._video_input import as_video, video_rng
from novaplan_drake.types import CameraIntrinsics, HandTrack

BACKEND_NAME = "EmbeddedHandPoseEstimator"
_HAND_STREAM = 2


@dc.dataclass
class EmbeddedHandPoseConfig:
    """The noise, scale and dropouts of the embedded hand estimator."""

    # Base seed; each video's draws are seeded by (seed, video.seed).
    seed: int = 0
    # Standard deviation of the 3D keypoint noise per coordinate, metres.
    noise_3d_m: float = 0.003
    # Standard deviation of the 2D keypoint noise per coordinate, pixels.
    noise_2d_px: float = 1.5
    # Noise multiplier for keypoints that are not visible.
    occluded_noise_factor: float = 3.0
    # Chance per frame that a visible keypoint is treated as occluded.
    keypoint_dropout_rate: float = 0.05
    # Chance per frame that the detector misses the hand altogether.
    frame_dropout_rate: float = 0.0
    # The per-video relative scale of the 3D keypoints is uniform in this
    # range (1, 1 gives metric keypoints).
    scale_min: float = 0.7
    scale_max: float = 1.3

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field."""
        if self.noise_3d_m < 0 or self.noise_2d_px < 0 or (
                self.occluded_noise_factor < 0):
            raise ValueError(
                f"EmbeddedHandPoseConfig: noise_3d_m, noise_2d_px and "
                f"occluded_noise_factor must be >= 0, got {self.noise_3d_m},"
                f" {self.noise_2d_px}, {self.occluded_noise_factor}")
        for name in ("keypoint_dropout_rate", "frame_dropout_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"EmbeddedHandPoseConfig.{name} must be in "
                                 f"[0, 1], got {value}")
        if not 0.0 < self.scale_min <= self.scale_max:
            raise ValueError(
                f"EmbeddedHandPoseConfig: need 0 < scale_min <= scale_max, "
                f"got {self.scale_min}, {self.scale_max}")


class EmbeddedHandPoseEstimator:
    """HandPoseEstimator from the twin's hidden hand keypoints.

    `frames` must be the twin's GeneratedVideo (see _video_input): a bare
    array or a video without HAND_KEYPOINTS_C, HAND_KEYPOINTS_PX or
    HAND_VISIBLE raises MissingHiddenChannelError naming the channel.
    `intrinsics`, when given, must describe the frames' pixel grid; the
    keypoints are the twin's own and need no camera.
    """

    def __init__(self, config: EmbeddedHandPoseConfig | None = None):
        self.config = config or EmbeddedHandPoseConfig()
        self.config.validate()

    def estimate_hand_track(self, frames, *,
                            intrinsics: CameraIntrinsics | None = None
                            ) -> HandTrack:
        track, _ = self.estimate_hand_track_and_visibility(
            frames, intrinsics=intrinsics)
        return track

    def estimate_hand_track_and_visibility(
            self, frames, *, intrinsics: CameraIntrinsics | None = None):
        """(HandTrack, T x 21 bool visibility after the dropouts)."""
        video = as_video(frames)
        num_frames, height, width = video.frames.shape[:3]
        if intrinsics is not None and (intrinsics.width,
                                       intrinsics.height) != (width, height):
            raise ValueError(
                f"intrinsics are for {intrinsics.width}x{intrinsics.height} "
                f"but the frames are {width}x{height}")
        keypoints_C = np.array(hidden.require_channel(
            video, hidden.HAND_KEYPOINTS_C, BACKEND_NAME), dtype=np.float64)
        keypoints_px = np.array(hidden.require_channel(
            video, hidden.HAND_KEYPOINTS_PX, BACKEND_NAME), dtype=np.float64)
        visible = np.array(hidden.require_channel(
            video, hidden.HAND_VISIBLE, BACKEND_NAME), dtype=bool)
        hand_mask = video.hidden.get(hidden.HAND_MASK)

        config = self.config
        generator = video_rng(config.seed, video, _HAND_STREAM)
        scale = float(generator.uniform(config.scale_min, config.scale_max))
        visible &= (generator.random(visible.shape)
                    >= config.keypoint_dropout_rate)
        missed = generator.random(num_frames) < config.frame_dropout_rate
        noise_factor = np.where(visible, 1.0, config.occluded_noise_factor)
        noise_3d = generator.standard_normal(keypoints_C.shape)
        noise_2d = generator.standard_normal(keypoints_px.shape)
        keypoints_C = scale * (keypoints_C + config.noise_3d_m
                               * noise_factor[..., None] * noise_3d)
        keypoints_px = keypoints_px + (config.noise_2d_px
                                       * noise_factor[..., None] * noise_2d)

        valid = visible.any(axis=1) & ~missed
        valid &= np.all(np.isfinite(keypoints_C), axis=(1, 2))
        keypoints_C[~valid] = np.nan
        keypoints_px[~valid] = np.nan
        visible[~valid] = False
        if hand_mask is not None:
            hand_mask = np.array(hand_mask, dtype=bool)
            hand_mask[~valid] = False
        track = HandTrack(keypoints_C=keypoints_C, keypoints_px=keypoints_px,
                          valid=valid, hand_mask=hand_mask)
        return track, visible
