"""Tests of the embedded segmenter (labels first, palette colours else)."""

import unittest

import cv2
import numpy as np

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded.segmenter import (
    PALETTE_HSV_RANGES, EmbeddedSegmenter, EmbeddedSegmenterConfig,
    match_prompt_to_names, prompt_words)
from novaplan_drake.backends.protocols import Segmenter
from novaplan_drake.resources import find_model
from novaplan_drake.types import GeneratedVideo

WIDTH, HEIGHT, NUM_FRAMES = 160, 120, 5
# Where each object sits in frame t (rows, columns), moving right.
REGIONS = {
    "block_red": (slice(20, 50), slice(20, 50)),
    "block_blue": (slice(70, 100), slice(20, 50)),
    "bin_yellow": (slice(20, 60), slice(90, 140)),
    "hand": (slice(75, 110), slice(90, 120)),
}
LABEL_IDS = {"table": 1, "block_red": 2, "block_blue": 3, "bin_yellow": 4,
             "hand": 5}


def texture(name, shape):
    """A crop of the project's own texture of a model (RGB uint8)."""
    image = cv2.imread(str(find_model(f"scene/meshes/{name}.png")))
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return cv2.resize(image[:256, :256], (shape[1], shape[0]),
                      interpolation=cv2.INTER_AREA)


def region_at(name, t):
    rows, columns = REGIONS[name]
    return rows, slice(columns.start + 2 * t, columns.stop + 2 * t)


def make_scene():
    """(frames, labels): textured blocks and a plain bin and hand on the
    oak table, each labelled."""
    frames = np.empty((NUM_FRAMES, HEIGHT, WIDTH, 3), np.uint8)
    labels = np.empty((NUM_FRAMES, HEIGHT, WIDTH), np.int32)
    table = texture("table_top", (HEIGHT, WIDTH))
    for t in range(NUM_FRAMES):
        frames[t] = table
        labels[t] = LABEL_IDS["table"]
        for name in REGIONS:
            rows, columns = region_at(name, t)
            shape = (rows.stop - rows.start, columns.stop - columns.start)
            if name.startswith("block"):
                frames[t, rows, columns] = texture(name, shape)
            elif name == "bin_yellow":
                frames[t, rows, columns] = (178, 156, 45)  # HSV 27, .75, .7
            else:
                frames[t, rows, columns] = (225, 180, 160)  # skin
            labels[t, rows, columns] = LABEL_IDS[name]
    return frames, labels


FRAMES, LABELS = make_scene()


def make_video(with_labels=True, with_hand_label=True):
    channels = {}
    if with_labels:
        names = {i: n for n, i in LABEL_IDS.items()
                 if with_hand_label or n != "hand"}
        labels = LABELS.copy()
        if not with_hand_label:
            labels[labels == LABEL_IDS["hand"]] = hidden.LABEL_NONE
        channels = {hidden.LABELS: labels, hidden.LABEL_NAMES: names,
                    hidden.HAND_MASK: LABELS == LABEL_IDS["hand"]}
    return GeneratedVideo(frames=FRAMES, fps=16.0, prompt="", seed=3,
                          backend="embedded_twin", hidden=channels)


def truth(name):
    return LABELS == LABEL_IDS[name]


class PromptMatchingTest(unittest.TestCase):

    def test_words_are_normalised(self):
        """Names and prompts split into lower-case content words, with
        plurals, fillers and synonyms normalised."""
        self.assertEqual(prompt_words("block_red"), {"block", "red"})
        self.assertEqual(prompt_words("The red CUBE"), {"block", "red"})
        self.assertEqual(prompt_words("red blocks"), {"block", "red"})
        self.assertEqual(prompt_words("yellow container"), {"bin", "yellow"})

    def test_prompts_match_the_named_object(self):
        """'red block', 'the red cube' and 'block_red' mean block_red; a
        longer phrase picks the most specific name."""
        names = list(LABEL_IDS)
        for prompt in ("red block", "the red cube", "block_red",
                       "pick up the red block"):
            self.assertEqual(match_prompt_to_names(prompt, names),
                             "block_red", prompt)
        self.assertEqual(match_prompt_to_names(
            "the red block on the table", names), "block_red")
        self.assertEqual(match_prompt_to_names("blue", names), "block_blue")
        self.assertIsNone(match_prompt_to_names("green mug", names))

    def test_ambiguous_prompt_names_the_candidates(self):
        """'block' with two blocks in view is ambiguous, and says which."""
        with self.assertRaisesRegex(ValueError,
                                    "ambiguous.*block_blue.*block_red"):
            match_prompt_to_names("block", list(LABEL_IDS))


class LabelSegmentationTest(unittest.TestCase):

    def test_satisfies_the_protocol(self):
        """The segmenter is a Segmenter (runtime_checkable)."""
        self.assertIsInstance(EmbeddedSegmenter(), Segmenter)

    def test_label_masks_are_the_objects_pixels(self):
        """Prompted label masks equal the object's labelled pixels in
        every frame."""
        segmenter = EmbeddedSegmenter()
        for prompt, name in (("red block", "block_red"),
                             ("the blue cube", "block_blue"),
                             ("yellow bin", "bin_yellow"),
                             ("table", "table")):
            result = segmenter.segment(make_video(), prompt)
            np.testing.assert_array_equal(result.masks, truth(name))
            self.assertEqual(result.metadata["object"], name)
            self.assertEqual(result.metadata["mode"], "labels")
            self.assertEqual(result.prompt, prompt)

    def test_hand_uses_its_label_or_the_hand_mask(self):
        """'hand' matches the hand's label, and falls back to the hidden
        HAND_MASK when no label is named like it."""
        segmenter = EmbeddedSegmenter()
        labelled = segmenter.segment(make_video(), "the hand")
        np.testing.assert_array_equal(labelled.masks, truth("hand"))
        self.assertEqual(labelled.metadata["mode"], "labels")
        unlabelled = segmenter.segment(
            make_video(with_hand_label=False), "hand")
        np.testing.assert_array_equal(unlabelled.masks, truth("hand"))
        self.assertEqual(unlabelled.metadata["mode"], "hand_mask")

    def test_unknown_prompt_names_prompt_and_objects(self):
        """A prompt naming no object raises, listing the known ones."""
        with self.assertRaisesRegex(ValueError,
                                    "'green mug'.*block_blue"):
            EmbeddedSegmenter().segment(make_video(), "green mug")

    def test_object_out_of_view_gives_empty_masks(self):
        """A named object absent from some frames gives empty masks there,
        reported in metadata, not an error."""
        video = make_video()
        labels = video.hidden[hidden.LABELS].copy()
        labels[2:][labels[2:] == LABEL_IDS["block_red"]] = LABEL_IDS["table"]
        hidden_channels = dict(video.hidden, **{hidden.LABELS: labels})
        occluded = GeneratedVideo(frames=video.frames, fps=16.0, prompt="",
                                  seed=0, backend="embedded_twin",
                                  hidden=hidden_channels)
        result = EmbeddedSegmenter().segment(occluded, "red block")
        self.assertEqual(result.metadata["empty_frames"], [2, 3, 4])
        self.assertTrue(result.masks[0].any())

    def test_erosion_shrinks_masks_inside_the_object(self):
        """erosion_px = 3 removes a 3-pixel band: a 30 px square becomes
        24 px."""
        config = EmbeddedSegmenterConfig(erosion_px=3)
        masks = EmbeddedSegmenter(config).segment(make_video(),
                                                  "red block").masks
        self.assertFalse(np.any(masks & ~truth("block_red")))
        self.assertEqual(int(masks[0].sum()), 24 * 24)

    def test_labels_mode_needs_labels(self):
        """mode 'labels' on frames without labels raises
        MissingHiddenChannelError naming 'labels'."""
        segmenter = EmbeddedSegmenter(EmbeddedSegmenterConfig(mode="labels"))
        with self.assertRaisesRegex(hidden.MissingHiddenChannelError,
                                    "'labels'"):
            segmenter.segment(FRAMES, "red block")

    def test_mismatched_labels_are_named(self):
        """A label image of the wrong size or dtype is refused, naming
        it."""
        bad = GeneratedVideo(
            frames=FRAMES, fps=16.0, prompt="", seed=0,
            backend="embedded_twin",
            hidden={hidden.LABELS: LABELS.astype(np.int16),
                    hidden.LABEL_NAMES: {2: "block_red"}})
        with self.assertRaisesRegex(ValueError, r"hidden\['labels'\]"):
            EmbeddedSegmenter().segment(bad, "red block")


class ColourSegmentationTest(unittest.TestCase):

    def test_bare_frames_are_segmented_by_colour(self):
        """Without labels the palette colour finds the textured blocks
        (IoU > 0.9) and not the oak table."""
        segmenter = EmbeddedSegmenter()
        for prompt, name in (("red block", "block_red"),
                             ("blue cube", "block_blue"),
                             ("the yellow bin", "bin_yellow")):
            result = segmenter.segment(FRAMES, prompt)
            self.assertEqual(result.metadata["mode"], "colour")
            expected = truth(name)
            iou = (np.sum(result.masks & expected)
                   / np.sum(result.masks | expected))
            self.assertGreater(iou, 0.9, prompt)

    def test_absent_colour_gives_empty_masks(self):
        """A palette colour with no pixels gives empty masks."""
        result = EmbeddedSegmenter().segment(FRAMES, "purple block")
        self.assertFalse(result.masks.any())
        self.assertEqual(result.metadata["empty_frames"],
                         list(range(NUM_FRAMES)))

    def test_colour_mode_ignores_labels(self):
        """mode 'colour' segments by colour even when labels exist."""
        segmenter = EmbeddedSegmenter(EmbeddedSegmenterConfig(mode="colour"))
        result = segmenter.segment(make_video(), "red block")
        self.assertEqual(result.metadata["mode"], "colour")

    def test_prompt_without_one_colour_is_named(self):
        """Colour segmentation of a prompt with no (or two) palette
        colours raises, naming the prompt."""
        segmenter = EmbeddedSegmenter()
        with self.assertRaisesRegex(ValueError, "'the mug' names no"):
            segmenter.segment(FRAMES, "the mug")
        with self.assertRaisesRegex(ValueError, "several"):
            segmenter.segment(FRAMES, "red or blue block")

    def test_palette_hue_ranges_do_not_overlap(self):
        """Every OpenCV hue belongs to at most one palette colour."""
        owners = np.zeros(180, int)
        for intervals in PALETTE_HSV_RANGES.values():
            for low, high in intervals:
                owners[low:high + 1] += 1
        self.assertLessEqual(owners.max(), 1)

    def test_bad_prompt_and_config_are_named(self):
        """An empty prompt and an unknown mode are refused."""
        with self.assertRaisesRegex(ValueError, "prompt"):
            EmbeddedSegmenter().segment(FRAMES, "  ")
        with self.assertRaisesRegex(ValueError, "mode"):
            EmbeddedSegmenterConfig(mode="sam")


if __name__ == "__main__":
    unittest.main()
