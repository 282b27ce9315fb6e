"""The typed value flowing between the codec, the alignment, the dynamics and the renderer.

A particle is ``z = [p, s, d, q, a]`` (paper §3.2): position ``p`` in ``[0, 1]^2`` image coordinates
(x right, y down, origin at the top-left corner), extent ``s > 0`` as a fraction of the image side
(width, height), depth ``d`` in metres (from the clip's depth map; where none exists, a documented
estimate by the producer), presence ``q`` in ``[0, 1]`` and an optional appearance vector ``a``.
The geometry ``y = [p, s, d, q]`` is what the dynamics predicts; appearance only serves the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

GEOM_DIM = 6  # [px, py, sx, sy, d, q]
K = 3
SLOT_NAMES = ("robot", "arm", "gripper")
POS = slice(0, 2)
SCALE = slice(2, 4)
DEPTH = 4
PRESENCE = 5


@dataclass(frozen=True, eq=False)
class Particles:
    """Semantic particles.

    geometry: ``(B, T, K, 6)`` float = ``[px, py, sx, sy, d, q]`` with ``p`` in ``[0,1]^2`` image coords
    (x right, y down), ``s > 0`` extent (fraction of image), ``d`` depth (metres or a documented
    estimate), ``q`` presence in ``[0,1]``; appearance: ``(B, T, K, A)`` or None.

    Shapes are checked on construction; value ranges are checked only by :meth:`range_problems`
    (predictions may leave the ranges slightly).
    """

    geometry: torch.Tensor
    appearance: torch.Tensor | None = None

    def __post_init__(self) -> None:
        g = self.geometry
        if not isinstance(g, torch.Tensor):
            raise TypeError(f"Particles.geometry must be a torch.Tensor, got {type(g).__name__}")
        if g.ndim != 4 or g.shape[-1] != GEOM_DIM:
            raise ValueError(
                f"Particles.geometry must have shape (B, T, K, {GEOM_DIM}), got {tuple(g.shape)}"
            )
        if not g.is_floating_point():
            raise TypeError(f"Particles.geometry must be floating point, got {g.dtype}")
        a = self.appearance
        if a is not None:
            if not isinstance(a, torch.Tensor):
                raise TypeError(
                    f"Particles.appearance must be a torch.Tensor or None, got {type(a).__name__}"
                )
            if a.ndim != 4 or a.shape[:3] != g.shape[:3]:
                raise ValueError(
                    f"Particles.appearance must have shape (B, T, K, A) = {tuple(g.shape[:3])} + (A,), "
                    f"got {tuple(a.shape)}"
                )
            if a.device != g.device:
                raise ValueError(f"appearance on {a.device} but geometry on {g.device}")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_parts(
        cls,
        *,
        pos: torch.Tensor,
        scale: torch.Tensor,
        depth: torch.Tensor,
        presence: torch.Tensor,
        appearance: torch.Tensor | None = None,
    ) -> Particles:
        """Build from ``pos (B,T,K,2)``, ``scale (B,T,K,2)``, ``depth (B,T,K)``, ``presence (B,T,K)``."""
        geometry = torch.cat([pos, scale, depth.unsqueeze(-1), presence.unsqueeze(-1)], dim=-1)
        return cls(geometry=geometry, appearance=appearance)

    # -- views ------------------------------------------------------------------------------
    @property
    def pos(self) -> torch.Tensor:
        """``(B, T, K, 2)`` positions ``[px, py]`` in ``[0, 1]``."""
        return self.geometry[..., POS]

    @property
    def scale(self) -> torch.Tensor:
        """``(B, T, K, 2)`` extents ``[sx, sy]`` (fractions of the image side)."""
        return self.geometry[..., SCALE]

    @property
    def depth(self) -> torch.Tensor:
        """``(B, T, K)`` depth."""
        return self.geometry[..., DEPTH]

    @property
    def presence(self) -> torch.Tensor:
        """``(B, T, K)`` presence in ``[0, 1]``."""
        return self.geometry[..., PRESENCE]

    @property
    def batch_size(self) -> int:
        return int(self.geometry.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.geometry.shape[1])

    @property
    def num_slots(self) -> int:
        return int(self.geometry.shape[2])

    @property
    def appearance_dim(self) -> int | None:
        return None if self.appearance is None else int(self.appearance.shape[-1])

    # -- helpers ----------------------------------------------------------------------------
    def index_time(self, index: int | slice | torch.Tensor | list[int]) -> Particles:
        """Select steps along T; an int keeps the T axis (length 1) so the result stays 4-D."""
        if isinstance(index, int):
            n = self.num_steps
            if not -n <= index < n:
                raise IndexError(f"time index {index} out of range for T={n}")
            index = slice(index % n, index % n + 1)
        app = None if self.appearance is None else self.appearance[:, index]
        return Particles(geometry=self.geometry[:, index], appearance=app)

    def index_batch(self, index: int | slice | torch.Tensor | list[int]) -> Particles:
        """Select items along B; an int keeps the B axis (length 1)."""
        if isinstance(index, int):
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        app = None if self.appearance is None else self.appearance[index]
        return Particles(geometry=self.geometry[index], appearance=app)

    def to(self, *args: Any, **kwargs: Any) -> Particles:
        """``Tensor.to`` on every field (device and/or dtype)."""
        app = None if self.appearance is None else self.appearance.to(*args, **kwargs)
        return Particles(geometry=self.geometry.to(*args, **kwargs), appearance=app)

    def detach(self) -> Particles:
        app = None if self.appearance is None else self.appearance.detach()
        return Particles(geometry=self.geometry.detach(), appearance=app)

    def with_geometry(self, geometry: torch.Tensor) -> Particles:
        """Same appearance, new geometry ``(B, T, K, 6)`` (e.g. a dynamics rollout)."""
        app = self.appearance
        if app is not None and app.shape[:3] != geometry.shape[:3]:
            app = None
        return Particles(geometry=geometry, appearance=app)

    def range_problems(self, *, tol: float = 1e-6) -> list[str]:
        """Human-readable violations of the documented value ranges (empty when all hold)."""
        problems: list[str] = []
        g = self.geometry
        if not bool(torch.isfinite(g).all()):
            problems.append("geometry has non-finite values")
        if bool((self.pos < -tol).any() | (self.pos > 1 + tol).any()):
            problems.append("position outside [0, 1]")
        if bool((self.scale <= 0).any()):
            problems.append("scale not positive")
        q = self.presence
        if bool((q < -tol).any() | (q > 1 + tol).any()):
            problems.append("presence outside [0, 1]")
        return problems
