"""Statistics across vessels against hand-computed textbook values and closed forms."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pandas as pd
import pytest
from scipy import special, stats

from elps.errors import InputError
from elps.metrics.statistics import (
    PairedTest,
    UnpairedTest,
    compare_stages,
    hedges_correction,
    paired_test,
    unpaired_test,
)


def student_p_two_sided(t: float, df: float) -> float:
    """P(|T| >= |t|) for Student's t, from the regularised incomplete beta function."""
    return float(special.betainc(df / 2, 0.5, df / (df + t * t)))


def test_paired_t_against_hand_computation():
    # differences 2, 3, 4: mean 3, SD 1, SEM 1/sqrt(3), t = 3 sqrt(3), df = 2
    a, b = [5.0, 7.0, 9.0], [3.0, 4.0, 5.0]
    r = paired_test(a, b)
    assert isinstance(r, PairedTest)
    assert (r.n, r.df) == (3, 2)
    assert r.mean_a == 7.0 and r.mean_b == 4.0
    assert r.sem_a == pytest.approx(2 / math.sqrt(3))
    assert r.sem_b == pytest.approx(1 / math.sqrt(3))
    assert r.mean_difference == 3.0
    assert r.sem_difference == pytest.approx(1 / math.sqrt(3))
    t = 3 * math.sqrt(3)
    assert r.t == pytest.approx(t)
    # df = 2 has a closed form: p = 1 - t / sqrt(2 + t^2)
    assert r.p == pytest.approx(1 - t / math.sqrt(2 + t * t))
    assert r.p == pytest.approx(0.035098, abs=1e-6)
    # CI: 3 -/+ t(0.975, 2) SEM, t(0.975, 2) = 4.302653 (tables)
    half = 4.302653 / math.sqrt(3)
    assert (r.ci_low, r.ci_high) == (
        pytest.approx(3 - half, abs=1e-5),
        pytest.approx(3 + half, abs=1e-5),
    )
    # d_z = 3 / 1; J(2) = Gamma(1) / (1 * Gamma(1/2)) = 1 / sqrt(pi)
    assert r.cohen_dz == pytest.approx(3.0)
    assert r.hedges_gz == pytest.approx(3 / math.sqrt(math.pi))
    # Wilcoxon, all 3 differences positive: exact two-sided p = 2 / 2^3
    assert r.wilcoxon_method == "exact"
    assert r.wilcoxon_statistic == 0.0
    assert r.wilcoxon_p == pytest.approx(0.25)
    with pytest.raises(dataclasses.FrozenInstanceError):  # a result, not a scratch pad
        r.p = 0.5


def test_paired_one_sided_and_n5_signed_rank_floor():
    a, b = [5.0, 7.0, 9.0], [3.0, 4.0, 5.0]
    greater = paired_test(a, b, alternative="greater")
    assert greater.p == pytest.approx(paired_test(a, b).p / 2)
    assert greater.ci_high == math.inf
    assert paired_test(a, b, alternative="less").p == pytest.approx(1 - greater.p)
    # five vessels, every one lower under flow: the smallest two-sided exact p is 2/32
    r = paired_test([6.1, 7.0, 5.5, 6.4, 6.8], [4.2, 5.1, 4.0, 5.5, 4.4])
    assert r.wilcoxon_p == pytest.approx(0.0625)
    d = np.array([1.9, 1.9, 1.5, 0.9, 2.4])
    t = d.mean() / (d.std(ddof=1) / math.sqrt(5))
    assert r.t == pytest.approx(t)
    assert r.p == pytest.approx(student_p_two_sided(t, 4))
    assert r.wilcoxon_method == "exact"
    # ties among |d| (1, 1 and 2, 2): an exhaustive permutation test, as scipy's own
    r = paired_test([6.0, 7.0, 5.0, 6.0, 8.0], [4.0, 5.0, 4.0, 5.0, 4.0])
    assert r.wilcoxon_method == "permutation"
    ref = stats.wilcoxon([2.0, 2.0, 1.0, 1.0, 4.0], method=stats.PermutationMethod())
    assert r.wilcoxon_p == pytest.approx(ref.pvalue)
    assert r.wilcoxon_p == pytest.approx(0.0625)  # still all positive: 2 of 2^5 sign patterns


def test_paired_drops_incomplete_pairs_and_checks_input():
    r = paired_test([5.0, 7.0, np.nan, 9.0], [3.0, 4.0, 1.0, 5.0])
    assert r.n == 3 and r.t == pytest.approx(3 * math.sqrt(3))
    with pytest.raises(InputError, match=r"b: expected as many values as a \(3\).*got 2"):
        paired_test([1, 2, 3], [1, 2])
    with pytest.raises(InputError, match=r"b: expected as many values as a \(2\).*got 3"):
        paired_test([1, 2], [1, 2, 3])
    big = np.arange(300.0)  # any size: 300 pairs, each b half a
    assert paired_test(big, big / 2).n == 300
    with pytest.raises(InputError, match="at least 2"):
        paired_test([1.0, np.nan], [2.0, 3.0])
    with pytest.raises(InputError, match="alternative"):
        paired_test([1, 2, 3], [2, 3, 5], alternative="bigger")
    for confidence in (0.0, 1.0, -0.5, 95.0):
        with pytest.raises(InputError, match="confidence: expected a number in"):
            paired_test([1, 2, 3], [2, 3, 5], confidence=confidence)
    with pytest.raises(InputError, match="a"):
        paired_test([[1, 2], [3, 4]], [1, 2])
    zero = paired_test([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert math.isnan(zero.wilcoxon_p) and zero.wilcoxon_method.startswith("none")


def test_pairs_that_all_differ_by_one_amount_have_no_t_test_and_no_warning():
    """Twin runs of one seed: every pair differs by the same amount, to rounding. There is no
    spread to test the mean against: t, p, the interval and dz are NaN (scipy's t-test would
    give t = inf or ~1e16, p ~ 0, and a precision-loss warning on stderr)."""
    a = np.array([0.1 + 0.2, 0.3, 0.3])  # differences 0.3 and 0.30000000000000004
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        twins = paired_test(a, np.zeros(3))
        constant = paired_test([700.1, 700.1], [650.3, 650.3])
    for r in (twins, constant):
        assert math.isnan(r.t) and math.isnan(r.p) and math.isnan(r.cohen_dz)
        assert math.isnan(r.ci_low) and math.isnan(r.ci_high) and r.df == r.n - 1
    assert constant.mean_difference == pytest.approx(49.8)
    # a real spread, however small against the mean, is tested
    assert paired_test([1.0, 1.0 + 1e-6, 1.0], [0.0, 0.0, 0.0]).p < 1e-5


def test_welch_against_hand_formula():
    a = np.array([19.0, 22.0, 16.0, 29.0, 24.0])
    b = np.array([20.0, 11.0, 17.0, 12.0])
    r = unpaired_test(a, b)
    assert isinstance(r, UnpairedTest)
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    t = (a.mean() - b.mean()) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    assert (r.n_a, r.n_b) == (5, 4)
    assert r.t == pytest.approx(t)
    assert r.df == pytest.approx(df)
    assert r.p == pytest.approx(student_p_two_sided(t, df))
    assert r.sem_difference == pytest.approx(math.sqrt(va + vb))
    q = stats.t.ppf(0.975, df)
    assert r.ci_low == pytest.approx(a.mean() - b.mean() - q * math.sqrt(va + vb))
    pooled = math.sqrt(((a.size - 1) * a.var(ddof=1) + (b.size - 1) * b.var(ddof=1)) / 7)
    assert r.cohen_d == pytest.approx((a.mean() - b.mean()) / pooled)
    assert r.hedges_g == pytest.approx(r.cohen_d * hedges_correction(7))


def test_mann_whitney_exact_for_complete_separation():
    # U = 0 for a wholly below b: exact two-sided p = 2 / C(6, 3)
    r = unpaired_test([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert r.mannwhitney_method == "exact"
    assert r.mannwhitney_u == 0.0
    assert r.mannwhitney_p == pytest.approx(2 / math.comb(6, 3))
    with pytest.raises(InputError, match="at least 2"):
        unpaired_test([1.0], [2.0, 3.0])


def test_hedges_correction_exact_and_approximate():
    # J(4) = Gamma(2) / (sqrt(2) Gamma(3/2)) = 2 / sqrt(2 pi)
    assert hedges_correction(4) == pytest.approx(2 / math.sqrt(2 * math.pi))
    for df in (10, 30, 100):
        assert hedges_correction(df) == pytest.approx(1 - 3 / (4 * df - 1), rel=5e-4)
    assert math.isnan(hedges_correction(1))


def cohort_table() -> pd.DataFrame:
    """Five vessels x two stages, as pd.concat of summarize_stages tables gives."""
    freq = {"no_flow": [6.1, 7.0, 5.5, 6.4, 6.8], "flow": [4.2, 5.1, 4.0, 5.5, 4.4]}
    tables = {
        f"seed{k}": pd.DataFrame(
            {"frequency": [freq["no_flow"][k], freq["flow"][k]], "EF": [0.3, 0.25]},
            index=pd.Index(["no_flow", "flow"], name="stage"),
        )
        for k in range(5)
    }
    return pd.concat(tables, names=["vessel"])


def test_compare_stages_pairs_vessels():
    table = cohort_table()
    r = compare_stages(table, "no_flow", "flow")
    ref = paired_test([6.1, 7.0, 5.5, 6.4, 6.8], [4.2, 5.1, 4.0, 5.5, 4.4])
    assert r == ref
    # the same from a flat table whose rows are shuffled
    flat = table.reset_index().sample(frac=1.0, random_state=0)
    assert compare_stages(flat, "no_flow", "flow") == ref
    # a vessel missing a stage is dropped from the paired test
    assert compare_stages(flat.iloc[1:], "no_flow", "flow").n == 4
    unpaired = compare_stages(table, "no_flow", "flow", paired=False)
    assert unpaired == unpaired_test([6.1, 7.0, 5.5, 6.4, 6.8], [4.2, 5.1, 4.0, 5.5, 4.4])


def test_compare_stages_checks_its_table():
    table = cohort_table()
    with pytest.raises(InputError, match="stage_b"):
        compare_stages(table, "no_flow", "ramp")
    with pytest.raises(InputError, match="tone"):
        compare_stages(table, "no_flow", "flow", value="tone")
    with pytest.raises(InputError, match="more than one row"):
        compare_stages(pd.concat([table.reset_index()] * 2), "no_flow", "flow")
    with pytest.raises(InputError, match="table"):
        compare_stages({"a": 1}, "no_flow", "flow")
