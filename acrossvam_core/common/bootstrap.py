"""Percentile bootstrap confidence intervals over resampling units (clips, or whole counterfactual groups).

Every headline figure of ``acrossvam eval`` is a function of per-window means (a ratio of mean errors,
a mean PSNR difference). :class:`Bootstrap` draws the resampling units with replacement once, as a
``(B, N)`` matrix of window weights (a unit drawn k times weighs k), so the resampled means of any
per-window array are one matrix product and every figure of a protocol shares the same draws.
Windows with the same unit (the clips of one counterfactual group, which share their context frames)
always enter or leave a resample together.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

N_RESAMPLES = 2000
LEVEL = 0.95


@dataclass(frozen=True)
class Bootstrap:
    """Resampling weights ``(B, N)`` over N windows; build with :meth:`over`."""

    weights: np.ndarray

    @classmethod
    def over(cls, units: Sequence[object], n: int = N_RESAMPLES, seed: int = 0) -> Bootstrap:
        """Resample the distinct ``units`` (one per window; equal units move together) ``n`` times."""
        _, inverse = np.unique(np.asarray([str(u) for u in units]), return_inverse=True)
        k = int(inverse.max()) + 1 if len(inverse) else 0
        if k == 0:
            return cls(np.zeros((n, 0)))
        draws = np.random.default_rng(seed).integers(0, k, (n, k))
        flat = (draws + np.arange(n)[:, None] * k).ravel()
        counts = np.bincount(flat, minlength=n * k).reshape(n, k).astype(np.float64)
        return cls(counts[:, inverse])

    def means(self, x: np.ndarray) -> np.ndarray:
        """Per-window values (N,) → their resampled means (B,)."""
        total = self.weights.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (self.weights @ np.asarray(x, np.float64)) / total

    def ci(
        self, stat: Callable[..., np.ndarray], *arrays: np.ndarray, level: float = LEVEL
    ) -> list[float] | None:
        """The percentile interval of ``stat(*resampled means)``; None when no resample defines it."""
        if self.weights.shape[1] == 0:
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            samples = np.asarray(stat(*(self.means(a) for a in arrays)), np.float64)
        return percentile_interval(samples, level)


def percentile_interval(samples: np.ndarray, level: float = LEVEL) -> list[float] | None:
    """``[lo, hi]`` central percentiles of the finite samples, or None if there are none."""
    ok = samples[np.isfinite(samples)]
    if ok.size == 0:
        return None
    a = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(ok, [a, 100.0 - a])
    return [float(lo), float(hi)]


def reduction(model: np.ndarray | float, reference: np.ndarray | float) -> np.ndarray:
    """``100 · (1 − model / reference)``: how much lower the model's mean error is; NaN where the
    reference error is not positive (vectorised; a float in, a 0-d array out)."""
    m, r = np.asarray(model, np.float64), np.asarray(reference, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(r > 0, 100.0 * (1.0 - m / r), np.nan)


def gap(other: np.ndarray | float, correct: np.ndarray | float) -> np.ndarray:
    """``100 · (other / correct − 1)``: the relative error increase of a replaced input; NaN where the
    correct error is not positive (vectorised)."""
    o, c = np.asarray(other, np.float64), np.asarray(correct, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, 100.0 * (o / c - 1.0), np.nan)


def difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a - b
