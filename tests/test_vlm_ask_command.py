"""Tests of `novaplan vlm ask` and of the configured model per contract.

The embedded runs use a rendered scene; the OpenAI-compatible runs use the
scripted loopback chat server of test_vlm_openai_client (nothing reaches
the network).
"""

import json

import cv2
import numpy as np
import pytest

from novaplan_drake.backends.vlm import (
    OpenAiCompatibleVlm,
    OpenAiVlmConfig,
    validate_reply,
)
from novaplan_drake.cli import make_parser
from test_vlm_contracts import VALID_REPLIES
from test_vlm_embedded import PARTIAL_STACK, STACK, render
from test_vlm_openai_client import (
    ScriptedChatServer,
    completion,
    make_observation,
)


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """A rendered partial stack as a PNG and a depth .npy."""
    folder = tmp_path_factory.mktemp("ask")
    observation = render(PARTIAL_STACK)
    png, npy = folder / "scene.png", folder / "scene_depth.npy"
    cv2.imwrite(str(png), observation.rgb[:, :, ::-1])
    np.save(npy, observation.depth)
    return str(png), str(npy)


@pytest.fixture
def server():
    chat_server = ScriptedChatServer()
    yield chat_server
    chat_server.close()


def ask(capsys, *arguments):
    """Runs `novaplan vlm ask ARGUMENTS` as the CLI would (its parser and
    handler): (exit status, stdout, stderr)."""
    args = make_parser().parse_args(["vlm", "ask", *arguments])
    status = args.handler(args)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


class TestAskEmbedded:
    def test_prints_the_validated_reply(self, capsys, scene_files):
        """action_proposal on an RGB-D image prints the contract's JSON."""
        png, npy = scene_files
        status, out, err = ask(capsys, "--contract", "action_proposal",
                               "--image", png, "--depth", npy,
                               "--instruction", STACK, "--backend",
                               "embedded", "--num-proposals", "3", "--json")
        assert status == 0, err
        reply = json.loads(out)
        proposals = validate_reply("action_proposal", reply,
                                   num_proposals=3)
        assert proposals.proposals[0].track_object == "block_yellow"

    def test_three_images_without_depth(self, capsys, scene_files):
        """transition_verification takes start, current and target PNGs."""
        png, _ = scene_files
        status, out, err = ask(capsys, "--contract",
                               "transition_verification", "--image", png,
                               "--image", png, "--image", png, "--action",
                               "put the green block on the red block")
        assert status == 0, err
        verdict = validate_reply("transition_verification", json.loads(out))
        assert verdict.success  # already where the target shows it

    def test_bad_requests_fail_clearly(self, capsys, scene_files):
        """Wrong image counts and unreadable instructions are named."""
        png, _ = scene_files
        status, _, err = ask(capsys, "--contract", "recovery_policy",
                             "--image", png, "--instruction", STACK)
        assert status == 2 and "takes 2 --image" in err
        status, _, err = ask(capsys, "--contract", "task_complete",
                             "--image", png, "--instruction", "juggle")
        assert status == 1 and "Accepted forms" in err
        status, _, err = ask(capsys, "--contract", "task_complete",
                             "--image", png + ".missing", "--instruction",
                             STACK)
        assert status == 2 and "no image file" in err


class TestConfiguredModel:
    def test_model_per_contract_in_requests(self, capsys, server,
                                            scene_files, tmp_path):
        """`vlm ask` with an OpenAI-compatible config asks each contract's
        own model (NovaPlan: horizon, verification, recovery)."""
        config = tmp_path / "vlm.yaml"
        config.write_text(f"""
backend: openai
openai:
  base_url: {server.base_url}
  model: planner-model
  models:
    task_structure: horizon-model
    transition_verification: verification-model
    recovery_policy: recovery-model
  reasoning_efforts: {{task_structure: low}}
  api_key_env: ""
  trust_env: false
""")
        png, _ = scene_files
        server.script = [completion(VALID_REPLIES["task_structure"])]
        status, out, err = ask(capsys, "--contract", "task_structure",
                               "--image", png, "--instruction", STACK,
                               "--vlm-config", str(config), "--json")
        assert status == 0, err
        assert json.loads(out) == VALID_REPLIES["task_structure"]
        (request,) = server.requests
        assert request["body"]["model"] == "horizon-model"
        assert request["body"]["reasoning_effort"] == "low"
        server.script = [completion(VALID_REPLIES["task_complete"])]
        status, out, err = ask(capsys, "--contract", "task_complete",
                               "--image", png, "--instruction", STACK,
                               "--vlm-config", str(config))
        assert status == 0, err
        assert server.requests[1]["body"]["model"] == "planner-model"
        assert "reasoning_effort" not in server.requests[1]["body"]

    def test_config_and_environment(self, server, monkeypatch):
        """models names contracts only; the base URL may come from the
        environment; last_reply holds the validated JSON."""
        with pytest.raises(ValueError, match="task_plan"):
            OpenAiVlmConfig(models={"task_plan": "m"}).validate()
        config = OpenAiVlmConfig(
            base_url="http://unused.invalid/v1", api_key_env="",
            models={"transition_verification": "verification-model"},
            trust_env=False)
        assert config.model_for("transition_verification") == \
            "verification-model"
        assert config.model_for("action_proposal") == config.model
        monkeypatch.setenv("NOVAPLAN_VLM_BASE_URL", server.base_url)
        server.script = [completion(VALID_REPLIES[
            "transition_verification"])]
        from novaplan_drake.types import Action
        with OpenAiCompatibleVlm(config) as client:
            assert client.base_url == server.base_url
            client.transition_verification(
                Action("Put the red block on the plate.", "red block"),
                make_observation(), make_observation(),
                make_observation().rgb)
            assert client.last_reply("transition_verification") == \
                VALID_REPLIES["transition_verification"]
        assert server.requests[0]["body"]["model"] == "verification-model"
