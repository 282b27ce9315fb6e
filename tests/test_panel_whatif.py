"""What-if particles and the readable views, without a browser: moves in the panel state, their
decode and scores, the follow-through measure, the new views, and the GUI wiring from Python."""

from __future__ import annotations

import socket
import types
from pathlib import Path

import numpy as np
import pytest

from acrossvam_core.data.dataset import Dataset
from acrossvam_core.inference import InferenceSession
from acrossvam_core.palette import PART_COLORS
from acrossvam_viz.panel import (
    ClipCatalog,
    PanelApp,
    PanelRecorder,
    PanelState,
    PredictionCache,
    compute_result,
)
from acrossvam_viz.panel import _views as views
from acrossvam_viz.panel._whatif import apply_moves, decoded_shift

pytestmark = pytest.mark.usefixtures("one_thread")
GRIPPER, LAST = 2, 4  # slot index, future step index (t = 9)


@pytest.fixture(scope="module")
def catalog(dataset: Dataset) -> ClipCatalog:
    return ClipCatalog(dataset)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_moves_in_the_state_and_the_request(catalog: ClipCatalog) -> None:
    st = PanelState(catalog)
    assert st.request().moves == ()  # type: ignore[union-attr]
    assert st.move(GRIPPER, LAST, 0.1, -0.05) and not st.move(GRIPPER, LAST, 0.1, -0.05)  # unchanged
    st.move(0, 1, 0.02, 0.0)
    assert st.request().moves == ((0, 1, 0.02, 0.0), (GRIPPER, LAST, 0.1, -0.05))  # type: ignore[union-attr]
    for bad in ((3, 0, 0.1, 0.0), (0, 5, 0.1, 0.0), (0, 0, float("nan"), 0.0), (0, 0, 1.5, 0.0)):
        with pytest.raises(ValueError):
            st.move(*bad)
    assert st.clear_moves(0) and set(st.moves) == {(GRIPPER, LAST)}  # the per-particle reset
    assert st.move(GRIPPER, LAST, 0.0, 0.0) and st.moves == {}  # a zero move is no move
    st.move(GRIPPER, LAST, 0.1, 0.0)
    st.step(1)
    assert st.moves == {}  # another clip starts without moves


def test_what_if_row_decodes_the_moved_particles(session: InferenceSession, catalog: ClipCatalog) -> None:
    st = PanelState(catalog)
    cache = PredictionCache()
    plain = compute_result(session, catalog, st.request(), cache)  # type: ignore[arg-type]
    assert "what_if" not in plain.predictions and plain.what_if is None
    st.move(GRIPPER, LAST, 12 / 128, -6 / 128)
    res = compute_result(session, catalog, st.request(), cache)  # type: ignore[arg-type]
    edited, wi = res.predictions["edited"], res.predictions["what_if"]
    assert edited is plain.predictions["edited"]  # the text's prediction came from the cache
    np.testing.assert_array_equal(wi.geometry, apply_moves(edited.geometry, res.request.moves))
    assert wi.geometry[8, GRIPPER, 0] == pytest.approx(edited.geometry[8, GRIPPER, 0] + 12 / 128)
    np.testing.assert_array_equal(wi.delivered[:LAST], edited.delivered[:LAST])  # unmoved frames reused
    assert not np.array_equal(wi.proposal[LAST], edited.proposal[LAST])
    assert res.errors["what_if"].shape == (5,) and res.errors["what_if"][LAST] != res.errors["edited"][LAST]
    np.testing.assert_array_equal(res.errors["what_if"][:LAST], res.errors["edited"][:LAST])
    assert res.what_if is not None and set(res.what_if.frame_metrics) == {"what_if", "edited"}
    assert res.what_if.frame_metrics["what_if"]["psnr"].shape == (5,)
    (follow,) = res.what_if.follow
    assert (follow.slot, follow.step, follow.asked) == (GRIPPER, LAST, (12.0, -6.0))
    again = compute_result(session, catalog, st.request(), cache)  # type: ignore[arg-type]
    assert again.predictions["what_if"] is wi  # cached by (clip, source, text, moves)
    table = views.metrics_html(res.request.texts, res.errors, res.gap_percent, what_if=res.what_if)
    assert "what-if" in table and "edited text + your moves" in table and "gripper</b> t = 9" in table
    assert "PSNR" in table and "render r_t" in table
    strips = views.prediction_strips(res.predictions, res.gt_geometry)
    assert strips["what_if"].shape == strips["edited"].shape


def test_decoded_shift_finds_a_moved_patch() -> None:
    rng = np.random.default_rng(0)
    before = np.full((128, 128, 3), 90, np.uint8)
    before[50:62, 40:60] = rng.integers(0, 255, (12, 20, 3), dtype=np.uint8)
    box = np.array([50 / 128, 56 / 128, 20 / 128, 12 / 128, 1.0, 1.0])
    after = np.full_like(before, 90)
    after[47:59, 52:72] = before[50:62, 40:60]  # moved (+12, -3)
    assert decoded_shift(before, after, box, 20) == (12, -3)
    assert decoded_shift(before, before, box, 20) == (0, 0)
    flat = np.full_like(before, 90)
    assert decoded_shift(flat, flat, box, 20) == (0, 0)  # no evidence of motion reads as none


def test_readable_views() -> None:
    traj = np.random.default_rng(1).random((9, 3, 6))
    other = traj + 0.01
    data, series = views.plot_data({"ground_truth": traj, "correct": other, "edited": other}, 0, 0)
    assert [s["label"] for s in series[1:]] == ["ground truth", "correct = edited"] and len(data) == 3
    _, series = views.plot_data({"sibling_ground_truth": traj, "what_if": other}, 0, 1)
    assert series[1]["dash"] == (2.0, 3.0) and series[2]["label"] == "what-if"
    legend = views.legend_html()
    assert "what-if" in legend and "sibling's ground truth" in legend and "gripper (green)" in legend
    frames = np.zeros((4, 128, 128, 3), np.uint8)
    masks = np.zeros((4, 3, 128, 128), bool)
    masks[:, 2, 60:80, 60:80] = True
    ctx = views.context_strip(frames, traj[:4] * 0, masks)
    assert ctx.shape == (128, 4 * 128 + 3 * views.GAP, 3)
    assert tuple(ctx[60, 70]) == PART_COLORS["gripper"]  # the proposal's outline
    big = views.zoom_image(frames[0], traj[4], traj[4], 4)
    assert big.shape == (512, 512, 3) and big.any()
    seg = views.axis_segments(9, 0.05)
    assert seg.shape[1:] == (2, 3) and np.isclose(seg[:, :, 2].max(), 8 * 0.05)
    stale = views.stale_html(7, "<nothing> to roll out")
    assert "rollout #7" in stale and "&lt;nothing&gt;" in stale and 'data-stale="1"' in stale
    assert views.slot_names(3) == ("robot", "arm", "gripper")


def test_what_if_gui_wiring_and_recording(
    session: InferenceSession, dataset: Dataset, tmp_path: Path
) -> None:
    """The what-if controls, the 3D handle, the stale marking and the Record note, driven from Python
    (setting a handle's value fires its callback, as the browser's update would)."""
    from acrossvam_viz import names
    from acrossvam_viz.sinks.replay import iter_messages, read_records

    app = PanelApp(session, dataset, port=_free_port(), record_dir=tmp_path)
    try:
        server = app.server
        fake = types.SimpleNamespace(
            gui=server.gui, scene=server.scene, atomic=server.atomic, flush=server.flush,
            camera=types.SimpleNamespace(), client_id=7,
        )  # fmt: skip
        app._connect(fake)  # type: ignore[arg-type]
        panel, st = app.panels[7], app.states[7]
        assert app.worker.wait_idle(60) and st.result is not None
        assert str(tmp_path.resolve()) in panel.record_note.content
        panel.record.value = True
        assert "Recording to" in panel.record_note.content and ".mcap" in panel.record_note.content
        wi = panel.what_if
        assert wi.key == (GRIPPER, LAST) and wi.handle is not None and wi.handle.visible
        wi.dx.value = 12.0
        assert app.worker.wait_idle(60)
        wi.dy.value = -6.0
        assert app.worker.wait_idle(60)
        res = st.result
        assert res is not None and res.request.moves == ((GRIPPER, LAST, 12 / 128, -6 / 128),)
        assert panel.images["what_if"].visible and "What-if particles" in panel.metrics.content
        # the warp row follows the moved particles while there are moves
        assert panel.shown["warp"] is res.predictions["what_if"]
        assert panel.images["warp"].label == views.WARP_LABELS["what_if"]
        assert "gripper t = 9: (+12.0, -6.0) px" in wi.note.content
        base = res.predictions["edited"].geometry[8, GRIPPER]
        assert np.allclose(wi.handle.position[:2], (base[0] + 12 / 128, 1 - (base[1] - 6 / 128)))
        wi.handle.position = (wi.handle.position[0] - 4 / 128, wi.handle.position[1], wi.handle.position[2])
        wi.on_drag(None)  # what the browser's drag update calls
        assert app.worker.wait_idle(60)
        assert st.result.request.moves[0][2] == pytest.approx(8 / 128)  # type: ignore[union-attr]
        assert wi.dx.value == pytest.approx(8.0)
        wi.frame.value = "5"  # another frame: its own (empty) move
        assert wi.dx.value == 0 and wi.dy.value == 0
        with panel.lock:  # what "Reset this particle" runs (a button cannot be clicked from Python)
            assert panel._cleared(st.clear_moves(GRIPPER))
            panel._submit("particle_edit")
        assert app.worker.wait_idle(60) and not panel.images["what_if"].visible
        assert panel.shown["warp"] is st.result.predictions["edited"]  # type: ignore[union-attr]
        assert panel.images["warp"].label == views.WARP_LABELS["edited"]
        panel.text.value = "   "  # nothing to roll out: the shown rollout is marked stale
        assert "Stale" in panel.metrics.content and "(stale: rollout #" in panel.images["edited"].label
        panel.text.value = "lift the arm"
        assert app.worker.wait_idle(60) and "Stale" not in panel.metrics.content
        assert panel.images["edited"].label == views.ROW_LABELS["edited"]
        assert panel.images["warp"].label == views.WARP_LABELS["edited"]
    finally:
        app.close()
    (path,) = tmp_path.glob("panel-*.mcap")
    kinds = [p["kind"] for topic, _, p in iter_messages(path) if topic == names.EVENTS]
    assert "particle_edit" in kinds and "record_start" in kinds
    assert any("what_if" in r.rollouts for r in read_records(path))


def test_recorder_names_its_destination(tmp_path: Path) -> None:
    from acrossvam_viz.panel import open_mcap_sink

    rec = PanelRecorder(lambda: open_mcap_sink(tmp_path))
    assert rec.destination is None  # opened on first use
    rec.event("record_start", "on", None)
    assert rec.destination is not None and rec.destination.parent == tmp_path
    rec.close()
    assert rec.destination.exists()
