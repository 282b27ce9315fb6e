"""Trajectory-level evaluation: baselines, the model, seeds, the language and text-free controls.

Trajectory error is the mean L2 distance of particle positions over the 5 future steps and the 3
slots (image units, [0, 1]). Baselines: persistence copies the last context state; constant velocity
moves each part on at its last context velocity; the text-free control is the same dynamics trained
on the empty string (when the checkpoint has it). The language gap of a text source is the relative
error increase when each clip's text is replaced: ``100 · (err_replaced / err_correct − 1)``; what
text adds is ``100 · (err_text_free − err) / err_text_free``. Every headline figure carries a 95%
bootstrap interval over clips (a counterfactual group resampled as one unit; common/bootstrap.py).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from acrossvam_core.common import text_sources
from acrossvam_core.common.bootstrap import Bootstrap, gap, reduction
from acrossvam_core.common.windows import (
    WindowSet,
    constant_velocity,
    per_window_error,
    persistence,
    rollout_all,
)
from acrossvam_core.data.simvrs.instructions import instruction_type, intent_key, phrasing_sets
from acrossvam_core.eval.objects import object_entry
from acrossvam_core.model.dynamics import ParticleDynamics
from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
from acrossvam_core.model.world_model import AcrossVAM

SHUFFLE_DRAWS = 5
INSTRUCTION_TYPES = ("move", "reach", "push", "gripper", "reach_lift", "other")
PHRASINGS = ("template", "heldout")
WORDINGS = ("template_wording", "heldout_wording")  # text rows: the same clips in either phrasing set
TEXT_FREE_MISSING = (
    "this checkpoint has no `text_free` dynamics variant (trained before the control existed): "
    "retrain the dynamics stage (`acrossvam train --stages dynamics`) to get it"
)


@dataclass
class WindowErrors:
    """Per-window (N,) trajectory errors of every evaluated source; NaN where a source is undefined."""

    units: np.ndarray  # each window's bootstrap resampling unit (WindowSet.units)
    baselines: dict[str, np.ndarray | None]  # persistence, constant_velocity, text_free (None: missing)
    controls: dict[
        str, tuple[np.ndarray, np.ndarray]
    ]  # correct / pseudo_text / random_label: (own, shuffled)
    seeds: dict[str, np.ndarray]
    text_rows: dict[str, np.ndarray] = field(default_factory=dict)  # (N,) or (draws, N)
    boot_seed: int = 0
    # the controls at the main model's extra seeds: {"seed1": {"text_free": (N,), ...}, ...}
    seed_controls: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def model(self) -> np.ndarray:
        return self.controls["correct"][0]

    @property
    def persistence(self) -> np.ndarray:
        pe = self.baselines["persistence"]
        assert pe is not None
        return pe

    def bootstrap(self) -> Bootstrap:
        return Bootstrap.over(list(self.units), seed=self.boot_seed)

    def select(self, sel: np.ndarray) -> WindowErrors:
        """The errors of the windows ``sel`` (a boolean mask over the last axis)."""
        return WindowErrors(
            self.units[sel],
            {k: None if v is None else v[sel] for k, v in self.baselines.items()},
            {k: (a[sel], b[sel]) for k, (a, b) in self.controls.items()},
            {k: v[sel] for k, v in self.seeds.items()},
            {k: v[..., sel] for k, v in self.text_rows.items()},
            self.boot_seed,
            {k: {c: v[sel] for c, v in runs.items()} for k, runs in self.seed_controls.items()},
        )


def _float(x: Any) -> float:
    return float(np.asarray(x))


def compare(boot: Bootstrap, model: np.ndarray | None, reference: np.ndarray | None) -> dict[str, Any]:
    """``reduction_pct`` of ``model`` below ``reference`` (mean errors) and its bootstrap ``ci95``;
    both null when either is missing."""
    if model is None or reference is None:
        return {"reduction_pct": None, "ci95": None}
    return {
        "reduction_pct": _float(reduction(model.mean(), reference.mean())),
        "ci95": boot.ci(reduction, model, reference),
    }


def baseline_row(boot: Bootstrap, b: np.ndarray | None, pe: np.ndarray) -> dict[str, Any]:
    """A baseline's ``error`` and its ``reduction_pct`` (+ ``ci95``) over persistence; null if missing."""
    return {"error": None if b is None else float(b.mean()), **compare(boot, b, pe)}


def evaluate_trajectories(
    model: AcrossVAM,
    ws: WindowSet,
    *,
    shuffle_seed: int = 0,
    text: TextEmbeddingCache | None = None,
    boot_seed: int = 0,
) -> dict[str, Any]:
    """Per protocol: baselines/model error and reduction with CIs, seeds, language and text-free
    controls, text-input rows, per instruction type; per robot reduction; the model's rollouts."""
    text = text or TextEmbeddingCache(build_text_tower(model.config.text_tower))
    errs, pred = window_errors(model, ws, text, shuffle_seed, boot_seed)
    types = np.array([instruction_type(t) for t in ws.task_list()])
    phrasing = np.array(ws.phrasings())
    protocols = np.array(ws.protocols)
    out: dict[str, Any] = {"trajectory": {}, "language": {}, "per_robot": {}, "seeds": {}}
    out["by_instruction_type"], out["by_phrasing"] = {}, {}
    for proto in [*sorted(set(ws.protocols)), "all"]:
        sel = protocols == proto if proto != "all" else np.ones(len(ws.y), bool)
        sub = errs.select(sel)
        out["trajectory"][proto] = trajectory_entry(sub)
        out["language"][proto] = language_entry(sub)
        out["seeds"][proto] = seeds_entry(sub)
        out["by_instruction_type"][proto] = {
            kind: type_entry(sub.select(types[sel] == kind))
            for kind in INSTRUCTION_TYPES
            if (types[sel] == kind).any()
        }
        if (phrasing[sel] == "heldout").any():
            out["by_phrasing"][proto] = phrasing_entry(sub, phrasing[sel])
    by_robot: dict[str, list[int]] = defaultdict(list)
    for i, r in enumerate(ws.robots):
        by_robot[r].append(i)
    for robot, idx in sorted(by_robot.items()):
        pe, me = float(errs.persistence[idx].mean()), float(errs.model[idx].mean())
        out["per_robot"][robot] = {
            "windows": len(idx),
            "persistence_error": pe,
            "model_error": me,
            "reduction_pct": _float(reduction(me, pe)),
        }
    out["objects"] = object_entry(model, ws, text, boot_seed)
    out["predictions"] = pred
    return out


def window_errors(
    model: AcrossVAM, ws: WindowSet, text: TextEmbeddingCache, shuffle_seed: int, boot_seed: int = 0
) -> tuple[WindowErrors, np.ndarray]:
    """Every source's per-window error, and the main model's rollouts (N, T, K, 6)."""
    y = ws.y
    baselines: dict[str, np.ndarray | None] = {
        "persistence": per_window_error(persistence(y), y),
        "constant_velocity": per_window_error(constant_velocity(y), y),
        "text_free": None,
    }
    if "text_free" in model.variants:
        e_free = text.encode(text_sources.text_free(len(y)))
        baselines["text_free"] = per_window_error(
            rollout_all(model.dynamics_variant("text_free"), y, e_free, ws.objects), y
        )
    inputs = _control_inputs(model, ws, text, shuffle_seed)
    controls, pred = _control_errors(model, ws, text, inputs, shuffle_seed)
    seeds = {"seed0": controls["correct"][0]}
    e_correct = text.encode(ws.instructions)
    for name in sorted(model.variants):
        if name.startswith("seed"):
            seeds[name] = per_window_error(
                rollout_all(model.dynamics_variant(name), y, e_correct, ws.objects), y
            )
    rows = text_row_errors(model.dynamics, ws, text, shuffle_seed)
    seed_controls: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    for name in sorted(model.variants):
        control = text_sources.parse_control_variant(name)
        if control is not None and control[1] > 0:
            tower, texts = inputs[control[0]]
            own = rollout_all(model.dynamics_variant(name), y, tower.encode(texts), ws.objects)
            seed_controls[f"seed{control[1]}"][control[0]] = per_window_error(own, y)
    units = np.array(ws.units())
    errs = WindowErrors(units, baselines, controls, seeds, rows, boot_seed, dict(seed_controls))
    return errs, pred


def _control_inputs(
    model: AcrossVAM, ws: WindowSet, text: TextEmbeddingCache, shuffle_seed: int
) -> dict[str, tuple[TextEmbeddingCache, list[str]]]:
    """Tower and texts each language control (any seed) is scored with: the empty string, the
    kinematic pseudo-text, one random label per window."""
    rand = TextEmbeddingCache(build_text_tower("random-label", dim=model.config.dynamics.text_dim))
    return {
        "text_free": (text, text_sources.text_free(len(ws.y))),
        "pseudo_text": (text, text_sources.pseudo_text(ws.y)),
        "random_label": (rand, text_sources.random_labels(len(ws.y), shuffle_seed + 7)),
    }


def _control_errors(
    model: AcrossVAM,
    ws: WindowSet,
    text: TextEmbeddingCache,
    inputs: dict[str, tuple[TextEmbeddingCache, list[str]]],
    shuffle_seed: int,
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """(own-text, shuffled-text) errors of the main dynamics and of each language-control variant."""
    y = ws.y
    sources: dict[str, tuple[ParticleDynamics, TextEmbeddingCache, list[str]]] = {
        "correct": (model.dynamics, text, ws.instructions)
    }
    for name in ("pseudo_text", "random_label"):
        if name in model.variants:
            sources[name] = (model.dynamics_variant(name), *inputs[name])
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    pred = np.empty(0)
    for name, (net, tower, texts) in sources.items():
        own = rollout_all(net, y, tower.encode(texts), ws.objects)
        shuf = rollout_all(net, y, tower.encode(text_sources.shuffled(texts, shuffle_seed)), ws.objects)
        out[name] = (per_window_error(own, y), per_window_error(shuf, y))
        if name == "correct":
            pred = own
    return out, pred


def text_row_errors(
    net: ParticleDynamics, ws: WindowSet, text: TextEmbeddingCache, shuffle_seed: int
) -> dict[str, np.ndarray]:
    """The main dynamics under other text inputs: ``empty`` (N,), ``shuffled`` and ``other_intent``
    (SHUFFLE_DRAWS, N), ``sibling`` (N,: the mean over the clip's counterfactual siblings, NaN
    outside a group). ``other_intent`` is absent when every window has the same intent."""
    y, instr = ws.y, ws.instructions
    intents = [intent_key(t, i) for t, i in zip(ws.task_list(), instr, strict=True)]

    def err(texts: list[str]) -> np.ndarray:
        return per_window_error(rollout_all(net, y, text.encode(texts), ws.objects), y)

    draws = [shuffle_seed + d for d in range(SHUFFLE_DRAWS)]
    out = {
        "empty": err(text_sources.text_free(len(y))),
        "shuffled": np.stack([err(text_sources.shuffled(instr, s)) for s in draws]),
    }
    other = [text_sources.other_intent(instr, intents, s) for s in draws]
    if all(o is not None for o in other):
        out["other_intent"] = np.stack([err(o) for o in other if o is not None])
    pairs = [(i, j) for i, sib in enumerate(text_sources.siblings(ws.groups or [None] * len(y))) for j in sib]
    sibling = np.full(len(y), np.nan)
    if pairs:
        ii, jj = (np.array(v) for v in zip(*pairs, strict=True))
        texts = text.encode([instr[j] for j in jj])
        e = per_window_error(rollout_all(net, y[ii], texts, ws.objects_at(list(ii))), y[ii])
        counts = np.bincount(ii, minlength=len(y))
        sums = np.bincount(ii, weights=e, minlength=len(y))
        sibling = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    out["sibling"] = sibling
    if "heldout" in ws.phrasings():  # the held-out set is measured where the split holds it (test)
        out.update(wording_errors(net, ws, text))
    return out


def wording_errors(net: ParticleDynamics, ws: WindowSet, text: TextEmbeddingCache) -> dict[str, np.ndarray]:
    """The dynamics' error on each window under its own task worded every in-template way
    (``template_wording``) and every held-out way (``heldout_wording``), the mean over the wordings:
    (N,) each, NaN where the task has no SimVRS phrasing sets. The same clips in both wordings, so
    what held-out wording keeps is not confounded by which clips were worded which way."""
    n = len(ws.y)
    sets = [phrasing_sets(i, t) for i, t in zip(ws.instructions, ws.task_list(), strict=True)]
    out: dict[str, np.ndarray] = {}
    for k, name in enumerate(WORDINGS):
        idx = np.array([i for i, s in enumerate(sets) if s is not None for _ in s[k]], np.int64)
        texts = [p for s in sets if s is not None for p in s[k]]
        out[name] = np.full(n, np.nan)
        if len(idx):
            y = ws.y[idx]
            e = per_window_error(rollout_all(net, y, text.encode(texts), ws.objects_at(list(idx))), y)
            counts, sums = np.bincount(idx, minlength=n), np.bincount(idx, weights=e, minlength=n)
            out[name] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return out


def trajectory_entry(e: WindowErrors) -> dict[str, Any]:
    """``trajectory.<protocol>``: persistence/model error, reduction + CI, and each baseline's row
    (its own reduction over persistence, and the model's reduction below it)."""
    boot, pe, me = e.bootstrap(), e.persistence, e.model
    base: dict[str, Any] = {}
    for name in ("constant_velocity", "text_free"):
        b = e.baselines[name]
        vs = compare(boot, me, b)
        row = baseline_row(boot, b, pe)
        row.update(model_reduction_pct=vs["reduction_pct"], model_ci95=vs["ci95"], available=b is not None)
        if b is None:
            row["reason"] = TEXT_FREE_MISSING
        base[name] = row
    return {
        "persistence_error": float(pe.mean()),
        "model_error": float(me.mean()),
        "reduction_pct": _float(reduction(me.mean(), pe.mean())),
        "windows": len(me),
        "ci95": boot.ci(reduction, me, pe),
        "baselines": base,
    }


def language_entry(e: WindowErrors) -> dict[str, Any]:
    """``language.<protocol>``: each control's shuffled gap (+ CI) and what it adds over the
    text-free control; what the instruction adds over it; the text-input rows."""
    boot, tf = e.bootstrap(), e.baselines["text_free"]
    out: dict[str, Any] = {}
    for name, (co, sh) in e.controls.items():
        row: dict[str, Any] = {
            "gap_pct": _float(gap(sh.mean(), co.mean())),
            "correct_error": float(co.mean()),
            "shuffled_error": float(sh.mean()),
            "windows": len(co),
            "ci95": boot.ci(gap, sh, co),
        }
        if name != "correct":
            adds = compare(boot, co, tf)
            row.update(adds_pct=adds["reduction_pct"], adds_ci95=adds["ci95"])
        out["shuffled" if name == "correct" else name] = row
    adds = compare(boot, e.model, tf)
    out.update(text_adds_pct=adds["reduction_pct"], text_adds_ci95=adds["ci95"])
    out["text_free_error"] = None if tf is None else float(tf.mean())
    out["text_rows"] = text_rows_entry(e)
    if e.seed_controls:
        out["by_seed"] = by_seed_entry(e)
    return out


def by_seed_entry(e: WindowErrors) -> dict[str, Any]:
    """``language.<protocol>.by_seed``: at each seed the main model has (seed 0 on the main schedule,
    the extra seeds on theirs), what the instruction and each control add over the text-free control
    of that same seed (+ CI), their mean over the seeds (+ ``mean_adds_ci95``: the same clips
    resampled for every seed at once, so the interval holds the clips' noise, and the mean over
    seeds averages out much of one run's), and ``text_free_pair`` — what one text-free run adds over
    another of the same recipe and budget (the extra seeds): the size of a difference that one run's
    noise alone makes."""
    boot = e.bootstrap()
    runs = {"seed0": {"text": e.model, "text_free": e.baselines["text_free"]}}
    runs["seed0"].update({k: own for k, (own, _) in e.controls.items() if k != "correct"})
    for seed, controls in sorted(e.seed_controls.items()):
        runs[seed] = {"text": e.seeds.get(seed), **controls}
    out: dict[str, Any] = {"seeds": [s for s, r in runs.items() if r.get("text_free") is not None]}
    for source in ("text", "pseudo_text", "random_label"):
        per = {s: compare(boot, r.get(source), r["text_free"]) for s, r in runs.items() if s in out["seeds"]}
        per = {
            s: v for s, v in per.items() if v["reduction_pct"] is not None and np.isfinite(v["reduction_pct"])
        }
        # (source, text-free) per seed; both are defined wherever ``per`` has the seed
        pairs = [a for s in per for a in (runs[s][source], runs[s]["text_free"]) if a is not None]
        out[source] = {
            "adds_pct": {s: v["reduction_pct"] for s, v in per.items()},
            "adds_ci95": {s: v["ci95"] for s, v in per.items()},
            "mean_adds_pct": _float(np.mean([v["reduction_pct"] for v in per.values()])) if per else None,
            "mean_adds_ci95": boot.ci(_mean_adds, *pairs) if per else None,
        }
    extra = [s for s in out["seeds"] if s != "seed0"]
    pair = compare(boot, runs[extra[1]]["text_free"], runs[extra[0]]["text_free"]) if len(extra) > 1 else None
    out["text_free_pair"] = None if pair is None else {"seeds": extra[:2], **pair}
    return out


def _mean_adds(*pairs: np.ndarray) -> np.ndarray:
    """Resampled means ``(source_s, text_free_s)`` for each seed s → the mean over seeds of what the
    source adds over its seed's text-free run (vectorised over resamples)."""
    return np.mean([reduction(pairs[i], pairs[i + 1]) for i in range(0, len(pairs), 2)], axis=0)


def text_rows_entry(e: WindowErrors) -> dict[str, Any]:
    """The main dynamics' error under each text input, with its gap over the correct text (+ CI)
    on the windows where the input exists; shuffled inputs also give their spread over the draws."""
    rows: dict[str, Any] = {"correct": {"error": float(e.model.mean()), "windows": len(e.model)}}
    for name, v in e.text_rows.items():
        per_window = v if v.ndim == 1 else v.mean(axis=0)
        ok = np.isfinite(per_window)
        row: dict[str, Any] = {"error": None, "correct_error": None, "gap_pct": None, "ci95": None}
        row["windows"] = int(ok.sum())
        if ok.any():
            co, other = e.model[ok], per_window[ok]
            row.update(
                error=float(other.mean()),
                correct_error=float(co.mean()),
                gap_pct=_float(gap(other.mean(), co.mean())),
                ci95=e.select(ok).bootstrap().ci(gap, other, co),
            )
        if v.ndim == 2:
            draws = [_float(gap(d[ok].mean(), e.model[ok].mean())) if ok.any() else None for d in v]
            defined = [d for d in draws if d is not None and np.isfinite(d)]
            row.update(draws=len(v), gap_pct_draws=draws)
            row["gap_min"] = min(defined) if defined else None
            row["gap_max"] = max(defined) if defined else None
        rows[name] = row
    return rows


def seeds_entry(e: WindowErrors) -> dict[str, Any]:
    """``seeds.<protocol>``: each dynamics seed's reduction over persistence, and their spread."""
    pe = float(e.persistence.mean())
    red = [_float(reduction(float(v.mean()), pe)) for v in e.seeds.values()]
    return {
        "reduction_pct": dict(zip(e.seeds, red, strict=True)),
        "mean": float(np.mean(red)),
        "min": float(np.min(red)),
        "max": float(np.max(red)),
    }


def type_entry(e: WindowErrors) -> dict[str, Any]:
    """``by_instruction_type.<protocol>.<type>``: each baseline's and the model's error (reductions
    over persistence with CIs), the model's reduction below each baseline, and what it loses to."""
    boot, pe, me = e.bootstrap(), e.persistence, e.model
    out: dict[str, Any] = {"windows": len(me), "persistence": {"error": float(pe.mean())}}
    for name in ("constant_velocity", "text_free"):
        out[name] = baseline_row(boot, e.baselines[name], pe)
    out["model"] = baseline_row(boot, me, pe)
    out["model"]["vs"] = {n: compare(boot, me, e.baselines[n]) for n in ("constant_velocity", "text_free")}
    out["model_loses_to"] = [n for n, b in e.baselines.items() if b is not None and me.mean() > b.mean()]
    return out


def phrasing_entry(e: WindowErrors, phrasing: np.ndarray) -> dict[str, Any]:
    """``by_phrasing.<protocol>``: per phrasing set (in-template, held-out) the model's and the
    text-free control's error and what text adds (+ CI); ``retention_pct`` is the held-out gain
    as a share of the in-template gain, 100 · adds_heldout / adds_template (null unless both exist
    and the in-template gain is positive)."""
    out: dict[str, Any] = {}
    for kind in PHRASINGS:
        sub = e.select(phrasing == kind)
        if not len(sub.model):
            continue
        boot, tf = sub.bootstrap(), sub.baselines["text_free"]
        adds = compare(boot, sub.model, tf)
        out[kind] = {
            "windows": len(sub.model),
            "model_error": float(sub.model.mean()),
            "text_free_error": None if tf is None else float(tf.mean()),
            "persistence_error": float(sub.persistence.mean()),
            "text_adds_pct": adds["reduction_pct"],
            "text_adds_ci95": adds["ci95"],
        }
    a_t = out.get("template", {}).get("text_adds_pct")
    a_h = out.get("heldout", {}).get("text_adds_pct")
    ok = a_t is not None and a_h is not None and a_t > 0
    out["retention_pct"] = 100.0 * a_h / a_t if ok else None
    out["paired"] = paired_wording_entry(e)
    return out


def _kept(heldout: np.ndarray, template: np.ndarray, text_free: np.ndarray) -> np.ndarray:
    """100 · (what held-out wording adds over text-free) / (what in-template wording adds)."""
    a_t = reduction(template, text_free)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(a_t > 0, 100.0 * reduction(heldout, text_free) / a_t, np.nan)


def paired_wording_entry(e: WindowErrors) -> dict[str, Any] | None:
    """``by_phrasing.<protocol>.paired``: every window with its task worded every in-template and
    every held-out way (the text rows of :func:`wording_errors`), what each wording adds over the
    text-free control and ``retention_pct``, the share of the in-template gain the held-out wording
    keeps on the same windows (+ ``retention_ci95``); None without the rows or the control."""
    t, h, tf = e.text_rows.get(WORDINGS[0]), e.text_rows.get(WORDINGS[1]), e.baselines["text_free"]
    if t is None or h is None or tf is None:
        return None
    ok = np.isfinite(t) & np.isfinite(h)
    if not ok.any():
        return None
    boot, (t, h, tf) = e.select(ok).bootstrap(), (t[ok], h[ok], tf[ok])
    return {
        "windows": int(ok.sum()),
        "template_error": float(t.mean()),
        "heldout_error": float(h.mean()),
        "text_free_error": float(tf.mean()),
        "template_adds_pct": _float(reduction(t.mean(), tf.mean())),
        "heldout_adds_pct": _float(reduction(h.mean(), tf.mean())),
        "retention_pct": _float(_kept(h.mean(), t.mean(), tf.mean())),
        "retention_ci95": boot.ci(_kept, h, t, tf),
    }
