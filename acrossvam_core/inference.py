"""The inference session: encode a clip's context once, then roll out many instructions fast.

Only context quantities enter: geometry from the context frames' masks (or, for clips without masks,
from the mask-free proposals of the context frames; :mod:`acrossvam_core.sources`), appearance and
background from the context frames. Future frames, masks and particles are never read here (the
leakage audit, on both paths).
"""

from __future__ import annotations

import copy
import dataclasses
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from acrossvam_core.common import text_sources
from acrossvam_core.common.frames import frames_tensor, to_uint8
from acrossvam_core.common.windows import constant_velocity
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES, FUTURE_FRAMES
from acrossvam_core.errors import UsageError
from acrossvam_core.model.decoder import DecoderInputs, MotionAppearanceDecoder
from acrossvam_core.model.delivery import BlendMask, deliver, fixed_alpha_mask, mask_features
from acrossvam_core.model.objects import ObjectInputs, clip_objects
from acrossvam_core.model.particles import Particles
from acrossvam_core.model.text import TextEmbeddingCache, build_text_tower
from acrossvam_core.model.warp import particle_warp
from acrossvam_core.model.world_model import AcrossVAM
from acrossvam_core.runtime import DECODE_PRECISIONS, native_bf16
from acrossvam_core.sources import SourcedParticles, resolve_source, source_particles

DECODE_DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}
TEXT_CACHE_TEXTS = 4096  # embeddings kept by a session's own text cache (~1.5 kB each at 384-d)
CONTEXT_CACHE_CLIPS = 32  # encoded clip contexts kept by a session


@dataclass(frozen=True)
class DecodeStack:
    """The decoder and the blend masks as inference runs them: a copy with bf16 weights in
    channels_last. Native bf16 runs the 5-frame decode ~1.3x faster than the fp32 weights under
    autocast, which re-casts every weight per call and keeps GroupNorm in fp32, on a CPU with native
    bf16 (AMX or AVX512-BF16); where oneDNN emulates bf16 (AVX2 only), fp32 weights are ~8x faster
    (:func:`fast_decode_dtype`). Built once per session or evaluation from a trained model; the model
    itself keeps its fp32 weights."""

    decoder: MotionAppearanceDecoder
    masks: Mapping[str, BlendMask]
    dtype: torch.dtype

    @classmethod
    def from_model(cls, model: AcrossVAM, dtype: torch.dtype = torch.bfloat16) -> DecodeStack:
        def cast(m: torch.nn.Module) -> Any:
            return copy.deepcopy(m).to(dtype).to(memory_format=torch.channels_last).eval()

        return cls(cast(model.decoder), {k: cast(v) for k, v in model.masks.items()}, dtype)

    def mask(self, seed: str) -> BlendMask:
        if seed not in self.masks:
            raise KeyError(f"checkpoint has no blend mask {seed!r}; it has: {', '.join(self.masks)}")
        return self.masks[seed]

    def image(self, x: torch.Tensor) -> torch.Tensor:
        """An fp32 (B, C, H, W) input in the stack's dtype and memory format."""
        return x.to(self.dtype).contiguous(memory_format=torch.channels_last)


def fast_decode_dtype() -> torch.dtype:
    """The faster decode precision on this CPU: bf16 where it is native (or unknown: the default
    stack's), fp32 where oneDNN would emulate it (the 5-frame decode: 2.4 s of CPU in bf16, 0.3 s in
    fp32 on an AVX2-only AMD EPYC; ~1.3x faster in bf16 than fp32 where bf16 is native)."""
    return torch.float32 if native_bf16() is False else torch.bfloat16


def decode_dtype(name: str) -> torch.dtype:
    """``auto`` (:func:`fast_decode_dtype`), ``bf16`` or ``fp32`` → the torch dtype; any other name is
    a UsageError (one line)."""
    if name == "auto":
        return fast_decode_dtype()
    if name not in DECODE_DTYPES:
        raise UsageError(
            f"decode precision must be {', '.join(DECODE_PRECISIONS[:-1])} or {DECODE_PRECISIONS[-1]}, "
            f"got {name!r}"
        )
    return DECODE_DTYPES[name]


def decode_name(name: str) -> str:
    """``auto`` resolved on this CPU (``bf16`` or ``fp32``, as :func:`decode_dtype`); ``bf16`` and
    ``fp32`` as given; any other name is a UsageError (one line)."""
    dtype = decode_dtype(name)
    return next(word for word, d in DECODE_DTYPES.items() if d == dtype)


def precision_name(dtype: torch.dtype) -> str:
    """A decode dtype as metrics and manifests record it: ``bfloat16`` or ``float32``."""
    return str(dtype).removeprefix("torch.")


@dataclass(frozen=True)
class EncodedContext:
    """A clip's context, computed once: particles (1, C, K, ·), background latents (1, C, C_b, g, g),
    the last context frame ``x_C`` (H, W, 3) and (1, 3, H, W), its residual code ``h_C``, the
    render ``r_C, α_C`` of the context particles, the decoded background (1, 3, H, W) and the
    particles' decoded glimpses (1, K, 4, g, g); ``sourced`` says whether the particles came from
    masks or proposals (and holds the proposals and tracks); ``objects`` the scene's object slots
    from the context frames' label maps (1, C, N, ·), with their names, where the clip has them;
    ``part_masks`` (1, K, H, W) float, what the particle warp selects the parts by: the last context
    frame's masks the context particles were computed from, else the codec's rendered part alpha."""

    clip_id: str
    particles: Particles
    background: torch.Tensor
    last_frame: np.ndarray
    x_c: torch.Tensor
    h_c: torch.Tensor
    r_c: torch.Tensor
    a_c: torch.Tensor
    background_rgb: torch.Tensor
    glimpses: torch.Tensor
    part_masks: torch.Tensor
    sourced: SourcedParticles | None = None
    objects: ObjectInputs | None = None
    object_names: tuple[str, ...] = ()

    @property
    def source(self) -> str | None:
        """``masks`` or ``proposals`` where the session resolved it (None for a context built by hand)."""
        return self.sourced.source if self.sourced is not None else None


@dataclass(frozen=True)
class Prediction:
    """One instruction's rollout: geometry (T, K, 6) with the context rows; per future step (F = 5):
    ``delivered``, ``raw`` (g_t), ``fixed_alpha`` and ``proposal`` (r_t) uint8 (F, H, W, 3); ``mask``
    (m_t) and ``alpha`` (α_t) float32 (F, H, W); ``persistence`` uint8 (H, W, 3); ``objects`` the
    object slots' rollout (T, N, 6) where the context has objects (padding slots have presence 0);
    ``warp`` uint8 (F, H, W, 3) the particle-guided warp of x_C along this geometry (no decoder: what
    the particles alone say the pixels do; None where not computed, e.g. a replayed archive)."""

    instruction: str
    geometry: np.ndarray
    delivered: np.ndarray
    raw: np.ndarray
    fixed_alpha: np.ndarray
    proposal: np.ndarray
    mask: np.ndarray
    alpha: np.ndarray
    persistence: np.ndarray
    objects: np.ndarray | None = None
    warp: np.ndarray | None = None

    @property
    def particles(self) -> Particles:
        """The rollout as a typed value: geometry (1, T, K, 6)."""
        return Particles(geometry=torch.from_numpy(self.geometry)[None])


class InferenceSession:
    """Holds the model, a text-embedding cache and the current clip's encoded context.

    ``decode_workers=2`` decodes a prediction's future frames on two threads (see
    :func:`decode_future_pipelined`): meant for a process running torch on one intra-op thread (the
    panel), where it uses the other core without OpenMP's barriers, which stall whenever a browser on
    the same cores preempts one thread of a team. The frames are identical.

    The session outlives many texts and clips (the panel: a new text per keystroke), so its own text
    cache keeps the :data:`TEXT_CACHE_TEXTS` and its encoded contexts the :data:`CONTEXT_CACHE_CLIPS`
    most recently used.

    ``device`` moves the model there (default: where its weights are); the context, the rollouts and
    the decode run on it, and every :class:`Prediction` comes back as numpy arrays on the CPU.
    ``decode`` is the :class:`DecodeStack`'s dtype (bf16: the evaluation's frames; see
    :func:`decode_dtype`).
    """

    def __init__(
        self,
        model: AcrossVAM,
        text: TextEmbeddingCache | None = None,
        *,
        decode_workers: int = 1,
        device: torch.device | str | None = None,
        decode: torch.dtype = torch.bfloat16,
    ) -> None:
        if decode_workers not in (1, 2):
            raise ValueError(f"decode_workers must be 1 or 2, got {decode_workers}")
        self.model = (model if device is None else model.to(device)).eval()
        self.device = next(self.model.parameters()).device
        self.stack = DecodeStack.from_model(model, decode)
        self.text = text or TextEmbeddingCache(
            build_text_tower(model.config.text_tower), capacity=TEXT_CACHE_TEXTS
        )
        self.context: EncodedContext | None = None
        self._contexts: OrderedDict[str, EncodedContext] = OrderedDict()
        self.decode_workers = decode_workers
        self._pool: ThreadPoolExecutor | None = None

    def set_decode_dtype(self, dtype: torch.dtype) -> None:
        """Decode in ``dtype`` from now on (a new :class:`DecodeStack`); the encoded contexts hold the
        stack's residual codes, so they are dropped and re-encoded on use."""
        if dtype != self.stack.dtype:
            self.stack = DecodeStack.from_model(self.model, dtype)
            self._contexts.clear()
            self.context = None

    def close(self) -> None:
        """Stop the decode threads (a later predict starts them again)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    @torch.inference_mode()
    def encode(self, clip: Clip, particles: str = "auto") -> EncodedContext:
        """Encode (and remember) a clip's context frames; ``particles`` is ``auto`` (masks when the
        clip has them, else proposals), ``masks`` or ``proposals`` (see :mod:`acrossvam_core.sources`)."""
        source = resolve_source(self.model, clip, particles)
        # Keyed by dataset folder too: two folders may hold clips of the same id (clip ids are unique
        # within a folder only; a DROID view is part of the id, so views never share a key).
        key = f"{clip.root.resolve()}|{clip.clip_id}|{source}"
        if key in self._contexts:
            self._contexts.move_to_end(key)
            self.context = self._contexts[key]
            return self.context
        c = CONTEXT_FRAMES
        sourced = source_particles(self.model, clip, c, source)
        geom = torch.from_numpy(sourced.geometry)[None].to(self.device)
        frames = frames_tensor(clip.frames[:c], self.device)[None]
        masks = torch.from_numpy(sourced.masks)[None].to(self.device)
        parts, background = self.model.codec.particles(frames, masks, geom)
        self.context = encode_context(
            self.model,
            self.stack,
            clip_id=clip.clip_id,
            frames=clip.frames[:c],
            geometry=geom,
            appearance=parts.appearance,  # type: ignore[arg-type]
            background=background,
            sourced=sourced,
        )
        if source == "masks" and clip.record.has_objects:
            objs = context_objects(clip, c)
            objs["objects"] = objs["objects"].to(self.device)
            self.context = dataclasses.replace(self.context, **objs)
        self._contexts[key] = self.context
        while len(self._contexts) > CONTEXT_CACHE_CLIPS:
            self._contexts.popitem(last=False)
        return self.context

    def embed(self, instructions: Sequence[str]) -> torch.Tensor:
        """(N, E) embeddings on the session's device, cached by (tower id, text)."""
        return torch.from_numpy(self.text.encode(list(instructions))).to(self.device)

    @torch.inference_mode()
    def rollout(self, instructions: str | Sequence[str], steps: int = FUTURE_FRAMES) -> Particles:
        """The particles rolled out under each instruction: geometry (N, C + steps, K, 6), context
        rows included. No appearance: the renderer pastes the context's (frame C) into every step."""
        texts = [instructions] if isinstance(instructions, str) else list(instructions)
        return Particles(
            geometry=self.rollout_with_objects(texts, steps)[:, :, : self.model.config.dynamics.slots]
        )

    @torch.inference_mode()
    def rollout_with_objects(
        self, texts: Sequence[str], steps: int = FUTURE_FRAMES, variant: str = "main"
    ) -> torch.Tensor:
        """(N, C + steps, K + M, 6): the parts, then the context's object slots (M = 0 without
        objects or for a parts-only model), rolled out by the dynamics ``variant``."""
        if self.context is None:
            raise RuntimeError("encode a clip before rolling out")
        net = self.model.dynamics if variant == "main" else self.model.dynamics_variant(variant)
        e = self.embed(list(texts))
        n = len(texts)
        y = self.context.particles.geometry.expand(n, -1, -1, -1)
        objs = self.context.objects
        if objs is None or not net.config.object_slots:
            return net.rollout(y, e, steps=steps)
        batch = ObjectInputs(objs.geometry.expand(n, -1, -1, -1), objs.appearance.expand(n, -1, -1))
        return net.rollout(y, e, steps=steps, objects=batch, return_objects=True)

    @torch.inference_mode()
    def baselines(self, steps: int = FUTURE_FRAMES) -> dict[str, np.ndarray]:
        """The trajectory baselines of the current context, geometry (C + steps, K, 6) each:
        ``constant_velocity`` (zero parameters, :func:`common.windows.constant_velocity`) and, when the
        checkpoint has the variant, ``text_free`` (the same dynamics trained on the empty string,
        rolled out on it)."""
        if self.context is None:
            raise RuntimeError("encode a clip before rolling out")
        y = self.context.particles.geometry
        c = y.shape[1]
        padded = torch.cat([y, y[:, -1:].expand(-1, steps, -1, -1)], dim=1).cpu().numpy()
        out = {"constant_velocity": constant_velocity(padded)[0].astype(np.float32)}
        if "text_free" in self.model.variants:
            free = self.rollout_with_objects([text_sources.TEXT_FREE], steps, variant="text_free")
            out["text_free"] = free[0, :, : y.shape[2]].cpu().numpy()
        assert all(g.shape[0] == c + steps for g in out.values())
        return out

    @torch.inference_mode()
    def predict(self, instructions: str | Sequence[str], *, mask_seed: str = "seed0") -> list[Prediction]:
        """Roll out each instruction and decode its 5 future frames (one batch for all of them)."""
        texts = [instructions] if isinstance(instructions, str) else list(instructions)
        full = self.rollout_with_objects(texts)
        k = self.model.config.dynamics.slots
        preds = self.decode(texts, Particles(geometry=full[:, :, :k]), mask_seed=mask_seed)
        if full.shape[2] == k:
            return preds
        return [dataclasses.replace(p, objects=full[i, :, k:].cpu().numpy()) for i, p in enumerate(preds)]

    @torch.inference_mode()
    def decode(
        self,
        instructions: Sequence[str],
        particles: Particles,
        *,
        mask_seed: str = "seed0",
        reuse: Prediction | None = None,
    ) -> list[Prediction]:
        """Decode particles of the current context (geometry (N, C + F, K, 6), from :meth:`rollout`
        or edited by hand), one row per instruction (:meth:`predict` is :meth:`rollout`, then this).

        ``reuse``, an earlier prediction of this context and mask seed (one instruction only), lends
        its frames to every future step whose geometry it shares, and only the other steps are
        decoded: each frame is decoded independently of the others (the prior is conditioned on its
        step only), so the frames are a full decode's (up to the rounding bf16 kernels give a smaller
        batch, ±2 of 255). An edit of one particle at one step decodes one frame."""
        geometry = particles.geometry.to(self.device)
        ctx = self.context
        if ctx is None:
            raise RuntimeError("encode a clip before predicting")
        if reuse is not None:
            return [self._decode_changed(instructions, geometry, reuse, mask_seed)]
        c = CONTEXT_FRAMES
        f = geometry.shape[1] - c
        out = self._decode_run(geometry[:, c:], 1, mask_seed)
        warp = self._warp(geometry[:, c:])
        preds = []
        for i, text in enumerate(instructions):
            sl = slice(i * f, (i + 1) * f)
            pred = _prediction(text, geometry[i].cpu().numpy(), out, rows=sl, last=ctx.last_frame)
            preds.append(dataclasses.replace(pred, warp=warp[sl]))
        return preds

    def _warp(self, future: torch.Tensor) -> np.ndarray:
        """The particle-guided warp (N·F, H, W, 3) uint8 of future geometry (N, F, K, 6), its parts
        selected by the masks the context particles came from (the clip's, or the tracked proposals)."""
        assert self.context is not None
        return to_uint8(warp_future(self.model, self.context, future))

    def _decode_run(self, future: torch.Tensor, first_step: int, mask_seed: str) -> dict[str, Any]:
        """Future geometry (N, F, K, 6) of steps ``first_step …`` decoded (on two threads for a full
        run when :attr:`decode_workers` is 2)."""
        assert self.context is not None
        if self.decode_workers == 2 and future.shape[1] > 1 and first_step == 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(2, thread_name_prefix="acrossvam-decode")
            return decode_future_pipelined(
                self.model, self.stack, self.context, future, self._pool, (mask_seed,)
            )
        return decode_future(
            self.model, self.stack, self.context, future, mask_seeds=(mask_seed,), first_step=first_step
        )

    def _decode_changed(
        self, instructions: Sequence[str], geometry: torch.Tensor, reuse: Prediction, mask_seed: str
    ) -> Prediction:
        """:meth:`decode` of one row, decoding only the future steps whose geometry ``reuse`` lacks."""
        assert self.context is not None
        if geometry.shape[0] != 1 or len(instructions) != 1:
            raise ValueError("decode(reuse=...) takes one instruction and one row of particles")
        c = CONTEXT_FRAMES
        geom = geometry[0].cpu().numpy()
        if geom.shape != reuse.geometry.shape:
            raise ValueError(f"reuse has geometry {reuse.geometry.shape}, the particles {geom.shape}")
        changed = [
            i for i in range(geom.shape[0] - c) if not np.array_equal(geom[c + i], reuse.geometry[c + i])
        ]
        frames = {k: getattr(reuse, k).copy() for k in _FRAME_FIELDS}
        for lo, hi in _runs(changed):
            out = self._decode_run(geometry[:, c + lo : c + hi], lo + 1, mask_seed)
            part = _prediction("", geom, out, rows=slice(0, hi - lo), last=self.context.last_frame)
            for k in _FRAME_FIELDS:
                frames[k][lo:hi] = getattr(part, k)
        return Prediction(instruction=instructions[0], geometry=geom.copy(), persistence=reuse.persistence,
                          warp=self._warp(geometry[:, c:]), **frames)  # fmt: skip


_FRAME_FIELDS = ("delivered", "raw", "fixed_alpha", "proposal", "mask", "alpha")


def _runs(steps: Sequence[int]) -> list[tuple[int, int]]:
    """Sorted step indices → half-open runs of consecutive ones: [0, 1, 3] → [(0, 2), (3, 4)]."""
    runs: list[tuple[int, int]] = []
    for i in steps:
        if runs and runs[-1][1] == i:
            runs[-1] = (runs[-1][0], i + 1)
        else:
            runs.append((i, i + 1))
    return runs


def _prediction(
    text: str, geometry: np.ndarray, out: Mapping[str, Any], *, rows: slice, last: np.ndarray
) -> Prediction:
    """One row's :class:`Prediction` from a decode's (N·F, ·, H, W) outputs."""
    return Prediction(
        instruction=text,
        geometry=geometry,
        delivered=to_uint8(out["delivered"][rows]),
        raw=to_uint8(out["raw"][rows]),
        fixed_alpha=to_uint8(out["fixed_alpha"][rows]),
        proposal=to_uint8(out["proposal"][rows]),
        mask=out["mask"][rows, 0].float().cpu().numpy(),
        alpha=out["alpha"][rows, 0].float().cpu().numpy(),
        persistence=last,
    )


def context_objects(clip: Clip, context: int = CONTEXT_FRAMES) -> dict[str, Any]:
    """``objects`` and ``object_names`` of :class:`EncodedContext` from the clip's first ``context``
    frames and label maps only (nothing of the future is read)."""
    labels = clip.object_masks
    assert labels is not None
    depth = clip.depth
    geometry, app = clip_objects(
        clip.frames[:context], labels[:context], None if depth is None else depth[:context], context
    )
    named = [o.get("name", f"object {i}") for i, o in enumerate(clip.record.provenance.get("objects", []))]
    names = tuple(named[i] if i < len(named) else f"object {i}" for i in range(geometry.shape[1]))
    return {"objects": ObjectInputs.from_numpy(geometry[None], app[None]), "object_names": names}


@torch.inference_mode()
def encode_context(
    model: AcrossVAM,
    stack: DecodeStack,
    *,
    clip_id: str,
    frames: np.ndarray,
    geometry: torch.Tensor,
    appearance: torch.Tensor,
    background: torch.Tensor,
    sourced: SourcedParticles | None = None,
    part_masks: torch.Tensor | None = None,
) -> EncodedContext:
    """Context tensors from the context frames (C, H, W, 3), geometry (1, C, K, 6), appearance
    (1, C, K, A) and background latents (1, C, C_b, g, g) — shared by the session and the evaluation.
    ``part_masks`` (1, K, H, W) of the last context frame; without them, ``sourced``'s, else the
    codec's part alpha of the context particles."""
    c = CONTEXT_FRAMES
    codec = model.codec
    bg_rgb = codec.decode_background(background[:, c - 1])
    glimpses = codec.decode_glimpses(appearance[:, c - 1])
    r_c, a_c, part_alpha = codec.render(
        geometry[:, c - 1],
        appearance[:, c - 1],
        background[:, c - 1],
        background_rgb=bg_rgb,
        glimpses=glimpses,
    )
    x_c = frames_tensor(frames[c - 1], geometry.device)[None]
    if part_masks is None and sourced is not None:
        part_masks = torch.from_numpy(np.asarray(sourced.masks[c - 1], np.float32))[None]
    part_masks = part_alpha if part_masks is None else part_masks.to(geometry.device).float()
    return EncodedContext(
        clip_id,
        Particles(geometry=geometry, appearance=appearance),
        background,
        frames[c - 1],
        x_c,
        stack.decoder.app_encoder(stack.image(x_c)),
        r_c,
        a_c,
        bg_rgb,
        glimpses,
        part_masks,
        sourced,
    )


@torch.inference_mode()
def decode_future(
    model: AcrossVAM,
    stack: DecodeStack,
    ctx: EncodedContext,
    future: torch.Tensor,
    *,
    mask_seeds: Sequence[str] = ("seed0",),
    first_step: int = 1,
) -> dict[str, Any]:
    """Decode future geometry (N, F, K, 6) of one context into (N·F, ·, H, W) fp32 images and masks;
    ``masks`` holds one blend mask per seed, and ``mask``/``delivered`` use the first. The frames are
    future steps ``first_step … first_step + F − 1`` (the prior is conditioned on the step).

    The renderer runs in fp32 from the context's decoded background and glimpses; the prior, refiner
    and masks run in the stack's bf16, in the evaluation exactly as in the panel.
    """
    return _blend_and_deliver(stack, _generate(model, stack, ctx, future, first_step), mask_seeds)


@torch.inference_mode()
def warp_future(model: AcrossVAM, ctx: EncodedContext, future: torch.Tensor) -> torch.Tensor:
    """Particle-guided motion frames (N·F, 3, H, W) in [0, 1] for future geometry (N, F, K, 6): the
    last context frame's part pixels, selected by the context's ``part_masks``, moved by the particles
    (``model.warp.particle_warp``)."""
    geom_c = ctx.particles.geometry[:, CONTEXT_FRAMES - 1]
    m = future.shape[0] * future.shape[1]
    frame, _ = particle_warp(
        model.codec,
        ctx.x_c.expand(m, -1, -1, -1),
        geom_c.expand(m, -1, -1),
        future.flatten(0, 1),
        ctx.part_masks.expand(m, -1, -1, -1),
        ctx.background_rgb.expand(m, -1, -1, -1),
    )
    return frame


@dataclass(frozen=True)
class Generated:
    """The first stage's output: the raw generation ``g_low`` in the stack's dtype, the fp32 decoder
    inputs (delivery blends in fp32) and the stack-dtype copy the decoder and the masks saw."""

    g_low: torch.Tensor
    inputs: DecoderInputs
    low: DecoderInputs


@torch.inference_mode()
def _generate(
    model: AcrossVAM, stack: DecodeStack, ctx: EncodedContext, future: torch.Tensor, first_step: int
) -> Generated:
    """The first stage of :func:`decode_future`: render the particles, run the decoder (g_t)."""
    n, f = future.shape[:2]
    c = CONTEXT_FRAMES
    rep = (n * f, -1, -1, -1)
    app = ctx.particles.appearance[:, c - 1].expand(n * f, -1, -1)  # type: ignore[index]
    r_t, a_t, _ = model.codec.render(
        future.flatten(0, 1),
        app,
        ctx.background[:, c - 1].expand(*rep),
        background_rgb=ctx.background_rgb.expand(*rep),
        glimpses=ctx.glimpses.expand(n * f, -1, -1, -1, -1),
    )
    x_c, r_c, a_c, h_c = (t.expand(*rep) for t in (ctx.x_c, ctx.r_c, ctx.a_c, ctx.h_c))
    step = torch.arange(first_step, first_step + f, device=future.device).repeat(n)
    w_t = warp_future(model, ctx, future) if stack.decoder.cfg.warp_base else None
    inputs = DecoderInputs(x_c=x_c, r_c=r_c, a_c=a_c, r_t=r_t, a_t=a_t, step=step, h_c=h_c, w_t=w_t)
    low = inputs.images(stack.image)
    g_low, _ = stack.decoder(low)
    return Generated(g_low, inputs, low)


@torch.inference_mode()
def _blend_and_deliver(stack: DecodeStack, gen: Generated, mask_seeds: Sequence[str]) -> dict[str, Any]:
    """The second stage of :func:`decode_future`: blend masks and delivery."""
    x_c, a_t = gen.inputs.x_c, gen.inputs.a_t
    feats = mask_features(gen.g_low, gen.low)
    masks = {s: stack.mask(s)(feats).float() for s in mask_seeds}
    g = gen.g_low.float()
    mask = masks[mask_seeds[0]]
    fixed = fixed_alpha_mask(a_t, gen.inputs.a_c)
    return {
        "raw": g,
        "mask": mask,
        "masks": masks,
        "delivered": deliver(mask, g, x_c),
        "fixed_alpha": deliver(fixed, g, x_c),
        "proposal": gen.inputs.r_t,
        "alpha": a_t,
        "x_c": x_c,
    }


def decode_future_pipelined(
    model: AcrossVAM,
    stack: DecodeStack,
    ctx: EncodedContext,
    future: torch.Tensor,
    pool: ThreadPoolExecutor,
    mask_seeds: Sequence[str] = ("seed0",),
) -> dict[str, Any]:
    """:func:`decode_future` of (N, F, K, 6) on the two threads of ``pool``, reassembled in the (N·F)
    order of a single call. Thread A generates the first ⌈F/2⌉ steps in two runs (all but the last
    step, then the last); thread B generates the rest, then computes every run's masks and delivery
    as the runs become available: A's first run, its own, A's second. For F = 5 that is 2 + 1 and
    2 steps generated, and a critical path of 3 generations + 1 delivery instead of 3 + 3 for a
    plain 3 + 2 split. Measured here, a 5-frame decode alternating the two (median of 20–40 each, three
    runs): 58.3 → 56.6, 64.9 → 57.6 and 54.3 → 51.9 ms; one thread 77–86 ms. Two threads reach ~1.4x,
    not 2x: the decode's elementwise work is bound by memory bandwidth, which the cores share. Every
    frame is decoded independently of the others, so the result equals the single call's (checked in
    ``tests/test_inference.py``)."""
    n, f = future.shape[:2]
    if f < 2:
        return decode_future(model, stack, ctx, future, mask_seeds=mask_seeds)
    b = (f + 1) // 2
    runs = [(0, b - 1), (b - 1, b)] if b > 1 else [(0, b)]
    runs.append((b, f))
    generated: list[Future[Generated]] = [Future() for _ in runs[:-1]]

    def part(lo: int, hi: int) -> Generated:
        return _generate(model, stack, ctx, future[:, lo:hi], lo + 1)

    def thread_a() -> None:
        for (lo, hi), out in zip(runs[:-1], generated, strict=True):
            try:
                out.set_result(part(lo, hi))
            except BaseException as err:  # B waits on these: fail them rather than hang
                for rest in generated:
                    if not rest.done():
                        rest.set_exception(err)
                raise

    def thread_b() -> list[dict[str, Any]]:
        own = part(*runs[-1])
        first = _blend_and_deliver(stack, generated[0].result(), mask_seeds)  # ready about when ``own`` is
        mine = _blend_and_deliver(stack, own, mask_seeds)
        later = [_blend_and_deliver(stack, g.result(), mask_seeds) for g in generated[1:]]
        return [first, *later, mine]  # in step order

    a = pool.submit(thread_a)
    outs = pool.submit(thread_b).result()
    a.result()

    def join(values: list[Any]) -> Any:
        if isinstance(values[0], dict):
            return {k: join([v[k] for v in values]) for k in values[0]}
        runs_ = [v.unflatten(0, (n, -1)) for v in values]  # (N, F_run, ...) per run
        return torch.cat(runs_, dim=1).flatten(0, 1)

    return join(outs)
