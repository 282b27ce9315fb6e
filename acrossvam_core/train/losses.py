"""Differentiable appearance losses: L1 + (1 − SSIM) + LPIPS with extra motion-region weight (§3.4)."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acrossvam_core.common.lpips import load_lpips


@lru_cache(maxsize=4)
def _gauss(size: int = 11, sigma: float = 1.5) -> Tensor:
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim_map(x: Tensor, y: Tensor) -> Tensor:
    """Gaussian-window SSIM map (B, C, H', W') of images in [0, 1] (valid region, σ = 1.5)."""
    c = x.shape[1]
    g = _gauss().to(x.device, x.dtype)
    kx = g.view(1, 1, 1, -1).repeat(c, 1, 1, 1)
    ky = g.view(1, 1, -1, 1).repeat(c, 1, 1, 1)

    def blur(t: Tensor) -> Tensor:
        return F.conv2d(F.conv2d(t, kx, groups=c), ky, groups=c)

    mx, my = blur(x), blur(y)
    vx, vy, cov = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mx * my + c1) * (2 * cov + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))


def lpips_loss(model: Any, x: Tensor, y: Tensor) -> Tensor:  # model: an ``lpips.LPIPS`` (untyped)
    """LPIPS v0.1 (spatial average) of images in [-1, 1] with a gradient-safe feature normalisation.

    ``lpips.normalize_tensor`` divides by ``sqrt(Σ f²)``, whose gradient is NaN where a feature vector is
    exactly zero (frequent after ReLU); ``f · rsqrt(Σ f² + ε)`` has the same value there and a finite
    gradient. Runs in fp32 whatever the surrounding autocast.
    """
    with torch.autocast(x.device.type, enabled=False):
        fx = model.net.forward(model.scaling_layer(x.float()))
        fy = model.net.forward(model.scaling_layer(y.float()))
        total = x.new_zeros(x.shape[0], 1, 1, 1, dtype=torch.float32)
        for k in range(model.L):
            a = fx[k] * torch.rsqrt((fx[k] ** 2).sum(1, keepdim=True) + 1e-10)
            b = fy[k] * torch.rsqrt((fy[k] ** 2).sum(1, keepdim=True) + 1e-10)
            total = total + model.lins[k]((a - b) ** 2).mean(dim=(2, 3), keepdim=True)
    return total


class AppearanceLoss(nn.Module):
    """``λ1·L1_w + λs·(1 − SSIM) + λp·LPIPS``; ``L1_w`` weights pixels by ``1 + motion_weight · region``.

    LPIPS uses the real AlexNet weights; where they are unavailable the term is dropped (and
    ``has_lpips`` says so), never replaced by random weights.
    """

    def __init__(self, *, l1: float = 1.0, ssim: float = 0.5, lpips: float = 0.2, motion_weight: float = 4.0):
        super().__init__()
        self.w_l1, self.w_ssim, self.w_lpips, self.motion_weight = l1, ssim, lpips, motion_weight
        metric = load_lpips("alex") if lpips > 0 else None
        self.lpips = metric.model if metric is not None else None

    @property
    def has_lpips(self) -> bool:
        return self.lpips is not None

    def forward(self, pred: Tensor, target: Tensor, region: Tensor) -> tuple[Tensor, dict[str, float]]:
        """pred, target (B, 3, H, W) in [0, 1]; region (B, 1, H, W) motion/foreground weight in [0, 1].

        Computed in fp32 whatever the surrounding autocast: SSIM's variances (E[x²] − E[x]²) cancel
        catastrophically in bf16 and turn the loss into −inf.
        """
        with torch.autocast(pred.device.type, enabled=False):
            return self._forward(pred.float(), target.float(), region.float())

    def _forward(self, pred: Tensor, target: Tensor, region: Tensor) -> tuple[Tensor, dict[str, float]]:
        w = 1 + self.motion_weight * region
        l1 = ((pred - target).abs() * w).mean() / w.mean()
        s = 1 - ssim_map(pred, target).mean()
        loss = self.w_l1 * l1 + self.w_ssim * s
        logs = {"l1": l1.item(), "dssim": s.item()}
        if self.lpips is not None and self.w_lpips > 0:
            lp = lpips_loss(self.lpips, pred * 2 - 1, target * 2 - 1).mean()
            loss = loss + self.w_lpips * lp
            logs["lpips"] = lp.item()
        return loss, logs
