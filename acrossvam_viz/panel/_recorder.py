"""The Record toggle's adapter to the logging layer: panel rollouts and edits appended to one sink.

A rollout becomes a :class:`~acrossvam_viz.record.DiagnosticRecord` (frames, particles, per-step
metrics) and a ``rollout`` event (texts, trajectory errors, gap, time); an edit becomes an ``edit``
event. With the MCAP sink the archive replays in Rerun like any recorded session.

A sink flushes on a write that comes :attr:`~acrossvam_viz.sinks.base.SinkBase.flush_interval` after
its last flush, so the last edits of a session would sit in memory until the next one; the recorder
therefore flushes a sink that can (:class:`Flushable`) :data:`FLUSH_AFTER_S` after the first unflushed
write, from a timer: every recorded event is on disk within a second.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from acrossvam_core.common.metrics import frame_scores, motion_region
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_viz.panel._state import PanelResult, PanelState
from acrossvam_viz.record import DiagnosticRecord, Rollout
from acrossvam_viz.sinks.base import Sink, SinkEvent

FLUSH_AFTER_S = 0.5  # a write reaches the file this long after it at the latest (plus the flush itself)


@runtime_checkable
class Flushable(Protocol):
    """A sink that can push what it buffers to its file now."""

    def flush(self) -> None: ...


def to_record(result: PanelResult, clip: Clip) -> DiagnosticRecord:
    """The diagnostic record of one panel rollout (what the Record toggle hands to the sink): frames,
    ground-truth and predicted particles (and the scene's objects where the rollout has them),
    PSNR/SSIM and trajectory error per text and step."""
    c = CONTEXT_FRAMES
    future = clip.frames[c:]
    region = motion_region(clip.masks[:, 0]) if clip.masks is not None else None
    texts = result.request.texts
    rec = DiagnosticRecord.of_clip(
        clip,
        shuffled_instruction=texts.get("shuffled"),
        gt_geometry=result.gt_geometry,
        notes=[f"panel rollout #{result.seq} (client {result.request.client_id}): {texts['edited']!r}"],
        particle_source=result.source,
    )
    rec.persistence_metrics = frame_scores(rec.persistence, future, region, None)
    if result.note:
        rec.notes.append(result.note)
    if "persistence" in result.errors:
        rec.persistence_metrics["trajectory_error"] = result.errors["persistence"]
    obj = result.objects  # the seen objects, in the records' form (names, colours, truth)
    if obj is not None:
        rec.object_names, rec.object_colors, rec.gt_objects = list(obj.names), obj.colors, obj.truth
    for label, pred in result.predictions.items():
        metrics = frame_scores(pred.delivered, future, region, None)
        if label in result.errors:
            metrics["trajectory_error"] = result.errors[label]
        if obj is not None:
            pred = dataclasses.replace(pred, objects=obj.cut(pred.objects))
        rec.rollouts[label] = Rollout(label, pred, metrics)
    return rec


def open_mcap_sink(folder: Path, provenance: Mapping[str, str] | None = None) -> Sink:
    """The logging layer's MCAP sink on a new file ``folder/panel-<time>.mcap``."""
    from acrossvam_viz.sinks.mcap_sink import McapSink

    return McapSink(folder / time.strftime("panel-%Y%m%d-%H%M%S.mcap"), provenance=provenance)


def _finite(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats become None."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return None if isinstance(obj, float) and not math.isfinite(obj) else obj


class PanelRecorder:
    """Appends rollouts (diagnostic records) and edits (events) to one sink, opened on first use, and
    flushes it at most ``flush_after`` seconds after a write."""

    def __init__(self, open_sink: Callable[[], Sink], flush_after: float = FLUSH_AFTER_S) -> None:
        self._open, self._lock, self.flush_after = open_sink, threading.Lock(), flush_after
        self._sink: Sink | None = None
        self._timer: threading.Timer | None = None
        self.closed = False
        self.records = self.events = self.flushes = 0

    def event(self, kind: str, message: str, clip_id: str | None, **data: Any) -> None:
        with self._lock:
            self._get().write_event(SinkEvent(kind, message, clip_id, _finite({"time": time.time(), **data})))
            self.events += 1
            self._flush_soon()

    def rollout(self, result: PanelResult, state: PanelState) -> None:
        rec = to_record(result, state.catalog.clip(result.request.clip_id))
        with self._lock:
            self._get().write(rec)
            self.records += 1
            self._flush_soon()
        errors = {k: v.tolist() for k, v in result.errors.items()}
        self.event("rollout", f"rollout #{result.seq}", rec.clip_id, client=state.client_id,
                   texts=result.request.texts, trajectory_error=errors, gap_percent=result.gap_percent,
                   compute_ms=result.compute_ms)  # fmt: skip

    @property
    def destination(self) -> Path | None:
        """The file the sink writes (once opened; a sink with a ``path``), else None."""
        path = getattr(self._sink, "path", None)
        return Path(path) if path is not None else None

    def close(self) -> None:
        with self._lock:
            if self._timer is not None:
                self._timer.cancel()
            if self._sink is not None:
                self._sink.close()
            self.closed = True

    def _flush_soon(self) -> None:
        """Start the flush timer unless one is already due (called with the lock held)."""
        if self._timer is None and isinstance(self._sink, Flushable):
            self._timer = threading.Timer(self.flush_after, self._flush)
            self._timer.daemon = True
            self._timer.start()

    def _flush(self) -> None:
        with self._lock:
            self._timer = None
            if not self.closed and isinstance(self._sink, Flushable):
                self._sink.flush()
                self.flushes += 1

    def _get(self) -> Sink:
        if self._sink is None:
            self._sink = self._open()
        return self._sink
