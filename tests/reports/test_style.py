"""Unit names in report text become symbols, except where the reader must copy them; table
numbers to their significant digits, whole ones below ten million as integers; a column's
label with its stored unit, or the unit given instead."""

import numpy as np
from matplotlib.figure import Figure

from elps.reports.style import number, quantity, style_axes, styled, symbols


def test_unit_names_standing_as_words_become_symbols():
    assert symbols("D = 5 um, scale 0.8 um/px, 3 cmH2O") == "D = 5 µm, scale 0.8 µm/px, 3 cmH₂O"


def test_an_options_name_is_left_as_typed():
    text = "give elps-process --passive-diameter-um D"
    assert symbols(text) == text


def test_a_number_cell_shows_whole_numbers_below_ten_million_whole():
    assert number(9_999_999.0) == "9999999"
    assert number(-120.0) == "−120"
    assert number(1e7) == "1e+07" and number(-2.5e8) == "−2.5e+08"
    assert number(0.000123456) == "0.0001235"
    assert number(float("nan")) == "–"
    assert number(np.float64(2.5), 2) == "2.5"


def test_a_columns_label_carries_its_stored_unit_or_the_one_given():
    assert quantity("inner_diameter") == "D (µm)"
    assert quantity("inner_diameter", "px") == "D (px)"
    assert quantity("Pavg") == "P_{avg} (cmH₂O)"
    assert quantity("EF_percent") == "EF_percent"  # no entry: the name, dimensionless


def _tick_widths_pt(ax) -> set[float]:
    ticks = ax.xaxis.get_major_ticks() + ax.yaxis.get_major_ticks()
    return {t.tick1line.get_markeredgewidth() for t in ticks}


def test_report_axes_have_thin_short_ticks_and_no_top_or_right_spine():
    """:func:`style_axes`: major ticks 0.6 pt wide and 3 pt long on both axes."""
    ax = Figure().add_subplot()
    ax.plot([0.0, 1.0], [0.0, 2.0])
    style_axes(ax)
    assert _tick_widths_pt(ax) == {0.6}
    assert {t.tick1line.get_markersize() for t in ax.yaxis.get_major_ticks()} == {3.0}
    assert not ax.spines["top"].get_visible() and not ax.spines["right"].get_visible()


def test_axes_made_under_the_report_settings_have_0_6_pt_ticks():
    """An axes a :func:`styled` figure function makes without :func:`style_axes` (e.g. a
    colour bar's) takes the major tick width of :data:`RC`, 0.6 pt, on x and y."""

    @styled
    def build():
        ax = Figure().add_subplot()
        ax.plot([0.0, 1.0], [0.0, 2.0])
        return ax

    assert _tick_widths_pt(build()) == {0.6}
