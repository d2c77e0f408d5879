"""Reading runs for processing: complete, aborted, killed and truncated runs, and bad input."""

from __future__ import annotations

import json
import logging
import re
import shutil

import numpy as np
import pytest
import yaml
from conftest import small_protocol

from elps.errors import InputError
from elps.processing.reader import read_run
from elps.rundir import FORMAT_VERSION


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from elps.acquisition.session import acquire

    tmp = tmp_path_factory.mktemp("reader")
    data = small_protocol({"name": "flow", "duration_s": 4, "dP": 1, "Pavg": 3}, camera=True)
    (tmp / "p.yaml").write_text(yaml.safe_dump(data))
    return acquire(tmp / "p.yaml", tmp / "run", progress=False).run_dir


@pytest.fixture
def copy(run_dir, tmp_path):
    """A fresh copy of the run to damage."""
    target = tmp_path / "copy"
    shutil.copytree(run_dir, target)
    return target


def _set_metadata(path, **keys):
    meta = json.loads((path / "metadata.json").read_text())
    meta.update(keys)
    (path / "metadata.json").write_text(json.dumps(meta))


def _set_status(path, status):
    _set_metadata(path, status=status)


def test_complete_run(run_dir):
    run = read_run(run_dir)
    assert run.status == "completed" and run.notes == () and run.dropped_s == 0
    assert len(run.control) == 4 * 160 and len(run.truth) == len(run.control)
    assert run.is_simulated and run.um_per_px == 8.0 and run.stage_names == ["flow"]
    assert run.camera_dir == run_dir / "camera"
    assert run.video_source == run.camera_dir  # 8-bit video segments, no 16-bit stack
    assert len(run.frames) == run.n_video_frames  # every logged frame is in the video
    # the simulator's true diameter of every exposure, the dropped frames' included
    assert run.frame_truth is not None and len(run.frame_truth) >= len(run.frames) > 0
    assert run.units["control"]["x1"] == "mm" and run.units["truth"]["Q_vessel"] == "uL/min"
    assert [e["kind"] for e in run.events][-1] == "safe_state"


def test_killed_run_loses_its_last_second_with_a_warning(copy, run_dir, caplog):
    _set_status(copy, "running")
    with open(copy / "control.bin", "r+b") as f:  # killed mid-record
        f.truncate(f.seek(0, 2) - 13)
    full = read_run(run_dir)
    with caplog.at_level(logging.WARNING):
        run = read_run(copy)
    assert run.status == "running"
    assert "dropped its last 1 s" in caplog.text and "partial last record" in caplog.text
    dropped_ticks = len(full.control) - 1 - len(run.control)  # the partial record aside
    assert dropped_ticks > 150 and f"{dropped_ticks} tick(s)" in caplog.text
    t_end = min(full.control["t_host_s"].iloc[-2], full.frames["t_host_s"].iloc[-1]) - 1.0
    assert run.control["t_host_s"].iloc[-1] <= t_end
    assert run.control["t_host_s"].iloc[-1] > t_end - 0.01
    assert run.frames["t_host_s"].iloc[-1] <= t_end
    assert len(run.truth) == len(run.control)
    assert run.dropped_s == pytest.approx(1.0, abs=0.02)


def test_truncated_tables_are_cut_to_their_common_part(copy, caplog):
    with open(copy / "truth.bin", "r+b") as f:
        f.truncate(17 * 8 * 500)  # 500 truth records of 17 columns
    avi = copy / "camera" / "video_0000.avi"
    with open(avi, "r+b") as f:
        f.truncate(avi.stat().st_size // 2)  # half the video on disk
    run = read_run(copy)
    assert len(run.control) == len(run.truth) == 500
    assert run.n_video_frames < 60
    assert len(run.frames) == run.n_video_frames
    assert np.all(run.frames["video_index"] < run.n_video_frames)
    assert any("not (completely) in the video" in n for n in run.notes)


def test_a_lockstep_runs_video_is_ignored_with_a_note(copy, run_dir, caplog):
    """A lockstep rehearsal's host clock did not follow the device, so host-stamped frames
    cannot be placed on its ticks: video and frames are left out, with a warning; the
    control stream is read as it is."""
    assert read_run(run_dir).pacing is None  # a simulated run: both clocks simulated
    _set_metadata(copy, pacing="lockstep")
    with caplog.at_level(logging.WARNING):
        run = read_run(copy)
    assert run.pacing == "lockstep" and len(run.control) == 4 * 160
    assert run.frames is None and run.frame_truth is None and run.camera_dir is None
    assert run.n_video_frames == 0 and "frames" not in run.units
    assert "times are the device clock's" in run.notes[0]
    assert "lockstep run" in caplog.text and "elps-emulate --realtime" in run.notes[1]


def test_an_unknown_pacing_is_refused(copy):
    _set_metadata(copy, pacing="fast")
    with pytest.raises(
        InputError, match=r"metadata.json: pacing 'fast'; expected one of realtime, lockstep"
    ):
        read_run(copy)


def test_a_run_of_another_format_version_is_refused_naming_its_metadata(copy):
    _set_metadata(copy, format_version=FORMAT_VERSION + 1)
    message = f"format_version {FORMAT_VERSION + 1}; expected {FORMAT_VERSION}"
    with pytest.raises(InputError, match=re.escape(f"{copy / 'metadata.json'}: {message}")):
        read_run(copy)


def test_aborted_run_is_read_as_recorded(copy):
    _set_status(copy, "aborted")
    run = read_run(copy)
    assert run.status == "aborted" and len(run.control) == 4 * 160 and run.dropped_s == 0


def test_missing_optional_tables_are_noted_not_fatal(copy):
    (copy / "camera" / "frames.json").unlink()
    (copy / "truth.json").unlink()
    run = read_run(copy)
    assert run.truth is None and run.frames is None and run.camera_dir is None
    assert any("no frames table" in n for n in run.notes)


def test_not_a_run_directory(tmp_path, copy):
    with pytest.raises(InputError, match="not a run directory"):
        read_run(tmp_path / "nowhere")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(InputError, match="not a run directory"):
        read_run(tmp_path / "file.txt")
    with pytest.raises(InputError, match="no metadata.json"):
        read_run(tmp_path)
    (copy / "control.json").unlink()
    with pytest.raises(InputError, match="control.json: control table missing"):
        read_run(copy)


def test_control_table_without_needed_columns(copy):
    schema = json.loads((copy / "control.json").read_text())
    schema["columns"] = [c for c in schema["columns"] if c["name"] != "valve"]
    schema["columns"].append({"name": "other", "unit": "1", "description": ""})
    (copy / "control.json").write_text(json.dumps(schema))
    with pytest.raises(InputError, match=r"control.json: missing column\(s\) valve"):
        read_run(copy)


def test_killed_run_shorter_than_the_dropped_second(copy):
    _set_status(copy, "running")
    with open(copy / "control.bin", "r+b") as f:
        f.truncate(18 * 8 * 100)  # 100 ticks: 0.6 s
    with pytest.raises(InputError, match="nothing to process"):
        read_run(copy)
