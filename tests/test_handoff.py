"""Tests of NovaPlan's observation handoff (novaplan_drake/handoff.py).

The tests play NovaPlan's side from the written contract
(shared/facts/novaplan-interop.md sections 1 and 2): they write
observation_request.json files and relative_ee_transforms.npy (with the
SHA-256) the way NovaPlan's FilesystemObservationProvider does, wait for
READY and read the bundle back as NovaPlan would. The protocol tests use a
fake robot; the simulation test runs the handoff in a thread against the
PickPlace station and checks the motion with ground truth.
"""

import json
import tempfile
import threading
import time
import unittest
import uuid
from pathlib import Path

import numpy as np
from PIL import Image
from pydrake.math import RigidTransform, RollPitchYaw

from novaplan_drake.cli import make_parser
from novaplan_drake.grounding.transforms import save_relative_ee_transforms
from novaplan_drake.handoff import (
    EXECUTED,
    NOT_EXECUTED,
    ExecutionOutcome,
    HandoffConfig,
    HandoffError,
    MalformedRequest,
    ObservationHandoff,
    RequestNotReadable,
    TransformsNotReady,
    check_transforms_file,
    parse_observation_request,
)
from novaplan_drake.motion_source import MotionReport
from novaplan_drake.types import CameraIntrinsics, MotionStatus, Observation

# The camera pose used by the fake robot: looking down at the table.
X_WC_FAKE = RigidTransform(RollPitchYaw(np.pi, 0.0, 0.0), [0.5, 0.0, 1.0])


def translation_deltas(p_W_total, X_WC, count=9):
    """Camera-frame deltas (interop 2.2) of a straight world translation.

    delta_C[k] = X_CW delta_W[k] X_WC, delta[0] = I: what NovaPlan's
    compiler would write for a body translating by p_W_total over `count`
    frames.
    """
    step_W = np.eye(4)
    step_W[:3, 3] = np.asarray(p_W_total, dtype=float) / (count - 1)
    X_WC_matrix = X_WC.GetAsMatrix4()
    step_C = np.linalg.inv(X_WC_matrix) @ step_W @ X_WC_matrix
    deltas = np.repeat(step_C[np.newaxis], count, axis=0)
    deltas[0] = np.eye(4)
    return deltas


def path_deltas(p_W_waypoints, X_WC, frames_per_leg=8):
    """Deltas of a piecewise-straight translation through waypoints (W)."""
    X_WC_matrix = X_WC.GetAsMatrix4()
    X_CW_matrix = np.linalg.inv(X_WC_matrix)
    deltas = [np.eye(4)]
    for p_a, p_b in zip(p_W_waypoints[:-1], p_W_waypoints[1:]):
        step_W = np.eye(4)
        step_W[:3, 3] = (np.asarray(p_b) - np.asarray(p_a)) / frames_per_leg
        deltas.extend([X_CW_matrix @ step_W @ X_WC_matrix] * frames_per_leg)
    return np.stack(deltas)


class NovaPlanSide:
    """Writes requests as NovaPlan does and waits for the bundle."""

    def __init__(self, run_dir: Path, observation_dir: Path):
        self.run_dir = run_dir
        self.observation_dir = observation_dir

    def write_step(self, step, deltas, *, observation_id=None,
                   selected_flow="hand", track_object="",
                   grounding_mode="non_prehensile", sha256=None,
                   folder_name="execution_step", request_id=None,
                   transforms_path=None, hand_poses=None):
        """execution_step/ files, then the request; returns the request."""
        observation_id = observation_id or f"step_{step:03d}"
        step_dir = self.run_dir / f"step_{step:03d}"
        execution_dir = step_dir / folder_name
        execution_dir.mkdir(parents=True, exist_ok=True)
        path = execution_dir / "relative_ee_transforms.npy"
        digest = None
        if deltas is not None:
            digest = save_relative_ee_transforms(path, deltas)
            frame_indices = np.arange(len(deltas), dtype=np.int64) * 2
            np.save(execution_dir / "relative_ee_frame_indices.npy",
                    frame_indices)
            summary = {
                "selected_flow": selected_flow,
                "num_relative_transforms": len(deltas),
                "relative_transform_shape": list(np.shape(deltas)),
                "frame_indices": frame_indices.tolist(),
                "metadata": {"track_object": track_object,
                             "grounding_mode": grounding_mode,
                             "coordinate_frame": "metric_camera",
                             "translation_units": "meters"}}
            if hand_poses is not None:
                track = execution_dir / "hand_pose_track.npz"
                np.savez(track, hand_poses=hand_poses,
                         frame_indices=frame_indices)
                summary["artifact_paths"] = {"hand_poses_input": str(track)}
            (execution_dir / "execution_step.json").write_text(
                json.dumps(summary, indent=2))
        request = {
            "status": "awaiting_external_execution",
            "step": step,
            "observation_id": observation_id,
            "request_id": request_id or uuid.uuid4().hex,
            "relative_ee_transforms": str(transforms_path or path),
            "relative_ee_transforms_sha256": sha256 or digest or "0" * 64,
            "write_bundle_to": str(self.observation_dir / observation_id),
            "required": ["rgb.png", "READY"],
            "optional": ["depth.npy", "depth.png", "config.json",
                         "intrinsics.json"],
            "requested_at": time.strftime("%Y-%m-%dT%H:%M:%S+00:00",
                                          time.gmtime()),
        }
        name = ("observation_request.json" if "_recovery_" not in
                observation_id else
                f"observation_request_{observation_id}.json")
        (step_dir / name).write_text(json.dumps(request, indent=2))
        return request

    def wait_ready(self, request, timeout):
        """Polls READY as FilesystemObservationProvider does (interop
        1.4): missing, unparsable or another request's id is not ready."""
        ready = Path(request["write_bundle_to"]) / "READY"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                data = json.loads(ready.read_text())
            except (OSError, json.JSONDecodeError):
                data = None
            if (isinstance(data, dict)
                    and data.get("request_id") == request["request_id"]):
                return data
            time.sleep(0.05)
        raise AssertionError(f"no READY for {request['observation_id']} "
                             f"within {timeout} s")


def read_bundle(test, inbox: Path, shape):
    """Loads rgb.png, depth.npy, config.json the way NovaPlan does and
    checks their formats (interop 1.3)."""
    rgb = np.asarray(Image.open(inbox / "rgb.png").convert("RGB"))
    test.assertEqual(rgb.dtype, np.uint8)
    test.assertEqual(rgb.shape, (*shape, 3))
    depth = np.load(inbox / "depth.npy", allow_pickle=False)
    test.assertEqual(depth.dtype, np.float32)
    test.assertEqual(depth.shape, shape)
    test.assertTrue(np.all(np.isfinite(depth)))
    config = json.loads((inbox / "config.json").read_text())
    for key in ("fx", "fy", "cx", "cy"):
        test.assertGreater(config["intrinsics"][key], 0)
    test.assertGreater(config["depth_scale"], 0)
    # No temporary files are left behind.
    test.assertEqual([p.name for p in inbox.iterdir()
                      if p.name.startswith(".")], [])
    return rgb, depth, config


class FakeRobot:
    """The HandoffStation interface, with a camera and an arm that only
    record what they are asked."""

    is_hardware = False

    def __init__(self):
        self.motions = []
        self.X_WE = RigidTransform([0.4, 0.0, 0.4])

    def observe(self):
        height, width = 48, 64
        rgb = np.full((height, width, 3), 90, np.uint8)
        depth = np.full((height, width), 0.9, np.float32)
        depth[0, 0] = np.nan
        return Observation(rgb=rgb, depth=depth, intrinsics=CameraIntrinsics(
            width, height, 60.0, 60.0, 31.5, 23.5), X_WC=X_WC_FAKE,
            camera_name="fake")

    def measured_tcp_pose(self):
        return self.X_WE

    def measured_gripper_opening(self):
        return 0.085

    def new_motion_id(self):
        return len(self.motions) + 1

    def execute(self, motion, **kwargs):
        self.motions.append(motion)
        before, self.X_WE = self.X_WE, motion.X_WE[-1]
        return ExecutionOutcome(
            status=MotionStatus.DONE, reason="done",
            report=MotionReport(motion_id=motion.id,
                                status=MotionStatus.DONE),
            X_WE_before=before, X_WE_after=self.X_WE, sim_seconds=1.0,
            wall_seconds=0.0)

    def select_grasp(self, observation, track_object, step, config):
        raise HandoffError(f"the fake robot cannot see {track_object!r}")

    def idle(self, seconds):
        pass


class TestRequestParsing(unittest.TestCase):
    def setUp(self):
        self.folder = tempfile.TemporaryDirectory()
        self.root = Path(self.folder.name)
        self.novaplan = NovaPlanSide(self.root / "run",
                                     self.root / "run/external_observations")

    def tearDown(self):
        self.folder.cleanup()

    def test_request_fields_are_read(self):
        """A request as NovaPlan writes it parses, recovery names too."""
        deltas = translation_deltas([0, 0.05, 0], X_WC_FAKE)
        written = self.novaplan.write_step(
            1, deltas, observation_id="step_001_recovery_002")
        path = (self.root / "run/step_001/"
                "observation_request_step_001_recovery_002.json")
        request = parse_observation_request(path)
        self.assertTrue(request.is_recovery)
        self.assertEqual(request.request_id, written["request_id"])
        self.assertEqual(request.write_bundle_to,
                         Path(written["write_bundle_to"]))
        check_transforms_file(request)  # SHA-256 matches

    def test_bad_requests_are_named(self):
        """Unparsable JSON is retried; bad fields are named."""
        step_dir = self.root / "run/step_001"
        step_dir.mkdir(parents=True)
        path = step_dir / "observation_request.json"
        path.write_text('{"status": "awaiting_ext')  # a partial write
        with self.assertRaises(RequestNotReadable):
            parse_observation_request(path)
        path.write_text(json.dumps({"status": "awaiting_external_execution",
                                    "step": 1}))
        with self.assertRaisesRegex(MalformedRequest, "request_id") as raised:
            parse_observation_request(path)
        self.assertIsNone(raised.exception.request_id)
        path.write_text(json.dumps({
            "status": "awaiting_external_execution", "step": 2,
            "observation_id": "step_001", "request_id": "a" * 32,
            "write_bundle_to": str(self.root / "obs/step_001"),
            "relative_ee_transforms": None}))
        with self.assertRaisesRegex(MalformedRequest, "step 2") as raised:
            parse_observation_request(path)
        self.assertEqual(raised.exception.request_id, "a" * 32)

    def test_sha_mismatch_and_missing_file(self):
        deltas = translation_deltas([0, 0.05, 0], X_WC_FAKE)
        self.novaplan.write_step(1, deltas, sha256="f" * 64)
        request = parse_observation_request(
            self.root / "run/step_001/observation_request.json")
        with self.assertRaisesRegex(TransformsNotReady, "SHA-256 mismatch"):
            check_transforms_file(request)
        request.relative_ee_transforms.unlink()
        with self.assertRaisesRegex(TransformsNotReady, "not found"):
            check_transforms_file(request)

    def test_help_documents_the_protocol(self):
        parser = make_parser()
        subcommands = parser._subparsers._group_actions[0].choices
        text = subcommands["handoff"].format_help()
        for phrase in ("observation_request", "READY", "request_id",
                       "SHA-256", "depth.npy", "--run-dir",
                       "--observation-dir", "--scenario"):
            self.assertIn(phrase, text)


class TestProtocolWithFakeRobot(unittest.TestCase):
    def setUp(self):
        self.folder = tempfile.TemporaryDirectory()
        root = Path(self.folder.name)
        self.run_dir = root / "run"
        self.observation_dir = self.run_dir / "external_observations"
        self.novaplan = NovaPlanSide(self.run_dir, self.observation_dir)
        self.robot = FakeRobot()
        self.handoff = ObservationHandoff(
            self.run_dir, self.robot, config=HandoffConfig(
                transforms_grace_seconds=0.0))
        self.handoff.serve_initial_observation()

    def tearDown(self):
        self.folder.cleanup()

    def test_initial_sample(self):
        folder = self.run_dir / "handoff_sample/step_001"
        rgb = np.asarray(Image.open(folder / "start.png").convert("RGB"))
        depth = np.asarray(Image.open(folder / "start_depth.png"))
        config = json.loads((folder / "config.json").read_text())
        self.assertEqual(rgb.shape, (48, 64, 3))
        self.assertEqual(depth.dtype, np.uint16)
        self.assertEqual(int(depth[1, 1]), 900)  # 0.9 m at 1 mm per unit
        self.assertEqual(int(depth[0, 0]), 0)  # no depth
        self.assertEqual(config["depth_scale"], 0.001)
        self.assertEqual(config["intrinsics"]["fx"], 60.0)
        # No stale root-level depth prior (interop 1.5).
        self.assertFalse((self.run_dir / "handoff_sample/start_depth.png")
                         .exists())
        arguments = self.handoff.novaplan_arguments()
        self.assertIn(str(folder / "start.png"), arguments)

    def test_motion_is_mapped_from_the_camera_frame(self):
        """Deltas in C execute as the world motion, from the current TCP."""
        request = self.novaplan.write_step(
            1, translation_deltas([0.0, 0.05, 0.0], X_WC_FAKE),
            grounding_mode="standard", selected_flow="unknown")
        self.handoff.poll_once()
        ready = self.novaplan.wait_ready(request, 1.0)
        self.assertEqual(ready["status"], EXECUTED)
        (motion,) = self.robot.motions
        np.testing.assert_allclose(
            motion.X_WE[-1].translation() - motion.X_WE[0].translation(),
            [0.0, 0.05, 0.0], atol=1e-9)
        np.testing.assert_allclose(motion.X_WE[0].translation(),
                                   [0.4, 0.0, 0.4])
        read_bundle(self, Path(request["write_bundle_to"]), (48, 64))
        # A second poll does not execute the answered request again.
        self.handoff.poll_once()
        self.assertEqual(len(self.robot.motions), 1)

    def test_non_prehensile_hand_flow_starts_at_the_contact(self):
        """The closed gripper starts at the first fingertip pose."""
        deltas = translation_deltas([0.03, 0.0, 0.0], X_WC_FAKE)
        hand_poses = np.empty_like(deltas)
        hand_poses[0] = np.eye(4)
        hand_poses[0][:3, 3] = [0.05, -0.02, 0.8]  # in C
        for k in range(1, len(deltas)):
            hand_poses[k] = deltas[k] @ hand_poses[k - 1]
        request = self.novaplan.write_step(
            1, deltas, selected_flow="hand",
            grounding_mode="non_prehensile", hand_poses=hand_poses)
        self.handoff.poll_once()
        self.assertEqual(self.novaplan.wait_ready(request, 1.0)["status"],
                         EXECUTED)
        (motion,) = self.robot.motions
        np.testing.assert_allclose(
            motion.X_WE[0].translation(),
            X_WC_FAKE.multiply(hand_poses[0][:3, 3]), atol=1e-9)
        np.testing.assert_allclose(
            motion.X_WE[-1].translation() - motion.X_WE[0].translation(),
            [0.03, 0.0, 0.0], atol=1e-9)
        self.assertEqual(motion.gripper.opening_at(0.0), 0.0)  # closed

    def test_bad_sha_is_answered_without_moving(self):
        request = self.novaplan.write_step(
            1, translation_deltas([0, 0.05, 0], X_WC_FAKE),
            sha256="e" * 64)
        self.handoff.poll_once()
        ready = self.novaplan.wait_ready(request, 1.0)
        self.assertEqual(ready["status"], NOT_EXECUTED)
        self.assertIn("SHA-256 mismatch", ready["reason"])
        self.assertEqual(self.robot.motions, [])
        read_bundle(self, Path(request["write_bundle_to"]), (48, 64))

    def test_missing_transforms_and_skip_mode(self):
        request = self.novaplan.write_step(
            1, None, transforms_path=self.run_dir / "nowhere.npy")
        self.handoff.config.on_error = "skip"
        results = self.handoff.poll_once()
        self.assertEqual([r.status for r in results], [NOT_EXECUTED])
        self.assertFalse(results[0].answered)
        self.assertFalse(Path(request["write_bundle_to"], "READY").exists())
        # Answered mode writes the failure form.
        self.handoff.config.on_error = "answer"
        request = self.novaplan.write_step(
            2, None, transforms_path=self.run_dir / "nowhere.npy")
        self.handoff.poll_once()
        ready = self.novaplan.wait_ready(request, 1.0)
        self.assertIn("not found", ready["reason"])

    def test_malformed_request_does_not_stop_the_handoff(self):
        """A request without an id is logged; the next one is served."""
        step_dir = self.run_dir / "step_001"
        step_dir.mkdir(parents=True)
        (step_dir / "observation_request.json").write_text(json.dumps(
            {"status": "awaiting_external_execution", "step": 1}))
        with self.assertLogs("novaplan_drake.handoff", "ERROR"):
            self.assertEqual(self.handoff.poll_once(), [])
        request = self.novaplan.write_step(
            2, translation_deltas([0.02, 0, 0], X_WC_FAKE))
        self.handoff.poll_once()
        self.assertEqual(self.novaplan.wait_ready(request, 1.0)["status"],
                         EXECUTED)

    def test_superseded_request_is_skipped(self):
        old = self.novaplan.write_step(
            1, translation_deltas([0.02, 0, 0], X_WC_FAKE))
        old_path = self.run_dir / "step_001/observation_request.json"
        data = json.loads(old_path.read_text())
        data["requested_at"] = "2020-01-01T00:00:00+00:00"
        old_path.write_text(json.dumps(data))
        new = self.novaplan.write_step(
            2, translation_deltas([0.0, 0.02, 0], X_WC_FAKE))
        with self.assertLogs("novaplan_drake.handoff", "WARNING") as logs:
            self.handoff.poll_once()
        self.assertIn("superseded", "\n".join(logs.output))
        self.novaplan.wait_ready(new, 1.0)
        self.assertFalse(Path(old["write_bundle_to"], "READY").exists())
        self.assertEqual(len(self.robot.motions), 1)

    def test_ungraspable_object_flow_is_answered_not_executed(self):
        request = self.novaplan.write_step(
            1, translation_deltas([0.02, 0, 0], X_WC_FAKE),
            selected_flow="object", track_object="mug")
        self.handoff.poll_once()
        ready = self.novaplan.wait_ready(request, 1.0)
        self.assertEqual(ready["status"], NOT_EXECUTED)
        self.assertIn("cannot see", ready["reason"])
        self.assertEqual(self.robot.motions, [])


def serve_while(handoff, novaplan_script, on_result):
    """Runs the handoff here until `novaplan_script(answers)` (NovaPlan's
    side, in a second thread) returns; returns its answers."""
    answers, stop = [], threading.Event()

    def play():
        try:
            novaplan_script(answers)
        except Exception as error:  # reported below
            answers.append(error)
        finally:
            stop.set()
    novaplan = threading.Thread(target=play, daemon=True)
    novaplan.start()
    handoff.serve(stop_event=stop, on_result=on_result)
    novaplan.join(timeout=5)
    for answer in answers:
        if isinstance(answer, Exception):
            raise answer
    return answers


class TestHandoffInSimulation(unittest.TestCase):
    """NovaPlan's side against the simulated PickPlace station.

    The handoff runs in this (the main) thread, as in its own process;
    NovaPlan's side runs in a second thread that only reads and writes
    files, as NovaPlan would. Ground truth is sampled by the handoff's
    result callback, between requests, for the test's verdict only (the
    handoff never reads the plant).
    """

    def setUp(self):
        from novaplan_drake.handoff import HandoffStation
        from novaplan_drake.scenario import load_scenario
        self.folder = tempfile.TemporaryDirectory()
        self.addCleanup(self.folder.cleanup)
        root = Path(self.folder.name)
        self.run_dir = root / "run"
        self.observation_dir = root / "observations"
        # The PickPlace scene (red and blue blocks), its camera at 640x360.
        self.robot = HandoffStation(load_scenario(scenario_name="PickPlace"))
        self.handoff = ObservationHandoff(
            self.run_dir, self.robot, observation_dir=self.observation_dir,
            config=HandoffConfig(poll_seconds=0.05))

    def ground_truth(self):
        """X_WE of the TCP and the red block's pose X_WO."""
        from novaplan_drake.station import station_plant
        plant = station_plant(self.robot.station)
        context = plant.GetMyContextFromRoot(self.robot.context)
        tcp = plant.GetFrameByName(
            "robotiq_tcp", plant.GetModelInstanceByName("robotiq_2f85"))
        return (tcp.CalcPoseInWorld(context),
                plant.EvalBodyPoseInWorld(context,
                                          plant.GetBodyByName("block_red")))

    def play_novaplan(self, X_WC, answers):
        """NovaPlan's side: two requests, one after the other's READY."""
        novaplan = NovaPlanSide(self.run_dir, self.observation_dir)
        # Step 1: hand flow, a 5 cm translation of the end effector
        # along world y, written in the camera frame as NovaPlan does.
        request = novaplan.write_step(
            1, translation_deltas([0.0, 0.05, 0.0], X_WC),
            selected_flow="hand", grounding_mode="non_prehensile")
        answers.append((request, novaplan.wait_ready(request, 60)))
        # Recovery attempt 1: object flow of the red block, slid 6 cm
        # toward the robot (world -x): grasp, carry, release. (Not
        # lifted: the simulated pads are point contacts, which hold no
        # torque about the closing axis, so a block gripped millimetres
        # off its centre swings in the grip when lifted.)
        request = novaplan.write_step(
            1, path_deltas([[0, 0, 0], [-0.06, 0, 0]], X_WC,
                           frames_per_leg=16),
            observation_id="step_001_recovery_001",
            selected_flow="object", track_object="red block",
            folder_name="recovery/attempt_001/candidate_000_grounding")
        answers.append((request, novaplan.wait_ready(request, 90)))

    def test_novaplan_side_of_the_contract(self):
        truth = [self.ground_truth()]
        self.handoff.serve_initial_observation()
        # The initial sample (interop 1.5), before any request.
        start = self.run_dir / "handoff_sample/step_001/start.png"
        rgb = np.asarray(Image.open(start).convert("RGB"))
        self.assertEqual(rgb.shape, (360, 640, 3))
        depth_units = np.asarray(Image.open(start.parent
                                            / "start_depth.png"))
        self.assertEqual(depth_units.dtype, np.uint16)
        X_WC = self.robot.observe().X_WC
        answers = serve_while(
            self.handoff, lambda answers: self.play_novaplan(X_WC, answers),
            on_result=lambda result: truth.append(self.ground_truth()))
        self.assertEqual(len(answers), 2)
        self.assertEqual(len(truth), 3)

        # Step 1: READY echoes the request, the four files are NovaPlan's
        # formats, and the end effector moved by the requested motion.
        (request, ready), (recovery, recovery_ready) = answers
        self.assertEqual(ready["request_id"], request["request_id"])
        self.assertEqual(ready["status"], EXECUTED, ready["reason"])
        read_bundle(self, self.observation_dir / "step_001", (360, 640))
        (X_WE_start, X_WO_start), (X_WE_end, _), (_, X_WO_end) = truth
        error = np.linalg.norm(X_WE_end.translation()
                               - X_WE_start.translation() - [0, 0.05, 0])
        print(f"\nhandoff: 5 cm end-effector motion, error "
              f"{error * 1000:.2f} mm")
        self.assertLess(error, 0.005)
        rotation = X_WE_start.rotation().InvertAndCompose(
            X_WE_end.rotation()).ToAngleAxis().angle()
        self.assertLess(rotation, np.deg2rad(1.0))

        # The recovery request: grasped, carried, released.
        self.assertEqual(recovery_ready["request_id"],
                         recovery["request_id"])
        self.assertEqual(recovery_ready["status"], EXECUTED,
                         recovery_ready["reason"])
        inbox = self.observation_dir / "step_001_recovery_001"
        read_bundle(self, inbox, (360, 640))
        report = json.loads((inbox / "handoff_report.json").read_text())
        self.assertIn("grasp", report)
        # The measured gripper closed on the block (about its 50.8 mm
        # width, not on nothing) while following the flow.
        openings = [sample["gripper_opening"]
                    for sample in report["execution"]["trace"]
                    if sample["phase"] == "track"]
        held = [o for o in openings if 0.045 < o < 0.053]
        self.assertGreater(len(held), len(openings) // 2, openings)
        block_motion = X_WO_end.translation() - X_WO_start.translation()
        print(f"handoff: red block moved {np.round(block_motion, 4)} m "
              f"(asked [-0.06, 0, 0])")
        # The block follows the pads, not the TCP: where the grasp sits
        # off the block's centre (millimetres, from one noisy view, and a
        # tilted approach), closing shifts the block by that offset.
        np.testing.assert_allclose(block_motion, [-0.06, 0.0, 0.0],
                                   atol=0.012)


class TestHandoffOverLcmLoopback(unittest.TestCase):
    """The handoff with the hardware scenario: the hardware station over
    memq:// against a simulated FR3, gripper and camera that speak the
    driver's LCM messages (Drake's hardware_sim style; never a network
    address). The handoff initializes from the measured state."""

    def test_request_executes_through_the_hardware_station(self):
        from pydrake.lcm import DrakeLcm, DrakeLcmParams

        from novaplan_drake.handoff import HandoffStation
        from novaplan_drake.scenario import load_scenario
        from novaplan_drake.station import station_plant
        scenario = load_scenario(filename="hardware.yaml",
                                 scenario_name="FR3Hardware")
        scenario.lcm_buses = {"default": DrakeLcmParams(lcm_url="memq://")}
        interface = scenario.hardware_interface
        interface.arm.status_wait_timeout = 0.0
        interface.gripper.status_wait_timeout = 0.0
        for camera in interface.cameras.values():
            camera.wait_timeout = 0.0
        camera = scenario.cameras["scene_camera"].camera
        camera.width, camera.height = 320, 180  # cheaper frames over LCM
        robot = HandoffStation(scenario, lcm=DrakeLcm("memq://"),
                               simulated_hardware=True)
        self.assertTrue(robot.is_hardware)
        folder = tempfile.TemporaryDirectory()
        self.addCleanup(folder.cleanup)
        run_dir = Path(folder.name) / "run"
        handoff = ObservationHandoff(run_dir, robot, config=HandoffConfig(
            poll_seconds=0.02))
        truth_plant = station_plant(
            robot.simulated_hardware.GetSubsystemByName("station"))
        tcp = truth_plant.GetFrameByName("robotiq_tcp")

        def true_tcp():
            return tcp.CalcPoseInWorld(truth_plant.GetMyContextFromRoot(
                robot.context)).translation()
        truth = [true_tcp()]
        handoff.serve_initial_observation()
        X_WC = robot.observe().X_WC  # the scenario's hand-eye calibration
        novaplan = NovaPlanSide(run_dir,
                                run_dir / "external_observations")

        def script(answers):
            request = novaplan.write_step(
                1, translation_deltas([0.0, -0.03, 0.0], X_WC, count=5))
            answers.append((request, novaplan.wait_ready(request, 60)))
        ((request, ready),) = serve_while(
            handoff, script, on_result=lambda r: truth.append(true_tcp()))
        self.assertEqual(ready["request_id"], request["request_id"])
        self.assertEqual(ready["status"], EXECUTED, ready["reason"])
        self.assertIn("hardware", ready["provenance"])
        read_bundle(self, run_dir / "external_observations/step_001",
                    (180, 320))
        error = np.linalg.norm(truth[1] - truth[0] - [0.0, -0.03, 0.0])
        print(f"\nhandoff over LCM: 3 cm motion, error "
              f"{error * 1000:.2f} mm")
        self.assertLess(error, 0.005)


if __name__ == "__main__":
    unittest.main()
