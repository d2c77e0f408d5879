"""Per-run reports: the tracking-error statistics, the quality warnings, the diameter trace,
the figures, and the HTML and PDF files (rendered by Chromium and pdftoppm where present);
what a reader sees: legends clear of labels and data, units with their symbols, A4 pages
holding tables together, figures of one width, empty rows that say why."""

from __future__ import annotations

import base64
import dataclasses
import re
import types

import numpy as np
import pandas as pd
import pytest
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.text import Text
from rendering import chromium_images, pdf_pages_as_png
from report_runs import acquire_run

from elps.errors import InputError
from elps.metrics.contractions import SUMMARY_UNITS
from elps.processing.pipeline import process_run
from elps.reports import figures, style, tables
from elps.reports.content import (
    COVERAGE_LIMIT,
    _diameter_unit,
    _kymograph,
    build_run_report,
    diameter_trace,
    quality_warnings,
    write_run_report,
)
from elps.reports.html import run_html
from elps.reports.pdf import A4_IN, Document, run_pages
from elps.rundir import read_metadata


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    run = acquire_run(tmp_path_factory.mktemp("report"))
    return process_run(run, window_s=2.0, progress=False)


@pytest.fixture(scope="module")
def written(processed):
    return write_run_report(processed)


@pytest.fixture(scope="module")
def pages(written):
    return run_pages(written)


ASCII_UNITS = re.compile(r"(?<![\w/.-])(um|uL/min|uL|cmH2O|dyn/cm2)(?!\w)")
"""Unit names as stored (ASCII) standing as words: a report writes their symbols (not in an
option's name, ``--passive-diameter-um``, which the reader copies)."""


def _visible_text(html: str) -> str:
    return re.sub(r"<[^>]+>", " ", re.sub(r'src="data:[^"]*"', "", html))


def _texts(fig) -> list[Text]:
    return [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]


def _drawn(fig):
    FigureCanvasAgg(fig).draw()
    return fig.canvas.get_renderer()


def _legend_clearances(fig) -> list[str]:
    """What the figure's legend overlaps: panels or texts (other than its own), by name."""
    renderer = _drawn(fig)
    (legend,) = fig.legends
    box = legend.get_window_extent(renderer).shrunk(0.98, 0.9)
    own = set(legend.get_texts()) | {legend.get_title()}
    hits = [f"panel {k}" for k, ax in enumerate(fig.axes) if box.overlaps(ax.bbox)]
    for text in _texts(fig):
        if text not in own and box.overlaps(text.get_window_extent(renderer)):
            hits.append(repr(text.get_text()))
    return hits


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


def test_coverage_at_the_limit_or_above_draws_no_warning(processed):
    """Only the windows with a diameter coverage below :data:`COVERAGE_LIMIT` (90 %) are
    listed: 100 % and exactly 90 % are not."""
    tracking = figures.tracking_errors(processed.ticks, ["no_flow", "flow"])
    n = len(processed.windows)
    coverage = np.ones(n)
    coverage[1], coverage[2] = COVERAGE_LIMIT, 0.5
    run = dataclasses.replace(
        processed,
        frames=pd.DataFrame({"confidence": [0.9] * 10}),  # tracked frames, all confident
        windows=processed.windows.assign(diameter_coverage=coverage),
    )
    (warning,) = quality_warnings(run, {"status": "completed"}, [], tracking)
    window = processed.windows["window"].iloc[2]
    assert warning == f"1 of {n} windows with diameter coverage below 90% (windows {window})"


def test_the_diameter_unit_is_the_tracked_frames_unit(processed):
    """A run tracked from its video without a calibration draws its diameters in px; a
    run whose diameter is the simulator's truth, in µm."""
    px = {**processed.units, "frames": {"inner_diameter": "px"}}
    video = dataclasses.replace(
        processed, attrs={**processed.attrs, "diameter_source": "video"}, units=px
    )
    truth = dataclasses.replace(
        processed, attrs={**processed.attrs, "diameter_source": "truth"}, units=px
    )
    assert (_diameter_unit(video), _diameter_unit(truth)) == ("px", "um")


def test_the_kymograph_caption_gives_both_site_centres_to_three_digits():
    """Sites at 0.1234 and 1.2345 mm: the caption says 0.123–1.23 mm (3 significant
    digits each) and counts the contractions, with none timed."""
    x = np.array([0.1234, 0.6789, 1.2345])
    t = np.arange(4.0)
    sites = types.SimpleNamespace(site_diameters=lambda: (np.ones((3, 4)), t, x), ticks=None)
    waves = pd.DataFrame({"direction": ["none"]})
    caption, _ = _kymograph(sites, ["a"], waves, "um", pd.DataFrame())
    assert "at 3 sites along the vessel (centres 0.123–1.23 mm from the frame's edge)" in caption
    assert "1 contraction: 0 timed as a travelling wave, 1 at once" in caption


def test_report_content(processed):
    report = build_run_report(processed)
    assert report.summary["final status"] == "completed"
    assert report.summary["protocol"].startswith("test")
    assert "processed with elps" in report.summary["software version"]
    assert "Hp = 5" in report.summary["gains"]
    assert report.summary["camera"] == "disabled"
    assert report.metrics.index.tolist() == ["no_flow", "flow"]
    assert "passive_diameter_um" in report.configuration
    captions = [f.caption for f in report.figures]
    assert captions[0].startswith("Pressure tracking, diameter and valve")
    assert captions[1].startswith("Inner diameter with the detected contractions")
    assert captions[2].startswith("Window means")
    assert "RMS tracking error over the run: ΔP" in captions[0]
    n = len(report.contractions)
    assert f"{n} contraction{'' if n == 1 else 's'}," in captions[1]
    # only the fits made are tabled; the others are counted (fits.csv keeps their reasons)
    made = processed.fits_table["success"].astype(bool)
    assert len(report.fits) == made.sum() and report.fits_not_made == (~made).sum()
    assert report.fits_not_made > 0  # single-window stages cannot be fitted
    assert f"{report.fits_not_made} trend fit(s) not made" in run_html(report)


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
    assert "<th>contraction frequency (min⁻¹)</th>" in html
    assert "<th>end-diastolic diameter EDD (µm)</th>" in html
    images, broken = chromium_images(processed.run_dir / "processed" / "report.html", tmp_path)
    assert (images, broken) == (len(written.figures), 0)


def test_pdf_renders_every_page(written, processed, tmp_path):
    pdf = processed.run_dir / "processed" / "report.pdf"
    assert pdf.read_bytes()[:5] == b"%PDF-"
    expected = sum(1 for _ in run_pages(written))
    pages = pdf_pages_as_png(pdf, tmp_path / "pages")
    assert len(pages) == expected
    assert all(p.stat().st_size > 1000 for p in pages)


def _stages(durations_s: list[float], rate_hz: float = 20.0) -> pd.DataFrame:
    stage = np.repeat(np.arange(len(durations_s)), (np.array(durations_s) * rate_hz).astype(int))
    return pd.DataFrame({"stage": stage, "t_s": np.arange(stage.size) / rate_hz})


def test_contractions_legend_is_a_real_legend_clear_of_stage_names_and_data():
    # the quickstart's stages, and two short ones whose names cannot sit side by side
    names = ["constant", "step", "ramp", "sines", "harmonics", "table", "short_a", "short_b"]
    ticks = _stages([6, 6, 8, 8, 6, 6, 0.5, 0.5])
    t = np.linspace(0, ticks["t_s"].iloc[-1], 800)
    d = 600 + 40 * np.sin(t)
    contractions = pd.DataFrame(
        {
            "t_start": [2.0, 9.0],
            "t_min": [3.0, 10.0],
            "t_end": [5.0, np.nan],
            "EDD": [640.0, 630.0],
            "ESD": [560.0, 570.0],
            "complete": [True, False],
        }
    )
    fig = figures.contractions_figure(t, d, contractions, ticks, names)
    (legend,) = fig.legends
    assert [x.get_text() for x in legend.get_texts()] == [
        "inner diameter",
        "onset, EDD",
        "end-systole, ESD",
        "end of relaxation",
        "incomplete",
    ]
    assert [h.get_marker() for h in legend.legend_handles][1:] == ["^", "v", "|", "^"]
    assert _legend_clearances(fig) == []
    renderer = fig.canvas.get_renderer()
    labels = [x for x in fig.axes[0].texts if x.get_text() in names]
    assert sorted(x.get_text() for x in labels) == sorted(names)
    boxes = [x.get_window_extent(renderer) for x in labels]
    clashes = [
        (labels[i].get_text(), labels[j].get_text())
        for i in range(len(boxes))
        for j in range(i + 1, len(boxes))
        if boxes[i].overlaps(boxes[j])
    ]
    assert clashes == []
    title = fig.axes[0].get_title(loc="right") + fig.axes[0].get_title()
    assert "^" not in title and "contractions" not in title  # no ASCII key any more


def test_every_report_figure_has_one_width_and_a_legend_clear_of_everything(written):
    for fig in written.figures:
        assert fig.figure.get_figwidth() == pytest.approx(style.FIGURE_WIDTH_IN)
        assert _legend_clearances(fig.figure) == [], fig.caption
        sizes = {x.get_fontsize() for x in _texts(fig.figure)}
        assert sizes <= {style.FONT_PT, style.SMALL_PT}, fig.caption
        families = {x.get_fontfamily()[0] for x in _texts(fig.figure)}
        assert families == {style.FONT_FAMILY}, fig.caption


def test_syringe_position_is_not_called_stage(written):
    windows = next(f for f in written.figures if f.caption.startswith("Window means"))
    labels = [ax.get_ylabel() for ax in windows.figure.axes]
    assert "syringe\nposition (mm)" in labels
    assert not [x for x in labels if "stage" in x]


def test_units_are_written_with_their_symbols_in_html_and_pdf(written, processed, pages):
    html = _visible_text((processed.run_dir / "processed" / "report.html").read_text())
    assert "µm" in html and "cmH₂O" in html and "min⁻¹" in html
    assert ASCII_UNITS.findall(html) == []
    pdf = " ".join(x.get_text() for page in pages for x in _texts(page))
    assert "µm" in pdf and "cmH₂O" in pdf and "dyn/cm²" in pdf  # the figures' labels too
    assert ASCII_UNITS.findall(pdf) == []


def test_passive_diameter_and_tone_say_why_they_are_empty(written, processed):
    table = written.tables[0]
    rows = {row[0]: row[1:] for row in table.rows}
    for label in ("passive diameter (µm) ᵃ", "tone = 1 − EDD / passive diameter ᵃ"):
        assert set(rows[label]) == {tables.NO_VALUE}
    assert any("passive (Ca²⁺-free) stage" in n for n in table.notes)
    html = (processed.run_dir / "processed" / "report.html").read_text()
    assert "passive (Ca²⁺-free) stage" in html
    # with a passive diameter the rows hold values and no note says otherwise
    metrics = written.metrics.assign(passive_diameter=700.0, tone=0.1)
    metrics.attrs["units"] = dict(SUMMARY_UNITS)
    given = tables.metrics_table(metrics, "")
    assert not any("passive" in n for n in given.notes)
    assert ("passive diameter (µm)", "700", "700") in given.rows


def test_pdf_is_a4_throughout_with_a_typeset_first_page_and_tables_together(written, pages):
    pdf = (written.run_dir / "processed" / "report.pdf").read_bytes()
    boxes = re.findall(rb"/MediaBox \[\s*([\d.\s]+?)\s*\]", pdf)
    assert len(boxes) == len(pages)
    for box in boxes:
        assert [float(v) for v in box.split()] == pytest.approx([0, 0, *np.multiply(A4_IN, 72)])
    first = _texts(pages[0])
    assert not [x for x in first if "monospace" in x.get_fontfamily()]
    title = next(x for x in first if x.get_text() == written.title)
    assert title.get_fontsize() == style.TITLE_PT
    assert set(written.summary) <= {x.get_text() for x in first}  # a cell per label

    def page_of(text: str) -> int:
        return next(k for k, page in enumerate(pages) if text in map(Text.get_text, _texts(page)))

    # tables share pages with the summary or a figure: no small table alone on a page
    assert page_of("Table 1.") == page_of("Run summary") == 0
    assert page_of("Table 2.") == 0 or pages[page_of("Table 2.")].findobj(Axes)
    assert len(pages) <= 4
    captions = [x.get_text() for page in pages for x in _texts(page)]
    assert [c for c in captions if c.startswith("Figure ")] == [
        f"Figure {k}." for k in range(1, len(written.figures) + 1)
    ]


def test_long_tables_continue_and_wide_ones_split_with_their_row_labels():
    long = tables.Table("Long.", ("name", "value"), tuple((f"row {k}", str(k)) for k in range(150)))
    doc = Document("footer")
    doc.new_page()
    doc.table(long, 1)
    pages = doc.finish()
    assert len(pages) == 3
    cells = [x.get_text() for page in pages for x in _texts(page)]
    assert [c for c in cells if c.startswith("row ")] == [f"row {k}" for k in range(150)]
    assert cells.count("Long. Continued.") == 2 and cells.count("name") == 3
    assert "page 3 of 3" in cells
    two = Document("footer")
    two.new_page()
    two.table(long, 1, columns=2)
    assert len(two.finish()) == 2  # side by side: half the pages
    wide = tables.Table(
        "Wide.", ("", *(f"stage_{k}" for k in range(30))), (("EDD (µm)", *["612.5"] * 30),)
    )
    doc = Document("footer")
    doc.new_page()
    doc.table(wide)
    cells = [x.get_text() for x in _texts(doc.finish()[0])]
    parts = [c for c in cells if c.startswith("Wide. Part")]
    assert len(parts) >= 3 and cells.count("EDD (µm)") == len(parts)
    assert sorted(c for c in cells if c.startswith("stage_")) == sorted(wide.header[1:])


def test_the_configuration_shows_the_controller_kind_the_run_used(written):
    used = read_metadata(written.run_dir)["controller"]["kind"]
    rows = written.settings.rows
    controller = rows[rows.index(("controller",)) + 1 :]
    kind = next(value for setting, value in controller if setting == "kind")
    assert kind == f"{used} (auto)"  # the protocol leaves the kind to the run


def test_the_settings_read_as_words_with_their_units():
    assert tables.setting_label("passive_diameter_um") == "passive diameter (µm)"
    assert tables.setting_label("leak_resistance_Pa_s_per_m3") == "leak resistance (Pa s/m³)"
    assert tables.setting_label("frequency_per_min") == "frequency (min⁻¹)"
    assert tables.setting_label("Hp") == "Hp" and tables.setting_label("fps") == "fps"
    assert tables.setting_label("um_per_px") == "µm/px"
    assert tables.setting_label("um_per_px_file") == "µm per px file"
    assert tables.setting_label("sensor_drift_cmH2O_per_s") == "sensor drift (cmH₂O/s)"
    table = tables.configuration_table(
        {"vessel": {"length_mm": 5.0, "limits": {"max_waveform_hz": 5}}}, "c"
    )
    assert table.rows == (("vessel",), ("length (mm)", "5"), ("limits: max waveform (Hz)", "5"))


def test_error_columns_keep_one_notation_and_durations_three_digits():
    assert style.fixed(1.2e-5, 4) == "0.0000" and style.fixed(-3e-5, 4) == "0.0000"
    assert style.fixed(-0.01234, 4) == "−0.0123" and style.fixed(float("nan"), 4) == "–"
    metrics = pd.DataFrame({"duration_s": [5.9994, 45.49]}, index=["a", "b"])
    assert tables.metrics_table(metrics, "m").rows[0][1:] == ("6", "45.5")
