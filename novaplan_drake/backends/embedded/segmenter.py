"""The embedded Segmenter: a text prompt to a mask per frame, without SAM.

Two ways to find the prompted object, tried in this order:

1. Labels (the twin's videos). The hidden LABELS image and LABEL_NAMES
   (label id -> model instance name, e.g. "block_red") say which object
   every pixel shows. The prompt is matched against the names by their
   normalised words (`prompt_words`): lower case, split at anything that is
   not a letter or digit (so "block_red" is {block, red}), filler words
   dropped ("the", "a", "on", ...), simple plurals singularised, and a few
   synonyms mapped ("cube" -> block, "container" -> bin). A name matches
   when all its words occur in the prompt ("the red cube" matches
   block_red); of several such names the one with the most words wins
   ("red block on the table" is block_red, not table). When none does, a
   name that contains all of the prompt's words matches if it is the only
   one ("red" is block_red when no other red object exists). "hand" falls
   back to the hidden HAND_MASK when no label is named like it.

2. Colour (any RGB, e.g. the real camera): the prompt must name one colour
   of the project's palette (models/author_models.py BLOCK_HUES), and the
   mask is every pixel in that colour's HSV range (`PALETTE_HSV_RANGES`,
   OpenCV's H 0..179, S and V 0..255). The ranges sit between the palette
   hues (red 0, orange 14, yellow 27, green 62, blue 111, purple 141 in
   OpenCV units); saturation >= 150 keeps out the light-oak table (S about
   125 when rendered) and greys, value >= 40 keeps out shadows. It cannot
   tell a red block from a red bin: it segments the colour, not an object.

`mode` chooses: "auto" uses labels when the video has them and colour
otherwise; "labels" requires them (MissingHiddenChannelError otherwise);
"colour" ignores them. A prompt that names nothing raises ValueError naming
the prompt and the known names; a prompt that names two objects equally
raises ValueError listing both. A named object that is not in view gives
empty masks (reported in metadata "empty_frames"), not an error: judging a
poor result is the grounding's job. Masks may be eroded by `erosion_px`.
"""

import dataclasses as dc
import re

import cv2
import numpy as np

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded._video_input import as_video
from novaplan_drake.backends.protocols import SegmentationResult
from novaplan_drake.types import Observation

BACKEND_NAME = "EmbeddedSegmenter"

# Words that say nothing about which object is meant.
_FILLER_WORDS = frozenset((
    "the", "a", "an", "of", "this", "that", "these", "those", "object",
    "thing", "on", "in", "into", "inside", "at", "to", "with", "and", "from",
    "top", "please", "its", "it", "one"))
# Words with the same meaning as a word of a model name.
_SYNONYMS = {
    "cube": "block", "brick": "block",
    "container": "bin", "basket": "bin", "tray": "bin",
    "violet": "purple", "grey": "gray",
}
# Words ending in s that are not plurals.
_NOT_PLURAL = frozenset(("glass", "bus", "this", "is", "gas", "canvas"))

# OpenCV HSV ranges of the palette colours: a list of (H_min, H_max) hue
# intervals (inclusive) per colour; saturation and value bounds are shared.
PALETTE_HSV_RANGES = {
    "red": ((0, 7), (170, 179)),
    "orange": ((8, 20),),
    "yellow": ((21, 35),),
    "green": ((40, 85),),
    "blue": ((95, 125),),
    "purple": ((126, 160),),
}
PALETTE_MIN_SATURATION = 150
PALETTE_MIN_VALUE = 40

MODES = ("auto", "labels", "colour")


@dc.dataclass
class EmbeddedSegmenterConfig:
    """How the embedded segmenter finds the prompted object."""

    # "auto" (labels when the video has them, else colour), "labels" or
    # "colour".
    mode: str = "auto"
    # Erode every mask by this many pixels (0 = none); keeps tracked points
    # and lifted depth off the object's silhouette.
    erosion_px: int = 0
    # The colour masks are cleaned by a morphological close then open with
    # a (2r+1)-pixel square of this radius r, which fills the texture's
    # dark speckle and drops isolated pixels (0 = none).
    colour_cleanup_px: int = 1
    # Colour mode keeps only the largest connected region of the colour in
    # each frame (off: every pixel of the colour).
    colour_largest_region_only: bool = False

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field."""
        if self.mode not in MODES:
            raise ValueError(f"EmbeddedSegmenterConfig.mode must be one of "
                             f"{MODES}, got {self.mode!r}")
        if self.erosion_px < 0 or self.colour_cleanup_px < 0:
            raise ValueError(
                f"EmbeddedSegmenterConfig: erosion_px and colour_cleanup_px "
                f"must be >= 0, got {self.erosion_px} and "
                f"{self.colour_cleanup_px}")


def _normalise_word(word: str) -> str:
    word = _SYNONYMS.get(word, word)
    if (len(word) > 3 and word.endswith("s") and not word.endswith("ss")
            and word not in _NOT_PLURAL):
        word = word[:-1]
    return _SYNONYMS.get(word, word)


def prompt_words(text: str) -> frozenset:
    """The normalised content words of a prompt or a model name."""
    words = re.split(r"[^a-z0-9]+", text.lower())
    return frozenset(_normalise_word(word) for word in words
                     if word and word not in _FILLER_WORDS)


def match_prompt_to_names(prompt: str, names) -> str | None:
    """The one name the prompt means, None if none; ValueError if several.

    See the module notes for the rules.
    """
    wanted = prompt_words(prompt)
    if not wanted:
        raise ValueError(f"Segmentation prompt {prompt!r} has no content "
                         f"words to match an object by")
    names = sorted(set(names))
    words_of = {name: prompt_words(name) for name in names}
    contained = [name for name in names
                 if words_of[name] and words_of[name] <= wanted]
    if contained:
        most = max(len(words_of[name]) for name in contained)
        best = [name for name in contained if len(words_of[name]) == most]
    else:
        best = [name for name in names if wanted <= words_of[name]]
    if len(best) > 1:
        raise ValueError(f"Segmentation prompt {prompt!r} is ambiguous: it "
                         f"matches {best} equally")
    return best[0] if best else None


def prompt_colour(prompt: str) -> str:
    """The one palette colour the prompt names, or ValueError."""
    colours = sorted(prompt_words(prompt) & set(PALETTE_HSV_RANGES))
    if len(colours) != 1:
        found = "no" if not colours else f"several ({colours})"
        raise ValueError(
            f"Segmentation prompt {prompt!r} names {found} palette colour; "
            f"colour segmentation needs exactly one of "
            f"{sorted(PALETTE_HSV_RANGES)}")
    return colours[0]


def _square_kernel(radius: int) -> np.ndarray:
    return np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)


def colour_mask(rgb: np.ndarray, colour: str, *, cleanup_px: int = 1,
                largest_region_only: bool = False) -> np.ndarray:
    """The pixels of one palette colour in an H x W x 3 uint8 RGB image."""
    if colour not in PALETTE_HSV_RANGES:
        raise ValueError(f"Unknown palette colour {colour!r}; expected one "
                         f"of {sorted(PALETTE_HSV_RANGES)}")
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    mask = np.zeros(rgb.shape[:2], np.uint8)
    for hue_min, hue_max in PALETTE_HSV_RANGES[colour]:
        mask |= cv2.inRange(
            hsv, np.array([hue_min, PALETTE_MIN_SATURATION,
                           PALETTE_MIN_VALUE], np.uint8),
            np.array([hue_max, 255, 255], np.uint8))
    if cleanup_px > 0:
        kernel = _square_kernel(cleanup_px)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    if largest_region_only and np.any(mask):
        count, regions, stats, _ = cv2.connectedComponentsWithStats(
            mask, connectivity=8)
        largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        mask = (regions == largest).astype(np.uint8)
    return mask.astype(bool)


def erode_masks(masks: np.ndarray, erosion_px: int) -> np.ndarray:
    """Each mask of a T x H x W bool stack eroded by `erosion_px` pixels
    (a disc-like ellipse, so corners erode as much as edges)."""
    if erosion_px <= 0:
        return masks
    size = 2 * erosion_px + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    return np.stack([cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
                     for mask in masks])


class EmbeddedSegmenter:
    """Segmenter by the twin's labels, or by the palette colours.

    `segment(frames, prompt)` takes the twin's GeneratedVideo as `frames`
    for label segmentation; a bare frames array (or a video without
    labels) is segmented by colour in "auto" mode. See the module notes.
    """

    def __init__(self, config: EmbeddedSegmenterConfig | None = None):
        self.config = config or EmbeddedSegmenterConfig()
        self.config.validate()

    def segment(self, frames, prompt: str, *,
                conditioning_observation: Observation | None = None
                ) -> SegmentationResult:
        if not isinstance(prompt, str) or not prompt.strip():
            raise ValueError(f"Segmentation prompt must be non-empty text, "
                             f"got {prompt!r}")
        video = as_video(frames)
        mode = self.config.mode
        has_labels = hidden.LABELS in video.hidden
        if mode == "labels" or (mode == "auto" and has_labels):
            masks, metadata = self._segment_by_labels(video, prompt)
        else:
            masks, metadata = self._segment_by_colour(video, prompt)
        masks = erode_masks(masks, self.config.erosion_px)
        metadata["backend"] = BACKEND_NAME
        metadata["empty_frames"] = [
            int(t) for t in np.flatnonzero(~masks.any(axis=(1, 2)))]
        return SegmentationResult(masks=masks, prompt=prompt,
                                  metadata=metadata)

    def _segment_by_labels(self, video, prompt: str):
        labels = hidden.require_channel(video, hidden.LABELS, BACKEND_NAME)
        label_names = hidden.require_channel(video, hidden.LABEL_NAMES,
                                             BACKEND_NAME)
        name = match_prompt_to_names(prompt, label_names.values())
        if name is not None:
            ids = sorted(int(i) for i, n in label_names.items() if n == name)
            masks = np.isin(labels, ids)
            return masks, {"mode": "labels", "object": name,
                           "label_ids": ids}
        if "hand" in prompt_words(prompt) and hidden.HAND_MASK in video.hidden:
            masks = np.array(video.hidden[hidden.HAND_MASK], dtype=bool)
            return masks, {"mode": "hand_mask", "object": "hand"}
        known = sorted(set(label_names.values()))
        raise ValueError(
            f"Segmentation prompt {prompt!r} matches no object of the video; "
            f"its labelled objects are {known}"
            + (" (and the hand)" if hidden.HAND_MASK in video.hidden else ""))

    def _segment_by_colour(self, video, prompt: str):
        colour = prompt_colour(prompt)
        masks = np.stack([
            colour_mask(frame, colour,
                        cleanup_px=self.config.colour_cleanup_px,
                        largest_region_only=(
                            self.config.colour_largest_region_only))
            for frame in video.frames])
        return masks, {"mode": "colour", "colour": colour}
