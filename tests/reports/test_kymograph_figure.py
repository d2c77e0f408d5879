"""The kymograph figure: the whole run's space-time map on top; when a contraction was
timed, below it the first timed one close up (from 1 s before its first arrival to 1 s
after its last, both ends included), titled with its velocity and direction, with its
fitted arrival line t = t_pacemaker + |x - x_pacemaker| / v."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from elps.reports.figures import kymograph_figure

T_S = np.arange(200) / 10.0  # 20 s at 10 frames/s
X_MM = np.array([1.0, 2.0, 3.0])


def wave(direction: str) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "direction": [direction],
            "arrival_0": [5.0],
            "arrival_1": [5.2],
            "arrival_2": [5.4],
            "t_pacemaker_s": [4.9],
            "pacemaker_mm": [0.5],
            "velocity_mm_s": [5.0],
            "velocity_se_mm_s": [0.1],
            "t_min": [5.5],
        }
    )


def panels(fig):
    return [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]


def test_a_timed_contraction_gets_a_close_up_with_its_fitted_line():
    d = np.full((X_MM.size, T_S.size), 500.0)
    fig = kymograph_figure(T_S, X_MM, d, wave("+x"))
    whole, close = panels(fig)
    for ax in (whole, close):  # the report's axes style: no top and right spines
        assert not ax.spines["top"].get_visible() and not ax.spines["right"].get_visible()
    assert whole.get_xlim() == pytest.approx((0.0, 19.9))
    assert close.get_xlim() == pytest.approx((4.0, 6.4))
    shown_s = close.collections[0].get_coordinates()[..., 0]
    assert (shown_s.min(), shown_s.max()) == pytest.approx((4.0, 6.4))
    assert close.get_title() == "contraction at 5.5 s: 5 ± 0.1 mm/s, direction +x"
    (fitted,) = [line for line in close.lines if line.get_linestyle() == "--"]
    x = fitted.get_ydata()
    np.testing.assert_allclose(fitted.get_xdata(), 4.9 + np.abs(x - 0.5) / 5.0)
    assert (x[0], x[-1]) == (1.0, 3.0)


def test_without_a_timed_contraction_there_is_the_whole_run_only():
    d = np.full((X_MM.size, T_S.size), 500.0)
    (whole,) = panels(kymograph_figure(T_S, X_MM, d, wave("none")))
    assert whole.get_xlim() == pytest.approx((0.0, 19.9))


def test_each_arrival_is_a_white_dot_with_a_thin_black_edge():
    """The arrivals drawn over the map: 2.5 pt white dots, edged in black 0.4 pt wide (thin
    enough not to hide the map), one per site at that site's arrival time."""
    d = np.full((X_MM.size, T_S.size), 500.0)
    whole = panels(kymograph_figure(T_S, X_MM, d, wave("none")))[0]
    (dots,) = [line for line in whole.lines if line.get_marker() == "o"]
    np.testing.assert_allclose(dots.get_xdata(), [5.0, 5.2, 5.4])
    np.testing.assert_allclose(dots.get_ydata(), X_MM)
    assert (dots.get_markersize(), dots.get_markeredgewidth()) == (2.5, 0.4)
    assert (dots.get_markerfacecolor(), dots.get_markeredgecolor()) == ("white", "k")
