"""The vision-language model (VLM) role of NovaPlan.

- protocol.py: `VisionLanguageModel`, one method per NovaPlan prompt
  contract, with its reply types and errors;
- contracts.py: the prompts, the strict JSON reply schemas and
  `parse_reply`, the only way model text becomes data;
- openai_client.py: `OpenAiCompatibleVlm`, the protocol over an
  OpenAI-compatible chat-completions server;
- embedded.py: `EmbeddedVlm`, a geometric reasoner that answers every
  contract from the RGB-D image alone (CPU, no weights), built on
  scene_graph.py (perception), instructions.py (the task grammar),
  task_state.py (progress and next steps) and rollout_analysis.py
  (judging rollouts from their frames);
- prompts/: the prompt data files, versioned (manifest.yaml).

The scenario layer builds a backend with `make_vlm(VlmConfig(...))`.
"""

import dataclasses as dc

from novaplan_drake.backends.vlm.contracts import (
    PROMPT_CONTRACT_VERSION,
    extract_json_object,
    get_contract,
    parse_reply,
    render_prompt,
    reply_schema,
    validate_reply,
)
from novaplan_drake.backends.vlm.embedded import (
    EmbeddedVlm,
    EmbeddedVlmConfig,
)
from novaplan_drake.backends.vlm.instructions import (
    InstructionParseError,
    parse_instruction,
)
from novaplan_drake.backends.vlm.openai_client import (
    OpenAiCompatibleVlm,
    OpenAiVlmConfig,
)
from novaplan_drake.backends.vlm.protocol import (
    ACTION_VERBS,
    CONTRACT_NAMES,
    ROLLOUT_CRITERIA,
    ActionProposals,
    ImageLike,
    PlanningMode,
    RolloutCandidate,
    RolloutProgress,
    RolloutScore,
    Subtask,
    TaskCompletion,
    TaskStructure,
    VisionLanguageModel,
    VlmCallError,
    VlmReplyError,
    is_finish_action,
)

# The backend names a scenario may choose.
VLM_BACKENDS = ("openai", "embedded")


@dc.dataclass
class VlmConfig:
    """Which VLM backend serves the scenario, and its settings."""

    # "openai": an OpenAI-compatible chat server (see `openai`);
    # "embedded": the geometric reasoner (CPU, no weights; see `embedded`).
    backend: str = "openai"

    # Settings of the "openai" backend.
    openai: OpenAiVlmConfig = dc.field(default_factory=OpenAiVlmConfig)

    # Settings of the "embedded" backend.
    embedded: EmbeddedVlmConfig = dc.field(default_factory=EmbeddedVlmConfig)


def make_vlm(config: VlmConfig) -> VisionLanguageModel:
    """The VisionLanguageModel that `config` names."""
    if config.backend == "openai":
        return OpenAiCompatibleVlm(config.openai)
    if config.backend == "embedded":
        return EmbeddedVlm(config.embedded)
    raise ValueError(f"Unknown VlmConfig.backend {config.backend!r}; "
                     f"expected one of {VLM_BACKENDS}")


__all__ = [
    "ACTION_VERBS", "CONTRACT_NAMES", "PROMPT_CONTRACT_VERSION",
    "ROLLOUT_CRITERIA", "VLM_BACKENDS", "ActionProposals", "EmbeddedVlm",
    "EmbeddedVlmConfig", "ImageLike", "InstructionParseError",
    "OpenAiCompatibleVlm", "OpenAiVlmConfig", "PlanningMode",
    "RolloutCandidate", "RolloutProgress", "RolloutScore", "Subtask",
    "TaskCompletion", "TaskStructure", "VisionLanguageModel", "VlmCallError",
    "VlmConfig", "VlmReplyError", "extract_json_object", "get_contract",
    "is_finish_action", "make_vlm", "parse_instruction", "parse_reply",
    "render_prompt",
    "reply_schema", "validate_reply",
]
