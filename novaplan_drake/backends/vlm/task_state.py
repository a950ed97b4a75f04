"""Where a task stands in a perceived scene, and what may be done next.

`task_state(task, scene, history)` compares an instruction's task
(instructions.py) with a scene graph (scene_graph.py) and returns the
completed and pending subtasks, the ordering dependencies, and the steps
that are valid *now*, best first:

- stacking: the built prefix of the tower is the longest run of the given
  order that rests base-on-table, each on the one before; the next step
  puts the next block on the top of the prefix. Anything resting on the
  prefix's top or on the next block is an obstruction and is moved off
  first (to a free spot on the table beside the tower's base), topmost
  first. Blocks already in the prefix are never moved.
- colour sorting: every block whose colour has a bin in view is done when
  it rests in that bin (in a tight one, seated flush with its floor);
  each pending block that nothing rests on is a valid step (nearest its
  bin first); a block resting on a pending one is moved first (into its
  own bin when it has one).
- search: while the target is not in view, open the next drawer not yet
  opened (from the history); once it is seen, take it out and place it as
  asked ("the other drawer" is one not opened last).
- assembly: parts in the given order; a part counts as inserted once its
  insert step was executed (the history), since the catalogue has no
  assembly parts to perceive yet. A part that is next and already stands
  over the receptacle (jammed in a hole's mouth, half in, on the board)
  hides the hole it must go into, which the insertion's fit needs to see:
  it is first taken out to free table beside the receptacle, once.
- one sub-goal: done when the scene shows its relation, else the step.
  NovaFlow's objects: a mug hangs when it is off the table beside the rack
  (within the rack's measured footprint and the mug's size); a pour, or a
  drawer's opening or closing, is done once it was executed (no image
  shows the water, nor the drawer's travel without a cabinet model) and
  the object is in view again; an object put into a box is done
  once the put was executed and it is no longer in view (it went in).

Each step is an `Action` with the structured fields the twin video model
reads (verb, object, target, relation) and a sentence for a video model.
"""

import dataclasses as dc
import math

import numpy as np

from novaplan_drake.backends.vlm.instructions import (
    AssemblyTask,
    SearchTask,
    SingleActionTask,
    SortTask,
    StackTask,
)
from novaplan_drake.backends.vlm.scene_graph import (
    BIN_FLOOR,
    OBJECT_KIND,
    SUPPORT_TABLE,
    SUPPORT_UNKNOWN,
    SceneGraph,
    footprint_contains,
)
from novaplan_drake.types import SIDE_GAP_M, Action

# The cabinet of the search and drawer tasks (models/scene/cabinet.sdf).
DEFAULT_DRAWERS = ("drawer_left", "drawer_right")


def display_name(name: str) -> str:
    """People's words for a catalogue name: block_red -> "red block"."""
    if name in ("table", "none"):
        return name
    parts = name.split("_")
    if len(parts) == 1:
        return name
    noun, qualifiers = parts[0], parts[1:]
    noun = {"u": "U-shaped block", "bin": "bin", "object": "object"}.get(
        noun, noun)
    return " ".join(qualifiers + [noun])


# Sentences per (verb, relation); {o} is the moved object, {t} the target.
_TEMPLATES = {
    ("pick_place", "on"): (
        "Pick up the {o} and place it on the {t}.",
        "Put the {o} on top of the {t}.",
        "Stack the {o} onto the {t}.",
        "Move the {o} onto the {t}.",
        "Grasp the {o} and set it down on the {t}.",
        "Lift the {o} and lay it on the {t}.",
        "Take the {o} and put it on the {t}.",
        "Place the {o} on the {t}."),
    ("pick_place", "in"): (
        "Pick up the {o} and put it into the {t}.",
        "Place the {o} in the {t}.",
        "Drop the {o} into the {t}.",
        "Move the {o} into the {t}.",
        "Put the {o} inside the {t}.",
        "Grasp the {o} and lower it into the {t}.",
        "Take the {o} and set it in the {t}.",
        "Lift the {o} over the {t} and put it in."),
    ("pick_place", "side"): (
        "Place the {o} on the table {side} the {t}.",
        "Move the {o} off and put it down {side} the {t}.",
        "Pick up the {o} and set it on the table {side} the {t}.",
        "Take the {o} away and place it {side} the {t}.",
        "Lift the {o} and put it on the table {side} the {t}.",
        "Grasp the {o} and set it down {side} the {t}.",
        "Put the {o} on the table {side} the {t}.",
        "Clear the {o} away to the table {side} the {t}."),
    ("open", ""): (
        "Open the {o}.",
        "Pull the {o} open.",
        "Grasp the handle of the {o} and pull it open.",
        "Slide the {o} open.",
        "Pull out the {o}.",
        "Take the {o} handle and open it.",
        "Open the {o} by its handle.",
        "Draw the {o} open."),
    ("hang", "on"): (
        "Hang the {o} on the {t}.",
        "Pick up the {o} and hang it on the {t}.",
        "Hang the {o} by its handle on the arm of the {t}.",
        "Lift the {o} and hook its handle over the {t}.",
        "Grasp the {o} and hang it from the {t}.",
        "Put the {o} on the {t}, hanging by its handle.",
        "Take the {o} and slide its handle onto the {t}.",
        "Hook the {o} onto the {t}."),
    ("pour", "over"): (
        "Pick up the {o} and pour water over the {t}.",
        "Water the {t} with the {o}.",
        "Lift the {o}, tilt it over the {t} and pour.",
        "Grasp the {o} and tip its spout over the {t}.",
        "Pour water onto the {t} with the {o}.",
        "Take the {o} and water the {t}, then set it down.",
        "Hold the {o} over the {t} and tilt it to pour.",
        "Use the {o} to pour water over the {t}."),
    ("insert", "in"): (
        "Insert the {o} into the {t}.",
        "Pick up the {o} and insert it into the {t}.",
        "Push the {o} down into its slot in the {t}.",
        "Fit the {o} into the {t}.",
        "Place the {o} into the {t} and press it fully in.",
        "Grasp the {o} and insert it in the {t}.",
        "Seat the {o} in the {t}.",
        "Put the {o} into its place in the {t}."),
}
_SIDE_WORDS = {"left_of": "to the left of", "right_of": "to the right of",
               "in_front_of": "in front of", "behind": "behind"}
# The twin's meaning of the side relations (world directions).
SIDE_DIRECTIONS = {"right_of": (0.0, -1.0), "left_of": (0.0, 1.0),
                   "in_front_of": (1.0, 0.0), "behind": (-1.0, 0.0)}


def action_sentence(verb: str, obj: str, target: str = "",
                    relation: str = "", variant: int = 0) -> str:
    """The `variant`-th sentence for a step (cycling the templates)."""
    key_relation = "side" if relation in _SIDE_WORDS else relation
    templates = _TEMPLATES.get((verb, key_relation)) or _TEMPLATES.get(
        (verb, ""))
    if templates is None:
        raise ValueError(f"no sentence for verb {verb!r} relation "
                         f"{relation!r}")
    text = templates[variant % len(templates)].format(
        o=display_name(obj), t=display_name(target),
        side=_SIDE_WORDS.get(relation, ""))
    return text


def make_action(verb: str, obj: str, target: str = "", relation: str = "",
                variant: int = 0) -> Action:
    return Action(text=action_sentence(verb, obj, target, relation, variant),
                  track_object=obj, verb=verb, object=obj, target=target,
                  relation=relation)


@dc.dataclass(frozen=True)
class Step:
    """One valid next step and why."""

    action: Action
    reason: str
    kind: str = "goal"  # goal | clear | explore

    def variant(self, index: int) -> Action:
        """The same step in the index-th wording."""
        a = self.action
        try:
            text = action_sentence(a.verb, a.object or a.track_object,
                                   a.target, a.relation, index)
        except ValueError:
            text = a.text if index == 0 else \
                f"{a.text.rstrip('.')} (wording {index + 1})."
        return dc.replace(a, text=text)


@dc.dataclass(frozen=True)
class TaskState:
    """A task compared with a scene (see the module docstring)."""

    complete: bool
    subtasks: tuple  # (description, target_object), in task order
    completed: tuple  # descriptions
    pending: tuple  # descriptions
    ordering_dependencies: tuple  # "A before B" sentences
    plan_in_advance: bool
    steps: tuple  # Step, valid now, best first
    remaining_steps: int
    relevant_objects: tuple
    valid_objects: tuple
    phase: str
    dependency_analysis: str
    missing: tuple = ()  # objects the task needs that are not in view
    coupling_reason: str = ""


def _history_objects(history, verb):
    return [a.track_object for a in history if a.verb == verb]


def _chain_below(scene: SceneGraph, name: str) -> list:
    """name, what it rests on, what that rests on, ... (blocks only)."""
    chain = [name]
    while True:
        support = scene.get(chain[-1]).support
        if support in (SUPPORT_TABLE, SUPPORT_UNKNOWN) or support in chain \
                or support not in scene or scene.get(support).kind != "block":
            return chain
        chain.append(support)


def _stack_above(scene: SceneGraph, name: str) -> list:
    """The objects resting on name, transitively, topmost first."""
    above = []
    frontier = [name]
    while frontier:
        current = frontier.pop()
        for other in scene.resting_on(current):
            if other not in above:
                above.append(other)
                frontier.append(other)
    above.reverse()
    return above


def free_side(scene: SceneGraph, obj: str, reference: str,
              margin: float = SIDE_GAP_M, relations=tuple(SIDE_DIRECTIONS)):
    """A side relation (one of `relations`: left_of, ...) of `reference`
    where `obj` would land on free table in view, or None. The twin puts
    the object at the reference's centre plus (half sizes + SIDE_GAP_M)
    along the side."""
    ref = scene.get(reference)
    moved = scene.get(obj)
    if ref is None or moved is None:
        return None
    gap = float(ref.size[:2].max() / 2 + moved.size[:2].max() / 2 + margin)
    camera = scene.camera
    width, height = scene.image_size
    best = None
    for relation in relations:
        spot = ref.xy + gap * np.asarray(SIDE_DIRECTIONS[relation])
        clearance = math.inf
        for name, other in scene.objects.items():
            if name in (obj,) or not np.all(np.isfinite(other.position_W)):
                continue
            if name == reference:
                continue
            reach = float(other.size[:2].max() / 2 + moved.size[:2].max()
                          / 2 + 0.01)
            clearance = min(clearance, float(np.linalg.norm(
                other.xy - spot)) - reach)
        if clearance < 0:
            continue
        if camera is not None:
            uv = camera.project([[spot[0], spot[1], moved.size[2] / 2]])[0]
            inside = (np.all(np.isfinite(uv)) and 0.08 * width <= uv[0]
                      <= 0.92 * width and 0.08 * height <= uv[1]
                      <= 0.92 * height)
            if not inside:
                continue
        if best is None or clearance > best[0]:
            best = (clearance, relation)
    return None if best is None else best[1]


def _clear_step(scene, obj, near, why) -> Step | None:
    base = _chain_below(scene, near)[-1]
    side = free_side(scene, obj, base)
    if side is None:
        return None
    return Step(make_action("pick_place", obj, base, side),
                f"{display_name(obj)} {why}; it goes to free table "
                f"{_SIDE_WORDS[side]} the {display_name(base)}", "clear")


def _stack_state(task: StackTask, scene: SceneGraph, history):
    order = list(task.order)
    missing = tuple(n for n in order if n not in scene)
    built = 0
    for index, name in enumerate(order):
        obj = scene.get(name)
        if obj is None:
            break
        wanted = SUPPORT_TABLE if index == 0 else order[index - 1]
        if obj.support != wanted:
            break
        built = index + 1
    subtasks = [(f"{display_name(order[0])} on the table as the base",
                 order[0])]
    subtasks += [(f"{display_name(order[i])} on the "
                  f"{display_name(order[i - 1])}", order[i])
                 for i in range(1, len(order))]
    completed = tuple(d for d, _ in subtasks[:built])
    pending = tuple(d for d, _ in subtasks[built:])
    dependencies = tuple(
        f"{subtasks[i - 1][0]} before {subtasks[i][0]}"
        for i in range(max(built, 1), len(order)))
    steps = []
    obstructions = 0
    if built < len(order):
        next_name = order[built]
        if next_name not in scene:
            pass
        else:
            blockers = []
            if built > 0:
                top = order[built - 1]
                blockers += [(o, f"rests on the {display_name(top)}, the "
                                 f"top of the tower")
                             for o in _stack_above(scene, top)]
            blockers += [(o, f"rests on the {display_name(next_name)}, "
                             f"which must move next")
                         for o in _stack_above(scene, next_name)
                         if o not in [b for b, _ in blockers]]
            obstructions = len(blockers)
            for blocker, why in blockers:
                # Beside the base of the stack it rests on.
                step = _clear_step(scene, blocker,
                                   scene.get(blocker).support, why)
                if step is not None:
                    steps.append(step)
                    break  # Topmost first; one at a time.
            if not blockers:
                if built == 0:
                    base = scene.get(next_name)
                    if base.support != SUPPORT_TABLE:
                        step = _clear_step(
                            scene, next_name,
                            base.support if base.support in scene
                            else next_name,
                            "must stand on the table as the base")
                        if step is not None:
                            steps.append(step)
                else:
                    steps.append(Step(
                        make_action("pick_place", next_name,
                                    order[built - 1], "on"),
                        f"the tower is built up to the "
                        f"{display_name(order[built - 1])}; the "
                        f"{display_name(next_name)} comes next"))
    remaining = (len(order) - max(built, 1)) + obstructions + (
        1 if built == 0 and order[0] in scene
        and scene.get(order[0]).support != SUPPORT_TABLE else 0)
    if built == len(order):
        remaining = 0
    phase = ("complete" if built == len(order)
             else f"stacking layer {max(built, 1) + 1} of {len(order)}")
    analysis = (f"Tower order bottom to top: "
                f"{', '.join(display_name(n) for n in order)}. Built so "
                f"far: {', '.join(display_name(n) for n in order[:built])}"
                f"{'' if built else 'nothing'}. Blocks in the tower stay "
                f"where they are.")
    if missing:
        analysis += (f" Not in view: "
                     f"{', '.join(display_name(n) for n in missing)}.")
    movable = [s.action.track_object for s in steps]
    valid = tuple(dict.fromkeys(movable + [n for n in order[built:]
                                           if n in scene]))
    return TaskState(
        complete=built == len(order), subtasks=tuple(subtasks),
        completed=completed, pending=pending,
        ordering_dependencies=dependencies, plan_in_advance=True,
        steps=tuple(steps), remaining_steps=remaining,
        relevant_objects=tuple(n for n in order if n in scene),
        valid_objects=valid, phase=phase, dependency_analysis=analysis,
        missing=missing,
        coupling_reason="each block can only go on the one below it once "
                        "that one is in place")


def proud_of_floor(obj) -> float:
    """How far a block in a container stands above lying flush on its
    floor, from its measured top (its bottom is snapped to the floor);
    NaN without depth."""
    return obj.measured_top_z - obj.size[2] - BIN_FLOOR


def seated(obj, tight) -> bool:
    """Whether a block in a container is flush with its floor, where the
    container's colour is one of the tight ones: `tight` is (colours,
    tolerance m) or None (no container is tight)."""
    if tight is None or obj.colour not in tight[0]:
        return True
    proud = proud_of_floor(obj)
    return not (np.isfinite(proud) and proud > tight[1])


def _sort_state(task: SortTask, scene: SceneGraph, history, tight=None):
    bins = {scene.get(n).colour: n for n in scene.names("bin")}
    blocks = [n for n in scene.names("block")
              if scene.get(n).colour in bins]
    done = [b for b in blocks if scene.get(b).support == bins[
        scene.get(b).colour] and seated(scene.get(b), tight)]
    todo = [b for b in blocks if b not in done]
    subtasks = tuple((f"{display_name(b)} into the "
                      f"{display_name(bins[scene.get(b).colour])}", b)
                     for b in blocks)
    describe = dict((b, d) for d, b in subtasks)
    steps = []
    dependencies = []
    for block in sorted(todo, key=lambda b: float(np.linalg.norm(
            scene.get(b).xy - scene.get(bins[scene.get(b).colour]).xy))):
        above = _stack_above(scene, block)
        if above:
            blocker = above[0]
            dependencies.append(f"move the {display_name(blocker)} before "
                                f"the {display_name(block)} under it")
            colour = scene.get(blocker).colour
            if colour in bins and scene.get(blocker).support != bins[colour]:
                step = Step(make_action("pick_place", blocker, bins[colour],
                                        "in"),
                            f"the {display_name(blocker)} rests on the "
                            f"{display_name(block)} and has its own bin",
                            "clear")
            else:
                step = _clear_step(scene, blocker, block,
                                   f"rests on the {display_name(block)}")
            if step is not None and all(
                    s.action.track_object != blocker for s in steps):
                steps.append(step)
            continue
        steps.append(Step(make_action("pick_place", block,
                                      bins[scene.get(block).colour], "in"),
                          f"the {display_name(block)} is not yet in the "
                          f"bin of its colour"))
    unmatched = [n for n in scene.names("block") if n not in blocks]
    bins_text = ", ".join(display_name(b) for b in bins.values()) or "none"
    done_text = ", ".join(display_name(b) for b in done) or "none"
    analysis = (f"Bins in view: {bins_text}. Sorted: {done_text}."
                f" Blocks in their bin stay there; the order of the others "
                f"does not matter.")
    if unmatched:
        analysis += (f" No bin matches the "
                     f"{', '.join(display_name(b) for b in unmatched)}.")
    return TaskState(
        complete=bool(blocks) and not todo, subtasks=subtasks,
        completed=tuple(describe[b] for b in done),
        pending=tuple(describe[b] for b in todo),
        ordering_dependencies=tuple(dependencies), plan_in_advance=True,
        steps=tuple(steps), remaining_steps=len(todo) + len(dependencies),
        relevant_objects=tuple(blocks + list(bins.values())),
        valid_objects=tuple(dict.fromkeys(
            [s.action.track_object for s in steps] + todo)),
        phase="complete" if blocks and not todo else
        f"sorting {len(done)} of {len(blocks)} done",
        dependency_analysis=analysis,
        missing=() if blocks else ("block",),
        coupling_reason="" if not dependencies else
        "a block resting on another must move first")


def _search_state(task: SearchTask, scene: SceneGraph, history, drawers):
    opened = [d for d in _history_objects(history, "open") if d in drawers]
    target = task.target
    placed = any(a.track_object == target and a.verb == "pick_place"
                 for a in history)
    subtasks = [(f"find the {display_name(target)} in the drawers", target)]
    if task.place_relation:
        where = ("the other drawer" if task.place_target == "other_drawer"
                 else f"the {display_name(task.place_target)}")
        subtasks.append((f"place the {display_name(target)} "
                         f"{task.place_relation} {where}", target))
    else:
        subtasks.append((f"take the {display_name(target)} out", target))
    visible = target in scene
    steps = []
    if visible and not placed:
        last = opened[-1] if opened else ""
        if task.place_target == "other_drawer":
            others = [d for d in drawers if d != last]
            place_target = others[0] if others else ""
        elif task.place_target:
            place_target = task.place_target
        else:
            place_target = "table"
        relation = task.place_relation or "on"
        if place_target == "table":
            # Beside the drawer it came from, else beside the nearest thing
            # in view with free table next to it.
            obj = scene.get(target)
            references = ([last] if last in scene else []) + sorted(
                (n for n in scene.names() if n != target),
                key=lambda n: float(np.linalg.norm(scene.get(n).xy
                                                   - obj.xy)))
            placed_step = None
            for reference in references:
                side = free_side(scene, target, reference)
                if side is not None:
                    placed_step = make_action("pick_place", target,
                                              reference, side)
                    break
            steps.append(Step(placed_step or make_action(
                "pick_place", target, "table", "on"),
                f"the {display_name(target)} is found; take it out onto "
                f"the table"))
        elif place_target:
            steps.append(Step(make_action("pick_place", target,
                                          place_target, relation),
                              f"the {display_name(target)} is found; place "
                              f"it as asked"))
    elif not visible:
        for drawer in drawers:
            if drawer not in opened:
                steps.append(Step(make_action("open", drawer),
                                  f"the {display_name(target)} is not in "
                                  f"view; the {display_name(drawer)} is not "
                                  f"yet searched", "explore"))
    complete = visible and placed
    completed = tuple(d for d, _ in subtasks[:(2 if complete else
                                                1 if visible else 0)])
    pending = tuple(d for d, _ in subtasks[len(completed):])
    opened_text = ", ".join(display_name(d) for d in opened) or "none"
    analysis = (f"Searching for the {display_name(target)}. Drawers opened "
                f"so far: {opened_text}; "
                f"the target is {'in view' if visible else 'not in view'}.")
    return TaskState(
        complete=complete, subtasks=tuple(subtasks), completed=completed,
        pending=pending,
        ordering_dependencies=(f"open the drawer that holds the "
                               f"{display_name(target)} before taking it "
                               f"out",),
        plan_in_advance=False, steps=tuple(steps),
        remaining_steps=0 if complete else (1 if visible else 2),
        relevant_objects=tuple([target] if visible else []) + tuple(drawers),
        valid_objects=tuple(dict.fromkeys(
            [s.action.track_object for s in steps])),
        phase="complete" if complete else
        ("retrieve" if visible else "explore"),
        dependency_analysis=analysis, missing=() if visible else (target,),
        coupling_reason="what to do next depends on what the drawers hold")


# Where a part taken out of the receptacle goes: beside the receptacle's
# ends (the assembly's board is long along y), never in front of it, the
# far edge of the robot's reach, nor behind it, where the parts wait.
TAKE_OUT_SIDES = ("left_of", "right_of")


def taken_out(history, part: str) -> bool:
    """Whether `part` was taken out to the table before (a pick_place of
    it in the history: the assembly's only one)."""
    return any(a.verb == "pick_place" and a.track_object == part
               for a in history)


def _take_out_step(scene, part, receptacle, history) -> Step | None:
    """The step that takes `part` out of `receptacle` to free table, when
    the scene shows it over the receptacle and it was not taken out before
    (once: a part that is still over it after that goes in from there)."""
    obj, board = scene.get(part), scene.get(receptacle)
    if obj is None or board is None or not np.all(np.isfinite(
            obj.position_W)) or not footprint_contains(board, obj.xy):
        return None
    if taken_out(history, part):
        return None
    # The free side nearest the part: the shortest carry, not over the
    # other holes.
    nearest = sorted(TAKE_OUT_SIDES, key=lambda r: float(np.dot(
        SIDE_DIRECTIONS[r], board.xy - obj.xy)))
    side = next((r for r in nearest if free_side(
        scene, part, receptacle, relations=(r,)) is not None), None)
    if side is None:
        return None
    return Step(make_action("pick_place", part, receptacle, side),
                f"the {display_name(part)} is over the "
                f"{display_name(receptacle)} but not in (jammed or not "
                f"seated) and hides its hole; it comes out to free table "
                f"{_SIDE_WORDS[side]} the {display_name(receptacle)} first",
                "clear")


def _assembly_state(task: AssemblyTask, scene: SceneGraph, history):
    inserted = set(_history_objects(history, "insert"))
    order = list(task.order)
    done = 0
    while done < len(order) and order[done] in inserted:
        done += 1
    subtasks = tuple((f"insert the {display_name(p)} into the "
                      f"{display_name(task.receptacle)}", p) for p in order)
    steps = []
    if done < len(order):
        # The only valid step while the part hides its hole: candidates of
        # an insertion would compete with it in the ranking.
        take_out = _take_out_step(scene, order[done], task.receptacle,
                                  history)
        steps.append(take_out or Step(
            make_action("insert", order[done], task.receptacle, "in"),
            f"the parts before the {display_name(order[done])} are in; it "
            f"is next in the order"))
    dependencies = tuple(f"{subtasks[i - 1][0]} before {subtasks[i][0]}"
                         for i in range(max(done, 1), len(order)))
    return TaskState(
        complete=done == len(order), subtasks=subtasks,
        completed=tuple(d for d, _ in subtasks[:done]),
        pending=tuple(d for d, _ in subtasks[done:]),
        ordering_dependencies=dependencies, plan_in_advance=True,
        steps=tuple(steps), remaining_steps=len(order) - done
        + sum(s.kind == "clear" for s in steps),
        relevant_objects=tuple(order) + (task.receptacle,),
        valid_objects=tuple(s.action.track_object for s in steps),
        phase="complete" if done == len(order) else
        f"inserting part {done + 1} of {len(order)}",
        dependency_analysis=f"Insertion order: "
                            f"{', '.join(display_name(p) for p in order)}; "
                            f"{done} inserted so far (from the steps "
                            f"executed).",
        coupling_reason="later parts sit over or beside earlier ones")


def _executed(history, action) -> bool:
    return any(a.verb == action.verb and a.track_object == action.track_object
               and a.target == action.target for a in history)


# A hung mug's bottom is about 10 cm above the table (the rack's arm is at
# 20 cm). A mug standing on the table whose foot the camera cannot see (the
# rack's base in front of it) shows its lowest visible point 1-2 cm up with
# nothing under it in view, which a 1 cm rule took for hanging (hang_mug
# seed 3, 2026-12-17); lying on its side it shows at most its radius, 3.5 cm.
HANG_MIN_BOTTOM_M = 0.05


def _hangs_on(obj, rack) -> bool:
    """A mug is clearly off the table (its bottom at least
    HANG_MIN_BOTTOM_M up) and beside (under or on) the rack's arm."""
    if rack is None or not np.all(np.isfinite(obj.position_W)) or not \
            np.all(np.isfinite(rack.position_W)):
        return False
    reach = float(np.nanmax(rack.size[:2]) / 2 + np.nanmax(obj.size[:2]))
    return (obj.support != SUPPORT_TABLE
            and obj.bottom_z >= HANG_MIN_BOTTOM_M
            and float(np.linalg.norm(obj.xy - rack.xy)) <= reach)


def relation_shown(action, obj, scene: SceneGraph) -> bool | None:
    """Whether `scene` shows the relation an action on one of NovaFlow's
    objects asks for (`obj` is its perceived track object): hanging on the
    rack, or resting on or in a target; None when the image cannot show it
    (a pour)."""
    target = scene.get(action.target) if action.target else None
    if action.verb == "hang":
        return _hangs_on(obj, target)
    if action.verb == "pick_place" and action.relation in ("on", "in"):
        return obj.support == action.target
    return None


def _single_done(action, obj, scene: SceneGraph, history) -> bool:
    target = scene.get(action.target) if action.target else None
    if action.verb == "hang":
        return obj is not None and relation_shown(action, obj, scene)
    if action.verb in ("pour", "open", "close"):
        # No single image shows a pour, nor how far a drawer runs on its
        # slide without a model of the cabinet: done once executed (the
        # step's verification judged it: the can set down where the video
        # put it, the drawer's front come out).
        return obj is not None and _executed(history, action)
    if obj is None:
        # Put into a closed box: it went in where no camera sees it.
        return (action.relation == "in" and target is not None
                and target.kind == OBJECT_KIND and _executed(history, action))
    if not action.target:
        return False
    relation = action.relation or "on"
    return obj.support == action.target and obj.relation == relation


def _single_state(task: SingleActionTask, scene: SceneGraph, history):
    action = task.action
    obj = scene.get(action.track_object)
    done = _single_done(action, obj, scene, history)
    description = action.text
    steps = ()
    if not done and obj is not None:
        try:
            step_action = make_action(action.verb, action.track_object,
                                      action.target, action.relation)
        except ValueError:
            step_action = action
        steps = (Step(step_action, "the sub-goal is not yet done"),)
    return TaskState(
        complete=done, subtasks=((description, action.track_object),),
        completed=(description,) if done else (),
        pending=() if done else (description,),
        ordering_dependencies=(), plan_in_advance=True, steps=steps,
        remaining_steps=0 if done else 1,
        relevant_objects=tuple(n for n in (action.track_object,
                                           action.target) if n in scene),
        valid_objects=tuple(s.action.track_object for s in steps),
        phase="complete" if done else "one step",
        dependency_analysis="one sub-goal",
        missing=() if obj is not None else (action.track_object,))


def task_state(task, scene: SceneGraph, history=(),
               drawers=DEFAULT_DRAWERS, tight=None) -> TaskState:
    """The state of `task` in `scene` after `history` (see the module
    docstring). `tight` is (colours, tolerance m) of the containers that
    are a tight fit: a block in one counts only seated (`seated`)."""
    history = tuple(history)
    if isinstance(task, StackTask):
        return _stack_state(task, scene, history)
    if isinstance(task, SortTask):
        return _sort_state(task, scene, history, tight)
    if isinstance(task, SearchTask):
        return _search_state(task, scene, history, tuple(drawers))
    if isinstance(task, AssemblyTask):
        return _assembly_state(task, scene, history)
    if isinstance(task, SingleActionTask):
        return _single_state(task, scene, history)
    raise TypeError(f"task_state: unknown task {task!r}")
