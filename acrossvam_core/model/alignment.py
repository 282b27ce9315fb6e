"""Identity alignment of unordered particle proposals (paper §3.2).

For adjacent frames the cost between track ``i`` (frame t-1) and proposal ``j`` (frame t) is

    C_ij = λp · ‖p̄ᵢ − p̄ⱼ‖₂ + λa · (1 − cos(aᵢ, aⱼ))

and the permutation minimising ``Σᵢ C_{i,π(i)}`` comes from Hungarian matching
(``scipy.optimize.linear_sum_assignment``).

Scale normalisation (the bar): the displacement of a pair is divided, per axis, by the pair's mean
extent, ``p̄ᵢ − p̄ⱼ = (pᵢ − pⱼ) / (½(sᵢ + sⱼ) + eps)``; the position term therefore counts the
displacement in particle sizes, so a small gripper that moves a little costs as much as a large
robot that moves proportionally more. Without appearance the appearance term is zero.

In the offline particle cache (from clips with part masks) the fixed part ids already define
identities; ``fixed_ids=True`` then makes alignment the identity (matching is kept for
proposal-based inference).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from acrossvam_core.errors import ConfigError
from acrossvam_core.model.particles import POS, SCALE, Particles

EPS = 1e-6


@dataclass(frozen=True)
class AlignmentConfig:
    """Identity alignment (§3.2): ``C_ij = λp‖p̄ᵢ−p̄ⱼ‖ + λa(1−cos(aᵢ,aⱼ))``, the cost with which the
    mask-free path links proposals into tracks (:func:`acrossvam_core.model.tracking.track`). Mask
    particles need none: a clip's part masks fix their identities."""

    lambda_p: float = 1.0
    lambda_a: float = 1.0

    def __post_init__(self) -> None:
        if self.lambda_p < 0 or self.lambda_a < 0:
            raise ConfigError("alignment lambdas must be >= 0")
        if self.lambda_p + self.lambda_a <= 0:
            raise ConfigError("alignment needs lambda_p + lambda_a > 0")


def _np(x: np.ndarray | torch.Tensor | None) -> np.ndarray | None:
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def alignment_cost(
    prev_pos: np.ndarray | torch.Tensor,
    prev_scale: np.ndarray | torch.Tensor,
    prev_app: np.ndarray | torch.Tensor | None,
    cur_pos: np.ndarray | torch.Tensor,
    cur_scale: np.ndarray | torch.Tensor,
    cur_app: np.ndarray | torch.Tensor | None,
    lambda_p: float = 1.0,
    lambda_a: float = 1.0,
) -> np.ndarray:
    """Cost matrix ``(K, K')`` between ``K`` tracks of frame t-1 and ``K'`` proposals of frame t.

    ``*_pos``, ``*_scale``: ``(K, 2)``; ``*_app``: ``(K, A)`` or None (then the appearance term is 0).
    """
    pp, ps, cp, cs = (_np(v) for v in (prev_pos, prev_scale, cur_pos, cur_scale))
    assert pp is not None and ps is not None and cp is not None and cs is not None
    for name, arr in (("prev_pos", pp), ("prev_scale", ps), ("cur_pos", cp), ("cur_scale", cs)):
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"{name} must be (K, 2), got {arr.shape}")
    if pp.shape != ps.shape or cp.shape != cs.shape:
        raise ValueError("positions and scales must have the same shape per frame")
    mean_scale = 0.5 * (np.abs(ps)[:, None, :] + np.abs(cs)[None, :, :]) + EPS  # (K, K', 2)
    disp = (pp[:, None, :] - cp[None, :, :]) / mean_scale
    cost = lambda_p * np.linalg.norm(disp, axis=-1)
    pa, ca = _np(prev_app), _np(cur_app)
    if pa is not None and ca is not None and lambda_a != 0:
        if pa.ndim != 2 or ca.ndim != 2 or pa.shape[1] != ca.shape[1]:
            raise ValueError(f"appearances must be (K, A) with equal A, got {pa.shape} and {ca.shape}")
        if pa.shape[0] != pp.shape[0] or ca.shape[0] != cp.shape[0]:
            raise ValueError("appearance and position counts differ")
        na = pa / (np.linalg.norm(pa, axis=-1, keepdims=True) + EPS)
        nc = ca / (np.linalg.norm(ca, axis=-1, keepdims=True) + EPS)
        cost = cost + lambda_a * (1.0 - na @ nc.T)
    return cost


def match(cost: np.ndarray) -> np.ndarray:
    """Hungarian matching of a square ``(K, K)`` cost: ``perm`` with ``perm[i]`` = proposal of track ``i``.

    ``cur[perm]`` reorders the current proposals into track order.
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 2 or cost.shape[0] != cost.shape[1]:
        raise ValueError(f"match needs a square cost matrix, got {cost.shape}")
    if not np.isfinite(cost).all():
        raise ValueError("cost matrix has non-finite entries")
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(cost.shape[0], dtype=np.int64)
    perm[rows] = cols
    return perm


def sequence_permutations(
    geometry: np.ndarray | torch.Tensor,
    appearance: np.ndarray | torch.Tensor | None = None,
    *,
    lambda_p: float = 1.0,
    lambda_a: float = 1.0,
    fixed_ids: bool = False,
) -> np.ndarray:
    """Per-frame permutations ``(T, K)`` linking ``geometry: (T, K, 6)`` proposals into tracks.

    Frame 0 defines the track order (``perms[0]`` is the identity); frame t is matched against the
    already aligned frame t-1. ``fixed_ids`` returns identities without matching.
    """
    g = _np(geometry)
    assert g is not None
    if g.ndim != 3 or g.shape[-1] < 4:
        raise ValueError(f"geometry must be (T, K, 6), got {g.shape}")
    n_t, n_k = g.shape[:2]
    perms = np.tile(np.arange(n_k, dtype=np.int64), (n_t, 1))
    if fixed_ids or n_t == 0:
        return perms
    a = _np(appearance)
    if a is not None and a.shape[:2] != (n_t, n_k):
        raise ValueError(f"appearance must be (T, K, A) matching geometry, got {a.shape}")
    prev_geo = g[0]
    prev_app = None if a is None else a[0]
    for t in range(1, n_t):
        cur_app = None if a is None else a[t]
        cost = alignment_cost(
            prev_geo[:, POS],
            prev_geo[:, SCALE],
            prev_app,
            g[t][:, POS],
            g[t][:, SCALE],
            cur_app,
            lambda_p,
            lambda_a,
        )
        perms[t] = match(cost)
        prev_geo = g[t][perms[t]]
        prev_app = None if cur_app is None else cur_app[perms[t]]
    return perms


def _apply(x: np.ndarray | torch.Tensor, perms: np.ndarray) -> np.ndarray | torch.Tensor:
    """``x: (T, K, ...)`` reordered per frame: ``out[t] = x[t, perms[t]]``."""
    t_idx = np.arange(perms.shape[0])[:, None]
    if isinstance(x, torch.Tensor):
        return x[torch.as_tensor(t_idx, device=x.device), torch.as_tensor(perms, device=x.device)]
    return np.asarray(x)[t_idx, perms]


def align_sequence(
    geometry: np.ndarray | torch.Tensor,
    appearance: np.ndarray | torch.Tensor | None = None,
    *,
    lambda_p: float = 1.0,
    lambda_a: float = 1.0,
    fixed_ids: bool = False,
) -> tuple[np.ndarray | torch.Tensor, np.ndarray | torch.Tensor | None, np.ndarray]:
    """Link unordered proposals ``geometry: (T, K, 6)`` (+ ``appearance: (T, K, A)``) into tracks.

    Returns ``(geometry, appearance, perms)`` permuted into identity-consistent order (same array
    type as the input) and the ``(T, K)`` permutations used. ``fixed_ids`` is the identity bypass.
    """
    perms = sequence_permutations(
        geometry, appearance, lambda_p=lambda_p, lambda_a=lambda_a, fixed_ids=fixed_ids
    )
    if fixed_ids:
        return geometry, appearance, perms
    app = None if appearance is None else _apply(appearance, perms)
    return _apply(geometry, perms), app, perms


def align_particles(
    particles: Particles, *, lambda_p: float = 1.0, lambda_a: float = 1.0, fixed_ids: bool = False
) -> Particles:
    """:func:`align_sequence` on every batch item of ``Particles`` ``(B, T, K, ...)``."""
    if fixed_ids:
        return particles
    geos: list[torch.Tensor] = []
    apps: list[torch.Tensor] = []
    for b in range(particles.batch_size):
        app_b = None if particles.appearance is None else particles.appearance[b]
        g, a, _ = align_sequence(
            particles.geometry[b], app_b, lambda_p=lambda_p, lambda_a=lambda_a, fixed_ids=False
        )
        geos.append(cast(torch.Tensor, g))
        if a is not None:
            apps.append(cast(torch.Tensor, a))
    geometry = torch.stack(geos) if geos else particles.geometry
    appearance = None if particles.appearance is None or not apps else torch.stack(apps)
    return Particles(geometry=geometry, appearance=appearance)
