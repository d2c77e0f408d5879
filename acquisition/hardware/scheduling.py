"""Real-time scheduling of the thread that keeps a serial link's deadlines (Linux).

A control loop in the normal scheduling class waits behind every other runnable process, so
on a busy machine it misses deadlines that it would meet under SCHED_FIFO (the sleep-loop
and link figures of ``benchmarks/bench_link.py``). The link backend and the device emulators
can therefore run their tick thread under SCHED_FIFO (opt-in; it needs root, CAP_SYS_NICE or
an ``rtprio`` limit, and is refused with a warning otherwise). The thread blocks on the port
every tick, so it never holds a CPU for long; the kernel's real-time throttling bounds it
anyway. Threads inherit the policy, so work that must not compete with the tick at real-time
priority (camera capture) drops back with ``normal_scheduling``. Nothing here helps when the
hypervisor of a virtual machine takes the CPU away (steal time).
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


def realtime_scheduling(priority: int) -> tuple[int, int] | None:
    """Run the calling thread under SCHED_FIFO at ``priority`` (1..99).

    Returns the previous (policy, priority), for ``restore_scheduling``, or None (with a
    warning) when the system refuses or has no such policy.
    """
    try:
        previous = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        log.warning(
            "real-time scheduling (SCHED_FIFO, priority %d) refused: %s; the tick thread "
            "keeps the normal class and may miss deadlines on a busy machine",
            priority,
            exc,
        )
        return None
    return previous


def restore_scheduling(previous: tuple[int, int]) -> None:
    """Put the calling thread back to a (policy, priority) from ``realtime_scheduling``."""
    os.sched_setscheduler(0, previous[0], os.sched_param(previous[1]))


def normal_scheduling() -> None:
    """Put the calling thread in the normal class (SCHED_OTHER) if it inherited another."""
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
