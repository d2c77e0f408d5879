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
    BOTTOM_IN,
    CELL_PAD_PT,
    GAP_IN,
    LEADING,
    MARGIN_IN,
    ROW_PAD_IN,
    TEXT_WIDTH_PT,
    Document,
    _cell_lines,
    _lines,
    _natural_widths,
)
from elps.reports.style import FIGURE_WIDTH_IN, FONT_PT, SMALL_PT, text_width_pt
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


def test_a_tables_notes_are_one_block_then_a_gap():
    """A table's notes follow one another line after line (no paragraph gap between them);
    the next block starts ``GAP_IN`` below the last."""
    notes = ("ᵃ First note.", "ᵇ Second note.")
    table = Table(caption="", header=("stage", "EF"), rows=(("flow", "0.3"),), notes=notes)
    doc = Document("footer")
    doc.new_page()
    doc.table(table)
    # texts are placed in inches from the page's bottom (their top at Document.y from its top)
    top_in = [A4_IN[1] - t.get_position()[1] for t in doc.page.texts if t.get_text() in notes]
    line_in = SMALL_PT * LEADING / 72.0
    assert top_in[1] - top_in[0] == pytest.approx(line_in)
    assert doc.y == pytest.approx(top_in[1] + line_in + GAP_IN)


def test_a_balanced_table_asks_for_one_row_more_than_its_share():
    """Nine rows in two columns side by side: the room the table asks for is its header,
    its even share of the rows (4.5) and one row more (a column may take one row more than
    its share), with the 0.03 in above and 0.05 in below. With that room left it stays on
    the page; with 0.01 in less it starts the next one, whole."""
    rows = tuple((f"r{k}", "0.5") for k in range(1, 10))
    table = Table(caption="", header=("stage", "EF"), rows=rows)
    line_in = FONT_PT * LEADING / 72.0
    header_in = 0.08 + line_in + 0.01  # rules and gaps, the header row
    asked_in = 0.03 + header_in + (4.5 + 1) * (line_in + ROW_PAD_IN) + 0.05
    labels = [label for label, _ in rows]
    for short_in, pages in ((-0.001, 1), (0.01, 2)):
        doc = Document("footer")
        doc.new_page()
        doc.y = A4_IN[1] - BOTTOM_IN - asked_in + short_in
        doc.table(table, columns=2)
        shown = [[t.get_text() for t in page.texts] for page in doc.pages]
        assert len(shown) == pages
        assert [t for t in shown[-1] if t.startswith("r")] == labels
