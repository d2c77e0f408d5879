"""Simulation speed and memory.

Real-time factor (simulated seconds per wall second) of a full acquisition (rig, vessel,
controller, run-dir writing) without the camera and with the default 640x480 camera, and
the peak resident memory of a run as long as ``--hour-s`` (default: one simulated hour,
without camera; the writer streams to disk, so memory does not grow with duration).
Each case runs in a fresh interpreter (start-up included) ``--repeat`` times; the table
shows the fastest, by wall time and by the child's CPU time (user + system), which depends
less on what else loads the machine.

    python benchmarks/bench_sim.py [--camera-s 60] [--hour-s 3600] [--cases plain,hour]
        [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).parent))
from _common import child, protocol_variant  # noqa: E402


def run(path: Path) -> tuple[float, float, float, int]:
    """Acquire in a child process; returns (wall s, CPU s, peak RSS MiB, video bytes)."""
    out = Path(tempfile.mkdtemp(prefix="elps-bench-sim-")) / "run"
    wall, rss, cpu = child(
        "from elps.cli import acquire_main\n"
        f"acquire_main([{str(path)!r}, '--out', {str(out)!r}, '--quiet'])\n"
        "import resource\n"
        "usage = resource.getrusage(resource.RUSAGE_SELF)\n"
        "print(usage.ru_utime + usage.ru_stime)\n"
    )
    video = sum(p.stat().st_size for p in (out / "camera").glob("video_*"))
    return wall, float(cpu), rss, video


def constant_protocol(duration_s: float, camera: bool, codec: str = "Y800") -> Path:
    path = protocol_variant("validation", camera={"enabled": camera, "codec": codec})
    data = yaml.safe_load(path.read_text())
    data["stages"] = [{"name": "flow", "duration_s": duration_s, "dP": 1, "Pavg": 3}]
    path.write_text(yaml.safe_dump(data))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plain-s", type=float, default=300.0)
    parser.add_argument("--camera-s", type=float, default=60.0)
    parser.add_argument("--hour-s", type=float, default=3600.0)
    cases = {
        "plain": ("no camera", "plain_s", False, "Y800"),
        "y800": ("camera 640x480 Y800 (default)", "camera_s", True, "Y800"),
        "hfyu": ("camera 640x480 HFYU", "camera_s", True, "HFYU"),
        "ffv1": ("camera 640x480 FFV1", "camera_s", True, "FFV1"),
        "hour": ("no camera, long run", "hour_s", False, "Y800"),
    }
    parser.add_argument(
        "--cases", default=",".join(cases), help=f"comma-separated, of {', '.join(cases)}"
    )
    parser.add_argument("--repeat", type=int, default=1, help="runs per case; the best is shown")
    args = parser.parse_args()
    chosen = args.cases.split(",")
    unknown = sorted(set(chosen) - set(cases))
    if unknown or args.repeat < 1:
        parser.error(f"--cases: unknown {unknown}" if unknown else "--repeat: expected >= 1")
    print(
        "| case | simulated s | wall s | real-time factor | CPU s | CPU real-time factor "
        "| peak RSS MiB | video MB/min |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for key in chosen:
        label, seconds_arg, camera, codec = cases[key]
        seconds = getattr(args, seconds_arg)
        path = constant_protocol(seconds, camera, codec)
        runs = [run(path) for _ in range(args.repeat)]
        wall, cpu = min(r[0] for r in runs), min(r[1] for r in runs)
        rss, video = max(r[2] for r in runs), runs[0][3]
        print(
            f"| {label} | {seconds:.0f} | {wall:.1f} | {seconds / wall:.1f}x | {cpu:.1f} | "
            f"{seconds / cpu:.1f}x | {rss:.0f} | {video / 1e6 / seconds * 60:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
