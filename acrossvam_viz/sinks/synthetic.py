"""Deterministic synthetic diagnostic records: sink tests, crash tests and benchmarks without a model.

A record is built from three moving discs (robot, arm, gripper) on a textured background; masks give
the ground-truth geometry exactly as for real data; "predictions" are perturbed copies, scored with
the real metric functions. Same ``seed`` and ``index``, same bytes.
"""

from __future__ import annotations

import numpy as np

from acrossvam_core.data.format import CONTEXT_FRAMES, WINDOW
from acrossvam_core.eval.metrics import motion_psnr, motion_region, psnr
from acrossvam_core.inference import Prediction
from acrossvam_core.model.geometry import mask_geometry
from acrossvam_viz.record import DiagnosticRecord, Rollout, frame_metrics, trajectory_error

SIZE = 128
INSTRUCTIONS = ("move the gripper left", "move the gripper right", "lift the arm", "push the block forward",
                "close the gripper", "wave the arm")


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


def _prediction(rng: np.random.Generator, text: str, frames: np.ndarray, geom: np.ndarray,
                noise: float) -> Prediction:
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
    return Prediction(instruction=text, geometry=g, delivered=rgb(6), raw=rgb(12), fixed_alpha=rgb(8),
                      proposal=rgb(20), mask=mask, alpha=alpha, persistence=frames[CONTEXT_FRAMES - 1].copy())


def _cheap_metrics(pred: np.ndarray, gt: np.ndarray, region: np.ndarray | None) -> dict[str, np.ndarray]:
    """Real PSNR and motion PSNR; SSIM replaced by 1 − mean |error| (the real SSIM costs ~0.3 s a clip)."""
    out = {"psnr": np.asarray(psnr(pred, gt), np.float64)}
    out["ssim"] = 1.0 - np.abs(pred.astype(np.float64) - gt).mean(axis=(1, 2, 3)) / 255.0
    out["lpips"] = np.full(len(pred), np.nan)
    mp = motion_psnr(pred, gt, region) if region is not None and region.any() else None
    out["motion_psnr"] = np.asarray(mp, np.float64) if mp is not None else np.full(len(pred), np.nan)
    return out


def synthetic_record(index: int = 0, *, seed: int = 0, masks: bool = True, size: int = SIZE,
                     probes: dict[str, str] | None = None, real_metrics: bool = False) -> DiagnosticRecord:
    """One clip's record; ``masks=False`` gives a DROID-like clip (frames, persistence, instruction only).

    ``real_metrics`` scores with :func:`~acrossvam_viz.record.frame_metrics` (real SSIM, slower).
    """
    score = (lambda p, g, r: frame_metrics(p, g, r, None)) if real_metrics else _cheap_metrics
    rng = np.random.default_rng([seed, index])
    frames, m = _scene(rng, WINDOW, size)
    c = CONTEXT_FRAMES
    future = frames[c:]
    pers = np.repeat(frames[c - 1:c], len(future), axis=0)
    text = INSTRUCTIONS[index % len(INSTRUCTIONS)]
    rec = DiagnosticRecord(
        clip_id=f"synth-{seed}-{index:04d}", robot=("panda", "ur5e", "xarm7")[index % 3], split="test",
        protocol="standard", group=None, instruction=text,
        shuffled_instruction=INSTRUCTIONS[(index + 1) % len(INSTRUCTIONS)] if masks else None,
        fps=20.0 / 3, frames=frames, gt_geometry=None, persistence=pers)
    rec.persistence_metrics = score(pers, future, None)
    if not masks:
        rec.notes.append("no masks: mask-based particles and predictions do not exist for this clip")
        return rec
    rec.gt_geometry = mask_geometry(m)
    region = motion_region(m[:, 0])
    rec.persistence_metrics = score(pers, future, region)
    still = np.concatenate([rec.gt_geometry[:c], np.repeat(rec.gt_geometry[c - 1:c], len(future), 0)])
    rec.persistence_metrics["trajectory_error"] = trajectory_error(still, rec.gt_geometry)
    texts = {"correct": text, "shuffled": rec.shuffled_instruction or text, **(probes or {})}
    for i, (label, t) in enumerate(texts.items()):
        pred = _prediction(rng, t, frames, rec.gt_geometry, 0.01 * (i + 1))
        metrics = score(pred.delivered, future, region)
        metrics["trajectory_error"] = trajectory_error(pred.geometry, rec.gt_geometry)
        rec.rollouts[label] = Rollout(label, pred, metrics)
    return rec
