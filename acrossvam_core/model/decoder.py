"""The causal motion–appearance decoder (§3.4): appearance encoder, residual prior and refiner.

Every input is a function of ``(x_{1:C}, c, ẑ_{C+1:T})``: the last context frame ``x_C``, the renderer's
proposals from context particles (``r_C, α_C``) and from predicted particles (``r_t, α_t``). Nothing
here sees a future frame.

- ``E_app``: ``h_C = E_app(x_C)``, a 4 × 32 × 32 residual code of the last context frame only;
- ``P_ψ``: the residual code of frame t, ``ĥ_t``, from ``(h_C, r_C, α_C, r_t, α_t, t − C)``: the
  DensePrior regresses it, ``ĥ_t = h_C + P_ψ(…)``; the DiffPrior (``prior="diff"``) integrates a
  flow-matching velocity field from ``h_C`` in ``prior_steps`` Euler steps. Both learn from the true
  frame's code ``E_app(x_t)`` — a target only, never an input;
- ``R_φ``: ``g_t = clip(x_C + R_φ(r_t, α_t, ĥ_t, x_C))``, a small U-Net predicting a residual on the
  context frame, so static pixels start out as persistence. With ``warp_base`` it also sees the
  particle-guided warp ``w_t`` (x_C's part pixels moved along the predicted particles,
  ``model/warp.py``) and predicts a residual on it, ``g_t = clip(w_t + R_φ(r_t, α_t, ĥ_t, x_C, w_t))``:
  a correct trajectory starts out as crisp moved pixels and the refiner corrects what warping cannot.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class DecoderConfig:
    code_channels: int = 4
    code_size: int = 32
    prior_width: int = 64
    prior_blocks: int = 4
    # 16 channels at full resolution: the (32, 64, 128) refiner took 36 ms for 5 frames here, this 21 ms.
    refiner_widths: tuple[int, int, int] = (16, 64, 128)
    mask_width: int = 24
    future: int = 5
    image_size: int = 128
    warp_base: bool = False  # the refiner's residual base: the particle warp w_t instead of x_C
    prior: Literal["dense", "diff"] = "dense"  # P_ψ: DensePrior (regression) or DiffPrior (flow matching)
    prior_steps: int = 2  # the DiffPrior's Euler steps at inference
    flow_noise: float = 0.5  # std of the DiffPrior's source around h_C during training, in code units

    def __post_init__(self) -> None:
        if self.image_size % self.code_size:
            raise ValueError("decoder.image_size must be a multiple of code_size")
        if self.prior not in ("dense", "diff"):
            raise ValueError(f"decoder.prior must be 'dense' or 'diff', got {self.prior!r}")
        if self.prior_steps < 1 or self.flow_noise < 0:
            raise ValueError("decoder.prior_steps must be >= 1 and flow_noise >= 0")


@dataclass(frozen=True)
class DecoderInputs:
    """What the decoder sees of one batch of B future frames — inference-time quantities only.

    ``x_c`` the last context frame (B, 3, H, W); ``r_c``, ``a_c`` the render (B, 3, H, W) and alpha
    (B, 1, H, W) of the context particles; ``r_t``, ``a_t`` those of the predicted particles;
    ``step`` (B,) int64 = t − C ∈ 1..5; ``h_c`` the context's residual code (B, 4, 32, 32) when it was
    computed once per clip (the inference session does), else the decoder computes it from ``x_c``;
    ``w_t`` the particle-guided warp of ``x_c`` along the predicted particles (B, 3, H, W), which a
    ``warp_base`` decoder needs. Images are in [0, 1].
    """

    x_c: Tensor
    r_c: Tensor
    a_c: Tensor
    r_t: Tensor
    a_t: Tensor
    step: Tensor
    h_c: Tensor | None = None
    w_t: Tensor | None = None

    def images(self, fn: Callable[[Tensor], Tensor]) -> DecoderInputs:
        """The same inputs with ``fn`` applied to the images (a dtype or memory-format cast);
        ``step`` and ``h_c`` stay as they are."""
        return replace(
            self, x_c=fn(self.x_c), r_c=fn(self.r_c), a_c=fn(self.a_c), r_t=fn(self.r_t), a_t=fn(self.a_t),
            w_t=None if self.w_t is None else fn(self.w_t),
        )  # fmt: skip


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    k = 4 if stride == 2 else 3
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=1),
        nn.GroupNorm(8 if cout % 8 == 0 else 1, cout),
        nn.SiLU(),
    )


class _ResBlock(nn.Module):
    def __init__(self, width: int, cond: int) -> None:
        super().__init__()
        self.c1, self.c2 = nn.Conv2d(width, width, 3, padding=1), nn.Conv2d(width, width, 3, padding=1)
        self.n1, self.n2 = nn.GroupNorm(8, width), nn.GroupNorm(8, width)
        self.film = nn.Linear(cond, 2 * width)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        gamma, beta = self.film(cond)[:, :, None, None].chunk(2, dim=1)
        h = F.silu(self.n1(self.c1(x)))
        h = self.n2(self.c2(h)) * (1 + gamma) + beta
        return x + F.silu(h)


class AppearanceEncoder(nn.Module):
    """``E_app``: x_C (B, 3, H, W) → h_C (B, code_channels, code_size, code_size)."""

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__()
        n_down = (cfg.image_size // cfg.code_size).bit_length() - 1
        layers: list[nn.Module] = [_conv(3, 32)]
        for i in range(n_down):
            layers.append(_conv(32 if i == 0 else 64, 64, stride=2))
        layers.append(nn.Conv2d(64, cfg.code_channels, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class _PriorNet(nn.Module):
    """The residual network both priors are: the code and the pooled renders at the code
    resolution, FiLM-conditioned on the step ``t − C`` (and the DiffPrior's flow time τ). Its
    parameter names are the DensePrior's since the first checkpoint."""

    def __init__(self, cfg: DecoderConfig, *, flow_time: bool) -> None:
        super().__init__()
        w = cfg.prior_width
        self.step_embed = nn.Embedding(cfg.future + 1, 32)
        self.time_embed = nn.Sequential(nn.Linear(1, 32), nn.SiLU(), nn.Linear(32, 32)) if flow_time else None
        self.inp = nn.Conv2d(cfg.code_channels + 8, w, 3, padding=1)
        self.blocks = nn.ModuleList(_ResBlock(w, 32) for _ in range(cfg.prior_blocks))
        self.out = nn.Conv2d(w, cfg.code_channels, 3, padding=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)  # type: ignore[arg-type]

    def net(self, h: Tensor, ctx: Tensor, step: Tensor, tau: Tensor | None = None) -> Tensor:
        """h (B, 4, 32, 32); ctx (B, 8, 32, 32) pooled renders; step (B,); τ (B,) in [0, 1]."""
        x = self.inp(torch.cat([h, ctx], 1))
        cond = self.step_embed(step)
        if self.time_embed is not None and tau is not None:
            cond = cond + self.time_embed(tau[:, None].to(cond.dtype))
        for blk in self.blocks:
            x = blk(x, cond)
        return self.out(x)


def _pooled(h_c: Tensor, r_c: Tensor, a_c: Tensor, r_t: Tensor, a_t: Tensor) -> Tensor:
    size = h_c.shape[-2:]
    return F.adaptive_avg_pool2d(torch.cat([r_c, a_c, r_t, a_t], 1), (size[0], size[1]))


class DensePrior(_PriorNet):
    """``P_ψ``, deterministic: ``ĥ_t = h_C + net(h_C, renders, t − C)``, regressed on ``E_app(x_t)``."""

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__(cfg, flow_time=False)

    def forward(
        self, h_c: Tensor, r_c: Tensor, a_c: Tensor, r_t: Tensor, a_t: Tensor, step: Tensor
    ) -> Tensor:
        """h_c (B, 4, 32, 32); r (B, 3, H, W); α (B, 1, H, W); step (B,) in 1..future → ĥ_t (B, 4, 32, 32)."""
        return h_c + self.net(h_c, _pooled(h_c, r_c, a_c, r_t, a_t), step)

    def fit(self, h_c: Tensor, r_c: Tensor, a_c: Tensor, r_t: Tensor, a_t: Tensor, step: Tensor,
            target: Tensor) -> tuple[Tensor, Tensor]:  # fmt: skip
        """Training: (ĥ_t, its L1 error against the true frame's code ``target``)."""
        h_t = self(h_c, r_c, a_c, r_t, a_t, step)
        return h_t, (h_t - target).abs().mean()


class FlowPrior(_PriorNet):
    """``P_ψ`` as the DiffPrior: a velocity field ``v(h_τ, τ | h_C, renders, t − C)`` trained by flow
    matching on the straight path from ``h_0 = h_C + σ·ε`` to ``h_1 = E_app(x_t)`` (one noise level τ
    per example per step, so a training step costs what the DensePrior's does, plus the sample the
    refiner reads). Inference integrates from ``h_C`` itself (ε = 0: deterministic, so a panel edit
    or a rerun decodes the same frame) in ``prior_steps`` Euler steps."""

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__(cfg, flow_time=True)
        self.steps, self.noise = cfg.prior_steps, cfg.flow_noise

    def forward(
        self, h_c: Tensor, r_c: Tensor, a_c: Tensor, r_t: Tensor, a_t: Tensor, step: Tensor
    ) -> Tensor:
        """The same inputs and output as :class:`DensePrior`: ``prior_steps`` Euler steps from h_C."""
        return self._integrate(h_c, _pooled(h_c, r_c, a_c, r_t, a_t), step)

    def _integrate(self, h_c: Tensor, ctx: Tensor, step: Tensor) -> Tensor:
        h = h_c
        for k in range(self.steps):
            tau = torch.full((h.shape[0],), k / self.steps, device=h.device)
            h = h + self.net(h, ctx, step, tau) / self.steps
        return h

    def fit(self, h_c: Tensor, r_c: Tensor, a_c: Tensor, r_t: Tensor, a_t: Tensor, step: Tensor,
            target: Tensor) -> tuple[Tensor, Tensor]:  # fmt: skip
        """Training: (the inference sample ĥ_t, the flow-matching loss ‖v(h_τ, τ) − (h_1 − h_0)‖²)."""
        ctx = _pooled(h_c, r_c, a_c, r_t, a_t)
        h0 = h_c + self.noise * torch.randn_like(h_c)
        tau = torch.rand(h_c.shape[0], device=h_c.device)
        t4 = tau[:, None, None, None].to(h_c.dtype)
        v = self.net((1 - t4) * h0 + t4 * target, ctx, step, tau)
        loss = (v.float() - (target - h0).float()).pow(2).mean()
        return self._integrate(h_c, ctx, step), loss


class Refiner(nn.Module):
    """``R_φ``: a three-level U-Net → g_t (B, 3, H, W) = clip(base + residual), the base x_C, or with
    ``warp_base`` the particle warp w_t (then also an input)."""

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__()
        a, b, c = cfg.refiner_widths
        self.warp_base = cfg.warp_base
        self.e1 = nn.Sequential(_conv(3 + 1 + 3 + 3 * cfg.warp_base + cfg.code_channels, a), _conv(a, a))
        self.e2 = nn.Sequential(_conv(a, b, stride=2), _conv(b, b))
        self.e3 = nn.Sequential(_conv(b + cfg.code_channels, c, stride=2), _conv(c, c))
        self.d2 = nn.Sequential(_conv(c + b, b), _conv(b, b))
        self.d1 = nn.Sequential(_conv(b + a, a), _conv(a, a))
        self.out = nn.Conv2d(a, 3, 3, padding=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)  # type: ignore[arg-type]
        self.code_size = cfg.code_size

    def forward(
        self, r_t: Tensor, a_t: Tensor, h_t: Tensor, x_c: Tensor, w_t: Tensor | None = None
    ) -> Tensor:
        size = x_c.shape[-2:]
        h_full = F.interpolate(h_t, size=size, mode="bilinear", align_corners=False)
        if self.warp_base and w_t is None:
            raise ValueError("this decoder refines the particle warp: DecoderInputs.w_t is required")
        base = w_t if self.warp_base and w_t is not None else x_c
        e1 = self.e1(torch.cat([r_t, a_t, x_c, *([base] if self.warp_base else []), h_full], 1))
        e2 = self.e2(e1)
        h_half = F.interpolate(h_t, size=e2.shape[-2:], mode="bilinear", align_corners=False)
        e3 = self.e3(torch.cat([e2, h_half], 1))
        d2 = self.d2(torch.cat([F.interpolate(e3, size=e2.shape[-2:], mode="nearest"), e2], 1))
        d1 = self.d1(torch.cat([F.interpolate(d2, size=size, mode="nearest"), e1], 1))
        return (base + self.out(d1)).clamp(0, 1)


class MotionAppearanceDecoder(nn.Module):
    """``E_app``, ``P_ψ`` and ``R_φ`` together: one future frame's raw generation ``g_t``."""

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.app_encoder = AppearanceEncoder(cfg)
        self.prior: DensePrior | FlowPrior = DensePrior(cfg) if cfg.prior == "dense" else FlowPrior(cfg)
        self.refiner = Refiner(cfg)

    def forward(self, inputs: DecoderInputs) -> tuple[Tensor, Tensor]:
        """One batch of inputs → (g_t (B, 3, H, W) in [0, 1], ĥ_t (B, 4, 32, 32)): the one decode
        entry point, for training and inference alike."""
        x = inputs
        h_c = self.app_encoder(x.x_c) if x.h_c is None else x.h_c
        h_t = self.prior(h_c, x.r_c, x.a_c, x.r_t, x.a_t, x.step)
        return self.refiner(x.r_t, x.a_t, h_t, x.x_c, x.w_t), h_t

    def fit(self, inputs: DecoderInputs, x_t: Tensor) -> tuple[Tensor, Tensor]:
        """Training: (g_t, the prior's loss against ``E_app(x_t)``, the true frame's residual code — a
        target only, without gradient, so the encoder is shaped by the frames it must reconstruct)."""
        x = inputs
        h_c = self.app_encoder(x.x_c) if x.h_c is None else x.h_c
        with torch.no_grad():
            target = self.app_encoder(x_t)
        h_t, code_loss = self.prior.fit(h_c, x.r_c, x.a_c, x.r_t, x.a_t, x.step, target)
        return self.refiner(x.r_t, x.a_t, h_t, x.x_c, x.w_t), code_loss
