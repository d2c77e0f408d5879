"""A report table in HTML: group labels in a row above the header (only if it has groups),
and a one-cell row of a table with several columns as a section heading across all of them
(in a one-column table it is an ordinary row); numbers right-aligned; figures embedded as
PNG at 100 dpi."""

from __future__ import annotations

import base64
import struct

from matplotlib.figure import Figure

from elps.reports.html import figure_png_base64, table_html
from elps.reports.tables import Table


def test_a_one_cell_row_is_a_section_heading_spanning_every_column():
    table = Table(
        caption="Windows",
        header=("Window", "EF (%)", "Re"),
        rows=(("Passive",), ("1", "52.0", "0.31"), ("2", "48.5", "0.29")),
        groups=(("", 1), ("Pumping", 2)),
    )
    html = str(table_html(table, number=2))
    assert "<caption><b>Table 2.</b> Windows</caption>" in html
    groups = '<tr><th class="group empty"></th><th class="group" colspan="2">Pumping</th></tr>'
    assert f"<thead>{groups}<tr><th>Window</th>" in html
    assert '<tr class="section"><th colspan="3">Passive</th></tr>' in html
    assert '<tr><th>1</th><td class="num">52.0</td><td class="num">0.31</td></tr>' in html
    assert '<tr><th>2</th><td class="num">48.5</td><td class="num">0.29</td></tr>' in html


def test_in_a_one_column_table_a_row_of_one_cell_is_an_ordinary_row():
    table = Table(caption="Runs", header=("Run",), rows=(("run-a",), ("run-b",)))
    html = str(table_html(table))
    assert "<thead><tr><th>Run</th></tr></thead>" in html  # no group row without groups
    assert 'class="section"' not in html
    assert "<tr><th>run-a</th></tr>" in html
    assert "<tr><th>run-b</th></tr>" in html


def test_numbers_are_right_aligned_and_text_is_not():
    table = Table(
        caption="",
        header=("Stage", "EF (%)", "Note"),
        rows=(("flow", "52.0", "steady"), ("no flow", "–", "none found")),
    )
    html = str(table_html(table))
    assert '<tr><th>Stage</th><th class="num">EF (%)</th><th>Note</th></tr>' in html
    assert '<tr><th>flow</th><td class="num">52.0</td><td>steady</td></tr>' in html
    assert '<tr><th>no flow</th><td class="num">–</td><td>none found</td></tr>' in html


def test_an_embedded_figure_is_a_png_at_100_dpi():
    fig = Figure(figsize=(6.69, 2.0))
    fig.add_subplot().plot([0, 1], [0, 1])
    png = base64.b64decode(figure_png_base64(fig))
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", png[16:24])  # the IHDR chunk
    assert (width, height) == (669, 200)
