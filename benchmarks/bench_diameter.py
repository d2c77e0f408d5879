"""Diameter tracking (elps.processing.diameter): speed, accuracy on simulated frames, hard
synthetic frames, the real artery video against VasoTracker 2, and VasoTracker's edge rule.

Prints five tables:

1. speed: in-memory tracking of 640x480 simulated frames (default settings), and decoding
   separately (a HuffYUV camera folder written by elps.video; the real multi-page TIFF), in
   frames per wall-clock second and per CPU second of the process (best of a few runs; on a
   shared machine the CPU rate moves less with other load);
2. accuracy on simulated frames (elps.acquisition.sim.camera.render_frame, known diameters)
   across noise, blur and drift levels (the drift's full +-amplitude swept): outer / inner
   RMS error, bias and worst error, pixels, and the outer RMS error if the layers that
   :func:`outer_layer` (wrongly) finds on these frames were counted in;
3. hard synthetic frames: render_frame output with a dissection pin lying near the wall,
   air bubbles on and inside the wall, and focus drift (extra blur rising over the sequence),
   each alone and all together: outer / inner RMS error, pixels, and speed;
4. the real artery video (../shared/data/vasotracker_artery, or $ELPS_SHARED_DATA) against
   VasoTracker 2's own output on the same frames: median outer / inner diameter, the
   constriction's timing and depth, the inner diameter at full constriction; VasoTracker's
   edge rule (:func:`vasotracker_rule`) rerun on the frames with its default and with a
   narrow boxcar; the faint layer outside the outer edges (:func:`outer_layer`) on the real
   and on simulated frames, and the real outer diameter if that layer were counted in;
5. VasoTracker's edge rule on simulated frames (known diameters), against its boxcar width.

Run: python benchmarks/bench_diameter.py [--frames N]

The artefact functions (``add_pin``, ``add_bubbles``, ``add_outer_layer``, ``defocus``,
``hard_frames``) post-process render_frame output; tests/processing/test_diameter.py and
figure_diameter_overlay.py use them and the two analysis functions (``vasotracker_rule``,
``outer_layer``) too.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import scenes  # benchmarks/scenes.py: the distractor family
from scipy.ndimage import gaussian_filter1d, uniform_filter1d

from elps.acquisition.config import CameraConfig
from elps.acquisition.sim.camera import edge_positions_px, render_frame
from elps.processing.diameter import (
    LineEdges,
    detect_edges,
    read_chunks,
    track_frames,
    track_video,
)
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


def _frame(image: np.ndarray, horizontal: bool) -> np.ndarray:
    """The inverse of :func:`_across` for a float image: a uint8 frame (rounded, clipped)."""
    out = np.clip(image + 0.5, 0, 255).astype(np.uint8)
    return out if horizontal else np.ascontiguousarray(out.T)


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
    return _frame(image, horizontal)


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
    return _frame(image, horizontal)


def add_outer_layer(
    frame: np.ndarray,
    edges_px: tuple[float, float, float, float],
    horizontal: bool,
    width_px: float = 4.0,
    transmission: float = 0.9,
    blur_px: float = 1.0,
) -> np.ndarray:
    """A faint tissue layer (an adventitia) ``width_px`` wide, of ``transmission``, lying
    outside both outer walls, blurred by ``blur_px``; the walls themselves stay put."""
    image = _across(frame, horizontal).astype(np.float32)
    low, high = edges_px[0], edges_px[3]
    top = np.arange(image.shape[0], dtype=np.float64)  # pixel i spans [i, i + 1)
    cover = np.clip(np.minimum(top + 1, low) - np.maximum(top, low - width_px), 0, 1)
    cover += np.clip(np.minimum(top + 1, high + width_px) - np.maximum(top, high), 0, 1)
    cover = gaussian_filter1d(cover, blur_px) if blur_px > 0 else cover
    image *= (1 - (1 - transmission) * cover).astype(np.float32)[:, None]
    return _frame(image, horizontal)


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


VASOTRACKER_SMOOTH_PX = 21
"""VasoTracker 2's default boxcar width (its settings.toml: smooth 21, integration 20 rows,
10 lines, outlier threshold 5.5): the settings behind vasotracker2_output_every5th.csv."""


def vasotracker_rule(
    frames: np.ndarray,
    smooth_px: int = VASOTRACKER_SMOOTH_PX,
    n_lines: int = 10,
    rows_averaged: int = 20,
    outlier_z: float = 5.5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """VasoTracker 2's bright-field outer edges, rewritten from its description so that the
    comparison can be rerun on any frames, simulated ones with known diameters included.

    ``frames`` (n, h, w) uint8 hold a vertical vessel. ``n_lines`` rows, h / (n_lines + 1)
    apart, each the mean of ``rows_averaged`` rows, are smoothed by a ``smooth_px`` boxcar and
    differenced (forward), and the difference is smoothed by two more boxcars. The low outer
    edge is the most negative difference in the profile's first half, the high one the most
    positive difference beyond a tenth of the rest. Lines whose diameter has a modified
    z-score (0.6745 |d - median| / MAD) above ``outlier_z`` are dropped, the others averaged.

    Returns (scan rows (L,), edges (n, L, 2) in continuous pixel coordinates, mean outer
    diameter (n,) px).
    """
    spacing = int(frames.shape[1] / (n_lines + 1))
    rows = spacing + spacing * np.arange(n_lines)
    half = rows_averaged // 2
    profiles = np.stack([frames[:, r - half : r + half].mean(axis=1) for r in rows], axis=1)
    smooth = uniform_filter1d(profiles, smooth_px, axis=-1, mode="nearest")
    slope = np.diff(smooth, axis=-1)
    for _ in range(2):
        slope = uniform_filter1d(slope, smooth_px, axis=-1, mode="nearest")
    n_slope = slope.shape[-1]
    low = np.argmin(slope[..., : profiles.shape[-1] // 2], axis=-1)
    beyond = np.arange(n_slope) >= (low + (n_slope - low) // 10)[..., None]
    high = np.argmax(np.where(beyond, slope, -np.inf), axis=-1)
    edges = np.stack([low, high], axis=-1) + 1.0  # slope[i] lies between samples i and i + 1
    diameter = edges[..., 1] - edges[..., 0]
    deviation = np.abs(diameter - np.median(diameter, axis=1, keepdims=True))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = 0.6745 * deviation / np.median(deviation, axis=1, keepdims=True)
    keep = ~(z > outlier_z)
    mean = np.where(keep, diameter, 0.0).sum(axis=1) / keep.sum(axis=1)
    return rows, edges, mean


LAYER_OFFSETS_PX = np.arange(-1.0, 13.0)
"""Where :func:`outer_layer` samples each line's edge lobe: px outside the outer edge."""
_LAYER_SIGMAS_PX = np.arange(0.8, 6.01, 0.1)
_LAYER_WIDTHS_PX = np.arange(0.0, 10.01, 0.25)


@dataclass(frozen=True)
class OuterLayer:
    """A faint tissue layer outside the outer edges, per wall (2: low, high) and frame (n).

    ``contrast_ratio``: the layer's contrast over the wall step's (the two lobes' amplitude
    ratio); ``width_px``: from the tracker's outer edge out to the layer's own edge;
    ``blur_sigma_px``: width of the fitted lobes (the image blur and the derivative filter);
    ``fit_gain``: 1 - SSE(edge and layer) / SSE(edge alone); ``found``: the layer is there
    and resolved (contrast ratio, width in blur sigmas and fit gain above the thresholds).
    """

    contrast_ratio: np.ndarray
    width_px: np.ndarray
    blur_sigma_px: np.ndarray
    fit_gain: np.ndarray
    found: np.ndarray


def _band_profiles(frames: np.ndarray, edges: LineEdges) -> np.ndarray:
    """(n, L, X) float: the scan lines of ``edges``, each band averaged along the vessel."""
    g = edges.geometry
    c0, c1, b = g.cross_start_px, g.cross_stop_px, g.band_px
    if g.axis == "vertical":
        bands = [frames[:, s : s + b, c0:c1].mean(axis=1) for s in g.line_start_px]
    else:
        bands = [frames[:, c0:c1, s : s + b].mean(axis=2) for s in g.line_start_px]
    return np.stack(bands, axis=1)


def _nanmedian_lines(values: np.ndarray) -> np.ndarray:
    """Median over axis 1 of (n, L, T) ``values`` ignoring NaN; NaN where a frame has none."""
    out = np.full((values.shape[0], values.shape[2]), np.nan)
    some = np.isfinite(values).any(axis=(1, 2))
    out[some] = np.nanmedian(values[some], axis=1)
    return out


def _two_lobe_fit(lobe: np.ndarray) -> tuple[np.ndarray, ...]:
    """Least-squares fits of pooled edge lobes ``lobe`` (m, T) sampled at LAYER_OFFSETS_PX:
    one Gaussian lobe at 0 of width sigma, and that plus a second lobe of the same width at
    w (grid search over sigma and w, amplitudes by linear least squares).
    Returns (amplitude ratio, w, sigma, SSE two lobes, SSE one lobe), each (m,)."""
    t, sig, wid = LAYER_OFFSETS_PX, _LAYER_SIGMAS_PX, _LAYER_WIDTHS_PX
    main = np.exp(-(t**2) / (2 * sig[:, None] ** 2))  # (S, T)
    layer = np.exp(-((t - wid[:, None]) ** 2)[None] / (2 * sig[:, None, None] ** 2))  # (S, W, T)
    b_main = lobe @ main.T  # (m, S)
    a_mm = (main**2).sum(axis=1)
    sse_one = ((lobe**2).sum(axis=1)[:, None] - b_main**2 / a_mm).min(axis=1)
    b_layer = np.einsum("mt,swt->msw", lobe, layer)
    a_ll, a_ml = (layer**2).sum(axis=-1), (main[:, None] * layer).sum(axis=-1)
    det = a_mm[:, None] * a_ll - a_ml**2
    with np.errstate(divide="ignore", invalid="ignore"):
        amp_main = (a_ll * b_main[..., None] - a_ml * b_layer) / det
        amp_layer = (a_mm[:, None] * b_layer - a_ml * b_main[..., None]) / det
        sse = (lobe**2).sum(axis=1)[:, None, None] - amp_main * b_main[..., None]
        sse -= amp_layer * b_layer
    sse = np.where(np.isfinite(sse) & (amp_layer > 0) & (amp_main > 0), sse, np.inf)
    best = sse.reshape(len(lobe), -1).argmin(axis=1)
    i, j = np.unravel_index(best, sse.shape[1:])
    m = np.arange(len(lobe))
    ratio = amp_layer[m, i, j] / amp_main[m, i, j]
    return ratio, wid[j], sig[i], sse[m, i, j], sse_one


def outer_layer(
    frames: np.ndarray,
    edges: LineEdges,
    edge_sigma_px: float = 1.5,
    min_contrast_ratio: float = 0.08,
    min_width_sigmas: float = 1.5,
    min_fit_gain: float = 0.5,
) -> OuterLayer:
    """Is there fainter tissue outside the tracker's outer edges (an adventitia), and where
    does it end? Per frame and wall, from the edge lobes of all scan lines.

    On each scan line of ``edges`` (:func:`detect_edges` on ``frames``), the profile's
    Gaussian derivative (``edge_sigma_px``) is sampled at LAYER_OFFSETS_PX outside the outer
    edge and divided by its value at the edge; the median over the lines is the wall's lobe.
    A sharp boundary blurred by any amount gives one Gaussian lobe centred on the edge; a
    fainter layer outside it adds a second lobe, centred on the layer's own edge. Both are
    fitted (:func:`_two_lobe_fit`); the layer counts as found where its contrast ratio is at
    least ``min_contrast_ratio``, its width at least ``min_width_sigmas`` lobe widths (a
    narrower one is not resolved from the edge's own blur) and the second lobe removes at least
    ``min_fit_gain`` of the one-lobe misfit.
    """
    profiles = _band_profiles(frames, edges)
    n, _, width = profiles.shape
    slope = gaussian_filter1d(profiles, edge_sigma_px, axis=-1, order=1, mode="nearest")
    sample = edges.geometry.cross_start_px + 0.5  # image position of sample 0's centre
    reach = LAYER_OFFSETS_PX.max() + 1
    at_zero = int(np.flatnonzero(LAYER_OFFSETS_PX == 0)[0])
    lobes = []
    for wall, position in enumerate((edges.outer_low_px, edges.outer_high_px)):
        # u: sample index running inwards from the outside of this wall.
        if wall == 0:
            falling, edge = -slope, position - sample
        else:
            falling, edge = slope[..., ::-1], width - 1 - (position - sample)
        ok = np.isfinite(edge) & (np.nan_to_num(edge) > reach) & (np.nan_to_num(edge) < width - 3)
        at = np.where(ok, edge, reach + 1)[..., None] - LAYER_OFFSETS_PX
        i = np.floor(at).astype(np.intp)
        frac = at - i
        lo, hi = (np.take_along_axis(falling, i + k, axis=-1) for k in (0, 1))
        value = lo + frac * (hi - lo)
        with np.errstate(divide="ignore", invalid="ignore"):
            normalised = np.where(ok[..., None], value / value[..., [at_zero]], np.nan)
        lobes.append(_nanmedian_lines(normalised))
    lobe = np.stack(lobes).reshape(2 * n, -1)
    usable = np.isfinite(lobe).all(axis=1)
    fitted = _two_lobe_fit(np.where(usable[:, None], lobe, 0.0))
    ratio, layer_w, sigma, sse_two, sse_one = (
        np.where(usable, v, np.nan).reshape(2, n) for v in fitted
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = 1 - sse_two / sse_one
    found = (
        (ratio >= min_contrast_ratio)
        & (layer_w >= min_width_sigmas * sigma)
        & (gain >= min_fit_gain)
    )
    return OuterLayer(ratio, layer_w, sigma, gain, found)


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


def _cpu_s() -> float:
    """CPU seconds of this process's threads and of its children that have ended."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _best_rate(run, n_frames: int, repeats: int = 5) -> tuple[float, float]:
    """(frames per wall-clock second, frames per CPU second of all the process's threads and
    worker processes), best of ``repeats`` runs: on a shared machine that is the run least
    slowed by others."""
    wall = cpu = np.inf
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), _cpu_s()
        run()
        wall = min(wall, time.perf_counter() - start)
        cpu = min(cpu, _cpu_s() - start_cpu)
    return n_frames / wall, n_frames / cpu


def bench_speed(n_frames: int) -> pd.DataFrame:
    config = CameraConfig()
    frames, *_ = sequence(n_frames, config)
    track_frames(frames[:8])
    rows = []
    for axis, stack in (("horizontal", frames), ("vertical", np.ascontiguousarray(frames.mT))):
        wall, cpu = _best_rate(lambda s=stack: track_frames(s), n_frames)
        rows.append((f"track in memory, {axis} vessel, 24 lines", wall, cpu))
    for codec in ("Y800", "HFYU"):
        with tempfile.TemporaryDirectory() as tmp:
            camera = Path(tmp) / "camera"
            size = (config.width_px, config.height_px)
            # segments of a third of the frames, so that two workers share them
            with VideoWriter(camera, config.fps, *size, codec, n_frames // 3 + 1) as writer:
                for frame in frames:
                    writer.write(frame, wait=True)
            decode = _best_rate(lambda c=camera: sum(len(x) for x in read_chunks(c)), n_frames, 2)
            rows.append((f"decode {codec} camera folder (elps.video)", *decode))
            for workers in (1, 2):
                both = _best_rate(
                    lambda c=camera, w=workers: track_video(c, workers=w, progress=False),
                    n_frames,
                    2,
                )
                rows.append((f"track_video on it, {workers} process(es)", *both))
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
    """Table 2; its last column is the outer RMS error if a layer found by
    :func:`outer_layer` (there is none on these frames) were counted in the outer diameter."""
    rows = {}
    for name, overrides in ACCURACY_CASES.items():
        config = CameraConfig(**overrides)
        # 10 s between frames: 60 frames sweep the drift's whole 600 s period.
        frames, outer_px, inner_px, _ = sequence(n_frames, config, seed=1, frame_interval_s=10.0)
        table = track_frames(frames)
        rows[name] = _errors(table, outer_px, inner_px)
        layer = outer_layer(frames, detect_edges(frames))
        counted = table["outer_diameter"] + np.where(layer.found, layer.width_px, 0.0).sum(axis=0)
        rows[name]["outer_rms_layer_counted_px"] = float(
            np.sqrt(np.mean((counted - outer_px) ** 2))
        )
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


def artery_paths() -> tuple[Path, Path] | None:
    """(video, VasoTracker 2's output) of the real artery recording, or None if absent."""
    folder = shared_data_dir() / "vasotracker_artery"
    tif = folder / "artery_every5th.tif"
    csv = folder / "vasotracker2_output_every5th.csv"
    return (tif, csv) if tif.exists() and csv.exists() else None


def bench_real() -> pd.DataFrame | None:
    paths = artery_paths()
    if paths is None:
        return None
    ours = track_video(paths[0], progress=False)
    theirs = pd.read_csv(paths[1])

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


BOXCARS_PX = (21, 15, 9, 5)
"""Boxcar widths at which VasoTracker's rule is rerun: its default first."""


def layered_sequence(
    n_frames: int, config: CameraConfig, seed: int = 0, width_px: float = 4.0
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sequence` with a faint outer layer (:func:`add_outer_layer`) on both walls.
    Returns (frames, outer_px of the walls without the layer)."""
    frames, outer_px, _, edges = sequence(n_frames, config, seed)
    horizontal = config.vessel_axis == "horizontal"
    layered = [
        add_outer_layer(f, e, horizontal, width_px) for f, e in zip(frames, edges, strict=True)
    ]
    return np.stack(layered), outer_px


def _roughness_px(series: np.ndarray) -> float:
    """RMS departure of a trace from its centred 5-frame running median, px."""
    trend = pd.Series(series).rolling(5, center=True, min_periods=1).median().to_numpy()
    return float(np.sqrt(np.nanmean((series - trend) ** 2)))


def bench_outer_boundary() -> tuple[pd.DataFrame, ...] | None:
    """Where the outer boundary of the real artery is: VasoTracker's rule rerun on the frames
    at several boxcar widths (its default reproduces its own output); the faint outer layer
    (:func:`outer_layer`) on the real frames (index 0-39 before the constriction, 40-119
    constricted, in softer focus) and on simulated ones without and with such a layer; the
    outer diameter if the layer, where found, were counted in; and both outer diameters on
    the first 40 real frames blurred further (focus drift)."""
    paths = artery_paths()
    if paths is None:
        return None
    frames = np.concatenate(list(read_chunks(paths[0])))
    theirs = pd.read_csv(paths[1])
    vt = theirs["avg_outer_diam_px"].to_numpy()
    ours = track_frames(frames)["outer_diameter"].to_numpy()
    rule = {"ELPS": {"median_outer_px": np.median(ours), "first_10_outer_px": np.median(ours[:10])}}
    for width in BOXCARS_PX:
        _, edges, mean = vasotracker_rule(frames, smooth_px=width)
        row = {
            "median_outer_px": np.median(mean),
            "first_10_outer_px": np.median(mean[:10]),
            "ELPS / rule (medians)": np.median(ours) / np.median(mean),
        }
        if width == VASOTRACKER_SMOOTH_PX:
            per_line = edges[..., 1] - edges[..., 0]
            vt_lines = theirs[[f"od_line{k}" for k in range(per_line.shape[1])]].to_numpy()
            row["lines equal to VT's output"] = float(np.mean(per_line == vt_lines))
            row["max |mean - VT avg_outer|"] = float(np.max(np.abs(mean - vt)))
        rule[f"VasoTracker's rule, {width}-px boxcars"] = row

    config = CameraConfig()
    cases = {
        "real 0-39": frames[:40],
        "real 40-119": frames[40:],
        "sim blur 1": sequence(30, config, 3)[0],
        "sim blur 1, 4-px layer": layered_sequence(30, config, 3)[0],
        "sim blur 2.5, noise 20": sequence(
            30, CameraConfig(blur_sigma_px=2.5, noise_sigma=20.0), 3
        )[0],
        "sim blur 4": sequence(30, CameraConfig(blur_sigma_px=4.0), 3)[0],
    }
    layers = {}
    for name, stack in cases.items():
        found = outer_layer(stack, detect_edges(stack))
        for wall, side in enumerate(("low", "high")):
            hit = found.found[wall]
            layers[f"{name}, {side} wall"] = {
                "found_%": 100 * hit.mean(),
                "width_px (found)": np.median(found.width_px[wall][hit]) if hit.any() else np.nan,
                "contrast_ratio (found)": (
                    np.median(found.contrast_ratio[wall][hit]) if hit.any() else np.nan
                ),
                "blur_sigma_px": np.nanmedian(found.blur_sigma_px[wall]),
            }

    layer = outer_layer(frames, detect_edges(frames))
    tissue = ours + np.where(layer.found, layer.width_px, 0.0).sum(axis=0)
    traces = {"ELPS (wall edge)": ours, "ELPS + layer where found": tissue, "VasoTracker 2": vt}
    diameter = {
        name: {
            "median_outer_px": np.median(trace),
            "/ VT median": np.median(trace) / np.median(vt),
            "first_10_outer_px": np.median(trace[:10]),
            "correlation with VT": np.corrcoef(trace, vt)[0, 1],
            "roughness_px (5-frame median)": _roughness_px(trace),
        }
        for name, trace in traces.items()
    }
    flips = np.abs(np.diff(layer.found.astype(int), axis=1)).sum()
    diameter["ELPS + layer where found"]["layer found/lost between frames"] = flips

    focus = {}
    for extra_px in (0.0, 1.0, 2.0, 3.0):
        stack = np.stack([defocus(frame, extra_px) for frame in frames[:40]])
        wall = track_frames(stack)["outer_diameter"].to_numpy()
        found = outer_layer(stack, detect_edges(stack))
        focus[f"index 0-39, extra defocus {extra_px:g} px"] = {
            "ELPS_median_px": np.median(wall),
            "layer_found_%": 100 * found.found.mean(),
            "ELPS+layer_median_px": np.median(
                wall + np.where(found.found, found.width_px, 0.0).sum(axis=0)
            ),
            "VT_rule_median_px": np.median(vasotracker_rule(stack)[2]),
        }
    return (
        pd.DataFrame(rule).T,
        pd.DataFrame(layers).T,
        pd.DataFrame(diameter).T,
        pd.DataFrame(focus).T,
    )


def bench_vasotracker_simulated(n_frames: int) -> pd.DataFrame:
    """VasoTracker's rule (:func:`vasotracker_rule`, no ROI) on simulated frames of a vertical
    vessel with known diameters, at several boxcar widths, and ELPS on the same frames: outer
    bias and RMS error, pixels. (With the pin in its scan lines the rule measures the pin:
    VasoTracker is used with an ROI drawn to leave pins out.)"""
    config = CameraConfig(vessel_axis="vertical")
    cases = {
        "plain": sequence(n_frames, config, seed=2)[:2],
        "bubbles": hard_frames(n_frames, config, seed=2, pin=False, focus_drift_px=0.0)[:2],
        "focus drift 0-3 px": hard_frames(n_frames, config, seed=2, pin=False, bubbles=False)[:2],
    }
    rows = {}
    for name, (frames, outer_px) in cases.items():
        row = {}
        for width in BOXCARS_PX:
            error = vasotracker_rule(frames, smooth_px=width)[2] - outer_px
            row[f"rule {width} px: bias"] = error.mean()
            row[f"rule {width} px: RMS"] = np.sqrt(np.mean(error**2))
        error = track_frames(frames)["outer_diameter"].to_numpy() - outer_px
        row["ELPS: bias"], row["ELPS: RMS"] = error.mean(), np.sqrt(np.mean(error**2))
        rows[name] = row
    return pd.DataFrame(rows)


def bench_distractors(n_seeds: int, n_frames: int = 16) -> pd.DataFrame:
    """Table 6: the distractor family (scenes.py, independent of the simulated camera), fresh
    seeds each run (printed, so that a run can be repeated with scenes.render): per kind,
    outer RMS, the worst frame and the frames within 1 px over all its frames, the fraction of
    frames with an inner diameter (every scene's lumen is open), the inner RMS and the frames
    within 1 px, and the tracking rate (track_frames on the kind's 16-frame scenes, in
    memory; short stacks, so below the rate of table 1)."""
    seeds = np.random.default_rng().integers(0, 2**31, n_seeds)
    print("distractor seeds:", ", ".join(str(s) for s in seeds), flush=True)
    rows = {}
    for kind in scenes.KINDS:
        outer, inner, tracking_s = [], [], 0.0
        for seed in seeds:
            scene = scenes.render(kind, int(seed), n_frames)
            start = time.perf_counter()
            table = track_frames(scene.frames, axis=scene.axis)
            tracking_s += time.perf_counter() - start
            outer.append(table["outer_diameter"].to_numpy() - scene.outer_px)
            inner.append(table["inner_diameter"].to_numpy() - scene.inner_px)
        eo, ei = np.concatenate(outer), np.concatenate(inner)
        with np.errstate(invalid="ignore"):
            rows[kind] = {
                "outer_rms_px": float(np.sqrt(np.mean(eo**2))),
                "outer_worst_px": float(np.max(np.abs(eo))),
                "outer_within_1px_%": 100 * float(np.mean(np.abs(eo) <= 1.0)),
                "inner_coverage_%": 100 * float(np.isfinite(ei).mean()),
                "inner_rms_px": float(np.sqrt(np.nanmean(ei**2))),
                "inner_within_1px_%": 100 * float(np.mean(np.abs(ei) <= 1.0)),
                "frames_per_s": eo.size / tracking_s,
            }
    return pd.DataFrame(rows).T


def bench_against(reference: Path, n_frames: int, repeats: int = 5) -> pd.DataFrame:
    """Frames per CPU second of ``track_frames`` of this tracker and of the module file
    ``reference`` (an earlier diameter.py, e.g. from ``git show REV:processing/diameter.py``),
    run alternately (so that both see the same load), best of ``repeats``: on the benchmark's
    default frames (both axes) and on a defocused distractor scene."""
    spec = importlib.util.spec_from_file_location("reference_diameter", reference)
    before = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = before  # its dataclasses look their module up
    spec.loader.exec_module(before)
    frames, *_ = sequence(n_frames, CameraConfig())
    stacks = {
        "default, horizontal": (frames, "auto"),
        "default, vertical": (np.ascontiguousarray(frames.mT), "auto"),
        "defocus seed 3, 48 frames": (scenes.render("defocus", 3, 48).frames, "horizontal"),
    }
    best: dict[tuple[str, str], float] = {}
    for _ in range(repeats):
        for version, track in (("before", before.track_frames), ("now", track_frames)):
            for name, (stack, axis) in stacks.items():
                start = time.process_time()  # finer than os.times; no child processes
                track(stack, axis=axis)
                rate = len(stack) / (time.process_time() - start)
                best[name, version] = max(best.get((name, version), 0.0), rate)
    rows = {name: {v: best[name, v] for v in ("before", "now")} for name in stacks}
    return pd.DataFrame(rows).T


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="frames per speed test")
    parser.add_argument("--seeds", type=int, default=5, help="fresh scenes per distractor kind")
    parser.add_argument(
        "--only-distractors", action="store_true", help="print table 6 (and 1) only"
    )
    parser.add_argument(
        "--against",
        type=Path,
        help="an earlier diameter.py: print only the CPU rates of both, run alternately",
    )
    args = parser.parse_args()
    pd.set_option("display.width", 200)
    pd.set_option("display.max_columns", None)
    pd.set_option("display.float_format", lambda v: f"{v:.3f}")
    if args.against is not None:
        print("Frames per CPU second, before / now\n", bench_against(args.against, args.frames))
        return
    print("1. Speed (2-core machine)\n", bench_speed(args.frames), "\n", sep="")
    if args.only_distractors:
        print("6. Distractor family, fresh seeds\n", bench_distractors(args.seeds), sep="")
        return
    print("2. Accuracy on simulated frames, pixels\n", bench_accuracy(60), "\n", sep="")
    print("3. Hard synthetic frames, pixels\n", bench_hard(60), "\n", sep="")
    real = bench_real()
    if real is None:
        print("4. Real artery video: data not found (set ELPS_SHARED_DATA)\n")
    else:
        rule, layers, tissue, focus = bench_outer_boundary()
        print("4. Real artery video vs VasoTracker 2, pixels\n", real, "\n", sep="")
        print("4b. VasoTracker's edge rule rerun on the real frames\n", rule, "\n", sep="")
        print("4c. Faint layer outside the outer edges (outer_layer)\n", layers, "\n", sep="")
        print("4d. Real outer diameter with the layer counted in\n", tissue, "\n", sep="")
        print("4e. The same under extra defocus, pixels\n", focus, "\n", sep="")
    print("5. VasoTracker's rule on simulated frames, pixels\n", bench_vasotracker_simulated(30))
    print("\n6. Distractor family, fresh seeds\n", bench_distractors(args.seeds), sep="")


if __name__ == "__main__":
    main()
