"""Object particles: slots from label maps, and a dynamics that treats them as an unordered set."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from acrossvam_core.common.cache import object_slots
from acrossvam_core.data.dataset import Dataset
from acrossvam_core.inference import InferenceSession, context_objects
from acrossvam_core.model.config import get_preset
from acrossvam_core.model.dynamics import IN_DIM, ParticleDynamics, dynamics_loss, referring_loss
from acrossvam_core.model.objects import (
    APPEARANCE_DIM,
    MAX_OBJECTS,
    NO_REFERENT,
    UNKNOWN_REFERENT,
    ObjectInputs,
    clip_objects,
    named_object,
)
from acrossvam_core.train.stages import TrajectoryBank

TOL = 1e-5  # float32 reassociation in attention over a different slot order / masked keys


def _trained_like(seed: int = 0) -> ParticleDynamics:
    """A tiny object-slot dynamics with every weight random (FiLM and head included), so that
    robot parts do depend on objects and text."""
    torch.manual_seed(seed)
    net = ParticleDynamics(get_preset("tiny").dynamics).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.2)
    return net


def _batch(b: int = 3) -> tuple[torch.Tensor, torch.Tensor, ObjectInputs]:
    g = torch.Generator().manual_seed(1)
    y = torch.rand(b, 9, 3, 6, generator=g)
    e = torch.randn(b, 384, generator=g)
    app = torch.rand(b, MAX_OBJECTS, APPEARANCE_DIM, generator=g)
    app[..., -1] = torch.tensor([1.0, 1.0, 0.0, 1.0])  # slot 2 is padding
    return y, e, ObjectInputs(torch.rand(b, 9, MAX_OBJECTS, 6, generator=g), app)


def test_object_order_does_not_change_predictions() -> None:
    net = _trained_like()
    y, e, obj = _batch()
    order = [3, 0, 2, 1]
    a = net.rollout(y[:, :4], e, objects=obj, return_objects=True)
    b = net.rollout(y[:, :4], e, objects=obj.permute_slots(order), return_objects=True)
    assert torch.allclose(a[:, :, :3], b[:, :, :3], atol=TOL)  # robot parts unchanged
    assert torch.allclose(a[:, :, 3:][:, :, order], b[:, :, 3:], atol=TOL)  # objects permuted alike
    # ...and the objects matter at all (otherwise the check above proves nothing).
    assert (a[:, :, :3] - net.rollout(y[:, :4], e)).abs().max() > 1e-3


def test_no_objects_is_the_parts_only_path() -> None:
    net = _trained_like()
    y, e, _ = _batch()
    parts = net.rollout(y[:, :4], e)
    empty = net.rollout(y[:, :4], e, objects=ObjectInputs.empty(3, 9))
    assert torch.allclose(parts, empty, atol=TOL)
    with torch.no_grad():
        loss_parts = dynamics_loss(net, y, e)
        loss_empty = dynamics_loss(net, y, e, objects=ObjectInputs.empty(3, 9))
    assert abs(float(loss_parts) - float(loss_empty)) < TOL  # padding adds no loss either


def test_parts_only_model_ignores_objects() -> None:
    cfg = dataclasses.replace(get_preset("tiny").dynamics, object_slots=0)
    net = ParticleDynamics(cfg).eval()
    y, e, obj = _batch()
    assert not hasattr(net, "obj_app")
    assert torch.equal(net.rollout(y[:, :4], e), net.rollout(y[:, :4], e, objects=obj))


def test_pushed_object_is_predicted_and_trained() -> None:
    net = _trained_like()
    y, e, obj = _batch()
    roll = net.rollout(y[:, :4], e, objects=obj, return_objects=True)
    assert roll.shape == (3, 9, 3 + MAX_OBJECTS, 6)
    assert torch.equal(roll[:, :4, 3:], obj.geometry[:, :4])  # context returned unchanged
    _, parts = dynamics_loss(net, y, e, objects=obj, return_parts=True)  # type: ignore[misc]
    assert parts["objects"] > 0
    net.train()
    loss = dynamics_loss(net, y, e, objects=obj)
    assert isinstance(loss, torch.Tensor)
    loss.backward()
    assert net.obj_app.weight.grad is not None and net.obj_app.weight.grad.abs().sum() > 0


def test_clip_objects_from_label_maps() -> None:
    t, s = 9, 32
    frames = np.zeros((t, s, s, 3), np.uint8)
    labels = np.zeros((t, s, s), np.uint8)
    labels[:, 4:8, 4:12] = 1  # object 0: a red 4x8 block
    frames[:, 4:8, 4:12] = (200, 20, 20)
    labels[6:, 20:24, 20:24] = 2  # object 1 appears only in the future: not a valid input
    frames[6:, 20:24, 20:24] = (20, 20, 200)
    geometry, app = clip_objects(frames, labels, None, context=4)
    assert geometry.shape == (t, MAX_OBJECTS, 6) and app.shape == (MAX_OBJECTS, APPEARANCE_DIM)
    assert np.allclose(geometry[:, 0, :2], [8 / s, 6 / s])  # centroid (x, y)
    assert app[0, -1] == 1 and app[1, -1] == 0 and app[2:, -1].sum() == 0
    assert np.allclose(app[0, :3], np.array([200, 20, 20]) / 255, atol=1e-6)
    assert app[0, 6] == pytest.approx(1.0)  # a filled box
    assert app[0, 7] == pytest.approx(4 / 12)  # h / (w + h)
    assert geometry[:4, 1, 5].max() == 0  # context rows from the context masks alone: absent


def test_shape_cues_tell_a_disc_from_a_square() -> None:
    """Same colour, same area: only the outline cues differ (a square fills ~2/π of its enclosing
    circle, a disc all of it), which is what lets a text tell a red cube from a red sphere."""
    s = 48
    yy, xx = np.mgrid[:s, :s]
    labels = np.zeros((4, s, s), np.uint8)
    labels[:, 8:20, 8:20] = 1  # a 12x12 square
    labels[:, ((yy - 30) ** 2 + (xx - 32) ** 2) <= 6.8**2] = 2  # a disc of about the same area
    frames = np.where(labels[..., None] > 0, np.uint8(180), np.uint8(0)).repeat(3, axis=-1)
    _, app = clip_objects(frames, labels, None, context=4)
    square, disc = app[0, 16], app[1, 16]  # area over the enclosing circle's
    assert square == pytest.approx(144 / (np.pi * (np.hypot(5.5, 5.5) + 0.5) ** 2), rel=1e-4)
    assert disc > 0.85 > 0.75 > square
    assert np.allclose(app[0, :6], app[1, :6])  # colour alone cannot tell them apart


def test_named_object_slot() -> None:
    objects = [{"name": "red cube"}, {"name": "red sphere"}]
    assert named_object({"skill": "push", "object": "red sphere"}, objects) == 1
    assert named_object({"skill": "move", "direction": "left"}, objects) == NO_REFERENT
    assert named_object({"skill": "reach", "object": "blue cube"}, objects) == UNKNOWN_REFERENT
    assert named_object(None, objects) == UNKNOWN_REFERENT


def test_referring_loss_learns_which_object_the_text_names() -> None:
    """Two texts, each naming the object of one appearance; supervision alone teaches the score
    (shuffled slot order, so position cannot be the answer), and the empty text learns 'none'."""
    torch.manual_seed(0)
    net = ParticleDynamics(get_preset("tiny").dynamics)
    g = torch.Generator().manual_seed(3)
    texts = torch.randn(3, 384, generator=g)  # text 0 names look 0, text 1 look 1, text 2 nothing
    looks = torch.rand(2, APPEARANCE_DIM, generator=g)
    looks[:, -1] = 1.0

    def batch(n: int) -> tuple[torch.Tensor, ObjectInputs, torch.Tensor]:
        which = torch.randint(0, 3, (n,), generator=g)
        app = torch.zeros(n, MAX_OBJECTS, APPEARANCE_DIM)
        order = torch.stack([torch.randperm(2, generator=g) for _ in range(n)])  # (n, 2) slots 0/1
        app[:, :2] = looks[order]
        target = torch.where(which < 2, (order == which[:, None]).int().argmax(1), NO_REFERENT)
        return texts[which], ObjectInputs(torch.zeros(n, 4, MAX_OBJECTS, 6), app), target

    e, obj, target = batch(64)
    with torch.no_grad():
        before = float(referring_loss(net, e, obj, target))
    opt = torch.optim.Adam([net.ref_text.weight, net.ref_app.weight], lr=3e-2)
    for _ in range(150):
        eb, ob, tb = batch(32)
        opt.zero_grad()
        referring_loss(net, eb, ob, tb).backward()
        opt.step()
    with torch.no_grad():
        pick = net.referring_logits(e, obj).argmax(1)
        probs = net.referring_probs(e, obj)
        after = float(referring_loss(net, e, obj, target))
    assert after < 0.2 * before
    assert bool((pick == target).all())
    assert torch.equal(probs[:, 2:], torch.zeros_like(probs[:, 2:]))  # padding is never named


def test_dropped_text_names_no_object() -> None:
    y = torch.zeros(4, 9, 3, 6)
    bank = TrajectoryBank(
        ["a", "b", "c", "d"], y, torch.ones(4, 8), empty=torch.zeros(8), referent=torch.tensor([0, 1, 2, 3])
    )
    rng = np.random.default_rng(0)
    e, ref = bank.text(torch.arange(4).repeat(50), rng, dropout=0.5)
    assert ref is not None
    dropped = e.abs().sum(1) == 0
    assert 0 < int(dropped.sum()) < 200
    assert bool((ref[dropped] == NO_REFERENT).all())
    assert torch.equal(ref[~dropped], torch.arange(4).repeat(50)[~dropped])


def test_simvrs_clip_objects(simvrs_small: Path, dataset: Dataset) -> None:
    clip = next(c for c in dataset if c.record.has_objects)
    geometry, app = object_slots(clip)
    names = [o["name"] for o in clip.record.provenance["objects"]]
    seen = app[:, -1] > 0
    assert 1 <= seen.sum() <= len(names)
    colours = {o["colour"] for o in clip.record.provenance["objects"]}
    assert colours  # the descriptor's colour of a seen object is that object's rendered colour
    i = int(np.flatnonzero(seen)[0])
    rgb = np.asarray(clip.record.provenance["objects"][i]["rgb"])
    assert np.argmax(app[i, :3]) == np.argmax(rgb)
    assert geometry[:4, i, 5].max() > 0


def test_session_rolls_objects_out_from_the_context_only(session: InferenceSession, dataset: Dataset) -> None:
    clip = next(c for c in dataset if c.record.has_objects)
    ctx = session.encode(clip)
    assert ctx.objects is not None and ctx.objects.geometry.shape == (1, 4, MAX_OBJECTS, 6)
    assert set(ctx.object_names) >= {o["name"] for o in clip.record.provenance["objects"]}
    pred = session.predict(clip.instruction)[0]
    assert pred.objects is not None and pred.objects.shape == (9, MAX_OBJECTS, 6)
    assert np.allclose(pred.objects[:4], ctx.objects.geometry[0].numpy())  # context rows unchanged
    # Leakage audit: the context objects come from the first C frames and label maps alone.
    future_blind = context_objects(clip, 4)["objects"]
    assert torch.equal(future_blind.geometry, ctx.objects.geometry)


def test_record_and_sinks_carry_the_objects(
    session: InferenceSession, dataset: Dataset, tmp_path: Path
) -> None:
    from acrossvam_viz import names as n
    from acrossvam_viz.record import build_record
    from acrossvam_viz.sinks.rerun_sink import RerunSink, read_rrd

    clip = next(c for c in dataset if c.record.has_objects)
    rec = build_record(session, clip, shuffled_instruction=None)
    assert rec.object_names and rec.gt_objects is not None and rec.object_colors is not None
    assert rec.gt_objects.shape == (9, len(rec.object_names), 6)
    assert rec.rollouts["correct"].prediction.objects.shape == rec.gt_objects.shape  # type: ignore[union-attr]
    path = tmp_path / "objects.rrd"
    with RerunSink(path, session_id="objects") as sink:
        sink.write(rec)
    entities = next(iter(read_rrd(path).values()))
    assert n.overlay(n.GT_OBJECTS, n.BOXES) in entities
    assert n.overlay(n.prediction_objects("correct"), n.BOXES) in entities


def test_untrained_object_model_holds_objects_still_and_extrapolates_parts() -> None:
    """With the velocity prior and a silent head the parts move at constant velocity while the
    objects stay where the context left them: objects get no velocity prior (they move only when
    pushed), so a mask's jittering centre is not extrapolated."""
    net = _trained_like()
    y, e, obj = _batch()
    torch.nn.init.zeros_(net.head.weight)
    torch.nn.init.zeros_(net.head.bias)
    y[..., 2:4], obj.geometry[..., 2:4] = 0.2, 0.2  # no scale clamping
    out = net.rollout(y[:, :4], e, objects=obj, return_objects=True)
    step = y[:, 3, :, :2] - y[:, 2, :, :2]
    torch.testing.assert_close(out[:, 8, :3, :2], y[:, 3, :, :2] + 5 * step, rtol=0, atol=1e-5)
    held = obj.geometry[:, 3:4].expand(-1, 5, -1, -1)
    torch.testing.assert_close(out[:, 4:, 3:], held, rtol=0, atol=0)
    assert (obj.geometry[:, 3, :, :2] - obj.geometry[:, 2, :, :2]).abs().max() > 1e-2  # they did move


def test_referring_score_ties_text_to_an_objects_appearance() -> None:
    """The referring score is bilinear in text and appearance and acts through two paths only: its
    vector on the object tokens and the named-object offset's input weights. With both zero the
    predictions ignore it; with either set they depend on which object the text matches, not only
    on the text (an object-order-free, per-slot signal)."""
    net = _trained_like()
    y, e, obj = _batch()
    scores = net.referring_scores(e, obj)
    assert scores.shape == (3, MAX_OBJECTS)
    torch.testing.assert_close(net.referring_scores(2 * e, obj), 2 * scores)  # linear in the text
    offset_in = net.inp.weight[:, IN_DIM:]
    with torch.no_grad():
        net.ref_vec.zero_()
        offset_in.zero_()
    silent = net.rollout(y[:, :4], e, objects=obj, return_objects=True)
    with torch.no_grad():
        net.ref_text.weight.mul_(-1.0)  # flips every score: no effect while both paths are zero
    torch.testing.assert_close(net.rollout(y[:, :4], e, objects=obj, return_objects=True), silent)
    with torch.no_grad():
        net.ref_vec.normal_(0.0, 0.5)
    by_vector = net.rollout(y[:, :4], e, objects=obj, return_objects=True)
    assert (by_vector - silent).abs().max() > 1e-3
    with torch.no_grad():
        net.ref_vec.zero_()
        offset_in.normal_(0.0, 0.5)
    by_offset = net.rollout(y[:, :4], e, objects=obj, return_objects=True)
    assert (by_offset[:, :, :3] - silent[:, :, :3]).abs().max() > 1e-3  # the parts read where it is
