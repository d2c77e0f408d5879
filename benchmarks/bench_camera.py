"""Speed of the simulated camera and the video store at 640x480 (default CameraConfig).

Prints: render time per frame (wall-clock median and p99, CPU median), and per codec: encode
rate through the threaded VideoWriter (all frames queued at once; first write to the end of
close()), the caller's time per write() when frames come one at a time as in the control loop
(median and p99), decode rate, bytes per frame and the round-trip max error.

Run: python benchmarks/bench_camera.py [--frames N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from elps.acquisition.config import CameraConfig
from elps.acquisition.sim.camera import render_frame
from elps.video import CODECS, VideoWriter, load_frames


def bench_render(config: CameraConfig, n_frames: int) -> tuple[dict[str, float], np.ndarray]:
    """Wall-clock median and p99, and the median CPU time of this thread, ms per frame."""
    rng = np.random.default_rng(0)
    render_frame(700.0, 620.0, config=config, rng=rng)  # builds the cached static arrays
    wall = np.empty(n_frames)
    cpu = np.empty(n_frames)
    frames = np.empty((n_frames, config.height_px, config.width_px), np.uint8)
    for i in range(n_frames):
        t_s = i / config.fps
        outer_um = 700.0 + 60.0 * np.sin(2 * np.pi * t_s / 10.0)
        start, start_cpu = time.perf_counter(), time.thread_time()
        frames[i] = render_frame(outer_um, outer_um - 80.0, config=config, rng=rng, t_s=t_s)
        wall[i], cpu[i] = time.perf_counter() - start, time.thread_time() - start_cpu
    stats = {
        "median": float(np.median(wall) * 1e3),
        "p99": float(np.percentile(wall, 99) * 1e3),
        "cpu_median": float(np.median(cpu) * 1e3),
    }
    return stats, frames


def bench_paced_write(codec: str, frames: np.ndarray, fps: float) -> tuple[float, float]:
    """write() time (median, p99 in µs) when each frame is encoded before the next comes."""
    n, height, width = frames.shape
    times = np.empty(n)
    with tempfile.TemporaryDirectory() as tmp:
        with VideoWriter(tmp, fps, width, height, codec=codec) as writer:
            for i, frame in enumerate(frames):
                start = time.perf_counter()
                writer.write(frame)
                times[i] = time.perf_counter() - start
                while writer.frames_encoded <= i:
                    time.sleep(0.0005)
    return float(np.median(times) * 1e6), float(np.percentile(times, 99) * 1e6)


def bench_codec(codec: str, frames: np.ndarray, fps: float) -> dict[str, float]:
    n, height, width = frames.shape
    write_median_us, write_p99_us = bench_paced_write(codec, frames[:100], fps)
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        start = time.perf_counter()
        with VideoWriter(directory, fps, width, height, codec=codec, queue_frames=n) as writer:
            for frame in frames:
                writer.write(frame)
        encode_s = time.perf_counter() - start
        size = sum(p.stat().st_size for p in directory.glob("video_*.avi"))
        start = time.perf_counter()
        decoded = load_frames(directory)
        decode_s = time.perf_counter() - start
    return {
        "encode_fps": n / encode_s,
        "write_median_us": write_median_us,
        "write_p99_us": write_p99_us,
        "decode_fps": n / decode_s,
        "kB_per_frame": size / n / 1e3,
        "max_error": float(np.abs(decoded.astype(int) - frames).max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=600)
    args = parser.parse_args()
    config = CameraConfig()
    render, frames = bench_render(config, args.frames)
    print(f"render_frame {config.width_px}x{config.height_px}, {args.frames} frames (ms/frame)")
    print(
        f"  wall median {render['median']:.2f}, p99 {render['p99']:.2f};"
        f" CPU median {render['cpu_median']:.2f}"
    )
    print()
    header = ("codec", "encode fps", "write us", "p99 us", "decode fps", "kB/frame", "max err")
    print("{:<6} {:>10} {:>9} {:>8} {:>10} {:>9} {:>8}".format(*header))
    for codec in CODECS:
        r = bench_codec(codec, frames, config.fps)
        print(
            f"{codec:<6} {r['encode_fps']:>10.0f} {r['write_median_us']:>9.0f}"
            f" {r['write_p99_us']:>8.0f} {r['decode_fps']:>10.0f} {r['kB_per_frame']:>9.1f}"
            f" {r['max_error']:>8.0f}"
        )


if __name__ == "__main__":
    main()
