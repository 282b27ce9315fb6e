"""Text sources for the language controls (Table 3): correct, shuffled, kinematic pseudo-text, random label.

- ``shuffled``: each clip gets the instruction of another clip of the same split (a fixed derangement).
- ``pseudo_text``: a phrase made only from the context motion of the gripper particle (no future
  information, no instruction), e.g. "the gripper moves left and up" or "the gripper stays still".
- ``random_label``: a label drawn at random, independent of the clip's content ("label 7"); per clip
  at evaluation, afresh per example and step in training.
- ``text_free``: the same constant text for every clip, the empty string (so the text-free control
  sees the text tower's embedding of ``""``: the architecture is unchanged, the input carries nothing).
- ``other_intent``: each clip gets the text of a clip whose intent (skill + direction / object /
  action) differs from its own, so a paraphrase of the correct instruction is never drawn.
- ``siblings``: for counterfactual clips, the other clips of the group (same context, other text).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from acrossvam_core.data.format import CONTEXT_FRAMES

GRIPPER = 2
STILL_THRESHOLD = 0.004  # image fraction per frame
TEXT_FREE = ""


def shuffled(instructions: list[str], seed: int) -> list[str]:
    """A derangement of the instructions (no clip keeps its own text where that is possible)."""
    n = len(instructions)
    if n < 2:
        return list(instructions)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    # Rotate to a derangement: shift by one position in the permuted order.
    out = [""] * n
    for i in range(n):
        out[perm[i]] = instructions[perm[(i + 1) % n]]
    return out


def pseudo_text(geometry: np.ndarray) -> list[str]:
    """geometry (N, T, K, 6) → phrases built from the context frames' gripper motion only."""
    ctx = geometry[:, :CONTEXT_FRAMES, GRIPPER, :2]
    v = (ctx[:, -1] - ctx[:, 0]) / max(1, CONTEXT_FRAMES - 1)
    out = []
    for vx, vy in v:
        words = []
        if abs(vx) > STILL_THRESHOLD:
            words.append("right" if vx > 0 else "left")
        if abs(vy) > STILL_THRESHOLD:
            words.append("down" if vy > 0 else "up")
        out.append("the gripper moves " + " and ".join(words) if words else "the gripper stays still")
    return out


LABELS = 16


def random_labels(n: int, seed: int, vocabulary: int = LABELS) -> list[str]:
    """One label per clip drawn uniformly from :func:`label_vocabulary` (seeded)."""
    rng = np.random.default_rng(seed)
    return [f"label {int(i)}" for i in rng.integers(0, vocabulary, n)]


def label_vocabulary(vocabulary: int = LABELS) -> list[str]:
    """Every random label ("label 0" … ); training draws one afresh per example and step."""
    return [f"label {i}" for i in range(vocabulary)]


def text_free(n: int) -> list[str]:
    """The text-free control's input: the empty string for each of ``n`` clips."""
    return [TEXT_FREE] * n


CONTROLS = ("text_free", "pseudo_text", "random_label")
SEED_SUFFIX = "_seed"  # a control's run at an extra seed: ``pseudo_text_seed1``


def control_variant(control: str, seed_offset: int) -> str:
    """The variant name of ``control`` trained at the main seed + ``seed_offset`` (0: the control
    itself, on the main model's schedule; otherwise beside the main model's extra seed)."""
    return control if seed_offset == 0 else f"{control}{SEED_SUFFIX}{seed_offset}"


def parse_control_variant(name: str) -> tuple[str, int] | None:
    """(control, seed offset) of a control's variant name, None for any other variant."""
    if name in CONTROLS:
        return name, 0
    base, sep, offset = name.rpartition(SEED_SUFFIX)
    if sep and base in CONTROLS and offset.isdigit() and int(offset) > 0:
        return base, int(offset)
    return None


def seed_offset(variant: str) -> int:
    """The extra-seed offset of a dynamics run's name (``seed2``, ``text_free_seed2``: 2; else 0)."""
    control = parse_control_variant(variant)
    if control is not None:
        return control[1]
    return int(variant[4:]) if variant.startswith("seed") and variant[4:].isdigit() else 0


def control_texts(name: str, geometry: np.ndarray, seed: int) -> list[str]:
    """What the language control ``name`` is fed for windows of geometry (N, T, K, 6): the empty
    string, the kinematic pseudo-text, or one random label per window (seeded; training draws a
    label afresh per step on top of these, :func:`label_vocabulary`)."""
    if name == "text_free":
        return text_free(len(geometry))
    if name == "pseudo_text":
        return pseudo_text(geometry)
    if name == "random_label":
        return random_labels(len(geometry), seed)
    raise ValueError(f"unknown control {name!r}; the controls are {', '.join(CONTROLS)}")


def other_intent(texts: Sequence[str], intents: Sequence[str], seed: int) -> list[str] | None:
    """Per clip, the text of a clip drawn uniformly among those of another intent (seeded); None when
    every clip has the same intent (there is nothing to draw from)."""
    keys = np.asarray(intents)
    if len(set(intents)) < 2:
        return None
    rng = np.random.default_rng(seed)
    out = []
    for key in keys:
        pool = np.flatnonzero(keys != key)
        out.append(texts[int(pool[rng.integers(len(pool))])])
    return out


def siblings(groups: Sequence[str | None]) -> list[list[int]]:
    """Per clip, the indices of the other clips of its counterfactual group ([] outside a group)."""
    members: dict[str, list[int]] = {}
    for i, g in enumerate(groups):
        if g:
            members.setdefault(g, []).append(i)
    return [[j for j in members[g] if j != i] if g else [] for i, g in enumerate(groups)]
