"""Rerun's standard script flags on a command that logs, and what they ask of its :class:`RerunSink`.

The flags are Rerun's own set, as :func:`rerun.script_add_args` registers them (same option strings,
destinations, actions and defaults; ``tests/test_rerun_flags.py`` checks that they match):
``--headless``, ``--connect`` (to ``--url``), ``--serve`` (alias ``--serve-web``: a gRPC server and
Rerun's web viewer), ``--save PATH`` and ``--stdout``. They are declared here rather than through
``rr.script_add_args`` because building the parser imports no heavy module (importing ``rerun``
triples the time of ``acrossvam --help``). :func:`rerun_targets` then does what
:func:`rerun.script_setup` does for its one global recording, for each clip's own recording:

- ``--stdout``: an .rrd stream on standard output, for ``| rerun -`` (the command's report lines move
  to stderr); it cannot be combined with another Rerun output.
- ``--serve`` / ``--serve-web``: a gRPC server on 127.0.0.1:``--grpc-port`` and the web viewer
  connected to it (a browser opens unless ``--headless``); the command keeps serving until Ctrl-C.
- ``--connect``: stream to a running viewer at ``--url`` (default ``rerun+http://127.0.0.1:9876/proxy``).
- ``--save PATH`` (``log`` and ``replay`` also take ``--rrd PATH``, the older name): the .rrd file,
  written under a temporary name and renamed when complete (``--force`` / ``--resume`` apply to it).
- none of these: spawn a native viewer, as Rerun's examples do, unless ``--headless`` is given or the
  command writes another output (an MCAP archive, a session folder).

Unlike ``rr.script_setup``'s first-match order, ``--save``, ``--serve`` and ``--connect`` combine.
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Any

from acrossvam_core.errors import UsageError

log = logging.getLogger("acrossvam")
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"  # Rerun's default viewer address (rr.connect_grpc)
DEFAULT_PORT = 9876  # Rerun's default gRPC port (rr.serve_grpc, rr.spawn)


def add_rerun_args(parser: argparse.ArgumentParser, *, save_alias: str | None = "--rrd") -> None:
    """Rerun's standard flags (as :func:`rerun.script_add_args`), ``--serve-web`` and ``--grpc-port``,
    and ``save_alias`` as a second name of ``--save``."""
    group = parser.add_argument_group("Rerun output (Rerun's standard script flags)")
    group.add_argument("--headless", action="store_true", help="don't spawn a viewer or open a browser")
    group.add_argument(
        "--connect",
        dest="connect",
        action="store_true",
        help=f"stream to a running viewer at --url (default {DEFAULT_URL})",
    )
    group.add_argument(
        "--serve",
        "--serve-web",
        dest="serve",
        action="store_true",
        help="serve over gRPC on 127.0.0.1:--grpc-port and host Rerun's web viewer on it, until Ctrl-C",
    )
    group.add_argument("--url", type=str, default=None, help="the viewer URL --connect streams to")
    names = ("--save", save_alias) if save_alias else ("--save",)
    group.add_argument(
        *names,
        dest="save",
        type=str,
        default=None,
        metavar="PATH",
        help="save the recordings to this .rrd file",
    )
    group.add_argument(
        "--stdout", dest="stdout", action="store_true", help="write an .rrd stream to stdout, for '| rerun -'"
    )
    group.add_argument(
        "--grpc-port",
        type=int,
        default=DEFAULT_PORT,
        metavar="PORT",
        help="port of the --serve gRPC server and of a spawned viewer",
    )


def rerun_targets(args: argparse.Namespace, *, other_output: bool = False) -> dict[str, Any] | None:
    """:class:`~acrossvam_viz.sinks.rerun_sink.RerunSink` keywords (all but the file path) for the
    flags, or None when no Rerun output is asked for (``--headless``, or another output and no flag)."""
    if args.stdout:
        if args.save or args.serve or args.connect:
            raise UsageError("--stdout cannot be combined with --save/--rrd, --serve or --connect")
        return {"stdout": True}
    if not 0 < args.grpc_port < 65536:
        raise UsageError(f"--grpc-port must be in 1..65535, got {args.grpc_port}")
    live: dict[str, Any] = {"headless": args.headless}
    if args.serve:
        live |= {"serve_port": args.grpc_port, "web_viewer": True, "hold": serve_until_interrupted}
    if args.connect:
        live["connect"] = args.url or DEFAULT_URL
    if args.save or args.serve or args.connect:
        return live
    if args.headless or other_output:
        return None
    return live | {"spawn_port": args.grpc_port}


def reports_to_stderr(args: argparse.Namespace) -> None:
    """With ``--stdout`` the recording owns standard output: the command's report lines go to stderr."""
    if args.stdout:
        from acrossvam_viz.cli import reports_to_stderr as move

        move()


def serve_until_interrupted() -> None:
    """Keep a ``--serve`` server up once everything is logged, until Ctrl-C (``rr.script_teardown``)."""
    log.info("logged; still serving, Ctrl-C to stop")
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        log.info("stopped")
