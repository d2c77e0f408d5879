"""What every command shares: argument types that say what they expect, and SIGTERM handling."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def sigterm_as_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


RT_PRIORITY_RANGE = (1, 99)
"""SCHED_FIFO priorities on Linux (``elps.acquisition.hardware.scheduling.realtime_scheduling``)."""

WATCHDOG_TICKS_RANGE = (1, 255)
"""The link device's ``watchdog_ticks`` (a u8 in HELLO_ACK; 0 would disable the watchdog)."""


def int_in(low: int, high: int, what: str) -> Callable[[str], int]:
    """An argparse ``type``: an integer from ``low`` to ``high``, else an error that says
    what was expected (argparse prefixes the flag)."""

    def parse(text: str) -> int:
        try:
            value: int | None = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(
                f"expected an integer {low}..{high} ({what}), got {text!r}"
            )
        return value

    return parse
