"""Unit names in report text become symbols, except where the reader must copy them."""

from elps.reports.style import symbols


def test_unit_names_standing_as_words_become_symbols():
    assert symbols("D = 5 um, scale 0.8 um/px, 3 cmH2O") == "D = 5 µm, scale 0.8 µm/px, 3 cmH₂O"


def test_an_options_name_is_left_as_typed():
    text = "give elps-process --passive-diameter-um D"
    assert symbols(text) == text
