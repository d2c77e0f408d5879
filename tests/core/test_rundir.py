"""The run-directory format: tables, events, metadata, and runs cut short."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import small_protocol

import elps
from elps.acquisition.loop import CONTROL_COLUMNS
from elps.errors import InputError
from elps.rundir import Column, EventLog, TableWriter, read_events, read_metadata, read_table


def test_table_round_trip_with_units(tmp_path):
    t = TableWriter(tmp_path / "x", [Column("a", "s"), Column("b", "cmH2O")])
    rows = np.arange(12.0).reshape(6, 2)
    for r in rows:
        t.append(list(r))
    t.close()
    df, units = read_table(tmp_path / "x")
    np.testing.assert_array_equal(df.to_numpy(), rows)
    assert units == {"a": "s", "b": "cmH2O"}


def test_partial_last_record_is_dropped_with_a_warning(tmp_path, caplog):
    t = TableWriter(tmp_path / "x", [Column("a", "s"), Column("b", "1")])
    t.append([1.0, 2.0])
    t.append([3.0, 4.0])
    t.close()
    with open(tmp_path / "x.bin", "ab") as f:
        f.write(b"\x00" * 5)  # a record cut mid-write
    df, _ = read_table(tmp_path / "x")
    assert len(df) == 2
    assert "partial" in caplog.text


def test_wrong_record_width_is_refused(tmp_path):
    t = TableWriter(tmp_path / "x", [Column("a", "s"), Column("b", "1")])
    t.append([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="expected records of 2 values"):
        t.flush()


def test_events_partial_last_line_dropped_but_corrupt_middle_line_refused(tmp_path):
    log = EventLog(tmp_path / "events.jsonl")
    log.write(0.5, 80, "stage", "stage 0: a")
    log.close()
    with open(tmp_path / "events.jsonl", "a") as f:
        f.write('{"t_host_s": 1.0, "ti')
    assert [e["kind"] for e in read_events(tmp_path / "events.jsonl")] == ["stage"]
    with open(tmp_path / "events.jsonl", "a") as f:
        f.write('\n{"t_host_s": 2.0}\n')
    with pytest.raises(InputError, match="line 2"):
        read_events(tmp_path / "events.jsonl")


def test_not_a_run_directory(tmp_path):
    with pytest.raises(InputError, match="not a run directory"):
        read_metadata(tmp_path)
    (tmp_path / "metadata.json").write_text("{\n  bad")
    with pytest.raises(InputError, match="line 2"):
        read_metadata(tmp_path)


def test_open_run_has_streams_units_truth_and_frames(write_protocol, tmp_path):
    from elps.acquisition.session import acquire

    path = write_protocol(small_protocol(camera=True))
    run = acquire(path, tmp_path / "run", progress=False)
    ds = elps.open_run(run.run_dir)
    for name in ("dP", "Pavg", "dP_ref", "Pavg_ref", "u1", "u2", "x1", "x2", "p1", "p2", "valve"):
        assert name in ds and "units" in ds[name].attrs
    assert ds.dP.attrs["units"] == "cmH2O" and ds.x1.attrs["units"] == "mm"
    assert ds.time.attrs["units"] == "s"
    np.testing.assert_allclose(np.diff(ds.time.values).mean(), 1 / 160, rtol=1e-3)
    assert ds.sizes["time"] == 3 * 160
    assert ds.attrs["status"] == "completed"
    assert "true_Q_vessel" in ds and ds.true_Q_vessel.attrs["units"] == "uL/min"
    assert 85 <= ds.sizes["frame"] <= 91  # 3 s at 30 fps, a few dropped or at the edges
    assert np.all(np.diff(ds.frame_time.values) > 0)
    meta = elps.runs.run_metadata(ds)
    assert meta["protocol"]["name"] == "test" and meta["package_version"]
    assert (run.run_dir / "protocol.yaml").read_text() == path.read_text()


def wait_for_rows(proc, run_dir: Path, n_rows: int, timeout_s: float = 120.0) -> int:
    """Wait (generously: CI is slow) until the running acquisition has at least ``n_rows``
    control rows on disk; returns how many it has."""
    row_bytes = 8 * len(CONTROL_COLUMNS)
    deadline = time.monotonic() + timeout_s
    while (rows := (run_dir / "control.bin").stat().st_size // row_bytes) < n_rows:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    return rows


def test_killed_process_leaves_a_readable_run_with_every_row_it_flushed(
    write_protocol, start_realtime_run, tmp_path
):
    """Killed once 2 s of rows are on disk: the run opens with every row that was on disk
    at the kill. (How much a kill loses, at most a flush interval, depends on the machine's
    load: benchmarks/bench_faults.py measures it, tests/test_reliability.py checks it.)"""
    path = write_protocol(
        small_protocol({"name": "long", "duration_s": 60, "dP": 1, "Pavg": 3}, camera=True)
    )
    run_dir = tmp_path / "run"
    proc, _ = start_realtime_run(path, run_dir)
    rows_on_disk = wait_for_rows(proc, run_dir, 2 * 160)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ds = elps.open_run(run_dir)
    assert ds.attrs["status"] == "running"  # it never got to say otherwise
    assert rows_on_disk <= ds.sizes["time"] < 60 * 160
    assert ds.sizes["frame"] > 0
    assert "true_dP" in ds


def test_sigterm_aborts_with_a_reason_and_a_safe_state(
    write_protocol, start_realtime_run, tmp_path
):
    path = write_protocol(small_protocol({"name": "long", "duration_s": 60, "dP": 1, "Pavg": 3}))
    run_dir = tmp_path / "run"
    proc, _ = start_realtime_run(path, run_dir)
    wait_for_rows(proc, run_dir, 160)  # mid-run: a second of rows on disk
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 1
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert meta["status"] == "aborted" and "interrupted" in meta["reason"]
    kinds = [e["kind"] for e in read_events(run_dir / "events.jsonl")]
    assert kinds[-2:] == ["fault", "safe_state"]
    assert Path(proc.stdout.read().decode().strip()) == run_dir


def test_read_metadata_says_whether_the_folder_or_its_metadata_is_missing(tmp_path):
    with pytest.raises(InputError, match=r"nowhere: not a run directory \(no such directory\)"):
        read_metadata(tmp_path / "nowhere")
    with pytest.raises(InputError, match=r"not a run directory \(no metadata.json\)"):
        read_metadata(tmp_path)
