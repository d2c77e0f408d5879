"""Reliability: what a run keeps when its disk fills up, and a few trials of each fault kind
of benchmarks/bench_faults.py (kill -9 at random moments, SIGTERM/SIGINT, a full disk, a
pulled serial cable, a camera that stalls or is lost), each checked as the benchmark checks
it (docs/reliability.md)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest
from conftest import benchmark

from elps.rundir import Column, RunWriter, TableWriter, read_metadata, read_table

COLUMNS = [Column("t", "s"), Column("v", "1")]


def _bench():
    return benchmark("bench_faults")


def _full_disk(path: Path) -> None:
    """Make ``path`` a file that refuses every write with ENOSPC, as on a full disk."""
    path.symlink_to("/dev/full")


needs_dev_full = pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")


@needs_dev_full
def test_a_refused_table_write_names_the_file_and_takes_no_more_records(tmp_path):
    _full_disk(tmp_path / "x.bin")
    table = TableWriter(tmp_path / "x", COLUMNS)
    table.append([1.0, 2.0])
    with pytest.raises(OSError, match=r"No space left on device: .*x\.bin"):
        table.flush()
    # no retry that would write records after a partial one: the same error, every time
    table.append([3.0, 4.0])
    with pytest.raises(OSError, match=r"x\.bin"):
        table.flush()
    assert table.rows_written == 0
    table.close()  # already closed by the failure: nothing more to do


@needs_dev_full
def test_finish_records_the_status_even_when_a_table_cannot_be_written(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    _full_disk(run_dir / "truth.bin")
    writer = RunWriter(run_dir, {"n_ticks": 2}, "stages: []\n", COLUMNS, COLUMNS)
    writer.control.append([0.0, 1.0])
    writer.truth.append([0.0, 1.0])
    with pytest.raises(OSError, match=r"truth\.bin"):
        writer.finish("aborted", "error: disk full")
    meta = read_metadata(run_dir)
    assert meta["status"] == "aborted" and meta["reason"] == "error: disk full"
    control, _ = read_table(run_dir / "control")
    np.testing.assert_array_equal(control.to_numpy(), [[0.0, 1.0]])


@needs_dev_full
def test_a_metadata_write_on_a_full_disk_names_the_file_and_leaves_no_partial_file(tmp_path):
    from elps.rundir import write_json_atomic

    _full_disk(tmp_path / "metadata.json.tmp")
    with pytest.raises(OSError, match=r"metadata\.json"):
        write_json_atomic(tmp_path / "metadata.json", {"status": "running"})
    assert not (tmp_path / "metadata.json.tmp").exists()
    assert not (tmp_path / "metadata.json").exists()


def test_metadata_is_written_last_so_a_run_dir_that_has_it_opens(tmp_path, monkeypatch):
    """Found by a kill trial (at the moment metadata.json appeared): a directory with
    metadata.json but no control table did not open. The writer now creates every table
    before metadata.json, so a kill just before it leaves no run at all."""
    import elps.rundir

    present = {}
    write = elps.rundir.write_json_atomic

    def spy(path, data):
        if path.name == "metadata.json":
            present.update({p.name: p.exists() for p in path.parent.glob("*")})
        write(path, data)

    monkeypatch.setattr(elps.rundir, "write_json_atomic", spy)
    RunWriter(tmp_path / "run", {"n_ticks": 2}, "stages: []\n", COLUMNS, COLUMNS)
    assert {"control.json", "control.bin", "truth.json", "events.jsonl"} <= set(present)


# --- trials (benchmarks/bench_faults.py, a few each) --------------------------------------


def _assert_ok(trial) -> None:
    assert not trial.not_run, trial.not_run  # a trial the harness could not make proves nothing
    assert not trial.failures, (trial.kind, trial.backend, trial.moment, trial.failures)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("backend", "moment", "seed"),
    [
        ("sim", "mid-stage", 1),
        ("sim", "stage-boundary", 2),
        ("sim", "segment", 3),
        ("sim", "metadata", 4),
        ("link", "mid-stage", 5),
        ("link", "stage-boundary", 6),
    ],
)
def test_kill_9_leaves_a_readable_processable_run_short_of_at_most_a_second(
    tmp_path, backend, moment, seed
):
    bench = _bench()
    trial = bench.kill_trial(backend, moment, np.random.default_rng(seed), tmp_path)
    _assert_ok(trial)
    assert trial.lost_s <= bench.MAX_LOST_S


@pytest.mark.slow
@pytest.mark.parametrize(("backend", "signum"), [("sim", signal.SIGTERM), ("link", signal.SIGINT)])
def test_sigterm_and_sigint_end_interrupted_safe_and_flushed(tmp_path, backend, signum):
    trial = _bench().signal_trial(backend, signum, np.random.default_rng(7), tmp_path)
    _assert_ok(trial)


@pytest.mark.slow
def test_sigint_interrupts_a_run_started_with_sigint_ignored(tmp_path):
    # found by the benchmark run as a background job: a shell starts one with SIGINT
    # ignored, which its elps-acquire inherited, and kill -INT let the run go on to the end
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        trial = _bench().signal_trial("sim", signal.SIGINT, np.random.default_rng(10), tmp_path)
    finally:
        signal.signal(signal.SIGINT, previous)
    _assert_ok(trial)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sim", "link"])
def test_a_full_disk_stops_safe_within_two_ticks_with_one_line_and_exit_1(tmp_path, backend):
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    trial = _bench().disk_full_trial(backend, np.random.default_rng(8), tmp_path)
    if trial.note.startswith("skipped"):
        pytest.skip(trial.note)
    _assert_ok(trial)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["link", "uno32"])
def test_a_pulled_cable_mid_run_is_safe_and_recorded(tmp_path, backend):
    trial = _bench().device_trial(backend, np.random.default_rng(9), tmp_path)
    _assert_ok(trial)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("fault", "seed"), [("stall", 11), ("hang", 12), ("end", 13), ("fail", 14)]
)
def test_a_camera_stall_or_loss_mid_run_is_recorded_live_and_marked_by_processing(
    tmp_path, fault, seed
):
    """Control goes on (every tick), the stall or loss is an event written during the run
    within a bound of the last frame, processing lists the gap and the report warns of it."""
    trial = _bench().camera_trial(fault, np.random.default_rng(seed), tmp_path)
    _assert_ok(trial)
    assert trial.note != "the run ended before the fault"
