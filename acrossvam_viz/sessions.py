"""Recorded sessions: a TOML spec in, a self-describing output folder out.

Spec (paths relative to the spec file)::

    data = "../data/simvrs-small"
    checkpoint = "../runs/tiny/checkpoint"
    split = "test"
    clips = 4                        # the first N clips of the split, or a list of clip ids
    instructions = ["lift the arm"]  # extra texts probed on every clip (labels probe_1, probe_2, ...)
    seed = 0                         # the within-split derangement for the shuffled-text control
    lpips = true
    evaluate = true                  # run acrossvam_core.eval.protocol.run_evaluation for the report
    particles = "auto"               # auto (masks where a clip has them, else proposals), masks, proposals
    images = "raw"                   # how the .rrd and .mcap store images: raw (lossless), jpeg, h264
    decode = "auto"                  # decode precision: bf16 (the default here; the committed metrics'),
                                     # fp32, or auto (the commands' default: bf16 where native, else fp32)
    run_name = "tiny-v2"             # names the checkpoint's run (default: <folder>-<short hash>)
    compare = ["../runs/other/checkpoint"]  # more checkpoints, side by side in the same recordings
    compare_names = ["other"]        # their run names, in order (default: derived as for run_name)

Output ``sessions/<name>/``: ``manifest.json`` (config hash, checkpoint hash, library versions, start
and end time; rewritten atomically at start and end, so it never reads half-written), ``session.rrd``,
``session.mcap``, ``report.md``, ``metrics.json``, and ``session.rbl``: a Rerun blueprint for the
archive itself (``rerun mcap convert session.mcap --application-id acrossvam -o m.rrd; rerun m.rrd
session.rbl``); ``acrossvam replay session.mcap --rrd r.rrd`` rebuilds the full recording instead.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import platform
import subprocess
import time
import tomllib
import uuid
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from acrossvam_core.data.format import SPLITS
from acrossvam_core.errors import SessionError
from acrossvam_core.runtime import DECODE_PRECISIONS
from acrossvam_core.sources import PARTICLE_SOURCES
from acrossvam_viz.names import (
    APPLICATION_ID,
    PERSISTENCE_SERIES,
    check_label,
    check_run_name,
    compared_label,
    default_run_name,
)
from acrossvam_viz.record import DiagnosticRecord
from acrossvam_viz.session_report import ClipSummary, evaluate
from acrossvam_viz.sinks.base import AtomicOutput, MultiSink, Sink
from acrossvam_viz.sinks.images import IMAGE_MODES, check_mode
from acrossvam_viz.sinks.mcap_sink import McapSink
from acrossvam_viz.sinks.rerun_layout import mcap_blueprint
from acrossvam_viz.sinks.rerun_sink import RerunSink

log = logging.getLogger("acrossvam")

LIBRARIES = (
    "acrossvam",
    "numpy",
    "torch",
    "rerun-sdk",
    "mcap",
    "mcap-protobuf-support",
    "foxglove-schemas-protobuf",
    "protobuf",
)
# Each spec key and the TOML types it takes (bool is not an int here: ``seed = true`` is refused).
SPEC_TYPES: dict[str, tuple[type, ...]] = {
    "name": (str,),
    "data": (str,),
    "checkpoint": (str,),
    "split": (str,),
    "clips": (int, list),
    "instructions": (list,),
    "seed": (int,),
    "lpips": (bool,),
    "evaluate": (bool,),
    "particles": (str,),
    "images": (str,),
    "decode": (str,),
    "run_name": (str,),
    "compare": (list,),
    "compare_names": (list,),
}
SPEC_KEYS = set(SPEC_TYPES)
_TYPE_WORDS = {str: "a string", int: "an integer", list: "a list", bool: "true or false"}


def check_name(name: str, what: str = "session name") -> str:
    """A name that becomes one folder or file name: not empty, ``.``, ``..`` or holding a separator."""
    if name in ("", ".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise SessionError(f"{what} {name!r} cannot be a folder name (empty, '.', '..' or with a separator)")
    return name


@dataclass(frozen=True)
class SessionSpec:
    """What to log: ``clips`` is a count (first N of the split) or explicit clip ids; ``particles``
    where each clip's particles come from (:data:`~acrossvam_core.sources.PARTICLE_SOURCES`);
    ``decode`` the decoder's precision (:data:`~acrossvam_core.runtime.DECODE_PRECISIONS`), for the
    records and the evaluation alike."""

    name: str
    data: Path
    checkpoint: Path
    split: str = "test"
    clips: int | tuple[str, ...] | None = None
    instructions: tuple[str, ...] = ()
    seed: int = 0
    lpips: bool = True
    evaluate: bool = True
    particles: str = "auto"
    images: str = "raw"
    decode: str = "bf16"
    run_name: str | None = None
    compare: tuple[Path, ...] = ()
    compare_names: tuple[str, ...] = ()
    source: Path | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise SessionError(f"split {self.split!r} is not one of {', '.join(SPLITS)}")
        if isinstance(self.clips, int) and (isinstance(self.clips, bool) or self.clips < 1):
            raise SessionError(f"clips must be a positive count or a list of clip ids, got {self.clips!r}")
        ids = self.clips if isinstance(self.clips, tuple) else None
        if ids is not None and (not ids or not all(isinstance(c, str) for c in ids)):
            raise SessionError("clips must be a non-empty list of clip id strings")
        if not all(isinstance(t, str) and t.strip() for t in self.instructions):
            raise SessionError("instructions must be non-empty strings")
        if self.particles not in PARTICLE_SOURCES:
            raise SessionError(
                f"particles must be one of {', '.join(PARTICLE_SOURCES)}, got {self.particles!r}"
            )
        if self.images not in IMAGE_MODES:
            raise SessionError(f"images must be one of {', '.join(IMAGE_MODES)}, got {self.images!r}")
        if self.decode not in DECODE_PRECISIONS:
            raise SessionError(f"decode must be one of {', '.join(DECODE_PRECISIONS)}, got {self.decode!r}")
        check_name(self.name)
        check_label(self.name.replace(".", "-"))
        try:
            for name in (self.run_name, *self.compare_names):
                if name is not None:
                    check_run_name(name)
        except ValueError as err:
            raise SessionError(str(err)) from None
        if len(self.compare_names) > len(self.compare):
            raise SessionError(
                f"{len(self.compare_names)} compare names for {len(self.compare)} compared checkpoints"
            )

    @property
    def labels(self) -> list[str]:
        """Rollout labels: correct, shuffled, then one per probe instruction."""
        return ["correct", "shuffled", *(f"probe_{i + 1}" for i in range(len(self.instructions)))]

    @property
    def checkpoints(self) -> tuple[Path, ...]:
        """The checkpoint, then the compared ones."""
        return (self.checkpoint, *self.compare)

    def config(self) -> dict[str, Any]:
        """The spec as plain JSON (paths as given, resolved against the spec file); the run name, the
        comparison and a decode precision other than bf16 only when given, so a spec without them
        keeps its config hash."""
        d = asdict(self)
        d.pop("source")
        d["data"], d["checkpoint"] = str(self.data), str(self.checkpoint)
        d["clips"] = list(self.clips) if isinstance(self.clips, tuple) else self.clips
        d["instructions"] = list(self.instructions)
        d["compare"], d["compare_names"] = [str(c) for c in self.compare], list(self.compare_names)
        for key in ("run_name", "compare", "compare_names"):
            if not d[key]:
                del d[key]
        if d["decode"] == "bf16":
            del d["decode"]
        return d

    def config_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.config(), sort_keys=True).encode()).hexdigest()

    @property
    def out_dir(self) -> Path:
        base = self.source.parent if self.source is not None else Path("sessions")
        return base / check_name(self.name)


def load_spec(path: str | Path) -> SessionSpec:
    """Read and check a TOML spec; relative paths are taken from the spec file's folder."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise SessionError(f"{path}: no such session spec") from None
    except UnicodeDecodeError as err:
        raise SessionError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    except tomllib.TOMLDecodeError as err:
        raise SessionError(f"{path}: not valid TOML ({err})") from None
    _check_types(path, raw)
    clips = raw.get("clips")
    try:
        return SessionSpec(
            name=raw.get("name", path.stem),
            data=Path(os.path.normpath(path.parent / raw["data"])),
            checkpoint=Path(os.path.normpath(path.parent / raw["checkpoint"])),
            split=raw.get("split", "test"),
            clips=tuple(clips) if isinstance(clips, list) else clips,
            instructions=tuple(raw.get("instructions", ())),
            seed=raw.get("seed", 0),
            lpips=raw.get("lpips", True),
            evaluate=raw.get("evaluate", True),
            particles=raw.get("particles", "auto"),
            images=raw.get("images", "raw"),
            decode=raw.get("decode", "bf16"),
            run_name=raw.get("run_name"),
            compare=tuple(Path(os.path.normpath(path.parent / c)) for c in raw.get("compare", ())),
            compare_names=tuple(raw.get("compare_names", ())),
            source=path,
        )
    except (SessionError, ValueError, TypeError) as err:
        raise SessionError(f"{path}: {err}") from None


def _check_types(path: Path, raw: dict[str, Any]) -> None:
    """Every key known and of its TOML type (one line naming the key and the file), lists of strings."""
    unknown = set(raw) - SPEC_KEYS
    if unknown:
        raise SessionError(f"{path}: unknown keys {sorted(unknown)} (known: {sorted(SPEC_KEYS)})")
    for key in ("data", "checkpoint"):
        if key not in raw:
            raise SessionError(f"{path}: {key!r} must be a path string (it is missing)")
    for key, value in raw.items():
        types = SPEC_TYPES[key]
        ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
        if ok and isinstance(value, list):
            ok = all(isinstance(v, str) for v in value)
        if not ok:
            want = " or ".join(_TYPE_WORDS[t] for t in types).replace("a list", "a list of strings")
            raise SessionError(f"{path}: {key!r} must be {want}, got {type(value).__name__} {value!r}")


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write to a temporary file, fsync, then rename over ``path``: readers see old or new, never half."""
    with AtomicOutput(path) as tmp, open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True, allow_nan=False)
        f.write("\n")


def library_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for lib in LIBRARIES:
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            out[lib] = "not installed"
    return out


def _git_commit() -> str:
    try:
        proc = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).parent,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return proc.stdout.strip() or "unknown"


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


@dataclass
class Inputs:
    """A spec's opened inputs: the clips, an inference session on the checkpoint, LPIPS, and the texts;
    with compared checkpoints, ``compare`` maps each further run name to its session (``run_name``
    names the first)."""

    clips: list[Any]
    session: Any
    lpips: Any
    shuffled: dict[str, str]
    extra: dict[str, str]
    info: dict[str, Any]
    particles: str = "auto"
    run_name: str = ""
    compare: dict[str, Any] = field(default_factory=dict)

    def labels(self, base: list[str]) -> list[str]:
        """Rollout labels: ``base`` for one checkpoint; ``<run>/<label>`` per run when comparing."""
        if not self.compare:
            return base
        return [compared_label(run, lab) for run in (self.run_name, *self.compare) for lab in base]


def open_inputs(spec: SessionSpec, *, device: Any = None) -> Inputs:
    """Open the dataset split, select the clips, load the checkpoint(s) (on ``device``, a torch device;
    default the CPU) and LPIPS (one clear error each)."""
    from acrossvam_core.common.lpips import load_lpips, lpips_unavailable_reason
    from acrossvam_core.common.text_sources import shuffled
    from acrossvam_core.data.dataset import open_dataset
    from acrossvam_core.inference import InferenceSession, decode_dtype, precision_name

    split = open_dataset(spec.data).split(spec.split)
    if not len(split):
        raise SessionError(f"{spec.data}: split {spec.split!r} has no clips")
    texts = dict(zip(split.clip_ids, shuffled([c.instruction for c in split], spec.seed), strict=True))
    if isinstance(spec.clips, tuple):
        missing = [c for c in spec.clips if c not in split]
        if missing:
            raise SessionError(f"{spec.data}: no clip {missing[0]!r} in split {spec.split!r}")
        clips = [split[c] for c in spec.clips]
    else:
        clips = list(split)[: spec.clips]
    runs = load_runs(spec, device=device)
    dtype = decode_dtype(spec.decode)
    lpips = load_lpips() if spec.lpips else None
    info = {
        "checkpoint_hash": runs[0][0]["checkpoint_hash"],
        "run_name": runs[0][0]["run_name"],
        "runs": [run for run, _ in runs],
        "clips": len(clips),
        "dataset": str(spec.data),
        "lpips": lpips.backbone if lpips is not None else (lpips_unavailable_reason() or "disabled"),
        "particles": spec.particles,
        "decode_precision": precision_name(dtype),
    }
    extra = {f"probe_{i + 1}": text for i, text in enumerate(spec.instructions)}
    sessions = [InferenceSession(ckpt.model, decode=dtype) for _, ckpt in runs]
    compare = {run["run_name"]: sess for (run, _), sess in zip(runs[1:], sessions[1:], strict=True)}
    return Inputs(
        clips, sessions[0], lpips, texts, extra, info, spec.particles, runs[0][0]["run_name"], compare
    )


def load_runs(spec: SessionSpec, *, device: Any = None) -> list[tuple[dict[str, str], Any]]:
    """Each checkpoint of the spec, loaded: ({run_name, checkpoint, checkpoint_hash}, checkpoint); a
    run name is the one given (``run_name``, ``compare_names``) or ``<folder>-<short hash>``."""
    from acrossvam_core.model.world_model import load_checkpoint

    given = (spec.run_name, *spec.compare_names)
    out: list[tuple[dict[str, str], Any]] = []
    for i, path in enumerate(spec.checkpoints):
        ckpt = load_checkpoint(path, device=device)
        if spec.particles == "proposals" and ckpt.model.proposals is None:
            raise SessionError(
                f"{path}: particles 'proposals' needs a proposal encoder, and the checkpoint has "
                "none (train one with the `proposals` training stage)"
            )
        name = (given[i] if i < len(given) else None) or default_run_name(path, ckpt.hash)
        out.append(({"run_name": name, "checkpoint": str(path), "checkpoint_hash": ckpt.hash}, ckpt))
    names = [run["run_name"] for run, _ in out]
    twice = next((name for name in names if names.count(name) > 1), None)
    if twice is not None:
        raise SessionError(f"two checkpoints are both run {twice!r}: give each its own --run-name")
    return out


def iter_records(inputs: Inputs) -> Iterator[DiagnosticRecord]:
    """One record per selected clip: encode, roll out every text, score (the slow part); with compared
    checkpoints, every run's rollouts in the one record (:func:`compared_record`)."""
    from acrossvam_viz.record import build_record

    for clip in inputs.clips:
        records = [
            build_record(
                session,
                clip,
                shuffled_instruction=inputs.shuffled[clip.clip_id],
                extra_texts=inputs.extra,
                lpips=inputs.lpips,
                particles=inputs.particles,
            )
            for session in (inputs.session, *inputs.compare.values())
        ]
        yield compared_record(dict(zip((inputs.run_name, *inputs.compare), records, strict=True)))


def compared_record(by_run: dict[str, DiagnosticRecord]) -> DiagnosticRecord:
    """One clip's records from several checkpoints as one: the first run's record, its rollouts and
    every other run's relabelled ``<run>/<label>``, and the other runs' own notes, prefixed by run.
    A single record is returned as it is."""
    from acrossvam_viz.record import Rollout

    (first, rec), *others = by_run.items()
    if not others:
        return rec
    rollouts = {compared_label(first, lab): ro for lab, ro in rec.rollouts.items()}
    for run, other in others:
        rollouts |= {compared_label(run, lab): ro for lab, ro in other.rollouts.items()}
        rec.notes += [f"{run}: {note}" for note in other.notes if note not in rec.notes]
    rec.rollouts = {lab: Rollout(lab, ro.prediction, ro.metrics) for lab, ro in rollouts.items()}
    return rec


def log_records(
    records: Iterable[DiagnosticRecord], sink: Sink, *, progress: bool = True, total: int | None = None
) -> list[ClipSummary]:
    """Write each record, printing one progress line per clip; returns the report's per-clip summaries."""
    kept: list[ClipSummary] = []
    t0 = time.perf_counter()
    for i, rec in enumerate(records, 1):
        sink.write(rec)
        summary = ClipSummary.of(rec)
        kept.append(summary)
        if progress:
            log_progress(summary, i, total, time.perf_counter() - t0)
    return kept


def log_progress(summary: ClipSummary, i: int, total: int | None, seconds: float) -> None:
    """The one line per logged clip: its index, PSNR against persistence, particle source, time so far."""
    psnr = summary.means.get("correct", {}).get("psnr", math.nan)
    pers = summary.means[PERSISTENCE_SERIES].get("psnr", math.nan)
    of = f"/{total}" if total else ""
    log.info(
        f"  [{i}{of}] {summary.clip_id} ({summary.robot}): PSNR correct {psnr:.2f} dB, persistence "
        f"{pers:.2f} dB{_particles_tag(summary)}  {seconds:.0f} s",
    )


def _particles_tag(rec: DiagnosticRecord | ClipSummary) -> str:
    """`` (no masks)``, `` (proposals)``, `` (no masks, proposals, 2 identity switches)`` or nothing."""
    tags = [] if rec.has_masks else ["no masks"]
    if rec.particle_source == "proposals":
        tags.append("proposals")
    if rec.identity_switches is not None:
        tags.append(f"{rec.identity_switches} identity switches")
    return f" ({', '.join(tags)})" if tags else ""


def provenance(
    spec: SessionSpec, info: dict[str, Any], session_id: str, *, git_commit: str | None = None
) -> dict[str, str]:
    """The strings every recording and archive carries: which spec, run(s), checkpoint(s), data and
    libraries. ``run_name``, ``checkpoint`` and ``checkpoint_hash`` name the one run (compared runs:
    ``A vs B``, and the paths and hashes joined by ``, ``); ``runs`` is the JSON list of every run."""
    runs = info.get("runs") or [
        {
            "run_name": spec.run_name or default_run_name(spec.checkpoint),
            "checkpoint": str(spec.checkpoint),
            "checkpoint_hash": str(info.get("checkpoint_hash", "none")),
        }
    ]
    return {
        "session_id": session_id,
        "config_hash": spec.config_hash(),
        "run_name": " vs ".join(r["run_name"] for r in runs),
        "checkpoint": ", ".join(r["checkpoint"] for r in runs),
        "checkpoint_hash": ", ".join(r["checkpoint_hash"] for r in runs),
        "runs": json.dumps(runs),
        "dataset": str(spec.data),
        "split": spec.split,
        "start_time": _now(),
        "git_commit": git_commit or _git_commit(),
        "libraries": json.dumps(library_versions(), sort_keys=True),
    }


@dataclass
class SessionResult:
    out: Path
    manifest: dict[str, Any]
    clips: list[ClipSummary]


def run_session(
    spec: SessionSpec,
    *,
    out: Path | None = None,
    progress: bool = True,
    records: Iterable[DiagnosticRecord] | None = None,
    force: bool = False,
    live: dict[str, Any] | None = None,
    device: Any = None,
) -> SessionResult:
    """Run a spec into its output folder. ``records`` replaces model inference (tests, replays);
    ``live`` streams the recordings as well (:class:`RerunSink` keywords: ``connect``, ``serve_port``, ...);
    ``device`` (a torch device) is where the checkpoints run, the evaluation included.

    The manifest says ``running`` while it runs, then ``complete``, or ``failed`` with the one-line
    reason (the exception is raised on). A folder that already holds a session is refused unless
    ``force``: its files are replaced only as the new run writes them (each atomically).
    """
    out = Path(out) if out is not None else spec.out_dir
    if (out / "manifest.json").is_file() and not force:
        raise SessionError(f"{out} already holds a session; run with force to replace it")
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(started))
    manifest = _manifest(spec, f"{spec.name}-{stamp}-{uuid.uuid4().hex[:8]}")
    write_json_atomic(out / "manifest.json", manifest)
    try:
        kept, counts = _log_session(
            spec, out, manifest, records, progress, started, live or {}, device=device
        )
    except BaseException as err:
        reason = " ".join(str(err).split()) or type(err).__name__
        manifest.update(
            status="failed", error=reason, end_time=_now(), wall_s=round(time.time() - started, 2)
        )
        write_json_atomic(out / "manifest.json", manifest)
        raise
    manifest.update(
        status="complete",
        end_time=_now(),
        wall_s=round(time.time() - started, 2),
        clips_logged=len(kept),
        mcap_topics=dict(sorted(counts.items())),
    )
    write_json_atomic(out / "manifest.json", manifest)
    return SessionResult(out, manifest, kept)


def _manifest(spec: SessionSpec, session_id: str) -> dict[str, Any]:
    """The manifest as written at the start (status ``running``)."""
    return {
        "session_id": session_id,
        "status": "running",
        "spec": spec.config(),
        "config_hash": spec.config_hash(),
        "spec_file": str(spec.source) if spec.source else None,
        "start_time": _now(),
        "end_time": None,
        "libraries": library_versions(),
        "git_commit": _git_commit(),
        "host": platform.node(),
        "outputs": {
            "rerun": "session.rrd",
            "mcap": "session.mcap",
            "report": "report.md",
            "metrics": "metrics.json",
            "mcap_blueprint": "session.rbl",
        },
    }


def _log_session(
    spec: SessionSpec,
    out: Path,
    manifest: dict[str, Any],
    records: Iterable[DiagnosticRecord] | None,
    progress: bool,
    started: float,
    live: dict[str, Any],
    *,
    device: Any = None,
) -> tuple[list[ClipSummary], dict[str, int]]:
    """Open the inputs, log every record to the .rrd and .mcap, write the blueprint and the report."""
    info: dict[str, Any] = {"checkpoint_hash": "none (records given)"}
    model_run = records is None
    labels = spec.labels
    if records is None:
        inputs = open_inputs(spec, device=device)
        info, records, labels = inputs.info, iter_records(inputs), inputs.labels(spec.labels)
    manifest.update(info)
    write_json_atomic(out / "manifest.json", manifest)
    session_id = manifest["session_id"]
    prov = provenance(spec, info, session_id, git_commit=manifest["git_commit"])
    images = check_mode(spec.images)
    rerun = RerunSink(
        out / "session.rrd", provenance=prov, session_id=session_id, labels=labels, images=images, **live
    )
    mcap = McapSink(out / "session.mcap", provenance=prov, start_ns=int(started * 1e9), images=images)
    with MultiSink(rerun, mcap) as sink:
        kept = log_records(records, sink, progress=progress, total=info.get("clips"))
    mcap_blueprint(labels).save(APPLICATION_ID, str(out / "session.rbl"))
    manifest["evaluation"] = evaluate(
        out, kept, spec, info=info, manifest=manifest, model_run=model_run, progress=progress, device=device
    )
    return kept, mcap.counts
