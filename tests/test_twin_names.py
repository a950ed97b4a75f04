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


def test_a_block_goes_into_the_slot_square_to_it():
    """The tight slot takes a block only square to its pocket: the goal
    turns the block to the slot's yaw plus the nearest quarter turn; an open
    bin keeps the block's own yaw."""
    import numpy as np
    from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

    from novaplan_drake.backends.embedded.twin_video import (
        SceneObject,
        goal_pose,
    )

    def placed(name, yaw, xy, half):
        return SceneObject(
            name, RigidTransform(RotationMatrix.MakeZRotation(yaw),
                                 [*xy, 0.0]),
            np.array([-half, -half, 0.0]), np.array([half, half, 0.03]))

    block = SceneObject(
        "block_yellow", RigidTransform(RotationMatrix.MakeZRotation(
            np.radians(50)), [0.4, -0.1, 0.0254]),
        np.full(3, -0.0254), np.full(3, 0.0254))
    objects = {"block_yellow": block,
               "slot_yellow": placed("slot_yellow", np.radians(10),
                                     (0.6, 0.1), 0.06),
               "bin_red": placed("bin_red", np.radians(10), (0.6, -0.1),
                                 0.08)}

    def yaw_into(target):
        action = Action(text=f"put the yellow block into the {target}",
                        track_object="block_yellow", verb="pick_place",
                        object="block_yellow", target=target, relation="in")
        return np.degrees(RollPitchYaw(goal_pose(
            action, objects, "block_yellow").rotation()).yaw_angle())

    # 50 degrees: the slot's 10 plus a quarter turn (100) is 50 away, the
    # slot's 10 is 40 away.
    assert abs(yaw_into("slot_yellow") - 10.0) < 1e-6
    assert abs(yaw_into("bin_red") - 50.0) < 1e-6
