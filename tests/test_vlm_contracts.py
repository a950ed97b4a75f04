"""Tests of the VLM contracts: schemas, JSON extraction and conversion."""

import copy
import json
import os

import jsonschema
import pytest

from novaplan_drake.backends.vlm import (
    CONTRACT_NAMES,
    ActionProposals,
    PlanningMode,
    RolloutProgress,
    TaskCompletion,
    TaskStructure,
    VlmConfig,
    VlmReplyError,
    extract_json_object,
    get_contract,
    make_vlm,
    parse_reply,
    render_prompt,
    reply_schema,
    validate_reply,
)
from novaplan_drake.backends.vlm.contracts import (
    VIDEO_PROMPT_CONSTRAINTS,
    repair_message,
)
from novaplan_drake.types import (
    Action,
    FailureMode,
    RecoveryChoice,
    RecoveryMode,
    Verdict,
)

# The call parameters each contract needs for its schema.
PARAMS = {
    "action_proposal": {"num_proposals": 2},
    "rollout_ranking": {"candidate_ids": [4, 7]},
}

VALID_REPLIES = {
    "task_structure": {
        "visual_analysis": {
            "relevant_objects_detected": ["red block", "blue block"],
            "completed_subtasks": [],
            "pending_subtasks": ["stack red on blue"],
        },
        "subtasks": [{"index": 0, "description": "stack red on blue",
                      "target_object": "red block"}],
        "ordering_dependencies": ["blue block before red block"],
        "is_coupled": True,
        "plan_in_advance_allowed": True,
        "horizon": 3,
        "coupling_reason": "stacking order",
        "reasoning": "two layers",
    },
    "action_proposal": {
        "phase": "stacking",
        "dependency_analysis": "red goes on blue",
        "valid_objects": ["red block", "green block"],
        "proposals": [
            {"action": "Pick up the red block and place it on the blue "
                       "block.", "track_object": "red block",
             "verb": "pick_place", "object": "red block",
             "target": "blue block", "relation": "on",
             "reasoning": "next layer"},
            {"action": "Push the green block beside the blue block.",
             "track_object": "Green Block", "verb": "push",
             "object": "green block", "target": "blue block",
             "relation": "beside", "reasoning": "clear the way"},
        ],
    },
    "video_prompt_extension": {
        "prompt": "A wooden table with a red cube; the robot gripper lifts "
                  "the red cube onto the blue cube."},
    "rollout_ranking": {
        "rankings": [
            {"candidate_id": 7, "success": False, "score": 0.1,
             "criteria": {"correct_object_moved": 0.0,
                          "physically_plausible": 0.5,
                          "flow_matches_action": 0.1,
                          "final_frame_matches_subgoal": 0.0},
             "reason": "telekinesis"},
            {"candidate_id": 4, "success": True, "score": 0.9,
             "criteria": {"correct_object_moved": 1.0,
                          "physically_plausible": 0.9,
                          "flow_matches_action": 0.8,
                          "final_frame_matches_subgoal": 0.9},
             "reason": "clean"},
        ]},
    "rollout_score": {"confidence": 0.75, "steps_to_goal": 2},
    "transition_verification": {"success": False,
                                "reason": "the peg sits 5 mm high",
                                "failure_mode": "partial_insertion"},
    "recovery_policy": {
        "recovery_mode": "non_prehensile",
        "recovery_action": "Push the peg down into the hole.",
        "mode_justification": {"discrepancy_summary": "peg 5 mm high",
                               "why_this_mode": "a push seats it"},
        "annotation": {"enabled": True, "object_name": "yellow peg",
                       "contact_point_definition": "top face centre",
                       "contact_point_2d": [120, 45]},
        "prompt_P": {"enabled": True, "title": "seat the peg",
                     "text": "A hand pushes the yellow peg straight down "
                             "with the index fingertip.",
                     "contact_finger": "index"},
    },
    "task_complete": {"task_complete": False,
                      "reason": "the blue block is still on the table"},
}


def _parse(name, reply, **extra):
    params = dict(PARAMS.get(name, {}))
    params.update(extra)
    return parse_reply(name, json.dumps(reply), **params)


def _reply_error(name, reply, **extra) -> VlmReplyError:
    with pytest.raises(VlmReplyError) as info:
        _parse(name, reply, **extra)
    return info.value


def _walk_objects(schema):
    if isinstance(schema, dict):
        if schema.get("type") == "object":
            yield schema
        for value in schema.values():
            yield from _walk_objects(value)
    elif isinstance(schema, list):
        for value in schema:
            yield from _walk_objects(value)


class TestSchemas:
    @pytest.mark.parametrize("name", CONTRACT_NAMES)
    def test_schema_is_valid_draft_2020_12(self, name):
        """Every reply schema is itself a valid draft 2020-12 schema."""
        schema = reply_schema(name, **PARAMS.get(name, {}))
        assert schema["$schema"].endswith("2020-12/schema")
        jsonschema.Draft202012Validator.check_schema(schema)

    @pytest.mark.parametrize("name", CONTRACT_NAMES)
    def test_schema_is_strict(self, name):
        """Every object forbids extra properties and requires all its own."""
        schema = reply_schema(name, **PARAMS.get(name, {}))
        objects = list(_walk_objects(schema))
        assert objects
        for node in objects:
            assert node["additionalProperties"] is False
            assert sorted(node["required"]) == sorted(node["properties"])

    @pytest.mark.parametrize("name", CONTRACT_NAMES)
    def test_valid_example_is_accepted(self, name):
        """A well-formed reply of each contract parses without error."""
        assert _parse(name, VALID_REPLIES[name]) is not None

    @pytest.mark.parametrize("name", CONTRACT_NAMES)
    def test_missing_field_is_reported_with_its_path(self, name):
        """Dropping a required top-level field names that field."""
        reply = copy.deepcopy(VALID_REPLIES[name])
        field = sorted(reply)[0]
        del reply[field]
        error = _reply_error(name, reply)
        assert error.json_path == f"$.{field}"
        assert f"$.{field}" in str(error) and name in str(error)
        assert "required" in error.reason

    @pytest.mark.parametrize("name", CONTRACT_NAMES)
    def test_extra_field_is_rejected(self, name):
        """An unexpected top-level property is rejected by name."""
        reply = dict(VALID_REPLIES[name], confidence_extra=1)
        error = _reply_error(name, reply)
        assert error.json_path == "$.confidence_extra"
        assert "unexpected" in error.reason

    def test_nested_type_error_names_the_nested_path(self):
        """A wrong type deep in the reply is reported at its JSON path."""
        reply = copy.deepcopy(VALID_REPLIES["action_proposal"])
        reply["proposals"][1]["track_object"] = 3
        error = _reply_error("action_proposal", reply)
        assert error.json_path == "$.proposals[1].track_object"
        assert "expected string" in error.reason

    def test_empty_string_is_rejected(self):
        """Blank strings do not satisfy non-empty fields."""
        reply = dict(VALID_REPLIES["transition_verification"], reason="  ")
        error = _reply_error("transition_verification", reply)
        assert error.json_path == "$.reason"
        assert "non-empty" in error.reason

    def test_all_errors_are_collected(self):
        """The error lists every violation, the reported one first."""
        reply = {"success": "yes", "reason": "", "failure_mode": "oops"}
        error = _reply_error("transition_verification", reply)
        paths = {path for path, _ in error.errors}
        assert paths == {"$.success", "$.reason", "$.failure_mode"}
        assert error.errors[0] == (error.json_path, error.reason)

    def test_unknown_contract_and_parameters_are_errors(self):
        """Bad contract names and parameters fail loudly, naming them."""
        with pytest.raises(ValueError, match="task_plan"):
            reply_schema("task_plan")
        with pytest.raises(TypeError, match="num_proposal"):
            reply_schema("action_proposal", num_proposal=2)
        with pytest.raises(TypeError, match="num_proposals"):
            reply_schema("action_proposal")

    def test_prompts_render_for_every_contract(self):
        """Each template renders with its fields; a missing one is named."""
        fields = dict(goal="Stack the blocks.", history="(none)",
                      planned_actions="(none)", horizon=2, num_proposals=2,
                      constraint_context="(none)", action="Push it.",
                      track_object="peg", language="English",
                      candidate_ids="4, 7", actions="1. Push it.",
                      failure_mode="misalignment", failure_reason="off",
                      previous_recovery_actions="(none)", width=64,
                      height=48)
        for name in CONTRACT_NAMES:
            system, user = render_prompt(name, **fields)
            assert "JSON" in system and "$" not in user
        assert "pick_place" in render_prompt("action_proposal", **fields)[1]
        with pytest.raises(TypeError, match="goal"):
            render_prompt("task_complete", history="(none)")

    def test_repair_message_states_error_and_schema(self):
        """The repair text carries the path, the reason and the schema."""
        reply = dict(VALID_REPLIES["transition_verification"],
                     failure_mode="broken")
        error = _reply_error("transition_verification", reply)
        schema = reply_schema("transition_verification")
        message = repair_message(error, schema)
        assert "$.failure_mode" in message and "broken" in message
        assert '"partial_insertion"' in message
        assert "$schema" not in message


class TestExtraction:
    def test_fenced_json_is_extracted(self):
        """A ```json fenced reply with prose around it parses."""
        text = ("Here is my analysis.\n```json\n"
                + json.dumps(VALID_REPLIES["rollout_score"], indent=2)
                + "\n```\nLet me know.")
        assert parse_reply("rollout_score", text) == RolloutProgress(0.75, 2)

    def test_first_balanced_object_wins(self):
        """With two objects in the text the first one is taken."""
        text = ('{"confidence": 0.5, "steps_to_goal": 1} and then '
                '{"confidence": 0.9, "steps_to_goal": 0}')
        assert parse_reply("rollout_score", text).confidence == 0.5

    def test_braces_inside_strings_do_not_confuse_the_scanner(self):
        """Braces and escaped quotes inside strings keep the balance."""
        text = ('ok {"success": true, "reason": "moved {as \\"planned\\"} '
                '}}", "failure_mode": "none"} trailing }')
        verdict = parse_reply("transition_verification", text)
        assert verdict.reason == 'moved {as "planned"} }}'

    def test_prose_braces_before_the_object_are_skipped(self):
        """A balanced non-JSON span such as {x} is passed over."""
        text = ('The set {x} is empty. {"task_complete": true, '
                '"reason": "all stacked"}')
        assert parse_reply("task_complete", text) == \
            TaskCompletion(True, "all stacked")

    def test_unclosed_object_is_reported_as_truncated(self):
        """A reply cut off mid-object is an error at $."""
        with pytest.raises(VlmReplyError, match="never closed") as info:
            parse_reply("rollout_score", '{"confidence": 0.5, "steps_')
        assert info.value.json_path == "$"

    @pytest.mark.parametrize("text", ["", "   ", "no json here",
                                      "[1, 2, 3]"])
    def test_reply_without_object_is_rejected(self, text):
        """Empty text, prose and bare arrays are not replies."""
        with pytest.raises(VlmReplyError) as info:
            parse_reply("rollout_score", text)
        assert info.value.contract_name == "rollout_score"

    def test_non_json_syntax_is_rejected(self):
        """Python-literal syntax (single quotes) is not accepted as JSON."""
        with pytest.raises(VlmReplyError, match="not valid JSON"):
            parse_reply("rollout_score",
                        "{'confidence': 0.5, 'steps_to_goal': 1}")

    def test_duplicate_keys_and_nan_are_rejected(self):
        """Ambiguous JSON (duplicate keys) and NaN do not get through."""
        with pytest.raises(VlmReplyError, match="duplicate key"):
            extract_json_object('{"a": 1, "a": 2}')
        with pytest.raises(VlmReplyError, match="NaN"):
            parse_reply("rollout_score",
                        '{"confidence": NaN, "steps_to_goal": 1}')

    def test_code_in_a_reply_is_never_executed(self, tmp_path, monkeypatch):
        """Text that would run code if evaluated is only ever parsed."""
        marker = tmp_path / "pwned"
        calls = []
        monkeypatch.setattr(os, "system", lambda *a: calls.append(a))
        payload = f"__import__('os').system('touch {marker}')"
        with pytest.raises(VlmReplyError):
            parse_reply("transition_verification", payload)
        reply = {"success": payload, "reason": payload,
                 "failure_mode": "none"}
        error = _reply_error("transition_verification", reply)
        assert error.json_path == "$.success"
        assert not calls and not marker.exists()


class TestEnums:
    @pytest.mark.parametrize("name, path, value", [
        ("transition_verification", ["failure_mode"], "broken"),
        ("recovery_policy", ["recovery_mode"], "teleport"),
        ("recovery_policy", ["prompt_P", "contact_finger"], "pinkie"),
        ("action_proposal", ["proposals", 0, "verb"], "throw"),
        ("rollout_ranking", ["rankings", 0, "candidate_id"], 5),
    ])
    def test_value_outside_enum_is_rejected(self, name, path, value):
        """Modes, failure modes, fingers, verbs and ids are closed sets."""
        reply = copy.deepcopy(VALID_REPLIES[name])
        node = reply
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        error = _reply_error(name, reply)
        expected = "$" + "".join(f"[{k}]" if isinstance(k, int) else f".{k}"
                                 for k in path)
        assert error.json_path == expected
        assert "is not one of" in error.reason


class TestTaskStructure:
    def test_coupled_task_is_strategic_with_clamped_horizon(self):
        """Ordering dependencies -> strategic; the horizon is clamped."""
        reply = dict(VALID_REPLIES["task_structure"], horizon=20)
        structure = _parse("task_structure", reply, horizon_max=5)
        assert isinstance(structure, TaskStructure)
        assert structure.planning_mode == PlanningMode.STRATEGIC
        assert structure.horizon == 5 and structure.reported_horizon == 20
        assert structure.subtasks[0].target_object == "red block"

    def test_exploration_task_is_greedy(self):
        """A task that cannot be planned in advance is planned greedily."""
        reply = dict(VALID_REPLIES["task_structure"],
                     plan_in_advance_allowed=False)
        structure = _parse("task_structure", reply)
        assert structure.planning_mode == PlanningMode.GREEDY
        assert structure.horizon == 1 and structure.needs_exploration

    def test_coupling_is_derived_from_dependencies(self):
        """is_coupled without dependencies is not coupling (NovaPlan)."""
        reply = dict(VALID_REPLIES["task_structure"],
                     ordering_dependencies=[], is_coupled=True)
        structure = _parse("task_structure", reply)
        assert not structure.is_coupled and structure.reported_is_coupled
        assert structure.planning_mode == PlanningMode.GREEDY

    def test_horizon_zero_means_complete(self):
        """A zero horizon reports the task complete."""
        reply = dict(VALID_REPLIES["task_structure"], horizon=0)
        structure = _parse("task_structure", reply)
        assert structure.task_complete and structure.horizon == 0


class TestActionProposal:
    def test_proposals_convert_to_actions(self):
        """Proposals become Action values with the structured fields."""
        proposals = _parse("action_proposal",
                           VALID_REPLIES["action_proposal"])
        assert isinstance(proposals, ActionProposals)
        first = proposals.proposals[0]
        assert first == Action(
            text="Pick up the red block and place it on the blue block.",
            track_object="red block", verb="pick_place",
            object="red block", target="blue block", relation="on")
        assert not proposals.task_complete
        assert json.loads(proposals.constraint_context)["phase"] == \
            "stacking"

    def test_wrong_count_is_rejected(self):
        """Exactly num_proposals proposals are required."""
        error = _reply_error("action_proposal",
                             VALID_REPLIES["action_proposal"],
                             num_proposals=3)
        assert error.json_path == "$.proposals"
        assert "expected at least 3" in error.reason

    def test_unknown_track_object_is_rejected(self):
        """The track object must be one of valid_objects."""
        reply = copy.deepcopy(VALID_REPLIES["action_proposal"])
        reply["proposals"][0]["track_object"] = "purple cube"
        error = _reply_error("action_proposal", reply)
        assert error.json_path == "$.proposals[0].track_object"

    def test_bimanual_and_duplicate_proposals_are_rejected(self):
        """One-hand actions only, and the candidates must differ."""
        reply = copy.deepcopy(VALID_REPLIES["action_proposal"])
        reply["proposals"][1]["action"] = "Use both hands to lift the tray."
        error = _reply_error("action_proposal", reply)
        assert error.json_path == "$.proposals[1].action"
        reply = copy.deepcopy(VALID_REPLIES["action_proposal"])
        reply["proposals"][1] = dict(reply["proposals"][0])
        error = _reply_error("action_proposal", reply)
        assert "repeats proposal 0" in error.reason

    def test_finish_must_be_unanimous(self):
        """All-FINISH means complete; a mix of FINISH and work is not."""
        finish = {"action": "FINISH: Hold position", "track_object": "none",
                  "verb": "finish", "object": "", "target": "",
                  "relation": "", "reasoning": "done"}
        reply = copy.deepcopy(VALID_REPLIES["action_proposal"])
        reply["proposals"] = [finish, finish]
        assert _parse("action_proposal", reply).task_complete
        reply["proposals"][1] = VALID_REPLIES["action_proposal"][
            "proposals"][0]
        error = _reply_error("action_proposal", reply)
        assert error.json_path == "$.proposals"
        reply["proposals"] = [dict(finish, verb="push"), finish]
        error = _reply_error("action_proposal", reply)
        assert error.json_path == "$.proposals[0].verb"


class TestRolloutRanking:
    def test_scores_come_back_in_candidate_order(self):
        """Entries are returned in the order of candidate_ids."""
        scores = _parse("rollout_ranking", VALID_REPLIES["rollout_ranking"])
        assert [s.candidate_id for s in scores] == [4, 7]
        assert scores[0].success and scores[0].total == 0.9
        assert scores[1].criteria()["correct_object_moved"] == 0.0

    def test_duplicate_candidate_is_rejected(self):
        """Each candidate is ranked exactly once."""
        reply = copy.deepcopy(VALID_REPLIES["rollout_ranking"])
        reply["rankings"][1]["candidate_id"] = 7
        error = _reply_error("rollout_ranking", reply)
        assert error.json_path == "$.rankings[1].candidate_id"

    def test_success_and_score_must_agree(self):
        """success needs score >= 0.3; failure needs score <= 0.2."""
        reply = copy.deepcopy(VALID_REPLIES["rollout_ranking"])
        reply["rankings"][0]["score"] = 0.5
        error = _reply_error("rollout_ranking", reply)
        assert error.json_path == "$.rankings[0].score"
        reply = copy.deepcopy(VALID_REPLIES["rollout_ranking"])
        reply["rankings"][1]["score"] = 0.25
        assert _reply_error("rollout_ranking", reply).json_path == \
            "$.rankings[1].score"

    def test_criterion_out_of_range_is_rejected(self):
        """Criterion scores lie in [0, 1]."""
        reply = copy.deepcopy(VALID_REPLIES["rollout_ranking"])
        reply["rankings"][0]["criteria"]["physically_plausible"] = 1.5
        error = _reply_error("rollout_ranking", reply)
        assert error.json_path == \
            "$.rankings[0].criteria.physically_plausible"
        assert "maximum" in error.reason


class TestVerificationAndRecovery:
    def test_verdict_conversion_and_consistency(self):
        """Replies become Verdicts; success and failure_mode must agree."""
        verdict = _parse("transition_verification",
                         VALID_REPLIES["transition_verification"])
        assert verdict == Verdict(False, "the peg sits 5 mm high",
                                  FailureMode.PARTIAL_INSERTION)
        reply = dict(VALID_REPLIES["transition_verification"], success=True)
        assert _reply_error("transition_verification", reply).json_path == \
            "$.failure_mode"
        reply = dict(reply, success=False, failure_mode="none")
        assert _reply_error("transition_verification", reply).json_path == \
            "$.failure_mode"

    def test_non_prehensile_reply_becomes_a_recovery_choice(self):
        """Pixel, finger and the poke prompt land in RecoveryChoice."""
        choice = _parse("recovery_policy", VALID_REPLIES["recovery_policy"],
                        image_size=(160, 120))
        assert isinstance(choice, RecoveryChoice)
        assert choice.mode == RecoveryMode.NON_PREHENSILE
        assert choice.contact_pixel == (120, 45)
        assert choice.contact_finger == "index"
        assert "index fingertip" in choice.prompt
        assert "peg 5 mm high" in choice.reason

    @pytest.mark.parametrize("pixel, path", [
        ([120.5, 45], "$.annotation.contact_point_2d[0]"),
        ([-1, 45], "$.annotation.contact_point_2d[0]"),
        ([120], "$.annotation.contact_point_2d"),
        ([120, 200], "$.annotation.contact_point_2d[1]"),
        (None, "$.annotation.contact_point_2d"),
    ])
    def test_contact_pixel_must_be_integer_in_image(self, pixel, path):
        """Contact pixels are two integers >= 0 inside the image."""
        reply = copy.deepcopy(VALID_REPLIES["recovery_policy"])
        reply["annotation"]["contact_point_2d"] = pixel
        error = _reply_error("recovery_policy", reply,
                             image_size=(160, 120))
        assert error.json_path == path

    def test_non_prehensile_needs_exactly_one_finger(self):
        """No finger, or a second finger named in the text, is rejected."""
        reply = copy.deepcopy(VALID_REPLIES["recovery_policy"])
        reply["prompt_P"]["contact_finger"] = None
        assert _reply_error("recovery_policy", reply).json_path == \
            "$.prompt_P.contact_finger"
        reply = copy.deepcopy(VALID_REPLIES["recovery_policy"])
        reply["prompt_P"]["text"] += " Then the thumb steadies it."
        error = _reply_error("recovery_policy", reply)
        assert error.json_path == "$.prompt_P.text"
        assert "thumb" in error.reason
        # "middle" as an ordinary word is not a finger.
        reply = copy.deepcopy(VALID_REPLIES["recovery_policy"])
        reply["prompt_P"]["text"] = "Poke the middle of the peg with the " \
                                    "index finger."
        assert _parse("recovery_policy", reply).contact_finger == "index"

    def test_grasp_recovery_ignores_the_annotation(self):
        """Grasp recovery needs no pixel and keeps the recovery action."""
        reply = copy.deepcopy(VALID_REPLIES["recovery_policy"])
        reply["recovery_mode"] = "grasp"
        reply["recovery_action"] = "Regrasp the peg and insert it."
        choice = _parse("recovery_policy", reply)
        assert choice.mode == RecoveryMode.GRASP
        assert choice.prompt == "Regrasp the peg and insert it."
        assert choice.contact_pixel is None and choice.contact_finger is None

    def test_recovery_action_must_be_fresh(self):
        """A grasp/poke recovery may not repeat an action already tried."""
        tried = ("push the peg down into the hole.",)
        error = _reply_error("recovery_policy",
                             VALID_REPLIES["recovery_policy"],
                             previous_recovery_actions=tried)
        assert error.json_path == "$.recovery_action"
        reply = dict(copy.deepcopy(VALID_REPLIES["recovery_policy"]),
                     recovery_mode="retry")
        assert _parse("recovery_policy", reply,
                      previous_recovery_actions=tried).mode == \
            RecoveryMode.RETRY


class TestOtherContracts:
    def test_video_prompt_is_prefixed_and_sanitised(self):
        """The constraint block leads and robot words become a hand."""
        prompt = _parse("video_prompt_extension",
                        VALID_REPLIES["video_prompt_extension"])
        assert prompt.startswith(VIDEO_PROMPT_CONSTRAINTS["English"])
        assert "robot" not in prompt.lower() and "gripper" not in prompt
        assert "human hand lifts the red cube" in prompt
        chinese = _parse("video_prompt_extension",
                         {"prompt": "机械臂抓起红色方块。"},
                         language="Chinese")
        assert chinese.startswith(VIDEO_PROMPT_CONSTRAINTS["Chinese"])
        assert "机械臂" not in chinese and "人手抓起" in chinese

    def test_validate_reply_takes_parsed_values(self):
        """validate_reply works on already-parsed JSON values."""
        completion = validate_reply("task_complete",
                                    VALID_REPLIES["task_complete"])
        assert completion == TaskCompletion(
            False, "the blue block is still on the table")

    def test_contract_registry_lists_images(self):
        """Each contract documents the images it is shown."""
        assert get_contract("transition_verification").image_roles[0] == \
            "start"
        assert len(get_contract("rollout_ranking").image_roles) == 3


class TestFactory:
    def test_embedded_backend_is_made_and_unknown_names_fail(self):
        """make_vlm builds the embedded reasoner; other names fail clearly."""
        from novaplan_drake.backends.vlm import EmbeddedVlm
        assert isinstance(make_vlm(VlmConfig(backend="embedded")),
                          EmbeddedVlm)
        with pytest.raises(ValueError, match="gemini"):
            make_vlm(VlmConfig(backend="gemini"))

    def test_config_loads_from_yaml(self):
        """VlmConfig loads with yaml_load_typed like scenario configs."""
        from pydrake.common.yaml import yaml_load_typed
        config = yaml_load_typed(schema=VlmConfig, data="""
backend: openai
openai:
  base_url: http://127.0.0.1:8000/v1
  model: local-vlm
  api_key_env: ""
  temperature: 0.0
""")
        assert config.openai.model == "local-vlm"
        assert config.openai.temperature == 0.0
        assert config.openai.max_retries == 3
        with pytest.raises(RuntimeError, match="api_key"):
            yaml_load_typed(schema=VlmConfig,
                            data="openai: {api_key: sk-secret}")
