"""Scripted fake backends for planner tests (no rendering, no models)."""

import numpy as np

from novaplan_drake.backends.vlm.protocol import (
    ActionProposals,
    PlanningMode,
    RolloutProgress,
    RolloutScore,
    TaskCompletion,
    TaskStructure,
)
from novaplan_drake.types import (
    Action,
    FailureMode,
    GeneratedVideo,
    RecoveryChoice,
    RecoveryMode,
    Verdict,
)


def make_video(seed, value=0, size=(8, 6)):
    width, height = size
    frames = np.full((5, height, width, 3), value % 256, dtype=np.uint8)
    frames[-1, 0, 0, 0] = seed % 256
    return GeneratedVideo(frames=frames, fps=16.0, prompt="", seed=seed,
                          backend="fake")


class FakeVideo:
    """Videos whose ranking score is their seed modulo 10."""

    def __init__(self):
        self.calls = []

    def generate(self, first_frame, action, *, prompt="", num_rollouts=1,
                 seed=0, last_frame=None):
        self.calls.append(dict(action=action, num_rollouts=num_rollouts,
                               seed=seed, last_frame=last_frame))
        return [make_video(seed + i, value=i) for i in range(num_rollouts)]


class FakeVlm:
    """A scripted VisionLanguageModel."""

    def __init__(self, *, strategic=False, horizon=1, proposals=None,
                 verdicts=None, recovery=RecoveryMode.NON_PREHENSILE,
                 complete_after=None, progress=None):
        self.strategic = strategic
        self.horizon = horizon
        self.proposals = proposals or [
            Action("put the red block on the blue block", "block_red",
                   target="block_blue", relation="on"),
            Action("put the green block on the blue block", "block_green",
                   target="block_blue", relation="on")]
        self.verdicts = list(verdicts or [])
        self.recovery = recovery
        self.complete_after = complete_after
        self.progress = progress or {}
        self.calls = []
        self.recovery_histories = []
        self.structure_histories = []
        self.proposal_histories = []
        self.successes = 0

    def task_structure(self, goal, observation, history=(), *,
                       horizon_bounds=(1, 8)):
        self.calls.append("task_structure")
        self.structure_histories.append(tuple(history))
        mode = (PlanningMode.STRATEGIC if self.strategic
                else PlanningMode.GREEDY)
        return TaskStructure(planning_mode=mode, horizon=self.horizon,
                             is_coupled=self.strategic,
                             plan_in_advance_allowed=self.strategic)

    def action_proposal(self, goal, observation, *, num_proposals,
                        history=(), planned_actions=(), horizon=1,
                        constraint_context=""):
        self.calls.append("action_proposal")
        self.proposal_histories.append(tuple(history))
        return ActionProposals(proposals=tuple(
            self.proposals[:num_proposals]))

    def video_prompt_extension(self, action, observation, *,
                               video_backend=""):
        return action.text + " (extended)"

    def rollout_ranking(self, goal, action, observation, candidates):
        self.calls.append("rollout_ranking")
        return tuple(RolloutScore(
            candidate_id=c.candidate_id, success=True,
            score=0.3 + 0.07 * (c.video.seed % 10),
            correct_object_moved=1.0, physically_plausible=1.0,
            flow_matches_action=1.0, final_frame_matches_subgoal=1.0)
            for c in candidates)

    def rollout_score(self, goal, actions, observation, final_image):
        self.calls.append("rollout_score")
        key = tuple(a.track_object for a in actions)
        confidence, steps = self.progress.get(key, (0.1, 1))
        return RolloutProgress(confidence=confidence, steps_to_goal=steps)

    def transition_verification(self, action, start, current, target):
        self.calls.append("transition_verification")
        success = self.verdicts.pop(0) if self.verdicts else True
        if success:
            self.successes += 1
            return Verdict(True, "placed")
        return Verdict(False, "1.5 cm off", FailureMode.MISALIGNMENT)

    def recovery_policy(self, goal, action, current, target, verdict, *,
                        previous_recovery_actions=(), history=()):
        self.calls.append("recovery_policy")
        self.recovery_histories.append(tuple(history))
        if self.recovery == RecoveryMode.NON_PREHENSILE:
            return RecoveryChoice(RecoveryMode.NON_PREHENSILE,
                                  prompt="poke it", contact_pixel=(3, 2),
                                  contact_finger="index")
        return RecoveryChoice(self.recovery)

    def task_complete(self, goal, observation, history=()):
        self.calls.append("task_complete")
        done = (self.complete_after is not None
                and self.successes >= self.complete_after)
        return TaskCompletion(done, "all blocks placed" if done else "")
