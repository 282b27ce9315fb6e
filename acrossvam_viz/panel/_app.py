"""The viser app: one GUI (and one :class:`PanelState`) per browser client over one shared session.

Callbacks run in viser's thread pool and touch only their own client's state (serialised per client
by a lock); rollouts go through the single :class:`InferenceWorker`, which also composes the view
strips: one edit is one job on the server and, on the wire, only the views that changed (a row whose
prediction came from the cache keeps its strip: no composing or PNG encoding for it).

Layout: the left panel holds the clip, the text (with the numbers) and the what-if particle controls
(:class:`~._widgets.WhatIfControls`); the 3D (x, y, t) scene in the middle holds the trajectories over
the context frame, labelled axes with t ticks, and the what-if drag handle; the right panel's tabs
hold the view rows (t = 5…9), a zoom viewer (:class:`~._widgets.ZoomViewer`) and the x / y plots (a
hidden tab is not drawn by the browser, so the plots cost a typed edit nothing until shown).

While the user types, a result's 2-D views go out as GUI-only message batches (the strips, then the
plots and numbers), which the browser applies at once, and the 3-D scene (and the zoom) catch up
:data:`PAUSE_3D_S` after the typing pauses: in a browser that renders WebGL in software every scene
change costs a burst of frames (~40 ms each in headless Chromium on this machine's 2 cores), which would
otherwise double every keystroke's round trip. Every other action (clip, Roll out, Shuffle, sibling,
Reset, a what-if move) redraws the 3-D scene with the 2-D views, and the "3D follows typing" toggle
makes typing do so too.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import Future
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import viser
from viser._messages import RemoveNotificationMessage

from acrossvam_core.data.dataset import Dataset
from acrossvam_core.data.format import CONTEXT_FRAMES, PROTOCOLS, SPLITS
from acrossvam_core.errors import UsageError
from acrossvam_core.inference import InferenceSession, decode_dtype
from acrossvam_core.runtime import keep_freed_memory
from acrossvam_core.sources import check_particles
from acrossvam_viz.display_text import display_options, display_text
from acrossvam_viz.panel import _views as views
from acrossvam_viz.panel._guard import ConnectionGuard, check_port_free, guarding, netloc
from acrossvam_viz.panel._recorder import PanelRecorder, open_mcap_sink
from acrossvam_viz.panel._state import (
    ClipCatalog,
    Compared,
    Filters,
    PanelResult,
    PanelState,
    PredictionCache,
    RolloutRequest,
    compute_result,
)
from acrossvam_viz.panel._widgets import WhatIfControls, ZoomViewer
from acrossvam_viz.panel._worker import InferenceWorker
from acrossvam_viz.record import SceneObjects
from acrossvam_viz.sinks.base import Sink

ANY = "all"
PICK = "(pick a sibling: same context, other text)"
ROWS = ("context", "ground_truth", "persistence", "correct", "edited", "warp", "what_if", "shuffled", "mask")
CLIP_ROWS = ("context", "ground_truth", "persistence")  # drawn per clip; the others per rollout
Z_SCALE = 0.05  # scene height per frame of the (x, y, t) trajectories (the image is 1 × 1)
PAUSE_3D_S = 0.4  # a typing pause this long brings the 3D scene (and the zoom) up to the last typed text
WEBGL_NOTICE = "webgl-software-rendering"  # the id of viser's client notice about software WebGL
Kind = Literal["clip", "text", "edit", "typing", "move", "view"]


def _put(handle: Any, value: object) -> None:
    """Set a GUI input's value (viser's typing marks ``value`` read-only on the concrete handles)."""
    handle.value = value


def hide_webgl_notice(client: viser.ClientHandle) -> None:
    """Close viser's "Software WebGL rendering detected" notice in this client: viser has no option
    for it, but the client hides any notification whose id the server names in a remove message, and
    this notice has a fixed id. (The panel says the same in its own words: see ``live3d``'s hint.)"""
    conn = getattr(client, "_websock_connection", None)  # viser's per-client connection
    if conn is not None:
        conn.queue_message(RemoveNotificationMessage(WEBGL_NOTICE))


class ClientPanel:
    """One browser client's GUI, 3D scene and :class:`PanelState`."""

    def __init__(self, app: PanelApp, client: viser.ClientHandle) -> None:
        self.app, self.client, self.lock, self.quiet = app, client, threading.RLock(), False
        self.pushed_at = 0.0  # perf_counter when the last result's views were queued for the browser
        self.scene_at = 0.0  # perf_counter when the 3D trajectories were last queued
        self._catch_up: threading.Timer | None = None
        self.closed = False
        self.lines: views.Lines = {}
        # Dataset text is shown through display_text: each dropdown maps its labels back to indices,
        # and the Instruction box remembers (what it shows, the raw text it stands for).
        self.robots = app.catalog.dataset.robots
        self.robot_labels = display_options(self.robots)
        self.clip_labels: dict[str, int] = {}
        self.sibling_labels: dict[str, int] = {}
        self.text_shown = ("", "")
        self.shown: dict[str, object] = {}  # view row -> the prediction its strip shows
        self.context_for: str | None = None  # the clip whose context row is drawn
        self.stale = False  # the rows and numbers are marked as an older rollout's
        self.warp_source = "edited"  # whose particles the warp row shows: "edited" or "what_if"
        self.metrics_body = ""
        st = self.state = PanelState(
            app.catalog,
            client_id=client.client_id,
            filters=Filters(split=app.split),
            particles=app.particles,
            has_proposal_encoder=app.session.model.proposals is not None,
        )
        gui = client.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.main_panel.dock_left()
        self._build_controls(gui)
        self.what_if = WhatIfControls(
            gui, client.scene, Z_SCALE, st.slots, self._callback("move", self._drag)
        )
        self._build_views(gui)
        client.camera.position, client.camera.look_at = (0.5, -0.55, 1.05), (0.5, 0.5, 0.12)
        client.scene.configure_default_lights(cast_shadow=False)  # no shadow passes: cheap re-renders
        self._bind_all()
        hide_webgl_notice(client)
        with self.lock:
            self._show_clip()
            self._submit()

    def _build_controls(self, gui: viser.GuiApi) -> None:
        """The Clip and Text folders of the left panel."""
        st = self.state
        with gui.add_folder("Clip"):
            self.split = gui.add_dropdown("Split", (ANY, *SPLITS), initial_value=self.app.split or ANY)
            self.robot = gui.add_dropdown("Robot", (ANY, *self.robot_labels), initial_value=ANY)
            self.protocol = gui.add_dropdown("Protocol", (ANY, *PROTOCOLS), initial_value=ANY)
            self.clip = gui.add_dropdown("Clip", st.clip_ids or ("(none)",))
            self.browse = gui.add_button_group("Browse", ("Previous", "Next"))
            self.info = gui.add_html("")  # HTML with every field escaped (views.clip_info_html)
            self.show_objects = gui.add_checkbox(
                "Show objects", True, visible=False, hint="the scene's objects (object slots of this "
                "checkpoint) in the frame strips, the plots' Slot list and the 3D scene"
            )  # fmt: skip
        with gui.add_folder("Text"):
            self.text = gui.add_text("Instruction", display_text(st.instruction))
            self.sibling = gui.add_dropdown("Sibling instruction", (PICK,), visible=False)
            self.shuffled = gui.add_text("Shuffled text", display_text(st.shuffled or ""), disabled=True)
            self.roll, self.shuffle = gui.add_button("Roll out"), gui.add_button("Shuffle")
            self.reset = gui.add_button("Reset")
            self.record = gui.add_checkbox("Record", False, hint=self.app.record_hint)
            # HTML, not markdown: these change on every edit, and the browser sets HTML as is.
            self.record_note = gui.add_html(views.paragraph(self.app.record_hint))
            self.status, self.metrics = gui.add_html(""), gui.add_html("")

    def _build_views(self, gui: viser.GuiApi) -> None:
        """The right panel: the view rows (t = 5…9), the zoom viewer and the trajectory plots."""
        panel = gui.add_panel()
        panel.dock_right()
        panel.set_width(690)
        with panel.add_tab("Views, t = 5…9"):
            gui.add_html(views.legend_html())
            self.objects_legend = gui.add_html("")  # the clip's objects, names escaped
            blank = np.full((128, 656, 3), 255, np.uint8)
            # PNG keeps the 1-pixel overlays crisp (JPEG's chroma subsampling smears their colours).
            self.images = {r: gui.add_image(blank, label=self.app.row_labels[r], format="png")
                           for r in self.app.rows}  # fmt: skip
            self.images["mask"].format = "jpeg"
            self.images["what_if"].visible = False  # until a particle is moved
        with panel.add_tab("Zoom"):
            self.zoom = ZoomViewer(gui, {r: self.app.row_labels[r] for r in self.app.rows})
        with panel.add_tab("Plots"):
            self.slot_labels = views.plot_slots(self.state.slots, None)
            self.slot = gui.add_dropdown("Slot", tuple(self.slot_labels), initial_value="gripper")
            self.live3d = gui.add_checkbox(
                "3D follows typing",
                False,
                hint=f"on: the 3D trajectories redraw on every keystroke; off: {PAUSE_3D_S:g} s after "
                "typing pauses (a browser rendering WebGL in software spends ~40 ms on every 3D frame)",
            )
            zeros, series = views.plot_data({k: np.zeros((9, 3, 6)) for k in views.SOURCES}, 0, 0)
            kw: dict[str, Any] = {"scales": {"x": {"time": False}}, "aspect": 2.0, "legend": {"live": False}}
            self.plots = [
                gui.add_uplot(zeros, series, title=f"{a} (image fraction) vs frame t", **kw) for a in "xy"
            ]

    def _bind_all(self) -> None:
        st, wi = self.state, self.what_if
        for h in (self.split, self.robot, self.protocol):
            self._bind(h, "clip", self._filter)
        self._bind(self.clip, "clip", self._pick_clip)
        self._bind(
            self.browse, "clip", lambda: st.step(-1 if self.browse.value == "Previous" else 1) is not None
        )
        self._bind(self.reset, "clip", st.reset)
        self._bind(self.roll, "text", self._edit)
        self._bind(self.text, "typing", self._edit)
        self._bind(self.sibling, "edit", self._pick_sibling)
        self._bind(self.shuffle, "edit", self._shuffle)
        self._bind(self.record, "view", self._toggle_record)
        self._bind(self.slot, "view", lambda: st.result is not None and self._show_plots(st.result))
        self._bind(self.live3d, "view", lambda: st.result is not None and self._show_3d(st.result))
        self._bind(self.show_objects, "view", self._toggle_objects)
        moves: tuple[Any, ...] = (wi.dx, wi.dy)
        for h in moves:
            self._bind(h, "move", self._move)
        self._bind(wi.reset, "move", lambda: self._cleared(st.clear_moves(wi.key[0])))
        self._bind(wi.reset_all, "move", lambda: self._cleared(st.clear_moves()))
        picks: tuple[Any, ...] = (wi.slot, wi.frame, wi.drag3d)
        for h in picks:
            self._bind(h, "view", self._pick_move)
        zoom: tuple[Any, ...] = (self.zoom.row, self.zoom.frame)
        for h in zoom:
            self._bind(h, "view", self._show_zoom)

    def _bind(self, handle: Any, kind: Kind, action: Callable[[], bool]) -> None:
        """Run ``action`` on a user's update or click (see :meth:`_callback`)."""
        (handle.on_click if isinstance(handle, viser.GuiButtonHandle | viser.GuiButtonGroupHandle)
         else handle.on_update)(self._callback(kind, action))  # fmt: skip

    def _callback(self, kind: Kind, action: Callable[[], bool]) -> Callable[[Any], None]:
        """A callback that runs ``action`` (serialised per client; echoes of the panel's own writes
        ignored). If it returns True: ``clip`` redraws the clip's views and rolls out, ``text`` rolls
        out, ``edit`` records the edit (when recording) and rolls out, ``typing`` does the same with the
        3D scene left to catch up after a pause, ``move`` records a particle edit and rolls out,
        ``view`` does no more."""

        def callback(_: Any) -> None:
            with self.lock:
                if self.quiet:
                    return
                try:
                    if action() and kind != "view":
                        if kind == "clip":
                            self._show_clip()
                        event = {"edit": "edit", "typing": "edit", "move": "particle_edit"}.get(kind)
                        self._submit(event, typed=kind == "typing")
                except Exception as err:  # a bad input must never freeze or kill the panel
                    self.status.content = views.paragraph(f"Error: {type(err).__name__}: {err}", True)

        return callback

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Ignore the update callbacks of the panel's own writes (nestable)."""
        before, self.quiet = self.quiet, True
        try:
            yield
        finally:
            self.quiet = before

    # Actions -----------------------------------------------------------------------------------
    def _filter(self) -> bool:
        split, protocol = (None if h.value == ANY else h.value for h in (self.split, self.protocol))
        i = self.robot_labels.get(self.robot.value)
        robot = None if i is None else self.robots[i]
        self.state.set_filters(Filters(split=split, robot=robot, protocol=protocol))
        return True

    def _pick_clip(self) -> bool:
        i = self.clip_labels.get(self.clip.value)
        return i is not None and bool(self.state.select(self.state.clip_ids[i]))

    def _edit(self) -> bool:
        """The typed text; the box still showing the panel's own text means that text, raw."""
        shown, raw = self.text_shown
        self.state.set_instruction(raw if self.text.value == shown else self.text.value)
        return True

    def _show_instruction(self, raw: str) -> None:
        self.text_shown = (display_text(raw), raw)
        with self._writing():
            _put(self.text, self.text_shown[0])

    def _pick_sibling(self) -> bool:
        clip, i = self.state.clip, self.sibling_labels.get(self.sibling.value)
        sib = self.app.catalog.siblings(clip)[i] if clip is not None and i is not None else None
        if sib is not None:
            self._show_instruction(sib.instruction)
            self.state.set_instruction(sib.instruction)
        return sib is not None

    def _shuffle(self) -> bool:
        with self._writing():
            _put(self.shuffled, display_text(self.state.shuffle() or ""))
        return True

    def _toggle_record(self) -> bool:
        st = self.state
        st.recording = bool(self.record.value)
        if st.recording:
            self.app.recorder.event("record_start", "recording on", st.clip_id, client=st.client_id)
            where = self.app.recorder.destination
            note = f"Recording to {where}" if where is not None else "Recording (to the panel's own sink)"
            if where is not None:
                note += f" (written as {where.name}.partial until the panel stops)"
            self.record_note.content = views.paragraph(note, True)
        else:
            self.record_note.content = views.paragraph(f"Not recording. {self.app.record_hint}")
        return False

    def _frame_size(self) -> tuple[int, int]:
        clip = self.state.clip
        return (int(clip.frames.shape[2]), int(clip.frames.shape[1])) if clip is not None else (128, 128)

    def _move(self) -> bool:
        """The x/y inputs moved the chosen particle in the chosen frame."""
        k, i = self.what_if.key
        changed = self.state.move(k, i, *self.what_if.offset(*self._frame_size()))
        with self._writing():
            self.what_if.show(self.state, self._frame_size())
        return changed

    def _drag(self) -> bool:
        """The 3D handle moved: its offset from the particle's rolled-out position is the move."""
        off = self.what_if.dragged()
        if off is None:
            return False
        k, i = self.what_if.key
        changed = self.state.move(k, i, *off)
        with self._writing():
            self.what_if.show(self.state, self._frame_size())
        return changed

    def _cleared(self, changed: bool) -> bool:
        with self._writing():
            self.what_if.show(self.state, self._frame_size())
            self.what_if.place(self.state.result, self.state)
        return changed

    def _pick_move(self) -> bool:
        """Another particle or frame chosen: show its move and put the handle on it."""
        self._cleared(False)
        return False

    # Updates -----------------------------------------------------------------------------------
    def _show_clip(self) -> None:
        """Clip widgets, ground-truth and persistence strips, placeholders for the predictions."""
        st, clip = self.state, self.state.clip
        with self._writing(), self.client.atomic():
            self.clip_labels = display_options(st.clip_ids)
            self.clip.options = tuple(self.clip_labels) or ("(none)",)
            if clip is None:
                return
            _put(self.clip, list(self.clip_labels)[st.clip_ids.index(clip.clip_id)])
            self._show_instruction(st.instruction)
            _put(self.shuffled, display_text(st.shuffled or ""))
            sibs = self.app.catalog.siblings(clip)
            self.sibling_labels = display_options(f"{c.clip_id}: {c.instruction}" for c in sibs)
            self.sibling.visible = bool(sibs)
            self.sibling.options = (PICK, *self.sibling_labels)
            _put(self.sibling, PICK)
            self.info.content = views.clip_info_html(clip, st.source)
            gt = self.app.catalog.ground_truth(clip)
            self.shown.clear()
            self.context_for = None
            self._unmark_stale()
            self.show_objects.visible = self.app.has_objects and self.app.catalog.objects(clip) is not None
            self._show_slots()
            for row, img in views.clip_strips(clip.frames, gt, self._objects()).items():
                self.images[row].image = img
            note = "rolling out..." if st.source is not None else "no masks:\nno particles"
            for row in (*(r for r in self.app.rows if r not in CLIP_ROWS), "context"):
                self.images[row].image = views.message_strip(4 if row == "context" else 5, 128, note)
            self.images["what_if"].visible = False
            self.what_if.show(st, self._frame_size())
            self.what_if.place(None, st)
            self.cancel_catch_up()
            views.show_ground(self.client.scene, clip.frames[CONTEXT_FRAMES - 1], self.lines, Z_SCALE)
            self.metrics.content = views.paragraph(st.note, True) if st.note else ""
            self.zoom.show(clip.frames, gt, None)
            for plot in self.plots:
                plot.visible = False  # until this clip's first rollout

    def _submit(self, event: str | None = None, typed: bool = False) -> None:
        st = self.state
        if event is not None and st.recording and st.clip_id is not None:
            moves = [{"slot": views.slot_names(st.slots)[k], "t": CONTEXT_FRAMES + 1 + i, "dx": dx, "dy": dy}
                     for (k, i), (dx, dy) in sorted(st.moves.items())]  # fmt: skip
            what = "particle what-if edit" if event == "particle_edit" else "instruction edit"
            self.app.recorder.event(event, what, st.clip_id, client=st.client_id, instruction=st.instruction,
                                    shuffled=st.shuffled, moves=moves)  # fmt: skip
        req = st.request()
        if req is None:
            self.status.content = views.paragraph(st.message, True)
            self._mark_stale(st.message)
            return
        job, done = functools.partial(self.app.compute, req), functools.partial(self._deliver, typed=typed)
        self.app.worker.submit(st.client_id, job, done)  # first: the worker starts while we write
        if not typed or st.message:  # while typing the result follows within ~0.1 s: no extra message
            self.status.content = views.paragraph(
                f"rolling out #{req.seq}…" + (f" {st.message}" if st.message else "")
            )

    def _mark_stale(self, why: str) -> None:
        """The shown rollout no longer matches the input (nothing to roll out): say so on its views."""
        res = self.state.result
        if res is None:
            return
        self.stale = True
        with self.client.atomic():
            self.metrics.content = views.stale_html(res.seq, why) + self.metrics_body
            for row in self.app.rows:
                if row not in CLIP_ROWS:
                    self.images[row].label = f"{self.app.row_labels[row]} (stale: rollout #{res.seq})"

    def _unmark_stale(self) -> None:
        if self.stale:
            self.stale = False
            for row in self.app.rows:
                self.images[row].label = self.app.row_labels[row]
            self.images["warp"].label = views.WARP_LABELS[self.warp_source]

    def _deliver(self, fut: Future[PanelResult], typed: bool = False) -> None:
        """Done-callback in the worker thread: push a result's views unless a newer one is on its way;
        a ``typed`` result leaves the 3D scene and the zoom to :meth:`_schedule_catch_up` (unless the
        3D scene follows typing)."""
        if fut.cancelled():
            return
        with self.lock:
            if (err := fut.exception()) is not None:
                self.status.content = views.paragraph(f"Rollout failed: {type(err).__name__}: {err}", True)
                return
            result = fut.result()
            if result.seq < self.state.seq or not self.state.accept(result):
                return
            scene = not typed or bool(self.live3d.value)
            self._push(result, scene)
            self.pushed_at = time.perf_counter()
            self._schedule_catch_up(None if scene else result)
            recording = self.state.recording
        if recording:
            self.app.recorder.rollout(result, self.state)

    def _push(self, result: PanelResult, scene: bool) -> None:
        """Queue a result's views for the browser in two batches: the strips first, so the browser
        fetches and decodes the new images while it applies the second (numbers, plots, status; the 3D
        scene when it follows). Measured here, alternating per edit: round trip p50 163 → 145 ms.
        sleep(0) hands viser's send loop the GIL to take the first batch before the second opens
        (without it 20–80 % merged). A row whose prediction is the one it shows is not redrawn."""
        with self.client.atomic():
            drawn = self._show_strips(result)
            self._unmark_stale()
            if "mask" in drawn:
                uniform = bool(result.predictions["edited"].mask.min() > 0.99)
                self.images["mask"].label = self.app.row_labels["mask"] + (
                    " · m_t = 1 everywhere here: the delivered frame is g_t" if uniform else "")  # fmt: skip
            self.images["what_if"].visible = "what_if" in result.predictions
            if self.context_for != result.request.clip_id and result.context_geometry is not None:
                clip = self.app.catalog.clip(result.request.clip_id)
                self.images["context"].image = views.context_strip(
                    clip.frames[:CONTEXT_FRAMES], result.context_geometry, result.context_masks
                )
                self.images["context"].label = f"{self.app.row_labels['context']} (from {result.source})"
                self.context_for = result.request.clip_id
        self.client.flush()
        time.sleep(0)
        with self.client.atomic():  # GUI-only, or with the scene: then shown in one frame
            self._show_plots(result)
            self.metrics_body = views.metrics_html(
                result.request.texts,
                result.errors,
                result.gap_percent,
                result.sibling,
                what_if=result.what_if,
                objects=result.object_errors,
            ) + (views.paragraph(result.note, True) if result.note else "")
            self.metrics.content = self.metrics_body
            if scene:
                self._show_3d(result)
            note = f" · {self.state.message}" if self.state.message else ""
            self.status.content = views.paragraph(
                f"Rollout #{result.seq} · server {result.compute_ms:.0f} ms{note}"
            )

    def _show_strips(self, result: PanelResult) -> set[str]:
        """The prediction rows' strips (with the objects' boxes while shown); a row whose prediction
        is the one it shows is not redrawn. Returns the rows drawn."""
        new = {k: p for k, p in result.predictions.items() if self.shown.get(k) is not p}
        objects = self._objects()
        strips = views.prediction_strips(new, result.gt_geometry, objects=objects)  # mask row: "edited"
        warp_image = strips.pop("warp", None)  # drawn below: the row may follow the what-if instead
        for row, img in strips.items():
            self.images[row].image = img
            self.shown[row] = result.predictions["edited" if row == "mask" else row]
        # The warp row follows the what-if particles while there are moves, else the edited text.
        source = "what_if" if "what_if" in result.predictions else "edited"
        pred = result.predictions[source]
        if self.shown.get("warp") is not pred and pred.warp is not None:
            if warp_image is None or source != "edited":
                warp_image = views.warp_strip(pred, result.gt_geometry)
            self.images["warp"].image = warp_image
            self.images["warp"].label = views.WARP_LABELS[source]
            self.shown["warp"], self.warp_source = pred, source
            strips["warp"] = self.images["warp"].image
        return set(strips)

    def _objects(self) -> SceneObjects | None:
        """The current clip's objects while they are drawn: the checkpoint has object slots, the clip
        has objects and "Show objects" is on."""
        clip = self.state.clip
        if not self.app.has_objects or clip is None or not self.show_objects.value:
            return None
        return self.app.catalog.objects(clip)

    def _show_slots(self) -> None:
        """The plots' Slot list: the parts, then the drawn objects (the choice kept where it stays)."""
        before = self.slot.value
        self.slot_labels = views.plot_slots(self.state.slots, self._objects())
        with self._writing():
            self.slot.options = tuple(self.slot_labels)
            _put(self.slot, before if before in self.slot_labels else "gripper")
        self.objects_legend.content = views.objects_legend_html(self._objects())

    def _toggle_objects(self) -> bool:
        """The "Show objects" toggle: redraw the ground-truth and prediction strips, the Slot list, the
        plots and the 3D objects from the shown rollout (no new rollout)."""
        clip, res = self.state.clip, self.state.result
        if clip is None:
            return False
        with self.client.atomic():
            self._show_slots()
            strips = views.clip_strips(clip.frames, self.app.catalog.ground_truth(clip), self._objects())
            self.images["ground_truth"].image = strips["ground_truth"]
            if res is not None:
                self.shown.clear()
                self._show_strips(res)
                self._show_plots(res)
                self._show_3d(res)
        return False

    def _object_geometries(self, result: PanelResult) -> dict[str, np.ndarray]:
        """Ground truth and each prediction's object rows (T, N, 6) while the objects are drawn."""
        objects = self._objects()
        if objects is None:
            return {}
        rows = {k: objects.cut(p.objects) for k, p in result.predictions.items()}
        return {"ground_truth": objects.truth} | {k: g for k, g in rows.items() if g is not None}

    def _geometries(self, result: PanelResult) -> dict[str, np.ndarray]:
        gt = {} if result.gt_geometry is None else {"ground_truth": result.gt_geometry}
        if result.sibling_geometry is not None:
            gt["sibling_ground_truth"] = result.sibling_geometry
        return gt | {k: p.geometry for k, p in result.predictions.items()}

    def _show_3d(self, result: PanelResult) -> bool:
        """The 3D trajectories and the what-if handle, and the zoom: the views that catch up.
        ``scene_at`` is stamped first, so whoever sees the new trajectories sees their time."""
        self.scene_at = time.perf_counter()
        views.show_trajectories(self.client.scene, self._geometries(result), self.lines, Z_SCALE)
        views.show_object_trajectories(
            self.client.scene, self._object_geometries(result), self._objects(), self.lines, Z_SCALE
        )
        self.what_if.place(result, self.state)
        self._show_zoom()
        return False

    def _show_zoom(self) -> bool:
        clip = self.state.clip
        if clip is not None:
            self.zoom.show(clip.frames, self.app.catalog.ground_truth(clip), self.state.result)
        return False

    def _schedule_catch_up(self, result: PanelResult | None) -> None:
        """(Re)start the pause timer that draws ``result``'s trajectories in 3D; None: nothing due."""
        self.cancel_catch_up()
        if result is not None:
            self._catch_up = threading.Timer(PAUSE_3D_S, self._catch_up_3d, (result,))
            self._catch_up.daemon = True
            self._catch_up.start()

    def _catch_up_3d(self, result: PanelResult) -> None:
        with self.lock:
            if not self.closed and self.state.result is result:  # nothing newer arrived meanwhile
                with self.client.atomic():
                    self._show_3d(result)

    def cancel_catch_up(self) -> None:
        if self._catch_up is not None:
            self._catch_up.cancel()
            self._catch_up = None

    def close(self) -> None:
        """No more writes to this client: a catch-up timer already waiting for the lock finds it closed
        (the server may be stopping)."""
        with self.lock:
            self.closed = True
            self.cancel_catch_up()

    def _show_plots(self, result: PanelResult) -> bool:
        """The x / y plots of the chosen slot: a part, or an object (truth vs predictions)."""
        kind, slot = self.slot_labels.get(self.slot.value, ("parts", 0))
        geometries = self._geometries(result) if kind == "parts" else self._object_geometries(result)
        if not geometries:  # an object's slot while the objects are not drawn: back to the parts
            slot, geometries = 0, self._geometries(result)
        for axis, plot in enumerate(self.plots):
            plot.data, plot.series = views.plot_data(geometries, slot, axis)
            plot.visible = True
        return False


class PanelApp:
    """The panel server, ``PanelApp(session, dataset).serve_forever()``; binds 127.0.0.1 unless told.

    ``threads`` sets torch's intra-op threads while the app runs and ``decode_workers`` the session's
    decode threads (:class:`~acrossvam_core.inference.InferenceSession`): one intra-op thread with two
    decode threads suits two cores shared with a browser, where OpenMP's barriers stall whenever the
    browser preempts a thread of a team. The app also keeps freed memory in the heap
    (:func:`~acrossvam_core.runtime.keep_freed_memory`: no page faults per rollout).
    ``open_sink`` opens the Record toggle's sink (default: MCAP in ``record_dir``); ``particles``
    (``auto``, ``masks``, ``proposals``) is where every clip's particles come from.

    ``compare`` (a second checkpoint's :class:`~._state.Compared`) adds its correct-text row beside
    the main one (and its line to the plots and the 3D scene). ``decode`` is the decode precision
    while the app runs: ``auto`` (bf16 where the CPU has it natively, else fp32: ~8x faster there;
    :func:`~acrossvam_core.inference.fast_decode_dtype`), ``bf16`` (the evaluation's frames, bit for
    bit) or ``fp32``.

    A taken ``port`` raises :class:`~acrossvam_core.errors.UsageError` (viser would move on to the
    next port). Only the panel's own pages may open its WebSocket, and with ``token`` (default) only
    through :attr:`url`, which carries this launch's random token (see :mod:`._guard`).
    """

    def __init__(self, session: InferenceSession, dataset: Dataset, *, split: str | None = "test",
                 host: str = "127.0.0.1", port: int = 8080, record_dir: str | Path = "runs/panel",
                 open_sink: Callable[[], Sink] | None = None, provenance: Mapping[str, str] | None = None,
                 threads: int | None = 1, decode_workers: int = 2, verbose: bool = False,
                 particles: str = "auto", token: bool = True, compare: Compared | None = None,
                 decode: str = "auto") -> None:  # fmt: skip
        check_port_free(host, port)
        self.particles = check_particles(session.model, particles)
        self.has_objects = session.model.config.dynamics.object_slots > 0  # "Show objects" can show
        self.compare = compare
        i = ROWS.index("correct") + 1
        self.rows = (*ROWS[:i], "compare", *ROWS[i:]) if compare is not None else ROWS
        self.row_labels = dict(views.ROW_LABELS)  # the compare row is named after its run
        if compare is not None:
            self.row_labels["compare"] = f"Correct text, {display_text(compare.name)}"
        self._threads, self._decode_workers = torch.get_num_threads(), session.decode_workers
        if threads is not None:
            torch.set_num_threads(threads)
        session.decode_workers = decode_workers
        self._dtype = session.stack.dtype
        session.set_decode_dtype(decode_dtype(decode))
        if compare is not None:
            compare.session.set_decode_dtype(session.stack.dtype)
        keep_freed_memory()
        self.session, self.catalog, self.split = session, ClipCatalog(dataset), split
        self.worker, self.cache = InferenceWorker(), PredictionCache()
        prov = {"source": "acrossvam panel", **(provenance or {})}
        self.recorder = PanelRecorder(open_sink or functools.partial(open_mcap_sink, Path(record_dir), prov))
        self.record_hint = (
            f"Record appends every rollout and edit to {Path(record_dir).resolve()}/panel-<time>.mcap"
            if open_sink is None
            else "Record appends every rollout and edit to the panel's sink"
        )
        self.panels: dict[int, ClientPanel] = {}
        self.guard = ConnectionGuard(host, port, ConnectionGuard.new_token() if token else None)
        with guarding(self.guard):
            self.server = viser.ViserServer(host=host, port=port, label="AcrossVAM panel", verbose=verbose)
        self.guard.port = self.server.get_port()
        if port and self.guard.port != port:  # taken between the check and viser's bind
            self.close()
            raise UsageError(f"cannot serve the panel on {netloc(host, port)}: the port is already in use")
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def ws_url(self) -> str:
        """The WebSocket address the panel's page connects to (with the launch token)."""
        return f"ws://{netloc(self.server.get_host(), self.guard.port)}{self.guard.ws_path}"

    @property
    def url(self) -> str:
        """The page to open: viser's client, told to connect to :attr:`ws_url` when there is a token."""
        page = f"http://{netloc(self.server.get_host(), self.guard.port)}/"
        return f"{page}?websocket={self.ws_url}" if self.guard.token else page

    @property
    def states(self) -> dict[int, PanelState]:
        """Per-client panel state by viser client id."""
        return {cid: p.state for cid, p in list(self.panels.items())}

    def compute(self, request: RolloutRequest) -> PanelResult:
        """The worker's job: the rollout result (its strips are composed on delivery, per client)."""
        return compute_result(self.session, self.catalog, request, self.cache, self.compare)

    def serve_forever(self) -> None:
        try:
            while True:
                time.sleep(3600)
        finally:
            self.close()

    def close(self) -> None:
        self.worker.close()
        for panel in list(self.panels.values()):
            panel.close()
        self.recorder.close()
        self.server.stop()
        torch.set_num_threads(self._threads)
        self.session.decode_workers = self._decode_workers
        self.session.set_decode_dtype(self._dtype)
        self.session.close()
        if self.compare is not None:
            self.compare.session.close()

    def _connect(self, client: viser.ClientHandle) -> None:
        self.panels[client.client_id] = ClientPanel(self, client)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        self.worker.discard(client.client_id)
        panel = self.panels.pop(client.client_id, None)
        if panel is not None:
            panel.close()
