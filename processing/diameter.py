"""Outer and inner vessel diameter from bright-field video, frame by frame.

Method (docs/diameter.md has the full description and figures):

1. Scan lines. ``n_lines`` bands of ``band_px`` pixels, spread evenly along the vessel axis
   inside the region of interest, are averaged along the axis into one intensity profile
   each, running across the vessel. The axis is the one given, or the one found by
   :func:`detect_axis` on the first frame.
2. Edges. Each profile is smoothed by a Gaussian derivative (``edge_sigma_px``). A coarse
   vessel (the strongest bright-to-dark edge left of the strongest dark-to-bright edge in the
   median derivative over the lines) sets each frame's search windows. In them, the outer
   wall edges of a line are the outermost gradient extrema at least ``edge_fraction`` of the
   window's strongest, refined to sub-pixel position by a parabola through the three samples
   around the extremum. The inner (lumen) edges are where a profile smoothed by
   ``inner_sigma_px``, followed from the vessel centre outwards, first falls below the level
   halfway between the lumen's median grey and the wall's darkest grey, interpolated
   linearly between samples.
3. Robust combination. Per frame, line diameters further than ``outlier_mad`` scaled median
   absolute deviations from the lines' median are rejected; the inliers are averaged. The
   vessel's tilt, from a least-squares line through the inlier centres, turns widths across
   the scan lines into diameters perpendicular to the vessel.
4. Temporal consistency. A frame whose diameter departs from both neighbours in the same
   direction by more than ``jump_mad`` robust standard deviations of the frame-to-frame change
   is a jump: flagged (``jumps="flag"``, its confidence halved) or set to NaN
   (``jumps="reject"``). Optional centred running median over ``smooth_frames`` frames (off by
   default).

Confidence per frame is the fraction of lines that agree, times an edge-contrast score
(edge gradient over the profile noise, saturating at ``full_contrast_snr``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pandas as pd

from elps.errors import InputError

log = logging.getLogger(__name__)

Axis = Literal["horizontal", "vertical"]

_MAD_TO_SIGMA = 1.4826
"""Scale from a median absolute deviation to a normal standard deviation."""

_VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv")
_TIFF_SUFFIXES = (".tif", ".tiff")

COLUMNS_UNITS = {
    "outer_diameter": "um",
    "inner_diameter": "um",
    "confidence": "1",
    "inner_confidence": "1",
    "center": "um",
    "tilt_deg": "deg",
    "n_lines_outer": "1",
    "n_lines_inner": "1",
    "outer_spread": "um",
    "inner_spread": "um",
    "edge_snr": "1",
    "jump": "bool",
}
"""Columns of the tables returned by :func:`track_frames` and their units ("um" turns into
"px" when ``um_per_px`` is 1)."""


@dataclass(frozen=True)
class TrackerSettings:
    """Knobs of the method (see the module docstring); defaults suit 30 fps, ~100-300 px vessels.

    ``band_px`` pixels are averaged along the axis per scan line; ``edge_sigma_px`` and
    ``inner_sigma_px`` are the Gaussian widths across the vessel for the outer-edge derivative
    and the inner-edge profile; ``search_fraction`` of the coarse diameter widens each outer
    search window beyond the coarse edge; ``min_wall_px`` is the thinnest wall looked for.
    """

    band_px: int = 8
    edge_sigma_px: float = 1.5
    inner_refine_px: int = 3
    edge_fraction: float = 0.5
    search_fraction: float = 0.25
    min_wall_px: float = 3.0
    outlier_mad: float = 3.5
    min_spread_px: float = 0.5
    full_contrast_snr: float = 10.0
    jump_mad: float = 6.0
    jumps: Literal["flag", "reject"] = "flag"
    smooth_frames: int = 0

    def __post_init__(self) -> None:
        positive = {
            "band_px": self.band_px,
            "edge_sigma_px": self.edge_sigma_px,
            "inner_refine_px": self.inner_refine_px,
            "search_fraction": self.search_fraction,
            "outlier_mad": self.outlier_mad,
            "min_spread_px": self.min_spread_px,
            "full_contrast_snr": self.full_contrast_snr,
            "jump_mad": self.jump_mad,
        }
        for name, value in positive.items():
            if not value > 0:
                raise InputError(f"TrackerSettings.{name}: expected > 0, got {value!r}")
        if not 0 < self.edge_fraction <= 1:
            raise InputError(
                f"TrackerSettings.edge_fraction: expected in (0, 1], got {self.edge_fraction!r}"
            )
        if self.min_wall_px < 0 or self.smooth_frames < 0:
            raise InputError("TrackerSettings.min_wall_px and smooth_frames: expected >= 0")
        if self.jumps not in ("flag", "reject"):
            raise InputError(f"TrackerSettings.jumps: expected 'flag' or 'reject', got {self.jumps!r}")


@dataclass(frozen=True)
class ScanGeometry:
    """Where the scan lines lie in the image.

    ``axis`` is the vessel's direction; ``line_start_px`` (L,) the first pixel of each band
    along the axis (row for a vertical vessel, column for a horizontal one); ``cross_start_px``
    and ``cross_stop_px`` bound the profiles across the vessel (ROI, stop exclusive).
    """

    axis: Axis
    line_start_px: np.ndarray
    band_px: int
    cross_start_px: int
    cross_stop_px: int

    @property
    def line_center_px(self) -> np.ndarray:
        """(L,) position of each scan line along the vessel axis, pixels."""
        return self.line_start_px + (self.band_px - 1) / 2.0


@dataclass(frozen=True)
class LineEdges:
    """Per-line edges of a stack of frames, pixel positions across the vessel (image coords).

    All arrays are (n_frames, n_lines); NaN where an edge was not found; ``outer_inlier`` and
    ``inner_inlier`` mark the lines kept by the robust combination.
    """

    geometry: ScanGeometry
    outer_left_px: np.ndarray
    outer_right_px: np.ndarray
    inner_left_px: np.ndarray
    inner_right_px: np.ndarray
    outer_inlier: np.ndarray
    inner_inlier: np.ndarray
    per_frame: pd.DataFrame = field(repr=False)


def _check_frames(frames: np.ndarray) -> np.ndarray:
    if not isinstance(frames, np.ndarray):
        raise InputError(f"frames: expected a numpy array (n, h, w) of uint8, got {type(frames)}")
    if frames.dtype != np.uint8:
        raise InputError(f"frames: expected dtype uint8, got {frames.dtype}")
    if frames.ndim == 2:
        frames = frames[None]
    if frames.ndim != 3 or min(frames.shape) == 0:
        raise InputError(f"frames: expected shape (n, h, w) with n, h, w > 0, got {frames.shape}")
    return frames


def detect_axis(frame: np.ndarray, sigma_px: float = 2.0) -> Axis:
    """The vessel's direction in a (h, w) uint8 frame: "vertical" or "horizontal".

    Compares the gradient energy of the frame's projections: a vertical vessel makes the
    column means (projection onto x) vary strongly across x and the row means hardly at all.
    The mean slope of each projection is removed first, so a linear illumination gradient
    does not count.
    """
    frame = _check_frames(np.asarray(frame))[0].astype(np.float32)
    energy = []
    for along in (0, 1):  # 0: mean over rows -> profile across x (vertical vessel)
        projection = frame.mean(axis=along)
        slope = np.diff(_gaussian(projection[None], sigma_px, order=0)[0])
        energy.append(float(np.var(slope)))
    axis: Axis = "vertical" if energy[0] >= energy[1] else "horizontal"
    log.debug("axis energies across x %.3g, across y %.3g -> %s", energy[0], energy[1], axis)
    return axis


def scan_geometry(
    shape: tuple[int, int],
    axis: Axis,
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    band_px: int = 8,
) -> ScanGeometry:
    """Lay ``n_lines`` bands of ``band_px`` pixels evenly along ``axis`` inside ``roi``.

    ``shape`` is the frame's (h, w); ``roi`` is (x0, y0, x1, y1) in pixels, ends exclusive, the
    whole frame when None.
    """
    h, w = shape
    if axis not in ("horizontal", "vertical"):
        raise InputError(f"axis: expected 'auto', 'horizontal' or 'vertical', got {axis!r}")
    x0, y0, x1, y1 = (0, 0, w, h) if roi is None else (int(v) for v in roi)
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise InputError(
            f"roi: expected (x0, y0, x1, y1) with 0 <= x0 < x1 <= {w}, 0 <= y0 < y1 <= {h}, "
            f"got {roi!r}"
        )
    along = (y0, y1) if axis == "vertical" else (x0, x1)
    cross = (x0, x1) if axis == "vertical" else (y0, y1)
    if not isinstance(n_lines, int | np.integer) or n_lines < 1:
        raise InputError(f"n_lines: expected an integer >= 1, got {n_lines!r}")
    if along[1] - along[0] < band_px:
        raise InputError(f"roi: {along[1] - along[0]} px along the vessel, fewer than band_px")
    if cross[1] - cross[0] < 16:
        raise InputError(f"roi: {cross[1] - cross[0]} px across the vessel, expected >= 16")
    starts = np.linspace(along[0], along[1] - band_px, n_lines).round().astype(np.intp)
    return ScanGeometry(axis, starts, band_px, cross[0], cross[1])


def _gaussian(profiles: np.ndarray, sigma_px: float, order: int) -> np.ndarray:
    """Gaussian (order 0) or Gaussian-derivative (order 1) filter along the last axis."""
    radius = max(1, int(np.ceil(4 * sigma_px)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-(x**2) / (2 * sigma_px**2))
    g /= g.sum()
    kernel = g if order == 0 else x / sigma_px**2 * g  # correlation kernel of -d/dx convolution
    flat = np.ascontiguousarray(profiles, dtype=np.float32).reshape(-1, profiles.shape[-1])
    out = cv2.filter2D(
        flat, cv2.CV_32F, kernel.astype(np.float32)[None, :], borderType=cv2.BORDER_REPLICATE
    )
    return out.reshape(profiles.shape)


def _band_profiles(frames: np.ndarray, geometry: ScanGeometry) -> np.ndarray:
    """(n, L, X) float32 mean of each band along the axis, X across the vessel (ROI only)."""
    b = geometry.band_px
    c0, c1 = geometry.cross_start_px, geometry.cross_stop_px
    out = np.empty((frames.shape[0], geometry.line_start_px.size, c1 - c0), np.float32)
    for i, start in enumerate(geometry.line_start_px):
        if geometry.axis == "vertical":
            band = frames[:, start : start + b, c0:c1].sum(axis=1, dtype=np.uint16)
        else:
            band = frames[:, c0:c1, start : start + b].sum(axis=2, dtype=np.uint16)
        np.multiply(band, np.float32(1.0 / b), out=out[:, i], casting="unsafe")
    return out


def _parabolic(values: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Sub-pixel offset of an extremum at ``idx`` from a parabola through idx-1, idx, idx+1."""
    i = np.clip(idx, 1, values.shape[-1] - 2)[..., None]
    y0, y1, y2 = (np.take_along_axis(values, i + k, axis=-1)[..., 0] for k in (-1, 0, 1))
    denom = y0 - 2 * y1 + y2
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(denom != 0, 0.5 * (y0 - y2) / denom, 0.0)
    return i[..., 0] + np.clip(offset, -0.5, 0.5)


def _outermost_peak(
    strength: np.ndarray, lo: np.ndarray, hi: np.ndarray, fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel position of the first (lowest-index) local maximum of ``strength`` in
    [lo, hi) that reaches ``fraction`` of the window's largest maximum (which must be > 0).

    ``strength`` is (n, L, U); ``lo``/``hi`` (n, 1). Returns (position, strength at the peak),
    NaN / 0 where there is none.
    """
    u = np.arange(strength.shape[-1])
    peak = np.zeros(strength.shape, bool)
    peak[..., 1:-1] = (strength[..., 1:-1] >= strength[..., :-2]) & (
        strength[..., 1:-1] > strength[..., 2:]
    )
    peak &= (u >= lo[..., None]) & (u < hi[..., None])
    best = np.where(peak, strength, 0.0).max(axis=-1)
    peak &= strength >= np.maximum(fraction * best, np.finfo(np.float32).tiny)[..., None]
    idx = np.argmax(peak, axis=-1)
    found = peak.any(axis=-1)
    pos = np.where(found, _parabolic(strength, idx), np.nan)
    value = np.where(found, np.take_along_axis(strength, idx[..., None], axis=-1)[..., 0], 0.0)
    return pos, value


def _changepoint(profile: np.ndarray, start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Best split of each profile's samples [start, stop] into a darker then a brighter run.

    ``profile`` is (n, L, U), ``start``/``stop`` (n, L) integer indices. Returns k (n, L), the
    first sample of the brighter run, maximising the between-run sum of squares
    ``n1 n2 / (n1 + n2) (mean2 - mean1)^2`` (the least-squares two-level fit) among splits
    whose second run is brighter; -1 where there is none.
    """
    total = np.zeros(profile.shape[:-1] + (profile.shape[-1] + 1,), np.float64)
    np.cumsum(profile, axis=-1, out=total[..., 1:])
    k = np.arange(profile.shape[-1] + 1)
    lo, hi = start[..., None], stop[..., None] + 1
    c_lo = np.take_along_axis(total, np.clip(lo, 0, k[-1]), axis=-1)
    c_hi = np.take_along_axis(total, np.clip(hi, 0, k[-1]), axis=-1)
    n1 = k - lo
    n2 = hi - k
    with np.errstate(all="ignore"):
        gap = (c_hi - total) / n2 - (total - c_lo) / n1
        score = np.where((n1 > 0) & (n2 > 0) & (gap > 0), n1 * n2 / (n1 + n2) * gap * gap, -1.0)
    best = np.argmax(score, axis=-1)
    ok = np.take_along_axis(score, best[..., None], axis=-1)[..., 0] > 0
    return np.where(ok, best, -1)


def _peak_near(strength: np.ndarray, centre: np.ndarray, radius: int) -> np.ndarray:
    """Sub-pixel position of the largest ``strength`` (n, L, U) within ``radius`` samples of
    ``centre`` (n, L), by a parabola through its neighbours; NaN where ``centre`` < 0."""
    offsets = np.arange(-radius, radius + 1)
    idx = np.clip(centre[..., None] + offsets, 0, strength.shape[-1] - 1)
    best = np.take_along_axis(idx, np.argmax(np.take_along_axis(strength, idx, -1), -1)[..., None], -1)
    return np.where(centre >= 0, _parabolic(strength, best[..., 0]), np.nan)


def _nanmedian_rows(values: np.ndarray) -> np.ndarray:
    """Median of each row of a 2-D array, ignoring NaN (NaN for an all-NaN row)."""
    ordered = np.sort(values, axis=1)  # NaN sort last
    count = np.isfinite(values).sum(axis=1)
    lo = np.clip((count - 1) // 2, 0, None)[:, None]
    hi = np.clip(count // 2, 0, values.shape[1] - 1)[:, None]
    mid = 0.5 * (np.take_along_axis(ordered, lo, 1) + np.take_along_axis(ordered, hi, 1))[:, 0]
    return np.where(count > 0, mid, np.nan)


def _robust_mean(values: np.ndarray, k_mad: float, floor: float) -> tuple[np.ndarray, ...]:
    """Per row of (n, L) ``values`` (NaN = missing): inlier mask, inlier mean, robust spread."""
    med = _nanmedian_rows(values)
    with np.errstate(all="ignore"):
        spread = _MAD_TO_SIGMA * _nanmedian_rows(np.abs(values - med[:, None]))
    spread = np.where(np.isfinite(spread), np.maximum(spread, floor), np.nan)
    inlier = np.abs(values - med[:, None]) <= k_mad * spread[:, None]
    count = inlier.sum(axis=1)
    with np.errstate(all="ignore"):
        mean = np.where(count > 0, np.where(inlier, values, 0).sum(axis=1) / count, np.nan)
    return inlier, mean, spread, count


def _rows_median(values: np.ndarray) -> np.ndarray:
    """Median over axis 1 of a small (n, L) array without NaN."""
    ordered = np.sort(values, axis=1)
    k = values.shape[1]
    return 0.5 * (ordered[:, (k - 1) // 2] + ordered[:, k // 2])


def _derivative_noise_gain(sigma_px: float) -> float:
    """Standard deviation of the Gaussian-derivative output per unit white input noise."""
    radius = max(1, int(np.ceil(4 * sigma_px)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-(x**2) / (2 * sigma_px**2))
    return float(np.linalg.norm(x / sigma_px**2 * g / g.sum()))


def _measure(frames: np.ndarray, geometry: ScanGeometry, s: TrackerSettings) -> LineEdges:
    """Per-line edges and per-frame robust diameters (pixels) of a stack, no temporal step.

    Each wall is handled in its own coordinate ``u`` running inwards, from outside the
    vessel towards its centre (the right wall's profiles are mirrored), so that one code
    path serves both.
    """
    profiles = _band_profiles(frames, geometry)
    n, n_lines, width = profiles.shape
    grad = _gaussian(profiles, s.edge_sigma_px, order=1)

    # Coarse vessel: per line (every other line and sample, for speed) the strongest
    # falling edge left of the strongest rising edge (largest rise minus fall), then the
    # median over the lines, so that a minority of lines crossing a pin or a bubble does not
    # move it.
    sub = np.ascontiguousarray(grad[:, ::2, ::2])
    best_fall = np.minimum.accumulate(sub, axis=-1)
    rise = np.argmax(sub[..., 1:] - best_fall[..., :-1], axis=-1) + 1
    fall = np.argmin(np.where(np.arange(sub.shape[-1]) < rise[..., None], sub, np.inf), axis=-1)
    coarse_left = 2 * _rows_median(fall).astype(np.intp)
    coarse_right = 2 * _rows_median(rise).astype(np.intp)
    reach = np.maximum(np.ceil(s.search_fraction * (coarse_right - coarse_left)), 3)
    outer_lo = np.maximum(coarse_left - reach.astype(np.intp), 0)
    outer_hi = np.minimum(coarse_right + reach.astype(np.intp), width - 1)
    centre = (coarse_left + coarse_right) // 2

    # Side crops: left wall x in [a0, a1) with u = x - a0; right wall x in [b0, b1) with
    # u = b1 - 1 - x.
    a0, a1 = int(outer_lo.min()), int(centre.max()) + 1
    b0, b1 = int(centre.min()), int(outer_hi.max()) + 1
    sides = (
        (-grad[..., a0:a1], (outer_lo - a0)[:, None], (centre - a0)[:, None]),
        (np.flip(grad[..., b0:b1], -1), (b1 - 1 - outer_hi)[:, None], (b1 - 1 - centre)[:, None]),
    )
    (u_left, s_left), (u_right, s_right) = (
        _outermost_peak(strength, lo, hi, s.edge_fraction) for strength, lo, hi in sides
    )
    left_pos = a0 + u_left
    right_pos = b1 - 1 - u_right
    outer_in, outer_w, outer_spread, n_outer = _robust_mean(
        right_pos - left_pos, s.outlier_mad, s.min_spread_px
    )

    # Tilt of the vessel from the inlier centres, per frame (least squares).
    line_pos = geometry.line_center_px
    centres = 0.5 * (left_pos + right_pos)
    wts = outer_in.astype(np.float64)
    with np.errstate(all="ignore"):
        ym = (wts * line_pos).sum(axis=1) / wts.sum(axis=1)
        cm = np.where(outer_in, centres, 0).sum(axis=1) / wts.sum(axis=1)
        dy = np.where(outer_in, line_pos - ym[:, None], 0)
        dc = np.where(outer_in, centres - cm[:, None], 0)
        slope = (dy * dc).sum(axis=1) / (dy**2).sum(axis=1)
    slope = np.where(np.isfinite(slope), slope, 0.0)
    cos_tilt = 1.0 / np.sqrt(1.0 + slope**2)

    # Inner edges: between the outer edge (plus the thinnest wall) and the line's centre,
    # the least-squares split into a darker run (wall) and a brighter run (lumen), refined to
    # the strongest rising gradient within ``inner_refine_px`` of it.
    found = np.isfinite(left_pos) & np.isfinite(right_pos)
    mid = np.where(found, 0.5 * (left_pos + right_pos), -1.0)
    inner_u = []
    for (strength, _, _), profile, outer_u, mid_u in (
        (sides[0], profiles[..., a0:a1], u_left, mid - a0),
        (sides[1], np.flip(profiles[..., b0:b1], -1), u_right, b1 - 1 - mid),
    ):
        start = np.where(found, np.ceil(outer_u + s.min_wall_px), 0).astype(np.intp)
        stop = np.where(found, np.floor(mid_u), -1).astype(np.intp)
        split = _changepoint(profile, start, np.minimum(stop, profile.shape[-1] - 1))
        inner_u.append(_peak_near(-strength, split, s.inner_refine_px))
    inner_left = a0 + inner_u[0]
    inner_right = b1 - 1 - inner_u[1]
    inner_in, inner_w, inner_spread, n_inner = _robust_mean(
        inner_right - inner_left, s.outlier_mad, s.min_spread_px
    )

    # Contrast: outer edge gradient over the derivative's noise, the profile noise coming from
    # the median absolute second difference (of a subsample, for speed).
    second = np.abs(np.diff(profiles[:, ::3], 2, axis=-1)).reshape(n, -1)[:, ::2]
    noise = _MAD_TO_SIGMA * np.median(second, axis=1) / np.sqrt(6)
    with np.errstate(all="ignore"):
        edge = _nanmedian_rows(np.where(outer_in, 0.5 * (s_left + s_right), np.nan))
        snr = edge / (noise * _derivative_noise_gain(s.edge_sigma_px) + 1e-6)
    contrast = np.clip(np.nan_to_num(snr) / s.full_contrast_snr, 0.0, 1.0)

    c0 = geometry.cross_start_px
    per_frame = pd.DataFrame(
        {
            "outer_px": outer_w * cos_tilt,
            "inner_px": inner_w * cos_tilt,
            "confidence": n_outer / n_lines * contrast,
            "inner_confidence": n_inner / n_lines * contrast,
            "center_px": cm + c0,
            "tilt_deg": np.degrees(np.arctan(slope)),
            "n_lines_outer": n_outer,
            "n_lines_inner": n_inner,
            "outer_spread_px": outer_spread * cos_tilt,
            "inner_spread_px": inner_spread * cos_tilt,
            "edge_snr": snr,
        }
    )
    return LineEdges(
        geometry,
        left_pos + c0,
        right_pos + c0,
        inner_left + c0,
        inner_right + c0,
        outer_in,
        inner_in,
        per_frame,
    )


def _jumps(series: np.ndarray, k_mad: float) -> np.ndarray:
    """Frames departing from both neighbours, same direction, by > k robust sigmas of the
    frame-to-frame change."""
    d = np.diff(series)
    finite = d[np.isfinite(d)]
    flag = np.zeros(series.shape, bool)
    if finite.size < 3:
        return flag
    sigma = _MAD_TO_SIGMA * np.median(np.abs(finite - np.median(finite)))
    sigma = max(sigma, 1e-3)
    before, after = d[:-1], -d[1:]  # series[i] - series[i-1], series[i] - series[i+1]
    with np.errstate(invalid="ignore"):
        spike = (np.sign(before) == np.sign(after)) & (
            np.minimum(np.abs(before), np.abs(after)) > k_mad * sigma
        )
    flag[1:-1] = spike
    return flag


def _finish(per_frame: pd.DataFrame, um_per_px: float, s: TrackerSettings) -> pd.DataFrame:
    """Temporal step, unit conversion and column naming of the per-frame table."""
    out = pd.DataFrame(index=per_frame.index)
    outer = per_frame["outer_px"].to_numpy(float)
    inner = per_frame["inner_px"].to_numpy(float)
    jump = _jumps(outer, s.jump_mad) | _jumps(inner, s.jump_mad)
    confidence = per_frame["confidence"].to_numpy(float)
    inner_conf = per_frame["inner_confidence"].to_numpy(float)
    if s.jumps == "reject":
        outer = np.where(jump, np.nan, outer)
        inner = np.where(jump, np.nan, inner)
        confidence = np.where(jump, 0.0, confidence)
        inner_conf = np.where(jump, 0.0, inner_conf)
    else:
        confidence = np.where(jump, 0.5 * confidence, confidence)
        inner_conf = np.where(jump, 0.5 * inner_conf, inner_conf)
    if s.smooth_frames > 1:
        window = dict(window=s.smooth_frames, center=True, min_periods=1)
        outer = pd.Series(outer).rolling(**window).median().to_numpy()
        inner = pd.Series(inner).rolling(**window).median().to_numpy()
    out["outer_diameter"] = outer * um_per_px
    out["inner_diameter"] = inner * um_per_px
    out["confidence"] = confidence
    out["inner_confidence"] = inner_conf
    out["center"] = per_frame["center_px"].to_numpy(float) * um_per_px
    out["tilt_deg"] = per_frame["tilt_deg"].to_numpy(float)
    out["n_lines_outer"] = per_frame["n_lines_outer"].to_numpy(int)
    out["n_lines_inner"] = per_frame["n_lines_inner"].to_numpy(int)
    out["outer_spread"] = per_frame["outer_spread_px"].to_numpy(float) * um_per_px
    out["inner_spread"] = per_frame["inner_spread_px"].to_numpy(float) * um_per_px
    out["edge_snr"] = per_frame["edge_snr"].to_numpy(float)
    out["jump"] = jump
    out.index.name = "frame"
    length = "px" if um_per_px == 1.0 else "um"
    out.attrs["units"] = {c: (length if u == "um" else u) for c, u in COLUMNS_UNITS.items()}
    out.attrs["um_per_px"] = um_per_px
    return out


def _resolve(
    first: np.ndarray,
    axis: Axis | Literal["auto"],
    roi: tuple[int, int, int, int] | None,
    n_lines: int,
    settings: TrackerSettings,
) -> ScanGeometry:
    if axis == "auto":
        axis = detect_axis(first)
    return scan_geometry(first.shape, axis, roi, n_lines, settings.band_px)


def _check_scale(um_per_px: float) -> float:
    if not (np.isscalar(um_per_px) and np.isfinite(um_per_px) and um_per_px > 0):
        raise InputError(f"um_per_px: expected a finite number > 0, got {um_per_px!r}")
    return float(um_per_px)


def detect_edges(
    frames: np.ndarray,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    settings: TrackerSettings = TrackerSettings(),  # noqa: B008 - frozen, immutable
) -> LineEdges:
    """Per-line outer and inner edges of (n, h, w) uint8 ``frames`` (pixels, image coords);
    for overlays and diagnostics. ``track_frames`` turns these into diameters."""
    frames = _check_frames(frames)
    return _measure(frames, _resolve(frames[0], axis, roi, n_lines, settings), settings)


def track_frames(
    frames: np.ndarray,
    um_per_px: float = 1.0,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    settings: TrackerSettings = TrackerSettings(),  # noqa: B008 - frozen, immutable
) -> pd.DataFrame:
    """Outer and inner diameter of the vessel in each of (n, h, w) uint8 ``frames``.

    ``um_per_px`` is the calibration (µm per pixel; diameters come out in pixels when it is
    1); ``axis`` the vessel's direction ("auto": :func:`detect_axis` on the first frame);
    ``roi`` (x0, y0, x1, y1) pixels, ends exclusive; ``n_lines`` scan lines. Returns one row
    per frame (index ``frame``) with the columns of :data:`COLUMNS_UNITS`; units in
    ``attrs["units"]``.
    """
    um_per_px = _check_scale(um_per_px)
    edges = detect_edges(frames, axis, roi, n_lines, settings)
    return _finish(edges.per_frame, um_per_px, settings)


def _video_chunks(path: Path, chunk_frames: int) -> Iterator[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise InputError(f"{path}: cannot open as a video (cv2.VideoCapture failed)")
    try:
        buffer: list[np.ndarray] = []
        read_any = False
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            read_any = True
            buffer.append(frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
            if len(buffer) == chunk_frames:
                yield np.stack(buffer)
                buffer = []
        if not read_any:
            raise InputError(f"{path}: no frame could be decoded")
        if buffer:
            yield np.stack(buffer)
    finally:
        capture.release()


def _tiff_chunks(path: Path, chunk_frames: int) -> Iterator[np.ndarray]:
    ok, pages = cv2.imreadmulti(str(path), flags=cv2.IMREAD_GRAYSCALE)
    if not ok or not pages:
        raise InputError(f"{path}: cannot read as a multi-page 8-bit TIFF")
    for i in range(0, len(pages), chunk_frames):
        chunk = np.stack(pages[i : i + chunk_frames])
        if chunk.dtype != np.uint8:
            raise InputError(f"{path}: expected 8-bit grey pages, got {chunk.dtype}")
        yield chunk


def video_files(path: str | Path) -> list[Path]:
    """The video files that ``path`` stands for: itself, or a camera folder's segment files
    (``video_0000.avi``, ``video_0001.avi``, ... in order)."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _VIDEO_SUFFIXES)
        if not files:
            raise InputError(f"{path}: expected video segment files (video_0000.avi, ...)")
        return files
    if not path.is_file():
        raise InputError(f"{path}: no such video file or camera folder")
    return [path]


def read_chunks(path: str | Path, chunk_frames: int = 256) -> Iterator[np.ndarray]:
    """Stream the grey frames of a video file, a camera folder of segments or a multi-page
    TIFF as (k <= chunk_frames, h, w) uint8 arrays, in order."""
    for file in video_files(path):
        reader = _tiff_chunks if file.suffix.lower() in _TIFF_SUFFIXES else _video_chunks
        yield from reader(file, chunk_frames)


def track_chunks(
    chunks: Iterable[np.ndarray],
    um_per_px: float = 1.0,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    settings: TrackerSettings = TrackerSettings(),  # noqa: B008 - frozen, immutable
) -> pd.DataFrame:
    """:func:`track_frames` over a stream of frame stacks (one geometry, set by the first
    frame); memory holds one chunk at a time. Same table as :func:`track_frames`."""
    um_per_px = _check_scale(um_per_px)
    geometry = None
    tables = []
    for chunk in chunks:
        chunk = _check_frames(chunk)
        if geometry is None:
            geometry = _resolve(chunk[0], axis, roi, n_lines, settings)
            shape = chunk.shape[1:]
        elif chunk.shape[1:] != shape:
            raise InputError(f"frames: expected every frame {shape}, got {chunk.shape[1:]}")
        tables.append(_measure(chunk, geometry, settings).per_frame)
    if not tables:
        raise InputError("frames: the stream held no frame")
    return _finish(pd.concat(tables, ignore_index=True), um_per_px, settings)


def track_video(
    path: str | Path,
    um_per_px: float = 1.0,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    settings: TrackerSettings = TrackerSettings(),  # noqa: B008 - frozen, immutable
    *,
    chunk_frames: int = 256,
    progress: bool | None = None,
) -> pd.DataFrame:
    """:func:`track_frames` on a video file, a run's camera/ folder of segments or a
    multi-page TIFF, streamed ``chunk_frames`` frames at a time. ``progress``: tqdm bar
    (None: only for runs of more than one chunk)."""
    from tqdm.auto import tqdm

    files = video_files(path)
    total = sum(_frame_count(f) for f in files)
    show = total > chunk_frames if progress is None else progress
    with tqdm(total=total or None, unit="frame", disable=not show, desc=Path(path).name) as bar:

        def counted() -> Iterator[np.ndarray]:
            for chunk in read_chunks(path, chunk_frames):
                yield chunk
                bar.update(len(chunk))

        return track_chunks(counted(), um_per_px, axis, roi, n_lines, settings)


def _frame_count(path: Path) -> int:
    if path.suffix.lower() in _TIFF_SUFFIXES:
        return int(cv2.imcount(str(path)))
    capture = cv2.VideoCapture(str(path))
    try:
        return max(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
    finally:
        capture.release()
