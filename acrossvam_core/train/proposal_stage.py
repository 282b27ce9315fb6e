"""Training the mask-free proposal encoder on SimVRS frames, with domain randomisation.

Targets are the mask-derived parts (masks, and the median depth of each part); the loss is the
Hungarian set loss of :func:`acrossvam_core.model.proposals.proposal_loss`. Every training batch is
randomised so the encoder does not learn the simulator's look:

- camera: a random similarity per frame (zoom 0.8–3: real robots fill more of the view than SimVRS's),
  shift, ±12° roll and a mirror flip;
- background: with p = 0.5 every non-robot pixel is replaced by a procedural texture (smooth colour
  noise, half of them desaturated, stripes) with rectangles as clutter and large white, grey or black
  ellipses (robot-coloured distractors);
- lighting and colour: brightness, contrast, per-channel gains, channel permutation, greyscale,
  sensor noise and blur.

Selection is on the validation split, un-randomised: the mean IoU of the proposal each part would be
named by its label score.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from acrossvam_core.common.cache import ParticleCache
from acrossvam_core.model.particles import K
from acrossvam_core.model.proposals import ProposalEncoder, proposal_loss
from acrossvam_core.train.loop import LoopResult, StageRun, fit
from acrossvam_core.train.stages import FrameBank


def part_depth(bank: FrameBank, idx: np.ndarray) -> Tensor:
    """(N, K) median part depth of the bank's frames; NaN where a part is not visible."""
    d = bank.geometry[idx, :, 4].astype(np.float32)
    visible = bank.masks[idx].reshape(len(idx), K, -1).any(-1)
    return torch.from_numpy(np.where(visible, d, np.nan).astype(np.float32))  # on the CPU


def _texture(n: int, size: int, gen: torch.Generator) -> Tensor:
    """(n, 3, size, size) procedural backgrounds: smooth colour noise, stripes and rectangles."""
    cells = int(torch.randint(2, 9, (1,), generator=gen))
    base = torch.rand(n, 3, cells, cells, generator=gen)
    tex = F.interpolate(base, size=(size, size), mode="bicubic", align_corners=False)
    fine = F.interpolate(torch.rand(n, 3, 32, 32, generator=gen), size=(size, size), mode="bilinear")
    tex = tex + 0.25 * (fine - 0.5)
    ys = torch.linspace(0, 1, size)[None, :, None]
    xs = torch.linspace(0, 1, size)[None, None, :]
    freq = torch.rand(n, 1, 1, generator=gen) * 20 + 2
    angle = torch.rand(n, 1, 1, generator=gen) * math.pi
    stripes = torch.sin((xs * torch.cos(angle) + ys * torch.sin(angle)) * freq * math.pi)
    use = (torch.rand(n, 1, 1, generator=gen) < 0.3).float()
    tex = tex + (use * 0.2 * stripes)[:, None]
    grey = torch.rand(n, 1, 1, 1, generator=gen) < 0.5  # indoor scenes are mostly unsaturated
    tex = torch.where(grey, 0.3 * tex + 0.7 * tex.mean(1, keepdim=True), tex)
    pix = torch.arange(size, dtype=torch.float32) / size
    for _ in range(int(torch.randint(0, 12, (1,), generator=gen))):  # clutter: flat rectangles
        x0, y0 = torch.rand(n, 1, 1, generator=gen), torch.rand(n, 1, 1, generator=gen)
        w, h = (torch.rand(n, 2, 1, 1, generator=gen) * 0.25 + 0.02).unbind(1)
        inside = ((pix[None, None, :] - x0).abs() < w) & ((pix[None, :, None] - y0).abs() < h)
        tex = torch.where(inside[:, None], torch.rand(n, 3, 1, 1, generator=gen), tex)
    for _ in range(int(torch.randint(0, 4, (1,), generator=gen))):  # large white/grey/black shapes
        x0, y0 = torch.rand(n, 1, 1, generator=gen), torch.rand(n, 1, 1, generator=gen)
        w, h = (torch.rand(n, 2, 1, 1, generator=gen) * 0.35 + 0.05).unbind(1)
        r = ((pix[None, None, :] - x0) / w) ** 2 + ((pix[None, :, None] - y0) / h) ** 2
        shade = torch.rand(n, 1, 1, 1, generator=gen).expand(-1, 3, -1, -1)
        tex = torch.where((r < 1)[:, None], shade + 0.05 * torch.randn(n, 3, 1, 1, generator=gen), tex)
    return tex.clamp(0, 1)


def randomise(frames: Tensor, masks: Tensor, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Domain randomisation of a batch: frames (N, 3, H, W) in [0, 1], masks (N, K, H, W) bool →
    randomised frames and masks (bool), the same camera warp applied to both."""
    n, _, h, w = frames.shape
    m = masks.float()
    # Camera: output → input similarity (zoom in on the robot, shift, roll, mirror).
    zoom = torch.exp(torch.empty(n).uniform_(math.log(0.8), math.log(3.0), generator=gen))
    roll = torch.empty(n).uniform_(-0.21, 0.21, generator=gen)
    flip = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0)
    shift = torch.empty(n, 2).uniform_(-0.35, 0.35, generator=gen)
    cos, sin = torch.cos(roll) / zoom, torch.sin(roll) / zoom
    theta = torch.stack(
        [torch.stack([cos * flip, -sin, shift[:, 0]], 1), torch.stack([sin * flip, cos, shift[:, 1]], 1)], 1
    )
    grid = F.affine_grid(theta, [n, 3, h, w], align_corners=False)
    frames = F.grid_sample(frames, grid, padding_mode="border", align_corners=False)
    m = F.grid_sample(m, grid, align_corners=False) >= 0.5
    # Background replacement: keep the robot, repaint the rest.
    swap = torch.rand(n, generator=gen) < 0.5
    if swap.any():
        keep = m[swap, :1].float()
        frames[swap] = keep * frames[swap] + (1 - keep) * _texture(int(swap.sum()), h, gen)
    # Lighting and colour.
    frames = frames * torch.empty(n, 1, 1, 1).uniform_(0.6, 1.4, generator=gen)
    mean = frames.mean((1, 2, 3), keepdim=True)
    frames = (frames - mean) * torch.empty(n, 1, 1, 1).uniform_(0.7, 1.3, generator=gen) + mean
    frames = frames * torch.empty(n, 3, 1, 1).uniform_(0.8, 1.2, generator=gen)
    perm = torch.rand(n, generator=gen) < 0.3
    if perm.any():
        frames[perm] = frames[perm][:, torch.randperm(3, generator=gen)]
    grey = torch.rand(n, generator=gen) < 0.1
    if grey.any():
        frames[grey] = frames[grey].mean(1, keepdim=True).expand(-1, 3, -1, -1)
    blur = torch.rand(n, generator=gen) < 0.3
    if blur.any():
        frames[blur] = F.avg_pool2d(frames[blur], 3, stride=1, padding=1, count_include_pad=False)
    noise = torch.empty(n, 1, 1, 1).uniform_(0, 0.04, generator=gen)
    frames = frames + noise * torch.randn(frames.shape, generator=gen)
    return frames.clamp(0, 1), m


@torch.inference_mode()
def named_iou(encoder: ProposalEncoder, bank: FrameBank, batch: int = 64) -> float:
    """Mean IoU over visible parts of the proposal each part is named by (Hungarian on label score)."""
    scores = []
    for i in range(0, len(bank.frames), batch):
        idx = np.arange(i, min(i + batch, len(bank.frames)))
        frames, masks, _ = bank.batch(idx, encoder.queries.device)
        out = encoder(frames)
        prob = out.masks(frames.shape[-1]) >= 0.5
        logp = torch.log(out.labels()[..., :K] + 1e-6).cpu().numpy()
        for b in range(len(idx)):
            rows, cols = linear_sum_assignment(-logp[b])
            for r, c in zip(rows, cols, strict=True):
                gt = masks[b, c]
                if gt.any():
                    inter = (prob[b, r] & gt).sum().item()
                    union = (prob[b, r] | gt).sum().item()
                    scores.append(inter / max(union, 1))
    return float(np.mean(scores)) if scores else 0.0


def appearance_prototypes(cache: ParticleCache) -> Tensor:
    """(K, A): each part's mean codec appearance over the cached clips where it is present."""
    app = torch.from_numpy(cache.appearance).float()  # (N, T, K, A)
    q = torch.from_numpy(cache.geometry[..., 5]).float()[..., None]  # presence
    return (app * q).sum((0, 1)) / q.sum((0, 1)).clamp_min(1e-6)


def train_proposals(encoder: ProposalEncoder, train: FrameBank, val: FrameBank, run: StageRun) -> LoopResult:
    """Fit the encoder with the Hungarian set loss on randomised train frames; select by val IoU."""
    rng = np.random.default_rng(run.seed)
    gen = torch.Generator().manual_seed(run.seed)
    schedule = run.schedule

    dev = encoder.queries.device

    def step(_step: int) -> tuple[Tensor, dict[str, float]]:
        idx = rng.choice(len(train.frames), size=schedule.batch, replace=False)
        frames, masks, _ = train.batch(idx)  # randomised on the CPU (its generator), then moved
        with torch.autocast("cpu", enabled=False):
            frames, masks = randomise(frames.float().contiguous(), masks, gen)
        frames, masks = frames.to(dev), masks.to(dev)
        out = encoder(
            frames.contiguous()
        )  # contiguous: a bf16 step measured several times slower in channels_last
        with torch.autocast(dev.type, enabled=False):
            return proposal_loss(out, masks, part_depth(train, idx).to(dev))

    return fit(encoder, step, lambda: named_iou(encoder, val), run, desc="proposals")
