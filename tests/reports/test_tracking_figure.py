"""The tracking figure (Fig. 4/5 style): four panels sharing the time axis, dP, Pavg, the
diameter and, below, the valve state, a step between 0 (off) and 1 (on) drawn with a
quarter of its height to spare above and below (y from -0.25 to 1.25)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from elps.reports.figures import tracking_figure


def test_the_valve_panel_shows_off_and_on_with_room_around_the_step():
    t = np.arange(40) / 10.0
    ticks = pd.DataFrame(
        {
            "t_s": t,
            "stage": (t >= 2.0).astype(int),
            "dP": 0.0,
            "dP_ref": 0.0,
            "Pavg": 3.0,
            "Pavg_ref": 3.0,
            "inner_diameter": 100.0,
            "valve": (t >= 1.0).astype(float),
        }
    )
    fig = tracking_figure(ticks, ["settle", "flow"])
    valve = fig.axes[3]
    assert valve.get_ylabel() == "valve"
    assert valve.get_ylim() == pytest.approx((-0.25, 1.25))
    assert [label.get_text() for label in valve.get_yticklabels()] == ["off", "on"]
    (step,) = valve.lines
    assert set(step.get_ydata()) == {0.0, 1.0}
