"""Trend fits of windowed quantities: linear and exponential, with confidence intervals,
R², AIC and points excluded by choice.

Models (x is time or any other quantity, y the fitted one):

- ``linear``: ``y = intercept + slope x`` (:func:`scipy.stats.linregress`);
- ``exponential``: ``y = offset + amplitude exp(rate (x - x0))`` with ``x0`` the smallest
  x fitted (fixed, for conditioning), which covers growth (rate > 0) and a rise or decay
  towards a plateau ``offset`` (rate < 0); with ``offset=False`` the plain
  ``y = amplitude exp(rate (x - x0))``. Least squares (:func:`scipy.optimize.curve_fit`)
  from the best start of a grid of rates, each with its linear parameters solved exactly.

Every fit reports its parameters, their standard errors and ``confidence`` intervals
(Student t on the residual degrees of freedom, from the covariance of the fit), R² =
1 - SS_res / SS_tot, the Gaussian log-likelihood AIC = n ln(2 pi SS_res / n) + n + 2 (p + 1)
(p parameters plus the noise variance) and AICc, the points used, the points excluded by
choice and those dropped for being non-finite. A lower AIC is the better model on the same
points; R² alone favours the model with more parameters.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import pandas as pd
from scipy.optimize import OptimizeWarning, curve_fit
from scipy.stats import linregress
from scipy.stats import t as student_t

from elps.errors import InputError

Model = Literal["linear", "exponential"]
PARAMETERS = ("intercept", "slope", "offset", "amplitude", "rate")
"""Parameter names of all models (the columns of :func:`fits_table`)."""
_RATES = np.r_[-np.geomspace(50, 0.01, 100), np.geomspace(0.01, 50, 100)]
"""Start rates of the exponential fit, times the span of x (both signs)."""


@dataclass(frozen=True)
class FitResult:
    """One fitted trend (module docstring). ``params``, ``stderr``, ``ci_low``, ``ci_high``
    map parameter names to values; ``x0`` is the exponential's reference x; ``used``,
    ``excluded`` (by choice) and ``dropped`` (non-finite) are positions in the data given,
    or window numbers for :func:`fit_windows`. ``success`` is False (and the numbers NaN)
    when the fit could not be made; ``message`` says why."""

    model: str
    y: str
    x: str
    params: dict[str, float]
    stderr: dict[str, float]
    ci_low: dict[str, float]
    ci_high: dict[str, float]
    confidence: float
    r2: float
    aic: float
    aicc: float
    rmse: float
    n: int
    x0: float = 0.0
    used: tuple[int, ...] = field(default=())
    excluded: tuple[int, ...] = field(default=())
    dropped: tuple[int, ...] = field(default=())
    selection: str = ""
    success: bool = True
    message: str = ""

    @property
    def formula(self) -> str:
        """The model as text."""
        if self.model == "linear":
            return f"{self.y} = intercept + slope * {self.x}"
        if "offset" in self.params:
            return f"{self.y} = offset + amplitude * exp(rate * ({self.x} - x0))"
        return f"{self.y} = amplitude * exp(rate * ({self.x} - x0))"

    def predict(self, x: np.ndarray | float) -> np.ndarray:
        """The fitted curve at ``x``."""
        x = np.asarray(x, float)
        p = self.params
        if self.model == "linear":
            return p["intercept"] + p["slope"] * x
        return p.get("offset", 0.0) + p["amplitude"] * np.exp(p["rate"] * (x - self.x0))

    def as_dict(self) -> dict:
        """Plain, JSON-ready dict (with the formula)."""
        out = asdict(self)
        out["formula"] = self.formula
        for key in ("used", "excluded", "dropped"):
            out[key] = list(out[key])
        return out


def _prepare(
    x: np.ndarray,
    y: np.ndarray,
    exclude: Sequence[int],
    confidence: float,
    x_name: str,
    y_name: str,
    labels: np.ndarray | None,
    selection: str,
) -> tuple[np.ndarray, np.ndarray, dict[str, object]]:
    """The finite points not excluded by choice (x, y), and the :class:`FitResult` fields
    that describe the fit's data: names, confidence, selection, n, used, excluded, dropped."""
    xa, ya = np.asarray(x, float), np.asarray(y, float)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise InputError(f"x, y: expected two (n,) arrays of one shape, got {xa.shape}, {ya.shape}")
    labels = np.arange(xa.size) if labels is None else np.asarray(labels)
    chosen = np.isin(labels, np.asarray(list(exclude), dtype=labels.dtype))
    finite = np.isfinite(xa) & np.isfinite(ya)
    use = finite & ~chosen
    common = dict(
        y=y_name,
        x=x_name,
        confidence=confidence,
        n=int(use.sum()),
        used=tuple(int(i) for i in labels[use]),
        excluded=tuple(int(i) for i in labels[chosen]),
        dropped=tuple(int(i) for i in labels[~finite & ~chosen]),
        selection=selection,
    )
    return xa[use], ya[use], common


def _scores(y: np.ndarray, fitted: np.ndarray, p: int) -> tuple[float, float, float, float]:
    n = y.size
    ss_res = float(np.sum((y - fitted) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1 - ss_res / ss_tot if ss_tot > 0 else float("nan")
    k = p + 1
    aic = n * math.log(2 * math.pi * max(ss_res, 1e-300) / n) + n + 2 * k
    aicc = aic + 2 * k * (k + 1) / (n - k - 1) if n - k - 1 > 0 else float("nan")
    return r2, aic, aicc, math.sqrt(ss_res / n)


def _failed(model: str, names: tuple[str, ...], message: str, **common) -> FitResult:
    nan = {k: float("nan") for k in names}
    return FitResult(
        model=model,
        params=nan,
        stderr=dict(nan),
        ci_low=dict(nan),
        ci_high=dict(nan),
        r2=float("nan"),
        aic=float("nan"),
        aicc=float("nan"),
        rmse=float("nan"),
        success=False,
        message=message,
        **common,
    )


def _fitted(
    model: str,
    params: dict[str, float],
    stderr: dict[str, float],
    y_used: np.ndarray,
    y_fitted: np.ndarray,
    message: str = "",
    **common,
) -> FitResult:
    """A fit of ``params`` (with ``stderr``) whose curve is ``y_fitted`` at the points used,
    ``y_used``: Student-t CIs on n - len(params) degrees of freedom, R², AIC, AICc, RMSE."""
    q = float(student_t.ppf(0.5 + common["confidence"] / 2, y_used.size - len(params)))
    r2, aic, aicc, rmse = _scores(y_used, y_fitted, len(params))
    return FitResult(
        model=model,
        params=params,
        stderr=stderr,
        ci_low={k: params[k] - q * stderr[k] for k in params},
        ci_high={k: params[k] + q * stderr[k] for k in params},
        r2=r2,
        aic=aic,
        aicc=aicc,
        rmse=rmse,
        message=message,
        **common,
    )


def fit_linear(
    x: np.ndarray,
    y: np.ndarray,
    *,
    exclude: Sequence[int] = (),
    confidence: float = 0.95,
    x_name: str = "x",
    y_name: str = "y",
    labels: np.ndarray | None = None,
    selection: str = "",
) -> FitResult:
    """Straight line ``y = intercept + slope x`` through the finite points not in ``exclude``
    (positions, or ``labels`` when given). Needs at least 3 points."""
    xs, ys, common = _prepare(x, y, exclude, confidence, x_name, y_name, labels, selection)
    names = ("intercept", "slope")
    if xs.size < 3 or np.ptp(xs) == 0:
        return _failed("linear", names, "need at least 3 points at 2 or more x values", **common)
    res = linregress(xs, ys)
    params = {"intercept": float(res.intercept), "slope": float(res.slope)}
    stderr = {"intercept": float(res.intercept_stderr), "slope": float(res.stderr)}
    return _fitted("linear", params, stderr, ys, res.intercept + res.slope * xs, **common)


def _exp_design(u: np.ndarray, rate: float, offset: bool) -> np.ndarray:
    e = np.exp(rate * u)
    return np.column_stack([np.ones_like(u), e]) if offset else e[:, None]


def fit_exponential(
    x: np.ndarray,
    y: np.ndarray,
    *,
    offset: bool = True,
    exclude: Sequence[int] = (),
    confidence: float = 0.95,
    x_name: str = "x",
    y_name: str = "y",
    labels: np.ndarray | None = None,
    selection: str = "",
) -> FitResult:
    """``y = offset + amplitude exp(rate (x - x0))`` (``offset=False``: without ``offset``)
    through the finite points not in ``exclude``; ``x0`` = the smallest x used. Needs one
    point more than it has parameters."""
    xs, ys, common = _prepare(x, y, exclude, confidence, x_name, y_name, labels, selection)
    names = ("offset", "amplitude", "rate") if offset else ("amplitude", "rate")
    x0 = common["x0"] = float(xs.min()) if xs.size else 0.0
    if xs.size < len(names) + 1 or np.ptp(xs) == 0:
        return _failed(
            "exponential",
            names,
            f"need at least {len(names) + 1} points at 2 or more x values",
            **common,
        )
    u = xs - x0
    span = float(np.ptp(u))
    best = (np.inf, 0.0, None)
    for rate in _RATES / span:
        design = _exp_design(u, rate, offset)
        coef, *_ = np.linalg.lstsq(design, ys, rcond=None)
        ss = float(np.sum((design @ coef - ys) ** 2))
        if ss < best[0]:
            best = (ss, rate, coef)
    _, rate0, coef0 = best

    def curve(uu: np.ndarray, *p: float) -> np.ndarray:
        return (p[0] if offset else 0.0) + p[-2] * np.exp(p[-1] * uu)

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", OptimizeWarning)
            popt, pcov = curve_fit(curve, u, ys, p0=[*coef0, rate0], maxfev=20000)
    except (RuntimeError, ValueError) as exc:
        return _failed("exponential", names, f"least squares did not converge: {exc}", **common)
    message = ""
    if any(issubclass(w.category, OptimizeWarning) for w in caught):
        message = "covariance not estimated (parameters not identifiable): no CI"
    params = dict(zip(names, map(float, popt), strict=True))
    err = np.sqrt(np.diag(pcov)) if np.all(np.isfinite(pcov)) else np.full(len(names), np.nan)
    stderr = dict(zip(names, map(float, err), strict=True))
    return _fitted("exponential", params, stderr, ys, curve(u, *popt), message, **common)


def fit_windows(
    windows: pd.DataFrame,
    y: str,
    x: str = "t_mid_s",
    model: Model = "linear",
    *,
    stage: int | str | None = None,
    exclude: Sequence[int] = (),
    confidence: float = 0.95,
    offset: bool = True,
) -> FitResult:
    """Fit column ``y`` of a windows table against column ``x`` (time by default, or any
    other column). ``stage``: only the windows of that stage (index or name). ``exclude``:
    window numbers (the ``window`` column) left out by choice."""
    for name in (x, y):
        if name not in windows.columns:
            raise InputError(
                f"{name!r}: not a column of the windows table; expected one of "
                f"{', '.join(map(str, windows.columns))}"
            )
    if model not in ("linear", "exponential"):
        raise InputError(f"model: expected 'linear' or 'exponential', got {model!r}")
    rows = windows
    selection = "all windows"
    if stage is not None:
        key = "stage_name" if isinstance(stage, str) else "stage"
        rows = windows[windows[key] == stage]
        if rows.empty:
            raise InputError(f"stage: no window of stage {stage!r}")
        selection = f"stage {rows['stage_name'].iloc[0] if 'stage_name' in rows else stage}"
    labels = rows["window"].to_numpy() if "window" in rows else None
    kwargs = dict(
        exclude=exclude,
        confidence=confidence,
        x_name=x,
        y_name=y,
        labels=labels,
        selection=selection,
    )
    if model == "linear":
        return fit_linear(rows[x].to_numpy(), rows[y].to_numpy(), **kwargs)
    return fit_exponential(rows[x].to_numpy(), rows[y].to_numpy(), offset=offset, **kwargs)


FITS_COLUMNS = (
    "y", "x", "model", "selection", "n", "r2", "aic", "aicc", "rmse", "x0", "confidence",
    "n_excluded", "success", "formula",
    *(f"{p}{s}" for p in PARAMETERS for s in ("", "_stderr", "_ci_low", "_ci_high")),
)  # fmt: skip
"""Columns of :func:`fits_table`."""


def fits_table(results: Sequence[FitResult]) -> pd.DataFrame:
    """One row per fit: y, x, model, selection, n, R², AIC, AICc, RMSE, success, formula,
    and each parameter of :data:`PARAMETERS` with its stderr and CI (NaN where the model
    has no such parameter)."""
    rows = []
    for r in results:
        row = {
            "y": r.y,
            "x": r.x,
            "model": r.model,
            "selection": r.selection,
            "n": r.n,
            "r2": r.r2,
            "aic": r.aic,
            "aicc": r.aicc,
            "rmse": r.rmse,
            "x0": r.x0,
            "confidence": r.confidence,
            "n_excluded": len(r.excluded),
            "success": r.success,
            "formula": r.formula,
        }
        for name in PARAMETERS:
            row[name] = r.params.get(name, np.nan)
            row[f"{name}_stderr"] = r.stderr.get(name, np.nan)
            row[f"{name}_ci_low"] = r.ci_low.get(name, np.nan)
            row[f"{name}_ci_high"] = r.ci_high.get(name, np.nan)
        rows.append(row)
    return pd.DataFrame(rows, columns=FITS_COLUMNS)
