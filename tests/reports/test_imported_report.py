"""The report of an imported recording (``elps-import``: a TIFF of a vessel, optionally a
pressure log; no syringes, valve, references, model or gains) shows what the run has: the
source recording and its calibration in the summary, the diameter (and the pressures, when
logged) over time, no tracking errors, no flow, shear or syringe panels, no empty axes and
no undefined values."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile
from matplotlib.lines import Line2D
from rendering import pdf_pages_as_png

from elps.processing.importing import import_recording
from elps.processing.pipeline import process_run
from elps.reports.content import write_run_report

UM_PER_PX = 2.0
FPS = 10.0
N_FRAMES = 150


def outer_diameter_px(t_s: np.ndarray) -> np.ndarray:
    """A resting vessel 80 px wide with contractions of 16 px starting at 3, 7 and 11 s
    (0.6 s down, 1.5 s back)."""
    d = np.full(t_s.shape, 80.0)
    for onset in (3.0, 7.0, 11.0):
        phase = t_s - onset
        d -= 16 * np.where((phase >= 0) & (phase < 0.6), phase / 0.6, 0.0)
        d -= 16 * np.where((phase >= 0.6) & (phase < 2.1), 1 - (phase - 0.6) / 1.5, 0.0)
    return d


def vessel_stack(outer_px: np.ndarray, shape=(100, 160), wall_px=8.0) -> np.ndarray:
    """8-bit frames of a vertical vessel, one per outer diameter (px): bright background,
    dark walls, mid-grey lumen, blurred, with a little noise."""
    rng = np.random.default_rng(3)
    h, w = shape
    r = np.abs(np.arange(w) + 0.5 - w / 2)
    frames = []
    for d in outer_px:
        profile = np.where(r < d / 2, 0.3, 0.85)
        profile = np.where(r < d / 2 - wall_px, 0.6, profile)
        image = cv2.GaussianBlur(np.tile(profile, (h, 1)).astype(np.float32), (0, 0), 1.5)
        frames.append(np.clip((image + rng.normal(0, 0.004, (h, w))) * 255, 0, 255))
    return np.stack(frames).round().astype(np.uint8)


@pytest.fixture(scope="module", params=["frames only", "with a pressure log"])
def imported(request, tmp_path_factory):
    """(run dir, report, whether pressures were logged) of an imported TIFF, without and
    with a pressure log."""
    folder = tmp_path_factory.mktemp("imported")
    t = np.arange(N_FRAMES) / FPS
    tifffile.imwrite(folder / "vessel.tif", vessel_stack(outer_diameter_px(t)))
    pressure = None
    if request.param == "with a pressure log":
        pressure = folder / "pressures.csv"
        logged = np.arange(0, t[-1] + 0.01, 0.05)
        pd.DataFrame({"t_s": logged, "P1": 5 + 0.1 * logged, "P2": 3 + 0 * logged}).to_csv(
            pressure, index=False
        )
    run = import_recording(
        folder / "vessel.tif",
        UM_PER_PX,
        folder / "run",
        fps=FPS,
        pressure=pressure,
        progress=False,
    )
    return run, write_run_report(process_run(run, progress=False)), pressure is not None


def _finite_data(artist) -> bool:
    if isinstance(artist, Line2D):
        x, y = (np.asarray(v, float) for v in artist.get_data())
        return bool((np.isfinite(x) & np.isfinite(y)).any())
    offsets = np.asarray(artist.get_offsets(), float)
    paths = [p.vertices for p in artist.get_paths()]
    return bool(np.isfinite(offsets).all(axis=-1).any()) or any(
        np.isfinite(v).all(axis=-1).any() for v in paths if len(v)
    )


def _labels(report) -> list[str]:
    """Every axis label and legend text of the report's figures."""
    out = []
    for f in report.figures:
        for ax in f.figure.axes:
            out += [ax.get_ylabel(), ax.get_xlabel()]
        for legend in f.figure.legends + [ax.get_legend() for ax in f.figure.axes]:
            out += [t.get_text() for t in legend.get_texts()] if legend else []
    return out


def test_the_summary_shows_the_source_recording_and_its_calibration(imported):
    run, report, logged = imported
    summary = report.summary
    for label in ("model", "gains", "seed", "protocol", "start / end (UTC)", "camera"):
        assert label not in summary
    assert summary["source recording"].endswith("(tiff: vessel.tif)")
    assert summary["calibration"] == "2 µm/px, from --um-per-px"
    assert summary["frame times"] == "from --fps 10"
    assert summary["frames"] == "150 frames of 160 × 100 px, 8-bit, at 0 s to 14.9 s"
    assert summary["software version"].startswith("imported with elps ")
    assert summary["duration"] == "15 s (150 frames at 10 fps)"
    # the summary's duration is the one the contraction metrics count
    assert report.metrics["duration_s"].tolist() == [15.0]
    assert summary["pressures"] == (
        f"from {run.parent / 'pressures.csv'}" if logged else "none recorded"
    )


def test_no_tracking_errors_without_references(imported):
    _, report, _ = imported
    assert [t.caption for t in report.tables if "tracking" in t.caption.lower()] == []
    assert not any("tracking" in f.caption.lower() for f in report.figures)


def test_figure_1_shows_the_diameters_and_the_logged_pressures(imported):
    _, report, logged = imported
    first = report.figures[0]
    labels = [ax.get_ylabel() for ax in first.figure.axes]
    legend = [t.get_text() for t in first.figure.legends[0].get_texts()]
    assert legend == ["outer diameter", "inner diameter"]
    (outer,) = [line for line in first.figure.axes[0].lines if line.get_label() == legend[0]]
    # the tracked outer diameter, in µm, where the frames were drawn
    t = outer.get_xdata()
    assert np.abs(outer.get_ydata() - outer_diameter_px(t) * UM_PER_PX).max() < 3 * UM_PER_PX
    if logged:
        assert labels == ["diameter (µm)", "P$_\\mathregular{avg}$ (cmH₂O)", "ΔP (cmH₂O)"]
        assert "mean pressure" in first.caption and "pressures.csv" in first.caption
    else:
        assert labels == ["diameter (µm)"]
        assert "pressure" not in first.caption


def test_every_axes_of_every_figure_has_finite_data(imported):
    _, report, _ = imported
    assert len(report.figures) >= 3
    for k, f in enumerate(report.figures, start=1):
        for ax in f.figure.axes:
            if not ax.get_visible():
                continue
            artists = [*ax.lines, *ax.collections]
            assert any(_finite_data(a) for a in artists), (k, ax.get_ylabel())


def test_no_syringe_valve_or_flow_panels_and_one_note_why(imported):
    _, report, _ = imported
    shown = " ".join(_labels(report)).lower()
    for word in ("syringe", "valve", "q (", "τ", "tau"):
        assert word not in shown
    captions = " ".join(f.caption for f in report.figures)
    assert captions.count("no syringe positions") == 1
    assert "the syringe positions and the valve state" not in captions


def test_counts_in_captions_agree_with_their_nouns(imported):
    _, report, _ = imported
    (caption,) = [f.caption for f in report.figures if "detected contractions" in f.caption]
    n = len(report.contractions)
    assert n >= 1
    assert f": {n} contraction{'' if n == 1 else 's'}, " in caption


def test_the_html_has_no_undefined_values(imported):
    run, _, _ = imported
    html = (run / "processed" / "report.html").read_text()
    text = re.sub(r"<[^>]+>", " ", re.sub(r'src="data:[^"]*"', "", html))
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)
    assert " ? " not in text and "seed" not in text
    assert "acquired with" not in text


def test_the_pdf_renders_every_page(imported, tmp_path):
    run, _, _ = imported
    pngs = pdf_pages_as_png(run / "processed" / "report.pdf", tmp_path / "pages")
    assert 1 <= len(pngs) <= 4
    assert all(p.stat().st_size > 1000 for p in pngs)
