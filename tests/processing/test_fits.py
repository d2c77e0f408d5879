"""Trend fits: parameters, confidence intervals, R², AIC and exclusions against hand
computations and known curves."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import t as student_t

from elps.errors import InputError
from elps.processing.fits import (
    PARAMETERS,
    fit_exponential,
    fit_linear,
    fit_windows,
    fits_table,
)


def test_linear_fit_matches_the_textbook_formulas():
    rng = np.random.default_rng(0)
    x = np.linspace(0, 180, 36)
    y = 2.0 + 0.5 * x + rng.normal(0, 3, x.size)
    fit = fit_linear(x, y, x_name="t_s", y_name="Q")
    n = x.size
    sxx = np.sum((x - x.mean()) ** 2)
    slope = np.sum((x - x.mean()) * (y - y.mean())) / sxx
    intercept = y.mean() - slope * x.mean()
    ssr = np.sum((y - intercept - slope * x) ** 2)
    se_slope = math.sqrt(ssr / (n - 2) / sxx)
    se_intercept = se_slope * math.sqrt(np.mean(x**2))
    q = student_t.ppf(0.975, n - 2)
    assert fit.params["slope"] == pytest.approx(slope)
    assert fit.params["intercept"] == pytest.approx(intercept)
    assert fit.stderr["slope"] == pytest.approx(se_slope)
    assert fit.stderr["intercept"] == pytest.approx(se_intercept)
    assert fit.ci_low["slope"] == pytest.approx(slope - q * se_slope)
    assert fit.ci_high["intercept"] == pytest.approx(intercept + q * se_intercept)
    assert fit.r2 == pytest.approx(1 - ssr / np.sum((y - y.mean()) ** 2))
    assert fit.aic == pytest.approx(n * math.log(2 * math.pi * ssr / n) + n + 2 * 3)
    assert fit.aicc == pytest.approx(fit.aic + 2 * 3 * 4 / (n - 4))
    assert fit.formula == "Q = intercept + slope * t_s"
    np.testing.assert_allclose(fit.predict(x), intercept + slope * x)


def test_linear_confidence_intervals_cover_at_their_level():
    rng = np.random.default_rng(1)
    x = np.linspace(0, 10, 12)
    hits = 0
    trials = 400
    for _ in range(trials):
        fit = fit_linear(x, 1.0 + 0.3 * x + rng.normal(0, 1, x.size), confidence=0.9)
        hits += fit.ci_low["slope"] <= 0.3 <= fit.ci_high["slope"]
    assert 0.86 <= hits / trials <= 0.94


def test_exponential_recovers_a_rise_to_a_plateau():
    rng = np.random.default_rng(2)
    x = np.linspace(60, 240, 36)
    truth = {"offset": 0.35, "amplitude": -0.3, "rate": -0.02}
    y = 0.35 - 0.3 * np.exp(-0.02 * (x - 60)) + rng.normal(0, 0.005, x.size)
    fit = fit_exponential(x, y, y_name="tau_w", x_name="t_s")
    assert fit.success and fit.x0 == 60
    for name, value in truth.items():
        assert fit.ci_low[name] <= value <= fit.ci_high[name]
        assert fit.params[name] == pytest.approx(value, rel=0.1)
    line = fit_linear(x, y)
    assert fit.r2 > line.r2 and fit.aic < line.aic  # the levelling-off curve, as in Fig. 7
    assert fit.formula == "tau_w = offset + amplitude * exp(rate * (t_s - x0))"
    # the curve the formula states, with the fitted numbers (at x0 and 50 s after it)
    p = fit.params
    np.testing.assert_allclose(
        fit.predict(np.array([60.0, 110.0])),
        [p["offset"] + p["amplitude"], p["offset"] + p["amplitude"] * math.exp(50 * p["rate"])],
    )


def test_exponential_without_offset_and_aic_prefers_a_line_for_linear_data():
    x = np.linspace(0, 50, 30)
    fit = fit_exponential(x, 2.0 * np.exp(0.03 * x), offset=False)
    assert fit.params == pytest.approx({"amplitude": 2.0, "rate": 0.03}, rel=1e-6)
    assert "offset" not in fit.params and fit.r2 == pytest.approx(1.0)
    rng = np.random.default_rng(3)
    y = 1 + 0.1 * x + rng.normal(0, 0.2, x.size)
    # the exponential (3 parameters) can mimic a line; AIC charges its extra parameter
    assert fit_linear(x, y).aic < fit_exponential(x, y).aic


def test_points_excluded_by_choice_and_non_finite_points():
    x = np.arange(10.0)
    y = 3 * x + 1
    y[[7, 8, 9]] = [0.0, -5.0, 100.0]  # e.g. the last three contractions, left out by choice
    y[2] = np.nan
    fit = fit_linear(x, y, exclude=[7, 8, 9])
    assert fit.params == pytest.approx({"intercept": 1.0, "slope": 3.0})
    assert fit.excluded == (7, 8, 9) and fit.dropped == (2,)
    assert fit.used == (0, 1, 3, 4, 5, 6) and fit.n == 6


def test_too_few_points_give_a_failed_fit_not_an_exception():
    fit = fit_exponential([0.0, 1.0, 2.0], [1.0, 2.0, 4.0])
    assert not fit.success and "at least 4" in fit.message and math.isnan(fit.r2)
    assert not fit_linear([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]).success  # one x value


def test_x_and_y_must_be_two_flat_arrays_of_one_length():
    message = r"x, y: expected two \(n,\) arrays of one shape, got \(3, 2\), \(3, 2\)"
    with pytest.raises(InputError, match=message):
        fit_linear(np.ones((3, 2)), np.ones((3, 2)))
    with pytest.raises(InputError, match=r"got \(4,\), \(3,\)"):
        fit_exponential(np.arange(4.0), np.arange(3.0))


def _windows():
    t = np.arange(0, 240, 5) + 2.5
    stage = (t > 60).astype(int)
    q = np.where(stage == 1, (t - 60) * 0.98, 0.02 * np.sin(t))
    return pd.DataFrame(
        {
            "window": np.arange(t.size),
            "stage": stage,
            "stage_name": np.where(stage == 1, "ramp", "equilibrate"),
            "t_mid_s": t,
            "Q_mean": q,
            "dP": t / 80,
        }
    )


def test_fit_windows_by_stage_exclusion_and_against_another_quantity():
    w = _windows()
    fit = fit_windows(w, "Q_mean", stage="ramp")
    assert fit.selection == "stage ramp" and fit.n == (w.stage == 1).sum()
    assert fit.params["slope"] == pytest.approx(0.98) and fit.r2 == pytest.approx(1.0)
    last3 = tuple(w.window[w.stage == 1].iloc[-3:])
    fit = fit_windows(w, "Q_mean", stage=1, exclude=last3)
    assert fit.excluded == last3 and fit.n == (w.stage == 1).sum() - 3
    fit = fit_windows(w, "Q_mean", x="dP", stage="ramp")  # flow against dP
    assert fit.params["slope"] == pytest.approx(0.98 * 80)
    with pytest.raises(InputError, match="'tau'"):
        fit_windows(w, "tau")
    with pytest.raises(InputError, match="no window of stage"):
        fit_windows(w, "Q_mean", stage="hold")
    with pytest.raises(InputError, match="model"):
        fit_windows(w, "Q_mean", model="power")


def test_fits_table_has_one_row_per_fit_and_every_parameter():
    w = _windows()
    table = fits_table(
        [fit_windows(w, "Q_mean", stage="ramp", model=m) for m in ("linear", "exponential")]
    )
    assert table["model"].tolist() == ["linear", "exponential"]
    for name in PARAMETERS:
        assert {name, f"{name}_stderr", f"{name}_ci_low", f"{name}_ci_high"} <= set(table)
    assert np.isnan(table.loc[0, "rate"]) and np.isnan(table.loc[1, "slope"])
    assert table.loc[0, "r2"] == pytest.approx(1.0)


def test_a_failed_exponential_fit_reports_its_reference_x():
    """``x0`` is the smallest x used, also when the fit fails for too few points; with no
    point at all it keeps the default 0 (as a linear fit's), not a made-up x."""
    assert fit_exponential([2.5, 1.5, 3.0], [1.0, 2.0, 4.0]).x0 == 1.5
    empty = fit_exponential([np.nan, 1.0], [1.0, np.nan])
    assert not empty.success and empty.n == 0 and empty.x0 == 0.0
    assert empty.as_dict()["x0"] == 0.0
