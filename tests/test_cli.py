"""``elps-acquire`` as a user meets it."""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import small_protocol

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
