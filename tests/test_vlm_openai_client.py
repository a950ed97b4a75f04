"""Tests of OpenAiCompatibleVlm against a scripted loopback chat server.

The server is an http.server.ThreadingHTTPServer bound to 127.0.0.1 on an
ephemeral port, run in a thread; each test scripts its answers. Nothing
here reaches the network.
"""

import base64
import dataclasses as dc
import http.server
import json
import logging
import threading
import time

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform

from novaplan_drake.backends.vlm import (
    ActionProposals,
    OpenAiCompatibleVlm,
    OpenAiVlmConfig,
    RolloutCandidate,
    RolloutProgress,
    TaskCompletion,
    TaskStructure,
    VisionLanguageModel,
    VlmCallError,
    VlmConfig,
    make_vlm,
)
from novaplan_drake.types import (
    Action,
    CameraIntrinsics,
    FailureMode,
    GeneratedVideo,
    Observation,
    RecoveryChoice,
    RecoveryMode,
    Verdict,
)

API_KEY = "sk-test-7f3a9c1e5b2d4f6a8c0e"

GOOD_VERDICT = {"success": True, "reason": "the block is on the plate",
                "failure_mode": "none"}
OFF_SCHEMA_VERDICT = {"success": True, "reason": "fine",
                      "failure_mode": "teleported"}


@dc.dataclass
class ScriptedAnswer:
    """One HTTP answer of the loopback server."""

    status: int = 200
    body: object = None  # dict -> JSON, str -> text
    headers: dict = dc.field(default_factory=dict)
    delay_s: float = 0.0


def completion(content, finish_reason="stop", usage=None) -> ScriptedAnswer:
    """A chat-completions answer whose message content is `content`."""
    if not isinstance(content, str):
        content = json.dumps(content)
    return ScriptedAnswer(body={
        "id": "chatcmpl-test", "object": "chat.completion",
        "choices": [{"index": 0, "finish_reason": finish_reason,
                     "message": {"role": "assistant", "content": content}}],
        "usage": usage or {"prompt_tokens": 12, "completion_tokens": 5,
                           "total_tokens": 17}})


class ScriptedChatServer:
    """A chat-completions server on loopback that answers from a script
    and records every request it receives."""

    def __init__(self):
        self.script = []
        self.requests = []  # dicts: path, headers, body
        self._stop = threading.Event()
        self._lock = threading.Lock()
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):
                length = int(self.headers.get("Content-Length", "0"))
                raw = self.rfile.read(length)
                with server._lock:
                    server.requests.append({
                        "path": self.path,
                        "headers": {k.lower(): v
                                    for k, v in self.headers.items()},
                        "body": json.loads(raw)})
                    answer = server.script.pop(0) if server.script else \
                        ScriptedAnswer(500, {"error": "script exhausted"})
                if answer.delay_s:
                    server._stop.wait(answer.delay_s)
                body = answer.body
                data = (body if isinstance(body, str)
                        else json.dumps(body)).encode()
                try:
                    self.send_response(answer.status)
                    content_type = "text/plain" if isinstance(body, str) \
                        else "application/json"
                    self.send_header("Content-Type", content_type)
                    self.send_header("Content-Length", str(len(data)))
                    for name, value in answer.headers.items():
                        self.send_header(name, value)
                    self.end_headers()
                    self.wfile.write(data)
                except OSError:
                    pass  # The client gave up (the timeout test).

            def log_message(self, *args):
                pass

        self._httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0),
                                                      Handler)
        self._httpd.daemon_threads = True
        self._httpd.block_on_close = False
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05},
            daemon=True)
        self._thread.start()

    @property
    def base_url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}/v1"

    def close(self):
        self._stop.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=2)


@pytest.fixture
def server():
    chat_server = ScriptedChatServer()
    yield chat_server
    chat_server.close()


@pytest.fixture
def make_client(server, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", API_KEY)
    clients = []

    def factory(**overrides) -> OpenAiCompatibleVlm:
        settings = dict(base_url=server.base_url, model="test-vlm",
                        timeout_s=2.0, backoff_initial_s=0.01,
                        backoff_max_s=0.05, trust_env=False)
        settings.update(overrides)
        client = OpenAiCompatibleVlm(OpenAiVlmConfig(**settings))
        clients.append(client)
        return client

    yield factory
    for client in clients:
        client.close()


def make_image(width=64, height=48, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(
        0, 256, (height, width, 3), dtype=np.uint8)


def make_observation(width=64, height=48) -> Observation:
    return Observation(
        rgb=make_image(width, height),
        depth=np.ones((height, width), np.float32),
        intrinsics=CameraIntrinsics(width, height, 50.0, 50.0, width / 2,
                                    height / 2),
        X_WC=RigidTransform())


ACTION = Action(text="Put the red block on the plate.",
                track_object="red block", object="red block",
                target="plate", relation="on")


def verify(client) -> Verdict:
    return client.transition_verification(ACTION, make_observation(),
                                          make_observation(), make_image())


def sent_images(request) -> list[np.ndarray]:
    """The images of a recorded request's user message, decoded."""
    images = []
    for part in request["body"]["messages"][1]["content"]:
        if part["type"] == "image_url":
            url = part["image_url"]["url"]
            assert url.startswith("data:image/png;base64,")
            png = base64.b64decode(url.split(",", 1)[1])
            bgr = cv2.imdecode(np.frombuffer(png, np.uint8),
                               cv2.IMREAD_COLOR)
            images.append(bgr[:, :, ::-1])
    return images


class TestReplies:
    def test_valid_reply_is_parsed(self, server, make_client):
        """A schema-valid reply becomes a Verdict in one request."""
        server.script = [completion(GOOD_VERDICT)]
        client = make_client()
        assert verify(client) == Verdict(True, "the block is on the plate")
        (request,) = server.requests
        body = request["body"]
        assert request["path"] == "/v1/chat/completions"
        assert body["model"] == "test-vlm"
        assert [m["role"] for m in body["messages"]] == ["system", "user"]
        assert body["max_completion_tokens"] == 4096
        assert "temperature" not in body
        response_format = body["response_format"]
        assert response_format["type"] == "json_schema"
        assert response_format["json_schema"]["name"] == \
            "transition_verification"
        assert response_format["json_schema"]["strict"] is True
        assert "$schema" not in response_format["json_schema"]["schema"]

    def test_off_schema_reply_is_repaired(self, server, make_client):
        """One repair turn states the validation error; its reply is used."""
        bad_text = "Sure:\n" + json.dumps(OFF_SCHEMA_VERDICT)
        server.script = [completion(bad_text), completion(GOOD_VERDICT)]
        assert verify(make_client()).success
        first, second = server.requests
        messages = second["body"]["messages"]
        assert [m["role"] for m in messages] == \
            ["system", "user", "assistant", "user"]
        assert messages[:2] == first["body"]["messages"]
        assert messages[2]["content"] == bad_text
        repair = messages[3]["content"]
        assert "$.failure_mode" in repair and "teleported" in repair
        assert '"partial_insertion"' in repair  # The schema is restated.

    def test_off_schema_twice_fails_the_call(self, server, make_client):
        """Two bad replies raise VlmCallError with attempts and last error."""
        server.script = [completion(OFF_SCHEMA_VERDICT),
                         completion(dict(GOOD_VERDICT, success="maybe"))]
        with pytest.raises(VlmCallError) as info:
            verify(make_client())
        error = info.value
        assert error.contract_name == "transition_verification"
        assert error.attempts == 2
        assert error.last_error.json_path == "$.success"
        assert "transition_verification" in str(error)
        assert "$.success" in str(error)
        assert len(server.requests) == 2

    def test_truncated_reply_is_repaired(self, server, make_client):
        """finish_reason "length" counts as off-schema and is repaired."""
        server.script = [completion('{"success": true, "reason": "the blo',
                                    finish_reason="length"),
                         completion(GOOD_VERDICT)]
        assert verify(make_client()).success
        repair = server.requests[1]["body"]["messages"][3]["content"]
        assert "cut off" in repair

    def test_complete_json_cut_at_the_limit_is_still_repaired(
            self, server, make_client):
        """Even a parsable reply is not trusted when it was truncated."""
        server.script = [completion(GOOD_VERDICT, finish_reason="length"),
                         completion(GOOD_VERDICT)]
        assert verify(make_client()).success
        assert len(server.requests) == 2

    def test_refusal_is_repaired(self, server, make_client):
        """A refusal with no content is treated as an off-schema reply."""
        refusal = completion("")
        refusal.body["choices"][0]["message"] = {
            "role": "assistant", "content": None, "refusal": "I can't."}
        server.script = [refusal, completion(GOOD_VERDICT)]
        assert verify(make_client()).success
        assert "refused" in server.requests[1]["body"]["messages"][3][
            "content"]

    def test_answer_that_is_not_a_completion_fails(self, server,
                                                   make_client):
        """A 200 without choices is a failed call, not a crash."""
        server.script = [ScriptedAnswer(200, {"object": "list"})]
        with pytest.raises(VlmCallError, match="not a chat completion"):
            verify(make_client())


class TestHttp:
    def test_slow_server_times_out(self, server, make_client):
        """A server slower than timeout_s gives a VlmCallError naming it."""
        server.script = [ScriptedAnswer(delay_s=2.0,
                                        body=completion(GOOD_VERDICT).body)]
        client = make_client(timeout_s=0.3)
        started = time.monotonic()
        with pytest.raises(VlmCallError, match="timeout"):
            verify(client)
        assert time.monotonic() - started < 1.5
        assert len(server.requests) == 1  # Timeouts are not retried.

    def test_rate_limit_honours_retry_after(self, server, make_client):
        """A 429 with Retry-After: 0 is retried and then succeeds."""
        server.script = [ScriptedAnswer(429, {"error": "slow down"},
                                        {"Retry-After": "0"}),
                         completion(GOOD_VERDICT)]
        assert verify(make_client(backoff_initial_s=5.0,
                                  backoff_max_s=5.0)).success
        assert len(server.requests) == 2

    def test_long_retry_after_is_bounded(self, server, make_client):
        """A huge Retry-After is capped at backoff_max_s."""
        server.script = [ScriptedAnswer(503, {"error": "busy"},
                                        {"Retry-After": "3600"}),
                         completion(GOOD_VERDICT)]
        started = time.monotonic()
        assert verify(make_client(backoff_max_s=0.05)).success
        assert time.monotonic() - started < 1.0

    def test_server_errors_are_retried(self, server, make_client):
        """Two 500s in a row are retried and the third answer is used."""
        server.script = [ScriptedAnswer(500, {"error": "boom"}),
                         ScriptedAnswer(500, {"error": "boom"}),
                         completion(GOOD_VERDICT)]
        assert verify(make_client()).success
        assert len(server.requests) == 3

    def test_retries_are_bounded(self, server, make_client):
        """Server errors beyond max_retries fail the call with the status."""
        server.script = [ScriptedAnswer(502, {"error": "bad gateway"})] * 3
        with pytest.raises(VlmCallError, match="HTTP 502 after 1 retries"):
            verify(make_client(max_retries=1))
        assert len(server.requests) == 2

    def test_response_format_rejection_falls_back(self, server,
                                                  make_client):
        """A 400 about response_format falls back to schema-in-prompt."""
        rejection = ScriptedAnswer(400, {"error": {
            "message": "Unknown parameter: 'response_format.json_schema'",
            "type": "invalid_request_error"}})
        server.script = [rejection, completion(GOOD_VERDICT),
                         completion(GOOD_VERDICT)]
        client = make_client()
        assert verify(client).success
        assert verify(client).success
        first, second, third = (r["body"] for r in server.requests)
        assert "response_format" in first
        assert "response_format" not in second
        assert "response_format" not in third
        system = second["messages"][0]["content"]
        assert "JSON schema" in system and '"failure_mode"' in system

    def test_other_client_errors_are_not_retried(self, server,
                                                 make_client):
        """A 400 that is not about response_format fails at once."""
        server.script = [ScriptedAnswer(400, {"error": "bad model"})]
        with pytest.raises(VlmCallError, match="HTTP 400"):
            verify(make_client())
        assert len(server.requests) == 1


class TestSecretsAndLogs:
    def test_key_goes_only_into_the_authorization_header(
            self, server, make_client, caplog):
        """The env key is the Bearer token and never leaks into text."""
        caplog.set_level(logging.DEBUG)
        server.script = [
            completion(GOOD_VERDICT),
            ScriptedAnswer(401, {"error": {
                "message": f"Incorrect API key provided: {API_KEY}"}})]
        client = make_client()
        assert verify(client).success
        with pytest.raises(VlmCallError) as info:
            verify(client)
        assert server.requests[0]["headers"]["authorization"] == \
            f"Bearer {API_KEY}"
        assert "HTTP 401" in str(info.value)
        for text in (str(info.value), repr(info.value), repr(client),
                     repr(client.config), caplog.text):
            assert API_KEY not in text
        assert "[redacted]" in str(info.value)

    def test_key_comes_only_from_the_environment(self, server,
                                                 monkeypatch):
        """A missing key variable is named; api_key_env '' sends none."""
        monkeypatch.delenv("NOVAPLAN_TEST_KEY", raising=False)
        config = OpenAiVlmConfig(base_url=server.base_url,
                                 api_key_env="NOVAPLAN_TEST_KEY",
                                 trust_env=False)
        with pytest.raises(ValueError, match="NOVAPLAN_TEST_KEY"):
            OpenAiCompatibleVlm(config)
        server.script = [completion(GOOD_VERDICT)]
        with OpenAiCompatibleVlm(dc.replace(config, api_key_env="")) as vlm:
            assert verify(vlm).success
        assert "authorization" not in server.requests[0]["headers"]

    def test_one_log_line_per_call(self, server, make_client, caplog):
        """A call logs one line: contract, latency, attempts, tokens."""
        caplog.set_level(logging.INFO, logger="novaplan_drake.backends.vlm")
        server.script = [completion(OFF_SCHEMA_VERDICT),
                         completion(GOOD_VERDICT)]
        verify(make_client())
        records = [r for r in caplog.records
                   if r.name == "novaplan_drake.backends.vlm"]
        assert len(records) == 1
        line = records[0].getMessage()
        assert line.startswith("vlm transition_verification: ok")
        assert "2 attempt(s)" in line and " s, " in line
        assert "prompt=24 completion=10 total=34" in line
        assert "base64" not in caplog.text


class TestImages:
    def test_images_are_inline_png_data_urls(self, server, make_client):
        """Images arrive as PNG data URLs with the sent size and pixels."""
        server.script = [completion(GOOD_VERDICT)]
        start, current = make_observation(), make_observation()
        target = make_image(seed=3)
        make_client().transition_verification(ACTION, start, current,
                                              target)
        (request,) = server.requests
        images = sent_images(request)
        assert [i.shape for i in images] == [(48, 64, 3)] * 3
        np.testing.assert_array_equal(images[0], start.rgb)
        np.testing.assert_array_equal(images[2], target)
        parts = request["body"]["messages"][1]["content"]
        assert parts[1]["text"] == "Image 1: start"
        assert parts[2]["image_url"]["detail"] == "auto"

    def test_large_images_are_downscaled(self, server, make_client):
        """The longer side is cut to image_max_side, aspect kept."""
        server.script = [completion(GOOD_VERDICT)]
        make_client(image_max_side=32, image_detail="low") \
            .transition_verification(ACTION, make_image(), make_image(),
                                     make_image())
        images = sent_images(server.requests[0])
        assert [i.shape for i in images] == [(24, 32, 3)] * 3


# A valid reply per contract, for the round trips below.
RECOVERY_REPLY = {
    "recovery_mode": "non_prehensile",
    "recovery_action": "Nudge the red block onto the plate.",
    "mode_justification": {"discrepancy_summary": "2 cm short",
                           "why_this_mode": "a push fixes it"},
    "annotation": {"enabled": True, "object_name": "red block",
                   "contact_point_definition": "left face",
                   "contact_point_2d": [31, 23]},
    "prompt_P": {"enabled": True, "title": "nudge",
                 "text": "One hand pushes the red block right with the "
                         "index fingertip.", "contact_finger": "index"}}


def _video(seed) -> GeneratedVideo:
    frames = np.stack([make_image(seed=seed + i) for i in range(5)])
    return GeneratedVideo(frames=frames, fps=16.0, prompt="p", seed=seed,
                          backend="test")


class TestProtocolRoundTrips:
    def test_client_satisfies_the_protocol(self, make_client):
        """The client is a VisionLanguageModel; make_vlm builds it."""
        assert isinstance(make_client(), VisionLanguageModel)
        vlm = make_vlm(VlmConfig(openai=OpenAiVlmConfig(trust_env=False)))
        assert isinstance(vlm, OpenAiCompatibleVlm)
        vlm.close()

    def test_task_structure_and_completion(self, server, make_client):
        """task_structure and task_complete return their reply types."""
        server.script = [
            completion({"visual_analysis": {
                "relevant_objects_detected": ["red block"],
                "completed_subtasks": [], "pending_subtasks": ["place"]},
                "subtasks": [], "ordering_dependencies": [],
                "is_coupled": False, "plan_in_advance_allowed": True,
                "horizon": 2, "coupling_reason": "", "reasoning": ""}),
            completion({"task_complete": True, "reason": "done"})]
        client = make_client()
        history = [ACTION]
        structure = client.task_structure("Tidy up.", make_observation(),
                                          history)
        assert isinstance(structure, TaskStructure)
        assert structure.horizon == 1  # Uncoupled: greedy.
        assert client.task_complete("Tidy up.", make_image(), history) == \
            TaskCompletion(True, "done")
        user_text = server.requests[0]["body"]["messages"][1]["content"][0][
            "text"]
        assert "1. Put the red block on the plate." in user_text

    def test_action_proposal(self, server, make_client):
        """action_proposal asks for N proposals and returns Actions."""
        proposal = {"action": "Put the red block on the plate.",
                    "track_object": "red block", "verb": "pick_place",
                    "object": "red block", "target": "plate",
                    "relation": "on", "reasoning": "only move"}
        server.script = [completion({
            "phase": "placing", "dependency_analysis": "none",
            "valid_objects": ["red block"], "proposals": [proposal]})]
        proposals = make_client().action_proposal(
            "Tidy up.", make_observation(), num_proposals=1)
        assert isinstance(proposals, ActionProposals)
        assert proposals.proposals == (ACTION,)
        schema = server.requests[0]["body"]["response_format"][
            "json_schema"]["schema"]
        assert schema["properties"]["proposals"]["maxItems"] == 1

    def test_video_prompt_extension_language(self, server, make_client):
        """The Wan backend gets a Chinese prompt, others English."""
        server.script = [completion({"prompt": "一只手拿起红色方块。"}),
                         completion({"prompt": "A hand lifts it."})]
        client = make_client()
        chinese = client.video_prompt_extension(ACTION, make_image(),
                                                video_backend="wan2.2")
        english = client.video_prompt_extension(ACTION, make_image(),
                                                video_backend="veo")
        assert chinese.endswith("一只手拿起红色方块。")
        assert english.endswith("A hand lifts it.")
        assert "Chinese" in server.requests[0]["body"]["messages"][1][
            "content"][0]["text"]

    def test_rollout_ranking_and_score(self, server, make_client):
        """Candidates go as keyframe strips; scores keep candidate order."""
        entry = {"success": True, "score": 0.8, "reason": "",
                 "criteria": {"correct_object_moved": 1,
                              "physically_plausible": 1,
                              "flow_matches_action": 0.5,
                              "final_frame_matches_subgoal": 0.7}}
        server.script = [
            completion({"rankings": [dict(entry, candidate_id=9),
                                     dict(entry, candidate_id=2)]}),
            completion({"confidence": 0.4, "steps_to_goal": 3})]
        client = make_client(rollout_keyframes=3)
        candidates = [RolloutCandidate(2, _video(0), flow_image=make_image()),
                      RolloutCandidate(9, _video(10))]
        scores = client.rollout_ranking("Tidy up.", ACTION,
                                        make_observation(), candidates)
        assert [s.candidate_id for s in scores] == [2, 9]
        images = sent_images(server.requests[0])
        assert [i.shape for i in images] == [
            (48, 64, 3), (48, 192, 3), (48, 64, 3), (48, 192, 3)]
        np.testing.assert_array_equal(images[1][:, 128:],
                                      candidates[0].video.frames[-1])
        progress = client.rollout_score("Tidy up.", [ACTION],
                                        make_observation(), make_image())
        assert progress == RolloutProgress(0.4, 3)

    def test_recovery_pixel_maps_back_to_full_resolution(self, server,
                                                         make_client):
        """The contact pixel maps back from the downscaled image."""
        server.script = [completion(RECOVERY_REPLY)]
        verdict = Verdict(False, "2 cm short", FailureMode.MISALIGNMENT)
        choice = make_client(image_max_side=32).recovery_policy(
            "Tidy up.", ACTION, make_observation(), make_image(), verdict,
            previous_recovery_actions=["Put the red block on the plate."])
        assert isinstance(choice, RecoveryChoice)
        assert choice.mode == RecoveryMode.NON_PREHENSILE
        assert choice.contact_pixel == (63, 47)  # Pixel centres.
        assert choice.contact_finger == "index"
        text = server.requests[0]["body"]["messages"][1]["content"][0][
            "text"]
        assert "32 x 24 pixels" in text and "misalignment" in text

    def test_recovery_pixel_outside_sent_image_is_repaired(
            self, server, make_client):
        """A pixel outside the image the model saw triggers a repair."""
        outside = json.loads(json.dumps(RECOVERY_REPLY))
        outside["annotation"]["contact_point_2d"] = [40, 5]
        server.script = [completion(outside), completion(RECOVERY_REPLY)]
        verdict = Verdict(False, "short", FailureMode.MISALIGNMENT)
        make_client(image_max_side=32).recovery_policy(
            "Tidy up.", ACTION, make_image(), make_image(), verdict)
        repair = server.requests[1]["body"]["messages"][3]["content"]
        assert "$.annotation.contact_point_2d[0]" in repair
