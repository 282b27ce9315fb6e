"""The Record toggle's adapter to the logging layer: panel rollouts and edits appended to one sink.

A rollout becomes a :class:`~acrossvam_viz.record.DiagnosticRecord` (frames, particles, per-step
metrics) and a ``rollout`` event (texts, trajectory errors, gap, time); an edit becomes an ``edit``
event. With the MCAP sink the archive replays in Rerun like any recorded session.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from acrossvam_core.common.metrics import frame_scores, motion_region
from acrossvam_core.common.windows import persistence_frames
from acrossvam_core.data.dataset import Clip
from acrossvam_core.data.format import CONTEXT_FRAMES
from acrossvam_viz.panel._state import PanelResult, PanelState
from acrossvam_viz.record import DiagnosticRecord, Rollout
from acrossvam_viz.sinks.base import Sink, SinkEvent


def to_record(result: PanelResult, clip: Clip) -> DiagnosticRecord:
    """The diagnostic record of one panel rollout (what the Record toggle hands to the sink): frames,
    ground-truth and predicted particles, PSNR/SSIM and trajectory error per text and step."""
    c = CONTEXT_FRAMES
    frames, future = clip.frames, clip.frames[c:]
    region = motion_region(clip.masks[:, 0]) if clip.masks is not None else None
    pers = persistence_frames(frames)
    texts = result.request.texts
    rec = DiagnosticRecord(
        clip_id=clip.clip_id,
        robot=clip.robot,
        split=clip.split,
        protocol=clip.protocol,
        group=clip.group,
        instruction=clip.instruction,
        shuffled_instruction=texts.get("shuffled"),
        fps=clip.fps,
        frames=frames,
        gt_geometry=result.gt_geometry,
        persistence=pers,
        persistence_metrics=frame_scores(pers, future, region, None),
        notes=[f"panel rollout #{result.seq} (client {result.request.client_id}): {texts['edited']!r}"],
        particle_source=result.source,
    )
    if result.note:
        rec.notes.append(result.note)
    if "persistence" in result.errors:
        rec.persistence_metrics["trajectory_error"] = result.errors["persistence"]
    for label, pred in result.predictions.items():
        metrics = frame_scores(pred.delivered, future, region, None)
        if label in result.errors:
            metrics["trajectory_error"] = result.errors[label]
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
    """Appends rollouts (diagnostic records) and edits (events) to one sink, opened on first use."""

    def __init__(self, open_sink: Callable[[], Sink]) -> None:
        self._open, self._lock = open_sink, threading.Lock()
        self._sink: Sink | None = None
        self.records = self.events = 0

    def event(self, kind: str, message: str, clip_id: str | None, **data: Any) -> None:
        with self._lock:
            self._get().write_event(SinkEvent(kind, message, clip_id, _finite({"time": time.time(), **data})))
            self.events += 1

    def rollout(self, result: PanelResult, state: PanelState) -> None:
        rec = to_record(result, state.catalog.clip(result.request.clip_id))
        with self._lock:
            self._get().write(rec)
            self.records += 1
        errors = {k: v.tolist() for k, v in result.errors.items()}
        self.event("rollout", f"rollout #{result.seq}", rec.clip_id, client=state.client_id,
                   texts=result.request.texts, trajectory_error=errors, gap_percent=result.gap_percent,
                   compute_ms=result.compute_ms)  # fmt: skip

    def close(self) -> None:
        with self._lock:
            if self._sink is not None:
                self._sink.close()

    def _get(self) -> Sink:
        if self._sink is None:
            self._sink = self._open()
        return self._sink
