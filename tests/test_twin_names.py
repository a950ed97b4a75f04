"""The twin reads a target's name as a vision-language model says it."""

from novaplan_drake.backends.embedded.twin_video import (
    resolve_scene_name, resolve_scene_names)
from novaplan_drake.types import Action

SORTING = ("block_red", "block_blue", "block_yellow", "bin_red", "bin_blue",
           "slot_yellow", "table")


def test_a_bin_of_a_colour_is_the_scenes_container_of_that_colour():
    # The embedded VLM calls every container a bin; the sorting scene's
    # yellow one is a slot.
    assert resolve_scene_name("bin_yellow", SORTING) == "slot_yellow"
    assert resolve_scene_name("bin_red", SORTING) == "bin_red"
    action = Action(text="put the yellow block into the yellow bin",
                    track_object="block_yellow", verb="pick_place",
                    object="block_yellow", target="bin_yellow",
                    relation="in")
    resolved = resolve_scene_names(action, SORTING)
    assert resolved.target == "slot_yellow"
    assert resolved.track_object == "block_yellow"
    assert resolved.text == action.text


def test_names_are_left_alone_when_not_one_container_matches():
    assert resolve_scene_name("block_green", SORTING) == "block_green"
    assert resolve_scene_name("bin_green", SORTING) == "bin_green"
    two_yellow = SORTING + ("box_yellow",)
    assert resolve_scene_name("bin_yellow", two_yellow) == "bin_yellow"
    assert resolve_scene_name("", SORTING) == ""
