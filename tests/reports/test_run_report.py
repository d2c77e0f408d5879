"""Per-run reports: the tracking-error statistics, the quality warnings, the diameter trace,
the figures, and the HTML and PDF files (rendered by Chromium and pdftoppm where present)."""

from __future__ import annotations

import base64
import dataclasses
import re

import numpy as np
import pandas as pd
import pytest
from rendering import chromium_images, pdf_pages_as_png
from report_runs import acquire_run

from elps.errors import InputError
from elps.processing.pipeline import process_run
from elps.reports import figures
from elps.reports.content import (
    build_run_report,
    diameter_trace,
    quality_warnings,
    write_run_report,
)
from elps.reports.html import run_html
from elps.reports.pdf import run_pages


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    run = acquire_run(tmp_path_factory.mktemp("report"))
    return process_run(run, window_s=2.0, progress=False)


@pytest.fixture(scope="module")
def written(processed):
    return write_run_report(processed)


def test_tracking_errors_per_stage_by_hand():
    ticks = pd.DataFrame(
        {
            "t_s": [0.0, 0.1, 0.2, 0.3, 0.4],
            "stage": [0, 0, 0, 1, 1],
            "dP_ref": [0.0, 0.0, 0.0, 1.0, 1.0],
            "dP": [0.1, -0.1, 0.3, 1.0, 0.6],
            "Pavg_ref": [3.0] * 5,
            "Pavg": [3.0, 3.0, 3.0, 3.2, 3.2],
        }
    )
    table = figures.tracking_errors(ticks, ["a", "b"], skip_s=0.0)
    assert table.index.tolist() == ["a", "b", "all"]
    assert table.loc["a", "n_ticks"] == 3
    assert table.loc["a", "dP_mean_error"] == pytest.approx(0.1)
    assert table.loc["a", "dP_rms_error"] == pytest.approx(np.sqrt((0.01 + 0.01 + 0.09) / 3))
    assert table.loc["a", "dP_max_abs_error"] == pytest.approx(0.3)
    assert table.loc["b", "dP_mean_error"] == pytest.approx(-0.2)
    assert table.loc["b", "Pavg_rms_error"] == pytest.approx(0.2)
    assert table.loc["all", "dP_max_abs_error"] == pytest.approx(0.4)
    late = figures.tracking_errors(ticks, ["a", "b"], skip_s=0.15)  # first two ticks out
    assert late.loc["a", "n_ticks"] == 1
    assert late.loc["a", "dP_mean_error"] == pytest.approx(0.3)
    with pytest.raises(InputError, match="Pavg_ref"):
        figures.tracking_errors(ticks.drop(columns="Pavg_ref"), ["a", "b"])


def test_window_frequency_counts_onsets_per_window():
    windows = pd.DataFrame(
        {
            "t_start_s": [0.0, 10.0, 20.0],
            "t_end_s": [10.0, 20.0, 25.0],
            "duration_s": [10.0, 10.0, 5.0],
        }
    )
    contractions = pd.DataFrame({"t_start": [1.0, 9.99, 10.0, np.nan, 24.0, 25.0]})
    np.testing.assert_allclose(figures.window_frequency(windows, contractions), [12.0, 6.0, 12.0])


def test_stage_spans():
    ticks = pd.DataFrame({"stage": [0, 0, 1, 1, 1, 2], "t_s": [0.0, 1, 2, 3, 4, 5]})
    assert figures.stage_spans(ticks) == [(0, 0.0, 1.0), (1, 2.0, 4.0), (2, 5.0, 5.0)]


def test_diameter_trace_without_video_is_every_kth_tick(processed):
    t, d, stage = diameter_trace(processed)
    ticks = processed.ticks
    step = round(1 / (np.median(np.diff(ticks["t_s"])) * 30.0))  # 160 Hz loop -> every 5th
    assert step == 5
    np.testing.assert_array_equal(t, ticks["t_s"].to_numpy()[::step])
    np.testing.assert_array_equal(d, ticks["inner_diameter"].to_numpy()[::step])
    np.testing.assert_array_equal(stage, ticks["stage"].to_numpy()[::step])


def test_diameter_trace_of_frames_takes_the_stage_of_the_last_tick(processed):
    frames = pd.DataFrame({"t_s": [0.0, 2.99, 3.01, 6.5], "inner_diameter": [1.0, 2, 3, 4]})
    with_video = dataclasses.replace(processed, frames=frames)
    t, d, stage = diameter_trace(with_video)
    switch = processed.ticks["t_s"][processed.ticks["stage"] == 1].iloc[0]
    assert 2.99 < switch < 3.01
    np.testing.assert_array_equal(stage, [0, 0, 1, 1])
    np.testing.assert_array_equal(d, [1.0, 2, 3, 4])


def test_quality_warnings(processed):
    tracking = figures.tracking_errors(processed.ticks, ["no_flow", "flow"])
    ok = {"status": "completed"}
    assert quality_warnings(processed, ok, [], tracking) == []
    frames = pd.DataFrame({"confidence": [0.9] * 8 + [0.2, np.nan]})
    bad = dataclasses.replace(
        processed,
        frames=frames,
        sync={**processed.sync, "dropped_frames": 5, "camera": {"residual_p99_s": 0.02}},
        windows=processed.windows.assign(diameter_coverage=0.5),
    )
    events = [{"kind": "interlock", "t_host_s": 2.5, "message": "pressure limit"}]
    tracking.loc["flow", "dP_rms_error"] = 0.5
    found = quality_warnings(bad, {"status": "aborted", "reason": "interlock"}, events, tracking)
    text = "\n".join(found)
    assert "run aborted: interlock" in text
    assert "1 interlock event(s); first at 2.50 s: pressure limit" in text
    assert "camera clock fit: 99th percentile residual 20.00 ms" in text
    assert "5 dropped frames (33.33 % of 15)" in text
    assert "20.0 % of frames with confidence below 0.5" in text
    assert f"{len(processed.windows)} of {len(processed.windows)} windows" in text
    assert "stage flow: dP RMS tracking error 0.500" in text
    assert len(found) == 7


def test_report_content(processed):
    report = build_run_report(processed)
    assert report.summary["final status"] == "completed"
    assert report.summary["protocol"].startswith("test")
    assert "processed with elps" in report.summary["software version"]
    assert "Hp = 5" in report.summary["gains"]
    assert report.summary["camera"] == "disabled"
    assert report.metrics.index.tolist() == ["no_flow", "flow"]
    assert "passive_diameter_um" in report.configuration
    assert [caption.split(" (Fig")[0] for caption, _ in report.figures][:2] == [
        "Pressure tracking, diameter and valve",
        "Window means: flow, diameter, wall shear stress; stages and valve",
    ]
    # only the fits made are tabled; the others are counted (fits.csv keeps their reasons)
    made = processed.fits_table["success"].astype(bool)
    assert len(report.fits) == made.sum() and report.fits_not_made == (~made).sum()
    assert report.fits_not_made > 0  # single-window stages cannot be fitted
    assert f"{report.fits_not_made} fit(s) not made" in run_html(report)


def test_contractions_figure_marks_every_contraction():
    contractions = pd.DataFrame(
        {
            "t_start": [1.0, np.nan, 7.0],
            "t_min": [2.0, 4.5, 8.0],
            "t_end": [4.0, 6.0, np.nan],
            "EDD": [600.0, np.nan, 605.0],
            "ESD": [500.0, 510.0, 505.0],
            "complete": [True, False, False],
        }
    )
    t = np.linspace(0, 10, 101)
    fig = figures.contractions_figure(t, np.full_like(t, 600.0), contractions)
    lines = fig.axes[0].lines
    np.testing.assert_array_equal(lines[1].get_xdata(), [1.0])  # complete: onset
    np.testing.assert_array_equal(lines[2].get_ydata(), [500.0])  # complete: ESD
    np.testing.assert_array_equal(lines[4].get_xdata(), [4.5, 8.0])  # incomplete: ESD times
    np.testing.assert_array_equal(lines[5].get_xdata(), [4.0, 6.0])  # finite ends


def test_html_is_self_contained_and_loads_in_chromium(written, processed, tmp_path):
    html = (processed.run_dir / "processed" / "report.html").read_text()
    sources = re.findall(r'src="([^"]*)"', html)
    assert len(sources) == len(written.figures) >= 3
    for src in sources:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "http" not in html.replace("http-equiv", "")
    for label in written.summary:
        assert f"<th>{label}</th>" in html
    assert "<th>frequency [1/min]</th>" in html and "<th>EDD [um]</th>" in html
    images, broken = chromium_images(processed.run_dir / "processed" / "report.html", tmp_path)
    assert (images, broken) == (len(written.figures), 0)


def test_pdf_renders_every_page(written, processed, tmp_path):
    pdf = processed.run_dir / "processed" / "report.pdf"
    assert pdf.read_bytes()[:5] == b"%PDF-"
    expected = sum(1 for _ in run_pages(written))
    pages = pdf_pages_as_png(pdf, tmp_path / "pages")
    assert len(pages) == expected
    assert all(p.stat().st_size > 1000 for p in pages)
