"""The live console's cost to the run and its speed to the page (issue 14's acceptance).

1. Loop timing through the link protocol in real time (``LinkEmulator(realtime=True)`` over a
   pseudo-terminal, as ``benchmarks/bench_link.py`` runs it: its ``Run``, the fig4 protocol's
   first stage at 160 Hz, a 640x480 30 fps camera replayed from a rendered clip, the device
   watchdog at 255 ticks so that missed deadlines are counted) in three configurations run in
   turns: no live feed; the feed with the monitor process subscribed and no page; the monitor
   with 3 pages open in headless Chromium; in the normal scheduling class, and with
   ``--fifo`` also with the loop and the emulator under SCHED_FIFO. Rows: tick
   period jitter |period - T| (median / p99 / max), missed command deadlines per minute; the
   CPU of each page's Chromium renderer and of Chromium's other processes (browser, GPU:
   /proc/PID/stat of the benchmark's descendants), and the camera frames a page drew per
   second; with ``--fifo``, the round trip of one byte between two SCHED_FIFO processes
   below the loop's priority at 160 Hz, in turns over a pseudo-terminal and over a pipe
   (``PROBE``): the tty layer hands what is written to a pty (or received on a USB serial
   line) to the reader through a kworker of the normal scheduling class, a pipe wakes the
   reader directly, so the difference is what normal-class CPU load does to a SCHED_FIFO
   loop's serial link (docs/monitor.md, "Measured").
2. Latency from a tick to the page: each update carries the ``wall_unix_s`` of its newest
   tick (``time.time()`` when the loop published it); the page records its receipt time
   against it (``window.elps.latencyS``), same machine, same clock. Median and p99 over the
   3-page runs.
3. CPU of the monitor process (user + system, /proc/PID/stat) per minute of run, with 0 and
   3 pages; the difference over 3 is the cost of one page.
4. The monitor's resident memory (VmRSS) over a long simulated run, not paced (the sim as
   fast as it runs; the feed drops what the monitor cannot take), with one page open:
   sampled every 2 s.
5. What a page costs the browser, apart from any run (``--page-s``): the monitor served
   from a synthetic feed at a run's rates (160 ticks/s, a 640x480 camera at the feed's
   15 frames/s, downscaled as ``elps.live`` does, tracked by the monitor), at nice 0 so that
   it keeps up on a busy machine; 3 pages; the CPU of a page's renderer and of Chromium's
   other processes, the updates and camera frames a page takes per second. With
   ``--compare-page APP_JS`` (e.g. ``git show HEAD:monitor/static/app.js > /tmp/app.js``)
   the pages alternate between the package's script and that one, in turns.

With ``--split-cpus`` (root, Linux): the rig side on CPU 0 — this process (the control
loop and its threads), the emulator, the probe and the kernel's unbound workqueues (which do
the tty flip-buffer work, ``/sys/devices/virtual/workqueue/cpumask``, restored at the end) —
and Chromium and the monitor process on the other CPUs: the set-up docs/monitor.md suggests
for a rig PC that shows pages locally.

The machine is shared with other engineers' work on 2 cores: timings are pessimistic and
vary from minute to minute (hence the interleaving).

Run: python benchmarks/bench_monitor.py [--duration-s 120] [--chunks 6] [--long-s 3600] [--fifo]
     [--skip-memory] [--skip-timing] [--page-s 0] [--compare-page APP_JS] [--split-cpus]
"""

from __future__ import annotations

import argparse
import functools
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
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
PROBE_PRIORITY = 5
"""SCHED_FIFO priority of the round-trip probe: below the loop and the emulator."""

PROBE = """
import os, pty, select, signal, sys, time, tty
priority, rate_hz = int(sys.argv[1]), float(sys.argv[2])
master, slave = pty.openpty()
tty.setraw(master)
tty.setraw(slave)
to_echo, from_echo = os.pipe(), os.pipe()
echo = os.fork()
if echo == 0:  # the echo: back on the line each byte came on
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    while True:
        for fd in select.select([slave, to_echo[0]], [], [])[0]:
            os.write(slave if fd == slave else from_echo[1], os.read(fd, 1))
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
out = {"pty": [], "pipe": []}
t0, k = time.monotonic(), 0
while not stop:
    line = "pty" if int(time.monotonic() - t0) % 2 == 0 else "pipe"  # in turns, 1 s each
    write, read = (master, master) if line == "pty" else (to_echo[1], from_echo[0])
    sent = time.monotonic()
    os.write(write, b"x")
    os.read(read, 1)
    out[line].append(time.monotonic() - sent)
    k += 1
    time.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
os.kill(echo, signal.SIGKILL)  # it holds our stdout: the reader waits for its end
os.waitpid(echo, 0)
for line, values in out.items():
    print(line, *(f"{v * 1e3:.4f}" for v in values))
"""


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK_S


def descendants() -> list[int]:
    """The processes this benchmark started, and theirs (the playwright driver, Chromium)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except OSError:  # gone meanwhile
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    todo, out = list(children.get(os.getpid(), [])), []
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += children.get(pid, [])
    return out


def chromium_cpu_s() -> dict[int, tuple[str, float]]:
    """CPU time (s) of each Chromium process started by this benchmark, with its kind
    (``renderer``, ``gpu-process``, ``utility``, ... from its ``--type=``, else ``browser``)."""
    out = {}
    for pid in descendants():
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            if "chromium" in command.split(" ", 1)[0]:
                kind = (
                    command.split(" --type=", 1)[1].split(" ", 1)[0]
                    if " --type=" in command
                    else "browser"
                )
                out[pid] = (kind, cpu_s(pid))
        except (OSError, IndexError):
            pass
    return out


WORKQUEUE_CPUMASK = Path("/sys/devices/virtual/workqueue/cpumask")


class SplitCpus:
    """``--split-cpus``: the rig side (this process's threads from now on, its children, the
    unbound workqueues) on CPU 0, the browser and the monitor on the others."""

    def __init__(self) -> None:
        self.rig, self.rest = {0}, set(range(1, os.cpu_count() or 1))
        if not self.rest:
            raise SystemExit("--split-cpus: needs at least 2 CPUs")
        self.saved_mask = WORKQUEUE_CPUMASK.read_text().strip()
        WORKQUEUE_CPUMASK.write_text("1\n")
        os.sched_setaffinity(0, self.rig)

    def place(self, pids) -> None:
        """Move processes (Chromium's, the monitor) off the rig's CPU; children they fork
        later inherit it."""
        for pid in pids:
            try:
                os.sched_setaffinity(pid, self.rest)
            except ProcessLookupError:  # gone meanwhile
                pass

    def close(self) -> None:
        WORKQUEUE_CPUMASK.write_text(self.saved_mask + "\n")
        os.sched_setaffinity(0, self.rig | self.rest)


class Probe:
    """The round-trip probe (``PROBE``) while a run lasts: ``stop()`` returns the pty and
    pipe round trips, ms."""

    def __init__(self) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-c", PROBE, str(PROBE_PRIORITY), str(bench_link.RATE_HZ)],
            stdout=subprocess.PIPE,
            text=True,
        )

    def stop(self) -> dict[str, np.ndarray]:
        self.process.terminate()
        out = self.process.communicate(timeout=10)[0]
        return {line.split()[0]: np.array(line.split()[1:], float) for line in out.splitlines()}


SYNTHETIC_MONITOR = """
import json, sys, time
from pathlib import Path
import cv2, numpy as np
from elps.acquisition.config import CameraConfig
from elps.acquisition.sim.camera import render_frame
from elps.live import MAX_FRAME_RATE_HZ, downscale_factor
from elps.monitor.server import bind, serve
from elps.monitor.sources import LiveSource

run_dir = Path(sys.argv[1])
config = CameraConfig()
scale = downscale_factor(config.width_px, config.height_px)
size = (int(config.width_px * scale), int(config.height_px * scale))
rng = np.random.default_rng(0)
images = [cv2.resize(render_frame(700 + 60 * np.sin(k / 5), 620 + 60 * np.sin(k / 5),
          config=config, rng=rng), size, interpolation=cv2.INTER_AREA) for k in range(30)]
run_dir.mkdir(parents=True, exist_ok=True)
(run_dir / "metadata.json").write_text(json.dumps({
    "status": "running", "loop_rate_hz": 160.0, "duration_s": 3600.0,
    "stages": [{"index": 0, "name": "synthetic", "start_s": 0.0, "duration_s": 3600.0}],
    "protocol": {"name": "synthetic", "safety": {"stroke_limit_mm": 30.0}},
    "camera": {"um_per_px": config.um_per_px, "vessel_axis": "auto"}}))
(run_dir / "live.json").write_text("{}")

class Feed:  # a run's feed, as LiveSubscriber hands it out
    def __init__(self):
        self.t0, self.ticks, self.frames = time.monotonic(), 0, 0
    def receive(self, timeout_s):
        time.sleep(0.02)  # the publisher's tick batches
        t, out = time.monotonic() - self.t0, []
        while self.ticks / 160.0 <= t:
            tt = self.ticks / 160.0
            out.append({"type": "tick", "t_host_s": tt, "tick": self.ticks, "stage": 0,
                        "dP": np.sin(tt), "dP_ref": 1.0, "Pavg": 3.0, "Pavg_ref": 3.0,
                        "p1": 3.5, "p2": 2.5, "x1": 1.0, "x2": -1.0, "valve": 0.0,
                        "wall_unix_s": time.time()})
            self.ticks += 1
        if self.frames / MAX_FRAME_RATE_HZ <= t:
            out.append({"type": "frame", "t_host_s": t, "index": 2 * self.frames, "scale": scale,
                        "image": images[self.frames % len(images)]})
            self.frames += 1
        return out
    def send(self, op, *, note="", client=""):
        return "synthetic"
    def close(self):
        pass

serve(LiveSource(run_dir, subscribe=lambda _: Feed()), bind("127.0.0.1", 0), None,
      lambda url: print(url, flush=True))
"""


def page_cost(args, browser, tmp: Path) -> None:
    monitor = subprocess.Popen(
        [sys.executable, "-c", SYNTHETIC_MONITOR, str(tmp / "synthetic")],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        url = monitor.stdout.readline().strip()
        scripts = {"package's page": None}
        if args.compare_page:
            scripts[f"page of {args.compare_page}"] = Path(args.compare_page).read_text()
        rows: dict[str, list[tuple[float, ...]]] = {name: [] for name in scripts}
        for _ in range(args.page_rounds):
            for name, script in scripts.items():
                before = chromium_cpu_s()
                pages = [browser.new_page(viewport={"width": 1400, "height": 1000})
                         for _ in range(PAGES)]  # fmt: skip
                for page in pages:
                    if script is not None:
                        page.route(
                            "**/static/app.js",
                            functools.partial(_serve_script, script),
                        )
                    page.goto(url)
                time.sleep(3.0)  # loaded, the snapshot drawn
                renderers = {pid for pid, (kind, _) in chromium_cpu_s().items()
                             if kind == "renderer" and pid not in before}  # fmt: skip
                cpu0 = chromium_cpu_s()
                counts0 = [page.evaluate("[window.elps.updates ?? NaN, window.elps.frames]")
                           for page in pages]  # fmt: skip
                started = time.monotonic()
                time.sleep(args.page_s)
                wall_s = time.monotonic() - started
                counts = [page.evaluate("[window.elps.updates ?? NaN, window.elps.frames]")
                          for page in pages]  # fmt: skip
                used = {pid: s - cpu0.get(pid, ("", s))[1]
                        for pid, (_, s) in chromium_cpu_s().items()}  # fmt: skip
                per_page = sum(used.get(pid, 0.0) for pid in renderers) / PAGES / wall_s
                others = sum(v for pid, v in used.items() if pid not in renderers) / wall_s
                updates = min(c[0] - c0[0] for c, c0 in zip(counts, counts0, strict=True)) / wall_s
                frames = min(c[1] - c0[1] for c, c0 in zip(counts, counts0, strict=True)) / wall_s
                rows[name].append((per_page, others, updates, frames, os.getloadavg()[0]))
                print(f"  {name}: {per_page * 100:.1f} % per page", flush=True)
                for page in pages:
                    page.close()
    finally:
        monitor.terminate()
        monitor.wait(10)
    print(
        f"\n5. A page's cost, {PAGES} pages on a synthetic feed (160 ticks/s, 15 frames/s), "
        f"{args.page_rounds} turns of {args.page_s:g} s each; medians of the turns"
    )
    print("| page | renderer per page, % of a core | Chromium's other processes, % | "
          "updates per s | camera frames drawn per s (slowest page) | load average |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name, values in rows.items():
        median = np.median(np.array(values), axis=0)
        print(
            f"| {name} | {median[0] * 100:.1f} | {median[1] * 100:.1f} | {median[2]:.1f} | "
            f"{median[3]:.1f} | {median[4]:.1f} |"
        )


def _serve_script(script: str, route) -> None:
    route.fulfill(body=script, content_type="text/javascript")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Monitored:
    """A monitor process for ``run_dir`` with ``pages`` pages open in ``browser``."""

    def __init__(self, run_dir: Path, browser, pages: int, split: SplitCpus | None) -> None:
        self.monitor = launch.start(run_dir, "127.0.0.1", 0)
        if split is not None:
            split.place([self.monitor.process.pid])
        before = chromium_cpu_s()
        self.pages = [browser.new_page() for _ in range(pages)]
        for page in self.pages:
            page.goto(self.monitor.url)
        self.renderers = {pid for pid, (kind, _) in chromium_cpu_s().items()
                          if kind == "renderer" and pid not in before}  # fmt: skip
        self.cpu0_s = cpu_s(self.monitor.process.pid)
        self.chromium0_s = chromium_cpu_s()
        self.started_s = time.monotonic()

    def chromium_cpu(self) -> tuple[float, float, float]:
        """Since the pages were opened: CPU of one page's renderer (the mean over the pages)
        and of Chromium's other processes, in cores, and the camera frames a page drew per
        second (the slowest page)."""
        wall_s = time.monotonic() - self.started_s
        used = {pid: s - self.chromium0_s.get(pid, (kind, 0.0))[1]
                for pid, (kind, s) in chromium_cpu_s().items()}  # fmt: skip
        pages = sum(used.get(pid, 0.0) for pid in self.renderers)
        others = sum(s for pid, s in used.items() if pid not in self.renderers)
        frames = min((page.evaluate("window.elps.frames") for page in self.pages), default=0)
        return pages / max(1, len(self.pages)) / wall_s, others / wall_s, frames / wall_s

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
    chromium: dict[str, list[tuple[float, float, float]]] = {name: [] for name in configs}
    probe_ms: dict[str, dict[str, list]] = {name: {"pty": [], "pipe": []} for name in configs}
    latency_s: dict[str, list[float]] = {}
    with bench_link.Machine() as machine:
        for chunk in range(args.chunks):
            for name, (priority, pages) in configs.items():
                out = tmp / f"{name}_{chunk}"
                monitored = None
                if pages is not None:
                    monitored = Monitored(out, browser, pages, args.split)
                    bench_link.acquire = functools.partial(plain_acquire, live=True)
                probe = Probe() if priority else None
                try:
                    run = bench_link.Run(protocol, out, 255, priority)
                finally:
                    bench_link.acquire = plain_acquire
                    if probe is not None:
                        for line, values in probe.stop().items():
                            probe_ms[name][line].append(values)
                    if monitored is not None:
                        if pages:
                            latency_s.setdefault(name, []).extend(monitored.latencies_s())
                            chromium[name].append(monitored.chromium_cpu())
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
        ("Chromium: renderer per page / other processes, % of a core (median run)", lambda c: (
            " / ".join(f"{np.median([x[i] for x in chromium[c]]) * 100:.1f}" for i in (0, 1))
            if chromium[c] else "")),
        ("camera frames drawn per s, slowest page (worst run)", lambda c: (
            f"{min(x[2] for x in chromium[c]):.1f}" if chromium[c] else "")),
    ]  # fmt: skip
    if args.fifo:

        def probe(line: str) -> Callable[[str], str]:
            return lambda c: (bench_link.stats(np.concatenate(probe_ms[c][line]))
                              if probe_ms[c][line] else "")  # fmt: skip

        rows += [
            ("FIFO round trip over a pty, median / p99 / max", probe("pty")),
            ("FIFO round trip over a pipe, median / p99 / max", probe("pipe")),
        ]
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
    parser.add_argument(
        "--page-s", type=float, default=0.0, help="a page's cost: s per turn (0: skip)"
    )
    parser.add_argument("--page-rounds", type=int, default=3, help="turns per page script")
    parser.add_argument(
        "--compare-page", metavar="APP_JS", help="also measure the pages with this app.js"
    )
    parser.add_argument(
        "--split-cpus",
        action="store_true",
        help="the loop, emulator and kernel workqueues on CPU 0, browser and monitor elsewhere",
    )
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="bench_monitor_"))
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (a shared machine)")
    with sync_playwright() as playwright:
        browser = launch_chromium(playwright)
        args.split = SplitCpus() if args.split_cpus else None
        if args.split is not None:  # the driver and every Chromium process started so far
            args.split.place(descendants())
        try:
            run_all(args, browser, tmp)
        finally:
            if args.split is not None:
                args.split.close()
        browser.close()


def run_all(args, browser, tmp: Path) -> None:
    if not args.skip_timing:
        timing(args, browser, tmp)
    if not args.skip_memory:
        memory(args, browser, tmp)
    if args.page_s > 0:
        page_cost(args, browser, tmp)


if __name__ == "__main__":
    main()
