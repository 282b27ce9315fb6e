"""``acrossvam log``: log clips to Rerun and/or MCAP; ``acrossvam replay``: rebuild an .rrd from an MCAP.

Both write each output under a temporary name and rename it into place when it is complete, so a
failed or killed run never replaces an earlier file; they refuse an existing output unless ``--force``.
An interrupted ``log`` leaves ``OUT.mcap.partial`` and ``OUT.rrd.parts/``; ``log --resume`` with the
same options keeps the clips they hold and logs only the rest.

Rerun output takes Rerun's standard flags (:mod:`.rerun_flags`: ``--save`` alias ``--rrd``,
``--stdout``, ``--serve``/``--serve-web``, ``--connect``, ``--headless``). ``--checkpoint`` repeated
compares checkpoints: every clip's rollouts of each run go into the same recording and archive as
``<run>/<label>`` (``--run-name`` names the runs in order; by default ``<folder>-<short hash>``).
``--ray`` computes the clips as Ray tasks and merges their recordings into the same two files
(:mod:`acrossvam_viz.sharded_log`); ``--device`` is where the checkpoints run in this process.
"""

from __future__ import annotations

import argparse
import logging
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from acrossvam_core.errors import UsageError
from acrossvam_core.sources import PARTICLE_SOURCES
from acrossvam_viz.commands.rerun_flags import add_rerun_args, reports_to_stderr, rerun_targets
from acrossvam_viz.commands.scale_flags import add_decode_arg, add_device_arg, add_ray_arg
from acrossvam_viz.sinks.images import IMAGE_MODES

log = logging.getLogger("acrossvam")

if TYPE_CHECKING:
    from acrossvam_viz.record import DiagnosticRecord
    from acrossvam_viz.sessions import Inputs, SessionSpec

LOG_EPILOG = """outputs: each file is written as a temporary file and renamed into place only when the run
succeeds; a failed run leaves an existing OUT.rrd / OUT.mcap untouched. An existing output is
refused unless --force is given.

after a crash, Ctrl-C or error: the clips logged so far stay in OUT.mcap.partial (an MCAP archive,
readable by 'acrossvam replay') and OUT.rrd.parts/ (one .rrd per clip). Run the same command again
with --resume to keep those clips and log only the remaining ones: with --mcap the kept clips are
read back from OUT.mcap.partial (and the .rrd rebuilt from them), with only --rrd the complete part
files are kept. --force discards the leftovers and starts over.

Rerun output: --save/--rrd FILE, --stdout (pipe into 'rerun -'), --serve/--serve-web (gRPC and web
viewer on 127.0.0.1), --connect [--url URL]; with none of them (and no --mcap) a viewer is spawned
unless --headless. Several --checkpoint options compare checkpoints: each clip's recording holds
every run's rollouts (/prediction/<run>/<label>/...) with the runs' correct-text predictions side by
side; --run-name names the runs in --checkpoint order.
"""


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    log = sub.add_parser(
        "log",
        help="log diagnostic records of clips to .rrd / .mcap / a live viewer",
        epilog=LOG_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    log.add_argument("--data", required=True, type=Path, help="VRS dataset folder")
    log.add_argument(
        "--checkpoint",
        required=True,
        type=Path,
        action="append",
        help="checkpoint folder; repeat it to compare checkpoints side by side in the same recordings",
    )
    log.add_argument(
        "--run-name",
        action="append",
        default=[],
        metavar="NAME",
        help="run name of each --checkpoint, in order (letters, digits, '_', '-'; default: "
        "<checkpoint folder>-<short hash>), shown in recording names and properties",
    )
    log.add_argument("--split", default="test", help="split whose clips are logged")
    pick = log.add_mutually_exclusive_group()
    pick.add_argument(
        "--clips", type=int, default=None, help="the first N clips of the split (all when not given)"
    )
    pick.add_argument("--clip-ids", default=None, help="comma-separated clip ids")
    log.add_argument(
        "--instruction",
        action="append",
        default=[],
        metavar="TEXT",
        help="extra instruction probed on every clip (repeatable)",
    )
    log.add_argument("--seed", type=int, default=0, help="shuffled-text derangement seed")
    log.add_argument("--no-lpips", action="store_true", help="skip LPIPS (faster)")
    log.add_argument(
        "--particles",
        default="auto",
        choices=PARTICLE_SOURCES,
        help="particle source: auto (masks when the clip has them, else mask-free proposals), masks, "
        "proposals (also logs the proposals, their tracks and identity switches)",
    )
    log.add_argument(
        "--images",
        default="raw",
        choices=IMAGE_MODES,
        help="how the .rrd / .mcap store images: raw (lossless), jpeg (quality 90 per frame) or h264 "
        "(one stream per image entity and clip, no B-frames); metrics always use the lossless frames",
    )
    log.add_argument("--mcap", type=Path, default=None, help="MCAP archive to write")
    redo = log.add_mutually_exclusive_group()
    redo.add_argument("--force", action="store_true", help="replace existing outputs and discard leftovers")
    redo.add_argument(
        "--resume",
        action="store_true",
        help="finish an interrupted run of the same command: keep its logged clips, log the rest",
    )
    add_rerun_args(log)
    add_device_arg(log)
    add_ray_arg(log)
    add_decode_arg(log)
    log.set_defaults(func=_log)

    rep = sub.add_parser("replay", help="rebuild the Rerun recording of a session from its MCAP archive")
    rep.add_argument(
        "mcap",
        type=Path,
        help="SESSION.mcap, or the OUT.mcap.partial of an interrupted log (read up to the cut or damage)",
    )
    add_rerun_args(rep)
    rep.add_argument("--force", action="store_true", help="replace an existing --save/--rrd file")
    rep.add_argument(
        "--strict", action="store_true", help="fail on a cut-off or damaged archive instead of recovering"
    )
    rep.set_defaults(func=_replay)


def _log(args: argparse.Namespace) -> int:
    from acrossvam_core.cluster import uses_ray
    from acrossvam_core.model.checkpoint import CheckpointError
    from acrossvam_core.runtime import resolve_device
    from acrossvam_viz.sessions import SessionError, open_inputs
    from acrossvam_viz.sessions import provenance as make_provenance

    args.rrd = Path(args.save) if args.save else None
    args.rerun = rerun_targets(args, other_output=bool(args.mcap))
    if args.rerun is None and not args.mcap:
        raise UsageError(
            "nothing to write: give --save/--rrd, --mcap, --stdout, --serve or --connect "
            "(or leave out --headless to spawn a viewer)"
        )
    if args.rrd and args.mcap and args.rrd.resolve() == args.mcap.resolve():
        raise UsageError(f"{args.rrd}: --save/--rrd and --mcap name the same file")
    sharded = uses_ray(args.ray)
    if sharded:
        _check_ray_outputs(args)
    reports_to_stderr(args)
    _check_outputs(args)
    try:
        spec = _spec(args)
        inputs = open_inputs(spec, device=resolve_device(args.device))
    except (SessionError, CheckpointError) as err:
        raise UsageError(str(err)) from None
    session_id = f"log-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{uuid.uuid4().hex[:8]}"
    kept: Iterator[DiagnosticRecord] = iter(())
    resume_parts = 0
    if args.resume:
        session_id, kept, resume_parts = _leftovers(args, spec.config_hash(), session_id)
    prov = make_provenance(spec, inputs.info, session_id)
    log.info(
        f"log: {len(inputs.clips)} clips of {args.data} split {args.split!r}; LPIPS {inputs.info['lpips']}; "
        f"particles {args.particles}; run {prov['run_name']}"
    )
    total, labels = len(inputs.clips), inputs.labels(spec.labels)
    if sharded:
        _write_ray(args, spec, inputs, prov, labels)
    else:
        _write(args, _resumed(inputs, kept, resume_parts), prov, session_id, labels, resume_parts, total)
    for path in (args.rrd, args.mcap):
        if path:
            log.info(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    if args.resume and args.mcap:
        _old_partial(args.mcap).unlink(missing_ok=True)
    return 0


def _spec(args: argparse.Namespace) -> SessionSpec:
    """The session spec of a ``log`` command line: the first ``--checkpoint`` and the compared ones,
    each with its ``--run-name`` where given; ``--decode auto`` resolved here (bf16 or fp32), so the
    spec, its config hash and every Ray shard hold the precision this process decodes in."""
    from acrossvam_core.inference import decode_name
    from acrossvam_viz.sessions import SessionSpec

    names, ckpts = list(args.run_name), list(args.checkpoint)
    if len(names) > len(ckpts):
        raise UsageError(f"{len(names)} --run-name options for {len(ckpts)} --checkpoint options")
    ids = tuple(c for c in args.clip_ids.split(",") if c) if args.clip_ids else None
    return SessionSpec(
        name="log",
        data=args.data,
        checkpoint=ckpts[0],
        split=args.split,
        clips=ids or args.clips,
        instructions=tuple(args.instruction),
        seed=args.seed,
        lpips=not args.no_lpips,
        particles=args.particles,
        run_name=names[0] if names else None,
        compare=tuple(ckpts[1:]),
        compare_names=tuple(names[1:]),
        images=args.images,
        decode=decode_name(args.decode),
    )


def _leftovers_of(path: Path) -> Path | None:
    """The leftover of an interrupted run writing ``path``: ``PATH.partial`` or ``PATH.parts/``."""
    from acrossvam_viz.sinks.base import partial_path
    from acrossvam_viz.sinks.rerun_sink import parts_dir

    for left in (partial_path(path), _old_partial(path), parts_dir(path)):
        if left.is_file() or (left.is_dir() and any(left.iterdir())):
            return left
    return None


def _old_partial(mcap: Path) -> Path:
    """Where ``--resume`` moves the interrupted run's ``PATH.partial`` while it reads it back."""
    from acrossvam_viz.sinks.base import partial_path

    return partial_path(mcap).with_name(f"{mcap.name}.partial.resuming")


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse to overwrite an output or its leftovers unless told to; ``--resume`` needs leftovers."""
    paths = [p for p in (args.rrd, args.mcap) if p]
    left = {p: _leftovers_of(p) for p in paths}
    if args.resume:
        if not any(left.values()):
            raise UsageError(f"{', '.join(map(str, paths)) or 'no output'}: no interrupted run to resume")
        return
    for p in paths:
        if args.force:
            if p == args.mcap:
                _old_partial(p).unlink(missing_ok=True)
            continue
        if left[p] is not None:
            raise UsageError(
                f"{left[p]}: an interrupted run left clips here; give --resume to finish that run, or "
                "--force to discard them"
            )
        if p.exists():
            raise UsageError(f"{p} exists; give --force to replace it")


def _leftovers(args: argparse.Namespace, config_hash: str, session_id: str) -> tuple[str, Iterator, int]:
    """(session id, the interrupted run's complete clips to re-log, rrd parts to keep) for ``--resume``.

    With an MCAP its partial archive is the record of what was done (the .rrd is rebuilt from it);
    with only an .rrd, the complete leading part files are kept.
    """
    from acrossvam_viz import names as n
    from acrossvam_viz.sinks.base import partial_path
    from acrossvam_viz.sinks.replay import Archive, iter_messages, read_records
    from acrossvam_viz.sinks.rerun_sink import leftover_parts

    if not args.mcap:
        sid, count = leftover_parts(args.rrd)
        return sid or session_id, iter(()), count
    src = _old_partial(args.mcap)
    if not src.is_file():  # a resume that was itself interrupted keeps reading the first run's leftover
        if not partial_path(args.mcap).is_file():
            raise UsageError(f"{partial_path(args.mcap)}: no archive of the interrupted run to resume from")
        partial_path(args.mcap).rename(src)
    arc = Archive()
    next(iter_messages(src, arc), None)  # the session metadata comes before the first message
    meta = arc.metadata.get(n.SESSION_METADATA, {})
    if meta.get("config_hash") != config_hash:
        raise UsageError(
            f"{src}: the interrupted run used other options (its config hash differs); give the same "
            "options to resume it, or --force to start over"
        )
    return meta.get("session_id") or session_id, read_records(src), 0


def _resumed(inputs: Inputs, kept: Iterator[DiagnosticRecord], skip: int) -> Iterator[DiagnosticRecord]:
    """The kept clips (checked against this run's clip order), then the remaining clips, computed."""
    from acrossvam_viz.sessions import iter_records

    done = skip
    for rec in kept:
        if done >= len(inputs.clips) or rec.clip_id != inputs.clips[done].clip_id:
            raise UsageError(
                f"kept clip {rec.clip_id!r} is not clip {done + 1} of this run: resume with the same clips"
            )
        yield rec
        done += 1
    if done:
        log.info(f"  resumed after {done} clips already logged")
    inputs.clips = inputs.clips[done:]
    yield from iter_records(inputs)


def _write(
    args: argparse.Namespace,
    records: Iterator[DiagnosticRecord],
    prov: dict[str, str],
    session_id: str,
    labels: list[str],
    resume_parts: int,
    total: int,
) -> None:
    """Log to every requested sink; on a failure say where the clips logged so far were kept."""
    from acrossvam_viz.sessions import log_records
    from acrossvam_viz.sinks.base import MultiSink, Sink
    from acrossvam_viz.sinks.mcap_sink import McapSink
    from acrossvam_viz.sinks.rerun_sink import RerunSink

    sinks: list[Sink] = []
    if args.rerun is not None:
        resume = resume_parts if args.rrd else 0
        sinks.append(RerunSink(args.rrd, provenance=prov, session_id=session_id, labels=labels,
                               resume_parts=resume, images=args.images, **args.rerun))  # fmt: skip
    if args.mcap:
        sinks.append(McapSink(args.mcap, provenance=prov, images=args.images))
    if args.serve:
        url = f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"
        log.info(f"serving on {url} (web viewer opened; native viewer: rerun {url})")
    try:
        with MultiSink(*sinks) as sink:
            log_records(records, sink, total=total)
    except BaseException:
        left = [str(p) for p in (args.rrd, args.mcap) if p and _leftovers_of(p)]
        if left:
            log.warning(
                f"the clips logged so far are kept next to {' and '.join(left)}; "
                "run the same command with --resume to finish"
            )
        raise


def _check_ray_outputs(args: argparse.Namespace) -> None:
    """``--ray`` merges shard files: it writes --save/--rrd and --mcap only, and starts a whole run."""
    live = set(args.rerun or {}) - {"headless"}
    if live or (args.rerun is not None and args.rrd is None):
        raise UsageError(
            "--ray writes files: give --save/--rrd and/or --mcap (not --stdout, --serve, --connect or a "
            "spawned viewer; open the .rrd afterwards)"
        )
    if args.resume:
        raise UsageError("--ray starts a whole run: resume an interrupted one without --ray")


def _write_ray(
    args: argparse.Namespace, spec: SessionSpec, inputs: Inputs, prov: dict[str, str], labels: list[str]
) -> None:
    """The clips as Ray tasks, their recordings merged into the session's .rrd and .mcap."""
    from acrossvam_core.cluster import check_ray
    from acrossvam_viz.sharded_log import Session, write_sharded
    from acrossvam_viz.sinks.base import MultiSink, Sink
    from acrossvam_viz.sinks.mcap_sink import McapSink
    from acrossvam_viz.sinks.rerun_sink import RerunSink

    rerun = mcap = None
    if args.rrd:
        rerun = RerunSink(args.rrd, provenance=prov, session_id=prov["session_id"], labels=labels,
                          images=args.images)  # fmt: skip
    if args.mcap:
        mcap = McapSink(args.mcap, provenance=prov, images=args.images)
    import torch

    session = Session(spec, prov["session_id"], prov, labels, rerun is not None, mcap is not None,
                      torch.get_num_threads())  # fmt: skip
    sinks: list[Sink] = [s for s in (rerun, mcap) if s is not None]
    log.info(f"  sharding {len(inputs.clips)} clips over the Ray cluster {args.ray}")
    with MultiSink(*sinks):
        write_sharded(session, inputs, rerun, mcap, target=check_ray(args.ray))


def _replay(args: argparse.Namespace) -> int:
    from acrossvam_viz.sinks.replay import replay

    rrd = Path(args.save) if args.save else None
    live = rerun_targets(args)
    if live is None:
        raise UsageError(
            "nothing to write: give --save/--rrd, --stdout, --serve or --connect (or no --headless)"
        )
    if not args.mcap.is_file():
        raise UsageError(f"{args.mcap}: no such MCAP file")
    if rrd is not None and rrd.exists() and not args.force:
        raise UsageError(f"{rrd} exists; give --force to replace it")
    reports_to_stderr(args)
    arc = replay(args.mcap, rrd, recover=not args.strict, live=live)
    log.info(f"replayed {arc.clips} clips from {args.mcap}" + (f" into {rrd}" if rrd else ""))
    if arc.problem:
        log.warning(f"{args.mcap} is {arc.problem}; {arc.partial_clips} partial clip(s) left out")
    return 0
