"""The mask-free path on clips whose masks are withheld: trajectories and identity against the masks.

For every window the proposal encoder sees the RGB frames only. The context particles come from the
tracks of the first C frames alone (as at inference); the masks are read only to score:

- trajectories: the dynamics rolls out from the proposal context; error and persistence are measured
  against the mask-derived future (the truth of the main table), so the reduction over persistence
  sits next to the mask path's;
- context error: how far the proposal particles sit from the mask particles in the context;
- identity: the tracks of all T frames against the true masks (:func:`identity_scores`): identity
  switches per clip, label accuracy and mean IoU.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np
from tqdm import tqdm

from acrossvam_core.common.bootstrap import reduction
from acrossvam_core.common.windows import WindowSet, per_window_error, persistence, rollout_all
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.model.proposals import propose
from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
from acrossvam_core.model.tracking import identity_scores, track
from acrossvam_core.model.world_model import AcrossVAM
from acrossvam_core.sources import require_proposal_encoder

C = CONTEXT_FRAMES


def evaluate_proposal_path(
    model: AcrossVAM,
    clips: list[Clip],
    ws: WindowSet,
    *,
    text: TextEmbeddingCache | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Proposal-path trajectory metrics per protocol and robot, and identity scores per clip."""
    require_proposal_encoder(model)
    assert model.proposals is not None
    text = text or TextEmbeddingCache(build_text_tower(model.config.text_tower))
    protos, align = model.proposals.prototypes.cpu().numpy(), model.config.alignment
    y_prop = ws.y.copy()
    switches, accuracy, iou = [], [], []
    for i, clip in enumerate(tqdm(clips, desc="proposal path", unit="clip", disable=not progress)):
        props = propose(model.proposals, model.codec, clip.frames)
        y_prop[i, :C] = track(props.first(C), protos, alignment=align).geometry
        scores = identity_scores(track(props, protos, alignment=align).masks, clip.masks)  # type: ignore[arg-type]
        switches.append(scores.switches)
        accuracy.append(scores.label_accuracy)
        iou.append(scores.mean_iou)
    pred = rollout_all(model.dynamics, y_prop, text.encode(ws.instructions))
    err_m, err_p = per_window_error(pred, ws.y), per_window_error(persistence(y_prop), ws.y)
    ctx_err = np.linalg.norm(y_prop[:, :C, :, :2] - ws.y[:, :C, :, :2], axis=-1).mean(axis=(1, 2))
    sw, acc, mi = np.array(switches), np.array(accuracy), np.array(iou)
    out: dict[str, Any] = {"trajectory": {}, "identity": {}, "per_robot": {}}
    protocols = np.array(ws.protocols)
    for proto in [*sorted(set(ws.protocols)), "all"]:
        sel = protocols == proto if proto != "all" else np.ones(len(pred), bool)
        pe, me = float(err_p[sel].mean()), float(err_m[sel].mean())
        out["trajectory"][proto] = {
            "persistence_error": pe,
            "model_error": me,
            "reduction_pct": float(reduction(me, pe)),
            "context_error": float(ctx_err[sel].mean()),
            "windows": int(sel.sum()),
        }
    out["identity"] = {
        "switches_per_clip": float(sw.mean()),
        "clips_with_switches": int((sw > 0).sum()),
        "label_accuracy": float(acc.mean()),
        "mean_iou": float(mi.mean()),
        "clips": len(clips),
        "frames_per_clip": int(clips[0].frames.shape[0]) if clips else 0,
    }
    by_robot: dict[str, list[int]] = defaultdict(list)
    for i, r in enumerate(ws.robots):
        by_robot[r].append(i)
    for robot, idx in sorted(by_robot.items()):
        out["per_robot"][robot] = {
            "windows": len(idx),
            "reduction_pct": float(reduction(float(err_m[idx].mean()), float(err_p[idx].mean()))),
            "switches_per_clip": float(sw[idx].mean()),
            "label_accuracy": float(acc[idx].mean()),
            "mean_iou": float(mi[idx].mean()),
        }
    return out
