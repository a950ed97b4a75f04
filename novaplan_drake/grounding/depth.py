"""Pinhole lifting and projection, and generated-to-metric depth calibration.

Conventions. The camera frame C is OpenCV's (x right, y down, z forward,
metres); a pixel (u, v) is column u, row v, and integer coordinates are pixel
centres, so a point p_CQ projects to u = fx x / z + cx, v = fy y / z + cy
(novaplan-interop.md section 2.2). A depth image holds the z coordinate (not
the ray length) in metres; NaN, inf and values <= 0 are holes, because the
sensor writes 0 where it has no return and Observation.depth uses NaN.

Depth calibration follows the method (DESIGN.md section 6, interop 3.2): the
generated video's relative depth D_gen is mapped to metres by an affine fit
D = s * D_gen + b on frame 0 against the real sensor depth, robust by RANSAC.
NovaFlow's median-ratio scale is kept as a baseline.
"""

import dataclasses as dc

import numpy as np

from novaplan_drake.grounding._validation import (
    as_float_array, make_rng, require_nonempty, require_shape)
from novaplan_drake.grounding.errors import GroundingError
from novaplan_drake.types import CameraIntrinsics


def _pixels_array(pixels_uv, name: str = "pixels_uv") -> np.ndarray:
    pixels = as_float_array(pixels_uv, name)
    if pixels.ndim == 1 and pixels.shape == (2,):
        pixels = pixels[np.newaxis, :]
    require_shape(pixels, name, (None, 2))
    return pixels


def _depth_image_array(depth_image, name: str) -> np.ndarray:
    depth = as_float_array(depth_image, name)
    require_shape(depth, name, (None, None))
    require_nonempty(depth, name)
    return depth


def _require_image_matches_intrinsics(depth: np.ndarray, name: str,
                                      intrinsics: CameraIntrinsics) -> None:
    # Intrinsics are only meaningful in the pixel grid they were made for;
    # a silent mismatch would scale every lifted point wrongly.
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise GroundingError(
            f"{name} is {depth.shape[1]}x{depth.shape[0]} (WxH) but the "
            f"intrinsics are for {intrinsics.width}x{intrinsics.height}; "
            f"use CameraIntrinsics.scaled_to")


def valid_depth_mask(depth: np.ndarray) -> np.ndarray:
    """True where a depth value is usable: finite and positive."""
    depth = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0.0)


def lift_pixels(pixels_uv, depths, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Points p_CQ (N x 3) for pixels (N x 2) at depths z (N metres).

    NaN depths give NaN rows, so the caller can lift a whole track set and
    filter afterwards.
    """
    pixels = _pixels_array(pixels_uv)
    z = as_float_array(depths, "depths").reshape(-1)
    if z.shape[0] != pixels.shape[0]:
        raise GroundingError(
            f"depths has {z.shape[0]} entries but pixels_uv has "
            f"{pixels.shape[0]}")
    x = (pixels[:, 0] - intrinsics.cx) * z / intrinsics.fx
    y = (pixels[:, 1] - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1)


def project_points(p_CQ, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Pixels (N x 2) of camera-frame points p_CQ (N x 3).

    Points on or behind the image plane (z <= 0) or non-finite give NaN
    rows: they have no pixel, and a large finite number would look valid.
    """
    points = as_float_array(p_CQ, "p_CQ")
    if points.ndim == 1 and points.shape == (3,):
        points = points[np.newaxis, :]
    require_shape(points, "p_CQ", (None, 3))
    pixels = np.full((points.shape[0], 2), np.nan)
    with np.errstate(invalid="ignore"):
        in_front = np.all(np.isfinite(points), axis=1) & (points[:, 2] > 0.0)
    x, y, z = points[in_front].T
    pixels[in_front, 0] = intrinsics.fx * x / z + intrinsics.cx
    pixels[in_front, 1] = intrinsics.fy * y / z + intrinsics.cy
    return pixels


def sample_depth_bilinear(depth_image, pixels_uv) -> np.ndarray:
    """Depth at sub-pixel positions (N values), bilinear over valid pixels.

    The four neighbours are weighted as usual, but holes (NaN, inf, <= 0)
    and neighbours outside the image are dropped and the remaining weights
    renormalised: a hole next to an edge must not drag the depth towards 0
    or poison it with NaN. The result is NaN where no neighbour with a
    positive weight is valid, or where the pixel lies outside the image
    (beyond half a pixel from the outermost centres).
    """
    depth = _depth_image_array(depth_image, "depth_image")
    pixels = _pixels_array(pixels_uv)
    height, width = depth.shape
    u, v = pixels[:, 0], pixels[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (np.isfinite(u) & np.isfinite(v)
                  & (u >= -0.5) & (u <= width - 0.5)
                  & (v >= -0.5) & (v <= height - 0.5))
    u = np.where(inside, u, 0.0)
    v = np.where(inside, v, 0.0)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    du = u - u0
    dv = v - v0
    valid_image = valid_depth_mask(depth)
    weighted_sum = np.zeros(pixels.shape[0])
    weight_sum = np.zeros(pixels.shape[0])
    for offset_u, offset_v, weight in (
            (0, 0, (1.0 - du) * (1.0 - dv)), (1, 0, du * (1.0 - dv)),
            (0, 1, (1.0 - du) * dv), (1, 1, du * dv)):
        column = u0 + offset_u
        row = v0 + offset_v
        in_image = ((column >= 0) & (column < width)
                    & (row >= 0) & (row < height))
        column_c = np.clip(column, 0, width - 1)
        row_c = np.clip(row, 0, height - 1)
        usable = in_image & valid_image[row_c, column_c] & (weight > 0.0)
        values = np.where(usable, depth[row_c, column_c], 0.0)
        weighted_sum += np.where(usable, weight * values, 0.0)
        weight_sum += np.where(usable, weight, 0.0)
    result = np.full(pixels.shape[0], np.nan)
    has_support = inside & (weight_sum > 0.0)
    result[has_support] = weighted_sum[has_support] / weight_sum[has_support]
    return result


def lift_pixels_from_depth_image(pixels_uv, depth_image,
                                 intrinsics: CameraIntrinsics) -> np.ndarray:
    """Points p_CQ (N x 3) at pixels, with depth sampled bilinearly.

    Rows are NaN where the depth image has no valid value near the pixel.
    """
    depth = _depth_image_array(depth_image, "depth_image")
    _require_image_matches_intrinsics(depth, "depth_image", intrinsics)
    return lift_pixels(pixels_uv, sample_depth_bilinear(depth, pixels_uv),
                       intrinsics)


def depth_image_pixels(depth_image, mask=None, stride: int = 1) -> np.ndarray:
    """(u, v) pixel centres (N x 2) with valid depth (and in `mask`).

    Ordered row-major, like the image; `stride` keeps every stride-th row
    and column, to thin a dense image into a manageable cloud.
    """
    depth = _depth_image_array(depth_image, "depth_image")
    if stride < 1:
        raise GroundingError(f"stride must be >= 1, got {stride}")
    keep = valid_depth_mask(depth)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise GroundingError(
                f"mask shape {mask.shape} does not match depth_image shape "
                f"{depth.shape}")
        keep &= mask
    thinned = np.zeros_like(keep)
    thinned[::stride, ::stride] = keep[::stride, ::stride]
    rows, columns = np.nonzero(thinned)
    return np.stack([columns, rows], axis=1).astype(np.float64)


def depth_image_to_point_cloud(depth_image, intrinsics: CameraIntrinsics,
                               mask=None, stride: int = 1) -> np.ndarray:
    """Back-projects every valid depth pixel (in `mask`) to p_CQ (N x 3).

    Holes are skipped rather than returned as NaN rows, so the result is a
    clean cloud; `depth_image_pixels` gives the matching pixels.
    """
    depth = _depth_image_array(depth_image, "depth_image")
    _require_image_matches_intrinsics(depth, "depth_image", intrinsics)
    pixels = depth_image_pixels(depth, mask=mask, stride=stride)
    rows = pixels[:, 1].astype(np.int64)
    columns = pixels[:, 0].astype(np.int64)
    return lift_pixels(pixels, depth[rows, columns], intrinsics)


@dc.dataclass(frozen=True)
class DepthCalibration:
    """An affine map from generated (relative) depth to metres.

    metric = scale * generated + offset. `inlier_fraction` is the share of
    the valid pixels within the inlier threshold of the fit, and
    `residual_rms` the RMS residual (metres) over those inliers.
    """

    scale: float
    offset: float
    inlier_fraction: float
    residual_rms: float
    num_valid: int
    num_inliers: int
    method: str  # "ransac_affine" or "median_scale"

    def apply(self, generated_depth) -> np.ndarray:
        """Metric depth for any array of generated depth (e.g. T x H x W)."""
        return apply_depth_calibration(generated_depth, self)


def apply_depth_calibration(generated_depth,
                            calibration: DepthCalibration) -> np.ndarray:
    """scale * generated_depth + offset, keeping holes as NaN."""
    generated = as_float_array(generated_depth, "generated_depth")
    return calibration.scale * generated + calibration.offset


def _calibration_samples(generated_depth, sensor_depth, mask,
                         min_valid_pixels: int, valid_depth_min: float,
                         valid_depth_max: float):
    """Paired (generated, sensor) values of the pixels fit to, as 1-D arrays.

    A pixel counts when both depths are finite, the sensor reads strictly
    inside (valid_depth_min, valid_depth_max) metres (NovaPlan's service
    window, interop 3.2: the sensor is unreliable outside it) and it lies
    in `mask`.
    """
    if not valid_depth_min < valid_depth_max:
        raise GroundingError(
            f"valid_depth_min ({valid_depth_min}) must be less than "
            f"valid_depth_max ({valid_depth_max})")
    generated = _depth_image_array(generated_depth, "generated_depth")
    sensor = _depth_image_array(sensor_depth, "sensor_depth")
    if generated.shape != sensor.shape:
        raise GroundingError(
            f"generated_depth shape {generated.shape} does not match "
            f"sensor_depth shape {sensor.shape}")
    with np.errstate(invalid="ignore"):
        keep = (np.isfinite(generated) & np.isfinite(sensor)
                & (sensor > valid_depth_min) & (sensor < valid_depth_max))
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != sensor.shape:
            raise GroundingError(
                f"mask shape {mask.shape} does not match sensor_depth shape "
                f"{sensor.shape}")
        keep &= mask
    num_valid = int(np.count_nonzero(keep))
    if num_valid < min_valid_pixels:
        raise GroundingError(
            f"depth calibration needs at least {min_valid_pixels} valid "
            f"pixels (finite generated_depth and sensor_depth in "
            f"({valid_depth_min}, {valid_depth_max}) m), found {num_valid}")
    return generated[keep], sensor[keep]


def _fit_line_least_squares(x: np.ndarray, y: np.ndarray):
    """(slope, intercept) of y ~ slope * x + intercept, or None if x is flat."""
    x_mean, y_mean = float(np.mean(x)), float(np.mean(y))
    x_centred = x - x_mean
    spread = float(np.dot(x_centred, x_centred))
    if spread <= 1e-18 * max(1.0, x_mean * x_mean) * x.size:
        return None
    slope = float(np.dot(x_centred, y - y_mean)) / spread
    return slope, y_mean - slope * x_mean


def calibrate_depth_affine(
        generated_depth, sensor_depth, *, mask=None,
        min_valid_pixels: int = 500, valid_depth_min: float = 0.6,
        valid_depth_max: float = 6.0, inlier_threshold: float = 0.15,
        num_iterations: int = 1000, max_evaluation_pixels: int = 20000,
        require_positive_scale: bool = True, rng=0) -> DepthCalibration:
    """Fits sensor = s * generated + b on frame 0 by RANSAC, then refits.

    Each RANSAC hypothesis is the line through two random valid pixels,
    scored by the number of pixels within `inlier_threshold` metres (the
    service's default is 0.15 m, absolute). Hypotheses are scored on at most
    `max_evaluation_pixels` randomly chosen pixels, which keeps a 720p frame
    cheap without changing the answer materially. The best hypothesis's
    inliers over all valid pixels are refit by least squares, and the
    inliers of that refit are refit once more (a local optimisation step,
    since the two-point line is itself noisy).

    A non-positive scale would turn nearer into farther; it is rejected by
    default. Raises GroundingError for too few valid pixels (naming the
    count), a generated depth with no variation, or no consistent fit.
    """
    if inlier_threshold <= 0.0:
        raise GroundingError(
            f"inlier_threshold must be positive, got {inlier_threshold}")
    if num_iterations < 1:
        raise GroundingError(
            f"num_iterations must be >= 1, got {num_iterations}")
    generated, sensor = _calibration_samples(
        generated_depth, sensor_depth, mask, min_valid_pixels,
        valid_depth_min, valid_depth_max)
    generator = make_rng(rng)
    num_valid = generated.size
    if num_valid > max_evaluation_pixels:
        chosen = generator.choice(num_valid, size=max_evaluation_pixels,
                                  replace=False)
        generated_eval, sensor_eval = generated[chosen], sensor[chosen]
    else:
        generated_eval, sensor_eval = generated, sensor

    pairs = generator.integers(0, generated_eval.size,
                               size=(num_iterations, 2))
    delta_generated = (generated_eval[pairs[:, 1]]
                       - generated_eval[pairs[:, 0]])
    delta_sensor = sensor_eval[pairs[:, 1]] - sensor_eval[pairs[:, 0]]
    generated_range = float(np.ptp(generated_eval))
    usable = np.abs(delta_generated) > 1e-9 * max(generated_range, 1e-12)
    if generated_range <= 0.0 or not np.any(usable):
        raise GroundingError(
            "generated_depth has no variation over the valid pixels; an "
            "affine calibration is undetermined (use the median scale)")
    slopes = np.where(usable, delta_sensor / np.where(usable,
                                                      delta_generated, 1.0),
                      np.nan)
    intercepts = sensor_eval[pairs[:, 0]] - slopes * generated_eval[pairs[:, 0]]
    if require_positive_scale:
        usable &= slopes > 0.0
    if not np.any(usable):
        raise GroundingError(
            "depth calibration found no positive-scale hypothesis: the "
            "generated depth appears inverted with respect to sensor_depth")

    counts = np.full(num_iterations, -1, dtype=np.int64)
    chunk = max(1, int(4_000_000 // max(generated_eval.size, 1)))
    for start in range(0, num_iterations, chunk):
        stop = min(start + chunk, num_iterations)
        ok = usable[start:stop]
        residuals = np.abs(slopes[start:stop, None] * generated_eval[None, :]
                           + intercepts[start:stop, None]
                           - sensor_eval[None, :])
        chunk_counts = np.count_nonzero(residuals < inlier_threshold, axis=1)
        counts[start:stop] = np.where(ok, chunk_counts, -1)
    best = int(np.argmax(counts))
    scale, offset = float(slopes[best]), float(intercepts[best])

    for _ in range(2):
        inliers = np.abs(scale * generated + offset - sensor) < inlier_threshold
        if np.count_nonzero(inliers) < 2:
            break
        refit = _fit_line_least_squares(generated[inliers], sensor[inliers])
        if refit is None or (require_positive_scale and refit[0] <= 0.0):
            break
        scale, offset = refit
    residuals = np.abs(scale * generated + offset - sensor)
    inliers = residuals < inlier_threshold
    num_inliers = int(np.count_nonzero(inliers))
    if num_inliers < 2:
        raise GroundingError(
            f"depth calibration found no consistent affine fit: {num_inliers}"
            f" of {num_valid} valid pixels within {inlier_threshold} m")
    return DepthCalibration(
        scale=float(scale), offset=float(offset),
        inlier_fraction=num_inliers / num_valid,
        residual_rms=float(np.sqrt(np.mean(residuals[inliers] ** 2))),
        num_valid=num_valid, num_inliers=num_inliers, method="ransac_affine")


def calibrate_depth_median_scale(
        generated_depth, sensor_depth, *, mask=None,
        min_valid_pixels: int = 500, valid_depth_min: float = 0.6,
        valid_depth_max: float = 6.0,
        inlier_threshold: float = 0.15) -> DepthCalibration:
    """NovaFlow's baseline: scale = median(sensor) / median(generated), b = 0.

    It matches the median depth of frame 0 to the sensor's and so cannot
    undo an offset in the generated depth; kept to measure what the affine
    RANSAC fit buys. The inlier figures use `inlier_threshold` as above;
    `residual_rms` is over the inliers, like the affine fit's.
    """
    generated, sensor = _calibration_samples(
        generated_depth, sensor_depth, mask, min_valid_pixels,
        valid_depth_min, valid_depth_max)
    median_generated = float(np.median(generated))
    if not median_generated > 0.0:
        raise GroundingError(
            f"generated_depth median over the valid pixels is "
            f"{median_generated}; a median-ratio scale needs it positive")
    scale = float(np.median(sensor)) / median_generated
    residuals = np.abs(scale * generated - sensor)
    inliers = residuals < inlier_threshold
    num_inliers = int(np.count_nonzero(inliers))
    rms = (float(np.sqrt(np.mean(residuals[inliers] ** 2)))
           if num_inliers else float("nan"))
    return DepthCalibration(
        scale=scale, offset=0.0, inlier_fraction=num_inliers / generated.size,
        residual_rms=rms, num_valid=int(generated.size),
        num_inliers=num_inliers, method="median_scale")
