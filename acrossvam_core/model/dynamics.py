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

With ``object_slots > 0`` the scene's objects (:mod:`acrossvam_core.model.objects`) join the K robot
slots: every object slot shares one learned embedding plus a projection of its appearance descriptor
(so the model is permutation-equivariant over objects), padding slots are masked out of the slot
attention, and objects are predicted like parts (a pushed object moves). A *referring score* per
object, ``⟨P e_c, Q a_n⟩ / √R`` of the text and the object's appearance ``a_n``, and a fixed score 0
for "no object" give a softmax over the valid objects and nothing; each object's probability scales
one learned vector added to its token: which object the instruction names is one number per slot the
attention can use (FiLM alone modulates every slot alike). Where the data says which object a
training instruction names, a cross-entropy on those probabilities (``lambda_ref``) supervises the
score (an instruction that names none, or the empty one, has "no object" as its target). Every
slot's token also gets the probability-weighted offset to the objects, ``Σ_n p_n (x_n − x_slot)``:
where the named object is from that part, so "reach the red cube" is a direction the network reads
rather than a pairing of two tokens it must learn in attention. Objects get no velocity prior: they
stand still unless pushed, so the context's jitter of a mask's centre is not extrapolated. Without
objects — or with every slot padding — the robot slots see exactly the parts-only computation.
"""

from __future__ import annotations

import contextlib
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from acrossvam_core.model.config import DynamicsConfig
from acrossvam_core.model.objects import APPEARANCE_DIM, ObjectInputs
from acrossvam_core.model.particles import DEPTH, GEOM_DIM, PRESENCE

IN_DIM = GEOM_DIM + 4  # geometry + (Δp, Δs)
REF_DIM = 8  # the text–appearance space of the objects' referring score
OFFSET_DIM = 2  # object models: where the named object is from each slot (x, y)
OFFSET_SCALE = 4.0  # image-plane offsets are ~0.1–0.5: enter at about unit scale
FILM_WEIGHTS = "film.weight"  # name suffix of every block's FiLM map weight (text -> γ, β)

FiLM = tuple[torch.Tensor, torch.Tensor]  # (1 + γ, β), each (B, 1, 1, W)


class _KV:
    """Keys and values ``(N, H, L, D)`` of the steps a causal attention has seen: a rollout extends it
    by one step at a time instead of recomputing the window (exact: earlier steps never change)."""

    def __init__(self) -> None:
        self.k: torch.Tensor | None = None
        self.v: torch.Tensor | None = None


class _Attention(nn.Module):
    """Multi-head self-attention over ``(N, L, W)`` sequences via ``scaled_dot_product_attention``."""

    def __init__(self, *, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(
        self,
        x: torch.Tensor,
        *,
        causal: bool,
        keys: torch.Tensor | None = None,
        cache: _KV | None = None,
    ) -> torch.Tensor:
        """``keys``: ``(N, L)`` bool, which positions may be attended to (None: all). With a causal
        ``cache``, ``x`` holds the steps after those cached (all of them, or exactly one)."""
        n, length, width = x.shape
        qkv = self.qkv(x).view(n, length, 3, self.heads, width // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        past = 0
        if cache is not None:
            if cache.k is not None and cache.v is not None:
                past = cache.k.shape[2]
                if length != 1:
                    raise ValueError(f"a cached attention extends by one step, got {length}")
                k, v = torch.cat([cache.k, k], dim=2), torch.cat([cache.v, v], dim=2)
            cache.k, cache.v = k, v
        p = self.dropout if self.training else 0.0
        mask = None if keys is None else keys[:, None, None, :]
        o = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, is_causal=causal and length > 1 and not past, dropout_p=p
        )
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

    def forward(
        self, h: torch.Tensor, film: FiLM, slots: torch.Tensor | None = None, cache: _KV | None = None
    ) -> torch.Tensor:
        """``slots``: ``(B, K)`` bool, the slots others may attend to (None: all); ``cache``: the
        temporal attention's keys and values of the steps before ``h``'s (extended here)."""
        b, k, t, w = h.shape
        scale, shift = film
        x = torch.addcmul(shift, self.norm_t(h), scale)
        h = h + self.attn_t(x.reshape(b * k, t, w), causal=True, cache=cache).view(b, k, t, w)
        x = torch.addcmul(shift, self.norm_s(h), scale).transpose(1, 2).reshape(b * t, k, w)
        keys = None if slots is None else slots[:, None, :].expand(b, t, k).reshape(b * t, k)
        h = h + self.attn_s(x, causal=False, keys=keys).view(b, t, k, w).transpose(1, 2)
        return h + self.mlp(torch.addcmul(shift, self.norm_m(h), scale))


class _Slots:
    """The slot layout of one batch: the robot parts alone, or parts then objects.

    ``embed``: ``(B or 1, S, W)`` slot embeddings; ``keys``: ``(B, S)`` bool attendable slots (None:
    all); ``parts``: the number K of robot slots, which come first; ``named``: ``(B, N)`` the
    referring probabilities of the objects (None: parts only).
    """

    def __init__(
        self, embed: torch.Tensor, keys: torch.Tensor | None, parts: int, named: torch.Tensor | None = None
    ) -> None:
        self.embed, self.keys, self.parts, self.named = embed, keys, parts, named


class ParticleDynamics(nn.Module):
    """``f_θ``: particle geometry ``(B, T, K, 6)`` (+ objects) and text ``(B, E)`` -> residual updates."""

    _vel_scale: torch.Tensor

    def __init__(self, config: DynamicsConfig) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.inp = nn.Linear(IN_DIM + (OFFSET_DIM if config.object_slots else 0), w)
        self.slot_emb = nn.Parameter(torch.randn(config.slots, w) * 0.02)
        if config.object_slots:
            self.obj_emb = nn.Parameter(torch.randn(w) * 0.02)
            self.obj_app = nn.Linear(APPEARANCE_DIM, w)
            self.ref_text = nn.Linear(config.text_dim, REF_DIM, bias=False)
            self.ref_app = nn.Linear(APPEARANCE_DIM, REF_DIM, bias=False)
            self.ref_vec = nn.Parameter(torch.zeros(w))  # zero: an untrained model ignores the score
        self.time_emb = nn.Parameter(torch.randn(config.steps, w) * 0.02)
        self.blocks = nn.ModuleList(_Block(config) for _ in range(config.layers))
        self.norm_out = nn.LayerNorm(w)
        self.head = nn.Linear(w, GEOM_DIM)
        # With the velocity prior the head starts at zero: the untrained model is exactly constant
        # velocity, and training learns the corrections.
        nn.init.normal_(self.head.weight, std=0.0 if config.velocity_prior else config.head_init_std)
        nn.init.zeros_(self.head.bias)
        self.register_buffer("_vel_scale", torch.full((4,), float(config.velocity_scale)), persistent=False)
        if config.text_origin:  # the empty instruction's embedding (E,), set by set_text_origin
            self.register_buffer("text_origin", torch.zeros(config.text_dim))

    def set_text_origin(self, empty: torch.Tensor) -> None:
        """With ``config.text_origin``: measure text from ``empty`` (E,), the tower's embedding of the
        empty instruction; a no-op otherwise."""
        if self.config.text_origin:
            origin = cast(torch.Tensor, self.text_origin)
            origin.copy_(empty.to(origin))

    def _text(self, e: torch.Tensor) -> torch.Tensor:
        """What the FiLM and referring maps see of ``e: (B, E)``."""
        return e - cast(torch.Tensor, self.text_origin) if self.config.text_origin else e

    # -- pieces -------------------------------------------------------------------------------
    def film_params(self, e: torch.Tensor) -> list[FiLM]:
        """Per-block ``(1 + γ_ℓ, β_ℓ)`` from ``e: (B, E)``; compute once per rollout."""
        if e.ndim != 2 or e.shape[-1] != self.config.text_dim:
            raise ValueError(f"text embedding must be (B, {self.config.text_dim}), got {tuple(e.shape)}")
        e = self._text(e)
        return [cast(_Block, blk).film_params(e) for blk in self.blocks]

    def referring_scores(self, e: torch.Tensor, objects: ObjectInputs) -> torch.Tensor:
        """``(B, N)``: how strongly the text ``e: (B, E)`` names each object (its appearance)."""
        t = self.ref_text(self._text(e))[:, None]  # (B, 1, R)
        return (t * self.ref_app(objects.appearance)).sum(-1) / REF_DIM**0.5

    def referring_logits(self, e: torch.Tensor, objects: ObjectInputs) -> torch.Tensor:
        """``(B, N + 1)``: the scores of the valid objects (padding ``-inf``) and 0 for "no object"
        last — the logits of which object, if any, the text ``e: (B, E)`` names."""
        scores = self.referring_scores(e, objects).masked_fill(~objects.valid, float("-inf"))
        return torch.cat([scores, scores.new_zeros(scores.shape[0], 1)], dim=1)

    def referring_probs(self, e: torch.Tensor, objects: ObjectInputs) -> torch.Tensor:
        """``(B, N)``: the probability that the text names each object (padding 0)."""
        return self.referring_logits(e, objects).softmax(dim=1)[:, :-1]

    def _slots(self, objects: ObjectInputs | None, e: torch.Tensor) -> _Slots:
        """Slot embeddings and attention keys: parts only, or parts then ``objects``' slots."""
        parts = self.config.slots
        if objects is None:
            return _Slots(self.slot_emb[None], None, parts)
        b = objects.appearance.shape[0]
        named = self.referring_probs(e, objects)[..., None]  # (B, N, 1)
        obj = self.obj_emb + self.obj_app(objects.appearance) + named * self.ref_vec  # (B, N, W)
        embed = torch.cat([self.slot_emb[None].expand(b, -1, -1), obj], dim=1)
        keys = torch.cat([torch.ones(b, parts, dtype=torch.bool, device=obj.device), objects.valid], dim=1)
        return _Slots(embed, keys, parts, named[..., 0])

    def _with_objects(
        self, y: torch.Tensor, objects: ObjectInputs | None, e: torch.Tensor
    ) -> tuple[torch.Tensor, _Slots]:
        """``y: (B, L, K, 6)`` -> ``(B, L, K+N, 6)`` with the objects' first L steps (if any), and
        the slots (their embeddings depend on the text ``e: (B, E)`` through the referring score)."""
        if objects is not None and not self.config.object_slots:
            objects = None  # a parts-only model ignores objects
        if objects is not None:
            if objects.geometry.shape[1] < y.shape[1]:
                raise ValueError(
                    f"objects have {objects.geometry.shape[1]} steps, need at least {y.shape[1]}"
                )
            y = torch.cat([y, objects.geometry[:, : y.shape[1]].to(y.dtype)], dim=2)
        return y, self._slots(objects, e)

    def _features(self, y: torch.Tensor, slots: _Slots, prev: torch.Tensor | None = None) -> torch.Tensor:
        """``y: (B, L, S, 6)`` -> ``(B, L, S, 10)`` (+2 in an object model); ``prev: (B, S, 6)`` is the
        step before ``y[:, 0]``."""
        ps = y[..., :4]
        first = torch.zeros_like(ps[:, :1]) if prev is None else ps[:, :1] - prev[:, None, :, :4]
        vel = torch.cat([first, ps[:, 1:] - ps[:, :-1]], dim=1) * self._vel_scale
        if not self.config.object_slots:
            return torch.cat([y, vel], dim=-1)
        return torch.cat([y, vel, self._named_offset(y, slots)], dim=-1)

    def _named_offset(self, y: torch.Tensor, slots: _Slots) -> torch.Tensor:
        """``(B, L, S, 2)``: for every slot, the referring-probability-weighted offset
        ``Σ_n p_n (x_n − x_slot)`` to the objects' positions at the same step — where the object the
        text names is, from that part (zero without objects, or when the text names none)."""
        if slots.named is None or y.shape[2] == slots.parts:
            return y.new_zeros(*y.shape[:3], OFFSET_DIM)
        p = slots.named.to(y.dtype)[:, None, :, None]  # (B, 1, N, 1)
        target = (p * y[:, :, slots.parts :, :2]).sum(2, keepdim=True)  # (B, L, 1, 2)
        weight = p.sum(2, keepdim=True)  # (B, 1, 1, 1): ~0 when no object is named
        return (target - weight * y[..., :2]) * OFFSET_SCALE

    def _trunk(
        self,
        feats: torch.Tensor,
        film: list[FiLM],
        slots: _Slots,
        start: int = 0,
        caches: list[_KV] | None = None,
    ) -> torch.Tensor:
        """``feats: (B, L, S, 10)`` of steps ``start … start+L−1`` -> hidden ``(B, S, L, W)``; with
        ``caches`` (one per block) the steps before ``start`` come from them."""
        length = feats.shape[1]
        if start + length > self.config.steps:
            raise ValueError(
                f"sequence length {start + length} exceeds the {self.config.steps} time embeddings"
            )
        time = self.time_emb[None, None, start : start + length]
        h = self.inp(feats.transpose(1, 2)) + slots.embed[:, :, None, :] + time
        for i, (blk, f) in enumerate(zip(self.blocks, film, strict=True)):
            h = blk(h, f, slots.keys, None if caches is None else caches[i])
        return h

    def _head(self, h: torch.Tensor) -> torch.Tensor:
        return self.head(self.norm_out(h)) * self.config.delta_scale

    def _constrain(self, y: torch.Tensor) -> torch.Tensor:
        """Clamp presence to ``[0, 1]`` and scale to ``>= min_scale`` (last dim = 6)."""
        scale = y[..., 2:4].clamp_min(self.config.min_scale)
        q = y[..., PRESENCE : PRESENCE + 1].clamp(0.0, 1.0)
        return torch.cat([y[..., :2], scale, y[..., DEPTH : DEPTH + 1], q], dim=-1)

    def _prior(self, y: torch.Tensor) -> torch.Tensor:
        """The constant-velocity part of the update from each step of ``y: (B, L, S, 6)`` ->
        ``(B, L, S, 6)``: the change of position and scale over the last observed step, i.e.
        ``y_t − y_{t−1}`` while ``t`` is a context step and the last context step's change after it
        (so a correction the network makes is never extrapolated again); zero at the first step and
        everywhere without ``velocity_prior``, and for the object slots (after the K parts)."""
        out = torch.zeros_like(y)
        if not self.config.velocity_prior or y.shape[1] < 2:
            return out
        c, k = min(self.config.context, y.shape[1]), self.config.slots
        out[:, 1:c, :k, :4] = y[:, 1:c, :k, :4] - y[:, : c - 1, :k, :4]
        out[:, c:, :k, :4] = out[:, c - 1 : c, :k, :4]
        return out

    def _check_y(self, y: torch.Tensor, name: str) -> None:
        c = self.config
        if y.ndim != 4 or y.shape[2] != c.slots or y.shape[3] != GEOM_DIM:
            raise ValueError(f"{name} must be (B, T, {c.slots}, {GEOM_DIM}), got {tuple(y.shape)}")

    # -- public -------------------------------------------------------------------------------
    def forward(self, y: torch.Tensor, e: torch.Tensor, objects: ObjectInputs | None = None) -> torch.Tensor:
        """Residual updates ``Δy: (B, L, S, 6)`` for every step of ``y: (B, L, K, 6)`` (causal);
        ``S = K`` without objects, ``K + N`` with them (parts first)."""
        self._check_y(y, "y")
        full, slots = self._with_objects(y, objects, e)
        h = self._trunk(self._features(full, slots), self.film_params(e), slots)
        return self._head(h).transpose(1, 2)

    def forward_teacher(
        self, y: torch.Tensor, e: torch.Tensor, objects: ObjectInputs | None = None
    ) -> torch.Tensor:
        """One-step predictions of ``y_{t+1}`` from the true ``y_{1:t}``.

        ``y: (B, T, K, 6)``, ``e: (B, E)`` -> ``(B, T-1, S, 6)`` where ``out[:, j]`` predicts step
        ``j+1`` (of the parts, then of the objects when given).
        """
        self._check_y(y, "y")
        full, _ = self._with_objects(y, objects, e)
        prefix = full[:, :-1]
        return self._constrain(prefix + self._prior(prefix) + self.forward(y[:, :-1], e, objects))

    def rollout(
        self,
        y_ctx: torch.Tensor,
        e: torch.Tensor,
        steps: int = 5,
        *,
        differentiable: bool = False,
        objects: ObjectInputs | None = None,
        return_objects: bool = False,
        cached: bool = True,
    ) -> torch.Tensor:
        """Autoregressive rollout: ``y_ctx: (B, C, K, 6)``, ``e: (B, E)`` -> ``(B, C+steps, K, 6)``,
        or ``(B, C+steps, K+N, 6)`` with ``return_objects`` (the objects' rows after the parts').

        ``objects`` (their context steps are used) join the parts when the model has object slots.
        The context is returned unchanged; each future step is ``ŷ_t + f_θ(ŷ_{1:t}, e)`` evaluated on
        the last ``config.steps`` steps. Runs under ``torch.inference_mode`` unless ``differentiable``.
        While the rollout fits the window, each step runs the network on the new step only, with the
        earlier steps' temporal keys and values cached (``cached=False``: recompute the window every
        step, the reference the cache is tested against).
        """
        self._check_y(y_ctx, "y_ctx")
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        if e.shape[0] != y_ctx.shape[0]:
            raise ValueError(f"batch mismatch: y_ctx has {y_ctx.shape[0]}, e has {e.shape[0]}")
        ctx = contextlib.nullcontext() if differentiable else torch.inference_mode()
        with ctx:
            full, slots = self._with_objects(y_ctx, objects, e)
            film = self.film_params(e)
            window = self.config.steps
            feats = self._features(full, slots)
            prior = self._prior(full)[:, -1]  # the last observed change, held over the rollout
            seq = [full[:, i] for i in range(full.shape[1])]
            caches = [_KV() for _ in self.blocks] if cached and len(seq) + steps <= window + 1 else None
            h = self._trunk(feats[:, -window:], film, slots, caches=caches)
            out = self._continue(seq, feats, prior, h, film, slots, caches, steps)
            return out if return_objects else out[:, :, : slots.parts]

    def _continue(
        self,
        seq: list[torch.Tensor],
        feats: torch.Tensor,
        prior: torch.Tensor,
        h: torch.Tensor,
        film: list[FiLM],
        slots: _Slots,
        caches: list[_KV] | None,
        steps: int,
    ) -> torch.Tensor:
        """The rollout loop: from the steps ``seq`` (each (B, S, 6)), their features ``feats`` and the
        hidden state ``h`` of the last of them, ``steps`` more steps -> (B, len(seq)+steps, S, 6)."""
        window = self.config.steps
        for i in range(steps):
            last = seq[-1]
            nxt = self._constrain(last + prior + self._head(h[:, :, -1]))
            seq.append(nxt)
            if i == steps - 1:
                break
            new = self._features(nxt[:, None], slots, prev=last)
            if caches is not None:
                h = self._trunk(new, film, slots, start=len(seq) - 1, caches=caches)
            else:
                feats = torch.cat([feats, new], dim=1)
                h = self._trunk(feats[:, -window:], film, slots)
        return torch.stack(seq, dim=1)

    def teacher_and_rollout(
        self, y: torch.Tensor, e: torch.Tensor, objects: ObjectInputs | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward_teacher` and a differentiable :meth:`rollout` from the first C steps, both
        with objects, in one pass: ``y: (B, T, K, 6)`` -> ``(B, T-1, S, 6)``, ``(B, T, S, 6)``. The
        rollout's context is the teacher-forced pass's first C steps — the same computation, as the
        network is causal — so their cached keys and values start the rollout."""
        self._check_y(y, "y")
        c, steps = self.config.context, y.shape[1] - self.config.context
        if y.shape[1] - 1 > self.config.steps:
            tf = self.forward_teacher(y, e, objects)
            return tf, self.rollout(
                y[:, :c], e, steps, differentiable=True, objects=objects, return_objects=True
            )
        full, slots = self._with_objects(y, objects, e)
        film = self.film_params(e)
        prefix = full[:, :-1]
        caches = [_KV() for _ in self.blocks]
        feats = self._features(prefix, slots)
        h = self._trunk(feats, film, slots, caches=caches)
        tf = self._constrain(prefix + self._prior(prefix) + self._head(h).transpose(1, 2))
        for kv in caches:
            assert kv.k is not None and kv.v is not None
            kv.k, kv.v = kv.k[:, :, :c], kv.v[:, :, :c]
        prior = self._prior(full[:, :c])[:, -1]
        seq = [full[:, i] for i in range(c)]
        return tf, self._continue(seq, feats[:, :c], prior, h[:, :, :c], film, slots, caches, steps)


def dynamics_loss(
    model: ParticleDynamics,
    y: torch.Tensor,
    e: torch.Tensor,
    lambda_tr: float | None = None,
    lambda_ro: float | None = None,
    *,
    objects: ObjectInputs | None = None,
    referent: torch.Tensor | None = None,
    return_parts: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, dict[str, float]]:
    """``L_dyn = λtr·L1(ŷ^TF_{t+1}, y_{t+1}) over t=C..T-1 + λro·L1(ŷ^AR_t, y_t) over t=C+1..T``.

    Paper indices are 1-based: with 0-based ``y: (B, T, K, 6)`` both terms target ``y[:, C:]``. Each
    L1 is a mean absolute error over batch, steps, slots and the 6 geometry dims. ``e: (B, E)``.
    With ``objects`` (all T steps) and an object-slot model, ``λobj`` times the same two terms over
    the valid object slots is added, and with ``referent`` ``(B,)`` long — the slot each example's
    text names, ``N`` for none, ``-1`` where unknown — ``λref`` times :func:`referring_loss`.
    Lambdas default to the model's config. With ``return_parts`` also returns the terms as floats.
    """
    c = model.config
    lam_tr = c.lambda_tr if lambda_tr is None else lambda_tr
    lam_ro = c.lambda_ro if lambda_ro is None else lambda_ro
    ctx = c.context
    if y.shape[1] <= ctx:
        raise ValueError(f"y has {y.shape[1]} steps; need more than the {ctx} context steps")
    if not c.object_slots:
        objects = None
    k = c.slots
    full, _ = model._with_objects(y, objects, e)
    tf, roll = model.teacher_and_rollout(y, e, objects)
    err_tr = (tf[:, ctx - 1 :] - full[:, ctx:]).abs()
    err_ro = (roll[:, ctx:] - full[:, ctx:]).abs()
    l_tr, l_ro = err_tr[:, :, :k].mean(), err_ro[:, :, :k].mean()
    total = lam_tr * l_tr + lam_ro * l_ro
    parts = {"transition": float(l_tr.detach()), "rollout": float(l_ro.detach())}
    if objects is not None:
        w = objects.valid[:, None, :, None].to(err_tr.dtype)  # (B, 1, N, 1)
        denom = (w.sum() * err_tr.shape[1] * GEOM_DIM).clamp_min(1.0)
        o_tr = (err_tr[:, :, k:] * w).sum() / denom
        o_ro = (err_ro[:, :, k:] * w).sum() / denom
        total = total + c.lambda_obj * (lam_tr * o_tr + lam_ro * o_ro)
        parts["objects"] = float((o_tr + o_ro).detach()) / 2
        if referent is not None:
            l_ref = referring_loss(model, e, objects, referent)
            total = total + c.lambda_ref * l_ref
            parts["referring"] = float(l_ref.detach())
    if return_parts:
        return total, parts
    return total


def referring_loss(
    model: ParticleDynamics, e: torch.Tensor, objects: ObjectInputs, referent: torch.Tensor
) -> torch.Tensor:
    """Cross-entropy of :meth:`ParticleDynamics.referring_logits` against ``referent: (B,)`` long
    (the named slot, ``N`` for "no object"; ``-1`` or a padding slot: left out), mean over the rest
    (0 when none is left)."""
    logits = model.referring_logits(e, objects)
    n = objects.valid.shape[1]
    ref = referent.to(logits.device).long()
    named_valid = objects.valid.gather(1, ref.clamp(0, n - 1)[:, None])[:, 0]
    keep = (ref == n) | ((ref >= 0) & (ref < n) & named_valid)
    if not bool(keep.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits[keep], ref[keep])


def count_trainable(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
