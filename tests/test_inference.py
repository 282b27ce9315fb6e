"""The inference session and the leakage audit of App. A."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data import open_dataset
from acrossvam_core.data.dataset import Clip
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.world_model import load_checkpoint


def _perturbed(clip: Clip) -> Clip:
    """The same clip with every future frame, mask and depth value changed."""
    other = copy.copy(clip)
    rng = np.random.default_rng(0)
    frames, masks = clip.frames.copy(), clip.masks.copy()  # type: ignore[union-attr]
    frames[4:] = rng.integers(0, 255, frames[4:].shape, dtype=np.uint8)
    masks[4:] = False
    masks[4:, :, 10:30, 10:30] = True
    other.__dict__.update(frames=frames, masks=masks)
    if clip.depth is not None:
        depth = clip.depth.copy()
        depth[4:] = 9.0
        other.__dict__["depth"] = depth
    other.__dict__["clip_id"] = clip.clip_id  # property source stays the record
    return other


@pytest.mark.parametrize("particles", ["masks", "proposals"])
def test_leakage_audit_future_inputs_do_not_change_predictions(
    session: InferenceSession, simvrs_small: Path, particles: str
) -> None:
    clip = open_dataset(simvrs_small).split("test")[0]
    texts = [clip.instruction, "move the gripper left"]
    session._contexts.clear()
    a = session.encode(clip, particles) and session.predict(texts)
    session._contexts.clear()
    ctx = session.encode(_perturbed(clip), particles)
    assert ctx.sourced is not None and ctx.sourced.source == particles
    b = session.predict(texts)
    for pa, pb in zip(a, b, strict=True):
        for name in (
            "geometry",
            "delivered",
            "raw",
            "fixed_alpha",
            "proposal",
            "mask",
            "alpha",
            "persistence",
        ):
            np.testing.assert_array_equal(getattr(pa, name), getattr(pb, name), err_msg=name)


def test_predict_shapes_and_batching(session: InferenceSession, simvrs_small: Path) -> None:
    clip = open_dataset(simvrs_small).split("test")[1]
    session.encode(clip)
    preds = session.predict(["move left", "move right", ""])
    assert len(preds) == 3
    p = preds[0]
    assert (
        p.geometry.shape == (9, 3, 6)
        and p.delivered.shape == (5, 128, 128, 3)
        and p.delivered.dtype == np.uint8
    )
    assert p.mask.shape == (5, 128, 128) and p.mask.min() >= 0 and p.mask.max() <= 1
    np.testing.assert_array_equal(p.geometry[:4], preds[1].geometry[:4])  # context rows are the input
    single = session.predict("move left")[0]
    np.testing.assert_allclose(single.geometry, p.geometry, atol=1e-5)


def test_clip_without_masks_uses_proposals(session: InferenceSession, droid_dataset: Path) -> None:
    clip = open_dataset(droid_dataset)[0]
    with pytest.raises(ValueError, match="no masks"):
        session.encode(clip, "masks")
    ctx = session.encode(clip)  # auto: no masks → proposals, and it says so
    assert ctx.sourced is not None and ctx.sourced.source == "proposals"
    assert "proposals" in ctx.sourced.note
    assert ctx.particles.geometry.shape == (1, 4, 3, 6)
    (pred,) = session.predict(clip.instruction or "move the gripper left")
    assert pred.delivered.shape == (5, 128, 128, 3) and np.isfinite(pred.geometry).all()


def test_decode_on_two_threads_equals_one_call(tiny_checkpoint: Path, simvrs_small: Path) -> None:
    """Frames generated in runs on two threads (with their step offsets), masks computed as the runs
    arrive, are the single call's frames, for one text and a batch."""
    model = load_checkpoint(tiny_checkpoint).model
    serial, parallel = InferenceSession(model), InferenceSession(model, decode_workers=2)
    try:
        clip = open_dataset(simvrs_small).split("test")[0]
        texts = [clip.instruction, "move the gripper left"]
        serial.encode(clip)
        parallel.encode(clip)
        pairs = [*zip(serial.predict(texts), parallel.predict(texts), strict=True)]
        pairs += [*zip(serial.predict("lift it"), parallel.predict("lift it"), strict=True)]
        for a, b in pairs:
            for name in ("geometry", "delivered", "raw", "fixed_alpha", "proposal", "mask", "alpha"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert parallel._pool is not None  # the parts really went through the pool
    finally:
        parallel.close()
    with pytest.raises(ValueError, match="decode_workers"):
        InferenceSession(model, decode_workers=3)


def test_step_offset_changes_the_decode(session: InferenceSession, simvrs_small: Path) -> None:
    """The prior is conditioned on the future step: a part must pass its own first step."""
    import torch

    from acrossvam_core.inference import decode_future

    ctx = session.encode(open_dataset(simvrs_small).split("test")[0])
    future = session.rollout("move left").geometry[:, 4:]
    whole = decode_future(session.model, session.stack, ctx, future)["raw"]
    tail = decode_future(session.model, session.stack, ctx, future[:, 3:], first_step=4)["raw"]
    wrong = decode_future(session.model, session.stack, ctx, future[:, 3:])["raw"]
    assert torch.equal(tail, whole[3:])
    assert not torch.equal(wrong, whole[3:])


@pytest.mark.parametrize("steps", [2, 3, 5])
def test_pipelined_decode_any_length(session: InferenceSession, simvrs_small: Path, steps: int) -> None:
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from acrossvam_core.inference import decode_future, decode_future_pipelined

    ctx = session.encode(open_dataset(simvrs_small).split("test")[0])
    future = session.rollout(["move left", "lift"]).geometry[:, 4 : 4 + steps]
    with ThreadPoolExecutor(2) as pool:
        two = decode_future_pipelined(session.model, session.stack, ctx, future, pool)
    one = decode_future(session.model, session.stack, ctx, future)
    for key in ("raw", "mask", "delivered", "fixed_alpha", "proposal", "alpha"):
        assert torch.equal(two[key], one[key]), key


def test_pipelined_decode_reports_a_failure_instead_of_hanging(
    session: InferenceSession, simvrs_small: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from concurrent.futures import ThreadPoolExecutor

    from acrossvam_core import inference

    ctx = session.encode(open_dataset(simvrs_small).split("test")[0])
    future = session.rollout("move left").geometry[:, 4:]
    real, calls = inference._generate, []

    def flaky(*args: object) -> object:
        calls.append(args)
        if len(calls) == 2:  # one of thread A's runs
            raise RuntimeError("boom")
        return real(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(inference, "_generate", flaky)
    with ThreadPoolExecutor(2) as pool, pytest.raises(RuntimeError, match="boom"):
        inference.decode_future_pipelined(session.model, session.stack, ctx, future, pool)


def test_decode_reuses_the_frames_of_unchanged_steps(
    session: InferenceSession, simvrs_small: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``decode(reuse=base)`` decodes only the steps whose geometry moved, each at its own step, and
    gives the full decode's frames (the others are the base's): a what-if move costs a frame."""
    import torch

    from acrossvam_core import inference
    from acrossvam_core.model.particles import Particles

    session.encode(open_dataset(simvrs_small).split("test")[0])
    (base,) = session.predict("move left")
    geom = torch.from_numpy(base.geometry.copy())[None]
    geom[0, 5, 0, 0] += 0.05  # future step 2 (index 1)
    geom[0, 8, 2, :2] += torch.tensor([0.1, -0.05])  # the last one
    (full,) = session.decode(["what if"], Particles(geometry=geom))
    real, calls = inference.decode_future, []

    def counted(*args: object, **kw: object) -> object:
        calls.append((args[3].shape[1], kw["first_step"]))  # type: ignore[attr-defined]
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(inference, "decode_future", counted)
    (part,) = session.decode(["what if"], Particles(geometry=geom), reuse=base)
    assert calls == [(1, 2), (1, 5)]
    for name in ("delivered", "raw", "fixed_alpha", "proposal", "mask", "alpha"):
        # The moved frames as in a full decode: the renderer (fp32) exactly, the bf16 decoder up to the
        # rounding its kernels give a batch of one rather than five (as for one text against three).
        a, b = getattr(part, name).astype(np.float64), getattr(full, name).astype(np.float64)
        tol = 0 if name in ("proposal", "alpha") else 2 if a.max() > 1 else 0.02
        assert np.abs(a - b).max() <= tol and (a != b).mean() < 1e-2, name
        np.testing.assert_array_equal(getattr(part, name)[[0, 2, 3]], getattr(base, name)[[0, 2, 3]])
    assert not np.array_equal(part.proposal[4], base.proposal[4])  # the moved particle is rendered
    np.testing.assert_array_equal(part.geometry, geom[0].numpy())
    assert part.instruction == "what if" and base.geometry[5, 0, 0] != part.geometry[5, 0, 0]
    np.testing.assert_array_equal(part.warp, full.warp)  # the warp follows every step's geometry
    np.testing.assert_array_equal(part.warp[[0, 2, 3]], base.warp[[0, 2, 3]])  # type: ignore[index]
    with pytest.raises(ValueError, match="one instruction"):
        session.decode(["a", "b"], Particles(geometry=geom.expand(2, -1, -1, -1)), reuse=base)


def test_decode_precision_follows_the_cpu(
    session: InferenceSession, simvrs_small: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``auto`` decodes in fp32 where the CPU has no native bf16 (oneDNN would emulate it), else in
    bf16; switching re-encodes the contexts, and the frames agree up to bf16 rounding."""
    import torch

    from acrossvam_core import inference

    monkeypatch.setattr(inference, "native_bf16", lambda: False)
    assert inference.decode_dtype("auto") == torch.float32
    monkeypatch.setattr(inference, "native_bf16", lambda: None)  # flags unknown: the default stack's
    assert inference.decode_dtype("auto") == inference.decode_dtype("bf16") == torch.bfloat16
    with pytest.raises(ValueError, match="decode precision"):
        inference.decode_dtype("fp16")
    clip = open_dataset(simvrs_small).split("test")[0]
    other = InferenceSession(session.model)
    other.encode(clip)
    (a,) = other.predict("lift the arm")
    other.set_decode_dtype(torch.float32)
    assert other.context is None and other.stack.dtype == torch.float32 and not other._contexts
    other.encode(clip)
    (b,) = other.predict("lift the arm")
    np.testing.assert_array_equal(a.geometry, b.geometry)  # the dynamics never ran in the stack's dtype
    assert np.abs(a.delivered.astype(float) - b.delivered).mean() < 2.0


def test_the_warp_of_unmoved_particles_is_the_last_context_frame(
    session: InferenceSession, simvrs_small: Path
) -> None:
    """Every future step at the context's last particles: the warp gives back x_C (the clip's hard
    part masks select the parts); a moved gripper moves only pixels near its box."""
    import torch

    from acrossvam_core.model.particles import Particles

    clip = open_dataset(simvrs_small).split("test")[0]
    session.encode(clip)
    (base,) = session.predict("move left")
    assert base.warp is not None and base.warp.shape == (5, 128, 128, 3) and base.warp.dtype == np.uint8
    geom = torch.from_numpy(base.geometry.copy())[None]
    geom[0, 4:] = geom[0, 3]
    (still,) = session.decode(["still"], Particles(geometry=geom))
    assert still.warp is not None
    last = np.asarray(clip.frames[3]).astype(np.int16)
    assert np.abs(still.warp.astype(np.int16) - last).max() <= 1
    geom[0, 8, 2, :2] += torch.tensor([0.1, 0.0])  # the gripper, 12.8 px right at the last step
    (moved,) = session.decode(["moved"], Particles(geometry=geom))
    assert moved.warp is not None
    changed = np.abs(moved.warp[4].astype(np.int16) - last).max(-1) > 8
    np.testing.assert_array_equal(moved.warp[:4], still.warp[:4])
    x0, y0 = (base.geometry[3, 2, :2] * 128).astype(int)
    ys, xs = np.nonzero(changed)
    assert changed.any() and np.abs(ys - y0).max() < 40 and np.abs(xs - x0).max() < 60
