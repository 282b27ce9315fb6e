"""The sink protocol: every output (Rerun, MCAP) takes the same :class:`DiagnosticRecord` values.

A sink is a context manager; ``close()`` finishes the file (footer, summary) and is idempotent, so a
crash or an exception leaves whatever the sink had already flushed readable.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Protocol, Self, runtime_checkable

from acrossvam_viz.record import DiagnosticRecord


@dataclass(frozen=True)
class SinkEvent:
    """Something that happened between records, e.g. a panel edit: ``kind`` ("instruction_edit", ...),
    a one-line ``message``, the clip it concerns (if any) and JSON-serialisable ``data``."""

    kind: str
    message: str
    clip_id: str | None = None
    data: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Sink(Protocol):
    """What the session runner and the panel write to."""

    def write(self, record: DiagnosticRecord) -> None: ...

    def write_event(self, event: SinkEvent) -> None: ...

    def close(self) -> None: ...


class SinkBase:
    """Context-manager plumbing and a flush clock shared by the concrete sinks."""

    def __init__(self, *, flush_interval: float = 1.0) -> None:
        self.flush_interval = flush_interval
        self._last_flush = time.monotonic()
        self.closed = False

    def write(self, record: DiagnosticRecord) -> None:
        raise NotImplementedError

    def write_event(self, event: SinkEvent) -> None:
        raise NotImplementedError

    def close(self) -> None:
        self.closed = True

    def flush_due(self) -> bool:
        """True once per ``flush_interval`` seconds: bounds what a SIGKILL can lose."""
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self._last_flush = now
            return True
        return False

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError(f"{type(self).__name__} is closed")

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class MultiSink(SinkBase):
    """Fan one record out to several sinks (the session writes .rrd and .mcap from the same record)."""

    def __init__(self, *sinks: Sink) -> None:
        super().__init__()
        self.sinks = list(sinks)

    def write(self, record: DiagnosticRecord) -> None:
        for s in self.sinks:
            s.write(record)

    def write_event(self, event: SinkEvent) -> None:
        for s in self.sinks:
            s.write_event(event)

    def close(self) -> None:
        if self.closed:
            return
        super().close()
        errors: list[BaseException] = []
        for s in self.sinks:
            try:
                s.close()
            except Exception as err:  # close every sink even if one fails
                errors.append(err)
        if errors:
            raise errors[0]
