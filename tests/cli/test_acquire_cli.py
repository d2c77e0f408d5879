"""``elps-acquire`` as a user meets it."""

from __future__ import annotations

import errno
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import small_protocol

from elps.acquisition import session
from elps.acquisition.hardware.emulator import LinkEmulator
from elps.acquisition.loop import RunOutcome
from elps.acquisition.protocol import load_protocol
from elps.acquisition.session import Acquisition
from elps.cli import acquire_main


def test_acquire_prints_the_run_directory_and_copies_tables(tmp_path, capsys):
    out = tmp_path / "run"
    assert acquire_main(["quickstart", "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["status"] == "completed" and meta["protocol"]["name"] == "quickstart"
    assert (out / "invivo_table.csv").exists()  # the table stage's CSV travels with the run
    assert (out / "camera" / "video_0000.avi").exists()


def test_bad_protocol_is_refused_before_anything_moves(write_protocol, tmp_path):
    data = small_protocol()
    data["stages"][0]["duration_s"] = -5
    path = write_protocol(data)
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "elps.cli", "acquire", str(path), "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert str(path) in proc.stderr and "stages[0].duration_s" in proc.stderr
    assert "line" in proc.stderr
    assert not out.exists()


def test_an_existing_run_is_never_overwritten(write_protocol, tmp_path, capsys):
    path = write_protocol(small_protocol())
    out = tmp_path / "run"
    assert acquire_main([str(path), "--out", str(out), "--quiet"]) == 0
    before = (out / "control.bin").read_bytes()
    assert acquire_main([str(path), "--out", str(out), "--quiet"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert (out / "control.bin").read_bytes() == before


def test_interlock_exit_status_and_message(write_protocol, tmp_path, capsys):
    data = small_protocol(
        {"name": "flow", "duration_s": 20, "dP": 2, "Pavg": 3}, safety={"stroke_limit_mm": 1.0}
    )
    assert acquire_main([str(write_protocol(data)), "--out", str(tmp_path / "r"), "--quiet"]) == 1
    assert "Motor(s) out of range" in capsys.readouterr().err


# --- real-time priority (elps-acquire --rt-priority) ---------------------------------------


def _fake_acquire(calls: list):
    """Stands in for ``session.acquire``: records its arguments, reports a completed run."""

    def acquire(protocol_path, out, **kwargs):
        calls.append(kwargs)
        return Acquisition(Path(out or "run"), RunOutcome("completed", None, 0, 0, 0, 0.0))

    return acquire


def _refused_fifo(monkeypatch) -> list[tuple[int, int, int]]:
    """``os.sched_setscheduler`` refusing as for an unprivileged user; the list it returns
    gets each (pid, policy, priority) asked."""
    asked = []

    def refuse(pid, policy, param):
        asked.append((pid, policy, param.sched_priority))
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    return asked


def _link_run(path: Path, out: Path, *args: str) -> int:
    """``elps-acquire PATH --out OUT ARGS`` against the link emulator (its port appended)."""
    emulator = LinkEmulator(load_protocol(path))
    thread = emulator.start()
    argv = [str(path), "--out", str(out), "--port", emulator.port, "--timeout-s", "2", *args]
    try:
        return acquire_main([*argv, "--quiet"])
    finally:
        emulator.stop()
        thread.join(2)


def test_rt_priority_runs_the_link_loop_under_fifo_and_a_refusal_only_warns(
    write_protocol, tmp_path, monkeypatch, caplog
):
    """A real link run over the emulator: the control loop asks for SCHED_FIFO at the given
    priority; the system refuses (an unprivileged user), a warning says so and the run
    completes in the normal class."""
    asked = _refused_fifo(monkeypatch)
    path = write_protocol(small_protocol({"name": "a", "duration_s": 0.5, "dP": 0, "Pavg": 3}))
    out = tmp_path / "run"
    assert _link_run(path, out, "--backend", "link", "--rt-priority", "7") == 0
    assert asked == [(0, os.SCHED_FIFO, 7)]
    assert any(
        r.levelno == logging.WARNING and "SCHED_FIFO, priority 7" in r.getMessage()
        for r in caplog.records
    )
    meta = json.loads((out / "metadata.json").read_text())
    assert (meta["status"], meta["backend"], meta["ticks"]) == ("completed", "link", 80)


def test_rt_priority_is_forwarded_for_the_protocols_link_backend(
    write_protocol, tmp_path, monkeypatch
):
    """No --backend: the protocol's link backend takes --rt-priority (real runs over the
    emulator); without it the loop asks for nothing."""
    asked = _refused_fifo(monkeypatch)
    stage = {"name": "a", "duration_s": 0.5, "dP": 0, "Pavg": 3}
    path = write_protocol(small_protocol(stage, backend="link"))
    assert _link_run(path, tmp_path / "fifo", "--rt-priority", "42") == 0
    assert _link_run(path, tmp_path / "normal") == 0
    assert asked == [(0, os.SCHED_FIFO, 42)]
    for out in ("fifo", "normal"):
        meta = json.loads((tmp_path / out / "metadata.json").read_text())
        assert (meta["status"], meta["backend"]) == ("completed", "link")


@pytest.mark.parametrize(
    ("backend", "said"),
    [
        (["--backend", "sim"], "--backend is sim"),
        (["--backend", "uno32"], "--backend is uno32"),
        ([], "the protocol's backend is sim"),  # quickstart's
    ],
)
def test_rt_priority_is_refused_off_the_link_backend(monkeypatch, capsys, backend, said):
    calls = []
    monkeypatch.setattr(session, "acquire", _fake_acquire(calls))
    with pytest.raises(SystemExit) as exc:
        acquire_main(["quickstart", *backend, "--port", "/dev/ttyUSB0", "--rt-priority", "5"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and not calls
    assert "argument --rt-priority: expected the link backend" in err and said in err


@pytest.mark.parametrize("value", ["0", "100", "high"])
def test_rt_priority_outside_1_to_99_is_refused(monkeypatch, capsys, value):
    monkeypatch.setattr(session, "acquire", _fake_acquire([]))
    with pytest.raises(SystemExit) as exc:
        acquire_main(["quickstart", "--backend", "link", "--rt-priority", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert (
        f"argument --rt-priority: expected an integer 1..99 (a SCHED_FIFO priority), got {value!r}"
        in err
    )
