"""A VisionLanguageModel served by an OpenAI-compatible chat API.

`OpenAiCompatibleVlm` speaks the chat-completions protocol
(POST {base_url}/chat/completions) over httpx, so it serves OpenAI itself
and the local servers that copy its API (vLLM, llama.cpp, Ollama, ...).
Per contract call it:

- renders the contract's prompt and sends the images inline as base64 PNG
  data URLs, downscaled so their longer side is at most `image_max_side`;
- asks for the reply schema as `response_format` (json_schema); a server
  that rejects that with a 400 mentioning response_format is asked once
  more with the schema written into the system prompt instead, and the
  client remembers not to send it again;
- retries 429 and 5xx answers and transport errors up to `max_retries`
  times with exponential backoff, honouring Retry-After (bounded by
  `backoff_max_s`);
- validates the reply with contracts.parse_reply; an off-schema,
  unparsable or truncated (finish_reason "length") reply gets ONE repair
  turn (the bad reply, then a user message with the validation error and
  the schema); a second bad reply raises VlmCallError. Nothing is
  defaulted.

The API key is read only from the environment variable named by
`api_key_env`, on every request; it is never stored in the config, logged,
or put in an exception message (server error text is scrubbed of it too).
The base URL is the scenario's `base_url` unless the environment variable
named by `base_url_env` is set. One log line per call records the
contract, model, latency, attempts and token usage, never the key or the
images.

Each contract may use its own model and reasoning effort (`models`,
`reasoning_efforts`, keyed by contract name; `model` and
`reasoning_effort` otherwise), as NovaPlan runs separate models for the
horizon (task_structure), verification (transition_verification) and
recovery (recovery_policy) calls.
"""

import base64
import copy
import dataclasses as dc
import email.utils
import logging
import math
import os
import time
from typing import Optional, Sequence

import cv2
import httpx
import numpy as np

from novaplan_drake.backends.vlm.contracts import (
    extract_json_object,
    format_actions,
    json_instructions,
    parse_reply,
    prompt_language,
    render_prompt,
    repair_message,
    reply_schema,
    sendable_schema,
)
from novaplan_drake.backends.vlm.protocol import (
    ACTION_PROPOSAL,
    CONTRACT_NAMES,
    RECOVERY_POLICY,
    ROLLOUT_RANKING,
    ROLLOUT_SCORE,
    TASK_COMPLETE,
    TASK_STRUCTURE,
    TRANSITION_VERIFICATION,
    VIDEO_PROMPT_EXTENSION,
    ActionProposals,
    ImageLike,
    RolloutCandidate,
    RolloutProgress,
    RolloutScore,
    TaskCompletion,
    TaskStructure,
    VlmCallError,
    VlmReplyError,
    as_rgb,
)
from novaplan_drake.types import Action, RecoveryChoice, Verdict

_logger = logging.getLogger("novaplan_drake.backends.vlm")

# The HTTP answers worth asking again: rate limits and server trouble.
_RETRYABLE_STATUS = frozenset({408, 409, 429})

# How much of a server's error text goes into an exception message.
_ERROR_EXCERPT_CHARS = 300


@dc.dataclass
class OpenAiVlmConfig:
    """How to reach an OpenAI-compatible chat-completions server.

    Loadable with pydrake's yaml_load_typed like the other scenario
    configs. It holds the *name* of the environment variable with the key,
    never the key.
    """

    # The API root; the client posts to {base_url}/chat/completions.
    base_url: str = "https://api.openai.com/v1"

    # The environment variable that, when set and not empty, replaces
    # base_url (e.g. a local server for one run); "" to ignore the
    # environment.
    base_url_env: str = "NOVAPLAN_VLM_BASE_URL"

    # NovaPlan's default model (NOVAPLAN_VLM_MODEL / OPENAI_MODEL there).
    model: str = "gpt-5.6"

    # Per-contract models, by contract name (protocol.CONTRACT_NAMES), e.g.
    # {task_structure: ..., transition_verification: ...,
    # recovery_policy: ...}; a contract not named uses `model`.
    models: dict[str, str] = dc.field(default_factory=dict)

    # The environment variable that holds the API key; "" for a local
    # server that needs no key (no Authorization header is sent then).
    api_key_env: str = "OPENAI_API_KEY"

    # Seconds without progress (connect, send, or receive) before a request
    # fails with a timeout.
    timeout_s: float = 120.0

    # Re-sends after a 429, a 5xx or a transport error (not a timeout,
    # unless retry_on_timeout), with backoff_initial_s * 2^k between them;
    # a server's Retry-After takes precedence. Waits are capped at
    # backoff_max_s so a hostile Retry-After cannot stall the planner.
    max_retries: int = 3
    backoff_initial_s: float = 1.0
    backoff_max_s: float = 30.0
    retry_on_timeout: bool = False

    # Sampling. None leaves the server's default (reasoning models reject
    # any temperature but their own).
    temperature: Optional[float] = None
    max_tokens: int = 4096
    # OpenAI's newer models take "max_completion_tokens"; some local
    # servers only know "max_tokens".
    max_tokens_field: str = "max_completion_tokens"
    # NovaPlan sets a reasoning effort per contract; None sends none.
    # `reasoning_efforts` overrides it per contract name.
    reasoning_effort: Optional[str] = None
    reasoning_efforts: dict[str, str] = dc.field(default_factory=dict)

    # Images: the OpenAI "detail" hint and the longer side, in pixels, to
    # which images are downscaled before sending (0: never downscale).
    image_detail: str = "auto"
    image_max_side: int = 1024
    # Keyframes per candidate in the rollout_ranking strip (the last is
    # always the final frame).
    rollout_keyframes: int = 3

    # Ask for the schema as response_format json_schema; servers that
    # reject it fall back to instructions in the prompt.
    use_json_schema_response_format: bool = True
    json_schema_strict: bool = True

    # Let httpx read proxy settings (HTTPS_PROXY, ...) from the environment.
    trust_env: bool = True

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        checks = [
            (bool(self.base_url.strip()), "base_url must not be empty"),
            (bool(self.model.strip()), "model must not be empty"),
            (self.timeout_s > 0, f"timeout_s must be > 0, got "
                                 f"{self.timeout_s}"),
            (self.max_retries >= 0, f"max_retries must be >= 0, got "
                                    f"{self.max_retries}"),
            (self.backoff_initial_s >= 0 and self.backoff_max_s >= 0,
             "backoff_initial_s and backoff_max_s must be >= 0"),
            (self.max_tokens > 0, f"max_tokens must be > 0, got "
                                  f"{self.max_tokens}"),
            (self.max_tokens_field in ("max_tokens",
                                       "max_completion_tokens"),
             f"max_tokens_field must be 'max_tokens' or "
             f"'max_completion_tokens', got {self.max_tokens_field!r}"),
            (self.image_detail in ("auto", "low", "high"),
             f"image_detail must be auto, low or high, got "
             f"{self.image_detail!r}"),
            (self.image_max_side >= 0, f"image_max_side must be >= 0, got "
                                       f"{self.image_max_side}"),
            (self.rollout_keyframes >= 1, f"rollout_keyframes must be >= 1,"
                                          f" got {self.rollout_keyframes}"),
        ]
        for field_name in ("models", "reasoning_efforts"):
            mapping = getattr(self, field_name)
            unknown = sorted(set(mapping) - set(CONTRACT_NAMES))
            checks.append((not unknown,
                           f"{field_name} names unknown contract(s) "
                           f"{unknown}; expected some of "
                           f"{list(CONTRACT_NAMES)}"))
        checks.append((all(isinstance(m, str) and m.strip()
                           for m in self.models.values()),
                       "models must map contracts to non-empty names"))
        for ok, message in checks:
            if not ok:
                raise ValueError(f"OpenAiVlmConfig.{message}")

    def model_for(self, contract_name: str) -> str:
        """The model that answers a contract."""
        return self.models.get(contract_name, self.model)

    def reasoning_effort_for(self, contract_name: str) -> Optional[str]:
        return self.reasoning_efforts.get(contract_name,
                                          self.reasoning_effort)

    def resolved_base_url(self) -> str:
        """base_url, or the environment's when base_url_env is set."""
        if self.base_url_env:
            from_environment = os.environ.get(self.base_url_env, "").strip()
            if from_environment:
                return from_environment
        return self.base_url


def downscaled_size(width: int, height: int, max_side: int = 0
                    ) -> tuple[int, int]:
    """The (width, height) of an image whose longer side is cut to
    `max_side` (0: unchanged), aspect kept; never larger."""
    if not max_side or max(width, height) <= max_side:
        return width, height
    scale = max_side / max(width, height)
    return (max(1, int(round(width * scale))),
            max(1, int(round(height * scale))))


def encode_png_data_url(rgb: np.ndarray, max_side: int = 0
                        ) -> tuple[str, tuple[int, int]]:
    """An RGB image as a data:image/png;base64 URL, and its sent size.

    Downscaled (area averaging, aspect kept) so that the longer side is at
    most `max_side`; never upscaled. Returns (url, (width, height)).
    """
    rgb = as_rgb(rgb)
    height, width = rgb.shape[:2]
    width, height = downscaled_size(width, height, max_side)
    if (width, height) != (rgb.shape[1], rgb.shape[0]):
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError("encode_png_data_url: PNG encoding failed")
    url = "data:image/png;base64," + base64.b64encode(png.tobytes()).decode(
        "ascii")
    return url, (width, height)


def keyframe_strip(frames: np.ndarray, count: int) -> np.ndarray:
    """`count` evenly spaced frames side by side, the last frame last."""
    num_frames = frames.shape[0]
    indices = np.unique(np.linspace(0, num_frames - 1, count).round()
                        .astype(int))
    return np.ascontiguousarray(np.concatenate(list(frames[indices]),
                                               axis=1))


@dc.dataclass
class _CallStats:
    attempts: int = 0  # model replies obtained
    http_requests: int = 0
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    total_tokens: int | None = None

    def add_usage(self, usage) -> None:
        if not isinstance(usage, dict):
            return
        for name in ("prompt_tokens", "completion_tokens", "total_tokens"):
            value = usage.get(name)
            if isinstance(value, int) and not isinstance(value, bool):
                setattr(self, name, (getattr(self, name) or 0) + value)


class OpenAiCompatibleVlm:
    """The VisionLanguageModel protocol over a chat-completions server.

    Thread-safe for concurrent calls (httpx.Client is). Close it, or use it
    as a context manager, to release the connection pool.
    """

    def __init__(self, config: OpenAiVlmConfig | None = None, *,
                 transport: httpx.BaseTransport | None = None):
        # A private copy: a caller mutating its config cannot change a
        # client mid-run.
        self._config = copy.deepcopy(config or OpenAiVlmConfig())
        self._config.validate()
        if self._config.api_key_env and \
                not os.environ.get(self._config.api_key_env):
            raise ValueError(
                f"OpenAiCompatibleVlm: the environment variable "
                f"{self._config.api_key_env!r} that should hold the API key "
                f"is not set (set api_key_env to '' for a server that needs "
                f"no key)")
        self._base_url = self._config.resolved_base_url()
        self._url = self._base_url.rstrip("/") + "/chat/completions"
        # The validated JSON object of the last reply, per contract.
        self._last_replies = {}
        self._http = httpx.Client(
            timeout=httpx.Timeout(self._config.timeout_s),
            trust_env=self._config.trust_env, transport=transport)
        self._response_format_enabled = \
            self._config.use_json_schema_response_format
        # Indirection so that tests could skip real waiting.
        self._sleep = time.sleep

    def __repr__(self) -> str:
        # The config holds no secret; the key is never an attribute.
        return (f"OpenAiCompatibleVlm(base_url={self._base_url!r}, "
                f"model={self._config.model!r}, "
                f"models={dict(self._config.models)!r})")

    @property
    def config(self) -> OpenAiVlmConfig:
        return copy.deepcopy(self._config)

    @property
    def base_url(self) -> str:
        return self._base_url

    def model_for(self, contract_name: str) -> str:
        """The model this client asks for a contract."""
        return self._config.model_for(contract_name)

    def last_reply(self, contract_name: str) -> dict | None:
        """The validated JSON object of the last reply for a contract
        (None before the first valid one)."""
        reply = self._last_replies.get(contract_name)
        return copy.deepcopy(reply) if reply is not None else None

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()

    # ----------------------------------------------------------------------
    # The protocol.

    def task_structure(self, goal: str, observation: ImageLike,
                       history: Sequence[Action] = (), *,
                       horizon_bounds: tuple[int, int] = (1, 8)
                       ) -> TaskStructure:
        return self._call(
            TASK_STRUCTURE,
            fields=dict(goal=goal, history=format_actions(history)),
            images=[("current scene", as_rgb(observation, "observation"))],
            params=dict(horizon_min=horizon_bounds[0],
                        horizon_max=horizon_bounds[1]))

    def action_proposal(self, goal: str, observation: ImageLike, *,
                        num_proposals: int,
                        history: Sequence[Action] = (),
                        planned_actions: Sequence[Action] = (),
                        horizon: int = 1,
                        constraint_context: str = "") -> ActionProposals:
        return self._call(
            ACTION_PROPOSAL,
            fields=dict(goal=goal, history=format_actions(history),
                        planned_actions=format_actions(planned_actions),
                        horizon=horizon, num_proposals=num_proposals,
                        constraint_context=constraint_context or "(none)"),
            images=[("current scene", as_rgb(observation, "observation"))],
            params=dict(num_proposals=num_proposals))

    def video_prompt_extension(self, action: Action,
                               observation: ImageLike, *,
                               video_backend: str = "") -> str:
        language = prompt_language(video_backend)
        return self._call(
            VIDEO_PROMPT_EXTENSION,
            fields=dict(action=action.text, track_object=action.track_object,
                        language=language),
            images=[("first frame", as_rgb(observation, "observation"))],
            params=dict(language=language))

    def rollout_ranking(self, goal: str, action: Action,
                        observation: ImageLike,
                        candidates: Sequence[RolloutCandidate]
                        ) -> tuple[RolloutScore, ...]:
        ids = [c.candidate_id for c in candidates]
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"rollout_ranking: need at least one candidate "
                             f"and distinct candidate ids, got {ids}")
        images = [("current scene", as_rgb(observation, "observation"))]
        for candidate in candidates:
            images.append((f"candidate {candidate.candidate_id}, keyframes "
                           f"left to right",
                           keyframe_strip(candidate.video.frames,
                                          self._config.rollout_keyframes)))
            if candidate.flow_image is not None:
                images.append((f"candidate {candidate.candidate_id}, flow "
                               f"image", as_rgb(candidate.flow_image)))
        return self._call(
            ROLLOUT_RANKING,
            fields=dict(goal=goal, action=action.text,
                        track_object=action.track_object,
                        candidate_ids=", ".join(str(i) for i in ids)),
            images=images, params=dict(candidate_ids=ids))

    def rollout_score(self, goal: str, actions: Sequence[Action],
                      observation: ImageLike,
                      final_image: ImageLike) -> RolloutProgress:
        return self._call(
            ROLLOUT_SCORE,
            fields=dict(goal=goal, actions=format_actions(actions)),
            images=[("current scene", as_rgb(observation, "observation")),
                    ("imagined final frame",
                     as_rgb(final_image, "final_image"))],
            params={})

    def transition_verification(self, action: Action, start: ImageLike,
                                current: ImageLike,
                                target: ImageLike) -> Verdict:
        return self._call(
            TRANSITION_VERIFICATION,
            fields=dict(action=action.text, track_object=action.track_object),
            images=[("start", as_rgb(start, "start")),
                    ("current", as_rgb(current, "current")),
                    ("target", as_rgb(target, "target"))],
            params={})

    def recovery_policy(self, goal: str, action: Action,
                        current: ImageLike, target: ImageLike,
                        verdict: Verdict, *,
                        previous_recovery_actions: Sequence[str] = (),
                        history: Sequence[Action] = ()) -> RecoveryChoice:
        current_rgb = as_rgb(current, "current")
        # The model points in the image it sees, which may be downscaled;
        # the contact pixel is mapped back to `current`'s resolution.
        height, width = current_rgb.shape[:2]
        sent_width, sent_height = downscaled_size(
            width, height, self._config.image_max_side)
        choice = self._call(
            RECOVERY_POLICY,
            fields=dict(goal=goal, action=action.text,
                        track_object=action.track_object,
                        history=format_actions(history),
                        failure_mode=verdict.failure_mode.value,
                        failure_reason=verdict.reason,
                        previous_recovery_actions=format_actions(
                            previous_recovery_actions),
                        width=sent_width, height=sent_height),
            images=[("current scene", current_rgb),
                    ("target", as_rgb(target, "target"))],
            params=dict(image_size=(sent_width, sent_height),
                        previous_recovery_actions=tuple(
                            previous_recovery_actions)))
        if choice.contact_pixel is None:
            return choice
        u, v = choice.contact_pixel
        # Pixel centres map to pixel centres.
        u = min(width - 1, int(math.floor((u + 0.5) * width / sent_width)))
        v = min(height - 1,
                int(math.floor((v + 0.5) * height / sent_height)))
        return dc.replace(choice, contact_pixel=(u, v))

    def task_complete(self, goal: str, observation: ImageLike,
                      history: Sequence[Action] = ()) -> TaskCompletion:
        return self._call(
            TASK_COMPLETE,
            fields=dict(goal=goal, history=format_actions(history)),
            images=[("current scene", as_rgb(observation, "observation"))],
            params={})

    # ----------------------------------------------------------------------
    # One contract call: prompt, reply, at most one repair.

    def _call(self, contract_name: str, *, fields: dict, images: list,
              params: dict):
        started = time.monotonic()
        stats = _CallStats()
        try:
            value = self._call_with_repair(contract_name, fields, images,
                                           params, stats)
        except VlmCallError as error:
            self._log_call(contract_name, started, stats, "failed",
                           str(error))
            raise
        self._log_call(contract_name, started, stats, "ok")
        return value

    def _call_with_repair(self, contract_name, fields, images, params,
                          stats):
        system, user = render_prompt(contract_name, **fields)
        schema = reply_schema(contract_name, **params)
        content = [{"type": "text", "text": user}]
        for number, (label, rgb) in enumerate(images, start=1):
            url, _ = encode_png_data_url(rgb, self._config.image_max_side)
            content.append({"type": "text", "text": f"Image {number}: "
                                                    f"{label}"})
            content.append({"type": "image_url", "image_url": {
                "url": url, "detail": self._config.image_detail}})
        repair_turns = []
        last_error = None
        for _ in range(2):  # The first reply, then one repair.
            text, finish_reason, refusal = self._complete(
                contract_name, system, content, repair_turns, schema, stats,
                last_error)
            stats.attempts += 1
            try:
                if refusal:
                    raise VlmReplyError(contract_name, "$",
                                        f"the model refused: "
                                        f"{refusal[:200]}")
                if finish_reason == "length":
                    raise VlmReplyError(
                        contract_name, "$",
                        "the reply was cut off at the token limit "
                        "(finish_reason 'length'); answer more briefly")
                value = parse_reply(contract_name, text, **params)
                self._last_replies[contract_name] = extract_json_object(
                    text, contract_name)
                return value
            except VlmReplyError as error:
                last_error = error
                repair_turns = [
                    {"role": "assistant", "content": text},
                    {"role": "user", "content": repair_message(error,
                                                               schema)}]
        raise self._error(contract_name, "no valid reply after one repair",
                          stats, last_error)

    def _request_body(self, contract_name, system, content, repair_turns,
                      schema, use_response_format) -> dict:
        if not use_response_format:
            system = system + "\n" + json_instructions(schema)
        body = {
            "model": self._config.model_for(contract_name),
            "messages": [{"role": "system", "content": system},
                         {"role": "user", "content": content}]
            + repair_turns,
            self._config.max_tokens_field: self._config.max_tokens,
        }
        if use_response_format:
            body["response_format"] = {"type": "json_schema", "json_schema": {
                "name": contract_name, "schema": sendable_schema(schema),
                "strict": self._config.json_schema_strict}}
        if self._config.temperature is not None:
            body["temperature"] = self._config.temperature
        effort = self._config.reasoning_effort_for(contract_name)
        if effort is not None:
            body["reasoning_effort"] = effort
        return body

    # ----------------------------------------------------------------------
    # One model reply: HTTP, retries, response_format fallback.

    def _complete(self, contract_name, system, content, repair_turns,
                  schema, stats, last_error):
        """(text, finish_reason, refusal) of one chat completion."""
        config = self._config
        fell_back = False
        retries = 0
        while True:
            use_response_format = self._response_format_enabled
            body = self._request_body(contract_name, system, content,
                                      repair_turns, schema,
                                      use_response_format)
            headers = self._headers(contract_name, stats, last_error)
            stats.http_requests += 1
            try:
                response = self._http.post(self._url, json=body,
                                           headers=headers)
            except httpx.TimeoutException as error:
                if config.retry_on_timeout and retries < config.max_retries:
                    self._sleep(self._backoff(retries))
                    retries += 1
                    continue
                raise self._error(
                    contract_name,
                    f"timeout: no progress within {config.timeout_s} s "
                    f"({type(error).__name__})", stats, last_error) from None
            except httpx.TransportError as error:
                if retries < config.max_retries:
                    self._sleep(self._backoff(retries))
                    retries += 1
                    continue
                raise self._error(
                    contract_name,
                    f"transport error after {retries} retries: "
                    f"{type(error).__name__}: {error}", stats,
                    last_error) from None

            status = response.status_code
            if status == 200:
                return self._read_completion(contract_name, response, stats,
                                             last_error)
            excerpt = response.text[:_ERROR_EXCERPT_CHARS]
            if status in (400, 422) and use_response_format \
                    and not fell_back and _mentions_response_format(excerpt):
                # The server does not take json_schema response formats:
                # ask again with the schema in the prompt, and stop
                # sending it on later calls.
                fell_back = True
                self._response_format_enabled = False
                _logger.warning(
                    "vlm %s: the server rejected response_format (HTTP %d);"
                    " sending the schema in the prompt from now on",
                    contract_name, status)
                continue
            if (status in _RETRYABLE_STATUS or status >= 500) \
                    and retries < config.max_retries:
                self._sleep(self._retry_delay(response, retries))
                retries += 1
                continue
            after = f" after {retries} retries" if retries else ""
            raise self._error(contract_name,
                              f"HTTP {status}{after}: {excerpt}", stats,
                              last_error)

    def _read_completion(self, contract_name, response, stats, last_error):
        try:
            payload = response.json()
            choice = payload["choices"][0]
            message = choice["message"]
            content = message.get("content")
            finish_reason = choice.get("finish_reason")
            refusal = message.get("refusal")
        except (ValueError, KeyError, IndexError, TypeError,
                AttributeError):
            raise self._error(contract_name,
                              "the server's answer is not a chat completion "
                              "(no choices[0].message)", stats,
                              last_error) from None
        stats.add_usage(payload.get("usage"))
        if isinstance(content, list):
            # Some servers return content parts even for text.
            content = "".join(part.get("text", "") for part in content
                              if isinstance(part, dict))
        text = content if isinstance(content, str) else ""
        return text, finish_reason, refusal if isinstance(refusal, str) \
            else None

    def _headers(self, contract_name, stats, last_error) -> dict:
        name = self._config.api_key_env
        if not name:
            return {}
        key = os.environ.get(name)
        if not key:
            raise self._error(contract_name,
                              f"the environment variable {name!r} that "
                              f"should hold the API key is not set", stats,
                              last_error)
        return {"Authorization": f"Bearer {key}"}

    def _backoff(self, retry_index: int) -> float:
        return min(self._config.backoff_initial_s * 2 ** retry_index,
                   self._config.backoff_max_s)

    def _retry_delay(self, response: httpx.Response, retry_index: int
                     ) -> float:
        """The server's Retry-After if it gives one, else the backoff;
        never longer than backoff_max_s."""
        delay = None
        milliseconds = response.headers.get("retry-after-ms")
        seconds = response.headers.get("retry-after")
        try:
            if milliseconds is not None:
                delay = float(milliseconds) / 1000.0
            elif seconds is not None:
                delay = float(seconds)
        except ValueError:
            try:
                when = email.utils.parsedate_to_datetime(seconds)
                delay = when.timestamp() - time.time()
            except (TypeError, ValueError):
                delay = None
        if delay is None or not math.isfinite(delay):
            delay = self._backoff(retry_index)
        return min(max(delay, 0.0), self._config.backoff_max_s)

    # ----------------------------------------------------------------------
    # Errors and logs, with the key scrubbed out.

    def _redact(self, text: str) -> str:
        name = self._config.api_key_env
        key = os.environ.get(name) if name else None
        if key and len(key) >= 4:
            text = text.replace(key, "[redacted]")
        return text

    def _error(self, contract_name, reason, stats, last_error=None):
        return VlmCallError(contract_name, self._redact(reason),
                            attempts=stats.attempts, last_error=last_error)

    def _log_call(self, contract_name, started, stats, outcome,
                  reason: str = "") -> None:
        level = logging.INFO if outcome == "ok" else logging.WARNING
        _logger.log(
            level,
            "vlm %s: %s, model %s, %.2f s, %d attempt(s), %d request(s), "
            "tokens prompt=%s completion=%s total=%s%s",
            contract_name, outcome, self._config.model_for(contract_name),
            time.monotonic() - started, stats.attempts, stats.http_requests,
            stats.prompt_tokens, stats.completion_tokens, stats.total_tokens,
            f": {self._redact(reason)}" if reason else "")


def _mentions_response_format(text: str) -> bool:
    lowered = text.lower()
    return "response_format" in lowered or "json_schema" in lowered
