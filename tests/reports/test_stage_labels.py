"""Stage names over a time panel: each centred over its stage, in the lowest row where it
clears the names before it by 4 pt, the panel taken as 86 % of the figure's width and the
time axis as running from the first stage's start to the last one's end."""

from __future__ import annotations

from matplotlib.figure import Figure

from elps.reports import figures
from elps.reports.style import SMALL_PT, text_width_pt

WIDTH_IN = 6.69
NAMES = ("baseline", "step", "recovery")


def label_rows(spans):
    """The row (0 lowest) of each stage's name."""
    fig = Figure(figsize=(WIDTH_IN, 2.0))
    ax = fig.add_subplot()
    figures._label_stages(ax, spans, NAMES, WIDTH_IN)
    pt = fig.dpi / 72.0
    rows = []
    for text in ax.texts:
        x = text.get_position()[0]
        lifted = text.get_transform().transform((x, 1.0))[1]
        top = ax.get_xaxis_transform().transform((x, 1.0))[1]
        rows.append(round(((lifted - top) / pt - 2) / 9))
    return rows


def clearance_pt(spans, pt_per_s):
    """Space between the first two names at this scale, pt."""
    (_, a0, a1), (_, b0, b1) = spans[:2]
    halves = (text_width_pt(NAMES[0], SMALL_PT) + text_width_pt(NAMES[1], SMALL_PT)) / 2
    return ((b0 + b1) / 2 - (a0 + a1) / 2) * pt_per_s - halves


def test_names_too_close_on_the_panels_scale_go_up_a_row():
    spans = [(0, 0.0, 10.0), (1, 10.0, 20.0), (2, 20.0, 600.0)]
    pt_per_s = WIDTH_IN * 0.86 * 72.0 / 600.0  # 0.69 pt/s: the names 10 s apart overlap
    assert clearance_pt(spans, pt_per_s) < 4.0
    assert label_rows(spans) == [0, 1, 0]


def test_the_scale_runs_from_the_first_stages_start_not_from_zero():
    spans = [(0, 500.0, 520.0), (1, 520.0, 525.0), (2, 525.0, 600.0)]
    pt_per_s = WIDTH_IN * 0.86 * 72.0 / 100.0  # 100 s shown: 4.1 pt/s, 12.5 s apart clear
    assert clearance_pt(spans, pt_per_s) >= 4.0
    assert clearance_pt(spans, pt_per_s / 6) < 4.0  # (they would not over 600 s)
    assert label_rows(spans) == [0, 0, 0]


def test_no_stages_no_names():
    assert label_rows([]) == []
