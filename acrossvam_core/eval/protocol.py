"""The paper's evaluation protocol (§4, App. A–B) as one function: every row, control, oracle and seed.

Rows (future video, all future pixels; each metric the mean over future frames of its per-frame value,
then the mean over clips — see docs/metrics.md):

- ``persistence``: copies the last context frame ``x_C``;
- ``raw_generation``: the decoder's ``g_t`` from rolled-out particles;
- ``fixed_alpha``: ``g_t`` delivered through the fixed particle-alpha mask;
- ``learned_mask``: delivered through each learned mask seed (mean ± sample s.d. over seeds);
- ``particle_oracle``: the same decoder and mask fed ground-truth future particles (an upper bound);
- ``pixel_oracle``: per pixel, whichever of ``g_t`` and ``x_C`` is closer to the truth (an upper bound).

Nothing here selects anything: checkpoints, masks and thresholds were chosen on validation data during
training, and every test row is computed once from the frozen checkpoint.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from acrossvam_core.common.bootstrap import Bootstrap, difference
from acrossvam_core.common.cache import ParticleCache, build_particle_cache
from acrossvam_core.common.frames import to_uint8
from acrossvam_core.common.lpips import load_lpips, lpips_unavailable_reason
from acrossvam_core.common.metrics import frame_scores, motion_region
from acrossvam_core.common.windows import (
    WindowSet,
    per_window_error,
    persistence,
    persistence_frames,
    resampling_units,
    rollout_all,
    window_set,
)
from acrossvam_core.data.dataset import Clip, Dataset, open_dataset
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.errors import DataError, UsageError
from acrossvam_core.eval.proposal_path import evaluate_proposal_path
from acrossvam_core.eval.trajectory import evaluate_trajectories
from acrossvam_core.inference import DecodeStack, decode_future, encode_context
from acrossvam_core.model.delivery import deliver
from acrossvam_core.model.world_model import AcrossVAM, load_checkpoint
from acrossvam_core.sources import check_particles

C = CONTEXT_FRAMES
ROWS = ("persistence", "raw_generation", "fixed_alpha", "learned_mask", "particle_oracle", "pixel_oracle")
PARTICLE_FIELDS = ("px", "py", "sx", "sy", "d", "q")  # D = 6 in predictions.npz
METRICS_SCHEMA_VERSION = 1


@dataclass
class FrameScores:
    """Per-clip, per-future-step scores of one row: arrays (N, F); motion PSNR NaN on static clips."""

    psnr: list[np.ndarray] = field(default_factory=list)
    ssim: list[np.ndarray] = field(default_factory=list)
    lpips: list[np.ndarray] = field(default_factory=list)
    motion_psnr: list[np.ndarray] = field(default_factory=list)

    def add(self, pred: np.ndarray, gt: np.ndarray, region: np.ndarray, lpips: Any) -> None:
        for k, v in frame_scores(pred, gt, region, lpips).items():
            getattr(self, k).append(v)

    def summary(self, lpips_available: bool) -> dict[str, Any]:
        per_clip = {k: np.stack(getattr(self, k)) for k in ("psnr", "ssim", "lpips", "motion_psnr")}
        out: dict[str, Any] = {}
        for k, v in per_clip.items():
            clip_means = np.nanmean(v, axis=1) if k == "motion_psnr" else v.mean(axis=1)
            valid = clip_means[np.isfinite(clip_means)]
            out[k] = float(valid.mean()) if valid.size else None
        if not lpips_available:
            out["lpips"] = None
            out["lpips_reason"] = lpips_unavailable_reason("alex")
        out["n_frames"] = int(per_clip["psnr"].size)
        out["n_clips"] = int(per_clip["psnr"].shape[0])
        out["motion_psnr_clips"] = int(np.isfinite(per_clip["motion_psnr"]).any(axis=1).sum())
        out["psnr_per_step"] = [float(x) for x in per_clip["psnr"].mean(axis=0)]
        return out


def evaluate_video(
    model: AcrossVAM,
    clips: list[Clip],
    cache: Any,
    geometry_pred: np.ndarray,
    geometry_gt: np.ndarray,
    mask_seeds: list[str],
    *,
    progress: bool = True,
) -> dict[str, Any]:
    """Every video row over ``clips``; also returns the arrays for predictions.npz."""
    lp = load_lpips("alex")
    stack = DecodeStack.from_model(model)
    rows: dict[str, FrameScores] = {r: FrameScores() for r in ROWS if r != "learned_mask"}
    seeds = {s: FrameScores() for s in mask_seeds}
    arrays: dict[str, list[np.ndarray]] = {"gt": [], "delivered": [], "raw": [], "persistence": []}
    rows_idx = cache.index([c.clip_id for c in clips])
    for i, clip in enumerate(tqdm(clips, desc="eval video", unit="clip", disable=not progress)):
        gt = clip.frames[C:]
        region = motion_region(clip.masks[:, 0])  # type: ignore[index]
        ctx = encode_context(
            model,
            stack,
            clip_id=clip.clip_id,
            frames=clip.frames[:C],
            geometry=torch.from_numpy(geometry_pred[i, :C])[None].float(),  # context rows: context masks only
            appearance=torch.from_numpy(cache.appearance[rows_idx[i], :C])[None].float(),
            background=torch.from_numpy(cache.background[rows_idx[i], :C])[None].float(),
        )
        out = decode_future(
            model, stack, ctx, torch.from_numpy(geometry_pred[i, C:])[None].float(), mask_seeds=mask_seeds
        )
        pers = persistence_frames(clip.frames)
        raw = to_uint8(out["raw"])
        rows["persistence"].add(pers, gt, region, lp)
        rows["raw_generation"].add(raw, gt, region, lp)
        rows["fixed_alpha"].add(to_uint8(out["fixed_alpha"]), gt, region, lp)
        for s in mask_seeds:
            seeds[s].add(to_uint8(deliver(out["masks"][s], out["raw"], out["x_c"])), gt, region, lp)
        oracle = decode_future(
            model, stack, ctx, torch.from_numpy(geometry_gt[i, C:])[None].float(), mask_seeds=mask_seeds[:1]
        )
        rows["particle_oracle"].add(to_uint8(oracle["delivered"]), gt, region, lp)
        better = np.abs(raw.astype(np.int16) - gt).sum(-1) < np.abs(pers.astype(np.int16) - gt).sum(-1)
        rows["pixel_oracle"].add(np.where(better[..., None], raw, pers), gt, region, lp)
        for k, v in (
            ("gt", gt),
            ("delivered", to_uint8(out["delivered"])),
            ("raw", raw),
            ("persistence", pers),
        ):
            arrays[k].append(v)
    available = lp is not None
    summary = {name: sc.summary(available) for name, sc in rows.items()}
    per_seed = {s: sc.summary(available) for s, sc in seeds.items()}
    summary["learned_mask"] = _mean_std(per_seed)
    summary["learned_mask"]["seeds"] = per_seed
    _psnr_gains(summary, rows, seeds, resampling_units([c.clip_id for c in clips], [c.group for c in clips]))
    return {"rows": {r: summary[r] for r in ROWS}, "arrays": {k: np.stack(v) for k, v in arrays.items()}}


def _psnr_gains(
    summary: dict[str, Any], rows: dict[str, FrameScores], seeds: dict[str, FrameScores], units: list[str]
) -> None:
    """Each row's PSNR difference over persistence (``psnr_vs_persistence``, the mean over clips of the
    clip differences) and its bootstrap ``psnr_vs_persistence_ci95``; learned_mask: seeds averaged."""
    per_clip = {name: np.stack(sc.psnr).mean(axis=1) for name, sc in rows.items()}
    per_clip["learned_mask"] = np.mean([np.stack(sc.psnr).mean(axis=1) for sc in seeds.values()], axis=0)
    base = per_clip["persistence"]
    boot = Bootstrap.over(units)
    for name, v in per_clip.items():
        if name != "persistence":
            summary[name]["psnr_vs_persistence"] = float((v - base).mean())
            summary[name]["psnr_vs_persistence_ci95"] = boot.ci(difference, v, base)


def _mean_std(per_seed: dict[str, dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k in ("psnr", "ssim", "lpips", "motion_psnr"):
        vals = [v[k] for v in per_seed.values() if v[k] is not None]
        out[k] = float(np.mean(vals)) if vals else None
        out[f"{k}_std"] = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
    first = next(iter(per_seed.values()))
    out.update(
        n_frames=first["n_frames"],
        n_clips=first["n_clips"],
        n_seeds=len(per_seed),
        motion_psnr_clips=first["motion_psnr_clips"],
        psnr_per_step=list(np.mean([v["psnr_per_step"] for v in per_seed.values()], axis=0)),
    )
    return out


def run_evaluation(
    data: str | Path,
    checkpoint: str | Path,
    out: str | Path,
    *,
    split: str = "test",
    seeds: tuple[int, ...] = (0, 1, 2),
    protocol: str = "standard",
    particles: str = "auto",
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a checkpoint on one split; writes metrics.json, report.md, plots and predictions.npz.

    The video rows use the clips of ``protocol`` (the paper's setting: ``standard``); trajectory
    metrics and language controls are reported for every protocol. The main table uses mask
    particles; ``particles`` ``auto`` (with a proposal encoder in the checkpoint) or ``proposals``
    adds the mask-free path with the masks withheld (``proposal_path``), ``masks`` leaves it out.
    """
    t0 = time.perf_counter()
    # Every input is checked before anything is computed or written.
    full = open_dataset(data)
    ds: Dataset = full.split(split)
    if not any(c.has_masks for c in ds):
        raise DataError(f"{data}: split {split!r} has {len(ds)} clips and none with masks: nothing to score")
    loaded = load_checkpoint(checkpoint)
    model = loaded.model
    missing = [f"seed{s}" for s in seeds if f"seed{s}" not in model.masks]
    if missing:
        raise UsageError(f"checkpoint {checkpoint} has no blend mask(s) {', '.join(missing)}")
    check_particles(model, particles)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = build_particle_cache(ds, model.codec, model.codec_hash(), full.root / ".cache", progress=progress)
    ws = window_set(ds, cache)
    traj = evaluate_trajectories(model, ws)
    pred = traj.pop("predictions")
    sel = [i for i, p in enumerate(ws.protocols) if p == protocol] or list(range(len(ws.clip_ids)))
    clips = [ds[ws.clip_ids[i]] for i in sel]
    video = evaluate_video(
        model, clips, cache, pred[sel], ws.y[sel], [f"seed{s}" for s in seeds], progress=progress
    )
    lp = load_lpips("alex")
    metrics: dict[str, Any] = {
        "schema_version": METRICS_SCHEMA_VERSION,
        "split": split,
        "n_clips": len(ws.clip_ids),
        "video_protocol": protocol if len(sel) < len(ws.clip_ids) or protocol in ws.protocols else "all",
        "video_clips": len(clips),
        "checkpoint": loaded.hash,
        "checkpoint_path": str(checkpoint),
        "data": str(data),
        "lpips_backbone": lp.backbone if lp is not None else None,
        "lpips_unavailable": lpips_unavailable_reason("alex"),
        "rows": video["rows"],
        **traj,
        "dynamics_budgets": dynamics_budgets(loaded.extra, sorted(model.variants)),
        "seconds": None,
        "particles_fields": list(PARTICLE_FIELDS),
    }
    metrics["leave_one_robot_out"] = _leave_one_robot_out(model, ws)
    if particles == "proposals" or (particles == "auto" and model.proposals is not None):
        metrics["proposal_path"] = evaluate_proposal_path(
            model, [ds[i] for i in ws.clip_ids], ws, progress=progress
        )
    _save_predictions(out / "predictions.npz", cache, ws, pred, sel, video["arrays"])
    metrics["seconds"] = round(time.perf_counter() - t0, 1)
    _ledger(full.root, loaded.hash, split, metrics)
    _write_outputs(metrics, out)
    return metrics


def dynamics_budgets(extra: dict[str, Any], variants: list[str]) -> dict[str, Any]:
    """Steps, batch and seed of the main dynamics and each variant, from the checkpoint's provenance
    (``dynamics_runs``); for a checkpoint trained before that record, from its training schedule
    (then ``recorded`` is false: variants ran ``variant_steps``, as that pipeline did)."""
    prov = extra.get("provenance", {})
    if "dynamics_runs" in prov:
        return {name: {**run, "recorded": True} for name, run in prov["dynamics_runs"].items()}
    tc = prov.get("train_config")
    if not tc:
        return {}
    dyn, seed = tc["dynamics"], prov.get("seed")
    out = {"main": {"steps": dyn["steps"], "batch": dyn["batch"], "seed": seed, "recorded": False}}
    for name in variants:
        offset = int(name[4:]) if name.startswith("seed") and name[4:].isdigit() else 0
        run_seed = seed + offset if isinstance(seed, int) else None
        out[name] = {"steps": tc["variant_steps"], "batch": dyn["batch"], "seed": run_seed, "recorded": False}
    return out


def _save_predictions(
    path: Path, cache: ParticleCache, ws: WindowSet, pred: np.ndarray, sel: list[int], arrays: dict[str, Any]
) -> None:
    """predictions.npz: the video clips' ids, predicted and true particles (every window frame; the
    truth's context rows from the cache, so the file holds the full-window truth) and frames."""
    gt_geom = ws.y.copy()
    gt_geom[:, :C] = cache.geometry[cache.index(ws.clip_ids)][:, :C]
    np.savez_compressed(
        path,
        clip_ids=np.array([ws.clip_ids[i] for i in sel]),
        particles_pred=pred[sel].astype(np.float32),
        particles_gt=gt_geom[sel].astype(np.float32),
        **arrays,
    )


def _leave_one_robot_out(model: AcrossVAM, ws: Any) -> dict[str, Any]:
    """Held-out-robot dynamics variants (``loro_<robot>``, trained without that robot) scored on that
    robot's windows, beside the main dynamics (which saw the robot in training) on the same windows."""
    from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower

    out: dict[str, Any] = {}
    names = [n for n in sorted(model.variants) if n.startswith("loro_")]
    if not names:
        return out
    text = TextEmbeddingCache(build_text_tower(model.config.text_tower))
    for name in names:
        robot = name[len("loro_") :]
        idx = [i for i, r in enumerate(ws.robots) if r == robot]
        if not idx:
            continue
        y = ws.y[idx]
        e = text.encode([ws.instructions[i] for i in idx])
        pe = float(per_window_error(persistence(y), y).mean())
        held = float(per_window_error(rollout_all(model.dynamics_variant(name), y, e), y).mean())
        seen = float(per_window_error(rollout_all(model.dynamics, y, e), y).mean())
        out[robot] = {
            "windows": len(idx),
            "persistence_error": pe,
            "reduction_pct": 100 * (1 - held / pe),
            "in_distribution_reduction_pct": 100 * (1 - seen / pe),
        }
    return out


def _ledger(root: Path, ckpt_hash: str, split: str, metrics: dict[str, Any]) -> None:
    """Record test evaluations per checkpoint; a repeat is flagged in the metrics, never re-selected."""
    if split != "test":
        return
    path = root / ".cache" / "test-evaluations.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    ledger = json.loads(path.read_text()) if path.is_file() else {}
    previous = ledger.get(ckpt_hash)
    metrics["test_evaluation"] = {
        "first": previous is None,
        "first_at": previous or time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    if previous is None:
        ledger[ckpt_hash] = metrics["test_evaluation"]["first_at"]
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(ledger, indent=1))
        tmp.replace(path)


def _write_outputs(metrics: dict[str, Any], out: Path) -> None:
    """``metrics.json`` (strict JSON: an undefined value is ``null``) and ``report.md`` beside it."""
    from acrossvam_core.eval.report import write_report

    text = json.dumps(_json_safe(metrics), indent=1, default=_json_default, allow_nan=False)
    (out / "metrics.json").write_text(text)
    write_report(metrics, out)


def _json_safe(x: Any) -> Any:
    """``x`` with every NaN or infinite number (an undefined value) replaced by None (JSON ``null``)."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    return x


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))
