"""A scene graph perceived from one RGB(-D) image, for the embedded VLM.

What the embedded reasoner knows beforehand is what a person told a real
vision-language model in its prompt: the task's object catalogue (2-inch
cubes `block_<colour>` and open sorting bins `bin_<colour>`, see
models/author_models.py; the nouns of NovaFlow's objects and the look of
the plant and of the cabinet's drawer fronts) and its colour palette.
What it reads is the image: an `Observation` (rgb, depth, intrinsics, X_WC)
or a bare RGB array (a video frame) seen by a known camera. It never reads
simulator state, labels or any hidden channel of a generated video
(shared/DESIGN.md section 5).

Perception, per image:

1. Colour masks. Each palette colour is an HSV range of the embedded
   segmenter's palette (`PALETTE_HSV_RANGES`, saturation >= 150 so the oak
   table and greys stay out), cleaned by a 3x3 close. The skin of the
   human hand drawn by video models is its own mask (`skin_mask`).
2. Objects. Each connected region of a colour is a candidate. With depth,
   its pixels are lifted to world points (pinhole model + X_WC): a
   footprint wider than 10 cm is a bin, else a block. Without depth, a
   region more than three times the area a block would cover there is a
   bin. One object per kind and colour (the catalogue's names are unique).
3. Poses. Every object is fitted by its silhouette: the catalogue box at a
   hypothesised bottom height h (its support plane) is projected through
   the camera, and (x, y, yaw) is solved so that the projected silhouette,
   minus the pixels other objects and the hand cover, has the centroid of
   the observed mask (Gauss-Newton on the centroid, yaw by IoU; a hidden
   silhouette pixel counts a quarter against a fit). Occluders are what is
   in front: blocks nearer the camera, the camera-facing walls of a bin
   the object is in (the whole bin when it stands in front), the hand. The
   same estimator runs on depth images and on bare frames, so poses from a
   real frame and a video frame are comparable to a few millimetres. With
   depth, h comes from the top of the lifted points, snapped to a
   supporting surface below (table, a block's top, a bin floor) when within
   1.5 cm. Without depth, each support hypothesis (table, bin floor, the
   top of each other block or of a known `prior` object) is fitted and the
   best supported one wins (IoU, plus a small prior for resting on an
   object that is under it).
4. Relations. A block whose bottom is at a block's top and whose centre is
   over that block is `on` it; at a bin floor inside its walls it is `in`
   the bin; at the table it is `on` the table; otherwise its support is
   `unknown` (held, tilted or in the air). An object known from a `prior`
   graph whose silhouette is unchanged keeps its prior height.
   `inside_drawer` is reserved for catalogue drawers (no drawer models yet).
5. NovaFlow's objects an instruction names (`named`: mug_red, plant, the
   drawer to open, ...) take their colours away from blocks and bins and
   are perceived whole: the largest region of each colour (with its
   fragments), posed with depth by its lifted points (footprint centre,
   2nd-98th height percentiles), resting on the table or on another
   object whose top is at its bottom; without depth only the mask. With
   depth, a block whose visible top is below a closed box's top, inside
   its footprint, is `in` the box (seen through the lid's opening).
6. Visibility. `visible_fraction` is the observed area over the area of
   the fitted silhouette; `occluded_by` names the objects (or "hand") that
   cover the missing part; `truncated` marks masks cut by the image border.

Colour masks of the same colour are one object per kind. A block of the
same colour as a bin it touches in the image from outside merges with it
without depth; with depth the region is split where its lifted points
leave a gap on the table (`_split_apart`), and a same-colour block inside
its bin is found from the points well above the floor between the walls,
if they span a block's width (a strip of wall does not).
"""

import dataclasses as dc
import functools
import math

import cv2
import numpy as np
from pydrake.math import RigidTransform

from novaplan_drake.backends.embedded.segmenter import (
    PALETTE_HSV_RANGES,
    PALETTE_MIN_SATURATION,
    PALETTE_MIN_VALUE,
)
from novaplan_drake.types import CameraIntrinsics, Observation

# The catalogue (models/author_models.py): 2-inch cubes and open bins whose
# model origin is the centre of the bottom face; the table top is z = 0.
BLOCK_SIZE = 0.0508
BIN_OUTER = (0.16, 0.16, 0.065)
BIN_WALL = 0.005
BIN_FLOOR = 0.005
TABLE_Z = 0.0
PALETTE = ("red", "orange", "yellow", "green", "blue", "purple")
BLOCK_COLOURS = PALETTE
BIN_COLOURS = ("red", "blue", "yellow")
KINDS = ("block", "bin")

# The hand a video model draws (hand_model.SKIN_RGBA ~ RGB(222, 171, 140)):
# OpenCV hue 11 at saturation ~94 whether lit or shaded; the oak table is
# hue 15-16 at saturation ~122, the palette blocks saturation >= 150.
SKIN_HUE = (4, 13)
SKIN_SATURATION = (55, 118)
SKIN_MIN_VALUE = 45

SUPPORT_TABLE = "table"
SUPPORT_UNKNOWN = "unknown"

# NovaFlow's objects (models/author_models.py: mugs, racks, cups, saucers,
# shape-sorter boxes, watering cans, the potted plant) and the assembly's
# pegs and board. The reasoner is told their nouns, and the plant's look
# (its name carries no colour); it has no box model of them, so an
# instruction's named object is perceived whole: its colour pixels, and
# with depth its lifted points (`perceive`'s `named`). Without the pegs and
# the board here the assembly's critic saw the board as a red bin and the
# pegs as blocks, and no peg under its own name: every insertion was
# judged "not in view".
OBJECT_NOUNS = ("mug", "rack", "cup", "saucer", "box", "can", "plant", "peg",
                "board")
UNCOLOURED_APPEARANCE = {"plant": ("green", "orange")}
# The cabinet's drawer fronts (models/author_models.py DRAWER_COLOURS): seen
# as objects only where the instruction is about a drawer itself (opening
# one), not where a search looks into them for a block that may share
# their colours.
DRAWER_APPEARANCE = {"drawer_left": ("purple",), "drawer_right": ("green",)}
OBJECT_KIND = "object"
# NovaFlow's objects that hold what is put into them under a lid (the
# shape-sorter box): a block in one is seen, if at all, through the
# opening, below the container's top (`_with_container_relations`).
CLOSED_CONTAINER_NOUNS = ("box",)


def named_object_colours(names, *, drawers: bool = False) -> dict:
    """name -> palette colours, for the names of NovaFlow's objects among
    `names` (blocks, bins and unknown names are left out); with `drawers`
    the cabinet's drawers too."""
    found = {}
    for name in names:
        if name in UNCOLOURED_APPEARANCE:
            found[name] = tuple(UNCOLOURED_APPEARANCE[name])
            continue
        if drawers and name in DRAWER_APPEARANCE:
            found[name] = tuple(DRAWER_APPEARANCE[name])
            continue
        noun, _, colour = name.partition("_")
        if noun in OBJECT_NOUNS and colour in PALETTE:
            found[name] = (colour,)
    return found


class PerceptionError(ValueError):
    """An image the scene-graph perception cannot read."""


# --------------------------------------------------------------------------
# The camera.

@dc.dataclass(frozen=True)
class CameraModel:
    """A pinhole camera with its pose: what lifts pixels to the world."""

    intrinsics: CameraIntrinsics
    X_WC: RigidTransform

    @staticmethod
    def from_observation(observation: Observation) -> "CameraModel":
        return CameraModel(observation.intrinsics, observation.X_WC)

    def scaled_to(self, width: int, height: int) -> "CameraModel":
        if (width, height) == (self.intrinsics.width, self.intrinsics.height):
            return self
        return CameraModel(self.intrinsics.scaled_to(width, height),
                           self.X_WC)

    @property
    def position_W(self) -> np.ndarray:
        return np.asarray(self.X_WC.translation())

    @functools.cached_property
    def _R_CW_p_CW(self):
        X_CW = self.X_WC.inverse()
        return X_CW.rotation().matrix().T.copy(), np.asarray(
            X_CW.translation()).copy()

    def project(self, p_W) -> np.ndarray:
        """Pixels (N x 2) of world points (N x 3); NaN behind the camera."""
        p_W = np.atleast_2d(np.asarray(p_W, dtype=float))
        R_T, p_CW = self._R_CW_p_CW
        p_C = p_W @ R_T + p_CW
        k = self.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k.fx * p_C[:, 0] / p_C[:, 2] + k.cx
            v = k.fy * p_C[:, 1] / p_C[:, 2] + k.cy
        uv = np.stack([u, v], axis=1)
        uv[p_C[:, 2] <= 1e-6] = np.nan
        return uv

    def ray_W(self, uv) -> np.ndarray:
        """The unit direction, in the world, of the ray through a pixel."""
        k = self.intrinsics
        d_C = np.array([(uv[0] - k.cx) / k.fx, (uv[1] - k.cy) / k.fy, 1.0])
        d_W = self.X_WC.rotation().matrix() @ d_C
        return d_W / np.linalg.norm(d_W)

    def ray_plane(self, uv, z: float) -> np.ndarray | None:
        """Where the ray through pixel uv meets the plane z (world)."""
        direction = self.ray_W(uv)
        origin = self.position_W
        if abs(direction[2]) < 1e-9:
            return None
        t = (z - origin[2]) / direction[2]
        if t <= 0:
            return None
        return origin + t * direction

    def lift(self, us, vs, depths) -> np.ndarray:
        """World points (N x 3) of pixels at depths z (camera frame)."""
        k = self.intrinsics
        x = (us - k.cx) * depths / k.fx
        y = (vs - k.cy) * depths / k.fy
        p_C = np.stack([x, y, depths], axis=1)
        return p_C @ self.X_WC.rotation().matrix().T + self.X_WC.translation()

    def metres_per_pixel(self, p_W) -> float:
        """The size of one pixel at a world point, roughly (m)."""
        X_CW = self.X_WC.inverse()
        z = float((X_CW @ np.asarray(p_W, dtype=float))[2])
        return max(z, 1e-6) / math.sqrt(self.intrinsics.fx
                                        * self.intrinsics.fy)


# --------------------------------------------------------------------------
# Masks.

def _hsv(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)


def colour_masks(rgb: np.ndarray, colours=PALETTE, *, hsv=None,
                 close_px: int = 1) -> dict:
    """A cleaned boolean mask per palette colour."""
    hsv = _hsv(rgb) if hsv is None else hsv
    hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    strong = (saturation >= PALETTE_MIN_SATURATION) & (
        value >= PALETTE_MIN_VALUE)
    kernel = np.ones((2 * close_px + 1,) * 2, np.uint8) if close_px else None
    masks = {}
    for colour in colours:
        mask = np.zeros(hue.shape, bool)
        for low, high in PALETTE_HSV_RANGES[colour]:
            mask |= (hue >= low) & (hue <= high)
        mask &= strong
        if kernel is not None and mask.any():
            mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE,
                                    kernel).astype(bool)
        masks[colour] = mask
    return masks


def skin_mask(rgb: np.ndarray, *, hsv=None,
              min_area_fraction: float = 2e-4) -> np.ndarray:
    """Pixels of the skin-coloured hand that video models draw: the skin
    colour range, in regions of at least `min_area_fraction` of the image
    (and 6 pixels), so that stray edge pixels are not a hand."""
    hsv = _hsv(rgb) if hsv is None else hsv
    hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    mask = ((hue >= SKIN_HUE[0]) & (hue <= SKIN_HUE[1])
            & (saturation >= SKIN_SATURATION[0])
            & (saturation <= SKIN_SATURATION[1])
            & (value >= SKIN_MIN_VALUE))
    if not mask.any():
        return mask
    min_area = max(6, int(min_area_fraction * mask.size))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(count, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    return keep[labels]


def components(mask: np.ndarray, min_area: int) -> list:
    """Connected regions (as boolean masks) of at least min_area pixels,
    largest first."""
    if not mask.any():
        return []
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8)
    order = sorted(range(1, count), key=lambda i: -stats[i,
                                                         cv2.CC_STAT_AREA])
    return [labels == i for i in order
            if stats[i, cv2.CC_STAT_AREA] >= min_area]


def centroid(mask: np.ndarray) -> np.ndarray | None:
    vs, us = np.nonzero(mask)
    if us.size == 0:
        return None
    return np.array([us.mean(), vs.mean()])


def mask_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The smallest pixel distance between two masks (inf if one is
    empty)."""
    if not a.any() or not b.any():
        return math.inf
    distance = cv2.distanceTransform((~b).astype(np.uint8), cv2.DIST_L2, 3)
    return float(distance[a].min())


# --------------------------------------------------------------------------
# Silhouette fitting.

def box_corners_W(xy, yaw: float, bottom_z: float, size) -> np.ndarray:
    """The 8 corners of an upright box (bottom face at bottom_z)."""
    sx, sy, sz = (np.asarray(size, dtype=float) / 2.0)
    c, s = math.cos(yaw), math.sin(yaw)
    corners = []
    for dx in (-sx, sx):
        for dy in (-sy, sy):
            for z in (bottom_z, bottom_z + 2 * sz):
                corners.append([xy[0] + c * dx - s * dy,
                                xy[1] + s * dx + c * dy, z])
    return np.array(corners)


@dc.dataclass(frozen=True)
class BoxFit:
    """A box fitted to a mask at a given bottom height."""

    xy: np.ndarray
    yaw: float
    bottom_z: float
    iou: float
    predicted_area: float  # pixels of the unoccluded silhouette
    visible_fraction: float  # observed area / predicted area
    hidden_by: dict  # occluder name -> fraction of the silhouette hidden


# Silhouettes are drawn in a window supersampled to about this many pixels
# (at most 4x), so that sub-pixel shifts change their centroid smoothly.
_WINDOW_PIXELS = 40000
# How much a silhouette pixel hidden by an occluder counts against a fit.
HIDDEN_PENALTY = 0.25
_MAX_SUPERSAMPLE = 4


class _Crop:
    """A supersampled window around a mask, where silhouettes are drawn.

    Masks in the window are uint8 0/1 images so that OpenCV does the
    counting and the moments.
    """

    def __init__(self, mask, occluders: dict, margin_px: float):
        vs, us = np.nonzero(mask)
        height, width = mask.shape
        span = max(us.max() - us.min(), vs.max() - vs.min()) + 1
        margin = int(math.ceil(max(4.0, margin_px, 0.75 * span)))
        self.u0 = max(0, int(us.min()) - margin)
        self.v0 = max(0, int(vs.min()) - margin)
        u1 = min(width, int(us.max()) + margin + 1)
        v1 = min(height, int(vs.max()) + margin + 1)
        area = (u1 - self.u0) * (v1 - self.v0)
        self.k = int(np.clip(math.floor(math.sqrt(_WINDOW_PIXELS / area)),
                             1, _MAX_SUPERSAMPLE))
        self.shape = ((v1 - self.v0) * self.k, (u1 - self.u0) * self.k)
        window = (slice(self.v0, v1), slice(self.u0, u1))
        self.mask = self._up(mask[window])
        self.observed_area = float(mask.sum())
        self.occluders = {name: self._up(m[window])
                          for name, m in occluders.items()
                          if m[window].any()}
        any_occluder = np.zeros(self.shape, np.uint8)
        for m in self.occluders.values():
            any_occluder |= m
        self.free = (1 - any_occluder).astype(np.uint8)

    def _up(self, m):
        m = m.astype(np.uint8)
        if self.k == 1:
            return np.ascontiguousarray(m)
        return np.ascontiguousarray(np.repeat(np.repeat(m, self.k, 0),
                                              self.k, 1))

    def centroid_of(self, region: np.ndarray):
        """Image coordinates of a window region's centroid (None if
        empty)."""
        moments = cv2.moments(region, binaryImage=True)
        if moments["m00"] <= 0:
            return None
        k = self.k
        return np.array([self.u0 + (moments["m10"] / moments["m00"] + 0.5)
                         / k - 0.5,
                         self.v0 + (moments["m01"] / moments["m00"] + 0.5)
                         / k - 0.5])

    def silhouette(self, uv: np.ndarray) -> np.ndarray:
        """The convex silhouette of projected points, in the window."""
        out = np.zeros(self.shape, np.uint8)
        if not np.all(np.isfinite(uv)):
            return out
        local = np.empty_like(uv)
        local[:, 0] = (uv[:, 0] - self.u0 + 0.5) * self.k - 0.5
        local[:, 1] = (uv[:, 1] - self.v0 + 0.5) * self.k - 0.5
        hull = cv2.convexHull(np.round(local * 16).astype(np.int32))
        cv2.fillConvexPoly(out, hull, 1, lineType=cv2.LINE_8, shift=4)
        return out


def _full_area(uv: np.ndarray) -> float:
    """The area (pixels) of the convex hull of projected points."""
    if not np.all(np.isfinite(uv)):
        return 0.0
    hull = cv2.convexHull(uv.astype(np.float32))
    return float(cv2.contourArea(hull))


def fit_box(mask: np.ndarray, occluders: dict, camera: CameraModel, size,
            bottom_z: float, xy0=None, *, yaw_step_deg: float = 15.0,
            iterations: int = 6) -> BoxFit | None:
    """Fits an upright box of `size` standing at `bottom_z` to `mask`.

    `occluders` maps names to masks of what may hide the box (other
    objects, the hand). Returns None when the mask is empty or the plane is
    not in front of the camera.
    """
    if not mask.any():
        return None
    size = np.asarray(size, dtype=float)
    observed = centroid(mask)
    crop = _Crop(mask, occluders, margin_px=4)
    if xy0 is not None:
        # A start whose silhouette misses the window cannot be refined.
        start_uv = camera.project([[xy0[0], xy0[1],
                                    bottom_z + size[2] / 2]])[0]
        window = min(crop.shape) / crop.k / 2
        if not np.all(np.isfinite(start_uv)) or np.linalg.norm(
                start_uv - observed) > window:
            xy0 = None
    if xy0 is None:
        p = camera.ray_plane(observed, bottom_z + size[2] / 2)
        if p is None:
            return None
        xy0 = p[:2]

    def render(xy, yaw):
        uv = camera.project(box_corners_W(xy, yaw, bottom_z, size))
        return uv, crop.silhouette(uv)

    free = crop.free

    def visible_centroid(silhouette):
        return crop.centroid_of(cv2.bitwise_and(silhouette, free))

    def refine(xy, yaw):
        xy = np.array(xy, dtype=float)
        step = 0.002
        for _ in range(iterations):
            _, silhouette = render(xy, yaw)
            predicted = visible_centroid(silhouette)
            if predicted is None:
                return xy
            z = bottom_z + size[2] / 2
            c0, cx, cy = camera.project([[xy[0], xy[1], z],
                                         [xy[0] + step, xy[1], z],
                                         [xy[0], xy[1] + step, z]])
            jacobian = np.column_stack([(cx - c0) / step, (cy - c0) / step])
            try:
                delta = np.linalg.solve(jacobian, observed - predicted)
            except np.linalg.LinAlgError:
                return xy
            delta = np.clip(delta, -0.05, 0.05)
            xy = xy + delta
            if np.linalg.norm(delta) < 1e-4:
                break
        return xy

    def iou_of(silhouette):
        # IoU of the visible silhouette with the mask; the part hidden by
        # occluders counts a quarter against it, or hiding behind any
        # occluder would always pay.
        visible = cv2.bitwise_and(silhouette, free)
        union = cv2.countNonZero(cv2.bitwise_or(visible, crop.mask))
        hidden = cv2.countNonZero(silhouette) - cv2.countNonZero(visible)
        return cv2.countNonZero(cv2.bitwise_and(visible, crop.mask)) / max(
            float(union) + HIDDEN_PENALTY * hidden, 1.0)

    period = 90.0 if abs(size[0] - size[1]) < 1e-6 else 180.0
    best = None
    xy = np.asarray(xy0, dtype=float)
    for yaw_deg in np.arange(0.0, period, yaw_step_deg):
        yaw = math.radians(yaw_deg)
        candidate_xy = refine(xy, yaw)
        _, silhouette = render(candidate_xy, yaw)
        score = iou_of(silhouette)
        if best is None or score > best[0]:
            best = (score, candidate_xy, yaw)
    # Refine the yaw around the best coarse value.
    score, xy, yaw = best
    for delta_deg in (-yaw_step_deg / 3, yaw_step_deg / 3,
                      -2 * yaw_step_deg / 3, 2 * yaw_step_deg / 3):
        candidate_yaw = yaw + math.radians(delta_deg)
        candidate_xy = refine(xy, candidate_yaw)
        candidate_score = iou_of(render(candidate_xy, candidate_yaw)[1])
        if candidate_score > score:
            score, xy, yaw = candidate_score, candidate_xy, candidate_yaw
    uv, silhouette = render(xy, yaw)
    predicted_area = _full_area(uv)
    silhouette_area = max(float(cv2.countNonZero(silhouette)), 1.0)
    hidden = cv2.bitwise_and(silhouette, 1 - crop.mask)
    hidden_by = {}
    for name, occluder in crop.occluders.items():
        fraction = cv2.countNonZero(cv2.bitwise_and(hidden, occluder)) \
            / silhouette_area
        if fraction >= 0.05:
            hidden_by[name] = round(fraction, 3)
    return BoxFit(xy=xy, yaw=float(math.remainder(yaw, math.radians(period))),
                  bottom_z=float(bottom_z), iou=score,
                  predicted_area=predicted_area,
                  visible_fraction=min(1.0, crop.observed_area
                                       / max(predicted_area, 1.0)),
                  hidden_by=hidden_by)


# --------------------------------------------------------------------------
# The scene graph.

@dc.dataclass(frozen=True)
class PerceivedObject:
    """One object of the scene graph, in the world frame."""

    name: str  # catalogue name, e.g. block_red
    kind: str  # block | bin
    colour: str
    position_W: np.ndarray  # centre of its box (m)
    yaw: float  # about world z (rad)
    size: np.ndarray  # box extents (m)
    support: str = SUPPORT_UNKNOWN  # "table", an object name, or unknown
    relation: str = ""  # on | in | inside_drawer | "" (unknown support)
    visible_fraction: float = 1.0
    occluded_by: tuple = ()
    truncated: bool = False  # the mask touches the image border
    pixel_centroid: tuple = (math.nan, math.nan)
    mask_area: int = 0
    fit_iou: float = 0.0
    from_depth: bool = False
    # The top of its depth points (90th percentile, m) before the bottom is
    # snapped to a support: how far a block stands proud (NaN without
    # depth).
    measured_top_z: float = math.nan

    @property
    def bottom_z(self) -> float:
        return float(self.position_W[2] - self.size[2] / 2)

    @property
    def top_z(self) -> float:
        return float(self.position_W[2] + self.size[2] / 2)

    @property
    def xy(self) -> np.ndarray:
        return np.asarray(self.position_W[:2], dtype=float)

    def summary(self) -> dict:
        return {"name": self.name, "kind": self.kind, "colour": self.colour,
                "position_W": [round(float(x), 4) for x in self.position_W],
                "yaw_deg": round(math.degrees(self.yaw), 1),
                "support": self.support, "relation": self.relation,
                "visible_fraction": round(self.visible_fraction, 3),
                "occluded_by": list(self.occluded_by),
                "truncated": self.truncated}


@dc.dataclass(frozen=True)
class SceneGraph:
    """The objects seen in one image and how they rest on each other."""

    objects: dict  # name -> PerceivedObject
    camera: CameraModel | None
    image_size: tuple  # (width, height)
    masks: dict = dc.field(default_factory=dict, repr=False)  # name -> mask
    hand_mask: np.ndarray | None = dc.field(default=None, repr=False)
    has_depth: bool = False

    def __contains__(self, name) -> bool:
        return name in self.objects

    def get(self, name):
        return self.objects.get(name)

    def names(self, kind: str | None = None) -> list:
        return sorted(n for n, o in self.objects.items()
                      if kind is None or o.kind == kind)

    def resting_on(self, name: str) -> list:
        """The objects whose support is `name`, sorted."""
        return sorted(n for n, o in self.objects.items()
                      if o.support == name)

    def relations(self) -> list:
        """(object, relation, support) triples, sorted."""
        return sorted((n, o.relation or "unknown", o.support)
                      for n, o in self.objects.items())

    def hand_visible(self) -> bool:
        return self.hand_mask is not None and bool(self.hand_mask.any())

    def describe(self) -> str:
        parts = []
        for name, relation, support in self.relations():
            if relation == "unknown":
                parts.append(f"{name} (support unknown)")
            else:
                parts.append(f"{name} {relation} {support}")
        return "; ".join(parts) if parts else "no known object in view"


@dc.dataclass
class PerceptionConfig:
    """Thresholds of the scene-graph perception."""

    block_size: float = BLOCK_SIZE
    bin_outer: tuple = BIN_OUTER
    block_colours: tuple = BLOCK_COLOURS
    bin_colours: tuple = BIN_COLOURS
    # Regions smaller than this fraction of the image are noise (at least
    # 4 pixels).
    min_area_fraction: float = 3e-5
    # A depth footprint wider than this is a bin (m).
    bin_min_footprint: float = 0.10
    # Snap a depth-derived bottom height to a surface within this (m).
    support_snap: float = 0.015
    # A block's centre within this fraction of its supporter's half size is
    # over it.
    over_fraction: float = 1.0
    # Without depth: the bonus a hypothesis gets for resting on an object
    # under it (stacks are the common reading of such an image).
    object_support_bonus: float = 0.05
    # A block whose depth top is at least this far below the measured top
    # of a closed container (CLOSED_CONTAINER_NOUNS) and whose top face
    # lies inside its footprint is in it, seen through the opening (m).
    container_below_top: float = 0.01
    # With depth, a region of a colour that is a block's and a bin's falls
    # apart where its lifted points leave a gap this wide on the table (m):
    # a block behind or beside the bin of its colour touches it only in the
    # image.
    split_gap: float = 0.02
    # A block's points in depth span at least this both ways (m): a strip
    # of a bin's wall (its 5 mm rim, a sliver of its inner face) does not.
    min_block_width: float = 0.025


def _bin_size(config) -> np.ndarray:
    return np.asarray(config.bin_outer, dtype=float)


def _block_size(config) -> np.ndarray:
    return np.full(3, config.block_size)


def _valid_depth(depth) -> bool:
    return depth is not None and bool(np.any(np.isfinite(depth)
                                             & (depth > 0)))


def _object_points(mask, depth, camera, erode: bool = True):
    if erode:
        eroded = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8))
        if eroded.sum() >= 8:
            mask = eroded.astype(bool)
    vs, us = np.nonzero(mask)
    z = depth[vs, us].astype(float)
    good = np.isfinite(z) & (z > 0)
    if good.sum() < 4:
        return np.zeros((0, 3)), (us[good], vs[good])
    points = camera.lift(us[good].astype(float), vs[good].astype(float),
                         z[good])
    # Drop stray points (mixed pixels at silhouettes) far from the bulk.
    median = np.median(points, axis=0)
    spread = np.median(np.abs(points - median), axis=0) * 1.4826 + 0.005
    keep = np.all(np.abs(points - median) <= 4 * spread + 0.02, axis=1)
    return points[keep], (us[good][keep], vs[good][keep])


def _footprint(points_xy):
    """(centre xy, (length, width), yaw) of the minimum-area rectangle, the
    yaw that of its length. OpenCV's angle is that of the side it gives
    first, which may be the shorter: the board's 24 cm side read as lying
    along x once a peg stood in it (the angle passed 90 degrees and the
    sides swapped), and a peg in its hole 78 mm off the centre, along the
    board, was judged off the board (assembly seed 0)."""
    (cx, cy), (w, h), angle = cv2.minAreaRect(points_xy.astype(np.float32))
    if h > w:
        angle += 90.0
    return np.array([cx, cy]), (max(w, h), min(w, h)), math.radians(
        math.remainder(angle, 180.0))


def _touches_border(mask) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any()
                or mask[:, -1].any())


def _block_area_at(camera, p_W, config) -> float:
    corners = box_corners_W(p_W[:2], math.radians(30), p_W[2]
                            - config.block_size / 2, _block_size(config))
    return _full_area(camera.project(corners))


@dc.dataclass
class _Candidate:
    kind: str
    colour: str
    mask: np.ndarray
    points: np.ndarray | None = None  # world points, with depth
    top: float = math.nan  # top of the points (m), with depth


def perceive(rgb: np.ndarray, camera: CameraModel | None, depth=None, *,
             prior: SceneGraph | None = None,
             config: PerceptionConfig | None = None,
             named: dict | None = None) -> SceneGraph:
    """The scene graph of one image (see the module docstring).

    `camera` must be the camera that took `rgb` (scaled to its size);
    without one only the 2D masks are known and every object's pose is
    NaN. `depth` (H x W metres, NaN holes) is optional. `prior` is a scene
    graph of the same scene from a frame with depth (e.g. the conditioning
    frame of a video): objects that did not move keep its heights.
    `named` maps the names of NovaFlow's objects an instruction mentions to
    their colours (`named_object_colours`): those colours are theirs, not
    blocks' or bins', and each is perceived whole (`_named_object`).
    """
    config = config or PerceptionConfig()
    if not (isinstance(rgb, np.ndarray) and rgb.ndim == 3
            and rgb.shape[2] == 3 and rgb.dtype == np.uint8):
        raise PerceptionError(f"perceive: rgb must be an HxWx3 uint8 array, "
                              f"got {getattr(rgb, 'shape', None)}")
    height, width = rgb.shape[:2]
    if camera is not None:
        camera = camera.scaled_to(width, height)
    use_depth = _valid_depth(depth) and camera is not None
    if use_depth and depth.shape != (height, width):
        raise PerceptionError(f"perceive: depth is {depth.shape} but rgb is "
                              f"{(height, width)}")
    hsv = _hsv(rgb)
    named = dict(named or {})
    claimed = {c for colours_of in named.values() for c in colours_of}
    colours = tuple(dict.fromkeys(config.block_colours + config.bin_colours
                                  + tuple(sorted(claimed))))
    masks = colour_masks(rgb, colours, hsv=hsv)
    hand = skin_mask(rgb, hsv=hsv)
    # The skin mask must not eat palette pixels (orange is near skin hue).
    for mask in masks.values():
        hand &= ~mask
    if hand.sum() < max(4, int(config.min_area_fraction * width * height)):
        hand = np.zeros_like(hand)
    min_area = max(4, int(round(config.min_area_fraction * width * height)))

    candidates = []
    for colour in colours:
        if colour in claimed:
            continue
        regions = components(masks[colour], min_area)
        if use_depth and colour in config.block_colours \
                and colour in config.bin_colours:
            regions = [part for region in regions
                       for part in _split_apart(region, depth, camera,
                                                config, min_area)]
        by_kind = {}
        for region in regions:
            kind, points = _classify(region, colour, camera, depth,
                                     use_depth, config, prior)
            if kind is None:
                continue
            by_kind.setdefault(kind, []).append((region, points))
        for kind, found in by_kind.items():
            # One object per kind and colour: the largest region, with the
            # fragments an occluder split off it (those within half its
            # size); other regions of the colour are left unexplained.
            region, points = found[0]
            merged = region.copy()
            merged_points = [points] if points is not None else []
            reach = 0.5 * math.sqrt(region.sum()) + 2.0
            for other, other_points in found[1:]:
                if mask_distance(other, merged) <= reach:
                    merged |= other
                    if other_points is not None:
                        merged_points.append(other_points)
            candidates.append(_Candidate(
                kind, colour, merged,
                np.concatenate(merged_points) if merged_points else None))

    name_masks = {f"{c.kind}_{c.colour}": c.mask for c in candidates}
    objects = {}
    for name, colours_of in named.items():
        found = _named_object(name, colours_of, masks, camera, depth,
                              use_depth, min_area)
        if found is not None:
            objects[name], name_masks[name] = found
    context = _OcclusionContext(name_masks, hand, camera)
    # Bins first: they are supports.
    for candidate in [c for c in candidates if c.kind == "bin"]:
        found = _fit_bin(candidate, context, use_depth, config)
        if found is not None:
            objects[found.name] = found
            if use_depth and candidate.colour in config.block_colours:
                inner = _block_inside_bin(candidate, found, camera, depth,
                                          config)
                if inner is not None and inner.name not in objects:
                    objects[inner.name] = inner
    block_candidates = [c for c in candidates if c.kind == "block"]
    block_points = {}  # block name -> its lifted points (with depth)
    if use_depth:
        # Lowest first, so supports are known before what rests on them.
        for candidate in block_candidates:
            candidate.top = float(np.percentile(candidate.points[:, 2], 90)) \
                if candidate.points is not None and len(candidate.points) \
                else math.nan
        block_candidates.sort(key=lambda c: (math.isnan(c.top), c.top))
        for candidate in block_candidates:
            found = _fit_block_depth(candidate, context, objects, config)
            if found is not None:
                objects[found.name] = found
                if candidate.points is not None and len(candidate.points):
                    block_points[found.name] = candidate.points
    else:
        objects.update(_fit_blocks_2d(block_candidates, context, objects,
                                      prior, config))
    object_masks = {n: m for n, m in name_masks.items() if n in objects}
    if camera is not None:
        objects = _refine_by_depth_order(objects, context)
    objects = _with_relations(objects, config)
    objects = _with_named_relations(objects, config)
    objects = _with_container_relations(objects, block_points, config)
    return SceneGraph(objects=dict(sorted(objects.items())), camera=camera,
                      image_size=(width, height), masks=object_masks,
                      hand_mask=hand, has_depth=use_depth)


def _footprint_width(points) -> float:
    """The narrower side of the smallest rectangle around the points' xy
    (m): at least a block's side less what its tilt hides for a block, a
    few millimetres for a strip of a bin's wall."""
    if len(points) < 3:
        return 0.0
    return float(_footprint(points[:, :2])[1][1])


def _split_apart(region, depth, camera, config, min_area) -> list:
    """One colour region as the parts whose lifted points lie apart on the
    table, largest first: a block behind or beside the bin of its colour
    touches the bin in the image (one region) but not on the table.

    The points are binned on a grid of half `split_gap` cells (cells with
    a single point, strays, do not join parts) and the grid's 8-connected
    components are the parts. A part other than the largest is split off
    only if it looks like a block: a footprint under a bin's and at least
    `min_block_width` wide (`_footprint_width`), and at least
    `min_area` pixels; the rest (and the pixels without depth) stay with
    the largest part, so a bin whose walls an occluder cuts apart stays
    one region."""
    vs, us = np.nonzero(region)
    z = depth[vs, us].astype(float)
    good = np.isfinite(z) & (z > 0)
    if good.sum() < 2 * min_area:
        return [region]
    vs, us = vs[good], us[good]
    points = camera.lift(us.astype(float), vs.astype(float), z[good])
    cell = config.split_gap / 2
    ij = np.floor(points[:, :2] / cell).astype(int)
    ij -= ij.min(axis=0)
    counts = np.zeros(tuple(ij.max(axis=0) + 1), np.int32)
    np.add.at(counts, (ij[:, 0], ij[:, 1]), 1)
    count, labels = cv2.connectedComponents((counts >= 2).astype(np.uint8),
                                            connectivity=8)
    if count <= 2:
        return [region]
    label = labels[ij[:, 0], ij[:, 1]]
    sizes = np.bincount(label, minlength=count)
    sizes[0] = 0  # stray cells
    largest = int(np.argmax(sizes))
    parts = []
    rest = region.copy()
    for index in np.argsort(-sizes):
        if index in (0, largest) or sizes[index] < min_area:
            continue
        chosen = label == index
        part_points = points[chosen]
        length = _footprint(part_points[:, :2])[1][0]
        if length >= config.bin_min_footprint or _footprint_width(
                part_points) < config.min_block_width:
            continue
        part = np.zeros_like(region)
        part[vs[chosen], us[chosen]] = True
        rest &= ~part
        parts.append(part)
    if not parts:
        return [region]
    return sorted([rest] + parts, key=lambda m: -int(m.sum()))


def _classify(region, colour, camera, depth, use_depth, config,
              prior=None):
    """(kind, world points) of a colour region, or (None, None)."""
    kinds = [k for k, colours in (("block", config.block_colours),
                                  ("bin", config.bin_colours))
             if colour in colours]
    if not kinds:
        return None, None
    points = None
    if use_depth:
        points, _ = _object_points(region, depth, camera)
        if len(points) >= 6:
            _, (length, _), _ = _footprint(points[:, :2])
            # A bin cut by the image border shows only part of its
            # footprint, still wider than a block's diagonal.
            wide = length >= config.bin_min_footprint or (
                _touches_border(region)
                and length >= 1.45 * config.block_size)
            kind = "bin" if wide else "block"
            return (kind if kind in kinds else None), points
        points = None
    if len(kinds) == 1:
        return kinds[0], points
    if camera is None:
        return "block", points
    observed = centroid(region)
    if prior is not None:
        # Both kinds exist in this colour: the one the prior saw nearer.
        known = [(np.linalg.norm(np.asarray(o.pixel_centroid) - observed), k)
                 for k in kinds
                 for o in [prior.get(f"{k}_{colour}")]
                 if o is not None and np.all(np.isfinite(o.pixel_centroid))]
        if known and prior.image_size == region.shape[::-1]:
            return min(known)[1], points
    p = camera.ray_plane(observed, config.block_size / 2)
    if p is None:
        return "block", points
    area = _block_area_at(camera, p, config)
    return ("bin" if region.sum() > 3.0 * area else "block"), points


class _OcclusionContext:
    """What may hide an object in one image: the masks of the objects and
    of the hand, ordered by their distance from the camera."""

    def __init__(self, name_masks: dict, hand, camera):
        self.masks = name_masks
        self.hand = hand if hand is not None and hand.any() else None
        self.camera = camera
        # Objects found where the prior scene had them (kept as they were).
        self.still = set()
        self._fronts = {}

    def bin_front(self, bin_object) -> np.ndarray:
        key = (bin_object.name, tuple(np.round(bin_object.xy, 4)))
        if key not in self._fronts:
            mask = self.masks[bin_object.name]
            self._fronts[key] = mask & _bin_front_region(
                bin_object, self.camera, mask.shape)
        return self._fronts[key]

    def in_front_of(self, name: str, kind: str, centre_W, known: dict
                    ) -> dict:
        """Occluder masks for an object of `kind` centred at centre_W:
        known objects nearer the camera, the camera-facing walls of a bin
        it is inside, and the hand. Objects it rests on are behind it."""
        camera = self.camera
        distance = float(np.linalg.norm(np.asarray(centre_W)
                                        - camera.position_W))
        xy = np.asarray(centre_W)[:2]
        occluders = {}
        for other_name, other in known.items():
            if other_name == name or other_name not in self.masks \
                    or not np.all(np.isfinite(other.position_W)):
                continue
            other_distance = _camera_distance(other, camera)
            if other.kind == "bin":
                if kind == "block" and _inside_bin(xy, other, margin=0.01):
                    occluders[other_name] = self.bin_front(other)
                elif other_distance < distance:
                    occluders[other_name] = self.masks[other_name]
            elif other_distance < distance + (0.04 if kind == "bin"
                                              else 0.0):
                occluders[other_name] = self.masks[other_name]
        if self.hand is not None:
            occluders["hand"] = self.hand
        return occluders

    def all_others(self, name: str) -> dict:
        """Every other object and the hand (before poses are known)."""
        occluders = {n: m for n, m in self.masks.items() if n != name}
        if self.hand is not None:
            occluders["hand"] = self.hand
        return occluders


def _fit_bin(candidate, context, use_depth, config):
    name = f"bin_{candidate.colour}"
    size = _bin_size(config)
    camera = context.camera
    truncated = _touches_border(candidate.mask)
    observed = centroid(candidate.mask)
    if camera is None:
        return PerceivedObject(name, "bin", candidate.colour,
                               np.full(3, np.nan), math.nan, size,
                               pixel_centroid=tuple(observed),
                               mask_area=int(candidate.mask.sum()),
                               truncated=truncated)
    xy0 = None
    from_depth = False
    if use_depth and candidate.points is not None and len(candidate.points):
        walls = candidate.points[candidate.points[:, 2] > 0.5 * size[2]]
        points = walls if len(walls) >= 10 else candidate.points
        xy0, _, _ = _footprint(points[:, :2])
        from_depth = True
    fit = fit_box(candidate.mask, context.all_others(name), camera, size,
                  TABLE_Z, xy0, yaw_step_deg=15.0)
    if fit is None:
        return None
    return PerceivedObject(
        name, "bin", candidate.colour,
        np.array([fit.xy[0], fit.xy[1], TABLE_Z + size[2] / 2]), fit.yaw,
        size, support=SUPPORT_TABLE, relation="on",
        visible_fraction=fit.visible_fraction,
        truncated=truncated, pixel_centroid=tuple(observed),
        mask_area=int(candidate.mask.sum()), fit_iou=fit.iou,
        from_depth=from_depth)


def _block_inside_bin(candidate, bin_object, camera, depth, config):
    """A block of the bin's own colour inside it, from the depth points
    above the floor and between the walls."""
    points = candidate.points
    if points is None or not len(points):
        return None
    c, s = math.cos(bin_object.yaw), math.sin(bin_object.yaw)
    local = points[:, :2] - bin_object.xy
    x = c * local[:, 0] + s * local[:, 1]
    y = -s * local[:, 0] + c * local[:, 1]
    inner = bin_object.size[0] / 2 - BIN_WALL - 0.008
    # 3 cm up: above the tight slot's plate (22 mm above its floor) too.
    inside = (np.abs(x) < inner) & (np.abs(y) < inner) & (
        points[:, 2] > BIN_FLOOR + 0.03)
    if inside.sum() < 12 or _footprint_width(
            points[inside]) < config.min_block_width:
        # A strip of the bin's own wall (a pose a few degrees off puts its
        # inner face between the walls) is not a block.
        return None
    # The top from the block's highest points, not from a percentile of
    # all above the floor: in the tight slot those include its plate (22
    # mm up), and a block wedged on the rim tilted 29 degrees, its top 18
    # mm proud, read 4.5 mm proud and seated (sorting seed 0).
    high = float(np.percentile(points[inside, 2], 98))
    top_face = inside & (points[:, 2] > high - 0.01)
    top = float(np.median(points[top_face, 2]))
    xy = np.median(points[top_face, :2], axis=0)
    bottom = BIN_FLOOR if abs(top - config.block_size - BIN_FLOOR) \
        < config.support_snap else top - config.block_size
    uv = camera.project([[xy[0], xy[1], top]])[0]
    return PerceivedObject(
        f"block_{candidate.colour}", "block", candidate.colour,
        np.array([xy[0], xy[1], bottom + config.block_size / 2]), 0.0,
        _block_size(config), visible_fraction=float(inside.mean()),
        occluded_by=(bin_object.name,), pixel_centroid=tuple(uv),
        mask_area=int(inside.sum()), from_depth=True, measured_top_z=top)


def _support_levels(xy, objects, config, exclude=""):
    """(bottom height, supporter name) of the surfaces that could hold a
    block centred at xy: the table, bin floors around it, block tops under
    it."""
    levels = [(TABLE_Z, SUPPORT_TABLE)]
    for name, other in objects.items():
        if name == exclude or not np.all(np.isfinite(other.position_W)):
            continue
        if other.kind == "bin":
            if _inside_bin(xy, other, margin=0.0):
                levels.append((BIN_FLOOR, name))
        elif other.kind == "block":
            levels.append((other.top_z, name))
    return levels


def _local_xy(obj, xy) -> tuple:
    """A world point's (x, y) in an object's frame (its centre and yaw)."""
    c, s = math.cos(obj.yaw), math.sin(obj.yaw)
    d = np.asarray(xy) - obj.xy
    return c * d[0] + s * d[1], -s * d[0] + c * d[1]


def _inside_bin(xy, bin_object, margin: float = 0.0) -> bool:
    x, y = _local_xy(bin_object, xy)
    half = bin_object.size[0] / 2 - BIN_WALL + margin
    return abs(x) < half and abs(y) < half


def _fit_block_at(candidate, context, known, bottom, config, xy0=None):
    """A block fit at one bottom height, with what is in front of it there
    as occluders."""
    size = _block_size(config)
    name = f"block_{candidate.colour}"
    camera = context.camera
    centre_z = bottom + size[2] / 2
    if xy0 is None:
        p = camera.ray_plane(centroid(candidate.mask), centre_z)
        if p is None:
            return None
        xy0 = p[:2]
    occluders = context.in_front_of(name, "block", [xy0[0], xy0[1],
                                                    centre_z], known)
    return fit_box(candidate.mask, occluders, camera, size, bottom, xy0)


def _fit_block_depth(candidate, context, objects, config):
    name = f"block_{candidate.colour}"
    top = candidate.top
    if math.isnan(top):
        return _fit_blocks_2d([candidate], context, objects, None,
                              config).get(name)
    bottom = top - config.block_size
    # The block's xy at its measured height, then the surfaces under it.
    first = _fit_block_at(candidate, context, objects, bottom, config)
    if first is None:
        return None
    levels = [(z, n) for z, n in _support_levels(first.xy, objects, config,
                                                 exclude=name)
              if abs(z - bottom) <= config.support_snap]
    fit = first
    if levels:
        bottom = min(levels, key=lambda level: abs(level[0] - bottom))[0]
        fit = _fit_block_at(candidate, context, objects, bottom, config,
                            first.xy) or first
    return dc.replace(_block_object(candidate, fit, bottom, config,
                                    from_depth=True), measured_top_z=top)


def _block_object(candidate, fit, bottom, config, *, from_depth):
    return PerceivedObject(
        f"block_{candidate.colour}", "block", candidate.colour,
        np.array([fit.xy[0], fit.xy[1], bottom + config.block_size / 2]),
        fit.yaw, _block_size(config), visible_fraction=fit.visible_fraction,
        occluded_by=tuple(sorted(fit.hidden_by,
                                 key=lambda k: -fit.hidden_by[k])),
        truncated=_touches_border(candidate.mask),
        pixel_centroid=tuple(centroid(candidate.mask)),
        mask_area=int(candidate.mask.sum()), fit_iou=fit.iou,
        from_depth=from_depth)


def _prior_still(candidate, prior: SceneGraph | None, context, config):
    """The prior object this candidate is, if it has not moved: its fit at
    the prior height lands within 1 cm of the prior pose."""
    if prior is None:
        return None
    known = prior.get(f"{candidate.kind}_{candidate.colour}")
    if known is None or not np.all(np.isfinite(known.position_W)):
        return None
    # Anything else may hide it here: an object that moved onto it has no
    # known pose yet. The fit still follows the mask if it moved.
    fit = fit_box(candidate.mask, context.all_others(known.name),
                  context.camera, known.size, known.bottom_z, known.xy)
    if fit is None:
        return None
    if np.linalg.norm(fit.xy - known.xy) <= 0.01:
        return fit, known
    # The fit can slide where most of the object is hidden (a block put on
    # top of it covers its top face). A hidden object loses pixels but
    # gains none: if its mask still lies within its silhouette at the prior
    # pose, it has not moved.
    if _within_silhouette(candidate.mask, known, context.camera):
        return dc.replace(fit, xy=np.array(known.xy, dtype=float),
                          yaw=float(known.yaw)), known
    return None


def _within_silhouette(mask: np.ndarray, known, camera,
                       margin_px: int = 2,
                       max_outside_fraction: float = 0.05) -> bool:
    """Whether `mask` lies within the silhouette of `known` at its pose
    (dilated by `margin_px`), but for `max_outside_fraction` of it."""
    uv = camera.project(box_corners_W(known.xy, known.yaw, known.bottom_z,
                                      known.size))
    if not np.all(np.isfinite(uv)):
        return False
    silhouette = np.zeros(mask.shape, np.uint8)
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
    cv2.fillConvexPoly(silhouette, hull, 1, lineType=cv2.LINE_8, shift=4)
    if margin_px > 0:
        silhouette = cv2.dilate(silhouette, np.ones(
            (2 * margin_px + 1, 2 * margin_px + 1), np.uint8))
    area = int(np.count_nonzero(mask))
    if area == 0:
        return False
    outside = int(np.count_nonzero(mask & (silhouette == 0)))
    return outside <= max_outside_fraction * area


def _fit_blocks_2d(block_candidates, context, objects, prior, config):
    """Block poses without depth: every support hypothesis is fitted and the
    best supported one is kept (see the module docstring)."""
    size = _block_size(config)
    camera = context.camera
    results = {}
    if camera is None:
        for candidate in block_candidates:
            name = f"block_{candidate.colour}"
            results[name] = PerceivedObject(
                name, "block", candidate.colour, np.full(3, np.nan),
                math.nan, size, pixel_centroid=tuple(centroid(
                    candidate.mask)), mask_area=int(candidate.mask.sum()),
                truncated=_touches_border(candidate.mask))
        return results
    pending = []
    for candidate in block_candidates:
        still = _prior_still(candidate, prior, context, config)
        if still is not None:
            fit, known = still
            # It stands where it stood: the depth-order refit below must not
            # slide it under what now hides it.
            context.still.add(known.name)
            results[known.name] = _block_object(candidate, fit,
                                                known.bottom_z, config,
                                                from_depth=False)
        else:
            pending.append(candidate)
    # Lowest in the world first: approximate by the image (lower rows are
    # nearer or lower); twice, so that a block's supporter is known.
    pending.sort(key=lambda c: -centroid(c.mask)[1])
    for _ in range(2 if len(pending) > 1 else 1):
        for candidate in pending:
            name = f"block_{candidate.colour}"
            known = dict(objects)
            if prior is not None:
                for prior_name, prior_object in prior.objects.items():
                    if prior_name not in known and prior_name in \
                            context.masks and prior_name != name:
                        known.setdefault(prior_name, prior_object)
            known.update({n: o for n, o in results.items() if n != name})
            heights = {round(TABLE_Z, 4): SUPPORT_TABLE}
            for other_name, other in known.items():
                if not np.all(np.isfinite(other.position_W)):
                    continue
                if other.kind == "bin":
                    heights.setdefault(round(BIN_FLOOR, 4), other_name)
                else:
                    heights.setdefault(round(other.top_z, 4), other_name)
            best = None
            for bottom in sorted(heights):
                fit = _fit_block_at(candidate, context, known, bottom,
                                    config)
                if fit is None:
                    continue
                supporters = [n for z, n in _support_levels(
                    fit.xy, known, config, exclude=name)
                    if abs(z - bottom) < 1e-3 and _over(fit.xy, n, known,
                                                        config)]
                if not supporters:
                    continue
                score = fit.iou + (config.object_support_bonus
                                   if supporters[0] != SUPPORT_TABLE else 0)
                if best is None or score > best[0]:
                    best = (score, fit, bottom)
            if best is None:
                fit = _fit_block_at(candidate, context, known, TABLE_Z,
                                    config)
                if fit is None:
                    continue
                best = (fit.iou, fit, TABLE_Z)
            _, fit, bottom = best
            results[name] = _block_object(candidate, fit, bottom, config,
                                          from_depth=False)
    return results


def _over(xy, supporter: str, objects: dict, config) -> bool:
    if supporter == SUPPORT_TABLE:
        return True
    other = objects.get(supporter)
    if other is None:
        return False
    if other.kind == "bin":
        return _inside_bin(xy, other)
    x, y = _local_xy(other, xy)
    half = other.size[0] / 2 * config.over_fraction
    return abs(x) < half and abs(y) < half


def _bin_front_region(bin_object, camera, shape) -> np.ndarray:
    """The pixels of a bin's walls that face the camera: the part of a bin
    that can hide what is inside or behind it."""
    region = np.zeros(shape, np.uint8)
    outer = bin_object.size
    c, s = math.cos(bin_object.yaw), math.sin(bin_object.yaw)
    axes = [np.array([c, s]), np.array([-s, c])]
    to_camera = camera.position_W[:2] - bin_object.xy
    for axis_index in range(2):
        for sign in (-1.0, 1.0):
            normal = sign * axes[axis_index]
            if float(normal @ to_camera) <= 0:
                continue
            centre = bin_object.xy + normal * (
                outer[axis_index] - BIN_WALL) / 2
            size = [BIN_WALL, outer[1 - axis_index], outer[2]] \
                if axis_index == 0 else [outer[0], BIN_WALL, outer[2]]
            corners = box_corners_W(centre, bin_object.yaw, TABLE_Z, size)
            uv = camera.project(corners)
            if not np.all(np.isfinite(uv)):
                continue
            hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
            cv2.fillConvexPoly(region, hull, 1, lineType=cv2.LINE_8, shift=4)
    return region.astype(bool)


def _camera_distance(obj, camera) -> float:
    return float(np.linalg.norm(obj.position_W - camera.position_W))


def _refine_by_depth_order(objects: dict, context) -> dict:
    """Refits every object with only what is in front of it as occluders
    (`_OcclusionContext.in_front_of`), keeping its height."""
    placed = {n: o for n, o in objects.items()
              if n in context.masks and np.all(np.isfinite(o.position_W))}
    result = dict(objects)
    for name, obj in placed.items():
        if name in context.still or obj.kind == OBJECT_KIND:
            continue
        occluders = context.in_front_of(name, obj.kind, obj.position_W,
                                        placed)
        fit = fit_box(context.masks[name], occluders, context.camera,
                      obj.size, obj.bottom_z, obj.xy)
        if fit is None:
            continue
        result[name] = dc.replace(
            obj, position_W=np.array([fit.xy[0], fit.xy[1],
                                      obj.position_W[2]]),
            yaw=fit.yaw, visible_fraction=fit.visible_fraction,
            occluded_by=tuple(sorted(fit.hidden_by,
                                     key=lambda k: -fit.hidden_by[k])),
            fit_iou=fit.iou)
    return result


def _with_relations(objects: dict, config) -> dict:
    """Support and relation of every object from the fitted boxes."""
    result = {}
    for name, obj in objects.items():
        if obj.kind in ("bin", OBJECT_KIND) or not np.all(
                np.isfinite(obj.position_W)):
            result[name] = obj
            continue
        support, relation = SUPPORT_UNKNOWN, ""
        bottom = obj.bottom_z
        candidates = []
        for z, other in _support_levels(obj.xy, objects, config,
                                        exclude=name):
            if abs(z - bottom) <= config.support_snap and _over(
                    obj.xy, other, objects, config):
                candidates.append((abs(z - bottom), other))
        if candidates:
            support = min(candidates)[1]
            relation = "in" if support in objects and \
                objects[support].kind == "bin" else "on"
        result[name] = dc.replace(obj, support=support, relation=relation)
    return result


def _named_object(name, colours, masks, camera, depth, use_depth,
                  min_area):
    """(PerceivedObject, mask) of one of NovaFlow's objects, or None.

    Its mask is, per colour, the largest region with the fragments an
    occluder split off it (as for blocks). With depth its pose is that of
    its lifted points: the centre of their minimum-area footprint, their
    2nd to 98th height percentiles, the footprint's yaw; only the side the
    camera sees is measured, so the size is what is visible. Without depth
    (a video frame) only the mask and its centroid are known.
    """
    mask = np.zeros(next(iter(masks.values())).shape, bool)
    for colour in colours:
        regions = components(masks[colour], min_area)
        if not regions:
            continue
        merged = regions[0].copy()
        reach = 0.5 * math.sqrt(regions[0].sum()) + 2.0
        for other in regions[1:]:
            if mask_distance(other, merged) <= reach:
                merged |= other
        mask |= merged
    if not mask.any():
        return None
    position = np.full(3, np.nan)
    size = np.full(3, np.nan)
    yaw = math.nan
    from_depth = False
    if use_depth:
        points, _ = _object_points(mask, depth, camera)
        if len(points) >= 6:
            xy, (length, width), yaw = _footprint(points[:, :2])
            low, high = np.percentile(points[:, 2], [2, 98])
            position = np.array([xy[0], xy[1], 0.5 * (low + high)])
            size = np.array([length, width, max(high - low, 0.005)])
            from_depth = True
    return PerceivedObject(
        name, OBJECT_KIND, colours[0], position, yaw, size,
        truncated=_touches_border(mask),
        pixel_centroid=tuple(centroid(mask)), mask_area=int(mask.sum()),
        from_depth=from_depth), mask


def footprint_contains(obj, xy, margin: float = 0.0) -> bool:
    x, y = _local_xy(obj, xy)
    return (abs(x) <= obj.size[0] / 2 + margin
            and abs(y) <= obj.size[1] / 2 + margin)


def _with_named_relations(objects: dict, config) -> dict:
    """Support of NovaFlow's objects measured with depth: the table when
    its bottom is within `support_snap` of it, else an object whose top is
    (and whose footprint holds its centre); otherwise unknown (held, hung
    or in the air)."""
    result = dict(objects)
    for name, obj in objects.items():
        if obj.kind != OBJECT_KIND or not np.all(
                np.isfinite(obj.position_W)):
            continue
        bottom = obj.bottom_z
        candidates = []
        if abs(bottom - TABLE_Z) <= config.support_snap:
            candidates.append((abs(bottom - TABLE_Z), SUPPORT_TABLE))
        for other_name, other in objects.items():
            if other_name == name or not np.all(np.isfinite(
                    other.position_W)) or not np.all(np.isfinite(other.size)):
                continue
            gap = abs(bottom - other.top_z)
            if gap <= config.support_snap and footprint_contains(
                    other, obj.xy):
                # An object on another sits on its top, not the table: the
                # tie goes to the object.
                candidates.append((gap - 1e-3, other_name))
        if candidates:
            support = min(candidates)[1]
            relation = "in" if support in objects and objects[
                support].kind == "bin" else "on"
            result[name] = dc.replace(obj, support=support,
                                      relation=relation)
    return result


def _with_container_relations(objects: dict, block_points: dict,
                              config) -> dict:
    """Blocks `in` a closed container (CLOSED_CONTAINER_NOUNS), from depth.

    A block inside the shape-sorter box shows at most its top face through
    the lid's opening: a silhouette fit of the whole cube to that sliver,
    with the box not among the occluders, lands centimetres off, and its
    height snaps to the table. Depth tells it apart: the visible points'
    top is below the container's measured top and their top face lies in
    its footprint. Such a block is posed from that top face (the median of
    the points within 1 cm of the top; the bottom one block lower) and is
    `in` the container, hidden by it. A block on the lid stands above the
    top, one behind the container stands outside its footprint."""
    containers = [o for o in objects.values()
                  if o.kind == OBJECT_KIND
                  and o.name.split("_")[0] in CLOSED_CONTAINER_NOUNS
                  and np.all(np.isfinite(o.position_W))
                  and np.all(np.isfinite(o.size)) and np.isfinite(o.yaw)]
    if not containers:
        return objects
    result = dict(objects)
    for name, points in block_points.items():
        block = objects.get(name)
        if block is None or block.kind != "block" or len(points) < 6:
            continue
        top = float(np.percentile(points[:, 2], 90))
        face = points[points[:, 2] > top - 0.01]
        xy = np.median(face[:, :2], axis=0)
        for container in containers:
            if top > container.top_z - config.container_below_top or \
                    not footprint_contains(container, xy):
                continue
            result[name] = dc.replace(
                block, position_W=np.array([
                    xy[0], xy[1], top - config.block_size / 2]),
                support=container.name, relation="in",
                occluded_by=tuple(dict.fromkeys(
                    (container.name,) + tuple(block.occluded_by))),
                measured_top_z=top)
            break
    return result


def compare_masks(after: SceneGraph, aim: SceneGraph, name: str) -> tuple:
    """(distance m, overlap, rise px) of object `name`'s mask in `after` (an
    image with depth and a camera) against its mask in `aim` (e.g. a video
    frame of the same camera, any size): the distance between the mask
    centroids in metres at the object's depth in `after`, their
    intersection over union, and how many pixels higher (up the image) the
    `after` centroid is. `aim`'s mask is resized to `after`'s image."""
    mask = after.masks.get(name)
    other = aim.masks.get(name)
    obj = after.get(name)
    if mask is None or other is None or obj is None:
        raise ValueError(f"compare_masks: {name!r} is not seen in both "
                         f"images")
    height, width = mask.shape
    if other.shape != mask.shape:
        other = cv2.resize(other.astype(np.uint8), (width, height),
                           interpolation=cv2.INTER_NEAREST).astype(bool)
    a, b = centroid(mask), centroid(other)
    if a is None or b is None:
        raise ValueError(f"compare_masks: the mask of {name!r} is empty")
    pixels = float(np.linalg.norm(a - b))
    if after.camera is not None and np.all(np.isfinite(obj.position_W)):
        metres = pixels * after.camera.scaled_to(width, height) \
            .metres_per_pixel(obj.position_W)
    else:
        metres = math.inf
    union = int(np.count_nonzero(mask | other))
    overlap = float(np.count_nonzero(mask & other)) / union if union else 0.0
    return metres, overlap, float(b[1] - a[1])


def perceive_image(image, camera: CameraModel | None = None, *,
                   prior: SceneGraph | None = None,
                   config: PerceptionConfig | None = None) -> SceneGraph:
    """`perceive` of an Observation (its own camera and depth) or of an RGB
    array seen by `camera`."""
    if isinstance(image, Observation):
        return perceive(image.rgb, CameraModel.from_observation(image),
                        image.depth, prior=prior, config=config)
    return perceive(image, camera, None, prior=prior, config=config)
