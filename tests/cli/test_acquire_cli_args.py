"""``elps-acquire`` refuses every bad argument in one line (exit code 2) before anything is
written: no run directory, no traceback."""

from __future__ import annotations

import pytest
from command_runs import assert_refused, record_calls, run_cli, run_main
from conftest import small_protocol

from elps.acquisition import session
from elps.acquisition.session import SerialOptions, acquire
from elps.cli import acquire_main
from elps.errors import InputError


def test_a_negative_seed_is_one_line_not_a_traceback(tmp_path):
    """Issue 10, item 2: ``elps-acquire PROTOCOL --seed -1`` ended in 18 lines of traceback
    (numpy's ``ValueError: expected non-negative integer``)."""
    ran = run_cli("acquire", "quickstart", "--seed", "-1", cwd=tmp_path)
    assert_refused(
        ran, "elps-acquire", "argument --seed: expected a non-negative integer, got '-1'"
    )
    assert ran.out == "" and list(tmp_path.iterdir()) == []  # no runs/


def test_a_port_that_does_not_open_leaves_no_run_directory(tmp_path):
    """Issue 10, item 7: ``--backend link --port /dev/pts/99`` created and printed an
    aborted run directory, and said ``[Errno 2]`` twice."""
    ran = run_cli(
        "acquire",
        "quickstart",
        "--backend",
        "link",
        "--port",
        "/dev/pts/99",
        "--out",
        "DIR",
        cwd=tmp_path,
    )
    line = assert_refused(
        ran,
        "elps-acquire",
        "--port /dev/pts/99: cannot open the serial device: [Errno 2] No such file or directory",
    )
    assert line.count("Errno") == 1
    assert ran.out == "" and not (tmp_path / "DIR").exists()


def test_the_library_refuses_a_negative_seed_and_a_port_that_does_not_open(
    write_protocol, tmp_path
):
    path = write_protocol(small_protocol(backend="link", port=str(tmp_path / "ttyACM7")))
    with pytest.raises(InputError, match=r"seed: expected a non-negative integer, got -1"):
        acquire(path, tmp_path / "a", seed=-1, progress=False)
    with pytest.raises(InputError, match=r"protocol.yaml: port .*ttyACM7: cannot open"):
        acquire(path, tmp_path / "b", progress=False)  # the protocol's port
    (tmp_path / "ttyS9").write_text("")  # a file that is not a serial device
    with pytest.raises(InputError, match=r"--port .*ttyS9: cannot open the serial device"):
        acquire(path, tmp_path / "c", serial_options=SerialOptions(port=str(tmp_path / "ttyS9")))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["protocol.yaml", "ttyS9"]


@pytest.fixture
def not_run(monkeypatch):
    return record_calls(monkeypatch, session, "acquire")


@pytest.fixture
def files(tmp_path):
    (tmp_path / "folder").mkdir()
    (tmp_path / "file.txt").write_text("x")
    return tmp_path


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--seed", "-1"], "argument --seed: expected a non-negative integer, got '-1'"),
        (["--seed", "2.5"], "argument --seed: expected a non-negative integer, got '2.5'"),
        (["--seed", "one"], "argument --seed: expected a non-negative integer, got 'one'"),
        (["--seed", ""], "argument --seed: expected a non-negative integer, got an empty"),
        (["--timeout-s", "0"], "argument --timeout-s: expected a time in s, a finite number > 0"),
        (["--timeout-s", "-0.2"], "argument --timeout-s: expected a time in s"),
        (["--timeout-s", "nan"], "argument --timeout-s: expected a time in s"),
        (["--timeout-s", "inf"], "argument --timeout-s: expected a time in s"),
        (["--reset-wait-s", "-7"], "argument --reset-wait-s: expected a time in s, a finite"),
        (["--reset-wait-s", "NaN"], "argument --reset-wait-s: expected a time in s"),
        (["--out", ""], "argument --out: expected a run directory to create, got an empty"),
        (["--out", "{tmp}/file.txt"], "argument --out: expected a run directory to create"),
        (["--out", "{tmp}/file.txt/run"], "file.txt is a file)"),
        (["--port", ""], "argument --port: expected a serial device, got an empty argument"),
        (["--backend", "usb"], "argument --backend: invalid choice: 'usb'"),
        (["--uno32-mode", "x"], "argument --uno32-mode: invalid choice: 'x'"),
        (["--rt-priority", "-1"], "argument --rt-priority: expected an integer 1..99"),
        (["--rt-priority", "5"], "argument --rt-priority: expected the link backend"),
        (["--quiet", "--colour"], "unrecognized arguments: --colour"),
    ],
)
def test_every_bad_argument_is_one_line(not_run, files, capsys, argv, said):
    argv = ["quickstart", *(a.replace("{tmp}", str(files)) for a in argv)]
    assert_refused(run_main(acquire_main, argv, capsys), "elps-acquire", said)
    assert not not_run and sorted(p.name for p in files.iterdir()) == ["file.txt", "folder"]


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        ([""], "argument PROTOCOL: expected a protocol YAML file or a shipped protocol's name"),
        ([], "the following arguments are required: PROTOCOL"),
        (["{tmp}/none.yaml"], "none.yaml: protocol file not found"),
        (["{tmp}/folder"], "folder: cannot read the protocol file"),
        (["{tmp}/file.txt"], "file.txt: line 1: (top level)"),
        (["quickstart", "--backend", "link"], "--port: the link backend needs a serial port"),
        (["quickstart", "--backend", "uno32", "--port", "{tmp}/ttyUSB9"], "cannot open the"),
        (["quickstart", "--backend", "link", "--port", "{tmp}/folder"], "[Errno 21] Is a dir"),
    ],
)
def test_bad_protocols_and_ports_are_one_line(files, capsys, argv, said):
    argv = [*(a.replace("{tmp}", str(files)) for a in argv), "--out", str(files / "run")]
    assert_refused(run_main(acquire_main, argv, capsys), "elps-acquire", said)
    assert sorted(p.name for p in files.iterdir()) == ["file.txt", "folder"]
