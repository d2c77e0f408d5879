"""Phasic contractions of a lymphatic vessel from its diameter trace, and their metrics.

Method (docs/metrics.md describes it in full, with its measured accuracy):

1. Uniform grid. Finite samples are interpolated linearly onto a grid at the median sampling
   interval (uneven sampling and single dropped frames are bridged); gaps of untracked frames
   (NaN) longer than ``max_gap_s`` split the trace into segments, each analysed on its own,
   whose ends are treated like the trace's ends.
2. Smoothing. A Savitzky-Golay filter (``scipy.signal.savgol_filter``, quadratic, window
   ``smoothing_s``). A quadratic fit is exact at a diameter minimum whatever the asymmetry
   of contraction and relaxation, so ESD is unbiased; the noise sigma is estimated robustly
   from the residual (its MAD, corrected for the filter's own centre weight).
3. Minima. ``scipy.signal.find_peaks`` on the negated smoothed trace with a prominence of
   ``min_amplitude_um`` (by default ``noise_factor`` noise sigmas, and at least 0.5 % of the
   median diameter). Prominence is measured from the nearest higher ground on either side,
   so slow baseline drift does not matter, and a second contraction that starts during the
   relaxation of the first is a minimum of its own once the diameter has risen between them
   by the threshold.
4. Onset and end. From the half-amplitude point on each flank (where the slope is steep and
   noise cannot stop the walk), walk outwards along the smoothed trace to the nearest local
   maximum: before the minimum, end-diastole (``t_start``, EDD); after it, the end of
   relaxation (``t_end``). Extrema are refined to sub-sample position with a parabola. A walk
   that reaches a segment end has not seen its extremum: that time and what depends on it
   are NaN and the contraction is incomplete.
5. Baseline. A running upper envelope (running maximum over ``baseline_window_s``, then a
   running mean over the same window) follows slow dilation; a contraction is ``complete``
   when its onset was seen and the diameter at ``t_end`` has come back to within
   ``relaxed_fraction`` of its depth (baseline minus ESD) of the baseline -- not when the
   next contraction, a gap or the trace end cut its relaxation short.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy.ndimage import maximum_filter1d, uniform_filter1d
from scipy.signal import find_peaks, savgol_coeffs, savgol_filter

from elps.errors import InputError

log = logging.getLogger(__name__)

COLUMNS: dict[str, str] = {
    "t_start": "s",
    "t_min": "s",
    "t_end": "s",
    "EDD": "um",
    "ESD": "um",
    "amplitude": "um",
    "EF": "1",
    "stroke_volume": "nL",
    "contraction_time": "s",
    "relaxation_time": "s",
    "half_relaxation_time": "s",
    "complete": "bool",
}
"""Columns of ``find_contractions``'s table and their units."""

SUMMARY_UNITS: dict[str, str] = {
    "duration_s": "s",
    "n_contractions": "1",
    "n_complete": "1",
    "n_incomplete": "1",
    "frequency": "1/min",
    "EF": "1",
    "FPF": "1/min",
    "EDD": "um",
    "ESD": "um",
    "amplitude": "um",
    "stroke_volume": "nL",
    "contraction_time": "s",
    "relaxation_time": "s",
    "half_relaxation_time": "s",
    "D_mean": "um",
    "D_max": "um",
    "D_min": "um",
    "passive_diameter": "um",
    "tone": "1",
}
"""Keys of ``summarize``'s dict (columns of ``summarize_stages``) and their units."""

_MAD_TO_SIGMA = 1.4826
"""Scale from a median absolute deviation to a normal standard deviation."""

_MIN_PROMINENCE_FRACTION = 0.005
"""Floor of the automatic threshold, as a fraction of the median diameter (noise-free data)."""

_NL_PER_UM2_MM = 1e-3
"""nL in a cylinder of 1 um^2 cross-section and 1 mm length (1e-12 m^2 x 1e-3 m = 1e-15 m^3)."""


def _as_trace(diameter_um: object, time_s: object) -> tuple[np.ndarray, np.ndarray]:
    try:
        d = np.asarray(diameter_um, dtype=float)
    except (TypeError, ValueError):
        raise InputError("diameter_um: expected a 1-D array of numbers (um)") from None
    try:
        t = np.asarray(time_s, dtype=float)
    except (TypeError, ValueError):
        raise InputError("time_s: expected a 1-D array of numbers (s)") from None
    if d.ndim != 1:
        raise InputError(f"diameter_um: expected a 1-D array, got shape {d.shape}")
    if t.ndim != 1:
        raise InputError(f"time_s: expected a 1-D array, got shape {t.shape}")
    if t.size != d.size:
        raise InputError(
            f"time_s: expected one time per diameter sample ({d.size}), got {t.size}"
        )
    if not np.all(np.isfinite(t)):
        raise InputError("time_s: expected finite times (NaN or inf found)")
    if np.any(np.diff(t) <= 0):
        raise InputError("time_s: expected strictly increasing times")
    if np.any(np.isinf(d)):
        raise InputError("diameter_um: expected finite diameters or NaN (inf found)")
    if np.any(d[np.isfinite(d)] <= 0):
        raise InputError("diameter_um: expected positive diameters (um)")
    if np.count_nonzero(np.isfinite(d)) < 3:
        raise InputError("diameter_um: expected at least 3 tracked (finite) samples")
    return d, t


def _positive(name: str, value: float) -> float:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise InputError(f"{name}: expected a positive number, got {value!r}")
    return float(value)


def _segments(
    d: np.ndarray, t: np.ndarray, max_gap_s: float
) -> tuple[float, list[tuple[float, np.ndarray]]]:
    """Resample onto a uniform grid; return (dt, [(t0, values), ...]) per gap-free segment."""
    dt = float(np.median(np.diff(t)))
    ok = np.isfinite(d)
    tt, dd = t[ok], d[ok]
    n = int(np.floor((tt[-1] - tt[0]) / dt + 1e-9)) + 1
    grid = tt[0] + dt * np.arange(n)
    values = np.interp(grid, tt, dd)
    right = np.clip(np.searchsorted(tt, grid, side="right"), 1, tt.size - 1)
    gap = (tt[right] - tt[right - 1] > max_gap_s) & (grid > tt[right - 1] + 1e-9 * dt)
    values[gap] = np.nan
    finite = np.isfinite(values)
    edges = np.flatnonzero(np.diff(np.concatenate(([False], finite, [False])).astype(np.int8)))
    return dt, [(float(grid[a]), values[a:b]) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _window(duration_s: float, dt: float, polyorder: int) -> int:
    """Odd window length (samples) closest to ``duration_s``, at least polyorder + 2."""
    n = 2 * round(duration_s / dt / 2) + 1
    return max(n, polyorder + 2 + (polyorder + 1) % 2)


def _vertex(s: np.ndarray, i: int) -> tuple[float, float]:
    """Sub-sample position and value of an extremum at sample i (parabola through 3)."""
    if i <= 0 or i >= s.size - 1:
        return float(i), float(s[i])
    a, b, c = s[i - 1], s[i], s[i + 1]
    curvature = a - 2 * b + c
    if curvature == 0:
        return float(i), float(b)
    offset = 0.5 * (a - c) / curvature
    return i + offset, float(b - 0.25 * (a - c) * offset)


def _crossing(s: np.ndarray, start: int, stop: int, level: float, step: int) -> float:
    """Fractional index of the first crossing of ``level`` from ``start`` towards ``stop``
    (step +1 or -1), by linear interpolation; NaN when it is not crossed."""
    idx = np.arange(start, stop + step, step)
    above = s[idx] >= level
    k = np.flatnonzero(above)
    if k.size == 0:
        return math.nan
    j = k[0]
    if j == 0:
        return float(idx[0])
    i0, i1 = idx[j - 1], idx[j]
    return i0 + (i1 - i0) * (level - s[i0]) / (s[i1] - s[i0])


def _local_max_before(ds: np.ndarray, lo: int, m: int) -> int | None:
    """Walk back from m while the trace rises going back; the local maximum reached, or None
    when the walk hits the segment start (index 0) without one."""
    rising = np.flatnonzero(ds[lo:m] >= 0)
    if rising.size == 0:
        return None if lo == 0 else lo
    return lo + int(rising[-1]) + 1


def _local_max_after(ds: np.ndarray, m: int, hi: int, last: int) -> int | None:
    """Walk forward from m while the trace rises; the local maximum reached, or None when the
    walk hits the segment end (``last``) without one."""
    falling = np.flatnonzero(ds[m:hi] <= 0)
    if falling.size == 0:
        return None if hi == last else hi
    return m + int(falling[0])


def _segment_contractions(
    s: np.ndarray,
    t0: float,
    dt: float,
    threshold_um: float,
    baseline_window: int,
    relaxed_fraction: float,
    length_mm: float | None,
) -> list[dict]:
    minima, _ = find_peaks(-s, prominence=threshold_um)
    if minima.size == 0:
        return []
    ds = np.diff(s)
    last = s.size - 1
    baseline = uniform_filter1d(
        maximum_filter1d(s, baseline_window, mode="nearest"), baseline_window, mode="nearest"
    )
    rows = []
    for k, i in enumerate(minima):
        lo = int(minima[k - 1]) if k > 0 else 0
        hi = int(minima[k + 1]) if k + 1 < minima.size else last
        i_min, esd = _vertex(s, int(i))
        # onset: from the half-amplitude point of the falling flank back to the local maximum
        half_fall = 0.5 * (s[lo : i + 1].max() + esd)
        m = _crossing(s, int(i), lo, half_fall, -1)
        j_start = _local_max_before(ds, lo, int(math.floor(m)))
        i_start, edd = _vertex(s, j_start) if j_start is not None else (math.nan, math.nan)
        # end of relaxation: from the half-recovery point forward to the local maximum
        half_rise = 0.5 * (s[i : hi + 1].max() + esd)
        m = _crossing(s, int(i), hi, half_rise, +1)
        j_end = _local_max_after(ds, int(math.ceil(m)), hi, last)
        i_end, d_end = _vertex(s, j_end) if j_end is not None else (math.nan, math.nan)
        amplitude = edd - esd
        i_half = (
            _crossing(s, int(i), j_end if j_end is not None else last, esd + amplitude / 2, +1)
            if amplitude > 0
            else math.nan
        )
        complete = bool(
            j_start is not None
            and j_end is not None
            and baseline[j_end] - d_end <= relaxed_fraction * (baseline[j_end] - esd)
        )
        rows.append(
            {
                "t_start": t0 + dt * i_start,
                "t_min": t0 + dt * i_min,
                "t_end": t0 + dt * i_end,
                "EDD": edd,
                "ESD": esd,
                "amplitude": amplitude,
                "EF": (edd**2 - esd**2) / edd**2,
                "stroke_volume": (
                    math.pi / 4 * (edd**2 - esd**2) * length_mm * _NL_PER_UM2_MM
                    if length_mm is not None
                    else math.nan
                ),
                "contraction_time": dt * (i_min - i_start),
                "relaxation_time": dt * (i_end - i_min),
                "half_relaxation_time": dt * (i_half - i_min),
                "complete": complete,
            }
        )
    return rows


def noise_sigma_um(residual_um: np.ndarray, window: int, polyorder: int) -> float:
    """Robust white-noise sigma (um) from the residual of a Savitzky-Golay smoothing.

    The residual of a filter whose centre weight is h0 carries (1 - h0) of the noise
    variance (the filter is a projection), so sigma = 1.4826 MAD / sqrt(1 - h0).
    """
    h0 = savgol_coeffs(window, polyorder)[window // 2]
    r = residual_um[np.isfinite(residual_um)]
    mad = np.median(np.abs(r - np.median(r)))
    return float(_MAD_TO_SIGMA * mad / math.sqrt(1 - h0))


def find_contractions(
    diameter_um: Sequence[float] | np.ndarray,
    time_s: Sequence[float] | np.ndarray,
    *,
    length_mm: float | None = None,
    smoothing_s: float = 0.4,
    min_amplitude_um: float | None = None,
    noise_factor: float = 5.0,
    baseline_window_s: float = 30.0,
    relaxed_fraction: float = 0.1,
    max_gap_s: float = 0.5,
) -> pd.DataFrame:
    """Detect phasic contractions in a diameter trace and measure each one.

    Parameters
    ----------
    diameter_um : (N,) inner diameter, um; NaN marks untracked frames.
    time_s : (N,) sample times, s, strictly increasing (uneven sampling allowed).
    length_mm : vessel length for the stroke volume (a cylinder); NaN stroke volume if None.
    smoothing_s : Savitzky-Golay window (quadratic), s.
    min_amplitude_um : smallest contraction (prominence of a diameter minimum), um; by
        default ``noise_factor`` times the estimated noise sigma, and at least 0.5 % of the
        median diameter.
    baseline_window_s : window of the running upper envelope (the diastolic baseline), s;
        longer than a contraction, shorter than the drift.
    relaxed_fraction : a contraction is complete when the diameter at its end is within
        this fraction of its depth (baseline - ESD) of the baseline.
    max_gap_s : untracked gaps longer than this split the trace, s.

    Returns
    -------
    DataFrame, one row per contraction in time order, columns ``COLUMNS`` (units there and
    in ``.attrs["units"]``): ``t_start`` (end-diastole), ``t_min`` (end-systole), ``t_end``
    (end of relaxation) in the units of ``time_s``; EDD, ESD, amplitude = EDD - ESD (um);
    EF = (EDD^2 - ESD^2) / EDD^2; stroke_volume = pi/4 (EDD^2 - ESD^2) L (nL);
    contraction_time = t_min - t_start; relaxation_time = t_end - t_min;
    half_relaxation_time (t_min to recovery of half the amplitude); complete (bool).
    Quantities that depend on an extremum the trace did not show (onset before the trace
    start or a gap, relaxation past its end) are NaN. ``.attrs`` also hold
    ``noise_sigma_um`` and ``threshold_um``.
    """
    d, t = _as_trace(diameter_um, time_s)
    smoothing_s = _positive("smoothing_s", smoothing_s)
    noise_factor = _positive("noise_factor", noise_factor)
    baseline_window_s = _positive("baseline_window_s", baseline_window_s)
    max_gap_s = _positive("max_gap_s", max_gap_s)
    if length_mm is not None:
        length_mm = _positive("length_mm", length_mm)
    if min_amplitude_um is not None:
        min_amplitude_um = _positive("min_amplitude_um", min_amplitude_um)
    if not 0 < relaxed_fraction < 1:
        raise InputError(f"relaxed_fraction: expected a number in (0, 1), got {relaxed_fraction}")
    polyorder = 2
    dt, segments = _segments(d, t, max_gap_s)
    window = _window(smoothing_s, dt, polyorder)
    smoothed = [(t0, savgol_filter(v, window, polyorder)) for t0, v in segments if v.size > window]
    if not smoothed:
        raise InputError(
            f"diameter_um: no gap-free stretch longer than smoothing_s = {smoothing_s} s"
        )
    residual = np.concatenate(
        [v - savgol_filter(v, window, polyorder) for _, v in segments if v.size > window]
    )
    sigma = noise_sigma_um(residual, window, polyorder)
    threshold = (
        min_amplitude_um
        if min_amplitude_um is not None
        else max(noise_factor * sigma, _MIN_PROMINENCE_FRACTION * float(np.nanmedian(d)))
    )
    baseline_window = max(1, round(baseline_window_s / dt))
    rows = [
        row
        for t0, s in smoothed
        for row in _segment_contractions(
            s, t0, dt, threshold, baseline_window, relaxed_fraction, length_mm
        )
    ]
    table = pd.DataFrame(rows, columns=list(COLUMNS))
    table["complete"] = table["complete"].astype(bool)
    table.attrs.update(units=dict(COLUMNS), noise_sigma_um=sigma, threshold_um=threshold)
    log.debug(
        "%d contractions (noise sigma %.2f um, threshold %.2f um)", len(table), sigma, threshold
    )
    return table
