"""Tests of backend selection from the scenario and `novaplan backends check`."""

import json
import os
import subprocess
import sys
import unittest
from unittest import mock

from fakes_novaplan_services import FakeHandFlowService, FakeVideoService
from novaplan_drake.backends.config import (
    BackendsConfig,
    check_backends,
    make_depth_estimator,
    make_hand_estimator,
    with_environment_url,
)
from novaplan_drake.backends.embedded.depth_estimator import (
    EmbeddedDepthEstimator,
)
from novaplan_drake.backends.remote import (
    HandFlowServiceConfig,
    RemoteHandPoseEstimator,
    VideoServiceConfig,
)
from novaplan_drake.scenario import load_scenario


class TestBackendSelection(unittest.TestCase):
    def test_defaults_are_embedded(self):
        """With no backends section every role is served on the CPU."""
        config = load_scenario(filename="scenarios.yaml",
                               scenario_name="PickPlace").backends
        self.assertIsInstance(make_depth_estimator(config),
                              EmbeddedDepthEstimator)
        self.assertEqual(config.vlm.backend, "embedded")

    def test_scenario_tag_selects_a_remote_backend(self):
        """A `!HandFlowServiceConfig` tag selects the hand-flow service."""
        scenario = load_scenario(
            filename="scenarios.yaml", scenario_name="PickPlace",
            scenario_text="{backends: {hand: !HandFlowServiceConfig "
                          "{base_url: 'http://127.0.0.1:1'}}}")
        self.assertIsInstance(make_hand_estimator(scenario.backends),
                              RemoteHandPoseEstimator)

    def test_environment_url_fills_in_the_default(self):
        """NOVAPLAN_*_SERVER_URL replaces the default URL, not a set one."""
        with mock.patch.dict(os.environ, {
                "NOVAPLAN_VIDEO_SERVER_URL": "http://127.0.0.1:7777"}):
            self.assertEqual(
                with_environment_url(VideoServiceConfig()).base_url,
                "http://127.0.0.1:7777")
            explicit = VideoServiceConfig(base_url="http://127.0.0.1:1234")
            self.assertEqual(with_environment_url(explicit).base_url,
                             "http://127.0.0.1:1234")


class TestCheck(unittest.TestCase):
    def test_check_reports_answering_and_down_services(self):
        """A live loopback service answers; a closed port is reported down."""
        with FakeVideoService() as video, FakeHandFlowService() as hand:
            config = BackendsConfig(
                video=VideoServiceConfig(base_url=video.url),
                hand=HandFlowServiceConfig(base_url=hand.url))
            rows = {row["role"]: row for row in check_backends(config)}
            self.assertTrue(rows["video"]["answers"], rows["video"])
            self.assertTrue(rows["hand"]["answers"], rows["hand"])
            self.assertEqual(rows["video"]["url"], video.url)
        config = BackendsConfig(hand=HandFlowServiceConfig(
            base_url="http://127.0.0.1:9"))
        rows = {row["role"]: row for row in check_backends(config)}
        self.assertFalse(rows["hand"]["answers"])
        self.assertIn("127.0.0.1:9", rows["hand"]["detail"])
        self.assertTrue(rows["depth"]["answers"])

    def test_check_command(self):
        """`novaplan backends check --json` lists every role."""
        completed = subprocess.run(
            [sys.executable, "-m", "novaplan_drake.cli", "backends", "check",
             "--json"], capture_output=True, text=True, timeout=120)
        rows = json.loads(completed.stdout.strip().splitlines()[-1])
        self.assertEqual([row["role"] for row in rows],
                         ["video", "depth", "segmenter", "point_tracker",
                          "hand", "grasp", "vlm"])
        self.assertEqual(completed.returncode,
                         0 if all(r["answers"] for r in rows) else 1)


if __name__ == "__main__":
    unittest.main()
