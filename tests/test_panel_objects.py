"""The panel's object particles: "Show objects" draws the scene's objects in the strips, the plots and
the 3D scene (and toggles back to the parts-only views without a rollout); the numbers gain an objects
line; a parts-only checkpoint shows none of it."""

from __future__ import annotations

import dataclasses
import socket
import types
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from acrossvam_core.data.dataset import Clip, Dataset
from acrossvam_core.data.format import CONTEXT_FRAMES, PART_NAMES
from acrossvam_core.eval.objects import object_errors
from acrossvam_core.inference import InferenceSession
from acrossvam_core.model.config import get_preset
from acrossvam_core.model.world_model import build_model
from acrossvam_viz.panel import ClientPanel, ClipCatalog, PanelApp, RolloutRequest, compute_result, to_record
from acrossvam_viz.panel import _views as views
from acrossvam_viz.record import SceneObjects

pytestmark = pytest.mark.usefixtures("one_thread")
C = CONTEXT_FRAMES


@pytest.fixture(scope="module")
def catalog(dataset: Dataset) -> ClipCatalog:
    return ClipCatalog(dataset)


def _object_clip(dataset: Dataset) -> Clip:
    return next(c for c in dataset if c.split == "test" and c.record.has_objects and c.has_masks)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _panel(app: PanelApp) -> ClientPanel:
    """A client GUI on the server-wide API (no browser), after its first rollout."""
    server = app.server
    fake = types.SimpleNamespace(gui=server.gui, scene=server.scene, atomic=server.atomic, flush=server.flush,
                                 camera=types.SimpleNamespace(), client_id=7)  # fmt: skip
    app._connect(fake)  # type: ignore[arg-type]
    assert app.worker.wait_idle(60)
    return app.panels[7]


def _box_band(geom: np.ndarray, name: str, w: int, h: int) -> tuple[slice, slice]:
    """Rows and columns an object's box, dot and name may take on a (h, w) tile: the box, grown by
    the name's size on every side (the name goes above, below, right or left of it)."""
    (tw, th), base = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, views.OBJECT_FONT, 1)
    px, py, sx, sy = (float(v) for v in geom[:4])
    x0, x1 = round((px - sx / 2) * w), round((px + sx / 2) * w)
    y0, y1 = round((py - sy / 2) * h), round((py + sy / 2) * h)
    rows = slice(max(0, y0 - th - 2 * base - 4), min(h, y1 + th + base + 4))
    cols = slice(max(0, x0 - tw - 5), min(w, x1 + tw + 5))
    return rows, cols


def test_result_scores_the_objects_with_the_evaluations_code(
    session: InferenceSession, catalog: ClipCatalog
) -> None:
    clip = _object_clip(catalog.dataset)
    texts = {"correct": clip.instruction, "edited": "push the cube left"}
    res = compute_result(session, catalog, RolloutRequest(1, clip.clip_id, texts))
    obj = res.objects
    assert obj is not None and obj is catalog.objects(clip)
    assert set(obj.names) <= {o["name"] for o in clip.record.provenance["objects"]} and obj.names
    assert obj.truth.shape == (9, len(obj.names), 6) and obj.colors.shape == (len(obj.names), 3)
    rows = obj.cut(res.predictions["edited"].objects)
    assert rows is not None and rows is obj.cut(res.predictions["edited"].objects)  # the very array again
    # One number each: the evaluation's object_errors, and persistence = the last context row held.
    valid = np.ones((1, len(obj.names)), bool)
    assert res.object_errors["edited"] == pytest.approx(object_errors(rows[None], obj.truth[None], valid)[0])
    held = np.linalg.norm(rows[C - 1, :, :2] - obj.truth[C:, :, :2], axis=-1).mean()
    assert res.object_errors["persistence"] == pytest.approx(float(held))
    html = views.metrics_html(res.request.texts, res.errors, res.gap_percent, objects=res.object_errors)
    assert 'data-objects="1"' in html and f"{res.object_errors['persistence']:.4f}" in html
    assert "data-objects" not in views.metrics_html(res.request.texts, res.errors, res.gap_percent)
    rec = to_record(res, clip)  # a recorded rollout carries the objects the records' way
    assert rec.object_names == list(obj.names) and rec.gt_objects is obj.truth
    assert rec.rollouts["edited"].prediction.objects is rows


def test_strips_differ_exactly_where_object_boxes_are_drawn(
    session: InferenceSession, catalog: ClipCatalog
) -> None:
    clip = _object_clip(catalog.dataset)
    texts = {"correct": clip.instruction, "edited": clip.instruction}
    res = compute_result(session, catalog, RolloutRequest(1, clip.clip_id, texts))
    obj = res.objects
    assert obj is not None
    gt = res.gt_geometry
    on = views.prediction_strips(res.predictions, gt, objects=obj)
    off = views.prediction_strips(res.predictions, gt)
    assert np.array_equal(on["mask"], off["mask"])  # no boxes on the blend mask
    truth_on = views.clip_strips(clip.frames, gt, obj)["ground_truth"]
    truth_off = views.clip_strips(clip.frames, gt)["ground_truth"]
    h, w = clip.frames.shape[1:3]
    pairs = {k: (on[k], off[k], obj.cut(res.predictions[k].objects)) for k in res.predictions}
    pairs["ground_truth"] = (truth_on, truth_off, obj.truth)
    for row, (a, b, geom) in pairs.items():
        assert geom is not None
        changed = (a != b).any(axis=-1)
        allowed = np.zeros_like(changed)
        for i in range(5):
            left = i * (w + views.GAP)
            tile = changed[:, left : left + w]
            assert tile.any(), f"{row} t={C + 1 + i}: no object drawn"
            for j, name in enumerate(obj.names):
                band = _box_band(geom[C + i, j], name, w, h)
                allowed[band[0], left + band[1].start : left + band[1].stop] = True
                if geom[C + i, j, 5] >= views.MIN_PRESENCE:  # its box is drawn: something changed there
                    assert tile[band].any(), f"{row} t={C + 1 + i}: {name}'s box missing"
        assert not (changed & ~allowed).any(), f"{row}: pixels changed outside the object boxes"


def test_object_names_are_escaped_and_kept_apart() -> None:
    names = ('<img src=x onerror="alert(1)">', "red\u202ecube", "arm")
    obj = SceneObjects(names, np.zeros((3, 3), np.uint8), np.zeros((9, 3, 6), np.float32), np.arange(3))
    legend = views.objects_legend_html(obj)
    assert "<img" not in legend and "&lt;img src=x onerror=&quot;alert(1)&quot;&gt;" in legend
    assert "\u202e" not in legend and "red\\u202ecube" in legend
    slots = views.plot_slots(3, obj)
    assert list(slots)[:3] == list(PART_NAMES) and slots["red\\u202ecube"] == ("objects", 1)
    assert slots["arm (2)"] == ("objects", 2) and slots["arm"] == ("parts", 1)  # an object named like a part
    assert views.plot_slots(3, None) == {p: ("parts", i) for i, p in enumerate(PART_NAMES)}
    assert views.objects_legend_html(None) == ""


@pytest.fixture
def object_app(session: InferenceSession, dataset: Dataset) -> Iterator[PanelApp]:
    app = PanelApp(session, dataset, port=_free_port())
    try:
        yield app
    finally:
        app.close()


def test_show_objects_toggle_in_the_gui(object_app: PanelApp) -> None:
    """Object clip: the toggle shows (default on), boxes, Slot options, 3D lines and the objects line;
    off: today's strips, Slot list and 3D, with no new rollout; a clip without objects hides it."""
    app, panel = object_app, _panel(object_app)
    st = panel.state
    clip, res = st.clip, st.result
    assert clip is not None and res is not None and clip.record.has_objects
    obj = app.catalog.objects(clip)
    assert obj is not None and res.objects is obj
    assert panel.show_objects.visible and panel.show_objects.value
    gt = app.catalog.ground_truth(clip)
    truth = views.clip_strips(clip.frames, gt, obj)["ground_truth"]
    assert np.array_equal(panel.images["ground_truth"].image, truth)
    drawn = views.prediction_strips(res.predictions, gt, objects=obj)
    assert np.array_equal(panel.images["edited"].image, drawn["edited"])
    assert {f"objects/{k}" for k in ("ground_truth", "correct")} <= set(panel.lines)
    assert 'data-objects="1"' in panel.metrics.content
    assert all(n in panel.objects_legend.content for n in obj.names)
    assert tuple(panel.slot.options) == (*PART_NAMES, *obj.names)
    panel.slot.value = obj.names[0]
    x = panel.plots[0].data
    assert np.allclose(x[1], obj.truth[:, 0, 0]) and len(x) >= 3  # truth, then the predictions
    seq, done = res.seq, app.worker.completed
    panel.show_objects.value = False
    assert st.result is res and app.worker.completed == done and st.seq == seq  # no new rollout
    plain = views.prediction_strips(res.predictions, gt)
    for row in ("correct", "edited", "shuffled", "mask"):
        assert np.array_equal(panel.images[row].image, plain[row])
    plain_truth = views.clip_strips(clip.frames, gt)["ground_truth"]
    assert np.array_equal(panel.images["ground_truth"].image, plain_truth)
    assert not any(k.startswith(views.OBJECT_LINES) for k in panel.lines)
    assert tuple(panel.slot.options) == PART_NAMES and panel.slot.value == "gripper"
    assert panel.objects_legend.content == ""
    panel.show_objects.value = True
    assert np.array_equal(panel.images["edited"].image, drawn["edited"]) and "objects/correct" in panel.lines
    other = next(c for c in st.clip_ids if c != clip.clip_id)
    app.catalog._objects[other] = None  # a clip without objects
    panel.clip.value = other
    assert app.worker.wait_idle(60) and st.clip_id == other
    assert not panel.show_objects.visible and not any(k.startswith(views.OBJECT_LINES) for k in panel.lines)
    assert tuple(panel.slot.options) == PART_NAMES


def test_parts_only_checkpoint_shows_no_objects(dataset: Dataset) -> None:
    tiny = get_preset("tiny")
    cfg = dataclasses.replace(tiny, dynamics=dataclasses.replace(tiny.dynamics, object_slots=0))
    session = InferenceSession(build_model(cfg))
    app = PanelApp(session, dataset, port=_free_port())
    try:
        panel = _panel(app)
        clip, res = panel.state.clip, panel.state.result
        assert clip is not None and res is not None and clip.record.has_objects
        assert res.objects is None and res.object_errors == {}
        assert all(p.objects is None for p in res.predictions.values())
        assert not panel.show_objects.visible and tuple(panel.slot.options) == PART_NAMES
        assert not any(k.startswith(views.OBJECT_LINES) for k in panel.lines)
        assert "data-objects" not in panel.metrics.content and panel.objects_legend.content == ""
        gt = app.catalog.ground_truth(clip)
        plain = views.prediction_strips(res.predictions, gt)["edited"]
        assert np.array_equal(panel.images["edited"].image, plain)
        plain_truth = views.clip_strips(clip.frames, gt)["ground_truth"]
        assert np.array_equal(panel.images["ground_truth"].image, plain_truth)
    finally:
        app.close()
