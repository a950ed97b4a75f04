"""How the embedded perception backends receive a video and its channels.

The role protocols (backends/protocols.py) take `frames`, a T x H x W x 3
uint8 array, because that is all a real model sees. The embedded backends
stand in for models by reading the hidden channels of the twin's video
(hidden.py), which travel on the GeneratedVideo, not on its frames. So
every embedded backend accepts either:
  - a GeneratedVideo as `frames` (the normal case inside the project: the
    grounding passes the reference video itself), or
  - a bare frames array, which has no hidden channels: the backends that
    need one raise MissingHiddenChannelError naming it, and the pixel-only
    ones (the LK tracker, the colour segmenter) work as usual.
Keeping the protocol's parameter names and kinds unchanged keeps the
embedded and remote backends interchangeable.
"""

import numpy as np

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.types import GeneratedVideo

# The `backend` name given to a bare frames array, so that the
# MissingHiddenChannelError says where the frames came from.
BARE_FRAMES_BACKEND = "<bare frames array>"


def as_video(frames, argument: str = "frames") -> GeneratedVideo:
    """`frames` as a GeneratedVideo (a bare array gets no hidden channels).

    Raises ValueError naming `argument` when the frames are not a
    T x H x W x 3 uint8 array, and checks the hidden channels' shapes and
    dtypes (hidden.validate_hidden_channels) so that a mismatched channel
    is named where it enters.
    """
    if isinstance(frames, GeneratedVideo):
        hidden.validate_hidden_channels(frames)
        return frames
    array = np.asarray(frames)
    if not (array.ndim == 4 and array.shape[3] == 3
            and array.dtype == np.uint8):
        raise ValueError(
            f"{argument} must be a GeneratedVideo or a T x H x W x 3 uint8 "
            f"array, got shape {array.shape} dtype {array.dtype}")
    if array.shape[0] == 0:
        raise ValueError(f"{argument} has no frames")
    return GeneratedVideo(frames=array, fps=1.0, prompt="", seed=0,
                          backend=BARE_FRAMES_BACKEND)


def video_rng(base_seed: int, video: GeneratedVideo,
              stream: int) -> np.random.Generator:
    """A generator seeded by (backend seed, the video's seed, stream).

    `stream` keeps the draws of different backends independent for the same
    video. Seeds are folded into non-negative 63-bit integers, since
    SeedSequence refuses negatives.
    """
    entropy = [int(base_seed) % (1 << 63), int(video.seed) % (1 << 63),
               int(stream)]
    return np.random.default_rng(np.random.SeedSequence(entropy))
