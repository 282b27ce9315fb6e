"""Delivery (§3.4, Eq. 5): blend the raw generation with persistence, ``x̂ = m ⊙ g + (1 − m) ⊙ x_C``.

Two masks:

- :func:`fixed_alpha_mask` — Table 1's fixed particle-alpha delivery: the union of where the
  particles were (``α_C``) and are predicted to be (``α_t``), dilated by a few pixels;
- :class:`BlendMask` — the learned causal confidence mask ``m_t ∈ [0, 1]^{H×W}``, computed only from
  inference-time quantities: predicted alpha motion ``|α_t − α_C|``, the alphas themselves, and the
  disagreement between candidates (``|g_t − x_C|``, ``|r_t − r_C|``, ``|g_t − r_t|``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acrossvam_core.model.decoder import DecoderInputs

FIXED_ALPHA_DILATION = 2  # pixels


def deliver(mask: Tensor, generation: Tensor, persistence: Tensor) -> Tensor:
    """mask (B, 1, H, W), images (B, 3, H, W) → delivered frame."""
    return mask * generation + (1 - mask) * persistence


def fixed_alpha_mask(alpha_t: Tensor, alpha_c: Tensor, dilation: int = FIXED_ALPHA_DILATION) -> Tensor:
    """(B, 1, H, W) alphas → (B, 1, H, W) mask = dilate(max(α_t, α_C))."""
    m = torch.maximum(alpha_t, alpha_c)
    return _max_filter(m, dilation) if dilation > 0 else m


def _max_filter(x: Tensor, r: int) -> Tensor:
    """(B, 1, H, W) → the max over each (2r + 1)² square; shifted maxima, one axis at a time: exactly
    ``max_pool2d(x, 2r + 1, stride=1, padding=r)`` (zero padding is neutral for alphas ≥ 0), and
    ~10x faster on the CPU."""
    h, w = x.shape[-2:]
    p = F.pad(x, (r, r, 0, 0))
    x = torch.stack([p[..., i : i + w] for i in range(2 * r + 1)]).amax(0)
    p = F.pad(x, (0, 0, r, r))
    return torch.stack([p[..., i : i + h, :] for i in range(2 * r + 1)]).amax(0)


def mask_features(g_t: Tensor, inputs: DecoderInputs) -> Tensor:
    """The six inference-time feature maps (B, 6, H, W) the learned mask sees: the raw generation
    g_t (B, 3, H, W) beside the decoder inputs it came from."""
    x_c, r_t, r_c, a_t, a_c = inputs.x_c, inputs.r_t, inputs.r_c, inputs.a_t, inputs.a_c
    return torch.cat(
        [
            a_t,
            a_c,
            (a_t - a_c).abs(),
            (g_t - x_c).abs().mean(1, keepdim=True),
            (r_t - r_c).abs().mean(1, keepdim=True),
            (g_t - r_t).abs().mean(1, keepdim=True),
        ],
        1,
    )


class BlendMask(nn.Module):
    """Learned causal confidence mask: features (B, 6, H, W) → m_t (B, 1, H, W)."""

    def __init__(self, width: int = 24) -> None:
        super().__init__()
        self.local = nn.Sequential(
            nn.Conv2d(6, width, 3, padding=1), nn.SiLU(), nn.Conv2d(width, width, 3, padding=1), nn.SiLU()
        )
        self.wide = nn.Sequential(
            nn.Conv2d(width, width, 4, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv2d(width, width, 4, stride=2, padding=1),
            nn.SiLU(),
        )
        self.out = nn.Conv2d(2 * width, 1, 3, padding=1)
        nn.init.constant_(self.out.bias, -2.0)  # type: ignore[arg-type]  # start close to persistence

    def forward(self, features: Tensor) -> Tensor:
        h = self.local(features)
        w = F.interpolate(self.wide(h), size=h.shape[-2:], mode="bilinear", align_corners=False)
        return torch.sigmoid(self.out(torch.cat([h, w], 1)))
