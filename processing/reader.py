"""Reading a run directory for processing: complete, aborted, killed and truncated runs.

:func:`read_run` returns the run's tables as pandas DataFrames (columns and units of
docs/run_directory.md), cut to what can be trusted:

- a **complete** run (status ``completed``) is read as it is;
- an **aborted** run (``aborted``: interlock, interrupt, error) ends at the abort, in the
  program's hands, so its records are complete up to there and read as they are;
- a **killed** run (status still ``running``: the process died, or it is still being
  written) lacks up to its last flush; its last ``drop_last_s`` (1 s) of host time, which
  may be partial in some tables and not in others, is dropped from every table, with a
  warning;
- **truncated** tables (a partial last record, tables cut at different ticks, frames whose
  video frame is not on disk) are cut to their common part, with a warning;
- a **lockstep** run (``pacing: lockstep``: a rehearsal through an emulator that ticked as
  soon as the host answered) has a device clock that the host clock did not follow, so its
  host-stamped camera frames cannot be placed on the ticks: they are ignored, with a warning
  (its ticks are timed by the device clock, :func:`elps.processing.sync.device_clock`).

What cannot be read raises :class:`elps.errors.InputError` naming the file and what was
expected: a path that is not a run directory, a missing or unreadable control table, a
control table without the columns processing needs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from elps import video
from elps.errors import InputError
from elps.frames import CAMERA_STACK, frame_count
from elps.rundir import FORMAT_VERSION, PACINGS, read_events, read_metadata, read_table

log = logging.getLogger(__name__)

CONTROL_REQUIRED = (
    "t_host_s",
    "t_device_s",
    "tick",
    "stage",
    "dP",
    "Pavg",
    "x1",
    "x2",
    "p1",
    "p2",
    "valve",
)
"""Control-stream columns processing needs."""

IMPORT_BACKEND = "import"
"""``backend`` of a run written by ``elps-import`` (a recording from another rig): its control
stream has the frames' times and, where a pressure log was given, the pressures; the columns
it has no data for (positions, references, often pressures) are NaN, not missing."""

IMPORT_FINITE = ("t_host_s", "t_device_s", "tick", "stage", "valve")
"""Control-stream columns that must be finite in an imported run."""

FRAMES_REQUIRED = ("frame_index", "t_camera_s", "t_host_s", "video_index")
"""camera/frames columns processing needs."""

KILLED_DROP_S = 1.0
"""Host seconds dropped from the end of a killed run (its last, possibly partial, flush)."""


@dataclass(frozen=True)
class RunData:
    """One run directory's tables, ready for processing.

    ``control``: one row per tick (docs/run_directory.md), index 0..n-1. ``truth``: the
    simulator's truth per tick, row for row with ``control`` (None for hardware runs).
    ``frames``: one row per camera frame that is readable from the video (None without a
    camera). ``frame_truth``: true diameters per exposure, dropped frames included (sim).
    ``units``: {table name: {column: unit}}. ``camera_dir``: the folder of video segments
    (None without video). ``n_video_frames``: complete frames on disk. ``status``:
    ``completed``, ``aborted`` or ``running`` (killed or still being written).
    ``dropped_s``: host seconds dropped from the end of a killed run. ``notes``: the
    warnings issued while reading, for the processed outputs.
    """

    run_dir: Path
    metadata: dict[str, Any]
    status: str
    control: pd.DataFrame
    truth: pd.DataFrame | None
    frames: pd.DataFrame | None
    frame_truth: pd.DataFrame | None
    events: list[dict[str, Any]]
    units: dict[str, dict[str, str]]
    camera_dir: Path | None
    n_video_frames: int
    dropped_s: float = 0.0
    notes: tuple[str, ...] = field(default=())

    @property
    def pacing(self) -> str | None:
        """How the device ticked (``elps.rundir.PACINGS``): ``realtime`` or ``lockstep``;
        None for simulated runs and hardware runs recorded before the pacing was."""
        return self.metadata.get("pacing")

    @property
    def is_simulated(self) -> bool:
        """True when the run carries the simulator's ground truth."""
        return self.truth is not None

    @property
    def stage_names(self) -> list[str]:
        """Stage names by stage index (from the metadata; ``stage N`` where it has none)."""
        names = {int(s["index"]): str(s["name"]) for s in self.metadata.get("stages", [])}
        n = int(self.control["stage"].max()) + 1 if len(self.control) else 0
        return [names.get(i, f"stage {i}") for i in range(max(n, len(names)))]

    @property
    def protocol(self) -> dict[str, Any]:
        """The fully resolved protocol of the metadata (empty if it has none)."""
        return dict(self.metadata.get("protocol") or {})

    @property
    def video_source(self) -> Path | None:
        """What the tracker reads: the camera folder's one multi-page TIFF
        (:data:`elps.frames.CAMERA_STACK`, frames of more than 8 bits) when it has one, else
        the folder of video segments; None without video."""
        if self.camera_dir is None:
            return None
        stack = self.camera_dir / CAMERA_STACK
        return stack if stack.is_file() else self.camera_dir

    @property
    def um_per_px(self) -> float | None:
        """Camera calibration, µm per pixel (None without camera settings)."""
        camera = self.metadata.get("camera") or {}
        value = camera.get("um_per_px")
        return None if value is None else float(value)


def _check_columns(table: pd.DataFrame, required: tuple[str, ...], path: Path) -> None:
    missing = [c for c in required if c not in table.columns]
    if missing:
        raise InputError(
            f"{path}: missing column(s) {', '.join(missing)}; expected the columns of "
            "docs/run_directory.md"
        )


def _finite_rows(
    table: pd.DataFrame, columns: tuple[str, ...], path: Path, notes: list[str]
) -> pd.DataFrame:
    good = np.isfinite(table[list(columns)].to_numpy()).all(axis=1)
    if not good.all():
        _note(notes, f"{path}: dropped {int((~good).sum())} record(s) with non-finite values")
        table = table[good].reset_index(drop=True)
    return table


def _note(notes: list[str], message: str) -> None:
    log.warning("%s", message)
    notes.append(message)


def _optional_table(path: Path, notes: list[str]) -> tuple[pd.DataFrame, dict[str, str]] | None:
    if not path.with_suffix(".json").exists():
        return None
    try:
        return read_table(path)
    except InputError as exc:
        _note(notes, f"{exc}; table ignored")
        return None


def _read_control(
    run_dir: Path, notes: list[str], finite: tuple[str, ...] = CONTROL_REQUIRED
) -> tuple[pd.DataFrame, dict[str, str]]:
    path = run_dir / "control"
    if not path.with_suffix(".json").exists():
        raise InputError(
            f"{path.with_suffix('.json')}: control table missing; expected control.json "
            "and control.bin (docs/run_directory.md)"
        )
    control, units = read_table(path)
    _check_columns(control, CONTROL_REQUIRED, path.with_suffix(".json"))
    control = _finite_rows(control, finite, path.with_suffix(".bin"), notes)
    if len(control) < 2:
        raise InputError(
            f"{path.with_suffix('.bin')}: {len(control)} control record(s); expected at least 2"
        )
    ticks = control["tick"].to_numpy()
    if np.any(np.diff(ticks) <= 0) or np.any(np.diff(control["t_host_s"].to_numpy()) <= 0):
        raise InputError(
            f"{path.with_suffix('.bin')}: tick and t_host_s must increase from record to record"
        )
    gaps = int(np.sum(np.diff(ticks) != 1))
    if gaps:
        _note(notes, f"{path.with_suffix('.bin')}: {gaps} gap(s) in the tick counter")
    return control, units


def _read_camera(
    run_dir: Path, notes: list[str]
) -> tuple[pd.DataFrame | None, pd.DataFrame | None, dict[str, dict[str, str]], Path | None, int]:
    camera = run_dir / "camera"
    units: dict[str, dict[str, str]] = {}
    frames = frame_truth = None
    camera_dir = None
    n_video = 0
    if (camera / CAMERA_STACK).is_file():
        camera_dir = camera
        n_video = frame_count(camera / CAMERA_STACK)
    elif camera.is_dir() and any(camera.glob("video_*.avi")):
        camera_dir = camera
        n_video = video.count_frames(camera)
    table = _optional_table(camera / "frames", notes)
    if table is not None:
        frames, units["frames"] = table
        _check_columns(frames, FRAMES_REQUIRED, camera / "frames.json")
        frames = _finite_rows(frames, FRAMES_REQUIRED, camera / "frames.bin", notes)
        if camera_dir is None:
            _note(notes, f"{camera}: frame times but no video; frames ignored")
            frames = None
        else:
            on_disk = frames["video_index"].to_numpy() < n_video
            if not on_disk.all():
                _note(
                    notes,
                    f"{camera}: {int((~on_disk).sum())} frame(s) logged but not (completely) "
                    "in the video on disk; dropped",
                )
                frames = frames[on_disk].reset_index(drop=True)
    elif camera_dir is not None:
        _note(notes, f"{camera}: video but no frames table (camera/frames.json); video ignored")
        camera_dir, n_video = None, 0
    table = _optional_table(camera / "truth", notes)
    if table is not None:
        frame_truth, units["frame_truth"] = table
    return frames, frame_truth, units, camera_dir, n_video


def locate_run(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The run directory at ``path`` and its metadata, or an :class:`InputError` that says
    what ``path`` is instead (empty, a file, nothing, a directory without metadata.json)."""
    if str(path) == "":  # Path("") would be the current directory
        raise InputError(
            "run directory: an empty path (an unset variable, or a command substitution that "
            "failed?); expected a run directory"
        )
    run_dir = Path(path)
    if run_dir.is_file():
        protocol = run_dir.suffix in (".yaml", ".yml")
        hint = " (to run a protocol, use elps-acquire)" if protocol else ""
        raise InputError(f"{run_dir}: is a file, not a run directory{hint}")
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: not a run directory (no such directory)")
    return run_dir, read_metadata(run_dir)


def read_run(path: str | Path, *, drop_last_s: float = KILLED_DROP_S) -> RunData:
    """Read the run directory at ``path`` for processing (module docstring).

    ``drop_last_s``: host seconds cut from the end of a killed run (status ``running``).
    Raises :class:`InputError` when ``path`` is not a run directory or its control stream
    cannot be read; warns (and records a note) for everything that is cut or ignored.
    """
    run_dir, meta = locate_run(path)
    version = meta.get("format_version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise InputError(
            f"{run_dir / 'metadata.json'}: format_version {version}; expected {FORMAT_VERSION}"
        )
    status = str(meta.get("status", "running"))
    pacing = meta.get("pacing")
    if pacing not in (None, *PACINGS):
        raise InputError(
            f"{run_dir / 'metadata.json'}: pacing {pacing!r}; expected one of {', '.join(PACINGS)}"
        )
    notes: list[str] = []
    imported = meta.get("backend") == IMPORT_BACKEND
    control, control_units = _read_control(
        run_dir, notes, IMPORT_FINITE if imported else CONTROL_REQUIRED
    )
    units = {"control": control_units}
    truth = None
    table = _optional_table(run_dir / "truth", notes)
    if table is not None:
        truth, units["truth"] = table
        n = min(len(control), len(truth))
        if len(truth) != len(control):
            _note(
                notes,
                f"{run_dir}: truth has {len(truth)} records, control {len(control)}; "
                f"both cut to {n}",
            )
            control, truth = control.iloc[:n], truth.iloc[:n]
    if pacing == "lockstep":
        notes.append(
            "lockstep run (a rehearsal whose device ticked as fast as the host answered): "
            "times are the device clock's"
        )
        log.info("%s: %s", run_dir, notes[-1])
    frames, frame_truth, camera_units, camera_dir, n_video = _read_camera(run_dir, notes)
    if pacing == "lockstep" and frames is not None:
        _note(
            notes,
            f"{run_dir}: lockstep run (the device ticked as fast as the host answered): the "
            "camera's host-stamped frames cannot be placed on the device clock; video ignored "
            "(rehearse with elps-emulate --realtime to record video that lines up)",
        )
        frames = frame_truth = camera_dir = None
        n_video, camera_units = 0, {}
    units.update(camera_units)
    dropped_s = 0.0
    if status == "running":
        ends = [control["t_host_s"].iloc[-1]]
        if frames is not None and len(frames):
            ends.append(frames["t_host_s"].iloc[-1])
        t_end = min(ends) - drop_last_s
        keep = control["t_host_s"].to_numpy() <= t_end
        if keep.sum() < 2:
            raise InputError(
                f"{run_dir}: killed run (status 'running') with less than {drop_last_s} s "
                "of records; nothing to process"
            )
        dropped_s = float(control["t_host_s"].iloc[-1] - control["t_host_s"][keep].iloc[-1])
        n_frames_cut = 0
        if frames is not None:
            frame_keep = frames["t_host_s"].to_numpy() <= t_end
            n_frames_cut = int((~frame_keep).sum())
            frames = frames[frame_keep].reset_index(drop=True)
        _note(
            notes,
            f"{run_dir}: run has no final status (killed, or still being written); dropped "
            f"its last {drop_last_s:g} s: {int((~keep).sum())} tick(s), {n_frames_cut} frame(s)",
        )
        control = control[keep]
        if truth is not None:
            truth = truth.iloc[: len(control)]
    elif status == "aborted":
        log.info("%s: run aborted (%s); processing what it recorded", run_dir, meta.get("reason"))
    if frames is not None and frame_truth is not None and len(frames):
        frame_truth = frame_truth[
            frame_truth["frame_index"].to_numpy() <= frames["frame_index"].iloc[-1]
        ].reset_index(drop=True)
    return RunData(
        run_dir=run_dir,
        metadata=meta,
        status=status,
        control=control.reset_index(drop=True),
        truth=None if truth is None else truth.reset_index(drop=True),
        frames=frames,
        frame_truth=frame_truth,
        events=read_events(run_dir / "events.jsonl"),
        units=units,
        camera_dir=camera_dir,
        n_video_frames=n_video,
        dropped_s=dropped_s,
        notes=tuple(notes),
    )
