"""The numbers the HTML and PDF reports print, read back from the files (the HTML's table
cells, the PDF's text through pypdf) and checked against the processed tables and against
values recomputed by hand from them: the contraction metrics per stage (stroke volume a
cylinder of the protocol's vessel length), the pressure tracking errors per stage and the
linear trend fits. A table that prints a wrong value, in one format or in both, fails."""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from html.parser import HTMLParser

import numpy as np
import pypdf
import pytest
import yaml
from conftest import small_protocol

from elps.processing.pipeline import process_run
from elps.reports.content import build_run_report
from elps.reports.html import write_html
from elps.reports.pdf import write_pdf

STAGES = (
    {"name": "no_flow", "duration_s": 10, "dP": 0, "Pavg": 3},
    {"name": "flow", "duration_s": 10, "dP": 1, "Pavg": 3},
)
SKIP_S = 1.0
"""The start-up filling the tracking table leaves out (its footnote says so)."""
NUMBER = re.compile(r"^[−-]?\d+(\.\d+)?(e[+−-]?\d+)?$")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """A 20 s camera-less run of a vessel pumping 18 times a minute (the simulator's true
    diameter), its report written as HTML and PDF without the figures (the tables are what
    is read back; the figures' own tests are in test_run_report.py)."""
    from elps.acquisition.session import acquire

    tmp = tmp_path_factory.mktemp("printed")
    data = small_protocol(*STAGES, vessel={"frequency_per_min": 18.0})
    (tmp / "p.yaml").write_text(yaml.safe_dump(data))
    run = acquire(tmp / "p.yaml", tmp / "run", progress=False).run_dir
    processed = process_run(run, window_s=2.0, progress=False, write=False)
    full = build_run_report(processed)
    tables_only = dataclasses.replace(full, figures=())
    write_html(tables_only, tmp / "report.html")
    write_pdf(tables_only, tmp / "report.pdf")
    return processed, full, tmp / "report.html", tmp / "report.pdf"


class _Tables(HTMLParser):
    """The tables of an HTML page: [(caption, [row cells])], cells as their text."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: list[tuple[str, list[list[str]]]] = []
        self._text: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self.tables.append(("", []))
        elif tag == "tr" and self.tables:
            self.tables[-1][1].append([])
        elif tag in ("td", "th", "caption"):
            self._text = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._text is not None:
            self.tables[-1][1][-1].append("".join(self._text).strip())
            self._text = None
        elif tag == "caption" and self._text is not None:
            rows = self.tables[-1][1]
            self.tables[-1] = ("".join(self._text).strip(), rows)
            self._text = None

    def handle_data(self, data):
        if self._text is not None:
            self._text.append(data)


def html_tables(path) -> dict[str, list[list[str]]]:
    """{caption: rows} of the report's numbered tables (captions without "Table n.")."""
    parser = _Tables()
    parser.feed(path.read_text(encoding="utf-8"))
    return {re.sub(r"^Table \d+\.\s*", "", c): rows for c, rows in parser.tables if c}


@functools.cache
def pdf_sections(path) -> dict[int, list[str]]:
    """{n: text lines of Table n (from its caption to the next table or heading)}."""
    reader = pypdf.PdfReader(path)
    text = "\n".join(page.extract_text(extraction_mode="layout") for page in reader.pages)
    sections: dict[int, list[str]] = {}
    current = None
    for line in map(str.strip, text.splitlines()):
        found = re.match(r"Table (\d+)\.", line)
        if found:
            current = int(found.group(1))
            sections.setdefault(current, [])
        elif line == "Configuration":  # the heading after the last table
            current = None
        elif current is not None and line and not line.startswith("ELPS run report"):
            sections[current].append(line)
    return sections


def value(cell: str) -> float:
    """A printed cell as a number: a true minus sign, ``–`` for no value."""
    cell = cell.strip()
    if cell == "–":
        return math.nan
    assert NUMBER.match(cell), f"not a number: {cell!r}"
    return float(cell.replace("−", "-"))


def numbers_after(line: str, label: str) -> list[float]:
    """The numbers printed on a PDF text line after its row label."""
    assert line.startswith(label), (line, label)
    return [value(token) for token in line[len(label) :].split()]


def assert_printed(printed: list[float], expected, digits: int, what: str) -> None:
    """``printed`` shows ``expected`` to ``digits`` significant digits (NaN as no value)."""
    expected = np.asarray(expected, float)
    assert len(printed) == len(expected), what
    for got, want in zip(printed, expected, strict=True):
        if math.isnan(want):
            assert math.isnan(got), what
        else:
            assert got == pytest.approx(want, rel=0.6 * 10 ** (1 - digits), abs=1e-12), what


def _table(tables: dict[str, list[list[str]]], start: str) -> list[list[str]]:
    (rows,) = [rows for caption, rows in tables.items() if caption.startswith(start)]
    return rows


def test_stroke_volume_is_a_cylinder_of_the_vessels_length(report):
    """Per stage, the mean over its contractions of pi/4 (EDD² − ESD²) L, L = 5 mm (the
    resolved protocol's vessel length), 1 µm² mm = 1e-3 nL; as the table holds it and as
    both files print it."""
    processed, full, html, pdf = report
    c = full.contractions
    assert len(c) >= 4
    length_mm = processed.attrs["hydraulics"]["vessel_length_mm"]
    assert length_mm == 5.0
    per_contraction = np.pi / 4 * (c["EDD"] ** 2 - c["ESD"] ** 2) * length_mm * 1e-3
    np.testing.assert_allclose(c["stroke_volume"], per_contraction, rtol=1e-12)
    # each contraction in the stage of its onset (of its minimum when the onset was missed)
    ticks = processed.ticks
    at = c["t_start"].fillna(c["t_min"]).to_numpy()
    stage = ticks["stage"].to_numpy()[np.searchsorted(ticks["t_s"].to_numpy(), at, "right") - 1]
    expected = [per_contraction[stage == s].mean() for s in (0, 1)]
    np.testing.assert_allclose(full.metrics["stroke_volume"], expected, rtol=1e-12)
    rows = _table(html_tables(html), "Contraction metrics")
    (row,) = [r for r in rows if r[0] == "stroke volume (nL)"]
    assert_printed([value(x) for x in row[1:]], expected, 4, "HTML stroke volume")
    (line,) = [x for x in pdf_sections(pdf)[1] if x.startswith("stroke volume (nL)")]
    assert_printed(numbers_after(line, "stroke volume (nL)"), expected, 4, "PDF stroke volume")


def test_every_contraction_metric_printed_is_the_tables(report):
    processed, full, html, pdf = report
    metrics = full.metrics
    rows = _table(html_tables(html), "Contraction metrics")
    assert rows[0] == ["", "no_flow", "flow"]
    body = rows[1:]
    assert len(body) == len(metrics.columns)
    lines = pdf_sections(pdf)[1]
    for row, name in zip(body, metrics.columns, strict=True):
        digits = 3 if name == "duration_s" else 4
        label = row[0]
        assert_printed([value(x) for x in row[1:]], metrics[name], digits, f"HTML {name}")
        (line,) = [x for x in lines if x.startswith(label + " ")]
        assert_printed(numbers_after(line, label), metrics[name], digits, f"PDF {name}")
    # counts by hand from the contractions: onsets per minute of each 10 s stage
    assert metrics["n_contractions"].sum() == len(full.contractions)
    onsets = full.contractions["t_start"].notna().sum()
    assert (metrics["frequency"] * metrics["duration_s"] / 60).sum() == pytest.approx(onsets)


def _tracking_by_hand(processed) -> dict[str, list[float]]:
    """Per stage and for the whole run: ticks, then mean, RMS and largest |error| of dP and
    of Pavg (measured − reference, cmH2O), the first SKIP_S s left out."""
    ticks = processed.ticks
    kept = ticks[ticks["t_s"] >= ticks["t_s"].iloc[0] + SKIP_S]
    parts = {"no_flow": kept[kept["stage"] == 0], "flow": kept[kept["stage"] == 1]}
    parts["whole run"] = kept
    out = {}
    for name, part in parts.items():
        row = [float(len(part))]
        for q in ("dP", "Pavg"):
            e = (part[q] - part[f"{q}_ref"]).to_numpy()
            row += [e.mean(), np.sqrt(np.mean(e**2)), np.abs(e).max()]
        out[name] = row
    return out


def _assert_fixed(printed: list[float], expected: list[float], what: str) -> None:
    """Tick counts exactly, errors to the 4 decimals they are printed with."""
    assert printed[0] == expected[0], what
    np.testing.assert_allclose(printed[1:], expected[1:], atol=0.51e-4, err_msg=what)


def test_tracking_errors_printed_are_recomputed_from_the_ticks(report):
    processed, _, html, pdf = report
    expected = _tracking_by_hand(processed)
    rows = _table(html_tables(html), "Pressure tracking errors")
    body = {r[0]: [value(x) for x in r[1:]] for r in rows if r[0] in expected}
    assert set(body) == set(expected)
    lines = pdf_sections(pdf)[2]
    for stage, want in expected.items():
        _assert_fixed(body[stage], want, f"HTML {stage}")
        (line,) = [x for x in lines if re.match(rf"{stage}\s+\d", x)]
        _assert_fixed(numbers_after(line, stage), want, f"PDF {stage}")
    assert expected["flow"][3] > 0.1  # the start of the flow stage: a real error to print


def _linear_by_hand(windows, stage: int, column: str) -> tuple[int, float, float]:
    """(n, R², RMSE) of a least-squares line of ``column`` against the window times."""
    part = windows[windows["stage"] == stage]
    x, y = part["t_mid_s"].to_numpy(), part[column].to_numpy()
    residual = y - np.polyval(np.polyfit(x, y, 1), x)
    r2 = 1 - np.sum(residual**2) / np.sum((y - y.mean()) ** 2)
    return len(y), r2, np.sqrt(np.mean(residual**2))


def test_linear_trend_fits_printed_are_recomputed_from_the_windows(report):
    processed, full, html, pdf = report
    fits = full.fits.reset_index(drop=True)
    rows = _table(html_tables(html), "Trend fits")[1:]
    lines = [x for x in pdf_sections(pdf)[3] if re.search(r" (linear|exponential) ", x)]
    assert len(rows) == len(lines) == len(fits) == 12  # 3 quantities, 2 models, 2 stages
    checked = 0
    for k, fit in fits.iterrows():
        html_numbers = [value(rows[k][3]), value(rows[k][4]), value(rows[k][6].split()[0])]
        tokens = re.split(r" (?:linear|exponential) ", lines[k])[1].split()
        pdf_numbers = [value(tokens[0]), value(tokens[1]), value(tokens[3])]
        table = [fit["n"], fit["r2"], fit["rmse"]]
        for printed in (html_numbers, pdf_numbers):
            assert printed[0] == table[0]
            assert_printed(printed[1:], table[1:], 3, f"fit {k}")
        if fit["model"] == "linear":
            stage = 0 if fit["selection"] == "stage no_flow" else 1
            n, r2, rmse = _linear_by_hand(processed.windows, stage, fit["y"])
            assert html_numbers[0] == n
            assert_printed(html_numbers[1:], [r2, rmse], 3, f"linear fit {k} by hand")
            checked += 1
    assert checked == 6
