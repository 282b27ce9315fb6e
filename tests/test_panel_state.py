"""The panel without a browser: instruction checks, per-client state, the latest-only worker, results,
view composition, and the GUI wiring driven by setting handle values from Python."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data.dataset import Clip, Dataset
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.world_model import load_checkpoint
from acrossvam_core.palette import PART_COLORS
from acrossvam_viz.panel import (
    MAX_INSTRUCTION_CHARS,
    ClipCatalog,
    Compared,
    Filters,
    InferenceWorker,
    PanelApp,
    PanelRecorder,
    PanelState,
    PredictionCache,
    check_instruction,
    compute_result,
    open_mcap_sink,
    to_record,
)
from acrossvam_viz.panel import _app as panel_app
from acrossvam_viz.panel import _views as views
from acrossvam_viz.panel._state import NO_PARTICLES, gap_percent

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def catalog(dataset: Dataset) -> ClipCatalog:
    return ClipCatalog(dataset)


def _without_masks(clip: Clip) -> Clip:
    return Clip(
        dataclasses.replace(clip.record, clip_id=clip.clip_id + "-nomask", has_masks=False), clip.folder
    )


@pytest.mark.parametrize(
    ("raw", "ok", "text"),
    [
        ("", False, None),
        ("  \t\n ", False, None),
        ("move  the\ngripper\x00 left ", True, "move the gripper left"),
        ("把夹爪向左移动", True, "把夹爪向左移动"),
        ("move 🤖 left 👈", True, "move 🤖 left 👈"),
        ("bad \ud800 surrogate", True, "bad surrogate"),
    ],
)
def test_check_instruction(raw: str, ok: bool, text: str | None) -> None:
    check = check_instruction(raw)
    assert check.text == text
    assert bool(check.message) != ok


def test_check_instruction_cuts_long_text() -> None:
    check = check_instruction("a" * 10_000)
    assert check.text == "a" * MAX_INSTRUCTION_CHARS and "10,000" in check.message


def test_state_filters_browse_shuffle_reset(catalog: ClipCatalog) -> None:
    st = PanelState(catalog, filters=Filters(split="test"))
    assert st.clip_ids and all(catalog.clip(c).split == "test" for c in st.clip_ids)
    first = st.clip_id
    st.step(-1)
    assert st.clip_id == st.clip_ids[-1]
    st.step(+1)
    assert st.clip_id == first
    robot = catalog.clip(first).robot  # type: ignore[arg-type]
    st.set_filters(Filters(split=None, robot=robot, protocol="standard"))
    assert all(catalog.clip(c).robot == robot and catalog.clip(c).protocol == "standard" for c in st.clip_ids)
    st.set_filters(Filters(split="test", robot="no-such-robot"))
    assert st.clip_ids == [] and "No clip" in st.message
    st.set_filters(Filters(split="test"))
    clip = st.clip
    assert clip is not None and st.instruction == clip.instruction
    split_texts = {c.instruction for c in catalog.dataset.split("test")}
    for _ in range(3):
        drawn = st.shuffle()
        assert drawn in split_texts and drawn != clip.instruction
    st.set_instruction("something else")
    st.reset()
    assert st.instruction == clip.instruction and st.shuffled == catalog.default_shuffled(clip)


def test_shuffle_never_draws_the_same_intent(catalog: ClipCatalog) -> None:
    """The panel's Shuffle follows the evaluation's rule: a text of another intent only (never a
    paraphrase of the same motion), for every clip of the fixture."""
    from acrossvam_core.data.simvrs.instructions import intent_key

    def intent(c: Clip) -> str:
        return intent_key(c.record.task, c.instruction)

    excluded = 0
    for clip in catalog.dataset:
        pool = set(catalog.shuffle_pool(clip))
        others = [c for c in catalog.dataset.split(clip.split) if c.clip_id != clip.clip_id]
        assert pool == {c.instruction for c in others if intent(c) != intent(clip)}, clip.clip_id
        excluded += sum(intent(c) == intent(clip) for c in others)
    assert excluded > 0  # the fixture has same-intent clips in a split, so the rule is exercised


def test_state_requests_and_result_order(catalog: ClipCatalog) -> None:
    st = PanelState(catalog)
    st.set_instruction("   ")
    assert st.request() is None and "empty" in st.message
    st.set_instruction("x" * 10_000)
    req = st.request()
    assert req is not None and len(req.texts["edited"]) == MAX_INSTRUCTION_CHARS and "cut" in st.message
    assert set(req.texts) == {"correct", "edited", "shuffled"} and req.texts["correct"] == st.clip.instruction
    later = st.request()
    assert later is not None and later.seq == req.seq + 1
    fake = types.SimpleNamespace(request=later, seq=later.seq)
    assert st.accept(fake) and not st.accept(types.SimpleNamespace(request=req, seq=req.seq))  # type: ignore[arg-type]


def test_siblings_share_a_group(catalog: ClipCatalog) -> None:
    group, clips = next(iter(catalog.dataset.groups().items()))
    sibs = catalog.siblings(clips[0])
    assert len(sibs) == len(clips) - 1 and all(c.group == group for c in sibs)


def test_worker_keeps_only_the_latest_request_per_client() -> None:
    gate, started, ran = threading.Event(), threading.Event(), []
    with InferenceWorker() as worker:
        blocker = worker.submit("a", lambda: started.set() or gate.wait())
        assert started.wait(10)  # the worker is busy from here on: later jobs queue
        futs = [worker.submit("a", lambda i=i: ran.append(("a", i)) or i) for i in range(5)]
        other = worker.submit("b", lambda: ran.append(("b", 0)) or "b")
        boom = worker.submit("c", lambda: 1 / 0)
        gate.set()
        assert worker.wait_idle(10)
        assert blocker.result() is True
        assert [f.cancelled() for f in futs] == [True] * 4 + [False] and futs[-1].result() == 4
        assert other.result() == "b" and ran == [("a", 4), ("b", 0)]
        assert isinstance(boom.exception(), ZeroDivisionError)
        assert worker.submit("a", lambda: "alive").result(5) == "alive"  # an error never kills the thread


def test_worker_runs_on_done_before_it_reports_idle() -> None:
    """A job that finishes at once still has its callback run in the worker thread, before idle."""
    seen: list[str] = []

    def slow_callback(_: object) -> None:
        time.sleep(0.2)
        seen.append(threading.current_thread().name)

    with InferenceWorker(name="the-worker") as worker:
        for _ in range(3):
            worker.submit("a", lambda: None, slow_callback)
            assert worker.wait_idle(10)
            assert seen and seen[-1] == "the-worker"
            seen.clear()


def test_compute_result_scores_and_caches(session: InferenceSession, catalog: ClipCatalog) -> None:
    st = PanelState(catalog)
    cache = PredictionCache()
    req = st.request()
    assert req is not None
    res = compute_result(session, catalog, req, cache)
    assert set(res.predictions) == {"correct", "edited", "shuffled"}
    assert res.errors["correct"].shape == (5,) and "persistence" in res.errors
    assert res.gap_percent == pytest.approx(
        gap_percent(res.mean_error("correct"), res.mean_error("shuffled"))
    )
    st.set_instruction("move the gripper to the left 🤖")
    calls: list[list[str]] = []
    predict = session.predict
    session.predict = lambda texts, **kw: calls.append(list(texts)) or predict(texts, **kw)  # type: ignore[method-assign]
    try:
        res2 = compute_result(session, catalog, st.request(), cache)  # type: ignore[arg-type]
    finally:
        del session.predict
    assert calls == [["move the gripper to the left 🤖"]]  # correct and shuffled came from the cache
    assert res2.predictions["correct"] is res.predictions["correct"]
    rec = to_record(res2, st.clip)  # type: ignore[arg-type]
    assert set(rec.rollouts) == {"correct", "edited", "shuffled"}
    assert rec.rollouts["edited"].metrics["trajectory_error"].shape == (5,)
    strips = views.prediction_strips(res2.predictions, res2.gt_geometry)
    assert set(strips) == {"correct", "edited", "shuffled", "mask", "warp"}
    assert all(s.shape == (128, 5 * 128 + 4 * views.GAP, 3) and s.dtype == np.uint8 for s in strips.values())
    table = views.metrics_html(
        {**res2.request.texts, "edited": "<b>move</b> & lift"}, res2.errors, res2.gap_percent
    )
    # header, 3 texts, persistence and the trajectory baselines (the tiny checkpoint has text-free)
    assert "Correct–shuffled gap" in table and table.count("<tr>") == 7
    assert {"constant_velocity", "text_free"} <= set(res2.errors) and set(res2.baselines) == {
        "constant_velocity",
        "text_free",
    }
    assert "constant velocity" in table and "text-free control" in table
    assert "&lt;b&gt;move&lt;/b&gt; &amp; lift" in table  # typed text is escaped, never markup


def test_clip_without_masks_has_frames_but_no_particles(session: InferenceSession, dataset: Dataset) -> None:
    clip = _without_masks(dataset.split("test")[0])
    catalog = ClipCatalog(Dataset(dataset.root, [clip, *dataset.split("test")], dataset.info))
    st = PanelState(catalog, particles="masks", has_proposal_encoder=True)
    assert st.clip_id == clip.clip_id and st.message == NO_PARTICLES and st.source is None
    assert st.request() is None and st.message == NO_PARTICLES
    st = PanelState(catalog)  # auto, but no proposal encoder to fall back on
    assert st.source is None and st.message.startswith(NO_PARTICLES) and "proposal encoder" in st.message
    assert catalog.ground_truth(clip) is None
    strips = views.clip_strips(clip.frames, None)
    assert strips["ground_truth"].shape == strips["persistence"].shape == (128, 656, 3)


def test_clip_without_masks_rolls_out_from_proposals(session: InferenceSession, dataset: Dataset) -> None:
    assert session.model.proposals is not None, "the tiny pipeline trains a proposal encoder"
    clip = _without_masks(dataset.split("test")[0])
    catalog = ClipCatalog(Dataset(dataset.root, [clip, *dataset.split("test")], dataset.info))
    st = PanelState(catalog, has_proposal_encoder=True)
    assert st.source == "proposals" and "mask-free proposals" in st.message and "No masks" in st.message
    req = st.request()
    assert req is not None and req.particles == "proposals" and "No masks" in st.message
    cache = PredictionCache()
    res = compute_result(session, catalog, req, cache)
    assert res.source == "proposals" and "No masks" in res.note and res.gt_geometry is None
    assert set(res.predictions) == {"correct", "edited", "shuffled"}
    assert not {"correct", "edited", "shuffled", "persistence"} & set(res.errors)  # no truth of its own
    assert res.predictions["correct"].delivered.shape == (5, 128, 128, 3)
    assert "No ground-truth particles" in views.metrics_html(req.texts, {}, None)
    rec = to_record(res, clip)
    assert rec.particle_source == "proposals" and res.note in rec.notes and not rec.has_masks
    results = {}
    for particles in ("masks", "proposals"):  # a clip with masks, both ways, through one cache
        other = PanelState(catalog, particles=particles, has_proposal_encoder=True)
        other.select(dataset.split("test")[0].clip_id)
        oreq = other.request()
        assert oreq is not None and oreq.particles == particles
        results[particles] = compute_result(session, catalog, oreq, cache)
    on_masks, on_proposals = results["masks"], results["proposals"]
    assert on_masks.note == "" and on_proposals.source == "proposals" and "No masks" not in on_proposals.note
    assert on_proposals.errors["correct"].shape == (5,)  # scored against the masks' particles
    assert on_masks.predictions["correct"] is not on_proposals.predictions["correct"]


def test_views_draw_particles_and_trajectories() -> None:
    frame = np.zeros((128, 128, 3), np.uint8)
    geom = np.array(
        [[0.5, 0.5, 0.4, 0.6, 1.0, 1.0], [0.3, 0.3, 0.1, 0.1, 1.0, 1.0], [0.7, 0.7, 0.1, 0.1, 1.0, 0.0]],
        np.float32,
    )
    out = views.draw_particles(frame, geom, reference=geom)
    assert out.any() and not frame.any()
    assert tuple(out[26, 38]) == PART_COLORS["robot"]  # the robot box's top-left corner bracket
    mask = views.mask_colors(np.linspace(0, 1, 128 * 128).reshape(1, 128, 128))
    assert mask.shape == (1, 128, 128, 3) and tuple(mask[0, 0, 0]) == (68, 1, 84)
    traj = np.random.default_rng(0).random((9, 3, 6))
    seg = views.trajectory_segments(traj, 0.1)
    assert seg.shape == (8 * 3, 2, 3) and np.allclose(seg[0, 0], [traj[0, 0, 0], 1 - traj[0, 0, 1], 0])
    data, series = views.plot_data({"ground_truth": traj, "edited": traj.copy()}, slot=2, axis=1)
    assert len(data) == len(series) == 3 and np.allclose(data[2], traj[:, 2, 1])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_gui_wiring_from_python(
    session: InferenceSession, dataset: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The client GUI built on the server-wide API (no browser): setting a handle's value fires its
    callback, as a user's edit would; bad input gives a message, never an exception."""
    pause = 1.5  # longer than the default, so a slow test machine cannot miss the window
    monkeypatch.setattr(panel_app, "PAUSE_3D_S", pause)
    app = PanelApp(session, dataset, port=_free_port())
    try:
        fake = types.SimpleNamespace(
            gui=app.server.gui,
            scene=app.server.scene,
            atomic=app.server.atomic,
            flush=app.server.flush,
            camera=types.SimpleNamespace(),
            client_id=7,
        )
        app._connect(fake)  # type: ignore[arg-type]
        panel = app.panels[7]
        assert app.worker.wait_idle(60)
        first = panel.state.result
        assert first is not None and "Rollout #" in panel.status.content
        panel.text.value = "lift the arm 🤖"
        assert app.worker.wait_idle(60)
        res, pushed = app.states[7].result, panel.pushed_at  # delivered before the worker reports idle
        assert res is not None and res.seq > first.seq and res.request.texts["edited"] == "lift the arm 🤖"
        assert not np.array_equal(panel.images["edited"].image, views.message_strip(5, 128, "rolling out…"))
        # Typing leaves the 3D scene to catch up after a pause; the 2-D views are already there.
        assert panel.lines["edited"][0] is first.predictions["edited"].geometry
        deadline = time.monotonic() + 10
        while panel.lines["edited"][0] is not res.predictions["edited"].geometry:
            assert time.monotonic() < deadline, "the 3D scene never caught up"
            time.sleep(0.05)
        assert panel.scene_at - pushed >= pause * 0.9
        panel.live3d.value = True  # "3D follows typing": the next keystroke redraws it in the same batch
        panel.text.value = "lift the arm slowly"
        assert app.worker.wait_idle(60)
        res2 = app.states[7].result
        assert res2 is not None and panel.lines["edited"][0] is res2.predictions["edited"].geometry
        panel.live3d.value = False
        panel.text.value = "lift the arm slower"
        panel.text.value = "lift the arm slowest"  # a burst: only the last text reaches the scene
        assert app.worker.wait_idle(60)
        res = app.states[7].result
        assert res is not None and res.request.texts["edited"] == "lift the arm slowest"
        time.sleep(pause * 2)
        assert panel.lines["edited"][0] is res.predictions["edited"].geometry
        panel.text.value = "   "
        assert "empty" in panel.status.content and app.states[7].result is res
        panel.robot.value = dataset[0].robot
        assert app.worker.wait_idle(60)
        assert panel.state.clip is not None and panel.state.clip.robot == dataset[0].robot
        panel.robot.value, panel.protocol.value = "all", "counterfactual"  # a group: siblings to pick from
        assert panel.sibling.visible and len(panel.sibling.options) >= 3
        panel.sibling.value = panel.sibling.options[1]
        assert app.worker.wait_idle(60)
        sib_id, sib_text = panel.sibling.options[1].split(": ", 1)
        res = panel.state.result
        assert panel.text.value == sib_text and res is not None and res.request.texts["edited"] == sib_text
        assert res.sibling == sib_id and res.errors["sibling"].shape == (5,)
        assert "future of sibling" in panel.metrics.content
    finally:
        app.close()


def test_record_writes_a_replayable_mcap(
    session: InferenceSession, catalog: ClipCatalog, tmp_path: Path
) -> None:
    from acrossvam_viz import names
    from acrossvam_viz.sinks.replay import iter_messages, read_records, replay

    st = PanelState(catalog, client_id=3)
    st.set_instruction("lift the arm")
    res = compute_result(session, catalog, st.request())  # type: ignore[arg-type]
    recorder = PanelRecorder(lambda: open_mcap_sink(tmp_path))
    recorder.event("edit", "instruction edit", st.clip_id, instruction="lift the arm", gap=float("nan"))
    recorder.rollout(res, st)
    recorder.close()
    (path,) = tmp_path.glob("panel-*.mcap")
    (back,) = read_records(path)
    assert back.clip_id == st.clip_id and set(back.rollouts) == {"correct", "edited", "shuffled"}
    np.testing.assert_array_equal(
        back.rollouts["edited"].prediction.geometry, res.predictions["edited"].geometry
    )
    np.testing.assert_array_equal(
        back.rollouts["edited"].prediction.delivered, res.predictions["edited"].delivered
    )
    events = [p for topic, _, p in iter_messages(path) if topic == names.EVENTS]
    assert [e["kind"] for e in events] == ["edit", "rollout"] and events[0]["data"]["gap"] is None
    assert events[1]["data"]["texts"]["edited"] == "lift the arm" and events[1]["data"]["client"] == 3
    replay(path, tmp_path / "panel.rrd")
    assert (tmp_path / "panel.rrd").stat().st_size > 0


def test_cli_panel_expected_errors_are_one_line(simvrs_small: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    from acrossvam_viz.cli import main

    assert main(["panel", "--data", str(simvrs_small), "--checkpoint", str(tmp_path), "--split", "nope"]) == 2
    assert main(["panel", "--data", str(simvrs_small), "--checkpoint", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("acrossvam: error: ") for line in err)


def test_second_checkpoint_adds_its_correct_text_row(
    session: InferenceSession, catalog: ClipCatalog, tiny_checkpoint: Path
) -> None:
    """``panel --compare CKPT2``: the second checkpoint's correct-text rollout is its own row, scored
    like the others and recorded as a ``compare`` rollout (the same checkpoint twice: the same frames,
    up to rounding between a batch of three texts and a batch of one)."""
    compare = Compared(InferenceSession(load_checkpoint(tiny_checkpoint).model), name="tiny-2")
    st = PanelState(catalog)
    req = st.request()
    assert req is not None
    res = compute_result(session, catalog, req, PredictionCache(), compare)
    assert set(res.predictions) == {"correct", "compare", "edited", "shuffled"}
    diff = res.predictions["compare"].delivered.astype(int) - res.predictions["correct"].delivered
    assert np.abs(diff).max() <= 2
    assert res.errors["compare"].shape == (5,)
    strips = views.prediction_strips(res.predictions, res.gt_geometry)
    assert strips["compare"].shape == strips["correct"].shape
    assert "<b>compare</b>" in views.metrics_html(req.texts, res.errors, res.gap_percent)
    again = compute_result(session, catalog, req, PredictionCache(), compare)
    assert again.predictions["compare"] is res.predictions["compare"]  # from the compare run's own cache
    assert "compare" in to_record(res, st.clip).rollouts  # type: ignore[arg-type]
    _, series = views.plot_data({k: p.geometry for k, p in res.predictions.items()}, slot=2, axis=0)
    # the edited text is the correct one here: one line for both (one cached prediction), then compare
    assert [s["label"] for s in series[1:]] == ["correct = edited", "shuffled", "compare"]
