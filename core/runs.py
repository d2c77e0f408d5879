"""Reading a run directory into xarray (``elps.open_run``)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr

from elps.errors import InputError
from elps.rundir import read_events, read_metadata, read_table

log = logging.getLogger(__name__)


def _variables(
    table: pd.DataFrame,
    units: dict[str, str],
    dim: str,
    prefix: str = "",
    skip: tuple[str, ...] = (),
) -> dict[str, xr.Variable]:
    return {
        prefix + name: xr.Variable(dim, table[name].to_numpy(), attrs={"units": units[name]})
        for name in table.columns
        if name not in skip
    }


def open_run(path: str | Path) -> xr.Dataset:
    """Open a run directory as an xarray.Dataset.

    Dimension ``time`` holds the control stream, one row per tick: ``dP``, ``Pavg``,
    ``dP_ref``, ``Pavg_ref``, ``u1``, ``u2``, ``x1``, ``x2``, ``p1``, ``p2``, ``valve`` and the
    rest of docs/run_directory.md; simulated runs add the ground truth as ``true_*``
    variables. Its coordinate ``time`` is the host time in s since the run's start, except for
    a lockstep rehearsal (attr ``pacing``), whose host clock did not follow the device: there
    it is the device time since the first tick, and the host times are the variable
    ``t_host_s``. Dimension ``frame`` holds the camera frames: ``frame_time`` (host time, s),
    ``frame_camera_time`` and ``frame_index`` (frame counter; its gaps are dropped frames).
    Every variable has ``units`` in its attrs. The dataset's attrs carry the run's status,
    reason, backend, seed, ``pacing`` (``lockstep``, ``realtime``, or "" for simulated runs),
    the run directory, and the full ``metadata`` and ``events`` as JSON strings. A run still
    being written, or killed, opens with what reached the disk.
    """
    run_dir = Path(path)
    meta = read_metadata(run_dir)
    control, units = read_table(run_dir / "control")
    n = len(control)
    data = _variables(control, units, "time", skip=("t_host_s",))
    if (run_dir / "truth.json").exists():
        truth, t_units = read_table(run_dir / "truth")
        m = min(n, len(truth))
        if m < n:
            log.warning("%s: truth table shorter than the control stream", run_dir)
        truth = truth.iloc[:m].reindex(range(n))
        data.update(_variables(truth, t_units, "time", prefix="true_"))
    if meta.get("pacing") == "lockstep" and n:
        # The host clock of a lockstep rehearsal did not follow the device: the device's
        # clock is the run's, and the host times stay beside it.
        data["t_host_s"] = xr.Variable("time", control["t_host_s"].to_numpy(), {"units": "s"})
        device = control["t_device_s"].to_numpy()
        time = xr.Variable("time", device - device[0], {"units": "s"})
        time.attrs["long_name"] = "device time since the first tick (lockstep run)"
    else:
        time = xr.Variable("time", control["t_host_s"].to_numpy(), {"units": "s"})
        time.attrs["long_name"] = "host time since start"
    coords: dict[str, xr.Variable] = {"time": time}
    frames_path = run_dir / "camera" / "frames"
    if frames_path.with_suffix(".json").exists():
        frames, f_units = read_table(frames_path)
        coords["frame_time"] = xr.Variable(
            "frame", frames["t_host_s"].to_numpy(), attrs={"units": "s"}
        )
        coords["frame_index"] = xr.Variable(
            "frame", frames["frame_index"].to_numpy().astype(np.int64), attrs={"units": "1"}
        )
        data["frame_camera_time"] = xr.Variable(
            "frame", frames["t_camera_s"].to_numpy(), attrs={"units": f_units["t_camera_s"]}
        )
        data["frame_video_index"] = xr.Variable(
            "frame", frames["video_index"].to_numpy().astype(np.int64), attrs={"units": "1"}
        )
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(
        run_dir=str(run_dir.resolve()),
        status=str(meta.get("status")),
        reason=str(meta.get("reason") or ""),
        backend=str(meta.get("backend")),
        pacing=str(meta.get("pacing") or ""),
        seed=int(meta.get("seed", 0)),
        loop_rate_hz=float(meta.get("loop_rate_hz", np.nan)),
        metadata=json.dumps(meta),
        events=json.dumps(read_events(run_dir / "events.jsonl")),
    )
    if meta.get("status") == "running":
        log.warning(
            "%s: run has no final status (still running, or the process was killed)", run_dir
        )
    return ds


def run_metadata(ds: xr.Dataset) -> dict:
    """The metadata dict of a dataset from ``open_run``."""
    try:
        return json.loads(ds.attrs["metadata"])
    except KeyError:
        raise InputError("dataset has no run metadata (not from elps.open_run)") from None
