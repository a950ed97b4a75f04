"""The RGB-D camera: a D455-like depth model and image conversions.

`apply_depth_model` is the pure function (rendered metric depth in, sensor
depth out); `DepthSensorModel` is the thin LeafSystem the station puts after
Drake's renderer. Helpers convert Drake images to the numpy arrays of the
data contracts.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraConfig, ImageDepth32F, ImageRgba8U

from novaplan_drake.scenario import DepthNoiseConfig
from novaplan_drake.types import CameraIntrinsics


def depth_noise_sigma(depth: np.ndarray, config: DepthNoiseConfig):
    """The standard deviation of the depth error at each depth, metres.

    Stereo depth error grows with the square of the distance; the D455's
    "RMS under 2% at 4 m" fixes the constant.
    """
    coefficient = (config.rms_fraction_at_reference
                   / config.reference_depth)
    return coefficient * np.square(depth)


def apply_depth_model(depth: np.ndarray, config: DepthNoiseConfig,
                      generator: np.random.Generator) -> np.ndarray:
    """Turns ideal rendered depth into what the D455 would report.

    Pixels out of [min_depth, max_depth] (including Drake's 0 for too close
    and +inf for too far) become NaN holes; valid ones get zero-mean Gaussian
    noise with sigma(z) from `depth_noise_sigma`, and a random fraction is
    dropped. Returns a new float32 array; `depth` is not changed.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise ValueError(f"apply_depth_model: depth must be HxW, got shape "
                         f"{depth.shape}")
    valid = (np.isfinite(depth) & (depth >= config.min_depth)
             & (depth <= config.max_depth))
    result = np.full(depth.shape, np.nan, dtype=np.float32)
    if not config.enabled:
        result[valid] = depth[valid]
        return result
    values = depth[valid]
    # float32 draws: half the cost of float64, far finer than the noise.
    noise = generator.standard_normal(values.size, dtype=np.float32)
    result[valid] = values + noise * depth_noise_sigma(values, config)
    if config.dropout_fraction > 0:
        dropped = (generator.random(depth.shape, dtype=np.float32)
                   < config.dropout_fraction)
        result[dropped] = np.nan
    return result


def camera_intrinsics(config: CameraConfig) -> CameraIntrinsics:
    """The pinhole intrinsics of a Drake CameraConfig."""
    color, _ = config.MakeCameras()
    info = color.core().intrinsics()
    return CameraIntrinsics(width=info.width(), height=info.height(),
                            fx=info.focal_x(), fy=info.focal_y(),
                            cx=info.center_x(), cy=info.center_y())


def rgb_from_image(image: ImageRgba8U) -> np.ndarray:
    """An HxWx3 uint8 copy of a Drake RGBA image."""
    return np.array(image.data[:, :, :3], dtype=np.uint8, copy=True)


def depth_from_image(image: ImageDepth32F) -> np.ndarray:
    """An HxW float32 copy of a Drake depth image (NaN stays NaN)."""
    return np.array(image.data[:, :, 0], dtype=np.float32, copy=True)


class DepthSensorModel(LeafSystem):
    """Applies the D455 depth model to rendered depth images.

    Input port `depth_rendered` (ImageDepth32F, ideal metric depth), output
    port `depth_measured` (ImageDepth32F with noise and NaN holes). The noise
    of each frame is drawn from a generator seeded by (seed, time in
    microseconds), so a frame is the same however often it is evaluated and
    the same seed gives the same episode.
    """

    def __init__(self, config: DepthNoiseConfig, width: int, height: int):
        super().__init__()
        self._config = config
        model_image = ImageDepth32F(width, height)
        self._input = self.DeclareAbstractInputPort(
            "depth_rendered", AbstractValue.Make(model_image))
        self.DeclareAbstractOutputPort(
            "depth_measured", lambda: AbstractValue.Make(model_image),
            self._calc_depth)

    def _calc_depth(self, context, output):
        rendered = self._input.Eval(context)
        time_us = int(round(context.get_time() * 1e6))
        generator = np.random.default_rng([self._config.seed, time_us])
        noisy = apply_depth_model(rendered.data, self._config, generator)
        image = output.get_mutable_value()
        if (image.width() != rendered.width()
                or image.height() != rendered.height()):
            image.resize(rendered.width(), rendered.height())
        image.mutable_data[:, :, 0] = noisy
