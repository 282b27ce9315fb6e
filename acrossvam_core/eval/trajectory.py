"""Trajectory-level evaluation: particle persistence, the model, seeds and the language controls.

Trajectory error is the mean L2 distance of particle positions over the 5 future steps and the 3
slots (image units, [0, 1]); persistence copies the last context state. The language gap of a text
source is the relative error increase when each clip's text is replaced by another clip's text of
the same split: ``100 · (err_shuffled / err_correct − 1)``.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np

from acrossvam_core.common import text_sources
from acrossvam_core.common.windows import WindowSet, per_window_error, persistence, rollout_all
from acrossvam_core.model.dynamics import ParticleDynamics
from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
from acrossvam_core.model.world_model import AcrossVAM


def _gap(err_shuffled: float, err_correct: float) -> float:
    return 100.0 * (err_shuffled / err_correct - 1.0) if err_correct > 0 else float("nan")


def _reduction(model: float, persist: float) -> float:
    return 100.0 * (1.0 - model / persist) if persist > 0 else float("nan")


def evaluate_trajectories(
    model: AcrossVAM, ws: WindowSet, *, shuffle_seed: int = 0, text: TextEmbeddingCache | None = None
) -> dict[str, Any]:
    """Per protocol: persistence/model error and reduction, seeds, language gaps; per robot reduction."""
    text = text or TextEmbeddingCache(build_text_tower(model.config.text_tower))
    y = ws.y
    err_p = per_window_error(persistence(y), y)
    sources: dict[str, tuple[ParticleDynamics, TextEmbeddingCache, list[str]]] = {
        "correct": (model.dynamics, text, ws.instructions)
    }
    if "pseudo_text" in model.variants:
        sources["pseudo_text"] = (model.dynamics_variant("pseudo_text"), text, text_sources.pseudo_text(y))
    if "random_label" in model.variants:
        rand = TextEmbeddingCache(build_text_tower("random-label", dim=model.config.dynamics.text_dim))
        sources["random_label"] = (
            model.dynamics_variant("random_label"),
            rand,
            text_sources.random_labels(len(y), shuffle_seed + 7),
        )
    errs: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    preds: dict[str, np.ndarray] = {}
    for name, (net, tower, texts) in sources.items():
        e = tower.encode(texts)
        e_shuf = tower.encode(text_sources.shuffled(texts, shuffle_seed))
        pred = rollout_all(net, y, e)
        preds[name] = pred
        errs[name] = (per_window_error(pred, y), per_window_error(rollout_all(net, y, e_shuf), y))
    seeds = {"seed0": errs["correct"][0]}
    e_correct = text.encode(ws.instructions)
    for name in sorted(model.variants):
        if name.startswith("seed"):
            seeds[name] = per_window_error(rollout_all(model.dynamics_variant(name), y, e_correct), y)
    protocols = np.array(ws.protocols)
    out: dict[str, Any] = {"trajectory": {}, "language": {}, "per_robot": {}, "seeds": {}}
    for proto in [*sorted(set(ws.protocols)), "all"]:
        sel = protocols == proto if proto != "all" else np.ones(len(y), bool)
        pe, me = float(err_p[sel].mean()), float(errs["correct"][0][sel].mean())
        out["trajectory"][proto] = {
            "persistence_error": pe,
            "model_error": me,
            "reduction_pct": _reduction(me, pe),
            "windows": int(sel.sum()),
        }
        out["language"][proto] = {
            ("shuffled" if name == "correct" else name): {
                "gap_pct": _gap(float(sh[sel].mean()), float(co[sel].mean())),
                "correct_error": float(co[sel].mean()),
                "shuffled_error": float(sh[sel].mean()),
                "windows": int(sel.sum()),
            }
            for name, (co, sh) in errs.items()
        }
        red = [_reduction(float(v[sel].mean()), pe) for v in seeds.values()]
        out["seeds"][proto] = {
            "reduction_pct": dict(zip(seeds, red, strict=True)),
            "mean": float(np.mean(red)),
            "min": float(np.min(red)),
            "max": float(np.max(red)),
        }
    by_robot: dict[str, list[int]] = defaultdict(list)
    for i, r in enumerate(ws.robots):
        by_robot[r].append(i)
    for robot, idx in sorted(by_robot.items()):
        pe, me = float(err_p[idx].mean()), float(errs["correct"][0][idx].mean())
        out["per_robot"][robot] = {
            "windows": len(idx),
            "persistence_error": pe,
            "model_error": me,
            "reduction_pct": _reduction(me, pe),
        }
    out["predictions"] = preds["correct"]
    return out
