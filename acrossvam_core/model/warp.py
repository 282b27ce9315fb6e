"""Particle-guided motion: the last context frame's pixels moved by the predicted particle motion.

Each part's pixels in ``x_C`` — selected by the part masks of the last context frame, from which the
context particles were computed (the codec's rendered part alpha where a clip has none) — are
carried by the affine map between the part's context box and its predicted box
(translation and scale, the codec's own box convention), and composited far → near over the context
frame, whose area under the context parts is filled with the codec's background. A correct
trajectory becomes crisp moved pixels with no learned weights; a part that does not move keeps its
pixels. Everything is a function of the context and the predicted particles (nothing of the future).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from acrossvam_core.model.codec import ParticleCodec, box_theta
from acrossvam_core.model.particles import DEPTH


def _compose(outer: Tensor, inner: Tensor) -> Tensor:
    """Affine maps (N, 2, 3): ``outer ∘ inner``."""
    a = outer[:, :, :2] @ inner[:, :, :2]
    b = outer[:, :, :2] @ inner[:, :, 2:] + outer[:, :, 2:]
    return torch.cat([a, b], dim=2)


def warp_grid(codec: ParticleCodec, geom_c: Tensor, geom_t: Tensor, size: int) -> Tensor:
    """Sampling grids (N·K, S, S, 2): for each pixel of the predicted frame, where part k's pixel
    came from in the context frame. geom_c, geom_t (N, K, 6)."""
    cfg = codec.cfg
    paste = box_theta(geom_t.reshape(-1, 6), cfg.glimpse_margin, cfg.min_box, crop=False)
    crop = box_theta(geom_c.reshape(-1, 6), cfg.glimpse_margin, cfg.min_box, crop=True)
    theta = _compose(crop, paste)
    return F.affine_grid(theta, [theta.shape[0], 1, size, size], align_corners=False)


def particle_warp(
    codec: ParticleCodec,
    x_c: Tensor,
    geom_c: Tensor,
    geom_t: Tensor,
    part_alpha_c: Tensor,
    background_rgb: Tensor,
) -> tuple[Tensor, Tensor]:
    """The warped frame and its alpha.

    x_c (N, 3, H, W) the last context frame; geom_c (N, K, 6) its particles; geom_t (N, K, 6) the
    predicted particles of one future step; part_alpha_c (N, K, H, W) the parts' masks (or alpha) in
    the context frame; background_rgb (N, 3, H, W) the codec's decoded context background →
    (N, 3, H, W) frame in [0, 1] and (N, 1, H, W) the moved parts' union alpha.
    """
    n, k = geom_t.shape[:2]
    s = x_c.shape[-1]
    grid = warp_grid(codec, geom_c, geom_t, s).to(x_c.dtype)
    src = x_c[:, None].expand(n, k, *x_c.shape[1:]).reshape(n * k, *x_c.shape[1:])
    moved = F.grid_sample(src, grid, align_corners=False, padding_mode="border").reshape(n, k, 3, s, s)
    a = F.grid_sample(part_alpha_c.reshape(n * k, 1, s, s), grid, align_corners=False).reshape(n, k, 1, s, s)
    a_c = 1 - torch.prod(1 - part_alpha_c, dim=1, keepdim=True)  # union of the context parts
    out = x_c * (1 - a_c) + background_rgb * a_c
    total = torch.zeros_like(a_c)
    rows = torch.arange(n, device=x_c.device)
    for i in torch.argsort(geom_t[:, :, DEPTH], dim=1, descending=True).unbind(1):  # far → near
        out = out * (1 - a[rows, i]) + moved[rows, i] * a[rows, i]
        total = total + a[rows, i] * (1 - total)
    return out.clamp(0, 1), total
