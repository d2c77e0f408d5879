"""``process_run``: a run directory in, the processed tables out (``RUN_DIR/processed/``).

Steps: read the run (:mod:`elps.processing.reader`), synchronise the device's and the
camera's clocks onto host time (:mod:`elps.processing.sync`), measure the diameter in
every frame (:mod:`elps.processing.diameter`, or the simulator's truth), align it with the
control stream, estimate the instantaneous flow and shear stress, cut the run into windows
and compute Eq. 9 flow, Eq. 11 shear stress, Re, Wo and the vessel's share of the drop
(:mod:`elps.processing.flow`), fit trends (:mod:`elps.processing.fits`), and write:

    RUN_DIR/processed/
      frames.csv     one row per frame: times, diameters, tracking confidence
      sites.csv      one row per site and frame: the diameter at N positions along the axis
      windows.csv    one row per window
      fits.csv       one row per fit; fits.json the same with every detail
      sync.json      clock fits, residuals, dropped frames; accuracy against the truth (sim)
      columns.json   name, unit and meaning of every column of every table
      processed.nc   NetCDF4 with groups frames, ticks, windows, fits (and sites)

docs/processing.md documents the formats and the methods.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import xarray as xr
import yaml

from elps.errors import InputError
from elps.processing import fits as fitting
from elps.processing.flow import (
    WINDOW_UNITS,
    Hydraulics,
    dominant_frequency,
    frame_means,
    instantaneous_flow,
    wall_shear_stress,
    window_means,
    window_peaks,
    window_table,
)
from elps.processing.gaps import gap_notes, run_camera_gaps
from elps.processing.reader import RunData, locate_run, read_run
from elps.processing.sites import track_video_sites
from elps.processing.sync import device_clock, fit_frames, to_ticks
from elps.progress import Steps
from elps.rundir import write_json_atomic

log = logging.getLogger(__name__)

DiameterSource = Literal["auto", "video", "truth", "none"]

OUTPUT_DIR = "processed"
NETCDF_NAME = "processed.nc"
NETCDF_ENGINE = "netcdf4"
"""xarray engine of processed.nc (NetCDF4 with groups; the netCDF4 package)."""


DEFAULT_SITES = 5
"""Sites along the vessel tracked when a run has video (``process_run(sites=...)``, 0: none):
the contractions' propagation (``elps.metrics.propagation``) needs at least 3."""
SITE_LINES = 8
"""Scan lines per site (the whole-frame tracker uses 24)."""
SITE_UNITS = {
    "site": "1",
    "frame_index": "1",
    "t_s": "s",
    "position_mm": "mm",
    "inner_diameter": "um",
    "outer_diameter": "um",
    "confidence": "1",
}
"""Columns of the sites table (one row per site and frame)."""


@dataclass(frozen=True)
class FitSpec:
    """A trend fit to make on the windows table: column ``y`` against column ``x`` with
    ``model``; ``stage``: one stage (index or name), ``None`` for all windows, or
    ``"each"`` for every stage separately; ``exclude``: window numbers left out."""

    y: str
    x: str = "t_mid_s"
    model: fitting.Model = "linear"
    stage: int | str | None = "each"
    exclude: tuple[int, ...] = ()


DEFAULT_FITS = tuple(
    FitSpec(y, model=model)
    for y in ("Q_mean", "tau_w", "inner_diameter")
    for model in ("linear", "exponential")
)
"""Linear and exponential fits of flow, shear stress and inner diameter against time, in
every stage (the paper's Fig. 7 analysis)."""

_FROM_CONTROL = ("stage", "dP_ref", "Pavg_ref", "dP", "Pavg", "p1", "p2", "x1", "x2", "valve")
"""Control-stream columns copied into the ticks table."""

FRAME_UNITS = {
    "frame_index": "1",
    "video_index": "1",
    "t_s": "s",
    "t_camera_s": "s",
    "t_arrival_s": "s",
}
TICK_UNITS = {
    "tick": "1",
    "t_s": "s",
    "t_arrival_s": "s",
    "stage": "1",
    "dP_ref": "cmH2O",
    "Pavg_ref": "cmH2O",
    "dP": "cmH2O",
    "Pavg": "cmH2O",
    "p1": "cmH2O",
    "p2": "cmH2O",
    "x1": "mm",
    "x2": "mm",
    "valve": "1",
    "inner_diameter": "um",
    "outer_diameter": "um",
    "Q_inst": "uL/min",
    "tau_w_inst": "dyn/cm2",
}

DESCRIPTIONS = {
    "frame_index": "camera frame counter (gaps: dropped frames)",
    "video_index": "position of the frame in the stored video",
    "t_s": "host time (synchronised): of the exposure for frames, of the reading for ticks",
    "t_camera_s": "camera timestamp",
    "t_arrival_s": "host time the record arrived",
    "tick": "control tick index",
    "stage": "protocol stage index",
    "stage_name": "protocol stage name",
    "dP_ref": "reference P1 - P2",
    "Pavg_ref": "reference (P1 + P2) / 2",
    "p1": "pressure sensor 1, unfiltered",
    "p2": "pressure sensor 2, unfiltered",
    "x1": "syringe 1 position (its linear stage's encoder)",
    "x2": "syringe 2 position (its linear stage's encoder)",
    "valve": "1 while the valve is toggled (syringes swapped), as logged",
    "confidence": "diameter tracking confidence, 0-1",
    "inner_diameter": "inner (luminal) diameter",
    "outer_diameter": "outer diameter",
    "Q_inst": "instantaneous vessel flow: encoders minus compliance storage, smoothed",
    "tau_w_inst": "instantaneous wall shear stress, Eq. 11 on Q_inst and the diameter",
    "window": "window number",
    "t_start_s": "window start, host time",
    "t_end_s": "window end, host time",
    "t_mid_s": "window middle, host time",
    "duration_s": "window duration",
    "n_ticks": "ticks (encoder increments) in the window",
    "tick_start": "first tick row of the window",
    "tick_stop": "tick row after the window's last increment (the next window's first)",
    "n_frames": "frames exposed in the window",
    "valve_switches": "valve switches within the window",
    "dP": "P1 - P2, measured (window mean for windows)",
    "Pavg": "(P1 + P2) / 2, measured (window mean for windows)",
    "Q_eq9": "mean flow by Eq. 9",
    "Q_storage": "flow into the side compliances and leaks",
    "Q_mean": "mean vessel flow (Eq. 9 minus Q_storage, unless the correction is off)",
    "Q_peak": "largest-magnitude Q_inst in the window",
    "Q_vessel": "flow through the vessel, side 1 to side 2",
    "diameter_coverage": "fraction of the window's frames with a diameter",
    "tau_w": "mean wall shear stress, Eq. 11 with Q_mean and the mean inner diameter",
    "tau_w_peak": "largest-magnitude tau_w_inst in the window",
    "Re": "Reynolds number 4 rho |Q| / (pi mu D)",
    "Wo": "Womersley number (D/2) sqrt(2 pi f rho / mu), f in the attributes",
    "vessel_share": "Poiseuille drop across the vessel over the measured dP",
    "site": "site along the vessel's axis, 0.. in order of position",
    "position_mm": "site's centre along the axis, from the frame's first column (row)",
}


@dataclass(frozen=True)
class ProcessedRun:
    """The processed tables of one run.

    ``frames``: one row per frame that reached the disk (empty without a camera), columns
    of :data:`FRAME_UNITS` plus the tracker's (:data:`elps.processing.diameter.COLUMNS_UNITS`)
    and, for simulated runs, ``true_*``. ``ticks``: the control stream on the synchronised
    clock with the aligned diameter and the instantaneous flow and shear (:data:`TICK_UNITS`).
    ``windows``: :data:`elps.processing.flow.WINDOW_UNITS` plus ``true_*`` (sim). ``fits``:
    the trend fits. ``sync``: clock fits and alignment accuracy. ``attrs``: settings,
    sources and notes (``attrs["sites"]``: how the sites were tracked). ``units``: {table:
    {column: unit}}. ``sites``: the diameter at several sites along the vessel, one row per
    site and frame (:data:`SITE_UNITS`; empty without video or with ``sites=0``).
    """

    run_dir: Path
    frames: pd.DataFrame
    ticks: pd.DataFrame
    windows: pd.DataFrame
    fits: tuple[fitting.FitResult, ...]
    sync: dict[str, Any]
    attrs: dict[str, Any]
    units: dict[str, dict[str, str]] = field(default_factory=dict)
    sites: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=list(SITE_UNITS)))

    def site_diameters(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(inner diameter (n_sites, n_frames) µm, frame times (n_frames,) s, site positions
        (n_sites,) mm) from :attr:`sites`, the input of
        ``elps.metrics.propagation.propagation``; empty arrays without sites."""
        if self.sites.empty:
            return np.empty((0, 0)), np.empty(0), np.empty(0)
        wide = self.sites.pivot(index="site", columns="frame_index", values="inner_diameter")
        first = self.sites[self.sites["site"] == self.sites["site"].min()]
        times = first.set_index("frame_index")["t_s"].reindex(wide.columns).to_numpy(float)
        positions = self.sites.groupby("site")["position_mm"].first().reindex(wide.index)
        return wide.to_numpy(float), times, positions.to_numpy(float)

    @property
    def fits_table(self) -> pd.DataFrame:
        """The fits as a table (:func:`elps.processing.fits.fits_table`)."""
        return fitting.fits_table(self.fits)

    def fit(self, y: str, model: str, selection: str | None = None) -> fitting.FitResult:
        """The fit of ``y`` with ``model`` (and ``selection``, e.g. ``"stage ramp"``)."""
        for r in self.fits:
            if r.y == y and r.model == model and selection in (None, r.selection):
                return r
        raise InputError(f"no fit of {y!r} with model {model!r} ({selection or 'any'})")

    def to_datatree(self) -> xr.DataTree:
        """The tables as one xarray DataTree: groups ``frames`` (dim ``frame``), ``ticks``
        (dim ``time``), ``windows`` (dim ``window``) and ``fits`` (dim ``fit``), units in each
        variable's attrs, settings and the sync report as JSON in the root attrs."""
        groups = {
            "frames": _dataset(self.frames, "frame", self.units.get("frames", {})),
            "ticks": _dataset(self.ticks, "time", self.units.get("ticks", {})),
            "windows": _dataset(self.windows, "window", self.units.get("windows", {})),
            "fits": _dataset(self.fits_table, "fit", {}),
        }
        if not self.sites.empty:
            groups["sites"] = _sites_dataset(self.sites, self.units.get("sites", SITE_UNITS))
        root = xr.Dataset(
            attrs={
                "run_dir": str(self.run_dir),
                "attrs": json.dumps(self.attrs, default=_json_default),
                "sync": json.dumps(self.sync, default=_json_default),
                "fits": json.dumps([f.as_dict() for f in self.fits], default=_json_default),
            }
        )
        return xr.DataTree.from_dict({"/": root, **{f"/{k}": v for k, v in groups.items()}})

    def write(self, out_dir: str | Path | None = None) -> Path:
        """Write the outputs (module docstring) to ``out_dir`` (default RUN_DIR/processed)."""
        out = Path(out_dir) if out_dir is not None else self.run_dir / OUTPUT_DIR
        out.mkdir(parents=True, exist_ok=True)
        self.frames.to_csv(out / "frames.csv", index=False)
        if not self.sites.empty:
            self.sites.to_csv(out / "sites.csv", index=False)
        self.windows.to_csv(out / "windows.csv", index=False)
        self.fits_table.to_csv(out / "fits.csv", index=False)
        write_json_atomic(out / "fits.json", [f.as_dict() for f in self.fits])
        write_json_atomic(out / "sync.json", {**self.sync, "attrs": self.attrs})
        write_json_atomic(
            out / "columns.json",
            {
                table: [
                    {
                        "name": c,
                        "unit": self.units.get(table, {}).get(c, ""),
                        "description": _description(c),
                    }
                    for c in df.columns
                ]
                for table, df in (
                    ("frames", self.frames),
                    ("ticks", self.ticks),
                    ("windows", self.windows),
                    *((("sites", self.sites),) if not self.sites.empty else ()),
                )
            },
        )
        tmp = out / (NETCDF_NAME + ".tmp")
        self.to_datatree().to_netcdf(tmp, engine=NETCDF_ENGINE)
        tmp.replace(out / NETCDF_NAME)
        return out


def _description(column: str) -> str:
    base = DESCRIPTIONS.get(column.removeprefix("true_"))
    if base is None:
        return "diameter tracker output (elps.processing.diameter.COLUMNS_UNITS)"
    return base + (" (simulator truth)" if column.startswith("true_") else "")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray | tuple):
        return list(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _dataset(table: pd.DataFrame, dim: str, units: dict[str, str]) -> xr.Dataset:
    data = {}
    for name in table.columns:
        values = table[name].to_numpy()
        if values.dtype == bool:
            values = values.astype(np.int8)
        elif values.dtype == object:
            values = values.astype(str)
        data[name] = xr.Variable(dim, values, attrs={"units": units.get(name, "")})
    return xr.Dataset(data)


def _sites_dataset(sites: pd.DataFrame, units: dict[str, str]) -> xr.Dataset:
    """The sites table as 2-D variables (``site``, ``frame``), positions and times as
    coordinates."""
    data = {}
    for name in ("inner_diameter", "outer_diameter", "confidence"):
        wide = sites.pivot(index="site", columns="frame_index", values=name)
        data[name] = xr.Variable(
            ("site", "frame"), wide.to_numpy(float), attrs={"units": units.get(name, "")}
        )
    first = sites[sites["site"] == sites["site"].min()].set_index("frame_index")
    frame_index = np.asarray(wide.columns, dtype=np.int64)
    coords = {
        "site": ("site", wide.index.to_numpy(np.int64)),
        "frame_index": ("frame", frame_index),
        "t_s": ("frame", first["t_s"].reindex(frame_index).to_numpy(float), {"units": "s"}),
        "position_mm": (
            "site",
            sites.groupby("site")["position_mm"].first().reindex(wide.index).to_numpy(float),
            {"units": units.get("position_mm", "mm")},
        ),
    }
    return xr.Dataset(data, coords=coords)


def add_tables(
    path: str | Path, tables: dict[str, tuple[pd.DataFrame, str, dict[str, str]]]
) -> None:
    """Add ``tables`` ({group: (table, dimension, {column: unit})}) to ``processed.nc`` at
    ``path`` as groups, replacing groups of the same name: what a later stage (the run
    report's contractions) keeps beside the processing's tables. The file is rewritten
    whole and renamed into place, so it is never half written."""
    target = Path(path)
    with xr.open_datatree(target, engine=NETCDF_ENGINE) as tree:
        loaded = tree.load()
        groups = {node.path: node.to_dataset() for node in loaded.subtree}
    for name, (table, dim, units) in tables.items():
        groups[f"/{name}"] = _dataset(table, dim, units)
    tmp = target.with_name(target.name + ".tmp")
    try:
        xr.DataTree.from_dict(groups).to_netcdf(tmp, engine=NETCDF_ENGINE)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(target)


def open_processed(path: str | Path) -> xr.DataTree:
    """Open ``processed.nc`` (or the ``processed/`` folder or the run directory holding it)."""
    p = Path(path)
    for candidate in (p, p / NETCDF_NAME, p / OUTPUT_DIR / NETCDF_NAME):
        if candidate.is_file():
            return xr.open_datatree(candidate, engine=NETCDF_ENGINE)
    raise InputError(f"{p}: no {NETCDF_NAME} (run elps-process on the run directory first)")


def _latencies(
    run: RunData, device_latency_s: float | None, camera_latency_s: float | None, notes: list
) -> tuple[float, float]:
    if device_latency_s is None:
        device_latency_s = float((run.protocol.get("rig") or {}).get("transport_latency_s", 0.0))
    if camera_latency_s is None:
        camera = run.metadata.get("camera") or {}
        if "readout_latency_s" in camera:
            camera_latency_s = float(camera["readout_latency_s"])
        else:
            camera_latency_s = 0.0
            if run.frames is not None:
                notes.append("camera latency unknown: frame times are arrival-based (late)")
    return device_latency_s, camera_latency_s


def _error_stats(error_s: np.ndarray) -> dict[str, float]:
    e = _finite(error_s)
    return {
        "rms_s": _rms(e),
        "max_abs_s": _max_abs(e),
        "mean_s": float(np.mean(e)) if e.size else float("nan"),
    }


def _frames_table(
    run: RunData,
    diameter: DiameterSource,
    camera_latency_s: float,
    tracker: dict[str, Any],
    steps: Steps,
    sync_report: dict[str, Any],
    notes: list[str],
) -> tuple[pd.DataFrame, dict[str, str], str]:
    """Per-frame table, its units and the diameter source actually used."""
    frames = run.frames
    if diameter == "video" and (frames is None or run.camera_dir is None):
        raise InputError(f"{run.run_dir}: diameter='video' but the run has no readable video")
    if frames is None or len(frames) < 2:
        return pd.DataFrame(columns=list(FRAME_UNITS)), dict(FRAME_UNITS), "none"
    fps = (run.metadata.get("camera") or {}).get("fps")
    fsync = fit_frames(
        frames["frame_index"].to_numpy(),
        frames["t_camera_s"].to_numpy(),
        frames["t_host_s"].to_numpy(),
        latency_s=camera_latency_s,
        fps=fps,
        source=run.run_dir,
    )
    sync_report["camera_counter"] = fsync.counter.as_dict() if fsync.counter else None
    sync_report["camera"] = fsync.camera.as_dict()
    sync_report["dropped_frames"] = fsync.dropped_frames
    table = pd.DataFrame(
        {
            "frame_index": frames["frame_index"].to_numpy().astype(np.int64),
            "video_index": frames["video_index"].to_numpy().astype(np.int64),
            "t_s": fsync.exposure_host_s(frames["frame_index"], frames["t_camera_s"]),
            "t_camera_s": frames["t_camera_s"].to_numpy(),
            "t_arrival_s": frames["t_host_s"].to_numpy(),
        }
    )
    units = dict(FRAME_UNITS)
    source = diameter
    if diameter == "auto":
        source = "video" if run.camera_dir is not None else "none"
    if source == "video":
        from elps.processing.diameter import COLUMNS_UNITS, track_video

        um_per_px = run.um_per_px
        if um_per_px is None:
            notes.append("no camera calibration in the metadata: diameters in pixels")
        tracked = track_video(
            run.video_source,
            um_per_px=um_per_px or 1.0,
            progress=steps.enabled,
            desc=steps.label("tracking diameter"),
            **tracker,
        )
        rows = tracked.reindex(table["video_index"].to_numpy())
        for name in tracked.columns:
            values = rows[name].to_numpy()
            table[name] = values.astype(float) if values.dtype == object else values
        units.update(
            {k: ("px" if um_per_px is None and v == "um" else v) for k, v in COLUMNS_UNITS.items()}
        )
    if run.frame_truth is not None:
        truth = run.frame_truth.set_index("frame_index")
        matched = truth.reindex(table["frame_index"].to_numpy().astype(float))
        table["true_t_s"] = matched["t_true_s"].to_numpy()
        table["true_outer_diameter"] = matched["outer_diameter"].to_numpy()
        table["true_inner_diameter"] = matched["inner_diameter"].to_numpy()
        units.update(true_t_s="s", true_outer_diameter="um", true_inner_diameter="um")
        sync_report["frame_error"] = _error_stats(table["t_s"] - table["true_t_s"])
        if source == "truth":
            table["outer_diameter"] = table["true_outer_diameter"]
            table["inner_diameter"] = table["true_inner_diameter"]
            units.update(outer_diameter="um", inner_diameter="um")
    elif source == "truth":
        raise InputError(f"{run.run_dir}: diameter='truth' but the run has no camera truth")
    return table, units, source


MIN_FRAME_GAP_S = 0.25
"""Gaps between frames up to this long are always bridged per tick (a few dropped frames
at 30 fps), s."""
FRAME_GAP_INTERVALS = 2.5
"""... and up to this many median frame intervals (a dropped frame and jitter at any rate)."""


def frame_gap_limit_s(t_frames_s: np.ndarray) -> float:
    """Longest gap between frames the per-tick diameter bridges by default, s: the larger of
    :data:`MIN_FRAME_GAP_S` and :data:`FRAME_GAP_INTERVALS` median intervals between the
    frames with a time (0.25 s at 30 fps; 1.25 s at 2 fps, where the frames alone are
    0.5 s apart)."""
    t = np.asarray(t_frames_s, float)
    steps = np.diff(t[np.isfinite(t)])
    steps = steps[steps > 0]
    if not steps.size:
        return MIN_FRAME_GAP_S
    return max(MIN_FRAME_GAP_S, FRAME_GAP_INTERVALS * float(np.median(steps)))


def _vessel_length(
    run: RunData, hydraulics: Hydraulics, given_mm: float | None, notes: list[str]
) -> tuple[Hydraulics, str]:
    """The vessel length the windows and stroke volumes use, and where it came from: given
    to :func:`process_run`, the protocol as written (``vessel.length_mm`` in the run dir's
    ``protocol.yaml``), or the default (noted: it scales stroke volume and the vessel's
    share of the drop; the simulator's vessel has it, so a sim run is not noted)."""
    if given_mm is not None:
        number = isinstance(given_mm, int | float) and not isinstance(given_mm, bool)
        if not (number and math.isfinite(given_mm) and given_mm > 0):
            raise InputError(f"vessel_length_mm: expected a length > 0 (mm), got {given_mm!r}")
        given = dataclasses.replace(hydraulics, vessel_length_mm=float(given_mm))
        return given, "the processing's input (elps-process --vessel-length-mm)"
    written = run.run_dir / "protocol.yaml"
    try:
        protocol = yaml.safe_load(written.read_text()) if written.is_file() else None
    except (OSError, yaml.YAMLError):
        protocol = None
    vessel = protocol.get("vessel") if isinstance(protocol, dict) else None
    if isinstance(vessel, dict) and "length_mm" in vessel:
        return hydraulics, "the protocol (vessel.length_mm)"
    if run.metadata.get("backend") == "sim":
        return hydraulics, "the simulated vessel (the simulator's default length)"
    notes.append(
        f"vessel length not measured: the default {hydraulics.vessel_length_mm:g} mm "
        "(stroke volume and the vessel's share of the drop scale with it); give it with "
        "vessel.length_mm in the protocol or elps-process --vessel-length-mm"
    )
    return hydraulics, "the default (not measured)"


def _sites_table(
    run: RunData,
    frames: pd.DataFrame,
    n_sites: int,
    tracker: dict[str, Any],
    steps: Steps,
    notes: list[str],
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The diameter at ``n_sites`` sites along the vessel in every frame of ``frames`` (the
    video tracked once per site, :func:`elps.processing.sites.track_video_sites`, with the
    whole-frame tracker's axis, ROI and settings) and how they were tracked."""
    um_per_px = run.um_per_px
    if um_per_px is None:
        notes.append("no sites tracked: without a camera calibration positions have no scale")
        return pd.DataFrame(columns=list(SITE_UNITS)), {}
    steps(f"tracking {n_sites} sites along the vessel")
    tracked = track_video_sites(
        run.video_source,
        n_sites,
        um_per_px=um_per_px,
        axis=tracker.get("axis", "auto"),
        roi=tracker.get("roi"),
        n_lines=SITE_LINES,
        settings=tracker.get("settings"),
        progress=steps.enabled,
        desc=steps.label("tracking sites"),
    )
    positions_mm = np.asarray(tracked.attrs["position_px"]) * um_per_px * 1e-3
    video_index = frames["video_index"].to_numpy()
    parts = []
    for k, position in enumerate(positions_mm):
        rows = tracked.xs(k, level="site").reindex(video_index)
        part = pd.DataFrame(
            {
                "site": np.full(len(frames), k, dtype=np.int64),
                "frame_index": frames["frame_index"].to_numpy(),
                "t_s": frames["t_s"].to_numpy(),
                "position_mm": np.full(len(frames), position),
            }
        )
        for name in ("inner_diameter", "outer_diameter", "confidence"):
            part[name] = rows[name].to_numpy(float)
        parts.append(part)
    windows = tracked.attrs["windows"]
    along = 0 if tracked.attrs["axis"] == "horizontal" else 1
    info = {
        "n_sites": n_sites,
        "n_lines": SITE_LINES,
        "axis": tracked.attrs["axis"],
        "position_mm": positions_mm.tolist(),
        "window_mm": float(np.median([w[along + 2] - w[along] for w in windows]))
        * um_per_px
        * 1e-3,
        "windows_px": [list(w) for w in windows],
    }
    return pd.concat(parts, ignore_index=True), info


def process_run(
    path: str | Path,
    *,
    window_s: float = 5.0,
    min_fraction: float = 0.5,
    diameter: DiameterSource = "auto",
    fits: tuple[FitSpec, ...] = DEFAULT_FITS,
    compliance_correction: bool = True,
    inst_smoothing_s: float = 0.25,
    womersley_frequency_hz: float | None = None,
    device_latency_s: float | None = None,
    camera_latency_s: float | None = None,
    max_frame_gap_s: float | None = None,
    tracker: dict[str, Any] | None = None,
    sites: int = DEFAULT_SITES,
    vessel_length_mm: float | None = None,
    progress: bool = True,
    write: bool = True,
    out_dir: str | Path | None = None,
) -> ProcessedRun:
    """Process one run directory (module docstring); returns the tables, and writes them to
    ``out_dir`` (default RUN_DIR/processed) unless ``write`` is False.

    ``window_s``, ``min_fraction``: the windows (:func:`elps.processing.flow.stage_windows`).
    ``diameter``: ``"video"`` (track the run's video), ``"truth"`` (the simulator's true
    diameters: for checking the rest of the chain), ``"none"``, or ``"auto"``: the video
    when there is one, else the simulator's per-tick truth when there is one (noted), else
    none. ``fits``: trend fits to make (:data:`DEFAULT_FITS`). ``compliance_correction``:
    subtract the compliance storage from Eq. 9. ``inst_smoothing_s``: span of the
    instantaneous flow's derivative. ``womersley_frequency_hz``: the frequency of Wo
    (default: the diameter's dominant frequency, the vessel's pumping). Latencies (s): the
    fixed delays of the device link (default: the configured ``rig.transport_latency_s``)
    and of the camera (default: ``camera.readout_latency_s`` of the metadata; the
    simulator's readout for sim runs). ``max_frame_gap_s``: longest gap between frames
    bridged when aligning the diameter with the ticks (default :func:`frame_gap_limit_s`:
    a few frame intervals, so that a 2-fps recording is bridged too). ``tracker``: keyword
    arguments of :func:`elps.processing.diameter.track_video` (``axis``, ``roi``,
    ``n_lines``, ``settings``). ``sites``: when the video is tracked, also the diameter at this many
    sites along the vessel (:data:`DEFAULT_SITES`; 0: none; else at least 3, what the
    propagation of contractions needs), :attr:`ProcessedRun.sites`. ``vessel_length_mm``:
    the segment's length (default: the protocol's ``vessel.length_mm``); where it came from
    is in ``attrs["vessel_length_source"]``. ``progress``: say each step on stderr, with a
    bar for the tracking.
    """
    if diameter not in ("auto", "video", "truth", "none"):
        raise InputError(f"diameter: expected 'auto', 'video', 'truth' or 'none', got {diameter!r}")
    if womersley_frequency_hz is not None and not (
        np.isfinite(womersley_frequency_hz) and womersley_frequency_hz > 0
    ):
        raise InputError(
            "womersley_frequency_hz: expected a finite frequency > 0 Hz (or None: the "
            f"diameter's dominant frequency), got {womersley_frequency_hz!r}"
        )
    if (
        isinstance(sites, bool)
        or not isinstance(sites, int | np.integer)
        or not (sites == 0 or sites >= 3)
    ):
        raise InputError(f"sites: expected 0 (none) or a whole number >= 3, got {sites!r}")
    locate_run(path)  # a path that holds no run is refused in one line, before any step
    steps = Steps(Path(path).resolve().name or str(path), progress)
    steps("reading run")
    run = read_run(path)
    notes = list(run.notes)
    camera_gaps = run_camera_gaps(run)  # a stalled or lost camera
    notes.extend(gap_notes(camera_gaps))
    device_latency_s, camera_latency_s = _latencies(run, device_latency_s, camera_latency_s, notes)
    control = run.control
    steps("synchronising clocks")
    device = device_clock(
        control["t_device_s"].to_numpy(),
        control["t_host_s"].to_numpy(),
        pacing=run.pacing,
        latency_s=device_latency_s,
        source=run.run_dir,
    )
    sync_report: dict[str, Any] = {"device": device.as_dict()}
    t_ticks = device.to_host(control["t_device_s"].to_numpy())
    if run.truth is not None:
        sync_report["tick_error"] = _error_stats(t_ticks - run.truth["t_true_s"].to_numpy())
    frames, frame_units, source = _frames_table(
        run, diameter, camera_latency_s, tracker or {}, steps, sync_report, notes
    )
    site_table, site_info = pd.DataFrame(columns=list(SITE_UNITS)), {}
    if source == "video" and sites:
        site_table, site_info = _sites_table(run, frames, int(sites), tracker or {}, steps, notes)
    steps("flow and shear")
    hydraulics, length_source = _vessel_length(
        run, Hydraulics.from_protocol(run.protocol), vessel_length_mm, notes
    )
    valve_delay = int(run.metadata.get("command_delay_ticks") or 0)
    ticks = pd.DataFrame(
        {
            "tick": control["tick"].to_numpy().astype(np.int64),
            "t_s": t_ticks,
            "t_arrival_s": control["t_host_s"].to_numpy(),
            **{name: control[name].to_numpy() for name in _FROM_CONTROL if name in control},
        }
    )
    ticks["stage"] = ticks["stage"].astype(np.int64)
    diam, source = _diameters(run, frames, source, diameter, notes)
    ticks["inner_diameter"] = ticks["outer_diameter"] = np.nan
    if diam is not None:
        if max_frame_gap_s is None:
            max_frame_gap_s = frame_gap_limit_s(diam["t_s"].to_numpy(float))
        aligned = to_ticks(
            diam["t_s"].to_numpy(),
            diam[["inner_diameter", "outer_diameter"]].to_numpy(float),
            t_ticks,
            max_gap_s=max_frame_gap_s,
        )
        ticks["inner_diameter"], ticks["outer_diameter"] = aligned[:, 0], aligned[:, 1]
    ticks["Q_inst"] = np.nan
    if np.isfinite(ticks[["x1", "x2"]].to_numpy()).all():
        ticks["Q_inst"] = instantaneous_flow(
            t_ticks,
            ticks["x1"],
            ticks["x2"],
            ticks["valve"],
            ticks["p1"],
            ticks["p2"],
            hydraulics,
            smoothing_s=inst_smoothing_s,
            compliance=compliance_correction,
            valve_delay_ticks=valve_delay,
        )
    else:  # an imported recording: no syringes, so no flow (nor shear stress)
        notes.append("no flow or shear stress: the run has no syringe positions (x1, x2)")
    ticks["tau_w_inst"] = wall_shear_stress(
        ticks["Q_inst"], ticks["inner_diameter"], hydraulics.viscosity_Pa_s
    )
    wo_source = "given"
    if womersley_frequency_hz is None:
        wo_source = "dominant frequency of the inner diameter"
        womersley_frequency_hz = float("nan")
        if diam is not None:
            womersley_frequency_hz = dominant_frequency(
                diam["t_s"].to_numpy(), diam["inner_diameter"].to_numpy()
            )
        if not np.isfinite(womersley_frequency_hz):
            notes.append(
                "Wo not computed: the diameter has no dominant frequency (no diameter, or a "
                "run under 100 s); set one with elps-process --womersley-hz F or "
                "process_run(..., womersley_frequency_hz=F)"
            )
    windows = window_table(
        ticks,
        hydraulics,
        frames=diam,
        window_s=window_s,
        min_fraction=min_fraction,
        stage_names=run.stage_names,
        womersley_frequency_hz=womersley_frequency_hz,
        compliance_correction=compliance_correction,
        valve_delay_ticks=valve_delay,
    )
    if windows.empty:
        notes.append(f"no window: every stage is shorter than {min_fraction:g} x {window_s:g} s")
    window_units = dict(WINDOW_UNITS)
    tick_units = dict(TICK_UNITS)
    accuracy: dict[str, Any] = {}
    if run.truth is not None:
        _add_truth(run, ticks, windows, frames, hydraulics, tick_units, window_units)
        accuracy = truth_accuracy(ticks, windows)
    steps("trend fits")
    results = tuple(_fits(windows, fits))
    attrs = {
        "run_dir": str(run.run_dir.resolve()),
        "status": run.status,
        "reason": str(run.metadata.get("reason") or ""),
        "backend": str(run.metadata.get("backend")),
        "seed": run.metadata.get("seed"),
        "diameter_source": source,
        "window_s": window_s,
        "min_fraction": min_fraction,
        "compliance_correction": compliance_correction,
        "inst_smoothing_s": inst_smoothing_s,
        "valve_delay_ticks": valve_delay,
        "womersley_frequency_hz": womersley_frequency_hz,
        "womersley_frequency_source": wo_source,
        "device_latency_s": device_latency_s,
        "camera_latency_s": camera_latency_s,
        "hydraulics": hydraulics.__dict__,
        "vessel_length_source": length_source,
        "accuracy": accuracy,
        "dropped_s": run.dropped_s,
        "max_frame_gap_s": max_frame_gap_s,
        "sites": site_info,
        "notes": notes,
        "camera_gaps": [gap.as_dict() for gap in camera_gaps],
    }
    for note in notes[len(run.notes) :]:
        log.warning("%s: %s", run.run_dir, note)
    processed = ProcessedRun(
        run_dir=run.run_dir,
        frames=frames,
        ticks=ticks,
        windows=windows,
        fits=results,
        sync=sync_report,
        attrs=attrs,
        units={
            "frames": frame_units,
            "ticks": tick_units,
            "windows": window_units,
            "sites": dict(SITE_UNITS),
        },
        sites=site_table,
    )
    if write:
        steps(f"writing {OUTPUT_DIR}/")
        processed.write(out_dir)
    return processed


def _diameters(
    run: RunData, frames: pd.DataFrame, source: str, diameter: str, notes: list[str]
) -> tuple[pd.DataFrame | None, str]:
    """The diameter series (``t_s``, ``inner_diameter``, ``outer_diameter``) the windows
    use, and its source: the frames, the simulator's per-tick truth, or none."""
    if source in ("video", "truth"):
        return frames, source
    if run.truth is not None and diameter in ("auto", "truth"):
        notes.append("no video: diameters are the simulator's true ones (per tick)")
        series = pd.DataFrame(
            {
                "t_s": run.truth["t_true_s"].to_numpy(),
                "inner_diameter": run.truth["inner_diameter"].to_numpy(),
                "outer_diameter": run.truth["outer_diameter"].to_numpy(),
            }
        )
        return series, "truth (per tick)"
    if diameter == "truth":
        raise InputError(f"{run.run_dir}: diameter='truth' but the run has no simulator truth")
    return None, "none"


def _add_truth(
    run: RunData,
    ticks: pd.DataFrame,
    windows: pd.DataFrame,
    frames: pd.DataFrame,
    hydraulics: Hydraulics,
    tick_units: dict[str, str],
    window_units: dict[str, str],
) -> None:
    """The simulator's truth beside the estimates: per tick and per window (``true_*``)."""
    truth = run.truth
    for name, unit in (
        ("t_true_s", "s"),
        ("Q_vessel", "uL/min"),
        ("inner_diameter", "um"),
        ("outer_diameter", "um"),
        ("tau_w", "dyn/cm2"),
        ("vessel_share", "1"),
    ):
        column = "true_t_s" if name == "t_true_s" else f"true_{name}"
        ticks[column] = truth[name].to_numpy()
        tick_units[column] = unit
    win = windows[["tick_start", "tick_stop"]].rename(
        columns={"tick_start": "start", "tick_stop": "stop"}
    )
    windows["true_Q_mean"] = window_means(truth["Q_vessel"].to_numpy(), win)
    windows["true_Q_peak"] = window_peaks(truth["Q_vessel"].to_numpy(), win)
    if "true_inner_diameter" in frames and len(frames):
        inner, _ = frame_means(frames["t_s"].to_numpy(), frames["true_inner_diameter"], windows)
    else:
        inner = window_means(truth["inner_diameter"].to_numpy(), win)
    windows["true_inner_diameter"] = inner
    windows["true_tau_w"] = wall_shear_stress(
        windows["true_Q_mean"], inner, hydraulics.viscosity_Pa_s
    )
    windows["true_tau_w_peak"] = window_peaks(truth["tau_w"].to_numpy(), win)
    windows["true_vessel_share"] = window_means(truth["vessel_share"].to_numpy(), win)
    window_units.update(
        true_Q_mean="uL/min",
        true_Q_peak="uL/min",
        true_inner_diameter="um",
        true_tau_w="dyn/cm2",
        true_tau_w_peak="dyn/cm2",
        true_vessel_share="1",
    )


def _finite(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, float)
    return v[np.isfinite(v)]


def _rms(values: np.ndarray) -> float:
    v = _finite(values)
    return float(np.sqrt(np.mean(v**2))) if v.size else float("nan")


def _max_abs(values: np.ndarray) -> float:
    v = _finite(values)
    return float(np.max(np.abs(v))) if v.size else float("nan")


def _ratio(a: float, b: float) -> float:
    return a / b if np.isfinite(b) and b != 0 else float("nan")


def truth_accuracy(
    ticks: pd.DataFrame, windows: pd.DataFrame, min_flow_fraction: float = 0.05
) -> dict[str, dict[str, float]]:
    """Estimates against the simulator's truth (tables with ``true_*`` columns).

    Windows: the error of ``Q_mean`` and ``Q_eq9`` against the true mean vessel flow,
    relative to the true flow over the windows whose true flow is at least
    ``min_flow_fraction`` of the run's largest (``rel_max``, ``rel_median``), relative to
    that largest flow over all windows (``of_max_max``), and in µL/min (``abs_rms_uL_min``).
    Ticks: RMS error of ``Q_inst`` (µL/min, and relative to the RMS true flow). Windows' peak
    shear stress: RMS error (dyn/cm²) and largest error relative to the largest true peak.
    """
    out: dict[str, dict[str, float]] = {}
    q_true = windows["true_Q_mean"].to_numpy()
    scale = _max_abs(q_true)
    big = np.abs(q_true) >= min_flow_fraction * scale
    for name in ("Q_eq9", "Q_mean"):
        err = windows[name].to_numpy() - q_true
        rel = np.abs(err[big] / q_true[big])
        out[name] = {
            "windows": int(big.sum()),
            "rel_max": _max_abs(rel),
            "rel_median": float(np.median(_finite(rel))) if _finite(rel).size else float("nan"),
            "of_max_max": _ratio(_max_abs(err), scale),
            "abs_rms_uL_min": _rms(err),
        }
    q_err = ticks["Q_inst"].to_numpy() - ticks["true_Q_vessel"].to_numpy()
    out["Q_inst"] = {
        "rms_uL_min": _rms(q_err),
        "rms_relative": _ratio(_rms(q_err), _rms(ticks["true_Q_vessel"].to_numpy())),
    }
    peak_err = windows["tau_w_peak"].to_numpy() - windows["true_tau_w_peak"].to_numpy()
    out["tau_w_peak"] = {
        "rms_dyn_cm2": _rms(peak_err),
        "max_of_max": _ratio(_max_abs(peak_err), _max_abs(windows["true_tau_w_peak"].to_numpy())),
    }
    return out


def _fits(windows: pd.DataFrame, specs: tuple[FitSpec, ...]) -> list[fitting.FitResult]:
    results = []
    for spec in specs:
        stages: list[int | str | None]
        if spec.stage == "each":
            stages = sorted(windows["stage"].unique().tolist())
        else:
            stages = [spec.stage]
        for stage in stages:
            results.append(
                fitting.fit_windows(
                    windows, spec.y, spec.x, spec.model, stage=stage, exclude=spec.exclude
                )
            )
    return results
