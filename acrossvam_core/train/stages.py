"""Training stages (i) codec autoencoder and (iii) text-conditioned particle dynamics (App. A).

Each stage selects its weights on the validation split only; the test split is never read here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from tqdm import tqdm

from acrossvam_core.common.cache import ParticleCache, clip_geometry
from acrossvam_core.common.frames import frames_tensor
from acrossvam_core.data.dataset import Dataset
from acrossvam_core.data.simvrs.instructions import paraphrases
from acrossvam_core.model.codec import ParticleCodec, codec_loss
from acrossvam_core.model.dynamics import FILM_WEIGHTS, ParticleDynamics, dynamics_loss
from acrossvam_core.model.objects import NO_REFERENT, ObjectInputs, named_object
from acrossvam_core.model.text import TextEmbeddingCache
from acrossvam_core.train import distributed
from acrossvam_core.train.loop import LoopResult, StageRun, fit


@dataclass
class FrameBank:
    """Frames sampled from a split for codec training: frames uint8 (N, H, W, 3), masks bool
    (N, K, H, W), geometry float32 (N, K, 6)."""

    frames: np.ndarray
    masks: np.ndarray
    geometry: np.ndarray

    def batch(
        self, idx: np.ndarray, device: torch.device | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Frames, masks and geometry of rows ``idx`` as tensors on ``device`` (default: the CPU)."""
        frames = frames_tensor(self.frames[idx], device).contiguous(memory_format=torch.channels_last)
        masks = torch.from_numpy(self.masks[idx]).to(device)
        return frames, masks, torch.from_numpy(self.geometry[idx]).to(device)


def frame_bank(ds: Dataset, per_clip: int, seed: int, *, progress: bool = True) -> FrameBank:
    """``per_clip`` frames of every clip with masks (deterministic for a seed)."""
    rng = np.random.default_rng(seed)
    frames, masks, geoms = [], [], []
    for clip in tqdm(ds, desc="load frames", unit="clip", disable=not progress):
        if not clip.has_masks:
            continue
        t = rng.choice(clip.frames.shape[0], size=min(per_clip, clip.frames.shape[0]), replace=False)
        geom = clip_geometry(clip)
        frames.append(clip.frames[t])
        masks.append(clip.masks[t])  # type: ignore[index]
        geoms.append(geom[t])
    if not frames:
        raise ValueError("no clips with masks to train the codec on")
    return FrameBank(np.concatenate(frames), np.concatenate(masks), np.concatenate(geoms))


def recon_psnr(codec: ParticleCodec, bank: FrameBank, batch: int = 32) -> float:
    """Mean reconstruction PSNR (dB) over a frame bank (on the codec's device)."""
    out = []
    for i in range(0, len(bank.frames), batch):
        idx = np.arange(i, min(i + batch, len(bank.frames)))
        frames, masks, geom = bank.batch(idx, codec.slot_embed.device)
        recon, _, _ = codec(frames, masks, geom)
        mse = ((recon.float().clamp(0, 1) - frames) ** 2).mean(dim=(1, 2, 3)).clamp_min(1e-10)
        out.append(10 * torch.log10(1 / mse))
    return float(torch.cat(out).mean())


def train_codec(codec: ParticleCodec, train: FrameBank, val: FrameBank, run: StageRun) -> LoopResult:
    """Stage (i): autoencoder training; selection by validation reconstruction PSNR. Under torchrun
    each rank takes its slice of every step's batch (:func:`distributed.shard`)."""
    torch.manual_seed(run.seed)
    rng = np.random.default_rng(run.seed)
    sched = run.schedule
    codec.to(memory_format=torch.channels_last)

    def step(_: int) -> tuple[torch.Tensor, dict[str, float]]:
        idx = rng.integers(0, len(train.frames), sched.batch)
        part = distributed.shard(len(idx))  # this rank's rows of the global batch (all in one process)
        loss, logs = codec_loss(codec, *train.batch(idx[part.rows], codec.slot_embed.device))
        return loss * part.weight, logs

    return fit(codec, step, lambda: recon_psnr(codec, val), run, desc="stage i: codec")


@dataclass
class TextVariants:
    """Other phrasings of each clip's instruction, for paraphrase augmentation: ``table`` (M, E)
    embeddings of every distinct phrasing, ``index`` (N, P) rows of each clip's phrasings into it
    (a short list padded by repeating its first), ``counts`` (N,) how many are real."""

    table: torch.Tensor
    index: torch.Tensor
    counts: torch.Tensor

    def sample(self, idx: torch.Tensor, u: np.ndarray) -> torch.Tensor:
        """(B,) clip rows and (B,) uniforms in [0, 1) → (B, E) embeddings of one phrasing each."""
        pick = torch.from_numpy((u * self.counts[idx].numpy()).astype(np.int64))
        return self.table[self.index[idx, pick]]

    @classmethod
    def shared(cls, table: torch.Tensor, rows: int) -> TextVariants:
        """Every one of ``rows`` clips draws from all of ``table`` (M, E) (random labels per step)."""
        m = table.shape[0]
        index = torch.arange(m).repeat(rows, 1)
        return cls(table, index, torch.full((rows,), m, dtype=torch.long))


@dataclass
class TrajectoryBank:
    """Cached geometry y (N, T, K, 6), object slots and instruction embeddings e (N, E) of one split;
    for training, optionally each clip's other phrasings (``variants``), the tower's embedding of
    the empty instruction ``empty`` (E,), which text dropout feeds instead of the instruction, and
    ``referent`` (N,) long, the object slot each clip's task names (:func:`named_object`)."""

    clip_ids: list[str]
    y: torch.Tensor
    e: torch.Tensor
    variants: TextVariants | None = None
    empty: torch.Tensor | None = None
    objects: ObjectInputs | None = None
    referent: torch.Tensor | None = None

    def objects_at(self, idx: torch.Tensor | slice) -> ObjectInputs | None:
        """The object slots of rows ``idx`` (None when the bank has none)."""
        return None if self.objects is None else self.objects.index_batch(idx)

    def text(
        self, idx: torch.Tensor, rng: np.random.Generator, dropout: float = 0.0
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B,) clip rows → (B, E) text inputs of a training step and (B,) their referring targets
        (None without ``referent``): a random phrasing of each clip's instruction (with
        ``variants``), replaced by the empty instruction — which names no object — with probability
        ``dropout``. The same random numbers are drawn with or without variants, so runs of one seed
        (the main model and its controls) see the same batches and the same dropped examples."""
        u = rng.random(len(idx))
        drop = torch.from_numpy(rng.random(len(idx)) < dropout)
        e = self.e[idx] if self.variants is None else self.variants.sample(idx, u)
        ref = None if self.referent is None else self.referent[idx]
        if dropout > 0 and self.empty is not None:
            e = torch.where(drop[:, None], self.empty[None], e)
            if ref is not None:
                ref = torch.where(drop, torch.full_like(ref, NO_REFERENT), ref)
        return e, ref


def trajectory_bank(
    ds: Dataset,
    cache: ParticleCache,
    text: TextEmbeddingCache,
    instructions: list[str] | None = None,
    *,
    paraphrase: bool = False,
) -> TrajectoryBank:
    """Rows of the cache for the clips of ``ds`` with masks, and their (or the given) instructions.
    ``paraphrase`` adds every in-template phrasing of each clip's task (:func:`phrasings`); the
    empty instruction's embedding is always kept for text dropout, and each clip's referring target
    (the object its task names; the clip's, whatever text a control is given) for the referring loss."""
    clips = [c for c in ds if c.has_masks]
    ids = [c.clip_id for c in clips]
    texts = instructions if instructions is not None else [c.instruction for c in clips]
    y = torch.from_numpy(cache.geometry[cache.index(ids)]).float()
    e = torch.from_numpy(text.encode(texts)).float()
    empty = torch.from_numpy(text.encode([""])[0]).float()
    variants = None
    if paraphrase and instructions is None:
        variants = _variants([phrasings(c.instruction, c.record.task) for c in clips], text)
    referent = torch.tensor(
        [named_object(c.record.task, c.record.provenance.get("objects", [])) for c in clips], dtype=torch.long
    )
    return TrajectoryBank(ids, y, e, variants, empty, cache.object_inputs(ids), referent)


def phrasings(instruction: str, task: dict | None) -> list[str]:
    """Every in-template phrasing of ``task`` in the instruction's own form (single or bimanual
    nouns), the instruction first; just the instruction when the task is unknown or the text is
    not one of the templates (then a paraphrase could change what it says)."""
    if not task:
        return [instruction]
    try:
        for bimanual in (False, True):
            options = paraphrases(task, bimanual)
            if instruction in options:
                return [instruction] + [o for o in options if o != instruction]
    except (ValueError, KeyError):
        pass
    return [instruction]


def _variants(per_clip: list[list[str]], text: TextEmbeddingCache) -> TextVariants:
    distinct = sorted({t for options in per_clip for t in options})
    row = {t: i for i, t in enumerate(distinct)}
    width = max(len(o) for o in per_clip)
    index = torch.tensor([[row[o[k % len(o)]] for k in range(width)] for o in per_clip], dtype=torch.long)
    counts = torch.tensor([len(o) for o in per_clip], dtype=torch.long)
    return TextVariants(torch.from_numpy(text.encode(distinct)).float(), index, counts)


def rollout_error(model: ParticleDynamics, bank: TrajectoryBank, batch: int = 256) -> float:
    """Mean L2 position error over future steps and slots of autoregressive rollouts."""
    c = model.config.context
    errs = []
    for i in range(0, len(bank.clip_ids), batch):
        y, e = bank.y[i : i + batch], bank.e[i : i + batch]
        pred = model.rollout(y[:, :c], e, steps=y.shape[1] - c, objects=bank.objects_at(slice(i, i + batch)))
        errs.append((pred[:, c:, :, :2] - y[:, c:, :, :2]).norm(dim=-1).mean(dim=(1, 2)))
    return float(torch.cat(errs).mean())


def draw_probabilities(bank: TrajectoryBank, object_weight: float) -> np.ndarray | None:
    """(N,) chance of each clip in a dynamics batch draw: ``object_weight`` times as high for a clip
    whose task names an object as for one that names none; None (uniform) at weight 1 or without
    referring targets."""
    if object_weight == 1.0 or bank.referent is None:
        return None
    w = np.where(bank.referent.numpy() != NO_REFERENT, object_weight, 1.0)
    return w / w.sum()


def train_dynamics(
    model: ParticleDynamics,
    train: TrajectoryBank,
    val: TrajectoryBank,
    run: StageRun,
    text_dropout: float = 0.0,
    film_decay: float = 0.0,
    object_weight: float = 1.0,
) -> LoopResult:
    """Stage (iii): teacher-forced + rollout L1; selection by validation rollout trajectory error.
    Each step's text comes from :meth:`TrajectoryBank.text` (a random phrasing where the bank has
    them; the empty instruction with probability ``text_dropout``, so "no instruction" is learnt).
    ``film_decay`` is AdamW's weight decay on the FiLM maps' weights (:data:`FILM_WEIGHTS`): text that
    carries nothing gives them gradients of mean zero, whose noise alone would otherwise stay in them.
    ``object_weight`` draws clips whose task names an object (a ``referent``) that much more often
    than the others (1: uniform, the draws of :func:`numpy.random.Generator.integers`).
    Under torchrun every rank draws the same global batch and text, then takes its slice of it
    (:func:`distributed.shard`), so N processes take the steps of one."""
    torch.manual_seed(run.seed)
    rng = np.random.default_rng(run.seed)
    if train.empty is not None:
        model.set_text_origin(train.empty)
    if film_decay:
        run = replace(run, decay=((FILM_WEIGHTS, film_decay), *run.decay))
    sched = run.schedule
    n = len(train.clip_ids)
    dev = next(model.parameters()).device

    def on(o: ObjectInputs | None) -> ObjectInputs | None:
        return None if o is None else o.to(dev)

    train = replace(train, y=train.y.to(dev), objects=on(train.objects))
    val = replace(val, y=val.y.to(dev), e=val.e.to(dev), objects=on(val.objects))

    p = draw_probabilities(train, object_weight)

    def step(_: int) -> tuple[torch.Tensor, dict[str, float]]:
        b = min(sched.batch, n)
        idx = torch.from_numpy(rng.integers(0, n, b) if p is None else rng.choice(n, b, p=p))
        e, ref = train.text(idx, rng, text_dropout)
        part = distributed.shard(len(idx))  # this rank's rows of the global batch (all in one process)
        idx, e = idx[part.rows], e[part.rows].to(dev)
        ref = None if ref is None else ref[part.rows]
        loss, parts = dynamics_loss(  # type: ignore[misc]
            model, train.y[idx], e, objects=train.objects_at(idx), referent=ref, return_parts=True
        )
        return loss * part.weight, parts

    return fit(model, step, lambda: -rollout_error(model, val), run, desc="stage iii: dynamics")
