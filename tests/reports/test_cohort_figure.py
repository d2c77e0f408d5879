"""The cohort figure (Fig. 6b style): a bar per stage at the vessels' mean ± SEM, a line
joining each vessel's pair, and over both bars a bracket with the paired test's p."""

from __future__ import annotations

import pandas as pd
import pytest

from elps.reports.figures import cohort_figure


def test_bars_pairs_and_the_bracket_with_p_over_the_highest_value():
    table = pd.DataFrame(
        {
            "vessel": ["v1", "v1", "v2", "v2", "v3", "v3"],
            "stage": ["a", "b"] * 3,
            "frequency": [6.0, 4.0, 8.0, 5.0, 7.0, 3.0],
        }
    )
    fig = cohort_figure(table, "a", "b", p=0.0123)
    (ax,) = fig.axes
    assert [bar.get_height() for bar in ax.patches] == pytest.approx([7.0, 4.0])
    lines = [(list(line.get_xdata()), list(line.get_ydata())) for line in ax.lines]
    for pair in ([6.0, 4.0], [8.0, 5.0], [7.0, 3.0]):
        assert ([0, 1], pair) in lines
    top = 8.0  # the highest value: the bracket's legs stand on both bars
    assert ([0, 0, 1, 1], pytest.approx([top * 1.05, top * 1.08, top * 1.08, top * 1.05])) in [
        (x, y) for x, y in lines if len(x) == 4
    ]
    (label,) = [t for t in ax.texts if t.get_text().startswith("p =")]
    assert label.get_text() == "p = 0.0123 (n = 3)"
    assert label.get_position() == pytest.approx((0.5, top * 1.1))
    assert ax.get_ylim()[1] == pytest.approx(top * 1.2)
