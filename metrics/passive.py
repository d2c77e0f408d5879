"""The passive pressure-diameter relation of a run, estimated from the run itself, so that
diameter changes the pressures explain are not taken for contractions.

A vessel distends passively with its transmural pressure (Pavg) and, where the diameter is
read off the middle of the segment, with the pressure gradient along it (dP). Where a run
moves them (sines, steps, in-vivo waveforms), the diameter follows, and a dip of Pavg is a
diameter minimum that a detector of contractions would count. :func:`fit_passive` fits

    D(t) = a + b (Pavg(t) - Pavg_ref) + c (dP(t) - dP_ref) + drift(t)

by least squares to the samples outside contractions: ``drift`` a Legendre polynomial in
time with one degree per ``drift_s`` (slow dilation, tone, the shear response: slower than
the pressures' swings), contractions removed iteratively as the residual's negative
excursions (a contraction only narrows the vessel) with a margin around each. A pressure
enters the fit only where it moved: its 2-98 % range at least ``min_range_cmH2O``; else its
slope is 0 and the run is analysed as it is. :func:`passive_displacement_um` is the
passive part b (Pavg - Pavg_ref) + c (dP - dP_ref) to subtract: the rest is the active
component (``elps.metrics.contractions.find_contractions`` with ``pavg_cmH2O``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import legendre

from elps.errors import InputError

_ITERATIONS = 5
_MARGIN_BEFORE_S = 0.5
_MARGIN_AFTER_S = 1.0
"""Samples this close before / after a contraction's excursion are left out too (its onset,
relaxation tail)."""


@dataclass(frozen=True)
class PassiveFit:
    """The passive relation of one run. ``slope_um_per_cmH2O`` dD/dPavg and
    ``dP_slope_um_per_cmH2O`` dD/d(dP) (0 for a pressure that did not move, see ``applied``
    and ``note``); ``pavg_ref_cmH2O``, ``dP_ref_cmH2O`` the medians the displacement is
    measured from; ``pavg_range_cmH2O``, ``dP_range_cmH2O`` the 2-98 % ranges;
    ``n_samples`` the samples fitted (outside contractions), ``residual_sigma_um`` their
    residual's SD; ``applied`` whether any pressure entered the fit."""

    slope_um_per_cmH2O: float
    dP_slope_um_per_cmH2O: float
    pavg_ref_cmH2O: float
    dP_ref_cmH2O: float
    pavg_range_cmH2O: float
    dP_range_cmH2O: float
    n_samples: int
    residual_sigma_um: float
    applied: bool
    note: str


def _pressure(name: str, value: object, size: int) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a 1-D array of pressures (cmH2O)") from None
    if p.shape != (size,):
        raise InputError(
            f"{name}: expected one pressure per diameter sample ({size}), got shape {p.shape}"
        )
    if np.any(np.isinf(p)):
        raise InputError(f"{name}: expected finite pressures or NaN (inf found)")
    return p


def _range(p: np.ndarray) -> float:
    lo, hi = np.percentile(p, [2, 98])
    return float(hi - lo)


def fit_passive(
    diameter_um: np.ndarray,
    time_s: np.ndarray,
    pavg_cmH2O: np.ndarray,
    dP_cmH2O: np.ndarray | None = None,
    *,
    excursion_um: float,
    min_range_cmH2O: float = 0.5,
    drift_s: float = 30.0,
) -> PassiveFit:
    """Fit the passive relation (module docstring) to one trace.

    Parameters
    ----------
    diameter_um, time_s : (N,) the trace (um; NaN untracked) and its times (s, increasing).
    pavg_cmH2O, dP_cmH2O : (N,) transmural pressure and pressure gradient at the sample
        times, cmH2O (NaN where unknown: those samples are not fitted).
    excursion_um : a stretch whose residual (over 0.5 s) lies this far below the fit is in a
        contraction, um (``find_contractions`` gives 3 noise sigmas, and at least half its
        detection threshold: a noise-free trace has no noise to scale by).
    min_range_cmH2O : a pressure enters the fit only if its 2-98 % range is at least this.
    drift_s : one degree of the drift polynomial per this many seconds (at least 1).
    """
    try:
        d = np.asarray(diameter_um, dtype=float)
        t = np.asarray(time_s, dtype=float)
    except (TypeError, ValueError):
        raise InputError("diameter_um, time_s: expected 1-D arrays of numbers") from None
    if d.ndim != 1 or t.shape != d.shape:
        raise InputError(f"time_s: expected one time per diameter sample, got {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError("time_s: expected finite, strictly increasing times")
    if not (isinstance(excursion_um, int | float) and excursion_um > 0):
        raise InputError(f"excursion_um: expected a positive length (um), got {excursion_um!r}")
    pavg = _pressure("pavg_cmH2O", pavg_cmH2O, d.size)
    dp = _pressure("dP_cmH2O", dP_cmH2O, d.size) if dP_cmH2O is not None else None
    ok = np.isfinite(d) & np.isfinite(pavg) & (np.isfinite(dp) if dp is not None else True)
    if ok.sum() < 10:
        raise InputError("pavg_cmH2O: expected finite pressures at 10 or more tracked samples")
    pressures = {"Pavg": pavg} | ({"dP": dp} if dp is not None else {})
    refs = {k: float(np.median(p[ok])) for k, p in pressures.items()}
    ranges = {k: _range(p[ok]) for k, p in pressures.items()}
    moved = [k for k in pressures if ranges[k] >= min_range_cmH2O]
    slopes = dict.fromkeys(pressures, 0.0)
    fmt = ", ".join(f"{k} range {ranges[k]:.2f} cmH2O" for k in pressures)
    if not moved:
        return PassiveFit(
            0.0, 0.0 if dp is not None else math.nan, refs["Pavg"], refs.get("dP", math.nan),
            ranges["Pavg"], ranges.get("dP", math.nan), 0, math.nan, False,
            f"no passive pressure-diameter correction: the pressures held ({fmt}, below "
            f"{min_range_cmH2O} cmH2O); every diameter minimum above the threshold counts",
        )  # fmt: skip
    tt, dd = t[ok], d[ok]
    duration = float(tt[-1] - tt[0])
    degree = int(np.clip(round(duration / drift_s), 1, 20))
    u = 2 * (tt - tt[0]) / max(duration, 1e-9) - 1
    columns = [legendre.legvander(u, degree)] + [
        (pressures[k][ok] - refs[k])[:, None] for k in moved
    ]
    design = np.hstack(columns)
    dt = float(np.median(np.diff(tt)))
    smooth = max(1, round(0.5 / dt))
    before, after = round(_MARGIN_BEFORE_S / dt), round(_MARGIN_AFTER_S / dt)
    use = np.ones(dd.size, dtype=bool)
    for _ in range(_ITERATIONS):
        coef = np.linalg.lstsq(design[use], dd[use], rcond=None)[0]
        residual = dd - design @ coef
        # a contraction narrows: a run of residuals well below the fit, smoothed over 0.5 s
        low = np.flatnonzero(
            np.convolve(residual, np.ones(smooth) / smooth, mode="same") < -excursion_um
        )
        cover = np.zeros(dd.size + 1, dtype=int)
        np.add.at(cover, np.clip(low - before, 0, dd.size), 1)
        np.add.at(cover, np.clip(low + after + 1, 0, dd.size), -1)
        excluded = np.cumsum(cover)[:-1] > 0
        new_use = ~excluded
        if new_use.sum() < design.shape[1] * 5 or np.array_equal(new_use, use):
            break
        use = new_use
    coef = np.linalg.lstsq(design[use], dd[use], rcond=None)[0]
    residual = dd[use] - design[use] @ coef
    for k, c in zip(moved, coef[degree + 1 :], strict=True):
        slopes[k] = float(c)
    fitted = ", ".join(f"dD/d{k} = {slopes[k]:.2f} um/cmH2O" for k in moved)
    return PassiveFit(
        slopes["Pavg"], slopes["dP"] if dp is not None else math.nan, refs["Pavg"],
        refs.get("dP", math.nan), ranges["Pavg"], ranges.get("dP", math.nan), int(use.sum()),
        float(residual.std()), True,
        f"passive pressure-diameter relation fitted on {int(use.sum())} samples outside "
        f"contractions ({fitted}; {fmt}); contractions are detected on the active component",
    )  # fmt: skip


def passive_displacement_um(
    fit: PassiveFit, pavg_cmH2O: np.ndarray, dP_cmH2O: np.ndarray | None = None
) -> np.ndarray:
    """The passive part of the diameter, b (Pavg - Pavg_ref) + c (dP - dP_ref), um (the dP
    term only where the fit has a dP slope)."""
    out = fit.slope_um_per_cmH2O * (np.asarray(pavg_cmH2O, dtype=float) - fit.pavg_ref_cmH2O)
    c = fit.dP_slope_um_per_cmH2O
    if dP_cmH2O is not None and math.isfinite(c) and c != 0:
        out = out + fit.dP_slope_um_per_cmH2O * (np.asarray(dP_cmH2O, float) - fit.dP_ref_cmH2O)
    return out
