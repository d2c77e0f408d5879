"""The PDF report's layout: text broken into lines greedily (each line as long as it can be
without being wider than the column, its width being its words' widths plus one space
between each two; words in their order, none lost), and a figure placed at its own size,
centred on the text column, its top at the current position, its panels where the figure
has them; a table's columns as wide as their widest cell, those under a group label wider
than them widened equally to hold it, and a wrapping column's text broken to the column
less its padding."""

from __future__ import annotations

import pytest
from matplotlib.figure import Figure

from elps.reports.pdf import (
    A4_IN,
    CELL_PAD_PT,
    MARGIN_IN,
    TEXT_WIDTH_PT,
    Document,
    _cell_lines,
    _lines,
    _natural_widths,
)
from elps.reports.style import FIGURE_WIDTH_IN, FONT_PT, text_width_pt
from elps.reports.tables import Table

SIZE_PT = 9.0
TEXT = (
    "Ejection fraction is the share of the end-diastolic volume that a contraction pumps "
    "out; it is computed per contraction from the diameters at its start and its end."
)


def space_pt() -> float:
    return text_width_pt("a a", SIZE_PT) - text_width_pt("aa", SIZE_PT)


def widths(words: list[str]) -> float:
    return sum(text_width_pt(w, SIZE_PT) for w in words) + space_pt() * (len(words) - 1)


@pytest.mark.parametrize("width_pt", [60.0, 90.0, 150.0, 240.0])
def test_each_line_is_the_longest_that_fits_the_width(width_pt):
    lines = _lines(TEXT, width_pt, SIZE_PT)
    assert " ".join(lines).split(" ") == TEXT.split(" ")
    for k, line in enumerate(lines):
        assert widths(line.split(" ")) <= width_pt
        if k + 1 < len(lines):  # the next line's first word would not have fitted
            assert widths([*line.split(" "), lines[k + 1].split(" ")[0]]) > width_pt


def test_two_words_that_miss_the_width_by_less_than_a_space_go_on_two_lines():
    width_pt = widths(["pumps", "out"]) - 0.5 * space_pt()
    assert _lines("pumps out", width_pt, SIZE_PT) == ["pumps", "out"]
    assert _lines("pumps out", widths(["pumps", "out"]), SIZE_PT) == ["pumps out"]


def test_a_paragraph_fills_the_text_width_and_an_indent_narrows_it():
    long_text = " ".join([TEXT] * 3)
    for indent_in in (0.0, 0.5):
        doc = Document("footer")
        doc.new_page()
        doc.paragraph(long_text, SIZE_PT, indent_in=indent_in)
        shown = [t.get_text() for t in doc.page.texts]
        assert shown == _lines(long_text, TEXT_WIDTH_PT - 72.0 * indent_in, SIZE_PT)


def test_a_figure_is_placed_at_its_size_centred_below_the_current_position():
    doc = Document("footer")
    doc.new_page()
    top_in = doc.y  # inches from the page's top
    model = Figure(figsize=(4.0, 2.0))
    model.add_axes((0.1, 0.2, 0.8, 0.7))
    doc.figure(model, lambda fig: fig.add_axes((0, 0, 1, 1)).figure, 1, "A caption.")
    page = doc.page
    (sub,) = page.subfigs
    x_in, y_in, w_in, h_in = (v / page.dpi for v in sub.bbox.bounds)  # from the bottom left
    left_in = MARGIN_IN + (FIGURE_WIDTH_IN - 4.0) / 2
    assert (x_in, w_in, h_in) == (pytest.approx(left_in), pytest.approx(4.0), pytest.approx(2.0))
    assert y_in + h_in == pytest.approx(A4_IN[1] - top_in)
    (ax,) = sub.axes  # where the model has its panel: 0.1, 0.2 of the figure, 0.8 x 0.7 of it
    ax_in = [v / page.dpi for v in ax.get_window_extent().bounds]
    assert ax_in == pytest.approx([left_in + 0.4, y_in + 0.4, 3.2, 1.4])


def test_columns_under_a_wider_group_label_share_the_extra_width_equally():
    label = "Pressures at the end of each window"
    table = Table(
        caption="",
        header=("Window", "p1", "p2"),
        rows=(("1", "3.1", "2.9"),),
        groups=(("", 1), (label, 2)),
    )
    widths = _natural_widths(table)
    pad = 2 * CELL_PAD_PT
    assert widths[0] == pytest.approx(text_width_pt("Window", FONT_PT, "bold") + pad)
    natural = [
        max(text_width_pt(h, FONT_PT, "bold"), text_width_pt(c, FONT_PT)) + pad
        for h, c in (("p1", "3.1"), ("p2", "2.9"))
    ]
    extra = (text_width_pt(label) + pad - sum(natural)) / 2
    assert extra > 0  # the label is the wider
    assert widths[1:] == pytest.approx([natural[0] + extra, natural[1] + extra])


def test_a_wrapping_cell_is_broken_to_its_column_less_the_padding():
    table = Table(caption="", header=("Stage", "Note"), rows=(("flow", TEXT),), wrap=(1,))
    lines = _cell_lines(table, table.rows[0], [40.0, 120.0])
    assert lines == [["flow"], _lines(TEXT, 120.0 - 2 * CELL_PAD_PT, FONT_PT)]
    space = text_width_pt("a a", FONT_PT) - text_width_pt("aa", FONT_PT)
    for line in lines[1]:
        words = line.split(" ")
        width = sum(text_width_pt(w, FONT_PT) for w in words) + space * (len(words) - 1)
        assert width <= 120.0 - 2 * CELL_PAD_PT
