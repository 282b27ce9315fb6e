"""Mask geometry and the particle codec (encoder + renderer)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acrossvam_core.model.codec import CodecConfig, ParticleCodec, codec_loss, module_hash
from acrossvam_core.model.geometry import MIN_SCALE, mask_geometry


def _box_masks(t: int = 3) -> np.ndarray:
    m = np.zeros((t, 3, 128, 128), bool)
    m[:, 1, 32:64, 16:48] = True  # arm: 32x32 box, x 16..48, y 32..64
    m[:, 2, 64:80, 16:48] = True  # gripper below it
    m[:, 0] = m[:, 1] | m[:, 2]
    return m


def test_geometry_of_a_box() -> None:
    g = mask_geometry(_box_masks())
    px, py, sx, sy, d, q = g[0, 1]
    assert px == pytest.approx(32 / 128) and py == pytest.approx(48 / 128)
    assert sx == pytest.approx(32 / 128, rel=2e-3) and sy == pytest.approx(32 / 128, rel=2e-3)
    assert q == pytest.approx(1.0) and d == pytest.approx(2.0 - py)  # the documented no-depth estimate


def test_geometry_uses_depth_and_fills_missing_frames() -> None:
    m = _box_masks(4)
    m[2, 2] = False  # gripper hidden in frame 2
    m[2, 0] = m[2, 1]
    depth = np.full((4, 128, 128), 1.5, np.float32)
    g = mask_geometry(m, depth)
    assert g[0, 2, 4] == pytest.approx(1.5)
    assert g[2, 2, 5] == 0.0, "a hidden part has zero presence"
    np.testing.assert_array_equal(g[2, 2, :5], g[1, 2, :5])  # keeps the nearest visible geometry
    never = np.zeros((2, 3, 128, 128), bool)
    g2 = mask_geometry(never)
    assert (g2[..., 2:4] == MIN_SCALE).all() and (g2[..., 5] == 0).all()


def _codec() -> ParticleCodec:
    torch.manual_seed(0)
    return ParticleCodec(CodecConfig(hidden=8, glimpse_size=16, appearance_dim=4))


def test_render_shapes_and_ranges() -> None:
    codec = _codec()
    masks = torch.from_numpy(_box_masks(2))
    geom = torch.from_numpy(mask_geometry(_box_masks(2)))
    frames = torch.rand(2, 3, 128, 128)
    rgb, alpha, parts = codec(frames, masks, geom)
    assert (
        rgb.shape == (2, 3, 128, 128) and alpha.shape == (2, 1, 128, 128) and parts.shape == (2, 3, 128, 128)
    )
    assert float(alpha.detach().min()) >= 0 and float(alpha.detach().max()) <= 1
    far = (parts[:, :, :4, :4] == 0).all()  # nothing drawn far outside every box
    assert bool(far)


def test_absent_particle_draws_nothing() -> None:
    codec = _codec()
    geom = torch.from_numpy(mask_geometry(_box_masks(1)))
    geom[..., 5] = 0.0
    app = torch.randn(1, 3, 4)
    bg = torch.zeros(1, 4, 8, 8)
    rgb, alpha, _ = codec.render(geom, app, bg)
    assert float(alpha.detach().max()) == 0.0
    torch.testing.assert_close(rgb, codec.decode_background(bg))


def test_codec_training_lowers_loss_and_changes_hash() -> None:
    codec = _codec()
    h0 = module_hash(codec, codec.cfg)
    masks = torch.from_numpy(_box_masks(4))
    geom = torch.from_numpy(mask_geometry(_box_masks(4)))
    frames = torch.rand(4, 3, 128, 128) * 0.2
    frames[:, 0, 32:80, 16:48] = 0.9  # a red robot
    opt = torch.optim.Adam(codec.parameters(), 3e-3)
    losses = []
    for _ in range(25):
        loss, _ = codec_loss(codec, frames, masks, geom)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    assert module_hash(codec, codec.cfg) != h0
