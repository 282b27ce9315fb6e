"""The causal decoder (§3.4) and delivery (Eq. 5): shapes, the residual on x_C, causality of its
inputs, the step conditioning, delivery's blend and both masks."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from acrossvam_core.model.config import ModelConfig, get_preset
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


def _diff_decoder(seed: int = 0, **kw: object) -> MotionAppearanceDecoder:
    torch.manual_seed(seed)
    cfg = dataclasses.replace(get_preset("tiny").decoder, prior="diff", **kw)  # type: ignore[arg-type]
    return MotionAppearanceDecoder(cfg).eval()


def test_diff_prior_is_deterministic_and_shaped_like_the_dense_one() -> None:
    """The DiffPrior decodes the same frame twice (inference integrates from h_C, no noise), has the
    DensePrior's output shapes, and starts (zero last layer) at h_C like it."""
    dec, x = _diff_decoder(), _inputs()
    assert type(dec.prior).__name__ == "FlowPrior"
    with torch.no_grad():
        g1, h1 = dec(x)
        g2, h2 = dec(x)
        assert torch.equal(g1, g2) and torch.equal(h1, h2)
        assert h1.shape == _decoder()(x)[1].shape
        assert torch.equal(h1, dec.app_encoder(x.x_c))  # zero-initialised velocity: ĥ_t = h_C
        torch.nn.init.normal_(dec.prior.out.weight, std=0.1)
        one, two = _diff_decoder(prior_steps=1), _diff_decoder(prior_steps=2)
        one.load_state_dict(dec.state_dict())
        two.load_state_dict(dec.state_dict())
        assert not torch.allclose(one(x)[1], two(x)[1])  # the Euler steps are real steps


def test_prior_losses_train_towards_the_true_code() -> None:
    """``fit``'s code loss falls on a fixed batch for both priors (the target is E_app(x_t), without
    gradient into the encoder through the target), and DensePrior's loss is its L1 error."""
    x, x_t = _inputs(b=4), _inputs(b=4, seed=3).x_c
    for dec in (_decoder(), _diff_decoder()):
        dec.train()
        opt = torch.optim.Adam(dec.prior.parameters(), lr=3e-3)
        losses = []
        for _ in range(30):
            torch.manual_seed(0)  # the same noise and τ each step: a fixed objective
            g, loss = dec.fit(x, x_t)
            assert g.shape == x_t.shape
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert losses[-1] < 0.7 * losses[0], (type(dec.prior).__name__, losses[0], losses[-1])
    dense = _decoder()
    with torch.no_grad():
        h_c, target = dense.app_encoder(x.x_c), dense.app_encoder(x_t)
        h_t, l1 = dense.prior.fit(h_c, x.r_c, x.a_c, x.r_t, x.a_t, x.step, target)
    assert torch.allclose(l1, (h_t - target).abs().mean())


def test_dense_prior_keeps_its_checkpoint_names_and_configs_round_trip() -> None:
    """Committed checkpoints load: the DensePrior's parameter names are unchanged (no flow-time
    embedding); the DiffPrior adds only ``time_embed``; the new config keys survive JSON."""
    dense = set(_decoder().prior.state_dict())
    assert not any(k.startswith("time_embed") for k in dense)
    assert {"step_embed.weight", "inp.weight", "out.weight", "out.bias"} <= dense
    diff = set(_diff_decoder().prior.state_dict())
    assert {k.split(".")[0] for k in diff - dense} == {"time_embed"}
    cfg = dataclasses.replace(get_preset("tiny").decoder, prior="diff", prior_steps=3, flow_noise=0.25)
    model_cfg = dataclasses.replace(get_preset("tiny"), decoder=cfg)
    assert ModelConfig.from_dict(json.loads(json.dumps(model_cfg.to_dict()))) == model_cfg
    with pytest.raises(ValueError, match="prior"):
        dataclasses.replace(cfg, prior="ddpm")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="prior_steps"):
        dataclasses.replace(cfg, prior_steps=0)
