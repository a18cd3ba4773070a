"""The one place where an error becomes a message and an exit code.

Library code raises ordinary exceptions (ValueError for bad input,
FileNotFoundError and other OSErrors, and our CheckpointError /
MissingCheckpointError / RecordingError / DemonstrationError, which name the
file); every command's ``__main__`` calls :func:`run_command`, which parses
the options with tyro and prints such an error as one line on stderr with
exit status 1 instead of a traceback. Anything else (an internal KeyError,
say) is a bug and keeps its traceback. ``BVCF_TRACEBACK=1`` shows the
traceback of a reported error as well.
"""

from __future__ import annotations

import os
import sys
from typing import Callable, TypeVar

import tyro

Config = TypeVar("Config")

class NotFoundError(LookupError):
    """Something a command looked for and did not find (a checkpoint not trained yet); the message says what to
    do. A plain KeyError or IndexError is a bug, not this."""


USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, FloatingPointError, NotFoundError)
"""what bad input, a missing or unreadable file, something not trained yet or a diverged run raise: the errors a
command reports as one line"""


def report_error(error: BaseException) -> int:
    message = str(error).strip() or type(error).__name__
    if isinstance(error, FileNotFoundError) and error.filename and str(error.filename) not in message:
        message = f"{error.filename}: {message}"
    print(f"error: {message}", file=sys.stderr)
    return 1


def run_command(main: Callable[[Config], object], config_class: type[Config], args=None) -> None:
    """Parse ``config_class`` from the command line and run ``main`` on it; errors exit with a message."""
    config = tyro.cli(config_class, args=args)
    try:
        main(config)
    except USER_ERRORS as error:
        if os.environ.get("BVCF_TRACEBACK"):
            raise
        sys.exit(report_error(error))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
