"""The live console's cost to the run and its speed to the page (issue 14's acceptance).

1. Loop timing through the link protocol in real time (``LinkEmulator(realtime=True)`` over a
   pseudo-terminal, as ``benchmarks/bench_link.py`` runs it: its ``Run``, the fig4 protocol's
   first stage at 160 Hz, a 640x480 30 fps camera replayed from a rendered clip, the device
   watchdog at 255 ticks so that missed deadlines are counted) in three configurations run in
   turns: no live feed; the feed with the monitor process subscribed and no page; the monitor
   with 3 pages open in headless Chromium; in the normal scheduling class, and with
   ``--fifo`` also with the loop and the emulator under SCHED_FIFO. Rows: tick
   period jitter |period - T| (median / p99 / max), missed command deadlines per minute.
2. Latency from a tick to the page: each update carries the ``wall_unix_s`` of its newest
   tick (``time.time()`` when the loop published it); the page records its receipt time
   against it (``window.elps.latencyS``), same machine, same clock. Median and p99 over the
   3-page runs.
3. CPU of the monitor process (user + system, /proc/PID/stat) per minute of run, with 0 and
   3 pages; the difference over 3 is the cost of one page.
4. The monitor's resident memory (VmRSS) over a long simulated run, not paced (the sim as
   fast as it runs; the feed drops what the monitor cannot take), with one page open:
   sampled every 2 s.

The machine is shared with other engineers' work on 2 cores: timings are pessimistic and
vary from minute to minute (hence the interleaving).

Run: python benchmarks/bench_monitor.py [--duration-s 120] [--chunks 6] [--long-s 3600] [--fifo]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

import elps

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "monitor"))  # the browser helpers of the tests
import bench_link  # noqa: E402
from browserrun import launch_chromium  # noqa: E402

from elps.acquisition import session  # noqa: E402
from elps.acquisition.hardware.capture import VideoFileSource  # noqa: E402
from elps.monitor import launch  # noqa: E402

TICK_S = os.sysconf("SC_CLK_TCK")
PAGES = 3
RSS_EVERY_S = 2.0


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK_S


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Monitored:
    """A monitor process for ``run_dir`` with ``pages`` pages open in ``browser``."""

    def __init__(self, run_dir: Path, browser, pages: int) -> None:
        self.monitor = launch.start(run_dir, "127.0.0.1", 0)
        self.pages = [browser.new_page() for _ in range(pages)]
        for page in self.pages:
            page.goto(self.monitor.url)
        self.cpu0_s = cpu_s(self.monitor.process.pid)

    def latencies_s(self) -> list[float]:
        return [x for page in self.pages for x in page.evaluate("window.elps.latencyS")]

    def close(self) -> float:
        """Close the pages and stop the monitor; the CPU s it used since it was opened."""
        used = cpu_s(self.monitor.process.pid) - self.cpu0_s
        for page in self.pages:
            page.close()
        self.monitor.stop()
        return used


def timing(args, browser, tmp: Path) -> None:
    bench_link.write_clip(tmp / "clip.avi")
    session.open_frame_source = lambda camera, base_dir: VideoFileSource(
        Path(base_dir) / camera.source, loop=True
    )
    chunk_s = args.duration_s / args.chunks
    protocol = bench_link.write_protocol(tmp, chunk_s, camera=True)
    plain_acquire = session.acquire
    configs = {
        f"{scheduling}, {what}": (priority, pages)
        for scheduling, priority in (("normal", 0), ("SCHED_FIFO", bench_link.FIFO_PRIORITY))
        if scheduling == "normal" or args.fifo
        for what, pages in (("no feed", None), ("0 pages", 0), (f"{PAGES} pages", PAGES))
    }
    runs: dict[str, list] = {name: [] for name in configs}
    cpu: dict[str, list[float]] = {name: [] for name in configs}
    latency_s: dict[str, list[float]] = {}
    with bench_link.Machine() as machine:
        for chunk in range(args.chunks):
            for name, (priority, pages) in configs.items():
                out = tmp / f"{name}_{chunk}"
                monitored = None
                if pages is not None:
                    monitored = Monitored(out, browser, pages)
                    bench_link.acquire = functools.partial(plain_acquire, live=True)
                try:
                    run = bench_link.Run(protocol, out, 255, priority)
                finally:
                    bench_link.acquire = plain_acquire
                    if monitored is not None:
                        if pages:
                            latency_s.setdefault(name, []).extend(monitored.latencies_s())
                        cpu[name].append(monitored.close() / (run.minutes))
                runs[name].append(run)
                print(f"  chunk {chunk + 1}/{args.chunks} {name}: {run.outcome.status}", flush=True)
    T_ms = 1e3 / bench_link.RATE_HZ
    print(
        f"\n1. Link at {bench_link.RATE_HZ:g} Hz with a 640x480 camera: {args.chunks} runs of "
        f"{chunk_s:g} s per column, interleaved ({machine}); ms"
    )
    print("| | " + " | ".join(runs) + " |")
    print("|---|" + "---|" * len(runs))

    def pooled(name: str) -> np.ndarray:
        return np.concatenate([r.period_ms for r in runs[name]])

    def per_minute(name: str) -> str:
        n = sum(r.missed for r in runs[name])
        return f"{n / sum(r.minutes for r in runs[name]):.2f} ({n})"

    rows = [
        ("ticks", lambda c: str(sum(len(r.period_ms) + 1 for r in runs[c]))),
        ("runs not completed", lambda c: str(sum(r.outcome.status != "completed"
                                                 for r in runs[c]))),
        ("jitter median / p99 / max", lambda c: bench_link.stats(np.abs(pooled(c) - T_ms))),
        ("missed deadlines per minute (count)", per_minute),
        ("frames stored (dropped)", lambda c: (
            f"{sum(r.frames for r in runs[c])} ({sum(r.dropped_frames for r in runs[c])})")),
    ]  # fmt: skip
    for label, value in rows:
        print(f"| {label} | " + " | ".join(value(c) for c in runs) + " |")
    for name, values in latency_s.items():
        lat_ms = np.array(values) * 1e3
        print(
            f"\n2. Tick to page, {name} ({lat_ms.size} updates): median "
            f"{np.median(lat_ms):.1f} ms, p99 {np.percentile(lat_ms, 99):.1f} ms, "
            f"max {lat_ms.max():.1f} ms"
        )
    for scheduling in ("normal", "SCHED_FIFO"):
        if f"{scheduling}, 0 pages" not in cpu:
            continue
        zero = np.median(cpu[f"{scheduling}, 0 pages"])
        three = np.median(cpu[f"{scheduling}, {PAGES} pages"])
        print(
            f"\n3. Monitor CPU per minute of run ({scheduling} loop; median of the runs): "
            f"{zero:.1f} s with 0 pages, {three:.1f} s with {PAGES}; per page "
            f"{(three - zero) / PAGES:.2f} s per minute ({(three - zero) / PAGES / 60 * 100:.1f} % "
            "of a core)"
        )


def memory(args, browser, tmp: Path) -> None:
    data = {
        "name": "monitor_memory",
        "seed": 1,
        "camera": {"width_px": 320, "height_px": 240, "um_per_px": 4.0, "segment_s": 600},
        "stages": [{"name": "long", "duration_s": args.long_s, "dP": 0.5, "Pavg": 3}],
        # leaks small enough that an hour does not reach the stroke limit (docs/simulator.md)
        "rig": {"leak_resistance_Pa_s_per_m3": 1.0e15},
    }
    protocol = tmp / "long.yaml"
    protocol.write_text(yaml.safe_dump(data))
    out = tmp / "long"
    monitored = Monitored(out, browser, 1)
    pid = monitored.monitor.process.pid
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sample() -> None:
        t0 = time.monotonic()
        samples.append((0.0, rss_mb(pid)))
        while not done.wait(RSS_EVERY_S):
            samples.append((time.monotonic() - t0, rss_mb(pid)))

    sampler = threading.Thread(target=sample, daemon=True)
    started = time.monotonic()
    sampler.start()
    result = session.acquire(protocol, out, progress=False, live=True)
    done.set()
    sampler.join()
    wall_s = time.monotonic() - started
    monitored.close()
    rss = np.array([s[1] for s in samples])
    simulated_s = float(elps.open_run(out)["time"].values[-1])
    series = ", ".join(f"{t:.0f} s: {mb:.0f}" for t, mb in samples[:: max(1, len(samples) // 12)])
    print(f"\n   RSS (MB) by wall time: {series}")
    quarter = max(1, rss.size // 4)
    print(
        f"\n4. Monitor RSS over a {args.long_s:g} s simulated run ({result.outcome.status} at "
        f"{simulated_s:.0f} s, "
        f"{wall_s:.0f} s of wall time, 1 page, every {RSS_EVERY_S:g} s): at the start "
        f"{rss[0]:.0f} MB, "
        f"median of the first quarter {np.median(rss[:quarter]):.0f} MB, of the last quarter "
        f"{np.median(rss[-quarter:]):.0f} MB, max {rss.max():.0f} MB ({rss.size} samples)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=120.0)
    parser.add_argument("--chunks", type=int, default=6, help="interleaved runs per column")
    parser.add_argument("--long-s", type=float, default=3600.0, help="simulated run for RSS, s")
    parser.add_argument(
        "--fifo", action="store_true", help="also with the loop under SCHED_FIFO (needs root)"
    )
    parser.add_argument("--skip-timing", action="store_true")
    parser.add_argument("--skip-memory", action="store_true")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="bench_monitor_"))
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (a shared machine)")
    with sync_playwright() as playwright:
        browser = launch_chromium(playwright)
        if not args.skip_timing:
            timing(args, browser, tmp)
        if not args.skip_memory:
            memory(args, browser, tmp)
        browser.close()


if __name__ == "__main__":
    main()
