"""The embedded VLM: a geometric reasoner that answers every contract.

`EmbeddedVlm` implements `VisionLanguageModel` on the CPU with no weights.
It reads what a real VLM would be shown, and nothing else: the RGB-D
`Observation` (rgb, depth, intrinsics, X_WC) and the pixels of generated
videos and target frames; never simulator state, labels or a video's
hidden channels or metadata (shared/DESIGN.md section 5). Per call it

1. perceives a scene graph (scene_graph.py) of each image: an Observation
   with its own camera and depth; a bare RGB array through the camera of
   the Observation it is shown with, or else of the last Observation this
   model saw (a video keeps its conditioning frame's camera);
2. parses the task instruction (instructions.py; an instruction outside the
   grammar is a failed call naming the accepted forms);
3. reasons about the task in the scene (task_state.py) or judges rollouts
   from their frames (rollout_analysis.py) and transitions from perceived
   poses;
4. writes the reply as the contract's JSON object and sends it through
   `contracts.validate_reply`, the same door a remote model's reply goes
   through. An off-schema reply would be a VlmCallError, never a default.

Deterministic: with the default error rates every reply is a function of
its inputs alone. `error_rate` emulates a fallible model: with that
probability (drawn from a generator seeded by `seed`, the contract and the
number of calls of that contract so far, so a run is reproducible from its
seed) a reply is made wrong but stays on-schema (a proposal moves the wrong
object, a verdict flips, a ranking is shuffled, another recovery mode is
chosen, completion flips). `call_failure_rate` makes calls fail outright
(VlmCallError), as a server that times out would.

Verification compares the track object's pose in the post-execution image
with its pose in the target image, both from the same silhouette estimator
(so their biases cancel), or, for a block put on a block, with the sub-goal
centred on that block (an imagined target can be off itself): success
within `success_tolerance_m` (1 cm) at the same support height, or for a
block put into a bin, resting on that bin's floor anywhere between its
walls (in a tight one, seated flush); `misalignment` up to
`misalignment_max_m`; `slippage` when it rests lower than the target
shows (dropped, slipped off); `no_change` when it did not move from the start image (or
`wrong_object` when something else did); `other` otherwise. Recovery reads
the same discrepancy: a small misalignment at the right height ->
non-prehensile poke (one fingertip, contact pixel on the object's side
opposite the correction); dropped, slipped or far off -> grasp recovery;
no change -> retry; wrong object or what it cannot see -> replan.

A block put into a closed container (the shape-sorter box) is judged by
the relation the post-execution image shows, read with depth: in it when
its top is seen through the opening, below the box's top and inside its
footprint, or when it is no longer in view at all (the box hides what is
in it); not in it when it rests on the lid, stands caught in the opening
or lies elsewhere. The target image does not take part: a video frame has
no depth, and the sliver of a block inside the box that it shows fits
centimetres off, on the table. Its recovery is always a new grasp.

A part inserted into a board (the assembly's pegs) is judged with depth
too: in when it stands upright over the board (its footprint short against
its height) and its top is at least `insert_min_depth_m` lower than it
would be standing on the board's top, the height it showed standing on the
table telling how much lower (for a part that never stood, the tallest of
its set). Half in, jammed in a hole's mouth, standing on the board or lying
on it fail; such a part hides its own hole, so the recovery re-plans, and
the re-plan takes it out to the table first (once; task_state), after that
a new grasp is the recovery. The target image cannot tell
these apart: a peg lying over its hole or jammed in it overlaps the
imagined one as well as one that is in.

NovaFlow's objects (mugs, racks, cups, saucers, boxes, cans, the plant)
have no box model in the reasoner's catalogue: the ones an instruction or
action names are perceived whole (scene_graph `named`), and a step that
moves one is verified from the images, as a person compares two pictures:
the object's mask in the post-execution image against its mask in the
target image (centroid distance in metres at the object's measured depth,
and the overlap), `generic_success_tolerance_m` for success. Recovery for
them is a new grasp (no poke: a hung or poured object has no face to
push).
"""

import dataclasses as dc
import math
from typing import Sequence

import numpy as np

from novaplan_drake.backends.vlm import contracts
from novaplan_drake.backends.vlm.instructions import (
    InstructionParseError,
    SearchTask,
    SingleActionTask,
    parse_instruction,
)
from novaplan_drake.backends.vlm.protocol import (
    ACTION_PROPOSAL,
    CONTRACT_NAMES,
    FINISH_ACTION_TEXT,
    FINISH_TRACK_OBJECT,
    RECOVERY_POLICY,
    ROLLOUT_CRITERIA,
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
from novaplan_drake.backends.vlm.rollout_analysis import (
    RolloutJudgeConfig,
    expected_goal,
    judge_rollouts,
)
from novaplan_drake.backends.vlm.scene_graph import (
    CLOSED_CONTAINER_NOUNS,
    OBJECT_KIND,
    PALETTE,
    SUPPORT_TABLE,
    TABLE_Z,
    CameraModel,
    PerceptionConfig,
    PerceptionError,
    SceneGraph,
    compare_masks,
    footprint_contains,
    named_object_colours,
    perceive,
)
from novaplan_drake.backends.vlm.task_state import (
    DEFAULT_DRAWERS,
    SIDE_DIRECTIONS,
    Step,
    action_sentence,
    display_name,
    make_action,
    proud_of_floor,
    relation_shown,
    seated,
    taken_out,
    task_state,
)
from novaplan_drake.types import (
    HAND_FINGERS,
    Action,
    FailureMode,
    Observation,
    RecoveryChoice,
    RecoveryMode,
    Verdict,
)

BACKEND_NAME = "embedded"
_RELATION_WORDS = {"hang": "hangs on", "pick_place": "rests on"}


def _closed_container(action, scene):
    """The closed container (CLOSED_CONTAINER_NOUNS) the action puts its
    block into, as perceived with depth in `scene`; None otherwise."""
    if action.relation not in ("in", "inside") or not action.target or \
            not scene.has_depth:
        return None
    container = scene.get(action.target)
    if container is None or container.kind != OBJECT_KIND or \
            action.target.split("_")[0] not in CLOSED_CONTAINER_NOUNS or \
            not np.all(np.isfinite(container.position_W)) or \
            not np.all(np.isfinite(container.size)) or \
            not np.isfinite(container.yaw):
        return None
    return container


# Receptacles a part is inserted into (the assembly's board): a part in
# one is judged by how deep it went, from depth (`_verify_into_board`).
INSERT_RECEPTACLE_NOUNS = ("board",)


def _insert_receptacle(action, scene):
    """The board an "insert" puts its part into, perceived with depth in
    `scene`; None otherwise."""
    if action.verb != "insert" or not action.target or not scene.has_depth \
            or action.target.split("_")[0] not in INSERT_RECEPTACLE_NOUNS:
        return None
    board = scene.get(action.target)
    if board is None or board.kind != OBJECT_KIND or not board.from_depth \
            or not np.all(np.isfinite(board.position_W)) \
            or not np.all(np.isfinite(board.size)) \
            or not np.isfinite(board.yaw):
        return None
    return board


def _stands_on_table(obj) -> bool:
    """Upright on the table, measured with depth: taller than its
    footprint is long (a peg lying down is the other way round)."""
    return (obj is not None and obj.from_depth
            and obj.support == SUPPORT_TABLE
            and np.all(np.isfinite(obj.size))
            and obj.size[2] > float(np.max(obj.size[:2])))


def _only_a_grasp_recovers(action, scene, obj, tight=None) -> str | None:
    """Why only a new grasp can recover the step (no poke), or None: a part
    for a board or a closed container goes in only from above, so does a
    block for a bin it is not in (over the walls), a block caught on the
    rim of a tight container (`tight`: (colours, tolerance
    m), see task_state.seated) is not seated by a push, NovaFlow's objects
    have no box model to aim a poke at, and a push on a block with two or
    more under it tips the stack."""
    name = display_name(action.track_object)
    container = scene.get(action.target) if action.target else None
    if (action.relation in ("in", "inside") and container is not None
            and container.kind == "bin" and obj.support != action.target):
        # Sorting seed 2: the blue block beside its bin was poked 2 cm
        # along the table, twice, and never went in.
        return (f"the {name} goes into the {display_name(action.target)} "
                f"over its walls: a push along the "
                f"{display_name(obj.support)} cannot put it in, so it is "
                f"grasped again")
    if (obj.kind == "block" and obj.relation == "in"
            and obj.support == action.target and not seated(obj, tight)):
        # Sorting seed 0: a poke at the yellow block wedged tilted on the
        # slot's rim lifted it off the slot instead.
        return (f"the {name} is caught on the rim of the "
                f"{display_name(action.target)}, "
                f"{1000 * proud_of_floor(obj):.0f} mm proud of its floor: a "
                f"tight fit takes it only straight down, so it is lifted "
                f"out and grasped again")
    board = _insert_receptacle(action, scene)
    if board is not None:
        return (f"the {name} goes into the {display_name(board.name)} only "
                f"upright and straight down into its hole: one lying down, "
                f"standing beside the hole or caught in its mouth is lifted "
                f"out and grasped again")
    closed = _closed_container(action, scene)
    if closed is not None:
        return (f"the {name} goes into the {display_name(closed.name)} only "
                f"through its opening, from above: a poke on the table or "
                f"the lid cannot put it in, so it is grasped again")
    if obj.kind == OBJECT_KIND:
        return (f"the {name} is not where the target image shows it; it has "
                f"no box model to aim a poke at, so it is grasped again")
    below = _blocks_below(scene, obj)
    if below >= 2:
        # A push low on the top block of a column of k + 1 cubes (side b)
        # tips the column about its foot once (k + 1) b / 2 < mu h, h about
        # k b: for two or more below, before the top block slides at mu 0.7
        # (stacking seed 0: a poke tipped red, green and blue over).
        return (f"the {name} tops a stack of {below} blocks: a push tips "
                f"the column before the top block slides on it, so it is "
                f"lifted and placed again")
    return None


def _blocks_below(scene, obj) -> int:
    """How many blocks the object rests on, one on the other."""
    count, support, seen = 0, obj.support, {obj.name}
    while support in scene and support not in seen and \
            scene.get(support).kind == "block":
        seen.add(support)
        count += 1
        support = scene.get(support).support
    return count


def _container_local_xy(container, xy):
    c, s = math.cos(container.yaw), math.sin(container.yaw)
    d = np.asarray(xy, dtype=float) - container.xy
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
MODEL_NAME = "novaplan_drake-embedded-geometric-reasoner"


@dc.dataclass
class EmbeddedVlmConfig:
    """Settings of the embedded VLM (scenario-configurable)."""

    # Seeds the emulated errors.
    seed: int = 0
    # Chance that a reply is wrong but on-schema (0: never).
    error_rate: float = 0.0
    # Chance that a call fails with VlmCallError (0: never).
    call_failure_rate: float = 0.0
    # Verification: success within this of the target pose (m) ...
    success_tolerance_m: float = 0.01
    # ... misalignment up to this ...
    misalignment_max_m: float = 0.04
    # ... no change below this motion from the start image.
    no_change_m: float = 0.008
    # Other objects displaced by more than this are disturbed.
    disturbed_m: float = 0.015
    # Different support heights: more than this apart (m).
    height_tolerance_m: float = 0.02
    # Recovery: poke (non-prehensile) when the correction is at most this.
    poke_max_m: float = 0.03
    # The fingertip that pokes (one of types.HAND_FINGERS).
    contact_finger: str = "index"
    # The drawers of a search task, top first (no drawer models yet, so
    # these are names the video model and the history use).
    drawers: list[str] = dc.field(
        default_factory=lambda: list(DEFAULT_DRAWERS))
    # Rollout ranking: every criterion at or above this for success.
    rollout_success_min: float = 0.5
    # Verification of NovaFlow's objects (judged from the images): success
    # when the object's mask centroid is within this of the target image's
    # (m, at the object's depth) ...
    generic_success_tolerance_m: float = 0.03
    # ... and the two masks overlap at least this much (intersection over
    # union).
    generic_min_overlap: float = 0.35
    # The containers that are a tight fit (NovaPlan's yellow one, tasks.md
    # section 2): a block in one is verified only seated, its bottom within
    # this of the floor (m; depth noise is a few millimetres).
    tight_bin_colours: list[str] = dc.field(
        default_factory=lambda: ["yellow"])
    tight_seated_m: float = 0.006
    # A drawer is opened (closed) when its front moved at least this toward
    # (away from) the camera (m): NovaFlow's drawer task, and the search's,
    # call a drawer open at 8 cm of its 13 cm travel. (At 6 cm a video that
    # pulled it 7.6 cm, measured 7.0, passed: open_drawer seed 3.)
    slide_min_m: float = 0.08
    # A part is inserted into a board (the assembly) when its top is at
    # least this much lower than it would be standing on the board's top,
    # from the height it showed standing on the table (m; the holes are
    # 30 mm deep, the task wants the part within 5 mm of the floor; a part
    # half in measured 18 mm, one fully in 33 mm) ...
    insert_min_depth_m: float = 0.024
    # ... and it stands upright: its footprint at most this fraction of
    # that height (a peg lying on the board shows its length, ~1.0; one
    # upright 0.55-0.65, tilted 18 degrees in a hole's mouth 0.62).
    insert_max_footprint_fraction: float = 0.8

    def validate(self) -> None:
        checks = [
            (0.0 <= self.error_rate <= 1.0, f"error_rate must be in [0, 1], "
                                            f"got {self.error_rate}"),
            (0.0 <= self.call_failure_rate <= 1.0,
             f"call_failure_rate must be in [0, 1], got "
             f"{self.call_failure_rate}"),
            (self.contact_finger in HAND_FINGERS,
             f"contact_finger must be one of {HAND_FINGERS}, got "
             f"{self.contact_finger!r}"),
            (0 < self.success_tolerance_m < self.misalignment_max_m,
             "need 0 < success_tolerance_m < misalignment_max_m"),
            (self.poke_max_m > 0, "poke_max_m must be > 0"),
            (self.generic_success_tolerance_m > 0,
             f"generic_success_tolerance_m must be > 0, got "
             f"{self.generic_success_tolerance_m}"),
            (self.tight_seated_m > 0, f"tight_seated_m must be > 0, got "
                                      f"{self.tight_seated_m}"),
            (set(self.tight_bin_colours) <= set(PALETTE),
             f"tight_bin_colours must be palette colours {list(PALETTE)}, "
             f"got {self.tight_bin_colours}"),
            (self.slide_min_m > 0, f"slide_min_m must be > 0, got "
                                   f"{self.slide_min_m}"),
            (self.insert_min_depth_m > 0, f"insert_min_depth_m must be "
                                          f"> 0, got "
                                          f"{self.insert_min_depth_m}"),
            (0.0 < self.insert_max_footprint_fraction,
             f"insert_max_footprint_fraction must be > 0, got "
             f"{self.insert_max_footprint_fraction}"),
            (0.0 <= self.generic_min_overlap <= 1.0,
             f"generic_min_overlap must be in [0, 1], got "
             f"{self.generic_min_overlap}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"EmbeddedVlmConfig.{message}")


_CHINESE_COLOURS = {"red": "红色", "orange": "橙色", "yellow": "黄色",
                    "green": "绿色", "blue": "蓝色", "purple": "紫色"}
_CHINESE_NOUNS = {"block": "方块", "bin": "收纳盒", "drawer": "抽屉",
                  "table": "桌子", "peg": "插销", "board": "底板",
                  "object": "物体", "mug": "马克杯", "rack": "杯架",
                  "cup": "杯子", "saucer": "碟子", "box": "盒子",
                  "can": "洒水壶", "plant": "盆栽"}


def _chinese_name(name: str) -> str:
    parts = name.split("_")
    noun = _CHINESE_NOUNS.get(parts[0], parts[0])
    colours = "".join(_CHINESE_COLOURS.get(p, "") for p in parts[1:])
    if parts[0] == "drawer" and len(parts) > 1:
        return {"top": "上层", "bottom": "下层"}.get(parts[1], "") + noun
    return colours + noun


class EmbeddedVlm:
    """The VisionLanguageModel protocol as a geometric reasoner (see the
    module docstring)."""

    def __init__(self, config: EmbeddedVlmConfig | None = None, *,
                 perception: PerceptionConfig | None = None,
                 judge: RolloutJudgeConfig | None = None):
        self._config = dc.replace(config or EmbeddedVlmConfig())
        self._config.validate()
        self._perception = perception or PerceptionConfig()
        self._judge = judge or RolloutJudgeConfig(
            success_min=self._config.rollout_success_min)
        self._camera: CameraModel | None = None
        # NovaFlow's objects named by the goal and the actions seen (name ->
        # colours), perceived whole in every image.
        self._named: dict = {}
        # Where each drawer's front was in the first start image of an
        # "open" it was shown (name -> position_W): an opening is judged
        # from there, so a retry that pulls the rest of the way counts
        # (the conversation's earlier images, as a real model has them).
        self._slide_origins: dict = {}
        # The height above the table each part showed standing upright on
        # it (name -> m, from depth): how deep an insertion went is judged
        # against it (the images seen so far, as a real model has them).
        self._standing_heights: dict = {}
        self._calls = dict.fromkeys(CONTRACT_NAMES, 0)
        self._last_replies = {}

    def __repr__(self) -> str:
        return (f"EmbeddedVlm(seed={self._config.seed}, "
                f"error_rate={self._config.error_rate})")

    @property
    def _tight(self) -> tuple:
        """The tight containers for task_state: (colours, tolerance)."""
        return (tuple(self._config.tight_bin_colours),
                self._config.tight_seated_m)

    @property
    def config(self) -> EmbeddedVlmConfig:
        return dc.replace(self._config)

    @property
    def model_name(self) -> str:
        return MODEL_NAME

    def last_reply(self, contract_name: str) -> dict | None:
        """The validated JSON object of this model's last reply for a
        contract (None before the first)."""
        return self._last_replies.get(contract_name)

    def close(self) -> None:
        pass

    # ----------------------------------------------------------------------
    # Perception.

    def perceive(self, image: ImageLike, *,
                 camera: CameraModel | None = None,
                 prior: SceneGraph | None = None) -> SceneGraph:
        """The scene graph of an Observation, or of an RGB array through
        `camera` (default: the camera of the last Observation seen)."""
        if isinstance(image, Observation):
            self._camera = CameraModel.from_observation(image)
            return perceive(image.rgb, self._camera, image.depth,
                            prior=prior, config=self._perception,
                            named=self._named)
        rgb = as_rgb(image)
        return perceive(rgb, camera or self._camera, None, prior=prior,
                        config=self._perception, named=self._named)

    def _note_names(self, *names) -> None:
        """Adds NovaFlow's objects among `names` to those perceived."""
        self._named.update(named_object_colours(n for n in names if n))

    def _scene(self, contract, image, *, camera=None, prior=None,
               name="image") -> SceneGraph:
        try:
            scene = self.perceive(image, camera=camera, prior=prior)
        except (PerceptionError, ValueError) as error:
            raise VlmCallError(contract, f"cannot read the {name}: {error}",
                               attempts=1) from None
        if scene.camera is None:
            raise VlmCallError(
                contract, f"the {name} is a bare RGB array and no camera is "
                          f"known: show an Observation first (its camera "
                          f"is used for video frames)", attempts=1)
        return scene

    @staticmethod
    def _camera_of(*images) -> CameraModel | None:
        for image in images:
            if isinstance(image, Observation):
                return CameraModel.from_observation(image)
        return None

    def _task(self, contract, goal: str):
        try:
            task = parse_instruction(goal)
        except InstructionParseError as error:
            raise VlmCallError(contract, str(error), attempts=1) from None
        # An assembly's receptacle (the board) is seen as well as its parts.
        self._note_names(*task.objects, getattr(task, "receptacle", None))
        if isinstance(task, (SingleActionTask, SearchTask)):
            # The drawers are objects to see when the task opens them, but
            # for one whose front has the colour of a block the task
            # names (that block would be taken for its front).
            colours = {n.partition("_")[2] for n in task.objects}
            self._named.update({
                n: c for n, c in named_object_colours(
                    self._config.drawers, drawers=True).items()
                if not colours & set(c) and (
                    isinstance(task, SearchTask) or n in task.objects)})
        return task

    # ----------------------------------------------------------------------
    # Replies.

    def _rng(self, contract: str) -> np.random.Generator:
        index = CONTRACT_NAMES.index(contract)
        self._calls[contract] += 1
        return np.random.default_rng([self._config.seed, index,
                                      self._calls[contract]])

    def _begin(self, contract: str):
        """The call's generator, and whether it errs; fails the call when
        the emulated server fails."""
        rng = self._rng(contract)
        if rng.random() < self._config.call_failure_rate:
            raise VlmCallError(contract, "emulated failure of the embedded "
                                         "model (call_failure_rate)",
                               attempts=1)
        return rng, bool(rng.random() < self._config.error_rate)

    def _reply(self, contract: str, reply: dict, **params):
        try:
            value = contracts.validate_reply(contract, reply, **params)
        except VlmReplyError as error:
            raise VlmCallError(contract, "the embedded reasoner wrote an "
                                         "off-schema reply", attempts=1,
                               last_error=error) from None
        self._last_replies[contract] = reply
        return value

    # ----------------------------------------------------------------------
    # task_structure

    def task_structure(self, goal: str, observation: ImageLike,
                       history: Sequence[Action] = (), *,
                       horizon_bounds: tuple[int, int] = (1, 8)
                       ) -> TaskStructure:
        rng, errs = self._begin(TASK_STRUCTURE)
        task = self._task(TASK_STRUCTURE, goal)
        scene = self._scene(TASK_STRUCTURE, observation, name="observation")
        state = task_state(task, scene, history, self._config.drawers,
                           self._tight)
        horizon = 0 if state.complete else max(1, state.remaining_steps)
        allowed = state.plan_in_advance
        if errs:
            allowed = not allowed
            horizon = 0 if horizon else 1
        reasoning = (f"Task kind: {task.kind}. Scene: {scene.describe()}. "
                     f"{state.dependency_analysis}")
        reply = {
            "visual_analysis": {
                "relevant_objects_detected": list(state.relevant_objects),
                "completed_subtasks": list(state.completed),
                "pending_subtasks": list(state.pending)},
            "subtasks": [{"index": i, "description": d, "target_object": t}
                         for i, (d, t) in enumerate(state.subtasks)],
            "ordering_dependencies": list(state.ordering_dependencies),
            "is_coupled": bool(state.ordering_dependencies),
            "plan_in_advance_allowed": allowed,
            "horizon": horizon,
            "coupling_reason": state.coupling_reason,
            "reasoning": reasoning,
        }
        return self._reply(TASK_STRUCTURE, reply,
                           horizon_min=horizon_bounds[0],
                           horizon_max=horizon_bounds[1])

    # ----------------------------------------------------------------------
    # action_proposal

    def action_proposal(self, goal: str, observation: ImageLike, *,
                        num_proposals: int,
                        history: Sequence[Action] = (),
                        planned_actions: Sequence[Action] = (),
                        horizon: int = 1,
                        constraint_context: str = "") -> ActionProposals:
        rng, errs = self._begin(ACTION_PROPOSAL)
        if not (isinstance(num_proposals, int) and num_proposals >= 1):
            raise ValueError(f"action_proposal: num_proposals must be an "
                             f"int >= 1, got {num_proposals!r}")
        task = self._task(ACTION_PROPOSAL, goal)
        scene = self._scene(ACTION_PROPOSAL, observation,
                            name="observation")
        # Inside a beam the image is imagined after planned_actions; those
        # count as done for exploration (drawers opened).
        state = task_state(task, scene, tuple(history) + tuple(
            planned_actions), self._config.drawers, self._tight)
        if state.complete:
            entries = [{"action": FINISH_ACTION_TEXT,
                        "track_object": FINISH_TRACK_OBJECT,
                        "verb": "finish", "object": "", "target": "",
                        "relation": "",
                        "reasoning": "every subtask is done: "
                                     + "; ".join(state.completed)}
                       ] * num_proposals
            valid = []
        else:
            if not state.steps:
                missing = ", ".join(state.missing) or "nothing"
                raise VlmCallError(
                    ACTION_PROPOSAL, f"no valid next step in this scene "
                                     f"(not in view: {missing}; "
                                     f"{state.dependency_analysis})",
                    attempts=1)
            steps = list(state.steps)
            if errs:
                steps = [self._wrong_step(scene, state, rng)] + steps
            actions = _distinct_actions(steps, num_proposals)
            entries = [{"action": a.text, "track_object": a.track_object,
                        "verb": a.verb, "object": a.object,
                        "target": a.target, "relation": a.relation,
                        "reasoning": reason}
                       for a, reason in actions]
            valid = list(dict.fromkeys(list(state.valid_objects)
                                       + [a.track_object
                                          for a, _ in actions]))
        reply = {"phase": state.phase,
                 "dependency_analysis": state.dependency_analysis,
                 "valid_objects": valid, "proposals": entries}
        return self._reply(ACTION_PROPOSAL, reply,
                           num_proposals=num_proposals)

    def _wrong_step(self, scene: SceneGraph, state, rng) -> Step:
        """A plausible-looking but wrong step (emulated error)."""
        blocks = scene.names("block")
        right = {s.action.track_object for s in state.steps}
        wrong = [b for b in blocks if b not in right] or blocks
        obj = wrong[int(rng.integers(len(wrong)))]
        targets = [n for n in scene.names() if n != obj]
        if not targets:
            return state.steps[0]
        target = targets[int(rng.integers(len(targets)))]
        relation = "in" if scene.get(target).kind == "bin" else "on"
        return Step(make_action("pick_place", obj, target, relation),
                    f"the {display_name(obj)} looks ready to move")

    # ----------------------------------------------------------------------
    # video_prompt_extension

    def video_prompt_extension(self, action: Action,
                               observation: ImageLike, *,
                               video_backend: str = "") -> str:
        self._begin(VIDEO_PROMPT_EXTENSION)
        language = contracts.prompt_language(video_backend)
        self._note_names(action.track_object, action.target)
        scene = self._scene(VIDEO_PROMPT_EXTENSION, observation,
                            name="observation")
        self._note_slide_origin(action, scene)
        if language == "Chinese":
            prompt = _chinese_prompt(scene, action)
        else:
            prompt = _english_prompt(scene, action)
        return self._reply(VIDEO_PROMPT_EXTENSION, {"prompt": prompt},
                           language=language)

    def _note_slide_origin(self, action: Action, scene: SceneGraph):
        """Keeps where a drawer's front is before the first attempt to open
        it (from the observation the attempt's video starts from), which
        `_verify_slide` judges the opening from: a first attempt whose
        motion failed part way is never verified, and the retry's own start
        would then be the origin (search seed 3 on 2026-12-18: 7.8 cm on
        the failed pull, 3.7 cm more on the retry, both short of 8 cm)."""
        if action.verb != "open" or not action.track_object:
            return
        front = scene.get(action.track_object)
        if front is not None:
            self._slide_origins.setdefault(action.track_object, front)

    # ----------------------------------------------------------------------
    # rollout_ranking

    def rollout_ranking(self, goal: str, action: Action,
                        observation: ImageLike,
                        candidates: Sequence[RolloutCandidate]
                        ) -> tuple[RolloutScore, ...]:
        rng, errs = self._begin(ROLLOUT_RANKING)
        ids = [c.candidate_id for c in candidates]
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"rollout_ranking: need at least one candidate "
                             f"and distinct candidate ids, got {ids}")
        self._note_names(action.track_object, action.target)
        scene = self._scene(ROLLOUT_RANKING, observation,
                            name="observation")
        entries = []
        verdicts = judge_rollouts([c.video.frames for c in candidates],
                                  scene, action, self._judge)
        for candidate, verdict in zip(candidates, verdicts):
            entries.append({"candidate_id": candidate.candidate_id,
                            "success": verdict.success,
                            "score": verdict.score,
                            "criteria": {c: verdict.criteria[c]
                                         for c in ROLLOUT_CRITERIA},
                            "reason": verdict.reason})
        if errs and len(entries) > 1:
            order = rng.permutation(len(entries))
            judged = [dict(entries[i]) for i in order]
            entries = [dict(j, candidate_id=e["candidate_id"])
                       for e, j in zip(entries, judged)]
        return self._reply(ROLLOUT_RANKING, {"rankings": entries},
                           candidate_ids=ids)

    # ----------------------------------------------------------------------
    # rollout_score (legacy)

    def rollout_score(self, goal: str, actions: Sequence[Action],
                      observation: ImageLike,
                      final_image: ImageLike) -> RolloutProgress:
        rng, errs = self._begin(ROLLOUT_SCORE)
        task = self._task(ROLLOUT_SCORE, goal)
        now = self._scene(ROLLOUT_SCORE, observation, name="observation")
        final = self._scene(ROLLOUT_SCORE, final_image,
                            camera=now.camera, prior=now,
                            name="final image")
        drawers = self._config.drawers
        state_now = task_state(task, now, (), drawers, self._tight)
        state_final = task_state(task, final, tuple(actions), drawers,
                                 self._tight)
        steps = 0 if state_final.complete else max(
            1, state_final.remaining_steps)
        gained = state_now.remaining_steps - steps
        confidence = float(np.clip(0.5 + 0.5 * gained / max(1, len(actions)),
                                   0.0, 1.0))
        if errs:
            confidence = 1.0 - confidence
        return self._reply(ROLLOUT_SCORE, {"confidence": round(confidence, 4),
                                           "steps_to_goal": int(steps)})

    # ----------------------------------------------------------------------
    # transition_verification

    def transition_verification(self, action: Action, start: ImageLike,
                                current: ImageLike,
                                target: ImageLike) -> Verdict:
        rng, errs = self._begin(TRANSITION_VERIFICATION)
        contract = TRANSITION_VERIFICATION
        self._note_names(action.track_object, action.target)
        camera = self._camera_of(current, start, target)
        s0 = self._scene(contract, start, camera=camera, name="start image")
        s1 = self._scene(contract, current, camera=camera,
                         name="post-execution image")
        # A target the catalogue cannot see (the cabinet's top): the
        # target image is read against the scene as it is now, so that an
        # object standing where the video put it is known at the height it
        # now has (with depth) instead of on a support hypothesis it lacks.
        unseen_target = bool(action.target) and action.target not in s1 \
            and action.target != "table"
        s2 = self._scene(contract, target, camera=camera,
                         prior=s1 if unseen_target else s0,
                         name="target image")
        success, mode, reason = self._verify(action, s0, s1, s2)
        if errs:
            success = not success
            mode = FailureMode.NONE if success else FailureMode.MISALIGNMENT
            reason = "(emulated error) " + reason
        return self._reply(contract, {"success": success, "reason": reason,
                                      "failure_mode": mode.value})

    def _verify(self, action, s0, s1, s2):
        """(success, FailureMode, reason) from three scene graphs."""
        c = self._config
        track = action.track_object
        name = display_name(track)
        before, after, aim = s0.get(track), s1.get(track), s2.get(track)
        board = _insert_receptacle(action, s1)
        if board is not None:
            return self._verify_into_board(action, s0, s1, s2, board)
        beside = self._verify_beside(action, s1)
        if beside is not None:
            return beside
        if any(o is not None and o.kind == OBJECT_KIND
               for o in (before, after, aim)):
            return self._verify_by_image(action, s0, s1, s2)
        closed = _closed_container(action, s1)
        if closed is not None:
            return self._verify_into_closed(action, s0, s1, closed)
        if after is None:
            return (False, FailureMode.SLIPPAGE,
                    f"the {name} is not in view after the step (dropped or "
                    f"hidden)")
        if aim is None:
            goal = expected_goal(action, s1)
            if goal is None:
                return (False, FailureMode.OTHER,
                        f"the target image does not show the {name} and "
                        f"the sub-goal fixes no place to compare with")
            aim_xy, aim_bottom = goal
            aim_note = "the sub-goal pose (not visible in the target image)"
        else:
            aim_xy, aim_bottom = aim.xy, aim.bottom_z
            aim_note = "the target image"
        centred = _centred_on_block(action, s1, before=s0)
        if centred is not None:
            # A block put on a block is judged against the sub-goal, centred
            # on it: an imagined target that is itself off (a video's
            # placement error) must not make an offset stack a success.
            aim_xy, aim_bottom = centred
            aim_note = (f"the sub-goal (centred on the "
                        f"{display_name(action.target)})")
        disturbed = []
        for other in s1.names():
            if other == track or other not in s0:
                continue
            a, b = s0.get(other), s1.get(other)
            if min(a.visible_fraction, b.visible_fraction) < 0.3:
                continue
            shift = float(np.linalg.norm(b.position_W - a.position_W))
            if shift > c.disturbed_m:
                disturbed.append((other, shift))
        moved = None
        if before is not None:
            moved = float(np.linalg.norm(after.position_W
                                         - before.position_W))
            # "Did not move" only where it is not at the goal now: a small
            # correction (a poke of a centimetre) moves it less than
            # no_change_m and is still a success.
            if moved < c.no_change_m and float(np.linalg.norm(
                    before.xy - aim_xy)) > c.success_tolerance_m and float(
                    np.linalg.norm(after.xy - aim_xy)) > \
                    c.success_tolerance_m:
                if disturbed:
                    others = ", ".join(f"the {display_name(o)} by "
                                       f"{100 * d:.1f} cm"
                                       for o, d in disturbed)
                    return (False, FailureMode.WRONG_OBJECT,
                            f"the {name} did not move ({1000 * moved:.0f} "
                            f"mm) but {others} did")
                return (False, FailureMode.NO_CHANGE,
                        f"the {name} did not move ({1000 * moved:.0f} mm "
                        f"from the start image)")
        error = float(np.linalg.norm(after.xy - aim_xy))
        level = after.bottom_z - aim_bottom
        where = (f"{1000 * error:.0f} mm from where {aim_note} shows it, "
                 f"resting {after.relation or 'unsupported'} "
                 f"{display_name(after.support)}")
        if abs(level) > c.height_tolerance_m:
            if level < 0:
                return (False, FailureMode.SLIPPAGE,
                        f"the {name} rests {100 * -level:.1f} cm lower than "
                        f"in the target (it slipped or fell): {where}")
            return (False, FailureMode.OTHER,
                    f"the {name} rests {100 * level:.1f} cm higher than in "
                    f"the target: {where}")
        # Into a bin: anywhere on its floor is in it (the sorting goal); the
        # centre the sub-goal pose names is only where the video aimed.
        container = s1.get(action.target) if action.target else None
        if (action.relation in ("in", "inside") and container is not None
                and container.kind == "bin"
                and after.support == action.target
                and after.relation == "in"):
            if not seated(after, self._tight):
                # The tight container takes the block only flush with its
                # floor; one caught on the rim leans in, higher.
                return (False, FailureMode.MISALIGNMENT,
                        f"the {name} is over the "
                        f"{display_name(action.target)} but not seated: "
                        f"its bottom is {1000 * proud_of_floor(after):.0f} "
                        f"mm above the "
                        f"floor (a tight fit wants at most "
                        f"{1000 * c.tight_seated_m:.0f} mm): {where}")
            # The bin itself may slide as the block lands in it (sorting
            # seeds 5 and 7: "the blue bin moved 2.5 cm", the block in it);
            # the block is still in it, and the goal is that.
            others = [(o, d) for o, d in disturbed if o != action.target]
            if others:
                return (False, FailureMode.OTHER,
                        f"the {name} is in the {display_name(action.target)}"
                        f" ({where}) but {_moved_text(others)}")
            return (True, FailureMode.NONE,
                    f"the {name} is in the {display_name(action.target)}: "
                    f"{where}")
        turned = None
        # The yaw is judged against the target image, except for a block on
        # a block: "on the red block" fixes no yaw, and the imagined one is
        # incidental (a corrective poke turns a block as it slides it).
        if centred is None and aim is not None and np.isfinite(
                after.yaw) and np.isfinite(aim.yaw):
            period = math.pi / 2
            turned = abs(math.remainder(after.yaw - aim.yaw, period))
        if error <= c.success_tolerance_m:
            if turned is not None and turned > math.radians(20):
                return (False, FailureMode.MISALIGNMENT,
                        f"the {name} is in place but turned "
                        f"{math.degrees(turned):.0f} degrees: {where}")
            if disturbed:
                return (False, FailureMode.OTHER,
                        f"the {name} is in place ({where}) but "
                        f"{_moved_text(disturbed)}")
            return True, FailureMode.NONE, f"the {name} is {where}"
        if error <= c.misalignment_max_m:
            return (False, FailureMode.MISALIGNMENT,
                    f"the {name} is near the goal but offset: {where}")
        return (False, FailureMode.OTHER,
                f"the {name} was put elsewhere: {where}")

    def _verify_beside(self, action, s1):
        """(success, FailureMode, reason) for an object put on the table
        beside a reference (a side relation: a part taken out of the board,
        a block cleared off a tower), from depth: it rests on the table,
        off the reference's footprint, on the named side. Where exactly
        does not matter (the step only clears the way); the target image
        would fail a peg set down 2 cm from where the video put it
        (assembly_jammed seed 5). None without depth for both."""
        if action.verb != "pick_place" or \
                action.relation not in SIDE_DIRECTIONS or not action.target:
            return None
        name = display_name(action.track_object)
        where = display_name(action.target)
        after, reference = s1.get(action.track_object), s1.get(action.target)
        if after is None or reference is None or not (
                after.from_depth and reference.from_depth) or not (
                np.all(np.isfinite(after.position_W))
                and np.all(np.isfinite(reference.position_W))
                and np.all(np.isfinite(reference.size))):
            return None
        side = float(np.dot(SIDE_DIRECTIONS[action.relation],
                            after.xy - reference.xy))
        words = action.relation.replace("_", " ")
        facts = (f"{1000 * side:.0f} mm {words} the {where}'s centre, "
                 f"resting {after.relation or 'unsupported'} "
                 f"{display_name(after.support)}")
        if after.support != SUPPORT_TABLE:
            return (False, FailureMode.OTHER,
                    f"the {name} is not on the table: {facts}")
        if footprint_contains(reference, after.xy) or side <= 0.0:
            return (False, FailureMode.OTHER,
                    f"the {name} is not {words} the {where}: {facts}")
        return (True, FailureMode.NONE,
                f"the {name} is on the table {words} the {where}: {facts}")

    def _verify_into_closed(self, action, s0, s1, container):
        """(success, FailureMode, reason) for a block put into a closed
        container (the shape-sorter box): the relation the post-execution
        image shows decides, as for a bin. The target image cannot: a
        video frame has no depth, and a block inside the box shows at most
        a sliver through the lid's opening, which a silhouette fit places
        centimetres off and on the table, wherever the block really is (a
        block behind the box, or caught in the opening, matched it)."""
        c = self._config
        track = action.track_object
        name = display_name(track)
        box = display_name(container.name)
        before, after = s0.get(track), s1.get(track)
        if after is None:
            if before is None:
                return (False, FailureMode.OTHER,
                        f"the {name} is in neither the start nor the "
                        f"post-execution image")
            # Seen before, hidden now, and the box hides what is in it:
            # the reading the task's completion makes too (task_state).
            return (True, FailureMode.NONE,
                    f"the {name} is no longer in view: it went into the "
                    f"{box}, which hides what is inside it")
        if after.support == container.name and after.relation == "in":
            return (True, FailureMode.NONE,
                    f"the {name} is in the {box}: its top is seen "
                    f"{100 * (container.top_z - after.top_z):.1f} cm below "
                    f"the {box}'s top, through the opening")
        local = _container_local_xy(container, after.xy)
        over = bool(np.all(np.abs(local) <= container.size[:2] / 2))
        on_top = abs(after.bottom_z - container.top_z) <= \
            c.height_tolerance_m
        resting = (f"resting {after.relation} {display_name(after.support)}"
                   if after.relation else "with no support seen")
        if over and on_top:
            return (False, FailureMode.OTHER,
                    f"the {name} rests on the {box}'s top, not in it "
                    f"({1000 * float(np.linalg.norm(local)):.0f} mm from "
                    f"its centre)")
        if over:
            return (False, FailureMode.OTHER,
                    f"the {name} is over the {box} but not in it: its top "
                    f"is {100 * (after.top_z - container.top_z):+.1f} cm "
                    f"from the {box}'s top (caught in the opening or "
                    f"held), {resting}")
        return (False, FailureMode.OTHER,
                f"the {name} is not in the {box}: "
                f"{1000 * float(np.linalg.norm(after.xy - container.xy)):.0f}"
                f" mm from its centre, {resting}")

    def _standing_height(self, name, *scenes):
        """The height `name` showed standing on the table, noting every part
        of its noun that stands in `scenes`; else the tallest noted of its
        noun (parts of one set share a length: the jammed peg of the
        recovery variant never stood); None when none was seen."""
        noun = name.split("_")[0]
        for scene in scenes:
            for other in scene.names():
                obj = scene.get(other)
                if other.split("_")[0] == noun and _stands_on_table(obj):
                    self._standing_heights[other] = max(
                        self._standing_heights.get(other, 0.0),
                        float(obj.top_z - TABLE_Z))
        if name in self._standing_heights:
            return self._standing_heights[name]
        same = [h for n, h in self._standing_heights.items()
                if n.split("_")[0] == noun]
        return max(same) if same else None

    def _verify_into_board(self, action, s0, s1, s2, board):
        """(success, FailureMode, reason) for a part inserted into a board,
        from depth: in when it stands upright over the board with its top
        at least `insert_min_depth_m` lower than it would be standing on
        the board's top (the height it showed standing on the table tells
        how much lower). The target image cannot tell: a video frame has
        no depth, and a peg half in, jammed in the hole's mouth or lying
        across its hole overlaps the imagined one about as well as one that
        is in (all three passed the silhouette comparison)."""
        c = self._config
        track = action.track_object
        name = display_name(track)
        where = display_name(board.name)
        before, after = s0.get(track), s1.get(track)
        if after is None:
            return (False, FailureMode.SLIPPAGE,
                    f"the {name} is not in view after the step (dropped or "
                    f"hidden)")
        if not after.from_depth:
            return self._verify_by_image(action, s0, s1, s2)
        standing = self._standing_height(track, s0, s1)
        over = footprint_contains(board, after.xy)
        length = float(np.max(after.size[:2]))
        moved = None
        if before is not None and before.from_depth:
            moved = float(np.linalg.norm(after.position_W
                                         - before.position_W))
        if standing is None:
            return (False, FailureMode.OTHER,
                    f"the {name} was never seen standing on the table, so "
                    f"how deep it went into the {where} cannot be told")
        sunk = standing - float(after.top_z - board.top_z)
        upright = length <= c.insert_max_footprint_fraction * standing
        facts = (f"its top is {1000 * (after.top_z - board.top_z):.0f} mm "
                 f"above the {where}'s top, {1000 * sunk:.0f} mm lower than "
                 f"standing on it; its footprint is {1000 * length:.0f} mm "
                 f"long against {1000 * standing:.0f} mm of height")
        if over and upright and sunk >= c.insert_min_depth_m:
            return (True, FailureMode.NONE,
                    f"the {name} is in the {where}: {facts}")
        if moved is not None and moved < c.no_change_m:
            return (False, FailureMode.NO_CHANGE,
                    f"the {name} did not move ({1000 * moved:.0f} mm from "
                    f"the start image): {facts}")
        if not upright:
            return (False, FailureMode.SLIPPAGE,
                    f"the {name} lies on its side "
                    f"{'on the ' + where if over else 'off the ' + where}: "
                    f"{facts}")
        if not over:
            return (False, FailureMode.OTHER,
                    f"the {name} is not on the {where}: "
                    f"{1000 * float(np.linalg.norm(after.xy - board.xy)):.0f}"
                    f" mm from its centre, resting "
                    f"{after.relation or 'on nothing seen'} "
                    f"{display_name(after.support)}")
        if sunk > 0.25 * c.insert_min_depth_m:
            return (False, FailureMode.MISALIGNMENT,
                    f"the {name} is only part way into the {where} (caught "
                    f"in a hole's mouth): {facts}")
        return (False, FailureMode.MISALIGNMENT,
                f"the {name} stands on the {where}'s top, not in a hole: "
                f"{facts}")

    def _verify_by_image(self, action, s0, s1, s2):
        """(success, FailureMode, reason) for one of NovaFlow's objects:
        its mask after the step against its mask in the target image (see
        the module docstring)."""
        c = self._config
        track = action.track_object
        name = display_name(track)
        before, after, aim = s0.get(track), s1.get(track), s2.get(track)
        if after is None:
            return (False, FailureMode.SLIPPAGE,
                    f"the {name} is not in view after the step (dropped or "
                    f"hidden)")
        if aim is None:
            return (False, FailureMode.OTHER,
                    f"the target image does not show the {name}")
        if action.verb in ("open", "close") and before is not None and \
                after.from_depth and before.from_depth:
            # Before the no-change test: a drawer a failed motion already
            # opened (the pull done, the retreat stuck) does not move in the
            # retry and is open all the same, from where it first was
            # (open_drawer seed 9 on 2026-12-21 read "did not move" twice
            # with the drawer out 10.6 cm). _verify_slide has its own.
            return self._verify_slide(action, before, after, s1.camera)
        if before is not None and after.from_depth and before.from_depth:
            moved = float(np.linalg.norm(after.position_W
                                         - before.position_W))
            if moved < c.no_change_m:
                return (False, FailureMode.NO_CHANGE,
                        f"the {name} did not move ({1000 * moved:.0f} mm "
                        f"from the start image)")
        error_m, overlap, rise_px = compare_masks(s1, s2, track)
        resting = (f"resting {after.relation} "
                   f"{display_name(after.support)}" if after.relation
                   else "resting on nothing in view (hung or held)")
        where = (f"its image is {1000 * error_m:.0f} mm from where the "
                 f"target image shows it, overlapping it {overlap:.2f} "
                 f"(intersection over union), {resting}")
        shown = relation_shown(action, after, s1)
        if shown is not None:
            # The sub-goal is a relation the image shows (hanging on the
            # rack, resting on the saucer): that is the verdict. A hung mug
            # swings about the arm as the video's need not, so the pixels
            # would differ where the sub-goal does not.
            if shown:
                words = _RELATION_WORDS.get(action.verb, "is on")
                return (True, FailureMode.NONE,
                        f"the {name} {words} the "
                        f"{display_name(action.target)}: {where}")
        elif error_m <= c.generic_success_tolerance_m and \
                overlap >= c.generic_min_overlap:
            return True, FailureMode.NONE, f"the {name} is in place: {where}"
        # Lower in the image than imagined, and on the table: it fell or
        # was never lifted where the target shows it off the table.
        if after.support == "table" and rise_px < 0 and aim.support != \
                "table" and error_m > c.generic_success_tolerance_m:
            return (False, FailureMode.SLIPPAGE,
                    f"the {name} rests on the table below where the "
                    f"target image shows it: {where}")
        if error_m <= c.misalignment_max_m:
            return (False, FailureMode.MISALIGNMENT,
                    f"the {name} is near its goal but off: {where}")
        return (False, FailureMode.OTHER,
                f"the {name} is elsewhere than the target image shows: "
                f"{where}")

    def _verify_slide(self, action, before, after, camera):
        """A drawer opened (closed) when its front came toward (went away
        from) the camera by at least `slide_min_m`, measured with depth in
        the start and post-execution images; an opening from the start
        image of the first attempt to open that drawer (a retry finishes
        the pull). The video's last frame is not compared: the hand that
        pulled still covers the front there."""
        name = display_name(action.track_object)
        step_travel = float(np.linalg.norm(after.position_W
                                           - before.position_W))
        if action.verb == "open":
            # From where it was before the first attempt to open it.
            before = self._slide_origins.setdefault(action.track_object,
                                                    before)
        travel = float(np.linalg.norm(after.position_W - before.position_W))
        nearer = (np.linalg.norm(before.position_W - camera.position_W)
                  - np.linalg.norm(after.position_W - camera.position_W))
        wanted = 1.0 if action.verb == "open" else -1.0
        moved = f"its front moved {100 * travel:.1f} cm"
        if abs(travel - step_travel) > 0.005:
            moved += f" ({100 * step_travel:.1f} cm in this step)"
        state = "open" if action.verb == "open" else "closed"
        if travel >= self._config.slide_min_m and wanted * nearer > 0:
            return (True, FailureMode.NONE,
                    f"the {name} is {state}: {moved} "
                    f"{'toward' if nearer > 0 else 'away from'} the camera")
        if step_travel < self._config.no_change_m:
            return (False, FailureMode.NO_CHANGE,
                    f"the {name} did not move ({moved})")
        return (False, FailureMode.MISALIGNMENT,
                f"the {name} moved too little or the wrong way to be "
                f"{state}: {moved}")

    # ----------------------------------------------------------------------
    # recovery_policy

    def recovery_policy(self, goal: str, action: Action,
                        current: ImageLike, target: ImageLike,
                        verdict: Verdict, *,
                        previous_recovery_actions: Sequence[str] = (),
                        history: Sequence[Action] = ()) -> RecoveryChoice:
        rng, errs = self._begin(RECOVERY_POLICY)
        contract = RECOVERY_POLICY
        self._note_names(action.track_object, action.target)
        current_rgb = as_rgb(current, "current")
        height, width = current_rgb.shape[:2]
        camera = self._camera_of(current, target)
        now = self._scene(contract, current, camera=camera,
                          name="current image")
        aim = self._scene(contract, target, camera=camera or now.camera,
                          prior=now, name="target image")
        previous = [" ".join(p.lower().split())
                    for p in previous_recovery_actions]
        plan = self._recovery_plan(action, verdict, now, aim, previous,
                                   history)
        mode = plan["mode"]
        if errs:
            choices = [m for m in (RecoveryMode.RETRY, RecoveryMode.GRASP,
                                   RecoveryMode.REPLAN) if m != mode]
            mode = choices[int(rng.integers(len(choices)))]
            plan = dict(plan, mode=mode,
                        why="(emulated error) " + plan["why"])
            if mode == RecoveryMode.GRASP:
                plan["action"] = self._fresh_grasp_text(action, previous)
            elif mode == RecoveryMode.RETRY:
                plan["action"] = action.text
            else:
                plan["action"] = "Re-plan from the current scene."
        annotation = {"enabled": False, "object_name": None,
                      "contact_point_definition": None,
                      "contact_point_2d": None}
        prompt = {"enabled": False, "title": None, "text": None,
                  "contact_finger": None}
        if mode == RecoveryMode.NON_PREHENSILE:
            u, v = plan["pixel"]
            u = int(np.clip(round(u), 0, width - 1))
            v = int(np.clip(round(v), 0, height - 1))
            annotation = {"enabled": True,
                          "object_name": display_name(action.track_object),
                          "contact_point_definition":
                              f"{plan['contact']} (PIXEL: [{u}, {v}])",
                          "contact_point_2d": [u, v]}
            prompt = {"enabled": True, "title": plan["title"],
                      "text": plan["prompt"],
                      "contact_finger": self._config.contact_finger}
        reply = {"recovery_mode": mode.value,
                 "recovery_action": plan["action"],
                 "mode_justification": {
                     "discrepancy_summary": plan["summary"],
                     "why_this_mode": plan["why"]},
                 "annotation": annotation, "prompt_P": prompt}
        return self._reply(contract, reply, image_size=(width, height),
                           previous_recovery_actions=tuple(
                               previous_recovery_actions))

    def _fresh_grasp_text(self, action: Action, previous) -> str:
        for variant in range(8):
            try:
                text = action_sentence(action.verb, action.track_object,
                                       action.target, action.relation,
                                       variant)
            except ValueError:
                text = action.text
            text = f"Grasp again: {text[0].lower()}{text[1:]}" \
                if variant == 0 else text
            if " ".join(text.lower().split()) not in previous:
                return text
        return f"Grasp the {display_name(action.track_object)} again " \
               f"(attempt {len(previous) + 1}) and complete: {action.text}"

    def _recovery_plan(self, action, verdict, now, aim, previous,
                       history=()) -> dict:
        c = self._config
        track = action.track_object
        name = display_name(track)
        obj, goal = now.get(track), aim.get(track)
        mode_hint = verdict.failure_mode
        replan = {"mode": RecoveryMode.REPLAN,
                  "action": "Re-plan from the current scene.",
                  "summary": verdict.reason or "the step failed"}
        if mode_hint == FailureMode.NO_CHANGE:
            return {"mode": RecoveryMode.RETRY, "action": action.text,
                    "summary": f"the {name} did not move",
                    "why": "nothing changed, so the failure looks "
                           "transient; the same step is tried again"}
        if mode_hint == FailureMode.WRONG_OBJECT:
            return dict(replan, why="another object moved; the plan no "
                                    "longer fits the scene")
        if obj is None:
            return dict(replan, why=f"the {name} is not in view, so no "
                                    f"local correction can be aimed")
        board = _insert_receptacle(action, now)
        if board is not None and footprint_contains(board, obj.xy) and \
                not taken_out(history, track):
            # A new grasp from here goes in blind: the part hides the hole
            # the insertion's fit must see (assembly seed 7: the blue peg
            # stood on the board three times). The re-plan takes it out to
            # the table first (task_state), once.
            return dict(replan, why=f"the {name} is left over the "
                                    f"{display_name(board.name)}, not in "
                                    f"it, and hides its hole; it is taken "
                                    f"out to the table first, then "
                                    f"inserted with the hole in view")
        why = _only_a_grasp_recovers(action, now, obj, self._tight)
        if why is not None:
            return {"mode": RecoveryMode.GRASP,
                    "action": self._fresh_grasp_text(action, previous),
                    "summary": verdict.reason or "the step failed",
                    "why": why}
        centred = _centred_on_block(action, now)
        if centred is not None:
            aim_xy, aim_bottom = centred
        elif goal is not None:
            aim_xy, aim_bottom = goal.xy, goal.bottom_z
        else:
            expected = expected_goal(action, now)
            if expected is None:
                return dict(replan, why=f"the target image does not show "
                                        f"the {name} and the sub-goal fixes "
                                        f"no place")
            aim_xy, aim_bottom = expected
        offset = aim_xy - obj.xy
        error = float(np.linalg.norm(offset))
        level = obj.bottom_z - aim_bottom
        summary = (f"the {name} is {1000 * error:.0f} mm from its target "
                   f"pose and {1000 * level:+.0f} mm in height "
                   f"({verdict.failure_mode.value}: {verdict.reason})")
        poked = any(w in p for p in previous for w in ("poke", "push",
                                                       "nudge"))
        if level < -c.height_tolerance_m or mode_hint == FailureMode.SLIPPAGE:
            return {"mode": RecoveryMode.GRASP,
                    "action": self._fresh_grasp_text(action, previous),
                    "summary": summary,
                    "why": f"the {name} dropped or slipped below its target; "
                           f"only a new grasp can lift it back"}
        if abs(level) <= c.height_tolerance_m and error <= c.poke_max_m \
                and error > 0.25 * c.success_tolerance_m and not poked:
            return self._poke_plan(action, obj, offset, error, now, summary)
        if error <= 0.25 * c.success_tolerance_m and abs(level) <= \
                c.height_tolerance_m:
            return dict(replan, summary=summary,
                        why=f"the {name} already looks in place; re-plan "
                            f"from the scene as it is")
        return {"mode": RecoveryMode.GRASP,
                "action": self._fresh_grasp_text(action, previous),
                "summary": summary,
                "why": (f"the {name} is {100 * error:.1f} cm off, too far "
                        f"for one poke" if not poked else
                        "a poke was already tried") + "; grasp it again"}

    def _poke_plan(self, action, obj, offset, error, scene, summary) -> dict:
        """A one-finger poke: contact on the side opposite the correction."""
        direction = offset / max(error, 1e-9)
        c, s = math.cos(obj.yaw), math.sin(obj.yaw)
        axes = np.array([[c, s], [-s, c]])
        local = axes @ direction
        half = obj.size[:2] / 2
        reach = float(1.0 / max(abs(local[0]) / half[0],
                                abs(local[1]) / half[1]))
        centre = obj.position_W
        face_point = np.array([centre[0] - reach * direction[0],
                               centre[1] - reach * direction[1], centre[2]])
        to_camera = scene.camera.position_W[:2] - centre[:2]
        if float(-direction @ to_camera) > 0:
            contact = face_point
            where = "middle of the face"
        else:
            # The face is turned away from the camera: mark the top edge of
            # that side, where the fingertip lands from above.
            inset = max(reach - 0.006, 0.0)
            contact = np.array([centre[0] - inset * direction[0],
                                centre[1] - inset * direction[1],
                                obj.top_z])
            where = "top edge"
        uv = scene.camera.project([contact])[0]
        name = display_name(action.track_object)
        target = display_name(action.target) if action.target else \
            "its target"
        finger = self._config.contact_finger
        centimetres = 100 * error
        text = (f"One hand enters; the {finger} fingertip touches the "
                f"{name} at the marked point, on the side away from where "
                f"it must go, and pushes it once, straight, about "
                f"{centimetres:.1f} cm so that it lines up with the "
                f"{target}; then the hand withdraws. No grasp; nothing else "
                f"moves.")
        return {"mode": RecoveryMode.NON_PREHENSILE,
                "action": f"Poke the {name} {centimetres:.1f} cm into place "
                          f"with the {finger} fingertip.",
                "summary": summary,
                "why": f"the {name} rests at the right height and is only "
                       f"{centimetres:.1f} cm off: one straight poke fixes "
                       f"it without a new grasp",
                "pixel": (float(uv[0]), float(uv[1])),
                "contact": f"the {where} of the {name} on the side opposite "
                           f"the {centimetres:.1f} cm correction, so that a "
                           f"push moves it toward its goal",
                "title": f"poke the {name} into place",
                "prompt": text}

    # ----------------------------------------------------------------------
    # task_complete

    def task_complete(self, goal: str, observation: ImageLike,
                      history: Sequence[Action] = ()) -> TaskCompletion:
        rng, errs = self._begin(TASK_COMPLETE)
        task = self._task(TASK_COMPLETE, goal)
        scene = self._scene(TASK_COMPLETE, observation, name="observation")
        state = task_state(task, scene, history, self._config.drawers,
                           self._tight)
        complete = state.complete
        if errs:
            complete = not complete
        if state.complete:
            reason = "done: " + "; ".join(state.completed)
        else:
            reason = "pending: " + ("; ".join(state.pending) or
                                    state.dependency_analysis)
        if errs:
            reason = "(emulated error) " + reason
        return self._reply(TASK_COMPLETE, {"task_complete": complete,
                                           "reason": reason})


def _moved_text(disturbed) -> str:
    """"the red block moved 2.1 cm, ..." for (name, metres) pairs."""
    return ", ".join(f"the {display_name(o)} moved {100 * d:.1f} cm"
                     for o, d in disturbed)


def _distinct_actions(steps, count: int) -> list:
    """`count` proposals with distinct sentences: every step once, then
    rewordings of the steps in order."""
    chosen, seen = [], set()
    variant = 0
    while len(chosen) < count and variant < 64:
        for step in steps:
            action = step.variant(variant)
            key = " ".join(action.text.lower().split())
            if key in seen:
                continue
            seen.add(key)
            reason = step.reason if variant == 0 else \
                f"{step.reason} (another wording)"
            chosen.append((action, reason))
            if len(chosen) == count:
                break
        variant += 1
    if len(chosen) < count:
        raise VlmCallError(ACTION_PROPOSAL, f"cannot word {count} distinct "
                                            f"proposals", attempts=1)
    return chosen


def _a(noun_phrase: str) -> str:
    return ("an " if noun_phrase[:1] in "aeiou" else "a ") + noun_phrase


def _scene_sentences(scene: SceneGraph) -> list:
    sentences = []
    for name, relation, support in scene.relations():
        obj = scene.get(name)
        if obj.kind == "bin":
            sentences.append(f"{_a(display_name(name))} stands on the "
                             f"table")
        elif relation == "unknown":
            sentences.append(_a(display_name(name)))
        elif support == "table":
            sentences.append(f"{_a(display_name(name))} lies on the table")
        else:
            word = "inside" if relation == "in" else "on top of"
            sentences.append(f"{_a(display_name(name))} sits {word} the "
                             f"{display_name(support)}")
    return sentences


def _english_prompt(scene: SceneGraph, action: Action) -> str:
    objects = _scene_sentences(scene)
    scene_text = ("A wooden table seen from a fixed camera; "
                  + "; ".join(objects) + "." if objects else
                  "A wooden table seen from a fixed camera.")
    name = display_name(action.track_object)
    target = display_name(action.target) if action.target else ""
    relation = action.relation
    if action.verb in ("open", "close"):
        motion = (f"grasps the handle of the {name}, {action.verb}s it "
                  f"smoothly")
    elif action.verb in ("push", "poke"):
        motion = (f"touches the {name} with one fingertip and pushes it "
                  f"slowly across the table" + (f" toward the {target}"
                                                if target else ""))
    elif action.verb == "insert":
        motion = (f"grasps the {name}, lifts it and inserts it fully into "
                  f"the {target or 'hole'}")
    else:
        if relation == "in":
            place = f"lowers it into the {target}"
        elif relation == "on":
            place = f"sets it down squarely on top of the {target}"
        elif target:
            place = f"sets it down on the table beside the {target}"
        else:
            place = "sets it down on the table"
        motion = f"grasps the {name} with its fingertips, lifts it, {place}"
    return (f"{scene_text} A single human hand enters from above, {motion}, "
            f"lets go and withdraws out of view. Only the {name} moves, and "
            f"only while the hand touches it; the camera does not move.")


def _chinese_prompt(scene: SceneGraph, action: Action) -> str:
    names = [_chinese_name(n) for n in scene.names()]
    scene_text = ("固定相机拍摄的木桌上有" + "、".join(names) + "。"
                  if names else "固定相机拍摄的木桌。")
    name = _chinese_name(action.track_object)
    target = _chinese_name(action.target) if action.target else ""
    if action.verb in ("open", "close"):
        motion = f"抓住{name}的把手，平稳地{'拉开' if action.verb == 'open' else '关上'}它"
    elif action.verb in ("push", "poke"):
        motion = f"用一根手指轻推{name}" + (f"，使它靠向{target}" if target
                                          else "")
    elif action.relation == "in":
        motion = f"用指尖抓起{name}，把它放进{target}里"
    elif action.relation == "on":
        motion = f"用指尖抓起{name}，把它端正地放在{target}上面"
    elif target:
        motion = f"用指尖抓起{name}，把它放在{target}旁边的桌面上"
    else:
        motion = f"用指尖抓起{name}，把它放在桌面上"
    return (f"{scene_text}一只人手从上方伸入画面，{motion}，然后松开手并移出"
            f"画面。只有{name}在被手接触时移动，相机保持不动。")


# A block seen twice within this (m) stands where it stood.
_SAME_PLACE_M = 0.02


def _centred_on_block(action: Action, scene, before=None) -> tuple | None:
    """(xy, bottom) of the sub-goal "on a block", centred on that block as
    `scene` shows it; None for other sub-goals (bins, sides, pushes).

    With `before` (the scene before the step), the block below is centred
    where that scene saw it better (more of it visible), if it is still
    there (within `_SAME_PLACE_M`): the block put on it hides its top, and
    the silhouette fit of the rest wanders with where the upper block
    stands (stacking, the poke recovery: a green block 4 mm off the red
    read 12 mm off, the red's fit pulled by the green's overhang)."""
    if (action.relation or "on") != "on" or not action.target:
        return None
    target = scene.get(action.target)
    if target is None or target.kind != "block" or not np.all(
            np.isfinite(target.position_W)):
        return None
    goal = expected_goal(action, scene)
    earlier = before.get(action.target) if before is not None else None
    if (goal is not None and earlier is not None
            and np.all(np.isfinite(earlier.position_W))
            and earlier.visible_fraction > target.visible_fraction
            and float(np.linalg.norm(earlier.xy - target.xy)) < _SAME_PLACE_M
            and abs(earlier.bottom_z - target.bottom_z) < 0.01):
        return earlier.xy.copy(), goal[1]
    return goal

