"""The viser app: one GUI (and one :class:`PanelState`) per browser client over one shared session.

Callbacks run in viser's thread pool and touch only their own client's state (serialised per client
by a lock); rollouts go through the single :class:`InferenceWorker`, which also composes the view
strips: one edit is one job on the server and, on the wire, only the views that changed.
"""

from __future__ import annotations

import dataclasses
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

from acrossvam_core.data.dataset import Dataset
from acrossvam_core.data.format import CONTEXT_FRAMES, PART_NAMES, PROTOCOLS, SPLITS
from acrossvam_core.inference import InferenceSession
from acrossvam_core.sources import PARTICLE_SOURCES
from acrossvam_viz.panel import _views as views
from acrossvam_viz.panel._recorder import PanelRecorder, open_mcap_sink
from acrossvam_viz.panel._state import (
    ClipCatalog,
    Filters,
    PanelResult,
    PanelState,
    PredictionCache,
    RolloutRequest,
    compute_result,
)
from acrossvam_viz.panel._worker import InferenceWorker
from acrossvam_viz.sinks.base import Sink

ANY = "all"
PICK = "(pick a sibling: same context, other text)"
ROWS = ("ground_truth", "persistence", "correct", "edited", "shuffled", "mask")
Z_SCALE = 0.02  # scene height per frame of the (x, y, t) trajectories
Update = tuple[PanelResult, dict[str, np.ndarray]]


def _put(handle: Any, value: object) -> None:
    """Set a GUI input's value (viser's typing marks ``value`` read-only on the concrete handles)."""
    handle.value = value


class ClientPanel:
    """One browser client's GUI, 3D scene and :class:`PanelState`."""

    def __init__(self, app: PanelApp, client: viser.ClientHandle) -> None:
        self.app, self.client, self.lock, self.quiet = app, client, threading.RLock(), False
        self.pushed_at = 0.0  # perf_counter when the last result's views were queued for the browser
        self.lines: views.Lines = {}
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
        with gui.add_folder("Clip"):
            self.split = gui.add_dropdown("Split", (ANY, *SPLITS), initial_value=app.split or ANY)
            self.robot = gui.add_dropdown("Robot", (ANY, *app.catalog.dataset.robots), initial_value=ANY)
            self.protocol = gui.add_dropdown("Protocol", (ANY, *PROTOCOLS), initial_value=ANY)
            self.clip = gui.add_dropdown("Clip", st.clip_ids or ("(none)",))
            self.browse = gui.add_button_group("Browse", ("Previous", "Next"))
            self.info = gui.add_markdown("")
        with gui.add_folder("Text"):
            self.text = gui.add_text("Instruction", st.instruction)
            self.sibling = gui.add_dropdown("Sibling instruction", (PICK,), visible=False)
            self.shuffled = gui.add_text("Shuffled text", st.shuffled or "", disabled=True)
            self.roll, self.shuffle = gui.add_button("Roll out"), gui.add_button("Shuffle")
            self.reset, self.record = gui.add_button("Reset"), gui.add_checkbox("Record", False)
            self.status, self.metrics = gui.add_markdown(""), gui.add_markdown("")
        with gui.add_folder("Trajectories"):
            self.slot = gui.add_dropdown("Slot", PART_NAMES, initial_value="gripper")
            self.live3d = gui.add_checkbox(
                "3D follows edits", True, hint="off: cheaper on a browser without a GPU"
            )
            zeros, series = views.plot_data({k: np.zeros((9, 3, 6)) for k in views.SOURCE_COLORS}, 0, 0)
            kw: dict[str, Any] = {"scales": {"x": {"time": False}}, "aspect": 2.2}
            self.plots = [
                gui.add_uplot(zeros, series, title=f"{a} (image fraction) vs frame t", **kw) for a in "xy"
            ]
        panel = gui.add_panel()
        panel.dock_right()
        panel.set_width(690)
        with panel.add_tab("Views, t = 5…9"):
            blank = np.full((128, 656, 3), 255, np.uint8)
            # PNG keeps the 1-pixel overlays crisp (JPEG's chroma subsampling smears their colours).
            self.images = {r: gui.add_image(blank, label=views.ROW_LABELS[r], format="png") for r in ROWS}
            self.images["mask"].format = "jpeg"
        client.camera.position, client.camera.look_at = (0.5, -0.4, 1.3), (0.5, 0.45, 0.05)
        client.scene.configure_default_lights(cast_shadow=False)  # no shadow passes: cheap re-renders
        for h in (self.split, self.robot, self.protocol):
            self._bind(h, "clip", self._filter)
        self._bind(
            self.clip, "clip", lambda: self.clip.value in st.clip_ids and bool(st.select(self.clip.value))
        )
        self._bind(
            self.browse, "clip", lambda: st.step(-1 if self.browse.value == "Previous" else 1) is not None
        )
        self._bind(self.reset, "clip", st.reset)
        self._bind(self.roll, "text", self._edit)
        self._bind(self.text, "edit", self._edit)
        self._bind(self.sibling, "edit", self._pick_sibling)
        self._bind(self.shuffle, "edit", self._shuffle)
        self._bind(self.record, "view", self._toggle_record)
        self._bind(self.slot, "view", lambda: st.result is not None and self._show_plots(st.result))
        self._bind(self.live3d, "view", lambda: st.result is not None and self._show_3d(st.result))
        with self.lock:
            self._show_clip()
            self._submit()

    def _bind(
        self, handle: Any, kind: Literal["clip", "text", "edit", "view"], action: Callable[[], bool]
    ) -> None:
        """Run ``action`` on a user's update or click (serialised per client; echoes of the panel's own
        writes ignored). If it returns True: ``clip`` redraws the clip's views and rolls out, ``text``
        rolls out, ``edit`` records the edit (when recording) and rolls out, ``view`` does no more."""

        def callback(_: Any) -> None:
            with self.lock:
                if self.quiet:
                    return
                try:
                    if action() and kind != "view":
                        if kind == "clip":
                            self._show_clip()
                        self._submit(edit=kind == "edit")
                except Exception as err:  # a bad input must never freeze or kill the panel
                    self.status.content = f"**Error:** {type(err).__name__}: {err}"

        (handle.on_click if isinstance(handle, viser.GuiButtonHandle | viser.GuiButtonGroupHandle)
         else handle.on_update)(callback)  # fmt: skip

    @contextmanager
    def _writing(self) -> Iterator[None]:
        self.quiet = True
        try:
            yield
        finally:
            self.quiet = False

    # Actions -----------------------------------------------------------------------------------
    def _filter(self) -> bool:
        split, robot, protocol = (
            None if h.value == ANY else h.value for h in (self.split, self.robot, self.protocol)
        )
        self.state.set_filters(Filters(split=split, robot=robot, protocol=protocol))
        return True

    def _edit(self) -> bool:
        self.state.set_instruction(self.text.value)
        return True

    def _pick_sibling(self) -> bool:
        pick, clip = self.sibling.value.split(": ", 1)[0], self.state.clip
        sib = next((c for c in self.app.catalog.siblings(clip) if c.clip_id == pick), None) if clip else None
        if sib is not None:
            with self._writing():
                _put(self.text, sib.instruction)
            self.state.set_instruction(sib.instruction)
        return sib is not None

    def _shuffle(self) -> bool:
        with self._writing():
            _put(self.shuffled, self.state.shuffle() or "")
        return True

    def _toggle_record(self) -> bool:
        st = self.state
        st.recording = bool(self.record.value)
        if st.recording:
            self.app.recorder.event("record_start", "recording on", st.clip_id, client=st.client_id)
        return False

    # Updates -----------------------------------------------------------------------------------
    def _show_clip(self) -> None:
        """Clip widgets, ground-truth and persistence strips, placeholders for the predictions."""
        st, clip = self.state, self.state.clip
        with self._writing(), self.client.atomic():
            self.clip.options = st.clip_ids or ("(none)",)
            if clip is None:
                return
            _put(self.clip, clip.clip_id)
            _put(self.text, st.instruction)
            _put(self.shuffled, st.shuffled or "")
            sibs = self.app.catalog.siblings(clip)
            self.sibling.visible = bool(sibs)
            self.sibling.options = (PICK, *(f"{c.clip_id}: {c.instruction}" for c in sibs))
            _put(self.sibling, PICK)
            group = f" · group `{clip.group}`" if clip.group else ""
            source = f" · particles: {st.source}" if st.source else " · no particles"
            self.info.content = (
                f"**{clip.clip_id}** · {clip.robot} · {clip.split} · {clip.protocol}{group}{source}"
            )
            gt = self.app.catalog.ground_truth(clip)
            for row, img in views.clip_strips(clip.frames, gt).items():
                self.images[row].image = img
            note = "rolling out..." if st.source is not None else "no masks:\nno particles"
            for row in ROWS[2:]:
                self.images[row].image = views.message_strip(5, 128, note)
            views.show_ground(self.client.scene, clip.frames[CONTEXT_FRAMES - 1], self.lines)
            self.metrics.content = f"**{st.note}**" if st.note else ""
            for plot in self.plots:
                plot.visible = False  # until this clip's first rollout

    def _submit(self, edit: bool = False) -> None:
        st = self.state
        if edit and st.recording and st.clip_id is not None:
            self.app.recorder.event("edit", "instruction edit", st.clip_id, client=st.client_id,
                                    instruction=st.instruction, shuffled=st.shuffled)  # fmt: skip
        req = st.request()
        if req is None:
            self.status.content = f"**{st.message}**"
            return
        self.status.content = f"rolling out #{req.seq}…" + (f" {st.message}" if st.message else "")
        fut = self.app.worker.submit(st.client_id, functools.partial(self.app.compute, req))
        fut.add_done_callback(self._deliver)

    def _deliver(self, fut: Future[Update]) -> None:
        """Done-callback in the worker thread: push a result's views unless a newer one is on its way."""
        if fut.cancelled():
            return
        with self.lock:
            if (err := fut.exception()) is not None:
                self.status.content = f"**Rollout failed:** {type(err).__name__}: {err}"
                return
            result, strips = fut.result()
            if result.seq < self.state.seq or not self.state.accept(result):
                return
            with self.client.atomic():
                for row, img in strips.items():
                    self.images[row].image = img
                self._show_plots(result)
                self._show_3d(result)
                self.metrics.content = views.metrics_markdown(
                    result.request.texts, result.errors, result.gap_percent, result.sibling
                ) + (f"\n\n**{result.note}**" if result.note else "")
                note = f" · {self.state.message}" if self.state.message else ""
                self.status.content = f"Rollout #{result.seq} · server {result.compute_ms:.0f} ms{note}"
            self.pushed_at = time.perf_counter()
            recording = self.state.recording
        if recording:
            self.app.recorder.rollout(result, self.state)

    def _geometries(self, result: PanelResult) -> dict[str, np.ndarray]:
        gt = {} if result.gt_geometry is None else {"ground_truth": result.gt_geometry}
        return gt | {k: p.geometry for k, p in result.predictions.items()}

    def _show_3d(self, result: PanelResult) -> bool:
        if self.live3d.value:
            views.show_trajectories(self.client.scene, self._geometries(result), self.lines, Z_SCALE)
        return False

    def _show_plots(self, result: PanelResult) -> bool:
        slot = PART_NAMES.index(self.slot.value)
        for axis, plot in enumerate(self.plots):
            plot.data, plot.series = views.plot_data(self._geometries(result), slot, axis)
            plot.visible = True
        return False


class PanelApp:
    """The panel server, ``PanelApp(session, dataset).serve_forever()``; binds 127.0.0.1 unless told.

    ``threads`` sets torch's intra-op threads while the app runs (1 is several times faster than 2 on
    two shared cores); ``open_sink`` opens the Record toggle's sink (default: MCAP in ``record_dir``);
    ``particles`` (``auto``, ``masks``, ``proposals``) is where every clip's particles come from.
    """

    def __init__(self, session: InferenceSession, dataset: Dataset, *, split: str | None = "test",
                 host: str = "127.0.0.1", port: int = 8080, record_dir: str | Path = "runs/panel",
                 open_sink: Callable[[], Sink] | None = None, provenance: Mapping[str, str] | None = None,
                 threads: int | None = 1, verbose: bool = False,
                 particles: str = "auto") -> None:  # fmt: skip
        if particles not in PARTICLE_SOURCES:
            raise ValueError(f"particles must be one of {', '.join(PARTICLE_SOURCES)}, got {particles!r}")
        if particles == "proposals" and session.model.proposals is None:
            raise ValueError("particles 'proposals' needs a checkpoint with a proposal encoder")
        self.particles = particles
        self._threads = torch.get_num_threads()
        if threads is not None:
            torch.set_num_threads(threads)
        self.session, self.catalog, self.split = session, ClipCatalog(dataset), split
        self.worker, self.cache = InferenceWorker(), PredictionCache()
        prov = {"source": "acrossvam panel", **(provenance or {})}
        self.recorder = PanelRecorder(open_sink or functools.partial(open_mcap_sink, Path(record_dir), prov))
        self.panels: dict[int, ClientPanel] = {}
        self.server = viser.ViserServer(host=host, port=port, label="AcrossVAM panel", verbose=verbose)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}/"

    @property
    def states(self) -> dict[int, PanelState]:
        """Per-client panel state by viser client id."""
        return {cid: p.state for cid, p in list(self.panels.items())}

    def compute(self, request: RolloutRequest) -> Update:
        """The worker's job: the rollout result and its view strips (compose time included)."""
        t0 = time.perf_counter()
        result = compute_result(self.session, self.catalog, request, self.cache)
        strips = views.prediction_strips(result.predictions, result.gt_geometry)
        return dataclasses.replace(result, compute_ms=(time.perf_counter() - t0) * 1e3), strips

    def serve_forever(self) -> None:
        try:
            while True:
                time.sleep(3600)
        finally:
            self.close()

    def close(self) -> None:
        self.worker.close()
        self.recorder.close()
        self.server.stop()
        torch.set_num_threads(self._threads)

    def _connect(self, client: viser.ClientHandle) -> None:
        self.panels[client.client_id] = ClientPanel(self, client)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        self.worker.discard(client.client_id)
        self.panels.pop(client.client_id, None)
