"""Runs processed one after the other: without dask.distributed several runs are (a warning
says so) and a cluster asked for by address is refused naming --scheduler; a progress bar
counts the runs from two runs on."""

from __future__ import annotations

import logging

import pytest

from elps.errors import InputError
from elps.reports import parallel


@pytest.fixture
def no_dask(monkeypatch):
    monkeypatch.setattr(parallel, "dask_available", lambda: False)


def test_a_cluster_address_is_refused_naming_the_option(no_dask, tmp_path):
    with pytest.raises(InputError, match="--scheduler tcp://127.0.0.1:8786: dask.distributed"):
        parallel.process_runs([tmp_path / "a", tmp_path / "b"], scheduler="tcp://127.0.0.1:8786")


def test_without_a_scheduler_the_runs_are_processed_serially(no_dask, tmp_path, caplog):
    runs = [tmp_path / "a", tmp_path / "b"]
    with caplog.at_level(logging.WARNING):
        outcomes = parallel.process_runs(runs, progress=False)
    assert "dask.distributed not installed: processing 2 runs serially" in caplog.text
    # one result per run, in order: neither exists, so each is the error naming it
    assert [type(o) for o in outcomes] == [InputError, InputError]
    assert [str(runs[0]) in str(outcomes[0]), str(runs[1]) in str(outcomes[1])] == [True, True]


@pytest.mark.parametrize(("n_runs", "bar"), [(1, False), (2, True)])
def test_a_progress_bar_counts_two_runs_or_more(tmp_path, capsys, n_runs, bar):
    runs = [tmp_path / f"run{k}" for k in range(n_runs)]
    outcomes = parallel.process_runs(runs, scheduler=parallel.SERIAL, progress=True)
    assert len(outcomes) == n_runs
    assert (f"{n_runs}/{n_runs}" in capsys.readouterr().err) == bar
