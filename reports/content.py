"""What a run's report holds, independent of its format (HTML: :mod:`elps.reports.html`,
PDF: :mod:`elps.reports.pdf`).

:func:`build_run_report` turns a :class:`~elps.processing.pipeline.ProcessedRun` and its run
directory's metadata and events into a :class:`RunReport`: the run summary (protocol,
configuration, model, gains, software version, final status), the tracking errors, the
Table 2-style contraction metrics per stage (:func:`elps.metrics.contractions.summarize_stages`),
the trend fits, the quality warnings, the figures (:mod:`elps.reports.figures`) and the
tables as the reports show them (:mod:`elps.reports.tables`). :func:`write_run_report` writes
``report.html`` and ``report.pdf`` into ``RUN_DIR/processed/``.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from matplotlib.figure import Figure, FigureBase

import elps
from elps.errors import InputError
from elps.metrics.contractions import COLUMNS as CONTRACTION_COLUMN_UNITS
from elps.metrics.contractions import (
    SUMMARY_UNITS,
    check_passive_stage,
    find_contractions,
    summarize_stages,
)
from elps.metrics.propagation import propagation, summarize_propagation
from elps.processing.gaps import CameraGap, gap_warning
from elps.processing.pipeline import (
    NETCDF_NAME,
    OUTPUT_DIR,
    ProcessedRun,
    add_tables,
    process_run,
)
from elps.processing.reader import IMPORT_BACKEND
from elps.progress import Steps
from elps.reports import figures, tables
from elps.reports.html import write_html
from elps.reports.pdf import write_pdf
from elps.reports.style import laid_out, number, symbols, unit_symbol
from elps.rundir import read_events, read_metadata

log = logging.getLogger(__name__)

HTML_NAME = "report.html"
PDF_NAME = "report.pdf"
CONTRACTIONS_NAME = "contractions.csv"
"""One row per contraction (``find_contractions`` with the stage of its onset and, with
sites, its propagation), written beside the report."""
PROPAGATION_NAME = "propagation.csv"
"""One row per contraction of the sites' mean trace (``stage_propagation``), with sites."""
PROPAGATION_STAGES_NAME = "propagation_stages.csv"
"""The propagation per stage (``summarize_propagation``), with sites."""
CONTRACTION_UNITS = {
    **CONTRACTION_COLUMN_UNITS,
    "stage": "",
    "direction": "",
    "velocity_mm_s": "mm/s",
    "velocity_se_mm_s": "mm/s",
    "pacemaker_mm": "mm",
    "n_sites": "1",
}
"""Units of the columns of ``contractions.csv`` (and the ``contractions`` group of
processed.nc)."""
MATCH_S = 0.5
"""Largest distance between a contraction's end-systole in the whole-frame trace and in the
sites' mean trace for the propagation to join it in contractions.csv, s."""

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

CONFIGURATION_SECTIONS = ("rig", "vessel", "camera", "controller", "safety")
"""Sections of the resolved protocol the report lists at its end."""

PAPER = "Kornuta et al."
"""The paper whose figures and tables the report's follow."""


@dataclass(frozen=True)
class ReportFigure:
    """A figure of the report: its ``caption``; ``figure``, drawn alone at the report's
    figure width and laid out (the HTML page shows it); ``draw(fig=...)`` draws the same
    figure into a given Figure or SubFigure (the PDF places it on its pages)."""

    caption: str
    figure: Figure
    draw: Callable[..., FigureBase]


MARK_COLUMNS = ("t_s", "stage", "note", "client")
"""Columns of :func:`operator_marks`."""


@dataclass(frozen=True)
class RunReport:
    """The content of one run's report.

    Text is written with unit symbols (µm, cmH₂O: :func:`elps.reports.style.symbols`).
    ``summary``: label -> text, in display order. ``configuration``: the resolved protocol's
    sections as YAML text (``settings``: the same as a table). ``warnings``: quality
    warnings, each a sentence; ``notes``: the processing notes. ``tracking``:
    :func:`~elps.reports.figures.tracking_errors`; ``metrics``: ``summarize_stages`` (units
    in ``.attrs["units"]``); ``contractions``: one row per contraction; ``fits``: the fits
    made (:data:`FITS_COLUMNS`); ``fits_not_made``: how many the processing could not make
    (too few windows; ``fits.csv`` says why). ``figures``: in display order. ``tables``: the
    numbered tables as both formats show them (metrics, propagation, tracking errors, fits).
    ``propagation``, ``propagation_stages``: :func:`stage_propagation` (empty without sites).
    ``marks``: the operator's marks (:func:`operator_marks`), drawn on the time-series
    figures and listed in the last table.
    """

    run_dir: Path
    title: str
    subtitle: str
    summary: dict[str, str]
    configuration: str
    warnings: tuple[str, ...]
    notes: tuple[str, ...]
    tracking: pd.DataFrame
    metrics: pd.DataFrame
    contractions: pd.DataFrame
    fits: pd.DataFrame
    figures: tuple[ReportFigure, ...]
    tables: tuple[tables.Table, ...]
    settings: tables.Table
    fits_not_made: int = 0
    propagation: pd.DataFrame = field(default_factory=pd.DataFrame)
    propagation_stages: pd.DataFrame = field(default_factory=pd.DataFrame)
    marks: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=list(MARK_COLUMNS)))

    @property
    def summary_table(self) -> tables.Table:
        """The run summary as a table of label-value pairs."""
        return tables.pairs_table(self.summary, "")

    @property
    def remarks(self) -> tuple[str, ...]:
        """Sentences in place of what the run did not allow: no contraction metrics without
        a diameter; fits not made when none was (the fits table notes them otherwise)."""
        out = [tables.NO_METRICS] if self.metrics.empty else []
        if self.fits_not_made and not len(self.fits):
            out.append(tables.NOT_MADE.format(n=self.fits_not_made))
        return tuple(out)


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
        return t, frames["inner_diameter"].to_numpy(float), _stage_at(processed, t)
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


def stage_metrics(
    processed: ProcessedRun,
    names: list[str],
    passive_stage: str | None = None,
    passive_diameter_um: float | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(Table 2-style metrics per stage, contractions) of the run's diameter trace (empty
    tables without a diameter); stroke volume with the processing's vessel length; the
    passive diameter (for the tone) from ``passive_stage`` at each stage's Pavg, or
    ``passive_diameter_um`` (``summarize_stages``; its source in
    ``.attrs["passive_source"]``)."""
    t, d, stage = diameter_trace(processed)
    if t.size < 2 or np.isfinite(d).sum() < 2:
        return pd.DataFrame(), pd.DataFrame(columns=["t_start", "t_min", "t_end", "complete"])
    length_mm = (processed.attrs.get("hydraulics") or {}).get("vessel_length_mm")
    # with Pavg, diameter changes the run's passive pressure-diameter relation explains are
    # not contractions (elps.metrics.passive); the contractions' note says which applied
    pavg = _frame_pavg(processed, t)
    metrics = summarize_stages(
        d,
        t,
        stage,
        names,
        passive_stage=passive_stage,
        passive_diameter_um=passive_diameter_um,
        length_mm=length_mm,
        pavg_cmH2O=pavg,
    )
    contractions = find_contractions(d, t, length_mm=length_mm, pavg_cmH2O=pavg)
    return metrics, contractions


def _frame_pavg(processed: ProcessedRun, t: np.ndarray) -> np.ndarray | None:
    """Pavg at times ``t`` (s), interpolated from the ticks; None when the run lacks it."""
    ticks = processed.ticks
    if "Pavg" in ticks and len(ticks) and ticks["Pavg"].notna().all():
        return np.interp(t, ticks["t_s"].to_numpy(float), ticks["Pavg"].to_numpy(float))
    return None


def _stage_at(processed: ProcessedRun, t: np.ndarray) -> np.ndarray:
    """Stage index at times ``t``: that of the last tick at or before each."""
    ticks = processed.ticks
    k = np.clip(np.searchsorted(ticks["t_s"].to_numpy(), t, side="right") - 1, 0, None)
    return ticks["stage"].to_numpy()[k]


PROPAGATION_STAGE_UNITS = {
    "n": "1",
    "n_simultaneous": "1",
    "velocity_mm_s": "mm/s",
    "velocity_iqr_mm_s": "mm/s",
    "share_plus_x": "1",
    "share_minus_x": "1",
    "share_both": "1",
    "pacemaker_mm": "mm",
}
"""Units of :func:`stage_propagation`'s per-stage table."""


def stage_propagation(
    processed: ProcessedRun, names: list[str]
) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
    """(one row per contraction: :func:`elps.metrics.propagation.propagation` of the sites'
    diameters with the stage of its end-systole; one row per stage:
    :func:`~elps.metrics.propagation.summarize_propagation`; notes). Empty tables without
    sites (no video, ``sites=0``). With Pavg, passive distension is removed at every site
    as for the contractions."""
    d, t, x = processed.site_diameters()
    if not d.size:
        return pd.DataFrame(), pd.DataFrame(), []
    info = processed.attrs.get("sites") or {}
    try:
        waves = propagation(
            d, t, x, window_mm=info.get("window_mm"), pavg_cmH2O=_frame_pavg(processed, t)
        )
    except InputError as error:
        return pd.DataFrame(), pd.DataFrame(), [f"Propagation not computed: {error}."]
    waves.insert(
        0,
        "stage",
        [names[int(k)] for k in _stage_at(processed, waves["t_min"].to_numpy(float))],
    )
    order = [n for n in names if n in set(waves["stage"])]
    per_stage = pd.DataFrame(
        [summarize_propagation(waves[waves["stage"] == n]) for n in order],
        index=pd.Index(order, name="stage"),
    )
    per_stage.attrs["units"] = PROPAGATION_STAGE_UNITS
    return waves, per_stage, []


def operator_marks(events: list[dict[str, Any]], processed: ProcessedRun) -> pd.DataFrame:
    """The operator's marks of the run (``events.jsonl`` lines of kind "mark": a live
    console's, with ``note`` and ``client``, or an imported recording's, whose text is the
    ``message``), in time order: host time ``t_s`` (s), the ``stage`` then running, the
    ``note`` and who made it (``client``; "" when the event does not say)."""
    rows = [
        (
            float(e["t_host_s"]),
            str(e.get("note", e.get("message", ""))),
            str(e.get("client", "")),
        )
        for e in events
        if e.get("kind") == "mark" and isinstance(e.get("t_host_s"), int | float)
    ]
    if not rows or processed.ticks.empty:
        return pd.DataFrame(columns=list(MARK_COLUMNS))
    rows.sort(key=lambda r: r[0])
    t = np.array([r[0] for r in rows])
    names = stage_names(read_metadata(processed.run_dir), processed.ticks)
    return pd.DataFrame(
        {
            "t_s": t,
            "stage": [names[int(k)] for k in _stage_at(processed, t)],
            "note": [r[1] for r in rows],
            "client": [r[2] for r in rows],
        }
    )


def _note(contractions: pd.DataFrame) -> list[str]:
    """The contraction detection's note (passive relation removed or not), as a sentence."""
    note = contractions.attrs.get("note")
    return [f"Contractions: {note}."] if note else []


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _count(n: int, noun: str) -> str:
    """``1 contraction``, ``2 contractions``."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def is_imported(metadata: dict[str, Any]) -> bool:
    """Whether the run is a recording made elsewhere (``elps-import``: no protocol ran)."""
    return metadata.get("backend") == IMPORT_BACKEND


def _diagonal(matrix: Any) -> str:
    if matrix is None:
        return "?"
    return "[" + ", ".join(f"{v:.4g}" for v in np.diag(np.atleast_2d(matrix))) + "]"


def _status(metadata: dict[str, Any]) -> str:
    status = metadata.get("status", "unknown")
    return status + (f" ({metadata['reason']})" if metadata.get("reason") else "")


def _stages(metadata: dict[str, Any], names: list[str]) -> str:
    stages = metadata.get("stages") or []
    return ", ".join(f"{s['name']} ({_fmt(float(s['duration_s']))} s)" for s in stages) or (
        ", ".join(names)
    )


def _processing(processed: ProcessedRun) -> str:
    attrs = processed.attrs
    return (
        f"windows of {_fmt(float(attrs.get('window_s', np.nan)))} s, "
        f"diameter from {attrs.get('diameter_source', '?')}, compliance correction "
        f"{'on' if attrs.get('compliance_correction') else 'off'}"
    )


def import_summary(processed: ProcessedRun, metadata: dict[str, Any]) -> dict[str, str]:
    """The summary of an imported recording (``metadata.import``, :func:`is_imported`): its
    source, the frames (count, size, times and where they came from), the calibration and
    where it came from, the pressures' source, as label -> text. The duration is the frames'
    count over their rate, as the contraction metrics count it (each frame one interval)."""
    source = metadata.get("import") or {}
    camera = metadata.get("camera") or {}
    t = processed.frames["t_s"].to_numpy(float) if "t_s" in processed.frames else np.array([])
    n = int(metadata.get("frames", t.size))
    fps = float(camera.get("fps", np.nan))
    files = ", ".join(Path(f).name for f in source.get("files") or [])
    frames = f"{n} frames of {camera.get('width_px', '?')} × {camera.get('height_px', '?')} px"
    if camera.get("bit_depth"):
        frames += f", {camera['bit_depth']}-bit"
    if t.size:
        # to the microsecond: the clock fit leaves the first frame at 0 s within rounding
        first, last = (round(float(v), 6) + 0.0 for v in (t[0], t[-1]))
        frames += f", at {_fmt(first)} s to {_fmt(last)} s"
    return {
        "run directory": str(processed.run_dir),
        "source recording": f"{source.get('source', camera.get('source', '?'))}"
        + (f" ({source['kind']}: {files})" if source.get("kind") and files else ""),
        "final status": _status(metadata),
        "backend": f"{metadata.get('backend')} (a recording made elsewhere; no protocol ran)",
        "imported (UTC)": str(metadata.get("start_utc", "?")),
        "duration": f"{_fmt(n / fps)} s ({n} frames at {_fmt(fps)} fps)",
        "frames": frames,
        "frame times": f"from {source.get('frame_times') or 'the recording'}"
        + (
            f", the first (at {_fmt(float(source['t0_s']))} s in the recording) taken as 0 s"
            if source.get("t0_s")
            else ""
        ),
        "calibration": f"{_fmt(float(camera.get('um_per_px', np.nan)))} µm/px, from "
        f"{source.get('calibration') or 'the recording'}",
        "pressures": f"from {source['pressure']}" if source.get("pressure") else "none recorded",
        "software version": f"imported with elps {metadata.get('package_version', '?')}, "
        f"processed with elps {elps.__version__}",
        "processing": _processing(processed),
    }


def run_summary(
    processed: ProcessedRun, metadata: dict[str, Any], names: list[str]
) -> dict[str, str]:
    """The run summary: protocol, status, backend, seed, times, software versions, model,
    gains, camera and processing settings, as label -> text; an imported recording's:
    :func:`import_summary`."""
    if is_imported(metadata):
        return import_summary(processed, metadata)
    protocol = metadata.get("protocol") or {}
    model = metadata.get("model") or {}
    gains = metadata.get("gains") or {}
    camera = protocol.get("camera") or {}
    return {
        "run directory": str(processed.run_dir),
        "protocol": f"{protocol.get('name', '?')}: {protocol.get('description', '')}".strip(),
        "stages": _stages(metadata, names),
        "final status": _status(metadata),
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
            f"{_fmt(float(camera.get('um_per_px', np.nan)))} µm/px, "
            f"{metadata.get('frames', 0)} frames, {metadata.get('dropped_frames', 0)} dropped"
            if camera.get("enabled", True)
            else "disabled"
        ),
        "processing": _processing(processed),
    }


def measured_inputs(processed: ProcessedRun, metrics: pd.DataFrame) -> dict[str, str]:
    """Where the inputs that change published numbers came from (issue 13): the vessel
    length (stroke volume, the vessel's share of the drop) and the passive diameter (the
    tone), as label -> text for the run summary."""
    attrs = processed.attrs
    length = (attrs.get("hydraulics") or {}).get("vessel_length_mm")
    out = {
        "vessel length": f"{_fmt(float(length))} mm, from "
        f"{attrs.get('vessel_length_source') or 'the protocol'}"
        if length is not None
        else "unknown"
    }
    if len(metrics):
        out["passive diameter"] = metrics.attrs.get("passive_source") or (
            "none, so no tone: give elps-process --passive-stage NAME (a Ca²⁺-free stage) "
            "or --passive-diameter-um D"
        )
    return out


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
    gaps = [CameraGap(**g) for g in processed.attrs.get("camera_gaps") or ()]
    out.extend(filter(None, [gap_warning(gaps)]))  # a stalled or lost camera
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
                    f"stage {stage}: {q} RMS tracking error {rms:.3f} cmH₂O "
                    f"(> {TRACKING_RMS_LIMIT_cmH2O} cmH₂O)"
                )
    return out


def _sections(metadata: dict[str, Any]) -> dict[str, Any]:
    """The protocol's :data:`CONFIGURATION_SECTIONS`, the controller's kind as the run
    resolved it (``metadata.controller.kind``: the law used, e.g. ``offset_free (auto)``)."""
    protocol = metadata.get("protocol") or {}
    sections = {k: protocol[k] for k in CONFIGURATION_SECTIONS if k in protocol}
    used = (metadata.get("controller") or {}).get("kind")
    controller = sections.get("controller")
    if used and isinstance(controller, dict) and controller.get("kind") != used:
        declared = controller.get("kind")
        sections["controller"] = {
            **controller,
            "kind": f"{used} ({declared})" if declared else used,
        }
    return sections


def _configuration(metadata: dict[str, Any]) -> str:
    return yaml.safe_dump(_sections(metadata), sort_keys=True, default_flow_style=None, width=90)


def _diameter_unit(processed: ProcessedRun) -> str:
    """The unit of the diameters: the frames' (px without a calibration), else µm."""
    if processed.attrs.get("diameter_source") == "video":
        return processed.units.get("frames", {}).get("inner_diameter", "um")
    return "um"


def has_references(processed: ProcessedRun) -> bool:
    """Whether the run has pressure references (a run the ELPS controlled; not an imported
    recording): its report then shows how the pressures tracked them."""
    return figures.has_data(processed.ticks, "dP_ref", "Pavg_ref")


def _diameters(processed: ProcessedRun) -> pd.DataFrame:
    """The diameters to plot against time: the frames' when the video was tracked, else the
    ticks'."""
    frames = processed.frames
    return frames if figures.has_data(frames, "t_s", "inner_diameter") else processed.ticks


NO_SYRINGES = (
    " No flow, wall shear stress or syringe panels: the run has no syringe positions (x1, x2)."
)
"""Said once, in the window means' caption, of a run without syringes."""

WINDOW_QUANTITIES = {
    "Q_mean": "flow through the vessel Q (Eq. 9)",
    "inner_diameter": "inner diameter D",
    "tau_w": "wall shear stress τ_{w} (Eq. 11)",
}
"""What the window means' caption calls the panels of
:func:`elps.reports.figures.windows_figure`."""


def _windows_caption(processed: ProcessedRun, frequency: bool) -> str:
    window_s = number(float(processed.attrs.get("window_s", np.nan)))
    shown = [WINDOW_QUANTITIES[c] for c in figures.window_panels(processed.windows)]
    syringes = figures.has_data(processed.ticks, "x1", "x2")
    truth = " Crosses: the simulator's truth." if "true_Q_mean" in processed.windows else ""
    return (
        f"Window means (cf. Fig. 7 of {PAPER}) over windows of {window_s} s: "
        + ", ".join(shown)
        + (" and contraction frequency" if frequency else "")
        + ("; the syringe positions and the valve state." if syringes else "." + NO_SYRINGES)
        + truth
    )


def _recording_caption(processed: ProcessedRun, metadata: dict[str, Any]) -> str:
    named = {"Pavg": "the mean pressure P_{avg}", "dP": "the pressure difference ΔP"}
    pressures = [named[q] for q in named if figures.has_data(processed.ticks, q)]
    source = (metadata.get("import") or {}).get("pressure")
    text = "The vessel's outer and inner diameter"
    if pressures:
        text += ", " + " and ".join(pressures) + (f" (from {source})" if source else "")
    return text + " against time."


def _figures(
    processed: ProcessedRun,
    metadata: dict[str, Any],
    names: list[str],
    tracking: pd.DataFrame,
    metrics: pd.DataFrame,
    contractions: pd.DataFrame,
    waves: pd.DataFrame,
    marks: pd.DataFrame,
) -> list[ReportFigure]:
    unit = _diameter_unit(processed)
    marked = (
        f" Vertical lines: the operator's marks, numbered as in the marks table "
        f"(Table {_marks_table_number(processed, metrics, waves)})."
        if len(marks)
        else ""
    )
    cm = unit_symbol("cmH2O")
    rms = tracking.loc["all"]
    drawings: list[tuple[str, Callable[..., FigureBase | None]]] = []
    if has_references(processed):
        drawings.append(
            (
                f"Pressure tracking, diameter and valve (cf. Fig. 4/5 of {PAPER}). Reference "
                "(dashed) and measured pressure difference ΔP = P1 − P2 and mean pressure "
                "P_{avg} = (P1 + P2)/2, the vessel's diameter and the valve state; protocol "
                f"stages shaded. RMS tracking error over the run: ΔP {rms['dP_rms_error']:.3f} "
                f"{cm}, P_{{avg}} {rms['Pavg_rms_error']:.3f} {cm}." + marked,
                functools.partial(
                    figures.tracking_figure,
                    processed.ticks,
                    names,
                    diameter_unit=unit,
                    marks=marks,
                ),
            )
        )
    else:
        drawings.append(
            (
                _recording_caption(processed, metadata) + marked,
                functools.partial(
                    figures.recording_figure,
                    _diameters(processed),
                    processed.ticks,
                    names,
                    diameter_unit=unit,
                    marks=marks,
                ),
            )
        )
    if len(contractions) or len(metrics):
        t, d, _ = diameter_trace(processed)
        complete = int(contractions["complete"].to_numpy(bool).sum())
        drawings.append(
            (
                f"Inner diameter with the detected contractions: "
                f"{_count(len(contractions), 'contraction')}, {complete} complete (relaxed "
                "before the next one). Onset and end-diastolic diameter EDD, end-systole and "
                "end-systolic diameter ESD, end of relaxation; hollow markers: incomplete "
                "contractions." + marked,
                functools.partial(
                    figures.contractions_figure,
                    t,
                    d,
                    contractions,
                    processed.ticks,
                    names,
                    diameter_unit=unit,
                    marks=marks,
                ),
            )
        )
    if len(waves):
        caption, draw = _kymograph(processed, names, waves, unit, marks)
        drawings.append((caption + marked, draw))
    drawings.append(
        (
            _windows_caption(processed, bool(len(metrics))) + marked,
            functools.partial(
                figures.windows_figure,
                processed.windows,
                processed.ticks,
                names,
                contractions if len(metrics) else None,
                diameter_unit=unit,
                marks=marks,
            ),
        )
    )
    if any(f.success and f.used for f in processed.fits):
        fits_table = _fits_table_number(processed, metrics, waves)
        drawings.append(
            (
                f"Trend fits of the window means (cf. Fig. 8 of {PAPER}): one panel per "
                "quantity and selection of windows, each model's curve with its R² "
                f"(Table {fits_table}).",
                functools.partial(figures.fits_figure, processed.windows, processed.fits),
            )
        )
    out = []
    for caption, draw in drawings:
        drawn = draw()
        if drawn is not None:
            out.append(ReportFigure(caption=caption, figure=laid_out(drawn), draw=draw))
    return out


def _fits_table_number(processed: ProcessedRun, metrics: pd.DataFrame, waves: pd.DataFrame) -> int:
    """The number of the fits table: after the metrics, propagation and tracking tables
    (:func:`_tables`' order), those the run has."""
    return 1 + bool(len(metrics)) + bool(len(waves)) + has_references(processed)


def _marks_table_number(processed: ProcessedRun, metrics: pd.DataFrame, waves: pd.DataFrame) -> int:
    """The number of the marks table, the last: after the fits table when there is one."""
    made = any(f.success for f in processed.fits)
    return _fits_table_number(processed, metrics, waves) + made


def _kymograph(
    processed: ProcessedRun,
    names: list[str],
    waves: pd.DataFrame,
    unit: str,
    marks: pd.DataFrame,
) -> tuple[str, Callable[..., FigureBase | None]]:
    d, t, x = processed.site_diameters()
    timed = int(waves["direction"].isin(["+x", "-x", "both"]).sum())
    at_once = int((waves["direction"] == "none").sum())
    caption = (
        f"Space-time map (kymograph) of the inner diameter at {_count(x.size, 'site')} along "
        f"the vessel (centres {number(x[0], 3)}–{number(x[-1], 3)} mm from the frame's edge); "
        "dots: each contraction's arrival at a site (its falling flank at half depth)"
        + ("; crosses: the fitted pacemaker" if timed else "")
        + f". {_count(len(waves), 'contraction')}: {timed} timed as a travelling wave"
        + (" (below, the first close up, dashed: the fitted wave)" if timed else "")
        + (
            f", {at_once} at once along the tracked length (no delay the arrivals resolve)"
            if at_once
            else ""
        )
        + "."
    )
    return caption, functools.partial(
        figures.kymograph_figure,
        t,
        x,
        d,
        waves,
        processed.ticks,
        names,
        diameter_unit=unit,
        marks=marks,
    )


def _tables(
    processed: ProcessedRun,
    tracking: pd.DataFrame,
    metrics: pd.DataFrame,
    fits: pd.DataFrame,
    not_made: int,
    propagation_stages: pd.DataFrame,
    marks: pd.DataFrame,
) -> list[tables.Table]:
    out = []
    if len(metrics):
        out.append(
            tables.metrics_table(
                metrics, f"Contraction metrics per stage (cf. Table 2 of {PAPER})."
            )
        )
    if len(propagation_stages):
        out.append(
            tables.propagation_table(
                propagation_stages,
                "Propagation of the contractions along the vessel per stage.",
            )
        )
    if has_references(processed):
        out.append(
            tables.tracking_table(
                tracking, "Pressure tracking errors per stage.", figures.START_TRANSIENT_S
            )
        )
    if len(fits):
        out.append(
            tables.fits_table(
                fits,
                "Trend fits of the window means.",
                processed.units.get("windows", {}),
                not_made,
            )
        )
    if len(marks):
        out.append(tables.marks_table(marks, "The operator's marks."))
    return out


def build_run_report(
    processed: ProcessedRun,
    *,
    progress: bool = False,
    passive_stage: str | None = None,
    passive_diameter_um: float | None = None,
) -> RunReport:
    """Assemble the report of a processed run (its run directory's ``metadata.json`` and
    ``events.jsonl`` supply the summary, configuration and events). ``progress``: say the
    steps on stderr. ``passive_stage``, ``passive_diameter_um``: where the tone's passive
    diameter comes from (:func:`stage_metrics`; neither: no tone, as the table says)."""
    steps = Steps(processed.run_dir.name, progress)
    metadata = read_metadata(processed.run_dir)
    events = read_events(processed.run_dir / "events.jsonl")
    names = stage_names(metadata, processed.ticks)
    tracking = figures.tracking_errors(processed.ticks, names)
    steps("contractions")
    metrics, contractions = stage_metrics(processed, names, passive_stage, passive_diameter_um)
    if not processed.sites.empty:
        steps("propagation")
    waves, per_stage, propagation_notes = stage_propagation(processed, names)
    marks = operator_marks(events, processed)
    table = processed.fits_table
    made = table[table["success"].astype(bool)] if "success" in table else table
    fits = made[[c for c in FITS_COLUMNS if c in made]] if len(made) else made
    steps("writing report: figures")
    protocol = metadata.get("protocol") or {}
    return RunReport(
        run_dir=processed.run_dir,
        title=f"ELPS run report: {protocol.get('name', processed.run_dir.name)}",
        subtitle=symbols(str(protocol.get("description") or "")),
        summary={**run_summary(processed, metadata, names), **measured_inputs(processed, metrics)},
        configuration=_configuration(metadata),
        warnings=tuple(map(symbols, quality_warnings(processed, metadata, events, tracking))),
        notes=tuple(
            map(
                symbols,
                [
                    *(processed.attrs.get("notes") or ()),
                    *_note(contractions),
                    *propagation_notes,
                ],
            )
        ),
        tracking=tracking,
        metrics=metrics,
        contractions=contractions,
        fits=fits,
        figures=tuple(
            _figures(processed, metadata, names, tracking, metrics, contractions, waves, marks)
        ),
        tables=tuple(
            _tables(processed, tracking, metrics, fits, len(table) - len(made), per_stage, marks)
        ),
        settings=tables.configuration_table(
            _sections(metadata),
            "The recording's settings."
            if is_imported(metadata)
            else "The resolved protocol's settings.",
        ),
        fits_not_made=len(table) - len(made),
        propagation=waves,
        propagation_stages=per_stage,
        marks=marks,
    )


@dataclass(frozen=True)
class RunOutcome:
    """What processing and reporting one run left behind (small, picklable: the result of a
    Dask task): the run and its ``processed/`` folder, the report files, the metrics per
    stage (``summarize_stages`` with the propagation's, :func:`with_propagation`) and the
    quality warnings."""

    run_dir: Path
    processed_dir: Path
    html: Path
    pdf: Path
    metrics: pd.DataFrame
    warnings: tuple[str, ...]


PROPAGATION_METRICS = {"velocity_mm_s": "mm/s", "pacemaker_mm": "mm"}
"""Columns of the propagation per stage the cohort compares beside the contraction metrics
(:func:`with_propagation`), and their units."""
METRICS_UNITS = {**SUMMARY_UNITS, **PROPAGATION_METRICS}
"""Units of the per-stage metrics a :class:`RunOutcome` carries."""


def with_propagation(metrics: pd.DataFrame, propagation_stages: pd.DataFrame) -> pd.DataFrame:
    """The per-stage ``metrics`` with the stages' median propagation velocity and pacemaker
    position (:data:`PROPAGATION_METRICS`; NaN where no contraction was timed), units in
    ``.attrs["units"]``: what the cohort compares. Without sites, ``metrics`` as they are."""
    if propagation_stages.empty or metrics.empty:
        return metrics
    out = metrics.copy()
    for column in PROPAGATION_METRICS:
        out[column] = propagation_stages[column].reindex(out.index)
    out.attrs["units"] = {**metrics.attrs.get("units", {}), **PROPAGATION_METRICS}
    return out


def process_and_report(
    run_dir: str | Path,
    *,
    passive_stage: str | None = None,
    passive_diameter_um: float | None = None,
    **options: Any,
) -> RunOutcome:
    """Process a run (:func:`elps.processing.pipeline.process_run` with ``options``), write
    its outputs and its report into ``RUN_DIR/processed/`` (``passive_stage``,
    ``passive_diameter_um``: :func:`build_run_report`). A passive stage the run does not
    have is refused before anything is written."""
    if passive_stage is not None and (Path(run_dir) / "metadata.json").is_file():
        names = [s["name"] for s in read_metadata(Path(run_dir)).get("stages") or []]
        if names:  # else (not a run: process_run says what it is) the late check stays
            check_passive_stage(passive_stage, names)
    processed = process_run(run_dir, **{**options, "write": True})
    report = write_run_report(
        processed,
        progress=options.get("progress", True),
        passive_stage=passive_stage,
        passive_diameter_um=passive_diameter_um,
    )
    out = processed.run_dir / OUTPUT_DIR
    return RunOutcome(
        run_dir=processed.run_dir,
        processed_dir=out,
        html=out / HTML_NAME,
        pdf=out / PDF_NAME,
        metrics=with_propagation(report.metrics, report.propagation_stages),
        warnings=report.warnings,
    )


def contraction_table(report: RunReport, processed: ProcessedRun) -> pd.DataFrame:
    """The report's contractions, one row each: ``stage`` (of the onset; of the end-systole
    when the onset was not seen), the columns of ``find_contractions`` and, with sites, the
    propagation of the same contraction (``direction``, ``velocity_mm_s``,
    ``velocity_se_mm_s``, ``pacemaker_mm``, ``n_sites``): the row of
    :attr:`RunReport.propagation` whose end-systole is nearest, within :data:`MATCH_S`."""
    c = report.contractions.copy()
    if not len(c):
        return c
    names = stage_names(read_metadata(processed.run_dir), processed.ticks)
    t = c["t_start"].fillna(c["t_min"]).to_numpy(float)
    c.insert(0, "stage", [names[int(k)] for k in _stage_at(processed, t)])
    waves = report.propagation
    if len(waves):
        joined = ["direction", "velocity_mm_s", "velocity_se_mm_s", "pacemaker_mm", "n_sites"]
        right = waves[["t_min", *joined]].rename(columns={"t_min": "t_min_sites"})
        order = np.argsort(c["t_min"].to_numpy(float), kind="stable")
        merged = pd.merge_asof(
            c.iloc[order].reset_index(drop=True),
            right.sort_values("t_min_sites"),
            left_on="t_min",
            right_on="t_min_sites",
            direction="nearest",
            tolerance=MATCH_S,
        )
        c = merged.drop(columns="t_min_sites")
        c["direction"] = c["direction"].fillna("")  # no contraction of the sites' trace near
    return c


def _write_csv(table: pd.DataFrame, path: Path) -> None:
    """``table`` to ``path`` whole or not at all (a temporary file renamed)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        table.to_csv(tmp, index=False)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)


def write_run_report(
    processed: ProcessedRun,
    out_dir: str | Path | None = None,
    *,
    progress: bool = False,
    passive_stage: str | None = None,
    passive_diameter_um: float | None = None,
) -> RunReport:
    """Build the report and write ``report.html`` and ``report.pdf`` (and the contraction
    tables, :data:`CONTRACTIONS_NAME`, :data:`PROPAGATION_NAME`) into ``out_dir`` (default
    ``RUN_DIR/processed``); returns the report. ``progress``: say the steps on stderr.
    ``passive_stage``, ``passive_diameter_um``: :func:`build_run_report`."""
    out = Path(out_dir) if out_dir is not None else processed.run_dir / OUTPUT_DIR
    out.mkdir(parents=True, exist_ok=True)
    report = build_run_report(
        processed,
        progress=progress,
        passive_stage=passive_stage,
        passive_diameter_um=passive_diameter_um,
    )
    steps = Steps(processed.run_dir.name, progress)
    contractions = contraction_table(report, processed)
    _write_csv(contractions, out / CONTRACTIONS_NAME)
    groups = {"contractions": (contractions, "contraction", CONTRACTION_UNITS)}
    if len(report.propagation):
        _write_csv(report.propagation, out / PROPAGATION_NAME)
        _write_csv(report.propagation_stages.reset_index(), out / PROPAGATION_STAGES_NAME)
        units = report.propagation.attrs.get("units", {})
        groups["propagation"] = (report.propagation, "contraction", units)
    if (out / NETCDF_NAME).is_file():  # the processing wrote its tables here
        add_tables(out / NETCDF_NAME, groups)
    steps("writing report: HTML")
    write_html(report, out / HTML_NAME)
    steps("writing report: PDF")
    write_pdf(report, out / PDF_NAME)
    log.info("%s: wrote %s and %s", processed.run_dir, HTML_NAME, PDF_NAME)
    return report
