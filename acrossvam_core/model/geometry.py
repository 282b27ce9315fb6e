"""Particle geometry from part masks (§3.2): the fixed, non-learned half of the codec.

For each frame and part k ∈ (robot, arm, gripper), from the mask ``M_k`` (and depth, where present):

- ``p`` = mask centroid, in [0, 1]² image coordinates (x right, y down);
- ``s`` = extent per axis = √12 · (standard deviation of the pixel coordinates) / image side, which
  equals the side of a uniformly filled box, clamped to ``[MIN_SCALE, 1]``;
- ``q`` = presence = 1 − exp(−area / PRESENCE_AREA) with the visible area in pixels (0 when absent);
- ``d`` = median depth (metres) over the mask where the clip has a depth map. Without depth the
  documented estimate is ``NO_DEPTH_BASE − NO_DEPTH_SLOPE · p_y`` (lower in a third-person image is
  closer to the camera), so ``d`` stays in the same range and ordering sense as real depth.

A part missing in a frame keeps the geometry of the nearest frame where it is visible (its presence
stays 0), or the image centre with ``MIN_SCALE`` if it is never visible, so trajectories have no
jumps to nowhere. Everything is a pure function of the masks, so ids are fixed by construction and
identity alignment is bypassed for mask-derived particles.
"""

from __future__ import annotations

import numpy as np

MIN_SCALE = 1.0 / 64
PRESENCE_AREA = 12.0  # pixels at 128²: q ≈ 0.63 for 12 visible pixels, ≈ 1 beyond ~50
NO_DEPTH_BASE = 2.0
NO_DEPTH_SLOPE = 1.0


def mask_geometry(
    masks: np.ndarray, depth: np.ndarray | None = None, *, part_depth: np.ndarray | None = None
) -> np.ndarray:
    """masks bool (T, K, H, W), depth float (T, H, W) or None → geometry float32 (T, K, 6).

    Columns: ``[px, py, sx, sy, d, q]``. ``part_depth`` (T, K) gives ``d`` per part directly (the
    proposal encoder predicts it); it takes precedence over ``depth``.
    """
    h, w = masks.shape[2:]
    m = masks.astype(np.float64)
    area = m.sum(axis=(2, 3))  # (T, K)
    ys = (np.arange(h, dtype=np.float64) + 0.5) / h
    xs = (np.arange(w, dtype=np.float64) + 0.5) / w
    safe = np.maximum(area, 1.0)
    row, col = m.sum(axis=3), m.sum(axis=2)  # (T, K, H), (T, K, W)
    cy, cx = (row * ys).sum(-1) / safe, (col * xs).sum(-1) / safe
    vy = np.maximum((row * ys**2).sum(-1) / safe - cy**2, 0.0)
    vx = np.maximum((col * xs**2).sum(-1) / safe - cx**2, 0.0)
    sx = np.clip(np.sqrt(12 * vx), MIN_SCALE, 1.0)
    sy = np.clip(np.sqrt(12 * vy), MIN_SCALE, 1.0)
    q = 1.0 - np.exp(-area / PRESENCE_AREA)
    if part_depth is not None:
        d = np.where(area > 0, np.asarray(part_depth, dtype=np.float64), np.nan)
    elif depth is not None:
        d = _median_depth(masks, depth.astype(np.float32))
    else:
        d = NO_DEPTH_BASE - NO_DEPTH_SLOPE * cy
    geom = np.stack([cx, cy, sx, sy, d, q], axis=-1)
    return _fill_missing(geom, area > 0).astype(np.float32)


def context_geometry(masks: np.ndarray, depth: np.ndarray | None, context: int) -> np.ndarray:
    """Geometry (C, K, 6) of the first ``context`` frames from their masks (and depth) alone, so a part
    hidden in the context is never filled in from a future frame (the leakage audit)."""
    return mask_geometry(masks[:context], depth[:context] if depth is not None else None)


def _median_depth(masks: np.ndarray, depth: np.ndarray) -> np.ndarray:
    t, k = masks.shape[:2]
    out = np.zeros((t, k))
    for i in range(t):
        for j in range(k):
            vals = depth[i][masks[i, j]]
            vals = vals[np.isfinite(vals)]
            out[i, j] = float(np.median(vals)) if vals.size else np.nan
    return out


def _fill_missing(geom: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Copy p, s, d from the nearest visible frame of the same part; presence stays as computed."""
    t, k, _ = geom.shape
    out = geom.copy()
    for j in range(k):
        seen = np.flatnonzero(visible[:, j] & np.isfinite(geom[:, j, 4]))
        for i in range(t):
            if visible[i, j] and np.isfinite(geom[i, j, 4]):
                continue
            if seen.size:
                src = seen[np.argmin(np.abs(seen - i))]
                out[i, j, :5] = geom[src, j, :5]
            else:
                out[i, j, :5] = (0.5, 0.5, MIN_SCALE, MIN_SCALE, NO_DEPTH_BASE - NO_DEPTH_SLOPE * 0.5)
    return out
