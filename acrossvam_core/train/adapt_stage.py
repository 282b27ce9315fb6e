"""Adaptation to real frames (``acrossvam train --init CKPT --data DIR --stages adapt``).

Real clips have no part masks, so what the SimVRS stages read from masks comes from the checkpoint's
own proposal encoder and tracker, as in the mask-free evaluation
(:func:`~acrossvam_core.eval.mask_free.proposal_windows`): context particles from the tracks of the
first C frames, targets from the tracks of all 9 frames (a stand-in truth). On the static-camera
clips of the train split (wrist-camera motion is the camera's, not the robot's), in order:

1. **dynamics**: stage iii's loss on the stand-in tracks, for the main model and every variant
   (text-free, pseudo-text and random-label controls, extra seeds) on the same schedule, each with
   its own text source, so the controls keep the main model's budget; selected on val trajectory
   error;
2. **decoder** (prior + refiner): stage iv's loss on rollouts of the adapted dynamics with the real
   future frames as targets; selected by val raw PSNR;
3. **blend masks**: trained on *out-of-fold* candidates — a decoder fine-tuned on the other folds of
   train episodes renders each fold — so a mask learns how far a decoder can be trusted on episodes
   it has not seen (masks trained on a decoder's own training windows learn to trust it everywhere,
   as the SimVRS masks did, saturated at 1); selected by val SSIM of the delivered frame. Where the
   mask does not trust the generation, delivery is persistence.

Every fine-tuning run starts from the checkpoint's weights and keeps them when no step beats them on
validation. The val split must hold other episodes than train (``import-droid --assign``).
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from acrossvam_core.common import text_sources
from acrossvam_core.common.windows import rollout_all
from acrossvam_core.data.dataset import Clip, Dataset
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.data.importing import WRIST, camera_kind
from acrossvam_core.eval.mask_free import ProposalWindows, episode_unit, proposal_windows
from acrossvam_core.model.decoder import MotionAppearanceDecoder
from acrossvam_core.model.delivery import BlendMask
from acrossvam_core.model.dynamics import ParticleDynamics
from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
from acrossvam_core.model.world_model import AcrossVAM
from acrossvam_core.runtime import module_device, use_bf16
from acrossvam_core.train import decoder_stages
from acrossvam_core.train.config import AdaptConfig
from acrossvam_core.train.loop import LoopResult, StageRun
from acrossvam_core.train.stages import TextVariants, TrajectoryBank, rollout_error, train_dynamics

C = CONTEXT_FRAMES
# The adapt stage's decoder fine-tuning keeps the appearance loss alone, as checkpoints/droid-adapted
# was trained (before the prior's residual-code supervision, TrainConfig.code_weight, existed).
ADAPT_CODE_WEIGHT = 0.0


@dataclass(frozen=True)
class RealWindows:
    """The static-camera mask-free clips of one split: the clips, their stand-in particles ``pw``,
    their instruction embeddings ``e`` (N, D) and each clip's episode (its fold unit)."""

    clips: list[Clip]
    pw: ProposalWindows
    e: np.ndarray
    episodes: list[str]

    def __len__(self) -> int:
        return len(self.clips)

    def subset(self, keep: list[int]) -> RealWindows:
        """The windows at indices ``keep`` (tracks re-indexed, nothing recomputed)."""
        pw, ws = self.pw, self.pw.ws
        cache = pw.cache.subset([pw.cache.clip_ids[i] for i in keep])
        sub = ProposalWindows(
            cache,
            ws.subset(keep),
            [pw.regions[i] for i in keep],
            [pw.views[i] for i in keep],
            [pw.cameras[i] for i in keep],
            [pw.robot[i] for i in keep],
        )
        return RealWindows([self.clips[i] for i in keep], sub, self.e[keep], [self.episodes[i] for i in keep])


def real_windows(model: AcrossVAM, ds: Dataset, text: TextEmbeddingCache, *, progress: bool) -> RealWindows:
    """Stand-in particles of the static-camera mask-free clips of ``ds`` (wrist-camera clips are
    never tracked); a ValueError naming the split when it has none (a clip folder of masked clips
    trains with the SimVRS stages instead)."""
    clips = [c for c in ds if not c.has_masks and camera_kind(c.record.provenance, c.record.flags) != WRIST]
    if not clips:
        split = next(iter(ds)).split if len(ds) else "?"
        raise ValueError(f"the {split} split has no static-camera clips without masks to adapt on")
    pw = proposal_windows(model, clips, progress=progress)
    return RealWindows(
        clips, pw, text.encode([c.instruction for c in clips]), [episode_unit(c) for c in clips]
    )


def _bank(rw: RealWindows, text: TextEmbeddingCache, texts: list[str] | None = None) -> TrajectoryBank:
    """Stage iii's bank on the stand-in: context rows from the context-only tracks (what inference
    sees), future rows from the all-frame tracks; ``texts`` through ``text`` (default: the
    instructions, already embedded in ``rw.e``)."""
    ids = list(rw.pw.ws.clip_ids)
    e = rw.e if texts is None else text.encode(texts)
    empty = torch.from_numpy(text.encode([""])[0]).float()
    y = torch.from_numpy(rw.pw.ws.y).float()
    return TrajectoryBank(ids, y, torch.from_numpy(e).float(), None, empty, rw.pw.cache.object_inputs(ids))


def render_bank(model: AcrossVAM, rw: RealWindows) -> decoder_stages.RenderBank:
    """Stage iv's bank: real frames, tracked robot masks (loss weights), the context particles and
    their rollout by the model's (adapted) dynamics."""
    cache, y = rw.pw.cache, rw.pw.ws.y
    roll = rollout_all(model.dynamics, y, rw.e, cache.object_inputs(cache.clip_ids))
    return decoder_stages.RenderBank(
        list(cache.clip_ids),
        np.stack([c.frames for c in rw.clips]),
        np.stack(rw.pw.robot),
        torch.from_numpy(cache.appearance[:, C - 1]).float(),
        torch.from_numpy(cache.background[:, C - 1]).float(),
        torch.from_numpy(y[:, C - 1]).float(),
        torch.from_numpy(roll).float(),
    )


def keep_if_better(net: nn.Module, score0: float, train: Callable[[], LoopResult]) -> dict[str, Any]:
    """Run ``train`` (which leaves ``net`` at its best-on-validation weights) and put the starting
    weights back when no step beat their validation score ``score0``."""
    start = copy.deepcopy(net.state_dict())
    res = train()
    kept = res.best_score <= score0
    if kept:
        net.load_state_dict(start)
    return {
        "val_before": round(score0, 5),
        "val_after": round(max(res.best_score, score0), 5),
        "best_step": 0 if kept else res.best_step,
        "kept_checkpoint_weights": kept,
        "seconds": round(res.seconds, 1),
        "history": res.history,
    }


def folds_of(episodes: list[str], folds: int) -> list[list[int]]:
    """Window indices per fold, whole episodes to a fold (sorted episodes dealt round-robin); a
    ValueError when there are fewer train episodes than folds."""
    names = sorted(set(episodes))
    if len(names) < folds:
        raise ValueError(
            f"out-of-fold mask candidates need at least {folds} train episodes, got {len(names)}"
        )
    fold = {n: i % folds for i, n in enumerate(names)}
    return [[i for i, e in enumerate(episodes) if fold[e] == f] for f in range(folds)]


def oof_mask_bank(
    model: AcrossVAM,
    start: MotionAppearanceDecoder,
    rw: RealWindows,
    vbank: decoder_stages.RenderBank,
    acfg: AdaptConfig,
    seed: int,
    bf16: bool,
    progress: bool,
) -> decoder_stages.MaskBank:
    """Mask candidates of every train window rendered by a decoder fine-tuned from ``start`` (the
    checkpoint's decoder, never one that saw the window; ``fold_decoder`` schedule, validated on
    the val split's ``vbank`` like the final decoder) on the other folds' episodes only."""
    final, banks = model.decoder, []
    for f, held in enumerate(folds_of(rw.episodes, acfg.folds)):
        held_set = set(held)
        rest = [i for i in range(len(rw)) if i not in held_set]
        model.decoder = copy.deepcopy(start).requires_grad_(True)
        run = StageRun(acfg.fold_decoder, seed + 10 + f, bf16, progress=progress)
        decoder_stages.train_decoder(
            model, render_bank(model, rw.subset(rest)), vbank, run, ADAPT_CODE_WEIGHT
        )
        held_bank = render_bank(model, rw.subset(held))
        banks.append(decoder_stages.mask_bank(model, held_bank, bf16=bf16, progress=progress))
    model.decoder = final
    return decoder_stages.MaskBank(
        *(torch.cat([getattr(b, k) for b in banks]) for k in ("features", "g", "x_c", "x_t"))
    )


def run_adapt(
    model: AcrossVAM,
    train: Dataset,
    val: Dataset,
    acfg: AdaptConfig,
    seed: int,
    progress: bool,
    dynamics_runs: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Fine-tune ``model`` in place (every dynamics, the decoder, new blend masks); returns the
    metrics and histories for the checkpoint's record. ``dynamics_runs``: the checkpoint's
    ``provenance.dynamics_runs`` (the variants' seeds)."""
    bf16 = use_bf16(acfg.bf16, module_device(model))  # the rule of the other stages
    text = TextEmbeddingCache(build_text_tower(model.config.text_tower))
    tr, va = (real_windows(model, ds, text, progress=progress) for ds in (train, val))
    out: dict[str, Any] = {"train_windows": len(tr), "val_windows": len(va), "bf16": bf16}
    out["train_episodes"], out["val_episodes"] = sorted(set(tr.episodes)), sorted(set(va.episodes))
    if set(tr.episodes) & set(va.episodes):
        raise ValueError("the val split shares episodes with train; import with --assign val=EPISODE")
    out["dynamics_runs"] = _adapt_dynamics(model, text, tr, va, acfg, seed, progress, dynamics_runs or {})
    out["dynamics"] = out["dynamics_runs"]["main"]
    tbank, vbank = render_bank(model, tr), render_bank(model, va)
    run = StageRun(acfg.decoder, seed, bf16, progress=progress)
    start = copy.deepcopy(model.decoder)
    model.decoder.requires_grad_(True)
    score0 = decoder_stages.raw_psnr(model, vbank, bf16)
    out["decoder"] = keep_if_better(
        model.decoder,
        score0,
        lambda: decoder_stages.train_decoder(model, tbank, vbank, run, ADAPT_CODE_WEIGHT)[0],
    )
    model.decoder.requires_grad_(False)
    mtrain = oof_mask_bank(model, start, tr, vbank, acfg, seed, bf16, progress)
    mval = decoder_stages.mask_bank(model, vbank, bf16=bf16, progress=progress)
    model.masks.clear()
    for s in range(acfg.mask_seeds):
        torch.manual_seed(seed + s)
        mask = BlendMask(model.config.decoder.mask_width).to(module_device(model))
        res = decoder_stages.train_mask(
            mask, mtrain, mval, StageRun(acfg.mask, seed + s, bf16=False, progress=progress)
        )
        model.masks[f"seed{s}"] = mask.requires_grad_(False)
        out[f"mask_seed{s}"] = {
            "val_ssim": round(res.best_score, 5),
            "best_step": res.best_step,
            "history": res.history,
        }
    out["mask_train_candidates"] = len(mtrain.g)
    return out


def _adapt_dynamics(
    model: AcrossVAM,
    text: TextEmbeddingCache,
    tr: RealWindows,
    va: RealWindows,
    acfg: AdaptConfig,
    seed: int,
    progress: bool,
    runs: dict[str, dict[str, Any]],
) -> dict[str, Any]:
    """The main dynamics and every variant (controls, extra seeds) fine-tuned alike: the same
    schedule, each with its own text source and its training seed's offset, so the controls keep
    exactly the main model's budget."""
    out = {}
    for name, net, s, tb, vb in _dynamics_jobs(model, text, tr, va, seed, runs):
        net.requires_grad_(True)
        torch.manual_seed(s)
        run = StageRun(acfg.dynamics, s, bf16=False, progress=progress)
        with torch.inference_mode():
            score0 = -rollout_error(net.eval(), vb)
        out[name] = keep_if_better(
            net, score0, functools.partial(train_dynamics, net, tb, vb, run, acfg.text_dropout)
        )
        out[name]["seed"] = s
        net.requires_grad_(False)
    return out


def _dynamics_jobs(
    model: AcrossVAM,
    text: TextEmbeddingCache,
    tr: RealWindows,
    va: RealWindows,
    seed: int,
    runs: dict[str, dict[str, Any]],
) -> list[tuple[str, ParticleDynamics, int, TrajectoryBank, TrajectoryBank]]:
    """(name, net, seed, train bank, val bank) of the main dynamics and each variant, the text of
    each as in training (:func:`acrossvam_core.train.pipeline._dynamics_jobs`); ``runs`` is the
    checkpoint's ``provenance.dynamics_runs`` (each variant's seed offset)."""
    rand = TextEmbeddingCache(build_text_tower("random-label", dim=model.config.dynamics.text_dim))
    jobs = [("main", model.dynamics, seed, _bank(tr, text), _bank(va, text))]
    for name in model.variants:
        net = model.dynamics_variant(name)
        s = seed + int(runs.get(name, {}).get("seed", 0)) - int(runs.get("main", {}).get("seed", 0))
        control = text_sources.parse_control_variant(name)
        if control is not None:
            kind = control[0]
            tower = rand if kind == "random_label" else text
            t_tr = text_sources.control_texts(kind, tr.pw.ws.y, s)
            banks = (
                _bank(tr, tower, t_tr),
                _bank(va, tower, text_sources.control_texts(kind, va.pw.ws.y, s + 1)),
            )
            if kind == "random_label":  # a fresh label per step, as in training
                banks[0].variants = TextVariants.shared(
                    rand.encode_tensor(text_sources.label_vocabulary()), len(tr)
                )
        else:
            banks = _bank(tr, text), _bank(va, text)
        jobs.append((name, net, s, *banks))
    return jobs
