"""``acrossvam``: the one command-line entry point; each subcommand group lives in ``commands/``."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from acrossvam_core.data.format import DataError

# Modules under acrossvam_viz.commands, each with ``register(subparsers)``; a handler is stored as
# ``func`` on its parser and gets the parsed namespace.
COMMAND_MODULES = ("data", "model", "train", "evaluate", "demo", "panel", "log", "session")


class UsageError(Exception):
    """An expected user error: printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="acrossvam", description="AcrossVAM1.0 world model and diagnostics")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"acrossvam_viz.commands.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (DataError, UsageError, FileNotFoundError) as err:
        print(f"acrossvam: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("acrossvam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
