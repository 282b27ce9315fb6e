"""The semantic particle codec (§3.2): learned appearance/background encoder and particle renderer.

Geometry comes from the part masks (:mod:`acrossvam_core.model.geometry`); this module learns the
rest of ``z = [p, s, d, q, a]`` and the background latent ``b``:

- appearance ``a`` (A floats per particle): a CNN over a glimpse cropped around the particle's box
  (RGB plus the part's mask, resampled to G×G with a spatial transformer);
- background ``b`` (C_b × g × g): a CNN over the frame with the robot blanked out;
- the renderer decodes each particle's ``a`` into an RGBA glimpse, pastes it at ``(p, s)`` and
  composites the particles far-to-near by depth ``d`` over the decoded background, giving the RGB
  proposal ``r_t`` and the alpha map ``α_t`` (DDLP-style compositing).

Stage (i) trains it as an autoencoder (:func:`codec_loss`); afterwards it is frozen.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acrossvam_core.model.particles import DEPTH, PRESENCE, Particles


@dataclass(frozen=True)
class CodecConfig:
    """Codec sizes. ``glimpse_margin`` enlarges each particle's box so the glimpse includes its edges."""

    appearance_dim: int = 16
    background_channels: int = 4
    background_grid: int = 8
    glimpse_size: int = 32
    glimpse_margin: float = 1.4
    hidden: int = 32
    image_size: int = 128
    slots: int = 3
    min_box: float = 0.06

    def __post_init__(self) -> None:
        if self.image_size % self.background_grid or (self.image_size // self.background_grid) & (
            self.image_size // self.background_grid - 1
        ):
            raise ValueError("codec.image_size / background_grid must be a power of two")
        if self.glimpse_size % 4 or self.glimpse_size < 8:
            raise ValueError("codec.glimpse_size must be a multiple of 4, at least 8")

    @property
    def floats_per_frame(self) -> int:
        """Particle state plus background latent per frame (the paper's "Floats" column)."""
        return self.slots * (6 + self.appearance_dim) + self.background_channels * self.background_grid**2


def _down(cin: int, cout: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.GroupNorm(1, cout), nn.SiLU())


def _up(cin: int, cout: int) -> nn.Module:
    return nn.Sequential(
        nn.Upsample(scale_factor=2, mode="nearest"),
        nn.Conv2d(cin, cout, 3, padding=1),
        nn.GroupNorm(1, cout),
        nn.SiLU(),
    )


def box_theta(geometry: Tensor, margin: float, min_box: float, *, crop: bool) -> Tensor:
    """Affine matrices (N, 2, 3) between the image and each particle's box.

    ``geometry`` (N, 6). ``crop=True`` maps glimpse coords → image coords (to sample a glimpse);
    ``crop=False`` maps image coords → glimpse coords (to paste a glimpse into the image).
    """
    c = geometry[:, 0:2] * 2 - 1
    half = (geometry[:, 2:4] * margin).clamp(
        min=min_box
    )  # half-size in [-1, 1] units = full size as a fraction
    theta = geometry.new_zeros(geometry.shape[0], 2, 3)
    if crop:
        theta[:, 0, 0], theta[:, 1, 1] = half[:, 0], half[:, 1]
        theta[:, :, 2] = c
    else:
        theta[:, 0, 0], theta[:, 1, 1] = 1 / half[:, 0], 1 / half[:, 1]
        theta[:, :, 2] = -c / half
    return theta


class ParticleCodec(nn.Module):
    """Encoder (appearance, background) and renderer of the semantic particles."""

    def __init__(self, cfg: CodecConfig) -> None:
        super().__init__()
        self.cfg = cfg
        h, g = cfg.hidden, cfg.glimpse_size
        n_glimpse_down = 3 if g >= 16 else 2
        self.glimpse_enc = nn.Sequential(
            _down(4, h),
            *[_down(h, h) for _ in range(n_glimpse_down - 1)],
            nn.Flatten(),
            nn.Linear(h * (g >> n_glimpse_down) ** 2, cfg.appearance_dim),
        )
        n_bg = (cfg.image_size // cfg.background_grid).bit_length() - 1
        self.bg_enc = nn.Sequential(
            _down(4, h), *[_down(h, h) for _ in range(n_bg - 1)], nn.Conv2d(h, cfg.background_channels, 1)
        )
        self.slot_embed = nn.Parameter(torch.randn(cfg.slots, cfg.appearance_dim) * 0.1)
        self._g0 = g // 4
        self.glimpse_fc = nn.Linear(cfg.appearance_dim, h * self._g0**2)
        self.glimpse_dec = nn.Sequential(_up(h, h), _up(h, h), nn.Conv2d(h, 4, 3, padding=1))
        self.bg_dec = nn.Sequential(
            nn.Conv2d(cfg.background_channels, h, 3, padding=1),
            nn.SiLU(),
            *[_up(h, h) for _ in range(n_bg)],
            nn.Conv2d(h, 3, 3, padding=1),
        )

    # Encoder ------------------------------------------------------------------------------------
    def encode(self, frames: Tensor, masks: Tensor, geometry: Tensor) -> tuple[Tensor, Tensor]:
        """frames (N, 3, H, W) in [0, 1], masks (N, K, H, W), geometry (N, K, 6) →
        appearance (N, K, A), background (N, C_b, g, g)."""
        n, k = geometry.shape[:2]
        x = torch.cat([frames.unsqueeze(1).expand(-1, k, -1, -1, -1), masks.unsqueeze(2).to(frames.dtype)], 2)
        x = x.reshape(n * k, 4, *frames.shape[-2:])
        theta = box_theta(geometry.reshape(n * k, 6), self.cfg.glimpse_margin, self.cfg.min_box, crop=True)
        size = (n * k, 4, self.cfg.glimpse_size, self.cfg.glimpse_size)
        grid = F.affine_grid(theta.to(x.dtype), list(size), align_corners=False)
        glimpses = F.grid_sample(x, grid, align_corners=False)
        appearance = self.glimpse_enc(glimpses).reshape(n, k, -1)
        robot = masks[:, :1].to(frames.dtype)
        background = self.bg_enc(torch.cat([frames * (1 - robot), robot], 1))
        return appearance, background

    # Renderer -----------------------------------------------------------------------------------
    def decode_background(self, background: Tensor) -> Tensor:
        """(N, C_b, g, g) → RGB (N, 3, H, W) in [0, 1]."""
        return torch.sigmoid(self.bg_dec(background))

    def decode_glimpses(self, appearance: Tensor) -> Tensor:
        """appearance (N, K, A) → per-particle RGBA logits (N, K, 4, g, g), before placement."""
        n, k = appearance.shape[:2]
        z = self.glimpse_fc(appearance + self.slot_embed).reshape(n * k, self.cfg.hidden, self._g0, self._g0)
        rgba = self.glimpse_dec(z)
        return rgba.reshape(n, k, *rgba.shape[1:])

    def render(
        self,
        geometry: Tensor,
        appearance: Tensor,
        background: Tensor,
        *,
        background_rgb: Tensor | None = None,
        glimpses: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Composite particles over the background.

        geometry (N, K, 6), appearance (N, K, A), background (N, C_b, g, g) →
        rgb ``r`` (N, 3, H, W), alpha ``α`` (N, 1, H, W), per-part alpha (N, K, H, W).
        ``background_rgb`` (N, 3, H, W) and ``glimpses`` (N, K, 4, g, g) are
        ``decode_background(background)`` and ``decode_glimpses(appearance)`` when the caller has them
        already (a clip's context appearance and background are the same for every future step).
        """
        n, k = geometry.shape[:2]
        s = self.cfg.image_size
        rgba = (self.decode_glimpses(appearance) if glimpses is None else glimpses).flatten(0, 1)
        theta = box_theta(geometry.reshape(n * k, 6), self.cfg.glimpse_margin, self.cfg.min_box, crop=False)
        grid = F.affine_grid(theta.to(rgba.dtype), [n * k, 4, s, s], align_corners=False)
        placed = F.grid_sample(rgba, grid, align_corners=False, padding_mode="zeros")
        placed = placed.reshape(n, k, 4, s, s)
        colour = torch.sigmoid(placed[:, :, :3])
        inside = F.grid_sample(torch.ones_like(rgba[:, :1]), grid, align_corners=False).reshape(n, k, 1, s, s)
        alpha = (
            torch.sigmoid(placed[:, :, 3:]) * inside * geometry[:, :, PRESENCE, None, None, None].clamp(0, 1)
        )
        rgb = self.decode_background(background) if background_rgb is None else background_rgb
        total = torch.zeros_like(rgb[:, :1])
        order = torch.argsort(geometry[:, :, DEPTH], dim=1, descending=True)  # far → near
        for i in range(k):
            idx = order[:, i]
            a = alpha[torch.arange(n), idx]
            rgb = rgb * (1 - a) + colour[torch.arange(n), idx] * a
            total = total + a * (1 - total)
        return rgb, total, alpha[:, :, 0]

    def forward(self, frames: Tensor, masks: Tensor, geometry: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Autoencode: (N, 3, H, W), (N, K, H, W), (N, K, 6) → reconstruction, alpha, part alpha."""
        appearance, background = self.encode(frames, masks, geometry)
        return self.render(geometry, appearance, background)

    def particles(self, frames: Tensor, masks: Tensor, geometry: Tensor) -> tuple[Particles, Tensor]:
        """Windows (B, T, 3, H, W) → Particles (B, T, K, ·) and background latents (B, T, C_b, g, g)."""
        b, t = frames.shape[:2]
        app, bg = self.encode(frames.flatten(0, 1), masks.flatten(0, 1), geometry.flatten(0, 1))
        return (
            Particles(geometry=geometry, appearance=app.reshape(b, t, *app.shape[1:])),
            bg.reshape(b, t, *bg.shape[1:]),
        )


def codec_loss(
    codec: ParticleCodec, frames: Tensor, masks: Tensor, geometry: Tensor, mask_weight: float = 0.5
) -> tuple[Tensor, dict[str, float]]:
    """Stage (i) autoencoder loss: L1 reconstruction + background-only L1 off the robot + BCE of
    each part's alpha against its mask (the masks anchor which particle draws which part)."""
    appearance, background = codec.encode(frames, masks, geometry)
    recon, _, part_alpha = codec.render(geometry, appearance, background)
    l_rec = (recon - frames).abs().mean()
    off_robot = 1 - masks[:, :1].to(frames.dtype)
    l_bg = ((codec.decode_background(background) - frames).abs() * off_robot).mean()
    l_mask = F.binary_cross_entropy(part_alpha.float().clamp(1e-4, 1 - 1e-4), masks.float())
    loss = l_rec + 0.5 * l_bg + mask_weight * l_mask
    return loss, {"recon_l1": l_rec.item(), "bg_l1": l_bg.item(), "mask_bce": l_mask.item()}


def module_hash(module: nn.Module, cfg: object) -> str:
    """A stable short hash of a module's weights and config (keys the particle cache)."""
    h = hashlib.sha256(json.dumps(asdict(cfg), sort_keys=True).encode())  # type: ignore[call-overload]
    for name, tensor in sorted(module.state_dict().items()):
        buf = io.BytesIO()
        buf.write(tensor.detach().cpu().contiguous().float().numpy().tobytes())
        h.update(name.encode())
        h.update(buf.getvalue())
    return h.hexdigest()[:16]
