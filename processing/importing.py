"""Recordings made elsewhere as run directories (``elps-import``; docs/importing.md).

A recording from another rig (a multi-page TIFF at 8, 12 or 16 bits, an OME-TIFF, a folder
of single-page TIFFs, an AVI/MP4 file, or a VasoTracker 2 output folder) is written as a run
directory with backend ``import``, which ``elps-process`` then processes like any other run:
one path through processing, so that an imported recording gets exactly the tracking, the
contraction analysis and the report of an acquired one. The run directory holds:

- ``camera/``: the frames, 8-bit ones in the video store (:mod:`elps.video`, Y800 segments,
  lossless), deeper ones (12- and 16-bit, uint16) as one multi-page TIFF
  :data:`elps.frames.CAMERA_STACK` (the video store holds 8 bits only); ``camera/frames``: one
  record per frame, its time on both clocks (the recording's own timestamps);
- ``control``: one record per frame, at the frame's time, with the pressures of the
  recording (a VasoTracker table) or of the ``--pressure`` log interpolated at that time,
  NaN where there is none; the syringe positions and references are NaN (there were none);
- ``events.jsonl``: VasoTracker 2's event marks (kind ``mark``);
- ``metadata.json``: backend ``import``, the camera (``um_per_px``, ``fps``, bit depth) and an
  ``import`` section saying where every part came from.

Frame times, in this order: the OME-TIFF planes' ``DeltaT``; VasoTracker 2's table (its
``Time_s_exact`` or ``Time (s)`` of each saved frame's ``TiffPage``); ``fps`` (frame ``i`` at
``i / fps``); a video container's own frame rate. Times are shifted so that the first frame
is at 0 s; a pressure log is on the recording's clock before that shift.

Everything is written into a staging folder beside the destination and renamed into place
at the end, so a failure leaves nothing behind.
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import tifffile
from tqdm.auto import tqdm

from elps import __version__, video
from elps.acquisition.hardware.capture import FRAME_COLUMNS
from elps.acquisition.loop import CONTROL_COLUMNS
from elps.errors import InputError
from elps.frames import CAMERA_STACK, frame_count, read_chunks, tiff_page
from elps.processing.reader import IMPORT_BACKEND
from elps.rundir import RunWriter

log = logging.getLogger(__name__)

CMH2O_PER_MMHG = 1.359510
"""cmH2O per mmHg (conventional: 13.5951 g/cm3 mercury over 1 g/cm3 water)."""

_TIFF_SUFFIXES = (".tif", ".tiff")
_CHUNK_FRAMES = 64

TIME_COLUMNS = ("t_s", "time_s", "time (s)", "time_s_exact")
"""Accepted names of a pressure log's time column (s; case and spaces ignored); where a
file has several, the first of this list that it has."""

PRESSURE_QUANTITIES = {
    "p1": "p1",
    "pressure 1": "p1",
    "p2": "p2",
    "pressure 2": "p2",
    "pavg": "Pavg",
    "avg pressure": "Pavg",
    "dp": "dP",
}
"""Accepted pressure column names (case ignored) and the control-stream quantity each is."""

_PRESSURE_RE = re.compile(
    r"^(?P<name>" + "|".join(PRESSURE_QUANTITIES) + r")(?:[ _]*\(?(?P<unit>cmh2o|mmhg)\)?)?$"
)
_UNIT_FACTOR = {None: 1.0, "cmh2o": 1.0, "mmhg": CMH2O_PER_MMHG}


@dataclass(frozen=True)
class Recording:
    """A recording found at ``source``, probed but not yet read: ``kind`` (``tiff``,
    ``tiff folder``, ``video``, ``vasotracker``), the frame files (one stack or video, or one
    single-page TIFF each), frame count and size (px), sample type, per-frame times (s, the
    recording's clock; None: from the frame rate), where they came from, the pixel size the
    metadata gives (µm/px), VasoTracker's pressures (``t_s``, ``p1``, ``p2``, ``Pavg``,
    ``dP``, cmH2O) and event marks (``t_s``, ``label``, ``frame``), and notes."""

    source: Path
    kind: str
    files: tuple[Path, ...]
    n_frames: int
    height_px: int
    width_px: int
    dtype: np.dtype
    times_s: np.ndarray | None = None
    time_source: str = ""
    um_per_px: float | None = None
    fps: float | None = None
    pressures: pd.DataFrame | None = None
    events: tuple[dict[str, Any], ...] = ()
    notes: tuple[str, ...] = field(default=())

    def chunks(self, chunk_frames: int = _CHUNK_FRAMES) -> Iterator[np.ndarray]:
        """The frames, (k, h, w) uint8 or uint16 stacks in order; an :class:`InputError`
        naming the file for a frame of another size or sample type than the first."""
        if self.kind == "tiff folder":
            yield from _folder_chunks(self.files, chunk_frames)
            return
        for chunk in read_chunks(self.files[0], chunk_frames):
            if chunk.shape[1:] != (self.height_px, self.width_px):
                raise InputError(
                    f"{self.files[0]}: a frame of {chunk.shape[2]}x{chunk.shape[1]} px after "
                    f"frames of {self.width_px}x{self.height_px} px; expected one frame size"
                )
            yield chunk


def _folder_chunks(files: tuple[Path, ...], chunk_frames: int) -> Iterator[np.ndarray]:
    first: np.ndarray | None = None
    batch: list[np.ndarray] = []
    for path in files:
        image = _single_page(path)
        if first is None:
            first = image
        elif image.shape != first.shape or image.dtype != first.dtype:
            raise InputError(
                f"{path}: {image.shape[1]}x{image.shape[0]} px {image.dtype}, but {files[0].name} "
                f"is {first.shape[1]}x{first.shape[0]} px {first.dtype}; expected every frame "
                "of the folder the same size and depth"
            )
        batch.append(image)
        if len(batch) == chunk_frames:
            yield np.stack(batch)
            batch = []
    if batch:
        yield np.stack(batch)


def _single_page(path: Path) -> np.ndarray:
    try:
        with tifffile.TiffFile(path) as tif:
            if len(tif.pages) != 1:
                raise InputError(
                    f"{path}: {len(tif.pages)} pages in a folder of frames; expected one "
                    "frame per file (or give a multi-page TIFF itself)"
                )
            return tiff_page(path, 0, tif.pages[0])
    except tifffile.TiffFileError as exc:
        raise InputError(f"{path}: cannot be read as a TIFF ({exc})") from None


def _natural_key(path: Path) -> list[Any]:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


def _tiffs(folder: Path) -> list[Path]:
    return sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _TIFF_SUFFIXES),
        key=_natural_key,
    )


# --- OME-TIFF ---------------------------------------------------------------------------

_LENGTH_UM = {"µm": 1.0, "um": 1.0, "nm": 1e-3, "mm": 1e3, "m": 1e6}
_TIME_S = {"s": 1.0, "ms": 1e-3, "µs": 1e-6, "us": 1e-6, "min": 60.0}


def _ome(path: Path, n_frames: int) -> tuple[float | None, np.ndarray | None]:
    """Pixel size (µm/px) and per-plane times (s) of an OME-TIFF, where it gives them."""
    with tifffile.TiffFile(path) as tif:
        text = tif.ome_metadata if tif.is_ome else None
    if not text:
        return None, None
    try:
        root = ET.fromstring(text)
    except ET.ParseError:
        log.warning("%s: OME-XML metadata do not parse; ignored", path)
        return None, None
    pixels = next((e for e in root.iter() if e.tag.endswith("}Pixels")), None)
    if pixels is None:
        return None, None
    um_per_px = None
    if pixels.get("PhysicalSizeX"):
        unit = pixels.get("PhysicalSizeXUnit", "µm")
        if unit in _LENGTH_UM:
            um_per_px = float(pixels.get("PhysicalSizeX")) * _LENGTH_UM[unit]
    planes = [e for e in pixels if e.tag.endswith("}Plane") and e.get("DeltaT") is not None]
    planes = [p for p in planes if p.get("TheZ", "0") == "0" and p.get("TheC", "0") == "0"]
    times = None
    if len(planes) == n_frames:
        planes.sort(key=lambda p: int(p.get("TheT", "0")))
        times = np.array(
            [float(p.get("DeltaT")) * _TIME_S.get(p.get("DeltaTUnit", "s"), 1.0) for p in planes]
        )
    return um_per_px, times


# --- pressure tables ----------------------------------------------------------------------


def _normal(name: str) -> str:
    return " ".join(str(name).strip().lower().split())


def _pressure_table(table: pd.DataFrame, path: Path) -> pd.DataFrame:
    """``t_s``, ``p1``, ``p2``, ``Pavg``, ``dP`` (cmH2O; NaN where the table gives none and
    they cannot be derived) from a table with the columns of :data:`TIME_COLUMNS` and
    :data:`PRESSURE_QUANTITIES`; any other column is refused."""
    names = {_normal(c): c for c in table.columns}
    time_name = next((names[t] for t in TIME_COLUMNS if t in names), None)
    quantities: dict[str, pd.Series] = {}
    unknown = []
    for norm, original in names.items():
        if original == time_name or norm in TIME_COLUMNS:
            continue
        match = _PRESSURE_RE.match(norm)
        if match is None:
            unknown.append(str(original))
            continue
        quantity = PRESSURE_QUANTITIES[match["name"]]
        values = pd.to_numeric(table[original], errors="coerce").to_numpy(float)
        quantities[quantity] = values * _UNIT_FACTOR[match["unit"]]
    expected = (
        f"expected a time column ({', '.join(TIME_COLUMNS)}) and pressure columns P1, P2, Pavg "
        "or dP, each optionally with a unit suffix _cmH2O (default) or _mmHg (docs/importing.md)"
    )
    if unknown:
        raise InputError(f"{path}: unknown column(s) {', '.join(unknown)}; {expected}")
    if time_name is None or not quantities:
        missing = "a time column" if time_name is None else "a pressure column"
        raise InputError(
            f"{path}: no {missing} among {', '.join(map(str, table.columns))}; {expected}"
        )
    t_s = pd.to_numeric(table[time_name], errors="coerce").to_numpy(float)
    nan = np.full(t_s.size, np.nan)
    p1, p2 = quantities.get("p1", nan), quantities.get("p2", nan)
    pavg = quantities.get("Pavg", (p1 + p2) / 2)
    dp = quantities.get("dP", p1 - p2)
    if "p1" not in quantities and "p2" not in quantities:
        p1, p2 = pavg + dp / 2, pavg - dp / 2
    out = pd.DataFrame({"t_s": t_s, "p1": p1, "p2": p2, "Pavg": pavg, "dP": dp})
    out = out[np.isfinite(t_s)].sort_values("t_s", kind="stable").reset_index(drop=True)
    if len(out) == 0:
        raise InputError(f"{path}: no row with a numeric time in column {time_name!r}")
    return out


def read_pressure_log(path: str | Path) -> pd.DataFrame:
    """A pressure log (CSV, docs/importing.md) as ``t_s`` (s, the recording's clock) and
    ``p1``, ``p2``, ``Pavg``, ``dP`` (cmH2O): P1 and P2 give Pavg = (P1 + P2) / 2 and
    dP = P1 - P2; Pavg and dP give P1 and P2; a quantity that cannot be had is NaN. An
    :class:`InputError` names the file for a file that is not such a CSV."""
    path = Path(path)
    try:
        table = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read as a CSV pressure log ({exc})") from None
    return _pressure_table(table, path)


def align_pressures(pressures: pd.DataFrame, frame_t_s: np.ndarray, source: str) -> pd.DataFrame:
    """``pressures`` (``t_s`` and the quantities) interpolated at ``frame_t_s``: NaN outside the
    log's time span; an :class:`InputError` naming ``source`` when the two do not overlap in
    time."""
    t = pressures["t_s"].to_numpy()
    lo, hi = float(t[0]), float(t[-1])
    if hi < frame_t_s[0] or lo > frame_t_s[-1]:
        raise InputError(
            f"{source}: pressure times {lo:g}-{hi:g} s do not overlap the frames' "
            f"{frame_t_s[0]:g}-{frame_t_s[-1]:g} s; expected times on the recording's clock"
        )
    out = {}
    for name in ("p1", "p2", "Pavg", "dP"):
        v = pressures[name].to_numpy()
        good = np.isfinite(v)
        if good.sum() == 0:
            out[name] = np.full(frame_t_s.size, np.nan)
        else:
            out[name] = np.interp(frame_t_s, t[good], v[good], left=np.nan, right=np.nan)
    return pd.DataFrame(out)


# --- VasoTracker 2 ------------------------------------------------------------------------


def _read_csv(path: Path) -> pd.DataFrame:
    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read as a CSV table ({exc})") from None


def _hms_s(text: Any) -> float:
    parts = str(text).strip().split(":")
    try:
        return float(sum(float(p) * 60**i for i, p in enumerate(reversed(parts))))
    except ValueError:
        return float("nan")


def _vasotracker(folder: Path) -> dict[str, Any]:
    """What a VasoTracker 2 output folder adds to its TIFF: frame times, pressures, marks."""
    found: dict[str, Any] = {"notes": []}
    trace = events = None
    for csv in sorted(folder.glob("*.csv")):
        header = {_normal(c) for c in _read_csv(csv).columns}
        if "label" in header and ("frame" in header or "time" in header):
            events = csv
        elif {"time (s)", "time_s_exact"} & header:
            trace = csv
        else:
            found["notes"].append(f"{csv.name}: not a VasoTracker 2 trace or event table; ignored")
    found["trace"], found["event_table"] = trace, events
    if trace is not None:
        table = _read_csv(trace)
        cols = {_normal(c): c for c in table.columns}
        time_col = cols.get("time_s_exact", cols.get("time (s)"))
        t_all = pd.to_numeric(table[time_col], errors="coerce").to_numpy(float)
        if "tiffpage" in cols:
            page = pd.to_numeric(table[cols["tiffpage"]], errors="coerce").to_numpy(float)
            saved = np.isfinite(page)
            order = np.argsort(page[saved], kind="stable")
            found["times_s"] = t_all[saved][order]
            found["time_source"] = f"{trace.name}: {time_col} of each TiffPage"
        # its other columns (diameters, temperature, set pressure, ...) are not imported
        pressure_cols = [c for c in table.columns if _PRESSURE_RE.match(_normal(c))]
        if pressure_cols:
            found["pressures"] = _pressure_table(table[[time_col, *pressure_cols]], trace)
        if events is not None and "framenumber" in cols:
            found["frame_times"] = dict(
                zip(
                    pd.to_numeric(table[cols["framenumber"]], errors="coerce"),
                    t_all,
                    strict=True,
                )
            )
    if events is not None:
        table = _read_csv(events)
        cols = {_normal(c): c for c in table.columns}
        frame_times = found.get("frame_times", {})
        marks = []
        for _, row in table.iterrows():
            frame = row.get(cols["frame"]) if "frame" in cols else None
            t = frame_times.get(frame, float("nan")) if frame is not None else float("nan")
            if not np.isfinite(t) and "time" in cols:
                t = _hms_s(row[cols["time"]])
            if not np.isfinite(t):
                found["notes"].append(f"{events.name}: mark {row[cols['label']]!r} has no time")
                continue
            mark = {"t_s": float(t), "label": str(row[cols["label"]])}
            if frame is not None and pd.notna(frame):
                mark["frame"] = int(frame)
            marks.append(mark)
        found["events"] = tuple(marks)
    return found


# --- probing ------------------------------------------------------------------------------


def _probe_file(path: Path, progress: bool = False) -> tuple[int, np.ndarray]:
    """Frame count and first frame of a TIFF or video file (InputError: not one, empty)."""
    n = frame_count(path)
    try:
        first = next(read_chunks(path, 1))[0]
    except StopIteration:
        raise InputError(f"{path}: holds no frame; expected a video or an image stack") from None
    if path.suffix.lower() not in _TIFF_SUFFIXES:
        # a container's frame count is an estimate (MP4 often): count the frames that decode
        with tqdm(
            total=n or None, unit="frame", disable=not progress, desc="counting frames"
        ) as bar:
            n = 0
            for chunk in read_chunks(path, _CHUNK_FRAMES):
                n += len(chunk)
                bar.update(len(chunk))
    return n, first


def probe(source: str | Path, fps: float | None = None, progress: bool = False) -> Recording:
    """Find what ``source`` holds (module docstring) and its frame times; an
    :class:`InputError` naming the file for what cannot be imported."""
    source = Path(source)
    if str(source) == "" or not source.exists():
        raise InputError(f"{source}: no such file or folder; expected a recording")
    notes: list[str] = []
    extra: dict[str, Any] = {}
    if source.is_dir():
        tiffs = _tiffs(source)
        if not tiffs:
            raise InputError(
                f"{source}: a folder without TIFF files; expected a folder of single-page "
                "TIFFs or a VasoTracker 2 output folder"
            )
        stacks = [p for p in tiffs if frame_count(p) > 1]
        if stacks:
            result = [p for p in stacks if "result" in p.name.lower()]
            if len(stacks) > 1 and len(result) != 1:
                names = ", ".join(p.name for p in stacks)
                raise InputError(
                    f"{source}: several multi-page TIFFs ({names}); expected one recording "
                    "per folder (give the TIFF itself)"
                )
            files = (result or stacks)[:1]
            extra = _vasotracker(source)
            notes.extend(extra.pop("notes"))
            found = extra["trace"] is not None or extra["event_table"] is not None
            kind = "vasotracker" if found else "tiff"
            n, first = _probe_file(files[0])
        else:
            kind, files = "tiff folder", tiffs
            n, first = len(tiffs), _single_page(tiffs[0])
    else:
        kind = "tiff" if source.suffix.lower() in _TIFF_SUFFIXES else "video"
        files = [source]
        n, first = _probe_file(source, progress)
    times, time_source, ome_um = extra.get("times_s"), extra.get("time_source", ""), None
    if kind == "tiff" or kind == "vasotracker":
        ome_um, ome_times = _ome(files[0], n)
        if ome_times is not None:
            times, time_source = ome_times, f"{files[0].name}: OME DeltaT"
    if times is not None and len(times) != n:
        notes.append(f"{time_source}: {len(times)} frame time(s) for {n} frame(s); times ignored")
        times, time_source = None, ""
    container_fps = None
    if kind == "video":
        capture = video.open_capture(files[0])
        container_fps = float(capture.get(cv2.CAP_PROP_FPS)) or None
        capture.release()
    if times is None:
        if fps is not None:
            time_source = f"--fps {fps:g}"
        elif container_fps:
            fps, time_source = (
                container_fps,
                f"{files[0].name}: the container's {container_fps:g} fps",
            )
        else:
            raise InputError(
                f"--fps: required, {source} records no frame times (no OME DeltaT, no "
                "VasoTracker 2 table); expected the frame rate in frames/s"
            )
    elif fps is not None:
        notes.append(f"--fps {fps:g} ignored: the recording has its own frame times")
    if times is not None:
        if not (np.all(np.isfinite(times)) and np.all(np.diff(times) > 0)):
            raise InputError(f"{time_source}: frame times must be finite and increase")
        fps = (n - 1) / float(times[-1] - times[0]) if n > 1 else fps
    if n < 2:
        raise InputError(f"{files[0]}: {n} frame; expected a recording of at least 2 frames")
    return Recording(
        source=source,
        kind=kind,
        files=tuple(files),
        n_frames=int(n),
        height_px=int(first.shape[0]),
        width_px=int(first.shape[1]),
        dtype=first.dtype,
        times_s=None if times is None else np.asarray(times, float),
        time_source=time_source,
        um_per_px=ome_um,
        fps=fps,
        pressures=extra.get("pressures"),
        events=extra.get("events", ()),
        notes=tuple(notes),
    )


# --- writing ------------------------------------------------------------------------------


def _write_frames(
    recording: Recording, camera: Path, fps: float, progress: bool
) -> tuple[int, int]:
    """The frames into ``camera``: 8-bit ones as video segments, deeper ones as one uint16
    multi-page TIFF. Returns the frames written and the largest grey level."""
    written, top = 0, 0
    deep = recording.dtype == np.uint16
    bar = tqdm(
        total=recording.n_frames, unit="frame", disable=not progress, desc="importing frames"
    )
    camera.mkdir(parents=True, exist_ok=True)
    if deep:
        big = recording.n_frames * recording.height_px * recording.width_px * 2 > 2**31
        sink: Any = tifffile.TiffWriter(camera / CAMERA_STACK, bigtiff=big)
    else:
        sink = video.VideoWriter(camera, fps, recording.width_px, recording.height_px)
    try:
        for chunk in recording.chunks():
            if chunk.dtype != recording.dtype:
                raise InputError(
                    f"{recording.source}: {chunk.dtype} frames after {recording.dtype} ones; "
                    "expected one depth"
                )
            for frame in chunk:
                if deep:
                    sink.write(frame, contiguous=True)
                else:
                    sink.write(frame, wait=True)
            written += len(chunk)
            top = max(top, int(chunk.max()))
            bar.update(len(chunk))
    except BaseException:
        bar.leave = False  # the error's one line, not a bar stopped half-way above it
        raise
    finally:
        sink.close()
        bar.close()
    return written, top


def default_out(source: str | Path) -> Path:
    """Where ``elps-import`` writes without ``--out``: ``runs/<timestamp>_<STEM>-import`` under
    the current folder, beside the runs ``elps-acquire`` writes."""
    path = Path(source)
    stem = path.name if path.is_dir() else path.stem
    return Path("runs") / f"{datetime.now().strftime('%Y%m%d-%H%M%S')}_{stem}-import"


def import_recording(
    source: str | Path,
    um_per_px: float | None,
    out: str | Path | None = None,
    *,
    fps: float | None = None,
    pressure: str | Path | None = None,
    progress: bool = True,
) -> Path:
    """Write the recording at ``source`` as a run directory at ``out`` (default
    :func:`default_out`) and return it (module docstring).

    ``um_per_px``: the calibration, µm per pixel (None: the OME-TIFF's pixel size, an
    :class:`InputError` without one). ``fps``: frames/s, for a recording without frame
    times. ``pressure``: a pressure log (CSV, :func:`read_pressure_log`) to align with the
    frames. Every bad input is an :class:`InputError` naming the file or argument, raised
    before the destination exists.
    """
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError(f"--fps: expected a frame rate > 0 frames/s, got {fps!r}")
    if um_per_px is not None and not (math.isfinite(um_per_px) and um_per_px > 0):
        raise InputError(f"--um-per-px: expected a pixel size > 0 µm, got {um_per_px!r}")
    if out is not None and not Path(out).parent.is_dir():
        raise InputError(f"{out}: its folder {Path(out).parent} does not exist")
    out = Path(out) if out is not None else default_out(source)
    if out.exists():
        raise InputError(f"{out}: already exists; expected a new run directory (--out)")
    recording = probe(source, fps, progress)
    notes = list(recording.notes)
    if um_per_px is None:
        if recording.um_per_px is None:
            raise InputError(
                f"--um-per-px: required, {recording.files[0]} gives no pixel size (no "
                "OME PhysicalSizeX); expected µm per pixel"
            )
        um_per_px = recording.um_per_px
        calibration = f"{recording.files[0].name}: OME PhysicalSizeX"
    else:
        calibration = "--um-per-px"
        if recording.um_per_px is not None and not math.isclose(
            um_per_px, recording.um_per_px, rel_tol=1e-3
        ):
            notes.append(
                f"--um-per-px {um_per_px:g} used; the OME metadata say {recording.um_per_px:g}"
            )
    raw_t = (
        recording.times_s
        if recording.times_s is not None
        else np.arange(recording.n_frames) / float(recording.fps)
    )
    pressures, pressure_source = recording.pressures, None
    if recording.pressures is not None:
        pressure_source = f"{recording.source}: VasoTracker 2 table"
    if pressure is not None:
        pressures, pressure_source = read_pressure_log(pressure), str(pressure)
        if recording.pressures is not None:
            notes.append("--pressure given: the VasoTracker table's pressures are not used")
    aligned = None
    if pressures is not None:
        aligned = align_pressures(pressures, raw_t, pressure_source)
        missing = int(np.isnan(aligned["Pavg"]).sum())
        if missing:
            notes.append(
                f"{pressure_source}: no pressure for {missing} frame(s) (outside its span)"
            )
    t0 = float(raw_t[0])
    t_s = raw_t - t0
    for note in notes:
        log.warning("%s", note)
    out.parent.mkdir(parents=True, exist_ok=True)  # runs/, for the default
    staging = out.parent / f".{out.name}.importing-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)  # a previous attempt of this process id
    try:
        _write_run(
            staging,
            recording,
            t_s,
            t0,
            aligned,
            um_per_px,
            calibration,
            pressure_source,
            notes,
            progress,
        )
        os.rename(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def _write_run(
    run_dir: Path,
    recording: Recording,
    t_s: np.ndarray,
    t0: float,
    aligned: pd.DataFrame | None,
    um_per_px: float,
    calibration: str,
    pressure_source: str | None,
    notes: list[str],
    progress: bool,
) -> None:
    n = recording.n_frames
    duration = float(t_s[-1])
    fps = (n - 1) / duration
    deep = recording.dtype == np.uint16
    camera = {
        "source": str(recording.source),
        "um_per_px": float(um_per_px),
        "fps": fps,
        "width_px": recording.width_px,
        "height_px": recording.height_px,
        "readout_latency_s": 0.0,  # frames and ticks carry the same recorded times
        "bit_depth": 16 if deep else 8,
        "storage": CAMERA_STACK if deep else "video segments (Y800)",
    }
    metadata = {
        "backend": IMPORT_BACKEND,
        "package_version": __version__,
        "protocol_file": None,
        # no protocol ran; what the report shows of one: a name and the camera
        "protocol": {
            "name": "import",
            "description": f"{recording.kind} recording from {recording.source.name}",
            "camera": {"enabled": True, "fps": fps, "um_per_px": float(um_per_px)},
        },
        "seed": None,
        "loop_rate_hz": fps,
        "stages": [{"index": 0, "name": "recording", "start_s": 0.0, "duration_s": duration}],
        "camera": camera,
        "import": {
            "source": str(recording.source.resolve()),
            "kind": recording.kind,
            "files": [str(p) for p in recording.files[:1]]
            + ([f"... {len(recording.files)} files"] if len(recording.files) > 1 else []),
            "frame_times": recording.time_source,
            "t0_s": t0,
            "calibration": calibration,
            "pressure": pressure_source,
            "events": len(recording.events),
            "notes": notes,
        },
    }
    protocol = f"# imported by elps-import from {recording.source}; no protocol ran\n"
    writer = RunWriter(run_dir, metadata, protocol, CONTROL_COLUMNS)
    try:
        written, top = _write_frames(recording, run_dir / "camera", fps, progress)
        if written != n:
            raise InputError(f"{recording.files[0]}: {written} frame(s) read, {n} expected")
        frames = writer.add_table("camera/frames", FRAME_COLUMNS, "frame times (imported)")
        nan = np.full(n, np.nan)
        p = (
            aligned
            if aligned is not None
            else pd.DataFrame(dict.fromkeys(("p1", "p2", "Pavg", "dP"), nan))
        )
        control = {c.name: nan for c in CONTROL_COLUMNS}
        control.update(
            t_host_s=t_s,
            t_device_s=t_s,
            tick=np.arange(n, dtype=float),
            stage=np.zeros(n),
            valve=np.zeros(n),
            flags=np.zeros(n),
            **{k: p[k].to_numpy() for k in ("p1", "p2", "Pavg", "dP")},
        )
        block = np.column_stack([control[c.name] for c in CONTROL_COLUMNS])
        for row in block:
            writer.control.append(row)
        index = np.arange(n, dtype=float)
        for row in np.column_stack([index, t_s, t_s, index]):
            frames.append(row)
        for mark in recording.events:
            extra = {"frame": mark["frame"]} if "frame" in mark else {}
            t = mark["t_s"] - t0
            tick = int(np.clip(np.searchsorted(t_s, t), 0, n - 1))
            writer.events.write(t, tick, "mark", mark["label"], **extra)
    except BaseException:
        writer.finish("aborted", "import failed")
        raise
    camera["max_level"] = top
    writer.metadata["camera"] = camera
    writer.finish(
        "completed", None, ticks=n, frames=n, dropped_frames=0, n_ticks=n, duration_s=duration
    )
