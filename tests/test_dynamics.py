"""Particle Transformer: shapes, zero-init FiLM, causality, size, and a tiny training sanity check."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from acrossvam_core.model.config import DynamicsConfig, get_preset
from acrossvam_core.model.dynamics import (
    OFFSET_DIM,
    REF_DIM,
    ParticleDynamics,
    count_trainable,
    dynamics_loss,
)
from acrossvam_core.model.objects import APPEARANCE_DIM, MAX_OBJECTS, ObjectInputs
from acrossvam_core.model.text import RandomLabelTower

DIRECTIONS = {
    "move left": (-1.0, 0.0),
    "move right": (1.0, 0.0),
    "move up": (0.0, -1.0),
    "move down": (0.0, 1.0),
}


def _model(text_dim: int = 384, seed: int = 0, **kw: object) -> ParticleDynamics:
    torch.manual_seed(seed)
    return ParticleDynamics(DynamicsConfig(text_dim=text_dim, **kw)).eval()  # type: ignore[arg-type]


def _geometry(b: int, t: int = 9, k: int = 3, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(b, t, k, 6, generator=g)
    y[..., 2:4] = 0.05 + 0.3 * y[..., 2:4]
    y[..., 4] = 1.0 + y[..., 4]
    return y


def test_parameter_count_matches_paper() -> None:
    n768 = count_trainable(_model(768))
    n384 = count_trainable(_model(384))
    assert 252_000 <= n768 <= 308_000, n768
    assert n384 < n768
    assert count_trainable(ParticleDynamics(get_preset("default").dynamics)) == n384
    # The objects preset adds the object slots: one shared embedding, the appearance projection and
    # the referring score (text and appearance maps, its vector) and the named object's offset input.
    objects = 64 + (APPEARANCE_DIM + 1) * 64 + (384 + APPEARANCE_DIM) * REF_DIM + 64 + OFFSET_DIM * 64
    assert count_trainable(ParticleDynamics(get_preset("objects").dynamics)) == n384 + objects


def test_shapes_and_constraints() -> None:
    m = _model()
    y, e = _geometry(2), torch.randn(2, 384)
    assert m.forward_teacher(y, e).shape == (2, 8, 3, 6)
    out = m.rollout(y[:, :4], e, steps=5)
    assert out.shape == (2, 9, 3, 6)
    assert torch.equal(out[:, :4], y[:, :4])
    assert bool((out[..., 5] >= 0).all() & (out[..., 5] <= 1).all())
    assert bool((out[..., 2:4] > 0).all())
    longer = m.rollout(y[:, :4], e, steps=12)  # beyond T: sliding window over the last T steps
    assert longer.shape == (2, 16, 3, 6) and torch.allclose(longer[:, :9], out, atol=1e-6)
    with pytest.raises(ValueError):
        m.rollout(y[:, :4], torch.randn(2, 100))


@pytest.mark.parametrize("with_objects", [False, True])
def test_cached_rollout_and_shared_loss_pass_equal_the_reference(with_objects: bool) -> None:
    """The rollout's key/value cache and the loss's shared teacher-forced/rollout pass are exact
    rewrites: they match recomputing the window at every step (all weights random, FiLM included)."""
    m = _model(object_slots=MAX_OBJECTS)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.2)
    y, e = _geometry(3), torch.randn(3, 384)
    objects = None
    if with_objects:
        app = torch.rand(3, MAX_OBJECTS, APPEARANCE_DIM)
        app[..., -1] = torch.tensor([1.0, 0.0, 1.0, 1.0])
        objects = ObjectInputs(_geometry(3, k=MAX_OBJECTS, seed=1), app)
    kw = {"objects": objects, "return_objects": True}
    ref = m.rollout(y[:, :4], e, steps=5, cached=False, **kw)  # type: ignore[arg-type]
    assert torch.allclose(m.rollout(y[:, :4], e, steps=5, **kw), ref, atol=1e-5)  # type: ignore[arg-type]
    tf, roll = m.teacher_and_rollout(y, e, objects)
    assert torch.allclose(tf, m.forward_teacher(y, e, objects), atol=1e-5)
    assert torch.allclose(roll, ref, atol=1e-5)
    assert (ref[:, 4:, :3] - y[:, 3:4]).abs().max() > 1e-2  # the rollout moved: the comparison is not vacuous


def test_zero_init_film_makes_output_independent_of_text() -> None:
    m = _model(768)
    y = _geometry(3)
    e1, e2 = torch.randn(3, 768), 5.0 * torch.randn(3, 768)
    assert torch.equal(m.forward_teacher(y, e1), m.forward_teacher(y, e2))
    assert torch.equal(m.rollout(y[:, :4], e1), m.rollout(y[:, :4], e2))
    with torch.no_grad():  # sanity: once FiLM is non-zero the text does matter
        for blk in m.blocks:
            blk.film.weight.normal_(0, 0.05)
    assert not torch.equal(m.forward_teacher(y, e1), m.forward_teacher(y, e2))


@pytest.mark.parametrize("t", [0, 3, 6])
def test_teacher_forcing_is_causal(t: int) -> None:
    m = _model()
    with torch.no_grad():
        for blk in m.blocks:
            blk.film.weight.normal_(0, 0.05)
    y, e = _geometry(2), torch.randn(2, 384)
    base = m.forward_teacher(y, e)
    y2 = y.clone()
    y2[:, t + 1 :] += torch.randn_like(y2[:, t + 1 :])
    changed = m.forward_teacher(y2, e)
    assert torch.equal(changed[:, : t + 1], base[:, : t + 1])
    assert not torch.equal(changed[:, t + 1 :], base[:, t + 1 :])


def test_rollout_agrees_with_teacher_forcing_and_grad_mode() -> None:
    m = _model()
    y, e = _geometry(2), torch.randn(2, 384)
    first = m.rollout(y[:, :4], e, steps=1)[:, 4]
    torch.testing.assert_close(first, m.forward_teacher(y, e)[:, 3], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(
        m.rollout(y[:, :4], e), m.rollout(y[:, :4], e, differentiable=True), rtol=0, atol=0
    )


def test_velocity_prior_with_a_silent_head_is_constant_velocity() -> None:
    """With ``velocity_prior`` and a zero head, a rollout extrapolates position and scale at the last
    context velocity (the common baseline's positions exactly); teacher forcing agrees at step one."""
    import numpy as np

    from acrossvam_core.common.windows import constant_velocity

    m = _model(velocity_prior=True)
    torch.nn.init.zeros_(m.head.weight)
    y, e = _geometry(3), torch.randn(3, 384)
    y[..., 2:4] = 0.2  # scale constant, so clamping never acts
    roll = m.rollout(y[:, :4], e)
    cv = torch.from_numpy(constant_velocity(y.numpy()))
    torch.testing.assert_close(roll[..., :2], cv[..., :2], rtol=0, atol=1e-6)
    held = y[:, 3:4, :, 4:].expand(-1, 5, -1, -1)  # depth and presence persist
    torch.testing.assert_close(roll[:, 4:, :, 4:], held, rtol=0, atol=0)
    torch.testing.assert_close(m.forward_teacher(y, e)[:, 3], roll[:, 4], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(_model().rollout(y[:, :4], e)[..., :2], roll[..., :2])  # off: not CV
    assert np.isfinite(roll.numpy()).all()


def test_bf16_autocast_runs() -> None:
    m = _model().train()
    y, e = _geometry(4), torch.randn(4, 384)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = dynamics_loss(m, y, e)
    loss.backward()
    assert torch.isfinite(loss) and m.head.weight.grad is not None


def _batch(embs: torch.Tensor, names: list[str], b: int, gen: torch.Generator, start: int = 0) -> tuple:
    """Constant-velocity tracks whose direction is the instruction's; motion begins at step ``start``."""
    idx = torch.randint(len(names), (b,), generator=gen)
    direction = torch.tensor([DIRECTIONS[names[i]] for i in idx.tolist()])
    speed = 0.02 + 0.02 * torch.rand(b, 1, generator=gen)
    steps = (torch.arange(9.0) - start).clamp_min(0)
    y = torch.zeros(b, 9, 3, 6)
    p0 = 0.3 + 0.4 * torch.rand(b, 1, 3, 2, generator=gen)
    y[..., 0:2] = p0 + (speed * direction)[:, None, None, :] * steps[None, :, None, None]
    y[..., 2:4] = 0.1 + 0.2 * torch.rand(b, 1, 3, 2, generator=gen)
    y[..., 4] = 1.0 + torch.rand(b, 1, 3, generator=gen)
    y[..., 5] = 1.0
    return y, embs[idx]


def _train(start: int, iters: int) -> tuple[ParticleDynamics, torch.Tensor, list[str], list[float]]:
    torch.manual_seed(0)
    names = list(DIRECTIONS)
    embs = torch.from_numpy(RandomLabelTower(dim=384).encode(names))
    cfg = dataclasses.replace(get_preset("tiny").dynamics, text_dim=384)
    model = ParticleDynamics(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    losses = []
    for _ in range(iters):
        y, e = _batch(embs, names, 64, gen, start)
        loss = dynamics_loss(model, y, e)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return model.eval(), embs, names, losses


def test_tiny_training_lowers_loss_and_beats_persistence() -> None:
    model, embs, names, losses = _train(start=0, iters=100)
    assert sum(losses[-10:]) / 10 < 0.5 * sum(losses[:10]) / 10
    y, e = _batch(embs, names, 256, torch.Generator().manual_seed(99))
    pred = model.rollout(y[:, :4], e, steps=5)
    err = (pred[:, 4:] - y[:, 4:]).abs().mean()
    persistence = (y[:, 3:4] - y[:, 4:]).abs().mean()
    assert err < 0.5 * persistence, (float(err), float(persistence))


def test_tiny_training_uses_the_text() -> None:
    """Context ends at rest; only the instruction tells where the particles go."""
    model, embs, names, _ = _train(start=3, iters=150)
    y, e = _batch(embs, names, 256, torch.Generator().manual_seed(98), start=3)
    err = (model.rollout(y[:, :4], e)[:, 4:] - y[:, 4:]).abs().mean()
    wrong = (model.rollout(y[:, :4], e.roll(1, dims=0))[:, 4:] - y[:, 4:]).abs().mean()
    persistence = (y[:, 3:4] - y[:, 4:]).abs().mean()
    assert err < 0.6 * persistence and err < 0.6 * wrong, (float(err), float(wrong), float(persistence))


def test_particles_value_type() -> None:
    from acrossvam_core.model.particles import SLOT_NAMES, Particles

    g = _geometry(2)
    p = Particles(geometry=g, appearance=torch.randn(2, 9, 3, 5))
    assert p.pos.shape == (2, 9, 3, 2) and p.scale.shape == (2, 9, 3, 2)
    assert p.depth.shape == (2, 9, 3) and p.presence.shape == (2, 9, 3)
    assert (p.batch_size, p.num_steps, p.num_slots, p.appearance_dim) == (2, 9, 3, 5)
    assert p.index_time(3).geometry.shape == (2, 1, 3, 6) and p.index_time(slice(0, 4)).num_steps == 4
    assert p.index_batch(-1).batch_size == 1 and p.to(torch.float64).geometry.dtype == torch.float64
    rebuilt = Particles.from_parts(pos=p.pos, scale=p.scale, depth=p.depth, presence=p.presence)
    assert torch.equal(rebuilt.geometry, g) and rebuilt.range_problems() == []
    assert len(SLOT_NAMES) == 3
    for bad in (torch.rand(2, 9, 3, 5), torch.rand(9, 3, 6), torch.zeros(2, 9, 3, 6, dtype=torch.long)):
        with pytest.raises((ValueError, TypeError)):
            Particles(geometry=bad)
    with pytest.raises(ValueError):
        Particles(geometry=g, appearance=torch.rand(2, 8, 3, 5))


def test_model_summary_command(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse
    import json

    from acrossvam_viz.commands import model as model_cmd

    parser = argparse.ArgumentParser()
    model_cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["model", "summary", "--preset", "objects", "--text-dim", "768", "--json"])
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert 252_000 <= out["modules"]["dynamics"]["trainable"] <= 308_000  # the paper's 0.28M ± 10%
    assert out["modules"]["text_tower:openclip-convnext_large_d_320"]["frozen"] > 100_000_000
    assert out["modules"]["codec"]["trainable"] == 0 and out["modules"]["codec"]["frozen"] > 0
    assert out["dynamics_object_slots"] == MAX_OBJECTS
    ref = 768 * REF_DIM + APPEARANCE_DIM * REF_DIM + 64  # the referring score: text, appearance, vector
    assert out["dynamics_object_trainable"] == 64 + (APPEARANCE_DIM + 1) * 64 + ref + OFFSET_DIM * 64
    parts = ("dynamics", "decoder.app_encoder", "decoder.prior", "decoder.refiner", "mask")
    assert out["total_trainable"] == sum(out["modules"][p]["trainable"] for p in parts)


def test_stage_run_groups_parameters_by_their_weight_decay() -> None:
    from acrossvam_core.model.dynamics import FILM_WEIGHTS
    from acrossvam_core.train.config import StageSchedule
    from acrossvam_core.train.loop import StageRun

    model = ParticleDynamics(dataclasses.replace(get_preset("tiny").dynamics, text_dim=8))
    sched = StageSchedule(steps=1, batch=1, lr=1e-3, eval_every=1)
    (only,) = StageRun(sched, weight_decay=0.01).param_groups(model)
    assert only["weight_decay"] == 0.01 and len(only["params"]) == len(list(model.parameters()))
    groups = StageRun(sched, decay=((FILM_WEIGHTS, 2.0),)).param_groups(model)
    by_wd = {g["weight_decay"]: g["params"] for g in groups}
    film = {id(b.film.weight) for b in model.blocks}
    assert set(by_wd) == {0.0, 2.0} and {id(p) for p in by_wd[2.0]} == film
    assert sum(len(ps) for ps in by_wd.values()) == len(list(model.parameters()))


def test_film_decay_keeps_uninformative_text_out_of_the_film_maps() -> None:
    """Text drawn afresh per step (the random-label control) gives the FiLM maps gradients of mean
    zero: without decay their noise stays in the weights; with it they end near zero."""
    from acrossvam_core.train.config import StageSchedule
    from acrossvam_core.train.loop import StageRun
    from acrossvam_core.train.stages import TextVariants, TrajectoryBank, train_dynamics

    names = list(DIRECTIONS)
    labels = torch.from_numpy(RandomLabelTower(dim=384).encode([f"label {i}" for i in range(16)]))
    y, _ = _batch(torch.zeros(len(names), 384), names, 256, torch.Generator().manual_seed(3))
    bank = TrajectoryBank([str(i) for i in range(len(y))], y, labels[:1].expand(len(y), -1).clone(),
                          TextVariants.shared(labels, len(y)))  # fmt: skip
    cfg = dataclasses.replace(get_preset("tiny").dynamics, text_dim=384)
    sched = StageSchedule(steps=100, batch=64, lr=3e-3, eval_every=100, warmup=5)
    norms = {}
    for decay in (0.0, 20.0):
        torch.manual_seed(0)
        model = ParticleDynamics(cfg)
        run = StageRun(sched, seed=0, bf16=False, progress=False)
        train_dynamics(model, bank, bank, run, film_decay=decay)
        norms[decay] = float(sum(b.film.weight.detach().norm() ** 2 for b in model.blocks) ** 0.5)
    assert norms[20.0] < 0.5 * norms[0.0], norms


def test_object_weight_draws_object_clips_that_much_more_often() -> None:
    """A clip whose task names an object is drawn ``object_weight`` times as often; weight 1 keeps
    the uniform draws (bit for bit the unweighted sampler)."""
    import numpy as np

    from acrossvam_core.model.objects import NO_REFERENT
    from acrossvam_core.train.stages import TrajectoryBank, draw_probabilities

    referent = torch.tensor([0, NO_REFERENT, NO_REFERENT, 2, NO_REFERENT, NO_REFERENT])
    bank = TrajectoryBank([str(i) for i in range(6)], torch.zeros(6, 9, 3, 6), torch.zeros(6, 4))
    assert draw_probabilities(bank, 3.0) is None  # no referring targets: uniform
    bank.referent = referent
    assert draw_probabilities(bank, 1.0) is None
    p = draw_probabilities(bank, 3.0)
    assert p is not None and p.sum() == pytest.approx(1.0)
    assert p[0] == pytest.approx(3 * p[1]) and p[3] == p[0] and p[4] == p[1]
    draws = np.random.default_rng(0).choice(6, 60_000, p=p)
    named = np.isin(draws, [0, 3]).mean()
    assert named == pytest.approx(6 / 10, abs=0.01)  # 2 clips of weight 3 against 4 of weight 1


def test_text_origin_makes_the_empty_instruction_the_unconditioned_network(tmp_path: Path) -> None:
    """With ``text_origin`` the FiLM and referring maps see e − e_empty: however large their weights,
    the empty instruction's rollout is the one with those weights zeroed, and it names no object;
    the origin is saved and loaded with the weights."""
    from safetensors.torch import load_file, save_file

    m = _model(object_slots=MAX_OBJECTS, text_origin=True)
    empty = torch.randn(384)
    m.set_text_origin(empty)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.2)
    app = torch.rand(3, MAX_OBJECTS, APPEARANCE_DIM)
    app[..., -1] = 1.0
    y, objects = _geometry(3), ObjectInputs(_geometry(3, k=MAX_OBJECTS, seed=1), app)
    e_empty = empty.expand(3, -1)
    out = m.rollout(y[:, :4], e_empty, objects=objects)
    assert not torch.allclose(m.rollout(y[:, :4], torch.randn(3, 384), objects=objects), out)
    assert torch.equal(m.referring_scores(e_empty, objects), torch.zeros(3, MAX_OBJECTS))
    save_file(m.state_dict(), tmp_path / "w.safetensors")
    with torch.no_grad():
        for blk in m.blocks:
            blk.film.weight.zero_()
    assert torch.allclose(m.rollout(y[:, :4], e_empty, objects=objects), out, atol=1e-6)
    fresh = _model(object_slots=MAX_OBJECTS, text_origin=True)
    fresh.load_state_dict(load_file(tmp_path / "w.safetensors"))
    assert torch.equal(fresh.state_dict()["text_origin"], empty)
    assert "text_origin" not in _model().state_dict()  # checkpoints saved before the option load as they were
