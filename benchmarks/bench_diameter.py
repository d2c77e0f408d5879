"""Diameter tracking (elps.processing.diameter): speed, accuracy on simulated frames, hard
synthetic frames, and the real artery video against VasoTracker 2.

Prints four tables:

1. speed: in-memory tracking of 640x480 simulated frames (default settings), and decoding
   separately (a HuffYUV camera folder written by elps.video; the real multi-page TIFF), in
   frames per wall-clock second and per CPU second of the process (best of a few runs; on a
   shared machine the CPU rate moves less with other load);
2. accuracy on simulated frames (elps.acquisition.camera.render_frame, known diameters)
   across noise, blur and drift levels (the drift's full +-amplitude swept): outer / inner
   RMS error, bias and worst error, pixels;
3. hard synthetic frames: render_frame output with a dissection pin lying near the wall,
   air bubbles on and inside the wall, and focus drift (extra blur rising over the sequence),
   each alone and all together: outer / inner RMS error, pixels, and speed;
4. the real artery video (../shared/data/vasotracker_artery, or $ELPS_SHARED_DATA) against
   VasoTracker 2's own output on the same frames: median outer / inner diameter, the
   constriction's timing and depth, the inner diameter at full constriction.

Run: python benchmarks/bench_diameter.py [--frames N]

The artefact functions (``add_pin``, ``add_bubbles``, ``defocus``, ``hard_frames``) post-process
render_frame output; tests/processing/test_diameter.py uses them too.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from elps.acquisition.camera import edge_positions_px, render_frame
from elps.acquisition.config import CameraConfig
from elps.processing.diameter import read_chunks, track_frames, track_video
from elps.video import VideoWriter

ARTERY_UM_PER_PX = 1 / 0.93
"""Calibration stored with the real artery frames (0.93 px per µm)."""


def shared_data_dir() -> Path:
    """../shared/data beside the repository, or $ELPS_SHARED_DATA."""
    env = os.environ.get("ELPS_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def sequence(
    n_frames: int, config: CameraConfig, seed: int = 0, frame_interval_s: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``n_frames`` frames of a vessel of random outer diameter (300-640 µm) and wall
    (20-60 µm), the drift running at ``frame_interval_s`` per frame.

    Returns (frames (n, h, w) uint8, outer_px (n,), inner_px (n,), true edges (n, 4) px).
    """
    rng = np.random.default_rng(seed)
    outer_um = rng.uniform(300.0, 640.0, n_frames)
    inner_um = outer_um - 2 * rng.uniform(20.0, 60.0, n_frames)
    t_s = np.arange(n_frames) * frame_interval_s
    frames = np.stack(
        [
            render_frame(o, i, config=config, rng=rng, t_s=t)
            for o, i, t in zip(outer_um, inner_um, t_s, strict=True)
        ]
    )
    edges = np.array(
        [
            edge_positions_px(o, i, config=config, t_s=t)
            for o, i, t in zip(outer_um, inner_um, t_s, strict=True)
        ]
    )
    return frames, outer_um / config.um_per_px, inner_um / config.um_per_px, edges


def _across(frame: np.ndarray, horizontal: bool) -> np.ndarray:
    """View of a frame with the vessel axis along columns (rows across the vessel)."""
    return frame if horizontal else frame.T


def add_pin(
    frame: np.ndarray,
    edges_px: tuple[float, float, float, float],
    horizontal: bool,
    gap_px: float = 6.0,
    angle_deg: float = 12.0,
    tip_along: float = 0.45,
    width_px: int = 9,
    transmission: float = 0.2,
) -> np.ndarray:
    """A dark straight dissection pin whose tip lies ``gap_px`` outside the low outer wall,
    at ``tip_along`` of the frame's length, running away from the wall at ``angle_deg`` to
    the vessel axis towards the frame's start (so it lies near the wall over many lines)."""
    image = _across(frame, horizontal).astype(np.float32)
    tip_row = edges_px[0] - gap_px - width_px / 2
    tip_col = tip_along * image.shape[1]
    length = 2 * max(image.shape)
    angle = np.radians(angle_deg)
    end = (tip_col - length * np.cos(angle), tip_row - length * np.sin(angle))
    mask = np.zeros(image.shape, np.float32)
    shift = 4  # cv2 fixed-point sub-pixel bits
    pt = (int(round(tip_col * 2**shift)), int(round(tip_row * 2**shift)))
    pe = (int(round(end[0] * 2**shift)), int(round(end[1] * 2**shift)))
    cv2.line(mask, pt, pe, 1.0, thickness=width_px, lineType=cv2.LINE_AA, shift=shift)
    image *= 1 - (1 - transmission) * cv2.GaussianBlur(mask, (0, 0), 1.0)
    out = np.clip(image + 0.5, 0, 255).astype(np.uint8)
    return out if horizontal else np.ascontiguousarray(out.T)


def add_bubbles(
    frame: np.ndarray,
    edges_px: tuple[float, float, float, float],
    horizontal: bool,
    rng: np.random.Generator,
    n_bubbles: int = 4,
    radius_px: tuple[float, float] = (5.0, 14.0),
) -> np.ndarray:
    """Air bubbles: dark rings with a bright centre, half of them sitting on the outside of an
    outer wall, half inside the lumen against an inner wall."""
    image = _across(frame, horizontal).astype(np.float32)
    ring = np.zeros(image.shape, np.float32)
    glint = np.zeros(image.shape, np.float32)
    for k in range(n_bubbles):
        radius = rng.uniform(*radius_px)
        col = rng.uniform(0.05, 0.95) * image.shape[1]
        low = k % 2 == 0
        if k % 4 < 2:  # on the outside of an outer wall
            row = edges_px[0] - radius if low else edges_px[3] + radius
        else:  # in the lumen, against an inner wall
            row = edges_px[1] + radius if low else edges_px[2] - radius
        centre = (int(round(col * 16)), int(round(row * 16)))
        cv2.circle(ring, centre, int(round(radius * 16)), 1.0, 2, cv2.LINE_AA, shift=4)
        cv2.circle(glint, centre, int(round(radius * 8)), 1.0, -1, cv2.LINE_AA, shift=4)
    image *= 1 - 0.6 * ring
    image += 25.0 * glint
    out = np.clip(image + 0.5, 0, 255).astype(np.uint8)
    return out if horizontal else np.ascontiguousarray(out.T)


def defocus(frame: np.ndarray, sigma_px: float) -> np.ndarray:
    """Focus drift: extra Gaussian blur of ``sigma_px`` (the walls stay where they are)."""
    if sigma_px <= 0:
        return frame
    return cv2.GaussianBlur(frame, (0, 0), sigma_px)


def hard_frames(
    n_frames: int,
    config: CameraConfig,
    seed: int = 0,
    pin: bool = True,
    bubbles: bool = True,
    focus_drift_px: float = 3.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sequence (see :func:`sequence`) with a pin near the wall, bubbles and focus drift
    (extra blur rising linearly from 0 to ``focus_drift_px`` over the sequence).

    Returns (frames, outer_px, inner_px)."""
    frames, outer_px, inner_px, edges = sequence(n_frames, config, seed)
    rng = np.random.default_rng(seed + 1)
    horizontal = config.vessel_axis == "horizontal"
    blur = np.linspace(0.0, focus_drift_px, n_frames)
    out = np.empty_like(frames)
    for k, frame in enumerate(frames):
        if pin:
            frame = add_pin(frame, edges[k], horizontal)
        if bubbles:
            frame = add_bubbles(frame, edges[k], horizontal, rng)
        out[k] = defocus(frame, blur[k])
    return out, outer_px, inner_px


def _errors(table: pd.DataFrame, outer_px: np.ndarray, inner_px: np.ndarray) -> dict:
    eo = table["outer_diameter"].to_numpy() - outer_px
    ei = table["inner_diameter"].to_numpy() - inner_px
    return {
        "outer_rms_px": float(np.sqrt(np.nanmean(eo**2))),
        "outer_bias_px": float(np.nanmean(eo)),
        "outer_max_px": float(np.nanmax(np.abs(eo))),
        "inner_rms_px": float(np.sqrt(np.nanmean(ei**2))),
        "inner_bias_px": float(np.nanmean(ei)),
        "tracked": f"{int(np.isfinite(eo).sum())}/{eo.size}",
        "confidence_min": float(table["confidence"].min()),
    }


def _best_rate(run, n_frames: int, repeats: int = 5) -> tuple[float, float]:
    """(frames per wall-clock second, frames per CPU second of all the process's threads),
    best of ``repeats`` runs: on a shared machine that is the run least slowed by others."""
    wall = cpu = np.inf
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        run()
        wall = min(wall, time.perf_counter() - start)
        cpu = min(cpu, time.process_time() - start_cpu)
    return n_frames / wall, n_frames / cpu


def bench_speed(n_frames: int) -> pd.DataFrame:
    config = CameraConfig()
    frames, *_ = sequence(n_frames, config)
    track_frames(frames[:8])
    rows = []
    for axis, stack in (("horizontal", frames), ("vertical", np.ascontiguousarray(frames.mT))):
        wall, cpu = _best_rate(lambda s=stack: track_frames(s), n_frames)
        rows.append((f"track in memory, {axis} vessel, 24 lines", wall, cpu))
    with tempfile.TemporaryDirectory() as tmp:
        camera = Path(tmp) / "camera"
        with VideoWriter(camera, config.fps, config.width_px, config.height_px) as writer:
            for frame in frames:
                while writer.write(frame) is None:
                    time.sleep(0.001)
        decode = _best_rate(lambda: sum(len(c) for c in read_chunks(camera)), n_frames, 2)
        rows.append(("decode HuffYUV camera folder (elps.video)", *decode))
        both = _best_rate(lambda: track_video(camera, progress=False), n_frames, 2)
        rows.append(("track_video on it (decode + track)", *both))
    tif = shared_data_dir() / "vasotracker_artery" / "artery_every5th.tif"
    if tif.exists():
        decode = _best_rate(lambda: sum(len(c) for c in read_chunks(tif)), 120, 2)
        rows.append(("decode real multi-page TIFF, 512x640", *decode))
    columns = ["what", "frames_per_s", "frames_per_cpu_s"]
    return pd.DataFrame(rows, columns=columns).set_index("what")


ACCURACY_CASES = {
    "default (noise 3, blur 1, drift 3 um/min)": {},
    "noise 0": {"noise_sigma": 0.0},
    "noise 10": {"noise_sigma": 10.0},
    "noise 20": {"noise_sigma": 20.0},
    "blur 0": {"blur_sigma_px": 0.0},
    "blur 2.5": {"blur_sigma_px": 2.5},
    "blur 4": {"blur_sigma_px": 4.0},
    "drift 30 um/min": {"drift_um_per_min": 30.0},
    "drift 60 um/min": {"drift_um_per_min": 60.0},
    "vertical vessel": {"vessel_axis": "vertical"},
    "illumination gradient 0.5": {"illumination_gradient": 0.5},
    "no lumen texture": {"lumen_texture": 0.0},
    "noise 10, blur 2.5, drift 60": {
        "noise_sigma": 10.0,
        "blur_sigma_px": 2.5,
        "drift_um_per_min": 60.0,
    },
}


def bench_accuracy(n_frames: int) -> pd.DataFrame:
    rows = {}
    for name, overrides in ACCURACY_CASES.items():
        config = CameraConfig(**overrides)
        # 10 s between frames: 60 frames sweep the drift's whole 600 s period.
        frames, outer_px, inner_px, _ = sequence(n_frames, config, seed=1, frame_interval_s=10.0)
        rows[name] = _errors(track_frames(frames), outer_px, inner_px)
    return pd.DataFrame(rows).T


def bench_hard(n_frames: int) -> pd.DataFrame:
    config = CameraConfig()
    cases = {
        "pin near the wall": {"bubbles": False, "focus_drift_px": 0.0},
        "bubbles": {"pin": False, "focus_drift_px": 0.0},
        "focus drift 0-3 px": {"pin": False, "bubbles": False},
        "all three": {},
        "all three, vertical": {"vertical": True},
    }
    rows = {}
    for name, options in cases.items():
        cfg = CameraConfig(vessel_axis="vertical") if options.pop("vertical", False) else config
        frames, outer_px, inner_px = hard_frames(n_frames, cfg, seed=2, **options)
        wall, cpu = _best_rate(lambda f=frames: track_frames(f), n_frames, 3)
        errors = _errors(track_frames(frames), outer_px, inner_px)
        rows[name] = {**errors, "frames_per_s": wall, "frames_per_cpu_s": cpu}
    return pd.DataFrame(rows).T


def bench_real() -> pd.DataFrame | None:
    folder = shared_data_dir() / "vasotracker_artery"
    tif = folder / "artery_every5th.tif"
    csv = folder / "vasotracker2_output_every5th.csv"
    if not (tif.exists() and csv.exists()):
        return None
    ours = track_video(tif, progress=False)
    theirs = pd.read_csv(csv)

    def summary(outer: np.ndarray, inner: np.ndarray) -> dict:
        first = float(np.nanmedian(outer[:10]))
        low = int(np.nanargmin(outer))
        trough = int(pd.Series(outer).rolling(5, center=True).median().idxmin())
        return {
            "median_outer_px": float(np.nanmedian(outer)),
            "median_inner_px": float(np.nanmedian(inner)),
            "first_10_outer_px": first,
            "min_outer_px": float(outer[low]),
            "min_at_index": low,
            "trough_at_index (5-frame median)": trough,
            "min/first": float(outer[low]) / first,
            "inner_at_min_px": float(inner[low]),
            "frames_tracked": f"{int(np.isfinite(outer).sum())}/{outer.size}",
            "inner_tracked": f"{int(np.isfinite(inner).sum())}/{inner.size}",
        }

    table = pd.DataFrame(
        {
            "ELPS": summary(ours["outer_diameter"].to_numpy(), ours["inner_diameter"].to_numpy()),
            "VasoTracker 2": summary(
                theirs["avg_outer_diam_px"].to_numpy(), theirs["avg_inner_diam_px"].to_numpy()
            ),
        }
    )
    table["ELPS / VT"] = [
        (a / b if isinstance(a, float) and isinstance(b, float) else "")
        for a, b in zip(table["ELPS"], table["VasoTracker 2"], strict=True)
    ]
    correlation = np.corrcoef(ours["outer_diameter"], theirs["avg_outer_diam_px"])[0, 1]
    table.loc["outer correlation ELPS~VT", "ELPS"] = correlation
    table.loc["min inner confidence", "ELPS"] = float(ours["inner_confidence"].min())
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="frames per speed test")
    args = parser.parse_args()
    pd.set_option("display.width", 200)
    pd.set_option("display.max_columns", None)
    pd.set_option("display.float_format", lambda v: f"{v:.3f}")
    print("1. Speed (2-core machine)\n", bench_speed(args.frames), "\n", sep="")
    print("2. Accuracy on simulated frames, pixels\n", bench_accuracy(60), "\n", sep="")
    print("3. Hard synthetic frames, pixels\n", bench_hard(60), "\n", sep="")
    real = bench_real()
    if real is None:
        print("4. Real artery video: data not found (set ELPS_SHARED_DATA)")
    else:
        print("4. Real artery video vs VasoTracker 2, pixels\n", real, sep="")


if __name__ == "__main__":
    main()
