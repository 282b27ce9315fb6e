"""Evaluation on clips without part masks (real robot video): the proposal path is the only path.

Without masks there are no true particles, so the particle-level figures are scored against a
*stand-in truth*: the proposal tracker run on all 9 frames of the window. Per window:

- context (what the model sees, as in :class:`~acrossvam_core.inference.InferenceSession`): the
  proposals of the first C frames, tracked on those frames alone; the codec encodes appearance and
  background from them;
- stand-in future: the tracks of all 9 frames (tracking names parts from every frame it sees, so
  these may differ from the context tracks even in the context rows);
- trajectory rows, language controls and the particle oracle use that stand-in future; the video
  rows (persistence, raw, delivered, pixel oracle) are scored against the real frames, as always;
- motion region: the tracked robot mask of all 9 frames, dilated (a stand-in for the true mask);
- identity scores (``proposal_path``) need true masks and are not defined here.

Clips from a wrist camera (:func:`~acrossvam_core.data.importing.camera_kind`) are kept out of the
headline rows: persistence and particle motion there mean camera motion, not the robot's. They are
scored apart under ``wrist_camera``; ``by_view`` gives every view's rows. Windows cut from one
episode are not independent: the bootstrap resamples whole episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from acrossvam_core.common.cache import ParticleCache
from acrossvam_core.common.frames import frames_tensor
from acrossvam_core.common.metrics import motion_region
from acrossvam_core.common.windows import WindowSet
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.data.importing import WRIST, camera_kind
from acrossvam_core.model.objects import APPEARANCE_DIM, MAX_OBJECTS
from acrossvam_core.model.proposals import propose
from acrossvam_core.model.tracking import track
from acrossvam_core.model.world_model import AcrossVAM
from acrossvam_core.sources import require_proposal_encoder

C = CONTEXT_FRAMES
STAND_IN = (
    "there are no part masks, so the particle truth is a stand-in: the proposal tracker run on all 9 "
    "frames of each window (the model's context comes from the first 4 frames alone); trajectory rows, "
    "language controls, the particle oracle and the motion region use it, the video rows are "
    "scored against the real frames"
)
WRIST_NOTE = (
    "wrist-camera clips are kept out of the headline rows (persistence and particle motion there "
    "follow the camera, not the robot) and scored apart under wrist_camera"
)


@dataclass(frozen=True)
class ProposalWindows:
    """Mask-free windows: ``cache`` (geometry: the stand-in truth of all T frames; appearance and
    background: context rows from the context-only tracks), ``ws`` (geometry y with context rows
    from the context-only tracks, future rows the stand-in truth; one resampling unit per episode),
    each clip's motion region (H, W) bool, its view, its camera kind and its tracked robot masks
    of all T frames (T, H, W) bool (training's loss weights)."""

    cache: ParticleCache
    ws: WindowSet
    regions: list[np.ndarray]
    views: list[str]
    cameras: list[str]
    robot: list[np.ndarray]


@torch.inference_mode()
def proposal_windows(model: AcrossVAM, clips: list[Clip], *, progress: bool = True) -> ProposalWindows:
    """Track every clip's proposals (context alone and all frames) and encode its context."""
    require_proposal_encoder(model)
    assert model.proposals is not None
    protos, align = model.proposals.prototypes.cpu().numpy(), model.config.alignment
    geo, app, bg, ctx_geo, regions, robot = [], [], [], [], [], []
    model.codec.eval()
    for clip in tqdm(clips, desc="proposal tracks", unit="clip", disable=not progress):
        props = propose(model.proposals, model.codec, clip.frames)
        full = track(props, protos, alignment=align)
        ctx = track(props.first(C), protos, alignment=align)
        dev = next(model.codec.parameters()).device
        frames = frames_tensor(clip.frames, dev)[None]
        parts, back = model.codec.particles(
            frames, torch.from_numpy(full.masks)[None].to(dev), torch.from_numpy(full.geometry)[None].to(dev)
        )
        parts_c, back_c = model.codec.particles(
            frames[:, :C],
            torch.from_numpy(ctx.masks)[None].to(dev),
            torch.from_numpy(ctx.geometry)[None].to(dev),
        )
        a = parts.appearance[0].float().cpu().numpy().copy()  # type: ignore[index]
        a[:C] = parts_c.appearance[0].float().cpu().numpy()  # type: ignore[index]
        b = back[0].float().cpu().numpy().copy()
        b[:C] = back_c[0].float().cpu().numpy()
        geo.append(full.geometry)
        app.append(a)
        bg.append(b.astype(np.float16))
        ctx_geo.append(ctx.geometry)
        regions.append(motion_region(full.masks[:, 0]))
        robot.append(full.masks[:, 0].astype(bool))
    ids = [c.clip_id for c in clips]
    n, t = len(ids), np.stack(geo).shape[1]
    no_objects = (
        np.zeros((n, t, MAX_OBJECTS, 6), np.float32),
        np.zeros((n, MAX_OBJECTS, APPEARANCE_DIM), np.float32),
    )
    cache = ParticleCache("proposals", ids, np.stack(geo), np.stack(app), np.stack(bg), *no_objects)
    y = cache.geometry.copy()
    y[:, :C] = np.stack(ctx_geo)
    ws = WindowSet(
        ids,
        [c.robot for c in clips],
        [c.protocol for c in clips],
        y,
        [c.instruction for c in clips],
        [c.group for c in clips],
        [c.record.task for c in clips],
        [c.record.flags for c in clips],
        unit_ids=[episode_unit(c) for c in clips],
    )
    views = [str(c.record.provenance.get("view", "?")) for c in clips]
    cameras = [camera_kind(c.record.provenance, c.record.flags) for c in clips]
    return ProposalWindows(cache, ws, regions, views, cameras, robot)


def episode_unit(clip: Clip) -> str:
    """The episode a window was cut from (its bootstrap resampling unit): DROID's split and
    episode, LeRobot's episode index or the source video; else the clip itself."""
    prov = clip.record.provenance
    for key in ("episode_id", "episode_index", "video"):
        if key in prov:
            return f"episode:{clip.record.source}:{prov.get('source_split', '')}:{prov[key]}"
    return f"clip:{clip.clip_id}"


def camera_groups(pw: ProposalWindows) -> tuple[list[int], list[int]]:
    """(headline, wrist) window indices: the headline is every static-camera window, or every
    window when there are none; ``wrist`` holds the wrist windows left out of a static headline."""
    static = [i for i, c in enumerate(pw.cameras) if c != WRIST]
    wrist = [i for i, c in enumerate(pw.cameras) if c == WRIST]
    return (static, wrist) if static else (wrist, [])


def view_groups(pw: ProposalWindows) -> dict[str, list[int]]:
    """Window indices per view, in view order."""
    out: dict[str, list[int]] = {}
    for i, v in enumerate(pw.views):
        out.setdefault(v, []).append(i)
    return dict(sorted(out.items()))


def compact_rows(rows: dict[str, Any]) -> dict[str, Any]:
    """A row table without the per-seed and per-step detail (for the per-view breakdown)."""
    scores = ("psnr", "ssim", "lpips", "motion_psnr", "px_worse_than_persistence")
    keep = (*scores, "n_clips", "motion_psnr_clips")
    gains = tuple(f"{m}_vs_persistence{ci}" for m in ("psnr", "ssim", "motion_psnr") for ci in ("", "_ci95"))
    extra = (*gains, "psnr_above_persistence_share")
    return {name: {k: r[k] for k in (*keep, *extra) if k in r} for name, r in rows.items()}


def compact_trajectory(traj: dict[str, Any]) -> dict[str, Any]:
    """The ``all`` protocol's trajectory headline and shuffled-text gap of one group of windows."""
    t, lang = traj["trajectory"]["all"], traj["language"]["all"]
    cv = t["baselines"]["constant_velocity"]
    return {
        "windows": t["windows"],
        "persistence_error": t["persistence_error"],
        "model_error": t["model_error"],
        "reduction_pct": t["reduction_pct"],
        "ci95": t["ci95"],
        "constant_velocity_reduction_pct": cv["reduction_pct"],
        "shuffled_gap_pct": lang["shuffled"]["gap_pct"],
    }


def mask_free_summary(pw: ProposalWindows, headline: list[int]) -> dict[str, Any]:
    """What metrics.json says about a mask-free evaluation besides its rows: the stand-in truth,
    which cameras the headline covers and why."""
    scored = "static" if headline and pw.cameras[headline[0]] != WRIST else WRIST
    return {
        "particles": "proposals",
        "truth": {
            "kind": "stand-in",
            "particles": "proposal tracker on all 9 frames of each window",
            "motion_region": "tracked robot mask of all 9 frames, dilated",
            "note": STAND_IN,
        },
        "cameras": {
            "headline": scored,
            "headline_clips": len(headline),
            "wrist_clips": sum(c == WRIST for c in pw.cameras),
            "static_clips": sum(c != WRIST for c in pw.cameras),
            "note": WRIST_NOTE
            if scored == "static"
            else "only wrist-camera clips: the headline rows are theirs (camera motion included)",
        },
        "resampling_unit": "episode",
    }
