"""The inference session: encode a clip's context once, then roll out many instructions fast.

Only context quantities enter: geometry from the context frames' masks, appearance and background
from the context frames. Future frames, masks and particles are never read here (the leakage audit).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES, FUTURE_FRAMES
from acrossvam_core.model.delivery import deliver, fixed_alpha_mask, mask_features
from acrossvam_core.model.geometry import context_geometry
from acrossvam_core.model.particles import Particles
from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
from acrossvam_core.model.world_model import AcrossVAM
from acrossvam_core.train.cache import frames_tensor


@dataclass(frozen=True)
class EncodedContext:
    """A clip's context, computed once: particles (1, C, K, ·), background latents (1, C, C_b, g, g),
    the last context frame ``x_C`` (H, W, 3) and (1, 3, H, W), its residual code ``h_C``, the
    render ``r_C, α_C`` of the context particles and the decoded background (1, 3, H, W)."""

    clip_id: str
    particles: Particles
    background: torch.Tensor
    last_frame: np.ndarray
    x_c: torch.Tensor
    h_c: torch.Tensor
    r_c: torch.Tensor
    a_c: torch.Tensor
    background_rgb: torch.Tensor


@dataclass(frozen=True)
class Prediction:
    """One instruction's rollout: geometry (T, K, 6) with the context rows; per future step (F = 5):
    ``delivered``, ``raw`` (g_t), ``fixed_alpha`` and ``proposal`` (r_t) uint8 (F, H, W, 3); ``mask``
    (m_t) and ``alpha`` (α_t) float32 (F, H, W); ``persistence`` uint8 (H, W, 3)."""

    instruction: str
    geometry: np.ndarray
    delivered: np.ndarray
    raw: np.ndarray
    fixed_alpha: np.ndarray
    proposal: np.ndarray
    mask: np.ndarray
    alpha: np.ndarray
    persistence: np.ndarray


def _u8(x: torch.Tensor) -> np.ndarray:
    """(N, 3, H, W) in [0, 1] → (N, H, W, 3) uint8."""
    return (x.float().clamp(0, 1).movedim(1, -1).numpy() * 255 + 0.5).astype(np.uint8)


class InferenceSession:
    """Holds the model, a text-embedding cache and the current clip's encoded context."""

    def __init__(self, model: AcrossVAM, text: TextEmbeddingCache | None = None) -> None:
        self.model = model.eval()
        self.text = text or TextEmbeddingCache(build_text_tower(model.config.text_tower))
        self.context: EncodedContext | None = None
        self._contexts: dict[str, EncodedContext] = {}

    @torch.inference_mode()
    def encode(self, clip: Clip) -> EncodedContext:
        """Encode (and remember) the context frames of a clip with masks."""
        if clip.clip_id in self._contexts:
            self.context = self._contexts[clip.clip_id]
            return self.context
        if clip.masks is None:
            raise ValueError(f"clip {clip.clip_id} has no masks: mask-based particles do not exist for it")
        c = CONTEXT_FRAMES
        geom = torch.from_numpy(context_geometry(clip.masks, clip.depth, c))[None]
        frames = frames_tensor(clip.frames[:c])[None]
        masks = torch.from_numpy(np.ascontiguousarray(clip.masks[:c]))[None]
        particles, background = self.model.codec.particles(frames, masks, geom)
        self.context = encode_context(
            self.model,
            clip_id=clip.clip_id,
            frames=clip.frames[:c],
            geometry=geom,
            appearance=particles.appearance,
            background=background,
        )  # type: ignore[arg-type]
        self._contexts[clip.clip_id] = self.context
        return self.context

    def embed(self, instructions: Sequence[str]) -> torch.Tensor:
        """(N, E) embeddings, cached by (tower id, text)."""
        return torch.from_numpy(self.text.encode(list(instructions)))

    @torch.inference_mode()
    def rollout(self, instructions: str | Sequence[str], steps: int = FUTURE_FRAMES) -> torch.Tensor:
        """Future geometry for each instruction: (N, C + steps, K, 6), context rows included."""
        if self.context is None:
            raise RuntimeError("encode a clip before rolling out")
        texts = [instructions] if isinstance(instructions, str) else list(instructions)
        e = self.embed(texts)
        y = self.context.particles.geometry.expand(len(texts), -1, -1, -1)
        return self.model.dynamics.rollout(y, e, steps=steps)

    @torch.inference_mode()
    def predict(self, instructions: str | Sequence[str], *, mask_seed: str = "seed0") -> list[Prediction]:
        """Roll out each instruction and decode its 5 future frames (one batch for all of them)."""
        texts = [instructions] if isinstance(instructions, str) else list(instructions)
        ctx = self.context
        if ctx is None:
            raise RuntimeError("encode a clip before predicting")
        geom = self.rollout(texts)  # (N, T, K, 6)
        c = CONTEXT_FRAMES
        f = geom.shape[1] - c
        out = decode_future(self.model, ctx, geom[:, c:], mask_seeds=(mask_seed,))
        preds = []
        for i, text in enumerate(texts):
            sl = slice(i * f, (i + 1) * f)
            preds.append(
                Prediction(
                    instruction=text,
                    geometry=geom[i].numpy(),
                    delivered=_u8(out["delivered"][sl]),
                    raw=_u8(out["raw"][sl]),
                    fixed_alpha=_u8(out["fixed_alpha"][sl]),
                    proposal=_u8(out["proposal"][sl]),
                    mask=out["mask"][sl, 0].float().numpy(),
                    alpha=out["alpha"][sl, 0].float().numpy(),
                    persistence=ctx.last_frame,
                )
            )
        return preds


@torch.inference_mode()
def encode_context(
    model: AcrossVAM,
    *,
    clip_id: str,
    frames: np.ndarray,
    geometry: torch.Tensor,
    appearance: torch.Tensor,
    background: torch.Tensor,
) -> EncodedContext:
    """Context tensors from the context frames (C, H, W, 3), geometry (1, C, K, 6), appearance
    (1, C, K, A) and background latents (1, C, C_b, g, g) — shared by the session and the evaluation."""
    c = CONTEXT_FRAMES
    codec = model.codec
    bg_rgb = codec.decode_background(background[:, c - 1])
    r_c, a_c, _ = codec.render(
        geometry[:, c - 1], appearance[:, c - 1], background[:, c - 1], background_rgb=bg_rgb
    )
    x_c = frames_tensor(frames[c - 1])[None]
    return EncodedContext(
        clip_id,
        Particles(geometry=geometry, appearance=appearance),
        background,
        frames[c - 1],
        x_c,
        model.decoder.app_encoder(x_c),
        r_c,
        a_c,
        bg_rgb,
    )


@torch.inference_mode()
def decode_future(
    model: AcrossVAM, ctx: EncodedContext, future: torch.Tensor, *, mask_seeds: Sequence[str] = ("seed0",)
) -> dict[str, Any]:
    """Decode future geometry (N, F, K, 6) of one context into (N·F, ·, H, W) images and masks;
    ``masks`` holds one blend mask per seed, and ``mask``/``delivered`` use the first.

    The renderer runs in fp32; the prior, refiner and mask run under bf16 autocast with channels_last
    (5 frames: 224 → 78 ms here, with the background decoded once), in the evaluation exactly as in
    the panel.
    """
    n, f = future.shape[:2]
    c = CONTEXT_FRAMES
    codec = model.codec
    rep = (n * f, -1, -1, -1)
    app = ctx.particles.appearance[:, c - 1].expand(n * f, -1, -1)  # type: ignore[index]
    bg = ctx.background[:, c - 1].expand(*rep)
    r_t, a_t, _ = codec.render(future.flatten(0, 1), app, bg, background_rgb=ctx.background_rgb.expand(*rep))
    x_c, r_c, a_c, h_c = (t.expand(*rep) for t in (ctx.x_c, ctx.r_c, ctx.a_c, ctx.h_c))
    step = torch.arange(1, f + 1).repeat(n)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        g, _ = model.decoder(
            *(t.contiguous(memory_format=torch.channels_last) for t in (x_c, r_c, a_c, r_t, a_t)),
            step,
            h_c=h_c,
        )
        feats = mask_features(g, x_c, r_t, r_c, a_t, a_c)
        masks = {s: model.mask(s)(feats).float() for s in mask_seeds}
    g = g.float()
    mask = masks[mask_seeds[0]]
    fixed = fixed_alpha_mask(a_t, a_c)
    return {
        "raw": g,
        "mask": mask,
        "masks": masks,
        "delivered": deliver(mask, g, x_c),
        "fixed_alpha": deliver(fixed, g, x_c),
        "proposal": r_t,
        "alpha": a_t,
        "x_c": x_c,
    }
