"""The embedded VLM on NovaFlow's tasks: instructions, whole-object
perception of mugs, racks, cups, saucers, cans and the plant, completion,
and verification from the images.

Scenes are the PickPlace station with the task models placed by
default_free_body_pose (origins at the centre of their bottom faces),
rendered by the station's camera; the ground truth is the poses written
here. Target images are bare RGB arrays of another rendering, as a video
frame is.
"""

from dataclasses import replace as dc_replace

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from station_scenes import render, render_task

from novaplan_drake.backends.vlm import EmbeddedVlm, validate_reply
from novaplan_drake.backends.vlm.instructions import (
    SingleActionTask,
    parse_instruction,
)
from novaplan_drake.backends.vlm.scene_graph import (
    OBJECT_KIND,
    PerceivedObject,
    SceneGraph,
    compare_masks,
    named_object_colours,
)
from novaplan_drake.backends.vlm.task_state import relation_shown
from novaplan_drake.imagine import station_observation
from novaplan_drake.scenario import load_scenario
from novaplan_drake.tasks import get_task
from novaplan_drake.types import Action, FailureMode, RecoveryMode, Verdict

HANG = "Hang the red mug on the blue rack."
CUP = "Put the green cup on the yellow saucer."
WATER = "Water the plant with the blue watering can."
RACK_XY = (0.62, 0.12)
SAUCER_XY = (0.60, 0.0)


def hang_scene(mug_xyz, mug_yaw=0.0):
    return render([("rack_blue", (*RACK_XY, 0.0), 90.0),
                   ("mug_red", mug_xyz, mug_yaw)])


# Where a hung mug is, roughly: under the rack's arm (11 cm long at 20 cm
# height, along the rack's -x, here the world -y), its handle over it.
HUNG = (RACK_XY[0], RACK_XY[1] - 0.07, 0.115)
ON_TABLE = (0.45, -0.15, 0.0)


@pytest.mark.parametrize("task_name", ["hang_mug", "insertion", "cup_saucer",
                                       "open_drawer", "water_plant"])
def test_each_instruction_reads_as_the_oracle_step(task_name):
    task = get_task(task_name)
    parsed = parse_instruction(task.instruction)
    assert isinstance(parsed, SingleActionTask)
    oracle = task.oracle_plan(seed=0)[0]
    for field in ("verb", "track_object", "target", "relation"):
        assert getattr(parsed.action, field) == getattr(oracle, field), field


def test_other_wordings_of_the_pour_and_the_hang():
    pour = parse_instruction("Pick up the blue watering can and pour water "
                             "over the plant.").action
    assert (pour.verb, pour.track_object, pour.target) == ("pour", "can_blue",
                                                           "plant")
    hang = parse_instruction("hang the red mug onto the blue rack").action
    assert (hang.verb, hang.target) == ("hang", "rack_blue")


def test_named_colours_leave_blocks_and_bins_alone():
    assert named_object_colours(["mug_red", "block_red", "bin_blue",
                                 "plant", "peg_yellow", "board_red",
                                 "widget_red"]) == {
        "mug_red": ("red",), "plant": ("green", "orange"),
        "peg_yellow": ("yellow",), "board_red": ("red",)}


@pytest.fixture(scope="module")
def scenes():
    return {"table": hang_scene(ON_TABLE), "hung": hang_scene(HUNG),
            "hung_1cm": hang_scene((HUNG[0] + 0.01, HUNG[1], HUNG[2])),
            "beside": hang_scene((HUNG[0] - 0.12, HUNG[1] - 0.05, 0.0))}


class TestPerception:
    def test_a_named_object_is_perceived_whole_where_it_stands(self, scenes):
        vlm = EmbeddedVlm()
        vlm.task_structure(HANG, scenes["table"])
        scene = vlm.perceive(scenes["table"])
        assert set(scene.names()) == {"mug_red", "rack_blue"}
        mug = scene.get("mug_red")
        assert mug.kind == OBJECT_KIND and mug.from_depth
        # Only the camera's side of the mug is measured: its centre is off
        # by up to about its radius (35 mm) toward the camera.
        assert np.linalg.norm(mug.xy - ON_TABLE[:2]) < 0.04
        assert mug.support == "table" and mug.relation == "on"
        assert np.linalg.norm(scene.get("rack_blue").xy - RACK_XY) < 0.04

    def test_without_the_instruction_a_red_mug_is_a_block(self, scenes):
        # Nothing named: the block catalogue reads the image as before.
        scene = EmbeddedVlm().perceive(scenes["table"])
        assert "mug_red" not in scene and "block_red" in scene

    def test_a_cup_on_the_saucer_rests_on_it(self):
        vlm = EmbeddedVlm()
        on = render([("saucer_yellow", (*SAUCER_XY, 0.0)),
                     ("cup_green", (*SAUCER_XY, 0.01))])
        beside = render([("saucer_yellow", (*SAUCER_XY, 0.0)),
                         ("cup_green", (0.45, -0.15, 0.0))])
        assert not vlm.task_complete(CUP, beside).complete
        scene = vlm.perceive(on)
        assert scene.get("cup_green").support == "saucer_yellow"
        assert vlm.task_complete(CUP, on).complete


class TestCompletion:
    def test_a_mug_hangs_only_off_the_table_at_the_rack(self, scenes):
        vlm = EmbeddedVlm()
        assert vlm.task_complete(HANG, scenes["hung"]).complete
        assert not vlm.task_complete(HANG, scenes["table"]).complete
        proposals = vlm.action_proposal(HANG, scenes["table"],
                                        num_proposals=2)
        first = proposals.proposals[0]
        assert (first.verb, first.track_object, first.target) == (
            "hang", "mug_red", "rack_blue")

    def test_a_mug_whose_foot_is_hidden_does_not_hang(self):
        # hang_mug seed 3 (2026-12-17): the mug stood on the table beyond
        # the rack's base, its lowest visible point 19 mm up and nothing
        # seen under it; the critic called it hung.
        rack = PerceivedObject("rack_blue", OBJECT_KIND, "blue",
                               np.array([0.617, 0.156, 0.022]), 0.0,
                               np.array([0.142, 0.138, 0.033]))
        action = Action(text="hang the red mug on the blue rack",
                        track_object="mug_red", verb="hang",
                        object="mug_red", target="rack_blue")

        def mug(bottom_z):
            size = np.array([0.097, 0.083, 0.078])
            return PerceivedObject(
                "mug_red", OBJECT_KIND, "red",
                np.array([0.516, 0.100, bottom_z + size[2] / 2]), 0.0, size)

        scene = SceneGraph({"rack_blue": rack}, camera=None,
                           image_size=(848, 480))
        assert not relation_shown(action, mug(0.019), scene)
        assert relation_shown(action, mug(0.10), scene)

    def test_a_drawer_is_open_at_8_cm_toward_the_camera(self):
        import types
        camera = types.SimpleNamespace(position_W=np.array([1.1, 0.0, 0.5]))
        size = np.array([0.012, 0.16, 0.07])

        def front(x):
            return PerceivedObject("drawer_right", OBJECT_KIND, "green",
                                   np.array([x, -0.0875, 0.05]), 0.0, size,
                                   from_depth=True)

        action = Action(text="open the right drawer",
                        track_object="drawer_right", verb="open",
                        object="drawer_right")
        vlm = EmbeddedVlm()
        closed = front(0.51)
        success, mode, reason = vlm._verify_slide(action, closed,
                                                  front(0.62), camera)
        assert success and "11.0 cm toward the camera" in reason
        success, mode, reason = vlm._verify_slide(action, closed,
                                                  front(0.58), camera)
        assert not success and mode == FailureMode.MISALIGNMENT, reason
        success, mode, _ = vlm._verify_slide(action, closed, front(0.512),
                                             camera)
        assert not success and mode == FailureMode.NO_CHANGE
        # A retry that pulls the rest of the way counts from the start of
        # the first attempt (7 cm, then 3.5 cm more).
        retry = EmbeddedVlm()
        assert not retry._verify_slide(action, closed, front(0.58),
                                       camera)[0]
        success, _, reason = retry._verify_slide(action, front(0.58),
                                                 front(0.615), camera)
        assert success and "10.5 cm" in reason and "3.5 cm in this step" \
            in reason, reason
        success, mode, _ = retry._verify_slide(action, front(0.615),
                                               front(0.616), camera)
        assert mode == FailureMode.NONE, "still open: no change is fine"
        # A first attempt whose motion failed part way (7.5 cm) is not
        # verified; the origin is where the front was before it, as the
        # observation its video started from showed it.
        failed_first = EmbeddedVlm()
        failed_first._note_slide_origin(action, SceneGraph(
            {"drawer_right": closed}, camera=None, image_size=(848, 480)))
        failed_first._note_slide_origin(action, SceneGraph(
            {"drawer_right": front(0.585)}, camera=None,
            image_size=(848, 480)))
        success, _, reason = failed_first._verify_slide(
            action, front(0.585), front(0.6), camera)
        assert success and "9.0 cm" in reason, reason
        # Other verbs, or a drawer not in view, keep no origin.
        other = EmbeddedVlm()
        other._note_slide_origin(dc_replace(action, verb="close"), SceneGraph(
            {"drawer_right": closed}, camera=None, image_size=(848, 480)))
        other._note_slide_origin(action, SceneGraph(
            {}, camera=None, image_size=(848, 480)))
        assert other._slide_origins == {}
        close = Action(text="close the right drawer",
                       track_object="drawer_right", verb="close",
                       object="drawer_right")
        assert vlm._verify_slide(close, front(0.62), closed, camera)[0]
        assert not vlm._verify_slide(close, closed, front(0.62), camera)[0]

    def test_a_pour_is_done_once_it_was_executed(self):
        scene = render([("plant", (0.62, 0.08, 0.0)),
                        ("can_blue", (0.42, -0.14, 0.0), 90.0)])
        vlm = EmbeddedVlm()
        assert not vlm.task_complete(WATER, scene).complete
        step = vlm.action_proposal(WATER, scene, num_proposals=1) \
            .proposals[0]
        assert (step.verb, step.target, step.relation) == ("pour", "plant",
                                                           "over")
        assert vlm.task_complete(WATER, scene, history=[step]).complete


def _verify(vlm, start, current, target):
    return vlm.transition_verification(
        parse_instruction(HANG).action, start, current, target.rgb)


class TestVerificationByImage:
    def test_compare_masks_measures_the_shift(self, scenes):
        vlm = EmbeddedVlm()
        vlm.task_structure(HANG, scenes["hung"])
        hung = vlm.perceive(scenes["hung"])
        moved = vlm.perceive(scenes["hung_1cm"].rgb, camera=hung.camera)
        same = vlm.perceive(scenes["hung"].rgb, camera=hung.camera)
        assert compare_masks(hung, same, "mug_red")[:2] == pytest.approx(
            (0.0, 1.0))
        metres, overlap, _ = compare_masks(hung, moved, "mug_red")
        assert 0.004 < metres < 0.02 and overlap > 0.5

    def test_hung_as_imagined_succeeds(self, scenes):
        verdict = _verify(EmbeddedVlm(), scenes["table"], scenes["hung"],
                          scenes["hung_1cm"])
        assert verdict.success, verdict.reason
        validate_reply("transition_verification", {
            "success": True, "reason": verdict.reason,
            "failure_mode": verdict.failure_mode.value})

    def test_fallen_unmoved_and_elsewhere_fail(self, scenes):
        vlm = EmbeddedVlm()
        fallen = _verify(vlm, scenes["table"], scenes["beside"],
                         scenes["hung"])
        assert not fallen.success
        assert fallen.failure_mode == FailureMode.SLIPPAGE, fallen.reason
        unmoved = _verify(vlm, scenes["table"], scenes["table"],
                          scenes["hung"])
        assert unmoved.failure_mode == FailureMode.NO_CHANGE
        # Hung is hung, wherever on the arm the video imagined it: the
        # relation is the verdict, not the pixels.
        assert _verify(vlm, scenes["table"], scenes["hung"],
                       scenes["beside"]).success

    def test_a_pour_is_judged_by_where_the_can_is_set_down(self):
        def can_at(x, y):
            return render([("plant", (0.62, 0.08, 0.0)),
                           ("can_blue", (x, y, 0.0), 90.0)])
        start, after = can_at(0.42, -0.14), can_at(0.45, -0.08)
        vlm = EmbeddedVlm()
        action = parse_instruction(WATER).action
        near = vlm.transition_verification(action, start, after,
                                           can_at(0.455, -0.08).rgb)
        assert near.success, near.reason
        # The video set it back where it stood, 6.7 cm from where it is.
        far = vlm.transition_verification(action, start, after, start.rgb)
        assert not far.success
        assert far.failure_mode in (FailureMode.MISALIGNMENT,
                                    FailureMode.OTHER), far.reason

    def test_recovery_grasps_again(self, scenes):
        vlm = EmbeddedVlm()
        action = parse_instruction(HANG).action
        verdict = Verdict(False, "it fell", FailureMode.SLIPPAGE)
        choice = vlm.recovery_policy(HANG, action, scenes["beside"],
                                     scenes["hung"].rgb, verdict)
        assert choice.mode == RecoveryMode.GRASP
        assert "mug" in choice.prompt.lower() and choice.contact_pixel is None


def test_planner_history_is_actions():
    from novaplan_drake.planner import StepRecord, executed_actions
    action = Action(text="hang the red mug on the blue rack",
                    track_object="mug_red", verb="hang", object="mug_red",
                    target="rack_blue", relation="on")
    records = [StepRecord(index=0, action=action, success=True)]
    assert executed_actions(records) == [action]


def drawer_observations(opening):
    """The OpenDrawer station closed, and with the right drawer out by
    `opening` (m)."""
    from pydrake.systems.analysis import Simulator

    from novaplan_drake.imagine import observation_from_station
    from novaplan_drake.sensors import camera_intrinsics
    from novaplan_drake.station import station_plant
    task = get_task("open_drawer")
    scenario = load_scenario(filename=task.scenario_file,
                             scenario_name=task.scenario_name)
    station, context, closed = station_observation(scenario)
    plant = station_plant(station)
    plant.GetJointByName("drawer_right_slide").set_translation(
        plant.GetMyMutableContextFromRoot(context), opening)
    # Long enough for the cameras' zero-order holds to take a new frame.
    Simulator(station, context).AdvanceTo(context.get_time() + 0.25)
    camera = next(iter(scenario.cameras))
    opened = observation_from_station(station, context, camera,
                                      camera_intrinsics(scenario.cameras[
                                          camera].camera))
    return task, closed, opened


def test_a_drawer_is_verified_open_by_how_far_its_front_came_out():
    task, closed, opened = drawer_observations(0.10)
    vlm = EmbeddedVlm()
    action = vlm.action_proposal(task.instruction, closed,
                                 num_proposals=1).proposals[0]
    # The target image is any frame (the video's hand may cover the front).
    verdict = vlm.transition_verification(action, closed, opened,
                                          closed.rgb)
    assert verdict.success, verdict.reason
    assert vlm.transition_verification(action, closed, closed, opened.rgb) \
        .failure_mode == FailureMode.NO_CHANGE
    _, _, ajar = drawer_observations(0.03)
    assert not vlm.transition_verification(action, closed, ajar,
                                           opened.rgb).success


def test_a_drawer_opened_by_a_failed_motion_counts_on_the_retry():
    """The first pull opened the drawer but its motion failed afterwards
    (not verified); the retry does not move it: open, from where it was
    before the first attempt, not "did not move"."""
    task, closed, opened = drawer_observations(0.10)
    vlm = EmbeddedVlm()
    action = vlm.action_proposal(task.instruction, closed,
                                 num_proposals=1).proposals[0]
    # The first attempt's video started from the closed drawer.
    vlm.video_prompt_extension(action, closed)
    verdict = vlm.transition_verification(action, opened, opened, closed.rgb)
    assert verdict.success, verdict.reason
    assert "10." in verdict.reason or "9." in verdict.reason, verdict.reason
    # With no earlier attempt seen, a drawer that stays shut is no change.
    fresh = EmbeddedVlm()
    fresh.action_proposal(task.instruction, closed, num_proposals=1)
    assert fresh.transition_verification(
        action, closed, closed, opened.rgb).failure_mode == \
        FailureMode.NO_CHANGE


def test_the_drawer_to_open_is_seen_and_done_once_opened():
    task = get_task("open_drawer")
    scenario = load_scenario(filename=task.scenario_file,
                             scenario_name=task.scenario_name)
    observation = station_observation(scenario)[2]
    vlm = EmbeddedVlm()
    assert not vlm.task_complete(task.instruction, observation).complete
    scene = vlm.perceive(observation)
    drawer = scene.get("drawer_right")
    assert drawer is not None and drawer.kind == OBJECT_KIND
    # Its green front, not a green block.
    assert "block_green" not in scene and "block_purple" not in scene
    step = vlm.action_proposal(task.instruction, observation,
                               num_proposals=1).proposals[0]
    assert (step.verb, step.track_object) == ("open", "drawer_right")
    assert vlm.task_complete(task.instruction, observation,
                             history=[step]).complete


# ----- a block put into the closed shape-sorter box -----------------------

INSERT = "Insert the yellow block into the purple box."
BOX_XY, BOX_YAW = (0.60, 0.07), -14.0
BLOCK_HALF = 0.0254


def box_scene(block_local_xyz, block_yaw_deg=0.0):
    """The box and the yellow block at (x, y, z) in the box's frame."""
    c, s = np.cos(np.radians(BOX_YAW)), np.sin(np.radians(BOX_YAW))
    x, y, z = block_local_xyz
    xyz = (BOX_XY[0] + c * x - s * y, BOX_XY[1] + s * x + c * y, z)
    return render([("box_purple", (*BOX_XY, 0.0), BOX_YAW),
                   ("block_yellow", xyz, BOX_YAW + block_yaw_deg)])


@pytest.fixture(scope="module")
def box_scenes():
    return {
        "start": render([("box_purple", (*BOX_XY, 0.0), BOX_YAW),
                         ("block_yellow", (0.42, -0.18, BLOCK_HALF), 20.0)]),
        "inside": box_scene((0.0, 0.0, 0.005 + BLOCK_HALF)),
        # Off the opening and turned: the lid hides it whole.
        "inside_hidden": box_scene((0.03, -0.02, 0.005 + BLOCK_HALF), 20.0),
        "on_lid": box_scene((0.005, 0.0, 0.09 + BLOCK_HALF), 5.0),
        # On the table behind the box (the camera looks from +x): a sliver
        # of its top shows over the box, as a block inside it shows
        # through the opening.
        "behind": box_scene((-0.105, 0.0, BLOCK_HALF)),
    }


def _verify_insert(vlm, scenes, current):
    vlm.task_structure(INSERT, scenes["start"])
    return vlm.transition_verification(
        parse_instruction(INSERT).action, scenes["start"], scenes[current],
        scenes["inside"].rgb)


class TestIntoTheClosedBox:
    def test_a_block_seen_through_the_opening_is_in_the_box(self, box_scenes):
        vlm = EmbeddedVlm()
        vlm.task_structure(INSERT, box_scenes["start"])
        scene = vlm.perceive(box_scenes["inside"])
        block = scene.get("block_yellow")
        # Only a sliver of its top face shows; the silhouette fit alone put
        # it 4 cm off, on the table.
        assert block.visible_fraction < 0.2
        assert (block.support, block.relation) == ("box_purple", "in")
        assert "box_purple" in block.occluded_by
        assert np.linalg.norm(block.xy - BOX_XY) < 0.03
        assert vlm.task_complete(INSERT, box_scenes["inside"],
                                 history=[]).complete
        for name in ("on_lid", "behind"):
            other = vlm.perceive(box_scenes[name]).get("block_yellow")
            assert other.support != "box_purple", name

    def test_in_the_box_seen_or_hidden_succeeds(self, box_scenes):
        seen = _verify_insert(EmbeddedVlm(), box_scenes, "inside")
        assert seen.success and "through the opening" in seen.reason
        hidden = _verify_insert(EmbeddedVlm(), box_scenes, "inside_hidden")
        assert hidden.success and "no longer in view" in hidden.reason

    def test_on_the_lid_or_behind_the_box_fails(self, box_scenes):
        on_lid = _verify_insert(EmbeddedVlm(), box_scenes, "on_lid")
        assert not on_lid.success
        assert "top, not in it" in on_lid.reason, on_lid.reason
        behind = _verify_insert(EmbeddedVlm(), box_scenes, "behind")
        assert not behind.success
        assert behind.failure_mode == FailureMode.OTHER
        assert "not in the purple box" in behind.reason, behind.reason

    def test_the_recovery_grasps_again(self, box_scenes):
        vlm = EmbeddedVlm()
        verdict = _verify_insert(vlm, box_scenes, "on_lid")
        choice = vlm.recovery_policy(
            INSERT, parse_instruction(INSERT).action, box_scenes["on_lid"],
            box_scenes["inside"].rgb, verdict)
        assert choice.mode == RecoveryMode.GRASP
        assert "opening" in choice.reason


# ----- a peg inserted into the assembly's board ---------------------------

def _peg_poses():
    from novaplan_drake.tasks.assembly import (
        BOARD_X_W,
        HOLE_IN_BOARD,
        JAMMED_X_HP,
    )
    X_WH = BOARD_X_W @ RigidTransform(HOLE_IN_BOARD["peg_yellow"])
    board_top, radius = 0.035, 0.0198
    return {
        "inserted": X_WH,
        "half": X_WH @ RigidTransform([0.0, 0.0, 0.015]),
        "on_board": RigidTransform([0.60, 0.04, board_top]),
        "lying": RigidTransform(RollPitchYaw(0.0, np.pi / 2, 0.0),
                                [0.57, 0.08, board_top + radius]),
        "jammed": X_WH @ RigidTransform(RotationMatrix.MakeZRotation(0.7))
        @ JAMMED_X_HP,
        # Taken out: on the table beside the board's +y end (its edge at
        # y 0.12), and a little off where a video would put it.
        "left_of_board": RigidTransform([0.62, 0.175, 0.0]),
        "right_of_board": RigidTransform([0.60, -0.19, 0.0]),
    }


@pytest.fixture(scope="module")
def peg_scenes():
    task = get_task("assembly")
    scenes = {"start": render_task(task, {})}
    for name, X_WP in _peg_poses().items():
        scenes[name] = render_task(task, {"peg_yellow": X_WP})
    return task, scenes


def _verify_peg(vlm, task, scenes, current, start="start"):
    vlm.task_structure(task.instruction, scenes[start])
    return vlm.transition_verification(task.oracle_plan(0)[0], scenes[start],
                                       scenes[current],
                                       scenes["inserted"].rgb)


@pytest.mark.parametrize("turn_deg", [-3.0, -0.4, 0.0, 0.4, 3.0, 45.0])
def test_a_footprints_yaw_is_that_of_its_length(turn_deg):
    # The board: 24 cm along y, 12 cm along x, turned a little either way
    # of the axes (where OpenCV's rectangle swaps its sides).
    from novaplan_drake.backends.vlm.scene_graph import _footprint
    grid = np.stack(np.meshgrid(np.linspace(-0.06, 0.06, 25),
                                np.linspace(-0.12, 0.12, 49)),
                    axis=-1).reshape(-1, 2)
    yaw = np.radians(turn_deg)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    centre, (length, width), found = _footprint(grid @ R.T + [0.6, 0.0])
    assert centre == pytest.approx([0.6, 0.0], abs=1e-3)
    assert (length, width) == pytest.approx((0.24, 0.12), abs=2e-3)
    # The length lies along the turned y axis (either way round).
    along = np.array([np.cos(found), np.sin(found)])
    assert abs(along @ (R @ [0.0, 1.0])) > np.cos(np.radians(0.5))


class TestIntoTheBoard:
    def test_the_board_and_the_pegs_are_seen_under_their_names(
            self, peg_scenes):
        task, scenes = peg_scenes
        vlm = EmbeddedVlm()
        vlm.task_structure(task.instruction, scenes["start"])
        scene = vlm.perceive(scenes["start"])
        # Not a red bin and three blocks, as before pegs were named.
        assert set(scene.names()) == {"board_red", "peg_yellow", "peg_blue",
                                      "peg_green"}
        for peg in task.order:
            obj = scene.get(peg)
            assert obj.kind == OBJECT_KIND and obj.support == "table"
            # Upright: taller (70 mm) than its footprint is long.
            assert obj.size[2] > np.max(obj.size[:2])
        assert scene.get("board_red").kind == OBJECT_KIND
        # The rollout judge finds the peg too (it rejected every assembly
        # video, "not in view", before): a still video just does not move it.
        from novaplan_drake.backends.vlm.rollout_analysis import judge_rollout
        frames = np.stack([scenes["start"].rgb] * 3)
        verdict = judge_rollout(frames, scene, task.oracle_plan(0)[0])
        assert "does not move" in verdict.reason, verdict.reason

    def test_a_peg_in_its_hole_is_inserted(self, peg_scenes):
        task, scenes = peg_scenes
        verdict = _verify_peg(EmbeddedVlm(), task, scenes, "inserted")
        assert verdict.success, verdict.reason
        assert "in the red board" in verdict.reason

    def test_half_in_jammed_on_top_or_lying_is_not(self, peg_scenes):
        # All four overlap the imagined peg in the board; all but the one on
        # the board's top passed the silhouette comparison before.
        task, scenes = peg_scenes
        expected = {"half": (FailureMode.MISALIGNMENT, "part way"),
                    "jammed": (FailureMode.MISALIGNMENT, "part way"),
                    "on_board": (FailureMode.MISALIGNMENT, "not in a hole"),
                    "lying": (FailureMode.SLIPPAGE, "lies on its side")}
        for name, (mode, words) in expected.items():
            verdict = _verify_peg(EmbeddedVlm(), task, scenes, name)
            assert not verdict.success, name
            assert verdict.failure_mode == mode, (name, verdict.reason)
            assert words in verdict.reason, (name, verdict.reason)

    def test_a_peg_that_never_stood_is_judged_by_its_set(self, peg_scenes):
        # The recovery variant: the yellow peg starts jammed, so only the
        # other pegs, standing on the table, tell how long a peg is.
        task, scenes = peg_scenes
        vlm = EmbeddedVlm()
        done = _verify_peg(vlm, task, scenes, "inserted", start="jammed")
        assert done.success, done.reason
        stuck = _verify_peg(EmbeddedVlm(), task, scenes, "jammed",
                            start="jammed")
        assert not stuck.success
        assert stuck.failure_mode == FailureMode.NO_CHANGE, stuck.reason

    def test_a_part_over_the_board_is_taken_out_first(self, peg_scenes):
        # The recovery variant: the jammed peg hides its own hole, which the
        # insertion's fit must see (so does one standing or lying on the
        # board); it comes out to the table first, once,
        # as the only proposal (an insertion's candidates would compete).
        task, scenes = peg_scenes
        vlm = EmbeddedVlm()
        for start in ("jammed", "on_board", "lying"):
            structure = vlm.task_structure(task.instruction, scenes[start])
            assert structure.horizon == 4
            proposals = vlm.action_proposal(task.instruction, scenes[start],
                                            num_proposals=3).proposals
            assert {(a.verb, a.track_object, a.target) for a in proposals} \
                == {("pick_place", "peg_yellow", "board_red")}, start
            # Beside the board's end nearest the peg (+y): the shortest
            # carry, over no other hole.
            assert {a.relation for a in proposals} == {"left_of"}
            assert "on the table to the left of the red board" in \
                proposals[0].text
            again = vlm.action_proposal(task.instruction, scenes[start],
                                        num_proposals=1,
                                        history=proposals[:1]).proposals
            assert again[0].verb == "insert", start
        # Standing on the table, it is inserted at once.
        first = vlm.action_proposal(task.instruction, scenes["start"],
                                    num_proposals=1).proposals[0]
        assert (first.verb, first.track_object) == ("insert", "peg_yellow")
        assert vlm.task_structure(task.instruction,
                                  scenes["start"]).horizon == 3

    def test_a_take_out_is_judged_by_where_it_rests(self, peg_scenes):
        # On the table on the named side of the board is a success wherever
        # exactly; still over the board, or on the other side, is not.
        task, scenes = peg_scenes
        take_out = Action(text="Place the yellow peg on the table to the "
                               "left of the red board.",
                          track_object="peg_yellow", object="peg_yellow",
                          target="board_red", relation="left_of")
        expected = {"left_of_board": True, "jammed": False,
                    "right_of_board": False, "on_board": False}
        for name, success in expected.items():
            vlm = EmbeddedVlm()
            vlm.task_structure(task.instruction, scenes["jammed"])
            verdict = vlm.transition_verification(
                take_out, scenes["jammed"], scenes[name],
                scenes["left_of_board"].rgb)
            assert verdict.success == success, (name, verdict.reason)
            if success:
                assert "on the table left of the red board" in \
                    verdict.reason
            else:
                assert verdict.failure_mode == FailureMode.OTHER, name

    def test_the_recovery_takes_it_out_once_then_grasps_again(
            self, peg_scenes):
        # Left over the board (lying on it, standing on it, half in), the
        # peg hides its hole: the re-plan takes it out to the table first;
        # once it was taken out, a new grasp inserts it from where it is.
        task, scenes = peg_scenes
        insert = task.oracle_plan(0)[0]
        take_out = Action(text="Place the yellow peg on the table to the "
                               "left of the red board.",
                          track_object="peg_yellow", object="peg_yellow",
                          target="board_red", relation="left_of")
        for name in ("lying", "on_board", "half"):
            vlm = EmbeddedVlm()
            verdict = _verify_peg(vlm, task, scenes, name)
            choice = vlm.recovery_policy(task.instruction, insert,
                                         scenes[name],
                                         scenes["inserted"].rgb, verdict)
            assert choice.mode == RecoveryMode.REPLAN, (name, choice.reason)
            assert "taken out to the table first" in choice.reason
            choice = vlm.recovery_policy(task.instruction, insert,
                                         scenes[name],
                                         scenes["inserted"].rgb, verdict,
                                         history=[take_out])
            assert choice.mode == RecoveryMode.GRASP, (name, choice.reason)
            assert "upright" in choice.reason
