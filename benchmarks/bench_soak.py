"""A soak: an hour of a real-time link run through the emulator, with the settings
docs/link_protocol.md gives for a VM: watchdog trips, missed deadlines, memory growth.

The real commands, in subprocesses: ``elps-emulate link PROTOCOL --realtime --watchdog-ticks 8
--rt-priority 10`` (the device ticks on its own timer at 160 Hz) and ``elps-acquire PROTOCOL
--backend link --port PTY --rt-priority 10`` (both under SCHED_FIFO, as recommended for a
rig; ``--rt-priority 0`` runs both in the normal class). The protocol is the fig4_triad
stages repeated for ``--duration-s`` (default 3600) with the leak resistance raised 4x, so
that an hour at Pavg 3 cmH2O stays inside the plunger's stroke (see benchmarks/bench_hour.py);
no camera (an hour of video is tens of GB; the camera's share of missed deadlines is in
benchmarks/bench_link.py).

Every ``--sample-s`` (10 s) it records the resident memory (RSS) of both processes and the
load average. A run the device's watchdog (or anything else) stops is restarted on the time
that is left, so a trip costs one restart, not the hour. On a loaded machine that makes an
hour of short runs, whose memory says nothing about an hour: ``--device-watchdog-ticks 255``
keeps one run going through the misses, and the trips an ``--watchdog-ticks`` device would
have had are counted from the samples (a trip is the N-th consecutive tick without a
command, each flagged CMD_MISSED, docs/link_protocol.md), as ``bench_link.py`` counts them;
with ``--timeout-s 2`` a host stall longer than the default 0.2 s sample timeout is counted
so too (it is 32 ticks without a command) instead of ending the run.
At the end: watchdog trips (the runs the device stopped, plus the streaks of N consecutive
CMD_MISSED samples) and other stops; missed command deadlines (samples flagged CMD_MISSED,
the link backend's ``deadline`` events) and device overruns (OVERRUN) per minute, in all and
per 10-min block; memory at the start, after 5 min and at the end and its slope (MB per hour,
a linear fit after 5 min) for the longest run; the runs' statuses; ``elps-process`` on each
run (it must exit 0).

Usage: python benchmarks/bench_soak.py [--duration-s 3600] [--watchdog-ticks 8]
                                       [--device-watchdog-ticks N] [--rt-priority 10]
                                       [--timeout-s 0.2] [--sample-s 10] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from _common import protocol_variant  # noqa: E402
from bench_faults import Emulator, process, start_acquire  # noqa: E402
from bench_link import Machine  # noqa: E402

from elps.acquisition.config import RigConfig  # noqa: E402
from elps.acquisition.hardware.link import STATUS_CMD_MISSED, STATUS_OVERRUN  # noqa: E402
from elps.rundir import read_events, read_metadata, read_table  # noqa: E402

BLOCK_S = 600.0
WARM_UP_S = 300.0
LEAK_FACTOR = 4.0
MB = 1e6


def soak_protocol(directory: Path, duration_s: float) -> Path:
    """fig4_triad's stages in turn for ``duration_s`` (the last one cut short), the leak
    resistance raised LEAK_FACTOR times."""
    leak = LEAK_FACTOR * RigConfig().leak_resistance_Pa_s_per_m3
    path = protocol_variant("fig4_triad", directory, rig={"leak_resistance_Pa_s_per_m3": leak})
    data = yaml.safe_load(path.read_text())
    data["camera"] = {"enabled": False}
    stages, t = [], 0.0
    while t < duration_s - 1e-9:
        stage = dict(data["stages"][len(stages) % len(data["stages"])])
        stage["duration_s"] = min(float(stage["duration_s"]), duration_s - t)
        stage["name"] = f"{stage['name']}_{len(stages) // len(data['stages']) + 1}"
        stages.append(stage)
        t += stage["duration_s"]
    data["stages"] = stages
    path = directory / f"soak_{duration_s:g}s.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@dataclass
class Segment:
    """One acquisition of a soak: its run directory, memory samples and what stopped it."""

    run_dir: Path
    t_s: list[float] = field(default_factory=list)
    """Wall time since the acquisition started, s, of each sample."""
    acquire_mb: list[float] = field(default_factory=list)
    emulator_mb: list[float] = field(default_factory=list)
    load: list[float] = field(default_factory=list)
    """1-min load average at each sample."""
    status: str = ""
    reason: str = ""
    ran_s: float = 0.0
    """Control data recorded, s (rows / loop rate)."""
    missed_at_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    missed_ticks: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    overrun_at_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    process_code: int = 0
    process_error: str = ""


def rss_mb(proc: psutil.Process) -> float:
    try:
        return proc.memory_info().rss / MB
    except psutil.NoSuchProcess:
        return float("nan")


def run_segment(protocol: Path, run_dir: Path, args: argparse.Namespace, log: Path) -> Segment:
    """Emulator and acquisition until the acquisition ends, sampled every ``args.sample_s``."""
    priority = ["--rt-priority", str(args.rt_priority)] if args.rt_priority else []
    emulator = Emulator(
        "link",
        protocol,
        "--realtime",
        "--watchdog-ticks",
        str(args.device_watchdog_ticks or args.watchdog_ticks),
        *priority,
        log_path=run_dir.parent / f"{run_dir.name}_device.jsonl",
    )
    segment = Segment(run_dir)
    try:
        with open(log, "a") as output:
            acquire = start_acquire(
                protocol,
                run_dir,
                "link",
                emulator.port,
                *priority,
                "--timeout-s",
                str(args.timeout_s),
                output=output,
            )
            procs = psutil.Process(acquire.pid), psutil.Process(emulator.proc.pid)
            # memory from the first tick on: before it, the interpreter is still loading
            control = run_dir / "control.bin"
            while acquire.poll() is None and not (control.exists() and control.stat().st_size):
                time.sleep(0.1)
            t0 = time.monotonic()
            while acquire.poll() is None:
                segment.t_s.append(time.monotonic() - t0)
                segment.acquire_mb.append(rss_mb(procs[0]))
                segment.emulator_mb.append(rss_mb(procs[1]))
                segment.load.append(os.getloadavg()[0])
                try:
                    acquire.wait(args.sample_s)
                except subprocess.TimeoutExpired:  # still running: the next sample
                    pass
    finally:
        emulator.stop()
    meta = read_metadata(run_dir)
    segment.status, segment.reason = meta["status"], meta.get("reason") or ""
    control, _ = read_table(run_dir / "control")
    segment.ran_s = len(control) / float(meta.get("loop_rate_hz", 160.0))
    deadlines = [e for e in read_events(run_dir / "events.jsonl") if e["kind"] == "deadline"]
    missed = [e for e in deadlines if e["status"] & STATUS_CMD_MISSED]
    segment.missed_at_s = np.array([e["t_host_s"] for e in missed])
    segment.missed_ticks = np.array([e["tick"] for e in missed], int)
    segment.overrun_at_s = np.array(
        [e["t_host_s"] for e in deadlines if e["status"] & STATUS_OVERRUN]
    )
    segment.process_code, stderr = process(run_dir)
    segment.process_error = stderr.strip().splitlines()[-1] if segment.process_code else ""
    return segment


def soak(args: argparse.Namespace, out: Path) -> list[Segment]:
    """Runs restarted on the time left until ``args.duration_s`` of control data (at most
    ``args.max_runs``)."""
    segments: list[Segment] = []
    while len(segments) < args.max_runs:
        left_s = args.duration_s - sum(s.ran_s for s in segments)
        if left_s < 1.0:
            break
        protocol = soak_protocol(out, round(left_s))
        segment = run_segment(protocol, out / f"run_{len(segments)}", args, out / "commands.log")
        segments.append(segment)
        print(
            f"run {len(segments) - 1}: {segment.ran_s:.0f} s, {segment.status}"
            f"{': ' + segment.reason if segment.reason else ''}",
            flush=True,
        )
        if segment.ran_s < 1.0:  # it does not start: restarting will not help
            break
    return segments


def trips(ticks: np.ndarray, n: int) -> np.ndarray:
    """Where an ``n``-tick watchdog trips in the sorted missed ``ticks`` of a device whose
    own watchdog let the run go on: the indices of the ``n``-th miss of each streak of at
    least ``n`` consecutive ticks."""
    if not len(ticks):
        return np.zeros(0, int)
    starts = np.flatnonzero(np.diff(ticks, prepend=ticks[0] - 2) != 1)
    lengths = np.diff(np.append(starts, len(ticks)))
    return starts[lengths >= n] + n - 1


def memory(t_s: np.ndarray, mb: np.ndarray) -> str:
    """Start / after WARM_UP_S / end (MB), and the slope of a linear fit after WARM_UP_S
    (MB per hour)."""
    after = t_s >= WARM_UP_S
    at_warm_up = f"{mb[after][0]:.1f}" if after.any() else "-"
    slope = "-"
    if after.sum() >= 3:
        slope = f"{np.polyfit(t_s[after] / 3600.0, mb[after], 1)[0]:+.2f}"
    return f"{mb[0]:.1f} / {at_warm_up} / {mb[-1]:.1f}, slope {slope}"


def per_block(at_s: np.ndarray, ran_s: float) -> str:
    """Counts per minute in each BLOCK_S block of a run (the last one may be shorter)."""
    rates = []
    for start in np.arange(0.0, ran_s, BLOCK_S):
        length = min(BLOCK_S, ran_s - start)
        n = int(((at_s >= start) & (at_s < start + BLOCK_S)).sum())
        rates.append(f"{n / length * 60:.1f}")
    return " / ".join(rates)


def report(segments: list[Segment], args: argparse.Namespace, machine: Machine) -> str:
    ran_s = sum(s.ran_s for s in segments)
    minutes = ran_s / 60
    missed = sum(len(s.missed_at_s) for s in segments)
    overruns = sum(len(s.overrun_at_s) for s in segments)
    stopped = sum("watchdog" in s.reason for s in segments)
    counted = sum(len(trips(s.missed_ticks, args.watchdog_ticks)) for s in segments)
    others = [s.reason for s in segments if s.status != "completed" and "watchdog" not in s.reason]
    longest = max(segments, key=lambda s: s.ran_s)
    t_s = np.array(longest.t_s)
    load = np.concatenate([s.load for s in segments])
    scheduling = f"SCHED_FIFO {args.rt_priority}" if args.rt_priority else "normal class"
    rows = [
        (
            "control data recorded",
            f"{ran_s:.0f} s of {args.duration_s:g} s in {len(segments)} run(s)",
        ),
        (
            "settings",
            f"elps-emulate --realtime --watchdog-ticks "
            f"{args.device_watchdog_ticks or args.watchdog_ticks}, both {scheduling}, "
            f"elps-acquire --timeout-s {args.timeout_s:g}, no camera",
        ),
        (
            f"watchdog trips ({args.watchdog_ticks} ticks)",
            f"{stopped + counted} ({stopped} runs stopped, {counted} counted from the samples)",
        ),
        (
            "  per minute, per 10-min block (longest run)",
            per_block(
                longest.missed_at_s[trips(longest.missed_ticks, args.watchdog_ticks)],
                longest.ran_s,
            ),
        ),
        ("other stops", "; ".join(others) or "none"),
        ("statuses", ", ".join(s.status for s in segments)),
        ("missed deadlines (CMD_MISSED) per minute", f"{missed / minutes:.2f} ({missed})"),
        ("  per 10-min block (longest run)", per_block(longest.missed_at_s, longest.ran_s)),
        ("device overruns (OVERRUN) per minute", f"{overruns / minutes:.2f} ({overruns})"),
        ("  per 10-min block (longest run)", per_block(longest.overrun_at_s, longest.ran_s)),
        (
            "acquire RSS MB start / 5 min / end, slope MB/h after 5 min",
            memory(t_s, np.array(longest.acquire_mb)),
        ),
        (
            "emulator RSS MB start / 5 min / end, slope MB/h after 5 min",
            memory(t_s, np.array(longest.emulator_mb)),
        ),
        (
            "load average (1 min) median / max",
            f"{np.median(load):.2f} / {load.max():.2f} on {os.cpu_count()} CPUs",
        ),
        (
            "  per 10-min block (longest run), mean",
            " / ".join(
                f"{np.mean(np.array(longest.load)[(t_s >= t) & (t_s < t + BLOCK_S)]):.1f}"
                for t in np.arange(0.0, t_s[-1] + 1e-9, BLOCK_S)
            ),
        ),
        ("hypervisor steal", f"{machine.steal * 100:.1f} %"),
        (
            "elps-process exit codes",
            ", ".join(str(s.process_code) for s in segments)
            + "".join(f" ({s.process_error})" for s in segments if s.process_code),
        ),
    ]
    lines = ["| | |", "|---|---|", *(f"| {label} | {value} |" for label, value in rows)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=3600.0)
    parser.add_argument("--watchdog-ticks", type=int, default=8, help="the trips counted")
    parser.add_argument(
        "--device-watchdog-ticks",
        type=int,
        default=None,
        help="the emulator's watchdog (default --watchdog-ticks; 255: one run, trips counted)",
    )
    parser.add_argument("--rt-priority", type=int, default=10, help="0: the normal class")
    parser.add_argument(
        "--timeout-s",
        type=float,
        default=0.2,
        help="elps-acquire --timeout-s (default its 0.2 s; longer: a stall is counted, not a stop)",
    )
    parser.add_argument("--sample-s", type=float, default=10.0, help="memory sampling period")
    parser.add_argument("--max-runs", type=int, default=20, help="restarts after stops")
    parser.add_argument("--out", type=Path, default=None, help="keep the runs here")
    args = parser.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="elps-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"soak of {args.duration_s:g} s under {out}; {time.strftime('%Y-%m-%d %H:%M:%S')}")
    with Machine() as machine:
        segments = soak(args, out)
    print()
    print(report(segments, args, machine))
    print(f"\nended {time.strftime('%Y-%m-%d %H:%M:%S')}")
    failed = any(s.process_code for s in segments) or any(s.status != "completed" for s in segments)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
