"""``acrossvam``: the one command-line entry point; each subcommand group lives in ``commands/``.

Building the parser imports no heavy module (torch, mujoco, rerun): each command imports what it
needs when it runs, so ``--help`` answers at once. Every expected failure
(:class:`~acrossvam_core.errors.AcrossVAMError`, a file that cannot be read or written) ends here as
one line on stderr and exit status 2. Commands report through the ``acrossvam`` logger: ``-q`` keeps
warnings only, ``-v`` adds debug messages and other libraries' progress bars.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from importlib import metadata

from acrossvam_core.errors import AcrossVAMError

# Modules under acrossvam_viz.commands, each with ``register(subparsers)``; a handler is stored as
# ``func`` on its parser and gets the parsed namespace.
COMMAND_MODULES = ("data", "model", "train", "evaluate", "demo", "panel", "log", "session")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows an option's default beside its help (where it has one worth showing), epilogs as written."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        unset = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if "%(default)" in text or action.required or unset:
            return text
        return f"{text} (default: %(default)s)" if action.option_strings else text


class _Parser(argparse.ArgumentParser):
    """Every (sub)command's parser: defaults shown in ``--help``."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]


def version() -> str:
    """The installed package's version (``0+unknown`` when run from a tree that was never installed)."""
    try:
        return metadata.version("acrossvam")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="acrossvam", description="AcrossVAM1.0 world model and diagnostics")
    parser.add_argument("--version", action="version", version=f"acrossvam {version()}")
    loud = parser.add_mutually_exclusive_group()
    loud.add_argument("-v", "--verbose", action="store_true", help="debug messages and third-party progress")
    loud.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(f"acrossvam_viz.commands.{name}").register(sub)
    return parser


class _ConsoleHandler(logging.Handler):
    """Info and debug to stdout as plain lines (a command's report; stderr once
    :func:`reports_to_stderr` was called), warnings to stderr as ``acrossvam: warning: …``; the stream
    is looked up per message, so redirection is honoured."""

    reports_on_stderr = False

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
            if record.levelno >= logging.WARNING:
                stream, text = sys.stderr, f"acrossvam: {record.levelname.lower()}: {text}"
            else:
                stream = sys.stderr if self.reports_on_stderr else sys.stdout
            stream.write(text + "\n")
            stream.flush()  # a reader on a pipe (a test, a supervisor) sees each line as it is logged
        except Exception:  # a closed stream must not turn a message into a crash
            self.handleError(record)


def setup_logging(*, verbose: bool = False, quiet: bool = False) -> logging.Logger:
    """The ``acrossvam`` logger at INFO (DEBUG with ``verbose``, WARNING with ``quiet``), one handler
    (its reports back on stdout)."""
    log = logging.getLogger("acrossvam")
    if not any(isinstance(h, _ConsoleHandler) for h in log.handlers):
        log.addHandler(_ConsoleHandler())
    for h in log.handlers:
        if isinstance(h, _ConsoleHandler):
            h.reports_on_stderr = False
    log.propagate = False
    log.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)
    return log


def reports_to_stderr() -> None:
    """Send the command's report lines to stderr: its stdout carries data (``log --stdout``)."""
    for h in logging.getLogger("acrossvam").handlers:
        if isinstance(h, _ConsoleHandler):
            h.reports_on_stderr = True


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(verbose=args.verbose, quiet=args.quiet)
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
