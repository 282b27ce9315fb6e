"""SimVRS skills and their natural-language paraphrases.

A *task* is the structured form stored in a clip's ``task`` field, e.g. ``{"skill": "move",
"direction": "left"}``, ``{"skill": "gripper", "action": "close"}``, ``{"skill": "reach",
"object": "red cube"}`` or ``{"skill": "push", "object": "blue sphere", "direction": "forward"}``.
:func:`sample_instruction` turns one into text with a randomly chosen paraphrase. Directions are in
the robot's base frame: forward = away from the robot base, left = the robot's left.
"""

from __future__ import annotations

from typing import Any

import numpy as np

SKILLS = ("move", "gripper", "reach", "push")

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


def paraphrases(task: dict[str, Any], bimanual: bool = False) -> list[str]:
    """Every phrasing of ``task`` (the sampler picks one); ``bimanual`` uses plural nouns."""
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
    raise ValueError(f"unknown skill {skill!r} (expected one of {', '.join(SKILLS)})")


def _dir_words(task: dict[str, Any]) -> tuple[str, str]:
    d = task.get("direction")
    if d not in _DIR_WORDS:
        raise ValueError(f"unknown direction {d!r} (expected one of {', '.join(_DIR_WORDS)})")
    return _DIR_WORDS[d]


def sample_instruction(rng: np.random.Generator, task: dict[str, Any], bimanual: bool = False) -> str:
    """One paraphrase of ``task``, chosen uniformly."""
    options = paraphrases(task, bimanual)
    return options[int(rng.integers(len(options)))]
