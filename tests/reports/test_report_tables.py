"""Report tables. The fits table: a row per fit made, a note per model's formula and one
counting the fits not made (none without). The tracking table: group labels over its
columns (ΔP's and P_avg's errors), errors to 4 decimals. The paired-tests table of a cohort
report: each number to the significant digits its column states (means and differences 3,
SEMs 2, p 2, d_z and p_W 3), a true minus sign; the interval's level in the header (95 %
unless the tests give another)."""

from __future__ import annotations

import dataclasses

import pandas as pd
import pytest

from elps.reports import tables


def test_each_cell_has_its_columns_significant_digits():
    tests = pd.DataFrame(
        [
            {
                "unit": "1",
                "n": 6,
                "mean_a": 52.3456,
                "sem_a": 1.23456,
                "mean_b": 48.7654,
                "sem_b": 0.98765,
                "mean_difference": -3.5802,
                "ci_low": -5.9259,
                "ci_high": -1.2345,
                "t": -3.0123,
                "df": 5.0,
                "p": 0.029876,
                "cohen_dz": -1.2298,
                "wilcoxon_p": 0.03906,
                "stage_a": "no_flow",
                "stage_b": "flow",
            }
        ],
        index=["EF"],
    )
    table = tables.tests_table(tests, "Paired tests")
    assert table.header[2:5] == ("no_flow", "flow", "difference [95 % CI]")
    (row,) = table.rows
    with pytest.raises(dataclasses.FrozenInstanceError):  # a table is a value
        table.caption = "Other tests"
    assert row == (
        "EF",
        "6",
        "52.3 ± 1.2",
        "48.8 ± 0.99",
        "−3.58 [−5.93, −1.23]",
        "−3.01 (5)",
        "0.03",
        "−1.23",
        "0.0391",
    )


def test_the_tracking_table_groups_its_columns_under_each_pressure():
    tracking = pd.DataFrame(
        {
            "n_ticks": [1600, 3200],
            "dP_mean_error": [0.00123, -0.0004],
            "dP_rms_error": [0.01, 0.012345],
            "dP_max_abs_error": [0.05, 0.06],
            "Pavg_mean_error": [-0.002, 0.0],
            "Pavg_rms_error": [0.02, 0.021],
            "Pavg_max_abs_error": [0.1, 0.11],
        },
        index=["flow", "all"],
    )
    table = tables.tracking_table(tracking, "Tracking", 2.0)
    assert [span for _, span in table.groups] == [2, 3, 3]  # stage, ticks | ΔP | P_avg
    assert sum(span for _, span in table.groups) == len(table.header)
    assert table.rows[0] == (
        "flow", "1600", "0.0012", "0.0100", "0.0500", "−0.0020", "0.0200", "0.1000"
    )  # fmt: skip
    assert table.rows[1][0] == "whole run"


def test_the_fits_table_counts_the_fits_not_made_only_when_there_are_some():
    fits = pd.DataFrame(
        [
            {
                "y": "Q_mean",
                "selection": "stage flow",
                "model": "linear",
                "n": 12,
                "r2": 0.98765,
                "aicc": -40.123,
                "rmse": 0.0123,
                "formula": "Q_mean = intercept + slope * t_s",
            }
        ]
    )
    units = {"Q_mean": "uL/min"}
    made = tables.fits_table(fits, "Fits", units, not_made=0)
    assert made.notes == ("linear: y = intercept + slope * t_s.",)
    assert made.rows[0][:5] == ("flow Q", "stage flow", "linear", "12", "0.988")
    two_missing = tables.fits_table(fits, "Fits", units, not_made=2).notes
    assert two_missing == (made.notes[0], tables.NOT_MADE.format(n=2))


def test_only_the_duration_row_of_the_metrics_table_has_three_digits():
    """Every other quantity keeps four significant digits (one after ``duration_s`` in the
    alphabet as much as one before it)."""
    metrics = pd.DataFrame(
        {"duration_s": [5.9994], "frequency": [12.3456], "stroke_volume": [0.123456]},
        index=["a"],
    )
    rows = tables.metrics_table(metrics, "m").rows
    assert [row[1] for row in rows] == ["6", "12.35", "0.1235"]
