"""The VLM contracts: prompt templates, reply schemas, reply conversion.

For each contract of protocol.py this module holds a prompt (system text and
a user-text template, written for this project in the spirit of NovaPlan's
`vlm_prompts.py`), a strict JSON schema of the reply (draft 2020-12) and a
conversion of a valid reply to the typed values of protocol.py and
novaplan_drake.types.

The prompts are versioned data files in `prompts/` (manifest.yaml names
the version, the shared preamble and one YAML file per contract), loaded
and checked at import by `load_prompts`: every contract present, every
file of the manifest's version, every template field one its caller fills
in. `PROMPT_CONTRACT_VERSION` is the manifest's version.

`parse_reply(contract_name, text, **params)` is the single door through
which model text becomes data: it takes the first balanced top-level JSON
object out of the text (replies come wrapped in ```json fences or prose),
parses it with the json module only (nothing is ever evaluated), validates
it against the schema and then against the rules a schema cannot state
(success implies score >= 0.3, non-prehensile needs a pixel, ...). Every
failure is a VlmReplyError that names the contract, the JSON path of the
offending field and the reason, which is what a repair prompt tells the
model.

The schemas stay inside the subset that OpenAI-style "strict" structured
outputs accept (every property required, nullable via type lists,
additionalProperties false, no if/then, non-empty strings as the pattern
"\\S"), so the same schema can be sent as `response_format` and checked
here. Some schemas depend on call parameters (the number of proposals, the
candidate ids), so they are built per call by `reply_schema`.
"""

import dataclasses as dc
import json
import re
import string
import types as _python_types
from pathlib import Path
from typing import Callable, Sequence

import jsonschema
import yaml

from novaplan_drake.backends.vlm.protocol import (
    ACTION_PROPOSAL,
    ACTION_VERBS,
    CONTRACT_NAMES,
    FINISH_ACTION_TEXT,
    FINISH_TRACK_OBJECT,
    RECOVERY_POLICY,
    ROLLOUT_CRITERIA,
    ROLLOUT_RANKING,
    ROLLOUT_SCORE,
    TASK_COMPLETE,
    TASK_STRUCTURE,
    TRANSITION_VERIFICATION,
    VIDEO_PROMPT_EXTENSION,
    ActionProposals,
    PlanningMode,
    RolloutProgress,
    RolloutScore,
    Subtask,
    TaskCompletion,
    TaskStructure,
    VlmReplyError,
    is_finish_action,
)
from novaplan_drake.types import (
    HAND_FINGERS,
    Action,
    FailureMode,
    RecoveryChoice,
    RecoveryMode,
    Verdict,
)

# The folder of the prompt data files (see `load_prompts`).
PROMPTS_DIR = Path(__file__).resolve().parent / "prompts"

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

# A reply longer than this is not a JSON answer but a runaway generation.
MAX_REPLY_CHARS = 200_000

# "Contains a non-blank character": JSON Schema patterns are unanchored
# searches, and `pattern` (unlike minLength) is accepted by strict servers.
NON_EMPTY_PATTERN = "\\S"

# NovaPlan's horizon bounds (--horizon_count_min / --horizon_count_max).
DEFAULT_HORIZON_MIN = 1
DEFAULT_HORIZON_MAX = 8

# NovaPlan keeps a failed rollout below every successful one.
SUCCESS_MIN_SCORE = 0.3
FAILURE_MAX_SCORE = 0.2


# --------------------------------------------------------------------------
# Schema building blocks.

def _text(non_empty: bool = True, nullable: bool = False) -> dict:
    schema = {"type": ["string", "null"] if nullable else "string"}
    if non_empty:
        schema["pattern"] = NON_EMPTY_PATTERN
    return schema


def _text_list(non_empty_items: bool = True) -> dict:
    return {"type": "array", "items": _text(non_empty_items)}


def _unit_interval() -> dict:
    return {"type": "number", "minimum": 0, "maximum": 1}


def _count() -> dict:
    return {"type": "integer", "minimum": 0}


def _object(properties: dict) -> dict:
    # Every property required and no others: the strict form.
    return {"type": "object", "properties": properties,
            "required": list(properties), "additionalProperties": False}


def _root(properties: dict) -> dict:
    schema = {"$schema": JSON_SCHEMA_DIALECT}
    schema.update(_object(properties))
    return schema


# --------------------------------------------------------------------------
# Prompts: versioned data files.

# The fields each contract's caller fills in (both backends); a template
# may also use the PROMPT_CONSTANTS defined at the end of this module.
PROMPT_FIELDS = {
    TASK_STRUCTURE: ("goal", "history"),
    ACTION_PROPOSAL: ("goal", "history", "planned_actions", "horizon",
                      "num_proposals", "constraint_context"),
    VIDEO_PROMPT_EXTENSION: ("action", "track_object", "language"),
    ROLLOUT_RANKING: ("goal", "action", "track_object", "candidate_ids"),
    ROLLOUT_SCORE: ("goal", "actions"),
    TRANSITION_VERIFICATION: ("action", "track_object"),
    RECOVERY_POLICY: ("goal", "action", "track_object", "history",
                      "failure_mode", "failure_reason",
                      "previous_recovery_actions", "width", "height"),
    TASK_COMPLETE: ("goal", "history"),
}
_CONSTANT_FIELDS = ("verbs", "finish_text", "finish_object", "fingers",
                    "success_min_score", "failure_max_score")


class PromptFileError(ValueError):
    """A prompt data file that is missing, malformed or of another
    version."""


@dc.dataclass(frozen=True)
class PromptSet:
    """The prompts of one version: a preamble and, per contract, a system
    text and a user template."""

    version: str
    preamble: str
    system_texts: _python_types.MappingProxyType  # contract -> str
    user_templates: _python_types.MappingProxyType  # contract -> Template
    directory: Path


def _read_yaml(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except FileNotFoundError:
        raise PromptFileError(f"prompt file {path} is missing") from None
    except yaml.YAMLError as error:
        raise PromptFileError(f"prompt file {path} is not valid YAML: "
                              f"{error}") from None
    if not isinstance(data, dict):
        raise PromptFileError(f"prompt file {path} must hold a mapping")
    return data


def _text_field(data: dict, key: str, path: Path) -> str:
    value = data.get(key)
    if not isinstance(value, str) or not value.strip():
        raise PromptFileError(f"prompt file {path}: {key!r} must be a "
                              f"non-empty string")
    return value.strip()


def load_prompts(directory=None) -> PromptSet:
    """Loads and checks the prompt files of `directory` (default
    PROMPTS_DIR): the manifest's version and preamble, and one file per
    contract of that version whose template uses only known fields."""
    directory = Path(directory) if directory is not None else PROMPTS_DIR
    manifest_path = directory / "manifest.yaml"
    manifest = _read_yaml(manifest_path)
    version = _text_field(manifest, "version", manifest_path)
    preamble = " ".join(_text_field(manifest, "preamble",
                                    manifest_path).split())
    files = manifest.get("contracts")
    if not isinstance(files, dict) or set(files) != set(CONTRACT_NAMES):
        found = sorted(files) if isinstance(files, dict) else files
        raise PromptFileError(f"{manifest_path}: 'contracts' must map every "
                              f"contract {list(CONTRACT_NAMES)} to a file, "
                              f"got {found}")
    systems, users = {}, {}
    for name in CONTRACT_NAMES:
        path = directory / str(files[name])
        data = _read_yaml(path)
        if data.get("contract") != name:
            raise PromptFileError(f"prompt file {path} is for contract "
                                  f"{data.get('contract')!r}, not {name!r}")
        if data.get("version") != version:
            raise PromptFileError(f"prompt file {path} has version "
                                  f"{data.get('version')!r}; the manifest "
                                  f"says {version!r}")
        systems[name] = " ".join(_text_field(data, "system", path).split())
        template = string.Template(_text_field(data, "user", path))
        if not template.is_valid():
            raise PromptFileError(f"prompt file {path}: the user template "
                                  f"has an invalid $ placeholder (write $$ "
                                  f"for a dollar sign)")
        allowed = set(PROMPT_FIELDS[name]) | set(_CONSTANT_FIELDS)
        unknown = sorted(set(template.get_identifiers()) - allowed)
        if unknown:
            raise PromptFileError(f"prompt file {path}: the user template "
                                  f"uses unknown field(s) {unknown}; "
                                  f"allowed: {sorted(allowed)}")
        users[name] = template
    return PromptSet(version=version, preamble=preamble,
                     system_texts=_python_types.MappingProxyType(systems),
                     user_templates=_python_types.MappingProxyType(users),
                     directory=directory)


PROMPTS = load_prompts()

# Recorded with each run, so that results name the prompts and schemas they
# were obtained with; bumped in prompts/manifest.yaml whenever a prompt or a
# schema changes. (NovaPlan's own version string is "corl2026-v1"; these
# contracts are not identical.)
PROMPT_CONTRACT_VERSION = PROMPTS.version


# --------------------------------------------------------------------------
# The contract registry.

@dc.dataclass(frozen=True)
class PromptContract:
    """One contract: its prompt, its reply schema and its conversion.

    `parameters` are the call parameters (with defaults) that shape the
    schema or the checks of a reply; `image_roles` say which images are
    sent, in order, after the user text.
    """

    name: str
    system_text: str
    user_template: string.Template
    image_roles: tuple
    parameters: _python_types.MappingProxyType
    build_schema: Callable[[dict], dict]
    convert: Callable[[dict, dict], object]

    def system_prompt(self) -> str:
        return f"{PROMPTS.preamble}\n{self.system_text}"


_CONTRACTS: dict = {}


def _register(name, image_roles, parameters, build_schema, convert):
    _CONTRACTS[name] = PromptContract(
        name=name, system_text=PROMPTS.system_texts[name],
        user_template=PROMPTS.user_templates[name],
        image_roles=tuple(image_roles),
        parameters=_python_types.MappingProxyType(dict(parameters)),
        build_schema=build_schema, convert=convert)


def get_contract(contract_name: str) -> PromptContract:
    try:
        return _CONTRACTS[contract_name]
    except KeyError:
        raise ValueError(f"Unknown VLM contract '{contract_name}'; expected "
                         f"one of {CONTRACT_NAMES}") from None


def _resolve_parameters(contract: PromptContract, params: dict) -> dict:
    unknown = sorted(set(params) - set(contract.parameters))
    if unknown:
        raise TypeError(f"{contract.name}: unknown parameter(s) {unknown}; "
                        f"expected {sorted(contract.parameters)}")
    resolved = dict(contract.parameters)
    resolved.update(params)
    missing = sorted(k for k, v in resolved.items() if v is _REQUIRED)
    if missing:
        raise TypeError(f"{contract.name}: missing parameter(s) {missing}")
    return resolved


class _RequiredParameter:
    def __repr__(self):
        return "<required>"


_REQUIRED = _RequiredParameter()


def reply_schema(contract_name: str, **params) -> dict:
    """The JSON schema (draft 2020-12) of a contract's reply."""
    contract = get_contract(contract_name)
    return contract.build_schema(_resolve_parameters(contract, params))


def render_prompt(contract_name: str, **fields) -> tuple[str, str]:
    """The (system, user) texts of a contract, with `fields` filled in."""
    contract = get_contract(contract_name)
    values = dict(PROMPT_CONSTANTS)
    values.update(fields)
    try:
        user = contract.user_template.substitute(
            {key: str(value) for key, value in values.items()})
    except KeyError as error:
        raise TypeError(f"{contract_name}: the prompt needs the field "
                        f"{error.args[0]!r}") from None
    return contract.system_prompt(), user


def format_actions(actions: Sequence, empty: str = "(none)") -> str:
    """A numbered list of actions (Action or str) for a prompt."""
    lines = []
    for number, action in enumerate(actions, start=1):
        text = action.text if isinstance(action, Action) else str(action)
        lines.append(f"{number}. {text}")
    return "\n".join(lines) if lines else empty


def json_instructions(schema: dict) -> str:
    """What to tell a server that cannot take `response_format`."""
    return ("Reply with one JSON object only (no prose, no code fences) "
            "that validates against this JSON schema:\n"
            + json.dumps(sendable_schema(schema), separators=(",", ":")))


def repair_message(error: VlmReplyError, schema: dict,
                   max_errors: int = 8) -> str:
    """The user message that asks the model to fix an off-schema reply."""
    listed = "\n".join(f"- {path}: {reason}"
                       for path, reason in error.errors[:max_errors])
    return (f"Your previous reply was rejected by the {error.contract_name} "
            f"contract:\n{listed}\n" + json_instructions(schema))


def sendable_schema(schema: dict) -> dict:
    """The schema without the keywords servers reject ($schema, $id)."""
    return {key: value for key, value in schema.items()
            if key not in ("$schema", "$id")}


# --------------------------------------------------------------------------
# JSON extraction: the first balanced top-level object, parsed, never run.

class _ExtractionError(ValueError):
    pass


def _balanced_end(text: str, start: int) -> int | None:
    """The index after the brace that closes text[start] == "{", or None."""
    depth = 0
    in_string = False
    escaped = False
    for index in range(start, len(text)):
        character = text[index]
        if in_string:
            if escaped:
                escaped = False
            elif character == "\\":
                escaped = True
            elif character == '"':
                in_string = False
        elif character == '"':
            in_string = True
        elif character == "{":
            depth += 1
        elif character == "}":
            depth -= 1
            if depth == 0:
                return index + 1
    return None


def _reject_duplicate_keys(pairs):
    result = {}
    for key, value in pairs:
        if key in result:
            raise _ExtractionError(f"duplicate key {key!r}")
        result[key] = value
    return result


def _reject_constant(name):
    # NaN and Infinity are not JSON; Python's json accepts them by default.
    raise _ExtractionError(f"{name} is not a JSON number")


def extract_json_object(text: str, contract_name: str = "reply") -> dict:
    """The first balanced top-level JSON object in a model's text.

    Code fences and prose around it are skipped. A balanced span that is
    not JSON (prose such as "{x}") is passed over in favour of the next
    one. Parsing uses json.loads only; duplicate keys, NaN and Infinity
    are rejected. Raises VlmReplyError at path "$".
    """
    if not isinstance(text, str) or not text.strip():
        raise VlmReplyError(contract_name, "$", "the reply is empty")
    if len(text) > MAX_REPLY_CHARS:
        raise VlmReplyError(contract_name, "$",
                            f"the reply has {len(text)} characters, more "
                            f"than the {MAX_REPLY_CHARS} allowed")
    position = 0
    first_problem = None
    while True:
        start = text.find("{", position)
        if start < 0:
            break
        end = _balanced_end(text, start)
        if end is None:
            first_problem = first_problem or (
                f"the JSON object that starts at character {start} is "
                f"never closed (was the reply truncated?)")
            break
        try:
            return json.loads(text[start:end],
                              object_pairs_hook=_reject_duplicate_keys,
                              parse_constant=_reject_constant)
        except _ExtractionError as error:
            first_problem = first_problem or f"invalid JSON object: {error}"
        except json.JSONDecodeError as error:
            first_problem = first_problem or (
                f"not valid JSON: {error.msg} at line {error.lineno} "
                f"column {error.colno} of the object")
        except RecursionError:
            first_problem = first_problem or "the JSON object nests too deep"
        position = end
    raise VlmReplyError(contract_name, "$",
                        first_problem or "no JSON object found in the reply")


# --------------------------------------------------------------------------
# Validation.

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def json_path(parts: Sequence) -> str:
    """JSONPath text for a sequence of keys and indices ("$.a[0].b")."""
    path = "$"
    for part in parts:
        if isinstance(part, int):
            path += f"[{part}]"
        elif _IDENTIFIER.fullmatch(str(part)):
            path += f".{part}"
        else:
            path += f"[{json.dumps(str(part))}]"
    return path


def _json_type_name(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    return "object"


def _short(value, limit: int = 80) -> str:
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _describe_schema_error(error) -> tuple[str, str]:
    """(json path, reason) of one jsonschema error, in words a model (and a
    person reading a log) can act on."""
    parts = list(error.absolute_path)
    validator = error.validator
    value = error.validator_value
    instance = error.instance
    if validator == "required" and isinstance(instance, dict):
        missing = [name for name in value if name not in instance]
        return json_path(parts + missing[:1]), "required property is missing"
    if validator == "additionalProperties" and isinstance(instance, dict):
        allowed = sorted(error.schema.get("properties", {}))
        extra = sorted(name for name in instance if name not in allowed)
        return (json_path(parts + extra[:1]),
                f"unexpected property (allowed: {', '.join(allowed)})")
    if validator == "pattern" and value == NON_EMPTY_PATTERN:
        return json_path(parts), "must be a non-empty string"
    if validator == "type":
        expected = " or ".join(value) if isinstance(value, list) else value
        return (json_path(parts),
                f"expected {expected}, got {_json_type_name(instance)} "
                f"{_short(instance)}")
    if validator == "enum":
        return (json_path(parts),
                f"{_short(instance)} is not one of {json.dumps(value)}")
    if validator in ("minItems", "maxItems"):
        bound = "at least" if validator == "minItems" else "at most"
        return (json_path(parts),
                f"has {len(instance)} entries, expected {bound} {value}")
    if validator in ("minimum", "maximum"):
        relation = "below the minimum" if validator == "minimum" else \
            "above the maximum"
        return json_path(parts), f"{_short(instance)} is {relation} {value}"
    message = error.message
    if len(message) > 200:
        message = message[:197] + "..."
    return json_path(parts), message


def _schema_errors(schema: dict, value) -> list[tuple[str, str]]:
    validator = jsonschema.Draft202012Validator(schema)
    errors = list(validator.iter_errors(value))
    if not errors:
        return []
    best = jsonschema.exceptions.best_match(errors)
    ordered = [best] + sorted((e for e in errors if e is not best),
                              key=lambda e: [str(p) for p in e.absolute_path])
    return [_describe_schema_error(e) for e in ordered]


def validate_reply(contract_name: str, value, **params):
    """Validate a parsed reply and convert it to typed values."""
    contract = get_contract(contract_name)
    resolved = _resolve_parameters(contract, params)
    schema = contract.build_schema(resolved)
    errors = _schema_errors(schema, value)
    if errors:
        path, reason = errors[0]
        raise VlmReplyError(contract_name, path, reason, errors)
    return contract.convert(value, resolved)


def parse_reply(contract_name: str, text: str, **params):
    """Model text -> the contract's typed value, or VlmReplyError.

    `params` are the contract's parameters (see `get_contract(name)
    .parameters`), e.g. num_proposals for action_proposal, candidate_ids for
    rollout_ranking, image_size for recovery_policy.
    """
    get_contract(contract_name)  # Fail on a bad name before parsing.
    value = extract_json_object(text, contract_name)
    return validate_reply(contract_name, value, **params)


def _fail(contract_name: str, parts: Sequence, reason: str):
    raise VlmReplyError(contract_name, json_path(parts), reason)


def _normalised(text: str) -> str:
    return " ".join(str(text).lower().split())


# --------------------------------------------------------------------------
# task_structure

def _task_structure_schema(params: dict) -> dict:
    return _root({
        "visual_analysis": _object({
            "relevant_objects_detected": _text_list(),
            "completed_subtasks": _text_list(),
            "pending_subtasks": _text_list(),
        }),
        "subtasks": {"type": "array", "items": _object({
            "index": _count(),
            "description": _text(),
            "target_object": _text(non_empty=False),
        })},
        "ordering_dependencies": _text_list(),
        "is_coupled": {"type": "boolean"},
        "plan_in_advance_allowed": {"type": "boolean"},
        "horizon": _count(),
        "coupling_reason": _text(non_empty=False),
        "reasoning": _text(non_empty=False),
    })


def _task_structure_convert(reply: dict, params: dict) -> TaskStructure:
    horizon_min = int(params["horizon_min"])
    horizon_max = int(params["horizon_max"])
    if not 1 <= horizon_min <= horizon_max:
        raise ValueError(f"task_structure: need 1 <= horizon_min <= "
                         f"horizon_max, got {horizon_min}, {horizon_max}")
    dependencies = tuple(reply["ordering_dependencies"])
    is_coupled = len(dependencies) > 0
    allowed = bool(reply["plan_in_advance_allowed"])
    reported_horizon = int(reply["horizon"])
    if reported_horizon == 0:
        mode, horizon = PlanningMode.GREEDY, 0
    elif is_coupled and allowed:
        mode = PlanningMode.STRATEGIC
        horizon = min(max(reported_horizon, horizon_min), horizon_max)
    else:
        mode, horizon = PlanningMode.GREEDY, 1
    analysis = reply["visual_analysis"]
    return TaskStructure(
        planning_mode=mode, horizon=horizon, is_coupled=is_coupled,
        plan_in_advance_allowed=allowed,
        subtasks=tuple(Subtask(int(s["index"]), s["description"],
                               s["target_object"])
                       for s in reply["subtasks"]),
        ordering_dependencies=dependencies,
        relevant_objects=tuple(analysis["relevant_objects_detected"]),
        completed_subtasks=tuple(analysis["completed_subtasks"]),
        pending_subtasks=tuple(analysis["pending_subtasks"]),
        reported_is_coupled=bool(reply["is_coupled"]),
        reported_horizon=reported_horizon,
        coupling_reason=reply["coupling_reason"],
        reasoning=reply["reasoning"])


_register(TASK_STRUCTURE,
          image_roles=("current scene",),
          parameters={"horizon_min": DEFAULT_HORIZON_MIN,
                      "horizon_max": DEFAULT_HORIZON_MAX},
          build_schema=_task_structure_schema,
          convert=_task_structure_convert)


# --------------------------------------------------------------------------
# action_proposal

# NovaPlan rejects bimanual proposals: the grounding follows one hand.
_BIMANUAL = re.compile(r"\b(both hands|two hands|bimanual|each hand|"
                       r"left hand and (the )?right hand|"
                       r"right hand and (the )?left hand|other hand)\b",
                       re.IGNORECASE)


def _action_proposal_schema(params: dict) -> dict:
    count = params["num_proposals"]
    if not (isinstance(count, int) and count >= 1):
        raise ValueError(f"action_proposal: num_proposals must be an int "
                         f">= 1, got {count!r}")
    return _root({
        "phase": _text(non_empty=False),
        "dependency_analysis": _text(non_empty=False),
        "valid_objects": _text_list(),
        "proposals": {"type": "array", "minItems": count,
                      "maxItems": count, "items": _object({
                          "action": _text(),
                          "track_object": _text(),
                          "verb": {"type": "string",
                                   "enum": list(ACTION_VERBS)},
                          "object": _text(non_empty=False),
                          "target": _text(non_empty=False),
                          "relation": _text(non_empty=False),
                          "reasoning": _text(),
                      })},
    })


def _action_proposal_convert(reply: dict, params: dict) -> ActionProposals:
    name = ACTION_PROPOSAL
    valid_objects = tuple(reply["valid_objects"])
    known = {_normalised(o) for o in valid_objects}
    actions, seen = [], {}
    for index, entry in enumerate(reply["proposals"]):
        action = Action(text=entry["action"].strip(),
                        track_object=entry["track_object"].strip(),
                        verb=entry["verb"], object=entry["object"],
                        target=entry["target"],
                        relation=entry["relation"])
        says_finish = action.text.upper().startswith("FINISH")
        if says_finish != (action.verb == "finish"):
            _fail(name, ["proposals", index, "verb"],
                  f'the action "{FINISH_ACTION_TEXT}" and only it has verb '
                  f'"finish"')
        if says_finish:
            actions.append(action)
            continue
        if _BIMANUAL.search(action.text):
            _fail(name, ["proposals", index, "action"],
                  "bimanual actions are not allowed: describe one hand")
        if _normalised(action.track_object) not in known:
            _fail(name, ["proposals", index, "track_object"],
                  f"{action.track_object!r} is not in valid_objects "
                  f"{list(valid_objects)}")
        key = _normalised(action.text)
        if key in seen:
            _fail(name, ["proposals", index, "action"],
                  f"repeats proposal {seen[key]}; proposals must differ")
        seen[key] = index
        actions.append(action)
    finishing = [is_finish_action(a) for a in actions]
    if any(finishing) and not all(finishing):
        _fail(name, ["proposals"],
              f'either every proposal is "{FINISH_ACTION_TEXT}" (the task is '
              f"complete) or none is")
    return ActionProposals(
        proposals=tuple(actions),
        reasonings=tuple(e["reasoning"] for e in reply["proposals"]),
        phase=reply["phase"],
        dependency_analysis=reply["dependency_analysis"],
        valid_objects=valid_objects)


_register(ACTION_PROPOSAL,
          image_roles=("current (or imagined) scene",),
          parameters={"num_proposals": _REQUIRED},
          build_schema=_action_proposal_schema,
          convert=_action_proposal_convert)


# --------------------------------------------------------------------------
# video_prompt_extension

# The fixed block every generation prompt starts with (NovaPlan prefixes a
# similar hard-constraint block), in the languages the video backends take.
VIDEO_PROMPT_CONSTRAINTS = {
    "English": ("A single human hand performs the action. Objects move only "
                "while the hand touches them; no other object moves; the "
                "camera stays still."),
    "Chinese": ("只有一只人手完成动作。物体只有在被手接触时才会移动；"
                "其他物体保持不动；相机固定不动。"),
}

# Words for mechanical actors, which make video models draw robots.
_MECHANICAL_ACTORS = {
    "English": re.compile(
        r"\b(robotic arms?|robot arms?|robot hands?|robots?|grippers?|"
        r"end[- ]effectors?|manipulators?|mechanical (arm|hand|claw)s?|"
        r"claws?|machines?)\b", re.IGNORECASE),
    "Chinese": re.compile(r"(机器人手臂|机械臂|机械手|机器人|夹爪|夹持器)"),
}
_HUMAN_HAND = {"English": "human hand", "Chinese": "人手"}


def prompt_language(video_backend: str) -> str:
    """The language of generation prompts for a video backend (NovaPlan:
    Wan takes Chinese, Veo English)."""
    return "Chinese" if video_backend.lower().startswith("wan") else \
        "English"


def compose_video_prompt(extension: str, language: str = "English") -> str:
    """The generation prompt: the constraint block, then the extension
    with mechanical-actor words replaced by a human hand."""
    if language not in VIDEO_PROMPT_CONSTRAINTS:
        raise ValueError(f"Unknown prompt language {language!r}; expected "
                         f"one of {sorted(VIDEO_PROMPT_CONSTRAINTS)}")
    sanitised = _MECHANICAL_ACTORS[language].sub(_HUMAN_HAND[language],
                                                 extension.strip())
    separator = " " if language == "English" else ""
    return VIDEO_PROMPT_CONSTRAINTS[language] + separator + sanitised


def _video_prompt_extension_schema(params: dict) -> dict:
    return _root({"prompt": _text()})


def _video_prompt_extension_convert(reply: dict, params: dict) -> str:
    return compose_video_prompt(reply["prompt"], params["language"])


_register(VIDEO_PROMPT_EXTENSION,
          image_roles=("first frame of the video",),
          parameters={"language": "English"},
          build_schema=_video_prompt_extension_schema,
          convert=_video_prompt_extension_convert)


# --------------------------------------------------------------------------
# rollout_ranking

def _candidate_ids(params: dict) -> list[int]:
    ids = list(params["candidate_ids"])
    if not ids or not all(isinstance(i, int) and not isinstance(i, bool)
                          and i >= 0 for i in ids) \
            or len(set(ids)) != len(ids):
        raise ValueError(f"rollout_ranking: candidate_ids must be distinct "
                         f"ints >= 0, got {params['candidate_ids']!r}")
    return ids


def _rollout_ranking_schema(params: dict) -> dict:
    ids = _candidate_ids(params)
    return _root({
        "rankings": {"type": "array", "minItems": len(ids),
                     "maxItems": len(ids), "items": _object({
                         "candidate_id": {"type": "integer", "enum": ids},
                         "success": {"type": "boolean"},
                         "score": _unit_interval(),
                         "criteria": _object({
                             name: _unit_interval()
                             for name in ROLLOUT_CRITERIA}),
                         "reason": _text(non_empty=False),
                     })},
    })


def _rollout_ranking_convert(reply: dict, params: dict) -> tuple:
    name = ROLLOUT_RANKING
    by_id = {}
    for index, entry in enumerate(reply["rankings"]):
        candidate_id = int(entry["candidate_id"])
        if candidate_id in by_id:
            _fail(name, ["rankings", index, "candidate_id"],
                  f"candidate {candidate_id} is ranked twice")
        score = float(entry["score"])
        if entry["success"] and score < SUCCESS_MIN_SCORE:
            _fail(name, ["rankings", index, "score"],
                  f"a successful rollout needs score >= {SUCCESS_MIN_SCORE},"
                  f" got {score}")
        if not entry["success"] and score > FAILURE_MAX_SCORE:
            _fail(name, ["rankings", index, "score"],
                  f"a failed rollout needs score <= {FAILURE_MAX_SCORE}, "
                  f"got {score}")
        criteria = entry["criteria"]
        by_id[candidate_id] = RolloutScore(
            candidate_id=candidate_id, success=bool(entry["success"]),
            score=score, reason=entry["reason"],
            **{c: float(criteria[c]) for c in ROLLOUT_CRITERIA})
    # The schema fixed the count and the id set, so every id is present.
    return tuple(by_id[i] for i in _candidate_ids(params))


_register(ROLLOUT_RANKING,
          image_roles=("current scene", "per candidate: keyframe strip",
                       "per candidate: flow image, if any"),
          parameters={"candidate_ids": _REQUIRED},
          build_schema=_rollout_ranking_schema,
          convert=_rollout_ranking_convert)


# --------------------------------------------------------------------------
# rollout_score (legacy)

def _rollout_score_schema(params: dict) -> dict:
    return _root({"confidence": _unit_interval(), "steps_to_goal": _count()})


def _rollout_score_convert(reply: dict, params: dict) -> RolloutProgress:
    return RolloutProgress(confidence=float(reply["confidence"]),
                           steps_to_goal=int(reply["steps_to_goal"]))


_register(ROLLOUT_SCORE,
          image_roles=("current scene", "imagined final frame"),
          parameters={}, build_schema=_rollout_score_schema,
          convert=_rollout_score_convert)


# --------------------------------------------------------------------------
# transition_verification

def _transition_verification_schema(params: dict) -> dict:
    return _root({
        "success": {"type": "boolean"},
        "reason": _text(),
        "failure_mode": {"type": "string",
                         "enum": [m.value for m in FailureMode]},
    })


def _transition_verification_convert(reply: dict, params: dict) -> Verdict:
    mode = FailureMode(reply["failure_mode"])
    if reply["success"] and mode != FailureMode.NONE:
        _fail(TRANSITION_VERIFICATION, ["failure_mode"],
              f'a successful step has failure_mode "none", got '
              f'"{mode.value}"')
    if not reply["success"] and mode == FailureMode.NONE:
        _fail(TRANSITION_VERIFICATION, ["failure_mode"],
              'a failed step needs a failure_mode other than "none"')
    return Verdict(success=bool(reply["success"]), reason=reply["reason"],
                   failure_mode=mode)


_register(TRANSITION_VERIFICATION,
          image_roles=("start", "current (post-execution)",
                       "target (reference video's last frame)"),
          parameters={}, build_schema=_transition_verification_schema,
          convert=_transition_verification_convert)


# --------------------------------------------------------------------------
# recovery_policy

# Finger mentions in a non-prehensile prompt. Bare "index", "middle" and
# "ring" are common words ("the middle of the peg"), so they count only
# with "finger"; aliases map to HAND_FINGERS names (NovaPlan: pinky).
_FINGER_MENTION = re.compile(
    r"\b(thumb|pinky|forefinger|(index|middle|ring|little)[ -]?finger)",
    re.IGNORECASE)


def _mentioned_finger(match: re.Match) -> str:
    word = match.group(1).lower()
    if word == "pinky":
        return "little"
    if word == "forefinger":
        return "index"
    return re.split(r"[ -]?finger", word)[0]


def _recovery_policy_schema(params: dict) -> dict:
    return _root({
        "recovery_mode": {"type": "string",
                          "enum": [m.value for m in RecoveryMode]},
        "recovery_action": _text(),
        "mode_justification": _object({
            "discrepancy_summary": _text(),
            "why_this_mode": _text(),
        }),
        "annotation": _object({
            "enabled": {"type": "boolean"},
            "object_name": _text(non_empty=False, nullable=True),
            "contact_point_definition": _text(non_empty=False,
                                              nullable=True),
            "contact_point_2d": {"type": ["array", "null"],
                                 "items": {"type": "integer", "minimum": 0},
                                 "minItems": 2, "maxItems": 2},
        }),
        "prompt_P": _object({
            "enabled": {"type": "boolean"},
            "title": _text(non_empty=False, nullable=True),
            "text": _text(non_empty=False, nullable=True),
            "contact_finger": {"type": ["string", "null"],
                               "enum": list(HAND_FINGERS) + [None]},
        }),
    })


def _recovery_policy_convert(reply: dict, params: dict) -> RecoveryChoice:
    name = RECOVERY_POLICY
    mode = RecoveryMode(reply["recovery_mode"])
    action_text = reply["recovery_action"].strip()
    justification = reply["mode_justification"]
    reason = (f"{justification['discrepancy_summary'].strip()} "
              f"Why {mode.value}: {justification['why_this_mode'].strip()}")
    # A grasp or non-prehensile recovery must try something new; a retry
    # repeats the step by definition.
    previous = {_normalised(a) for a in params["previous_recovery_actions"]}
    if mode in (RecoveryMode.GRASP, RecoveryMode.NON_PREHENSILE) \
            and _normalised(action_text) in previous:
        _fail(name, ["recovery_action"],
              "repeats a recovery action already tried")
    if mode != RecoveryMode.NON_PREHENSILE:
        # As in NovaPlan, the annotation and prompt_P of other modes are
        # ignored (forced disabled), not held against the reply.
        return RecoveryChoice(mode=mode, prompt=action_text, reason=reason)

    annotation, prompt = reply["annotation"], reply["prompt_P"]
    if not annotation["enabled"]:
        _fail(name, ["annotation", "enabled"],
              "must be true for non_prehensile recovery")
    pixel = annotation["contact_point_2d"]
    if pixel is None:
        _fail(name, ["annotation", "contact_point_2d"],
              "non_prehensile recovery needs one contact pixel [x, y]")
    u, v = int(pixel[0]), int(pixel[1])
    if params["image_size"] is not None:
        width, height = params["image_size"]
        if u >= width:
            _fail(name, ["annotation", "contact_point_2d", 0],
                  f"x = {u} is outside the image (width {width})")
        if v >= height:
            _fail(name, ["annotation", "contact_point_2d", 1],
                  f"y = {v} is outside the image (height {height})")
    if not prompt["enabled"]:
        _fail(name, ["prompt_P", "enabled"],
              "must be true for non_prehensile recovery")
    text = (prompt["text"] or "").strip()
    if not text:
        _fail(name, ["prompt_P", "text"],
              "non_prehensile recovery needs the poke or push prompt")
    finger = prompt["contact_finger"]
    if finger is None:
        _fail(name, ["prompt_P", "contact_finger"],
              f"non_prehensile recovery needs exactly one finger of "
              f"{list(HAND_FINGERS)}")
    others = sorted({_mentioned_finger(m)
                     for m in _FINGER_MENTION.finditer(text)} - {finger})
    if others:
        _fail(name, ["prompt_P", "text"],
              f"names finger(s) {others} but contact_finger is {finger!r}; "
              f"use exactly one finger")
    return RecoveryChoice(mode=mode, prompt=text, contact_pixel=(u, v),
                          contact_finger=finger, reason=reason)


_register(RECOVERY_POLICY,
          image_roles=("current scene", "target of the failed step"),
          parameters={"image_size": None, "previous_recovery_actions": ()},
          build_schema=_recovery_policy_schema,
          convert=_recovery_policy_convert)


# --------------------------------------------------------------------------
# task_complete

def _task_complete_schema(params: dict) -> dict:
    return _root({"task_complete": {"type": "boolean"}, "reason": _text()})


def _task_complete_convert(reply: dict, params: dict) -> TaskCompletion:
    return TaskCompletion(complete=bool(reply["task_complete"]),
                          reason=reply["reason"])


_register(TASK_COMPLETE,
          image_roles=("current scene",), parameters={},
          build_schema=_task_complete_schema,
          convert=_task_complete_convert)

if tuple(_CONTRACTS) != CONTRACT_NAMES:
    raise ImportError(f"contracts registered {tuple(_CONTRACTS)}, but the "
                      f"protocol names {CONTRACT_NAMES}")

# Used by prompt rendering.
PROMPT_CONSTANTS = {
    "verbs": ", ".join(ACTION_VERBS),
    "finish_text": FINISH_ACTION_TEXT,
    "finish_object": FINISH_TRACK_OBJECT,
    "fingers": ", ".join(HAND_FINGERS),
    "success_min_score": SUCCESS_MIN_SCORE,
    "failure_max_score": FAILURE_MAX_SCORE,
}
