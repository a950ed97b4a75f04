"""Tests of the NovaPlan planner's update logic through forced events.

The backends are scripted fakes; the world (camera, grounding, motion
status) is fixed input values, changed between forced updates.
"""

import json
import tempfile
import unittest
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from fake_backends import FakeVideo, FakeVlm
from novaplan_drake.backends.vlm.protocol import VlmCallError
from novaplan_drake.planner import (
    NovaPlanPlanner,
    Phase,
    PlannerConfig,
    beam_search,
)
from novaplan_drake.diff_ik_source import StepCommand
from novaplan_drake.motion_source import MotionReport
from novaplan_drake.run_recorder import RunRecorder
from novaplan_drake.types import (
    Action,
    CameraIntrinsics,
    GroundedMotion,
    GroundingMode,
    MotionSourceKind,
    MotionStatus,
    Observation,
    RecoveryMode,
)

INTRINSICS = CameraIntrinsics(8, 6, 8.0, 8.0, 4.0, 3.0)


def valid_motion(motion_id):
    return GroundedMotion(id=motion_id, source=MotionSourceKind.OBJECT,
                          valid=True, times=np.array([0.0, 1.0]),
                          X_WE=(RigidTransform(), RigidTransform()))


class PlannerHarness(unittest.TestCase):
    def make(self, vlm=None, video=None, recorder=None, **config):
        self.vlm = vlm or FakeVlm()
        self.video = video or FakeVideo()
        self.dut = NovaPlanPlanner(
            goal="stack the blocks", vlm=self.vlm, video=self.video,
            intrinsics=INTRINSICS,
            config=PlannerConfig(**{"execution_candidates": 4,
                                    "settle_time": 0.5, **config}),
            oracle_plan=config.get("method") == "novaflow" and [
                Action("put the red block on the blue block", "block_red",
                       target="block_blue", relation="on")] or None,
            recorder=recorder)
        self.context = self.dut.CreateDefaultContext()
        dut, context = self.dut, self.context
        dut.GetInputPort("rgb_image").FixValue(context, ImageRgba8U(8, 6))
        depth = ImageDepth32F(8, 6)
        depth.mutable_data[:] = 1.0
        dut.GetInputPort("depth_image").FixValue(context, depth)
        dut.GetInputPort("camera_pose").FixValue(context, RigidTransform())
        dut.GetInputPort("robot_state").FixValue(context, np.zeros(14))
        self.set_world(GroundedMotion.empty(), MotionStatus.IDLE)

    def set_world(self, motion, status):
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        self.dut.GetInputPort("motion_status").FixValue(self.context,
                                                        [float(status)])

    def update(self, dt=0.1):
        """One forced update on a cloned context, then time moves on."""
        scratch = self.context.Clone()
        self.dut.CalcForcedUnrestrictedUpdate(
            context=self.context, state=scratch.get_mutable_state())
        self.context.SetTimeStateAndParametersFrom(scratch)
        self.context.SetTime(self.context.get_time() + dt)
        return self.state()

    def state(self):
        return self.dut.GetOutputPort("planner_state").Eval(self.context)

    def reference(self):
        return self.dut.GetOutputPort("reference_video").Eval(self.context)

    def command(self):
        return self.dut.GetOutputPort("step_command").Eval(self.context)[0]

    def run_step(self, verdict_updates=3):
        """Grounds, executes and settles the current reference."""
        reference = self.reference()
        self.set_world(valid_motion(reference.id), MotionStatus.RUNNING)
        state = self.update()
        self.assertEqual(state.phase, Phase.EXECUTE)
        self.set_world(valid_motion(reference.id), MotionStatus.DONE)
        for _ in range(verdict_updates + 5):
            state = self.update()
            if state.phase not in (Phase.SETTLE, Phase.EXECUTE):
                break
        return state


class TestPhases(PlannerHarness):
    def test_start_proposes_and_publishes_a_reference(self):
        """The first update decides greedy planning and publishes video 1."""
        self.make()
        state = self.update()
        self.assertEqual(state.planning_mode, "greedy")
        self.assertEqual(state.phase, Phase.GROUND)
        reference = self.reference()
        self.assertEqual(reference.id, 1)
        self.assertEqual(self.command(), StepCommand.HOLD)
        # Two proposals share the 4 execution candidates: 2 videos each;
        # the best-scored rollout (highest seed % 10) is chosen.
        self.assertEqual([c["num_rollouts"] for c in self.video.calls],
                         [2, 2])
        all_seeds = [c["seed"] + i for c in self.video.calls
                     for i in range(c["num_rollouts"])]
        self.assertEqual(reference.video.seed % 10,
                         max(seed % 10 for seed in all_seeds))
        self.assertEqual(reference.mode, GroundingMode.AUTO)

    def test_valid_grounding_executes(self):
        """A valid grounded motion with the reference's id starts execution."""
        self.make()
        self.update()
        self.set_world(valid_motion(1), MotionStatus.IDLE)
        state = self.update()
        self.assertEqual(state.phase, Phase.EXECUTE)
        self.assertEqual(self.command(), StepCommand.EXECUTE)

    def test_a_failed_motion_s_reason_reaches_the_verdict(self):
        """With the source's report connected, the verdict of a failed
        motion says why it failed and what the source did after; without
        it (or for another motion) it says only that it failed."""
        for report_id, expected in (
                (1, "the motion failed: collision on path: track of motion "
                    "1 would collide (after the failure: returned to the "
                    "ready pose)"),
                (2, "the motion failed"), (None, "the motion failed")):
            self.make()
            if report_id is not None:
                self.dut.GetInputPort("motion_report").FixValue(
                    self.context, MotionReport(
                        motion_id=report_id, status=MotionStatus.FAILED,
                        reason="collision on path: track of motion 1 "
                               "would collide",
                        notes=("after the failure: returned to the ready "
                               "pose",)))
            self.update()
            self.set_world(valid_motion(1), MotionStatus.IDLE)
            self.assertEqual(self.update().phase, Phase.EXECUTE)
            self.set_world(valid_motion(1), MotionStatus.FAILED)
            state = self.update()  # recovers, and grounds the new video
            self.assertEqual(state.recoveries, 1)
            self.assertEqual(state.last_verdict.reason, expected)

    def test_each_executed_motion_is_recorded_with_the_source_s_notes(self):
        """execution_<id>.json keeps how the source ended the motion and its
        notes, for a motion that succeeds as for one that fails."""
        run_dir = Path(tempfile.mkdtemp(prefix="planner_execution_"))
        self.make(recorder=RunRecorder(run_dir))
        self.dut.GetInputPort("motion_report").FixValue(
            self.context, MotionReport(
                motion_id=1, status=MotionStatus.DONE,
                phase_durations={"track": 4.5},
                notes=("the descent stalled at t=3.10 s; searched by touch "
                       "1.5 s and went in 1.2 mm and 2.4 deg from where it "
                       "stalled",)))
        self.update()
        state = self.run_step()
        self.assertEqual(state.step, 1)
        record = json.loads(
            (run_dir / "step_000" / "execution_1.json").read_text())
        self.assertEqual(record["status"], "done")
        self.assertEqual(record["phase_durations"], {"track": 4.5})
        self.assertIn("searched by touch", record["notes"][0])
        # A report of another motion is not written as this one's.
        self.assertEqual(sorted(p.name for p in run_dir.rglob(
            "execution_*.json")), ["execution_1.json"])

    def test_stale_grounding_waits(self):
        """A grounded motion of an older reference is not executed."""
        self.make()
        self.update()
        self.set_world(valid_motion(99), MotionStatus.IDLE)
        self.assertEqual(self.update().phase, Phase.GROUND)

    def test_rejected_grounding_regenerates_then_gives_up(self):
        """Rejections move to the next rollout, bounded by max_regenerations."""
        self.make(max_regenerations=2, max_attempts_per_step=1,
                  recovery_enabled=False)
        self.update()
        ids = [self.reference().id]
        for _ in range(3):
            self.set_world(GroundedMotion.rejected(self.reference().id,
                                                   "hand out of view"),
                           MotionStatus.IDLE)
            state = self.update()
            ids.append(self.reference().id)
        self.assertEqual(ids[:3], [1, 2, 3])
        self.assertEqual(state.phase, Phase.FAILED)
        self.assertIn("hand out of view", state.reason)

    def test_success_advances_to_the_next_step(self):
        """Done + settle + a true verdict advance the step."""
        self.make()
        self.update()
        executed = self.reference().action
        state = self.run_step()
        self.assertEqual(state.step, 1)
        self.assertEqual(state.history[0].action, executed)
        self.assertIn("transition_verification", self.vlm.calls)

    def test_settle_time_is_waited(self):
        """Verification happens only after settle_time past the motion."""
        self.make(settle_time=0.35)
        self.update()
        self.set_world(valid_motion(1), MotionStatus.RUNNING)
        self.update()
        self.set_world(valid_motion(1), MotionStatus.DONE)
        # DONE is seen at t = 0.2: the planner looks again at t >= 0.55.
        for _ in range(4):  # t = 0.2, 0.3, 0.4, 0.5
            self.assertEqual(self.update().phase, Phase.SETTLE)
        self.assertNotEqual(self.update().phase, Phase.SETTLE)

    def test_failed_verification_recovers_non_prehensile(self):
        """A false verdict asks for recovery; a poke goes first-last-frame."""
        self.make(vlm=FakeVlm(verdicts=[False]))
        self.update()
        first = self.reference()
        state = self.run_step()
        self.assertEqual(state.phase, Phase.GROUND)
        self.assertEqual(state.recoveries, 1)
        reference = self.reference()
        self.assertEqual(reference.mode, GroundingMode.NON_PREHENSILE)
        self.assertEqual(reference.contact_pixel, (3, 2))
        self.assertEqual(reference.action.verb, "push")
        np.testing.assert_array_equal(self.video.calls[-1]["last_frame"],
                                      first.video.frames[-1])

    def test_recovery_sees_the_steps_executed_before(self):
        """The recovery policy gets the history (the embedded VLM takes a
        part out of the board only once)."""
        self.make(vlm=FakeVlm(verdicts=[True, False]))
        self.update()
        executed = self.reference().action
        self.run_step()
        while self.update().phase == Phase.PREPARE_STEP:
            pass
        self.run_step()
        self.assertEqual(self.vlm.recovery_histories, [(executed,)])

    def test_attempts_are_bounded(self):
        """Always-false verdicts end the episode after the attempt bound."""
        self.make(vlm=FakeVlm(verdicts=[False] * 20,
                              recovery=RecoveryMode.RETRY),
                  max_attempts_per_step=2, max_recoveries=10)
        self.update()
        for _ in range(10):
            state = self.run_step()
            if state.phase == Phase.FAILED:
                break
            while state.phase == Phase.PREPARE_STEP:
                state = self.update()
        self.assertEqual(state.phase, Phase.FAILED)
        self.assertLessEqual(state.attempts, 3)

    def test_task_complete_ends_the_episode(self):
        """When the critic says the task is done, the planner is DONE."""
        self.make(vlm=FakeVlm(complete_after=1))
        self.update()
        state = self.run_step()
        self.assertEqual(state.phase, Phase.DONE)
        self.assertTrue(state.completed)
        self.assertEqual(self.command(), StepCommand.HOLD)

    def test_model_failure_fails_the_step_not_the_run(self):
        """A VlmCallError during proposal becomes a failed step."""
        class Broken(FakeVlm):
            def action_proposal(self, *args, **kwargs):
                raise VlmCallError("action_proposal", "off-schema twice", 2)
        self.make(vlm=Broken(), recovery_enabled=False)
        state = self.update()
        self.assertEqual(state.phase, Phase.FAILED)
        self.assertIn("off-schema", state.reason)

    def test_novaflow_is_open_loop(self):
        """NovaFlow follows the oracle plan without verification."""
        self.make(method="novaflow")
        state = self.update()
        self.assertEqual(state.planning_mode, "oracle")
        self.assertEqual(self.reference().mode,
                         GroundingMode.OBJECT_FLOW_ONLY)
        self.assertEqual(self.video.calls[0]["num_rollouts"], 4)
        state = self.run_step()
        self.assertEqual(state.phase, Phase.DONE)
        self.assertNotIn("transition_verification", self.vlm.calls)
        self.assertNotIn("task_structure", self.vlm.calls)

    def test_config_errors_are_named(self):
        """Bad planner settings are refused by name."""
        with self.assertRaisesRegex(ValueError, "method"):
            PlannerConfig(method="pi0")
        with self.assertRaisesRegex(ValueError, "beam_width"):
            PlannerConfig(beam_width=0)


class TestBeamSearch(unittest.TestCase):
    def test_beam_search_keeps_the_best_plan(self):
        """The plan with the highest imagined progress wins."""
        red = Action("put red on blue", "block_red", target="block_blue",
                     relation="on")
        green = Action("put green on red", "block_green", target="block_red",
                       relation="on")
        vlm = FakeVlm(proposals=[green, red], progress={
            ("block_green",): (0.2, 2), ("block_red",): (0.6, 1),
            ("block_red", "block_green"): (0.9, 0),
            ("block_red", "block_red"): (0.1, 1),
            ("block_green", "block_green"): (0.1, 2),
            ("block_green", "block_red"): (0.3, 1)})
        observation = Observation(
            rgb=np.zeros((6, 8, 3), np.uint8),
            depth=np.ones((6, 8), np.float32), intrinsics=INTRINSICS,
            X_WC=RigidTransform())
        timings = {}
        plan = beam_search(vlm, FakeVideo(), "stack", observation, horizon=2,
                           beam_width=2, actions_per_beam=2,
                           videos_per_action=4, seed=0, timings=timings)
        self.assertEqual([a.track_object for a in plan],
                         ["block_red", "block_green"])
        self.assertGreater(timings["video"], 0.0)

    def test_strategic_mode_plans_first(self):
        """A strategic task structure runs the beam search at the start."""
        harness = PlannerHarness()
        harness.make(vlm=FakeVlm(strategic=True, horizon=2))
        state = harness.update()
        self.assertEqual(state.planning_mode, "strategic")
        self.assertEqual(len(state.plan), 2)
        self.assertIn("rollout_score", harness.vlm.calls)

    def test_a_replan_keeps_what_was_done(self):
        """A re-plan in the middle of a strategic episode (recovery REPLAN)
        starts the task structure and the beam search from the steps
        executed so far, not from nothing (the assembly's re-plan began
        again with the peg already inserted)."""
        harness = PlannerHarness()
        harness.make(vlm=FakeVlm(strategic=True, horizon=2,
                                 verdicts=[True, False],
                                 recovery=RecoveryMode.REPLAN))
        harness.update()
        vlm = harness.vlm
        self.assertEqual(vlm.structure_histories, [()])
        executed = harness.reference().action
        harness.run_step()
        while harness.update().phase == Phase.PREPARE_STEP:
            pass
        calls = len(vlm.proposal_histories)
        state = harness.run_step()
        while state.phase in (Phase.RECOVER, Phase.START,
                              Phase.PREPARE_STEP):
            state = harness.update()
        self.assertEqual(state.recoveries, 1)
        self.assertEqual(vlm.structure_histories, [(), (executed,)])
        self.assertTrue(vlm.proposal_histories[calls:])
        self.assertTrue(all(h == (executed,)
                            for h in vlm.proposal_histories[calls:]))


if __name__ == "__main__":
    unittest.main()
