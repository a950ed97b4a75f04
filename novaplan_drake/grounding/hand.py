"""The pure geometry of hand flow: contact, scale, palm frame, rejection.

Hand flow is the fallback when the object flow is unreliable (DESIGN.md
section 6). The hand estimator's keypoints are in the camera frame but at a
relative scale; this module makes them metric against the calibrated depth
of the generated video and turns them into hand-frame poses X_CH(t), whose
translation is the contact fingertip and whose rotation is the palm frame.

The recipe follows NovaPlan (interop 7.2):
- Contact onset: the paper's mask-change ratio |M_t minus M_0| / |M_0| (the
  object's support newly outside its frame-0 footprint, relative to the
  frame-0 area). The first frame where it reaches epsilon (0.9) is the
  onset, the last such frame the end of the interaction. Counting only new
  support ignores occlusion by the hand, which shrinks the mask.
- Dual-anchor calibration. Onset anchor: the contact fingertip's pixel is
  matched to the nearest object-mask pixel with valid depth (within 15 px);
  scale s = depth / z_tip (bounded to [0.2, 5.0]) and offset
  o = p_surface - s p_tip, held for the whole sequence. Release anchor: at
  the end of the interaction the calibrated fingertip is matched to the
  object surface again, and the difference (the projective drift) is ramped
  in linearly from the first frame within release_delta_m of the release
  position (0.05 m grasp, 0.02 m non-prehensile) to the release frame.
- Rejection when more than 30% of the hand is out of view in a critical
  frame, or when no fingertip contact or scale is valid at either anchor.

What differs from NovaPlan, and why: HandTrack carries 21 keypoints, not
the MANO mesh, so each finger offers one candidate (its tip) instead of a
patch of tip vertices, and "out of view" is the share of the 21 keypoint
pixels outside the image instead of the share of mesh vertices. The
default contact-finger rule is the fingertip nearest the object mask
(NovaPlan's largest-scale rule is available as selection_rule).
"""

import dataclasses as dc

import numpy as np
from scipy.spatial import cKDTree

from novaplan_drake.grounding._validation import (
    as_float_array, require_shape)
from novaplan_drake.grounding.depth import (
    depth_image_to_point_cloud, lift_pixels, project_points,
    valid_depth_mask)
from novaplan_drake.grounding.errors import GroundingError
from novaplan_drake.grounding.rigid import inverse_rigid
from novaplan_drake.types import (
    HAND_FINGERS, HAND_KEYPOINT_NAMES, CameraIntrinsics, HandTrack,
    fingertip_index)

WRIST_INDEX = HAND_KEYPOINT_NAMES.index("wrist")
INDEX_MCP_INDEX = HAND_KEYPOINT_NAMES.index("index_mcp")
LITTLE_MCP_INDEX = HAND_KEYPOINT_NAMES.index("little_mcp")

DEFAULT_EPSILON = 0.9
DEFAULT_SCALE_BOUNDS = (0.2, 5.0)
DEFAULT_PROJECTION_RADIUS_PX = 15.0
DEFAULT_MAX_OUTSIDE_FRACTION = 0.30
RELEASE_DELTA_M = {"grasp": 0.05, "non_prehensile": 0.02}

# NovaPlan and the VLM say "pinky"; types.HAND_FINGERS says "little".
_FINGER_ALIASES = {"pinky": "little", "little_finger": "little",
                   "forefinger": "index", "index_finger": "index",
                   "middle_finger": "middle", "ring_finger": "ring"}


def canonical_finger(name: str) -> str:
    """One of HAND_FINGERS from a finger name or a common alias."""
    key = str(name).strip().lower().replace("-", "_").replace(" ", "_")
    for suffix in ("_tip", "_fingertip"):
        if key.endswith(suffix):
            key = key[:-len(suffix)]
    key = _FINGER_ALIASES.get(key, key)
    if key not in HAND_FINGERS:
        raise GroundingError(
            f"contact_finger must be one of {HAND_FINGERS} (or pinky), got "
            f"{name!r}")
    return key


# ---------------------------------------------------------------------------
# Palm frame.

def palm_rotations(keypoints_C) -> np.ndarray:
    """The palm frame's orientation R_CP per frame (T x 3 x 3).

    Built from the wrist w, index MCP i and little MCP l: x points from the
    wrist towards the knuckles (along (i - w) + (l - w)), z is the palm
    normal (i - w) x (l - w), y = z x x. Which side of the hand z leaves
    depends on handedness; that is harmless, because the robot executes
    the frame's motion (left-multiplicative deltas), in which any constant
    offset between the palm frame and the gripper cancels. Frames whose
    three keypoints are non-finite or (nearly) collinear are NaN.
    """
    keypoints = as_float_array(keypoints_C, "keypoints_C")
    require_shape(keypoints, "keypoints_C", (None, 21, 3))
    to_index = keypoints[:, INDEX_MCP_INDEX] - keypoints[:, WRIST_INDEX]
    to_little = keypoints[:, LITTLE_MCP_INDEX] - keypoints[:, WRIST_INDEX]
    normal = np.cross(to_index, to_little)
    along = to_index + to_little
    with np.errstate(invalid="ignore", divide="ignore"):
        normal_length = np.linalg.norm(normal, axis=1)
        along_length = np.linalg.norm(along, axis=1)
        scale = np.linalg.norm(to_index, axis=1) * np.linalg.norm(
            to_little, axis=1)
        # A palm whose knuckles and wrist lie on one line has no normal.
        usable = (np.isfinite(normal_length) & np.isfinite(along_length)
                  & (normal_length > 1e-6 * scale) & (along_length > 0))
        z = normal / normal_length[:, None]
        x = along / along_length[:, None]
    # (i - w) + (l - w) is already in the palm plane, so x is orthogonal to
    # z up to rounding; re-orthogonalise anyway to return exact rotations.
    x = x - np.sum(x * z, axis=1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R_CP = np.stack([x, y, z], axis=2)
    R_CP[~usable] = np.nan
    return R_CP


# ---------------------------------------------------------------------------
# Contact onset.

@dc.dataclass(frozen=True)
class ContactInterval:
    """The interaction interval found from the object masks.

    `new_support_ratios[t]` = |M_t \\ M_0| / |M_0|. When `found` is False
    the frames are -1 and `reason` gives the largest ratio reached.
    """

    found: bool
    onset_frame: int
    end_frame: int
    new_support_ratios: np.ndarray
    epsilon: float
    reason: str = ""


def _masks_array(object_masks, name: str = "object_masks") -> np.ndarray:
    masks = np.asarray(object_masks)
    if masks.ndim == 4 and masks.shape[-1] == 1:
        masks = masks[..., 0]
    if masks.ndim != 3 or masks.shape[0] == 0 or masks.size == 0:
        raise GroundingError(
            f"{name} must be a non-empty T x H x W array, got shape "
            f"{masks.shape}")
    if masks.dtype != bool:
        masks = as_float_array(masks, name) > 0.5
    return masks


def contact_interval_from_masks(object_masks, *,
                                epsilon: float = DEFAULT_EPSILON
                                ) -> ContactInterval:
    """Contact onset and end from the change of the object mask.

    The ratio of the object's mask pixels outside its frame-0 mask to the
    frame-0 area rises as the hand moves the object; onset is the first
    frame where it reaches `epsilon`, end the last. Raises GroundingError
    for malformed masks or an empty frame-0 mask; a ratio that never
    reaches epsilon is a result with found=False (a video to re-generate,
    not bad input).
    """
    masks = _masks_array(object_masks)
    initial = masks[0]
    initial_area = int(np.count_nonzero(initial))
    if initial_area == 0:
        raise GroundingError("object_masks[0] is empty: no object at frame 0"
                             " to measure the change against")
    new_support = np.count_nonzero(masks & ~initial[np.newaxis], axis=(1, 2))
    ratios = new_support / float(initial_area)
    active = np.flatnonzero(ratios >= epsilon)
    if active.size == 0:
        return ContactInterval(
            False, -1, -1, ratios, float(epsilon),
            f"object mask change never reached epsilon {epsilon:.2f} "
            f"(largest new-support ratio {float(np.max(ratios)):.3f} at "
            f"frame {int(np.argmax(ratios))})")
    return ContactInterval(True, int(active[0]), int(active[-1]), ratios,
                           float(epsilon))


def hand_pixel_speeds(keypoints_px, valid) -> np.ndarray:
    """Per step k (frame k to k + 1), the median over the keypoints of
    their image displacement (px); NaN where either frame has no hand."""
    pixels = as_float_array(keypoints_px, "HandTrack.keypoints_px")
    present = np.asarray(valid, dtype=bool)
    if pixels.ndim != 3 or pixels.shape[0] != present.shape[0]:
        raise GroundingError(
            f"HandTrack.keypoints_px shape {pixels.shape} does not match "
            f"valid {present.shape}")
    both = present[1:] & present[:-1]
    steps = np.full(max(pixels.shape[0] - 1, 0), np.nan)
    for k in np.flatnonzero(both):
        displacement = np.linalg.norm(pixels[k + 1] - pixels[k], axis=1)
        displacement = displacement[np.isfinite(displacement)]
        if displacement.size:
            steps[k] = float(np.median(displacement))
    return steps


def running_median3(steps) -> np.ndarray:
    """Per step, the median of it and its two neighbours (those that are
    finite), against an estimator's jitter; NaN where none is."""
    steps = np.asarray(steps, dtype=np.float64)
    smoothed = np.full(steps.shape[0], np.nan)
    for k in range(steps.shape[0]):
        window = steps[max(0, k - 1):k + 2]
        window = window[np.isfinite(window)]
        if window.size:
            smoothed[k] = np.median(window)
    return smoothed


def first_moving_step(quiet, start: int) -> int | None:
    """The first False step at or after `start`, or None."""
    start = max(int(start), 0)
    moving = np.flatnonzero(~np.asarray(quiet, dtype=bool)[start:])
    return None if moving.size == 0 else start + int(moving[0])


def true_runs(flags) -> list:
    """(first, end) of each run of True steps (steps first..end-1)."""
    runs = []
    for k in np.flatnonzero(np.asarray(flags, dtype=bool)):
        k = int(k)
        if runs and runs[-1][1] == k:
            runs[-1] = (runs[-1][0], k + 1)
        else:
            runs.append((k, k + 1))
    return runs


def first_quiet_run(quiet, start: int, min_steps: int,
                    moved_first: bool = False):
    """(first, end) of the first run of at least `min_steps` True steps
    at or after `start` (steps first..end-1), or None; with
    `moved_first`, the first one after a False step at or after `start`
    (a run that begins at `start` is where it already was)."""
    quiet = np.asarray(quiet, dtype=bool)
    k = (first_moving_step(quiet, start) if moved_first
         else max(int(start), 0))
    if k is None:
        return None
    for first, end in true_runs(quiet[k:]):
        if end - first >= min_steps:
            return k + first, k + end
    return None


def hand_rest_after(keypoints_px, valid, start_frame: int, *,
                    moving_speed_px: float, rest_fraction: float = 0.5,
                    min_rest_steps: int = 2,
                    withdraw_factor: float | None = None,
                    moved_first: bool = False):
    """(first, last) frames of the first rest of the hand after
    `start_frame`, or None.

    The hand rests where its speed (hand_pixel_speeds, a running median of
    three steps against the estimator's jitter) stays below
    `rest_fraction` x `moving_speed_px` (the speed it carried the object
    at) for at least `min_rest_steps` steps. A hand that places an object
    and lets go stops there before it withdraws; `last` is the frame
    before it moves off again (or the last frame of the video).

    With `withdraw_factor`, a hand that never comes below the threshold
    (its estimator's jitter is as large, on a short, slow carry) rests
    at its slowest step before it withdraws: before its last stretch
    faster than withdraw_factor x `moving_speed_px` (the hand leaving,
    faster than it carried) and after the stretch before that one, if
    any (where `moving_speed_px` is a grasp's, the lift and the carry
    are faster too; the hand rests between them, where it put the
    object down). `last` is the frame it moves off. None without such
    a stretch. With `moved_first`, a rest that begins at `start_frame`
    does not count (first_quiet_run): the hand rests once it has moved
    on from there.
    """
    if moving_speed_px <= 0 or not np.isfinite(moving_speed_px):
        raise GroundingError(f"moving_speed_px must be a positive number, "
                             f"got {moving_speed_px}")
    if not 0.0 < rest_fraction < 1.0:
        raise GroundingError(f"rest_fraction must be in (0, 1), got "
                             f"{rest_fraction}")
    if withdraw_factor is not None and not withdraw_factor > 1.0:
        raise GroundingError(f"withdraw_factor must be > 1, got "
                             f"{withdraw_factor}")
    smoothed = running_median3(hand_pixel_speeds(keypoints_px, valid))
    with np.errstate(invalid="ignore"):
        resting = smoothed < rest_fraction * moving_speed_px
    # Quiet steps first..end-1: the hand holds still over frames
    # first..end.
    rest = first_quiet_run(resting, start_frame, min_rest_steps,
                           moved_first)
    if rest is not None:
        return rest
    if withdraw_factor is None:
        return None
    start = (first_moving_step(resting, start_frame) if moved_first
             else max(int(start_frame), 0))
    if start is None:
        return None
    with np.errstate(invalid="ignore"):
        fast = smoothed[start:] > withdraw_factor * moving_speed_px
    stretches = true_runs(fast)
    if not stretches:
        return None
    withdrawal = stretches[-1][0]
    after_previous = stretches[-2][1] if len(stretches) > 1 else 0
    between = smoothed[start + after_previous:start + withdrawal]
    if not np.any(np.isfinite(between)):
        return None
    return (start + after_previous + int(np.nanargmin(between)),
            start + withdrawal)


# ---------------------------------------------------------------------------
# Fingertip contact and scale.

@dc.dataclass(frozen=True)
class FingertipContact:
    """A fingertip matched to the object surface at one frame.

    `tip_pixel` is where the fingertip is seen, `surface_pixel` the nearest
    object-mask pixel with valid depth, `p_C_surface` that pixel lifted to
    3D. `scale` = depth / z_tip and `offset` = p_C_surface - scale * p_tip
    make the relative-scale fingertip land on the surface point.
    """

    finger: str
    frame: int
    tip_pixel: np.ndarray
    surface_pixel: np.ndarray
    pixel_distance: float
    depth: float
    p_C_surface: np.ndarray
    scale: float
    offset: np.ndarray


@dc.dataclass(frozen=True)
class FingertipCandidates:
    """The fingertips in contact at a frame, and why the others are not."""

    frame: int
    contacts: tuple
    rejections: dict

    def describe(self) -> str:
        return "; ".join(f"{finger}: {why}"
                         for finger, why in self.rejections.items())


def _surface_pixels(mask: np.ndarray, depth: np.ndarray):
    """Object pixels (N x 2, u v) with valid depth, and their depths."""
    rows, columns = np.nonzero(mask & valid_depth_mask(depth))
    pixels = np.stack([columns, rows], axis=1).astype(np.float64)
    return pixels, depth[rows, columns].astype(np.float64)


def _nearest_surface_pixel(surface_pixels: np.ndarray, pixel: np.ndarray):
    """(index, distance) of the surface pixel nearest `pixel`."""
    distances = np.linalg.norm(surface_pixels - pixel[np.newaxis], axis=1)
    index = int(np.argmin(distances))
    return index, float(distances[index])


def _frame_image(images: np.ndarray, frame: int) -> np.ndarray:
    """A per-frame image from a T x H x W stack, or the one H x W image."""
    return images if images.ndim == 2 else images[frame]


def fingertip_contact_candidates(
        keypoints_C, keypoints_px, object_mask, metric_depth,
        intrinsics: CameraIntrinsics, *, frame: int = 0,
        fingers=HAND_FINGERS,
        projection_radius_px: float = DEFAULT_PROJECTION_RADIUS_PX,
        scale_bounds=DEFAULT_SCALE_BOUNDS) -> FingertipCandidates:
    """Which fingertips touch the object at one frame, with their scales.

    keypoints_C: 21 x 3 relative-scale keypoints; keypoints_px: 21 x 2
    pixels; object_mask and metric_depth: H x W. A fingertip is a candidate
    when an object pixel with valid depth lies within `projection_radius_px`
    of its pixel and its scale falls inside `scale_bounds`.
    """
    keypoints = as_float_array(keypoints_C, "keypoints_C")
    pixels = as_float_array(keypoints_px, "keypoints_px")
    require_shape(keypoints, "keypoints_C", (21, 3))
    require_shape(pixels, "keypoints_px", (21, 2))
    mask = np.asarray(object_mask, dtype=bool)
    depth = as_float_array(metric_depth, "metric_depth")
    if mask.shape != depth.shape:
        raise GroundingError(
            f"object_mask shape {mask.shape} does not match metric_depth "
            f"shape {depth.shape}")
    low, high = float(scale_bounds[0]), float(scale_bounds[1])
    if not 0.0 < low < high:
        raise GroundingError(
            f"scale_bounds must satisfy 0 < min < max, got {scale_bounds}")
    surface_pixels, surface_depths = _surface_pixels(mask, depth)
    contacts, rejections = [], {}
    for finger in fingers:
        finger = canonical_finger(finger)
        tip = keypoints[fingertip_index(finger)]
        tip_pixel = pixels[fingertip_index(finger)]
        if not (np.all(np.isfinite(tip)) and np.all(np.isfinite(tip_pixel))):
            rejections[finger] = "fingertip not tracked (non-finite)"
            continue
        if tip[2] <= 1e-9:
            rejections[finger] = (f"fingertip depth z = {tip[2]:.3g} is not "
                                  f"in front of the camera")
            continue
        if surface_pixels.shape[0] == 0:
            rejections[finger] = "no object pixel with valid depth"
            continue
        index, distance = _nearest_surface_pixel(surface_pixels, tip_pixel)
        if distance > projection_radius_px:
            rejections[finger] = (f"{distance:.1f} px from the object mask "
                                  f"(> {projection_radius_px:g} px)")
            continue
        surface_depth = surface_depths[index]
        scale = surface_depth / float(tip[2])
        if not low <= scale <= high:
            rejections[finger] = (f"scale {scale:.3f} outside "
                                  f"[{low:g}, {high:g}]")
            continue
        p_C_surface = lift_pixels(surface_pixels[index], [surface_depth],
                                  intrinsics)[0]
        contacts.append(FingertipContact(
            finger=finger, frame=int(frame), tip_pixel=tip_pixel.copy(),
            surface_pixel=surface_pixels[index].copy(),
            pixel_distance=distance, depth=float(surface_depth),
            p_C_surface=p_C_surface, scale=float(scale),
            offset=p_C_surface - scale * tip))
    return FingertipCandidates(int(frame), tuple(contacts), rejections)


def select_contact_fingertip(candidates: FingertipCandidates, *,
                             requested_finger: str | None = None,
                             selection_rule: str = "nearest"
                             ) -> FingertipContact | None:
    """The contact fingertip among the candidates, or None.

    A requested finger (a recovery's CONTACT FINGER) is taken or nothing.
    Otherwise "nearest" picks the fingertip nearest the object mask, ties
    (several tips on the mask) going to the larger scale, i.e. the tip
    whose relative depth is smallest against the surface behind it, the
    one in front; "largest_scale" is NovaPlan's rule outright.
    """
    contacts = list(candidates.contacts)
    if requested_finger is not None:
        finger = canonical_finger(requested_finger)
        contacts = [c for c in contacts if c.finger == finger]
        return contacts[0] if contacts else None
    if not contacts:
        return None
    if selection_rule == "nearest":
        return min(contacts, key=lambda c: (round(c.pixel_distance, 9),
                                            -c.scale))
    if selection_rule == "largest_scale":
        return max(contacts, key=lambda c: c.scale)
    raise GroundingError(
        f"selection_rule must be 'nearest' or 'largest_scale', got "
        f"{selection_rule!r}")


def prompted_fingertip_contact(
        keypoints_C, contact_pixel, object_mask, metric_depth,
        intrinsics: CameraIntrinsics, finger: str, *, frame: int = 0,
        projection_radius_px: float = DEFAULT_PROJECTION_RADIUS_PX,
        scale_bounds=DEFAULT_SCALE_BOUNDS
        ) -> tuple[FingertipContact | None, str]:
    """The onset anchor of a non-prehensile recovery: a prompted pixel.

    The recovery policy names one contact pixel and one finger; that
    finger's tip is anchored to the object surface at the pixel (snapped
    to the nearest object pixel with depth within the radius). Returns the
    contact, or None and the reason.
    """
    keypoints = as_float_array(keypoints_C, "keypoints_C")
    require_shape(keypoints, "keypoints_C", (21, 3))
    pixel = as_float_array(contact_pixel, "contact_pixel").reshape(-1)
    if pixel.shape != (2,) or not np.all(np.isfinite(pixel)):
        raise GroundingError(
            f"contact_pixel must be one finite (u, v), got {contact_pixel!r}")
    finger = canonical_finger(finger)
    mask = np.asarray(object_mask, dtype=bool)
    depth = as_float_array(metric_depth, "metric_depth")
    surface_pixels, surface_depths = _surface_pixels(mask, depth)
    if surface_pixels.shape[0] == 0:
        return None, "no object pixel with valid depth"
    index, distance = _nearest_surface_pixel(surface_pixels, pixel)
    if distance > projection_radius_px:
        return None, (f"contact pixel is {distance:.1f} px from the object "
                      f"surface (> {projection_radius_px:g} px)")
    tip = keypoints[fingertip_index(finger)]
    if not np.all(np.isfinite(tip)) or tip[2] <= 1e-9:
        return None, f"{finger} fingertip not tracked at frame {frame}"
    scale = surface_depths[index] / float(tip[2])
    low, high = float(scale_bounds[0]), float(scale_bounds[1])
    if not low <= scale <= high:
        return None, (f"{finger} fingertip scale {scale:.3f} outside "
                      f"[{low:g}, {high:g}]")
    p_C_surface = lift_pixels(surface_pixels[index], [surface_depths[index]],
                              intrinsics)[0]
    return FingertipContact(
        finger=finger, frame=int(frame), tip_pixel=pixel.copy(),
        surface_pixel=surface_pixels[index].copy(), pixel_distance=distance,
        depth=float(surface_depths[index]), p_C_surface=p_C_surface,
        scale=float(scale), offset=p_C_surface - scale * tip), ""


@dc.dataclass(frozen=True)
class HandScaleCalibration:
    """The dual-anchor calibration: p_C(t) = scale * p_rel(t) + offsets[t].

    `offsets[t]` is the onset offset plus alpha_t * `drift`, with alpha 0
    up to `correction_frame`, rising linearly to 1 at the release anchor's
    frame (`release_contact.frame`), and 1 after. `release_frame`, the last
    frame of the hand flow, is that anchor's frame, or later when the
    object was hidden at the end (calibrate_hand_scale's
    `release_hidden`). On rejection `valid` is False and `reason` says why.
    """

    valid: bool
    reason: str
    finger: str | None = None
    scale: float = float("nan")
    offsets: np.ndarray | None = None  # T x 3
    onset_frame: int = -1
    release_frame: int = -1
    correction_frame: int = -1
    drift: np.ndarray | None = None  # 3
    onset_contact: FingertipContact | None = None
    release_contact: FingertipContact | None = None

    def calibrated_fingertips(self, hand_track: HandTrack) -> np.ndarray:
        """The contact fingertip's metric positions p_C (T x 3)."""
        tips = np.asarray(hand_track.keypoints_C, dtype=np.float64)[
            :, fingertip_index(self.finger)]
        return self.scale * tips + self.offsets

    def summary(self) -> dict:
        return {
            "valid": self.valid, "reason": self.reason,
            "contact_finger": self.finger, "hand_scale": self.scale,
            "onset_frame": self.onset_frame,
            "release_frame": self.release_frame,
            "correction_frame": self.correction_frame,
            "release_anchor_frame": (None if self.release_contact is None
                                     else int(self.release_contact.frame)),
            "release_drift_m": (None if self.drift is None
                                else [float(x) for x in self.drift]),
        }


def _release_contact(calibrated_tip: np.ndarray, frame: int, finger: str,
                     mask: np.ndarray, depth: np.ndarray,
                     intrinsics: CameraIntrinsics,
                     projection_radius_px: float):
    """The surface point nearest the calibrated fingertip's pixel, or None."""
    pixel = project_points(calibrated_tip, intrinsics)[0]
    if not np.all(np.isfinite(pixel)):
        return None
    surface_pixels, surface_depths = _surface_pixels(mask, depth)
    if surface_pixels.shape[0] == 0:
        return None
    index, distance = _nearest_surface_pixel(surface_pixels, pixel)
    if distance > projection_radius_px:
        return None
    p_C_surface = lift_pixels(surface_pixels[index], [surface_depths[index]],
                              intrinsics)[0]
    return FingertipContact(
        finger=finger, frame=int(frame), tip_pixel=pixel,
        surface_pixel=surface_pixels[index].copy(), pixel_distance=distance,
        depth=float(surface_depths[index]), p_C_surface=p_C_surface,
        scale=float("nan"), offset=p_C_surface - calibrated_tip)


def _hand_inputs(hand_track: HandTrack, object_masks, metric_depths,
                 intrinsics: CameraIntrinsics):
    """Validated (keypoints, pixels, valid, masks, depths) arrays."""
    keypoints = as_float_array(hand_track.keypoints_C, "HandTrack.keypoints_C")
    pixels = as_float_array(hand_track.keypoints_px, "HandTrack.keypoints_px")
    valid = np.asarray(hand_track.valid, dtype=bool)
    num_frames = keypoints.shape[0]
    if num_frames == 0:
        raise GroundingError("HandTrack.keypoints_C is empty (no frames)")
    masks = _masks_array(object_masks)
    if masks.shape[0] != num_frames:
        raise GroundingError(
            f"object_masks has {masks.shape[0]} frames but the HandTrack has"
            f" {num_frames}")
    depths = as_float_array(metric_depths, "metric_depths")
    if depths.ndim == 3 and depths.shape[0] != num_frames:
        raise GroundingError(
            f"metric_depths has {depths.shape[0]} frames but the HandTrack "
            f"has {num_frames}")
    if depths.ndim not in (2, 3) or depths.shape[-2:] != masks.shape[1:]:
        raise GroundingError(
            f"metric_depths shape {depths.shape} must be H x W or T x H x W "
            f"matching object_masks {masks.shape[1:]}")
    if masks.shape[1:] != (intrinsics.height, intrinsics.width):
        raise GroundingError(
            f"object_masks are {masks.shape[2]}x{masks.shape[1]} (WxH) but "
            f"the intrinsics are for {intrinsics.width}x{intrinsics.height}")
    return keypoints, pixels, valid, masks, depths


def calibrate_hand_scale(
        hand_track: HandTrack, object_masks, metric_depths,
        intrinsics: CameraIntrinsics, onset_frame: int, end_frame: int, *,
        contact_finger: str | None = None, contact_pixel=None,
        selection_rule: str = "nearest",
        projection_radius_px: float = DEFAULT_PROJECTION_RADIUS_PX,
        scale_bounds=DEFAULT_SCALE_BOUNDS,
        release_delta_m: float = RELEASE_DELTA_M["grasp"],
        contact_search_frames: int = 0,
        release_hidden: bool = False) -> HandScaleCalibration:
    """Dual-anchor scale and offset of a relative-scale hand track.

    metric_depths: the calibrated depth of the generated video, T x H x W
    (or one H x W image used for every frame); object_masks T x H x W. The
    onset anchor is taken at the first frame at or after `onset_frame`
    where the estimator found a hand; with `contact_pixel` (non-prehensile
    recovery) the requested finger is anchored there instead of at its own
    pixel. The release anchor is the same finger at the last hand frame at
    or before `end_frame`, searched backwards to the first frame after the
    onset when it is not in contact there (the object may stay displaced
    after the hand has let go). Either anchor missing rejects the track.

    Without a prompted pixel, where no fingertip touches the object at
    that first frame, the onset anchor is looked for in the next
    `contact_search_frames` hand frames (before the end): a hand that
    covers the object on its way drags the 2D tracks, whose onset then
    comes before the touch.

    With `release_hidden` the object is out of sight at `end_frame` (it
    went into a box or a hole under the hand): its last contact is the
    release anchor, as above, and the calibration runs on to the last hand
    frame at or before `end_frame` with that anchor's correction held, the
    hand carrying the object on where it cannot be seen.
    """
    if contact_search_frames < 0:
        raise GroundingError(f"contact_search_frames must be >= 0, got "
                             f"{contact_search_frames}")
    keypoints, pixels, valid, masks, depths = _hand_inputs(
        hand_track, object_masks, metric_depths, intrinsics)
    num_frames = keypoints.shape[0]
    if not 0 <= onset_frame <= end_frame < num_frames:
        raise GroundingError(
            f"onset_frame {onset_frame} and end_frame {end_frame} must "
            f"satisfy 0 <= onset <= end < {num_frames}")
    if contact_pixel is not None and contact_finger is None:
        raise GroundingError(
            "contact_pixel needs a contact_finger (one prompted finger)")
    hand_frames = np.flatnonzero(valid)
    after_onset = hand_frames[hand_frames >= onset_frame]
    if after_onset.size == 0 or after_onset[0] > end_frame:
        return HandScaleCalibration(
            False, f"no hand detected in the interaction interval "
                   f"[{onset_frame}, {end_frame}]")
    onset = int(after_onset[0])
    before_end = hand_frames[(hand_frames <= end_frame)
                             & (hand_frames >= onset)]
    release_requested = int(before_end[-1])

    if contact_pixel is not None:
        contact, why = prompted_fingertip_contact(
            keypoints[onset], contact_pixel, _frame_image(masks, onset),
            _frame_image(depths, onset), intrinsics, contact_finger,
            frame=onset, projection_radius_px=projection_radius_px,
            scale_bounds=scale_bounds)
        if contact is None:
            return HandScaleCalibration(
                False, f"no valid prompted contact at onset frame {onset}: "
                       f"{why}", onset_frame=onset)
    else:
        first_onset, first_description = onset, None
        searched = after_onset[(after_onset < end_frame)
                               & (after_onset <= onset
                                  + contact_search_frames)]
        for frame in (searched if searched.size else after_onset[:1]):
            candidates = fingertip_contact_candidates(
                keypoints[frame], pixels[frame], _frame_image(masks, frame),
                _frame_image(depths, frame), intrinsics, frame=int(frame),
                fingers=(HAND_FINGERS if contact_finger is None
                         else (canonical_finger(contact_finger),)),
                projection_radius_px=projection_radius_px,
                scale_bounds=scale_bounds)
            contact = select_contact_fingertip(
                candidates, requested_finger=contact_finger,
                selection_rule=selection_rule)
            if first_description is None:
                first_description = candidates.describe()
            if contact is not None:
                onset = int(frame)
                break
        if contact is None:
            searched_text = (f" (nor in the next frames to "
                             f"{int(searched[-1])})"
                             if searched.size > 1 else "")
            return HandScaleCalibration(
                False, f"no valid contact fingertip/scale at onset frame "
                       f"{first_onset}{searched_text}: {first_description}",
                onset_frame=first_onset)
    finger, scale, onset_offset = contact.finger, contact.scale, contact.offset
    tips = keypoints[:, fingertip_index(finger)]
    baseline_tips = scale * tips + onset_offset

    release_contact = None
    for frame in before_end[::-1]:
        if frame <= onset and release_requested > onset:
            break
        release_contact = _release_contact(
            baseline_tips[frame], int(frame), finger,
            _frame_image(masks, frame), _frame_image(depths, frame),
            intrinsics, projection_radius_px)
        if release_contact is not None:
            break
    if release_contact is None:
        return HandScaleCalibration(
            False, f"the {finger} fingertip has no object contact at release"
                   f" (searched frames {release_requested} back to "
                   f"{onset + 1}): onset-only contact", finger=finger,
            scale=scale, onset_frame=onset, onset_contact=contact)
    release = release_contact.frame
    drift = release_contact.p_C_surface - baseline_tips[release]

    # The drift is corrected only near release, where it shows: ramping it
    # from the onset would bend the whole carry towards the release error.
    frames = np.arange(num_frames)
    with np.errstate(invalid="ignore"):
        near_release = (
            (frames >= onset) & (frames <= release) & valid
            & (np.linalg.norm(baseline_tips - baseline_tips[release], axis=1)
               < release_delta_m))
    correction = int(np.flatnonzero(near_release)[0]) if np.any(
        near_release) else release
    alphas = np.clip((frames - correction) / max(release - correction, 1),
                     0.0, 1.0)
    if release == correction:
        alphas = (frames >= release).astype(np.float64)
    offsets = onset_offset[np.newaxis] + alphas[:, np.newaxis] * drift
    if release_hidden:
        release = max(release, release_requested)
    return HandScaleCalibration(
        True, "", finger=finger, scale=scale, offsets=offsets,
        onset_frame=onset, release_frame=release,
        correction_frame=correction, drift=drift, onset_contact=contact,
        release_contact=release_contact)


# ---------------------------------------------------------------------------
# Out-of-view rejection.

def hand_out_of_view_fractions(keypoints_px, width: int,
                               height: int) -> np.ndarray:
    """Per frame, the share of the 21 keypoints outside the image (T).

    A keypoint is in view when finite and inside [0, width) x [0, height)
    in pixel-edge coordinates, i.e. u, v in [-0.5, W - 0.5).
    """
    pixels = as_float_array(keypoints_px, "keypoints_px")
    require_shape(pixels, "keypoints_px", (None, 21, 2))
    u, v = pixels[..., 0], pixels[..., 1]
    with np.errstate(invalid="ignore"):
        inside = (np.isfinite(u) & np.isfinite(v) & (u >= -0.5)
                  & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5))
    return 1.0 - np.count_nonzero(inside, axis=1) / 21.0


def critical_frames(onset_frame: int, release_frame: int, num_frames: int,
                    margin_frames: int = 2) -> np.ndarray:
    """The frames whose hand must be in view: the contact interval.

    That is [onset - margin, release]: every executed frame (onset to
    release), plus `margin_frames` before the onset, because the frames
    leading into contact decide the contact finger and scale. Frames after
    release are the hand withdrawing and may leave the view.
    """
    first = max(0, int(onset_frame) - int(margin_frames))
    last = min(int(num_frames) - 1, int(release_frame))
    return np.arange(first, last + 1)


@dc.dataclass(frozen=True)
class ViewCheck:
    accepted: bool
    reason: str
    worst_frame: int
    worst_fraction: float


def check_hand_in_view(out_of_view_fractions, frames, hand_valid=None, *,
                       max_outside_fraction: float =
                       DEFAULT_MAX_OUTSIDE_FRACTION) -> ViewCheck:
    """Rejects when more than max_outside_fraction is out of view.

    Only `frames` with a detected hand (`hand_valid`) are judged: a frame
    where the estimator found no hand is skipped, not counted as out of
    view (a dropout is not the hand leaving); such frames are also left out
    of the hand flow. Exactly max_outside_fraction is accepted.
    """
    fractions = as_float_array(out_of_view_fractions,
                               "out_of_view_fractions").reshape(-1)
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    if frames.size and (frames.min() < 0 or frames.max() >= fractions.size):
        raise GroundingError(
            f"frames {frames.min()}..{frames.max()} outside the "
            f"{fractions.size} out_of_view_fractions")
    if hand_valid is not None:
        frames = frames[np.asarray(hand_valid, dtype=bool)[frames]]
    if frames.size == 0:
        return ViewCheck(False, "no critical frame has a detected hand", -1,
                         float("nan"))
    judged = fractions[frames]
    worst = int(np.argmax(judged))
    worst_frame, worst_fraction = int(frames[worst]), float(judged[worst])
    if worst_fraction > max_outside_fraction + 1e-12:
        return ViewCheck(
            False, f"{100 * worst_fraction:.0f}% of the hand is out of view "
                   f"at critical frame {worst_frame} (limit "
                   f"{100 * max_outside_fraction:.0f}%)", worst_frame,
            worst_fraction)
    return ViewCheck(True, "", worst_frame, worst_fraction)


# ---------------------------------------------------------------------------
# Non-prehensile contact term.

def keep_fingertip_on_surface(
        p_C_fingertips, object_points_C, *, push_direction_C=None,
        penetration_depth: float = 0.002, max_snap_distance: float = 0.03
        ) -> tuple[np.ndarray, np.ndarray]:
    """Holds a pushing fingertip on the object surface, frame by frame.

    p_C_fingertips: K x 3; object_points_C: K clouds (each N_k x 3, e.g. the
    object's depth pixels per frame). Each fingertip within
    `max_snap_distance` of its frame's cloud moves to the nearest surface
    point, then `penetration_depth` further along the push direction: a
    fingertip tracked exactly on the surface loses contact at the first
    tracking error, while a few millimetres of commanded penetration keep
    the push loaded (the impedance controller turns it into force).
    Fingertips farther away (approach, withdrawal) are left alone. The push
    direction defaults to the fingertip's net displacement. Returns the
    corrected K x 3 positions and a K-bool mask of the snapped frames.
    """
    tips = as_float_array(p_C_fingertips, "p_C_fingertips")
    require_shape(tips, "p_C_fingertips", (None, 3))
    if len(object_points_C) != tips.shape[0]:
        raise GroundingError(
            f"object_points_C has {len(object_points_C)} clouds but "
            f"p_C_fingertips has {tips.shape[0]} frames")
    if push_direction_C is None:
        push = tips[-1] - tips[0] if tips.shape[0] else np.zeros(3)
    else:
        push = as_float_array(push_direction_C, "push_direction_C").reshape(3)
    push_length = float(np.linalg.norm(push))
    push_unit = push / push_length if push_length > 1e-9 else np.zeros(3)
    corrected = tips.copy()
    snapped = np.zeros(tips.shape[0], dtype=bool)
    for frame, cloud in enumerate(object_points_C):
        cloud = as_float_array(cloud, f"object_points_C[{frame}]")
        if cloud.size == 0 or not np.all(np.isfinite(tips[frame])):
            continue
        require_shape(cloud, f"object_points_C[{frame}]", (None, 3))
        cloud = cloud[np.all(np.isfinite(cloud), axis=1)]
        if cloud.shape[0] == 0:
            continue
        distance, nearest = cKDTree(cloud).query(tips[frame])
        if distance <= max_snap_distance:
            corrected[frame] = cloud[nearest] + penetration_depth * push_unit
            snapped[frame] = True
    return corrected, snapped


# ---------------------------------------------------------------------------
# The whole hand flow.

@dc.dataclass(frozen=True)
class HandFlowResult:
    """Hand-frame poses from a hand track, or the reason it was rejected.

    `X_CH[k]` is the hand frame H in the camera frame at video frame
    `frame_indices[k]` (translation: the calibrated contact fingertip;
    rotation: the palm frame). `motions[k]` = X_CH[k] X_CH[0]^-1, the
    motion relative to the first pose (the contact onset), in C.
    """

    valid: bool
    rejection_reason: str
    frame_indices: np.ndarray
    X_CH: np.ndarray  # K x 4 x 4
    motions: np.ndarray  # K x 4 x 4
    contact_finger: str | None
    calibration: HandScaleCalibration | None
    interval: ContactInterval | None
    out_of_view_fractions: np.ndarray
    quality: dict

    @staticmethod
    def rejected(reason: str, interval=None, calibration=None,
                 out_of_view=None, quality=None) -> "HandFlowResult":
        return HandFlowResult(
            False, reason, np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)),
            np.zeros((0, 4, 4)), None, calibration, interval,
            np.zeros(0) if out_of_view is None else out_of_view,
            dict(quality or {}))


def hand_flow_poses(
        hand_track: HandTrack, object_masks, metric_depths,
        intrinsics: CameraIntrinsics, *, mode: str = "grasp",
        contact_finger: str | None = None, contact_pixel=None,
        epsilon: float = DEFAULT_EPSILON, interval: tuple | None = None,
        selection_rule: str = "nearest",
        projection_radius_px: float = DEFAULT_PROJECTION_RADIUS_PX,
        scale_bounds=DEFAULT_SCALE_BOUNDS,
        release_delta_m: float | None = None,
        max_outside_fraction: float = DEFAULT_MAX_OUTSIDE_FRACTION,
        critical_margin_frames: int = 2, penetration_depth: float = 0.002,
        max_snap_distance: float = 0.03,
        contact_search_frames: int = 0,
        release_hidden: bool = False) -> HandFlowResult:
    """Hand flow: metric hand-frame poses over the interaction interval.

    mode "grasp" or "non_prehensile" (the latter sets release_delta_m to
    0.02 m by default and adds the surface-contact term of
    keep_fingertip_on_surface, against the object's depth pixels at each
    frame). `interval` (onset, end) overrides the mask-derived one. The
    output covers the frames from the onset anchor to the release anchor
    where a hand was detected and the palm frame is defined. Rejections
    (a result, not an exception): no contact onset, no valid fingertip or
    scale at either anchor, too much of the hand out of view in a critical
    frame, fewer than two poses. `contact_search_frames` and
    `release_hidden`: see calibrate_hand_scale.
    """
    if mode not in RELEASE_DELTA_M:
        raise GroundingError(
            f"mode must be one of {tuple(RELEASE_DELTA_M)}, got {mode!r}")
    keypoints, pixels, valid, masks, depths = _hand_inputs(
        hand_track, object_masks, metric_depths, intrinsics)
    num_frames = keypoints.shape[0]
    if release_delta_m is None:
        release_delta_m = RELEASE_DELTA_M[mode]
    outside = hand_out_of_view_fractions(pixels, intrinsics.width,
                                         intrinsics.height)
    quality = {"grounding_mode": mode, "epsilon": float(epsilon)}

    found_interval = None
    if interval is None:
        found_interval = contact_interval_from_masks(masks, epsilon=epsilon)
        if not found_interval.found:
            return HandFlowResult.rejected(
                f"no contact onset: {found_interval.reason}", found_interval,
                out_of_view=outside, quality=quality)
        onset_frame, end_frame = (found_interval.onset_frame,
                                  found_interval.end_frame)
    else:
        onset_frame, end_frame = int(interval[0]), int(interval[1])

    calibration = calibrate_hand_scale(
        hand_track, masks, depths, intrinsics, onset_frame, end_frame,
        contact_finger=contact_finger, contact_pixel=contact_pixel,
        selection_rule=selection_rule,
        projection_radius_px=projection_radius_px, scale_bounds=scale_bounds,
        release_delta_m=release_delta_m,
        contact_search_frames=contact_search_frames,
        release_hidden=release_hidden)
    quality.update(calibration.summary())
    if not calibration.valid:
        return HandFlowResult.rejected(
            calibration.reason, found_interval, calibration, outside,
            quality)

    critical = critical_frames(calibration.onset_frame,
                               calibration.release_frame, num_frames,
                               critical_margin_frames)
    view = check_hand_in_view(outside, critical, valid,
                              max_outside_fraction=max_outside_fraction)
    quality["max_critical_out_of_view_fraction"] = view.worst_fraction
    if not view.accepted:
        return HandFlowResult.rejected(view.reason, found_interval,
                                       calibration, outside, quality)

    R_CP = palm_rotations(keypoints)
    p_C_tips = calibration.calibrated_fingertips(hand_track)
    frames = np.arange(calibration.onset_frame, calibration.release_frame + 1)
    frames = frames[valid[frames]
                    & np.all(np.isfinite(R_CP[frames]), axis=(1, 2))
                    & np.all(np.isfinite(p_C_tips[frames]), axis=1)]
    if frames.size < 2:
        return HandFlowResult.rejected(
            f"only {frames.size} hand pose(s) between onset frame "
            f"{calibration.onset_frame} and release frame "
            f"{calibration.release_frame}; need at least 2", found_interval,
            calibration, outside, quality)
    p_C_out = p_C_tips[frames]
    if mode == "non_prehensile":
        clouds = [depth_image_to_point_cloud(
            _frame_image(depths, int(frame)), intrinsics,
            mask=_frame_image(masks, int(frame))) for frame in frames]
        p_C_out, snapped = keep_fingertip_on_surface(
            p_C_out, clouds, penetration_depth=penetration_depth,
            max_snap_distance=max_snap_distance)
        quality["surface_contact_frames"] = int(np.count_nonzero(snapped))
    X_CH = np.tile(np.eye(4), (frames.size, 1, 1))
    X_CH[:, :3, :3] = R_CP[frames]
    X_CH[:, :3, 3] = p_C_out
    motions = X_CH @ inverse_rigid(X_CH[0])[np.newaxis]
    quality["num_poses"] = int(frames.size)
    return HandFlowResult(
        True, "", frames.astype(np.int64), X_CH, motions, calibration.finger,
        calibration, found_interval, outside, quality)

