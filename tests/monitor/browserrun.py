"""A realtime simulated acquisition with its live console, and headless Chromium driven by
playwright: shared by the browser test, the benchmark and the screenshots of docs/."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
URL_LINE = re.compile(r"live console at (http://\S+)")


def start_monitored_run(
    protocol: Path, run_dir: Path, bind: str = "127.0.0.1:0", timeout_s: float = 60.0
) -> tuple[subprocess.Popen, str]:
    """``elps-acquire PROTOCOL --realtime --monitor BIND`` in a subprocess; the process and
    the URL it printed."""
    process = subprocess.Popen(
        [sys.executable, "-m", "elps.cli", "acquire", str(protocol), "--out", str(run_dir),
         "--realtime", "--quiet", "--monitor", bind],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if not line:
            break
        seen.append(line)
        found = URL_LINE.search(line)
        if found:
            return process, found.group(1)
    process.kill()
    raise AssertionError("no monitor URL printed: " + "".join(seen))


def launch_chromium(playwright):
    """Debian's chromium, headless, with nothing fetched from the network."""
    return playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
