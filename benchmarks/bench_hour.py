"""A simulated hour with its video, acquired and then processed: the processing time.

Acquires ``--duration-s`` (default 3600) of the validation experiment on the simulated rig
with a 640x480, 30 fps camera (``--codec``, default the raw gray Y800; no-flow and flow
stages of 5 min in turn) and the leak resistance raised 4x (``--leak-factor``: with the
default leak an hour at Pavg 3 cmH2O takes 18 mm of plunger travel and stops at the stroke
interlock after about 45 min, see ``elps.acquisition.sim.rig.leak_travel_mm``), then runs
``elps.process_run`` on it (diameter tracked from the video, windows, fits, tables and NetCDF
written), each in a child process so that wall time and peak memory are its own. Prints the
acquisition and processing rows, the processing without the diameter (read, sync, flow, fits)
and, with ``--serial``, the processing with one tracking process for comparison.

    python benchmarks/bench_hour.py [--duration-s 3600] [--codec Y800] [--leak-factor 4]
                                    [--run RUN_DIR] [--serial] [--keep]

An hour of 640x480 video is about 33 GB in Y800 (20 GB in HuffYUV; the simulated noise
barely compresses): the run
goes to a temporary directory, removed afterwards unless ``--keep``; ``--run`` processes an
existing run instead of acquiring one.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).parent))
from _common import child, protocol_variant  # noqa: E402

from elps.acquisition.config import RigConfig  # noqa: E402
from elps.video import count_frames  # noqa: E402

STAGE_S = 300.0


def hour_protocol(duration_s: float, directory: Path, codec: str, leak_factor: float) -> Path:
    """The validation protocol with 5-min no-flow / flow stages in turn for ``duration_s``."""
    path = protocol_variant(
        "validation",
        directory,
        camera={"enabled": True, "width_px": 640, "height_px": 480, "codec": codec},
        rig={"leak_resistance_Pa_s_per_m3": leak_factor * RigConfig().leak_resistance_Pa_s_per_m3},
    )
    data = yaml.safe_load(path.read_text())
    stages, t = [], 0.0
    while t < duration_s - 1e-9:
        length = min(STAGE_S, duration_s - t)
        flow = len(stages) % 2 == 1
        stages.append(
            {
                "name": f"{'flow' if flow else 'no_flow'}_{len(stages) // 2 + 1}",
                "duration_s": length,
                "dP": 1 if flow else 0,
                "Pavg": 3,
            }
        )
        t += length
    data["stages"] = stages
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def process_code(run: Path, **kwargs: object) -> str:
    args = ", ".join(f"{k}={v!r}" for k, v in kwargs.items())
    return (
        "from elps.processing.pipeline import process_run\n"
        f"r = process_run({str(run)!r}, progress=False, {args})\n"
        "print(len(r.frames), len(r.ticks), len(r.windows))\n"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=3600.0)
    parser.add_argument("--codec", default="Y800", help="camera codec (elps.video.CODECS)")
    parser.add_argument("--leak-factor", type=float, default=4.0, help="leak resistance x")
    parser.add_argument("--run", type=Path, default=None, help="process this run instead")
    parser.add_argument("--serial", action="store_true", help="also track with one process")
    parser.add_argument("--keep", action="store_true", help="keep the acquired run")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="elps-bench-hour-"))
    print("| step | wall s | peak RSS MiB | rate | notes |")
    print("|---|---|---|---|---|")
    try:
        run = args.run
        if run is None:
            run = tmp / "run"
            protocol = hour_protocol(args.duration_s, tmp, args.codec, args.leak_factor)
            wall, rss, _ = child(
                "from elps.cli import acquire_main\n"
                f"acquire_main([{str(protocol)!r}, '--out', {str(run)!r}, '--quiet'])\n"
            )
            size = sum(p.stat().st_size for p in (run / "camera").glob("video_*")) / 1e9
            print(
                f"| acquire {args.duration_s:.0f} s, 640x480 {args.codec} camera | {wall:.0f} | "
                f"{rss:.0f} | {args.duration_s / wall:.1f}x real time | video {size:.1f} GB |",
                flush=True,
            )
        frames = count_frames(run / "camera")
        cases = [("process (video diameter, written)", {})]
        if args.serial:
            cases.append(("process, one tracking process", {"tracker": {"workers": 1}}))
        cases.append(("process without the diameter", {"diameter": "none", "write": False}))
        for label, kwargs in cases:
            wall, rss, out = child(process_code(run, **kwargs))
            n_frames, n_ticks, n_windows = (int(v) for v in out.split())
            rate = f"{frames / wall:.0f} frames/s" if "diameter" not in kwargs else "-"
            print(
                f"| {label} | {wall:.1f} | {rss:.0f} | {rate} | {frames} frames, "
                f"{n_ticks} ticks, {n_windows} windows |",
                flush=True,
            )
    finally:
        if args.keep and args.run is None:
            print(f"\nrun kept: {tmp / 'run'}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
