"""Tests of the embedded VLM on rendered scenes with known answers.

Scenes are the PickPlace station with blocks and bins placed by
default_free_body_pose, rendered by the station's camera
(`imagine.station_observation`). The reasoner sees only the Observation
and the pixels of video frames; the ground truth of each scene is the
poses written here. Rollouts come from the twin video model at a small
size; its `metadata["artifacts"]` is read only here, to know which
rollout is which.
"""

import ast
import dataclasses as dc
import math
import re
from pathlib import Path

import numpy as np
import pytest
from station_scenes import render, render_task, scenario_with

from novaplan_drake.backends.embedded.twin_video import (
    PlantSnapshotSource,
    TwinVideoConfig,
    TwinVideoGenerator,
)
from novaplan_drake.backends.vlm import (
    EmbeddedVlm,
    EmbeddedVlmConfig,
    RolloutCandidate,
    VisionLanguageModel,
    VlmCallError,
    reply_schema,
    validate_reply,
)
from novaplan_drake.backends.vlm.scene_graph import CameraModel
from novaplan_drake.imagine import station_observation
from novaplan_drake.station import station_plant
from novaplan_drake.types import (
    Action,
    FailureMode,
    RecoveryMode,
    Verdict,
)

S = 0.0508  # the blocks' edge (m)
STACK = "Stack the red, green, blue and yellow blocks in that order from " \
        "the bottom"


def on_table(name, x, y, yaw_deg=0.0):
    return (name, (x, y, S / 2), yaw_deg)


def on_top(name, x, y, layer=1):
    return (name, (x, y, S / 2 + layer * S))


# --------------------------------------------------------------------------
# Scene graph.

GRAPH_SCENE = [
    on_table("block_red", 0.42, -0.12), on_top("block_green", 0.42, -0.12),
    on_table("block_orange", 0.33, -0.02, 20.0),
    ("bin_blue", (0.50, 0.10, 0.0)),
    ("block_blue", (0.50, 0.10, 0.005 + S / 2)),
    ("bin_red", (0.32, 0.24, 0.0)),
    ("block_yellow", (0.32, 0.24, 0.005 + S / 2)),
    on_table("block_purple", 0.37, 0.09),
]
GRAPH_TRUTH = {
    "block_red": ((0.42, -0.12), "table", "on"),
    "block_green": ((0.42, -0.12), "block_red", "on"),
    "block_orange": ((0.33, -0.02), "table", "on"),
    "block_blue": ((0.50, 0.10), "bin_blue", "in"),
    "block_yellow": ((0.32, 0.24), "bin_red", "in"),
    "block_purple": ((0.37, 0.09), "table", "on"),
}


@pytest.fixture(scope="module")
def graph_observation():
    return render(GRAPH_SCENE)


class TestSceneGraph:
    def test_finds_every_block_and_its_support(self, graph_observation):
        """Every visible block is found, placed within 1 cm, with its
        support relation (on the table, on a block, in a bin)."""
        scene = EmbeddedVlm().perceive(graph_observation)
        assert scene.names("block") == sorted(GRAPH_TRUTH)
        assert scene.names("bin") == ["bin_blue", "bin_red"]
        for name, (xy, support, relation) in GRAPH_TRUTH.items():
            obj = scene.get(name)
            assert np.linalg.norm(obj.xy - xy) < 0.01, (name, obj.xy)
            assert (obj.support, obj.relation) == (support, relation), name
        assert abs(math.degrees(scene.get("block_orange").yaw) - 20) < 8

    def test_reports_occlusion(self, graph_observation):
        """Hidden parts are attributed to what is in front of them."""
        scene = EmbeddedVlm().perceive(graph_observation)
        purple = scene.get("block_purple")  # behind the blue bin
        assert purple.occluded_by[0] == "bin_blue"
        assert purple.visible_fraction < 0.8
        assert scene.get("block_red").occluded_by == ("block_green",)
        assert scene.get("block_green").visible_fraction > 0.95

    def test_rgb_alone_gives_the_same_relations(self, graph_observation):
        """Without depth (the camera model and support planes only) the
        relations are the same, except a block hidden in its own colour's
        bin."""
        camera = CameraModel.from_observation(graph_observation)
        scene = EmbeddedVlm().perceive(graph_observation.rgb, camera=camera)
        for name, (xy, support, relation) in GRAPH_TRUTH.items():
            if name == "block_blue":  # blue in the blue bin: one blob
                continue
            obj = scene.get(name)
            assert np.linalg.norm(obj.xy - xy) < 0.01, (name, obj.xy)
            assert (obj.support, obj.relation) == (support, relation), name


# --------------------------------------------------------------------------
# Task structure and proposals.

PARTIAL_STACK = [
    on_table("block_red", 0.42, -0.12), on_top("block_green", 0.42, -0.12),
    on_table("block_blue", 0.36, 0.10), on_top("block_yellow", 0.36, 0.10),
]


@pytest.fixture(scope="module")
def partial_stack():
    return render(PARTIAL_STACK)


class TestProposals:
    def test_proposes_the_next_layer_in_order(self, partial_stack):
        """Red and green are built: the next layer goes on green, and the
        completed blocks are never moved."""
        vlm = EmbeddedVlm()
        goal = ("Stack the blocks: red at the bottom, then green, then "
                "yellow, then blue.")
        reply = vlm.action_proposal(goal, partial_stack, num_proposals=3)
        assert len(reply.proposals) == 3
        assert len({a.text for a in reply.proposals}) == 3
        for action in reply.proposals:
            assert (action.track_object, action.verb, action.target,
                    action.relation) == ("block_yellow", "pick_place",
                                         "block_green", "on")
        assert not {"block_red", "block_green"} & set(reply.valid_objects)
        structure = vlm.task_structure(goal, partial_stack)
        assert structure.planning_mode.value == "strategic"
        assert structure.is_coupled and structure.horizon == 2
        assert structure.completed_subtasks == (
            "red block on the table as the base",
            "green block on the red block")

    def test_clears_an_obstruction_first(self, partial_stack):
        """Blue is next but yellow rests on it: yellow is moved off to free
        table first, and nothing goes on the tower out of order."""
        vlm = EmbeddedVlm()
        reply = vlm.action_proposal(STACK, partial_stack, num_proposals=2)
        first = reply.proposals[0]
        assert first.track_object == "block_yellow"
        assert first.relation in ("left_of", "right_of", "in_front_of",
                                  "behind")
        assert first.target == "block_blue"  # beside the base of its stack
        assert all(a.target != "block_green" for a in reply.proposals)
        assert "block_blue on" not in reply.dependency_analysis

    def test_finished_task_proposes_finish(self, partial_stack):
        """A complete task gives only FINISH proposals and task_complete."""
        vlm = EmbeddedVlm()
        goal = "Stack the red and green blocks in that order from the bottom"
        reply = vlm.action_proposal(goal, partial_stack, num_proposals=2)
        assert reply.task_complete
        assert vlm.task_complete(goal, partial_stack).complete
        assert not vlm.task_complete(STACK, partial_stack).complete
        assert vlm.task_structure(goal, partial_stack).horizon == 0

    def test_replies_pass_the_contract_schemas(self, partial_stack):
        """Each reply is the contract's JSON, valid against its schema."""
        vlm = EmbeddedVlm()
        vlm.action_proposal(STACK, partial_stack, num_proposals=2)
        vlm.task_structure(STACK, partial_stack)
        prompt = vlm.video_prompt_extension(
            Action("Put the blue block on the green block.", "block_blue",
                   object="block_blue", target="block_green",
                   relation="on"), partial_stack)
        assert "robot" not in prompt.lower()
        assert "blue block" in prompt
        validate_reply("action_proposal", vlm.last_reply("action_proposal"),
                       num_proposals=2)
        validate_reply("task_structure", vlm.last_reply("task_structure"))
        assert "proposals" in reply_schema("action_proposal",
                                           num_proposals=2)["properties"]

    def test_unparsable_instruction_is_a_failed_call(self, partial_stack):
        """An instruction outside the grammar fails, naming the forms."""
        with pytest.raises(VlmCallError, match="Accepted forms"):
            EmbeddedVlm().task_structure("juggle the blocks", partial_stack)

    def test_bare_frames_need_a_camera(self, partial_stack):
        """A bare RGB array before any Observation is a clear failure."""
        with pytest.raises(VlmCallError, match="no camera"):
            EmbeddedVlm().task_complete(STACK, partial_stack.rgb)
        vlm = EmbeddedVlm()
        vlm.task_complete(STACK, partial_stack)  # learns the camera
        assert not vlm.task_complete(STACK, partial_stack.rgb).complete


# --------------------------------------------------------------------------
# Rollout ranking.

ROLLOUT_SCENE = [on_table("block_blue", 0.60, 0.15),
                 on_table("block_yellow", 0.35, 0.20),
                 on_table("block_red", 0.45, -0.10)]
PLACE_BLUE = Action("Put the blue block on the yellow block.", "block_blue",
                    object="block_blue", target="block_yellow",
                    relation="on")


def twin_rollouts(objects, action, runs, **config):
    """(observation, {name: video}) of `action` in `scenario_with(objects)`:
    one twin rollout per (name, seed, artifact probabilities) of `runs`,
    each with exactly the artifacts it was given (checked test-side)."""
    scenario = scenario_with(objects)
    station, context, observation = station_observation(scenario)
    source = PlantSnapshotSource(station_plant(station))
    source.attach(context)
    videos = {}
    for name, seed, probabilities in runs:
        generator = TwinVideoGenerator(scenario.directives, source,
                                       TwinVideoConfig(
                                           width=320, height=180,
                                           severity="custom",
                                           artifact_probabilities=(
                                               probabilities),
                                           render_hidden=False, **config))
        (video,) = generator.generate(observation, action, seed=seed)
        assert video.metadata["artifacts"] == list(probabilities)
        videos[name] = video
    return observation, videos


@pytest.fixture(scope="module")
def rollouts():
    return twin_rollouts(ROLLOUT_SCENE, PLACE_BLUE, [
        (artifact, 0, {} if artifact == "clean" else {artifact: 1.0})
        for artifact in ("clean", "wrong_object", "telekinesis")],
        num_frames=9)


class TestRolloutRanking:
    def test_clean_rollout_outranks_artifacts(self, rollouts):
        """A clean rollout ranks above one that moves the wrong object and
        one that moves the block without contact (telekinesis)."""
        observation, videos = rollouts
        names = ["wrong_object", "clean", "telekinesis"]
        candidates = [RolloutCandidate(i, videos[n])
                      for i, n in enumerate(names)]
        scores = EmbeddedVlm().rollout_ranking(
            "put the blue block on the yellow block", PLACE_BLUE,
            observation, candidates)
        by_name = dict(zip(names, scores))
        assert by_name["clean"].success
        assert by_name["clean"].score >= 0.3
        for bad in ("wrong_object", "telekinesis"):
            assert not by_name[bad].success
            assert by_name[bad].score < by_name["clean"].score
        assert by_name["wrong_object"].correct_object_moved == 0.0
        assert by_name["telekinesis"].physically_plausible == 0.0
        assert by_name["telekinesis"].correct_object_moved == 1.0
        assert "telekinesis" in by_name["telekinesis"].reason

    def test_ranking_reads_pixels_only(self, rollouts):
        """Stripping the videos' hidden channels and metadata changes
        nothing: the ranking reads the frames."""
        observation, videos = rollouts
        plain = [RolloutCandidate(i, dc.replace(v, hidden={}, metadata={}))
                 for i, v in enumerate(videos.values())]
        full = [RolloutCandidate(i, v) for i, v in enumerate(videos.values())]
        vlm = EmbeddedVlm()
        assert vlm.rollout_ranking("g", PLACE_BLUE, observation, plain) == \
            vlm.rollout_ranking("g", PLACE_BLUE, observation, full)


    def test_a_hang_is_judged_against_the_other_rollouts(self, hangs):
        """A hang's sub-goal fixes no place the scene graph can compute;
        the rollout whose goal moved (the placement error: the handle
        beside the rack's arm) is the odd one out among the candidates and
        ranks last, not a success; the three that agree do."""
        observation, videos = hangs
        names = ["clean_0", "misplaced", "clean_1", "clean_2"]
        candidates = [RolloutCandidate(i, videos[n])
                      for i, n in enumerate(names)]
        scores = EmbeddedVlm().rollout_ranking(HANG, HANG_MUG, observation,
                                               candidates)
        by_name = dict(zip(names, scores))
        assert not by_name["misplaced"].success, by_name["misplaced"].reason
        assert "from the other rollouts'" in by_name["misplaced"].reason
        for name in ("clean_0", "clean_1", "clean_2"):
            assert by_name[name].success, by_name[name].reason
            assert by_name[name].score > by_name["misplaced"].score
            assert (by_name[name].final_frame_matches_subgoal
                    > by_name["misplaced"].final_frame_matches_subgoal)

    def test_two_hangs_are_no_consensus(self, hangs):
        """With two candidates neither is the odd one out: both are judged
        as before, 0.5 for a place the sub-goal does not fix."""
        observation, videos = hangs
        candidates = [RolloutCandidate(0, videos["clean_0"]),
                      RolloutCandidate(1, videos["misplaced"])]
        scores = EmbeddedVlm().rollout_ranking(HANG, HANG_MUG, observation,
                                               candidates)
        assert [s.final_frame_matches_subgoal for s in scores] == [0.5, 0.5]
        assert all("fixes no place" in s.reason for s in scores)


HANG = "Hang the red mug on the blue rack."
HANG_MUG = Action("Hang the red mug on the blue rack.", "mug_red",
                  verb="hang", object="mug_red", target="rack_blue",
                  relation="on")


@pytest.fixture(scope="module")
def hangs():
    """Rollouts of HANG_MUG: three clean (seeds 0-2) and one whose goal
    moved 25-30 mm (the placement_error artifact)."""
    return twin_rollouts(
        [("rack_blue", (0.62, 0.12, 0.0), 90.0),
         ("mug_red", (0.45, -0.15, 0.0), 0.0)], HANG_MUG,
        [("clean_0", 0, {}), ("clean_1", 1, {}), ("clean_2", 2, {}),
         ("misplaced", 3, {"placement_error": 1.0})],
        num_frames=12, placement_error_range_m=[0.025, 0.03])


# --------------------------------------------------------------------------
# Verification and recovery.

BLUE = on_table("block_blue", 0.45, 0.05)
GREEN = on_table("block_green", 0.50, -0.15)
PLACE_RED = Action("Put the red block on the blue block.", "block_red",
                   object="block_red", target="block_blue", relation="on")


def red_on_blue(dx=0.0, dy=0.0):
    return ("block_red", (0.45 + dx, 0.05 + dy, 1.5 * S))


@pytest.fixture(scope="module")
def placements():
    """Start, target and post-execution observations of PLACE_RED."""
    return {
        "start": render([BLUE, GREEN, on_table("block_red", 0.38, -0.12)]),
        "target": render([BLUE, GREEN, red_on_blue()]),
        "off_2cm": render([BLUE, GREEN, red_on_blue(0.02, 0.0)]),
        "off_4mm": render([BLUE, GREEN, red_on_blue(0.0, -0.004)]),
        "dropped": render([BLUE, GREEN, on_table("block_red", 0.45, 0.12)]),
    }


def verify(vlm, placements, current):
    # The target is a bare frame, as a video's last frame is.
    return vlm.transition_verification(PLACE_RED, placements["start"],
                                       placements[current],
                                       placements["target"].rgb)


class TestVerification:
    def test_two_centimetres_off_fails_as_misalignment(self, placements):
        """A block placed 2 cm off its target pose fails (misalignment)."""
        verdict = verify(EmbeddedVlm(), placements, "off_2cm")
        assert not verdict.success
        assert verdict.failure_mode == FailureMode.MISALIGNMENT
        assert "20 mm" in verdict.reason or "19 mm" in verdict.reason or \
            "21 mm" in verdict.reason

    def test_within_five_millimetres_succeeds(self, placements):
        """A block placed within 5 mm of its target pose succeeds."""
        verdict = verify(EmbeddedVlm(), placements, "off_4mm")
        assert verdict.success, verdict.reason
        assert verdict.failure_mode == FailureMode.NONE

    def test_no_change_and_dropped(self, placements):
        """Nothing moved -> no_change; fallen to the table -> slippage."""
        vlm = EmbeddedVlm()
        assert verify(vlm, placements, "start").failure_mode == \
            FailureMode.NO_CHANGE
        assert verify(vlm, placements, "dropped").failure_mode == \
            FailureMode.SLIPPAGE


class TestRecovery:
    def test_small_misalignment_gets_a_one_finger_poke(self, placements):
        """2 cm off at the right height -> non-prehensile, one finger, the
        contact pixel on the block's side opposite the correction."""
        vlm = EmbeddedVlm()
        current = placements["off_2cm"]
        verdict = verify(vlm, placements, "off_2cm")
        choice = vlm.recovery_policy("stack red on blue", PLACE_RED,
                                     current, placements["target"].rgb,
                                     verdict)
        assert choice.mode == RecoveryMode.NON_PREHENSILE
        assert choice.contact_finger == "index"
        assert "thumb" not in choice.prompt
        red = vlm.perceive(current).get("block_red")
        camera = CameraModel.from_observation(current)
        centre_px = camera.project([red.position_W])[0]
        # The correction is -x (2 cm back onto the blue block).
        correction_px = camera.project([red.position_W
                                        + [-0.02, 0.0, 0.0]])[0] - centre_px
        offset = np.asarray(choice.contact_pixel, float) - centre_px
        assert float(offset @ correction_px) < 0  # the far side of the push
        mask = vlm.perceive(current).masks["block_red"]
        u, v = choice.contact_pixel
        assert mask[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3].any()

    def test_the_top_of_a_tall_stack_is_grasped_not_poked(self):
        """16 mm off on a stack of two: a push tips the column (stacking
        seed 0), so the policy grasps the block again; on one block a
        poke still serves (test above)."""
        stack = [on_table("block_red", 0.50, 0.0),
                 on_top("block_green", 0.50, 0.0, 1)]
        place = Action("Put the blue block on the green block.",
                       "block_blue", object="block_blue",
                       target="block_green", relation="on")
        start = render(stack + [on_table("block_blue", 0.40, -0.15)])
        target = render(stack + [on_top("block_blue", 0.50, 0.0, 2)])
        off = render(stack + [on_top("block_blue", 0.484, 0.0, 2)])
        vlm = EmbeddedVlm()
        verdict = vlm.transition_verification(place, start, off, target.rgb)
        assert verdict.failure_mode == FailureMode.MISALIGNMENT, verdict
        choice = vlm.recovery_policy(STACK, place, off, target.rgb, verdict)
        assert choice.mode == RecoveryMode.GRASP, choice
        assert "tops a stack of 2 blocks" in choice.reason, choice.reason

    def test_other_failures_get_other_recoveries(self, placements):
        """Dropped -> grasp recovery; no change -> retry."""
        vlm = EmbeddedVlm()
        target = placements["target"].rgb
        dropped = verify(vlm, placements, "dropped")
        assert vlm.recovery_policy("g", PLACE_RED, placements["dropped"],
                                   target, dropped).mode == \
            RecoveryMode.GRASP
        unchanged = Verdict(False, "nothing moved", FailureMode.NO_CHANGE)
        assert vlm.recovery_policy("g", PLACE_RED, placements["start"],
                                   target, unchanged).mode == \
            RecoveryMode.RETRY


# --------------------------------------------------------------------------
# Determinism, emulated errors, the protocol and the honesty boundary.

class TestModel:
    def test_is_a_vision_language_model(self):
        """EmbeddedVlm satisfies the protocol."""
        assert isinstance(EmbeddedVlm(), VisionLanguageModel)

    def test_deterministic_and_seeded_errors(self, placements):
        """The same inputs give the same reply; error_rate 1 flips the
        verdict (still on-schema); call_failure_rate 1 fails the call."""
        assert verify(EmbeddedVlm(), placements, "off_4mm") == \
            verify(EmbeddedVlm(), placements, "off_4mm")
        wrong = EmbeddedVlm(EmbeddedVlmConfig(error_rate=1.0))
        verdict = verify(wrong, placements, "off_4mm")
        assert not verdict.success
        validate_reply("transition_verification",
                       wrong.last_reply("transition_verification"))
        with pytest.raises(VlmCallError, match="emulated"):
            verify(EmbeddedVlm(EmbeddedVlmConfig(call_failure_rate=1.0)),
                   placements, "off_4mm")
        with pytest.raises(ValueError, match="error_rate"):
            EmbeddedVlm(EmbeddedVlmConfig(error_rate=2.0))

    def test_reads_no_simulator_state(self):
        """The reasoner's modules import no plant, station, twin or hidden
        channel (DESIGN.md section 5)."""
        folder = Path(__file__).resolve().parents[1] / "novaplan_drake" / \
            "backends" / "vlm"
        forbidden = ("pydrake.multibody", "pydrake.systems",
                     "novaplan_drake.station", "novaplan_drake.backends."
                     "embedded.twin_video", "novaplan_drake.backends."
                     "embedded.hidden")
        for name in ("embedded", "scene_graph", "instructions",
                     "task_state", "rollout_analysis"):
            tree = ast.parse((folder / f"{name}.py").read_text())
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom):
                    modules = [node.module or ""]
                elif isinstance(node, ast.Import):
                    modules = [a.name for a in node.names]
                else:
                    continue
                for module in modules:
                    assert not module.startswith(forbidden), (name, module)
            text = (folder / f"{name}.py").read_text()
            for attribute in (".hidden", ".metadata"):  # GeneratedVideo's
                assert not re.search(re.escape(attribute) + r"\b", text), \
                    (name, attribute)


def test_a_block_anywhere_in_its_bin_is_in_it():
    """Sorting's sub-goal: in the bin is in it, 3 cm off the centre the
    video aimed at or not; beside the bin is not."""
    bin_red = ("bin_red", (0.55, 0.10, 0.0))
    floor = 0.005 + S / 2
    start = render([bin_red, on_table("block_red", 0.40, -0.12)])
    target = render([bin_red, ("block_red", (0.55, 0.10, floor))])
    off_centre = render([bin_red, ("block_red", (0.58, 0.10, floor))])
    beside = render([bin_red, on_table("block_red", 0.55, -0.05)])
    action = Action("Put the red block into the red bin.", "block_red",
                    object="block_red", target="bin_red", relation="in")
    vlm = EmbeddedVlm()
    inside = vlm.transition_verification(action, start, off_centre,
                                         target.rgb)
    assert inside.success, inside.reason
    assert "in the red bin" in inside.reason
    outside = vlm.transition_verification(action, start, beside, target.rgb)
    assert not outside.success
    # Beside it, only a new grasp puts it in (a push along the table does
    # not take it over the walls).
    choice = vlm.recovery_policy("Put the red block into the red bin.",
                                 action, beside, target.rgb, outside)
    assert choice.mode == RecoveryMode.GRASP, choice
    assert "over its walls" in choice.reason, choice.reason


def test_the_bin_a_block_lands_in_may_slide_another_may_not():
    """Sorting seeds 5 and 7: the blue block landed in the blue bin and the
    bin slid 2.5 cm; the step was failed for "the blue bin moved". The bin
    the block is in may move with it; another bin moved is still a
    disturbance."""
    floor = 0.005 + S / 2
    bin_blue = ("bin_blue", (0.55, -0.12, 0.0))
    start = render([("bin_red", (0.55, 0.10, 0.0)), bin_blue,
                    on_table("block_red", 0.40, -0.02)])
    target = render([("bin_red", (0.55, 0.10, 0.0)), bin_blue,
                     ("block_red", (0.55, 0.10, floor))])
    bin_slid = render([("bin_red", (0.575, 0.10, 0.0)), bin_blue,
                       ("block_red", (0.575, 0.10, floor))])
    other_slid = render([("bin_red", (0.55, 0.10, 0.0)),
                         ("bin_blue", (0.575, -0.12, 0.0)),
                         ("block_red", (0.55, 0.10, floor))])
    action = Action("Put the red block into the red bin.", "block_red",
                    object="block_red", target="bin_red", relation="in")
    vlm = EmbeddedVlm()
    verdict = vlm.transition_verification(action, start, bin_slid,
                                          target.rgb)
    assert verdict.success, verdict.reason
    verdict = vlm.transition_verification(action, start, other_slid,
                                          target.rgb)
    assert not verdict.success
    assert "the blue bin moved" in verdict.reason, verdict.reason


def test_a_block_behind_the_bin_of_its_colour_is_not_in_it():
    """Sorting seed 3: the red block stands on the table behind the red
    bin's corner, one red region with the bin in the image. It is a block
    on the table where it stands, not "in the red bin" (the merged region
    read a strip of the bin's wall as a block inside it, 13 cm off, and the
    planner never moved the block)."""
    from novaplan_drake.tasks import get_task
    task = get_task("sorting")
    observation = render_task(task, {}, seed=3)
    vlm = EmbeddedVlm()
    scene = vlm.perceive(observation)
    block = scene.get("block_red")
    truth = task.initial_poses(3)["block_red"].translation()
    assert np.linalg.norm(block.xy - truth[:2]) < 0.01, block.summary()
    assert (block.relation, block.support) == ("on", "table")
    assert abs(math.degrees(scene.get("bin_red").yaw) + 5.5) < 3.0
    structure = vlm.task_structure(task.instruction, observation)
    assert structure.completed_subtasks == ()


def test_the_tight_yellow_container_wants_the_block_seated():
    """In the yellow slot (a tight fit) a block is in only flush with the
    floor: one standing 12 mm proud (caught on the rim) is not, though its
    bottom snaps to the floor's level."""
    slot = ("slot_yellow", (0.55, 0.10, 0.0))
    floor = 0.005 + S / 2
    start = render([slot, on_table("block_yellow", 0.40, -0.12)])
    seated = render([slot, ("block_yellow", (0.55, 0.10, floor))])
    proud = render([slot, ("block_yellow", (0.55, 0.10, floor + 0.012))])
    action = Action("Put the yellow block into the yellow bin.",
                    "block_yellow", object="block_yellow",
                    target="bin_yellow", relation="in")
    vlm = EmbeddedVlm()
    assert vlm.transition_verification(action, start, seated,
                                       seated.rgb).success
    caught = vlm.transition_verification(action, start, proud, seated.rgb)
    assert not caught.success
    assert "not seated" in caught.reason, caught.reason


def test_a_block_wedged_tilted_on_the_slot_is_not_seated():
    """Sorting seed 0: the yellow block wedged on the slot's rim, tilted
    29.5 degrees (its centre 9 mm high, its top corner 18 mm proud), is not
    seated. A percentile of every point above the floor, the slot's plate
    among them, read its top 4.5 mm proud, within the tolerance."""
    slot = ("slot_yellow", (0.55, 0.10, 0.0))
    wedged = ("block_yellow", (0.5468, 0.0994, 0.0396), (0.0, -29.5, -2.0))
    start = render([slot, on_table("block_yellow", 0.40, -0.12)])
    seated = render([slot, ("block_yellow", (0.55, 0.10, 0.005 + S / 2))])
    tilted = render([slot, wedged])
    action = Action("Put the yellow block into the yellow bin.",
                    "block_yellow", object="block_yellow",
                    target="bin_yellow", relation="in")
    vlm = EmbeddedVlm()
    verdict = vlm.transition_verification(action, start, tilted, seated.rgb)
    assert not verdict.success
    assert "not seated" in verdict.reason, verdict.reason
    goal = "Put each block into the container of the matching color."
    assert not vlm.task_complete(goal, tilted).complete
    # A push does not seat it (it lifted the block off the slot): only a
    # new grasp, lifting it out and down again.
    choice = vlm.recovery_policy(goal, action, tilted, seated.rgb, verdict)
    assert choice.mode == RecoveryMode.GRASP, choice
    assert "caught on the rim" in choice.reason, choice


def test_sorting_is_not_complete_with_the_yellow_block_proud():
    """Task completion applies the same rule as verification: the yellow
    block caught 12 mm proud of the tight slot's floor is not sorted."""
    slot = ("slot_yellow", (0.55, 0.10, 0.0))
    floor = 0.005 + S / 2
    goal = "Put each block into the container of the matching color."
    vlm = EmbeddedVlm()
    seated = render([slot, ("block_yellow", (0.55, 0.10, floor))])
    proud = render([slot, ("block_yellow", (0.55, 0.10, floor + 0.012))])
    assert vlm.task_complete(goal, seated).complete
    assert not vlm.task_complete(goal, proud).complete
    step = vlm.action_proposal(goal, proud, num_proposals=1).proposals[0]
    assert (step.track_object, step.target) == ("block_yellow",
                                                "bin_yellow")


def test_tight_bin_colours_must_be_palette_colours():
    with pytest.raises(ValueError, match="tight_bin_colours"):
        EmbeddedVlm(EmbeddedVlmConfig(tight_bin_colours=["teal"]))
