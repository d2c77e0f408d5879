"""``truth_accuracy``: the estimates' errors against the simulator's truth, on tables whose
errors are known by construction (every figure worked out by hand in the comments)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from elps.processing.pipeline import truth_accuracy


def test_errors_of_a_table_with_known_errors():
    windows = pd.DataFrame(
        {
            # largest true flow 40: windows of at least 5 % of it (2) count as relative
            "true_Q_mean": [10.0, -20.0, 0.5, 40.0],
            "Q_mean": [11.0, -19.0, 0.0, 38.0],  # errors 1, 1, -0.5, -2
            "Q_eq9": [12.0, -22.0, 1.5, 44.0],  # errors 2, -2, 1, 4
            "tau_w_peak": [0.3, 0.1, 0.2, 0.5],
            "true_tau_w_peak": [0.2, 0.1, 0.2, 0.4],  # errors 0.1, 0, 0, 0.1
        }
    )
    ticks = pd.DataFrame({"Q_inst": [4.0, 2.0, 4.0, 2.0], "true_Q_vessel": [3.0] * 4})
    got = truth_accuracy(ticks, windows)
    assert got["Q_mean"] == pytest.approx(
        {
            "windows": 3,
            "rel_max": 0.1,  # 1 / 10; 1 / 20 and 2 / 40 are 0.05
            "rel_median": 0.05,
            "of_max_max": 2 / 40,
            "abs_rms_uL_min": np.sqrt((1 + 1 + 0.25 + 4) / 4),  # 1.25
        }
    )
    assert got["Q_eq9"] == pytest.approx(
        {
            "windows": 3,
            "rel_max": 0.2,
            "rel_median": 0.1,
            "of_max_max": 4 / 40,
            "abs_rms_uL_min": np.sqrt((4 + 4 + 1 + 16) / 4),  # 2.5
        }
    )
    # Q_inst off by +-1 at every tick of a true 3 µL/min
    assert got["Q_inst"] == pytest.approx({"rms_uL_min": 1.0, "rms_relative": 1 / 3})
    assert got["tau_w_peak"] == pytest.approx(
        {"rms_dyn_cm2": np.sqrt(0.02 / 4), "max_of_max": 0.1 / 0.4}
    )


def test_a_threshold_of_half_the_largest_flow_keeps_only_the_large_windows():
    windows = pd.DataFrame(
        {
            "true_Q_mean": [10.0, 40.0],
            "Q_mean": [15.0, 42.0],
            "Q_eq9": [10.0, 40.0],
            "tau_w_peak": [np.nan, np.nan],
            "true_tau_w_peak": [np.nan, np.nan],
        }
    )
    ticks = pd.DataFrame({"Q_inst": [1.0], "true_Q_vessel": [1.0]})
    got = truth_accuracy(ticks, windows, min_flow_fraction=0.5)
    assert got["Q_mean"]["windows"] == 1 and got["Q_mean"]["rel_max"] == pytest.approx(0.05)
    assert got["Q_mean"]["of_max_max"] == pytest.approx(5 / 40)  # over all windows
    assert got["Q_eq9"]["rel_max"] == 0.0 and got["Q_inst"]["rms_uL_min"] == 0.0
    assert np.isnan(got["tau_w_peak"]["rms_dyn_cm2"])  # no peak: no error, not 0
