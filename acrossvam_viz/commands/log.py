"""``acrossvam log``: log clips to Rerun and/or MCAP; ``acrossvam replay``: rebuild an .rrd from an MCAP."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from acrossvam_core.sources import PARTICLE_SOURCES


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    log = sub.add_parser("log", help="log diagnostic records of clips to .rrd / .mcap / a live viewer")
    log.add_argument("--data", required=True, type=Path, help="VRS dataset folder")
    log.add_argument("--checkpoint", required=True, type=Path, help="checkpoint folder")
    log.add_argument("--split", default="test")
    pick = log.add_mutually_exclusive_group()
    pick.add_argument("--clips", type=int, default=None, help="the first N clips of the split (default all)")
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
    log.add_argument("--rrd", type=Path, default=None, help="Rerun file to write")
    log.add_argument("--mcap", type=Path, default=None, help="MCAP archive to write")
    log.add_argument(
        "--serve",
        nargs="?",
        const=9876,
        type=int,
        default=None,
        metavar="PORT",
        help="serve the recordings over gRPC on 127.0.0.1:PORT (default 9876) until Ctrl-C",
    )
    log.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    log.set_defaults(func=_log)

    rep = sub.add_parser("replay", help="rebuild the Rerun recording of a session from its MCAP archive")
    rep.add_argument("mcap", type=Path, help="SESSION.mcap (a crashed, cut-off file reads up to the cut)")
    rep.add_argument("--rrd", required=True, type=Path, help="Rerun file to write")
    rep.add_argument("--strict", action="store_true", help="fail on a cut-off archive instead of recovering")
    rep.set_defaults(func=_replay)


def _log(args: argparse.Namespace) -> int:
    from acrossvam_core.errors import UsageError
    from acrossvam_core.model.checkpoint import CheckpointError
    from acrossvam_viz.sessions import SessionError, SessionSpec, iter_records, log_records, open_inputs
    from acrossvam_viz.sessions import provenance as make_provenance
    from acrossvam_viz.sinks.base import MultiSink, Sink
    from acrossvam_viz.sinks.mcap_sink import McapSink
    from acrossvam_viz.sinks.rerun_sink import RerunSink

    if not (args.rrd or args.mcap or args.serve or args.connect):
        raise UsageError("nothing to write: give --rrd, --mcap, --serve or --connect")
    try:
        ids = tuple(c for c in args.clip_ids.split(",") if c) if args.clip_ids else None
        spec = SessionSpec(
            name="log",
            data=args.data,
            checkpoint=args.checkpoint,
            split=args.split,
            clips=ids or args.clips,
            instructions=tuple(args.instruction),
            seed=args.seed,
            lpips=not args.no_lpips,
            particles=args.particles,
        )
        inputs = open_inputs(spec)
    except (SessionError, CheckpointError) as err:
        raise UsageError(str(err)) from None
    session_id = f"log-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}"
    prov = make_provenance(spec, inputs.info, session_id)
    sinks: list[Sink] = []
    if args.rrd or args.serve or args.connect:
        sinks.append(
            RerunSink(
                args.rrd,
                connect=args.connect,
                serve_port=args.serve,
                provenance=prov,
                session_id=session_id,
                labels=spec.labels,
            )
        )
    if args.mcap:
        sinks.append(McapSink(args.mcap, provenance=prov))
    if args.serve:
        print(
            f"serving on rerun+http://127.0.0.1:{args.serve}/proxy (view: rerun --connect "
            f"rerun+http://127.0.0.1:{args.serve}/proxy)"
        )
    print(
        f"log: {len(inputs.clips)} clips of {args.data} split {args.split!r}; LPIPS {inputs.info['lpips']}; "
        f"particles {args.particles}"
    )
    with MultiSink(*sinks) as sink:
        log_records(iter_records(inputs), sink, total=len(inputs.clips))
        if args.serve:
            print("logged; still serving, Ctrl-C to stop", flush=True)
            try:
                while True:
                    time.sleep(1)
            except KeyboardInterrupt:
                print("stopped")
    for path in (args.rrd, args.mcap):
        if path:
            print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from mcap.exceptions import McapError

    from acrossvam_core.errors import UsageError
    from acrossvam_viz.sinks.replay import replay

    if not args.mcap.is_file():
        raise UsageError(f"{args.mcap}: no such MCAP file")
    try:
        arc = replay(args.mcap, args.rrd, recover=not args.strict)
    except McapError as err:
        raise UsageError(f"{args.mcap}: not a readable MCAP archive ({err})") from None
    clips = arc.counts.get("/clip", 0) - arc.partial_clips
    print(f"replayed {clips} clips from {args.mcap} into {args.rrd}")
    if arc.truncated or arc.partial_clips:
        print(f"  the archive was cut short (no summary); {arc.partial_clips} partial clip(s) left out")
    return 0
