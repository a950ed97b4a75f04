"""The task instructions the embedded VLM understands: a small grammar.

A remote VLM reads any instruction; the embedded reasoner reads the
benchmark's (shared/facts/tasks.md) in the forms below, and raises
`InstructionParseError` naming what it could not read and listing these
forms for anything else. Matching ignores case, extra spaces, a final
period, "colour"/"color", "cube"/"block" and "container"/"bin"/"box".
<c> is a palette colour (red, orange, yellow, green, blue, purple; violet is
purple); lists are separated by commas, "and", "then" or "followed by".

Stacking (-> StackTask, order bottom to top, names block_<c>):
    stack the blocks: <c> at the bottom, then <c>, <c>[,] and <c> [on top]
    [build a tower|stack] with <c> at the bottom, then <c>, ...
    stack the <c>, <c>, ... and <c> blocks [in (that|this) order]
        [from (the) bottom [to (the) top] | from (the) top [to (the) bottom]]
        (the listed order is bottom to top unless "from the top" is said)
    stack the <c> block on the <c> block, [then] the <c> block on the <c>
        block, ...    (clauses after the first may drop the verb; they must
        chain into one tower)

Colour sorting (-> SortTask: every block into the bin of its colour):
    put each block into the container of the matching color
        (NovaPlan's goal string; also "every block", "all (of) the blocks",
        "in"/"into", "the same color", "bins"/"containers")
    sort the blocks [by color] into the [matching] bins [by color]

Search in drawers (-> SearchTask):
    (find|search for|look for|retrieve|get) the <object> [(that is)
        hidden] in [one of] the drawer(s) [and (put|place) it <rel> the
        <target>]
    open the drawer(s) (and|to) (find|retrieve|get) the [hidden] <object>
        [and (put|place) it <rel> the <target>]
    search the drawers for the <object> [and (put|place) it ...]
    <rel>: on, on top of, onto, in, into, inside; <target>: "other drawer"
    (the drawer it was not found in), "table", or an object phrase.

Assembly in order (-> AssemblyTask, names <noun>_<c> such as peg_yellow):
    insert the <part>, [then] the <part>, ... and [then] the <part> into
        the <receptacle> [in (that|this) order]
    insert the parts into the <receptacle> in (this|that|the following)
        order: <part>, <part>, ... and <part>
    assemble the <receptacle>: <part>, then <part>, ...
    pick up the <c> object and insert it    (FMB's single-step template)

One drawer (-> SingleActionTask, NovaFlow's drawer opening):
    (open|close) the (left|right) drawer

One sub-goal (-> SingleActionTask): any sentence of
novaplan_drake.language.parse_action_text ("put the red block on the blue
block", NovaFlow's "hang the red mug on the blue rack", "put the green cup
on the yellow saucer", "insert the yellow block into the purple box",
"water the plant with the blue watering can"), resolved against the
catalogue names.
"""

import dataclasses as dc
import re

from novaplan_drake.language import ActionParseError, parse_action_text
from novaplan_drake.types import Action

COLOURS = ("red", "orange", "yellow", "green", "blue", "purple")
_COLOUR_SYNONYMS = {"violet": "purple"}
_WORD_SYNONYMS = {"colour": "color", "colours": "colors", "cube": "block",
                  "cubes": "blocks", "containers": "bins",
                  "container": "bin", "boxes": "bins", "box": "bin",
                  "grey": "gray", "violet": "purple"}

ACCEPTED_FORMS = (
    "stack the blocks: red at the bottom, then green, blue and yellow",
    "stack the red, green, blue and yellow blocks in that order from the "
    "bottom",
    "stack the green block on the red block, then the blue block on the "
    "green block",
    "put each block into the container of the matching color",
    "find the blue block hidden in one of the drawers and place it on top "
    "of the other drawer",
    "insert the yellow peg, then the purple u, the blue u and the green "
    "bridge into the red board",
    "put the red block on the blue block (one sub-goal)",
)


class InstructionParseError(ValueError):
    """An instruction outside the embedded reasoner's grammar."""

    def __init__(self, instruction: str, problem: str):
        self.instruction = instruction
        self.problem = problem
        forms = "; ".join(f'"{f}"' for f in ACCEPTED_FORMS)
        super().__init__(f"cannot parse the instruction {instruction!r}: "
                         f"{problem}. Accepted forms, e.g.: {forms}")


@dc.dataclass(frozen=True)
class StackTask:
    """Stack blocks into one tower; `order` is bottom to top."""

    order: tuple
    kind: str = "stack"

    @property
    def objects(self) -> tuple:
        return self.order


@dc.dataclass(frozen=True)
class SortTask:
    """Put every block into the bin of its colour."""

    item_kind: str = "block"
    container_kind: str = "bin"
    kind: str = "sort"

    @property
    def objects(self) -> tuple:
        return ()


@dc.dataclass(frozen=True)
class SearchTask:
    """Find `target` hidden in drawers, then optionally place it."""

    target: str  # a catalogue name, e.g. block_blue
    container_kind: str = "drawer"
    place_relation: str = ""  # on | in | "" (just retrieve it)
    place_target: str = ""  # "other_drawer", "table" or an object name
    kind: str = "search"

    @property
    def objects(self) -> tuple:
        return (self.target,)


@dc.dataclass(frozen=True)
class AssemblyTask:
    """Insert parts into a receptacle in `order`."""

    order: tuple
    receptacle: str = "board"
    kind: str = "assembly"

    @property
    def objects(self) -> tuple:
        return self.order


@dc.dataclass(frozen=True)
class SingleActionTask:
    """One sub-goal, e.g. "put the red block on the blue block"."""

    action: Action
    kind: str = "single"

    @property
    def objects(self) -> tuple:
        return tuple(n for n in (self.action.track_object,
                                 self.action.target) if n)


Task = StackTask | SortTask | SearchTask | AssemblyTask | SingleActionTask


def normalise(instruction: str) -> str:
    """Lower case, single spaces, no final period, synonyms mapped."""
    text = instruction.strip().lower()
    text = re.sub(r"[.!]+$", "", text)
    text = text.replace("-", " ").replace("\u2019", "'")
    text = re.sub(r"\s*([,:;])\s*", r"\1 ", text)
    text = re.sub(r"[a-z]+", lambda m: _WORD_SYNONYMS.get(m.group(0),
                                                          m.group(0)), text)
    return " ".join(text.split())


def _colour(word: str, instruction: str) -> str:
    word = _COLOUR_SYNONYMS.get(word, word)
    if word not in COLOURS:
        raise InstructionParseError(
            instruction, f"{word!r} is not a colour of the palette "
                         f"{list(COLOURS)}")
    return word


_LIST_SPLIT = re.compile(r"\s*(?:,\s*(?:and\s+)?(?:then\s+)?|\s+and\s+then\s+"
                         r"|\s+and\s+|\s+then\s+|\s+followed by\s+|;\s*)\s*")


def _split_list(text: str) -> list:
    items = [item.strip() for item in _LIST_SPLIT.split(text.strip())]
    return [item for item in items if item]


def _colour_item(item: str, instruction: str) -> str:
    words = [w for w in item.split()
             if w not in ("the", "a", "block", "blocks", "one")]
    if len(words) != 1:
        raise InstructionParseError(
            instruction, f"expected one colour in {item!r}")
    return _colour(words[0], instruction)


def _unique(order: list, instruction: str) -> tuple:
    if len(set(order)) != len(order):
        raise InstructionParseError(
            instruction, f"a colour appears twice in the order {order}")
    if len(order) < 2:
        raise InstructionParseError(
            instruction, "a stack needs at least two blocks")
    return tuple(order)


def _blocks(colours) -> tuple:
    return tuple(f"block_{c}" for c in colours)


# ----- stacking -----------------------------------------------------------

_STACK_BOTTOM_FIRST = re.compile(
    r"^(?:stack|build (?:a )?(?:tower|stack))(?: of)?(?: the)?"
    r"(?: (?:four|three|two|\d+))?(?: blocks)?(?: with)?\s*[:,]?\s*"
    r"(?:the )?(?P<first>\w+)(?: block)? (?:at|on) the bottom\s*,?\s*"
    r"(?:then|followed by|and then|next)\s+(?P<rest>.+?)"
    r"(?:\s*,?\s*(?:on top|at the top))?$")
_STACK_LIST = re.compile(
    r"^stack the (?P<list>.+?) blocks(?: in (?:that|this|the given) order)?"
    r"(?: from (?:the )?(?P<start>bottom|top)"
    r"(?: to (?:the )?(?:top|bottom))?)?$")
_STACK_CLAUSE = re.compile(
    r"^(?:(?:stack|put|place|set) )?the (?P<obj>\w+) block (?:on top of|"
    r"onto|on) the (?P<base>\w+) block$")


def _parse_stack(text: str, instruction: str):
    match = _STACK_BOTTOM_FIRST.match(text)
    if match:
        rest = re.sub(r"\s*,?\s*(?:on top|at the top)$", "",
                      match.group("rest"))
        order = [_colour(match.group("first"), instruction)]
        order += [_colour_item(i, instruction) for i in _split_list(rest)]
        return StackTask(_blocks(_unique(order, instruction)))
    match = _STACK_LIST.match(text)
    if match:
        order = [_colour_item(i, instruction)
                 for i in _split_list(match.group("list"))]
        if match.group("start") == "top":
            order.reverse()
        return StackTask(_blocks(_unique(order, instruction)))
    if text.startswith("stack") or re.match(
            r"^(?:put|place|set) the \w+ block on", text):
        clauses = [c.strip() for c in re.split(
            r"\s*(?:,\s*(?:and\s+)?(?:then\s+)?|;\s*|\s+and then\s+|"
            r"\s+then\s+|\s+and\s+)\s*", text) if c.strip()]
        pairs = []
        for clause in clauses:
            found = _STACK_CLAUSE.match(clause)
            if not found:
                if len(clauses) == 1:
                    return None  # Maybe a single sub-goal.
                raise InstructionParseError(
                    instruction, f"cannot read the stacking clause "
                                 f"{clause!r}; expected 'the <colour> block "
                                 f"on the <colour> block'")
            pairs.append((_colour(found.group("obj"), instruction),
                          _colour(found.group("base"), instruction)))
        if len(pairs) < 2:
            return None
        return StackTask(_blocks(_chain(pairs, instruction)))
    return None


def _chain(pairs, instruction) -> tuple:
    """The bottom-to-top order of (upper, lower) pairs forming one tower."""
    above = {}
    below = {}
    for upper, lower in pairs:
        if upper in below or lower in above:
            raise InstructionParseError(
                instruction, f"the clauses put two blocks on one block or "
                             f"one block on two ({upper} on {lower})")
        below[upper] = lower
        above[lower] = upper
    bottoms = [b for b in above if b not in below]
    if len(bottoms) != 1:
        raise InstructionParseError(
            instruction, "the clauses do not form a single tower")
    order = [bottoms[0]]
    while order[-1] in above:
        order.append(above[order[-1]])
        if len(order) > len(pairs) + 1:
            raise InstructionParseError(instruction,
                                        "the clauses form a cycle")
    if len(order) != len(pairs) + 1:
        raise InstructionParseError(
            instruction, "the clauses do not form a single tower")
    return _unique(order, instruction)


# ----- sorting ------------------------------------------------------------

_SORT = (
    re.compile(r"^(?:put|place|move|sort) (?:each|every|all(?: of)? the|the)"
               r" blocks? (?:in|into|inside|to) (?:the|its|their) "
               r"(?:matching(?: color(?:ed)?)? )?bins?"
               r"(?: (?:of|with) (?:the|its|their) "
               r"(?:matching|same) colors?)?$"),
    re.compile(r"^sort the blocks(?: by colors?)? into the "
               r"(?:matching )?bins(?: by colors?)?$"),
    re.compile(r"^sort (?:the|all(?: the)?) blocks by colors?$"),
)


def _parse_sort(text: str, instruction: str):
    if any(p.match(text) for p in _SORT):
        return SortTask()
    if re.search(r"\b(?:matching|same) colors?\b", text) or text.startswith(
            "sort"):
        raise InstructionParseError(
            instruction, "this looks like colour sorting, but not in a "
                         "known form such as 'Put each block into the "
                         "container of the matching color.'")
    return None


# ----- search -------------------------------------------------------------

_OBJECT = r"(?P<object>[\w ]+?)"
_PLACE = (r"(?: and (?:then )?(?:put|place|set|bring) it (?P<relation>on top"
          r" of|onto|on|into|inside|in) the (?P<target>[\w ]+?))?")
_SEARCH = (
    re.compile(r"^(?:find|search for|look for|retrieve|get) the " + _OBJECT
               + r"(?: that is)?(?: hidden)? (?:in|inside) (?:one of )?the "
               r"drawers?" + _PLACE + r"$"),
    re.compile(r"^open the drawers? (?:and|to) (?:find|retrieve|get|take "
               r"out) the (?:hidden )?" + _OBJECT + _PLACE + r"$"),
    re.compile(r"^search the drawers for the " + _OBJECT + _PLACE + r"$"),
)


def _object_name(phrase: str, instruction: str) -> str:
    """A catalogue-style name: <noun>_<colour>, or the noun alone."""
    words = [w for w in phrase.split() if w not in ("the", "a", "hidden")]
    colours = [_COLOUR_SYNONYMS.get(w, w) for w in words
               if _COLOUR_SYNONYMS.get(w, w) in COLOURS]
    nouns = [w for w in words if _COLOUR_SYNONYMS.get(w, w) not in COLOURS]
    if len(colours) > 1 or not (colours or nouns):
        raise InstructionParseError(
            instruction, f"cannot name one object in {phrase!r}")
    joined = " ".join(nouns)
    if joined in ("u", "u shaped block", "u shaped piece", "u block"):
        nouns = ["u"]
    # The last word is the noun; colours and other words qualify it:
    # "blue block" -> block_blue, "big red peg" -> peg_big_red.
    noun = nouns[-1] if nouns else "object"
    qualifiers = nouns[:-1] + colours
    return "_".join([noun] + qualifiers)


def _parse_search(text: str, instruction: str):
    for pattern in _SEARCH:
        match = pattern.match(text)
        if not match:
            continue
        target = _object_name(match.group("object"), instruction)
        relation, place = "", ""
        if match.group("relation"):
            relation = "in" if match.group("relation") in (
                "in", "into", "inside") else "on"
            phrase = match.group("target").strip()
            if phrase in ("other drawer", "other one", "second drawer"):
                place = "other_drawer"
            elif phrase in ("table", "table top"):
                place = "table"
            else:
                place = _object_name(phrase, instruction)
        return SearchTask(target=target, place_relation=relation,
                          place_target=place)
    if re.match(r"^(?:open|close) the (?:left|right) drawer$", text):
        return None  # One drawer to open or close: a single sub-goal.
    if "drawer" in text:
        raise InstructionParseError(
            instruction, "this mentions drawers, but is not a known search "
                         "form such as 'find the blue block hidden in one "
                         "of the drawers'")
    return None


# ----- assembly -----------------------------------------------------------

_ASSEMBLY = (
    re.compile(r"^insert the parts? (?:into|in) the (?P<receptacle>[\w ]+?)"
               r" in (?:this|that|the following) order\s*:\s*"
               r"(?P<list>.+)$"),
    re.compile(r"^(?:insert|put|place) (?P<list>the .+?) (?:into|in) the "
               r"(?P<receptacle>[\w ]+?)(?: in (?:that|this) order)?$"),
    re.compile(r"^assemble the (?P<receptacle>[\w ]+?)\s*:\s*"
               r"(?P<list>.+)$"),
)
_FMB_SINGLE = re.compile(r"^pick up the (?P<colour>\w+) object and insert "
                         r"it$")


def _parse_assembly(text: str, instruction: str):
    match = _FMB_SINGLE.match(text)
    if match:
        return AssemblyTask(order=(
            f"object_{_colour(match.group('colour'), instruction)}",))
    for pattern in _ASSEMBLY:
        match = pattern.match(text)
        if not match:
            continue
        items = _split_list(match.group("list"))
        if len(items) < 2 and pattern is _ASSEMBLY[1]:
            return None  # One object "into" something: a single sub-goal.
        order = tuple(_object_name(re.sub(r"^(?:the|last|first)\s+", "",
                                          item), instruction)
                      for item in items)
        if len(set(order)) != len(order):
            raise InstructionParseError(
                instruction, f"a part appears twice in the order {order}")
        return AssemblyTask(order=order, receptacle=_object_name(
            match.group("receptacle"), instruction))
    return None


# ----- entry point --------------------------------------------------------

def catalogue_names() -> list:
    """The names a single sub-goal may use: blocks and bins by colour, the
    cabinet's drawers, NovaFlow's objects (mug_<colour>, rack_<colour>,
    cup_, saucer_, box_, can_<colour> and the plant) and the table."""
    from novaplan_drake.backends.vlm.scene_graph import (
        BIN_COLOURS,
        OBJECT_NOUNS,
        UNCOLOURED_APPEARANCE,
    )
    from novaplan_drake.backends.vlm.task_state import DEFAULT_DRAWERS
    # "box" reads as "bin": a box only in the colours no bin has, so that
    # "the red box" stays the red bin (the twin maps a container name to
    # the scene's one container of that colour).
    objects = [f"{noun}_{c}" for noun in OBJECT_NOUNS
               if noun not in UNCOLOURED_APPEARANCE for c in COLOURS
               if not (noun == "box" and c in BIN_COLOURS)]
    return ([f"block_{c}" for c in COLOURS]
            + [f"bin_{c}" for c in BIN_COLOURS] + list(DEFAULT_DRAWERS)
            + objects + list(UNCOLOURED_APPEARANCE) + ["table"])


def parse_instruction(instruction: str, object_names=None) -> Task:
    """The task an instruction states, or InstructionParseError.

    `object_names` are the names a single sub-goal may refer to (default:
    the catalogue's blocks and bins).
    """
    if not isinstance(instruction, str) or not instruction.strip():
        raise InstructionParseError(str(instruction), "it is empty")
    text = normalise(instruction)
    for parser in (_parse_sort, _parse_search, _parse_stack,
                   _parse_assembly):
        task = parser(text, instruction)
        if task is not None:
            return task
    try:
        action = parse_action_text(instruction, object_names
                                   or catalogue_names())
    except ActionParseError as error:
        raise InstructionParseError(
            instruction, f"it is neither a benchmark task nor one sub-goal "
                         f"({error})") from None
    return SingleActionTask(action)
