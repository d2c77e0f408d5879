"""Cost of the live feed (elps.live) to the control loop.

1. Per tick, in isolation: ``poll_commands`` + ``tick(row)`` of a ``LivePublisher`` with 0, 1
   and 8 subscribers (subscribers that never read: the worst case for the sender's buffers),
   and ``frame`` of a 640x480 image (downscaled to fit a datagram) with one subscriber.
2. Whole sim acquisitions (no camera, not paced): the loop's wall time per tick
   (``RunOutcome.wall_s / ticks``) without a feed, with a feed and no subscriber, and with 1
   and 3 subscriber processes reading everything; median of ``--repeats`` runs.

    python benchmarks/bench_live_feed.py [--duration-s 60] [--repeats 3]

The machine is shared: timings are pessimistic, and the differences between the cases are
what to read, within the spread between repeats.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from elps.acquisition.loop import CONTROL_NAMES
from elps.acquisition.session import acquire
from elps.live import LivePublisher, LiveSubscriber

SUBSCRIBER = """
import sys
from elps.live import LiveSubscriber
feed = LiveSubscriber(sys.argv[1])
print("ready", flush=True)
n = 0
while True:
    messages = feed.receive(5.0)
    n += len(messages)
    if not messages or any(m["type"] == "status" for m in messages):
        break
print(n, flush=True)
"""


def per_call_us(n_subscribers: int, n_ticks: int = 20_000) -> tuple[float, float | None]:
    """(µs per tick for poll + tick, µs per 640x480 frame or None) with idle subscribers."""
    with tempfile.TemporaryDirectory() as tmp:
        publisher = LivePublisher.open(tmp)
        subs = [LiveSubscriber(tmp) for _ in range(n_subscribers)]
        while publisher.subscribers < n_subscribers:
            publisher.poll_commands()
        row = dict.fromkeys(CONTROL_NAMES, 1.2345678)
        t0 = time.perf_counter()
        for k in range(n_ticks):
            publisher.poll_commands()
            row["tick"] = k
            publisher.tick(row)
        tick_us = (time.perf_counter() - t0) / n_ticks * 1e6
        frame_us = None
        if n_subscribers:
            image = np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8)
            t0 = time.perf_counter()
            for k in range(200):
                publisher._last_frame_s = -np.inf  # every call publishes (no rate limit)
                publisher.frame(k / 30, k, image)
            frame_us = (time.perf_counter() - t0) / 200 * 1e6
        publisher.close()
        for sub in subs:
            sub.close()
    return tick_us, frame_us


def acquisition_us_per_tick(path: Path, live: bool, n_subscribers: int) -> float:
    children: list[subprocess.Popen] = []

    def start(run_dir: Path) -> None:
        for _ in range(n_subscribers):
            child = subprocess.Popen(
                [sys.executable, "-c", SUBSCRIBER, str(run_dir)],
                stdout=subprocess.PIPE,
                text=True,
            )
            assert child.stdout.readline().strip() == "ready"
            children.append(child)

    with tempfile.TemporaryDirectory() as tmp:
        run = acquire(path, Path(tmp) / "run", progress=False, live=live, on_run_dir=start)
    for child in children:
        child.wait(30)
    return run.outcome.wall_s / run.outcome.ticks * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    print("| publisher alone | poll + tick µs | 640x480 frame µs |")
    print("|---|---|---|")
    for n in (0, 1, 8):
        tick_us, frame_us = per_call_us(n)
        frame = "" if frame_us is None else f"{frame_us:.0f}"
        print(f"| {n} idle subscribers | {tick_us:.1f} | {frame} |")

    path = Path(tempfile.mkdtemp(prefix="elps-bench-live-")) / "protocol.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "name": "live",
                "seed": 1,
                "camera": {"enabled": False},
                "stages": [{"name": "flow", "duration_s": args.duration_s, "dP": 1, "Pavg": 3}],
            }
        )
    )
    print()
    print(f"| sim acquisition, {args.duration_s:g} s, no camera | loop µs/tick (median) | runs |")
    print("|---|---|---|")
    cases = [("no feed", False, 0), ("feed, no subscriber", True, 0)]
    cases += [(f"feed, {n} subscriber processes", True, n) for n in (1, 3)]
    for label, live, n in cases:
        runs = [acquisition_us_per_tick(path, live, n) for _ in range(args.repeats)]
        spread = ", ".join(f"{r:.0f}" for r in runs)
        print(f"| {label} | {statistics.median(runs):.0f} | {spread} |")


if __name__ == "__main__":
    main()
