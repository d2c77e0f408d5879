"""The soak of benchmarks/bench_soak.py (an hour of a real-time link run through the
emulator): its trip count, and a 20 s soak through the same code (slow)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import benchmark


def _bench():
    return benchmark("bench_soak")


def test_a_trip_is_the_watchdog_ticks_th_consecutive_miss():
    """An N-tick watchdog trips at the N-th consecutive tick without a command: once in each
    streak of at least N consecutive missed ticks, however long."""
    trips = _bench().trips
    missed = np.r_[np.arange(10, 17), np.arange(30, 38), 40, 41, np.arange(50, 70)]
    # 10-16 is 7 ticks: no trip; 30-37 trips at 37, 50-69 at 57
    assert list(missed[trips(missed, 8)]) == [37, 57]
    assert list(missed[trips(missed, 2)]) == [11, 31, 41, 51]
    assert len(trips(missed, 7)) == 3 and len(trips(missed, 21)) == 0
    assert len(trips(np.zeros(0, int), 8)) == 0


@pytest.mark.slow
def test_a_short_soak_runs_processes_and_reports(tmp_path, capsys):
    """20 s through the soak's own code: the emulator and elps-acquire in real time (the
    device's watchdog let run, the trips counted from the samples, a 2 s sample timeout so
    that a loaded machine is counted, not stopped), memory sampled, the run processed."""
    argv = ["--duration-s", "20", "--sample-s", "2", "--rt-priority", "0"]
    argv += ["--device-watchdog-ticks", "255", "--timeout-s", "2", "--out", str(tmp_path)]
    assert _bench().main(argv) == 0
    out = capsys.readouterr().out
    assert "| control data recorded | 20 s of 20 s in 1 run(s) |" in out
    assert "| elps-process exit codes | 0 |" in out and "| statuses | completed |" in out
    row = next(line for line in out.splitlines() if line.startswith("| acquire RSS MB"))
    start, _, end = row.split("|")[2].split(",")[0].split(" / ")
    assert all(20 < float(mb) < 1000 for mb in (start, end))  # a Python process: ~100 MB
    assert (tmp_path / "run_0" / "processed").is_dir()
