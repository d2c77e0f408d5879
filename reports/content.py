"""What a run's report holds, independent of its format (HTML: :mod:`elps.reports.html`,
PDF: :mod:`elps.reports.pdf`).

:func:`build_run_report` turns a :class:`~elps.processing.pipeline.ProcessedRun` and its run
directory's metadata and events into a :class:`RunReport`: the run summary (protocol,
configuration, model, gains, software version, final status), the tracking errors, the
Table 2-style contraction metrics per stage (:func:`elps.metrics.contractions.summarize_stages`),
the trend fits, the quality warnings and the figures (:mod:`elps.reports.figures`).
:func:`write_run_report` writes ``report.html`` and ``report.pdf`` into ``RUN_DIR/processed/``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from matplotlib.figure import Figure

import elps
from elps.metrics.contractions import find_contractions, summarize_stages
from elps.processing.pipeline import OUTPUT_DIR, ProcessedRun, process_run
from elps.reports import figures
from elps.reports.html import write_html
from elps.reports.pdf import write_pdf
from elps.rundir import read_events, read_metadata

log = logging.getLogger(__name__)

HTML_NAME = "report.html"
PDF_NAME = "report.pdf"

TRACE_RATE_HZ = 30.0
"""Without video frames the diameter trace for contraction detection is the tick-aligned
diameter taken at every k-th tick, k = round(loop rate / TRACE_RATE_HZ): a camera's rate."""

SYNC_P99_LIMIT_S = 0.005
"""Warn when the 99th percentile of a clock fit's residuals exceeds this (s)."""
CONFIDENCE_LIMIT = 0.5
LOW_CONFIDENCE_SHARE = 0.05
"""Warn when more than LOW_CONFIDENCE_SHARE of the frames have a tracking confidence below
CONFIDENCE_LIMIT (or no diameter)."""
COVERAGE_LIMIT = 0.9
"""Warn when a window's diameter coverage (share of its frames with a diameter) is below."""
TRACKING_RMS_LIMIT_cmH2O = 0.1
"""Warn when the RMS tracking error of dP or Pavg in a stage exceeds this (cmH2O)."""

FITS_COLUMNS = ("y", "x", "model", "selection", "n", "r2", "aicc", "rmse", "formula")
"""Columns of the fits table shown in the reports."""


@dataclass(frozen=True)
class RunReport:
    """The content of one run's report.

    ``summary``: label -> text, in display order. ``configuration``: the resolved protocol's
    sections as YAML text. ``warnings``: quality warnings, each a sentence; ``notes``: the
    processing notes. ``tracking``: :func:`~elps.reports.figures.tracking_errors`;
    ``metrics``: ``summarize_stages`` (units in ``.attrs["units"]``); ``contractions``: one
    row per contraction; ``fits``: the fits made (:data:`FITS_COLUMNS`); ``fits_not_made``:
    how many the processing could not make (too few windows; ``fits.csv`` says why).
    ``figures``: (title, Figure) pairs in display order.
    """

    run_dir: Path
    title: str
    summary: dict[str, str]
    configuration: str
    warnings: tuple[str, ...]
    notes: tuple[str, ...]
    tracking: pd.DataFrame
    metrics: pd.DataFrame
    contractions: pd.DataFrame
    fits: pd.DataFrame
    figures: tuple[tuple[str, Figure], ...]
    fits_not_made: int = 0


def stage_names(metadata: dict[str, Any], ticks: pd.DataFrame) -> list[str]:
    """Stage names by index from the metadata (``stages``), else ``stage <k>``."""
    names = [s["name"] for s in sorted(metadata.get("stages") or [], key=lambda s: s["index"])]
    top = int(ticks["stage"].max()) + 1 if len(ticks) else 0
    return names + [f"stage {k}" for k in range(len(names), top)]


def diameter_trace(processed: ProcessedRun) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time s, inner diameter um, stage index) for contraction detection: the frames'
    diameters when the video was tracked, else the ticks' (:data:`TRACE_RATE_HZ`). The stage
    of a frame is that of the last tick at or before it. Empty arrays without a diameter."""
    ticks, frames = processed.ticks, processed.frames
    if "inner_diameter" in frames and frames["inner_diameter"].notna().any():
        t = frames["t_s"].to_numpy(float)
        d = frames["inner_diameter"].to_numpy(float)
        k = np.clip(np.searchsorted(ticks["t_s"].to_numpy(), t, side="right") - 1, 0, None)
        return t, d, ticks["stage"].to_numpy()[k]
    if not ticks["inner_diameter"].notna().any():
        return np.array([]), np.array([]), np.array([], dtype=int)
    dt = float(np.median(np.diff(ticks["t_s"].to_numpy())))
    step = max(1, round(1.0 / (dt * TRACE_RATE_HZ)))
    part = ticks.iloc[::step]
    return (
        part["t_s"].to_numpy(float),
        part["inner_diameter"].to_numpy(float),
        part["stage"].to_numpy(),
    )


def stage_metrics(processed: ProcessedRun, names: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(Table 2-style metrics per stage, contractions) of the run's diameter trace (empty
    tables without a diameter); stroke volume with the configured vessel length."""
    t, d, stage = diameter_trace(processed)
    if t.size < 2 or np.isfinite(d).sum() < 2:
        return pd.DataFrame(), pd.DataFrame(columns=["t_start", "t_min", "t_end", "complete"])
    length_mm = (processed.attrs.get("hydraulics") or {}).get("vessel_length_mm")
    metrics = summarize_stages(d, t, stage, names, length_mm=length_mm)
    contractions = find_contractions(d, t, length_mm=length_mm)
    return metrics, contractions


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _diagonal(matrix: Any) -> str:
    if matrix is None:
        return "?"
    return "[" + ", ".join(f"{v:.4g}" for v in np.diag(np.atleast_2d(matrix))) + "]"


def run_summary(
    processed: ProcessedRun, metadata: dict[str, Any], names: list[str]
) -> dict[str, str]:
    """The run summary: protocol, status, backend, seed, times, software versions, model,
    gains, camera and processing settings, as label -> text."""
    protocol = metadata.get("protocol") or {}
    model = metadata.get("model") or {}
    gains = metadata.get("gains") or {}
    camera = protocol.get("camera") or {}
    status = metadata.get("status", "unknown")
    if metadata.get("reason"):
        status += f" ({metadata['reason']})"
    stages = ", ".join(
        f"{s['name']} ({_fmt(float(s['duration_s']))} s)" for s in metadata.get("stages") or []
    )
    attrs = processed.attrs
    return {
        "run directory": str(processed.run_dir),
        "protocol": f"{protocol.get('name', '?')}: {protocol.get('description', '')}".strip(),
        "stages": stages or ", ".join(names),
        "final status": status,
        "backend": str(metadata.get("backend", "?")),
        "seed": str(metadata.get("seed")),
        "start / end (UTC)": f"{metadata.get('start_utc', '?')} / {metadata.get('end_utc', '?')}",
        "duration": f"{_fmt(float(metadata.get('duration_s', np.nan)))} s, "
        f"{metadata.get('ticks', metadata.get('n_ticks', '?'))} ticks at "
        f"{_fmt(float(metadata.get('loop_rate_hz', np.nan)))} Hz",
        "software version": f"acquired with elps {metadata.get('package_version', '?')}, "
        f"processed with elps {elps.__version__}",
        "model": f"{model.get('description', '?')} (order {model.get('order', '?')}, "
        f"Ts {_fmt(float(model.get('Ts_s', np.nan)))} s)",
        "gains": f"MPC horizon Hp = {gains.get('Hp', '?')}, diag Q = {_diagonal(gains.get('Q'))}, "
        f"diag R = {_diagonal(gains.get('R'))}, runs on {gains.get('runs_on', '?')}",
        "camera": (
            f"{_fmt(float(camera.get('fps', np.nan)))} fps, "
            f"{_fmt(float(camera.get('um_per_px', np.nan)))} um/px, "
            f"{metadata.get('frames', 0)} frames, {metadata.get('dropped_frames', 0)} dropped"
            if camera.get("enabled", True)
            else "disabled"
        ),
        "processing": f"windows of {_fmt(float(attrs.get('window_s', np.nan)))} s, "
        f"diameter from {attrs.get('diameter_source', '?')}, compliance correction "
        f"{'on' if attrs.get('compliance_correction') else 'off'}",
    }


def quality_warnings(
    processed: ProcessedRun,
    metadata: dict[str, Any],
    events: list[dict[str, Any]],
    tracking: pd.DataFrame,
) -> list[str]:
    """Quality warnings: an aborted or killed run, interlocks and faults (events), clock-fit
    residuals (:data:`SYNC_P99_LIMIT_S`), dropped frames, tracking confidence
    (:data:`CONFIDENCE_LIMIT`), diameter coverage (:data:`COVERAGE_LIMIT`) and pressure
    tracking errors (:data:`TRACKING_RMS_LIMIT_cmH2O`)."""
    out = []
    status = metadata.get("status")
    if status == "aborted":
        out.append(f"run aborted: {metadata.get('reason') or 'no reason given'}")
    elif status == "running":
        out.append("run status still 'running': the run was killed; its last second is dropped")
    for kind in ("interlock", "fault"):
        hits = [e for e in events if e.get("kind") == kind]
        if hits:
            first = hits[0]
            t = float(first.get("t_host_s", np.nan))
            out.append(
                f"{len(hits)} {kind} event(s); first at {t:.2f} s: {first.get('message', '')}"
            )
    for name in ("device", "camera"):
        fit = processed.sync.get(name) or {}
        p99 = fit.get("residual_p99_s")
        if p99 is not None and p99 > SYNC_P99_LIMIT_S:
            out.append(
                f"{name} clock fit: 99th percentile residual {p99 * 1e3:.2f} ms "
                f"(> {SYNC_P99_LIMIT_S * 1e3:.0f} ms)"
            )
    dropped = int(processed.sync.get("dropped_frames") or 0)
    if dropped:
        total = dropped + len(processed.frames)
        out.append(f"{dropped} dropped frames ({100 * dropped / total:.2f} % of {total})")
    frames = processed.frames
    if "confidence" in frames and len(frames):
        low = ~(frames["confidence"] >= CONFIDENCE_LIMIT)
        if low.mean() > LOW_CONFIDENCE_SHARE:
            out.append(
                f"diameter tracking: {100 * low.mean():.1f} % of frames with confidence below "
                f"{CONFIDENCE_LIMIT} (or untracked)"
            )
    windows = processed.windows
    if len(frames) and "diameter_coverage" in windows:
        poor = windows[windows["diameter_coverage"] < COVERAGE_LIMIT]
        if len(poor):
            out.append(
                f"{len(poor)} of {len(windows)} windows with diameter coverage below "
                f"{COVERAGE_LIMIT:.0%} (windows {', '.join(map(str, poor['window'][:10]))})"
            )
    for stage, row in tracking.drop(index="all", errors="ignore").iterrows():
        for q in ("dP", "Pavg"):
            rms = row[f"{q}_rms_error"]
            if rms > TRACKING_RMS_LIMIT_cmH2O:
                out.append(
                    f"stage {stage}: {q} RMS tracking error {rms:.3f} cmH2O "
                    f"(> {TRACKING_RMS_LIMIT_cmH2O} cmH2O)"
                )
    return out


def _configuration(metadata: dict[str, Any]) -> str:
    protocol = metadata.get("protocol") or {}
    sections = {
        k: protocol[k] for k in ("rig", "vessel", "camera", "controller", "safety") if k in protocol
    }
    return yaml.safe_dump(sections, sort_keys=True, default_flow_style=None, width=90)


def build_run_report(processed: ProcessedRun) -> RunReport:
    """Assemble the report of a processed run (its run directory's ``metadata.json`` and
    ``events.jsonl`` supply the summary, configuration and events)."""
    metadata = read_metadata(processed.run_dir)
    events = read_events(processed.run_dir / "events.jsonl")
    names = stage_names(metadata, processed.ticks)
    tracking = figures.tracking_errors(processed.ticks, names)
    metrics, contractions = stage_metrics(processed, names)
    table = processed.fits_table
    made = table[table["success"].astype(bool)] if "success" in table else table
    fits = made[[c for c in FITS_COLUMNS if c in made]] if len(made) else made
    figs: list[tuple[str, Figure]] = [
        (
            "Pressure tracking, diameter and valve (Fig. 4/5)",
            figures.tracking_figure(processed.ticks, names, tracking),
        ),
        (
            "Window means: flow, diameter, wall shear stress; stages and valve (Fig. 7)",
            figures.windows_figure(
                processed.windows, processed.ticks, names, contractions if len(metrics) else None
            ),
        ),
    ]
    fit_fig = figures.fits_figure(processed.windows, processed.fits)
    if fit_fig is not None:
        figs.append(("Trend fits (Fig. 8)", fit_fig))
    if len(contractions) or len(metrics):
        t, d, _ = diameter_trace(processed)
        figs.append(
            (
                "Diameter trace with detected contractions",
                figures.contractions_figure(t, d, contractions, processed.ticks, names),
            )
        )
    for caption, fig in figs:
        fig.suptitle(caption, fontsize=9)
    protocol = metadata.get("protocol") or {}
    return RunReport(
        run_dir=processed.run_dir,
        title=f"ELPS run report: {protocol.get('name', processed.run_dir.name)}",
        summary=run_summary(processed, metadata, names),
        configuration=_configuration(metadata),
        warnings=tuple(quality_warnings(processed, metadata, events, tracking)),
        notes=tuple(processed.attrs.get("notes") or ()),
        tracking=tracking,
        metrics=metrics,
        contractions=contractions,
        fits=fits,
        figures=tuple(figs),
        fits_not_made=len(table) - len(made),
    )


@dataclass(frozen=True)
class RunOutcome:
    """What processing and reporting one run left behind (small, picklable: the result of a
    Dask task): the run and its ``processed/`` folder, the report files, the metrics per
    stage (``summarize_stages``) and the quality warnings."""

    run_dir: Path
    processed_dir: Path
    html: Path
    pdf: Path
    metrics: pd.DataFrame
    warnings: tuple[str, ...]


def process_and_report(run_dir: str | Path, **options: Any) -> RunOutcome:
    """Process a run (:func:`elps.processing.pipeline.process_run` with ``options``), write
    its outputs and its report into ``RUN_DIR/processed/``."""
    processed = process_run(run_dir, **{**options, "write": True})
    report = write_run_report(processed)
    out = processed.run_dir / OUTPUT_DIR
    return RunOutcome(
        run_dir=processed.run_dir,
        processed_dir=out,
        html=out / HTML_NAME,
        pdf=out / PDF_NAME,
        metrics=report.metrics,
        warnings=report.warnings,
    )


def write_run_report(processed: ProcessedRun, out_dir: str | Path | None = None) -> RunReport:
    """Build the report and write ``report.html`` and ``report.pdf`` into ``out_dir``
    (default ``RUN_DIR/processed``); returns the report."""
    out = Path(out_dir) if out_dir is not None else processed.run_dir / OUTPUT_DIR
    out.mkdir(parents=True, exist_ok=True)
    report = build_run_report(processed)
    write_html(report, out / HTML_NAME)
    write_pdf(report, out / PDF_NAME)
    log.info("%s: wrote %s and %s", processed.run_dir, HTML_NAME, PDF_NAME)
    return report
