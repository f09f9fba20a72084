"""The package's error base and the one mapping from errors to the CLIs' exit statuses.

Every error a user can cause or fix (a broken mesh, an unknown object or method, a checkpoint for another
hand, a truncated store, a malformed message, a robot that does not answer) derives from `AdadexError`
as well as from the built-in type it always had (`MeshImportError` is still a ValueError), so callers
that caught the built-in keep working. Every CLI reports such an error as one `error: ...` line and
exits with `exit_code(e)`:

    0 success   1 a grasp or run that failed (not an error)   2 bad input   3 the robot did not answer
"""

from __future__ import annotations

import sys

__all__ = ["AdadexError", "BAD_INPUT", "CliExit", "INPUT_ERRORS", "ROBOT_UNAVAILABLE", "RobotError", "exit_code",
           "exit_with", "report_error"]

BAD_INPUT = 2
ROBOT_UNAVAILABLE = 3

INPUT_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, KeyError, NotImplementedError)
"""Built-in errors the CLIs also report as bad input (a bad config value, a missing file)."""


class AdadexError(Exception):
    """Base of the package's errors; `exit_code` is what a CLI exits with."""

    exit_code: int = BAD_INPUT


class RobotError(AdadexError):
    """The robot (or its stand-in) did not answer or reported a fault."""

    exit_code = ROBOT_UNAVAILABLE


def exit_code(e: BaseException) -> int:
    """The CLI exit status for an error: the AdadexError's own, BAD_INPUT for `INPUT_ERRORS`."""
    if isinstance(e, AdadexError):
        return e.exit_code
    if isinstance(e, INPUT_ERRORS):
        return BAD_INPUT
    raise TypeError(f"{type(e).__name__} is not an error the CLIs report") from e


def _message(e: BaseException) -> str:
    return str(e.args[0] if isinstance(e, KeyError) and e.args else e)  # a KeyError without its quotes


def report_error(e: BaseException, prefix: str = "error", file=None) -> int:
    """Prints `<prefix>: <message>` to stderr and returns `exit_code(e)` (for a CLI's `return`)."""
    print(f"{prefix}: {_message(e)}", file=file or sys.stderr)
    return exit_code(e)


class CliExit(SystemExit):
    """A SystemExit with the exit status of an error and its message (`str`), for CLIs that raise."""

    def __init__(self, message: str, code: int):
        super().__init__(code)
        self.message = message

    def __str__(self) -> str:
        return self.message


def exit_with(e: BaseException, prefix: str = "error"):
    """Prints the error as `report_error` does and raises `CliExit` with its exit status."""
    code = report_error(e, prefix)
    raise CliExit(f"{prefix}: {_message(e)}", code) from None
