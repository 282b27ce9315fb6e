"""Windows and the trivial baselines every figure stands beside: persistence, constant velocity.

A window is ``CONTEXT_FRAMES`` observed frames followed by ``FUTURE_FRAMES`` predicted ones; particle
geometry is ``(..., T, K, 6)`` with positions in the first two columns (image units, [0, 1]).
Persistence copies the last context frame (or particle state) into every future step; constant
velocity moves each part on at its last context velocity (zero parameters, context rows only).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.model.geometry import context_geometry

if TYPE_CHECKING:
    from acrossvam_core.common.cache import ParticleCache
    from acrossvam_core.data.dataset import Dataset
    from acrossvam_core.model.dynamics import ParticleDynamics
    from acrossvam_core.model.objects import ObjectInputs


def persistence_frames(frames: np.ndarray) -> np.ndarray:
    """A window's frames uint8 (T, H, W, 3) → persistence (T − C, H, W, 3): x_C in every future step."""
    c = CONTEXT_FRAMES
    return np.repeat(frames[c - 1 : c], frames.shape[0] - c, axis=0)


def persistence(y: np.ndarray) -> np.ndarray:
    """Geometry (..., T, K, 6) → the same with every future row a copy of the last context row."""
    c = CONTEXT_FRAMES
    t = y.shape[-3]
    return np.concatenate([y[..., :c, :, :], np.repeat(y[..., c - 1 : c, :, :], t - c, axis=-3)], axis=-3)


def constant_velocity(y: np.ndarray) -> np.ndarray:
    """Geometry (..., T, K, 6) → the same with each future position extrapolated at the part's last
    context velocity, ``p_{C−1} + k · (p_{C−1} − p_{C−2})`` at future step k; the other columns are
    persistence. Only the context rows of ``y`` are read."""
    c = CONTEXT_FRAMES
    out = persistence(y)
    k = np.arange(1, y.shape[-3] - c + 1, dtype=y.dtype)[:, None, None]
    velocity = y[..., c - 1 : c, :, :2] - y[..., c - 2 : c - 1, :, :2]
    out[..., c:, :, :2] = y[..., c - 1 : c, :, :2] + k * velocity
    return out


def position_distances(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Geometry (..., T, K, 6) pair → (..., T − C, K) L2 distance of each future position."""
    c = CONTEXT_FRAMES
    return np.linalg.norm(pred[..., c:, :, :2] - y[..., c:, :, :2], axis=-1)


def per_window_error(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, T, K, 6) prediction and truth → (N,) mean future position error (over steps and slots)."""
    return position_distances(pred, y).mean(axis=(1, 2))


def per_step_error(pred: np.ndarray, y: np.ndarray | None) -> np.ndarray:
    """(T, K, 6) each → (T − C,) mean position error over slots per future step; NaN without truth."""
    if y is None:
        return np.full(pred.shape[0] - CONTEXT_FRAMES, np.nan)
    return position_distances(pred, y).mean(axis=1)


def resampling_units(clip_ids: list[str], groups: list[str | None]) -> list[str]:
    """The bootstrap's resampling unit of each clip: its counterfactual group (clips that share one
    context move together), else the clip itself."""
    return [f"group:{g}" if g else f"clip:{c}" for c, g in zip(clip_ids, groups, strict=True)]


@dataclass(frozen=True)
class WindowSet:
    """The evaluated windows: ids, robots, protocols, geometry y (N, T, K, 6), instructions; and per
    window its group (None outside one; counterfactual and redirect), its task (None when unknown),
    its record's flags and, where windows are cut from longer episodes (real video), its resampling
    unit (``unit_ids``: the episode, as windows of one episode are not independent); and the scene's
    object slots (``objects``, every step; None where the source has none)."""

    clip_ids: list[str]
    robots: list[str]
    protocols: list[str]
    y: np.ndarray
    instructions: list[str]
    groups: list[str | None] = field(default_factory=list)
    tasks: list[dict[str, Any] | None] = field(default_factory=list)
    flags: list[tuple[str, ...]] = field(default_factory=list)
    unit_ids: list[str] = field(default_factory=list)
    objects: ObjectInputs | None = None

    def objects_at(self, idx: list[int] | slice) -> ObjectInputs | None:
        """The object slots of windows ``idx`` (None without objects)."""
        return None if self.objects is None else self.objects.index_batch(idx)

    def units(self) -> list[str]:
        """Each window's bootstrap resampling unit: ``unit_ids`` where given, else
        :func:`resampling_units` (the counterfactual group, else the clip)."""
        if self.unit_ids:
            return list(self.unit_ids)
        return resampling_units(self.clip_ids, self.groups or [None] * len(self.clip_ids))

    def phrasings(self) -> list[str]:
        """Each window's phrasing set: ``heldout`` (flag ``heldout_phrasing``) or ``template``."""
        flags = self.flags or [()] * len(self.clip_ids)
        return ["heldout" if "heldout_phrasing" in f else "template" for f in flags]

    def subset(self, idx: list[int]) -> WindowSet:
        """The windows ``idx``, in that order."""

        def pick(xs: list[Any]) -> list[Any]:
            return [xs[i] for i in idx] if xs else []

        return WindowSet(
            pick(self.clip_ids),
            pick(self.robots),
            pick(self.protocols),
            self.y[idx],
            pick(self.instructions),
            pick(self.groups),
            pick(self.tasks),
            flags=pick(self.flags),
            unit_ids=pick(self.unit_ids),
            objects=self.objects_at(idx),
        )

    def task_list(self) -> list[dict[str, Any] | None]:
        """Each window's task: the stored one, else parsed from the instruction (SimVRS templates)."""
        tasks = self.tasks or [None] * len(self.clip_ids)
        if all(tasks):
            return list(tasks)
        from acrossvam_core.data.simvrs.instructions import parse_instruction

        return [t if t else parse_instruction(i) for t, i in zip(tasks, self.instructions, strict=True)]


def window_set(ds: Dataset, cache: ParticleCache) -> WindowSet:
    """Ground-truth geometry from the cache; its context rows are recomputed from the context masks
    alone, so a part hidden in the context is never filled in from a future frame (leakage audit)."""
    clips = [c for c in ds if c.has_masks]
    ids = [c.clip_id for c in clips]
    y = cache.geometry[cache.index(ids)].copy()
    for i, clip in enumerate(clips):
        y[i, :CONTEXT_FRAMES] = context_geometry(clip.masks, clip.depth, CONTEXT_FRAMES)  # type: ignore[arg-type]
    return WindowSet(
        ids,
        [c.robot for c in clips],
        [c.protocol for c in clips],
        y,
        [c.instruction for c in clips],
        [c.group for c in clips],
        [c.record.task for c in clips],
        [c.record.flags for c in clips],
        objects=cache.object_inputs(ids),
    )


@torch.inference_mode()
def rollout_all(
    net: ParticleDynamics,
    y: np.ndarray,
    e: np.ndarray,
    objects: ObjectInputs | None = None,
    batch: int = 512,
) -> np.ndarray:
    """Roll ``net`` out from the context rows of y (N, T, K, 6) under text embeddings e (N, D), with
    the windows' object slots where given (a parts-only model ignores them), on the device of
    ``net``'s weights → (N, T, K, 6)."""
    c = CONTEXT_FRAMES
    out = []
    dev = next(net.parameters()).device
    for i in range(0, len(y), batch):
        yy = torch.from_numpy(y[i : i + batch, :c]).to(dev).float()
        ee = torch.from_numpy(e[i : i + batch]).to(dev).float()
        objs = None if objects is None else objects.index_batch(slice(i, i + batch)).to(dev)
        out.append(net.rollout(yy, ee, steps=y.shape[1] - c, objects=objs).cpu().numpy())
    return np.concatenate(out)
