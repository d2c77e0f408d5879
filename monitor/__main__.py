"""``python -m elps.monitor RUN_DIR HOST PORT``: the server process ``elps-acquire --monitor``
starts beside a run (users run ``elps-monitor``).

It binds first and reports on its standard output, in one JSON line, ``{"url": ...}`` or
``{"error": ...}`` (then exits 2), so that the acquisition can refuse a bad address before
anything runs; then it waits for the run's live feed and serves it until SIGTERM. The token,
when the address is not loopback, comes in the environment variable ``ELPS_MONITOR_TOKEN``
(not on the command line, where other users could read it).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time

from elps.errors import InputError
from elps.monitor import missing_dependencies
from elps.monitor.launch import TOKEN_ENV

ORPHAN_POLL_S = 1.0
"""How often the monitor checks that the acquisition that started it is still there, s."""

MONITOR_NICENESS = 10
"""Added to the monitor process's nice value (lower CPU priority than the acquisition)."""


def _report(message: dict) -> None:
    sys.stdout.write(json.dumps(message) + "\n")
    sys.stdout.flush()
    # nothing else goes to the pipe: a parent that reads one line must never block us
    sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (for the life of the process)


def _stop_when_orphaned(parent_pid: int) -> None:
    """SIGTERM ourselves when the acquisition that started us is gone (killed, say): a
    monitor never outlives its run's process."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(ORPHAN_POLL_S)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="elps-monitor-parent", daemon=True).start()


def main(argv: list[str]) -> int:
    """Bind, report, serve (module docstring); the exit code."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: elps-monitor: %(message)s")
    if len(argv) != 3:
        _report({"error": "usage: python -m elps.monitor RUN_DIR HOST PORT"})
        return 2
    missing = missing_dependencies()
    if missing:
        _report({"error": missing})
        return 2
    from elps.monitor.server import bind, serve
    from elps.monitor.sources import LiveSource

    run_dir, host, port = argv
    # below the run in the scheduler's eyes: on a machine with few cores the page's work
    # (tracking frames, JSON) must yield to the control loop, never the other way round
    os.nice(MONITOR_NICENESS)
    _stop_when_orphaned(os.getppid())
    try:
        sock = bind(host, int(port))
    except (InputError, ValueError) as exc:
        _report({"error": str(exc)})
        return 2
    serve(
        LiveSource(run_dir),
        sock,
        os.environ.get(TOKEN_ENV) or None,
        lambda url: _report({"url": url}),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
