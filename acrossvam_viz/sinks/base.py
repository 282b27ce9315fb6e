"""The sink protocol: every output (Rerun, MCAP) takes the same :class:`DiagnosticRecord` values.

A sink is a context manager; ``close()`` finishes the file (footer, summary) and is idempotent. Every
file output is built under a temporary name and renamed onto its path only when complete
(:class:`AtomicOutput`), so a failed or killed run never replaces an earlier good file: leaving the
``with`` block on an exception calls ``abort()``, which keeps what was written as leftovers
(``PATH.partial``, ``PATH.parts/``) that a later run can finish.
"""

from __future__ import annotations

import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, Self, runtime_checkable

from acrossvam_viz.record import DiagnosticRecord


def partial_path(path: Path) -> Path:
    """The stable name a sink builds ``path`` under (``PATH.partial``): found again after a crash."""
    return path.with_name(f"{path.name}.partial")


class AtomicOutput:
    """One output file written under ``tmp`` (default a hidden unique name beside ``path``) and renamed
    onto ``path`` by :meth:`commit` after an fsync: readers see the old file or the new, never half of
    one. As a context manager it commits on success and removes ``tmp`` on an exception."""

    def __init__(self, path: str | Path, tmp: Path | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = (
            tmp if tmp is not None else self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:8]}.tmp")
        )

    def commit(self) -> Path:
        with open(self.tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(self.tmp, self.path)
        return self.path

    def discard(self) -> None:
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> Path:
        return self.tmp

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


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

    def abort(self) -> None: ...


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

    def abort(self) -> None:
        """Stop after a failure: flush what was written as leftovers, never replace the output."""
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
        if exc_type is None:
            self.close()
        else:
            self.abort()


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
        if not self.closed:
            super().close()
            self._each("close")

    def abort(self) -> None:
        if not self.closed:
            super().abort()
            self._each("abort")

    def _each(self, method: str) -> None:
        """Call ``method`` on every sink even if one fails; then raise the first failure."""
        errors: list[BaseException] = []
        for s in self.sinks:
            try:
                getattr(s, method)()
            except Exception as err:
                errors.append(err)
        if errors:
            raise errors[0]
