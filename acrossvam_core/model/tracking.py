"""Tracking unordered proposals into robot, arm and gripper particles, and scoring identity.

Three steps, all permutation-equivariant in the proposals of each frame:

1. *link*: the paper's alignment cost (:func:`~acrossvam_core.model.alignment.alignment_cost`:
   scale-normalised displacement + appearance cosine) and Hungarian matching chain frame t's
   proposals to frame t−1's, giving ``P`` identity-consistent tracks;
2. *name*: a second Hungarian matching assigns tracks to the parts. A track's cost for part k is
   its mean −log p(k) over the frames (the label score) plus ``λ · (1 − cos)`` between its mean
   codec appearance and part k's appearance prototype;
3. the three named tracks' binarised masks give geometry through the same
   :func:`~acrossvam_core.model.geometry.mask_geometry` as ground-truth masks, with the proposals'
   predicted depth.

:func:`identity_scores` compares tracks with ground-truth masks: per frame, tracks are matched to
parts by mask IoU (Hungarian); an identity switch is a track whose matched part changes between
two frames where it is matched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from acrossvam_core.model.alignment import AlignmentConfig, sequence_permutations
from acrossvam_core.model.geometry import mask_geometry
from acrossvam_core.model.particles import K

EPS = 1e-6
MASK_THRESHOLD = 0.5
MIN_IOU = 0.1  # below this a track counts as unmatched in a frame


@dataclass(frozen=True)
class Proposals:
    """One clip's unordered proposals: ``masks`` float (T, P, H, W) in [0, 1], ``labels`` float
    (T, P, K + 1) probabilities over (robot, arm, gripper, none), ``depth`` (T, P), ``geometry``
    (T, P, 6) of the binarised masks and ``appearance`` (T, P, A) from the codec, or None."""

    masks: np.ndarray
    labels: np.ndarray
    depth: np.ndarray
    geometry: np.ndarray
    appearance: np.ndarray | None = None

    def first(self, n: int) -> Proposals:
        """The proposals of the first ``n`` frames."""
        app = None if self.appearance is None else self.appearance[:n]
        return Proposals(self.masks[:n], self.labels[:n], self.depth[:n], self.geometry[:n], app)

    def permuted(self, perms: np.ndarray) -> Proposals:
        """Reorder each frame's proposals: ``out[t] = self[t, perms[t]]``."""
        t = np.arange(perms.shape[0])[:, None]
        return Proposals(
            self.masks[t, perms],
            self.labels[t, perms],
            self.depth[t, perms],
            self.geometry[t, perms],
            None if self.appearance is None else self.appearance[t, perms],
        )


@dataclass(frozen=True)
class Tracks:
    """Proposals linked and named. ``perms`` (T, P): proposal index of track i at frame t;
    ``parts`` (K,): the track of robot, arm, gripper; ``masks`` bool (T, K, H, W) and ``geometry``
    (T, K, 6) of the named tracks; ``confidence`` (T, K): each named track's probability of its
    part per frame; ``cost`` (P, K): the naming cost."""

    perms: np.ndarray
    parts: np.ndarray
    masks: np.ndarray
    geometry: np.ndarray
    confidence: np.ndarray
    cost: np.ndarray

    def proposal_index(self) -> np.ndarray:
        """(T, K): which proposal of each frame became robot, arm and gripper."""
        return self.perms[:, self.parts]


def proposal_geometry(masks: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(T, P, H, W) probabilities and (T, P) depth → (T, P, 6) geometry of the binarised masks."""
    return mask_geometry(masks >= MASK_THRESHOLD, part_depth=depth)


def track(
    proposals: Proposals,
    prototypes: np.ndarray | None = None,
    *,
    alignment: AlignmentConfig | None = None,
    lambda_proto: float = 0.5,
) -> Tracks:
    """Link (with the ``alignment`` cost, the checkpoint's config), name and measure the named
    tracks of one clip's proposals."""
    a = alignment or AlignmentConfig()
    perms = sequence_permutations(
        proposals.geometry, proposals.appearance, lambda_p=a.lambda_p, lambda_a=a.lambda_a
    )
    linked = proposals.permuted(perms)
    weight = linked.geometry[..., 5] + EPS  # presence of the binarised mask
    logp = np.log(linked.labels[..., :K] + EPS)  # (T, P, K)
    cost = -(weight[..., None] * logp).sum(0) / weight.sum(0)[:, None]
    if prototypes is not None and linked.appearance is not None and lambda_proto > 0:
        app = (weight[..., None] * linked.appearance).sum(0) / weight.sum(0)[:, None]
        a = app / (np.linalg.norm(app, axis=-1, keepdims=True) + EPS)
        p = prototypes / (np.linalg.norm(prototypes, axis=-1, keepdims=True) + EPS)
        cost = cost + lambda_proto * (1 - a @ p.T)
    rows, cols = linear_sum_assignment(cost)
    parts = np.empty(K, dtype=np.int64)
    parts[cols] = rows
    masks = linked.masks[:, parts] >= MASK_THRESHOLD
    geometry = mask_geometry(masks, part_depth=linked.depth[:, parts])
    confidence = np.take_along_axis(linked.labels[:, parts], np.arange(K)[None, :, None], -1)[..., 0]
    return Tracks(perms, parts, masks, geometry, confidence.astype(np.float32), cost)


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, H, W) and (K', H, W) bool → (K, K') IoU."""
    fa, fb = a.reshape(len(a), -1).astype(np.float64), b.reshape(len(b), -1).astype(np.float64)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


@dataclass(frozen=True)
class IdentityScores:
    """Against ground truth: ``switches`` (identity changes of any named track), ``label_accuracy``
    (share of matched track-frames whose part is the track's name), ``mean_iou`` of each named
    track with its own part's mask over the frames where that part is visible, and ``matched`` per
    frame and track: the ground-truth part (−1: none)."""

    switches: int
    label_accuracy: float
    mean_iou: float
    matched: np.ndarray


def identity_scores(track_masks: np.ndarray, gt_masks: np.ndarray) -> IdentityScores:
    """track_masks, gt_masks bool (T, K, H, W) → :class:`IdentityScores`."""
    n_t = track_masks.shape[0]
    matched = np.full((n_t, K), -1, dtype=np.int64)
    own = []
    for t in range(n_t):
        iou = _iou(track_masks[t], gt_masks[t])
        rows, cols = linear_sum_assignment(-iou)
        for r, c in zip(rows, cols, strict=True):
            if iou[r, c] >= MIN_IOU:
                matched[t, r] = c
        for k in range(K):
            if gt_masks[t, k].any():
                own.append(iou[k, k])
    switches = 0
    for k in range(K):
        seq = matched[:, k][matched[:, k] >= 0]
        switches += int((seq[1:] != seq[:-1]).sum())
    hit = matched >= 0
    acc = float((matched[hit] == np.nonzero(hit)[1]).mean()) if hit.any() else 0.0
    return IdentityScores(switches, acc, float(np.mean(own)) if own else 0.0, matched)
