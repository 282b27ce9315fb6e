"""Screenshots of a Rerun recording without a display: the native viewer, headless, on the CPU.

The recipe: start the ``rerun`` executable of the installed SDK with ``--headless`` (an offscreen
viewer that still serves its gRPC port; no X server is involved), open the ``.rrd`` through
:class:`rerun.experimental.ViewerClient`, pause the time cursor on one frame, and save what it paints.
Rendering needs a Vulkan driver; on a machine without a GPU that is Mesa's software rasterizer
lavapipe (Debian ``mesa-vulkan-drivers``, installed by ``scripts/setup.sh``). The viewer fetches a
recording's chunks lazily, so a screenshot counts as final once the viewer has nothing left to load
and two shots in a row are identical. The viewer's own notifications (which would cover the views)
stay off because it runs with ``RUST_LOG=error``.

A viewer that is missing, cannot start (no Vulkan driver) or does not settle in time is a
:class:`~acrossvam_core.errors.UsageError` (one line); the viewer process is always stopped.
"""

from __future__ import annotations

import hashlib
import os
import re
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from acrossvam_core.errors import UsageError

if TYPE_CHECKING:
    from rerun.experimental import ViewerClient

DEFAULT_SIZE = (1400, 900)
VULKAN_HINT = "a headless viewer needs a Vulkan driver (Debian: mesa-vulkan-drivers, from scripts/setup.sh)"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_T = TypeVar("_T")


def viewer_executable() -> Path:
    """The ``rerun`` viewer shipped in the rerun-sdk wheel (same version as the SDK), or a UsageError."""
    try:
        import rerun_cli
    except ImportError:
        raise UsageError(
            "rerun viewer not installed (no rerun_cli package in the rerun-sdk install)"
        ) from None
    exe = Path(rerun_cli.__file__).parent / "rerun"
    if not exe.is_file():
        raise UsageError(f"{exe}: rerun viewer executable missing from the rerun-sdk install")
    return exe


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _failure_line(log: Path) -> str:
    """The line of the viewer's log that says why it stopped: its panic message, else its last line."""
    lines = [_ANSI.sub("", line).strip() for line in log.read_text(errors="replace").splitlines()]
    lines = [line for line in lines if line]
    panic = next((line for line in lines if "panicked at" in line), None)
    if panic is not None:
        return panic.split("panicked at", 1)[1].strip(" :'")[:300]
    return lines[-1][:300] if lines else "no output"


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """Terminate the viewer's process group (it was started in its own session), then kill it."""
    for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            continue


def _poll(step: Callable[[], _T | None], deadline: float, what: str, interval: float = 0.2) -> _T:
    """Call ``step`` until it returns a value; a UsageError naming ``what`` once ``deadline`` passes."""
    while True:
        value = step()
        if value is not None:
            return value
        if time.monotonic() > deadline:
            raise UsageError(f"rerun viewer timed out: {what}")
        time.sleep(interval)


@contextmanager
def headless_viewer(size: tuple[int, int], deadline: float) -> Iterator[ViewerClient]:
    """A fresh headless viewer on a free 127.0.0.1 port, as a connected client; stopped on exit."""
    from rerun.experimental import ViewerClient

    exe, port = viewer_executable(), _free_port()
    cmd = [str(exe), "--headless", "--hide-welcome-screen", "--bind", "127.0.0.1", "--port", str(port)]
    cmd += ["--window-size", f"{size[0]}x{size[1]}"]
    env = {**os.environ, "WGPU_BACKEND": "vulkan", "RUST_LOG": "error"}
    with tempfile.TemporaryDirectory(prefix="acrossvam-viewer-") as tmp:
        log = Path(tmp) / "viewer.log"
        with open(log, "wb") as err:
            null = subprocess.DEVNULL
            proc = subprocess.Popen(cmd, env=env, stdin=null, stdout=null, stderr=err, start_new_session=True)
        try:

            def ready() -> ViewerClient | None:
                if proc.poll() is not None:
                    raise UsageError(f"rerun viewer exited at start ({_failure_line(log)}); {VULKAN_HINT}")
                try:  # the client connects when it is made
                    client = ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
                    client.get_state()
                except ConnectionError:  # not listening yet
                    return None
                return client

            yield _poll(ready, deadline, "it did not answer on its port")
        finally:
            _stop(proc)


def _show(client: ViewerClient, rrd: Path, frame: int | None, deadline: float) -> None:
    """Open ``rrd``, wait for its recording, and pause the cursor at ``frame`` (None: the last one)."""
    client.open(str(rrd))

    def active() -> str | None:
        state = client.get_state()
        return state.active_recording if state.recordings else None

    store = _poll(active, deadline, f"{rrd} did not open as a recording")
    rec = next(r for r in client.get_state().recordings if r.store_id == store)
    timeline = next((t for t in rec.timelines if t.name == rec.current_timeline), None)
    if timeline is None or timeline.time_type != "sequence" or timeline.end is None:
        if frame is not None:
            raise UsageError(f"{rrd}: frame {frame} asked for, but the recording has no sequence timeline")
        client.set_time(play_state="paused", recording=store)
        return
    start = timeline.start if timeline.start is not None else timeline.end
    if frame is not None and not start <= frame <= timeline.end:
        raise UsageError(f"{rrd}: frame {frame} outside {timeline.name} {start}..{timeline.end}")
    at = timeline.end if frame is None else frame
    client.set_time(timeline.name, sequence=at, play_state="paused", recording=store)


def _settled_png(client: ViewerClient, deadline: float) -> bytes:
    """A screenshot taken once nothing is loading and it equals the one before it."""
    last: list[str] = []

    def shot() -> bytes | None:
        if client.get_state().loading:
            return None
        png = client.take_screenshot()
        digest = hashlib.sha256(png).hexdigest()
        done = last == [digest]
        last[:] = [digest]
        return png if done else None

    return _poll(shot, deadline, "the recording did not finish drawing", interval=0.25)


def screenshot_rrd(
    rrd: str | Path,
    png: str | Path,
    *,
    size: tuple[int, int] = DEFAULT_SIZE,
    frame: int | None = None,
    timeout_s: float = 60.0,
) -> Path:
    """Save a PNG of ``rrd`` as the native Rerun viewer shows it (its default blueprint), headless.

    ``size`` is the viewer's window in pixels (width, height), also the image's size; ``frame`` is
    the time on the recording's active timeline (a sequence timeline, e.g. ``frame``) to show, the
    last one by default; for a file with several recordings the viewer shows the one it opens first.
    Everything (start, load, drawing) must finish within ``timeout_s``. Returns ``png``, written
    whole or not at all. No display is needed; see the module docstring for what is.
    """
    rrd, png = Path(rrd).resolve(), Path(png)
    if not rrd.is_file():
        raise UsageError(f"{rrd}: no such recording file")
    if min(size) < 64:
        raise UsageError(f"screenshot size {size[0]}x{size[1]} too small (at least 64x64)")
    deadline = time.monotonic() + timeout_s
    with headless_viewer(size, deadline) as client:
        _show(client, rrd, frame, deadline)
        data = _settled_png(client, deadline)
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(f".{png.name}.{os.getpid()}.tmp")  # no half-written PNG under the real name
    try:
        tmp.write_bytes(data)
        tmp.replace(png)
    finally:
        tmp.unlink(missing_ok=True)
    return png
