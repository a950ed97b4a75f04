"""The embedded DepthEstimator: the twin's depth, made relative and imperfect.

A monocular depth model (MoGe2 in NovaPlan) gives depth up to an unknown
affine map, with noise and holes; the grounding calibrates it on frame 0
against the real sensor depth (D = s * D_gen + b, DESIGN.md section 6,
grounding/depth.py `calibrate_depth_affine`). This backend reproduces that
situation from the hidden DEPTH channel of the twin's video, so that the
calibration has to earn its keep:

    D_gen = (D * (1 + noise_fraction * N(0, 1)) - b) / s

with one (s, b) per video, drawn uniformly from [scale_min, scale_max] and
[offset_min, offset_max] m, and i.i.d. Gaussian multiplicative noise per
pixel. Holes (NaN) are the twin's own (nothing rendered), a random
`random_hole_fraction` of the pixels, and a band around depth
discontinuities (where a real estimator smears foreground into background,
and a careful pipeline drops the pixels). All draws come from a generator
seeded by (config.seed, video.seed), so a video always gets the same depth.

The offset is capped at half the nearest valid depth of the video, so that
D_gen stays positive: a relative depth that turned negative would read as
a hole to the grounding's depth sampling.
"""

import dataclasses as dc

import cv2
import numpy as np

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded._video_input import as_video, video_rng
from novaplan_drake.backends.protocols import DepthResult
from novaplan_drake.types import Observation

# Keeps this backend's draws independent of the other embedded backends'
# for the same video (see _video_input.video_rng).
_DEPTH_STREAM = 1
BACKEND_NAME = "EmbeddedDepthEstimator"


@dc.dataclass
class EmbeddedDepthConfig:
    """The distortion, noise and holes of the embedded relative depth."""

    # Base seed; each video's draws are seeded by (seed, video.seed).
    seed: int = 0
    # The per-video scale s of D_gen = (D - b) / s is uniform in this range.
    scale_min: float = 0.6
    scale_max: float = 1.6
    # The per-video offset b, metres, uniform in this range (capped at half
    # the nearest depth, see the module notes).
    offset_min: float = -0.3
    offset_max: float = 0.3
    # Standard deviation of the multiplicative depth noise (0.01 = 1%).
    noise_fraction: float = 0.01
    # Share of the pixels turned into random holes.
    random_hole_fraction: float = 0.02
    # A depth discontinuity: neighbouring depths differing by more than
    # this fraction of the nearer one.
    edge_jump_fraction: float = 0.05
    # Width of the hole band on each side of a discontinuity, pixels
    # (0 keeps the edges).
    edge_hole_width_px: int = 1

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field (yaml_load_typed sets fields
        after construction, so the estimator calls this again)."""
        if not 0.0 < self.scale_min <= self.scale_max:
            raise ValueError(
                f"EmbeddedDepthConfig: need 0 < scale_min <= scale_max, got "
                f"scale_min={self.scale_min}, scale_max={self.scale_max}")
        if not self.offset_min <= self.offset_max:
            raise ValueError(
                f"EmbeddedDepthConfig: need offset_min <= offset_max, got "
                f"offset_min={self.offset_min}, "
                f"offset_max={self.offset_max}")
        if self.noise_fraction < 0.0:
            raise ValueError(f"EmbeddedDepthConfig.noise_fraction must be "
                             f">= 0, got {self.noise_fraction}")
        if not 0.0 <= self.random_hole_fraction < 1.0:
            raise ValueError(
                f"EmbeddedDepthConfig.random_hole_fraction must be in "
                f"[0, 1), got {self.random_hole_fraction}")
        if self.edge_jump_fraction <= 0.0:
            raise ValueError(f"EmbeddedDepthConfig.edge_jump_fraction must "
                             f"be positive, got {self.edge_jump_fraction}")
        if self.edge_hole_width_px < 0:
            raise ValueError(f"EmbeddedDepthConfig.edge_hole_width_px must "
                             f"be >= 0, got {self.edge_hole_width_px}")


def depth_discontinuity_mask(depth: np.ndarray, jump_fraction: float,
                             width_px: int) -> np.ndarray:
    """Pixels within `width_px` of a depth jump (H x W bool).

    A jump lies between two 4-neighbours whose depths differ by more than
    `jump_fraction` of the nearer one, or between a valid pixel and a hole
    (the silhouette of a rendered object against empty space). Only valid
    pixels are marked.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be H x W, got shape {depth.shape}")
    result = np.zeros(depth.shape, dtype=bool)
    if width_px == 0:
        return result
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0.0)
    filled = np.where(valid, depth, 0.0)
    for first, second in (((slice(None), slice(None, -1)),
                           (slice(None), slice(1, None))),
                          ((slice(None, -1), slice(None)),
                           (slice(1, None), slice(None)))):
        a, b = filled[first], filled[second]
        both = valid[first] & valid[second]
        jump = both & (np.abs(a - b) > jump_fraction * np.minimum(a, b))
        jump |= valid[first] ^ valid[second]
        result[first] |= jump
        result[second] |= jump
    if width_px > 1:
        # Widen each side's band to width_px pixels (the jump itself
        # already marks one pixel on each side).
        size = 2 * width_px - 1
        kernel = np.ones((size, size), np.uint8)
        result = cv2.dilate(result.astype(np.uint8), kernel).astype(bool)
    return result & valid


@dc.dataclass(frozen=True)
class DepthDistortion:
    """One video's affine distortion: D_gen = (D - offset) / scale."""

    scale: float
    offset: float


def draw_depth_distortion(config: EmbeddedDepthConfig,
                          generator: np.random.Generator,
                          nearest_depth: float) -> DepthDistortion:
    """Draws (s, b), capping b at half the nearest depth (see module)."""
    scale = float(generator.uniform(config.scale_min, config.scale_max))
    offset = float(generator.uniform(config.offset_min, config.offset_max))
    if np.isfinite(nearest_depth):
        offset = min(offset, 0.5 * float(nearest_depth))
    return DepthDistortion(scale=scale, offset=offset)


def distort_depth(depth: np.ndarray, config: EmbeddedDepthConfig,
                  generator: np.random.Generator):
    """(relative depth T x H x W float32, DepthDistortion) of metric depth.

    The pure function behind EmbeddedDepthEstimator; see the module notes
    for the model. Works frame by frame in float32, so a 41-frame 720p
    video costs a few frames' worth of memory beyond its result.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 3:
        raise ValueError(f"depth must be T x H x W, got shape {depth.shape}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0.0)
    nearest = float(np.min(depth[valid])) if np.any(valid) else np.nan
    distortion = draw_depth_distortion(config, generator, nearest)
    relative = np.empty(depth.shape, dtype=np.float32)
    for index, frame in enumerate(depth):
        noise = generator.standard_normal(frame.shape, dtype=np.float32)
        noisy = frame * (1.0 + np.float32(config.noise_fraction) * noise)
        values = (noisy - np.float32(distortion.offset)) / np.float32(
            distortion.scale)
        holes = ~valid[index]
        holes |= (generator.random(frame.shape, dtype=np.float32)
                  < config.random_hole_fraction)
        holes |= depth_discontinuity_mask(frame, config.edge_jump_fraction,
                                          config.edge_hole_width_px)
        values[holes] = np.nan
        relative[index] = values
    return relative, distortion


class EmbeddedDepthEstimator:
    """DepthEstimator from the twin's hidden depth (relative, not metric).

    `estimate_depth(frames)` needs `frames` to be the twin's GeneratedVideo
    (see _video_input); a bare array or a video without the hidden DEPTH
    channel raises MissingHiddenChannelError naming it. The result has
    `is_metric` False: the grounding calibrates it on frame 0 against the
    conditioning observation's sensor depth. `conditioning_observation` is
    accepted for the protocol and not used (this backend never calibrates).
    """

    def __init__(self, config: EmbeddedDepthConfig | None = None):
        self.config = config or EmbeddedDepthConfig()
        self.config.validate()

    def estimate_depth(self, frames, *,
                       conditioning_observation: Observation | None = None
                       ) -> DepthResult:
        video = as_video(frames)
        depth = hidden.require_channel(video, hidden.DEPTH, BACKEND_NAME)
        generator = video_rng(self.config.seed, video, _DEPTH_STREAM)
        relative, _ = distort_depth(depth, self.config, generator)
        intrinsics = video.hidden.get(hidden.INTRINSICS)
        hole_fraction = float(np.mean(np.isnan(relative)))
        return DepthResult(
            depth=relative, is_metric=False, intrinsics=intrinsics,
            metadata={"backend": BACKEND_NAME, "video_seed": video.seed,
                      "hole_fraction": hole_fraction})
