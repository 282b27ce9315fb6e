"""Mask-free particle proposals: an RGB-only set-prediction encoder (the path for clips without masks).

The paper derives particles from robot/arm/gripper masks and keeps Hungarian matching "for
proposal-based inference"; this module is that proposal side. ``ProposalEncoder`` sees one RGB frame
and returns ``P`` unordered proposals, each a soft mask, a label distribution over (robot, arm,
gripper, none) and a depth. It is a small MaskFormer-style model:

- a strided CNN gives 16 × 16 tokens and 32 × 32 pixel embeddings (with coordinate channels);
- ``P`` learned queries attend to the tokens (two cross-/self-attention layers);
- each query's mask is ``q · e(x, y)`` over the pixel embeddings, its label and depth come from
  small heads on the query.

Training (``acrossvam_core.train.proposal_stage``) matches the proposals to the mask-derived parts
by Hungarian matching (:func:`match_targets`), so the loss is invariant to the proposals' order.
Particle geometry of a proposal is :func:`~acrossvam_core.model.geometry.mask_geometry` of its
binarised mask, exactly as for a ground-truth mask; tracking and labelling are in
:mod:`acrossvam_core.model.tracking`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

from acrossvam_core.model.codec import ParticleCodec
from acrossvam_core.model.particles import K
from acrossvam_core.model.tracking import MASK_THRESHOLD, Proposals, proposal_geometry

NONE_LABEL = K  # label index of "no part"


@dataclass(frozen=True)
class ProposalConfig:
    """``slots`` proposals per frame; ``widths`` of the four stride-2 CNN levels (64², 32², 16², 8²
    at 128² input); ``width`` of queries and pixel embeddings; ``mask_size`` the side of the
    predicted mask logits (upsampled to the image for geometry)."""

    slots: int = 6
    widths: tuple[int, int, int, int] = (24, 48, 96, 128)
    width: int = 64
    layers: int = 2
    heads: int = 4
    mask_size: int = 32
    image_size: int = 128

    def __post_init__(self) -> None:
        if self.slots < K:
            raise ValueError(f"proposals.slots must be at least {K}, got {self.slots}")
        if self.width % self.heads:
            raise ValueError("proposals.width must be divisible by proposals.heads")
        if self.image_size // self.mask_size != 4:
            raise ValueError("proposals.mask_size must be image_size / 4")


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 4, stride=2, padding=1),
        nn.GroupNorm(8 if cout % 8 == 0 else 1, cout),
        nn.SiLU(),
        nn.Conv2d(cout, cout, 3, padding=1),
        nn.GroupNorm(8 if cout % 8 == 0 else 1, cout),
        nn.SiLU(),
    )


def _coords_like(like: Tensor) -> Tensor:
    """(N, 2, H, W) x and y coordinates in [−1, 1] for a (N, C, H, W) feature map."""
    n, _, h, w = like.shape
    ys = torch.linspace(-1, 1, h, dtype=like.dtype, device=like.device)
    xs = torch.linspace(-1, 1, w, dtype=like.dtype, device=like.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy])[None].expand(n, -1, -1, -1)


class _QueryLayer(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.cross = nn.MultiheadAttention(width, heads, batch_first=True)
        self.self_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.n1, self.n2, self.n3 = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))

    def forward(self, q: Tensor, tokens: Tensor) -> Tensor:
        h = self.n1(q)
        q = q + self.cross(h, tokens, tokens, need_weights=False)[0]
        h = self.n2(q)
        q = q + self.self_attn(h, h, h, need_weights=False)[0]
        return q + self.mlp(self.n3(q))


@dataclass(frozen=True, eq=False)
class ProposalOutput:
    """Per frame: ``mask_logits`` (N, P, m, m), ``label_logits`` (N, P, K + 1) over (robot, arm,
    gripper, none) and ``depth`` (N, P) in metres."""

    mask_logits: Tensor
    label_logits: Tensor
    depth: Tensor

    def masks(self, size: int) -> Tensor:
        """Mask probabilities (N, P, size, size)."""
        up = F.interpolate(self.mask_logits.float(), size=(size, size), mode="bilinear", align_corners=False)
        return torch.sigmoid(up)

    def labels(self) -> Tensor:
        """Label probabilities (N, P, K + 1)."""
        return torch.softmax(self.label_logits.float(), -1)


class ProposalEncoder(nn.Module):
    """RGB frames (N, 3, H, W) in [0, 1] → :class:`ProposalOutput` with ``P`` unordered proposals.

    ``prototypes`` (K, A) holds the mean codec appearance of each part over the training clips; the
    tracker compares a track's appearance with them when it names tracks robot, arm and gripper.
    """

    prototypes: Tensor

    def __init__(self, cfg: ProposalConfig, appearance_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        w1, w2, w3, w4 = cfg.widths
        d = cfg.width
        self.l1, self.l2 = _block(3 + 2, w1), _block(w1, w2)
        self.l3, self.l4 = _block(w2, w3), _block(w3, w4)
        self.tok16 = nn.Conv2d(w3 + 2, d, 1)
        self.tok8 = nn.Conv2d(w4 + 2, d, 1)
        self.pix = nn.Sequential(
            nn.Conv2d(w2 + d + 2, d, 3, padding=1), nn.GroupNorm(8, d), nn.SiLU(), nn.Conv2d(d, d, 1)
        )
        self.queries = nn.Parameter(torch.randn(cfg.slots, d) * 0.5)
        self.layers = nn.ModuleList(_QueryLayer(d, cfg.heads) for _ in range(cfg.layers))
        self.out_norm = nn.LayerNorm(d)
        self.mask_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        self.label_head = nn.Linear(d, K + 1)
        self.depth_head = nn.Linear(d, 1)
        nn.init.constant_(self.depth_head.bias, 1.5)
        self.register_buffer("prototypes", torch.zeros(K, appearance_dim))

    def forward(self, frames: Tensor) -> ProposalOutput:
        n = frames.shape[0]
        x = torch.cat([frames * 2 - 1, _coords_like(frames)], 1)
        f1 = self.l1(x)
        f2 = self.l2(f1)  # 32²
        f3 = self.l3(f2)  # 16²
        f4 = self.l4(f3)  # 8²
        t16 = self.tok16(torch.cat([f3, _coords_like(f3)], 1))
        t8 = self.tok8(torch.cat([f4, _coords_like(f4)], 1))
        tokens = torch.cat([t16.flatten(2), t8.flatten(2)], 2).transpose(1, 2)  # (N, 320, d)
        up = F.interpolate(t16, size=f2.shape[-2:], mode="bilinear", align_corners=False)
        pix = self.pix(torch.cat([f2, up, _coords_like(f2)], 1))  # (N, d, 32, 32)
        q = self.queries[None].expand(n, -1, -1).to(tokens.dtype)
        for layer in self.layers:
            q = layer(q, tokens)
        q = self.out_norm(q)
        mask_logits = torch.einsum("npd,ndhw->nphw", self.mask_head(q), pix) / self.cfg.width**0.5
        return ProposalOutput(mask_logits, self.label_head(q), self.depth_head(q).squeeze(-1))


# Training targets and the permutation-invariant loss ---------------------------------------------


def mask_targets(masks: Tensor, size: int) -> Tensor:
    """Part masks (N, K, H, W) bool → soft targets (N, K, size, size) by area averaging."""
    return F.adaptive_avg_pool2d(masks.float(), size)


def _pair_costs(out: ProposalOutput, target: Tensor, present: Tensor) -> Tensor:
    """Matching cost (N, P, K): −log p(label) + mask BCE + dice, per proposal and part."""
    logp = torch.log_softmax(out.label_logits.float(), -1)[..., :K]  # (N, P, K)
    logits = out.mask_logits.float().flatten(2)  # (N, P, M)
    tgt = target.flatten(2)  # (N, K, M)
    m = logits.shape[-1]
    # BCE(x, y) averaged over pixels, for every (proposal, part) pair at once.
    bce = (F.softplus(logits).sum(-1)[..., None] - logits @ tgt.transpose(1, 2)) / m
    prob = torch.sigmoid(logits)
    inter = prob @ tgt.transpose(1, 2)
    dice = 1 - (2 * inter + 1) / (prob.sum(-1)[..., None] + tgt.sum(-1)[:, None, :] + 1)
    cost = -logp + bce + dice
    return cost.masked_fill(~present[:, None, :], 1e4)


@torch.no_grad()
def match_targets(
    out: ProposalOutput, target: Tensor, present: Tensor
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Hungarian matching per frame: ``(proposal indices, part indices)`` over the present parts."""
    cost = _pair_costs(out, target, present).cpu().numpy()
    pairs = []
    for i in range(cost.shape[0]):
        parts = np.flatnonzero(present[i].cpu().numpy())
        rows, cols = linear_sum_assignment(cost[i][:, parts])
        pairs.append((rows, parts[cols]))
    return pairs


def proposal_loss(
    out: ProposalOutput,
    masks: Tensor,
    part_depth: Tensor,
    *,
    none_weight: float = 0.2,
    depth_weight: float = 1.0,
) -> tuple[Tensor, dict[str, float]]:
    """Set loss of one batch: CE over labels (unmatched proposals → "none"), mask BCE + dice and
    depth L1 on matched proposals. masks (N, K, H, W) bool, part_depth (N, K) metres (NaN: absent)."""
    target = mask_targets(masks, out.mask_logits.shape[-1])
    present = (masks.flatten(2).sum(-1) > 0) & torch.isfinite(part_depth)
    pairs = match_targets(out, target, present)
    n, p = out.label_logits.shape[:2]
    labels = torch.full((n, p), NONE_LABEL, dtype=torch.long, device=masks.device)
    bi, pi, ki = [], [], []
    for b, (rows, cols) in enumerate(pairs):
        labels[b, torch.as_tensor(rows, dtype=torch.long)] = torch.as_tensor(
            cols, dtype=torch.long, device=labels.device
        )
        bi += [b] * len(rows)
        pi += list(rows)
        ki += list(cols)
    weight = torch.ones(K + 1, device=masks.device)
    weight[NONE_LABEL] = none_weight
    l_cls = F.cross_entropy(out.label_logits.float().reshape(n * p, -1), labels.reshape(-1), weight=weight)
    b_idx, p_idx, k_idx = (torch.as_tensor(v, dtype=torch.long) for v in (bi, pi, ki))
    logits = out.mask_logits.float()[b_idx, p_idx].flatten(1)
    tgt = target[b_idx, k_idx].flatten(1)
    l_bce = F.binary_cross_entropy_with_logits(logits, tgt)
    prob = torch.sigmoid(logits)
    l_dice = (1 - (2 * (prob * tgt).sum(-1) + 1) / (prob.sum(-1) + tgt.sum(-1) + 1)).mean()
    l_depth = (out.depth.float()[b_idx, p_idx] - part_depth[b_idx, k_idx]).abs().mean()
    loss = l_cls + l_bce + l_dice + depth_weight * l_depth
    return loss, {"cls": l_cls.item(), "dice": l_dice.item(), "depth": l_depth.item()}


@torch.inference_mode()
def propose(encoder: ProposalEncoder, codec: ParticleCodec, frames: np.ndarray) -> Proposals:
    """Frames uint8 (T, H, W, 3) → the clip's unordered :class:`Proposals`, with each proposal's
    geometry from its binarised mask and its appearance from the codec's glimpse encoder."""
    dev = encoder.queries.device
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(dev).permute(0, 3, 1, 2).float() / 255.0
    out = encoder(x)
    masks = out.masks(x.shape[-1])
    depth = out.depth.float().cpu().numpy()
    geometry = proposal_geometry(masks.cpu().numpy(), depth)
    appearance, _ = codec.encode(x, masks >= MASK_THRESHOLD, torch.from_numpy(geometry).to(dev))
    return Proposals(
        masks.cpu().numpy(), out.labels().cpu().numpy(), depth, geometry, appearance.float().cpu().numpy()
    )
