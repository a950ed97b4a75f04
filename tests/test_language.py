"""Tests of the sub-goal grammar and object-name matching."""

import unittest

from novaplan_drake.language import (
    ActionParseError,
    parse_action_text,
    resolve_object_name,
)

OBJECTS = ["block_red", "block_blue", "block_yellow", "bin_yellow", "table"]


class TestLanguage(unittest.TestCase):
    def test_resolve_object_names(self):
        """People's phrases map to model names; the most specific wins."""
        self.assertEqual(resolve_object_name("the red block", OBJECTS),
                         "block_red")
        self.assertEqual(resolve_object_name("red cube", OBJECTS),
                         "block_red")
        self.assertEqual(resolve_object_name("yellow container", OBJECTS),
                         "bin_yellow")
        self.assertEqual(resolve_object_name("block_blue", OBJECTS),
                         "block_blue")

    def test_ambiguous_and_unknown_phrases_are_named(self):
        """'yellow' alone is ambiguous; 'pink block' is unknown."""
        with self.assertRaisesRegex(ActionParseError, "ambiguous"):
            resolve_object_name("the yellow", OBJECTS)
        with self.assertRaisesRegex(ActionParseError, "pink block"):
            resolve_object_name("the pink block", OBJECTS)

    def test_place_sentences(self):
        """Placement sentences give verb, object, target and relation."""
        action = parse_action_text(
            "Put the red block on top of the blue block.", OBJECTS)
        self.assertEqual((action.verb, action.track_object, action.target,
                          action.relation),
                         ("pick_place", "block_red", "block_blue", "on"))
        action = parse_action_text("place the yellow block into the yellow "
                                   "bin", OBJECTS)
        self.assertEqual((action.target, action.relation),
                         ("bin_yellow", "in"))
        action = parse_action_text("move the blue block next to the red "
                                   "block", OBJECTS)
        self.assertEqual(action.relation, "beside")

    def test_push_and_pick(self):
        """Pushes and pick-ups parse, with or without a target."""
        self.assertEqual(parse_action_text("push the red block toward the "
                                           "blue block", OBJECTS).verb,
                         "push")
        self.assertEqual(parse_action_text("poke the red block",
                                           OBJECTS).target, "")
        self.assertEqual(parse_action_text("pick up the blue block",
                                           OBJECTS).verb, "lift")

    def test_unreadable_sentences_are_named(self):
        """A sentence the grammar cannot read is quoted in the error."""
        with self.assertRaisesRegex(ActionParseError, "juggle"):
            parse_action_text("juggle the red block", OBJECTS)
        with self.assertRaisesRegex(ActionParseError, "where to put"):
            parse_action_text("put the red block", OBJECTS)


if __name__ == "__main__":
    unittest.main()
