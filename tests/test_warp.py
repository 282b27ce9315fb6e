"""Particle-guided motion: the context frame's part pixels follow the particles' boxes."""

from __future__ import annotations

import torch

from acrossvam_core.model.codec import CodecConfig, ParticleCodec
from acrossvam_core.model.warp import particle_warp

S = 128


def _scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A grey frame with one red 16×16 part (slot 0) and two empty slots; its geometry (1, 3, 6),
    part masks (1, 3, S, S) and a background image of the frame without the part."""
    bg = torch.full((1, 3, S, S), 0.5)
    x = bg.clone()
    x[:, :, 40:56, 40:56] = torch.tensor([1.0, 0.0, 0.0])[None, :, None, None]
    masks = torch.zeros(1, 3, S, S)
    masks[:, 0, 40:56, 40:56] = 1.0
    geom = torch.tensor([[[48 / S, 48 / S, 16 / S, 16 / S, 1.0, 1.0]] + [[0.2, 0.2, 0.1, 0.1, 2.0, 0.0]] * 2])
    return x, geom, masks, bg


def _centroid(img: torch.Tensor) -> torch.Tensor:
    red = ((img[0, 0] > 0.75) & (img[0, 1] < 0.25)).float()
    ys, xs = torch.nonzero(red, as_tuple=True)
    return torch.stack([xs.float().mean(), ys.float().mean()])


def test_unmoved_particles_give_the_context_frame() -> None:
    codec = ParticleCodec(CodecConfig())
    x, geom, masks, bg = _scene()
    out, alpha = particle_warp(codec, x, geom, geom, masks, bg)
    assert torch.allclose(out, x, atol=1e-5)
    assert torch.allclose(alpha[0, 0], masks[0, 0], atol=1e-5)


def test_a_moved_particle_carries_its_pixels_and_uncovers_the_background() -> None:
    codec = ParticleCodec(CodecConfig())
    x, geom, masks, bg = _scene()
    moved = geom.clone()
    moved[0, 0, 0] += 10 / S  # 10 px right
    moved[0, 0, 1] -= 6 / S  # 6 px up
    out, _ = particle_warp(codec, x, geom, moved, masks, bg)
    shift = _centroid(out) - _centroid(x)
    assert torch.allclose(shift, torch.tensor([10.0, -6.0]), atol=0.5), shift
    assert torch.allclose(out[0, :, 52:56, 40:48], bg[0, :, 52:56, 40:48])  # vacated: the background
    bigger = geom.clone()
    bigger[0, 0, 2:4] *= 1.5  # the box grows: the part's pixels scale about its centre
    out, _ = particle_warp(codec, x, geom, bigger, masks, bg)
    red = (out[0, 0] > 0.75) & (out[0, 1] < 0.25)
    assert abs(float(red.sum()) / (16 * 16) - 1.5**2) < 0.25
    assert torch.allclose(_centroid(out), _centroid(x), atol=0.5)
