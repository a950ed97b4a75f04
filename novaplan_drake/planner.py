"""The NovaPlan planner as a discrete-update Drake system.

Language proposes, video imagines, geometry grounds, the arm executes and
the critic verifies, step after step, with recovery (shared/DESIGN.md
sections 2 and 6). `NovaPlanPlanner` holds the episode in an abstract state
(phase, task structure, plan, history, step, attempts) and advances it in a
periodic unrestricted update. Deliberation (model calls) happens inside the
update, so simulated time stands still while it thinks, as the real arm
holds its pose.

Feedback runs through ports only: the planner writes `reference_video`
from its state and reads `grounded_motion` (computed from that reference by
the grounding system) and `motion_status` at its next update, so there is
no algebraic loop.

The search itself (beam search over text plans, generate-then-verify
selection of a rollout) is plain functions of the backends, testable
without a diagram.
"""

import copy
import dataclasses as dc
import enum
import logging
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from novaplan_drake.backends.protocols import BackendError
from novaplan_drake.backends.vlm.protocol import (
    PlanningMode,
    RolloutCandidate,
    VlmCallError,
)
from novaplan_drake.diff_ik_source import StepCommand
from novaplan_drake.motion_source import MotionReport
from novaplan_drake.planner_config import PlannerConfig  # noqa: F401
from novaplan_drake.run_recorder import RunRecorder
from novaplan_drake.types import (
    Action,
    CameraIntrinsics,
    FailureMode,
    GroundedMotion,
    GroundingMode,
    MotionStatus,
    Observation,
    RecoveryChoice,
    RecoveryMode,
    ReferenceVideo,
    Verdict,
)

LOGGER = logging.getLogger(__name__)


class Phase(str, enum.Enum):
    START = "start"
    PREPARE_STEP = "prepare_step"
    GROUND = "ground"
    EXECUTE = "execute"
    SETTLE = "settle"
    VERIFY = "verify"
    RECOVER = "recover"
    DONE = "done"
    FAILED = "failed"


@dc.dataclass
class StepRecord:
    """What happened at one step (for the history and the run directory)."""

    index: int
    action: Action
    attempts: int = 0
    verdicts: list = dc.field(default_factory=list)
    recoveries: list = dc.field(default_factory=list)
    success: bool = False


@dc.dataclass
class PlannerState:
    """The planner's abstract state."""

    phase: Phase = Phase.START
    reason: str = ""
    planning_mode: str = ""
    horizon: int = 1
    plan: list = dc.field(default_factory=list)  # Action, strategic
    plan_index: int = 0
    step: int = 0  # executed steps so far
    attempts: int = 0  # attempts at the current step
    recoveries: int = 0
    regenerations: int = 0
    current_action: Action | None = None
    # The step's sub-goal (recovery actions change current_action, not it).
    step_action: Action | None = None
    reference: ReferenceVideo = dc.field(
        default_factory=ReferenceVideo.empty)
    next_reference_id: int = 1
    # Ranked alternatives for the current action (after a rejection).
    alternatives: list = dc.field(default_factory=list)
    step_command: int = StepCommand.HOLD
    executed_motion_id: int = 0
    start_observation: Observation | None = None
    settle_until: float = 0.0
    history: list = dc.field(default_factory=list)  # StepRecord
    last_verdict: Verdict | None = None
    timings: dict = dc.field(default_factory=dict)
    events: list = dc.field(default_factory=list)  # (time, text)
    completed: bool = False


def executed_actions(history) -> list:
    """The sub-goals of the steps executed on the robot (StepRecords), oldest
    first: what the VLM protocol's `history` is. A step that failed and was
    moved on from (no recovery) was executed too."""
    return [record.action for record in history]


# ----- pure search functions ----------------------------------------------


@dc.dataclass(frozen=True)
class RankedRollout:
    action: Action
    video: object  # GeneratedVideo
    score: float
    success: bool


def rank_rollouts(vlm, goal: str, action: Action, observation, videos):
    """The rollouts of one action, best first, scored by the VLM."""
    candidates = [RolloutCandidate(candidate_id=i, video=video)
                  for i, video in enumerate(videos)]
    scores = vlm.rollout_ranking(goal, action, observation, candidates)
    ranked = [RankedRollout(action, videos[s.candidate_id], float(s.score),
                            bool(s.success)) for s in scores]
    ranked.sort(key=lambda r: (r.success, r.score), reverse=True)
    return ranked


def imagined_observation(observation: Observation, frame: np.ndarray):
    """The state a rollout imagines, as an RGB-only observation.

    Generated frames have no sensor depth; the depth is all holes (NaN),
    and the intrinsics are scaled to the frame's size.
    """
    height, width = frame.shape[:2]
    intrinsics = observation.intrinsics.scaled_to(width, height)
    return Observation(rgb=np.ascontiguousarray(frame),
                       depth=np.full((height, width), np.nan, np.float32),
                       intrinsics=intrinsics, X_WC=observation.X_WC,
                       time=observation.time,
                       camera_name=observation.camera_name)


@dc.dataclass(frozen=True)
class Beam:
    actions: tuple
    observation: Observation
    score: float
    steps_to_goal: int


def beam_search(vlm, video, goal: str, observation: Observation, *,
                horizon: int, beam_width: int, actions_per_beam: int,
                videos_per_action: int, seed: int, timings: dict,
                history=()) -> list:
    """Strategic planning: a beam search over text plans to `horizon`.

    Each beam is extended by `actions_per_beam` proposals; each proposal is
    imagined `videos_per_action` times from the beam's imagined state; the
    best rollout's final frame is the new state, scored by the VLM's
    progress estimate. `history`: the actions executed before (a re-plan
    in the middle of an episode). Returns the best plan (a list of
    Actions).
    """
    beams = [Beam((), observation, 0.0, horizon)]
    finished = []
    for depth in range(horizon):
        candidates = []
        for beam_index, beam in enumerate(beams):
            start = time.perf_counter()
            proposals = vlm.action_proposal(
                goal, beam.observation, num_proposals=actions_per_beam,
                history=tuple(history), planned_actions=beam.actions,
                horizon=horizon - depth)
            _add_time(timings, "vlm", start)
            if proposals.task_complete:
                finished.append(beam)
                continue
            for action_index, action in enumerate(proposals.proposals):
                start = time.perf_counter()
                videos = video.generate(
                    beam.observation, action, prompt=action.text,
                    num_rollouts=videos_per_action,
                    seed=seed + 1000 * depth + 100 * beam_index
                    + action_index)
                _add_time(timings, "video", start)
                start = time.perf_counter()
                ranked = rank_rollouts(vlm, goal, action, beam.observation,
                                       videos)
                best = ranked[0]
                state = imagined_observation(observation,
                                             best.video.frames[-1])
                # The executed steps too: the progress at the imagined
                # state counts them (the assembly's inserted parts).
                progress = vlm.rollout_score(
                    goal, tuple(history) + beam.actions + (action,),
                    observation, state.rgb)
                _add_time(timings, "ranking", start)
                candidates.append(Beam(
                    beam.actions + (action,), state,
                    beam.score + float(progress.confidence)
                    + (0.0 if best.success else -1.0),
                    int(progress.steps_to_goal)))
        if not candidates:
            break
        candidates.sort(key=lambda b: (b.score, -b.steps_to_goal),
                        reverse=True)
        beams = candidates[:beam_width]
        finished.extend(b for b in beams if b.steps_to_goal == 0)
        beams = [b for b in beams if b.steps_to_goal > 0]
        if not beams:
            break
    pool = finished or beams
    if not pool:
        return []
    best = max(pool, key=lambda b: (b.steps_to_goal == 0, b.score))
    return list(best.actions)


def _grounding_seconds(seconds, key: str = "total") -> float:
    """A grounding's reported time: its "total" (or `key`) when it gives
    one (the per-stage and per-backend entries are parts of it), else the
    sum of what it gives."""
    if not isinstance(seconds, dict):
        try:
            return float(seconds or 0.0)
        except (TypeError, ValueError):
            return 0.0
    if key in seconds:
        return _grounding_seconds(seconds[key])
    if key != "total":
        return 0.0
    return float(sum(_grounding_seconds(v) for v in seconds.values()))


def _action_key(action: Action | None):
    if action is None:
        return None
    return (action.verb, action.track_object, action.target,
            action.relation)


def _accepts(function, name: str) -> bool:
    import inspect
    try:
        return name in inspect.signature(function).parameters
    except (TypeError, ValueError):
        return False


def _add_time(timings: dict, key: str, start: float):
    timings[key] = timings.get(key, 0.0) + time.perf_counter() - start


# ----- the system ---------------------------------------------------------


class NovaPlanPlanner(LeafSystem):
    """The closed-loop planner (or NovaFlow's open loop).

    Input ports: `rgb_image` (ImageRgba8U), `depth_image` (ImageDepth32F),
    `camera_pose` (RigidTransform X_WC), `robot_state` (vector),
    `grounded_motion` (GroundedMotion), `motion_status` (1-vector), and
    optionally `motion_report` (MotionReport): when it is connected, a
    failed motion's reason and the source's notes go into the verdict the
    recovery policy sees and into the run's record (not connected: "the
    motion failed", nothing more).
    Output ports: `reference_video` (ReferenceVideo), `step_command`
    (1-vector StepCommand), `planner_state` (PlannerState).

    `vlm` and `video` are backends (see novaplan_drake.backends);
    `oracle_plan` is NovaFlow's task decomposition (a list of Actions), used
    only with method novaflow.
    """

    def __init__(self, *, goal: str, vlm, video,
                 intrinsics: CameraIntrinsics, num_robot_states: int = 14,
                 config: PlannerConfig = PlannerConfig(),
                 oracle_plan=None, recorder: RunRecorder | None = None,
                 camera_name: str = "scene_camera"):
        super().__init__()
        config.validate()
        if config.method == "novaflow" and not oracle_plan:
            raise ValueError("NovaPlanPlanner: method novaflow needs an "
                             "oracle_plan (the task's decomposition)")
        self._goal = goal
        self._vlm = vlm
        self._video = video
        self._config = config
        self._intrinsics = intrinsics
        self._oracle_plan = list(oracle_plan or [])
        self._recorder = recorder or RunRecorder(None)
        self._camera_name = camera_name
        width, height = intrinsics.width, intrinsics.height
        self._rgb = self.DeclareAbstractInputPort(
            "rgb_image", AbstractValue.Make(ImageRgba8U(width, height)))
        self._depth = self.DeclareAbstractInputPort(
            "depth_image", AbstractValue.Make(ImageDepth32F(width, height)))
        self._camera_pose = self.DeclareAbstractInputPort(
            "camera_pose", AbstractValue.Make(RigidTransform()))
        self._robot_state = self.DeclareVectorInputPort("robot_state",
                                                        num_robot_states)
        self._grounded = self.DeclareAbstractInputPort(
            "grounded_motion", AbstractValue.Make(GroundedMotion.empty()))
        self._motion_status = self.DeclareVectorInputPort("motion_status", 1)
        self._motion_report = self.DeclareAbstractInputPort(
            "motion_report", AbstractValue.Make(MotionReport()))
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(PlannerState()))
        ticket = {self.abstract_state_ticket(self._state_index)}
        self.DeclareAbstractOutputPort(
            "reference_video",
            lambda: AbstractValue.Make(ReferenceVideo.empty()),
            self._calc_reference, prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort("step_command", 1, self._calc_command,
                                     prerequisites_of_calc=ticket)
        self.DeclareStateOutputPort("planner_state", self._state_index)
        self.DeclarePeriodicUnrestrictedUpdateEvent(
            config.period, config.start_delay, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)

    # ----- outputs -----

    def _state(self, context) -> PlannerState:
        return context.get_abstract_state(self._state_index).get_value()

    def _calc_reference(self, context, output):
        output.set_value(self._state(context).reference)

    def _calc_command(self, context, output):
        output.SetAtIndex(0, float(self._state(context).step_command))

    # ----- helpers -----

    def _observe(self, context) -> Observation:
        from novaplan_drake.sensors import depth_from_image, rgb_from_image
        return Observation(
            rgb=rgb_from_image(self._rgb.Eval(context)),
            depth=depth_from_image(self._depth.Eval(context)),
            intrinsics=self._intrinsics,
            X_WC=self._camera_pose.Eval(context), time=context.get_time(),
            camera_name=self._camera_name)

    def _log(self, state: PlannerState, now: float, text: str):
        state.events.append((now, text))
        LOGGER.info("t=%.2f step %d: %s", now, state.step, text)

    def _publish(self, state: PlannerState, ranked: RankedRollout,
                 observation: Observation, mode=GroundingMode.AUTO,
                 contact_finger="index", contact_pixel=None):
        if self._config.method == "novaflow":
            mode = GroundingMode.OBJECT_FLOW_ONLY
        state.reference = ReferenceVideo(
            id=state.next_reference_id, video=ranked.video,
            action=ranked.action, observation=observation, mode=mode,
            contact_finger=contact_finger, contact_pixel=contact_pixel)
        state.next_reference_id += 1
        state.current_action = ranked.action
        self._recorder.write_video(state.step,
                                   f"reference_{state.reference.id}.mp4",
                                   ranked.video.frames, ranked.video.fps)

    def _step_seed(self, state: PlannerState) -> int:
        return (self._config.seed * 100003 + state.step * 101
                + state.attempts * 7 + state.regenerations)

    # ----- the update -----

    def _update(self, context, state_out):
        update_start = time.perf_counter()
        old = self._state(context)
        state = copy.copy(old)
        state.timings = dict(old.timings)
        state.events = list(old.events)
        state.history = list(old.history)
        now = context.get_time()
        # Run phases until one has to wait for the world.
        for _ in range(20):
            phase = state.phase
            try:
                waiting = self._advance(state, context, now)
            except (VlmCallError, BackendError, ValueError) as error:
                # A model that fails twice, a backend that is down or a
                # request a backend refuses: the step fails, not the run.
                self._log(state, now, f"{phase.value} failed: {error}")
                waiting = self._fail_step(state, now, str(error))
            if waiting or state.phase in (Phase.DONE, Phase.FAILED):
                break
            if state.phase == phase and phase not in (Phase.PREPARE_STEP,
                                                      Phase.RECOVER):
                break
        # The planner's whole update, model calls included: what is not in
        # the model keys (video, ranking, vlm) is the planner's own work.
        _add_time(state.timings, "planner_update", update_start)
        state_out.get_mutable_abstract_state(self._state_index).set_value(
            state)
        if state.phase in (Phase.DONE, Phase.FAILED) and old.phase not in (
                Phase.DONE, Phase.FAILED):
            self._recorder.write_json(None, "planner_summary.json", {
                "phase": state.phase, "reason": state.reason,
                "steps": state.step, "recoveries": state.recoveries,
                "timings": state.timings})
        return EventStatus.Succeeded()

    def _advance(self, state: PlannerState, context, now) -> bool:
        """Advances one phase; returns True when it must wait."""
        config = self._config
        if state.phase == Phase.START:
            return self._start(state, context, now)
        if state.phase == Phase.PREPARE_STEP:
            return self._prepare_step(state, context, now)
        if state.phase == Phase.GROUND:
            return self._ground(state, context, now)
        if state.phase == Phase.EXECUTE:
            status = MotionStatus(int(round(self._motion_status.Eval(
                context)[0])))
            if status not in (MotionStatus.DONE, MotionStatus.FAILED) or (
                    state.executed_motion_id != state.reference.id):
                return True
            self._record_execution(state, context)
            if status == MotionStatus.DONE:
                state.step_command = StepCommand.HOLD
                state.settle_until = now + config.settle_time
                state.phase = Phase.SETTLE
                return True
            state.step_command = StepCommand.HOLD
            reason = "the motion failed" + self._motion_failure(
                context, state.executed_motion_id)
            self._log(state, now, reason)
            state.last_verdict = Verdict(False, reason, FailureMode.OTHER)
            state.phase = Phase.RECOVER
            return False
        if state.phase == Phase.SETTLE:
            if now + 1e-9 < state.settle_until:
                return True
            state.phase = Phase.VERIFY
            return False
        if state.phase == Phase.VERIFY:
            return self._verify(state, context, now)
        if state.phase == Phase.RECOVER:
            return self._recover(state, context, now)
        return True

    def _motion_report_of(self, context, motion_id: int):
        """The source's report of motion `motion_id`, or None without a
        connected report of that motion."""
        if not self._motion_report.HasValue(context):
            return None
        report = self._motion_report.Eval(context)
        return report if report.motion_id == motion_id else None

    def _record_execution(self, state, context):
        """execution_<motion id>.json in the step's folder: how the source
        ended the motion and its notes (a search by touch, a back-off),
        for a run's reader; kept for motions that succeed too."""
        report = self._motion_report_of(context, state.executed_motion_id)
        if report is None:
            return
        self._recorder.write_json(
            state.step, f"execution_{report.motion_id}.json", {
                "motion_id": report.motion_id,
                "status": MotionStatus(report.status).name.lower(),
                "reason": report.reason,
                "failure_kind": report.failure_kind,
                "failed_phase": report.failed_phase,
                "phase_durations": dict(report.phase_durations),
                "notes": list(report.notes)})

    def _motion_failure(self, context, motion_id: int) -> str:
        """': <reason> (<notes>)' of the source's report of the failed
        motion, or '' without a connected report of that motion."""
        report = self._motion_report_of(context, motion_id)
        if report is None or not report.reason:
            return ""
        notes = "; ".join(report.notes)
        return f": {report.reason}" + (f" ({notes})" if notes else "")

    def _start(self, state, context, now) -> bool:
        config = self._config
        observation = self._observe(context)
        if config.method == "novaflow":
            state.planning_mode = "oracle"
            state.plan = list(self._oracle_plan)
            state.horizon = len(state.plan)
            self._log(state, now, f"NovaFlow: oracle plan of "
                                  f"{len(state.plan)} steps")
            state.phase = Phase.PREPARE_STEP
            return False
        # A re-plan (RecoveryMode.REPLAN) starts here again: what was done
        # counts (without it the assembly's re-plan began with the peg
        # already inserted, 2026-12-25).
        history = executed_actions(state.history)
        start = time.perf_counter()
        structure = self._vlm.task_structure(self._goal, observation,
                                             history)
        _add_time(state.timings, "vlm", start)
        mode = config.planning_mode
        if mode == "auto":
            mode = ("strategic" if structure.planning_mode
                    == PlanningMode.STRATEGIC else "greedy")
        state.planning_mode = mode
        state.horizon = (min(max(structure.horizon, 1), config.max_horizon)
                         if mode == "strategic" else 1)
        self._recorder.write_json(None, "task_structure.json", structure)
        self._log(state, now, f"task structure: {mode}, horizon "
                              f"{state.horizon}")
        if mode == "strategic":
            state.plan = beam_search(
                self._vlm, self._video, self._goal, observation,
                horizon=state.horizon, beam_width=config.beam_width,
                actions_per_beam=config.actions_per_beam,
                videos_per_action=config.videos_per_action,
                seed=self._step_seed(state), timings=state.timings,
                history=history)
            state.plan_index = 0
            self._recorder.write_json(None, "plan.json", state.plan)
            self._log(state, now, "plan: " + " | ".join(
                a.text for a in state.plan))
        state.phase = Phase.PREPARE_STEP
        return False

    def _prepare_step(self, state, context, now) -> bool:
        config = self._config
        if state.step >= config.max_steps:
            state.phase = Phase.FAILED
            state.reason = f"step budget of {config.max_steps} spent"
            return True
        observation = self._observe(context)
        state.start_observation = observation
        state.regenerations = 0
        seed = self._step_seed(state)
        if config.method == "novaflow":
            if state.plan_index >= len(state.plan):
                state.phase = Phase.DONE
                state.completed = True
                state.reason = "the oracle plan is done"
                return True
            action = state.plan[state.plan_index]
            ranked = self._generate_ranked(state, action, observation,
                                           config.novaflow_rollouts, seed)
            state.alternatives = ranked[1:]
            self._publish(state, ranked[0], observation)
            state.phase = Phase.GROUND
            return False
        # NovaPlan: is the task done?
        start = time.perf_counter()
        completion = self._vlm.task_complete(
            self._goal, observation, executed_actions(state.history))
        _add_time(state.timings, "vlm", start)
        if completion.complete:
            state.phase = Phase.DONE
            state.completed = True
            state.reason = completion.reason or "task complete"
            return True
        if state.planning_mode == "strategic" and state.attempts == 0:
            # A plan step that repeats a verified step (the look-ahead
            # misjudged an imagined state) is dropped.
            done = {_action_key(r.action) for r in state.history
                    if r.success}
            while (state.plan_index < len(state.plan) and _action_key(
                    state.plan[state.plan_index]) in done):
                self._log(state, now, "dropping a repeated plan step: "
                          f"{state.plan[state.plan_index].text!r}")
                state.plan_index += 1
        if state.planning_mode == "strategic" and state.plan_index < len(
                state.plan) and state.attempts == 0:
            actions = [state.plan[state.plan_index]]
        elif state.attempts > 0 and state.step_action is not None:
            actions = [state.step_action]
        else:
            start = time.perf_counter()
            proposals = self._vlm.action_proposal(
                self._goal, observation, num_proposals=config.num_candidates,
                history=executed_actions(state.history))
            _add_time(state.timings, "vlm", start)
            if proposals.task_complete:
                state.phase = Phase.DONE
                state.completed = True
                state.reason = "the model proposes no further action"
                return True
            actions = list(proposals.proposals)
            self._recorder.write_json(state.step, "proposals.json",
                                      proposals)
        # At execution the video is re-generated from the current real
        # observation; candidates are shared among the proposed actions.
        per_action = max(config.execution_candidates // len(actions), 1)
        ranked = []
        for index, action in enumerate(actions):
            ranked.extend(self._generate_ranked(
                state, action, observation, per_action, seed + 13 * index))
        ranked.sort(key=lambda r: (r.success, r.score), reverse=True)
        self._recorder.write_json(state.step, "scores.json", [
            {"action": r.action.text, "score": r.score,
             "success": r.success, "seed": r.video.seed} for r in ranked])
        state.alternatives = ranked[1:]
        self._publish(state, ranked[0], observation)
        state.step_action = ranked[0].action
        state.phase = Phase.GROUND
        return False

    def _generate_ranked(self, state, action, observation, count, seed):
        start = time.perf_counter()
        prompt = action.text
        if self._config.method == "novaplan":
            prompt = self._vlm.video_prompt_extension(
                action, observation,
                video_backend=self._config.video_backend_name)
        videos = self._video.generate(observation, action, prompt=prompt,
                                      num_rollouts=count, seed=seed)
        _add_time(state.timings, "video", start)
        start = time.perf_counter()
        if self._config.method == "novaflow":
            # No critic in NovaFlow: the rollouts are taken in order, and
            # grounding rejection does the sampling.
            ranked = [RankedRollout(action, v, 0.0, True) for v in videos]
        else:
            ranked = rank_rollouts(self._vlm, self._goal, action,
                                   observation, videos)
        _add_time(state.timings, "ranking", start)
        return ranked

    def _ground(self, state, context, now) -> bool:
        config = self._config
        motion = self._grounded.Eval(context)
        if motion.id != state.reference.id:
            return True  # the grounding has not seen this reference yet
        # The grounding may have run inside another system's event (the
        # motion source reads the same port); it reports its own time.
        seconds = motion.quality.get("seconds")
        state.timings["grounding"] = state.timings.get(
            "grounding", 0.0) + _grounding_seconds(seconds)
        state.timings["grounding_backends"] = state.timings.get(
            "grounding_backends", 0.0) + _grounding_seconds(seconds,
                                                            "backends")
        self._recorder.write_grounded_motion(state.step, motion,
                                             state.reference.observation.X_WC)
        if motion.valid:
            state.step_command = StepCommand.EXECUTE
            state.executed_motion_id = motion.id
            state.attempts += 1
            state.phase = Phase.EXECUTE
            self._log(state, now, f"executing {state.current_action.text!r} "
                                  f"({motion.source.value} flow)")
            return True
        self._log(state, now, f"grounding rejected: "
                              f"{motion.rejection_reason}")
        state.regenerations += 1
        if state.regenerations > config.max_regenerations:
            return self._fail_step(state, now, "grounding rejected "
                                   f"{state.regenerations} videos: "
                                   f"{motion.rejection_reason}")
        observation = state.reference.observation
        if state.alternatives:
            ranked = state.alternatives[0]
            state.alternatives = state.alternatives[1:]
        else:
            count = (config.novaflow_rollouts if config.method == "novaflow"
                     else config.execution_candidates)
            fresh = self._generate_ranked(
                state, state.current_action, observation, count,
                self._step_seed(state) + 7919)
            ranked, state.alternatives = fresh[0], fresh[1:]
        self._publish(state, ranked, observation, state.reference.mode,
                      state.reference.contact_finger,
                      state.reference.contact_pixel)
        return False

    def _verify(self, state, context, now) -> bool:
        config = self._config
        observation = self._observe(context)
        record = StepRecord(index=state.step,
                            action=state.step_action or state.current_action,
                            attempts=state.attempts)
        if config.method == "novaflow":
            state.step += 1
            state.plan_index += 1
            state.attempts = 0
            record.success = True
            state.history.append(record)
            state.phase = Phase.PREPARE_STEP
            return False
        target = state.reference.video.frames[-1]
        start = time.perf_counter()
        # Judged against the step's sub-goal (a recovery poke's own action
        # is only the means).
        verdict = self._vlm.transition_verification(
            state.step_action or state.current_action,
            state.start_observation, observation,
            imagined_observation(observation, target))
        _add_time(state.timings, "vlm", start)
        state.last_verdict = verdict
        self._recorder.write_json(state.step,
                                  f"verdict_{state.attempts}.json", verdict)
        self._log(state, now, f"verdict: {verdict.success} "
                              f"({verdict.reason})")
        if verdict.success:
            record.success = True
            record.verdicts.append(verdict)
            state.history.append(record)
            state.step += 1
            state.attempts = 0
            if state.planning_mode == "strategic":
                state.plan_index += 1
            state.phase = Phase.PREPARE_STEP
            return False
        state.phase = Phase.RECOVER
        return False

    def _recover(self, state, context, now) -> bool:
        config = self._config
        if (config.method == "novaflow" or not config.recovery_enabled):
            # Without recovery a failed step is simply over: move on.
            state.history.append(StepRecord(state.step, state.current_action,
                                            state.attempts, [
                                                state.last_verdict]))
            state.step += 1
            state.attempts = 0
            state.plan_index += 1
            state.phase = Phase.PREPARE_STEP
            return False
        if (state.attempts >= config.max_attempts_per_step
                or state.recoveries >= config.max_recoveries):
            return self._fail_step(state, now, "attempts exhausted")
        observation = self._observe(context)
        target_frame = state.reference.video.frames[-1]
        step_action = state.step_action or state.current_action
        start = time.perf_counter()
        choice: RecoveryChoice = self._vlm.recovery_policy(
            self._goal, step_action, observation,
            imagined_observation(observation, target_frame),
            state.last_verdict, history=executed_actions(state.history))
        _add_time(state.timings, "vlm", start)
        state.recoveries += 1
        self._recorder.write_json(state.step,
                                  f"recovery_{state.recoveries}.json",
                                  choice)
        self._log(state, now, f"recovery: {choice.mode.value}")
        action = step_action
        if choice.mode == RecoveryMode.REPLAN:
            state.attempts = 0
            state.current_action = None
            state.step_action = None
            if state.planning_mode == "strategic":
                state.phase = Phase.START
            else:
                state.phase = Phase.PREPARE_STEP
            return False
        if choice.mode == RecoveryMode.RETRY:
            state.phase = Phase.PREPARE_STEP
            return False
        state.start_observation = observation
        seed = self._step_seed(state) + 31 * state.recoveries
        mode, finger, pixel = GroundingMode.AUTO, "index", None
        if choice.mode == RecoveryMode.NON_PREHENSILE:
            # The poke keeps the step's target: what the object must line
            # up with (the recovery prompt says so too).
            action = Action(text=choice.prompt or f"poke the "
                            f"{action.track_object}",
                            track_object=action.track_object, verb="push",
                            object=action.track_object,
                            target=action.target, relation=action.relation)
            mode = GroundingMode.NON_PREHENSILE
            finger, pixel = choice.contact_finger, choice.contact_pixel
        extra = {}
        if mode == GroundingMode.NON_PREHENSILE and _accepts(
                self._video.generate, "contact_finger"):
            # The embedded twin reads the contact structurally; a remote
            # model reads it from the prompt.
            extra = {"contact_finger": finger, "contact_pixel": pixel}
        start = time.perf_counter()
        videos = self._video.generate(
            observation, action, prompt=choice.prompt or action.text,
            num_rollouts=config.execution_candidates, seed=seed,
            last_frame=target_frame, **extra)
        _add_time(state.timings, "video", start)
        start = time.perf_counter()
        ranked = rank_rollouts(self._vlm, self._goal, action, observation,
                               videos)
        _add_time(state.timings, "ranking", start)
        state.alternatives = ranked[1:]
        state.regenerations = 0
        self._publish(state, ranked[0], observation, mode, finger, pixel)
        # Keep the original action for verification against its target.
        state.current_action = action
        state.phase = Phase.GROUND
        return False

    def _fail_step(self, state, now, reason) -> bool:
        state.step_command = StepCommand.HOLD
        if (self._config.method == "novaplan"
                and self._config.recovery_enabled
                and state.recoveries < self._config.max_recoveries
                and state.attempts < self._config.max_attempts_per_step):
            state.recoveries += 1
            state.attempts += 1
            state.current_action = None
            state.step_action = None
            state.phase = Phase.PREPARE_STEP
            self._log(state, now, f"step failed ({reason}); re-planning it")
            return True
        state.phase = Phase.FAILED
        state.reason = reason
        return True
