"""Stage (ii): the particle cache — geometry and appearance per frame for every clip of a dataset.

The cache file is keyed by the frozen codec's hash and the clip set (``particles-<hash>-<ids>.npz`` in
the cache folder) and records the clip ids and a digest of the clips' frames, masks and depth files,
so a cache built by another codec, for other clips or before a clip's files changed is never used.
Training caches its train and val clips only; evaluation caches the split it evaluates. Clips with
object label maps also get their object slots (:mod:`acrossvam_core.model.objects`); others get
empty slots.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from acrossvam_core.common.frames import frames_tensor
from acrossvam_core.data.dataset import Clip, Dataset
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.errors import DataError
from acrossvam_core.model.codec import ParticleCodec
from acrossvam_core.model.geometry import mask_geometry
from acrossvam_core.model.objects import APPEARANCE_DIM, MAX_OBJECTS, ObjectInputs, clip_objects
from acrossvam_core.model.particles import Particles

CACHE_VERSION = 4  # 4: object appearance gained shading and outline cues


@dataclass(frozen=True)
class ParticleCache:
    """clip_ids (N,); geometry float32 (N, T, K, 6); appearance float32 (N, T, K, A);
    background float16 (N, T, C_b, g, g) — background latents of every frame; objects float32
    (N, T, M, 6) and object_appearance float32 (N, M, APPEARANCE_DIM) — the object slots."""

    codec_hash: str
    clip_ids: list[str]
    geometry: np.ndarray
    appearance: np.ndarray
    background: np.ndarray
    objects: np.ndarray
    object_appearance: np.ndarray

    def object_inputs(self, clip_ids: list[str]) -> ObjectInputs:
        """The object slots of ``clip_ids`` (every step)."""
        rows = self.index(clip_ids)
        return ObjectInputs.from_numpy(self.objects[rows], self.object_appearance[rows])

    def particles(self, clip_ids: list[str]) -> Particles:
        """The cached particles of ``clip_ids``: geometry (N, T, K, 6) and appearance (N, T, K, A)."""
        rows = self.index(clip_ids)
        return Particles(
            geometry=torch.from_numpy(self.geometry[rows]), appearance=torch.from_numpy(self.appearance[rows])
        )

    def subset(self, clip_ids: list[str]) -> ParticleCache:
        """The rows of ``clip_ids``, in that order."""
        r = self.index(clip_ids)
        arrays = (self.geometry, self.appearance, self.background, self.objects, self.object_appearance)
        return ParticleCache(self.codec_hash, list(clip_ids), *(a[r] for a in arrays))

    def index(self, clip_ids: list[str]) -> np.ndarray:
        pos = {c: i for i, c in enumerate(self.clip_ids)}
        return np.array([pos[c] for c in clip_ids], dtype=np.int64)


def clip_geometry(clip: Clip) -> np.ndarray:
    """Mask-derived geometry (T, K, 6) of a clip; raises ValueError for a clip without masks."""
    if clip.masks is None:
        raise ValueError(f"clip {clip.clip_id} has no masks: mask-based particles do not exist for it")
    return mask_geometry(clip.masks, clip.depth)


def object_slots(clip: Clip, context: int = CONTEXT_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """A clip's object slots: geometry (T, M, 6) and appearance (M, APPEARANCE_DIM); empty (all
    padding) for a clip without object label maps."""
    labels = clip.object_masks
    if labels is None:
        t = clip.frames.shape[0]
        return np.zeros((t, MAX_OBJECTS, 6), np.float32), np.zeros((MAX_OBJECTS, APPEARANCE_DIM), np.float32)
    return clip_objects(clip.frames, labels, clip.depth, context)


@torch.inference_mode()
def encode_clips(
    codec: ParticleCodec, clips: list[Clip], *, batch: int = 8, progress: bool = True
) -> tuple[np.ndarray, ...]:
    """Geometry, appearance, background latents and object slots for clips with masks."""
    geo, app, bg, objs, obj_app = [], [], [], [], []
    codec.eval()
    for i in tqdm(range(0, len(clips), batch), desc="particle cache", unit="batch", disable=not progress):
        chunk = clips[i : i + batch]
        g = np.stack([clip_geometry(c) for c in chunk])
        frames = frames_tensor(np.stack([c.frames for c in chunk]), codec.slot_embed.device)
        masks = torch.from_numpy(np.stack([c.masks for c in chunk])).to(frames.device)  # type: ignore[misc]
        particles, background = _cpu(codec.particles(frames, masks, torch.from_numpy(g).to(frames.device)))
        geo.append(g)
        app.append(particles.appearance.numpy())  # type: ignore[union-attr]
        bg.append(background.numpy().astype(np.float16))
        for clip in chunk:
            o, oa = object_slots(clip)
            objs.append(o)
            obj_app.append(oa)
    return np.concatenate(geo), np.concatenate(app), np.concatenate(bg), np.stack(objs), np.stack(obj_app)


def _cpu(out: tuple[Particles, torch.Tensor]) -> tuple[Particles, torch.Tensor]:
    """The codec's particles and background latents, moved to the CPU (the cache is numpy)."""
    return out[0].to("cpu"), out[1].cpu()


def cache_path(folder: Path, codec_hash: str, clip_ids: list[str]) -> Path:
    """``particles-<codec hash>-<clip-set digest>.npz``: one file per (codec, clip set)."""
    digest = hashlib.sha256("\n".join(clip_ids).encode()).hexdigest()[:10]
    return folder / f"particles-{codec_hash}-{digest}.npz"


def build_particle_cache(
    dataset: Dataset, codec: ParticleCodec, codec_hash: str, folder: Path, *, progress: bool = True
) -> ParticleCache:
    """Load the cache for (dataset, codec) from ``folder`` if it is current, else build and save it.
    Only clips with masks have mask particles: a dataset with none is a DataError (one line), not
    an empty concatenation deep inside (mask-free clips go through the proposal path instead)."""
    clips = [c for c in dataset if c.has_masks]
    if not clips:
        raise DataError(
            f"{dataset.root}: none of the {len(dataset)} clips has masks, so there are no mask "
            "particles to cache (mask-free clips take the proposal path: --particles proposals)"
        )
    ids = [c.clip_id for c in clips]
    path = cache_path(folder, codec_hash, ids)
    content = content_key(clips)
    cached = load_particle_cache(path, codec_hash, ids, content)
    if cached is not None:
        return cached
    geometry, appearance, background, objects, object_app = encode_clips(codec, clips, progress=progress)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(
        tmp,
        geometry=geometry,
        appearance=appearance,
        background=background,
        objects=objects,
        object_appearance=object_app,
        meta=np.array(
            json.dumps(
                {"version": CACHE_VERSION, "codec_hash": codec_hash, "clip_ids": ids, "content": content}
            )
        ),
    )
    tmp.replace(path)
    return ParticleCache(codec_hash, ids, geometry, appearance, background, objects, object_app)


def content_key(clips: list[Clip]) -> str:
    """sha256 over each clip's id and the bytes of its frames, masks and depth files."""
    h = hashlib.sha256()
    for clip in clips:
        h.update(f"{clip.clip_id}\0{clip.content_digest()}\n".encode())
    return h.hexdigest()


def load_particle_cache(
    path: Path, codec_hash: str, clip_ids: list[str], content: str
) -> ParticleCache | None:
    """The cache at ``path`` if it was built by this codec for exactly these clips with this
    ``content`` (:func:`content_key`), else None."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if (
            meta.get("version") != CACHE_VERSION
            or meta.get("codec_hash") != codec_hash
            or meta.get("clip_ids") != clip_ids
            or meta.get("content") != content
        ):
            return None
        return ParticleCache(
            codec_hash,
            clip_ids,
            z["geometry"],
            z["appearance"],
            z["background"],
            z["objects"],
            z["object_appearance"],
        )
