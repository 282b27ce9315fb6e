"""SimVRS skills and their natural-language paraphrases.

A *task* is the structured form stored in a clip's ``task`` field, e.g. ``{"skill": "move",
"direction": "left"}``, ``{"skill": "gripper", "action": "close"}``, ``{"skill": "reach",
"object": "red cube"}`` or ``{"skill": "push", "object": "blue sphere", "direction": "forward"}``.
:func:`sample_instruction` turns one into text with a randomly chosen paraphrase. Directions are in
the robot's base frame: forward = away from the robot base, left = the robot's left.

:func:`parse_instruction` is the inverse (text → task, for clip folders whose records carry no
``task``), built from :func:`paraphrases` itself; :func:`intent_key` names what an instruction asks
for (skill + direction / object / action), whatever its phrasing.

Generator version 2 adds speed and distance words to moves (``"speed": "slow"``, ``"distance":
"short"`` in the task), a two-phase skill ``reach_lift`` (reach an object, then lift the arm) and a
held-out phrasing set: verbs, paraphrases and modifier words that only test clips use (``heldout=True``),
so a test can tell wording that generalises from templates that were memorised.
"""

from __future__ import annotations

import functools
import itertools
import re
from typing import Any

import numpy as np

SKILLS = ("move", "gripper", "reach", "push", "reach_lift")

# Direction phrasings: (adverb, "to the X"-style phrase).
_DIR_WORDS: dict[str, tuple[str, str]] = {
    "left": ("left", "to the left"),
    "right": ("right", "to the right"),
    "forward": ("forward", "away from the robot"),
    "backward": ("backward", "back toward the robot"),
    "up": ("up", "upward"),
    "down": ("down", "downward"),
}

MOVE_TEMPLATES = (
    "move the {ee} {adv}",
    "shift the arm {phrase}",
    "move the end effector {phrase}",
    "slide the {ee} {adv}",
    "go {adv}",
    "translate the {ee} {adv}",
)
# Extra phrasings that only read well for vertical motion.
VERTICAL_TEMPLATES = {
    "up": ("raise the {ee}", "lift the arm up"),
    "down": ("lower the {ee}", "bring the arm down"),
}
GRIPPER_TEMPLATES = {
    "open": ("open the {ee}", "release the {ee}", "open the fingers", "spread the {ee} open"),
    "close": ("close the {ee}", "shut the {ee}", "close the fingers", "squeeze the {ee} closed"),
}
REACH_TEMPLATES = (
    "reach the {obj}",
    "reach for the {obj}",
    "move the {ee} toward the {obj}",
    "go to the {obj}",
    "approach the {obj}",
)
PUSH_TEMPLATES = (
    "push the {obj} {adv}",
    "push the {obj} {phrase}",
    "shove the {obj} {adv}",
    "nudge the {obj} {phrase}",
    "slide the {obj} {adv}",
)

REACH_LIFT_TEMPLATES = (
    "reach the {obj}, then lift the arm",
    "go to the {obj} and then raise the {ee}",
    "move above the {obj}, then go up",
    "reach for the {obj} and lift up afterwards",
)
# Move modifiers (version 2): speed and distance words; "normal" / "medium" say nothing.
SPEEDS = ("slow", "normal", "fast")
DISTANCES = ("short", "medium", "long")
SPEED_WORDS = {"slow": ("slowly", "at a slow pace", "gently"), "fast": ("quickly", "fast", "rapidly")}
DISTANCE_WORDS = {
    "short": ("a little", "slightly", "a bit"),
    "long": ("all the way", "as far as it can go", "all the way to the edge"),
}
# The held-out phrasing set: never used in train or val clips.
HELDOUT_TEMPLATES: dict[str, Any] = {
    "move": (
        "drift the {ee} {adv}",
        "carry the {ee} {phrase}",
        "guide the arm {phrase}",
        "steer the {ee} {adv}",
    ),
    "gripper": {
        "open": ("unclench the {ee}", "let the fingers part"),
        "close": ("clench the {ee}", "pinch the fingers together"),
    },
    "reach": ("head over to the {obj}", "bring the {ee} over the {obj}", "hover above the {obj}"),
    "push": ("press the {obj} {adv}", "drive the {obj} {phrase}", "bump the {obj} {adv}"),
    "reach_lift": ("hover over the {obj}, afterwards rise", "head to the {obj} and then elevate the {ee}"),
}
HELDOUT_SPEED_WORDS = {"slow": ("unhurriedly", "with care"), "fast": ("briskly", "swiftly")}
HELDOUT_DISTANCE_WORDS = {
    "short": ("just a touch", "barely"),
    "long": ("to the very limit", "as far as possible"),
}


def paraphrases(task: dict[str, Any], bimanual: bool = False, heldout: bool = False) -> list[str]:
    """Every phrasing of ``task`` (the sampler picks one); ``bimanual`` uses plural nouns; ``heldout``
    gives the held-out set instead (verbs and modifier words no training clip uses)."""
    base = _heldout_bases(task, bimanual) if heldout else _template_bases(task, bimanual)
    if task.get("skill") != "move" or not ({"speed", "distance"} & set(task)):
        return base
    speed_words = HELDOUT_SPEED_WORDS if heldout else SPEED_WORDS
    dist_words = HELDOUT_DISTANCE_WORDS if heldout else DISTANCE_WORDS
    speeds = speed_words.get(str(task.get("speed")), ("",))
    dists = dist_words.get(str(task.get("distance")), ("",))
    return [" ".join(w for w in (b, d, v) if w) for b in base for d in dists for v in speeds]


def phrasing_sets(instruction: str, task: dict[str, Any] | None) -> tuple[list[str], list[str]] | None:
    """Every in-template and every held-out phrasing of ``task`` in the instruction's own form (single
    or bimanual nouns): the same intent in both wordings, for measuring what held-out wording keeps on
    the same clips. None when the task is unknown or the instruction is in neither set (not a SimVRS
    template: then another wording could change what it says)."""
    if not task:
        return None
    try:
        for bimanual in (False, True):
            sets = paraphrases(task, bimanual), paraphrases(task, bimanual, heldout=True)
            if instruction in sets[0] or instruction in sets[1]:
                return sets
    except (ValueError, KeyError):
        pass
    return None


def _heldout_bases(task: dict[str, Any], bimanual: bool) -> list[str]:
    ee = "grippers" if bimanual else "gripper"
    skill = task.get("skill")
    if skill == "gripper":
        return [t.format(ee=ee) for t in HELDOUT_TEMPLATES["gripper"][task["action"]]]
    if skill not in HELDOUT_TEMPLATES:
        raise ValueError(f"unknown skill {skill!r} (expected one of {', '.join(SKILLS)})")
    adv, phrase = _dir_words(task) if skill in ("move", "push") else ("", "")
    out = [t.format(ee=ee, adv=adv, phrase=phrase, obj=task.get("object")) for t in HELDOUT_TEMPLATES[skill]]
    return [s.replace("the arm", "both arms") for s in out] if bimanual else out


def _template_bases(task: dict[str, Any], bimanual: bool) -> list[str]:
    ee = "grippers" if bimanual else "gripper"
    skill = task.get("skill")
    if skill == "move":
        adv, phrase = _dir_words(task)
        extra = VERTICAL_TEMPLATES.get(task["direction"], ())
        out = [t.format(ee=ee, adv=adv, phrase=phrase) for t in (*MOVE_TEMPLATES, *extra)]
        if bimanual:
            out = [
                s.replace("the arm", "both arms").replace("the end effector", "the end effectors")
                for s in out
            ]
        return out
    if skill == "gripper":
        if task.get("action") not in GRIPPER_TEMPLATES:
            raise ValueError(f"gripper task needs action open/close, got {task.get('action')!r}")
        return [t.format(ee=ee) for t in GRIPPER_TEMPLATES[task["action"]]]
    if skill == "reach":
        return [t.format(ee=ee, obj=task["object"]) for t in REACH_TEMPLATES]
    if skill == "push":
        adv, phrase = _dir_words(task)
        return [t.format(obj=task["object"], adv=adv, phrase=phrase) for t in PUSH_TEMPLATES]
    if skill == "reach_lift":
        return [t.format(ee=ee, obj=task["object"]) for t in REACH_LIFT_TEMPLATES]
    raise ValueError(f"unknown skill {skill!r} (expected one of {', '.join(SKILLS)})")


def _dir_words(task: dict[str, Any]) -> tuple[str, str]:
    d = task.get("direction")
    if d not in _DIR_WORDS:
        raise ValueError(f"unknown direction {d!r} (expected one of {', '.join(_DIR_WORDS)})")
    return _DIR_WORDS[d]


def sample_instruction(
    rng: np.random.Generator, task: dict[str, Any], bimanual: bool = False, heldout: bool = False
) -> str:
    """One paraphrase of ``task`` (of the held-out set with ``heldout``), chosen uniformly."""
    options = paraphrases(task, bimanual, heldout)
    return options[int(rng.integers(len(options)))]


# An object is named by two words, colour and shape (scene.ObjectSpec.name: "red cube").
OBJECT_PATTERN = r"[a-z]+ [a-z]+"
_OBJECT = "OBJECTNAME"  # stands for the object while the templates are turned into patterns
INTENT_FIELDS = ("object", "direction", "action")


@functools.cache
def _inverse_patterns() -> tuple[tuple[re.Pattern[str], tuple[tuple[str, str], ...]], ...]:
    """(full-match pattern, task items) for every phrasing of every task, single- and bimanual."""
    tasks: list[dict[str, Any]] = [{"skill": "move", "direction": d} for d in _DIR_WORDS]
    tasks += [{"skill": "gripper", "action": a} for a in GRIPPER_TEMPLATES]
    tasks += [{"skill": "reach", "object": _OBJECT}, {"skill": "reach_lift", "object": _OBJECT}]
    tasks += [{"skill": "push", "object": _OBJECT, "direction": d} for d in _DIR_WORDS]
    out = []
    for task in tasks:
        for bimanual, heldout in itertools.product((False, True), (False, True)):
            for text in paraphrases(task, bimanual, heldout):
                pattern = re.escape(text).replace(_OBJECT, f"(?P<obj>{OBJECT_PATTERN})")
                out.append((re.compile(pattern), tuple(sorted(task.items()))))
    return tuple(out)


_MODIFIERS = sorted(
    (
        (key, value, word)
        for key, tables in (
            ("speed", (SPEED_WORDS, HELDOUT_SPEED_WORDS)),
            ("distance", (DISTANCE_WORDS, HELDOUT_DISTANCE_WORDS)),
        )
        for table in tables
        for value, words in table.items()
        for word in words
    ),
    key=lambda m: -len(m[2]),
)  # longest first, so "all the way to the edge" is read before "all the way"


def parse_instruction(text: str) -> dict[str, Any] | None:
    """The task whose paraphrases include ``text`` (case, spacing and a final full stop ignored);
    None when no template fits or two different tasks would (never a guess). Trailing speed and
    distance words are read off a move first."""
    norm = " ".join(text.lower().strip().rstrip(".").split())
    mods: dict[str, str] = {}
    for _ in range(2):
        for key, value, word in _MODIFIERS:
            if key not in mods and norm.endswith(" " + word):
                norm, mods[key] = norm[: -len(word) - 1], value
                break
    found: list[dict[str, Any]] = []
    for pattern, items in _inverse_patterns():
        m = pattern.fullmatch(norm)
        if m is None:
            continue
        task = dict(items)
        if "object" in task:
            task["object"] = m["obj"]
        if mods and task["skill"] != "move":
            continue
        task.update(mods)
        if task not in found:
            found.append(task)
    return found[0] if len(found) == 1 else None


def canonical_task(task: dict[str, Any] | None) -> dict[str, Any] | None:
    """``task`` without the modifier values that say nothing (speed ``normal``, distance ``medium``),
    which is what :func:`parse_instruction` reads back from a text."""
    if task is None:
        return None
    silent = {("speed", "normal"), ("distance", "medium")}
    return {k: v for k, v in task.items() if (k, v) not in silent}


def intent_key(task: dict[str, Any] | None, instruction: str = "") -> str:
    """``skill:object:direction:action`` (the fields the task has), e.g. ``push:red cube:left``;
    without a task, the normalised instruction text itself (``text:...``)."""
    if not task or "skill" not in task:
        return "text:" + " ".join(instruction.lower().split())
    return ":".join([str(task["skill"]), *(str(task[k]) for k in INTENT_FIELDS if k in task)])


def instruction_type(task: dict[str, Any] | None) -> str:
    """The skill of ``task`` (``move``, ``reach``, ``push``, ``gripper``), ``other`` without one."""
    skill = (task or {}).get("skill")
    return str(skill) if skill in SKILLS else "other"
