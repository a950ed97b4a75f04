"""A small grammar for sub-goal sentences, and object-name matching.

Object names are model instance names such as `block_red` or `bin_yellow`;
people write "the red block" or "yellow bin". `resolve_object_name` maps a
phrase to the one known name whose words it contains. `parse_action_text`
reads the sentences this project's planners and users write:

    put|place|move|stack the <object> on|onto|on top of|in|into|inside|
        next to|beside|left of|right of|in front of|behind the <target>
    push|poke|nudge the <object> [toward|towards|to|onto|into the <target>]
    pick up|lift the <object>
    open|close the <object>
    hang the <object> on|onto|over the <target>
    water the <target> with|using the <object>
    pour [water] over|on|onto|into the <target> with|using the <object>
    pick up|lift the <object> and pour [water] over|on|onto|into the
        <target>

It raises ActionParseError naming the sentence and what was not understood.
"""

import re

from novaplan_drake.types import Action


class ActionParseError(ValueError):
    """A sentence or object phrase this grammar cannot read."""


_WORD_SYNONYMS = {"cube": "block", "blocks": "block", "cubes": "block",
                  "container": "bin", "box": "bin", "basket": "bin",
                  "bins": "bin", "grey": "gray"}
_STOP_WORDS = {"the", "a", "an", "of", "top"}

_RELATIONS = [
    ("on top of", "on"), ("onto", "on"), ("on", "on"),
    ("into", "in"), ("inside", "in"), ("in", "in"),
    ("next to", "beside"), ("beside", "beside"),
    ("to the left of", "left_of"), ("left of", "left_of"),
    ("to the right of", "right_of"), ("right of", "right_of"),
    ("in front of", "in_front_of"), ("behind", "behind"),
    ("toward", "toward"), ("towards", "toward"), ("to", "toward"),
]
_PLACE_VERBS = ("put", "place", "move", "stack", "set", "insert", "drop")
_PUSH_VERBS = ("push", "poke", "nudge", "slide")
_OTHER_VERBS = ("pick up", "open", "close", "hang", "water", "pour")


def _words(phrase: str) -> list[str]:
    words = re.findall(r"[a-z0-9]+", phrase.lower().replace("_", " "))
    return [_WORD_SYNONYMS.get(w, w) for w in words if w not in _STOP_WORDS]


def resolve_object_name(phrase: str, object_names) -> str:
    """The object name whose words all appear in `phrase` (most specific)."""
    phrase_words = set(_words(phrase))
    if not phrase_words:
        raise ActionParseError(f"empty object phrase {phrase!r}")
    matches = []
    for name in object_names:
        name_words = set(_words(name))
        if name_words and name_words <= phrase_words:
            matches.append((len(name_words), name))
        elif phrase_words <= name_words:
            matches.append((len(phrase_words) - 0.5, name))
    if not matches:
        raise ActionParseError(
            f"no known object matches {phrase!r}; known objects: "
            f"{sorted(object_names)}")
    matches.sort(reverse=True)
    if len(matches) > 1 and matches[0][0] == matches[1][0]:
        raise ActionParseError(
            f"{phrase!r} is ambiguous: it matches {matches[0][1]} and "
            f"{matches[1][1]}")
    return matches[0][1]


_POUR_FORMS = (
    re.compile(r"^water (?:the )?(?P<target>.+?) (?:with|using) "
               r"(?P<object>.+)$"),
    re.compile(r"^pour(?: water)? (?:over|on|onto|into) (?:the )?"
               r"(?P<target>.+?) (?:with|using) (?P<object>.+)$"),
    re.compile(r"^(?:pick up|lift|take|grasp) (?P<object>.+?) and pour"
               r"(?: water)? (?:over|on|onto|into) (?P<target>.+)$"),
)


def parse_action_text(text: str, object_names) -> Action:
    """Reads a sub-goal sentence into an Action with structured fields."""
    sentence = " ".join(text.strip().rstrip(".").lower().split())
    if not sentence:
        raise ActionParseError("empty action text")
    for form in _POUR_FORMS:
        match = form.match(sentence)
        if match:
            name = resolve_object_name(match.group("object"), object_names)
            target = resolve_object_name(match.group("target"),
                                         object_names)
            return Action(text=text, track_object=name, verb="pour",
                          object=name, target=target, relation="over")
    match = re.match(r"^hang (?P<object>.+?) (?:on|onto|over|from) "
                     r"(?P<target>.+)$", sentence)
    if match:
        name = resolve_object_name(match.group("object"), object_names)
        target = resolve_object_name(match.group("target"), object_names)
        return Action(text=text, track_object=name, verb="hang",
                      object=name, target=target, relation="on")
    match = re.match(r"^(pick up|lift|pick|grasp|grab)\s+(.+)$", sentence)
    if match:
        name = resolve_object_name(match.group(2), object_names)
        return Action(text=text, track_object=name, verb="lift",
                      object=name)
    match = re.match(r"^(open|close)\s+(.+)$", sentence)
    if match:
        name = resolve_object_name(match.group(2), object_names)
        return Action(text=text, track_object=name, verb=match.group(1),
                      object=name)
    first = sentence.split(" ", 1)[0]
    if first in _PLACE_VERBS or first in _PUSH_VERBS:
        rest = sentence[len(first):].strip()
        for phrase, relation in _RELATIONS:
            found = re.search(rf"\s{re.escape(phrase)}\s", f" {rest} ")
            if found is None:
                continue
            start = found.start()
            object_phrase = rest[:start].strip()
            target_phrase = rest[start + len(phrase) + 1:].strip()
            if not object_phrase or not target_phrase:
                continue
            name = resolve_object_name(object_phrase, object_names)
            target = resolve_object_name(target_phrase, object_names)
            verb = "push" if first in _PUSH_VERBS else "pick_place"
            return Action(text=text, track_object=name, verb=verb,
                          object=name, target=target, relation=relation)
        if first in _PUSH_VERBS:
            name = resolve_object_name(rest, object_names)
            return Action(text=text, track_object=name, verb="push",
                          object=name)
        raise ActionParseError(
            f"cannot find where to put the object in {text!r}: expected "
            f"'{first} the <object> on/in/next to ... the <target>'")
    raise ActionParseError(
        f"cannot read {text!r}: it should start with one of "
        f"{_PLACE_VERBS + _PUSH_VERBS + _OTHER_VERBS}")
