"""Unit names in report text become symbols, except where the reader must copy them; table
numbers to their significant digits, whole ones below ten million as integers; a column's
label with its stored unit, or the unit given instead."""

import numpy as np

from elps.reports.style import number, quantity, symbols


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
