"""Image and trajectory metrics for future-frame prediction (see docs/metrics.md).

Images are ``uint8`` (scaled by 1/255) or floats in [0, 1], shaped ``(H, W, C)`` for one frame or
``(N, H, W, C)`` for a batch.  Per-frame functions return a ``float`` for one frame and an
``(N,)`` float64 array for a batch.  Convention: every clip-level metric is the mean over the clip's
*future* frames of its per-frame value; a dataset-level metric is the mean over clips.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

__all__ = [
    "DEFAULT_MOTION_RADIUS",
    "PSNR_CAP_DB",
    "SSIM_K1",
    "SSIM_K2",
    "SSIM_SIGMA",
    "SSIM_TRUNCATE",
    "clip_metrics",
    "disk",
    "frame_metrics",
    "frame_scores",
    "mean_over_clips",
    "motion_psnr",
    "motion_region",
    "persistence_baseline",
    "psnr",
    "reduction_pct",
    "ssim",
    "trajectory_error",
]

PSNR_CAP_DB: float = 100.0
"""PSNR ceiling in dB: identical frames (MSE = 0) score exactly this, so means stay finite."""
SSIM_SIGMA: float = 1.5
SSIM_TRUNCATE: float = 3.5  # as scikit-image: radius int(3.5 * 1.5 + 0.5) = 5 -> 11x11 window
SSIM_K1: float = 0.01
SSIM_K2: float = 0.03
DEFAULT_MOTION_RADIUS: int = 4
"""Dilation radius (pixels, Euclidean disk) of the motion region at 128x128."""
_SSIM_CHUNK = 64  # frames per torch batch; bounds memory to ~100 MB at 128x128
_MSE_CHUNK = 32

FloatArray = NDArray[np.float64]
LPIPSFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


# --------------------------------------------------------------------------------------------- helpers
def _as_float(x: ArrayLike) -> FloatArray:
    """uint8 -> [0, 1] float64; other dtypes -> float64 unchanged."""
    a = np.asarray(x)
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    return a.astype(np.float64, copy=False)


def _as_float_torch(x: ArrayLike) -> torch.Tensor:
    """uint8 -> [0, 1] float32 tensor; other dtypes -> float32."""
    a = np.asarray(x)
    t = torch.from_numpy(np.ascontiguousarray(a))
    if a.dtype == np.uint8:
        return t.to(torch.float32) / 255.0
    return t.to(torch.float32)


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> bool:
    """Validate shapes; return True when the input is a batch (N, H, W, C)."""
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt shapes differ: {pred.shape} vs {gt.shape}")
    if pred.ndim not in (3, 4):
        raise ValueError(f"expected (H, W, C) or (N, H, W, C), got shape {pred.shape}")
    return pred.ndim == 4


def _out(values: FloatArray, batched: bool) -> float | FloatArray:
    return values if batched else float(values[0])


def _mse_per_frame(pred: np.ndarray, gt: np.ndarray, region: NDArray[np.bool_] | None = None) -> FloatArray:
    """Per-frame MSE in [0, 1] units of (N, H, W, C) arrays, in float64 chunks (cache friendly)."""
    out = np.empty(pred.shape[0], dtype=np.float64)
    for i in range(0, pred.shape[0], _MSE_CHUNK):
        d = _as_float(pred[i : i + _MSE_CHUNK]) - _as_float(gt[i : i + _MSE_CHUNK])
        if region is not None:
            d = d[:, region, :]
        d = d.reshape(d.shape[0], -1)
        out[i : i + _MSE_CHUNK] = np.einsum("ij,ij->i", d, d) / d.shape[1]
    return out


def _psnr_from_mse(mse: FloatArray, data_range: float) -> FloatArray:
    # Flooring the MSE at R^2 * 10^(-cap/10) caps PSNR at exactly PSNR_CAP_DB (and avoids log(0)).
    floor = data_range**2 * 10.0 ** (-PSNR_CAP_DB / 10.0)
    return 10.0 * np.log10(data_range**2 / np.maximum(mse, floor))


# ------------------------------------------------------------------------------------------------ PSNR
def psnr(pred: ArrayLike, gt: ArrayLike, data_range: float = 1.0) -> float | FloatArray:
    """Per-frame PSNR in dB, ``10 log10(R^2 / MSE)`` with MSE over all pixels and channels.

    uint8 inputs are scaled to [0, 1] first, so ``data_range`` refers to the scaled values.
    Capped at ``PSNR_CAP_DB`` (100 dB; identical frames give exactly 100) so means stay finite.
    """
    p, g = np.asarray(pred), np.asarray(gt)
    batched = _check_pair(p, g)
    if not batched:
        p, g = p[None], g[None]
    return _out(_psnr_from_mse(_mse_per_frame(p, g), data_range), batched)


# ------------------------------------------------------------------------------------------------ SSIM
@lru_cache(maxsize=16)
def _band_matrix(n: int) -> torch.Tensor:
    """(n - 2r, n) matrix applying the 1-D Gaussian (valid region only) along one axis."""
    r = int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / SSIM_SIGMA) ** 2)
    w /= w.sum()
    m = np.zeros((n - 2 * r, n), dtype=np.float64)
    for i in range(n - 2 * r):
        m[i, i : i + 2 * r + 1] = w
    return torch.from_numpy(m).to(torch.float32)


def _ssim_chunk(x: torch.Tensor, y: torch.Tensor, data_range: float) -> torch.Tensor:
    """SSIM of (B, H, W, C) float32 tensors -> (B,) mean over valid region and channels."""
    b, h, w, c = x.shape
    x = x.permute(0, 3, 1, 2).reshape(b * c, h, w)
    y = y.permute(0, 3, 1, 2).reshape(b * c, h, w)
    # Variances are shift invariant; subtracting a per-plane constant before forming second moments
    # removes most float32 cancellation in E[x^2] - E[x]^2 on flat bright regions.
    shift = 0.5 * (x.mean(dim=(1, 2), keepdim=True) + y.mean(dim=(1, 2), keepdim=True))
    xc, yc = x - shift, y - shift
    maps = torch.stack([xc, yc, xc * xc, yc * yc, xc * yc], dim=1)  # (bc, 5, h, w)
    kh, kw = _band_matrix(h), _band_matrix(w)
    # Separable Gaussian as two banded GEMMs (valid region only, like skimage's border crop);
    # far faster on CPU than a depthwise conv2d.
    f = torch.matmul(kh, torch.matmul(maps, kw.T))  # (bc, 5, h - 2r, w - 2r)
    mx, my, exx, eyy, exy = f.unbind(dim=1)
    vx = exx - mx * mx
    vy = eyy - my * my
    vxy = exy - mx * my
    s = shift.view(b * c, 1, 1)
    ux, uy = mx + s, my + s
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2
    smap = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    return smap.mean(dim=(1, 2)).view(b, c).mean(dim=1)


def ssim(pred: ArrayLike, gt: ArrayLike, data_range: float = 1.0) -> float | FloatArray:
    """Per-frame SSIM (Wang et al. 2004), matching scikit-image to ~1e-6.

    Equivalent to ``skimage.metrics.structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1, channel_axis=-1)``: 11x11 Gaussian window (sigma 1.5,
    truncated at 3.5 sigma), K1 = 0.01, K2 = 0.03, SSIM map averaged over the valid region (a border
    of 5 px cropped) per channel, then over channels.  Vectorised in float32 torch on the CPU.
    """
    p, g = np.asarray(pred), np.asarray(gt)
    batched = _check_pair(p, g)
    if not batched:
        p, g = p[None], g[None]
    if min(p.shape[1], p.shape[2]) < 11:
        raise ValueError(f"SSIM needs frames of at least 11x11 pixels, got {p.shape[1:3]}")
    out = np.empty(p.shape[0], dtype=np.float64)
    with torch.inference_mode():
        for i in range(0, p.shape[0], _SSIM_CHUNK):
            sl = slice(i, i + _SSIM_CHUNK)
            out[sl] = _ssim_chunk(_as_float_torch(p[sl]), _as_float_torch(g[sl]), data_range).double().numpy()
    return _out(out, batched)


# ------------------------------------------------------------------------------------------ motion PSNR
def disk(radius: int) -> NDArray[np.bool_]:
    """Euclidean disk structuring element: offsets (dy, dx) with dy^2 + dx^2 <= radius^2."""
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    return (yy * yy + xx * xx) <= radius * radius


def motion_region(masks_robot: ArrayLike, radius: int = DEFAULT_MOTION_RADIUS) -> NDArray[np.bool_]:
    """Union of ground-truth robot masks over all given (context and future) frames, dilated by a disk.

    ``masks_robot``: (T, H, W) bool.  The union is dilated with ``disk(radius)`` (Euclidean, so a
    single pixel grows to 49 pixels at radius 4).  Returns (H, W) bool; all-False for a static clip.
    """
    m = np.asarray(masks_robot, dtype=bool)
    if m.ndim != 3:
        raise ValueError(f"masks_robot must be (T, H, W), got shape {m.shape}")
    union: NDArray[np.bool_] = np.asarray(m.any(axis=0), dtype=bool)
    if radius == 0 or not union.any():
        return union
    return np.asarray(ndimage.binary_dilation(union, structure=disk(radius)), dtype=bool)


def motion_psnr(
    pred: ArrayLike, gt: ArrayLike, region: ArrayLike, data_range: float = 1.0
) -> float | FloatArray | None:
    """PSNR over the pixels inside ``region`` only (MSE averaged over region pixels x channels).

    ``region``: (H, W) bool, shared by all frames of the clip.  Returns None when the region is empty
    (static clip): such clips are excluded from the motion-PSNR mean and counted separately
    (see ``mean_over_clips``), never reported as NaN.  Capped at ``PSNR_CAP_DB`` like ``psnr``.
    """
    p, g = np.asarray(pred), np.asarray(gt)
    batched = _check_pair(p, g)
    r = np.asarray(region, dtype=bool)
    if r.shape != p.shape[-3:-1]:
        raise ValueError(f"region shape {r.shape} does not match frame size {p.shape[-3:-1]}")
    n = int(r.sum())
    if n == 0:
        return None
    if not batched:
        p, g = p[None], g[None]
    return _out(_psnr_from_mse(_mse_per_frame(p, g, r), data_range), batched)


# ------------------------------------------------------------------------------------ trajectory error
def trajectory_error(pred_pos: ArrayLike, gt_pos: ArrayLike, presence: ArrayLike | None = None) -> FloatArray:
    """Per-window mean L2 distance between predicted and ground-truth positions.

    ``pred_pos``, ``gt_pos``: (N, F, K, 2) positions for N windows, F future steps, K slots (units as
    given, e.g. pixels).  ``presence``: optional non-negative weights broadcastable to (N, F, K), e.g.
    (N, F, K) or (N, 1, K); the error is ``sum(w * ||p - g||) / sum(w)`` over steps and slots.  A
    window whose weights sum to 0 has no defined error and yields NaN (documented; drop or count it).
    Returns (N,) float64.
    """
    p = np.asarray(pred_pos, dtype=np.float64)
    g = np.asarray(gt_pos, dtype=np.float64)
    if p.shape != g.shape or p.ndim != 4 or p.shape[-1] != 2:
        raise ValueError(f"expected matching (N, F, K, 2) arrays, got {p.shape} and {g.shape}")
    d = np.linalg.norm(p - g, axis=-1)  # (N, F, K)
    if presence is None:
        return d.mean(axis=(1, 2))
    w = np.broadcast_to(np.asarray(presence, dtype=np.float64), d.shape)
    if (w < 0).any():
        raise ValueError("presence weights must be non-negative")
    den = w.sum(axis=(1, 2))
    num = (w * d).sum(axis=(1, 2))
    out = np.full(d.shape[0], np.nan)
    np.divide(num, den, out=out, where=den > 0)
    return out


def persistence_baseline(last_pos: ArrayLike, n_future: int) -> FloatArray:
    """Persistence prediction: repeat the last context position (N, K, 2) for ``n_future`` steps."""
    last = np.asarray(last_pos, dtype=np.float64)
    return np.repeat(last[:, None], n_future, axis=1)


def reduction_pct(model_err: float, persistence_err: float) -> float:
    """Error reduction vs persistence in percent: ``100 * (1 - model / persistence)``.

    Computed on the *mean* errors (ratio of means).  Positive = better than persistence.
    """
    if not math.isfinite(persistence_err) or persistence_err <= 0:
        raise ValueError(f"persistence error must be finite and > 0, got {persistence_err}")
    return 100.0 * (1.0 - float(model_err) / float(persistence_err))


WORSE_MARGIN = 2  # levels (of 255) per channel: a pixel is worse only by more than rounding noise


def worse_pixel_fraction(pred: ArrayLike, reference: ArrayLike, gt: ArrayLike) -> FloatArray:
    """(F,): per frame, the fraction of pixels where ``pred``'s error is larger than
    ``reference``'s (e.g. persistence) by more than :data:`WORSE_MARGIN` levels, the errors being
    the mean absolute error over the channels; uint8 frames (F, H, W, 3)."""
    g = np.asarray(gt, np.int16)
    err = np.abs(np.asarray(pred, np.int16) - g).mean(axis=-1)
    ref = np.abs(np.asarray(reference, np.int16) - g).mean(axis=-1)
    return (err > ref + WORSE_MARGIN).mean(axis=(1, 2)).astype(np.float64)


# ------------------------------------------------------------------------------------ clip aggregation
def frame_metrics(
    pred: ArrayLike,
    gt: ArrayLike,
    region: ArrayLike | None = None,
    lpips_fn: LPIPSFn | None = None,
) -> dict[str, FloatArray | None]:
    """Per-frame metrics of one clip's future frames ``pred``/``gt`` (F, H, W, 3).

    Keys: ``psnr``, ``ssim`` (always), ``motion_psnr`` (None without a region or with an empty
    one), ``lpips`` (None unless ``lpips_fn``, e.g. ``load_lpips()``, is given).  Values are (F,).
    """
    p, g = np.asarray(pred), np.asarray(gt)
    if p.ndim != 4:
        raise ValueError(f"frame_metrics expects (F, H, W, C) future frames, got shape {p.shape}")
    out: dict[str, FloatArray | None] = {
        "psnr": np.asarray(psnr(p, g)),
        "ssim": np.asarray(ssim(p, g)),
        "motion_psnr": None,
        "lpips": None,
    }
    if region is not None:
        m = motion_psnr(p, g, region)
        out["motion_psnr"] = None if m is None else np.asarray(m)
    if lpips_fn is not None:
        out["lpips"] = np.asarray(lpips_fn(p, g), dtype=np.float64)
    return out


def frame_scores(
    pred: ArrayLike, gt: ArrayLike, region: ArrayLike | None, lpips_fn: LPIPSFn | None
) -> dict[str, FloatArray]:
    """:func:`frame_metrics` with NaN (F,) rows where a metric is undefined (no LPIPS weights, no or an
    empty motion region): the fixed-shape form that per-step tables and recordings store."""
    r = None if region is None or not np.asarray(region).any() else region
    n = len(np.asarray(pred))
    return {
        k: np.full(n, np.nan) if v is None else v for k, v in frame_metrics(pred, gt, r, lpips_fn).items()
    }


def clip_metrics(
    pred: ArrayLike,
    gt: ArrayLike,
    region: ArrayLike | None = None,
    lpips_fn: LPIPSFn | None = None,
) -> dict[str, float | None]:
    """Clip-level metrics: the mean over future frames of each per-frame metric (None stays None)."""
    return {
        k: None if v is None else float(np.mean(v))
        for k, v in frame_metrics(pred, gt, region, lpips_fn).items()
    }


def mean_over_clips(clips: Sequence[Mapping[str, float | None]]) -> dict[str, float | int | None]:
    """Dataset-level means over clips.

    For every key ``k``: ``k`` = mean over clips whose value is not None (None if there is none) and
    ``k + "_n"`` = number of clips averaged; clips with None (e.g. static clips for motion PSNR) are
    thus excluded and counted, ``n_clips - k_n`` of them.  Also ``n_clips``.
    """
    out: dict[str, float | int | None] = {"n_clips": len(clips)}
    keys: list[str] = []
    for c in clips:
        keys.extend(k for k in c if k not in keys)
    for k in keys:
        vals = [float(v) for c in clips if (v := c.get(k)) is not None]
        out[k] = float(np.mean(vals)) if vals else None
        out[f"{k}_n"] = len(vals)
    return out
