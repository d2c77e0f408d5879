"""``elps-process`` refuses every bad argument in one line (exit code 2) before anything is
written, and says what a RUN_DIR that is not one is instead."""

from __future__ import annotations

import math

import pytest
import yaml
from command_runs import assert_refused, record_calls, run_cli, run_main
from conftest import small_protocol

from elps.cli import process_main
from elps.errors import InputError
from elps.processing.pipeline import process_run
from elps.processing.reader import read_run
from elps.reports import parallel


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A 3 s camera-less simulated run."""
    from elps.acquisition.session import acquire

    root = tmp_path_factory.mktemp("run")
    (root / "p.yaml").write_text(yaml.safe_dump(small_protocol()))
    return acquire(root / "p.yaml", root / "run", progress=False).run_dir


def test_a_negative_womersley_frequency_is_refused(run_dir):
    """Issue 10, item 3: ``elps-process RUN --womersley-hz -1`` was accepted, printed a
    numpy RuntimeWarning and left the Womersley number NaN."""
    ran = run_cli("process", str(run_dir), "--womersley-hz", "-1")
    assert_refused(
        ran,
        "elps-process",
        "argument --womersley-hz: expected a frequency in Hz, a finite number > 0, got '-1'",
    )
    assert ran.out == "" and not (run_dir / "processed").exists()


@pytest.mark.parametrize("frequency_hz", [-1.0, 0.0, math.nan, math.inf])
def test_process_run_refuses_a_womersley_frequency_that_is_not_positive(run_dir, frequency_hz):
    with pytest.raises(InputError, match="womersley_frequency_hz: expected a finite frequency > 0"):
        process_run(run_dir, womersley_frequency_hz=frequency_hz, progress=False)
    assert not (run_dir / "processed").exists()


def test_the_one_liner_after_a_failed_acquire_says_the_run_dir_is_empty(tmp_path):
    """Issue 10, item 6: ``elps-process "$(elps-acquire typo.yaml)"`` followed the acquire
    error with a misleading ``elps-process: .: not a run directory``."""
    ran = run_cli(shell='ELPS process "$(ELPS acquire typo.yaml)"', cwd=tmp_path)
    assert ran.code == 2 and "Traceback" not in ran.err
    assert ran.err.splitlines() == [
        "elps-acquire: typo.yaml: protocol file not found; expected a YAML file",
        "elps-process: argument RUN_DIR: expected a run directory, got an empty argument (an "
        "unset variable, or a command substitution that failed?)",
    ]
    assert list(tmp_path.iterdir()) == []


def test_a_protocol_file_given_as_run_dir_is_called_a_file(tmp_path):
    """Issue 10, item 6: ``elps-process empty.yaml`` said "no such directory"."""
    (tmp_path / "empty.yaml").write_text("")
    ran = run_cli("process", "empty.yaml", cwd=tmp_path)
    assert_refused(
        ran,
        "elps-process",
        "empty.yaml: is a file, not a run directory (to run a protocol, use elps-acquire)",
    )
    assert [p.name for p in tmp_path.iterdir()] == ["empty.yaml"]


def test_read_run_says_what_the_path_is_instead(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "p.yml").write_text("x")
    with pytest.raises(InputError, match=r"^run directory: an empty path .*failed\?\)"):
        read_run("")
    with pytest.raises(InputError, match=r"notes.txt: is a file, not a run directory$"):
        read_run(tmp_path / "notes.txt")
    with pytest.raises(InputError, match=r"p.yml: is a file, .* \(to run a protocol, use elps-"):
        read_run(tmp_path / "p.yml")
    with pytest.raises(InputError, match=r"none: not a run directory \(no such directory\)"):
        read_run(tmp_path / "none")


@pytest.fixture
def not_processed(monkeypatch):
    return record_calls(monkeypatch, parallel, "process_runs")


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        ([""], "argument RUN_DIR: expected a run directory, got an empty argument"),
        (["RUN", ""], "argument RUN_DIR: expected a run directory, got an empty argument"),
        ([], "the following arguments are required: RUN_DIR"),
        (["RUN", "--womersley-hz", "0"], "argument --womersley-hz: expected a frequency in Hz"),
        (["RUN", "--womersley-hz", "nan"], "a finite number > 0, got 'nan'"),
        (["RUN", "--womersley-hz", "1 Hz"], "a finite number > 0, got '1 Hz'"),
        (["RUN", "--window-s", "0"], "argument --window-s: expected a window length in s"),
        (["RUN", "--window-s", "-5"], "a finite number > 0, got '-5'"),
        (["RUN", "--window-s", "inf"], "a finite number > 0, got 'inf'"),
        (["RUN", "--window-s", ""], "a finite number > 0, got an empty argument"),
        (["RUN", "--diameter", "laser"], "argument --diameter: invalid choice: 'laser'"),
        (["RUN", "--scheduler", ""], "argument --scheduler: expected a Dask scheduler address"),
        (["RUN", "RUN", "--cohort-out", ""], "argument --cohort-out: expected a folder"),
        (["RUN", "RUN", "--cohort-out", "{tmp}/file.txt"], "file.txt is a file)"),
        (["RUN", "--seed", "1"], "unrecognized arguments: --seed 1"),
    ],
)
def test_every_bad_argument_is_one_line(not_processed, tmp_path, capsys, argv, said):
    (tmp_path / "file.txt").write_text("x")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert_refused(run_main(process_main, [*argv, "--quiet"], capsys), "elps-process", said)
    assert not not_processed


@pytest.mark.parametrize(
    ("name", "said"),
    [
        ("none", "none: not a run directory (no such directory)"),
        ("folder", "folder: not a run directory (no metadata.json)"),
        ("file.txt", "file.txt: is a file, not a run directory"),
    ],
)
def test_a_path_that_is_not_a_run_is_one_line(tmp_path, capsys, name, said):
    (tmp_path / "folder").mkdir()
    (tmp_path / "file.txt").write_text("x")
    ran = run_main(process_main, [str(tmp_path / name), "--quiet"], capsys)
    assert_refused(ran, "elps-process", said)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "folder"]


def test_a_scheduler_that_cannot_be_reached_is_one_line(run_dir, capsys):
    pytest.importorskip("distributed")
    ran = run_main(process_main, [str(run_dir), "--scheduler", "no-port", "--quiet"], capsys)
    assert_refused(ran, "elps-process", "--scheduler no-port: cannot connect")
    assert not (run_dir / "processed").exists()
