"""``acrossvam session run SPEC.toml``: a recorded session into ``sessions/<name>/``."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger("acrossvam")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    session = sub.add_parser("session", help="recorded sessions from TOML specs")
    ssub = session.add_subparsers(dest="session_command", required=True, metavar="ACTION")
    run = ssub.add_parser("run", help="run a spec: manifest, .rrd, .mcap, report")
    run.add_argument("spec", type=Path, help="sessions/NAME.toml")
    run.add_argument(
        "--out", type=Path, default=None, help="output folder (NAME/ next to the spec when not given)"
    )
    run.add_argument("--force", action="store_true", help="replace the session already in the folder")
    run.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from acrossvam_core.errors import UsageError
    from acrossvam_core.model.checkpoint import CheckpointError
    from acrossvam_viz.sessions import SessionError, load_spec, run_session

    try:
        spec = load_spec(args.spec)
        out = args.out or spec.out_dir
        log.info(f"session {spec.name}: {spec.data} split {spec.split!r} with {spec.checkpoint} -> {out}")
        result = run_session(spec, out=out, force=args.force)
    except (SessionError, CheckpointError) as err:
        raise UsageError(str(err)) from None
    m = result.manifest
    log.info(f"session {spec.name}: {m['clips_logged']} clips in {m['wall_s']:.0f} s -> {result.out}")
    for name in ("manifest.json", "session.rrd", "session.mcap", "report.md", "metrics.json", "session.rbl"):
        log.info(f"  {result.out / name}")
    return 0
