"""``process_run`` and ``elps-process``: the processed tables, their files, the video path,
runs without a camera, a killed run and bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import small_protocol

import elps
from elps.cli import process_main
from elps.errors import InputError
from elps.processing.pipeline import (
    DEFAULT_SITES,
    FitSpec,
    frame_gap_limit_s,
    open_processed,
    process_run,
)


def _acquire(tmp, data):
    from elps.acquisition.session import acquire

    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "p.yaml").write_text(yaml.safe_dump(data))
    return acquire(tmp / "p.yaml", tmp / "run", progress=False).run_dir


STAGES = (
    {"name": "settle", "duration_s": 3, "dP": 0, "Pavg": 3},
    {"name": "flow", "duration_s": 4, "dP": 1, "Pavg": 3},
)


@pytest.fixture(scope="module")
def video_run(tmp_path_factory):
    """A short run with a camera whose frames hold the whole vessel at 3.5 µm/px."""
    data = small_protocol(*STAGES, camera=True)
    data["camera"].update(width_px=160, height_px=320, um_per_px=3.5)
    return _acquire(tmp_path_factory.mktemp("video"), data)


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory):
    return _acquire(tmp_path_factory.mktemp("plain"), small_protocol(*STAGES))


@pytest.fixture(scope="module")
def processed(video_run):
    return process_run(video_run, window_s=2.0, womersley_frequency_hz=0.1, progress=False)


def test_tables_hold_synchronised_diameter_flow_and_shear(processed):
    frames, ticks, windows = processed.frames, processed.ticks, processed.windows
    assert processed.attrs["diameter_source"] == "video"
    outer_err = frames["outer_diameter"] - frames["true_outer_diameter"]
    assert np.sqrt(np.mean(outer_err**2)) < 3.5  # within a pixel
    inner_err = frames["inner_diameter"] - frames["true_inner_diameter"]
    assert np.sqrt(np.mean(inner_err**2)) < 2 * 3.5
    assert len(frames) == len(elps.open_run(processed.run_dir).frame)
    # the diameter follows the frames onto the ticks (after the first fast filling)
    inside = ticks["t_s"].between(frames["t_s"].iloc[0], frames["t_s"].iloc[-1])
    assert ticks["inner_diameter"][inside].notna().all()
    later = inside & (ticks["t_s"] > 0.5)
    np.testing.assert_allclose(
        ticks["inner_diameter"][later], ticks["true_inner_diameter"][later], atol=2 * 3.5
    )
    # windows: 2 s each within each stage (3 s -> one + a 1 s tail kept, 4 s -> two)
    assert windows["stage_name"].tolist() == ["settle", "settle", "flow", "flow"]
    flow = windows[windows["stage_name"] == "flow"]
    np.testing.assert_allclose(flow["Q_mean"], flow["true_Q_mean"], rtol=0.02)
    np.testing.assert_allclose(flow["tau_w"], flow["true_tau_w"], rtol=0.05)
    np.testing.assert_allclose(
        flow["Wo"], flow["inner_diameter"] * 1e-6 / 2 * np.sqrt(2 * np.pi * 0.1 * 993 / 0.69e-3)
    )
    assert processed.sync["tick_error"]["max_abs_s"] < 1e-3
    assert processed.sync["frame_error"]["max_abs_s"] < 1e-3
    assert processed.units["windows"]["tau_w"] == "dyn/cm2"
    assert processed.units["frames"]["outer_diameter"] == "um"


def test_default_fits_per_stage(processed):
    table = processed.fits_table
    assert set(table["y"]) == {"Q_mean", "tau_w", "inner_diameter"}
    assert set(table["selection"]) == {"stage settle", "stage flow"}
    fit = processed.fit("Q_mean", "linear", "stage flow")
    assert fit.n == 2 and not fit.success  # a line through 2 points tells nothing
    failed = processed.fit("Q_mean", "exponential", "stage settle")  # 2 windows only
    assert not failed.success and "at least" in failed.message
    for r in processed.fits:  # each fit is found by its quantity, model and selection
        assert processed.fit(r.y, r.model, r.selection) is r


def test_outputs_on_disk_match_the_tables(processed):
    out = processed.run_dir / "processed"
    names = {p.name for p in out.iterdir()}
    assert {
        "frames.csv",
        "windows.csv",
        "fits.csv",
        "fits.json",
        "sync.json",
        "columns.json",
        "processed.nc",
        "sites.csv",
    } <= names
    windows = pd.read_csv(out / "windows.csv")
    pd.testing.assert_frame_equal(windows, processed.windows, check_dtype=False, atol=1e-9)
    frames = pd.read_csv(out / "frames.csv")
    np.testing.assert_allclose(frames["outer_diameter"], processed.frames["outer_diameter"])
    columns = json.loads((out / "columns.json").read_text())
    units = {c["name"]: c["unit"] for c in columns["windows"]}
    assert units["Q_mean"] == "uL/min" and units["true_Q_mean"] == "uL/min"
    assert all(c["description"] for c in columns["windows"])
    described = {c["name"]: c["description"] for c in columns["windows"]}
    assert described["true_Q_mean"] == described["Q_mean"] + " (simulator truth)"
    assert not described["Q_mean"].endswith("(simulator truth)")
    fits = json.loads((out / "fits.json").read_text())
    assert len(fits) == len(processed.fits) and "formula" in fits[0]
    sync = json.loads((out / "sync.json").read_text())
    assert sync["device"]["method"] == "lower" and sync["attrs"]["diameter_source"] == "video"
    tree = open_processed(processed.run_dir)
    assert set(tree.children) == {"frames", "ticks", "windows", "fits", "sites"}
    sites = tree["sites"].to_dataset()
    assert sites["inner_diameter"].dims == ("site", "frame")
    assert sites["inner_diameter"].attrs["units"] == "um"
    assert sites.sizes == {"site": DEFAULT_SITES, "frame": len(processed.frames)}
    np.testing.assert_allclose(sites["position_mm"], processed.attrs["sites"]["position_mm"])
    on_disk = pd.read_csv(out / "sites.csv")
    np.testing.assert_allclose(on_disk["inner_diameter"], processed.sites["inner_diameter"])
    assert {c["name"] for c in columns["sites"]} == set(processed.sites.columns)
    w = tree["windows"].to_dataset()
    assert w["Q_mean"].attrs["units"] == "uL/min" and w.sizes["window"] == len(windows)
    np.testing.assert_allclose(w["Q_mean"].values, processed.windows["Q_mean"])
    assert tree["ticks"].to_dataset().sizes["time"] == len(processed.ticks)
    assert json.loads(tree.attrs["attrs"])["window_s"] == 2.0
    tree.close()


def test_sites_along_the_vessel_are_tracked_in_every_frame(processed):
    sites, frames, info = processed.sites, processed.frames, processed.attrs["sites"]
    assert info["n_sites"] == DEFAULT_SITES and info["axis"] == "horizontal"
    # 5 windows of 32 px tile the 160-px frame along the axis, at 3.5 µm/px
    assert info["window_mm"] == pytest.approx(32 * 3.5e-3)
    np.testing.assert_allclose(info["position_mm"], (16 + 32 * np.arange(5)) * 3.5e-3)
    assert len(sites) == DEFAULT_SITES * len(frames)
    d, t, x = processed.site_diameters()
    assert d.shape == (DEFAULT_SITES, len(frames))
    np.testing.assert_array_equal(t, frames["t_s"].to_numpy())
    np.testing.assert_allclose(x, info["position_mm"])
    # the simulated vessel contracts all at once here: every site sees the true diameter
    error = d - frames["true_inner_diameter"].to_numpy()[None, :]
    assert np.nanmedian(np.abs(error)) < 3.0 and np.isfinite(d).mean() > 0.99


def test_sites_zero_tracks_none_and_too_few_sites_are_refused(video_run):
    none = process_run(video_run, sites=0, window_s=2.0, progress=False, write=False)
    assert none.sites.empty and none.attrs["sites"] == {}
    assert none.site_diameters()[0].size == 0
    for bad in (1, 2, -1, 2.5, True):
        with pytest.raises(InputError, match="sites: expected 0"):
            process_run(video_run, sites=bad, progress=False, write=False)


def test_per_tick_diameter_bridges_the_frames_of_a_slow_camera(tmp_path):
    assert frame_gap_limit_s(np.arange(0, 10, 1 / 30)) == 0.25
    assert frame_gap_limit_s(np.arange(0, 10, 0.5)) == pytest.approx(1.25)
    assert frame_gap_limit_s(np.array([1.0])) == 0.25
    data = small_protocol(*STAGES, camera=True)
    data["camera"].update(width_px=160, height_px=320, um_per_px=3.5, fps=2.0)
    run = _acquire(tmp_path, data)
    slow = process_run(run, window_s=2.0, sites=0, progress=False, write=False)
    assert slow.attrs["max_frame_gap_s"] == pytest.approx(1.25, rel=0.01)
    frames, ticks = slow.frames, slow.ticks
    inside = (ticks["t_s"] >= frames["t_s"].min()) & (ticks["t_s"] <= frames["t_s"].max())
    assert ticks.loc[inside, "inner_diameter"].notna().all()  # was NaN at 0.25 s
    truth = np.interp(ticks.loc[inside, "t_s"], frames["t_s"], frames["true_inner_diameter"])
    assert np.median(np.abs(ticks.loc[inside, "inner_diameter"] - truth)) < 3.0
    strict = process_run(run, sites=0, max_frame_gap_s=0.25, progress=False, write=False)
    assert strict.ticks["inner_diameter"].isna().all()  # the old limit: nothing bridged


def test_run_without_camera_uses_the_truth_and_says_so(plain_run, caplog):
    result = elps.process_run(plain_run, write=False)
    assert result.attrs["diameter_source"] == "truth (per tick)"
    assert any("true ones" in n for n in result.attrs["notes"]) and "true ones" in caplog.text
    assert result.frames.empty
    assert result.windows["tau_w"].notna().all()
    bare = process_run(plain_run, diameter="none", write=False)
    assert bare.windows["tau_w"].isna().all() and bare.windows["Q_mean"].notna().all()
    with pytest.raises(InputError, match="no readable video"):
        process_run(plain_run, diameter="video", write=False)
    with pytest.raises(InputError, match="diameter"):
        process_run(plain_run, diameter="camera", write=False)


def test_custom_fits_and_window_length(plain_run):
    result = process_run(
        plain_run,
        window_s=1.0,
        fits=(FitSpec("Q_mean", x="dP", stage="flow"), FitSpec("Q_mean", stage=None)),
        write=False,
    )
    assert result.windows["duration_s"].max() == pytest.approx(1.0, abs=0.01)
    assert [f.selection for f in result.fits] == ["stage flow", "all windows"]


def test_a_run_shorter_than_a_window_gives_empty_tables_with_headers(plain_run, tmp_path):
    result = process_run(plain_run, window_s=20.0, out_dir=tmp_path / "out")
    assert result.windows.empty and result.fits == ()
    assert any("no window" in n for n in result.attrs["notes"])
    assert list(pd.read_csv(tmp_path / "out" / "windows.csv").columns) == list(result.windows)
    assert "r2" in pd.read_csv(tmp_path / "out" / "fits.csv").columns


def test_core_does_not_import_processing():
    code = "import sys, elps; print(any(m.startswith('elps.processing') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_elps_process_command(plain_run, tmp_path, capsys):
    assert process_main([str(plain_run), "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == f"{plain_run}/processed/report.html"
    assert process_main([str(tmp_path), str(plain_run), "--quiet", "--window-s", "3"]) == 2
    captured = capsys.readouterr()
    assert "not a run directory" in captured.err and str(plain_run) in captured.out
    assert pd.read_csv(plain_run / "processed" / "windows.csv")["duration_s"].max() == (
        pytest.approx(3.0, abs=0.01)
    )


def test_an_uncalibrated_run_gives_its_lengths_in_pixels(video_run, processed, tmp_path):
    """No ``um_per_px`` in the camera metadata: the tracker's lengths (diameters, centre,
    spreads) are in px, the same frames' µm divided by the 3.5 µm/px; the other columns
    keep their units."""
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(video_run, bare, ignore=shutil.ignore_patterns("processed"))
    meta = json.loads((bare / "metadata.json").read_text())
    del meta["camera"]["um_per_px"]
    (bare / "metadata.json").write_text(json.dumps(meta))
    result = process_run(bare, window_s=2.0, womersley_frequency_hz=0.1, progress=False)
    units = result.units["frames"]
    lengths = ("outer_diameter", "inner_diameter", "center", "outer_spread", "inner_spread")
    assert {k: units[k] for k in lengths} == dict.fromkeys(lengths, "px")
    assert (units["confidence"], units["tilt_deg"], units["jump"]) == ("1", "deg", "bool")
    np.testing.assert_allclose(
        result.frames["outer_diameter"], processed.frames["outer_diameter"] / 3.5, rtol=1e-6
    )


def test_a_killed_run_is_processed_without_its_last_second(video_run, tmp_path, caplog):
    """A run cut as a kill leaves it: no final status, a partial record, a half-written
    video segment."""
    import shutil

    killed = tmp_path / "killed"
    shutil.copytree(video_run, killed, ignore=shutil.ignore_patterns("processed"))
    meta = json.loads((killed / "metadata.json").read_text())
    meta["status"] = "running"
    (killed / "metadata.json").write_text(json.dumps(meta))
    with open(killed / "control.bin", "r+b") as f:
        f.truncate(f.seek(0, 2) - 20)
    avi = killed / "camera" / "video_0000.avi"
    with open(avi, "r+b") as f:
        f.truncate(avi.stat().st_size - 150_000)
    result = process_run(killed, window_s=1.0, progress=False)
    assert result.attrs["status"] == "running"
    assert "dropped its last 1 s" in caplog.text
    assert result.attrs["dropped_s"] >= 1.0  # from the earlier of the control and frame ends
    last_frame = json.loads((video_run / "metadata.json").read_text())["duration_s"]
    assert result.windows["t_end_s"].max() <= last_frame - 1.0
    assert result.frames["outer_diameter"].notna().all()
    assert (killed / "processed" / "processed.nc").exists()


@pytest.mark.slow
def test_a_really_killed_run_is_processed(write_protocol, start_realtime_run, tmp_path, caplog):
    path = write_protocol(
        small_protocol({"name": "long", "duration_s": 60, "dP": 1, "Pavg": 3}, camera=True)
    )
    run_dir = tmp_path / "killed"
    proc, _ = start_realtime_run(path, run_dir)
    time.sleep(3.5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    result = process_run(run_dir, window_s=1.0, diameter="truth", progress=False)
    assert result.attrs["status"] == "running"
    assert "dropped its last 1 s" in caplog.text
    assert result.attrs["dropped_s"] == pytest.approx(1.0, abs=0.05)
    assert len(result.windows) >= 1 and result.windows["Q_mean"].notna().all()
    assert (run_dir / "processed" / "processed.nc").exists()
