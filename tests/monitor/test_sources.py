"""Which source ``elps-monitor`` serves a run directory from: live while its recorder is
alive and the run has no final status, review otherwise."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
from fakes import live_metadata, make_live_run_dir

from elps.monitor.sources import clean_json, run_is_live


def _live_file(run_dir, pid: int) -> None:
    info = {"format": "elps-live", "version": 1, "pid": pid, "host": "127.0.0.1",
            "command_port": 40000, "secret": "s"}  # fmt: skip
    (run_dir / "live.json").write_text(json.dumps(info))


def test_a_run_whose_recorder_is_alive_and_unfinished_is_live(tmp_path):
    run_dir = make_live_run_dir(tmp_path)
    _live_file(run_dir, os.getpid())
    assert run_is_live(run_dir)


def test_a_finished_run_a_dead_recorder_or_no_feed_is_reviewed(tmp_path):
    run_dir = make_live_run_dir(tmp_path)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    _live_file(run_dir, int(dead.stdout))
    assert not run_is_live(run_dir)
    _live_file(run_dir, os.getpid())
    (run_dir / "metadata.json").write_text(json.dumps({**live_metadata(), "status": "completed"}))
    assert not run_is_live(run_dir)
    (run_dir / "live.json").unlink()
    assert not run_is_live(run_dir)


def test_what_the_page_parses_has_no_nan():
    cleaned = clean_json({"a": [1.0, float("nan")], "b": np.float64("inf"), "c": np.int64(3)})
    assert cleaned == {"a": [1.0, None], "b": None, "c": 3}
    json.dumps(cleaned, allow_nan=False)
