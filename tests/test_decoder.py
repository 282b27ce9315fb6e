"""The causal decoder (§3.4) and delivery (Eq. 5): shapes, the residual on x_C, causality of its
inputs, the step conditioning, delivery's blend and both masks."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acrossvam_core.model.config import get_preset
from acrossvam_core.model.decoder import DecoderInputs, MotionAppearanceDecoder
from acrossvam_core.model.delivery import BlendMask, deliver, fixed_alpha_mask, mask_features

H = 128


def _decoder(seed: int = 0) -> MotionAppearanceDecoder:
    torch.manual_seed(seed)
    return MotionAppearanceDecoder(get_preset("tiny").decoder).eval()


def _inputs(b: int = 2, seed: int = 0) -> DecoderInputs:
    g = torch.Generator().manual_seed(seed)

    def img(c: int) -> torch.Tensor:
        return torch.rand(b, c, H, H, generator=g)

    return DecoderInputs(
        x_c=img(3), r_c=img(3), a_c=img(1), r_t=img(3), a_t=img(1), step=torch.arange(1, b + 1)
    )


def test_decoder_shapes_and_range() -> None:
    dec, x = _decoder(), _inputs()
    with torch.no_grad():
        g, h = dec(x)
    cfg = dec.cfg
    assert g.shape == (2, 3, H, H) and h.shape == (2, cfg.code_channels, cfg.code_size, cfg.code_size)
    assert float(g.min()) >= 0 and float(g.max()) <= 1


def test_zero_refiner_output_is_persistence() -> None:
    """The refiner predicts a residual on x_C: with its last layer zeroed, g_t is exactly x_C."""
    dec, x = _decoder(), _inputs()
    for p in dec.refiner.out.parameters():
        torch.nn.init.zeros_(p)
    with torch.no_grad():
        g, _ = dec(x)
    assert torch.equal(g, x.x_c)


def test_warp_based_refiner_starts_from_the_warp_and_needs_it() -> None:
    """With ``warp_base`` the residual is on the particle warp w_t: a zeroed last layer gives exactly
    w_t; the warp is an input (it changes g_t once trained); a missing warp is one clear error."""
    torch.manual_seed(0)
    dec = MotionAppearanceDecoder(dataclasses.replace(get_preset("tiny").decoder, warp_base=True)).eval()
    x = dataclasses.replace(_inputs(), w_t=_inputs(seed=1).x_c)
    with torch.no_grad():
        g, _ = dec(x)
        assert torch.equal(g, x.w_t)  # type: ignore[arg-type]
        torch.nn.init.normal_(dec.refiner.out.weight, std=0.1)
        moved = dataclasses.replace(x, w_t=_inputs(seed=2).x_c)
        assert not torch.allclose(dec(x)[0] - x.w_t, dec(moved)[0] - moved.w_t)  # type: ignore[operator]
    with pytest.raises(ValueError, match="w_t is required"):
        dec(_inputs())
    assert x.images(lambda t: t.half()).w_t.dtype == torch.float16  # type: ignore[union-attr]


def test_precomputed_code_equals_computed() -> None:
    dec, x = _decoder(), _inputs()
    with torch.no_grad():
        h_c = dec.app_encoder(x.x_c)
        a, _ = dec(x)
        b, _ = dec(dataclasses.replace(x, h_c=h_c))
    assert torch.equal(a, b)


def test_each_input_matters_and_rows_are_independent() -> None:
    """Every input reaches g_t (no silently ignored field), and one row's inputs never change another's.
    The weights are randomised: the prior's zero-initialised output layer would hide r_C, α_C and t."""
    dec, x = _decoder(seed=1), _inputs(b=3)
    with torch.no_grad():
        for p in dec.parameters():
            p.add_(0.05 * torch.randn_like(p))
        base, _ = dec(x)
        for name in ("x_c", "r_c", "a_c", "r_t", "a_t"):
            changed = getattr(x, name).clone()
            changed[1] = 1 - changed[1]
            out, _ = dec(dataclasses.replace(x, **{name: changed}))
            assert not torch.equal(out[1], base[1]), name
            assert torch.equal(out[0], base[0]) and torch.equal(out[2], base[2]), name
        later, _ = dec(dataclasses.replace(x, step=torch.tensor([5, 5, 5])))
    assert not torch.equal(later[0], base[0])  # the step (t − C) conditions the prior


def test_images_cast_leaves_step_and_code() -> None:
    x = dataclasses.replace(_inputs(), h_c=torch.ones(2, 4, 32, 32))
    low = x.images(lambda t: t.to(torch.bfloat16))
    assert all(getattr(low, k).dtype == torch.bfloat16 for k in ("x_c", "r_c", "a_c", "r_t", "a_t"))
    assert low.step is x.step and low.h_c is x.h_c


def test_deliver_blends_generation_and_persistence() -> None:
    g, p = torch.full((1, 3, 4, 4), 0.8), torch.full((1, 3, 4, 4), 0.2)
    m = torch.zeros(1, 1, 4, 4)
    m[..., :2] = 1.0
    m[..., 2] = 0.5
    out = deliver(m, g, p)
    assert torch.allclose(out[..., :2], g[..., :2]) and torch.allclose(out[..., 3], p[..., 3])
    assert torch.allclose(out[..., 2], torch.full_like(out[..., 2], 0.5))


def test_fixed_alpha_mask_is_a_dilated_union() -> None:
    a_t, a_c = torch.zeros(1, 1, 9, 9), torch.zeros(1, 1, 9, 9)
    a_t[0, 0, 4, 4], a_c[0, 0, 0, 0] = 1.0, 0.5
    m = fixed_alpha_mask(a_t, a_c, dilation=1)
    assert torch.equal(m, torch.nn.functional.max_pool2d(torch.maximum(a_t, a_c), 3, stride=1, padding=1))
    assert float(m[0, 0, 3, 5]) == 1.0 and float(m[0, 0, 1, 1]) == 0.5 and float(m[0, 0, 8, 8]) == 0.0


def test_mask_features_and_blend_mask() -> None:
    x = _inputs()
    g = x.x_c.clone()  # a generation equal to persistence: no |g − x_C| disagreement
    f = mask_features(g, x)
    assert f.shape == (2, 6, H, H)
    assert torch.equal(f[:, 0:1], x.a_t) and torch.equal(f[:, 1:2], x.a_c)
    assert float(f[:, 3].abs().max()) == 0.0
    torch.manual_seed(0)
    m = BlendMask(get_preset("tiny").decoder.mask_width)
    with torch.no_grad():
        out = m(f)
    assert out.shape == (2, 1, H, H) and float(out.min()) >= 0 and float(out.max()) <= 1
    assert float(out.mean()) < 0.5  # initialised close to persistence (bias −2)


@pytest.mark.parametrize("b", [1, 4])
def test_decoder_batch_sizes(b: int) -> None:
    with torch.no_grad():
        g, _ = _decoder()(_inputs(b=b))
    assert g.shape[0] == b
