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

import copy
import json
import logging
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from acrossvam_core.common import text_sources
from acrossvam_core.common.bootstrap import Bootstrap, difference
from acrossvam_core.common.cache import ParticleCache, build_particle_cache
from acrossvam_core.common.frames import to_uint8
from acrossvam_core.common.lpips import load_lpips, lpips_unavailable_reason
from acrossvam_core.common.metrics import frame_scores, motion_region, worse_pixel_fraction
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
from acrossvam_core.data.format import CONTEXT_FRAMES, FRAME_DT
from acrossvam_core.data.importing import STEP_TOLERANCE
from acrossvam_core.errors import DataError, UsageError
from acrossvam_core.eval.mask_free import (
    camera_groups,
    compact_rows,
    compact_trajectory,
    mask_free_summary,
    proposal_windows,
    view_groups,
)
from acrossvam_core.eval.proposal_path import evaluate_proposal_path
from acrossvam_core.eval.trajectory import evaluate_trajectories
from acrossvam_core.inference import (
    DecodeStack,
    decode_dtype,
    decode_future,
    encode_context,
    precision_name,
    warp_future,
)
from acrossvam_core.model.delivery import deliver
from acrossvam_core.model.world_model import AcrossVAM, load_checkpoint
from acrossvam_core.sources import check_particles

log = logging.getLogger("acrossvam")
C = CONTEXT_FRAMES
ROWS = (
    "persistence",
    "raw_generation",
    "fixed_alpha",
    "learned_mask",
    "particle_oracle",
    "pixel_oracle",
    "particle_warp",
    "particle_warp_oracle",
)
PARTICLE_FIELDS = ("px", "py", "sx", "sy", "d", "q")  # D = 6 in predictions.npz
METRICS_SCHEMA_VERSION = 1
SCORE_FIELDS = ("psnr", "ssim", "lpips", "motion_psnr", "px_worse_than_persistence")


@dataclass
class FrameScores:
    """Per-clip, per-future-step scores of one row: arrays (N, F); motion PSNR NaN on static clips;
    ``px_worse_than_persistence`` the fraction of pixels worse than persistence's
    (:func:`worse_pixel_fraction`)."""

    psnr: list[np.ndarray] = field(default_factory=list)
    ssim: list[np.ndarray] = field(default_factory=list)
    lpips: list[np.ndarray] = field(default_factory=list)
    motion_psnr: list[np.ndarray] = field(default_factory=list)
    px_worse_than_persistence: list[np.ndarray] = field(default_factory=list)

    def add(self, pred: np.ndarray, gt: np.ndarray, region: np.ndarray, lpips: Any, pers: np.ndarray) -> None:
        """One clip's future frames ``pred`` against ``gt`` (and persistence's ``pers``)."""
        for k, v in frame_scores(pred, gt, region, lpips).items():
            getattr(self, k).append(v)
        self.px_worse_than_persistence.append(worse_pixel_fraction(pred, pers, gt))

    def extend(self, other: FrameScores) -> None:
        """Append ``other``'s clips after these (a later shard of the same rows)."""
        for k in SCORE_FIELDS:
            getattr(self, k).extend(getattr(other, k))

    def summary(self, lpips_available: bool) -> dict[str, Any]:
        per_clip = {k: np.stack(getattr(self, k)) for k in SCORE_FIELDS}
        out: dict[str, Any] = {}
        for k in per_clip:
            clip_means = _clip_means(self, k)  # motion PSNR: NaN for a clip without a motion region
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


@dataclass
class VideoScores:
    """Every video row's per-clip scores (and each learned-mask seed's), in clip order, with each
    clip's bootstrap resampling unit: summarised over any subset of the clips (a view, a camera)."""

    rows: dict[str, FrameScores]
    seeds: dict[str, FrameScores]
    units: list[str]
    lpips_available: bool

    def select(self, idx: list[int]) -> VideoScores:
        """The scores of clips ``idx``."""

        def pick(sc: FrameScores) -> FrameScores:
            return FrameScores(*([getattr(sc, k)[i] for i in idx] for k in SCORE_FIELDS))

        return VideoScores(
            {k: pick(v) for k, v in self.rows.items()},
            {k: pick(v) for k, v in self.seeds.items()},
            [self.units[i] for i in idx],
            self.lpips_available,
        )

    def summary(self) -> dict[str, Any]:
        """Each row's means over the clips, and its PSNR gain over persistence with a bootstrap CI;
        ``learned_mask``: the mean ± s.d. over the seeds, each seed's row under ``seeds``."""
        summary = {name: sc.summary(self.lpips_available) for name, sc in self.rows.items()}
        per_seed = {s: sc.summary(self.lpips_available) for s, sc in self.seeds.items()}
        summary["learned_mask"] = _mean_std(per_seed)
        summary["learned_mask"]["seeds"] = per_seed
        _psnr_gains(summary, self.rows, self.seeds, self.units)
        return {r: summary[r] for r in ROWS}


def evaluate_video(
    model: AcrossVAM,
    clips: list[Clip],
    cache: Any,
    geometry_pred: np.ndarray,
    geometry_gt: np.ndarray,
    mask_seeds: list[str],
    *,
    progress: bool = True,
    ray: str = "off",
    decode: torch.dtype = torch.bfloat16,
) -> dict[str, Any]:
    """Every video row over ``clips`` (motion region: the clips' robot masks), decoded in ``decode``;
    also returns the arrays for predictions.npz. ``ray``: :func:`score_video`."""
    regions = [motion_region(c.masks[:, 0]) for c in clips]  # type: ignore[index]
    inputs = VideoInputs(cache, geometry_pred, geometry_gt, regions, mask_seeds, decode=decode)
    scores, arrays = score_video(model, clips, inputs, progress=progress, ray=ray)
    return {"rows": scores.summary(), "arrays": arrays}


@dataclass(frozen=True)
class VideoInputs:
    """What the video rows read besides the clips: the particle cache (context appearance and
    background), predicted and true geometry (N, T, K, 6), each clip's motion region (H, W) bool,
    the learned-mask seeds, optionally each clip's resampling unit (default: clip or group), and the
    decoder's dtype (:class:`~acrossvam_core.inference.DecodeStack`; bf16: the committed metrics)."""

    cache: Any
    geometry_pred: np.ndarray
    geometry_gt: np.ndarray
    regions: list[np.ndarray]
    mask_seeds: list[str]
    units: list[str] | None = None
    decode: torch.dtype = torch.bfloat16


def score_video(
    model: AcrossVAM, clips: list[Clip], inputs: VideoInputs, *, progress: bool = True, ray: str = "off"
) -> tuple[VideoScores, dict[str, np.ndarray]]:
    """Per-clip scores of every video row over ``clips``, and the arrays for predictions.npz.

    With ``ray`` (``auto`` or a cluster address) the clips are scored in shards (of
    :func:`~acrossvam_core.cluster.shard_size`, or :data:`SHARD_CLIPS` where set) as Ray tasks (each
    gets the model once and its clips' arrays, so the nodes need no shared disk), and the shards'
    scores are joined in clip order: the same figures. Each task runs torch with this process's
    intra-op thread count: the CPU convolutions' float sums depend on it (LPIPS moved by ~1e-9 with one
    thread instead of two)."""
    from acrossvam_core.cluster import uses_ray

    items = (_video_clip(clip, inputs, i) for i, clip in enumerate(clips))
    if uses_ray(ray):
        parts = _score_on_ray(model, items, len(clips), inputs, ray)
    else:
        bar = tqdm(items, total=len(clips), desc="eval video", unit="clip", disable=not progress)
        parts = [_score_clips(model, DecodeStack.from_model(model, inputs.decode), bar, inputs.mask_seeds)]
    rows, seeds, arrays = parts[0]
    for more_rows, more_seeds, more_arrays in parts[1:]:  # later shards, in clip order
        for name, sc in (*more_rows.items(), *more_seeds.items()):
            (rows if name in rows else seeds)[name].extend(sc)
        for k, v in more_arrays.items():
            arrays[k] += v
    units = inputs.units or resampling_units([c.clip_id for c in clips], [c.group for c in clips])
    scores = VideoScores(rows, seeds, units, load_lpips("alex") is not None)
    return scores, {k: np.stack(v) for k, v in arrays.items()}


SHARD_CLIPS: int | None = None  # clips per Ray task of the video rows (None: by the cluster's CPUs)


def _score_on_ray(
    model: AcrossVAM, items: Iterator[VideoClip], n: int, inputs: VideoInputs, ray: str
) -> list[ShardScores]:
    """The clips' scores as Ray tasks, one per shard, in clip order. The tasks run on the cluster's
    CPUs (a model on a GPU is sent as a CPU copy) with this process's torch thread count and decode
    in ``inputs.decode``."""
    from acrossvam_core.cluster import chunks, cluster_cpus, connected, map_ordered, shard_size

    on_cpu = model if next(model.parameters()).is_cpu else copy.deepcopy(model).cpu()
    with connected(ray) as cluster:
        shards = chunks(items, SHARD_CLIPS or shard_size(n, cluster_cpus(cluster)))
        shared = ShardShared(on_cpu, inputs.mask_seeds, torch.get_num_threads(), inputs.decode)
        return list(map_ordered(_score_shard, shards, target=ray, shared=shared))


@dataclass(frozen=True)
class VideoClip:
    """What the video rows read of one clip: its frames uint8 (T, H, W, 3), motion region (H, W),
    predicted and true geometry (T, K, 6), its cached context appearance and background, and the
    part masks of its last context frame (K, H, W) float32 — (0,) for a clip without masks, whose
    particle-guided warp then selects parts by the codec's alpha."""

    clip_id: str
    frames: np.ndarray
    region: np.ndarray
    geometry_pred: np.ndarray
    geometry_gt: np.ndarray
    appearance: np.ndarray
    background: np.ndarray
    context_masks: np.ndarray


def _video_clip(clip: Clip, inputs: VideoInputs, i: int) -> VideoClip:
    row = int(inputs.cache.index([clip.clip_id])[0])
    return VideoClip(
        clip.clip_id,
        np.asarray(clip.frames),
        inputs.regions[i],
        inputs.geometry_pred[i],
        inputs.geometry_gt[i],
        np.asarray(inputs.cache.appearance[row, :C]),
        np.asarray(inputs.cache.background[row, :C]),
        np.zeros(0, np.float32) if clip.masks is None else np.asarray(clip.masks[C - 1], np.float32),
    )


ShardScores = tuple[dict[str, FrameScores], dict[str, FrameScores], dict[str, list[np.ndarray]]]


@dataclass(frozen=True)
class ShardShared:
    """What every Ray task of the video rows gets once: the model (on the CPU), the mask seeds, the
    driver's torch thread count and the decode dtype."""

    model: AcrossVAM
    mask_seeds: list[str]
    threads: int
    decode: torch.dtype


def _score_shard(shared: ShardShared, items: list[VideoClip]) -> ShardScores:
    """A Ray task: one shard's video scores (the model arrives on the CPU; the driver's thread count)."""
    model, mask_seeds = shared.model, shared.mask_seeds
    torch.set_num_threads(shared.threads)
    # Arrays from Ray's object store are read-only; torch wants to own writable ones.
    arrays = [f.name for f in fields(VideoClip)[1:]]
    writable = [VideoClip(it.clip_id, *(np.array(getattr(it, a)) for a in arrays)) for it in items]
    return _score_clips(model.eval(), DecodeStack.from_model(model, shared.decode), writable, mask_seeds)


@torch.inference_mode()
def _score_clips(
    model: AcrossVAM, stack: DecodeStack, items: Iterable[VideoClip], mask_seeds: list[str]
) -> ShardScores:
    """Every video row's per-clip scores of ``items`` (in order), and their arrays for predictions.npz."""
    lp = load_lpips("alex")
    dev = next(model.parameters()).device
    rows: dict[str, FrameScores] = {r: FrameScores() for r in ROWS if r != "learned_mask"}
    seeds = {s: FrameScores() for s in mask_seeds}
    arrays: dict[str, list[np.ndarray]] = {"gt": [], "delivered": [], "raw": [], "persistence": []}

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x))[None].to(dev).float()

    for item in items:
        gt, region = item.frames[C:], item.region
        ctx = encode_context(
            model,
            stack,
            clip_id=item.clip_id,
            frames=item.frames[:C],
            geometry=tensor(item.geometry_pred[:C]),  # context rows only
            appearance=tensor(item.appearance),
            background=tensor(item.background),
            part_masks=tensor(item.context_masks) if item.context_masks.size else None,
        )
        out = decode_future(model, stack, ctx, tensor(item.geometry_pred[C:]), mask_seeds=mask_seeds)
        pers = persistence_frames(item.frames)
        raw = to_uint8(out["raw"])
        rows["persistence"].add(pers, gt, region, lp, pers)
        rows["raw_generation"].add(raw, gt, region, lp, pers)
        rows["fixed_alpha"].add(to_uint8(out["fixed_alpha"]), gt, region, lp, pers)
        for s in mask_seeds:
            seeds[s].add(to_uint8(deliver(out["masks"][s], out["raw"], out["x_c"])), gt, region, lp, pers)
        oracle = decode_future(model, stack, ctx, tensor(item.geometry_gt[C:]), mask_seeds=mask_seeds[:1])
        rows["particle_oracle"].add(to_uint8(oracle["delivered"]), gt, region, lp, pers)
        for row, geom in (("particle_warp", item.geometry_pred), ("particle_warp_oracle", item.geometry_gt)):
            rows[row].add(to_uint8(warp_future(model, ctx, tensor(geom[C:]))), gt, region, lp, pers)
        better = np.abs(raw.astype(np.int16) - gt).sum(-1) < np.abs(pers.astype(np.int16) - gt).sum(-1)
        rows["pixel_oracle"].add(np.where(better[..., None], raw, pers), gt, region, lp, pers)
        for k, v in (
            ("gt", gt),
            ("delivered", to_uint8(out["delivered"])),
            ("raw", raw),
            ("persistence", pers),
        ):
            arrays[k].append(v)
    return rows, seeds, arrays


def _psnr_gains(
    summary: dict[str, Any], rows: dict[str, FrameScores], seeds: dict[str, FrameScores], units: list[str]
) -> None:
    """Each row's PSNR, SSIM and motion-region PSNR difference over persistence
    (``psnr_vs_persistence``, the mean over clips of the clip differences; ``ssim_…`` and
    ``motion_psnr_…`` alike, the latter over the clips with a motion region), their bootstrap
    ``…_ci95`` and the share of clips where the row's PSNR is above persistence's; learned_mask:
    seeds averaged."""
    for metric in ("psnr", "ssim", "motion_psnr"):
        per_clip = {name: _clip_means(sc, metric) for name, sc in rows.items()}
        per_clip["learned_mask"] = np.mean([_clip_means(sc, metric) for sc in seeds.values()], axis=0)
        base = per_clip["persistence"]
        keep = np.flatnonzero(np.isfinite(base) & np.isfinite(per_clip["learned_mask"]))
        if not keep.size:
            continue
        boot = Bootstrap.over([units[i] for i in keep])
        for name, v in per_clip.items():
            if name != "persistence":
                a, b = v[keep], base[keep]
                summary[name][f"{metric}_vs_persistence"] = float((a - b).mean())
                summary[name][f"{metric}_vs_persistence_ci95"] = boot.ci(difference, a, b)
                if metric == "psnr":
                    summary[name]["psnr_above_persistence_share"] = float((a > b).mean())


def _clip_means(sc: FrameScores, metric: str) -> np.ndarray:
    """Per clip, the mean of ``metric`` over its frames; motion PSNR over the frames that have a
    motion region (NaN for a clip with none)."""
    v = np.stack(getattr(sc, metric)).astype(np.float64)
    if metric != "motion_psnr":
        return v.mean(axis=1)
    n = np.isfinite(v).sum(axis=1)
    total = np.where(np.isfinite(v), v, 0.0).sum(axis=1)
    return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def _mean_std(per_seed: dict[str, dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k in SCORE_FIELDS:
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


@dataclass
class Scored:
    """One evaluation's figures before they become metrics.json: the headline windows ``ws`` and
    their trajectory figures, the headline video rows, what predictions.npz saves (``saved``: cache,
    windows, rollouts, video-clip indices, arrays) and further metrics keys (``extra``)."""

    ws: WindowSet
    traj: dict[str, Any]
    rows: dict[str, Any]
    video_clips: int
    video_protocol: str
    saved: tuple[ParticleCache, WindowSet, np.ndarray, list[int], dict[str, np.ndarray]]
    extra: dict[str, Any] = field(default_factory=dict)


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
    device: str | torch.device = "cpu",
    ray: str = "off",
    decode: str = "bf16",
) -> dict[str, Any]:
    """Evaluate a checkpoint on one split; writes metrics.json, report.md, plots and predictions.npz.

    The video rows use the clips of ``protocol`` (the paper's setting: ``standard``); trajectory
    metrics and language controls are reported for every protocol. The main table uses mask
    particles; ``particles`` ``auto`` (with a proposal encoder in the checkpoint) or ``proposals``
    adds the mask-free path with the masks withheld (``proposal_path``), ``masks`` leaves it out.
    A split whose clips have no masks (real video) is scored on the proposal path against a
    stand-in truth (:mod:`acrossvam_core.eval.mask_free`).

    The model runs on ``device``; ``ray`` (``auto`` or a cluster address) scores the video rows'
    clips as Ray tasks on the CPUs of a cluster (:func:`score_video`), with the same metrics.
    ``decode`` (:func:`~acrossvam_core.inference.decode_dtype`: bf16, the committed metrics', fp32 or
    auto) is the decoder's precision, recorded as ``decode_precision``.
    """
    t0 = time.perf_counter()
    # Every input is checked before anything is computed or written.
    dtype = decode_dtype(decode)
    full = open_dataset(data)
    ds: Dataset = full.split(split)
    masked = any(c.has_masks for c in ds)
    _check_something_to_score(full, ds, split, particles)
    loaded = load_checkpoint(checkpoint, device=device)
    model = loaded.model
    _check_checkpoint(model, checkpoint, seeds, particles)
    if not masked and model.proposals is None:
        raise UsageError(
            f"{data}: split {split!r} has {len(ds)} clips and none with masks, and checkpoint "
            f"{checkpoint} has no proposal encoder: nothing to score"
        )
    step = frame_step_check(loaded.extra, list(ds))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mask_seeds = [f"seed{s}" for s in seeds]
    how = VideoRun(protocol=protocol, progress=progress, ray=ray, decode=dtype)
    if masked:
        sc = _score_masked(model, full, ds, mask_seeds, how=how, particles=particles)
    else:
        sc = _score_mask_free(model, list(ds), mask_seeds, how=how)
    lp = load_lpips("alex")
    metrics: dict[str, Any] = {
        "schema_version": METRICS_SCHEMA_VERSION,
        "split": split,
        "n_clips": len(sc.ws.clip_ids),
        "video_protocol": sc.video_protocol,
        "video_clips": sc.video_clips,
        "checkpoint": loaded.hash,
        "checkpoint_path": str(checkpoint),
        "data": str(data),
        "lpips_backbone": lp.backbone if lp is not None else None,
        "lpips_unavailable": lpips_unavailable_reason("alex"),
        "rows": sc.rows,
        **sc.traj,
        "dynamics_budgets": dynamics_budgets(loaded.extra, sorted(model.variants)),
        "seconds": None,
        "particles_fields": list(PARTICLE_FIELDS),
        "frame_step": step,
        "device": str(device),
        "decode_precision": precision_name(dtype),
    }
    metrics["leave_one_robot_out"] = _leave_one_robot_out(model, sc.ws)
    metrics.update(sc.extra)
    _save_predictions(out / "predictions.npz", *sc.saved)
    metrics["seconds"] = round(time.perf_counter() - t0, 1)
    _ledger(full.root, loaded.hash, split, metrics)
    _write_outputs(metrics, out)
    return metrics


def _check_checkpoint(
    model: AcrossVAM, checkpoint: str | Path, seeds: tuple[int, ...], particles: str
) -> None:
    """One line (UsageError) for a checkpoint without a requested blend mask or particle source."""
    missing = [f"seed{s}" for s in seeds if f"seed{s}" not in model.masks]
    if missing:
        raise UsageError(f"checkpoint {checkpoint} has no blend mask(s) {', '.join(missing)}")
    check_particles(model, particles)


def _check_something_to_score(full: Dataset, ds: Dataset, split: str, particles: str) -> None:
    """One clear line (DataError / UsageError) for a split with nothing to score."""
    if not len(ds):
        counts = ", ".join(f"{s} {len(full.split(s))}" for s in ("train", "val", "test"))
        others = [s for s in ("test", "val", "train") if s != split and len(full.split(s))]
        hint = f"; score another with --split {others[0]}" if others else ""
        made_by = str(full.info.get("created_by", ""))
        if made_by.startswith("acrossvam data import"):
            assign = f" (or --assign {split}=EPISODE)" if made_by.endswith("import-droid") else ""
            hint += f", or re-import with --split {split}{assign}"
        raise DataError(f"{full.root}: split {split!r} has 0 clips: nothing to score (clips: {counts}){hint}")
    if particles == "masks" and not any(c.has_masks for c in ds):
        raise UsageError(
            f"{full.root}: split {split!r} has {len(ds)} clips and none with masks, so --particles "
            "masks has nothing to score (use --particles proposals)"
        )


def frame_step_check(extra: dict[str, Any], clips: list[Clip]) -> dict[str, Any]:
    """The clips' step between window frames against the checkpoint's (its provenance's
    ``frame_step_s``, else the SimVRS 0.15 s every checkpoint so far was trained at); a mismatch is
    logged as a warning and noted in metrics.json and report.md. Frames are never resampled."""
    ckpt = float(extra.get("provenance", {}).get("frame_step_s") or FRAME_DT)
    steps = sorted({round(c.record.frame_stride / c.record.fps, 4) for c in clips})
    matches = all(abs(s - ckpt) <= STEP_TOLERANCE for s in steps)
    out: dict[str, Any] = {"clips_s": steps, "checkpoint_s": ckpt, "matches": matches}
    if not matches:
        shown = ", ".join(f"{s:.3f}" for s in steps)
        out["note"] = (
            f"clips step {shown} s between window frames; the checkpoint was trained at {ckpt:.3f} s "
            "(the frames are not resampled: each predicted step spans a different time than in training)"
        )
        log.warning(out["note"])
    return out


@dataclass(frozen=True)
class VideoRun:
    """How the video rows run: the ``protocol`` whose clips they score, a progress bar, the Ray
    target (:func:`score_video`) and the decode dtype."""

    protocol: str = "standard"
    progress: bool = True
    ray: str = "off"
    decode: torch.dtype = torch.bfloat16


def _score_masked(
    model: AcrossVAM, full: Dataset, ds: Dataset, mask_seeds: list[str], *, how: VideoRun, particles: str
) -> Scored:
    """The main table on mask particles (and the proposal path with the masks withheld)."""
    protocol, progress = how.protocol, how.progress
    cache = build_particle_cache(ds, model.codec, model.codec_hash(), full.root / ".cache", progress=progress)
    ws = window_set(ds, cache)
    traj = evaluate_trajectories(model, ws)
    pred = traj.pop("predictions")
    sel = [i for i, p in enumerate(ws.protocols) if p == protocol] or list(range(len(ws.clip_ids)))
    clips = [ds[ws.clip_ids[i]] for i in sel]
    video = evaluate_video(
        model,
        clips,
        cache,
        pred[sel],
        ws.y[sel],
        mask_seeds,
        progress=progress,
        ray=how.ray,
        decode=how.decode,
    )
    extra: dict[str, Any] = {}
    if particles == "proposals" or (particles == "auto" and model.proposals is not None):
        extra["proposal_path"] = evaluate_proposal_path(
            model, [ds[i] for i in ws.clip_ids], ws, progress=progress
        )
    vp = protocol if len(sel) < len(ws.clip_ids) or protocol in ws.protocols else "all"
    return Scored(ws, traj, video["rows"], len(clips), vp, (cache, ws, pred, sel, video["arrays"]), extra)


def _score_mask_free(model: AcrossVAM, clips: list[Clip], mask_seeds: list[str], *, how: VideoRun) -> Scored:
    """Every clip on the proposal path against the stand-in truth; the headline over static-camera
    clips, the wrist camera apart, every view's rows in ``by_view``."""
    from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower

    protocol = how.protocol
    pw = proposal_windows(model, clips, progress=how.progress)
    head, wrist = camera_groups(pw)
    text = TextEmbeddingCache(build_text_tower(model.config.text_tower))
    pred = np.empty_like(pw.ws.y)
    trajs = {}
    for name, idx in (("headline", head), ("wrist", wrist)):
        if idx:
            trajs[name] = evaluate_trajectories(model, pw.ws.subset(idx), text=text)
            pred[idx] = trajs[name].pop("predictions")
    inputs = VideoInputs(
        pw.cache, pred, pw.ws.y, pw.regions, mask_seeds, units=pw.ws.units(), decode=how.decode
    )
    scores, arrays = score_video(model, clips, inputs, progress=how.progress, ray=how.ray)
    extra = mask_free_summary(pw, head)
    if wrist:
        extra["wrist_camera"] = {
            "clips": len(wrist),
            "rows": compact_rows(scores.select(wrist).summary()),
            "trajectory": compact_trajectory(trajs["wrist"]),
        }
    extra["by_view"] = {}
    for view, idx in view_groups(pw).items():
        t = evaluate_trajectories(model, pw.ws.subset(idx), text=text)
        extra["by_view"][view] = {
            "camera": pw.cameras[idx[0]],
            "in_headline": idx[0] in head,
            "clips": len(idx),
            "rows": compact_rows(scores.select(idx).summary()),
            "trajectory": compact_trajectory(t),
        }
    vp = protocol if protocol in pw.ws.protocols else "all"
    every = list(range(len(clips)))
    saved = (pw.cache, pw.ws, pred, every, arrays)
    return Scored(
        pw.ws.subset(head), trajs["headline"], scores.select(head).summary(), len(head), vp, saved, extra
    )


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
        offset = text_sources.seed_offset(name)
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
        objs = ws.objects_at(idx)
        held = float(per_window_error(rollout_all(model.dynamics_variant(name), y, e, objs), y).mean())
        seen = float(per_window_error(rollout_all(model.dynamics, y, e, objs), y).mean())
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
