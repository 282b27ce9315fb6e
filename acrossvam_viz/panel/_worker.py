"""One inference thread for the whole panel that keeps only the latest request per client.

viser runs callbacks in a thread pool; the model and its session are not meant for concurrent use,
so every rollout goes through :class:`InferenceWorker`. A new job for a key (a client id) replaces
that key's pending job, whose future is cancelled: fast typing never queues stale work, and one
client's burst never drops another client's request (keys are served in arrival order).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from typing import Any, TypeVar

T = TypeVar("T")


class InferenceWorker:
    """A daemon thread that runs submitted jobs one at a time, newest per key only."""

    def __init__(self, name: str = "acrossvam-panel-worker") -> None:
        self._cond = threading.Condition()
        self._pending: OrderedDict[Hashable, tuple[Callable[[], Any], Future[Any]]] = OrderedDict()
        self._busy = False
        self._closed = False
        self.completed = 0
        self.superseded = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(
        self, key: Hashable, job: Callable[[], T], on_done: Callable[[Future[T]], object] | None = None
    ) -> Future[T]:
        """Queue ``job`` for ``key``; a still-pending job of the same key is cancelled and dropped.
        ``on_done`` is attached before the job can start, so it runs in the worker thread before the
        worker reports idle (attached afterwards, a fast job could finish first and the callback would
        run later in the caller's thread)."""
        fut: Future[T] = Future()
        if on_done is not None:
            fut.add_done_callback(on_done)
        with self._cond:
            if self._closed:
                raise RuntimeError("the inference worker is closed")
            old = self._pending.pop(key, None)
            self._pending[key] = (job, fut)
            self._cond.notify_all()
        if old is not None:
            old[1].cancel()
            self.superseded += 1
        return fut

    def discard(self, key: Hashable) -> None:
        """Drop a key's pending job (a client that went away)."""
        with self._cond:
            old = self._pending.pop(key, None)
        if old is not None:
            old[1].cancel()

    @property
    def pending(self) -> int:
        with self._cond:
            return len(self._pending)

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until nothing is pending or running; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._pending or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout: float = 10.0) -> None:
        """Cancel pending jobs, let the running one finish, stop the thread."""
        with self._cond:
            self._closed = True
            dropped = list(self._pending.values())
            self._pending.clear()
            self._cond.notify_all()
        for _, fut in dropped:
            fut.cancel()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    def __enter__(self) -> InferenceWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if not self._pending:
                    return
                _, (job, fut) = self._pending.popitem(last=False)
                self._busy = True
            try:
                if fut.set_running_or_notify_cancel():
                    try:
                        fut.set_result(job())
                    except BaseException as err:  # reported through the future, never kills the thread
                        fut.set_exception(err)
            finally:
                with self._cond:
                    self._busy = False
                    self.completed += 1
                    self._cond.notify_all()
