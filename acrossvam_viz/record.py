"""The per-clip diagnostic record: core outputs gathered once, then handed to every sink and the panel.

A record holds plain numpy arrays and strings only, so sinks never touch the model, and the same
record written to Rerun and to MCAP carries the same bytes.

Particles come from the clip's masks or, for a clip without masks (or with ``particles="proposals"``),
from the mask-free proposal path (:mod:`acrossvam_core.sources`). On that path the record also keeps
the proposal diagnostics over all T frames, computed after prediction: the raw proposals before
alignment, the tracks after it, each named track's confidence, and identity switches against the
masks where the clip has them.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from acrossvam_core.common.lpips import LPIPSMetric
from acrossvam_core.common.metrics import frame_scores, motion_region
from acrossvam_core.common.windows import per_step_error, persistence, persistence_frames
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES, PART_NAMES
from acrossvam_core.inference import EncodedContext, InferenceSession, Prediction
from acrossvam_core.model.geometry import mask_geometry
from acrossvam_core.model.objects import ObjectInputs, object_masks_onehot
from acrossvam_core.model.tracking import Proposals, Tracks, identity_scores
from acrossvam_core.sources import PARTICLE_SOURCES, resolve_source, source_particles
from acrossvam_viz.names import PERSISTENCE_SERIES

CUTS = 64  # SceneObjects.cut remembers this many rollouts' rows
METRIC_NAMES = ("psnr", "ssim", "lpips", "motion_psnr", "trajectory_error")
LABEL_NAMES = (*PART_NAMES, "none")  # a proposal's label distribution, in this order
NO_MASKS = "no masks: mask-based particles and predictions do not exist for this clip"
NO_TRUTH = (
    "no masks: no ground-truth particles, so trajectory error is n/a (NaN); the proposals and tracks "
    "over all frames are diagnostics, not truth"
)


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

    ``particle_source`` is ``masks``, ``proposals`` or None (no particles). Proposal diagnostics
    (None unless the source is ``proposals``), over all T frames and P proposals per frame:
    ``proposal_geometry`` float32 (T, P, 6) and ``proposal_labels`` float32 (T, P, K + 1) as proposed
    (before alignment); ``track_perms`` int64 (T, P), the proposal index of track i at frame t;
    ``track_parts`` int64 (K,), the track named robot, arm, gripper; ``observed_geometry`` float32
    (T, K, 6) of those named tracks; ``track_confidence`` float32 (T, K), each named track's
    probability of its part. Against the masks, where the clip has them: ``identity_switches``,
    ``identity_matched`` int64 (T, K), the ground-truth part matched to each named track per frame
    (−1: none), ``identity_label_accuracy`` and ``identity_mean_iou``.

    ``part_masks`` uint8 (T, H, W): the ground-truth part masks as one class id per pixel
    (:func:`part_class_map`), or None for a clip without masks.

    ``baselines``: the trajectory baselines that could explain the model's figure, geometry float32
    (T, K, 6) by name (``constant_velocity``; ``text_free`` when the checkpoint has that control),
    rolled out from the same context particles; ``baseline_metrics`` their per-step
    ``trajectory_error`` (F,) by name (NaN without ground truth).

    Objects (clips with object label maps, masks path): ``object_names`` of the N objects seen in the
    context, ``object_colors`` uint8 (N, 3) their mean context colour, ``gt_objects`` float32
    (T, N, 6) their geometry from every frame's label maps; each rollout's ``prediction.objects`` is
    then (T, N, 6) for the same objects.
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
    particle_source: str | None = None
    proposal_geometry: np.ndarray | None = None
    proposal_labels: np.ndarray | None = None
    track_perms: np.ndarray | None = None
    track_parts: np.ndarray | None = None
    observed_geometry: np.ndarray | None = None
    track_confidence: np.ndarray | None = None
    identity_switches: int | None = None
    identity_matched: np.ndarray | None = None
    identity_label_accuracy: float | None = None
    identity_mean_iou: float | None = None
    part_masks: np.ndarray | None = None
    baselines: dict[str, np.ndarray] = field(default_factory=dict)
    baseline_metrics: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    object_names: list[str] = field(default_factory=list)
    object_colors: np.ndarray | None = None
    gt_objects: np.ndarray | None = None

    def metric_series(self) -> dict[str, dict[str, np.ndarray]]:
        """Every per-step metric series: persistence, the trajectory baselines, then each rollout."""
        out = {PERSISTENCE_SERIES: self.persistence_metrics, **self.baseline_metrics}
        return out | {label: ro.metrics for label, ro in self.rollouts.items()}

    @classmethod
    def of_clip(cls, clip: Clip, **fields: Any) -> DiagnosticRecord:
        """A record of ``clip``: its identity, instruction, frames and persistence (x_C in every future
        step); ``fields`` sets the rest (``shuffled_instruction`` defaults to None)."""
        fields.setdefault("shuffled_instruction", None)
        fields.setdefault("gt_geometry", None)
        return cls(clip_id=clip.clip_id, robot=clip.robot, split=clip.split, protocol=clip.protocol,
                   group=clip.group, instruction=clip.instruction, fps=clip.fps, frames=clip.frames,
                   persistence=persistence_frames(clip.frames), **fields)  # fmt: skip

    @property
    def context(self) -> np.ndarray:
        return self.frames[:CONTEXT_FRAMES]

    @property
    def future(self) -> np.ndarray:
        return self.frames[CONTEXT_FRAMES:]

    @property
    def has_masks(self) -> bool:
        """Ground-truth particles exist (the clip has masks)."""
        return self.gt_geometry is not None

    @property
    def has_particles(self) -> bool:
        """Any particles: from the masks, or from proposals (observed tracks or rolled out)."""
        return self.has_masks or self.observed_geometry is not None or bool(self.rollouts)

    @property
    def has_proposals(self) -> bool:
        """The proposal diagnostics are present (see the class docstring)."""
        return self.proposal_geometry is not None


def part_class_map(masks: np.ndarray) -> np.ndarray:
    """bool (T, K, H, W) part masks → uint8 (T, H, W) class ids: 0 background, k + 1 for part k
    (:data:`~acrossvam_viz.names.PART_CLASS_IDS`); a later part wins where parts overlap, so the arm and
    gripper show inside the whole robot's mask."""
    out = np.zeros((masks.shape[0], *masks.shape[2:]), np.uint8)
    for k in range(masks.shape[1]):
        out[np.asarray(masks[:, k], bool)] = k + 1
    return out


def switches_so_far(matched: np.ndarray) -> np.ndarray:
    """``identity_matched`` (T, K) → (T,) int64: identity switches up to each frame; the last entry is
    :attr:`IdentityScores.switches` (a track's matched part changing between frames where it is matched)."""
    last = np.full(matched.shape[1], -1)
    total, out = 0, np.zeros(len(matched), np.int64)
    for t, row in enumerate(matched):
        seen = row >= 0
        total += int((seen & (last >= 0) & (row != last)).sum())
        last = np.where(seen, row, last)
        out[t] = total
    return out


def proposal_caption(labels: np.ndarray, index: int) -> str:
    """``#2 gripper 0.71``: a raw proposal's index and its most likely label (K + 1,) with probability."""
    j = int(np.argmax(labels))
    return f"#{index} {LABEL_NAMES[j]} {float(labels[j]):.2f}"


def track_caption(track: int, proposal: int, parts: np.ndarray) -> str:
    """``track 1 = arm (#4)``: a track, the part it is named (if any) and the proposal it holds."""
    named = [PART_NAMES[k] for k in range(len(parts)) if int(parts[k]) == track]
    return f"track {track}" + (f" = {named[0]}" if named else "") + f" (#{proposal})"


def add_proposal_diagnostics(
    rec: DiagnosticRecord, proposals: Proposals, tracks: Tracks, gt_masks: np.ndarray | None
) -> None:
    """Store a clip's proposals (T frames) and their tracks in ``rec``; score identity against
    ``gt_masks`` bool (T, K, H, W) where given. Dtypes are fixed here, so sinks and replay agree."""
    rec.proposal_geometry = np.asarray(proposals.geometry, np.float32)
    rec.proposal_labels = np.asarray(proposals.labels, np.float32)
    rec.track_perms = np.asarray(tracks.perms, np.int64)
    rec.track_parts = np.asarray(tracks.parts, np.int64)
    rec.observed_geometry = np.asarray(tracks.geometry, np.float32)
    rec.track_confidence = np.asarray(tracks.confidence, np.float32)
    if gt_masks is None:
        return
    scores = identity_scores(tracks.masks, gt_masks)
    rec.identity_switches = int(scores.switches)
    rec.identity_matched = np.asarray(scores.matched, np.int64)
    rec.identity_label_accuracy = float(scores.label_accuracy)
    rec.identity_mean_iou = float(scores.mean_iou)
    rec.notes.append(
        f"identity against the masks over {len(gt_masks)} frames: {rec.identity_switches} switch(es), "
        f"label accuracy {rec.identity_label_accuracy:.2f}, mean IoU {rec.identity_mean_iou:.2f}"
    )


@dataclass(frozen=True, eq=False)
class SceneObjects:
    """The objects seen in a clip's context, as every view draws them (Rerun, MCAP, the panel):
    ``names`` of the N seen objects, ``colors`` uint8 (N, 3) their mean context colour, ``truth``
    float32 (T, N, 6) their geometry from every frame's label maps (read after prediction only) and
    ``slots`` int64 (N,) their indices among the context's M object slots."""

    names: tuple[str, ...]
    colors: np.ndarray
    truth: np.ndarray
    slots: np.ndarray
    _cuts: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @classmethod
    def of(cls, clip: Clip, objects: ObjectInputs, names: Sequence[str]) -> SceneObjects | None:
        """The seen objects of ``clip`` (maybe none) from its context's object slots
        (``EncodedContext.objects`` / ``object_names``, or
        :func:`~acrossvam_core.inference.context_objects`); None for a clip without label maps."""
        if clip.object_masks is None:
            return None
        seen = np.flatnonzero(objects.valid[0].cpu().numpy())
        colors = (objects.appearance[0, seen, :3].cpu().numpy() * 255).round().astype(np.uint8)
        labels = object_masks_onehot(clip.object_masks, objects.geometry.shape[2])
        truth = mask_geometry(labels, clip.depth)[:, seen]
        return cls(tuple(names[int(i)] for i in seen), colors, truth, seen.astype(np.int64))

    def cut(self, objects: np.ndarray | None) -> np.ndarray | None:
        """A rollout's object rows (T, M, 6) → those of the seen objects (T, N, 6); None stays None.
        The same rows give the very same array (remembered for the last :data:`CUTS` rollouts), so a
        view that skips an array it already shows skips a cached prediction's objects too."""
        if objects is None:
            return None
        with self._lock:
            hit = self._cuts.get(id(objects))
            if hit is not None and hit[0] is objects:
                return hit[1]
            while len(self._cuts) >= CUTS:
                self._cuts.pop(next(iter(self._cuts)))
            rows = objects[:, self.slots]
            self._cuts[id(objects)] = (objects, rows)
            return rows


def add_objects(
    rec: DiagnosticRecord, clip: Clip, ctx: EncodedContext, preds: list[Prediction]
) -> list[Prediction]:
    """The objects seen in the context: names, colours, ground truth from every frame's label maps
    (read after prediction), and each prediction's object rows cut to those objects."""
    assert ctx.objects is not None and clip.object_masks is not None
    seen = SceneObjects.of(clip, ctx.objects, ctx.object_names)
    assert seen is not None
    rec.object_names, rec.object_colors, rec.gt_objects = list(seen.names), seen.colors, seen.truth
    return [p if p.objects is None else dataclasses.replace(p, objects=seen.cut(p.objects)) for p in preds]


def record_source(session: InferenceSession | None, clip: Clip, particles: str = "auto") -> str | None:
    """The particle source of a clip's record, or None when it has none: a clip without masks under
    ``masks``, or under ``auto`` with a checkpoint that has no proposal encoder. ``proposals``
    without a proposal encoder is an error (:func:`~acrossvam_core.sources.resolve_source`)."""
    if particles not in PARTICLE_SOURCES:
        raise ValueError(f"particles must be one of {', '.join(PARTICLE_SOURCES)}, got {particles!r}")
    if clip.masks is None and particles == "masks":
        return None
    if session is None:
        raise ValueError(f"clip {clip.clip_id}: particles {particles!r} needs an inference session")
    if clip.masks is None and particles == "auto" and session.model.proposals is None:
        return None
    return resolve_source(session.model, clip, particles)


def build_record(
    session: InferenceSession,
    clip: Clip,
    *,
    shuffled_instruction: str | None,
    extra_texts: dict[str, str] | None = None,
    lpips: LPIPSMetric | None = None,
    particles: str = "auto",
) -> DiagnosticRecord:
    """Encode a clip, roll out the correct (and shuffled, and any extra) text, and score every step.

    ``particles`` (``auto``, ``masks``, ``proposals``) picks where the context particles come from;
    see :func:`record_source` for a clip that gets none. Future frames and masks are read here only
    to score, to show ground truth and for the proposal diagnostics, after prediction.
    """
    c = CONTEXT_FRAMES
    frames = clip.frames
    future = frames[c:]
    rec = DiagnosticRecord.of_clip(
        clip,
        shuffled_instruction=shuffled_instruction,
        lpips_backbone=lpips.backbone if lpips is not None else None,
    )
    pers = rec.persistence
    if not clip.instruction.strip():
        rec.notes.append("empty instruction (kept as recorded)")
    region = motion_region(clip.masks[:, 0]) if clip.masks is not None else None
    rec.persistence_metrics = frame_scores(pers, future, region, lpips)
    source = record_source(session, clip, particles)
    if source is None:
        why = (
            "--particles masks; the mask-free path runs with auto or proposals"
            if particles == "masks"
            else "and the checkpoint has no proposal encoder for the mask-free path"
        )
        rec.notes.append(f"{NO_MASKS} ({why})")
        return rec
    rec.particle_source = source
    if clip.masks is not None:
        rec.gt_geometry = mask_geometry(clip.masks, clip.depth)
        rec.part_masks = part_class_map(clip.masks)
    gt = rec.gt_geometry
    rec.persistence_metrics["trajectory_error"] = (
        per_step_error(persistence(gt), gt) if gt is not None else np.full(len(future), np.nan)
    )
    ctx = session.encode(clip, source)
    if source == "proposals":
        rec.notes.append(ctx.sourced.note if ctx.sourced is not None else "particles from proposals")
        if rec.gt_geometry is None:
            rec.notes.append(NO_TRUTH)
    texts = {"correct": clip.instruction}
    if shuffled_instruction is not None:
        texts["shuffled"] = shuffled_instruction
    texts.update(extra_texts or {})
    preds = session.predict(list(texts.values()))
    if ctx.objects is not None:
        preds = add_objects(rec, clip, ctx, preds)
    for (label, _), pred in zip(texts.items(), preds, strict=True):
        m = frame_scores(pred.delivered, future, region, lpips)
        m["trajectory_error"] = per_step_error(pred.geometry, rec.gt_geometry)
        rec.rollouts[label] = Rollout(label, pred, m)
    for name, geom in session.baselines().items():
        rec.baselines[name] = geom
        rec.baseline_metrics[name] = {"trajectory_error": per_step_error(geom, rec.gt_geometry)}
    if source == "proposals":  # after prediction: every frame may be read now
        with torch.inference_mode():
            whole = source_particles(session.model, clip, frames.shape[0], "proposals")
        assert whole.proposals is not None and whole.tracks is not None
        add_proposal_diagnostics(rec, whole.proposals, whole.tracks, clip.masks)
    return rec
