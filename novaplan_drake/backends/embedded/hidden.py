"""The hidden channels an embedded video may carry, and their checks.

The twin video generator renders more than pixels: the depth it rendered,
the label image, and the imagined hand's keypoints. Embedded perception
backends read these to stand in for depth, segmentation and hand models
(under their own noise and distortions); nothing else may. A remote video
model leaves `GeneratedVideo.hidden` empty, and the embedded perception
backends then refuse with a clear error.

Keys and values (T frames of H x W):
  DEPTH             T x H x W float32, metres in the video's camera frame
                    (NaN where nothing was rendered)
  LABELS            T x H x W int32, a label id per pixel (LABEL_NONE for
                    background)
  LABEL_NAMES       dict {label id: object (model instance) name}
  HAND_KEYPOINTS_C  T x 21 x 3 float64, metres, camera frame, in
                    novaplan_drake.types.HAND_KEYPOINT_NAMES order
  HAND_KEYPOINTS_PX T x 21 x 2 float64, pixels (u, v); may lie outside the
                    image when the hand leaves the view
  HAND_MASK         T x H x W bool, the hand's pixels
  HAND_VISIBLE      T x 21 bool, keypoint inside the image and not occluded
  INTRINSICS        novaplan_drake.types.CameraIntrinsics of the video
  X_WC              pydrake.math.RigidTransform, the video camera's pose
"""

import numpy as np

from novaplan_drake.types import CameraIntrinsics, GeneratedVideo

DEPTH = "depth"
LABELS = "labels"
LABEL_NAMES = "label_names"
HAND_KEYPOINTS_C = "hand_keypoints_C"
HAND_KEYPOINTS_PX = "hand_keypoints_px"
HAND_MASK = "hand_mask"
HAND_VISIBLE = "hand_visible"
INTRINSICS = "intrinsics"
X_WC = "X_WC"

# Drake's label for pixels that show no geometry.
LABEL_NONE = -1

ALL_KEYS = (DEPTH, LABELS, LABEL_NAMES, HAND_KEYPOINTS_C, HAND_KEYPOINTS_PX,
            HAND_MASK, HAND_VISIBLE, INTRINSICS, X_WC)


class MissingHiddenChannelError(ValueError):
    """An embedded backend was given a video without the channel it needs."""


def require_channel(video: GeneratedVideo, key: str, backend: str):
    """Returns video.hidden[key], or raises naming the backend and key."""
    if key not in video.hidden:
        raise MissingHiddenChannelError(
            f"{backend} needs the hidden channel '{key}', which video from "
            f"backend '{video.backend}' does not carry (embedded perception "
            f"works only on videos of the embedded twin generator)")
    return video.hidden[key]


def validate_hidden_channels(video: GeneratedVideo) -> None:
    """Checks shapes and types of whatever hidden channels are present."""
    num_frames, height, width = video.frames.shape[:3]
    hidden = video.hidden
    unknown = set(hidden) - set(ALL_KEYS)
    if unknown:
        raise ValueError(f"GeneratedVideo.hidden has unknown keys "
                         f"{sorted(unknown)}; known: {ALL_KEYS}")
    for key, dtype in ((DEPTH, np.float32), (LABELS, np.int32),
                       (HAND_MASK, np.bool_)):
        if key in hidden:
            value = hidden[key]
            if value.shape != (num_frames, height, width) or (
                    value.dtype != dtype):
                raise ValueError(
                    f"GeneratedVideo.hidden['{key}'] must be "
                    f"{num_frames}x{height}x{width} {np.dtype(dtype).name}, "
                    f"got {value.shape} {value.dtype}")
    for key, shape in ((HAND_KEYPOINTS_C, (num_frames, 21, 3)),
                       (HAND_KEYPOINTS_PX, (num_frames, 21, 2)),
                       (HAND_VISIBLE, (num_frames, 21))):
        if key in hidden and hidden[key].shape != shape:
            raise ValueError(f"GeneratedVideo.hidden['{key}'] must have "
                             f"shape {shape}, got {hidden[key].shape}")
    if INTRINSICS in hidden:
        intrinsics = hidden[INTRINSICS]
        if not isinstance(intrinsics, CameraIntrinsics) or (
                intrinsics.width, intrinsics.height) != (width, height):
            raise ValueError(
                f"GeneratedVideo.hidden['{INTRINSICS}'] must be "
                f"CameraIntrinsics for {width}x{height}")
