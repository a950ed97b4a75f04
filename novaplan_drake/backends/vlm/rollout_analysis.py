"""Judging an imagined rollout from its own frames, for the embedded VLM.

A generated video has no depth for the VLM (its hidden channels are for
embedded perception only, DESIGN.md section 5), so a rollout is judged from
its pixels with the camera model of the frame it was conditioned on and the
scene graph perceived there (with depth):

- motion per object: an object is displaced in frame k when at least a
  quarter of its visible area (and 3 pixels) lies outside its dilated
  frame-0 mask. A hand that covers an object removes pixels but
  adds none, so occlusion is not motion. Objects of one colour (a block and
  its bin) are told apart by the bin's frame-0 region.
- correct_object_moved: the track object is displaced at some frame and no
  other object is (1.0); other objects moved too (0.3); the track object
  never moved (0.0).
- physically_plausible (no telekinesis): the skin-coloured hand is within
  `contact_px` of the object's pixels in the frame before it starts to
  move (where it still stands), and in every later frame where it moves;
  the score is 0 without contact at the onset, else the fraction of moving
  frames with contact, halved if the object shakes after it came to rest
  (judged on the last fifth of the frames where the hand has let go)
  or dips below its straight path while carried, and cut to a fifth if it
  vanishes while it moves with no hand over where it just was.
- flow_matches_action: the direction and length of the object's image
  displacement against those from its start to the projected sub-goal pose
  (cosine times a length ratio), halved when a carried object dips below
  the straight path (through the support).
- final_frame_matches_subgoal: the last frame is perceived (2D, support
  hypotheses, the conditioning frame's scene graph as prior); the score is
  exp(-e^2 / (2 tolerance^2)) for the placement error e against the
  sub-goal pose (relative to the target as seen in the same frame; the
  tolerance is 10 mm or 2.5 pixels, whichever is larger), times 0.2 if the
  object rests at another height. A sub-goal that fixes no place scores
  0.5, except for the verbs in `consensus_verbs` (a hang): there the
  object's last-frame centroid is compared with the other candidates'
  (`judge_rollouts`, `consensus_placement`), the same exponential of the
  median distance.

success needs every criterion at or above `success_min` (flow at half of
it); score = 0.3 + 0.7 * mean on success and 0.2 * mean otherwise, so a
failed rollout never outranks a successful one (NovaPlan's rule).
"""

import dataclasses as dc
import math

import cv2
import numpy as np

from novaplan_drake.backends.vlm.scene_graph import (
    BIN_FLOOR,
    OBJECT_KIND,
    SceneGraph,
    box_corners_W,
    colour_masks,
    mask_distance,
    perceive,
    skin_mask,
)
from novaplan_drake.backends.vlm.task_state import SIDE_DIRECTIONS
from novaplan_drake.types import SIDE_GAP_M, Action


# The note of a rollout whose sub-goal fixes no place (judge_rollout),
# replaced by the consensus where there is one (judge_rollouts).
NO_PLACE_NOTE = "the sub-goal fixes no place"


@dc.dataclass
class RolloutJudgeConfig:
    """Thresholds of the rollout judge."""

    # Displaced: this fraction of the frame-0 area lies outside the
    # dilated frame-0 mask.
    displaced_fraction: float = 0.25
    # Contact: hand pixels within this many block widths of the object.
    contact_block_fraction: float = 0.35
    # Placement error scale of final_frame_matches_subgoal: the larger of
    # this (m) and this many pixels at the object.
    placement_tolerance: float = 0.010
    placement_tolerance_px: float = 2.5
    # Every criterion at or above this for success (flow: half of it).
    success_min: float = 0.5
    # The actions (verbs) whose sub-goal fixes no place the scene graph can
    # compute but whose final place the candidates' consensus stands in
    # for (`consensus_placement`): a hang (the mug beside the rack in the
    # air is all a picture shows; a video whose goal moved 12-30 mm put the
    # handle beside the arm, hang_mug seeds 1 and 3). Others with no place
    # (insertions, pours, drawers) are judged 0.5 as before: the insertion
    # fit corrects a misplaced goal at grounding.
    consensus_verbs: tuple = ("hang",)
    # Fewest candidates (with the object in their last frame) for a
    # consensus: with two, neither is the odd one out.
    consensus_min_candidates: int = 3

    def __post_init__(self):
        if isinstance(self.consensus_verbs, str) or not all(
                isinstance(verb, str) for verb in self.consensus_verbs):
            # A bare string would match its substrings.
            raise ValueError(f"RolloutJudgeConfig.consensus_verbs must be "
                             f"a sequence of verbs, got "
                             f"{self.consensus_verbs!r}")
        self.consensus_verbs = tuple(self.consensus_verbs)
        if (not isinstance(self.consensus_min_candidates, int)
                or self.consensus_min_candidates < 3):
            raise ValueError(f"RolloutJudgeConfig.consensus_min_candidates "
                             f"must be an integer of at least 3, got "
                             f"{self.consensus_min_candidates!r}")
        for name in ("placement_tolerance", "placement_tolerance_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RolloutJudgeConfig.{name} must be "
                                 f"positive, got {getattr(self, name)!r}")


@dc.dataclass(frozen=True)
class RolloutVerdict:
    """What the judge saw in one rollout."""

    success: bool
    score: float
    criteria: dict  # ROLLOUT_CRITERIA -> [0, 1]
    reason: str
    moved_objects: tuple = ()
    onset_frame: int | None = None
    # The track object's centroid in the last frame (pixels, None if it is
    # not seen there), the metres per pixel at the object, and whether the
    # sub-goal fixed a place to judge it against (`expected_goal`).
    final_centroid_px: tuple | None = None
    metres_per_pixel: float = float("nan")
    goal_fixed: bool = False


def expected_goal(action: Action, scene: SceneGraph):
    """(xy, bottom height) where the action puts its object, from the
    scene graph; None when the action does not fix a place."""
    obj = scene.get(action.track_object)
    target = scene.get(action.target) if action.target else None
    if obj is None or target is None or not np.all(
            np.isfinite(target.position_W)):
        return None
    if OBJECT_KIND in (obj.kind, target.kind):
        # NovaFlow's objects have no box model: where one hangs, pours or
        # rests is read from images (EmbeddedVlm._verify_by_image), not
        # predicted as a pose.
        return None
    relation = action.relation or "on"
    if target.kind == "bin" and relation in ("on", "in", "inside"):
        return target.xy.copy(), BIN_FLOOR
    if relation in ("on",):
        return target.xy.copy(), target.top_z
    if relation in ("in", "inside"):
        return target.xy.copy(), target.bottom_z
    if relation in SIDE_DIRECTIONS:
        gap = float(target.size[:2].max() / 2 + obj.size[:2].max() / 2
                    + SIDE_GAP_M)
        return (target.xy + gap * np.asarray(SIDE_DIRECTIONS[relation]),
                target.bottom_z)
    return None


def _projected_centroid(camera, xy, bottom, size, yaw=0.0):
    uv = camera.project(box_corners_W(xy, yaw, bottom, size))
    if not np.all(np.isfinite(uv)):
        return None
    hull = cv2.convexHull(uv.astype(np.float32))
    moments = cv2.moments(hull)
    if moments["m00"] <= 0:
        return uv.mean(axis=0)
    return np.array([moments["m10"] / moments["m00"],
                     moments["m01"] / moments["m00"]])


def _object_masks(frames, scene: SceneGraph, names, camera):
    """Per frame, per object: its colour pixels (a same-colour bin keeps the
    pixels inside its projected box, the block the rest)."""
    colours = sorted({scene.get(n).colour for n in names})
    per_frame = []
    hands = []
    bin_regions = {}
    shape = frames.shape[1:3]
    for name in names:
        obj = scene.get(name)
        if obj.kind == "bin":
            region = np.zeros(shape, np.uint8)
            uv = camera.project(box_corners_W(obj.xy, obj.yaw, obj.bottom_z,
                                              obj.size + 0.01))
            if np.all(np.isfinite(uv)):
                hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
                cv2.fillConvexPoly(region, hull, 1, shift=4)
            bin_regions[name] = region.astype(bool)
    for k, frame in enumerate(frames):
        hsv = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2HSV)
        masks = colour_masks(frame, colours, hsv=hsv)
        hand = skin_mask(frame, hsv=hsv)
        for m in masks.values():
            hand &= ~m
        hands.append(hand)
        objects = {}
        for name in names:
            obj = scene.get(name)
            colour_mask = masks[obj.colour]
            same_colour_bin = next(
                (n for n in names if n != name and scene.get(n).colour
                 == obj.colour and scene.get(n).kind == "bin"), None)
            if obj.kind == "bin":
                objects[name] = colour_mask & bin_regions[name]
            elif same_colour_bin is not None and same_colour_bin in \
                    bin_regions:
                objects[name] = colour_mask & ~bin_regions[same_colour_bin]
            else:
                objects[name] = colour_mask
        per_frame.append(objects)
    return per_frame, hands


def judge_rollout(frames: np.ndarray, scene: SceneGraph, action: Action,
                  config: RolloutJudgeConfig | None = None
                  ) -> RolloutVerdict:
    """Scores one rollout (T x H x W x 3) of `action` from its frames.

    `scene` is the scene graph of the conditioning frame (with its camera);
    see the module docstring for the criteria.
    """
    from novaplan_drake.backends.vlm.protocol import ROLLOUT_CRITERIA
    config = config or RolloutJudgeConfig()
    frames = np.asarray(frames)
    T, height, width = frames.shape[:3]
    track = action.track_object
    if scene.camera is None:
        raise ValueError("judge_rollout: the scene graph has no camera")
    camera = scene.camera.scaled_to(width, height)
    names = [n for n in scene.names()
             if np.all(np.isfinite(scene.get(n).position_W))]
    if track not in names:
        criteria = dict.fromkeys(ROLLOUT_CRITERIA, 0.0)
        return RolloutVerdict(False, 0.0, criteria,
                              f"the {track} is not in view in the current "
                              f"scene")
    masks, hands = _object_masks(frames, scene, names, camera)
    track_obj = scene.get(track)
    block_px = max(2.0, track_obj.size[0] / camera.metres_per_pixel(
        track_obj.position_W))
    radius = max(1, int(round(0.15 * block_px)))
    kernel = np.ones((2 * radius + 1,) * 2, np.uint8)

    displaced = {}
    for name in names:
        first = masks[0][name]
        area = max(int(first.sum()), 1)
        grown = cv2.dilate(first.astype(np.uint8), kernel) > 0
        flags = np.zeros(T, bool)
        for k in range(1, T):
            current = masks[k][name]
            outside = int((current & ~grown).sum())
            visible = min(area, int(current.sum()))
            flags[k] = outside >= max(3, config.displaced_fraction * visible)
        displaced[name] = flags
    moved = tuple(n for n in names if displaced[n].any())
    others = tuple(n for n in moved if n != track)

    # correct_object_moved
    if track not in moved:
        correct = 0.0
    elif others:
        correct = 0.3
    else:
        correct = 1.0

    # physically_plausible: contact whenever the track object moves.
    contact_px = max(2.0, config.contact_block_fraction * block_px)
    centroids = []
    for k in range(T):
        m = masks[k][track]
        centroids.append(np.array([np.nonzero(m)[1].mean(),
                                   np.nonzero(m)[0].mean()])
                         if m.any() else None)
    onset = int(np.argmax(displaced[track])) if track in moved else None
    moving_frames = []
    if onset is not None:
        moving_frames.append(onset)
        for k in range(onset + 1, T):
            a, b = centroids[k - 1], centroids[k]
            if a is not None and b is not None and np.linalg.norm(b - a) > \
                    0.2 * block_px:
                moving_frames.append(k)
    contacts = []
    for k in moving_frames:
        if k == onset:
            # Before the object starts to move, the hand is at it, where it
            # still stands (a hand that arrives with the object is not
            # contact: the twin's telekinesis hand mimes above it).
            touching = mask_distance(hands[k - 1], masks[k - 1][track]) \
                <= contact_px
        else:
            touching = mask_distance(hands[k], masks[k][track]) \
                <= contact_px
        contacts.append(touching)
    plausible = 0.0
    if contacts and contacts[0]:
        plausible = float(np.mean(contacts))
    # An object that vanishes while it moves, with no hand over where it
    # just was, went through its support (or the video lost it).
    vanished = False
    if onset is not None:
        area0 = max(int(masks[0][track].sum()), 1)
        for k in range(onset, T):
            current = masks[k][track]
            before = masks[k - 1][track]
            if current.sum() < 0.1 * area0 and before.any():
                covered = float((hands[k] & before).sum()) / float(
                    before.sum())
                if covered < 0.5:
                    vanished = True
                    break
    if vanished:
        plausible *= 0.2
    # Shaking is judged where the hand has let go: a hand at the object
    # hides part of it, and the visible part's centroid moves as it leaves.
    window = max(2, T // 5)
    rest = [c for k, c in enumerate(centroids[-window:], start=T - window)
            if c is not None and mask_distance(hands[k], masks[k][track])
            > contact_px]
    shaking = len(rest) >= 2 and float(np.std(np.array(rest), axis=0).max()) \
        > 0.12 * block_px
    if shaking:
        plausible *= 0.5

    # flow_matches_action and final_frame_matches_subgoal
    notes_dip = False
    goal = expected_goal(action, scene)
    start_c, final_c = centroids[0], centroids[-1]
    flow = 0.0
    final_score = 0.0
    final_note = ""
    if goal is not None and start_c is not None and final_c is not None \
            and onset is not None:
        goal_c = _projected_centroid(camera, goal[0], goal[1],
                                     track_obj.size, track_obj.yaw)
        start_pred = _projected_centroid(camera, track_obj.xy,
                                         track_obj.bottom_z, track_obj.size,
                                         track_obj.yaw)
        if goal_c is not None and start_pred is not None:
            expected = goal_c - start_pred
            observed = final_c - start_c
            norms = np.linalg.norm(expected) * np.linalg.norm(observed)
            cosine = float(expected @ observed / norms) if norms > 0 else 0.0
            lengths = sorted([np.linalg.norm(expected),
                              np.linalg.norm(observed)])
            ratio = lengths[0] / lengths[1] if lengths[1] > 0 else 0.0
            flow = max(0.0, cosine) * (0.5 + 0.5 * ratio)
            # A carried object should pass above the straight path.
            path = [c for c in centroids[onset:-1] if c is not None]
            if action.verb == "pick_place" and len(path) >= 3:
                line = final_c - start_c
                normal = np.array([line[1], -line[0]])
                if np.linalg.norm(normal) > 0:
                    normal /= np.linalg.norm(normal)
                    if normal[1] > 0:
                        normal = -normal  # points up in the image
                    dips = [float((c - start_c) @ normal) for c in path]
                    if min(dips) < -0.5 * block_px:
                        flow *= 0.5
                        plausible *= 0.5
                        notes_dip = True
        final_score, final_note = _final_placement(
            frames[-1], scene, action, goal, config)
    elif onset is not None and goal is None:
        flow = 0.5  # no place to compare with
        final_score, final_note = 0.5, NO_PLACE_NOTE

    criteria = {"correct_object_moved": round(correct, 4),
                "physically_plausible": round(plausible, 4),
                "flow_matches_action": round(float(np.clip(flow, 0, 1)), 4),
                "final_frame_matches_subgoal": round(float(np.clip(
                    final_score, 0, 1)), 4)}
    floor = config.success_min
    success, score = _success_and_score(criteria, config)
    notes = []
    if track not in moved:
        notes.append(f"the {track} does not move")
    if others:
        notes.append(f"other objects move: {', '.join(others)}")
    if onset is not None and plausible < 1.0:
        notes.append(f"the hand touches the {track} in "
                     f"{sum(contacts)} of {len(contacts)} frames where it "
                     f"moves" + (" (telekinesis)" if plausible < floor
                                 else ""))
    if shaking:
        notes.append("the object shakes after it is put down")
    if vanished:
        notes.append(f"the {track} vanishes while it moves (through its "
                     f"support?)")
    if notes_dip:
        notes.append(f"the {track} dips below its path while carried")
    if final_note:
        notes.append(final_note)
    reason = "; ".join(notes) if notes else "clean rollout"
    return RolloutVerdict(
        success, score, criteria, reason[:500], moved, onset,
        final_centroid_px=(None if final_c is None
                           else (float(final_c[0]), float(final_c[1]))),
        metres_per_pixel=float(camera.metres_per_pixel(
            track_obj.position_W)),
        goal_fixed=goal is not None)


def _success_and_score(criteria: dict, config: RolloutJudgeConfig):
    """(success, score) from the criteria: success needs each at or above
    success_min (flow at half of it); score = 0.3 + 0.7 * mean on success
    and 0.2 * mean otherwise, so that a failed rollout never outranks a
    successful one."""
    floor = config.success_min
    success = (criteria["correct_object_moved"] >= floor
               and criteria["physically_plausible"] >= floor
               and criteria["final_frame_matches_subgoal"] >= floor
               and criteria["flow_matches_action"] >= floor / 2)
    mean = float(np.mean(list(criteria.values())))
    score = 0.3 + 0.7 * mean if success else 0.2 * mean
    return bool(success), float(round(score, 4))


def consensus_placement(verdicts, config: RolloutJudgeConfig | None = None):
    """Each rollout's final place against the others' (for sub-goals that
    fix no place): (exp(-d^2 / (2 tolerance^2)), d in metres at the
    object, 0 where its scale is unknown), d the median distance in
    pixels from its object's last-frame centroid to the other rollouts'
    (the tolerance as for final_frame_matches_subgoal, at the object); None
    for a rollout whose object is not in its last frame, and for all when
    fewer than `consensus_min_candidates` show it. A video model's samples
    agree on where a sub-goal puts the object; the one whose goal moved is
    the odd one out."""
    config = config or RolloutJudgeConfig()
    seen = [i for i, v in enumerate(verdicts)
            if v.final_centroid_px is not None]
    scores = [None] * len(verdicts)
    if len(seen) < config.consensus_min_candidates:
        return scores
    centroids = np.array([verdicts[i].final_centroid_px for i in seen])
    for row, i in enumerate(seen):
        others = np.delete(centroids, row, axis=0)
        distance = float(np.median(np.linalg.norm(
            others - centroids[row], axis=1)))
        metres_per_pixel = verdicts[i].metres_per_pixel
        if not (np.isfinite(metres_per_pixel) and metres_per_pixel > 0):
            metres_per_pixel = 0.0  # unknown: the pixel tolerance alone
        tolerance_px = config.placement_tolerance_px
        if metres_per_pixel > 0:
            tolerance_px = max(tolerance_px,
                               config.placement_tolerance / metres_per_pixel)
        scores[i] = (math.exp(-0.5 * (distance / tolerance_px) ** 2),
                     distance * metres_per_pixel)
    return scores


def judge_rollouts(videos_frames, scene: SceneGraph, action: Action,
                   config: RolloutJudgeConfig | None = None) -> list:
    """`judge_rollout` of each candidate of one action; where the sub-goal
    fixes no place and the action's verb is one of
    `config.consensus_verbs`, final_frame_matches_subgoal is the
    candidates' consensus (`consensus_placement`) instead of 0.5."""
    config = config or RolloutJudgeConfig()
    verdicts = [judge_rollout(frames, scene, action, config)
                for frames in videos_frames]
    if action.verb not in config.consensus_verbs:
        return verdicts
    pending = [v if not v.goal_fixed and v.onset_frame is not None
               else dc.replace(v, final_centroid_px=None) for v in verdicts]
    agreed = consensus_placement(pending, config)
    for i, found in enumerate(agreed):
        if found is None:
            continue
        score, distance_m = found
        verdict = verdicts[i]
        criteria = dict(verdict.criteria,
                        final_frame_matches_subgoal=round(score, 4))
        success, total = _success_and_score(criteria, config)
        note = (f"final place {1000 * distance_m:.0f} mm from the other "
                f"rollouts' (median)")
        reason = verdict.reason.replace(NO_PLACE_NOTE, note)
        if note not in reason:
            reason = f"{reason}; {note}"
        verdicts[i] = dc.replace(verdict, success=success, score=total,
                                 criteria=criteria, reason=reason[:500])
    return verdicts


def _final_placement(frame, scene, action, goal, config):
    """(score, note) of the last frame against the sub-goal pose."""
    height, width = frame.shape[:2]
    final = perceive(frame, scene.camera.scaled_to(width, height),
                     prior=scene)
    obj = final.get(action.track_object)
    if obj is None or not np.all(np.isfinite(obj.position_W)):
        return 0.0, f"the {action.track_object} is not found in the last " \
                    f"frame"
    xy, bottom = goal
    # Where the target is in this frame: the same estimator on the same
    # pixels, so that their biases cancel.
    target = final.get(action.target) if action.target else None
    reference = scene.get(action.target) if action.target else None
    if target is not None and reference is not None and np.all(
            np.isfinite(target.position_W)) and np.linalg.norm(
            target.xy - reference.xy) < 0.02:
        xy = xy + (target.xy - reference.xy)
    error = float(np.linalg.norm(obj.xy - xy))
    level = abs(obj.bottom_z - bottom)
    tolerance = max(config.placement_tolerance,
                    config.placement_tolerance_px
                    * final.camera.metres_per_pixel(obj.position_W))
    score = math.exp(-0.5 * (error / tolerance) ** 2)
    note = (f"final placement {1000 * error:.0f} mm from the sub-goal "
            f"pose")
    if level > 0.015:
        score *= 0.2
        note += (f", at the wrong height (resting on {obj.support})")
    return score, note
