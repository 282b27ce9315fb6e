"""The project's expected failures, in one place below every other module.

Each is a bad input, file or request the user can fix; ``str(err)`` is one line that names what is
wrong (a file, a clip, a value) and never a command-line flag: the CLI turns any
:class:`AcrossVAMError` into that line on stderr and exit status 2. Anything else is a bug and keeps
its traceback.
"""

from __future__ import annotations


class AcrossVAMError(Exception):
    """An expected failure; ``str(err)`` is one line."""


class UsageError(AcrossVAMError, ValueError):
    """A request that cannot be carried out as asked (a bad option value, a missing input)."""


class DataError(AcrossVAMError, ValueError):
    """An expected problem with a dataset file; ``str(err)`` is one line naming the file."""


class ConfigError(AcrossVAMError, ValueError):
    """An invalid configuration value; ``str(err)`` is one line."""


class CheckpointError(AcrossVAMError, ValueError):
    """A missing, malformed or incompatible checkpoint; ``str(err)`` is one line naming the file."""


class TextTowerUnavailable(AcrossVAMError, RuntimeError):
    """A text tower cannot be built here (e.g. missing weights); ``str(err)`` says how to fix it."""


class SessionError(AcrossVAMError, ValueError):
    """A bad session spec or input; ``str(err)`` is one line naming the file."""
