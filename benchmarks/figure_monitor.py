"""Screenshots of the live console for docs/monitor.md, taken with headless Chromium
(playwright, Debian's /usr/bin/chromium).

1. Live: a realtime simulated run (2 stages, 320 x 240 camera, a vessel contracting about
   12 times a minute) with ``--monitor 127.0.0.1:0``; a mark made on the page after 15 s; the
   screenshot after ``--live-s`` seconds.
2. Review: the same run after it completes, processed (``elps-process``, for the diameter
   trace), served by ``elps-monitor RUN_DIR``; the slider at a contraction.

Run: python benchmarks/figure_monitor.py [--out-dir docs/img] [--live-s 45]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "monitor"))  # the browser helpers of the tests
from browserrun import launch_chromium, start_monitored_run  # noqa: E402

VIEWPORT = {"width": 1500, "height": 1080}


def protocol(directory: Path) -> Path:
    """Two stages of 35 s; a vessel that contracts often, so a minute shows several."""
    data = {
        "name": "monitor_demo",
        "seed": 3,
        "camera": {"width_px": 320, "height_px": 240, "um_per_px": 4.0},
        "vessel": {"frequency_per_min": 12.0, "frequency_per_min_per_cmH2O": 0.0},
        "stages": [
            {"name": "baseline", "duration_s": 35, "dP": 0.5, "Pavg": 3},
            {"name": "flow", "duration_s": 35, "dP": {"type": "ramp", "start": 0.5, "end": 2,
             "start_s": 0, "end_s": 30}, "Pavg": 3},
        ],
    }  # fmt: skip
    path = directory / "monitor_demo.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def wait_for(predicate, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("the page did not get there in time")
        time.sleep(0.2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=ROOT / "docs" / "img")
    parser.add_argument("--live-s", type=float, default=45.0)
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    work = Path(tempfile.mkdtemp(prefix="elps-monitor-figure-"))
    run_dir = work / "run"
    process, url = start_monitored_run(protocol(work), run_dir)
    with sync_playwright() as playwright:
        browser = launch_chromium(playwright)
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(url)
        wait_for(lambda: page.evaluate("window.elps.ticks > 0"), 30)
        wait_for(lambda: (page.evaluate("window.elps.lastTickT") or 0) > 15, 60)
        page.fill("#mark-note", "superfusate changed to PSS + 1 µM SNP")
        page.click("#mark-button")
        wait_for(lambda: (page.evaluate("window.elps.lastTickT") or 0) > args.live_s, 120)
        page.screenshot(path=str(args.out_dir / "monitor_live.png"), full_page=True)
        print(f"live screenshot at t = {page.evaluate('window.elps.lastTickT'):.1f} s")
        process.wait(120)
        subprocess.run(
            [sys.executable, "-m", "elps.cli", "process", str(run_dir), "--quiet"], check=True
        )
        review = subprocess.Popen(
            [sys.executable, "-m", "elps.cli", "monitor", str(run_dir)],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            review_url = re.search(r"(http://\S+)", review.stdout.readline()).group(1)
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(review_url)
            wait_for(lambda: page.evaluate("window.elps.frames") > 0, 30)
            page.evaluate(
                "document.getElementById('slider').value = 27.4;"
                "document.getElementById('slider').dispatchEvent(new Event('input'))"
            )
            time.sleep(2.0)
            page.screenshot(path=str(args.out_dir / "monitor_review.png"), full_page=True)
        finally:
            review.terminate()
            review.wait(10)
        browser.close()
    print(f"wrote {args.out_dir / 'monitor_live.png'} and {args.out_dir / 'monitor_review.png'}")


if __name__ == "__main__":
    main()
