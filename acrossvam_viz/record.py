"""The per-clip diagnostic record: core outputs gathered once, then handed to every sink and the panel.

A record holds plain numpy arrays and strings only, so sinks never touch the model, and the same
record written to Rerun and to MCAP carries the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_core.eval.lpips import LPIPSMetric
from acrossvam_core.eval.metrics import motion_psnr, motion_region, psnr, ssim
from acrossvam_core.inference import InferenceSession, Prediction
from acrossvam_core.model.geometry import mask_geometry

METRIC_NAMES = ("psnr", "ssim", "lpips", "motion_psnr", "trajectory_error")


@dataclass
class Rollout:
    """One text's rollout of a clip: the prediction plus per-future-step metrics (F,) (NaN = n/a)."""

    label: str  # "correct", "shuffled", "edited", ...
    prediction: Prediction
    metrics: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class DiagnosticRecord:
    """Everything a user browses for one clip.

    ``frames`` uint8 (T, H, W, 3): context then ground-truth future; ``gt_geometry`` (T, K, 6) from the
    masks or None; ``persistence`` uint8 (F, H, W, 3); ``rollouts`` by label; ``persistence_metrics``
    per future step; ``notes`` says what is missing and why (e.g. a clip without masks).
    """

    clip_id: str
    robot: str
    split: str
    protocol: str
    group: str | None
    instruction: str
    shuffled_instruction: str | None
    fps: float
    frames: np.ndarray
    gt_geometry: np.ndarray | None
    persistence: np.ndarray
    rollouts: dict[str, Rollout] = field(default_factory=dict)
    persistence_metrics: dict[str, np.ndarray] = field(default_factory=dict)
    lpips_backbone: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def context(self) -> np.ndarray:
        return self.frames[:CONTEXT_FRAMES]

    @property
    def future(self) -> np.ndarray:
        return self.frames[CONTEXT_FRAMES:]

    @property
    def has_particles(self) -> bool:
        return self.gt_geometry is not None


def frame_metrics(
    pred: np.ndarray, gt: np.ndarray, region: np.ndarray | None, lpips: LPIPSMetric | None
) -> dict[str, np.ndarray]:
    """Per-frame PSNR, SSIM, LPIPS (NaN without real weights) and motion PSNR (NaN on a static clip)."""
    out = {"psnr": np.asarray(psnr(pred, gt), np.float64), "ssim": np.asarray(ssim(pred, gt), np.float64)}
    out["lpips"] = lpips(pred, gt) if lpips is not None else np.full(len(pred), np.nan)
    mp = motion_psnr(pred, gt, region) if region is not None and region.any() else None
    out["motion_psnr"] = np.asarray(mp, np.float64) if mp is not None else np.full(len(pred), np.nan)
    return out


def trajectory_error(pred_geometry: np.ndarray, gt_geometry: np.ndarray) -> np.ndarray:
    """(T, K, 6) each → (F,) mean position error over slots per future step."""
    c = CONTEXT_FRAMES
    return np.linalg.norm(pred_geometry[c:, :, :2] - gt_geometry[c:, :, :2], axis=-1).mean(axis=1)


def build_record(
    session: InferenceSession,
    clip: Clip,
    *,
    shuffled_instruction: str | None,
    extra_texts: dict[str, str] | None = None,
    lpips: LPIPSMetric | None = None,
) -> DiagnosticRecord:
    """Encode a clip, roll out the correct (and shuffled, and any extra) text, and score every step.

    Future frames and masks are read here only to score and to show ground truth, after prediction.
    """
    c = CONTEXT_FRAMES
    frames = clip.frames
    future = frames[c:]
    pers = np.repeat(frames[c - 1 : c], len(future), axis=0)
    rec = DiagnosticRecord(
        clip_id=clip.clip_id,
        robot=clip.robot,
        split=clip.split,
        protocol=clip.protocol,
        group=clip.group,
        instruction=clip.instruction,
        shuffled_instruction=shuffled_instruction,
        fps=clip.fps,
        frames=frames,
        gt_geometry=None,
        persistence=pers,
        lpips_backbone=lpips.backbone if lpips is not None else None,
    )
    if not clip.instruction.strip():
        rec.notes.append("empty instruction (kept as recorded)")
    region = motion_region(clip.masks[:, 0]) if clip.masks is not None else None
    rec.persistence_metrics = frame_metrics(pers, future, region, lpips)
    if clip.masks is None:
        rec.notes.append("no masks: mask-based particles and predictions do not exist for this clip")
        return rec
    rec.gt_geometry = mask_geometry(clip.masks, clip.depth)
    rec.persistence_metrics["trajectory_error"] = trajectory_error(
        np.concatenate([rec.gt_geometry[:c], np.repeat(rec.gt_geometry[c - 1 : c], len(future), 0)]),
        rec.gt_geometry,
    )
    session.encode(clip)
    texts = {"correct": clip.instruction}
    if shuffled_instruction is not None:
        texts["shuffled"] = shuffled_instruction
    texts.update(extra_texts or {})
    preds = session.predict(list(texts.values()))
    for (label, _), pred in zip(texts.items(), preds, strict=True):
        m = frame_metrics(pred.delivered, future, region, lpips)
        m["trajectory_error"] = trajectory_error(pred.geometry, rec.gt_geometry)
        rec.rollouts[label] = Rollout(label, pred, m)
    return rec
