"""The monitor as a separate process beside a run (``elps-acquire --monitor``).

:func:`start` runs ``python -m elps.monitor RUN_DIR HOST PORT`` (:mod:`elps.monitor.__main__`),
which binds before the run starts and reports the page's URL or why it could not bind on its
standard output; the run itself never waits for it after that (docs/monitor.md, "Isolation").
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import secrets
import selectors
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from elps.errors import InputError

log = logging.getLogger(__name__)

TOKEN_ENV = "ELPS_MONITOR_TOKEN"
"""Where the monitor process finds its token (not on the command line, which other users of
the machine can read)."""

START_TIMEOUT_S = 20.0
"""Longest wait for the monitor process to report that it listens, s (it imports numpy,
pandas and the server first)."""

STOP_TIMEOUT_S = 5.0
"""Longest wait for the monitor to stop after SIGTERM before it is killed, s."""

LINGER_S = 1.0
"""How long the monitor goes on after the run, s: the pages receive how it ended."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address, or "localhost") is this machine's loopback."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def needs_token(host: str) -> bool:
    """Whether a server bound to ``host`` needs a token (anything but loopback does)."""
    return not is_loopback(host)


def new_token() -> str:
    """A random token for one run (``secrets.token_urlsafe``)."""
    return secrets.token_urlsafe(24)


@dataclass
class MonitorProcess:
    """A running monitor process and the URL of its page (with the token when needed)."""

    process: subprocess.Popen
    url: str

    def stop(self) -> None:
        """After :data:`LINGER_S`, SIGTERM, then SIGKILL after :data:`STOP_TIMEOUT_S`."""
        if self.url and self.process.poll() is None:
            time.sleep(LINGER_S)
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("monitor process %d did not stop; killed", self.process.pid)
                self.process.kill()
                self.process.wait()
        if self.process.stdout is not None:
            self.process.stdout.close()


def _first_line(process: subprocess.Popen, timeout_s: float) -> str:
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if selector.select(timeout=max(0.0, deadline - time.monotonic())):
                return process.stdout.readline()
        return ""
    finally:
        selector.close()


def start(run_dir: str | Path, host: str, port: int) -> MonitorProcess:
    """Start the monitor for the run to be recorded in ``run_dir``, listening on
    ``host:port`` (0: a free port). InputError with the monitor's one line if it cannot
    listen there (the process is then gone)."""
    env = dict(os.environ)
    token = new_token() if needs_token(host) else None
    env.pop(TOKEN_ENV, None)
    if token:
        env[TOKEN_ENV] = token
    process = subprocess.Popen(
        [sys.executable, "-m", "elps.monitor", str(run_dir), host, str(port)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        env=env,
        text=True,
    )
    line = _first_line(process, START_TIMEOUT_S)
    try:
        report = json.loads(line) if line else {}
    except ValueError:
        report = {}
    if "url" in report:
        log.info("monitor process %d at %s", process.pid, report["url"].split("?")[0])
        return MonitorProcess(process, report["url"])
    MonitorProcess(process, "").stop()
    why = report.get("error") or (
        f"the monitor process did not start within {START_TIMEOUT_S:g} s"
        if process.returncode is None or not line
        else "the monitor process failed to start"
    )
    raise InputError(f"--monitor {host}:{port}: {why}")
