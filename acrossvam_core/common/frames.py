"""Frames between numpy and torch: uint8 (…, H, W, 3) images ↔ float (…, 3, H, W) tensors in [0, 1]."""

from __future__ import annotations

import numpy as np
import torch


def frames_tensor(frames: np.ndarray, device: torch.device | str | None = None) -> torch.Tensor:
    """uint8 (..., H, W, 3) → float (..., 3, H, W) in [0, 1] (on ``device``: the bytes are moved, then
    converted there)."""
    t = torch.from_numpy(np.ascontiguousarray(frames)).to(device).float().div_(255)
    return t.movedim(-1, -3)


def to_uint8(x: torch.Tensor) -> np.ndarray:
    """float (N, 3, H, W) in [0, 1] on any device → uint8 (N, H, W, 3), rounded to nearest."""
    return (x.float().clamp(0, 1).movedim(1, -1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
