"""The vision-language model (VLM) role: its protocol and reply types.

NovaPlan asks one VLM to reason at every level of the loop. Each question is
a *contract*: a prompt, a JSON reply schema and a conversion of the reply to
typed values. The method names are the contract names of the public NovaPlan
code (`novaplan/vlm_prompts.py`, `PROMPT_REGISTRY`), so logs, run
directories and docs use one name per concept:

  task_structure           coupled? needs exploration? -> greedy/strategic
  action_proposal          N candidate sub-goals (Action) from the scene
  video_prompt_extension   a scene-grounded prompt for the video model
  rollout_ranking          per-criterion scores of N candidate rollouts
  rollout_score            legacy: confidence and steps to the goal
  transition_verification  start, post-execution, target -> Verdict
  recovery_policy          retry | grasp | non_prehensile | replan
  task_complete            is the goal reached? (NovaPlan folds this into
                           task_structure's horizon 0; we ask it explicitly)

Every method takes plain values (text, `Action`, `Observation` or an RGB
array) and returns typed values, so an implementation may be a remote chat
model (`openai_client.py`) or an embedded geometric reasoner that reads the
Observation's depth and intrinsics directly. A method never returns a
made-up default: when the model fails to give a valid reply it raises
`VlmCallError`, and the planner decides what a failed call means (e.g. a
verification that cannot be read fails closed).
"""

import dataclasses as dc
import enum
import json
import typing
from typing import Protocol, Sequence

import numpy as np

from novaplan_drake.types import (
    Action,
    GeneratedVideo,
    Observation,
    RecoveryChoice,
    Verdict,
)

# The contract names, in the order of the method's loop.
TASK_STRUCTURE = "task_structure"
ACTION_PROPOSAL = "action_proposal"
VIDEO_PROMPT_EXTENSION = "video_prompt_extension"
ROLLOUT_RANKING = "rollout_ranking"
ROLLOUT_SCORE = "rollout_score"
TRANSITION_VERIFICATION = "transition_verification"
RECOVERY_POLICY = "recovery_policy"
TASK_COMPLETE = "task_complete"
CONTRACT_NAMES = (TASK_STRUCTURE, ACTION_PROPOSAL, VIDEO_PROMPT_EXTENSION,
                  ROLLOUT_RANKING, ROLLOUT_SCORE, TRANSITION_VERIFICATION,
                  RECOVERY_POLICY, TASK_COMPLETE)

# What a VLM may be shown: a real frame with its geometry (an embedded
# reasoner can use the depth) or a bare H x W x 3 uint8 image (e.g. the last
# frame of a generated video).
ImageLike = typing.Union[Observation, np.ndarray]


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def as_rgb(image: ImageLike, name: str = "image") -> np.ndarray:
    """The H x W x 3 uint8 pixels of an Observation or an RGB array."""
    rgb = image.rgb if isinstance(image, Observation) else image
    if not (isinstance(rgb, np.ndarray) and rgb.ndim == 3
            and rgb.shape[2] == 3 and rgb.dtype == np.uint8):
        shape = getattr(rgb, "shape", None)
        dtype = getattr(rgb, "dtype", type(rgb).__name__)
        raise ValueError(f"{name} must be an Observation or an HxWx3 uint8 "
                         f"array, got shape {shape} dtype {dtype}")
    return rgb


class VlmReplyError(ValueError):
    """A model reply that is not valid for its contract.

    `json_path` points at the offending field in JSONPath form
    (`$.proposals[1].track_object`; `$` for the whole reply) so that a log,
    a test or a repair prompt can say exactly what was wrong. `errors` holds
    every (json_path, reason) found, the first being the one reported.
    """

    def __init__(self, contract_name: str, json_path: str, reason: str,
                 errors: Sequence[tuple[str, str]] = ()):
        self.contract_name = contract_name
        self.json_path = json_path
        self.reason = reason
        self.errors = tuple(errors) or ((json_path, reason),)
        super().__init__(f"{contract_name}: {json_path}: {reason}")


class VlmCallError(RuntimeError):
    """A VLM call that produced no valid reply (after its retries).

    It carries the contract, how many model replies were tried (`attempts`)
    and, when the last reply was off-schema, that `last_error`. Messages
    never contain credentials or image data.
    """

    def __init__(self, contract_name: str, reason: str, attempts: int = 0,
                 last_error: VlmReplyError | None = None):
        self.contract_name = contract_name
        self.reason = reason
        self.attempts = attempts
        self.last_error = last_error
        message = (f"{contract_name}: VLM call failed after {attempts} "
                   f"model repl{'y' if attempts == 1 else 'ies'}: {reason}")
        if last_error is not None and str(last_error) not in reason:
            message += f" (last validation error: {last_error})"
        super().__init__(message)


class PlanningMode(str, enum.Enum):
    """How far ahead the planner searches (DESIGN.md section 6).

    NovaPlan's code calls greedy execution "reactive".
    """

    GREEDY = "greedy"  # h = 1: act, look, act again (search, hidden state)
    STRATEGIC = "strategic"  # h > 1: beam search over text plans


@dc.dataclass(frozen=True)
class Subtask:
    """One entry of the task decomposition."""

    index: int
    description: str
    target_object: str


@dc.dataclass(frozen=True)
class TaskStructure:
    """The reply of `task_structure`, with the planning decision derived.

    `is_coupled` is derived, as in NovaPlan, from a non-empty
    `ordering_dependencies` (the model's own flag is kept as
    `reported_is_coupled`): sharing a container is not coupling, an order
    that matters is. The planning mode is strategic only when the task is
    coupled and may be planned in advance; a task that needs exploration
    (hidden state) is planned greedily. `horizon` is 0 when the task is
    complete, 1 in greedy mode, and the model's horizon clamped to the
    configured bounds in strategic mode.
    """

    planning_mode: PlanningMode
    horizon: int
    is_coupled: bool
    plan_in_advance_allowed: bool
    subtasks: tuple = ()  # Subtask
    ordering_dependencies: tuple = ()  # str
    relevant_objects: tuple = ()  # str
    completed_subtasks: tuple = ()  # str
    pending_subtasks: tuple = ()  # str
    reported_is_coupled: bool = False
    reported_horizon: int = 0
    coupling_reason: str = ""
    reasoning: str = ""

    def __post_init__(self):
        object.__setattr__(self, "planning_mode",
                           PlanningMode(self.planning_mode))
        _require(self.horizon >= 0,
                 f"TaskStructure.horizon must be >= 0, got {self.horizon}")

    @property
    def needs_exploration(self) -> bool:
        """The outcome depends on what is not yet seen (search, drawers)."""
        return not self.plan_in_advance_allowed

    @property
    def task_complete(self) -> bool:
        return self.horizon == 0


# The verbs an Action proposed by a VLM may carry (types.Action lists the
# first eight); "finish" marks NovaPlan's "FINISH: Hold position" reply.
ACTION_VERBS = ("pick_place", "push", "poke", "open", "close", "pour",
                "insert", "hang", "finish")
FINISH_ACTION_TEXT = "FINISH: Hold position"
FINISH_TRACK_OBJECT = "none"


def is_finish_action(action: Action) -> bool:
    """True for the proposal that says the task is complete."""
    return (action.verb == "finish"
            or action.text.strip().upper().startswith("FINISH"))


@dc.dataclass(frozen=True)
class ActionProposals:
    """The reply of `action_proposal`: exactly N candidate sub-goals.

    Either every proposal is the finish action (the task is complete) or
    none is; a reply mixing them is rejected as ambiguous.
    """

    proposals: tuple  # Action
    reasonings: tuple = ()  # str, one per proposal
    phase: str = ""
    dependency_analysis: str = ""
    valid_objects: tuple = ()  # str

    def __post_init__(self):
        _require(len(self.proposals) > 0,
                 "ActionProposals.proposals must not be empty")
        _require(all(isinstance(a, Action) for a in self.proposals),
                 "ActionProposals.proposals must hold Action values")

    @property
    def task_complete(self) -> bool:
        return all(is_finish_action(a) for a in self.proposals)

    @property
    def constraint_context(self) -> str:
        """What later proposals must respect, as deterministic JSON.

        NovaPlan carries the same three fields from one proposal call to the
        next so that a beam keeps its own dependency analysis.
        """
        return json.dumps({"dependency_analysis": self.dependency_analysis,
                           "phase": self.phase,
                           "valid_objects": list(self.valid_objects)},
                          sort_keys=True)


@dc.dataclass(frozen=True)
class RolloutCandidate:
    """One generated rollout offered to `rollout_ranking`.

    `candidate_id` is the label the VLM sees (NovaPlan's grid label id);
    `flow_image` optionally visualises the 2D tracks of the moving points.
    """

    candidate_id: int
    video: GeneratedVideo
    flow_image: np.ndarray | None = None

    def __post_init__(self):
        _require(isinstance(self.candidate_id, int)
                 and self.candidate_id >= 0,
                 f"RolloutCandidate.candidate_id must be an int >= 0, got "
                 f"{self.candidate_id!r}")
        if self.flow_image is not None:
            as_rgb(self.flow_image, "RolloutCandidate.flow_image")


# The ranking criteria of the method, in the paper's order.
ROLLOUT_CRITERIA = ("correct_object_moved", "physically_plausible",
                    "flow_matches_action", "final_frame_matches_subgoal")


@dc.dataclass(frozen=True)
class RolloutScore:
    """One candidate's entry of `rollout_ranking`, all scores in [0, 1].

    `score` is the total the planner ranks by; the criteria explain it.
    As in NovaPlan, success implies score >= 0.3 and failure score <= 0.2,
    so a failed rollout never outranks a successful one.
    """

    candidate_id: int
    success: bool
    score: float
    correct_object_moved: float
    physically_plausible: float  # no telekinesis, warping, teleporting
    flow_matches_action: float
    final_frame_matches_subgoal: float
    reason: str = ""

    def __post_init__(self):
        for name in ("score",) + ROLLOUT_CRITERIA:
            value = getattr(self, name)
            _require(0.0 <= value <= 1.0,
                     f"RolloutScore.{name} must be in [0, 1], got {value}")

    @property
    def total(self) -> float:
        return self.score

    def criteria(self) -> dict:
        return {name: getattr(self, name) for name in ROLLOUT_CRITERIA}


@dc.dataclass(frozen=True)
class RolloutProgress:
    """The reply of the legacy `rollout_score` contract."""

    confidence: float  # [0, 1] that the imagined state leads to the goal
    steps_to_goal: int  # actions still needed after it (0: complete)

    def __post_init__(self):
        _require(0.0 <= self.confidence <= 1.0,
                 f"RolloutProgress.confidence must be in [0, 1], got "
                 f"{self.confidence}")
        _require(self.steps_to_goal >= 0,
                 f"RolloutProgress.steps_to_goal must be >= 0, got "
                 f"{self.steps_to_goal}")


@dc.dataclass(frozen=True)
class TaskCompletion:
    """The reply of `task_complete`."""

    complete: bool
    reason: str = ""


@typing.runtime_checkable
class VisionLanguageModel(Protocol):
    """The VLM role. Every method raises VlmCallError when it gets no valid
    reply; none returns a default in its place.

    `history` is the sequence of actions already executed on the real
    robot, oldest first.
    """

    def task_structure(self, goal: str, observation: ImageLike,
                       history: Sequence[Action] = (), *,
                       horizon_bounds: tuple[int, int] = (1, 8)
                       ) -> TaskStructure:
        """Decide greedy or strategic planning and the horizon.

        A strategic horizon is clamped to `horizon_bounds` (NovaPlan's
        --horizon_count_min / --horizon_count_max).
        """
        ...

    def action_proposal(self, goal: str, observation: ImageLike, *,
                        num_proposals: int,
                        history: Sequence[Action] = (),
                        planned_actions: Sequence[Action] = (),
                        horizon: int = 1,
                        constraint_context: str = "") -> ActionProposals:
        """Propose exactly `num_proposals` candidate next sub-goals.

        `observation` is the current real frame or, inside a beam, the
        final frame imagined after `planned_actions` (not yet executed).
        `constraint_context` is a previous reply's `constraint_context`.
        """
        ...

    def video_prompt_extension(self, action: Action,
                               observation: ImageLike, *,
                               video_backend: str = "") -> str:
        """A video-model prompt that depicts `action` in this scene.

        The language follows the video backend ("wan": Chinese, otherwise
        English), as in NovaPlan.
        """
        ...

    def rollout_ranking(self, goal: str, action: Action,
                        observation: ImageLike,
                        candidates: Sequence[RolloutCandidate]
                        ) -> tuple[RolloutScore, ...]:
        """Score every candidate rollout; one entry per candidate, in the
        order the candidates were given."""
        ...

    def rollout_score(self, goal: str, actions: Sequence[Action],
                      observation: ImageLike,
                      final_image: ImageLike) -> RolloutProgress:
        """How promising the state imagined after `actions` is (the steps
        executed so far, then the planned ones; `observation` is the
        current image)."""
        ...

    def transition_verification(self, action: Action, start: ImageLike,
                                current: ImageLike,
                                target: ImageLike) -> Verdict:
        """Judge one executed step from the start, post-execution and
        target (reference video's last frame) images."""
        ...

    def recovery_policy(self, goal: str, action: Action,
                        current: ImageLike, target: ImageLike,
                        verdict: Verdict, *,
                        previous_recovery_actions: Sequence[str] = (),
                        history: Sequence[Action] = ()) -> RecoveryChoice:
        """Choose how to recover from a failed step.

        A non-prehensile choice carries one contact pixel (u, v) in
        `current`'s pixel coordinates and one finger of HAND_FINGERS; grasp
        recovery targets `target` with a first-last-frame video.
        """
        ...

    def task_complete(self, goal: str, observation: ImageLike,
                      history: Sequence[Action] = ()) -> TaskCompletion:
        """Whether the goal is reached in the current scene."""
        ...
