"""What-if particles: the user's moves of particles' future positions, decoded without the dynamics.

A move shifts one slot's position at one future step by ``(dx, dy)`` (image fractions, x right, y
down) on top of the edited text's rollout. The moved particles go straight to the decoder
(:meth:`~acrossvam_core.inference.InferenceSession.decode` with ``reuse`` = the edited text's
prediction, so only the moved steps are decoded: one dragged point is one frame); the dynamics never
see them and the model stays pure: the moves live in the panel's state and the request.

The result is scored like a text: trajectory error against the ground truth (with the other rows),
PSNR and SSIM of its frames against the real future, and the *follow-through* of every moved point:
how far the decoded frame's pixels in the slot's box moved, next to how far the particle was moved
and how far the renderer's own proposal ``r_t`` moved (a template match of the box from the edited
text's frame in the what-if frame). A decoder that ignores the particles shows ``0`` there.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from acrossvam_core.common.metrics import frame_scores, motion_region
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES, FUTURE_FRAMES
from acrossvam_core.inference import InferenceSession, Prediction
from acrossvam_core.model.particles import Particles

LABEL = "what_if"
MAX_OFFSET = 1.0  # image fractions: a move further than the image side is refused
SEARCH_MARGIN_PX = 8  # the template match looks this far beyond the asked offset
MIN_BOX_PX = 8
Moves = tuple[tuple[int, int, float, float], ...]  # (slot, future step index 0..F-1, dx, dy), sorted


def check_move(slot: int, step: int, dx: float, dy: float, slots: int) -> None:
    """Raise ValueError unless ``slot`` < ``slots``, ``step`` < F and the offset is finite and at most
    :data:`MAX_OFFSET` per axis."""
    if not 0 <= slot < slots:
        raise ValueError(f"slot must be in 0..{slots - 1}, got {slot}")
    if not 0 <= step < FUTURE_FRAMES:
        raise ValueError(f"future step must be in 0..{FUTURE_FRAMES - 1}, got {step}")
    if not all(math.isfinite(v) and abs(v) <= MAX_OFFSET for v in (dx, dy)):
        raise ValueError(f"an offset must be finite and within ±{MAX_OFFSET:g} of the image, got {dx}, {dy}")


def moves_key(moves: Moves) -> str:
    """A cache key for a set of moves (exact: the offsets' reprs)."""
    return ";".join(f"{k},{i},{dx!r},{dy!r}" for k, i, dx, dy in moves)


def apply_moves(geometry: np.ndarray, moves: Moves) -> np.ndarray:
    """A copy of ``geometry`` (T, K, 6) with each move's offset added to its slot's position at
    context + step."""
    out = np.array(geometry, np.float32, copy=True)
    for k, i, dx, dy in moves:
        out[CONTEXT_FRAMES + i, k, 0] += dx
        out[CONTEXT_FRAMES + i, k, 1] += dy
    return out


def what_if_prediction(session: InferenceSession, base: Prediction, moves: Moves) -> Prediction:
    """The decoder's frames of ``base`` (the edited text's prediction, of the session's current
    context) with ``moves`` applied; only the moved steps are decoded. Moves move parts only, so the
    object rows are the base's (the very array)."""
    geom = torch.from_numpy(apply_moves(base.geometry, moves))[None]
    (pred,) = session.decode([f"{base.instruction} + moves"], Particles(geometry=geom), reuse=base)
    return pred if base.objects is None else dataclasses.replace(pred, objects=base.objects)


def decoded_shift(
    before: np.ndarray, after: np.ndarray, box: np.ndarray, search_px: float
) -> tuple[int, int]:
    """How far (dx, dy) in pixels the content of ``box`` (a geometry row: px, py, sx, sy, …) of
    ``before`` (H, W, 3) moved in ``after``: the best match (least squared difference) of that patch
    within ``search_px`` of where it was."""
    h, w = before.shape[:2]
    bw = int(min(w, max(MIN_BOX_PX, round(float(box[2]) * w))))
    bh = int(min(h, max(MIN_BOX_PX, round(float(box[3]) * h))))
    x0 = min(max(round(float(box[0]) * w - bw / 2), 0), w - bw)
    y0 = min(max(round(float(box[1]) * h - bh / 2), 0), h - bh)
    r = math.ceil(search_px)
    sx0, sy0 = max(0, x0 - r), max(0, y0 - r)
    sx1, sy1 = min(w, x0 + bw + r), min(h, y0 + bh + r)
    tpl = before[y0 : y0 + bh, x0 : x0 + bw].astype(np.float32)
    res = cv2.matchTemplate(after[sy0:sy1, sx0:sx1].astype(np.float32), tpl, cv2.TM_SQDIFF)
    # Ties (a flat patch) go to the smallest shift: no evidence of motion reads as none.
    dist = np.hypot(*np.meshgrid(np.arange(res.shape[1]) + sx0 - x0, np.arange(res.shape[0]) + sy0 - y0))
    best = np.flatnonzero(res.ravel() <= res.min() + 1e-3 * max(1.0, float(res.min())))
    iy, ix = np.unravel_index(best[np.argmin(dist.ravel()[best])], res.shape)
    return int(ix + sx0 - x0), int(iy + sy0 - y0)


@dataclass(frozen=True)
class FollowThrough:
    """One moved point: ``slot``, future ``step`` index, and in pixels the ``asked`` offset, how far the
    renderer's proposal r_t (``rendered``) and the delivered frame (``decoded``) moved in the slot's box."""

    slot: int
    step: int
    asked: tuple[float, float]
    rendered: tuple[int, int]
    decoded: tuple[int, int]

    @property
    def error_px(self) -> float:
        """Distance between where the decoded content went and where the particle was moved."""
        return math.hypot(self.decoded[0] - self.asked[0], self.decoded[1] - self.asked[1])


@dataclass(frozen=True)
class WhatIfScore:
    """PSNR/SSIM (F,) per label (``what_if`` and ``edited``, the row it departs from) against the real
    future frames, and the follow-through of each moved point."""

    frame_metrics: dict[str, dict[str, np.ndarray]]
    follow: tuple[FollowThrough, ...]


def score_what_if(clip: Clip, base: Prediction, pred: Prediction, moves: Moves) -> WhatIfScore:
    """Frame metrics of the what-if and its base against the clip's future, and the follow-through."""
    future = clip.frames[CONTEXT_FRAMES:]
    region = motion_region(clip.masks[:, 0]) if clip.masks is not None else None
    metrics = {}
    for label, p in ((LABEL, pred), ("edited", base)):
        scores = frame_scores(p.delivered, future, region, None)
        metrics[label] = {k: scores[k] for k in ("psnr", "ssim")}
    h, w = future.shape[1:3]
    follow = []
    for k, i, dx, dy in moves:
        asked = (dx * w, dy * h)
        box = base.geometry[CONTEXT_FRAMES + i, k]
        search = math.hypot(*asked) + SEARCH_MARGIN_PX
        follow.append(FollowThrough(
            k, i, asked, decoded_shift(base.proposal[i], pred.proposal[i], box, search),
            decoded_shift(base.delivered[i], pred.delivered[i], box, search),
        ))  # fmt: skip
    return WhatIfScore(metrics, tuple(follow))
