"""What every command shares: a parser whose errors are one line, argument types that say
what they expect, the safety net around each ``main`` (exit codes, no traceback), logging and
SIGTERM handling.

A bad argument ends the command with one line on stderr, ``PROG: argument --name: expected
..., got ...``, and exit code 2, before anything is written. The types below raise
``argparse.ArgumentTypeError`` with the "expected ..., got ..." part; argparse adds
"argument --name: ".
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from elps.errors import InputError

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_INCOMPLETE = 1
"""The work started but did not complete (an aborted or interrupted run, Ctrl-C, SIGTERM, a
file the system would not let us read or write)."""
EXIT_BAD_INPUT = 2
"""Bad input (an argument, a file, a protocol, a run directory), named in one line."""
EXIT_INTERNAL_ERROR = 3
"""An unexpected exception: a bug. One line; the traceback with --debug or ELPS_DEBUG=1."""

DEBUG_ENV = "ELPS_DEBUG"

RT_PRIORITY_RANGE = (1, 99)
"""SCHED_FIFO priorities on Linux (``elps.acquisition.hardware.scheduling.realtime_scheduling``)."""

WATCHDOG_TICKS_RANGE = (1, 255)
"""The link device's ``watchdog_ticks`` (a u8 in HELLO_ACK; 0 would disable the watchdog)."""

EMPTY = "an empty argument (an unset variable, or a command substitution that failed?)"
"""What an empty argument is called: most often ``"$(elps-acquire ...)"`` after a failure."""


class CommandParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line, ``PROG: MESSAGE`` (no usage
    block: ``--help`` shows it), exit code 2; with a ``--debug`` flag (``wants_debug``)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.add_argument(
            "--debug",
            action="store_true",
            help=f"log at DEBUG and show the traceback of an internal error (also {DEBUG_ENV}=1)",
        )

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {message}\n")


def _debug_env() -> bool:
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


def wants_debug(argv: Sequence[str]) -> bool:
    """Whether ``--debug`` is among the arguments or ``ELPS_DEBUG`` is set (not empty or 0).
    Read from the raw arguments, so that it holds even when parsing them failed."""
    return "--debug" in argv or _debug_env()


def configure_logging(debug: bool = False) -> None:
    """Warnings and errors of every library on stderr; with ``debug`` (or ``ELPS_DEBUG``)
    the package's own DEBUG messages too."""
    debugging = debug or _debug_env()
    # The logger's name helps a developer; a user reads "WARNING: what happened".
    fmt = "%(levelname)s %(name)s: %(message)s" if debugging else "%(levelname)s: %(message)s"
    logging.basicConfig(level=logging.WARNING, format=fmt)
    if debugging:
        logging.getLogger("elps").setLevel(logging.DEBUG)


Main = Callable[[Sequence[str] | None], int]


def command(prog: str) -> Callable[[Main], Main]:
    """Decorate a command's ``main(argv) -> exit code`` with the safety net every command has:
    an ``InputError`` is one line and exit 2; Ctrl-C (or SIGTERM, see ``sigterm_as_interrupt``)
    one line and exit 1; an ``OSError`` (disk full, no permission) one line and exit 1; any
    other exception one line "internal error" and exit 3, its traceback printed with
    ``--debug`` or ``ELPS_DEBUG=1`` (else logged at DEBUG). ``SystemExit`` (argparse) passes
    through.
    The decorated function's ``command_prog`` is ``prog``."""

    def decorate(main: Main) -> Main:
        @functools.wraps(main)
        def run(argv: Sequence[str] | None = None) -> int:
            args = list(sys.argv[1:] if argv is None else argv)
            try:
                return main(args)
            except InputError as exc:
                print(f"{prog}: {exc}", file=sys.stderr)
                return EXIT_BAD_INPUT
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                return EXIT_INCOMPLETE
            except Exception as exc:  # the net: whatever escaped, one line, never a traceback
                if wants_debug(args):
                    traceback.print_exc()
                else:  # for a program that calls this main with its own logging set up
                    log.debug("%s: uncaught exception", prog, exc_info=True)
                if isinstance(exc, OSError):
                    print(f"{prog}: {exc}", file=sys.stderr)
                    return EXIT_INCOMPLETE
                what = " ".join(str(exc).split())  # one line, even for a multi-line message
                print(
                    f"{prog}: internal error: {type(exc).__name__}: {what} (run again with "
                    f"--debug or {DEBUG_ENV}=1 for the traceback)",
                    file=sys.stderr,
                )
                return EXIT_INTERNAL_ERROR

        run.command_prog = prog  # type: ignore[attr-defined]
        return run

    return decorate


def sigterm_as_interrupt(signum: int, frame: object) -> None:
    """A SIGTERM handler: stop as Ctrl-C does (a run ends "interrupted", its directory
    readable)."""
    raise KeyboardInterrupt


# --- argument types (argparse ``type=``) --------------------------------------------------


def _refuse(expected: str, text: str, why: str = "") -> NoReturn:
    got = EMPTY if text == "" else repr(text) + (f" ({why})" if why else "")
    raise argparse.ArgumentTypeError(f"expected {expected}, got {got}")


def int_in(low: int, high: int, what: str) -> Callable[[str], int]:
    """An integer from ``low`` to ``high``, else an error that says what was expected."""

    def parse(text: str) -> int:
        value = _integer(text)
        if value is None or not low <= value <= high:
            _refuse(f"an integer {low}..{high} ({what})", text)
        return value

    return parse


def _integer(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        return None


def non_negative_int(text: str) -> int:
    """An integer >= 0, e.g. a seed."""
    value = _integer(text)
    if value is None or value < 0:
        _refuse("a non-negative integer", text)
    return value


def positive_int(text: str) -> int:
    """An integer >= 1, e.g. a horizon or a model order."""
    value = _integer(text)
    if value is None or value < 1:
        _refuse("a positive integer", text)
    return value


def _finite(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def positive_float(what: str) -> Callable[[str], float]:
    """A finite number > 0; ``what`` names the quantity and its unit, e.g. "a time in s"."""

    def parse(text: str) -> float:
        value = _finite(text)
        if value is None or value <= 0:
            _refuse(f"{what}, a finite number > 0", text)
        return value

    return parse


def non_negative_float(what: str) -> Callable[[str], float]:
    """A finite number >= 0; ``what`` names the quantity and its unit."""

    def parse(text: str) -> float:
        value = _finite(text)
        if value is None or value < 0:
            _refuse(f"{what}, a finite number >= 0", text)
        return value

    return parse


def float_in(
    low: float, high: float, what: str, *, inclusive: bool = True
) -> Callable[[str], float]:
    """A finite number from ``low`` to ``high``, both included unless ``inclusive`` is False
    (e.g. a fraction that must leave something on either side)."""
    bounds = f"from {low:g} to {high:g}" if inclusive else f"strictly between {low:g} and {high:g}"

    def parse(text: str) -> float:
        value = _finite(text)
        inside = value is not None and (low <= value <= high if inclusive else low < value < high)
        if not inside:
            _refuse(f"{what}, a number {bounds}", text)
        return value

    return parse


def _checked(what: str, why_not: Callable[[str], str | None]) -> Callable[[str], str]:
    """A type that takes non-empty text for which ``why_not`` gives None; otherwise it
    refuses, with the reason ``why_not`` gave."""

    def parse(text: str) -> str:
        if text == "":
            _refuse(what, text)
        why = why_not(text)
        if why is not None:
            _refuse(what, text, why)
        return text

    return parse


def non_empty(what: str) -> Callable[[str], str]:
    """Any text but the empty string (a name, an address, a protocol file or name)."""
    return _checked(what, lambda text: None)


def _not_an_existing_file(text: str) -> str | None:
    path = Path(text)
    if path.is_dir():
        return "a directory"
    return None if path.is_file() else "no such file"


def existing_file(what: str) -> Callable[[str], str]:
    """The path of a file that exists (not a directory)."""
    return _checked(what, _not_an_existing_file)


def _not_a_file_to_write(text: str) -> str | None:
    path = Path(text)
    if path.is_dir():
        return "a directory"
    return None if path.parent.is_dir() else f"its folder {path.parent} does not exist"


def file_to_write(what: str) -> Callable[[str], str]:
    """The path of a file to create or append to: not a directory, in a folder that exists."""
    return _checked(what, _not_a_file_to_write)


def _not_a_directory_to_write(text: str) -> str | None:
    path = Path(text)
    existing = next((place for place in (path, *path.parents) if place.exists()), None)
    if existing is not None and not existing.is_dir():
        return f"{existing} is a file"
    return None


def directory_to_write(what: str) -> Callable[[str], str]:
    """The path of a directory to create or write into: not a file, nor under one."""
    return _checked(what, _not_a_directory_to_write)
