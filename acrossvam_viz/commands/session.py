"""``acrossvam session run SPEC.toml``: a recorded session into ``sessions/<name>/``."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from acrossvam_viz.commands.rerun_flags import add_rerun_args, rerun_targets
from acrossvam_viz.commands.scale_flags import add_device_arg

log = logging.getLogger("acrossvam")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    session = sub.add_parser("session", help="recorded sessions from TOML specs")
    ssub = session.add_subparsers(dest="session_command", required=True, metavar="ACTION")
    run = ssub.add_parser(
        "run",
        help="run a spec: manifest, .rrd, .mcap, report",
        description="The recordings always go to OUT/session.rrd; Rerun's standard --serve/--serve-web "
        "and --connect stream them live as well (--save and --stdout are refused: the file is the output).",
    )
    run.add_argument("spec", type=Path, help="sessions/NAME.toml")
    run.add_argument(
        "--out", type=Path, default=None, help="output folder (NAME/ next to the spec when not given)"
    )
    run.add_argument("--force", action="store_true", help="replace the session already in the folder")
    add_rerun_args(run, save_alias=None)
    add_device_arg(run)
    run.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from acrossvam_core.errors import UsageError
    from acrossvam_core.model.checkpoint import CheckpointError
    from acrossvam_core.runtime import resolve_device
    from acrossvam_viz.sessions import SessionError, load_spec, run_session

    if args.save or args.stdout:
        raise UsageError("session run writes OUT/session.rrd: --save and --stdout have no use here")
    live = rerun_targets(args, other_output=True) or {}
    try:
        spec = load_spec(args.spec)
        out = args.out or spec.out_dir
        log.info(f"session {spec.name}: {spec.data} split {spec.split!r} with {spec.checkpoint} -> {out}")
        result = run_session(spec, out=out, live=live, force=args.force, device=resolve_device(args.device))
    except (SessionError, CheckpointError) as err:
        raise UsageError(str(err)) from None
    m = result.manifest
    log.info(f"session {spec.name}: {m['clips_logged']} clips in {m['wall_s']:.0f} s -> {result.out}")
    for name in ("manifest.json", "session.rrd", "session.mcap", "report.md", "metrics.json", "session.rbl"):
        log.info(f"  {result.out / name}")
    return 0
