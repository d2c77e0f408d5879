"""Simulation speed and memory.

Real-time factor (simulated seconds per wall second) of a full acquisition (rig, vessel,
controller, run-dir writing) without the camera and with the default 640x480 camera, and
the peak resident memory of a run as long as ``--hour-s`` (default: one simulated hour,
without camera; the writer streams to disk, so memory does not grow with duration).

    python benchmarks/bench_sim.py [--camera-s 60] [--hour-s 3600]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).parent))
from _common import child, protocol_variant  # noqa: E402


def run(path: Path) -> tuple[float, float, int]:
    """Acquire in a child process; returns (wall s, peak RSS MiB, video bytes)."""
    out = Path(tempfile.mkdtemp(prefix="elps-bench-sim-")) / "run"
    wall, rss, _ = child(
        "from elps.cli import acquire_main\n"
        f"acquire_main([{str(path)!r}, '--out', {str(out)!r}, '--quiet'])\n"
    )
    video = sum(p.stat().st_size for p in (out / "camera").glob("video_*"))
    return wall, rss, video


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
    args = parser.parse_args()
    print("| case | simulated s | wall s | real-time factor | peak RSS MiB | video MB/min |")
    print("|---|---|---|---|---|---|")
    cases = [
        ("no camera", args.plain_s, False, "Y800"),
        ("camera 640x480 Y800 (default)", args.camera_s, True, "Y800"),
        ("camera 640x480 HFYU", args.camera_s, True, "HFYU"),
        ("camera 640x480 FFV1", args.camera_s, True, "FFV1"),
        ("no camera, long run", args.hour_s, False, "Y800"),
    ]
    for label, seconds, camera, codec in cases:
        wall, rss, video = run(constant_protocol(seconds, camera, codec))
        print(
            f"| {label} | {seconds:.0f} | {wall:.1f} | {seconds / wall:.1f}x | {rss:.0f} | "
            f"{video / 1e6 / seconds * 60:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
