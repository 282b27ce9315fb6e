"""``acrossvam train``: the training stages end to end, writing one checkpoint folder.

Stages: (i) ``codec`` autoencoder, then frozen; (ii) ``cache`` particles per clip, keyed by the codec
hash; (iii) ``dynamics`` FiLM particle Transformer on the cache (plus the evaluation protocol's
variants, each on the main schedule: extra seeds and the pseudo-text / random-label / text-free
controls); (iv) ``decoder`` residual prior and
refiner on rollout particles; (v) ``mask`` learned blend masks, one per mask seed. The checkpoint is
rewritten after every stage, so ``--stages dynamics`` continues from a checkpoint whose codec is
trained; the codec's and the dynamics' loop states are kept under ``OUT/state/`` for ``--resume``.

``device`` is where every stage trains; under ``torchrun`` each process runs this same pipeline on
its slice of every batch (:mod:`acrossvam_core.train.distributed`), and rank 0 alone writes the
particle cache, the checkpoint, the state files and the report.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from acrossvam_core.common import text_sources
from acrossvam_core.common.cache import ParticleCache, build_particle_cache
from acrossvam_core.data.dataset import Dataset, open_dataset
from acrossvam_core.errors import UsageError
from acrossvam_core.model.config import DynamicsConfig, get_preset
from acrossvam_core.model.decoder import MotionAppearanceDecoder
from acrossvam_core.model.delivery import BlendMask
from acrossvam_core.model.dynamics import ParticleDynamics, count_trainable
from acrossvam_core.model.proposals import ProposalEncoder
from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
from acrossvam_core.model.world_model import AcrossVAM, build_model, load_checkpoint, save_model
from acrossvam_core.runtime import module_device, use_bf16
from acrossvam_core.train import decoder_stages, distributed
from acrossvam_core.train.adapt_stage import run_adapt
from acrossvam_core.train.config import ADAPT, STAGES, TrainConfig, get_adapt_preset, get_train_preset
from acrossvam_core.train.loop import StageRun
from acrossvam_core.train.proposal_stage import appearance_prototypes, train_proposals
from acrossvam_core.train.stages import (
    TextVariants,
    frame_bank,
    recon_psnr,
    train_codec,
    train_dynamics,
    trajectory_bank,
)

CHECKPOINT_DIR = "checkpoint"
VARIANT_SEEDS = (1, 2)


@dataclass
class TrainReport:
    checkpoint: Path
    stages: list[str]
    metrics: dict[str, Any] = field(default_factory=dict)

    def lines(self) -> list[str]:
        out = [f"checkpoint: {self.checkpoint} (stages {', '.join(self.stages)})"]
        out += [f"  {k}: {v}" for k, v in self.metrics.items() if not isinstance(v, dict | list)]
        return out


def parse_stages(text: str) -> list[str]:
    """``all`` or a comma list of stage names, returned in pipeline order; ``adapt`` (fine-tuning a
    trained checkpoint on real clips) runs alone."""
    names = list(STAGES) if text == "all" else [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in names if s not in (*STAGES, ADAPT)]
    if unknown:
        known = ", ".join((*STAGES, ADAPT))
        raise UsageError(f"unknown stage(s) {', '.join(unknown)}; the training stages are {known}, all")
    if ADAPT in names and len(set(names)) > 1:
        raise UsageError("the adapt stage runs alone, on a trained checkpoint: --stages adapt --init CKPT")
    return [ADAPT] if ADAPT in names else [s for s in STAGES if s in names]


def run_training(
    data: str | Path,
    out: str | Path,
    *,
    preset: str = "default",
    stages: Sequence[str] = STAGES,
    seed: int = 0,
    variants: bool = True,
    resume: bool = False,
    loro: Sequence[str] = (),
    progress: bool = True,
    device: str | torch.device = "cpu",
    init: str | Path | None = None,
    runs: Sequence[str] | None = None,
    prior: str | None = None,
) -> TrainReport:
    """Run the requested stages on ``device``; returns where the checkpoint went and the validation
    metrics. ``stages == ["adapt"]`` fine-tunes the checkpoint ``init`` (default: OUT's) on the
    real clips of ``data`` instead (:func:`run_adaptation`).

    ``loro`` names robots for leave-one-robot-out dynamics variants (``dynamics@loro_<robot>``),
    trained on the train/val clips of every other robot; they need a trained codec (cache).
    ``runs`` (with the ``dynamics`` stage) trains only those dynamics runs (``main``, ``seed1``,
    ``text_free_seed2``, ...) and keeps the checkpoint's others: a control added to a trained
    checkpoint gets the same schedule, seed and data as if every run had been trained together.
    ``prior`` (``dense`` or ``diff``, with the ``decoder`` stage) overrides the preset decoder's P_ψ."""
    if list(stages) == [ADAPT]:
        return run_adaptation(data, out, init, preset=preset, seed=seed, progress=progress, device=device)
    _check_usage(stages, variants, init, runs, prior)
    data, out, device = Path(data), Path(out), torch.device(device)
    distributed.init(device)
    progress = progress and distributed.is_main()
    ds = open_dataset(data)
    tcfg = _train_config(preset, device)
    ckpt_dir, state = out / CHECKPOINT_DIR, out / "state"
    if not resume and distributed.is_main():
        _clear_states(state)
    model, extra = _initial_model(preset, ckpt_dir, fresh="codec" in stages)
    model.to(device)
    train, val = ds.split("train"), ds.split("val")
    if not len(train) or not len(val):
        raise ValueError(f"{data}: training needs clips in both the train and val splits")
    extra.setdefault("provenance", {}).update(_provenance(ds, preset, seed, tcfg), device=device.type)
    t_start = time.perf_counter()
    if "codec" in stages:
        _stage_codec(model, train, val, tcfg, seed, state if resume else None, progress, extra)
        _save(model, ckpt_dir, extra, "codec")
    cache: ParticleCache | None = None
    if {"cache", "dynamics", "decoder", "mask", "proposals"} & set(stages) or loro:
        cache = _seen_cache(ds, model, progress, extra)
        if "cache" in stages:
            _save(model, ckpt_dir, extra, "cache")
    if "dynamics" in stages:
        assert cache is not None
        _dynamics_start(model, preset, seed, device, runs)
        _stage_dynamics(
            model, train, val, cache, tcfg, seed, variants, state if resume else None, progress, extra, runs
        )
        _save(model, ckpt_dir, extra, "dynamics")
    for robot in loro:
        assert cache is not None
        _stage_loro(model, train, val, cache, tcfg, seed, robot, progress, extra)
        _save(model, ckpt_dir, extra, None)
    if "decoder" in stages or "mask" in stages:
        assert cache is not None
        if "decoder" in stages:
            _fresh_decoder(model, preset, seed, device, prior)
        _stage_decoder(model, train, val, cache, tcfg, seed, set(stages), progress, extra)
        for stage in ("decoder", "mask"):
            if stage in stages:
                _save(model, ckpt_dir, extra, stage)
    if "proposals" in stages:
        assert cache is not None
        _stage_proposals(model, train, val, cache, tcfg, seed, progress, extra)
        _save(model, ckpt_dir, extra, "proposals")
    extra["metrics"]["train_seconds_this_run"] = round(time.perf_counter() - t_start, 1)
    _save(model, ckpt_dir, extra, None)
    if distributed.is_main():
        (out / "train_report.json").write_text(json.dumps(extra, indent=1, default=str))
    return TrainReport(ckpt_dir, list(extra["stages_done"]), extra["metrics"])


def run_adaptation(
    data: str | Path,
    out: str | Path,
    init: str | Path | None,
    *,
    preset: str = "default",
    seed: int = 0,
    progress: bool = True,
    device: str | torch.device = "cpu",
) -> TrainReport:
    """``--stages adapt``: the checkpoint ``init`` (default: OUT/checkpoint) fine-tuned on the
    mask-free clips of ``data`` (:mod:`acrossvam_core.train.adapt_stage`), written to
    OUT/checkpoint with what it started from, its data and its validation figures."""
    data, out, device = Path(data), Path(out), torch.device(device)
    src = Path(init) if init is not None else out / CHECKPOINT_DIR
    if not (src / "config.json").is_file():
        raise FileNotFoundError(f"{src}: no checkpoint to adapt (pass --init CHECKPOINT)")
    ds = open_dataset(data)
    train, val = ds.split("train"), ds.split("val")
    if not len(train) or not len(val):
        raise ValueError(f"{data}: adaptation needs clips in both the train and val splits")
    loaded = load_checkpoint(src)
    model, extra = loaded.model.to(device), copy.deepcopy(loaded.extra)
    acfg = get_adapt_preset(preset)
    t0 = time.perf_counter()
    runs = extra.get("provenance", {}).get("dynamics_runs", {})
    rec = run_adapt(model, train, val, acfg, seed, progress, runs)
    seconds = round(time.perf_counter() - t0, 1)
    steps = sorted({float(s) for s in np.atleast_1d(ds.info.get("frame_step_s") or [])})
    extra.setdefault("provenance", {})["adapt"] = {
        "init": str(src),
        "init_hash": loaded.hash,
        "init_data": extra.get("provenance", {}).get("data"),
        **_provenance(ds, preset, seed, None),
        "adapt_config": acfg.to_dict(),
    }
    if len(steps) == 1:
        extra["provenance"]["frame_step_s"] = steps[0]
    history = {k: rec[k].pop("history") for k in rec if isinstance(rec[k], dict) and "history" in rec[k]}
    extra.setdefault("history", {}).update({f"adapt_{k}": v for k, v in history.items()})
    extra.setdefault("metrics", {})["adapt"] = {**rec, "seconds": seconds}
    extra.setdefault("stages_done", []).append(ADAPT)
    ckpt_dir = out / CHECKPOINT_DIR
    _save(model, ckpt_dir, extra, None)
    (out / "train_report.json").write_text(json.dumps(extra, indent=1, default=str))
    report = TrainReport(ckpt_dir, list(extra["stages_done"]), {"adapt_seconds": seconds})
    report.metrics.update({f"adapt_{k}": v for k, v in _adapt_headline(rec).items()})
    return report


def _adapt_headline(rec: dict[str, Any]) -> dict[str, Any]:
    """The one-line figures of an adaptation: each part's validation score before and after."""
    out: dict[str, Any] = {}
    for part in ("dynamics", "decoder"):
        out[f"{part}_val"] = f"{rec[part]['val_before']} -> {rec[part]['val_after']}"
    out["mask_val_ssim"] = [rec[k]["val_ssim"] for k in sorted(rec) if k.startswith("mask_seed")]
    return out


def _fresh_dynamics(model: AcrossVAM, preset: str, seed: int, device: torch.device) -> None:
    """Like stage iv: a fresh dynamics of the preset's config, also when continuing from a
    checkpoint, so the main model and its controls start alike (same init, same budget) and no
    variant of an earlier run survives."""
    model.config = dataclasses.replace(model.config, dynamics=_preset_dynamics(model, preset))
    torch.manual_seed(seed)
    model.dynamics = ParticleDynamics(model.config.dynamics).to(device)
    model.variants.clear()


def _train_config(preset: str, device: torch.device) -> TrainConfig:
    """The preset's schedules, bf16 off where it would be emulated (:func:`use_bf16`); the record says
    which one ran."""
    tcfg = get_train_preset(preset)
    return dataclasses.replace(tcfg, bf16=use_bf16(tcfg.bf16, device))


def _check_usage(
    stages: Sequence[str],
    variants: bool,
    init: str | Path | None,
    runs: Sequence[str] | None,
    prior: str | None = None,
) -> None:
    """One error line, before any data is read, for options that do not go together."""
    if prior is not None and "decoder" not in stages:
        raise UsageError("--prior picks the decoder's prior: use it with the decoder stage")
    if init is not None:
        raise UsageError("--init starts the adapt stage from a checkpoint: use it with --stages adapt")
    if runs is not None and ("dynamics" not in stages or not variants):
        raise UsageError("--runs names dynamics runs: use it with the dynamics stage and the variants")
    unknown = sorted(set(runs or ()) - set(dynamics_run_names()))
    if unknown:
        known = ", ".join(dynamics_run_names())
        raise UsageError(f"--runs: no dynamics run {', '.join(unknown)}; the runs are {known}")


def dynamics_run_names() -> list[str]:
    """Every run of a full dynamics stage with its variants, in training order (:func:`_dynamics_jobs`)."""
    names = ["main", *text_sources.CONTROLS]
    for offset in VARIANT_SEEDS:
        names += [f"seed{offset}", *(text_sources.control_variant(c, offset) for c in text_sources.CONTROLS)]
    return names


def _dynamics_start(
    model: AcrossVAM, preset: str, seed: int, device: torch.device, runs: Sequence[str] | None
) -> None:
    """Where stage iii starts: a fresh main dynamics and no variants; with ``runs``, the checkpoint's
    other runs kept (its dynamics must be the preset's) and the main one fresh only when named."""
    if runs is not None and model.config.dynamics != _preset_dynamics(model, preset):
        raise UsageError(f"--runs: the checkpoint's dynamics is not the {preset!r} preset's: train all runs")
    if runs is None or "main" in runs:
        kept = {} if runs is None else dict(model.variants)
        _fresh_dynamics(model, preset, seed, device)
        model.variants.update(kept)


def _fresh_decoder(
    model: AcrossVAM, preset: str, seed: int, device: torch.device, prior: str | None = None
) -> None:
    """Stage iv starts from a fresh decoder of the preset's config (its prior replaced by ``prior``
    where given), also when it continues from a checkpoint: a rerun retrains the decoder rather than
    fine-tuning the previous one."""
    dcfg = get_preset(preset).decoder
    if prior is not None:
        dcfg = dataclasses.replace(dcfg, prior=prior)  # type: ignore[arg-type]  # validated there
    model.config = dataclasses.replace(model.config, decoder=dcfg)
    torch.manual_seed(seed)
    model.decoder = MotionAppearanceDecoder(model.config.decoder).to(device)


def _preset_dynamics(model: AcrossVAM, preset: str) -> DynamicsConfig:
    """The preset's dynamics config at the model's text width."""
    return dataclasses.replace(get_preset(preset).dynamics, text_dim=model.config.dynamics.text_dim)


def _clear_states(state: Path) -> None:
    """Remove the loop states of an earlier run (a run without ``--resume`` starts every stage afresh)."""
    for f in state.glob("*.pt") if state.is_dir() else ():
        f.unlink()


def _initial_model(preset: str, ckpt_dir: Path, *, fresh: bool) -> tuple[AcrossVAM, dict[str, Any]]:
    """A new model of the preset (training starts at the codec), else the checkpoint to continue."""
    if fresh:
        return build_model(preset), {"stages_done": [], "metrics": {}, "history": {}}
    if not (ckpt_dir / "config.json").is_file():
        raise FileNotFoundError(f"{ckpt_dir}: no checkpoint to continue from; run the codec stage first")
    loaded = load_checkpoint(ckpt_dir)
    return loaded.model, loaded.extra


def _seen_cache(ds: Dataset, model: AcrossVAM, progress: bool, extra: dict[str, Any]) -> ParticleCache:
    """The particle cache of the train and val clips only: the test split is never read in training."""
    t0 = time.perf_counter()
    seen = Dataset(ds.root, [c for c in ds if c.split in ("train", "val")], ds.info)
    with distributed.main_first():  # rank 0 builds and saves it; the others load that file
        cache = build_particle_cache(
            seen, model.codec, model.codec_hash(), ds.root / ".cache", progress=progress
        )
    extra["metrics"]["cache_seconds"] = round(time.perf_counter() - t0, 2)
    return cache


def _stage_codec(
    model: AcrossVAM,
    train: Dataset,
    val: Dataset,
    tcfg: TrainConfig,
    seed: int,
    state: Path | None,
    progress: bool,
    extra: dict[str, Any],
) -> None:
    bank = frame_bank(train, tcfg.codec_frames_per_clip, seed, progress=progress)
    vbank = frame_bank(val, 2, seed + 1, progress=progress)
    run = StageRun(tcfg.codec, seed, tcfg.bf16, state / "codec.pt" if state else None, progress)
    res = train_codec(model.codec, bank, vbank, run)
    model.codec.requires_grad_(False)
    with torch.inference_mode():
        extra["metrics"]["codec_val_psnr"] = round(recon_psnr(model.codec, vbank), 3)
    extra["metrics"].update(
        codec_seconds=round(res.seconds, 1),
        codec_best_step=res.best_step,
        codec_steps_per_s=round(res.steps_per_s, 3),
        codec_frames=len(bank.frames),
    )
    extra["history"]["codec"] = res.history


def _stage_dynamics(
    model: AcrossVAM,
    train: Dataset,
    val: Dataset,
    cache: ParticleCache,
    tcfg: TrainConfig,
    seed: int,
    variants: bool,
    state: Path | None,
    progress: bool,
    extra: dict[str, Any],
    runs: Sequence[str] | None = None,
) -> None:
    """The main dynamics and (``variants``) its evaluation variants: the language and text-free
    controls on the main schedule (steps, batch, lr) and seed, the extra seeds — each with its own
    run of every control — on it too unless ``seed_steps`` shortens them; only ``runs`` when given.
    Each run's schedule and seed go to ``extra["provenance"]["dynamics_runs"]``."""
    jobs = _dynamics_jobs(model, train, val, cache, seed, variants, tcfg.paraphrase)
    if runs is not None:  # names checked by _check_usage, before any data was read
        jobs = [j for j in jobs if j[0] in runs]
    for name, s, text_kind, tbank, vbank in jobs:
        torch.manual_seed(s)
        net = (
            model.dynamics
            if name == "main"
            else ParticleDynamics(model.config.dynamics).to(module_device(model))
        )
        # fp32: bf16 autocast is slower than fp32 for a model this small (benchmarks/bench_rollout.py).
        path = state / f"dynamics-{name}.pt" if state else None
        sched = tcfg.dynamics
        if text_sources.seed_offset(name) and tcfg.seed_steps is not None:
            sched = dataclasses.replace(
                sched, steps=tcfg.seed_steps, eval_every=min(sched.eval_every, tcfg.seed_steps)
            )
        run = StageRun(sched, s, bf16=False, state_path=path, progress=progress, ema=tcfg.dynamics_ema)
        res = train_dynamics(net, tbank, vbank, run, tcfg.text_dropout, tcfg.film_decay, tcfg.object_weight)
        if name != "main":
            model.variants[name] = net
        _record_run(extra, name, sched.steps, sched.batch, s, text_kind)
        extra["metrics"][f"dynamics_{name}_val_traj_error"] = round(-res.best_score, 5)
        extra["metrics"][f"dynamics_{name}_seconds"] = round(res.seconds, 1)
        extra["history"][f"dynamics_{name}"] = res.history
    extra["metrics"]["dynamics_trainable_params"] = count_trainable(model.dynamics)


def _dynamics_jobs(
    model: AcrossVAM,
    train: Dataset,
    val: Dataset,
    cache: ParticleCache,
    seed: int,
    variants: bool,
    paraphrase: bool,
) -> list[tuple[str, int, str, Any, Any]]:
    """(name, seed, text source, train bank, val bank) for the main dynamics and its variants."""
    text = TextEmbeddingCache(build_text_tower(model.config.text_tower))
    tr = trajectory_bank(train, cache, text, paraphrase=paraphrase)
    va = trajectory_bank(val, cache, text)
    jobs: list[tuple[str, int, str, Any, Any]] = [("main", seed, "instruction", tr, va)]
    if not variants:
        return jobs
    n_tr = len(tr.clip_ids)
    rand = TextEmbeddingCache(build_text_tower("random-label", dim=model.config.dynamics.text_dim))
    # Language controls (Table 3) and the text-free control (the empty string for every clip): the
    # same model trained on other text sources.
    for name in text_sources.CONTROLS:
        source = "empty string" if name == "text_free" else name
        tower = rand if name == "random_label" else text
        t_tr = text_sources.control_texts(name, tr.y.numpy(), seed)
        t_va = text_sources.control_texts(name, va.y.numpy(), seed + 1)
        banks = (trajectory_bank(train, cache, tower, t_tr), trajectory_bank(val, cache, tower, t_va))
        if name == "random_label":
            # A label drawn afresh per example and step: a fixed label per clip would let the control
            # memorise clips through it, which is information, not the absence of it.
            banks[0].variants = TextVariants.shared(rand.encode_tensor(text_sources.label_vocabulary()), n_tr)
            source = "random label per step"
        jobs.append((name, seed, source, *banks))
    # The seed spread last (the controls at the main seed are what the report's headline figures
    # need): each extra seed of the main model beside each control at that seed, on one schedule, so
    # every control has exactly the main model's seeds and what it adds is measured per seed.
    for offset in VARIANT_SEEDS:
        jobs.append((f"seed{offset}", seed + offset, "instruction", tr, va))
        jobs += [
            (text_sources.control_variant(name, offset), seed + offset, source, tb, vb)
            for name, _, source, tb, vb in jobs[1 : 1 + len(text_sources.CONTROLS)]
        ]
    return jobs


def _record_run(extra: dict[str, Any], name: str, steps: int, batch: int, seed: int, text: str) -> None:
    """Note a dynamics run's budget where evaluation reads it (``provenance.dynamics_runs``)."""
    runs = extra.setdefault("provenance", {}).setdefault("dynamics_runs", {})
    tcfg = extra["provenance"].get("train_config", {})
    recipe = {
        "text_dropout": tcfg.get("text_dropout", 0.0),
        "paraphrase": tcfg.get("paraphrase", False),
        "film_decay": tcfg.get("film_decay", 0.0),
        "ema": tcfg.get("dynamics_ema", 0.0),
        "object_weight": tcfg.get("object_weight", 1.0),
    }
    recipe["paraphrase"] = bool(recipe["paraphrase"]) and text == "instruction"
    runs[name] = {"steps": steps, "batch": batch, "seed": seed, "text": text, **recipe}


def _stage_loro(
    model: AcrossVAM,
    train: Dataset,
    val: Dataset,
    cache: ParticleCache,
    tcfg: TrainConfig,
    seed: int,
    robot: str,
    progress: bool,
    extra: dict[str, Any],
) -> None:
    """Leave-one-robot-out dynamics: ``variant_steps`` steps on every robot but ``robot``."""
    if robot not in {c.robot for c in train}:
        raise ValueError(f"robot {robot!r} is not in the train split")
    keep = [c for c in train if c.robot != robot]
    keep_val = [c for c in val if c.robot != robot]
    text = TextEmbeddingCache(build_text_tower(model.config.text_tower))
    tr = trajectory_bank(Dataset(train.root, keep, train.info), cache, text, paraphrase=tcfg.paraphrase)
    va = trajectory_bank(Dataset(val.root, keep_val, val.info), cache, text)
    net = ParticleDynamics(model.config.dynamics).to(module_device(model))
    torch.manual_seed(seed)
    sched = dataclasses.replace(
        tcfg.dynamics, steps=tcfg.variant_steps, eval_every=min(tcfg.dynamics.eval_every, tcfg.variant_steps)
    )
    run = StageRun(sched, seed, bf16=False, progress=progress, ema=tcfg.dynamics_ema)
    res = train_dynamics(net, tr, va, run, tcfg.text_dropout, tcfg.film_decay, tcfg.object_weight)
    model.variants[f"loro_{robot}"] = net
    _record_run(extra, f"loro_{robot}", sched.steps, sched.batch, seed, "instruction")
    extra["metrics"][f"dynamics_loro_{robot}_val_traj_error"] = round(-res.best_score, 5)
    extra["history"][f"dynamics_loro_{robot}"] = res.history


def _stage_decoder(
    model: AcrossVAM,
    train: Dataset,
    val: Dataset,
    cache: ParticleCache,
    tcfg: TrainConfig,
    seed: int,
    stages: set[str],
    progress: bool,
    extra: dict[str, Any],
) -> None:
    """Stages (iv) prior + refiner and (v) blend masks (one per mask seed, selected by val SSIM)."""
    text = TextEmbeddingCache(build_text_tower(model.config.text_tower))
    vbank = decoder_stages.render_bank(
        model, val, cache, text, limit=tcfg.decoder_val_clips, progress=progress
    )
    if "decoder" in stages:
        tbank = decoder_stages.render_bank(
            model, train, cache, text, progress=progress, noise=tcfg.candidate_noise
        )
        run = StageRun(tcfg.decoder, seed, tcfg.bf16, progress=progress)
        res, has_lpips = decoder_stages.train_decoder(model, tbank, vbank, run, tcfg.code_weight)
        model.decoder.requires_grad_(False)
        extra["metrics"].update(
            decoder_val_raw_psnr=round(res.best_score, 3),
            decoder_seconds=round(res.seconds, 1),
            decoder_best_step=res.best_step,
            decoder_loss_lpips=has_lpips,
            decoder_steps_per_s=round(res.steps_per_s, 3),
        )
        extra["history"]["decoder"] = res.history
        del tbank
    if "mask" in stages:
        mtrain_bank = decoder_stages.render_bank(
            model, train, cache, text, limit=tcfg.mask_train_clips, progress=progress,
            noise=tcfg.candidate_noise,
        )  # fmt: skip
        mtrain = decoder_stages.mask_bank(model, mtrain_bank, bf16=tcfg.bf16, progress=progress)
        mval = decoder_stages.mask_bank(model, vbank, bf16=tcfg.bf16, progress=progress)
        for s in range(tcfg.mask_seeds):
            torch.manual_seed(seed + s)
            mask = BlendMask(model.config.decoder.mask_width).to(module_device(model))
            run = StageRun(tcfg.mask, seed + s, bf16=False, progress=progress)
            res = decoder_stages.train_mask(mask, mtrain, mval, run)
            model.masks[f"seed{s}"] = mask.requires_grad_(False)
            extra["metrics"][f"mask_seed{s}_val_ssim"] = round(res.best_score, 5)
            extra["metrics"][f"mask_seed{s}_best_step"] = res.best_step
            extra["history"][f"mask_seed{s}"] = res.history


def _stage_proposals(
    model: AcrossVAM,
    train: Dataset,
    val: Dataset,
    cache: ParticleCache,
    tcfg: TrainConfig,
    seed: int,
    progress: bool,
    extra: dict[str, Any],
) -> None:
    """The mask-free proposal encoder on randomised train frames, selected by validation IoU."""
    torch.manual_seed(seed)
    encoder = ProposalEncoder(model.config.proposals, model.config.codec.appearance_dim).to(
        module_device(model)
    )
    tbank = frame_bank(train, tcfg.proposal_frames_per_clip, seed, progress=progress)
    vbank = frame_bank(val, tcfg.proposal_frames_per_clip, seed + 1, progress=progress)
    res = train_proposals(encoder, tbank, vbank, StageRun(tcfg.proposals, seed, tcfg.bf16, progress=progress))
    encoder.prototypes.copy_(appearance_prototypes(cache))
    model.proposals = encoder.requires_grad_(False).eval()
    extra["metrics"].update(
        proposals_val_named_iou=round(res.best_score, 4),
        proposals_best_step=res.best_step,
        proposals_seconds=round(res.seconds, 1),
        proposals_steps_per_s=round(res.steps_per_s, 3),
    )
    extra["history"]["proposals"] = res.history


def _save(model: AcrossVAM, folder: Path, extra: dict[str, Any], stage: str | None) -> None:
    """Note ``stage`` as done and write the checkpoint (rank 0 only under torchrun)."""
    if stage is not None and stage not in extra["stages_done"]:
        extra["stages_done"].append(stage)
    if distributed.is_main():
        save_model(model, folder, extra)


def _provenance(ds: Dataset, preset: str, seed: int, tcfg: TrainConfig | None) -> dict[str, Any]:
    """Where a run came from: command, data, preset, seed, schedules (``tcfg``; None for the adapt
    stage, which records its own), versions, machine and date."""
    out = {
        "command": " ".join(["acrossvam", *sys.argv[1:]])
        if sys.argv and "acrossvam" in sys.argv[0]
        else None,
        "data": ds.info.get("name", str(ds.root)),
        "data_seed": ds.info.get("seed"),
        "data_preset": ds.info.get("preset"),
        "clips": len(ds),
        "preset": preset,
        "seed": seed,
        "train_config": tcfg.to_dict() if tcfg is not None else None,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": f"{platform.machine()} {torch.get_num_threads()} threads",
        "processes": distributed.world_size(),
        "date": time.strftime("%Y-%m-%d"),
    }
    if tcfg is None:
        del out["train_config"]
    return out
