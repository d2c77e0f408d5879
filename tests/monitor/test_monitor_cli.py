"""The live console's command-line side: ``elps-acquire --monitor`` refuses a bad address in
one line before anything runs or is written; ``elps-monitor`` refuses what is not a run."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import small_protocol

from elps.cli.acquire import acquire_main
from elps.cli.monitor import bind_address, monitor_main


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("8000", ("127.0.0.1", 8000)),
        ("0", ("127.0.0.1", 0)),
        ("0.0.0.0:8080", ("0.0.0.0", 8080)),
        ("localhost:0", ("localhost", 0)),
        ("[::1]:9000", ("::1", 9000)),
    ],
)
def test_the_address_is_an_optional_host_and_a_port(text, expected):
    assert bind_address(text) == expected


@pytest.mark.parametrize("text", ["", "http", "127.0.0.1:", "1:2:3", "70000", "host:-1"])
def test_a_bad_address_says_what_was_expected(text):
    with pytest.raises(argparse.ArgumentTypeError, match=r"expected \[HOST:\]PORT"):
        bind_address(text)


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_without_the_extra_the_command_names_it(write_protocol, tmp_path, capsys, monkeypatch):
    import elps.monitor

    monkeypatch.setattr(elps.monitor, "missing_dependencies", lambda: "needs starlette: "
                        'install them with pip install "elps[monitor]"')  # fmt: skip
    path = write_protocol(small_protocol())
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        acquire_main([str(path), "--out", str(out), "--monitor", "0"])
    assert stop.value.code == 2
    assert 'pip install "elps[monitor]"' in _one_line(capsys)
    assert not out.exists()


def test_a_port_in_use_is_refused_before_anything_runs(write_protocol, tmp_path, capsys):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    out = tmp_path / "run"
    try:
        code = acquire_main(
            [str(write_protocol(small_protocol())), "--out", str(out), "--monitor", str(port)]
        )
    finally:
        taken.close()
    assert code == 2
    line = _one_line(capsys)
    assert f"port {port} is in use" in line and line.startswith("elps-acquire: --monitor")
    assert not out.exists()


def test_an_address_not_of_this_machine_is_refused_before_anything_runs(
    write_protocol, tmp_path, capsys
):
    out = tmp_path / "run"
    code = acquire_main(
        [str(write_protocol(small_protocol())), "--out", str(out), "--monitor", "192.0.2.1:0"]
    )
    assert code == 2
    assert "not an address of this machine" in _one_line(capsys)
    assert not out.exists()


def test_elps_monitor_refuses_what_is_not_a_run_directory(tmp_path, capsys):
    assert monitor_main([str(tmp_path)]) == 2
    assert "not a run directory" in _one_line(capsys)
    with pytest.raises(SystemExit) as stop:
        monitor_main([str(tmp_path), "--bind", "nowhere"])
    assert stop.value.code == 2
    assert "argument --bind" in _one_line(capsys)


def test_the_monitor_process_stops_when_the_acquisition_is_killed(tmp_path):
    """An acquisition killed with SIGKILL cannot stop its monitor: the monitor sees it gone."""
    parent = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom elps.monitor import launch\n"
         f"m = launch.start({str(tmp_path / 'run')!r}, '127.0.0.1', 0)\n"
         "print(m.process.pid, flush=True)\ntime.sleep(120)\n"],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    monitor_pid = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    parent.stdout.close()
    deadline = time.monotonic() + 30
    while _alive(monitor_pid):
        assert time.monotonic() < deadline, "the monitor outlived its acquisition"
        time.sleep(0.2)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purpose (its parent, init, reaps it)
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False


def test_elps_monitor_without_the_extra_says_so_once(tmp_path, capsys, monkeypatch):
    import elps.monitor

    monkeypatch.setattr(elps.monitor, "missing_dependencies", lambda: "the live console needs x")
    with pytest.raises(SystemExit) as stop:
        monitor_main([str(tmp_path)])
    assert stop.value.code == 2
    assert _one_line(capsys) == "elps-monitor: the live console needs x"
