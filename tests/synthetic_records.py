"""Deterministic synthetic diagnostic records: sink tests, crash tests and benchmarks without a model.

A record is built from three moving discs (robot, arm, gripper) on a textured background; masks give
the ground-truth geometry exactly as for real data; "predictions" are perturbed copies, scored with
the real metric functions. Same ``seed`` and ``index``, same bytes. With ``proposals``, the part masks
plus two distractor blobs become unordered proposals (shuffled per frame, noisy labels), tracked by the
real :func:`~acrossvam_core.model.tracking.track`, as the mask-free path would.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from acrossvam_core.common.metrics import frame_scores, motion_psnr, motion_region, psnr
from acrossvam_core.common.windows import constant_velocity, per_step_error, persistence, persistence_frames
from acrossvam_core.data.format import CONTEXT_FRAMES, WINDOW
from acrossvam_core.inference import Prediction
from acrossvam_core.model.geometry import mask_geometry
from acrossvam_core.model.tracking import Proposals, proposal_geometry, track
from acrossvam_viz.record import (
    NO_MASKS,
    NO_TRUTH,
    DiagnosticRecord,
    Rollout,
    add_proposal_diagnostics,
    part_class_map,
)

SIZE = 128
INSTRUCTIONS = (
    "move the gripper left",
    "move the gripper right",
    "lift the arm",
    "push the block forward",
    "close the gripper",
    "wave the arm",
)


def _scene(rng: np.random.Generator, t: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """uint8 frames (T, H, W, 3) and bool masks (T, 3, H, W) of discs moving on a noisy gradient."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    bg = np.stack([0.3 + 0.3 * xx, 0.35 + 0.2 * yy, 0.4 * np.ones_like(xx)], -1)
    bg = bg + rng.normal(0, 0.02, bg.shape)
    start = rng.uniform(0.3, 0.7, (3, 2))
    vel = rng.uniform(-0.03, 0.03, (3, 2))
    radius = np.array([0.22, 0.12, 0.06])
    colors = np.array([[0.9, 0.6, 0.1], [0.3, 0.7, 0.9], [0.1, 0.6, 0.4]])
    frames = np.empty((t, size, size, 3), np.uint8)
    masks = np.zeros((t, 3, size, size), bool)
    for i in range(t):
        img = bg.copy()
        for k in range(3):
            c = start[k] + vel[k] * i
            inside = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < radius[k] ** 2
            masks[i, k] = inside
            img[inside] = colors[k]
        masks[i, 0] |= masks[i, 1] | masks[i, 2]  # the whole robot contains arm and gripper
        frames[i] = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return frames, masks


def _proposals(rng: np.random.Generator, masks: np.ndarray) -> Proposals:
    """Unordered proposals (T, K + 2, ...) of a scene: its part masks and two drifting distractor blobs,
    in a random order per frame, with noisy label probabilities."""
    t, k, h, w = masks.shape
    blobs = np.zeros((t, 2, h, w), np.float32)
    for j in range(2):
        y, x = rng.integers(8, h - 24, 2)
        for i in range(t):
            blobs[i, j, y : y + 10, x + i : x + i + 10] = 1.0
    soft = np.concatenate([masks.astype(np.float32), blobs], 1)
    labels = rng.uniform(0.02, 0.2, (t, k + 2, k + 1)).astype(np.float32)
    labels[:, np.arange(k), np.arange(k)] += rng.uniform(0.5, 0.9, (t, k)).astype(np.float32)
    labels[:, k:, k] += 0.9
    labels /= labels.sum(-1, keepdims=True)
    depth = rng.uniform(0.8, 1.6, (t, k + 2)).astype(np.float32)
    order = np.stack([rng.permutation(k + 2) for _ in range(t)])
    frames = np.arange(t)[:, None]
    soft, labels, depth = soft[frames, order], labels[frames, order], depth[frames, order]
    return Proposals(soft, labels, depth, proposal_geometry(soft, depth))


def _prediction(
    rng: np.random.Generator, text: str, frames: np.ndarray, geom: np.ndarray, noise: float
) -> Prediction:
    future = frames[CONTEXT_FRAMES:]

    def rgb(scale: float) -> np.ndarray:
        return np.clip(future + rng.normal(0, scale, future.shape), 0, 255).astype(np.uint8)

    h, w = future.shape[1:3]
    yy, xx = np.mgrid[0:h, 0:w] / h
    centres = geom[CONTEXT_FRAMES:, 0, :2]
    alpha = np.stack([np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 0.02) for cx, cy in centres])
    alpha = alpha.astype(np.float32)
    mask = np.clip(alpha * rng.uniform(0.6, 1.0, alpha.shape), 0, 1).astype(np.float32)
    g = geom.copy()
    g[CONTEXT_FRAMES:, :, :2] += rng.normal(0, noise, g[CONTEXT_FRAMES:, :, :2].shape).astype(np.float32)
    return Prediction(
        instruction=text,
        geometry=g,
        delivered=rgb(6),
        raw=rgb(12),
        fixed_alpha=rgb(8),
        proposal=rgb(20),
        mask=mask,
        alpha=alpha,
        persistence=frames[CONTEXT_FRAMES - 1].copy(),
        warp=rgb(16),
    )


def _cheap_metrics(pred: np.ndarray, gt: np.ndarray, region: np.ndarray | None) -> dict[str, np.ndarray]:
    """Real PSNR and motion PSNR; SSIM replaced by 1 − mean |error| (the real SSIM costs ~0.3 s a clip)."""
    out = {"psnr": np.asarray(psnr(pred, gt), np.float64)}
    out["ssim"] = 1.0 - np.abs(pred.astype(np.float64) - gt).mean(axis=(1, 2, 3)) / 255.0
    out["lpips"] = np.full(len(pred), np.nan)
    mp = motion_psnr(pred, gt, region) if region is not None and region.any() else None
    out["motion_psnr"] = np.asarray(mp, np.float64) if mp is not None else np.full(len(pred), np.nan)
    return out


def synthetic_record(
    index: int = 0,
    *,
    seed: int = 0,
    masks: bool = True,
    size: int = SIZE,
    probes: dict[str, str] | None = None,
    real_metrics: bool = False,
    proposals: bool = False,
    objects: bool = False,
) -> DiagnosticRecord:
    """One clip's record; ``masks=False`` gives a DROID-like clip (frames, persistence, instruction only).

    ``proposals`` takes the particles from the mask-free path instead (with proposal diagnostics and,
    with masks, identity scores); ``masks=False, proposals=True`` is a DROID clip on that path.
    ``real_metrics`` scores with :func:`~acrossvam_core.common.metrics.frame_scores` (real SSIM, slower).
    ``objects`` adds two object particles (ground truth and a jittered copy per rollout).
    """
    score = (lambda p, g, r: frame_scores(p, g, r, None)) if real_metrics else _cheap_metrics
    rng = np.random.default_rng([seed, index])
    frames, m = _scene(rng, WINDOW, size)
    c = CONTEXT_FRAMES
    future = frames[c:]
    pers = persistence_frames(frames)
    text = INSTRUCTIONS[index % len(INSTRUCTIONS)]
    rec = DiagnosticRecord(
        clip_id=f"synth-{seed}-{index:04d}",
        robot=("panda", "ur5e", "xarm7")[index % 3],
        split="test",
        protocol="standard",
        group=None,
        instruction=text,
        shuffled_instruction=INSTRUCTIONS[(index + 1) % len(INSTRUCTIONS)] if masks or proposals else None,
        fps=20.0 / 3,
        frames=frames,
        gt_geometry=None,
        persistence=pers,
    )
    rec.persistence_metrics = score(pers, future, None)
    if not masks and not proposals:
        rec.notes.append(NO_MASKS)
        return rec
    region = None
    if masks:
        rec.gt_geometry = mask_geometry(m)
        rec.part_masks = part_class_map(m)
        region = motion_region(m[:, 0])
        rec.persistence_metrics = score(pers, future, region)
        rec.persistence_metrics["trajectory_error"] = per_step_error(
            persistence(rec.gt_geometry), rec.gt_geometry
        )
    else:
        rec.persistence_metrics["trajectory_error"] = np.full(len(future), np.nan)
    rec.particle_source = "proposals" if proposals else "masks"
    base = rec.gt_geometry
    if proposals:
        props = _proposals(np.random.default_rng([seed, index, 1]), m)
        tracks = track(props)
        add_proposal_diagnostics(rec, props, tracks, m if masks else None)
        base = rec.observed_geometry
        if not masks:
            rec.notes.append(NO_TRUTH)
    assert base is not None
    texts = {"correct": text, "shuffled": rec.shuffled_instruction or text, **(probes or {})}
    for i, (label, t) in enumerate(texts.items()):
        pred = _prediction(rng, t, frames, base, 0.01 * (i + 1))
        metrics = score(pred.delivered, future, region)
        metrics["trajectory_error"] = per_step_error(pred.geometry, rec.gt_geometry)
        rec.rollouts[label] = Rollout(label, pred, metrics)
    # The trajectory baselines, as build_record adds them (constant velocity of the context particles,
    # a text-free rollout: here a jittered copy).
    ctx = rec.rollouts["correct"].prediction.geometry
    free = (ctx + rng.normal(0, 0.005, ctx.shape)).astype(np.float32)
    for name, geom in (("constant_velocity", constant_velocity(ctx).astype(np.float32)), ("text_free", free)):
        rec.baselines[name] = geom
        rec.baseline_metrics[name] = {"trajectory_error": per_step_error(geom, rec.gt_geometry)}
    if objects:
        _add_objects(rec, rng)
    return rec


def _add_objects(rec: DiagnosticRecord, rng: np.random.Generator) -> None:
    """Two still objects ("red cube", "blue sphere") and each rollout's prediction of them."""
    t = len(rec.frames)
    rows = np.array([[0.3, 0.7, 0.08, 0.08, 1.5, 1.0], [0.7, 0.75, 0.06, 0.06, 1.4, 1.0]], np.float32)
    rec.object_names = ["red cube", "blue sphere"]
    rec.object_colors = np.array([[220, 30, 30], [30, 70, 230]], np.uint8)
    rec.gt_objects = np.repeat(rows[None], t, axis=0)
    for ro in rec.rollouts.values():
        jitter = rng.normal(0, 0.003, rec.gt_objects.shape).astype(np.float32)
        ro.prediction = dataclasses.replace(ro.prediction, objects=rec.gt_objects + jitter)
