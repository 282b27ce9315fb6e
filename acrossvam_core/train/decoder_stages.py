"""Training stages (iv) residual prior + refiner on rollout particles and (v) the learned blend mask.

Inputs at every step are inference-time quantities only: the last context frame, the context
particles' render and the render of particles *rolled out by the trained dynamics* (not ground-truth
future particles). Future frames are targets; future robot masks only weight the loss.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm import tqdm

from acrossvam_core.common.cache import ParticleCache
from acrossvam_core.common.frames import frames_tensor, to_uint8
from acrossvam_core.common.metrics import psnr, ssim
from acrossvam_core.common.windows import rollout_all
from acrossvam_core.data.dataset import Dataset
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.model.codec import ParticleCodec
from acrossvam_core.model.decoder import DecoderInputs
from acrossvam_core.model.delivery import BlendMask, deliver, mask_features
from acrossvam_core.model.text import TextEmbeddingCache
from acrossvam_core.model.warp import particle_warp
from acrossvam_core.model.world_model import AcrossVAM
from acrossvam_core.runtime import autocast
from acrossvam_core.train.loop import LoopResult, StageRun, fit
from acrossvam_core.train.losses import AppearanceLoss

C = CONTEXT_FRAMES
MOTION_DILATION = 4


@dataclass
class RenderBank:
    """Per clip: frames uint8 (N, T, H, W, 3), robot masks bool (N, T, H, W) (loss weights only),
    context appearance (N, K, A) and background (N, C_b, g, g) of frame C, true context geometry
    (N, K, 6) of frame C, rolled-out geometry (N, T, K, 6), and the part masks of frame C (N, K, H, W)
    bool, which the particle warp selects parts by (an inference-time input: the context particles
    are computed from them; None: the codec's part alpha, as at inference without masks); ``noise``
    the candidate perturbation of :class:`~acrossvam_core.train.config.TrainConfig` (0 for validation)."""

    clip_ids: list[str]
    frames: np.ndarray
    robot: np.ndarray
    app_c: Tensor
    bg_c: Tensor
    geom_c: Tensor
    rollout: Tensor
    parts_c: np.ndarray | None = None
    noise: float = 0.0

    def __len__(self) -> int:
        return len(self.clip_ids)


def render_bank(
    model: AcrossVAM,
    ds: Dataset,
    cache: ParticleCache,
    text: TextEmbeddingCache,
    *,
    limit: int | None = None,
    progress: bool = True,
    noise: float = 0.0,
) -> RenderBank:
    clips = [c for c in ds if c.has_masks][:limit]
    ids = [c.clip_id for c in clips]
    rows = cache.index(ids)
    y = cache.geometry[rows]
    e = text.encode([c.instruction for c in clips])
    roll = rollout_all(model.dynamics, y, e, cache.object_inputs(ids))
    frames = np.stack([c.frames for c in tqdm(clips, desc="load frames", unit="clip", disable=not progress)])
    robot = np.stack([c.masks[:, 0] for c in clips])  # type: ignore[index]
    return RenderBank(
        ids,
        frames,
        robot,
        torch.from_numpy(cache.appearance[rows, C - 1]).float(),
        torch.from_numpy(cache.background[rows, C - 1]).float(),
        torch.from_numpy(y[:, C - 1]).float(),
        torch.from_numpy(roll).float(),
        np.stack([c.masks[C - 1] for c in clips]),  # type: ignore[index]
        noise,
    )


@dataclass(frozen=True)
class DecoderBatch:
    """A training batch: the decoder's inputs, the target frames x_t (B, 3, H, W) and the motion
    region (B, 1, H, W), which only weights the loss."""

    inputs: DecoderInputs
    x_t: Tensor
    region: Tensor


@torch.no_grad()
def renders(
    codec: ParticleCodec,
    bank: RenderBank,
    idx: np.ndarray,
    t: np.ndarray,
    *,
    warp: bool = False,
    rng: np.random.Generator | None = None,
) -> DecoderBatch:
    """Decoder inputs and targets for clips ``idx`` at frame indices ``t`` (C ≤ t < T), on the
    codec's device; ``warp`` adds the particle-guided warp ``w_t`` (a ``warp_base`` decoder's input);
    with ``rng`` and a bank's ``noise``, the rolled-out positions get that noise × the future step."""
    i, dev = torch.from_numpy(idx), codec.slot_embed.device
    app, bg = bank.app_c[i].to(dev), bank.bg_c[i].to(dev)
    geom_c, geom_t = bank.geom_c[i].to(dev), bank.rollout[i, torch.from_numpy(t)].to(dev)
    if rng is not None and bank.noise > 0:
        shake = rng.normal(0.0, bank.noise, (*geom_t.shape[:2], 2)) * (t - C + 1)[:, None, None]
        geom_t = geom_t.clone()
        geom_t[..., :2] += torch.from_numpy(shake).to(geom_t)
    r_c, a_c, part_alpha = codec.render(geom_c, app, bg)
    r_t, a_t, _ = codec.render(geom_t, app, bg)
    x_c = frames_tensor(bank.frames[idx, C - 1], dev)
    w_t = None
    if warp:
        parts = part_alpha if bank.parts_c is None else torch.from_numpy(bank.parts_c[idx]).to(dev).float()
        w_t, _ = particle_warp(codec, x_c, geom_c, geom_t, parts, codec.decode_background(bg))
    x_t = frames_tensor(bank.frames[idx, t], dev)
    region = torch.from_numpy(bank.robot[idx, C - 1] | bank.robot[idx, t]).to(dev).float()[:, None]
    region = F.max_pool2d(region, 2 * MOTION_DILATION + 1, stride=1, padding=MOTION_DILATION)
    inputs = DecoderInputs(
        x_c=x_c,
        r_c=r_c.float(),
        a_c=a_c.float(),
        r_t=r_t.float(),
        a_t=a_t.float(),
        step=torch.from_numpy(t - (C - 1)).long().to(dev),
        w_t=w_t,
    )
    return DecoderBatch(inputs, x_t, region)


def _val_index(bank: RenderBank) -> tuple[np.ndarray, np.ndarray]:
    n = len(bank)
    idx = np.repeat(np.arange(n), 5)
    t = np.tile(np.arange(C, C + 5), n)
    return idx, t


def train_decoder(
    model: AcrossVAM, train: RenderBank, val: RenderBank, run: StageRun, code_weight: float
) -> tuple[LoopResult, bool]:
    """Stage (iv): the appearance loss of g_t plus ``code_weight`` × the prior's loss against the
    true frame's code; returns the loop result and whether LPIPS (real weights) was part of the loss."""
    torch.manual_seed(run.seed)
    rng = np.random.default_rng(run.seed)
    sched, bf16 = run.schedule, run.bf16
    dev = model.codec.slot_embed.device
    loss_fn = AppearanceLoss()
    if dev.type != "cpu":  # a copy: the LPIPS net is shared with the CPU metrics (load_lpips caches it)
        loss_fn = copy.deepcopy(loss_fn).to(dev)
    decoder = model.decoder.to(memory_format=torch.channels_last)

    def step(_: int) -> tuple[Tensor, dict[str, float]]:
        idx = rng.integers(0, len(train), sched.batch)
        t = rng.integers(C, C + 5, sched.batch)
        batch = renders(model.codec, train, idx, t, warp=decoder.cfg.warp_base, rng=rng)
        g, code_loss = decoder.fit(batch.inputs, batch.x_t)
        loss, logs = loss_fn(g, batch.x_t, batch.region)
        logs["code"] = code_loss.item()
        return loss + code_weight * code_loss.float(), logs

    res = fit(decoder, step, lambda: raw_psnr(model, val, bf16), run, desc="stage iv: prior+refiner")
    return res, loss_fn.has_lpips


@torch.inference_mode()
def raw_psnr(model: AcrossVAM, bank: RenderBank, bf16: bool) -> float:
    """Stage iv's validation score: mean PSNR (dB) of the raw generation over every future step of
    ``bank``'s clips."""
    vi, vt = _val_index(bank)
    dev, scores = model.codec.slot_embed.device, []
    for s in range(0, len(vi), 64):
        batch = renders(model.codec, bank, vi[s : s + 64], vt[s : s + 64], warp=model.decoder.cfg.warp_base)
        with autocast(dev, bf16):
            g, _ = model.decoder(batch.inputs)
        scores.append(psnr(to_uint8(g), to_uint8(batch.x_t)))
    return float(np.mean(np.concatenate(scores)))


@dataclass
class MaskBank:
    """Precomputed candidates for stage (v): features (N, 6, H, W) f16, g / x_C / x_t (N, 3, H, W) u8."""

    features: Tensor
    g: Tensor
    x_c: Tensor
    x_t: Tensor


@torch.no_grad()
def mask_bank(model: AcrossVAM, bank: RenderBank, *, bf16: bool, progress: bool = True) -> MaskBank:
    """Every future step of every clip of ``bank`` as a stage-v candidate (perturbed by the bank's
    ``noise``, seeded, where it has one)."""
    idx, t = _val_index(bank)
    rng = np.random.default_rng(0) if bank.noise > 0 else None
    feats, gs, xcs, xts = [], [], [], []
    for s in tqdm(range(0, len(idx), 64), desc="mask candidates", unit="batch", disable=not progress):
        warp = model.decoder.cfg.warp_base
        batch = renders(model.codec, bank, idx[s : s + 64], t[s : s + 64], warp=warp, rng=rng)
        with autocast(batch.x_t.device, bf16):
            g = model.decoder(batch.inputs)[0].float()
        feats.append(mask_features(g, batch.inputs).half())
        gs.append((g * 255 + 0.5).to(torch.uint8))
        xcs.append((batch.inputs.x_c * 255 + 0.5).to(torch.uint8))
        xts.append((batch.x_t * 255 + 0.5).to(torch.uint8))
    return MaskBank(torch.cat(feats), torch.cat(gs), torch.cat(xcs), torch.cat(xts))


def _delivered(mask: BlendMask, mb: MaskBank, i: Tensor) -> tuple[Tensor, Tensor]:
    m = mask(mb.features[i].float())
    return deliver(m, mb.g[i].float() / 255, mb.x_c[i].float() / 255), mb.x_t[i].float() / 255


def train_mask(mask: BlendMask, train: MaskBank, val: MaskBank, run: StageRun) -> LoopResult:
    """Stage (v): L1 + (1 − SSIM) of the delivered frame; selected by validation SSIM."""
    torch.manual_seed(run.seed)
    rng = np.random.default_rng(run.seed)
    sched = run.schedule
    loss_fn = AppearanceLoss(lpips=0.0, motion_weight=0.0)
    n = len(train.g)

    def step(_: int) -> tuple[Tensor, dict[str, float]]:
        i = torch.from_numpy(rng.integers(0, n, sched.batch))
        pred, target = _delivered(mask, train, i)
        return loss_fn(pred, target, torch.zeros_like(pred[:, :1]))

    def validate() -> float:
        out = []
        for s in range(0, len(val.g), 128):
            pred, target = _delivered(mask, val, torch.arange(s, min(s + 128, len(val.g))))
            out.append(ssim(to_uint8(pred), to_uint8(target)))
        return float(np.mean(np.concatenate(out)))

    return fit(mask, step, validate, run, desc=f"stage v: mask seed {run.seed}")
