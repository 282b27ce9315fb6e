"""Object particles in the evaluation: does the model predict where the scene's objects go?

Most objects stand still, so their figure is read beside persistence (every object held at its last
context position) and on the windows where an object really moves (a push: some object's position
ends more than :data:`MOVED` from its last context position) as well as on all windows with objects. Error is
the mean L2 distance of object positions over the future steps and the objects seen in the context
(image units), per window; CIs resample clips as the trajectory figures do.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from acrossvam_core.common.bootstrap import Bootstrap, reduction
from acrossvam_core.common.windows import WindowSet
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.model.objects import ObjectInputs
from acrossvam_core.model.text import TextEmbeddingCache
from acrossvam_core.model.world_model import AcrossVAM

MOVED = 0.02  # image fraction an object must travel over the future to count as moved


@torch.inference_mode()
def object_rollouts(model: AcrossVAM, y: np.ndarray, e: np.ndarray, objects: ObjectInputs) -> np.ndarray:
    """The main dynamics' object rows (N, T, M, 6), rolled out with the parts."""
    c, k = CONTEXT_FRAMES, model.config.dynamics.slots
    dev = next(model.dynamics.parameters()).device
    out = []
    for i in range(0, len(y), 512):
        roll = model.dynamics.rollout(
            torch.from_numpy(y[i : i + 512, :c]).float().to(dev),
            torch.from_numpy(e[i : i + 512]).float().to(dev),
            steps=y.shape[1] - c,
            objects=objects.index_batch(slice(i, i + 512)).to(dev),
            return_objects=True,
        )
        out.append(roll[:, :, k:].cpu().numpy())
    return np.concatenate(out)


def object_errors(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N, T, M, 6) prediction and truth, (N, M) valid → (N,) mean future position error over the
    valid objects (NaN for a window without any)."""
    c = CONTEXT_FRAMES
    dist = np.linalg.norm(pred[:, c:, :, :2] - truth[:, c:, :, :2], axis=-1)  # (N, F, M)
    total = (dist * valid[:, None, :]).sum(axis=(1, 2))
    count = valid.sum(axis=1) * dist.shape[1]
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def object_entry(
    model: AcrossVAM, ws: WindowSet, text: TextEmbeddingCache, boot_seed: int = 0
) -> dict[str, Any]:
    """``objects.{all,moved}``: windows, persistence and model object error, the model's reduction
    below persistence with its CI; empty when the windows or the model have no objects."""
    if ws.objects is None or not model.config.dynamics.object_slots:
        return {}
    valid = ws.objects.valid.numpy()
    truth = ws.objects.geometry.numpy()
    has = valid.any(axis=1)
    if not has.any():
        return {}
    pred = object_rollouts(model, ws.y, text.encode(ws.instructions), ws.objects)
    held = truth.copy()
    held[:, CONTEXT_FRAMES:] = truth[:, CONTEXT_FRAMES - 1 : CONTEXT_FRAMES]
    model_err, pers_err = object_errors(pred, truth, valid), object_errors(held, truth, valid)
    travel = np.linalg.norm(truth[:, -1, :, :2] - truth[:, CONTEXT_FRAMES - 1, :, :2], axis=-1)
    moved = has & ((travel * valid) > MOVED).any(axis=1)
    units = np.array(ws.units())
    out: dict[str, Any] = {}
    for name, sel in (("all", has), ("moved", moved)):
        if not sel.any():
            continue
        me, pe = model_err[sel], pers_err[sel]
        boot = Bootstrap.over(list(units[sel]), seed=boot_seed)
        out[name] = {
            "windows": int(sel.sum()),
            "persistence_error": float(pe.mean()),
            "model_error": float(me.mean()),
            "reduction_pct": float(np.asarray(reduction(me.mean(), pe.mean()))),
            "ci95": boot.ci(reduction, me, pe),
        }
    return out
