"""PDF reports with matplotlib's PdfPages (no external programs), laid out as a document.

A :class:`Document` fills A4 pages from the top: a title, headings, paragraphs and lists,
tables (booktabs rules, numbers right-aligned, long tables continued on the next page, wide
ones split by columns) and the report's figures, each at the one figure width with a
numbered caption. A block that does not fit on the page starts the next one; every page
ends with a footer (the report's title, page k of n). Text is set in the reports' font and
sizes (:mod:`elps.reports.style`); figures stay vector graphics.

:func:`run_pages` lays out a run's report (the same content, in the same order, as the HTML
page of :mod:`elps.reports.html`); :func:`write_pages` writes pages into one PDF.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure, FigureBase
from matplotlib.lines import Line2D

from elps.reports import style
from elps.reports.style import mathtext, text_width_pt
from elps.reports.tables import Table, is_numeric

if TYPE_CHECKING:
    from elps.reports.content import RunReport

A4_IN = (8.27, 11.69)
"""Page size, inches."""
MARGIN_IN = (A4_IN[0] - style.FIGURE_WIDTH_IN) / 2
"""Left and right margins: the text is as wide as a figure."""
TOP_IN = 0.8
BOTTOM_IN = 0.85
"""Top and bottom margins (the footer sits in the bottom one), inches."""
TEXT_WIDTH_PT = style.FIGURE_WIDTH_IN * 72.0
GAP_IN = 0.16
"""Space between blocks, inches."""
LEADING = 1.25
"""Line spacing, as a multiple of the font size."""
CELL_PAD_PT = 3.5
"""Horizontal padding of table cells, points."""
ROW_PAD_IN = 0.015
"""Space between table rows (beyond the line spacing), inches."""
SIDE_GAP_IN = 0.3
"""Space between the columns of a table set in several columns, inches."""


def _lines(text: str, width_pt: float, size_pt: float, weight: str = "normal") -> list[str]:
    """``text`` broken into lines no wider than ``width_pt`` (a line's width taken as the sum
    of its words' and spaces'; words longer than a line are cut where they must be)."""
    space = text_width_pt("a a", size_pt, weight) - text_width_pt("aa", size_pt, weight)
    out: list[str] = []
    for paragraph in text.split("\n"):
        line, used = "", 0.0
        for word in paragraph.split(" "):
            width = text_width_pt(word, size_pt, weight)
            if line and used + space + width <= width_pt:
                line, used = f"{line} {word}", used + space + width
                continue
            if line:
                out.append(line)
            line, used = word, width
            while used > width_pt and len(line) > 1:  # a word longer than a line
                cut = max(1, int(len(line) * width_pt / used))
                out.append(line[:cut])
                line = line[cut:]
                used = text_width_pt(line, size_pt, weight)
        out.append(line)
    return out


def _line_in(size_pt: float) -> float:
    return size_pt * LEADING / 72.0


class Document:
    """A4 pages filled top to bottom (module docstring). Coordinates are inches from the
    page's top-left corner."""

    def __init__(self, footer: str):
        self.footer = footer
        self.pages: list[Figure] = []
        self.y = math.inf
        self._bottom = A4_IN[1] - BOTTOM_IN
        self._heading = ""

    # -- pages -------------------------------------------------------------------------

    def new_page(self) -> Figure:
        page = Figure(figsize=A4_IN)
        self.pages.append(page)
        self.y = TOP_IN
        return page

    @property
    def page(self) -> Figure:
        return self.pages[-1]

    def room(self, height_in: float) -> None:
        """Start a new page unless ``height_in`` more (and a pending heading) fits on this
        one; then set the pending heading."""
        heading_in = _line_in(style.HEADING_PT) + 0.08 if self._heading else 0.0
        if self.y + heading_in + height_in > self._bottom + 1e-9:
            self.new_page()
        if self._heading:
            self.y += 0.04
            self.text(0, self.y, self._heading, style.HEADING_PT, weight="bold")
            self.y += heading_in - 0.04
            self._heading = ""

    def text(
        self,
        x_in: float,
        y_in: float,
        text: str,
        size_pt: float = style.FONT_PT,
        *,
        weight: str = "normal",
        ha: str = "left",
        color: str = "black",
    ) -> None:
        """One line of text, its top at ``y_in``."""
        self.page.text(
            MARGIN_IN + x_in,
            A4_IN[1] - y_in,
            mathtext(text),
            transform=self.page.dpi_scale_trans,
            fontsize=size_pt,
            fontweight=weight,
            family=style.FONT_FAMILY,
            ha=ha,
            va="top",
            color=color,
        )

    def rule(self, y_in: float, x0_in: float, x1_in: float, lw: float = 0.5) -> None:
        y = A4_IN[1] - y_in
        self.page.add_artist(
            Line2D(
                [MARGIN_IN + x0_in, MARGIN_IN + x1_in],
                [y, y],
                transform=self.page.dpi_scale_trans,
                lw=lw,
                color="black",
            )
        )

    # -- blocks ------------------------------------------------------------------------

    def title(self, title: str, subtitle: str = "") -> None:
        self.new_page()
        self.text(0, self.y, title, style.TITLE_PT, weight="bold")
        self.y += _line_in(style.TITLE_PT) + 0.04
        for line in _lines(subtitle, TEXT_WIDTH_PT, style.HEADING_PT) if subtitle else []:
            self.text(0, self.y, line, style.HEADING_PT, color="0.25")
            self.y += _line_in(style.HEADING_PT)
        self.y += 0.06
        self.rule(self.y, 0, style.FIGURE_WIDTH_IN, lw=0.8)
        self.y += GAP_IN

    def heading(self, text: str) -> None:
        """A section heading: set with the start of the block that follows it, on the same
        page (never alone at the foot of a page)."""
        self._heading = text

    def paragraph(
        self,
        text: str,
        size_pt: float = style.FONT_PT,
        *,
        label: str = "",
        indent_in: float = 0.0,
        color: str = "black",
    ) -> None:
        """Wrapped text; ``label`` (bold) starts its first line (``Figure 2.``)."""
        label_in = (text_width_pt(label + " ", size_pt, "bold") / 72.0) if label else 0.0
        width = TEXT_WIDTH_PT - indent_in * 72.0
        lines = _lines(text, width - label_in * 72.0, size_pt)
        lines = lines[:1] + _lines(" ".join(lines[1:]), width, size_pt) if len(lines) > 1 else lines
        for k, line in enumerate(lines):
            self.room(_line_in(size_pt))
            x = indent_in
            if k == 0 and label:
                self.text(x, self.y, label, size_pt, weight="bold", color=color)
                x += label_in
            self.text(x, self.y, line, size_pt, color=color)
            self.y += _line_in(size_pt)
        self.y += GAP_IN / 2

    def bullets(self, items: Sequence[str], empty: str = "None.") -> None:
        if not items:
            self.paragraph(empty)
            return
        for item in items:
            self.room(_line_in(style.FONT_PT))
            self.text(0.05, self.y, "•", style.FONT_PT)
            self.paragraph(item, indent_in=0.2)
            self.y -= GAP_IN / 2 - 0.02
        self.y += GAP_IN / 2

    def figure(
        self, figure: Figure, draw: Callable[..., FigureBase], number: int, caption: str
    ) -> None:
        """``figure`` at its size with its caption under it, together on one page:
        ``draw(fig=...)`` draws it again into a subfigure of the page, whose panels then
        take their places in ``figure`` (laid out: :func:`elps.reports.style.laid_out`), so
        that the page holds vector graphics with the layout of the HTML's figure."""
        width_in, height_in = figure.get_size_inches()
        caption_lines = len(_lines(f"Figure {number}. {caption}", TEXT_WIDTH_PT, style.FONT_PT))
        self.room(height_in + caption_lines * _line_in(style.CAPTION_PT) + GAP_IN)
        page_w, page_h = A4_IN
        x0 = MARGIN_IN + (style.FIGURE_WIDTH_IN - width_in) / 2
        grid = self.page.add_gridspec(
            3,
            3,
            width_ratios=(x0, width_in, page_w - x0 - width_in),
            height_ratios=(self.y, height_in, page_h - self.y - height_in),
        )
        sub = self.page.add_subfigure(grid[1, 1])
        draw(fig=sub)
        for ax, model in zip(sub.axes, figure.axes, strict=True):
            ax.set_position(model.get_position(original=False))
        self.y += height_in + 0.04
        self.paragraph(caption, style.CAPTION_PT, label=f"Figure {number}.")
        self.y += GAP_IN / 2

    def table(self, table: Table, number: int | None = None, *, columns: int = 1) -> None:
        """The table with its caption above and its notes below; continued on the next page
        when it does not fit, split into column groups when it is too wide. ``columns``: a
        long narrow table runs in up to this many columns side by side (balanced)."""
        for part, caption in _column_parts(table):
            self._table_part(part, number, caption, columns)

    def _table_part(self, table: Table, number: int | None, caption: str, columns: int) -> None:
        widths = _column_widths(table)
        lines = [_cell_lines(table, row, widths) for row in table.rows]
        line = _line_in(style.FONT_PT)
        row_h = [len(max(cells, key=len)) * line + ROW_PAD_IN for cells in lines]
        # as _header advances: rules and gaps, the group row, the header row
        header_h = (
            0.08 + (line + 0.03) * bool(table.groups) + (line + 0.01) * (table.header is not None)
        )
        caption_h = len(_lines(caption, TEXT_WIDTH_PT, style.CAPTION_PT)) * line if caption else 0
        notes_h = sum(len(_lines(n, TEXT_WIDTH_PT, style.SMALL_PT)) for n in table.notes) * (
            _line_in(style.SMALL_PT)
        )
        x = [0.0]
        for w in widths:
            x.append(x[-1] + w / 72.0)
        side = max(
            1, min(columns, int((style.FIGURE_WIDTH_IN + SIDE_GAP_IN) // (x[-1] + SIDE_GAP_IN)))
        )
        # balanced columns may each take one row more than their share
        balance = max(row_h, default=0.0) if side > 1 else 0.0
        whole = caption_h + 0.03 + header_h + sum(row_h) / side + balance + notes_h + 0.05
        if whole <= self._bottom - TOP_IN:  # a table that fits on a page is not split
            self.room(whole)
        else:
            self.room(caption_h + header_h + sum(row_h[:3]) + 0.1)
        label = f"Table {number}." if number is not None else ""
        if caption:
            self.paragraph(caption, style.CAPTION_PT, label=label)
            self.y -= GAP_IN / 2 - 0.03
        numeric = _numeric_columns(table)
        start = 0
        while start < len(table.rows):
            top = self.y
            limit = self._bottom - notes_h
            fit = 0
            used = top + header_h
            while start + fit < len(table.rows) and used + row_h[start + fit] <= limit:
                used += row_h[start + fit]
                fit += 1
            if fit == 0:  # not even one row fits below the header: next page
                self.new_page()
                continue
            remaining = len(table.rows) - start
            per_column = fit if remaining > fit * side else math.ceil(remaining / side)
            bottom = top
            for column in range(side):
                if start >= len(table.rows):
                    break
                xs = [v + column * (x[-1] + SIDE_GAP_IN) for v in x]
                self.y = top
                self._header(table, xs, numeric)
                stop = start
                while (
                    stop < min(start + per_column, len(table.rows))
                    and self.y + row_h[stop] <= limit
                ):
                    self._row(table.rows[stop], lines[stop], xs, numeric, table.n_columns)
                    self.y += row_h[stop]
                    stop += 1
                self.rule(self.y, xs[0], xs[-1], lw=0.8)
                bottom = max(bottom, self.y)
                start = stop
            self.y = bottom
            if start < len(table.rows):
                self.new_page()
                self.paragraph(f"{caption} Continued.".strip(), style.CAPTION_PT, label=label)
                self.y -= GAP_IN / 2 - 0.03
        self.y += 0.04
        for note in table.notes:
            self.paragraph(note, style.SMALL_PT)
            self.y -= GAP_IN / 2
        self.y += GAP_IN

    def _header(self, table: Table, x: list[float], numeric: list[bool]) -> None:
        self.rule(self.y, x[0], x[-1], lw=0.8)
        self.y += 0.04
        line = _line_in(style.FONT_PT)
        if table.groups:
            column = 0
            for label, span in table.groups:
                if label:
                    middle = (x[column] + x[column + span]) / 2
                    self.text(middle, self.y, label, ha="center")
                    pad = CELL_PAD_PT / 72.0
                    self.rule(self.y + line, x[column] + pad, x[column + span] - pad, lw=0.4)
                column += span
            self.y += line + 0.03
        if table.header is not None:
            for k, label in enumerate(table.header):
                self._cell(label, x, k, numeric[k], weight="bold")
            self.y += line + 0.01
            self.rule(self.y, x[0], x[-1], lw=0.5)
        self.y += 0.04

    def _row(
        self,
        row: tuple[str, ...],
        cells: list[list[str]],
        x: list[float],
        numeric: list[bool],
        n_columns: int,
    ) -> None:
        if len(row) == 1 and n_columns > 1:  # a section heading across the table
            self.text(x[0] + CELL_PAD_PT / 72.0, self.y, row[0], weight="bold")
            return
        line = _line_in(style.FONT_PT)
        for k, parts in enumerate(cells):
            for i, part in enumerate(parts):
                self._cell(part, x, k, numeric[k], dy=i * line)

    def _cell(
        self, text: str, x: list[float], k: int, right: bool, weight: str = "normal", dy=0.0
    ) -> None:
        pad = CELL_PAD_PT / 72.0
        if right:
            self.text(x[k + 1] - pad, self.y + dy, text, weight=weight, ha="right")
        else:
            self.text(x[k] + pad, self.y + dy, text, weight=weight)

    def finish(self) -> list[Figure]:
        """The pages, each with its footer."""
        for k, page in enumerate(self.pages, start=1):
            y = BOTTOM_IN / 2
            page.text(
                MARGIN_IN,
                y,
                mathtext(self.footer),
                transform=page.dpi_scale_trans,
                fontsize=style.SMALL_PT,
                color="0.4",
                family=style.FONT_FAMILY,
            )
            page.text(
                A4_IN[0] - MARGIN_IN,
                y,
                f"page {k} of {len(self.pages)}",
                transform=page.dpi_scale_trans,
                fontsize=style.SMALL_PT,
                color="0.4",
                family=style.FONT_FAMILY,
                ha="right",
            )
        return self.pages


def _natural_widths(table: Table) -> list[float]:
    """Widest cell of each column (header included), points, with the cell padding."""
    widths = [0.0] * table.n_columns
    rows = [table.header] if table.header is not None else []
    for row in [*rows, *table.rows]:
        if len(row) == 1 and table.n_columns > 1:
            continue
        for k, cell in enumerate(row):
            weight = "bold" if row is table.header else "normal"
            widest = max(text_width_pt(part, style.FONT_PT, weight) for part in cell.split("\n"))
            widths[k] = max(widths[k], widest + 2 * CELL_PAD_PT)
    column = 0
    for label, span in table.groups:
        need = text_width_pt(label) + 2 * CELL_PAD_PT
        have = sum(widths[column : column + span])
        if label and need > have:
            for k in range(column, column + span):
                widths[k] += (need - have) / span
        column += span
    return widths


def _column_widths(table: Table) -> list[float]:
    """Column widths, points: the natural ones, the wrapping columns narrowed so that the
    table fits the text width."""
    widths = _natural_widths(table)
    excess = sum(widths) - TEXT_WIDTH_PT
    if excess > 0 and table.wrap:
        fixed = sum(w for k, w in enumerate(widths) if k not in table.wrap)
        share = (TEXT_WIDTH_PT - fixed) / len(table.wrap)
        for k in table.wrap:
            widths[k] = max(share, 4 * CELL_PAD_PT)
    return widths


def _column_parts(table: Table) -> Iterator[tuple[Table, str]]:
    """The table, or, when its columns do not fit the text width (and none may wrap), parts
    of it, each with the row labels and as many columns (whole column groups) as fit."""
    widths = _natural_widths(table)
    if sum(widths) <= TEXT_WIDTH_PT or table.wrap or table.header is None:
        yield table, table.caption
        return
    spans = [span for _, span in table.groups] or [1] * len(widths)
    edges = [0]
    for span in spans:
        edges.append(edges[-1] + span)
    units = [list(range(a, b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    head, units = units[0], units[1:]
    labels = [label for label, _ in table.groups[1:]] or [""] * len(units)
    parts: list[list[int]] = [[]]
    used = sum(widths[k] for k in head)
    for u, unit in enumerate(units):
        need = sum(widths[k] for k in unit)
        if parts[-1] and used + need > TEXT_WIDTH_PT:
            parts.append([])
            used = sum(widths[k] for k in head)
        parts[-1].append(u)
        used += need
    for n, chosen in enumerate(parts, start=1):
        keep = head + [k for u in chosen for k in units[u]]
        groups = (
            (table.groups[0], *((labels[u], len(units[u])) for u in chosen)) if table.groups else ()
        )
        yield (
            Table(
                caption=table.caption,
                header=tuple(table.header[k] for k in keep),
                rows=tuple(r if len(r) == 1 else tuple(r[k] for k in keep) for r in table.rows),
                groups=groups,
                notes=table.notes if n == len(parts) else (),
            ),
            f"{table.caption} Part {n} of {len(parts)}.",
        )


def _cell_lines(table: Table, row: tuple[str, ...], widths: list[float]) -> list[list[str]]:
    if len(row) == 1 and table.n_columns > 1:
        return [[row[0]]]
    return [
        _lines(cell, widths[k] - 2 * CELL_PAD_PT, style.FONT_PT)
        if k in table.wrap
        else cell.split("\n")
        for k, cell in enumerate(row)
    ]


def _numeric_columns(table: Table) -> list[bool]:
    """Right-align a column whose cells all read as numbers (the first column never)."""
    body = [r for r in table.rows if len(r) == table.n_columns]
    return [
        k > 0 and bool(body) and all(is_numeric(r[k]) for r in body) for k in range(table.n_columns)
    ]


def run_pages(report: RunReport) -> list[Figure]:
    """The report's pages in order (used by :func:`write_pdf`)."""
    doc = Document(report.title)
    doc.title(report.title, report.subtitle)
    doc.heading("Run summary")
    doc.table(report.summary_table)
    doc.heading("Quality warnings")
    doc.bullets(report.warnings)
    if report.notes:
        doc.heading("Processing notes")
        doc.bullets(report.notes)
    for number, table in enumerate(report.tables, start=1):
        doc.table(table, number)
    for remark in report.remarks:
        doc.paragraph(remark)
    for number, fig in enumerate(report.figures, start=1):
        doc.figure(fig.figure, fig.draw, number, fig.caption)
    doc.heading("Configuration")
    doc.table(report.settings, columns=2)
    return doc.finish()


def write_pages(pages: Sequence[Figure] | Iterator[Figure], path: str | Path) -> Path:
    """Write figures as the pages of one PDF."""
    path = Path(path)
    with PdfPages(path, metadata={"Creator": "elps.reports"}) as pdf:
        for page in pages:
            pdf.savefig(page)
    return path


def write_pdf(report: RunReport, path: str | Path) -> Path:
    """Write the run report as a PDF to ``path``."""
    return write_pages(run_pages(report), path)
