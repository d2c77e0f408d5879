"""Propagation of contractions along the vessel, from the diameter at several sites
(``elps.processing.sites.track_sites``).

A lymphangion contraction starts at a pacemaker and travels along the vessel both ways from
it. Per contraction:

1. Contractions are detected at every site (``find_contractions``) and grouped across the
   sites by their end-systole: each contraction of the sites' mean trace takes, at each
   site, the contraction whose end-systole is nearest, within half the median interval
   between contractions.
2. Arrival at a site: the time the falling flank passes half its depth, (EDD + ESD) / 2, from
   a straight line fitted to the site's samples between 20 % and 80 % of the fall (the steep
   middle of the flank: some ten samples at 30 fps, each timed to a fraction of a frame).
3. The arrivals t_k at positions x_k are fitted by a wave from a point source,
   t_k = t0 + |x_k - x_p| / v, by least squares over the pacemaker position x_p between
   the outer sites; a pacemaker at (or beyond) an end makes the times linear in position.
   The V-shaped fit (x_p inside) is kept when it explains the times significantly better
   than the line (F test, p < ``alpha``); otherwise the wave came from the end where it
   arrived first, which is the pacemaker estimate.
4. Velocity v with its standard error from the fit's covariance (the slowness 1/v has
   standard error s; v's is v^2 s), direction: "+x" (towards increasing position), "-x", or
   "both" (from a pacemaker between the sites); "none" when the slowness is not
   significantly above 0 (one-sided t test, p >= ``alpha``): the whole tracked region
   contracted at once, as far as the arrivals resolve (velocity inf).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats

from elps.errors import InputError
from elps.metrics.contractions import find_contractions

COLUMNS: dict[str, str] = {
    "t_min": "s",
    "direction": "",
    "velocity_mm_s": "mm/s",
    "velocity_se_mm_s": "mm/s",
    "pacemaker_mm": "mm",
    "t_pacemaker_s": "s",
    "n_sites": "1",
    "residual_s": "s",
}
"""Columns of :func:`propagation`'s table (besides ``arrival_<k>`` per site, s) and units."""

_FLANK = (0.2, 0.8)
"""Part of the fall (from EDD) fitted by a line to time the half-depth arrival."""


def _arrival(t: np.ndarray, d: np.ndarray, row: pd.Series) -> float:
    """Time the falling flank of one contraction passes (EDD + ESD) / 2 at one site, s."""
    edd, esd, t0, t1 = row["EDD"], row["ESD"], row["t_start"], row["t_min"]
    if not all(map(math.isfinite, (edd, esd, t0, t1))) or edd <= esd:
        return math.nan
    fall = (edd - d) / (edd - esd)
    use = (t >= t0) & (t <= t1) & (fall >= _FLANK[0]) & (fall <= _FLANK[1]) & np.isfinite(d)
    if use.sum() < 3:
        return math.nan
    slope, intercept = np.polyfit(t[use], d[use], 1)
    if slope >= 0:
        return math.nan
    return float(((edd + esd) / 2 - intercept) / slope)


def site_distance_mm(centre_mm: np.ndarray, window_mm: float, source_mm: float) -> np.ndarray:
    """Distance a wave from ``source_mm`` travels to a site that is a window of
    ``window_mm`` centred on ``centre_mm``: the median of |x - source| over the window (a
    site's diameter is the median over its scan lines, so its flank passes half depth when
    half of the window has). |centre - source| unless the source is inside the window."""
    a = centre_mm - window_mm / 2 - source_mm
    b = centre_mm + window_mm / 2 - source_mm
    inside = (a < 0) & (b > 0)
    near = np.minimum(-a, b)
    median_inside = np.where(window_mm / 4 <= near, window_mm / 4, window_mm / 2 - near)
    return np.where(inside, median_inside, np.abs(centre_mm - source_mm))


def _wave_fit(
    x: np.ndarray, a: np.ndarray, window_mm: float, alpha: float
) -> dict[str, float | str]:
    """Fit t = t0 + dist(x, x_p) / v to arrivals ``a`` at sites centred on ``x``, each a
    window of ``window_mm`` (module steps 3-4)."""
    n = x.size
    lo, hi = float(x.min()) - window_mm / 2, float(x.max()) + window_mm / 2

    def lsq(xp: float) -> tuple[float, np.ndarray, np.ndarray]:
        design = np.column_stack([np.ones(n), site_distance_mm(x, window_mm, xp)])
        coef, *_ = np.linalg.lstsq(design, a, rcond=None)
        return float(np.sum((design @ coef - a) ** 2)), coef, design

    # a wave from an end: arrival times linear in position, from the end they rise away from
    end = lo if np.polyfit(x, a, 1)[0] >= 0 else hi
    sse_line, coef_line, design_line = lsq(end)
    best = (sse_line, coef_line, design_line, end, "+x" if end == lo else "-x")
    if n >= 4:

        def sse_of(xp: float) -> float:  # a wave leaves its source: positive slowness only
            sse, coef, _ = lsq(xp)
            return sse if coef[1] > 0 else math.inf

        grid = np.linspace(lo, hi, 201)[1:-1]
        k = int(np.argmin([sse_of(xp) for xp in grid]))
        fine = np.linspace(grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)], 41)
        sse_v, xp = min((sse_of(xp), xp) for xp in fine)
        dof = n - 3
        if not math.isfinite(sse_v):
            significant = False
        elif sse_v > 0:
            f = (sse_line - sse_v) / (sse_v / dof)
            significant = stats.f.sf(f, 1, dof) < alpha
        else:
            significant = sse_line > 0
        if significant:
            sse_v, coef_v, design_v = lsq(xp)
            best = (sse_v, coef_v, design_v, xp, "both")
    sse, coef, design, xp, direction = best
    slowness = coef[1]
    k_params = 3 if direction == "both" else 2
    se = math.nan
    resolved = slowness > 0
    if n > k_params and resolved:
        cov = sse / (n - k_params) * np.linalg.inv(design.T @ design)
        slowness_se = math.sqrt(cov[1, 1])
        se = float(slowness_se / slowness**2)
        # a contraction of the whole vessel at once (no conduction, or faster than the
        # sites resolve) still fits a small slowness of either sign from the noise: only
        # one significantly above 0 is a wave
        resolved = slowness > slowness_se * stats.t.ppf(1 - alpha, n - k_params)
    if not resolved:
        return {"direction": "none", "velocity_mm_s": math.inf, "velocity_se_mm_s": math.nan,
                "pacemaker_mm": math.nan, "t_pacemaker_s": math.nan,
                "residual_s": math.sqrt(sse / n)}  # fmt: skip
    return {
        "direction": direction,
        "velocity_mm_s": float(1 / slowness),
        "velocity_se_mm_s": se,
        "pacemaker_mm": float(xp),
        "t_pacemaker_s": float(coef[0]),
        "residual_s": math.sqrt(sse / n),
    }


def propagation(
    diameter_um: np.ndarray,
    time_s: Sequence[float] | np.ndarray,
    position_mm: Sequence[float] | np.ndarray,
    *,
    window_mm: float | None = None,
    alpha: float = 0.05,
    **detection: object,
) -> pd.DataFrame:
    """Direction, velocity and origin of each contraction from diameters at several sites.

    Parameters
    ----------
    diameter_um : (n_sites, N) inner diameter at each site (um; NaN untracked), e.g.
        ``track_sites(...)["inner_diameter"].unstack("site").to_numpy().T``.
    time_s : (N,) sample times, s (strictly increasing).
    position_mm : (n_sites,) each site's position along the vessel, mm, strictly increasing.
    window_mm : each site's length along the axis, mm (by default the median spacing of the
        sites: windows that tile the tracked region, as ``track_sites`` makes them).
    alpha : significance of the pacemaker-between-the-sites fit over a wave from an end.
    detection : keywords of ``find_contractions`` (e.g. ``pavg_cmH2O``).

    Returns
    -------
    DataFrame, one row per contraction of the sites' mean trace (``COLUMNS``): ``t_min``
    its end-systole, ``arrival_<k>`` the half-depth arrival at site k (s; NaN where the site
    did not show it), ``direction`` ("+x", "-x", "both", "none" for a simultaneous
    contraction, "" with fewer than 3 timed sites), ``velocity_mm_s`` and its standard error
    (NaN with as many parameters as sites), ``pacemaker_mm``, ``t_pacemaker_s`` (the
    fitted wave's time at the pacemaker: t0), ``n_sites`` timed and the RMS ``residual_s``
    of the fit. ``.attrs["position_mm"]`` the sites' positions.
    """
    try:
        d = np.asarray(diameter_um, dtype=float)
        x = np.asarray(position_mm, dtype=float)
    except (TypeError, ValueError):
        raise InputError("diameter_um, position_mm: expected arrays of numbers") from None
    if d.ndim != 2 or d.shape[0] < 2:
        raise InputError(f"diameter_um: expected (n_sites >= 2, N) diameters, got {d.shape}")
    if x.shape != (d.shape[0],) or not np.all(np.isfinite(x)) or np.any(np.diff(x) <= 0):
        raise InputError(
            f"position_mm: expected {d.shape[0]} finite, strictly increasing positions (mm)"
        )
    spacing = float(np.median(np.diff(x)))
    window_mm = spacing if window_mm is None else window_mm
    if not (isinstance(window_mm, int | float) and math.isfinite(window_mm) and window_mm >= 0):
        raise InputError(f"window_mm: expected a length >= 0 (mm), got {window_mm!r}")
    if not 0 < alpha < 1:
        raise InputError(f"alpha: expected a number in (0, 1), got {alpha!r}")
    t = np.asarray(time_s, dtype=float)
    seen = np.isfinite(d).sum(axis=0)
    mean = np.where(seen > 0, np.nansum(d, axis=0) / np.maximum(seen, 1), np.nan)
    reference = find_contractions(mean, t, **detection)
    sites = [find_contractions(row, t, **detection) for row in d]
    gaps = np.diff(reference["t_min"].to_numpy())
    reach = float(np.median(gaps)) / 2 if gaps.size else math.inf
    rows = []
    for _, ref in reference.iterrows():
        arrivals = np.full(x.size, math.nan)
        for k, table in enumerate(sites):
            if not len(table):
                continue
            j = int(np.argmin(np.abs(table["t_min"].to_numpy() - ref["t_min"])))
            if abs(table["t_min"].iloc[j] - ref["t_min"]) <= reach:
                arrivals[k] = _arrival(t, d[k], table.iloc[j])
        ok = np.isfinite(arrivals)
        row: dict[str, object] = {"t_min": ref["t_min"]}
        row |= {f"arrival_{k}": arrivals[k] for k in range(x.size)}
        row |= {"n_sites": int(ok.sum())}
        if ok.sum() >= 3:
            row |= _wave_fit(x[ok], arrivals[ok], window_mm, alpha)
        else:
            row |= {"direction": "", "velocity_mm_s": math.nan, "velocity_se_mm_s": math.nan,
                    "pacemaker_mm": math.nan, "t_pacemaker_s": math.nan,
                    "residual_s": math.nan}  # fmt: skip
        rows.append(row)
    columns = ["t_min", *(f"arrival_{k}" for k in range(x.size)), *list(COLUMNS)[1:]]
    out = pd.DataFrame(rows, columns=columns)
    out.attrs.update(
        units={**COLUMNS, **{f"arrival_{k}": "s" for k in range(x.size)}},
        position_mm=x.tolist(),
    )
    return out


def summarize_propagation(table: pd.DataFrame) -> dict[str, float]:
    """Per-stage figures of :func:`propagation`'s rows for that stage: ``n`` contractions
    timed (a direction found), ``n_simultaneous`` that contracted at once (direction
    "none"), the median velocity (mm/s) and its interquartile range, the share of each
    direction among the timed ones, and the median pacemaker position (mm)."""
    timed = table[table["direction"].isin(["+x", "-x", "both"])]
    v = timed["velocity_mm_s"].to_numpy(float)
    n = len(timed)
    q1, median, q3 = np.percentile(v, [25, 50, 75]) if n else (math.nan,) * 3
    return {
        "n": n,
        "n_simultaneous": int((table["direction"] == "none").sum()),
        "velocity_mm_s": float(median),
        "velocity_iqr_mm_s": float(q3 - q1),
        "share_plus_x": float((timed["direction"] == "+x").mean()) if n else math.nan,
        "share_minus_x": float((timed["direction"] == "-x").mean()) if n else math.nan,
        "share_both": float((timed["direction"] == "both").mean()) if n else math.nan,
        "pacemaker_mm": float(np.median(timed["pacemaker_mm"])) if n else math.nan,
    }
