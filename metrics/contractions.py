"""Phasic contractions of a lymphatic vessel from its diameter trace, and their metrics.

Method (docs/metrics.md describes it in full, with its measured accuracy):

0. Active component. Given the pressures (``pavg_cmH2O``), the run's own passive
   pressure-diameter relation (``elps.metrics.passive``) is fitted and its displacement
   subtracted: the diameter changes the pressures explain are not contractions.
1. Uniform grid. Finite samples are interpolated linearly onto a grid at the median sampling
   interval (uneven sampling and single dropped frames are bridged); gaps of untracked frames
   (NaN) longer than ``max_gap_s`` split the trace into segments, each analysed on its own,
   whose ends are treated like the trace's ends.
2. Smoothing. A Savitzky-Golay filter (``scipy.signal.savgol_filter``, quadratic, window
   ``smoothing_s``) for finding the extrema and the flanks; the noise sigma is estimated
   robustly from its residual (the MAD, corrected for the filter's own centre weight).
3. Minima. ``scipy.signal.find_peaks`` on the negated smoothed trace with a prominence of
   ``min_amplitude_um`` (by default ``noise_factor`` noise sigmas, and at least 0.5 % of the
   median diameter). Prominence is measured from the nearest higher ground on either side,
   so slow baseline drift does not matter, and a second contraction that starts during the
   relaxation of the first is a minimum of its own once the diameter has risen between them
   by the threshold. A minimum whose own fall from its onset (the amplitude) is below the
   threshold, or whose end-systole lies in a segment's first half smoothing window, is not
   a contraction (a slow swing around it, a start-up transient).
4. End-systole (``t_min``, ESD): a least-squares fit, to the unsmoothed samples around the
   minimum, of two parabolas with a common vertex and different curvatures (systole is
   faster than relaxation).
5. End-diastole (``t_start``, EDD): from the half-depth point of the falling flank, a walk
   back along the smoothed trace to the nearest local maximum, then a fit of the onset of
   the fall (two quadratics meeting at the onset: the curvature jumps there, and the slope
   too when the contraction interrupts a relaxation). EDD is the mean of the smoothed trace
   over the ``smoothing_s`` before the onset when the vessel rested there (a diastolic
   plateau), else the fitted value at the onset.
6. End of relaxation and completeness, against the contraction's own following plateau:
   the first stretch of ``plateau_s`` after the half-recovery point, before the next onset,
   over which the smoothed trace changes by at most ``relaxed_fraction`` of the depth (or
   by 4 noise sigmas of the smoothed difference, if more): a diastolic rest at whatever
   level the baseline has drifted or stepped to. Its level (a line through the plateau
   when it is long enough to show the drift) is the reference: ``t_end`` is when the
   diameter is back within ``relaxed_fraction`` of (level - ESD) below it, and the
   contraction is ``complete``. Without such a rest the relaxation was cut short: by the
   next contraction (``t_end`` is its onset), a gap or the trace end (``t_end`` NaN). A
   contraction whose onset the trace did not show (before its start or a gap) has NaN
   onset, EDD and what depends on them, and is incomplete.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy.signal import find_peaks, savgol_coeffs, savgol_filter

from elps.errors import InputError
from elps.metrics.passive import fit_passive, passive_displacement_um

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
    "t_rest": "s",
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

_FIT_FRACTION = 0.2
"""End-systole fit window: where the smoothed trace is within this fraction of the depth."""

_ONSET_FRACTION = 0.3
"""Onset and end fits reach this fraction of the depth into the contraction / relaxation."""

NO_PRESSURE_NOTE = (
    "contractions detected on the diameter alone (no pressures given): diameter changes the "
    "pressures explain (passive distension) are not separated from contractions"
)
"""``find_contractions``'s note when it was given no pressures."""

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
        raise InputError(f"time_s: expected one time per diameter sample ({d.size}), got {t.size}")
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


def _crossing(s: np.ndarray, start: int, stop: int, level: float) -> float:
    """Fractional index of the first sample at or above ``level`` walking from ``start`` to
    ``stop`` (either direction), interpolated linearly from the sample before; NaN if none."""
    step = 1 if stop >= start else -1
    idx = np.arange(start, stop + step, step)
    k = np.flatnonzero(s[idx] >= level)
    if k.size == 0:
        return math.nan
    j = int(k[0])
    if j == 0:
        return float(idx[0])
    i0, i1 = idx[j - 1], idx[j]
    return i0 + (i1 - i0) * (level - s[i0]) / (s[i1] - s[i0])


def _first_at_or_above(s: np.ndarray, start: int, stop: int, level: float) -> int:
    """Index of the first sample at or above ``level`` from ``start`` towards ``stop``
    (either direction); ``stop`` when there is none."""
    step = 1 if stop >= start else -1
    k = np.flatnonzero(s[start : stop + step if stop + step >= 0 else None : step] >= level)
    return start + step * int(k[0]) if k.size else stop


def _local_max_before(ds: np.ndarray, lo: int, m: int) -> int | None:
    """Walk back from m while the trace rises going back; the local maximum reached, or None
    when the walk hits the segment start (index 0) without one."""
    rising = np.flatnonzero(ds[lo:m] >= 0)
    if rising.size == 0:
        return None if lo == 0 else lo
    return lo + int(rising[-1]) + 1


def _kink_sse(
    x: np.ndarray, y: np.ndarray, x0: np.ndarray, kind: str
) -> tuple[np.ndarray, np.ndarray]:
    """Residual sum of squares and c0 of the kink model (see ``_kink_fit``) for each x0."""
    u = x[None, :] - x0[:, None]
    before = u < 0
    zero = np.zeros_like(u)
    cols = [np.ones_like(u), np.where(before, u * u, zero), np.where(before, zero, u * u)]
    if kind == "smooth":
        cols.append(u)
    elif kind == "corner":
        cols += [np.where(before, u, zero), np.where(before, zero, u)]
    design = np.stack(cols, axis=-1)
    gram = np.einsum("kni,knj->kij", design, design)
    rhs = np.einsum("kni,n->ki", design, y)
    coef = np.linalg.solve(gram, rhs[..., None])[..., 0]
    sse = np.sum((np.einsum("kni,ki->kn", design, coef) - y) ** 2, axis=1)
    return sse, coef[:, 0]


def _kink_fit(y: np.ndarray, a: int, b: int, guess: int, kind: str) -> tuple[float, float]:
    """Least-squares fit of y[a..b] by two quadratics that meet at x0 (index units):

        y = c0 + c1 (x - x0) + p (x - x0)^2   for x < x0,
        y = c0 + c2 (x - x0) + q (x - x0)^2   for x >= x0,

    the value continuous and the curvature free to jump at x0. ``kind``: "vertex",
    c1 = c2 = 0 (an extremum whose two sides curve differently: end-systole); "smooth",
    c1 = c2 (a contraction starting from a diastolic plateau); "corner", the slope free to
    jump too (a contraction that interrupts a relaxation). The model is linear for fixed x0;
    x0 is searched over the samples, then to 1/20 sample within one of the best. Returns
    (x0, c0); with too few samples, (guess, NaN).
    """
    x = np.arange(a, b + 1, dtype=float)
    yy = y[a : b + 1]
    if x.size < 8:
        return float(guess), math.nan
    candidates = x[2:-2]
    best = candidates[int(np.argmin(_kink_sse(x, yy, candidates, kind)[0]))]
    fine = np.clip(best + np.linspace(-1, 1, 41), candidates[0], candidates[-1])
    sse, c0 = _kink_sse(x, yy, fine, kind)
    k = int(np.argmin(sse))
    return float(fine[k]), float(c0[k])


def _relaxed_end(
    s: np.ndarray,
    i: int,
    stop: int,
    esd: float,
    depth: float,
    plateau: int,
    flat_um: float,
    relaxed_fraction: float,
) -> tuple[float, float]:
    """(fractional index where the relaxation from the minimum ``i`` (value ``esd``) is over,
    judged against its own following plateau; index where that plateau starts), both NaN
    when no plateau precedes ``stop``.

    The plateau is the first stretch of ``plateau`` samples after the half-depth point of the
    recovery, ending at or before ``stop`` (the next onset or the segment end), over which
    the smoothed trace ``s`` changes by at most ``max(flat_um, relaxed_fraction x depth)``:
    a diastolic rest, whatever level the baseline has drifted or stepped to. Its level is
    taken from half a plateau on (the relaxation's tail is at the plateau's start): a line
    fitted to ``s`` up to 4 plateaus from its start, extended back to the relaxation, when
    at least 2 plateaus of rest show the drift; else the mean over one plateau. The
    relaxation is over at the first sample back within ``relaxed_fraction`` of
    (level - ESD) below that level.
    """
    h = _first_at_or_above(s, i, stop, esd + depth / 2)
    if stop - h < plateau:
        return math.nan, math.nan
    rise = np.abs(s[h + plateau : stop + 1] - s[h : stop + 1 - plateau])
    flat = np.flatnonzero(rise <= max(flat_um, relaxed_fraction * depth))
    if flat.size == 0:
        return math.nan, math.nan
    w0 = h + int(flat[0])
    a, b = w0 + plateau // 2, min(w0 + 4 * plateau, stop)
    x = np.arange(i, stop + 1)
    if b - a >= 2 * plateau:  # long enough to measure the drift: a line, extended back
        slope, intercept = np.polyfit(np.arange(a, b + 1), s[a : b + 1], 1)
        level = slope * x + intercept
    else:
        level = np.full(x.size, s[a : min(w0 + 3 * plateau // 2, stop) + 1].mean())
    recovered = (s[i : stop + 1] - esd) / np.maximum(level - esd, 1e-9)
    return i + _crossing(recovered, 0, stop - i, 1 - relaxed_fraction), float(w0)


def _segment_contractions(
    v: np.ndarray,
    s: np.ndarray,
    t0: float,
    dt: float,
    threshold_um: float,
    window: int,
    plateau: int,
    flat_um: float,
    relaxed_fraction: float,
    length_mm: float | None,
    minima: list[int] | None = None,
) -> list[dict]:
    """Contractions of one gap-free segment: ``v`` the samples on the grid, ``s`` smoothed.

    The candidates are the minima of prominence ``threshold_um``. One whose end-systole
    falls in the first half smoothing window of the segment is not a contraction the trace
    shows (a contraction is known by its fall, and of a minimum that early the trace shows
    none: a start-up transient, the filter's edge). A candidate whose own fall from its
    onset (the amplitude) stays below the threshold is not a contraction: its prominence
    came from a slow swing of the baseline around it (a flow-mediated dilation, a drift
    reversing), not from a phasic narrowing. Such candidates are dropped and the rest measured again
    (their neighbours' relaxations and onsets depend on them): ``minima``, the candidates
    left, given to the recursive call.
    """
    if minima is None:
        minima = [int(m) for m in find_peaks(-s, prominence=threshold_um)[0]]
    ds = np.diff(s)
    last = s.size - 1
    systoles = []
    for k, i in enumerate(minima):
        lo = minima[k - 1] if k > 0 else 0
        hi = minima[k + 1] if k + 1 < len(minima) else last
        depth = s[lo : i + 1].max() - s[i]
        # end-systole: vertex fit where the smoothed trace is within a fraction of its depth
        a = min(i - window // 2, _first_at_or_above(s, i, lo, s[i] + _FIT_FRACTION * depth))
        b = max(i + window // 2, _first_at_or_above(s, i, hi, s[i] + _FIT_FRACTION * depth))
        i_min, esd = _kink_fit(v, max(a, lo), min(b, hi), i, "vertex")
        if not math.isfinite(esd):
            i_min, esd = float(i), float(s[i])
        # end-diastole, first guess: walk back from the half-depth point to the local maximum
        m = _first_at_or_above(s, i, lo, esd + depth / 2)
        systoles.append((lo, i, i_min, esd, depth, _local_max_before(ds, lo, m)))
    rows = []
    previous_end = 0
    interrupted = []
    for k, (lo, i, i_min, esd, depth, j_start) in enumerate(systoles):
        if j_start is None:
            i_start = edd = math.nan
        else:
            # onset: fit the start of the fall, from the diastolic side down to a fraction of
            # the depth; after a relaxation that finished it gives way smoothly (a plateau),
            # a contraction that interrupts a relaxation starts at a corner
            kind = "corner" if k > 0 and k - 1 in interrupted else "smooth"
            rise = s[j_start] - s[lo : j_start + 1].min()
            a = _first_at_or_above(-s, j_start, lo, -(s[j_start] - _ONSET_FRACTION * rise))
            a = max(j_start - 2 * window, a)
            b = _first_at_or_above(-s, j_start, i, -(s[j_start] - _ONSET_FRACTION * depth))
            i_start, edd = _kink_fit(v, a, b, j_start, kind)
            if not math.isfinite(edd):
                i_start, edd = float(j_start), float(s[j_start])
            j_fit = min(max(round(i_start), lo), i)
            if kind == "smooth" and j_fit - window >= previous_end:  # a diastolic plateau
                edd = float(s[j_fit - window : j_fit + 1].mean())
        # end of relaxation: against the contraction's own following plateau, before the
        # next onset (else interrupted: it ends where the next one starts)
        stop = systoles[k + 1][5] if k + 1 < len(systoles) else None
        stop = stop if stop is not None else last
        fall = s[j_start] - esd if j_start is not None else depth  # of this contraction
        i_end, i_rest = _relaxed_end(s, i, stop, esd, fall, plateau, flat_um, relaxed_fraction)
        relaxed = math.isfinite(i_end)
        if not relaxed and k + 1 < len(systoles):
            interrupted.append(k)
        previous_end = math.ceil(i_end) if relaxed else stop
        amplitude = edd - esd
        i_half = (
            _crossing(s, i, math.floor(i_end) if relaxed else stop, esd + amplitude / 2)
            if amplitude > 0
            else math.nan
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
                "t_rest": t0 + dt * i_rest,
                "complete": bool(relaxed and j_start is not None),
            }
        )
    for k in interrupted:  # a relaxation cut short ends where the next contraction starts
        rows[k]["t_end"] = rows[k + 1]["t_start"]
        rows[k]["relaxation_time"] = rows[k]["t_end"] - rows[k]["t_min"]
    early = t0 + dt * (window // 2)
    kept = [
        m
        for m, row in zip(minima, rows, strict=True)
        if not (row["amplitude"] < threshold_um or row["t_min"] < early)
    ]
    if len(kept) < len(minima):
        return _segment_contractions(
            v, s, t0, dt, threshold_um, window, plateau, flat_um, relaxed_fraction, length_mm,
            kept,
        )  # fmt: skip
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


def _smoothed(
    d: np.ndarray, t: np.ndarray, max_gap_s: float, smoothing_s: float, polyorder: int
) -> tuple[float, int, list[tuple[float, np.ndarray, np.ndarray]]]:
    """(grid step s, smoothing window samples, [(t0, values, smoothed), ...]) of the
    gap-free segments longer than the window."""
    dt, segments = _segments(d, t, max_gap_s)
    window = _window(smoothing_s, dt, polyorder)
    smoothed = [
        (t0, v, savgol_filter(v, window, polyorder)) for t0, v in segments if v.size > window
    ]
    if not smoothed:
        raise InputError(
            f"diameter_um: no gap-free stretch longer than smoothing_s = {smoothing_s} s"
        )
    return dt, window, smoothed


def _add_passive(
    table: pd.DataFrame, t: np.ndarray, displacement: np.ndarray, length_mm: float | None
) -> None:
    """Refer each contraction of the active component to its onset's pressure (in place)."""
    ok = np.isfinite(displacement)
    at = table["t_start"].where(np.isfinite(table["t_start"]), table["t_min"]).to_numpy()
    shift = np.interp(at, t[ok], displacement[ok])
    table["EDD"] += shift
    table["ESD"] += shift
    edd, esd = table["EDD"], table["ESD"]
    table["EF"] = (edd**2 - esd**2) / edd**2
    if length_mm is not None:
        table["stroke_volume"] = math.pi / 4 * (edd**2 - esd**2) * length_mm * _NL_PER_UM2_MM


def find_contractions(
    diameter_um: Sequence[float] | np.ndarray,
    time_s: Sequence[float] | np.ndarray,
    *,
    length_mm: float | None = None,
    smoothing_s: float = 0.5,
    min_amplitude_um: float | None = None,
    noise_factor: float = 5.0,
    plateau_s: float = 1.0,
    relaxed_fraction: float = 0.1,
    max_gap_s: float = 0.5,
    pavg_cmH2O: Sequence[float] | np.ndarray | None = None,
    dP_cmH2O: Sequence[float] | np.ndarray | None = None,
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
    plateau_s : shortest diastolic rest, s: a contraction is complete when, before the next
        onset, the trace stays this long within ``relaxed_fraction`` of the depth (or 4
        noise sigmas of the smoothed difference, if more) of one level, its plateau.
    relaxed_fraction : relaxation ends when the diameter is back within this fraction of
        the depth (plateau - ESD) below the plateau.
    max_gap_s : untracked gaps longer than this split the trace, s.
    pavg_cmH2O, dP_cmH2O : (N,) transmural pressure and pressure gradient at the sample
        times, cmH2O (NaN where unknown: those samples count as untracked). With them, the
        diameter changes the run's own passive pressure-diameter relation explains
        (``elps.metrics.passive.fit_passive``) are not contractions: detection runs on the
        active component, diameter minus passive displacement. EDD and ESD are then the
        active component's plus the passive displacement at the onset (at the minimum when
        the onset was not seen): the measured diameter at the onset, and what the vessel
        would have narrowed to at that pressure. Without them, every diameter minimum above
        the threshold counts (passive distension is not separated).

    Returns
    -------
    DataFrame, one row per contraction in time order, columns ``COLUMNS`` (units there and
    in ``.attrs["units"]``): ``t_start`` (end-diastole: onset), ``t_min`` (end-systole),
    ``t_end`` (relaxed to within ``relaxed_fraction``, or the next onset), s; EDD, ESD,
    amplitude = EDD - ESD (um); EF = (EDD^2 - ESD^2) / EDD^2; stroke_volume =
    pi/4 (EDD^2 - ESD^2) L (nL); contraction_time = t_min - t_start;
    relaxation_time = t_end - t_min; half_relaxation_time (t_min to recovery of half the
    amplitude); t_rest (start of the diastolic plateau that follows, NaN without one);
    complete (bool: a plateau before the next onset, and the onset seen).
    Quantities that depend on an extremum the trace did not show (onset before the trace
    start or a gap, relaxation past its end) are NaN. ``.attrs`` also hold
    ``noise_sigma_um``, ``threshold_um``, ``passive`` (the ``PassiveFit`` as a dict, None
    without pressures) and ``note`` (a sentence saying which of the two it was).
    """
    d, t = _as_trace(diameter_um, time_s)
    smoothing_s = _positive("smoothing_s", smoothing_s)
    noise_factor = _positive("noise_factor", noise_factor)
    plateau_s = _positive("plateau_s", plateau_s)
    max_gap_s = _positive("max_gap_s", max_gap_s)
    if length_mm is not None:
        length_mm = _positive("length_mm", length_mm)
    if min_amplitude_um is not None:
        min_amplitude_um = _positive("min_amplitude_um", min_amplitude_um)
    if not 0 < relaxed_fraction < 1:
        raise InputError(f"relaxed_fraction: expected a number in (0, 1), got {relaxed_fraction}")
    if pavg_cmH2O is None and dP_cmH2O is not None:
        raise InputError("dP_cmH2O: given without pavg_cmH2O (give both, or Pavg alone)")
    polyorder = 2
    dt, window, smoothed = _smoothed(d, t, max_gap_s, smoothing_s, polyorder)
    residual = np.concatenate([v - s for _, v, s in smoothed])
    sigma = noise_sigma_um(residual, window, polyorder)
    threshold = (
        min_amplitude_um
        if min_amplitude_um is not None
        else max(noise_factor * sigma, _MIN_PROMINENCE_FRACTION * float(np.nanmedian(d)))
    )
    passive, displacement = None, None
    note = NO_PRESSURE_NOTE
    if pavg_cmH2O is not None:
        excursion = max(3 * sigma, threshold / 2)
        passive = fit_passive(d, t, pavg_cmH2O, dP_cmH2O, excursion_um=excursion)
        note = passive.note
        if passive.applied:
            displacement = passive_displacement_um(passive, pavg_cmH2O, dP_cmH2O)
            d = d - displacement
            if np.count_nonzero(np.isfinite(d)) < 3:
                raise InputError("pavg_cmH2O: expected finite pressures at tracked samples")
            dt, window, smoothed = _smoothed(d, t, max_gap_s, smoothing_s, polyorder)
    plateau = max(window, round(plateau_s / dt))
    # the smoothed trace's difference over a plateau carries 2 h0 of the noise variance
    flat_um = 4 * sigma * math.sqrt(2 * savgol_coeffs(window, polyorder)[window // 2])
    rows = [
        row
        for t0, v, s in smoothed
        for row in _segment_contractions(
            v, s, t0, dt, threshold, window, plateau, flat_um, relaxed_fraction, length_mm
        )
    ]
    # Typed columns even without a row: a run with no contraction is a table, not an error.
    table = pd.DataFrame(rows, columns=list(COLUMNS)).astype(
        {c: bool if u == "bool" else float for c, u in COLUMNS.items()}
    )
    if displacement is not None and len(table):
        _add_passive(table, t, displacement, length_mm)
    table.attrs.update(
        units=dict(COLUMNS),
        noise_sigma_um=sigma,
        threshold_um=threshold,
        passive=dataclasses.asdict(passive) if passive is not None else None,
        note=note,
    )
    log.debug(
        "%d contractions (noise sigma %.2f um, threshold %.2f um)", len(table), sigma, threshold
    )
    return table


def _diameter_stats(diameter_um: np.ndarray, time_s: np.ndarray | None) -> tuple[float, ...]:
    """(mean, max, min) of the finite diameters; the mean time-weighted when times are given."""
    ok = np.isfinite(diameter_um)
    if not ok.any():
        return math.nan, math.nan, math.nan
    d = diameter_um[ok]
    if time_s is not None and d.size > 1:
        t = time_s[ok]
        mean = float(np.trapezoid(d, t) / (t[-1] - t[0]))
    else:
        mean = float(d.mean())
    return mean, float(d.max()), float(d.min())


def summarize(
    contractions: pd.DataFrame,
    duration_s: float,
    *,
    diameter_um: Sequence[float] | np.ndarray | None = None,
    time_s: Sequence[float] | np.ndarray | None = None,
    passive_diameter_um: float | None = None,
) -> dict[str, float]:
    """Per-window (or per-stage) figures from ``find_contractions``'s rows for that window.

    Parameters
    ----------
    contractions : the contractions of the window (columns ``COLUMNS``).
    duration_s : the window's length, s.
    diameter_um, time_s : (N,) the window's diameter trace (um) and, optionally, its times
        (s; the mean diameter is then time-weighted, for uneven sampling).
    passive_diameter_um : the passive (Ca-free) diameter, um, for the tone.

    Returns
    -------
    dict with the keys of ``SUMMARY_UNITS``: ``frequency`` = contractions whose onset was seen
    (finite ``t_start``) per minute; ``EF``, ``EDD``, ``ESD``, ``amplitude``, ``stroke_volume``
    and ``contraction_time`` the means over contractions where they are finite;
    ``relaxation_time`` and ``half_relaxation_time`` the means over complete contractions;
    ``FPF`` = EF x frequency (fractional pump flow, per min; 0 when there is no contraction);
    ``D_mean``, ``D_max``, ``D_min`` of the trace (NaN without one); ``tone`` = 1 - EDD /
    passive diameter, with the mean diameter standing in for EDD when nothing contracted
    (NaN without a passive diameter); counts ``n_contractions``, ``n_complete``,
    ``n_incomplete``.
    """
    if not isinstance(contractions, pd.DataFrame) or not set(COLUMNS) <= set(contractions):
        raise InputError(
            f"contractions: expected the DataFrame of find_contractions (columns {list(COLUMNS)})"
        )
    duration_s = _positive("duration_s", duration_s)
    if passive_diameter_um is not None:
        passive_diameter_um = _positive("passive_diameter_um", passive_diameter_um)
    d_stats: tuple[float, ...] = (math.nan, math.nan, math.nan)
    if diameter_um is not None:
        d = np.asarray(diameter_um, dtype=float)
        t = None
        if time_s is not None:
            d, t = _as_trace(d, time_s)
        elif d.ndim != 1:
            raise InputError(f"diameter_um: expected a 1-D array, got shape {d.shape}")
        d_stats = _diameter_stats(d, t)
    c = contractions
    complete = c["complete"].to_numpy(dtype=bool)
    n_onsets = int(np.isfinite(c["t_start"].to_numpy(dtype=float)).sum())
    frequency = n_onsets / duration_s * 60.0

    def mean(column: str, rows: np.ndarray | slice = slice(None)) -> float:
        values = c[column].to_numpy(dtype=float)[rows]
        values = values[np.isfinite(values)]
        return float(values.mean()) if values.size else math.nan

    ef = mean("EF")
    edd = mean("EDD")
    diastolic = edd if math.isfinite(edd) else d_stats[0]
    return {
        "duration_s": duration_s,
        "n_contractions": len(c),
        "n_complete": int(complete.sum()),
        "n_incomplete": int((~complete).sum()),
        "frequency": frequency,
        "EF": ef,
        "FPF": ef * frequency if n_onsets else 0.0,
        "EDD": edd,
        "ESD": mean("ESD"),
        "amplitude": mean("amplitude"),
        "stroke_volume": mean("stroke_volume"),
        "contraction_time": mean("contraction_time"),
        "relaxation_time": mean("relaxation_time", complete),
        "half_relaxation_time": mean("half_relaxation_time", complete),
        "D_mean": d_stats[0],
        "D_max": d_stats[1],
        "D_min": d_stats[2],
        "passive_diameter": passive_diameter_um if passive_diameter_um is not None else math.nan,
        "tone": 1 - diastolic / passive_diameter_um if passive_diameter_um else math.nan,
    }


def summarize_stages(
    diameter_um: Sequence[float] | np.ndarray,
    time_s: Sequence[float] | np.ndarray,
    stage_index: Sequence[float] | np.ndarray,
    stage_names: Sequence[str],
    *,
    passive_stage: str | None = None,
    passive_diameter_um: float | None = None,
    **detection: object,
) -> pd.DataFrame:
    """A Table 2-style summary: one row per protocol stage, columns ``SUMMARY_UNITS``.

    Contractions are detected once over the whole trace (``find_contractions`` with the
    ``detection`` keywords, e.g. ``length_mm``, or ``pavg_cmH2O`` at the sample times to
    separate passive distension), then each belongs to the stage of its onset
    (of its minimum when the onset was not seen). A stage lasts from its first sample to its
    last plus one median sampling interval.

    Parameters
    ----------
    diameter_um, time_s : (N,) the trace, um and s.
    stage_index : (N,) stage of each sample (an index into ``stage_names``).
    stage_names : names of the stages, by index.
    passive_stage : name of a Ca-free stage whose diameter is the passive diameter. With
        ``pavg_cmH2O`` among the ``detection`` keywords and a stage that moved Pavg (its
        2-98 % range at least 1 cmH2O), the passive diameter of each stage is read off a
        line D = a + b Pavg fitted to that stage's samples, at the stage's mean Pavg
        (:func:`passive_at_pressure`): the passive diameter at each transmural pressure;
        else the stage's mean diameter serves every stage.
    passive_diameter_um : the passive diameter, um (instead of ``passive_stage``), at every
        Pavg.

    Returns
    -------
    DataFrame indexed by stage name (index name ``stage``), stages in order of appearance;
    ``.attrs["units"]`` gives the units, ``.attrs["passive_source"]`` a sentence saying where
    the passive diameter came from ("" without one). The tables of several vessels concatenate
    (``pd.concat({vessel: table, ...}, names=["vessel"])``) into a cohort table.
    """
    d, t = _as_trace(diameter_um, time_s)
    try:
        stages = np.asarray(stage_index, dtype=float)
    except (TypeError, ValueError):
        raise InputError("stage_index: expected a 1-D array of stage indices") from None
    if stages.shape != d.shape:
        raise InputError(f"stage_index: expected shape {d.shape}, got {stages.shape}")
    names = list(stage_names)
    present = pd.unique(stages[np.isfinite(stages)])
    bad = [s for s in present if s != int(s) or not 0 <= s < len(names)]
    if bad:
        raise InputError(
            f"stage_index: {bad[0]} is not an index into stage_names ({len(names)} names)"
        )
    if passive_stage is not None and passive_diameter_um is not None:
        raise InputError("passive_stage, passive_diameter_um: give one of them, not both")
    pavg = detection.get("pavg_cmH2O")
    pavg = None if pavg is None else np.asarray(pavg, dtype=float)
    passive_of: dict[float, float | None] = {s: passive_diameter_um for s in present}
    source = f"given: {passive_diameter_um:.4g} µm at every Pavg" if passive_diameter_um else ""
    if passive_stage is not None:
        check_passive_stage(passive_stage, names)
        in_passive = stages == names.index(passive_stage)
        if not in_passive.any():
            raise InputError(f"passive_stage: no samples in stage {passive_stage!r}")
        passive_of, source = passive_at_pressure(d, t, stages, in_passive, pavg, passive_stage)
    table = find_contractions(d, t, **detection)
    onset = table["t_start"].where(np.isfinite(table["t_start"]), table["t_min"]).to_numpy()
    sample = np.clip(np.searchsorted(t, onset, side="right") - 1, 0, t.size - 1)
    of_stage = stages[sample]
    dt = float(np.median(np.diff(t)))
    rows = {}
    for s in present:
        mask = stages == s
        duration = float(t[mask][-1] - t[mask][0] + dt)
        rows[names[int(s)]] = summarize(
            table[of_stage == s],
            duration,
            diameter_um=d[mask],
            time_s=t[mask],
            passive_diameter_um=passive_of.get(s),
        )
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "stage"
    out.attrs["units"] = dict(SUMMARY_UNITS)
    out.attrs["passive_source"] = source
    return out


PASSIVE_PRESSURE_RANGE_cmH2O = 1.0
"""A passive stage whose Pavg spans at least this (2-98 %) gives a passive relation."""


def check_passive_stage(passive_stage: str, names: Sequence[str]) -> None:
    """Refuse a passive stage (``elps-process --passive-stage``) that is not one of the run's
    stage ``names``, with the names it could be."""
    if passive_stage not in names:
        raise InputError(
            f"passive_stage (elps-process --passive-stage): {passive_stage!r} is not a "
            f"stage of this run; expected one of {', '.join(names)}"
        )


def passive_at_pressure(
    diameter_um: np.ndarray,
    time_s: np.ndarray,
    stages: np.ndarray,
    in_passive: np.ndarray,
    pavg_cmH2O: np.ndarray | None,
    passive_stage: str,
) -> tuple[dict[float, float | None], str]:
    """The passive diameter of each stage (by stage index) from a passive stage's samples
    (``in_passive``), and a sentence saying how: a line D = a + b Pavg fitted to them when
    Pavg moved there by :data:`PASSIVE_PRESSURE_RANGE_cmH2O` or more, read at each stage's
    time-weighted mean Pavg (stages outside the fitted range are named: extrapolated);
    else their mean diameter for every stage."""
    d, t = diameter_um, time_s
    mean_d = _diameter_stats(d[in_passive], t[in_passive])[0]
    present = pd.unique(stages[np.isfinite(stages)])
    if pavg_cmH2O is None:
        return {s: mean_d for s in present}, (
            f"the mean diameter of stage {passive_stage!r} ({mean_d:.4g} µm), at every Pavg "
            "(no pressures)"
        )
    p = pavg_cmH2O
    ok = in_passive & np.isfinite(d) & np.isfinite(p)
    lo, hi = np.percentile(p[ok], [2, 98]) if ok.sum() >= 3 else (math.nan, math.nan)
    if not hi - lo >= PASSIVE_PRESSURE_RANGE_cmH2O:
        level = float(np.nanmedian(p[in_passive])) if np.isfinite(p[in_passive]).any() else 0.0
        return {s: mean_d for s in present}, (
            f"the mean diameter of stage {passive_stage!r} ({mean_d:.4g} µm, at Pavg "
            f"{level:.3g} cmH₂O), at every Pavg: the stage held Pavg, so it gives no passive "
            "pressure-diameter relation"
        )
    slope, intercept = np.polyfit(p[ok], d[ok], 1)
    out: dict[float, float | None] = {}
    outside = []
    for s in present:
        mask = (stages == s) & np.isfinite(p)
        level = _diameter_stats(p[mask], t[mask])[0]
        out[s] = float(intercept + slope * level) if math.isfinite(level) else None
        if math.isfinite(level) and not lo <= level <= hi:
            outside.append(f"{level:.3g}")
    text = (
        f"stage {passive_stage!r}: D = {intercept:.4g} µm + {slope:.3g} µm/cmH₂O × Pavg, "
        f"fitted over Pavg {lo:.3g}-{hi:.3g} cmH₂O, at each stage's mean Pavg"
    )
    if outside:
        text += f" (extrapolated at Pavg {', '.join(outside)} cmH₂O)"
    return out, text
