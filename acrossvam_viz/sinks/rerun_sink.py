"""Rerun sink: one recording per clip, all in one ``.rrd`` file, through explicit ``RecordingStream``s.

Why one recording per clip rather than a ``clip`` timeline: a clip is browsed by scrubbing its own
``frame``/``time`` timeline (0..8). On a single recording with a ``clip`` timeline, scrubbing ``frame``
would resolve every entity to whichever clip was logged last at that frame, and scrubbing ``clip``
would show only each clip's last frame; separate recordings keep frames, particles and plots of one
clip together, and the viewer's recording list becomes the clip browser (named "003 · clip-id · robot").

Crash safety: each clip is written to its own complete part file (``OUT.rrd.parts/00003.rrd``, closed
on a background thread while the next clip is logged, at most one clip in flight), the default
blueprint to ``OUT.rrd.parts/blueprint.rrd``; the parts are joined into ``OUT.rrd`` with ``rerun rrd
route`` (messages copied without decoding them, the recordings' footers joined, so ``rerun rrd verify``
passes; written under a temporary name and renamed) and removed. The join runs beside the logging
(:class:`PipedMerge`: each finished part is piped into one ``rerun rrd route`` process by a feeder
process as soon as it is closed), so ``close()`` only waits for its tail; should it fail, the parts are
merged with ``rerun rrd merge`` instead (which decodes and re-encodes every chunk). ``abort()`` (an
exception) and a SIGKILL leave the parts and an earlier ``OUT.rrd`` as they were, losing at most the
clip being logged and the one being closed (a few tens of milliseconds of logging):
:func:`recover_rrd` merges what is left, and :func:`leftover_parts` says how many clips a later run can
keep (``resume_parts``).

Speed: the logging itself is :mod:`.rerun_layout` (columns built by :mod:`.rerun_columns`); the sink
adds one stream per clip and the join, whose copying runs in other processes.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import shutil
import subprocess
import sys
import uuid
import warnings
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from acrossvam_viz import names as n
from acrossvam_viz.record import DiagnosticRecord
from acrossvam_viz.sinks.base import AtomicOutput, SinkBase, SinkEvent
from acrossvam_viz.sinks.images import ImageMode, check_mode
from acrossvam_viz.sinks.rerun_layout import ClipLogger, blueprint


def rerun_cli() -> Path:
    """The ``rerun`` executable shipped inside the rerun-sdk wheel (same version as the SDK)."""
    import rerun_cli as pkg

    exe = Path(pkg.__file__).parent / "rerun"
    if not exe.is_file():
        raise FileNotFoundError(f"{exe}: rerun executable missing from the rerun-sdk install")
    return exe


def merge_rrd(parts: Sequence[Path], out: Path, *, continue_on_error: bool = False) -> None:
    """Merge .rrd files (each may hold several recordings, or be cut short) into one file, atomically.

    The merged file's store order is not the input order (``rerun rrd merge`` does not keep it); the
    recording names carry the clip index, so the viewer's clip table sorts back into session order.
    """
    flags = ["--continue-on-error"] if continue_on_error else []
    with AtomicOutput(out) as tmp:
        proc = subprocess.run(
            [str(rerun_cli()), "rrd", "merge", *flags, "-o", str(tmp), *map(str, parts)],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-1:] or ["(no output)"]
            raise RuntimeError(f"rerun rrd merge failed for {out}: {tail[0]}")


PIPE_BYTES = 1 << 20  # the merge's input pipe (Linux's default pipe-max-size): one wake-up per MiB
# The feeder: a small child process that copies each part named on its stdin (one file name a line,
# relative to the parts folder in argv[1]) to its stdout, the merge's input: with sendfile on Linux (in
# the kernel), a plain copy elsewhere. A child, not a thread, so the copying never waits for the GIL
# of the process that logs (nor makes it wait). After each part it starts the disk writes of what the
# merge has written so far (argv[2]; POSIX_FADV_DONTNEED starts them without waiting), so the fsync
# in :meth:`PipedMerge.finish` has only the tail left to wait for.
FEEDER = """\
import os, shutil, sys
out, merged = sys.stdout.buffer, None
for name in sys.stdin:
    with open(os.path.join(sys.argv[1], name.strip()), "rb") as part:
        if sys.platform != "linux":
            shutil.copyfileobj(part, out, 1 << 20)
            out.flush()
            continue
        size, sent = os.fstat(part.fileno()).st_size, 0
        while sent < size:
            sent += os.sendfile(1, part.fileno(), sent, size - sent)
    try:
        merged = os.open(sys.argv[2], os.O_RDONLY) if merged is None else merged
        os.posix_fadvise(merged, 0, 0, os.POSIX_FADV_DONTNEED)
    except OSError:  # not created yet: next time
        pass
"""


class PipedMerge:
    """One ``rerun rrd route`` reading concatenated .rrd files from its stdin, fed part by part (in
    order, by a feeder process: :data:`FEEDER`) while the logging goes on; :meth:`finish` renames its
    output onto ``out``.

    ``route`` copies the messages as they are and joins the parts' footers, which needs each part's
    stores to follow one another (a part holds one recording, or only the blueprint: see
    :func:`write_blueprint_part`); if it fails (parts written otherwise), :meth:`finish` falls back to
    :func:`merge_rrd` over the same parts.

    It writes into ``PATH.parts/merged.tmp`` (not a ``*.rrd``, so never taken for a part): a crash of
    this process ends its input, and what it then writes there is removed by the next run.
    """

    def __init__(self, out: Path) -> None:
        self.out = out
        self.folder = parts_dir(out)
        self.tmp = self.folder / "merged.tmp"
        self._log_path = self.folder / "merge.log"
        self._log = open(self._log_path, "w+b")  # noqa: SIM115 (closed in finish/abort)
        self.proc = subprocess.Popen(
            [str(rerun_cli()), "rrd", "route", "-o", str(self.tmp)],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=self._log,
        )
        assert self.proc.stdin is not None
        with contextlib.suppress(OSError):  # a bigger pipe where the system allows it
            fcntl.fcntl(self.proc.stdin.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        self.feeder = subprocess.Popen(
            [sys.executable, "-I", "-S", "-c", FEEDER, str(self.folder), str(self.tmp)],
            stdin=subprocess.PIPE,
            stdout=self.proc.stdin,
            stderr=self._log,
        )
        self.proc.stdin.close()  # the feeder holds the merge's input now: its exit ends that input
        self._parts: list[Path] = []

    def add(self, part: Path) -> None:
        """Queue a finished part file (in the parts folder); it is piped to the merge in the order added."""
        assert part.parent == self.folder and self.feeder.stdin is not None
        self._parts.append(part)
        with contextlib.suppress(OSError):  # the feeder or the merge died: finish() says so
            self.feeder.stdin.write(f"{part.name}\n".encode())
            self.feeder.stdin.flush()

    def finish(self) -> None:
        """End the input, wait for the merge and move its output onto ``out`` (fsynced, atomically)."""
        self._close_input()
        fed = self.feeder.wait() == 0
        ok = self.proc.wait() == 0 and fed
        self._close_log()
        if not ok:  # ``route`` refuses parts whose stores interleave (as earlier versions wrote them)
            self.tmp.unlink(missing_ok=True)
            merge_rrd(self._parts, self.out)
            return
        AtomicOutput(self.out, self.tmp).commit()

    def _close_input(self) -> None:
        assert self.feeder.stdin is not None
        with contextlib.suppress(OSError):  # a broken pipe: the feeder has gone
            self.feeder.stdin.close()

    def abort(self) -> None:
        """Stop the merge without output (the parts stay where they are)."""
        self.feeder.kill()
        self.proc.kill()
        self._close_input()
        self.feeder.wait()
        self.proc.wait()
        self._close_log()
        self.tmp.unlink(missing_ok=True)

    def _close_log(self) -> None:
        self._log.close()
        self._log_path.unlink(missing_ok=True)


def write_blueprint_part(
    path: Path, recording_id: str, blueprint: rrb.Blueprint, sinks: Sequence[Any] = ()
) -> None:
    """The default blueprint alone in part file ``path`` (and sent to ``sinks``): its stream logs no
    data and sends no properties, so the file holds the blueprint store and only the store info of
    ``recording_id`` (the session's first clip), which ``rerun rrd route`` can join."""
    stream = rr.RecordingStream(n.APPLICATION_ID, recording_id=recording_id, send_properties=False)
    stream.set_sinks(rr.FileSink(str(path)), *sinks, default_blueprint=blueprint)
    stream.disconnect()


BLUEPRINT_PART = "blueprint.rrd"


def parts_dir(path: Path) -> Path:
    """Where the per-clip part files of ``path`` are written until ``close()`` merges them."""
    return path.with_name(f"{path.name}.parts")


def _clip_parts(path: Path) -> list[Path]:
    return sorted(p for p in parts_dir(path).glob("*.rrd") if p.stem.isdigit())


def leftover_parts(path: str | Path) -> tuple[str | None, int]:
    """After a crash: (session id, how many leading clip parts ``00000.rrd``, ``00001.rrd``, ... are
    complete). Parts are numbered by clip; only the last two can be cut off (the one being logged at
    the crash and the one still being closed beside it)."""
    parts = _clip_parts(Path(path))
    count = next((i for i, p in enumerate(parts) if p.stem != f"{i:05d}"), len(parts))
    for last in (count - 2, count - 1):
        if last >= 0 and not verify_rrd(parts[last])[0]:
            count = last
            break
    if not count:
        return None, 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rid = rr.chunk.RrdReader(str(parts[0])).recordings()[0].recording_id
    return rid.removesuffix("-00000"), count


def recover_rrd(path: str | Path) -> int:
    """After a crash: merge ``PATH.parts/*.rrd`` into ``PATH``; returns how many part files were merged."""
    path = Path(path)
    parts = sorted(parts_dir(path).glob("*.rrd"))
    if parts:
        merge_rrd(parts, path, continue_on_error=True)  # the last part may be cut off mid-chunk
    return len(parts)


def any_values(values: Mapping[str, Any]) -> rr.AnyValues:
    """Recording properties from a plain mapping (keys become the viewer's clip-table columns)."""
    return rr.AnyValues(**dict(values))


def clip_means(record: DiagnosticRecord) -> dict[str, float]:
    """``psnr_correct``, ``lpips_persistence``, ...: per-clip means, shown as columns of the viewer's clip
    table (a multi-recording .rrd opens as a dataset whose segments are the clips)."""
    out = {}
    for s, vals in record.metric_series().items():
        for m, v in vals.items():
            v = np.asarray(v, np.float64)
            if np.isfinite(v).any():
                out[f"{m}_{s.replace('/', '_')}"] = float(np.nanmean(v))  # A/correct: psnr_A_correct
    return out


RUN_KEYS = ("run_name", "checkpoint", "checkpoint_hash")


def run_properties(provenance: Mapping[str, str]) -> dict[str, Any]:
    """The ``run`` property (run name, checkpoint path and hash) and, for compared checkpoints
    (``runs``: a JSON list of ``{run_name, checkpoint, checkpoint_hash}``), the ``compare`` property
    with one list per key; {} where the provenance names no run."""
    out: dict[str, Any] = {}
    run = {k: provenance[k] for k in RUN_KEYS if k in provenance}
    if run:
        out["run"] = run
    runs = json.loads(provenance.get("runs", "[]"))
    if len(runs) > 1:
        out["compare"] = {f"{k}s": [str(r.get(k, "")) for r in runs] for k in RUN_KEYS}
    return out


class RerunSink(SinkBase):
    """Write records to an .rrd file and/or live: ``connect`` to a viewer URL, ``serve_port`` (a gRPC
    server on 127.0.0.1; ``web_viewer`` also hosts Rerun's web viewer on it and, unless ``headless``,
    opens a browser), ``spawn_port`` (spawn a native viewer there), or ``stdout`` (an .rrd stream
    to pipe into ``rerun -``; nothing else can be combined with it).

    ``labels`` names the rollouts the default blueprint lays out (first = the main prediction);
    ``provenance`` is attached to every recording as the ``session`` property, its run (name,
    checkpoint path and hash, :func:`run_properties`) as the ``run`` and ``compare`` properties, and
    the run name ends every recording's name; ``images`` is how images are stored (``raw``,
    ``jpeg`` or ``h264``: :mod:`.images`). ``hold`` runs when every record is written, before a
    successful ``close()`` shuts the server (``--serve``: until Ctrl-C). ``resume_parts`` keeps that
    many leading clip parts of an interrupted run (same ``session_id``) and goes on after them; any
    other leftover parts are removed.

    Sharded logging (``log --ray``): a shard's sink has ``parts_only`` (its clips' part files stay in
    ``PATH.parts/``, numbered from ``first_index``, with no blueprint and no merge) and the session's
    sink takes each part in clip order with :meth:`adopt_part`, so the joined file is the one a single
    process writes.
    """

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        connect: str | None = None,
        serve_port: int | None = None,
        provenance: Mapping[str, str] | None = None,
        session_id: str | None = None,
        labels: Sequence[str] = ("correct", "shuffled"),
        flush_interval: float = 1.0,
        keep_parts: bool = False,
        resume_parts: int = 0,
        first_index: int = 0,
        parts_only: bool = False,
        images: ImageMode = "raw",
        stdout: bool = False,
        spawn_port: int | None = None,
        web_viewer: bool = False,
        headless: bool = False,
        hold: Callable[[], object] | None = None,
    ) -> None:
        super().__init__(flush_interval=flush_interval)
        live = (connect, serve_port, spawn_port)
        if path is None and not stdout and all(x is None for x in live):
            raise ValueError(
                "RerunSink needs a file path, a viewer URL to connect to, a port to serve or spawn on, "
                "or stdout"
            )
        if stdout and (path is not None or any(x is not None for x in live)):
            raise ValueError("RerunSink: stdout cannot be combined with a file or a viewer")
        self.path = Path(path) if path is not None else None
        self.stdout = stdout
        self.hold = hold
        self.session_id = session_id or uuid.uuid4().hex[:12]
        self.provenance = dict(provenance or {})
        self.run_name = self.provenance.get("run_name")
        # The same in every recording: converted once.
        self._properties = {"session": any_values(self.provenance)} if self.provenance else {}
        self._properties |= {k: any_values(v) for k, v in run_properties(self.provenance).items()}
        self.blueprint = blueprint([n.check_label(lab) for lab in labels])
        self.keep_parts = keep_parts
        self.images = check_mode(images)
        self.count = resume_parts or first_index
        self.parts_only = parts_only
        self.urls = [connect] if connect else []
        self._server: rr.RecordingStream | None = None
        self._events: rr.RecordingStream | None = None
        self._event_seq = 0
        self._merge: PipedMerge | None = None
        # A clip's stream is closed (flushed, its part file completed) on this thread while the next
        # clip is logged; at most one clip is in flight (:meth:`_settle` waits for it, then hands its
        # part to the merge), so a crash loses at most that clip and the one being logged.
        self._closer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rrd-close")
        self._closing: tuple[Future[None], Path | None] | None = None
        if serve_port is not None:  # a stream that only holds the server; clip streams connect to it
            self._server = rr.RecordingStream(n.APPLICATION_ID, recording_id=f"{self.session_id}-server")
            self._server.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=serve_port))
            self._server.send_recording_name(f"session {self.session_id}")
            if self.provenance:
                self._server.send_property("session", any_values(self.provenance))
            self.urls.append(f"rerun+http://127.0.0.1:{serve_port}/proxy")
            if web_viewer:
                rr.serve_web_viewer(open_browser=not headless, connect_to=self.urls[-1])
        if spawn_port is not None:
            rr.spawn(port=spawn_port, connect=False)
            self.urls.append(f"rerun+http://127.0.0.1:{spawn_port}/proxy")
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            parts = parts_dir(self.path)
            kept = {f"{i:05d}.rrd" for i in range(resume_parts)}
            if resume_parts and len(kept & {p.name for p in _clip_parts(self.path)}) < resume_parts:
                raise ValueError(f"{parts}: fewer than {resume_parts} clip parts to resume from")
            for p in parts.glob("*") if parts.is_dir() else ():
                if p.name not in kept:
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
            parts.mkdir(exist_ok=True)
            if not parts_only:
                self._start_merge(parts)

    def _start_merge(self, parts: Path) -> None:
        """The join of the parts folder into the file, fed the kept parts and the blueprint part first."""
        assert self.path is not None
        self._merge = PipedMerge(self.path)
        for p in _clip_parts(self.path):
            self._merge.add(p)
        sinks = [rr.GrpcSink(url) for url in self.urls]
        write_blueprint_part(parts / BLUEPRINT_PART, f"{self.session_id}-00000", self.blueprint, sinks)
        self._merge.add(parts / BLUEPRINT_PART)

    def _stream(self, recording_id: str, part: str, name: str) -> rr.RecordingStream:
        stream = rr.RecordingStream(n.APPLICATION_ID, recording_id=recording_id)
        # With a file, the default blueprint has a part of its own (written once); live only, the first
        # recording carries it.
        first = self.path is None and self.count == 0 and self._events is None
        default = self.blueprint if first else None
        if self.stdout:  # one .rrd stream per recording, one after the other: `rerun -` reads them all
            stream.stdout(default_blueprint=default)
        else:
            sinks: list[Any] = [rr.GrpcSink(url) for url in self.urls]
            if self.path is not None:
                sinks.insert(0, rr.FileSink(str(parts_dir(self.path) / part)))
            stream.set_sinks(*sinks, default_blueprint=default)
        stream.send_recording_name(f"{name} · {self.run_name}" if self.run_name else name)
        for key, values in self._properties.items():
            stream.send_property(key, values)
        return stream

    def write(self, record: DiagnosticRecord) -> None:
        self._check_open()
        for label in record.rollouts:
            n.check_label(label)
        i = self.count
        stream = self._stream(
            f"{self.session_id}-{i:05d}", f"{i:05d}.rrd", f"{i:03d} · {record.clip_id} · {record.robot}"
        )
        stream.send_property(
            "clip",
            rr.AnyValues(
                clip_id=record.clip_id,
                robot=record.robot,
                split=record.split,
                protocol=record.protocol,
                group=record.group,
                instruction=record.instruction,
                shuffled_instruction=record.shuffled_instruction,
                fps=record.fps,
                has_particles=record.has_particles,
                has_masks=record.has_masks,
                particle_source=record.particle_source,
                identity_switches=record.identity_switches,
                rollouts=list(record.rollouts) or None,
            ),
        )
        means = clip_means(record)
        if means:
            stream.send_property("metrics", any_values(means))
        ClipLogger(stream, record, self.images).log_all()
        self._settle()
        part = parts_dir(self.path) / f"{i:05d}.rrd" if self.path is not None else None
        # stdout is one byte stream for every recording: the next must not start before this one ends.
        # Elsewhere the close is one call on the closer thread (one GIL hand-over per clip).
        closing = self._closer.submit(stream.disconnect)  # disconnect() flushes first
        self._closing = (closing, part)
        if self.stdout:
            self._settle()
        self.count += 1
        self.flush_due()

    def adopt_part(self, data: bytes) -> None:
        """Take clip :attr:`count`'s complete part file, written by a shard's ``parts_only`` sink with
        this session id and that ``first_index``, as if this sink had logged the clip."""
        self._check_open()
        if self.path is None or self._merge is None:
            raise ValueError("adopt_part needs a sink that writes a file")
        self._settle()
        part = parts_dir(self.path) / f"{self.count:05d}.rrd"
        part.write_bytes(data)
        self._merge.add(part)
        self.count += 1

    def _settle(self) -> None:
        """Wait until the clip in flight is on disk (re-raising its error, if any), then hand its part
        to the merge."""
        if self._closing is not None:
            (closing, part), self._closing = self._closing, None
            closing.result()
            if self._merge is not None and part is not None:
                self._merge.add(part)

    def write_event(self, event: SinkEvent) -> None:
        """Events (panel edits, ...) go to one extra recording named "events", as text logs."""
        self._check_open()
        if self._events is None:
            self._events = self._stream(f"{self.session_id}-events", "events.rrd", "events")
        self._events.set_time(n.EVENT, sequence=self._event_seq)
        where = f"[{event.clip_id}] " if event.clip_id else ""
        self._events.log(n.EVENTS, rr.TextLog(f"{event.kind}: {where}{event.message}"))
        self._event_seq += 1
        if self.flush_due():
            self._events.flush()

    def _disconnect(self, *, quiet: bool = False) -> None:
        """Close every stream; ``quiet`` (an abort) does not raise for the clip in flight."""
        try:
            self._settle()
        except Exception:
            if not quiet:
                raise
        finally:
            self._closer.shutdown()
        if self._events is not None:
            self._events.flush()
            self._events.disconnect()
        if self._server is not None:
            self._server.disconnect()

    def abort(self) -> None:
        """Close the streams; keep the part files (clips so far) and leave ``path`` as it was."""
        if self.closed:
            return
        super().abort()
        self._disconnect(quiet=True)
        if self._merge is not None:
            self._merge.abort()

    def close(self) -> None:
        if self.closed:
            return
        if self.hold is not None:
            self.hold()
        super().close()
        self._disconnect()
        if self.path is None or self._merge is None:  # live only, or a shard's parts (kept)
            return
        parts = parts_dir(self.path)
        if self._events is not None:
            self._merge.add(parts / "events.rrd")
        if not _clip_parts(self.path) and self._events is None:  # an empty session: still one recording
            empty = rr.RecordingStream(n.APPLICATION_ID, recording_id=f"{self.session_id}-empty")
            empty.set_sinks(rr.FileSink(str(parts / "empty.rrd")))
            empty.send_recording_name("empty session")
            empty.disconnect()
            self._merge.add(parts / "empty.rrd")
        self._merge.finish()
        if not self.keep_parts:
            shutil.rmtree(parts, ignore_errors=True)


def read_rrd(path: str | Path) -> dict[str, dict[str, list[Any]]]:
    """Recording id → entity path → that entity's chunks (``rerun.chunk.Chunk``): checks and tests."""
    reader = rr.chunk.RrdReader(str(path))
    out: dict[str, dict[str, list[Any]]] = {}
    for store in reader.recordings():
        entities: dict[str, list[Any]] = {}
        for chunk in reader.stream(store=store):
            entities.setdefault(chunk.entity_path, []).append(chunk)
        out[store.recording_id] = entities
    return out


def verify_rrd(path: str | Path) -> tuple[bool, str]:
    """``rerun rrd verify PATH`` (footers included): (passed, last output line)."""
    proc = subprocess.run(
        [str(rerun_cli()), "rrd", "verify", str(path)], capture_output=True, text=True, check=False
    )
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    return proc.returncode == 0, lines[-1] if lines else ""
