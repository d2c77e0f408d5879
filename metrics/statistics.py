"""Comparisons of a metric between conditions across vessels (scipy.stats underneath).

The paper's validation (Fig. 6b) compares contraction frequency without flow and under a
steady dP = 1 cmH2O in n = 5 vessels with a paired two-tailed t-test. ``paired_test`` gives
that test with its effect size, confidence interval and a Wilcoxon signed-rank alternative;
``unpaired_test`` compares independent groups (Welch's t, Mann-Whitney U); ``compare_stages``
runs either on a cohort table (one row per vessel and stage, such as the
``summarize_stages`` tables of several vessels concatenated).

Effect sizes: Cohen's d_z = mean(a - b) / SD(a - b) for paired data, Cohen's d with the
pooled SD for independent groups; the Hedges versions multiply by the exact small-sample
correction J(df) = Gamma(df/2) / (sqrt(df/2) Gamma((df - 1)/2)) (Hedges 1981), which
1 - 3 / (4 df - 1) approximates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pandas as pd
from scipy import special, stats

from elps.errors import InputError

Alternative = Literal["two-sided", "less", "greater"]

_EXACT_MAX_N = 50
"""Largest sample for exact Wilcoxon / Mann-Whitney null distributions without ties."""

_PERMUTATION_MAX_N = 13
"""Largest sample for an exhaustive permutation Wilcoxon test when there are ties or zeros."""

_ROUNDING = 1e-9
"""Paired differences whose spread is at most this share of the largest are one value."""


@dataclass(frozen=True)
class PairedTest:
    """Paired comparison of a and b; differences are a - b. Means, SEMs and the CI are in the
    data's unit; ``p`` is the paired t-test's, ``wilcoxon_p`` the signed-rank test's."""

    n: int
    mean_a: float
    sem_a: float
    mean_b: float
    sem_b: float
    mean_difference: float
    sem_difference: float
    ci_low: float
    ci_high: float
    confidence: float
    t: float
    df: int
    p: float
    cohen_dz: float
    hedges_gz: float
    wilcoxon_statistic: float
    wilcoxon_p: float
    wilcoxon_method: str
    alternative: str


@dataclass(frozen=True)
class UnpairedTest:
    """Comparison of independent groups a and b (difference of means a - b): Welch's t-test
    (``p``, Welch-Satterthwaite ``df``), Mann-Whitney U (``mannwhitney_p``) and Hedges' g."""

    n_a: int
    n_b: int
    mean_a: float
    sem_a: float
    mean_b: float
    sem_b: float
    mean_difference: float
    sem_difference: float
    ci_low: float
    ci_high: float
    confidence: float
    t: float
    df: float
    p: float
    cohen_d: float
    hedges_g: float
    mannwhitney_u: float
    mannwhitney_p: float
    mannwhitney_method: str
    alternative: str


def hedges_correction(df: float) -> float:
    """Hedges' exact small-sample bias correction J(df) of a standardised mean difference."""
    if df <= 1:
        return math.nan
    return float(
        math.exp(special.gammaln(df / 2) - special.gammaln((df - 1) / 2)) / math.sqrt(df / 2)
    )


def _values(name: str, values: object) -> np.ndarray:
    try:
        x = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a 1-D array of numbers") from None
    if x.ndim != 1:
        raise InputError(f"{name}: expected a 1-D array, got shape {x.shape}")
    return x


def _check(alternative: str, confidence: float) -> None:
    if alternative not in ("two-sided", "less", "greater"):
        raise InputError(
            f"alternative: expected 'two-sided', 'less' or 'greater', got {alternative!r}"
        )
    if not 0 < confidence < 1:
        raise InputError(f"confidence: expected a number in (0, 1), got {confidence!r}")


def _sem(x: np.ndarray) -> float:
    return float(stats.sem(x)) if x.size > 1 else math.nan


def _has_ties(x: np.ndarray) -> bool:
    return np.unique(x).size < x.size


def _t_fields(x: np.ndarray, y: np.ndarray, res: Any, confidence: float) -> dict[str, float]:
    """The fields both tests report alike: each group's mean and SEM, and the t-test's
    statistic, p and ``confidence`` interval (``res`` from scipy.stats.ttest_rel / _ind; None:
    no t-test, NaN)."""
    ci = res.confidence_interval(confidence_level=confidence) if res is not None else None
    return dict(
        mean_a=float(x.mean()),
        sem_a=_sem(x),
        mean_b=float(y.mean()),
        sem_b=_sem(y),
        ci_low=float(ci.low) if ci is not None else math.nan,
        ci_high=float(ci.high) if ci is not None else math.nan,
        confidence=confidence,
        t=float(res.statistic) if res is not None else math.nan,
        p=float(res.pvalue) if res is not None else math.nan,
    )


def paired_test(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    *,
    alternative: Alternative = "two-sided",
    confidence: float = 0.95,
) -> PairedTest:
    """Paired t-test (scipy.stats.ttest_rel) of a against b, with effect size and Wilcoxon.

    Pairs where either value is NaN are dropped. The confidence interval is that of the mean
    difference a - b (one-sided for a one-sided ``alternative``). The Wilcoxon signed-rank
    test (zeros discarded) is exact for n <= 50 without ties or zero differences; with ties
    or zeros, an exhaustive permutation test for n <= 13, else the normal approximation
    (``wilcoxon_method`` says which).
    """
    x, y = _values("a", a), _values("b", b)
    if x.size != y.size:
        raise InputError(
            f"b: expected as many values as a ({x.size}) for a paired test, got {y.size}"
        )
    _check(alternative, confidence)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    n = x.size
    if n < 2:
        raise InputError(f"a, b: a paired test needs at least 2 complete pairs, got {n}")
    diff = x - y
    # every pair differing by the same amount, to rounding (a run compared with itself, twin
    # runs of one seed): no spread to test the mean against, so no t-test (scipy would give
    # t = inf or 1e16 and p ~ 0, with a precision-loss warning)
    spread = float(np.ptp(diff))
    constant = spread <= _ROUNDING * float(np.max(np.abs(diff)))
    res = None if constant else stats.ttest_rel(x, y, alternative=alternative)
    sd = float(np.std(diff, ddof=1))
    dz = float(diff.mean() / sd) if sd > 0 and not constant else math.nan
    nonzero = diff[diff != 0]
    if nonzero.size == 0:
        w_stat, w_p, method = math.nan, math.nan, "none (all differences zero)"
    else:
        if nonzero.size < diff.size or _has_ties(np.abs(nonzero)):
            if nonzero.size <= _PERMUTATION_MAX_N:
                method, w_method = "permutation", stats.PermutationMethod()
            else:
                method = w_method = "asymptotic"
        else:
            method = w_method = "exact" if n <= _EXACT_MAX_N else "asymptotic"
        w = stats.wilcoxon(x, y, alternative=alternative, method=w_method)
        w_stat, w_p = float(w.statistic), float(w.pvalue)
    return PairedTest(
        n=n,
        mean_difference=float(diff.mean()),
        sem_difference=_sem(diff),
        df=n - 1,
        cohen_dz=dz,
        hedges_gz=dz * hedges_correction(n - 1),
        wilcoxon_statistic=w_stat,
        wilcoxon_p=w_p,
        wilcoxon_method=method,
        alternative=alternative,
        **_t_fields(x, y, res, confidence),
    )


def unpaired_test(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    *,
    alternative: Alternative = "two-sided",
    confidence: float = 0.95,
) -> UnpairedTest:
    """Welch's t-test (scipy.stats.ttest_ind, unequal variances) of a against b, with Hedges'
    g (pooled SD, df = n_a + n_b - 2) and a Mann-Whitney U test (exact without ties for
    samples of at most 50, else the tie-corrected normal approximation). NaNs are dropped;
    the confidence interval is Welch's, of the difference of means a - b."""
    x, y = _values("a", a), _values("b", b)
    _check(alternative, confidence)
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    if x.size < 2 or y.size < 2:
        raise InputError(
            f"a, b: an unpaired test needs at least 2 values in each group, got {x.size} and "
            f"{y.size}"
        )
    res = stats.ttest_ind(x, y, equal_var=False, alternative=alternative)
    df_pooled = x.size + y.size - 2
    pooled = math.sqrt(
        ((x.size - 1) * np.var(x, ddof=1) + (y.size - 1) * np.var(y, ddof=1)) / df_pooled
    )
    d = float((x.mean() - y.mean()) / pooled) if pooled > 0 else math.nan
    exact = not _has_ties(np.concatenate([x, y])) and max(x.size, y.size) <= _EXACT_MAX_N
    method = "exact" if exact else "asymptotic"
    u = stats.mannwhitneyu(x, y, alternative=alternative, method=method)
    return UnpairedTest(
        n_a=x.size,
        n_b=y.size,
        mean_difference=float(x.mean() - y.mean()),
        sem_difference=math.sqrt(_sem(x) ** 2 + _sem(y) ** 2),
        df=float(res.df),
        cohen_d=d,
        hedges_g=d * hedges_correction(df_pooled),
        mannwhitney_u=float(u.statistic),
        mannwhitney_p=float(u.pvalue),
        mannwhitney_method=method,
        alternative=alternative,
        **_t_fields(x, y, res, confidence),
    )


def compare_stages(
    table: pd.DataFrame,
    stage_a: str,
    stage_b: str,
    value: str = "frequency",
    paired: bool = True,
    *,
    vessel: str = "vessel",
    stage: str = "stage",
    alternative: Alternative = "two-sided",
    confidence: float = 0.95,
) -> PairedTest | UnpairedTest:
    """Compare ``value`` between two stages across a cohort.

    ``table`` has one row per vessel and stage, with ``vessel`` and ``stage`` as columns or
    index levels (as ``pd.concat({vessel_id: summarize_stages(...)}, names=["vessel"])``
    gives). Paired: vessels that have a finite value in both stages, matched by vessel
    (``paired_test``, a - b = stage_a - stage_b); unpaired: every value of each stage
    (``unpaired_test``).
    """
    if not isinstance(table, pd.DataFrame):
        raise InputError("table: expected a pandas DataFrame (rows vessel x stage)")
    flat = table.reset_index() if any(n in (vessel, stage) for n in table.index.names) else table
    for column in (vessel, stage, value):
        if column not in flat.columns:
            raise InputError(f"table: no column or index level {column!r}")
    for name, which in (("stage_a", stage_a), ("stage_b", stage_b)):
        if not (flat[stage] == which).any():
            raise InputError(f"{name}: no rows of stage {which!r} in table")
    if flat.duplicated([vessel, stage]).any():
        raise InputError(f"table: more than one row for a ({vessel}, {stage}) pair")
    wide = flat.pivot(index=vessel, columns=stage, values=value)
    if paired:
        return paired_test(
            wide[stage_a], wide[stage_b], alternative=alternative, confidence=confidence
        )
    return unpaired_test(
        wide[stage_a], wide[stage_b], alternative=alternative, confidence=confidence
    )
