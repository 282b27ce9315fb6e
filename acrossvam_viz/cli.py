"""``acrossvam``: the one command-line entry point; each subcommand group lives in ``commands/``."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from acrossvam_core.errors import AcrossVAMError

# Modules under acrossvam_viz.commands, each with ``register(subparsers)``; a handler is stored as
# ``func`` on its parser and gets the parsed namespace.
COMMAND_MODULES = ("data", "model", "train", "evaluate", "demo", "panel", "log", "session")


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
    except AcrossVAMError as err:
        return _fail(str(err))
    except UnicodeDecodeError as err:  # a text file that is not UTF-8, wherever it was read
        return _fail(f"a file is not valid UTF-8 text ({err.reason} at byte {err.start})")
    except OSError as err:  # a missing input, a read-only or full output folder
        where = f"{err.filename}: " if err.filename else ""
        return _fail(f"{where}{err.strerror or err}")
    except KeyboardInterrupt:
        print("acrossvam: interrupted", file=sys.stderr)
        return 130


def _fail(message: str) -> int:
    """The one error path: one line on stderr, exit status 2."""
    line = " ".join(message.split())  # one line, whatever the message held
    print(f"acrossvam: error: {line}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
