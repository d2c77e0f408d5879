"""PDF reports with matplotlib's PdfPages (no external programs): the same content as the
HTML report, on A4 pages -- summary and warnings, the metrics and tracking tables, the
figures, the fits and the configuration."""

from __future__ import annotations

import textwrap
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from elps.reports.content import RunReport

A4_IN = (8.27, 11.69)
LINES_PER_PAGE = 78
WRAP_CHARS = 100


def _cell(value: object) -> str:
    if isinstance(value, float | np.floating):
        return "" if not np.isfinite(value) else f"{value:.4g}"
    return str(value)


def text_pages(title: str, lines: Sequence[str]) -> Iterator[Figure]:
    """A4 pages of monospaced text (lines wrapped at :data:`WRAP_CHARS`), ``title`` on top."""
    wrapped = [part for line in lines for part in (textwrap.wrap(line, WRAP_CHARS) or [""])]
    for start in range(0, max(len(wrapped), 1), LINES_PER_PAGE):
        fig = Figure(figsize=A4_IN)
        fig.text(0.06, 0.96, title, fontsize=13, weight="bold", va="top")
        fig.text(
            0.06,
            0.93,
            "\n".join(wrapped[start : start + LINES_PER_PAGE]),
            family="monospace",
            fontsize=7.5,
            va="top",
        )
        yield fig


def table_page(title: str, table: pd.DataFrame, units: dict[str, str] | None = None) -> Figure:
    """One A4 page with ``table`` drawn as a matplotlib table (index as row labels; a row
    label gets its unit from ``units`` in brackets)."""
    units = units or {}
    fig = Figure(figsize=A4_IN)
    fig.text(0.06, 0.96, title, fontsize=13, weight="bold", va="top")
    ax = fig.add_axes((0.25, 0.05, 0.7, 0.87))
    ax.axis("off")
    rows = [f"{r} [{units[r]}]" if units.get(r, "1") != "1" else str(r) for r in table.index]
    t = ax.table(
        cellText=[[_cell(v) for v in row] for row in table.itertuples(index=False)],
        rowLabels=rows,
        colLabels=[str(c) for c in table.columns],
        loc="upper center",
    )
    t.auto_set_font_size(False)
    t.set_fontsize(7)
    return fig


def run_pages(report: RunReport) -> Iterator[Figure]:
    """The report's pages in order (used by :func:`write_pdf`)."""
    lines = [f"{label}: {value}" for label, value in report.summary.items()]
    lines += ["", "Quality warnings:"] + ([f"  - {w}" for w in report.warnings] or ["  none"])
    if report.notes:
        lines += ["", "Processing notes:"] + [f"  - {n}" for n in report.notes]
    yield from text_pages(report.title, lines)
    if len(report.metrics):
        yield table_page(
            "Contraction metrics per stage (Table 2)",
            report.metrics.T,
            report.metrics.attrs.get("units", {}),
        )
    yield table_page("Pressure tracking errors, cmH2O (measured - reference)", report.tracking.T)
    for _, fig in report.figures:
        yield fig
    if len(report.fits):
        fits = report.fits.drop(columns=["formula"], errors="ignore")
        title = "Trend fits"
        if report.fits_not_made:
            title += f" ({report.fits_not_made} not made: too few windows, see fits.csv)"
        for start in range(0, len(fits), 40):
            yield table_page(title, fits.iloc[start : start + 40].reset_index(drop=True))
    yield from text_pages("Configuration", report.configuration.splitlines())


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
