"""The run directory: what ``elps-acquire`` writes and every later stage reads.

Layout (format version 1; see docs/run_directory.md)::

    RUN_DIR/
      metadata.json          protocol, resolved configuration, backend, model, gains, package
                             version, start time (UTC), seed, status (running / completed /
                             aborted + reason), end time
      protocol.yaml          the protocol file exactly as given
      events.jsonl           one JSON object a line: stage changes, valve switches, interlock
                             trips, faults, operator marks (t_host_s, tick, kind, message, ...)
      control.bin/.json      one record per control tick (columns and units in the .json)
      truth.bin/.json        simulated runs only: the simulator's true values per tick
      camera/frames.bin/.json   one record per captured frame (index, camera and host time)
      camera/truth.bin/.json    simulated runs only: true diameters of every frame (dropped too)
      camera/video_0000.avi ... the video, in segments (elps.video)

Tables are little-endian float64 records appended as the run goes and flushed at least once
a second, so a killed process leaves a readable run that lacks at most its last second; a
partial last record is dropped on reading. Their ``.json`` sidecar lists the columns, units
and record size.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from elps.errors import InputError
from elps.files import read_json

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
FLUSH_INTERVAL_S = 0.5
PACINGS = ("realtime", "lockstep")
"""Values of the metadata's ``pacing`` (hardware runs): ``realtime``, the device ticks on its
own timer and the host clock follows the rig; ``lockstep``, the device (an emulator) ticks as
soon as the host has answered, so its clock is simulated time that the host clock does not
follow (processing then times the ticks by the device clock)."""


@dataclass(frozen=True)
class Column:
    """One column of a run table: name, unit and meaning."""

    name: str
    unit: str
    description: str = ""


def utc_now() -> str:
    """Current UTC time in ISO 8601."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON so that readers see either the old or the new file, never a partial one."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(data, indent=1, default=_json_default))
    except OSError as exc:  # a disk full: no partial file beside the old one; name the file
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    os.replace(tmp, path)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class TableWriter:
    """Append-only float64 table (``NAME.bin`` + ``NAME.json``), buffered in memory and
    flushed to the file at least every ``FLUSH_INTERVAL_S`` of wall time.

    ``transform``, when given, maps the (n, k) block of buffered records to the (n, columns)
    block that is written, so that derived columns are computed in bulk, not per record.
    """

    def __init__(
        self,
        path: Path,
        columns: Sequence[Column],
        description: str = "",
        transform: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self._transform = transform
        self._buffer: list[Sequence[float]] = []
        self._last_flush = time.monotonic()
        self.rows_written = 0
        self._error: OSError | None = None
        write_json_atomic(
            self.path.with_suffix(".json"),
            {
                "format": "little-endian float64 records, row-major",
                "record_bytes": 8 * len(self.columns),
                "description": description,
                "columns": [c.__dict__ for c in self.columns],
            },
        )
        self._file = open(self.path.with_suffix(".bin"), "ab")  # noqa: SIM115 (kept open)

    def append(self, row: Sequence[float]) -> None:
        """Append one record (a sequence of ``len(columns)`` numbers)."""
        self._buffer.append(row)
        if time.monotonic() - self._last_flush >= FLUSH_INTERVAL_S:
            self.flush()

    def flush(self) -> None:
        """Write buffered records to the file and hand them to the OS.

        A write the OS refuses (a disk full, a lost drive) raises an OSError naming the file,
        and the table takes no more records: a retry would append after a partial record.
        The file keeps what reached it; later calls raise the same error.
        """
        if self._error is not None:
            self._buffer.clear()
            raise self._error
        if self._buffer:
            block = np.asarray(self._buffer, dtype="<f8")
            if self._transform is not None:
                block = np.asarray(self._transform(block), dtype="<f8")
            if block.ndim != 2 or block.shape[1] != len(self.columns):
                raise ValueError(
                    f"{self.path.name}: expected records of {len(self.columns)} values, "
                    f"got an array of shape {block.shape}"
                )
            self._buffer.clear()
            try:
                self._file.write(block.tobytes())
                self._file.flush()
            except OSError as exc:
                self._error = OSError(exc.errno, exc.strerror, self._file.name)
                try:
                    self._file.close()
                except OSError:
                    pass  # the same failure again, on the bytes left in the file's buffer
                raise self._error from None
            self.rows_written += len(block)
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Flush and close the file."""
        if not self._file.closed:
            self.flush()
            self._file.close()


class EventLog:
    """``events.jsonl``: one JSON object a line, written through at once."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "a", buffering=1)  # noqa: SIM115 (kept open)

    def write(self, t_host_s: float, tick: int, kind: str, message: str, **fields: Any) -> None:
        """Record an event at host time ``t_host_s`` (s since the run's start) and tick."""
        rec = {"t_host_s": round(t_host_s, 6), "tick": tick, "kind": kind, "message": message}
        rec.update(fields)
        self._file.write(json.dumps(rec, default=_json_default) + "\n")

    def close(self) -> None:
        """Close the file."""
        self._file.close()


def read_table(path: str | Path) -> tuple[pd.DataFrame, dict[str, str]]:
    """Read a run table (``NAME.bin`` with its ``NAME.json``) into a DataFrame.

    Returns the table and a {column: unit} map. A partial last record (a run killed while
    writing) is dropped with a warning.
    """
    import pandas as pd  # ~0.2 s to import: writing a run does not need it

    path = Path(path)
    meta_path, bin_path = path.with_suffix(".json"), path.with_suffix(".bin")
    schema = read_json(meta_path, "table schema")
    columns = schema.get("columns") if isinstance(schema, dict) else None
    if (
        not isinstance(columns, list)
        or not columns
        or not all(isinstance(c, dict) and {"name", "unit"} <= c.keys() for c in columns)
    ):
        raise InputError(
            f"{meta_path}: expected a table schema, an object whose 'columns' lists "
            "{'name', 'unit', 'description'} objects"
        )
    names = [c["name"] for c in columns]
    raw = np.fromfile(bin_path, dtype="<u1") if bin_path.exists() else np.zeros(0, "<u1")
    n_rec = raw.size // (8 * len(names))
    if raw.size % (8 * len(names)):
        log.warning(
            "%s: dropped a partial last record (%d bytes)",
            bin_path,
            raw.size - n_rec * 8 * len(names),
        )
    data = raw[: n_rec * 8 * len(names)].view("<f8").reshape(n_rec, len(names))
    units = {c["name"]: c["unit"] for c in columns}
    return pd.DataFrame(data, columns=names), units


def read_events(path: str | Path) -> list[dict[str, Any]]:
    """Read ``events.jsonl``; a partial last line (killed run) is dropped with a warning."""
    path = Path(path)
    events: list[dict[str, Any]] = []
    if not path.exists():
        return events
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines):
                log.warning("%s: line %d: dropped a partial last event", path, i)
            else:
                raise InputError(f"{path}: line {i}: not a JSON event") from None
    return events


def read_metadata(run_dir: str | Path) -> dict[str, Any]:
    """Read ``metadata.json`` of a run directory."""
    path = Path(run_dir) / "metadata.json"
    if not path.exists():
        why = "no metadata.json" if Path(run_dir).is_dir() else "no such directory"
        raise InputError(f"{run_dir}: not a run directory ({why})")
    metadata = read_json(path, "run metadata")
    if not isinstance(metadata, dict):
        raise InputError(f"{path}: expected the run's metadata, a JSON object")
    return metadata


class RunWriter:
    """Creates a run directory and appends to it while a run goes on.

    ``metadata`` is written at once with status ``running``; ``finish`` rewrites it with the
    final status (``completed`` or ``aborted``), the reason and the end time.
    """

    def __init__(
        self,
        run_dir: str | Path,
        metadata: dict[str, Any],
        protocol_text: str,
        control_columns: Sequence[Column],
        truth_columns: Sequence[Column] = (),
        truth_transform: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        if (self.run_dir / "metadata.json").exists():
            raise InputError(f"{self.run_dir}: already holds a run; choose another --out")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._t0 = time.monotonic()
        self.metadata = dict(metadata)
        self.metadata.update(
            format_version=FORMAT_VERSION, start_utc=utc_now(), status="running", reason=None
        )
        (self.run_dir / "protocol.yaml").write_text(protocol_text)
        self.events = EventLog(self.run_dir / "events.jsonl")
        self.control = TableWriter(self.run_dir / "control", control_columns, "control stream")
        self.truth = (
            TableWriter(
                self.run_dir / "truth",
                truth_columns,
                "simulator ground truth per tick",
                transform=truth_transform,
            )
            if truth_columns
            else None
        )
        self._tables = [t for t in (self.control, self.truth) if t is not None]
        # last: a directory with metadata.json opens (a kill just before leaves no run)
        write_json_atomic(self.run_dir / "metadata.json", self.metadata)

    def add_table(self, name: str, columns: Sequence[Column], description: str) -> TableWriter:
        """Open another table (e.g. ``camera/frames``) flushed and closed with the run."""
        path = self.run_dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        table = TableWriter(path, columns, description)
        self._tables.append(table)
        return table

    def flush(self) -> None:
        """Flush every table."""
        for table in self._tables:
            table.flush()

    def update_metadata(self, **keys: Any) -> None:
        """Add ``keys`` to the metadata and rewrite it at once (atomically), for what is only
        known once the run is under way (the device's ``pacing``, from its handshake)."""
        self.metadata.update(keys)
        write_json_atomic(self.run_dir / "metadata.json", self.metadata)

    def finish(self, status: str, reason: str | None = None, **summary: Any) -> None:
        """Close the tables and record the final status, reason and summary figures.

        A table that cannot be written (a disk full) does not keep the others from closing
        or the status from being recorded; its error is raised after them."""
        errors: list[OSError] = []
        for table in self._tables:
            try:
                table.close()
            except OSError as exc:
                errors.append(exc)
        self.events.close()
        self.metadata.update(status=status, reason=reason, end_utc=utc_now(), **summary)
        write_json_atomic(self.run_dir / "metadata.json", self.metadata)
        if errors:
            raise errors[0]
