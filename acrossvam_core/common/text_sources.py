"""Text sources for the language controls (Table 3): correct, shuffled, kinematic pseudo-text, random label.

- ``shuffled``: each clip gets the instruction of another clip of the same split (a fixed derangement).
- ``pseudo_text``: a phrase made only from the context motion of the gripper particle (no future
  information, no instruction), e.g. "the gripper moves left and up" or "the gripper stays still".
- ``random_label``: a label drawn at random per clip, independent of its content ("label 7").
"""

from __future__ import annotations

import numpy as np

from acrossvam_core.data.format import CONTEXT_FRAMES

GRIPPER = 2
STILL_THRESHOLD = 0.004  # image fraction per frame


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


def random_labels(n: int, seed: int, vocabulary: int = 16) -> list[str]:
    rng = np.random.default_rng(seed)
    return [f"label {int(i)}" for i in rng.integers(0, vocabulary, n)]
