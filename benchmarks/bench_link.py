"""Link-mode timing at 160 Hz over a pseudo-terminal, and the wire budget at 921600 baud.

Starts ``elps-emulate link --realtime`` (the device ticks on its own timer) and runs the fig4
protocol (first ``--duration-s`` seconds) with ``--backend link``; prints the host's tick
period jitter (|period - 1/160 s|: median, p99, max) and missed command deadlines per minute
(samples the device flagged CMD_MISSED), then the bytes per tick of both protocols against
the line's capacity. Usage: python benchmarks/bench_link.py [--duration-s 60]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

import elps
from elps.acquisition.link import Command, Sample
from elps.acquisition.protocol import sample_protocol_path
from elps.cli import acquire_main

BAUD = 921600
BITS_PER_BYTE = 10  # 8N1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=60.0)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_link_"))
    data = yaml.safe_load(sample_protocol_path("fig4_triad").read_text())
    data["camera"] = {"enabled": False}
    data["stages"] = data["stages"][:1]
    data["stages"][0]["duration_s"] = args.duration_s
    path = tmp / "fig4.yaml"
    path.write_text(yaml.safe_dump(data))
    emulator = subprocess.Popen(
        [sys.executable, "-m", "elps.cli", "emulate", "link", str(path), "--realtime"],
        stdout=subprocess.PIPE,
        text=True,
    )
    port = emulator.stdout.readline().strip()
    try:
        code = acquire_main(
            [str(path), "--backend", "link", "--port", port, "--out", str(tmp / "run"), "--quiet"]
        )
    finally:
        emulator.terminate()
        emulator.wait(10)
    ds = elps.open_run(tmp / "run")
    rate = float(ds.attrs.get("loop_rate_hz", 160.0)) if "loop_rate_hz" in ds.attrs else 160.0
    period = np.diff(ds.time.values)
    jitter_ms = np.abs(period - 1 / rate) * 1e3
    events = [json.loads(x) for x in (tmp / "run" / "events.jsonl").read_text().splitlines()]
    missed = sum(e["kind"] == "deadline" for e in events)
    minutes = len(period) / rate / 60
    print(f"link at {rate:g} Hz over a pty, {len(period) + 1} ticks, exit {code}")
    print("| quantity | value |")
    print("|---|---|")
    print(f"| tick period median | {np.median(period) * 1e3:.3f} ms |")
    for name, q in (("median", 50), ("p99", 99)):
        print(f"| jitter {name} | {np.percentile(jitter_ms, q):.3f} ms |")
    print(f"| jitter max | {jitter_ms.max():.3f} ms |")
    print(f"| missed deadlines | {missed} ({missed / minutes:.1f} per minute) |")
    print()
    capacity = BAUD / BITS_PER_BYTE / rate
    sample = len(Sample(0, 0, 0, 0, 0, 0, 0, 0).frame())
    command = len(Command(0, 0, 0, 0).frame())
    c_line = [
        len(
            f"{r1:.3f} {r2:.3f}  {y1:.3f} {y2:.3f}  {u1:.3f} {u2:.3f}  {x1:.3f} {x2:.3f}  "
            f"{p1:.3f} {p2:.3f}  {int(v)}\r\n"
        )
        for r1, r2, y1, y2, u1, u2, x1, x2, p1, p2, v in zip(
            ds.dP_ref.values,
            ds.Pavg_ref.values,
            ds.dP.values,
            ds.Pavg.values,
            ds.u1.values,
            ds.u2.values,
            ds.x1.values,
            ds.x2.values,
            ds.p1.values,
            ds.p2.values,
            ds.valve.values,
            strict=True,
        )
    ]
    worst_c = len("-10.000 " * 10 + " " * 4 + "1\r\n")
    rows = [
        ("link device -> host (SAMPLE)", sample),
        ("link host -> device (COMMAND)", command),
        ("uno32 c board -> host (line, median)", int(np.median(c_line))),
        ("uno32 c board -> host (line, worst case)", worst_c),
        ("uno32 host -> board (float32 pair)", 8),
    ]
    print(f"wire budget at {BAUD} baud 8N1, {rate:g} Hz: {capacity:.0f} bytes per tick")
    print("| direction | bytes/tick | wire time | share of the tick |")
    print("|---|---|---|---|")
    for name, n in rows:
        t_ms = n * BITS_PER_BYTE / BAUD * 1e3
        print(f"| {name} | {n} | {t_ms:.3f} ms | {n / capacity * 100:.1f} % |")


if __name__ == "__main__":
    main()
