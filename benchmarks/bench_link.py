"""Link-mode timing at 160 Hz over a pseudo-terminal in real time, and the wire budget.

The device is ``LinkEmulator(realtime=True)`` in its own process (it ticks on its own timer,
docs/link_protocol.md); the host is ``elps.acquisition.session.acquire`` with
``--backend link`` on the first stage of the fig4 protocol. The machine this runs on is
shared and its load changes from minute to minute, so the configurations compared are run
in turns: ``--chunks`` runs each of ``--duration-s / --chunks`` seconds, interleaved.

1. The machine: how late a plain sleep loop at 160 Hz wakes (the floor under any jitter here),
   in the normal scheduling class and under SCHED_FIFO (where permitted); with the share of
   CPU time the hypervisor took (steal) and the load average meanwhile.
2. Timing, the device watchdog raised to 255 ticks so that a run goes on through missed
   deadlines and counts them: host and emulator in the normal class; both under SCHED_FIFO
   (``SerialOptions.realtime_priority``); and the latter with a 640x480, 30 fps camera
   recorded beside the loop (a looped replay of a rendered vessel clip, stored as HuffYUV;
   the bench makes the camera source loop). Rows: host tick period and its jitter
   |period - 1/160 s| (median, p99, max), the host's response time (sample in -> command out,
   from wrapping ``LinkBackend._send``), missed command deadlines (samples flagged
   CMD_MISSED) and device overruns (OVERRUN: the emulator itself was late) per minute.
3. The protocol's 2-tick watchdog under SCHED_FIFO, without and with the camera: runs
   restarted after each trip until ``--duration-s`` of running time each; trips per minute
   and the longest run.
4. Bytes per tick of both protocols against the line's capacity at 921600 baud.

Usage: python benchmarks/bench_link.py [--duration-s 180] [--chunks 18] [--baseline-s 30]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

import elps
from elps.acquisition import session
from elps.acquisition.config import CameraConfig
from elps.acquisition.hardware import link
from elps.acquisition.hardware.capture import VideoFileSource
from elps.acquisition.hardware.link import (
    STATUS_CMD_MISSED,
    STATUS_OVERRUN,
    Command,
    LinkBackend,
    Sample,
)
from elps.acquisition.protocol import sample_protocol_path
from elps.acquisition.session import SerialOptions, acquire
from elps.acquisition.sim.camera import render_frame
from elps.rundir import read_events
from elps.video import VideoWriter, segment_path

BAUD = 921600
BITS_PER_BYTE = 10  # 8N1
RATE_HZ = 160.0
FIFO_PRIORITY = 10

EMULATOR = """
import sys
from elps.acquisition.hardware.emulator import LinkEmulator
from elps.acquisition.protocol import load_protocol
priority = int(sys.argv[3]) or None
emulator = LinkEmulator(
    load_protocol(sys.argv[1]), realtime=True, watchdog_ticks=int(sys.argv[2]),
    realtime_priority=priority,
)
print(emulator.port, flush=True)
try:
    emulator.serve()
except KeyboardInterrupt:
    pass
"""


def cpu_times() -> np.ndarray:
    """The 'cpu' line of /proc/stat (user nice system idle iowait irq softirq steal ...)."""
    return np.array(Path("/proc/stat").read_text().splitlines()[0].split()[1:9], float)


class Machine:
    """Steal share and load average over a phase."""

    def __enter__(self) -> Machine:
        self._start = cpu_times()
        return self

    def __exit__(self, *exc: object) -> None:
        delta = cpu_times() - self._start
        self.steal = delta[7] / delta.sum()
        self.load = os.getloadavg()[0]

    def __str__(self) -> str:
        return f"steal {self.steal * 100:.0f} %, load average {self.load:.1f}"


def wake_latency_ms(duration_s: float, fifo: bool) -> np.ndarray | None:
    """Lateness of a sleep loop's wake-ups at RATE_HZ, in a child process (None when
    SCHED_FIFO is not permitted)."""
    code = (
        "import os, sys, time\n"
        "if sys.argv[2] == '1': os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))\n"
        f"T = 1 / {RATE_HZ}; n = int(float(sys.argv[1]) / T); t0 = time.monotonic(); late = []\n"
        "for k in range(1, n + 1):\n"
        "    d = t0 + k * T - time.monotonic()\n"
        "    if d > 0: time.sleep(d)\n"
        "    late.append(time.monotonic() - t0 - k * T)\n"
        "print(' '.join(f'{x * 1e3:.4f}' for x in late))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(duration_s), "1" if fifo else "0"],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        return None
    return np.array(proc.stdout.split(), float)


def write_protocol(directory: Path, duration_s: float, camera: bool) -> Path:
    data = yaml.safe_load(sample_protocol_path("fig4_triad").read_text())
    data["camera"] = {"enabled": camera, "source": "clip.avi"} if camera else {"enabled": False}
    data["stages"] = data["stages"][:1]
    data["stages"][0]["duration_s"] = duration_s
    path = directory / f"fig4_{'camera' if camera else 'plain'}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def write_clip(path: Path, seconds: float = 10.0) -> None:
    """A rendered vessel (default 640x480 camera), pulsing, as a 30 fps HuffYUV clip."""
    config = CameraConfig()
    rng = np.random.default_rng(0)
    with VideoWriter(
        path.parent / "clip_store", config.fps, config.width_px, config.height_px
    ) as w:
        for i in range(round(seconds * config.fps)):
            outer = 700.0 + 60.0 * np.sin(2 * np.pi * i / config.fps / 10.0)
            w.write(render_frame(outer, outer - 80.0, config=config, rng=rng), wait=True)
    segment_path(path.parent / "clip_store", 0).rename(path)


class Run:
    """One host run against an emulator process; ``response_ms`` from the commands' send
    times (recorded by wrapping ``LinkBackend._send``)."""

    def __init__(self, protocol: Path, out: Path, watchdog_ticks: int, priority: int) -> None:
        emulator = subprocess.Popen(
            [sys.executable, "-c", EMULATOR, str(protocol), str(watchdog_ticks), str(priority)],
            stdout=subprocess.PIPE,
            text=True,
        )
        port = emulator.stdout.readline().strip()
        sent: dict[int, float] = {}
        send = LinkBackend._send

        def timed_send(backend: LinkBackend, message: link.Message) -> None:
            send(backend, message)
            if isinstance(message, Command):
                sent[message.seq] = backend.host_clock_s()

        LinkBackend._send = timed_send
        try:
            opts = SerialOptions(port=port, realtime_priority=priority or None)
            self.outcome = acquire(
                protocol, out, backend="link", serial_options=opts, progress=False
            ).outcome
        finally:
            LinkBackend._send = send
            emulator.terminate()
            emulator.wait(10)
        self.ds = elps.open_run(out)
        t_host = self.ds.time.values
        ticks = np.array(sorted(k for k in sent if k < len(t_host)))
        self.response_ms = (np.array([sent[k] for k in ticks]) - t_host[ticks]) * 1e3
        self.period_ms = np.diff(t_host) * 1e3
        self.minutes = len(t_host) / RATE_HZ / 60
        status = [e["status"] for e in read_events(out / "events.jsonl") if e["kind"] == "deadline"]
        self.missed = sum(bool(s & STATUS_CMD_MISSED) for s in status)
        self.overruns = sum(bool(s & STATUS_OVERRUN) for s in status)
        self.frames = self.outcome.frames
        self.dropped_frames = self.outcome.dropped_frames


def stats(x: np.ndarray) -> str:
    return f"{np.median(x):.3f} / {np.percentile(x, 99):.3f} / {x.max():.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=180.0)
    parser.add_argument("--baseline-s", type=float, default=30.0)
    parser.add_argument("--chunks", type=int, default=18, help="interleaved runs per column")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_link_"))
    T_ms = 1e3 / RATE_HZ
    print(f"{os.cpu_count()} CPUs; link at {RATE_HZ:g} Hz (period {T_ms:.3f} ms) over a pty\n")

    print(f"1. Timer wake-up lateness at {RATE_HZ:g} Hz, {args.baseline_s:g} s each (ms)")
    print("| scheduling | median / p99 / max | > T/2 | > T | machine |")
    print("|---|---|---|---|---|")
    for fifo in (False, True):
        with Machine() as machine:
            late = wake_latency_ms(args.baseline_s, fifo)
        if late is None:
            print("| SCHED_FIFO | not permitted | | | |")
            continue
        name = "SCHED_FIFO" if fifo else "normal"
        print(
            f"| {name} | {stats(late)} | {np.mean(late > T_ms / 2) * 100:.2f} % | "
            f"{np.mean(late > T_ms) * 100:.2f} % | {machine} |"
        )

    write_clip(tmp / "clip.avi")
    session.open_frame_source = lambda camera, base_dir: VideoFileSource(
        Path(base_dir) / camera.source, loop=True
    )
    chunk_s = args.duration_s / args.chunks
    plain, camera = (write_protocol(tmp, chunk_s, c) for c in (False, True))
    configs = {
        "normal": (0, plain),
        "SCHED_FIFO": (FIFO_PRIORITY, plain),
        "SCHED_FIFO, camera": (FIFO_PRIORITY, camera),
    }
    runs: dict[str, list[Run]] = {name: [] for name in configs}
    with Machine() as machine:
        for chunk in range(args.chunks):
            for name, (priority, protocol) in configs.items():
                runs[name].append(Run(protocol, tmp / f"{name}_{chunk}", 255, priority))
    print(
        f"\n2. Link runs, device watchdog 255 ticks: {args.chunks} runs of {chunk_s:g} s per "
        f"column, interleaved ({machine}); times in ms"
    )
    print("| | " + " | ".join(runs) + " |")
    print("|---|" + "---|" * len(runs))

    def pooled(name: str, attribute: str) -> np.ndarray:
        return np.concatenate([getattr(r, attribute) for r in runs[name]])

    def per_minute(name: str, attribute: str) -> str:
        """Pooled rate (count) [median of the runs' rates]."""
        n = sum(getattr(r, attribute) for r in runs[name])
        median = np.median([getattr(r, attribute) / r.minutes for r in runs[name]])
        return f"{n / sum(r.minutes for r in runs[name]):.1f} ({n}) [{median:.1f}]"

    rows = [
        ("ticks", lambda c: str(sum(len(r.period_ms) + 1 for r in runs[c]))),
        ("runs aborted", lambda c: str(sum(r.outcome.status != "completed" for r in runs[c]))),
        ("tick period median / p99 / max", lambda c: stats(pooled(c, "period_ms"))),
        ("jitter median / p99 / max", lambda c: stats(np.abs(pooled(c, "period_ms") - T_ms))),
        ("host response median / p99 / max", lambda c: stats(pooled(c, "response_ms"))),
        ("missed deadlines per minute [median run]", lambda c: per_minute(c, "missed")),
        ("device overruns per minute [median run]", lambda c: per_minute(c, "overruns")),
        (
            "frames stored (dropped)",
            lambda c: (
                f"{sum(r.frames for r in runs[c])} ({sum(r.dropped_frames for r in runs[c])})"
            ),
        ),
    ]
    for label, value in rows:
        print(f"| {label} | " + " | ".join(value(c) for c in runs) + " |")
    for name, chunks in runs.items():
        for reason in {r.outcome.reason for r in chunks if r.outcome.status != "completed"}:
            print(f"{name}: {reason}")

    print(
        f"\n3. The protocol's 2-tick watchdog: runs of at most {chunk_s:g} s restarted after "
        f"each trip, interleaved, until {args.duration_s:g} s of running time per column"
    )
    watchdog = {name: configs[name] for name in ("SCHED_FIFO", "SCHED_FIFO, camera")}
    ran_s = dict.fromkeys(watchdog, 0.0)
    longest_s = dict.fromkeys(watchdog, 0.0)
    reasons: dict[str, list[str]] = {name: [] for name in watchdog}
    with Machine() as machine:
        while min(ran_s.values()) < args.duration_s:
            for name, (priority, protocol) in watchdog.items():
                if ran_s[name] >= args.duration_s:
                    continue
                run = Run(protocol, tmp / f"watchdog {name}_{len(reasons[name])}", 2, priority)
                run_s = (len(run.period_ms) + 1) / RATE_HZ
                ran_s[name] += run_s
                longest_s[name] = max(longest_s[name], run_s)
                reasons[name].append(run.outcome.reason or "")
    print(f"({machine})")
    print("| | running time | runs | watchdog trips | per minute | longest run | other stops |")
    print("|---|---|---|---|---|---|---|")
    for name in watchdog:
        trips = sum("watchdog" in r for r in reasons[name])
        others = [r for r in reasons[name] if r and "watchdog" not in r]
        print(
            f"| {name} | {ran_s[name]:.0f} s | {len(reasons[name])} | {trips} | "
            f"{trips / ran_s[name] * 60:.1f} | {longest_s[name]:.1f} s | {len(others)} |"
        )
        for reason in sorted(set(others)):
            print(f"{name}, other stop: {reason}")

    ds = runs["normal"][0].ds
    capacity = BAUD / BITS_PER_BYTE / RATE_HZ
    sample = len(Sample(0, 0, 0, 0, 0, 0, 0, 0).frame())
    command = len(Command(0, 0, 0, 0).frame())
    c_line = [
        len(
            f"{r1:.3f} {r2:.3f}  {y1:.3f} {y2:.3f}  {u1:.3f} {u2:.3f}  {x1:.3f} {x2:.3f}  "
            f"{p1:.3f} {p2:.3f}  {int(v)}\r\n"
        )
        for r1, r2, y1, y2, u1, u2, x1, x2, p1, p2, v in zip(
            *(
                ds[name].values
                for name in (
                    "dP_ref",
                    "Pavg_ref",
                    "dP",
                    "Pavg",
                    "u1",
                    "u2",
                    "x1",
                    "x2",
                    "p1",
                    "p2",
                    "valve",
                )
            ),
            strict=True,
        )
    ]
    worst_c = len("-10.000 " * 10 + " " * 4 + "1\r\n")
    budget = [
        ("link device -> host (SAMPLE)", sample),
        ("link host -> device (COMMAND)", command),
        ("uno32 c board -> host (line, median)", int(np.median(c_line))),
        ("uno32 c board -> host (line, worst case)", worst_c),
        ("uno32 host -> board (float32 pair)", 8),
    ]
    print(f"\n4. Wire budget at {BAUD} baud 8N1, {RATE_HZ:g} Hz: {capacity:.0f} bytes per tick")
    print("| direction | bytes/tick | wire time | share of the tick |")
    print("|---|---|---|---|")
    for name, n_bytes in budget:
        t_ms = n_bytes * BITS_PER_BYTE / BAUD * 1e3
        print(f"| {name} | {n_bytes} | {t_ms:.3f} ms | {n_bytes / capacity * 100:.1f} % |")
    print(f"\nrun directories under {tmp}; {time.strftime('%Y-%m-%d %H:%M')}")


if __name__ == "__main__":
    main()
