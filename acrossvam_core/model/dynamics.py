"""Text-assisted particle dynamics (paper §3.3, App. A): a FiLM-conditioned causal particle Transformer.

Tokens are one per slot and step: geometry ``y = [p, s, d, q]`` (6) and first-order velocities
``Δp, Δs`` (4, zero at the first step of a sequence) are projected to ``width`` and summed with a
learned slot embedding and a learned time embedding. Each block runs

1. causal temporal attention within a slot (step t sees steps ≤ t),
2. attention across the K slots at the same step,
3. a feed-forward MLP,

each as a pre-norm residual branch whose norm is FiLM-modulated, ``(1 + γ_ℓ(e_c)) ⊙ LN(h) + β_ℓ(e_c)``.
Block ℓ has one FiLM map ``e_c -> (γ_ℓ, β_ℓ)`` shared by its three norms; it is initialised to zero,
so an untrained model is exactly independent of the text. The head predicts ``Δy`` and the update is
residual and autoregressive, ``ŷ_{t+1} = ŷ_t + f_θ(ŷ_{1:t}, e_c)``; with ``velocity_prior`` it is
``ŷ_{t+1} = ŷ_t + v + f_θ(ŷ_{1:t}, e_c)`` where ``v`` is the last observed change of position and
scale (``y_{C−1} − y_{C−2}`` over the future), so ``f_θ`` corrects constant-velocity extrapolation and
a correction is not compounded; the head starts at zero, so the untrained model is exactly constant
velocity. Predicted presence is clamped to ``[0, 1]`` and scale to ``>= min_scale``.
"""

from __future__ import annotations

import contextlib
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from acrossvam_core.model.config import DynamicsConfig
from acrossvam_core.model.particles import DEPTH, GEOM_DIM, PRESENCE

IN_DIM = GEOM_DIM + 4  # geometry + (Δp, Δs)

FiLM = tuple[torch.Tensor, torch.Tensor]  # (1 + γ, β), each (B, 1, 1, W)


class _Attention(nn.Module):
    """Multi-head self-attention over ``(N, L, W)`` sequences via ``scaled_dot_product_attention``."""

    def __init__(self, *, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, *, causal: bool) -> torch.Tensor:
        n, length, width = x.shape
        qkv = self.qkv(x).view(n, length, 3, self.heads, width // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        p = self.dropout if self.training else 0.0
        o = F.scaled_dot_product_attention(q, k, v, is_causal=causal and length > 1, dropout_p=p)
        return self.out(o.transpose(1, 2).reshape(n, length, width))


class _Block(nn.Module):
    """Temporal attention, slot attention and MLP on ``h: (B, K, T, W)`` with one FiLM map."""

    def __init__(self, config: DynamicsConfig) -> None:
        super().__init__()
        w = config.width
        self.norm_t = nn.LayerNorm(w)
        self.attn_t = _Attention(width=w, heads=config.heads, dropout=config.dropout)
        self.norm_s = nn.LayerNorm(w)
        self.attn_s = _Attention(width=w, heads=config.heads, dropout=config.dropout)
        self.norm_m = nn.LayerNorm(w)
        self.mlp = nn.Sequential(
            nn.Linear(w, config.mlp_hidden),
            nn.GELU(),
            nn.Linear(config.mlp_hidden, w),
            nn.Dropout(config.dropout),
        )
        self.film = nn.Linear(config.text_dim, 2 * w)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def film_params(self, e: torch.Tensor) -> FiLM:
        """``e: (B, E)`` -> ``(1 + γ, β)``, each ``(B, 1, 1, W)``."""
        gamma, beta = self.film(e).chunk(2, dim=-1)
        return (1.0 + gamma)[:, None, None, :], beta[:, None, None, :]

    def forward(self, h: torch.Tensor, film: FiLM) -> torch.Tensor:
        b, k, t, w = h.shape
        scale, shift = film
        x = torch.addcmul(shift, self.norm_t(h), scale)
        h = h + self.attn_t(x.reshape(b * k, t, w), causal=True).view(b, k, t, w)
        x = torch.addcmul(shift, self.norm_s(h), scale).transpose(1, 2).reshape(b * t, k, w)
        h = h + self.attn_s(x, causal=False).view(b, t, k, w).transpose(1, 2)
        return h + self.mlp(torch.addcmul(shift, self.norm_m(h), scale))


class ParticleDynamics(nn.Module):
    """``f_θ``: particle geometry ``(B, T, K, 6)`` + text embedding ``(B, E)`` -> residual updates."""

    _vel_scale: torch.Tensor

    def __init__(self, config: DynamicsConfig) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.inp = nn.Linear(IN_DIM, w)
        self.slot_emb = nn.Parameter(torch.randn(config.slots, w) * 0.02)
        self.time_emb = nn.Parameter(torch.randn(config.steps, w) * 0.02)
        self.blocks = nn.ModuleList(_Block(config) for _ in range(config.layers))
        self.norm_out = nn.LayerNorm(w)
        self.head = nn.Linear(w, GEOM_DIM)
        # With the velocity prior the head starts at zero: the untrained model is exactly constant
        # velocity, and training learns the corrections.
        nn.init.normal_(self.head.weight, std=0.0 if config.velocity_prior else config.head_init_std)
        nn.init.zeros_(self.head.bias)
        self.register_buffer("_vel_scale", torch.full((4,), float(config.velocity_scale)), persistent=False)

    # -- pieces -------------------------------------------------------------------------------
    def film_params(self, e: torch.Tensor) -> list[FiLM]:
        """Per-block ``(1 + γ_ℓ, β_ℓ)`` from ``e: (B, E)``; compute once per rollout."""
        if e.ndim != 2 or e.shape[-1] != self.config.text_dim:
            raise ValueError(f"text embedding must be (B, {self.config.text_dim}), got {tuple(e.shape)}")
        return [cast(_Block, blk).film_params(e) for blk in self.blocks]

    def _features(self, y: torch.Tensor, prev: torch.Tensor | None = None) -> torch.Tensor:
        """``y: (B, L, K, 6)`` -> ``(B, L, K, 10)``; ``prev: (B, K, 6)`` is the step before ``y[:, 0]``."""
        ps = y[..., :4]
        first = torch.zeros_like(ps[:, :1]) if prev is None else ps[:, :1] - prev[:, None, :, :4]
        vel = torch.cat([first, ps[:, 1:] - ps[:, :-1]], dim=1) * self._vel_scale
        return torch.cat([y, vel], dim=-1)

    def _trunk(self, feats: torch.Tensor, film: list[FiLM]) -> torch.Tensor:
        """``feats: (B, L, K, 10)`` -> hidden ``(B, K, L, W)``."""
        length = feats.shape[1]
        if length > self.config.steps:
            raise ValueError(f"sequence length {length} exceeds the {self.config.steps} time embeddings")
        h = (
            self.inp(feats.transpose(1, 2))
            + self.slot_emb[None, :, None, :]
            + self.time_emb[None, None, :length]
        )
        for blk, f in zip(self.blocks, film, strict=True):
            h = blk(h, f)
        return h

    def _head(self, h: torch.Tensor) -> torch.Tensor:
        return self.head(self.norm_out(h)) * self.config.delta_scale

    def _constrain(self, y: torch.Tensor) -> torch.Tensor:
        """Clamp presence to ``[0, 1]`` and scale to ``>= min_scale`` (last dim = 6)."""
        scale = y[..., 2:4].clamp_min(self.config.min_scale)
        q = y[..., PRESENCE : PRESENCE + 1].clamp(0.0, 1.0)
        return torch.cat([y[..., :2], scale, y[..., DEPTH : DEPTH + 1], q], dim=-1)

    def _prior(self, y: torch.Tensor) -> torch.Tensor:
        """The constant-velocity part of the update from each step of ``y: (B, L, K, 6)`` ->
        ``(B, L, K, 6)``: the change of position and scale over the last observed step, i.e.
        ``y_t − y_{t−1}`` while ``t`` is a context step and the last context step's change after it
        (so a correction the network makes is never extrapolated again); zero at the first step and
        everywhere without ``velocity_prior``."""
        out = torch.zeros_like(y)
        if not self.config.velocity_prior or y.shape[1] < 2:
            return out
        c = min(self.config.context, y.shape[1])
        out[:, 1:c, :, :4] = y[:, 1:c, :, :4] - y[:, : c - 1, :, :4]
        out[:, c:, :, :4] = out[:, c - 1 : c, :, :4]
        return out

    def _check_y(self, y: torch.Tensor, name: str) -> None:
        c = self.config
        if y.ndim != 4 or y.shape[2] != c.slots or y.shape[3] != GEOM_DIM:
            raise ValueError(f"{name} must be (B, T, {c.slots}, {GEOM_DIM}), got {tuple(y.shape)}")

    # -- public -------------------------------------------------------------------------------
    def forward(self, y: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Residual updates ``Δy: (B, L, K, 6)`` for every step of ``y: (B, L, K, 6)`` (causal)."""
        self._check_y(y, "y")
        h = self._trunk(self._features(y), self.film_params(e))
        return self._head(h).transpose(1, 2)

    def forward_teacher(self, y: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """One-step predictions of ``y_{t+1}`` from the true ``y_{1:t}``.

        ``y: (B, T, K, 6)``, ``e: (B, E)`` -> ``(B, T-1, K, 6)`` where ``out[:, j]`` predicts ``y[:, j+1]``.
        """
        self._check_y(y, "y")
        prefix = y[:, :-1]
        return self._constrain(prefix + self._prior(prefix) + self.forward(prefix, e))

    def rollout(
        self, y_ctx: torch.Tensor, e: torch.Tensor, steps: int = 5, *, differentiable: bool = False
    ) -> torch.Tensor:
        """Autoregressive rollout: ``y_ctx: (B, C, K, 6)``, ``e: (B, E)`` -> ``(B, C+steps, K, 6)``.

        The context is returned unchanged; each future step is ``ŷ_t + f_θ(ŷ_{1:t}, e)`` evaluated on
        the last ``config.steps`` steps. Runs under ``torch.inference_mode`` unless ``differentiable``.
        """
        self._check_y(y_ctx, "y_ctx")
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        if e.shape[0] != y_ctx.shape[0]:
            raise ValueError(f"batch mismatch: y_ctx has {y_ctx.shape[0]}, e has {e.shape[0]}")
        ctx = contextlib.nullcontext() if differentiable else torch.inference_mode()
        with ctx:
            film = self.film_params(e)
            window = self.config.steps
            feats = self._features(y_ctx)
            prior = self._prior(y_ctx)[:, -1]  # the last observed change, held over the rollout
            seq = [y_ctx[:, i] for i in range(y_ctx.shape[1])]
            for _ in range(steps):
                h = self._trunk(feats[:, -window:], film)
                last = seq[-1]
                nxt = self._constrain(last + prior + self._head(h[:, :, -1]))
                seq.append(nxt)
                feats = torch.cat([feats, self._features(nxt[:, None], prev=last)], dim=1)
            return torch.stack(seq, dim=1)


def dynamics_loss(
    model: ParticleDynamics,
    y: torch.Tensor,
    e: torch.Tensor,
    lambda_tr: float | None = None,
    lambda_ro: float | None = None,
    *,
    return_parts: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, dict[str, float]]:
    """``L_dyn = λtr·L1(ŷ^TF_{t+1}, y_{t+1}) over t=C..T-1 + λro·L1(ŷ^AR_t, y_t) over t=C+1..T``.

    Paper indices are 1-based: with 0-based ``y: (B, T, K, 6)`` both terms target ``y[:, C:]``. Each
    L1 is a mean absolute error over batch, steps, slots and the 6 geometry dims. ``e: (B, E)``.
    Lambdas default to the model's config. With ``return_parts`` also returns the two terms as floats.
    """
    c = model.config
    lam_tr = c.lambda_tr if lambda_tr is None else lambda_tr
    lam_ro = c.lambda_ro if lambda_ro is None else lambda_ro
    ctx = c.context
    if y.shape[1] <= ctx:
        raise ValueError(f"y has {y.shape[1]} steps; need more than the {ctx} context steps")
    target = y[:, ctx:]
    l_tr = (model.forward_teacher(y, e)[:, ctx - 1 :] - target).abs().mean()
    roll = model.rollout(y[:, :ctx], e, steps=y.shape[1] - ctx, differentiable=True)
    l_ro = (roll[:, ctx:] - target).abs().mean()
    total = lam_tr * l_tr + lam_ro * l_ro
    if return_parts:
        return total, {"transition": float(l_tr.detach()), "rollout": float(l_ro.detach())}
    return total


def count_trainable(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
