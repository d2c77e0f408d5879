"""Recordings made elsewhere become run directories that processing reads like any other:
TIFF stacks at 8, 12 and 16 bits (OME metadata when present), folders of single-page TIFFs,
video files and VasoTracker 2 output folders, with pressures aligned by time."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile

from elps import video
from elps.errors import InputError
from elps.frames import CAMERA_STACK, read_chunks
from elps.processing import diameter, importing
from elps.processing.importing import (
    CMH2O_PER_MMHG,
    import_recording,
    probe,
    read_pressure_log,
)
from elps.processing.pipeline import process_run
from elps.processing.reader import read_run
from elps.rundir import read_events

UM_PER_PX = 2.0


def vessel_frames(outer_px, full_scale=4095, shape=(120, 160), wall_px=8.0, seed=0):
    """A vertical vessel of outer diameter ``outer_px`` (one frame per value): bright
    background, dark walls ``wall_px`` thick, a mid-grey lumen, blurred, with noise; grey
    levels up to ``full_scale`` (uint8 for 255, else uint16)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    r = np.abs(np.arange(w) + 0.5 - w / 2)
    frames = []
    for d in np.atleast_1d(outer_px):
        profile = np.where(r < d / 2, 0.3, 0.85)
        profile = np.where(r < d / 2 - wall_px, 0.6, profile)
        image = cv2.GaussianBlur(np.tile(profile, (h, 1)).astype(np.float32), (0, 0), 1.5)
        frames.append(np.clip((image + rng.normal(0, 0.004, (h, w))) * full_scale, 0, full_scale))
    return np.stack(frames).round().astype(np.uint8 if full_scale == 255 else np.uint16)


OUTER_PX = 70 + 20 * np.sin(np.linspace(0, 6 * np.pi, 40))


def test_a_12_bit_tiff_keeps_all_its_levels_through_import_and_tracking(tmp_path, monkeypatch):
    frames = vessel_frames(OUTER_PX)
    assert frames.max() < 4096 and len(np.unique(frames)) > 1000
    tifffile.imwrite(tmp_path / "deep.tif", frames)
    run_dir = import_recording(tmp_path / "deep.tif", UM_PER_PX, tmp_path / "run", fps=10)

    run = read_run(run_dir)
    assert run.video_source == run_dir / "camera" / CAMERA_STACK
    stored = np.concatenate(list(read_chunks(run.video_source)))
    assert stored.dtype == np.uint16 and np.array_equal(stored, frames)
    assert run.metadata["camera"]["bit_depth"] == 16
    assert run.metadata["camera"]["max_level"] == int(frames.max())

    seen = []
    track_chunks = diameter.track_chunks

    def spy(chunks, *args, **kwargs):
        def watched():
            for chunk in chunks:
                seen.append(chunk)
                yield chunk

        return track_chunks(watched(), *args, **kwargs)

    monkeypatch.setattr(diameter, "track_chunks", spy)
    processed = process_run(run_dir, progress=False, write=False)
    tracked = np.concatenate(seen)
    assert tracked.dtype == np.uint16 and len(np.unique(tracked)) > 256
    outer = processed.frames["outer_diameter"].to_numpy()
    assert np.abs(outer - OUTER_PX * UM_PER_PX).max() < 1.5 * UM_PER_PX
    assert np.allclose(processed.frames["t_s"], np.arange(len(frames)) / 10)


def test_16_bit_and_8_bit_stacks_are_stored_losslessly(tmp_path):
    for bits, full_scale in ((16, 65535), (8, 255)):
        frames = vessel_frames(OUTER_PX[:6], full_scale)
        tifffile.imwrite(tmp_path / f"s{bits}.tif", frames)
        run_dir = import_recording(tmp_path / f"s{bits}.tif", 1.0, tmp_path / f"r{bits}", fps=5)
        run = read_run(run_dir)
        stored = np.concatenate(list(read_chunks(run.video_source)))
        assert stored.dtype == frames.dtype and np.array_equal(stored, frames)
        # 8-bit frames go into the run's ordinary video store
        assert (run.video_source == run.camera_dir) == (bits == 8)
        if bits == 16:  # a stack under 2 GiB is a classic TIFF (BigTIFF only where needed)
            with tifffile.TiffFile(run.camera_dir / CAMERA_STACK) as stack:
                assert not stack.is_bigtiff


def test_an_ome_tiff_gives_the_pixel_size_and_the_frame_times(tmp_path):
    frames = vessel_frames(OUTER_PX[:5])
    times = [0.5, 0.6, 0.75, 0.8, 1.0]
    tifffile.imwrite(
        tmp_path / "ome.ome.tif",
        frames,
        metadata={
            "axes": "TYX",
            "PhysicalSizeX": 0.8,
            "PhysicalSizeXUnit": "µm",
            "Plane": {"DeltaT": [1000 * t for t in times], "DeltaTUnit": ["ms"] * len(times)},
        },
    )
    run_dir = import_recording(tmp_path / "ome.ome.tif", None, tmp_path / "run")
    run = read_run(run_dir)
    assert run.um_per_px == pytest.approx(0.8)
    assert np.allclose(run.frames["t_camera_s"], np.array(times) - 0.5)
    assert run.metadata["import"]["frame_times"].endswith("OME DeltaT")


def test_the_ome_frame_times_of_a_long_stack_are_used(tmp_path):
    times = 0.2 + np.arange(300) / 20.0
    tifffile.imwrite(
        tmp_path / "long.ome.tif",
        vessel_frames([30] * 300, shape=(24, 48), wall_px=3.0),
        metadata={"axes": "TYX", "Plane": {"DeltaT": list(times), "DeltaTUnit": ["s"] * 300}},
    )
    run = read_run(import_recording(tmp_path / "long.ome.tif", 1.0, tmp_path / "run"))
    assert np.allclose(run.frames["t_camera_s"], times - 0.2)


def test_a_folder_holding_one_stack_is_that_stack(tmp_path):
    frames = vessel_frames(OUTER_PX[:5], 255, shape=(24, 48), wall_px=3.0)
    folder = tmp_path / "one"
    folder.mkdir()
    tifffile.imwrite(folder / "vessel.tif", frames)  # any name: it is the only recording
    tifffile.imwrite(folder / "snapshot.tif", frames[0])  # a single page beside it
    run = read_run(import_recording(folder, 1.0, tmp_path / "run", fps=4))
    assert np.array_equal(np.concatenate(list(read_chunks(run.video_source))), frames)


def test_a_folder_of_single_page_tiffs_is_read_in_natural_order(tmp_path):
    frames = vessel_frames(OUTER_PX[:12], 255)
    folder = tmp_path / "pages"
    folder.mkdir()
    for i, frame in enumerate(frames):
        tifffile.imwrite(folder / f"frame_{i}.tif", frame)  # frame_10 sorts after frame_9
    run = read_run(import_recording(folder, 1.0, tmp_path / "run", fps=4))
    stored = np.concatenate(list(read_chunks(run.video_source)))
    assert np.array_equal(stored, frames)


def test_a_video_file_uses_its_container_frame_rate(tmp_path, capsys):
    frames = vessel_frames(OUTER_PX[:8], 255)
    with video.VideoWriter(tmp_path / "avi", 25.0, 160, 120) as writer:
        for frame in frames:
            writer.write(frame, wait=True)
    run = read_run(import_recording(tmp_path / "avi" / "video_0000.avi", 1.0, tmp_path / "run"))
    assert np.array_equal(np.concatenate(list(read_chunks(run.video_source))), frames)
    assert np.allclose(np.diff(run.frames["t_camera_s"]), 1 / 25)
    # probing alone is quiet unless asked for progress (the import's bar is the caller's)
    capsys.readouterr()
    assert probe(tmp_path / "avi" / "video_0000.avi").n_frames == 8
    assert capsys.readouterr().err == ""


def test_a_pressure_log_is_aligned_by_time_and_converted_to_cmh2o(tmp_path):
    tifffile.imwrite(tmp_path / "s.tif", vessel_frames(OUTER_PX[:21], 255))
    t = np.arange(0, 4.01, 0.05)  # frames 0..4 s at 5 fps
    pd.DataFrame({"t_s": t, "P1_mmHg": 10 + t, "P2 (mmHg)": 6 + 0 * t}).to_csv(
        tmp_path / "p.csv", index=False
    )
    run = read_run(
        import_recording(
            tmp_path / "s.tif", 1.0, tmp_path / "run", fps=5, pressure=tmp_path / "p.csv"
        )
    )
    tf = np.arange(21) / 5
    assert np.allclose(run.control["p1"], (10 + tf) * CMH2O_PER_MMHG)
    assert np.allclose(run.control["Pavg"], (8 + tf / 2) * CMH2O_PER_MMHG)
    assert np.allclose(run.control["dP"], (4 + tf) * CMH2O_PER_MMHG)


def test_pavg_and_dp_alone_give_p1_and_p2(tmp_path):
    path = tmp_path / "p.csv"
    pd.DataFrame({"time (s)": [0, 1], "Pavg": [5.0, 7.0], "dP_cmH2O": [2.0, 2.0]}).to_csv(
        path, index=False
    )
    log = read_pressure_log(path)
    assert np.allclose(log["p1"], [6, 8]) and np.allclose(log["p2"], [4, 6])


def _vasotracker_folder(root, n=30):
    """A VasoTracker 2 output folder: its TIFF, trace table (every other row saved to the
    TIFF, pressures in mmHg) and event table."""
    folder = root / "vt"
    folder.mkdir()
    frames = vessel_frames(70 + 20 * np.sin(np.linspace(0, 2 * np.pi, n)), 255)
    tifffile.imwrite(folder / "20260101_Exp01_Result.tiff", frames)
    rows = 2 * n
    t = 3.0 + np.arange(rows) * 0.1 + 0.001 * np.sin(np.arange(rows))
    page = np.where(np.arange(rows) % 2 == 0, np.arange(rows) // 2, np.nan)
    pd.DataFrame(
        {
            "Time (s)": t.round(1),
            "Time (hh:mm:ss)": ["00:00:03"] * rows,
            "Time_s_exact": t,
            "FrameNumber": 100 + np.arange(rows),
            "Saved": (~np.isnan(page)).astype(int),
            "TiffPage": page,
            "Outer Diameter": 140.0,
            "Inner Diameter": 100.0,
            "Temperature (oC)": 37.0,
            "Pressure 1 (mmHg)": 20.0 + t,
            "Pressure 2 (mmHg)": 20.0 + t,
            "Avg Pressure (mmHg)": 20.0 + t,
            "Set Pressure (mmHg)": 20.0,
        }
    ).to_csv(folder / "20260101_Exp01.csv", index=False)
    pd.DataFrame(
        {"#": [1, 2], "Time": ["00:00:04", "00:00:08"], "Frame": [110, 140], "Label": ["a", "b"]}
    ).to_csv(folder / "20260101_Exp01_table.csv", index=False)
    return folder, frames, t


def test_a_vasotracker_folder_gives_frame_times_pressures_and_event_marks(tmp_path):
    folder, frames, t = _vasotracker_folder(tmp_path)
    run_dir = import_recording(folder, 1.5, tmp_path / "run")
    run = read_run(run_dir)
    assert np.array_equal(np.concatenate(list(read_chunks(run.video_source))), frames)
    frame_t = t[::2]
    assert np.allclose(run.frames["t_camera_s"], frame_t - frame_t[0])
    assert np.allclose(run.control["Pavg"], (20 + frame_t) * CMH2O_PER_MMHG)
    assert np.allclose(run.control["dP"], 0)
    marks = [e for e in read_events(run_dir / "events.jsonl") if e["kind"] == "mark"]
    assert [m["message"] for m in marks] == ["a", "b"]
    assert np.allclose([m["t_host_s"] for m in marks], [t[10] - t[0], t[40] - t[0]])
    assert json.loads((run_dir / "metadata.json").read_text())["backend"] == "import"


def test_a_mark_after_the_last_saved_frame_is_on_the_last_tick(tmp_path):
    """The trace's last row (frame 159, 0.1 s after the last saved page): its mark keeps its
    time and is put on the run's last tick (29 of 30 frames), not on a tick past the end."""
    folder, _, t = _vasotracker_folder(tmp_path)
    pd.DataFrame({"#": [1], "Time": ["00:00:08"], "Frame": [159], "Label": ["end"]}).to_csv(
        folder / "20260101_Exp01_table.csv", index=False
    )
    run_dir = import_recording(folder, 1.5, tmp_path / "run")
    (mark,) = [e for e in read_events(run_dir / "events.jsonl") if e["kind"] == "mark"]
    assert mark["t_host_s"] == pytest.approx(t[59] - t[0], abs=1e-6)
    assert mark["tick"] == 29 == len(read_run(run_dir).control) - 1


def test_the_frame_times_of_a_multi_z_ome_file_are_its_first_focal_plane(tmp_path):
    """A TZYX OME-TIFF (3 times, 2 focal planes): one frame time per time point, the DeltaT
    of its Z = 0 plane (the planes are listed T-major: t0z0, t0z1, t1z0, ...)."""
    deltas = [0.0, 0.05, 0.5, 0.55, 1.25, 1.3]
    tifffile.imwrite(
        tmp_path / "z.ome.tif",
        np.zeros((3, 2, 8, 8), np.uint16),
        metadata={"axes": "TZYX", "Plane": {"DeltaT": deltas, "DeltaTUnit": ["s"] * 6}},
    )
    _, times = importing._ome(tmp_path / "z.ome.tif", 3)
    np.testing.assert_allclose(times, [0.0, 0.5, 1.25])


def test_an_imported_run_is_processed_without_flow_and_with_its_pressures(tmp_path):
    folder, _, t = _vasotracker_folder(tmp_path, n=60)
    processed = process_run(import_recording(folder, 1.5, tmp_path / "run"), progress=False)
    assert processed.frames["outer_diameter"].notna().all()
    assert processed.windows["Q_mean"].isna().all()
    assert processed.windows["Pavg"].notna().all() and processed.windows["dP"].notna().all()
    assert any("no flow" in note for note in processed.attrs["notes"])


def one_timed_ome_frame(path):
    metadata = {"axes": "TYX", "Plane": {"DeltaT": [0.0], "DeltaTUnit": ["s"]}}
    tifffile.imwrite(path, vessel_frames([60]), metadata=metadata)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p.write_text("not a video"), "cannot be opened as a video"),
        (lambda p: p.with_suffix(".tif").write_bytes(b"II*\x00\x00\x00\x00\x00"), ".tif"),
        (lambda p: tifffile.imwrite(p.with_suffix(".tif"), vessel_frames([60])), "at least 2"),
        (lambda p: one_timed_ome_frame(p.with_suffix(".ome.tif")), "at least 2"),
    ],
    ids=["not a video", "empty stack", "one frame", "one frame with its OME time"],
)
def test_what_is_not_a_recording_is_refused_and_nothing_is_written(tmp_path, make, message):
    source = tmp_path / "in" / "rec.avi"
    source.parent.mkdir()
    make(source)
    given = next(source.parent.iterdir())
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError, match=message) as error:
        import_recording(given, 1.0, out / "run", fps=5)
    assert str(given) in str(error.value)
    assert list(out.iterdir()) == []


def test_a_frame_size_that_changes_is_refused_and_nothing_is_written(tmp_path):
    with tifffile.TiffWriter(tmp_path / "mixed.tif") as tif:
        for frame in vessel_frames(OUTER_PX[:3], 255):
            tif.write(frame)
        tif.write(vessel_frames([60], 255, shape=(100, 160))[0])
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError, match=r"mixed.tif: page 3 is 160x100 px.*same size"):
        import_recording(tmp_path / "mixed.tif", 1.0, out / "run", fps=5)
    assert list(out.iterdir()) == []


def test_a_pressure_log_with_unknown_columns_or_no_overlap_is_refused(tmp_path):
    tifffile.imwrite(tmp_path / "s.tif", vessel_frames(OUTER_PX[:5], 255))
    unknown, late = tmp_path / "unknown.csv", tmp_path / "late.csv"
    pd.DataFrame({"t_s": [0, 1], "P1": [1, 2], "pressure_left": [3, 4]}).to_csv(
        unknown, index=False
    )
    pd.DataFrame({"t_s": [100, 101], "Pavg": [1, 2]}).to_csv(late, index=False)
    for log, message in ((unknown, "unknown column.*pressure_left"), (late, "do not overlap")):
        with pytest.raises(InputError, match=message) as error:
            import_recording(tmp_path / "s.tif", 1.0, tmp_path / "run", fps=5, pressure=log)
        assert str(log) in str(error.value)
        assert not (tmp_path / "run").exists()


def test_without_out_the_run_goes_under_runs_beside_acquired_ones(tmp_path, monkeypatch):
    tifffile.imwrite(tmp_path / "rec.tif", vessel_frames(OUTER_PX[:6], 255))
    monkeypatch.chdir(tmp_path)
    run_dir = import_recording(tmp_path / "rec.tif", 1.0, None, fps=5)
    assert run_dir.parent.resolve() == (tmp_path / "runs").resolve()
    assert run_dir.name.endswith("_rec-import") and read_run(run_dir).video_source is not None
