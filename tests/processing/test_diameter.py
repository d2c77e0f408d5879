"""Diameter tracking against the simulated camera's ground truth, hard synthetic frames,
the real artery video (VasoTracker 2's output beside it), video input and bad input."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from elps.acquisition.config import CameraConfig
from elps.acquisition.sim.camera import edge_positions_px, render_frame
from elps.errors import InputError
from elps.processing import diameter
from elps.processing.diameter import (
    COLUMNS_UNITS,
    TrackerSettings,
    detect_axis,
    detect_edges,
    read_chunks,
    track_frames,
    track_video,
)
from elps.video import VideoWriter

ROOT = Path(__file__).resolve().parents[2]


def _benchmark_module(name: str):
    """benchmarks/NAME.py: scenes.py (the distractor family) and bench_diameter.py (the
    hard-case makers: pin, bubbles, focus), which imports scenes."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and the benchmark's imports look it up
    spec.loader.exec_module(module)
    return module


scenes = _benchmark_module("scenes")
bench = _benchmark_module("bench_diameter")


def _shared_data() -> Path:
    env = os.environ.get("ELPS_SHARED_DATA")
    return Path(env) if env else ROOT / ".." / "shared" / "data"


ARTERY = _shared_data() / "vasotracker_artery"
needs_artery = pytest.mark.skipif(
    not (ARTERY / "artery_every5th.tif").exists()
    or not (ARTERY / "vasotracker2_output_every5th.csv").exists(),
    reason="real artery data (../shared/data/vasotracker_artery) not present",
)


def _rms(error: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(error))))


# --- simulated frames with known diameters -------------------------------------------------


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"noise_sigma": 10.0},
        {"noise_sigma": 20.0},
        {"blur_sigma_px": 0.0},
        {"blur_sigma_px": 2.5},
        {"drift_um_per_min": 60.0},
        {"vessel_axis": "vertical"},
        {"illumination_gradient": 0.5, "noise_sigma": 10.0, "blur_sigma_px": 2.0},
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "default",
)
def test_outer_diameter_within_half_a_pixel_rms_of_the_truth(overrides):
    config = CameraConfig(**overrides)
    # 25 s between frames: the drift sweeps its whole period (+-48 px at 60 µm/min).
    frames, outer_px, inner_px, _ = bench.sequence(24, config, seed=5, frame_interval_s=25.0)
    table = track_frames(frames)
    assert table["outer_diameter"].notna().all()
    assert _rms(table["outer_diameter"] - outer_px) <= 0.5
    assert table["confidence"].min() > 0.8


def test_default_camera_accuracy_outer_and_inner():
    frames, outer_px, inner_px, _ = bench.sequence(30, CameraConfig(), seed=6)
    table = track_frames(frames)
    assert _rms(table["outer_diameter"] - outer_px) < 0.1
    assert abs(np.mean(table["outer_diameter"] - outer_px)) < 0.05
    assert _rms(table["inner_diameter"] - inner_px) < 1.0


@pytest.mark.parametrize(
    "overrides", [{}, {"noise_sigma": 0.0, "lumen_texture": 0.0}], ids=["default", "clean"]
)
def test_thin_wall_inner_edge_at_the_quickstart_resolution(overrides):
    # The quickstart camera (320 x 240, 4 µm/px, blur 1 px) and a dilated vessel: a 36-44 µm
    # wall is 9-11 px, so the wall's brightening ends 2.2-2.8 px (its inner quarter) outside
    # the lumen step. A derivative as wide as the outer edges' (1.5 px) merges the two and read
    # these inner diameters 2.5-3 px too wide; resolved, what is left is the lumen texture's
    # scatter (about ±1 px per line, averaged over 24 lines) and 0.1 px of sampling bias.
    config = CameraConfig(width_px=320, height_px=240, um_per_px=4.0, **overrides)
    rng = np.random.default_rng(8)
    outer_um = rng.uniform(700.0, 730.0, 16)
    inner_um = outer_um - 2 * rng.uniform(36.0, 44.0, 16)
    frames = np.stack(
        [
            render_frame(o, i, config=config, rng=rng, t_s=25.0 * k)
            for k, (o, i) in enumerate(zip(outer_um, inner_um, strict=True))
        ]
    )
    error = track_frames(frames)["inner_diameter"].to_numpy() - inner_um / 4.0
    assert abs(np.mean(error)) < 0.3
    assert _rms(error) < 0.5


def test_inner_scale_settings_are_checked():
    for field in ("inner_sigma_wall_fraction", "min_inner_sigma_px"):
        with pytest.raises(InputError, match=f"TrackerSettings.{field}"):
            TrackerSettings(**{field: 0.0})


def test_microns_scale_and_units():
    config = CameraConfig()
    frames, outer_px, _, _ = bench.sequence(6, config, seed=7)
    in_px = track_frames(frames)
    in_um = track_frames(frames, um_per_px=config.um_per_px)
    for column in ("outer_diameter", "inner_diameter", "center", "outer_spread"):
        np.testing.assert_allclose(in_um[column], config.um_per_px * in_px[column])
    np.testing.assert_allclose(in_um["confidence"], in_px["confidence"])
    assert in_um.attrs["units"]["outer_diameter"] == "um"
    assert in_px.attrs["units"]["outer_diameter"] == "px"
    assert list(in_um.columns) == list(COLUMNS_UNITS)
    assert in_um.index.name == "frame" and list(in_um.index) == list(range(6))


def test_centre_and_edges_match_the_cameras_convention():
    config = CameraConfig(vessel_axis="vertical")
    offsets_um = np.linspace(-60.0, 60.0, 7)
    frames = np.stack(
        [
            render_frame(
                520.0, 430.0, config=config, rng=np.random.default_rng(k), center_offset_um=c
            )
            for k, c in enumerate(offsets_um)
        ]
    )
    truth = np.array(
        [edge_positions_px(520.0, 430.0, config=config, center_offset_um=c) for c in offsets_um]
    )
    table = track_frames(frames)
    np.testing.assert_allclose(table["center"], truth[:, [0, 3]].mean(axis=1), atol=0.05)
    edges = detect_edges(frames)
    np.testing.assert_allclose(np.median(edges.outer_low_px, axis=1), truth[:, 0], atol=0.15)
    np.testing.assert_allclose(np.median(edges.outer_high_px, axis=1), truth[:, 3], atol=0.15)
    np.testing.assert_allclose(np.median(edges.inner_low_px, axis=1), truth[:, 1], atol=0.6)
    np.testing.assert_allclose(np.median(edges.inner_high_px, axis=1), truth[:, 2], atol=0.6)


def test_tilted_vessel_diameter_is_perpendicular_to_its_axis():
    big = CameraConfig(width_px=900, height_px=700, noise_sigma=0.0, lumen_texture=0.0)
    frame = render_frame(500.0, 420.0, config=big, rng=np.random.default_rng(0))
    angle_deg = 6.0
    rotation = cv2.getRotationMatrix2D((450.0, 350.0), angle_deg, 1.0)
    rotated = cv2.warpAffine(frame, rotation, (900, 700), flags=cv2.INTER_CUBIC)
    crop = rotated[110:590, 130:770]
    table = track_frames(crop[None], axis="horizontal")
    assert abs(abs(table["tilt_deg"].iloc[0]) - angle_deg) < 0.2
    assert abs(table["outer_diameter"].iloc[0] - 250.0) < 0.5  # 500 µm at 2 µm/px


def test_axis_found_from_the_image():
    for axis in ("horizontal", "vertical"):
        config = CameraConfig(vessel_axis=axis, illumination_gradient=0.5)
        frame = render_frame(400.0, 330.0, config=config, rng=np.random.default_rng(1))
        assert detect_axis(frame) == axis


@pytest.mark.parametrize("vertical", [False, True], ids=["horizontal", "vertical"])
@pytest.mark.parametrize(("kind", "seed"), [("cannula", 0), ("cannula", 7), ("all", 7), ("all", 9)])
def test_axis_found_past_a_cannula_and_its_tie(kind, seed, vertical):
    # The tie across the vessel made the frame's projections point the wrong way (these four
    # scenes gave the wrong axis); the tie has no lumen, the vessel has.
    scene = scenes.render(kind, seed, n_frames=1, vertical=vertical)
    assert detect_axis(scene.frames[0]) == scene.axis


def _pinned_sequence(n_frames: int, seed: int, **pin) -> tuple[np.ndarray, np.ndarray]:
    """``bench.sequence`` of a horizontal vessel with a dissection pin (``bench.add_pin``
    options ``pin``) by the low wall of every frame: (frames, true outer diameters px)."""
    frames, outer_px, _, edges = bench.sequence(n_frames, CameraConfig(), seed=seed)
    pinned = [bench.add_pin(f, e, True, **pin) for f, e in zip(frames, edges, strict=True)]
    return np.stack(pinned), outer_px


def test_roi_limits_the_scan_lines():
    pinned, outer_px = _pinned_sequence(4, seed=8, gap_px=2.0, tip_along=0.3)
    table = track_frames(pinned, roi=(320, 0, 640, 480))  # the pin lies left of x = 200
    assert _rms(table["outer_diameter"] - outer_px) < 0.1
    geometry = detect_edges(pinned, roi=(320, 0, 640, 480)).geometry
    assert geometry.line_start_px.min() >= 320


# --- hard synthetic frames -----------------------------------------------------------------


@pytest.mark.parametrize("axis", ["horizontal", "vertical"])
def test_pin_bubbles_and_focus_drift(axis):
    frames, outer_px, inner_px = bench.hard_frames(30, CameraConfig(vessel_axis=axis), seed=3)
    table = track_frames(frames)
    assert table["outer_diameter"].notna().all()
    assert _rms(table["outer_diameter"] - outer_px) < 0.5  # VasoTracker 2: ~2.3 px
    assert np.max(np.abs(table["outer_diameter"] - outer_px)) < 2.0


def test_a_pin_in_nearly_half_the_lines_is_rejected():
    pinned, outer_px = _pinned_sequence(6, seed=9, gap_px=3.0, angle_deg=6.0)
    table = track_frames(pinned)
    assert _rms(table["outer_diameter"] - outer_px) < 0.2


# --- temporal consistency and confidence ---------------------------------------------------


def _series(outer_um: np.ndarray) -> np.ndarray:
    config = CameraConfig()
    rng = np.random.default_rng(4)
    return np.stack([render_frame(o, o - 80.0, config=config, rng=rng) for o in outer_um])


def test_single_frame_jump_is_flagged_or_rejected_but_a_contraction_is_not():
    outer_um = np.concatenate([np.full(10, 500.0), np.linspace(500.0, 380.0, 6), np.full(8, 380.0)])
    spiked = outer_um.copy()
    spiked[5] = 560.0  # one frame 30 px off both neighbours
    frames = _series(spiked)
    flagged = track_frames(frames)
    assert flagged["jump"].tolist() == [k == 5 for k in range(outer_um.size)]
    plain = track_frames(frames, settings=TrackerSettings(jump_mad=1e9))
    assert flagged["confidence"].iloc[5] == pytest.approx(0.5 * plain["confidence"].iloc[5])
    rejected = track_frames(frames, settings=TrackerSettings(jumps="reject"))
    assert np.isnan(rejected["outer_diameter"].iloc[5])
    assert rejected["outer_diameter"].drop(index=5).notna().all()
    assert rejected["inner_missing_reason"].iloc[5] == diameter.INNER_JUMP
    assert (flagged["inner_missing_reason"] == diameter.INNER_MEASURED).all()


def test_a_wall_that_jumps_for_one_frame_is_flagged_though_the_diameter_does_not():
    # Frame 6: both walls 20 px down (the edges found on something else, or a glitch of the
    # image), the diameter unchanged; a real vessel does not move 20 px and back in a frame.
    rng = np.random.default_rng(3)
    top = 180.0 + 0.1 * rng.standard_normal(12)
    top[6] += 20.0
    frames = np.stack(
        [
            _band_frame([(t, t + 12, 0.55), (t + 12, t + 108, 0.93), (t + 108, t + 120, 0.55)], rng)
            for t in top
        ]
    )
    table = track_frames(frames, axis="horizontal")
    assert np.ptp(table["outer_diameter"]) < 0.5
    assert table["jump"].tolist() == [k == 6 for k in range(12)]
    rejected = track_frames(frames, axis="horizontal", settings=TrackerSettings(jumps="reject"))
    assert rejected["outer_diameter"].isna().tolist() == [k == 6 for k in range(12)]


def test_optional_running_median():
    outer_um = np.full(9, 500.0)
    outer_um[4] = 540.0
    frames = _series(outer_um)
    smoothed = track_frames(frames, settings=TrackerSettings(smooth_frames=3))
    assert abs(smoothed["outer_diameter"].iloc[4] - 250.0) < 0.2
    assert track_frames(frames)["outer_diameter"].iloc[4] == pytest.approx(270.0, abs=0.2)


def test_vessel_partly_out_of_view_gives_nan():
    config = CameraConfig()
    offsets_um = [0.0, 330.0, -330.0]  # 600 µm vessel: one wall beyond the frame's edge
    frames = np.stack(
        [
            render_frame(
                600.0, 520.0, config=config, rng=np.random.default_rng(0), center_offset_um=c
            )
            for c in offsets_um
        ]
    )
    table = track_frames(frames)
    assert table["outer_diameter"].iloc[0] == pytest.approx(300.0, abs=0.2)
    assert table["outer_diameter"].iloc[1:].isna().all()
    assert (table["confidence"].iloc[1:] == 0).all()


def test_confidence_falls_with_contrast_and_a_blank_frame_gives_nan():
    config = CameraConfig(noise_sigma=3.0)
    frame = render_frame(500.0, 420.0, config=config, rng=np.random.default_rng(2))
    faint = (200 + (frame.astype(np.float32) - 200) * 0.08).astype(np.uint8)
    rng = np.random.default_rng(3)
    faint = np.clip(faint + rng.normal(0, 3, faint.shape), 0, 255).astype(np.uint8)
    blank = np.clip(200 + rng.normal(0, 3, frame.shape), 0, 255).astype(np.uint8)
    table = track_frames(np.stack([frame, faint, blank]), axis="horizontal")
    assert table["confidence"].iloc[0] > 0.95
    assert 0 < table["confidence"].iloc[1] < table["confidence"].iloc[0]
    assert np.isnan(table["outer_diameter"].iloc[2]) and table["confidence"].iloc[2] == 0


# --- real artery video ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def artery():
    return track_video(ARTERY / "artery_every5th.tif", progress=False), pd.read_csv(
        ARTERY / "vasotracker2_output_every5th.csv"
    )


@needs_artery
def test_real_artery_every_frame_tracked(artery):
    ours, _ = artery
    assert len(ours) == 120
    assert ours[["outer_diameter", "inner_diameter"]].notna().all().all()
    assert ours["confidence"].min() > 0.7


@needs_artery
def test_real_artery_against_vasotracker(artery):
    ours, theirs = artery
    outer = ours["outer_diameter"].to_numpy()
    vt_outer = theirs["avg_outer_diam_px"].to_numpy()
    # Same course: the two traces move together frame by frame. (VasoTracker reads 4.8 %
    # wider: its smoothing, see test_vasotracker_gap_is_its_smoothing.)
    assert np.corrcoef(outer, vt_outer)[0, 1] > 0.99
    # The constriction: timing (original frame ~275, index ~55) and relative depth.
    low = int(np.argmin(outer))
    assert 50 <= low <= 62
    depth = outer[low] / np.median(outer[:10])
    vt_depth = vt_outer.min() / np.median(vt_outer[:10])
    assert abs(depth - vt_depth) < 0.03
    # The inner diameter is kept at full constriction, close to VasoTracker's.
    inner = ours["inner_diameter"].to_numpy()
    assert np.all(np.isfinite(inner[low - 3 : low + 4]))
    assert ours["inner_confidence"].iloc[low - 3 : low + 4].min() > 0.7
    assert abs(inner[low] - theirs["avg_inner_diam_px"].iloc[low]) < 8


@needs_artery
def test_real_artery_inner_diameter_within_3_percent_of_vasotracker(artery):
    # Inner edges found by walking inwards from the wall read this artery's inner median
    # 1.096 of VasoTracker 2's; the acceptance is 3 %.
    ours, theirs = artery
    ratio = ours["inner_diameter"].median() / theirs["avg_inner_diam_px"].median()
    assert abs(ratio - 1) < 0.03
    assert (ours["inner_missing_reason"] == diameter.INNER_MEASURED).all()


@pytest.fixture(scope="module")
def artery_frames():
    return np.concatenate(list(read_chunks(ARTERY / "artery_every5th.tif"))), pd.read_csv(
        ARTERY / "vasotracker2_output_every5th.csv"
    )


def test_vasotracker_rule_reads_wide_on_simulated_walls():
    # VasoTracker 2's edge rule with its default 21-px boxcars, on walls of known diameter.
    frames, outer_px, *_ = bench.sequence(12, CameraConfig(vessel_axis="vertical"), seed=2)
    assert np.mean(bench.vasotracker_rule(frames)[2] - outer_px) > 8.0
    assert abs(np.mean(bench.vasotracker_rule(frames, smooth_px=5)[2] - outer_px)) < 0.5


@needs_artery
def test_vasotracker_gap_is_its_smoothing(artery_frames):
    frames, theirs = artery_frames
    _, edges, mean = bench.vasotracker_rule(frames)
    # The rewritten rule is VasoTracker's: it gives its per-line and mean outer diameters.
    per_line = edges[..., 1] - edges[..., 0]
    assert np.mean(per_line == theirs[[f"od_line{k}" for k in range(10)]].to_numpy()) > 0.99
    np.testing.assert_allclose(mean, theirs["avg_outer_diam_px"], atol=0.06)
    # With a boxcar narrow enough to be unbiased on simulated walls it agrees with ELPS.
    ours = np.median(track_frames(frames)["outer_diameter"])
    assert abs(ours / np.median(bench.vasotracker_rule(frames, smooth_px=5)[2]) - 1) < 0.01


def test_faint_outer_layer_is_measured_but_not_taken_for_the_wall():
    config = CameraConfig()
    plain, outer_px, *_ = bench.sequence(12, config, seed=4)
    layered, _ = bench.layered_sequence(12, config, seed=4, width_px=4.0)
    assert not bench.outer_layer(plain, detect_edges(plain)).found.any()
    layer = bench.outer_layer(layered, detect_edges(layered))
    assert layer.found.all()
    assert np.max(np.abs(layer.width_px - 4.0)) < 0.75
    # The tracker's outer edge stays on the wall itself (docs/diameter.md: outer boundary).
    assert _rms(track_frames(layered)["outer_diameter"] - outer_px) < 0.5


@needs_artery
def test_real_artery_outer_layer_is_lost_to_a_little_defocus_the_wall_edge_is_not(
    artery_frames,
):
    frames = artery_frames[0][:40]
    layer = bench.outer_layer(frames, detect_edges(frames))
    assert layer.found.mean() > 0.5
    assert 3.0 < np.median(layer.width_px[layer.found]) < 6.0
    blurred = np.stack([bench.defocus(frame, 2.0) for frame in frames])
    assert bench.outer_layer(blurred, detect_edges(blurred)).found.mean() < 0.2
    sharp_px, blurred_px = (np.median(track_frames(f)["outer_diameter"]) for f in (frames, blurred))
    assert abs(blurred_px - sharp_px) < 1.5


# --- video input ---------------------------------------------------------------------------


def _small_frames(n: int = 12) -> np.ndarray:
    config = CameraConfig(width_px=320, height_px=240, um_per_px=4.0)
    rng = np.random.default_rng(0)
    return np.stack(
        [render_frame(500.0 + 5 * k, 420.0 + 5 * k, config=config, rng=rng) for k in range(n)]
    )


def _camera_folder(path, frames, codec="Y800"):
    with VideoWriter(path, 30.0, 320, 240, codec=codec, segment_frames=5) as w:
        for frame in frames:
            assert w.write(frame) is not None
    return path


@pytest.mark.parametrize(("codec", "workers"), [("Y800", 1), ("Y800", 2), ("FFV1", None)])
def test_track_video_camera_folder_matches_in_memory(tmp_path, codec, workers):
    # 12 frames in segments of 5: with 2 workers each process tracks whole segments
    frames = _small_frames()
    camera = _camera_folder(tmp_path / "camera", frames, codec)
    assert [p.name for p in sorted(camera.glob("*.avi"))] == [
        "video_0000.avi",
        "video_0001.avi",
        "video_0002.avi",
    ]
    from_video = track_video(camera, um_per_px=4.0, chunk_frames=4, workers=workers, progress=False)
    in_memory = track_frames(frames, um_per_px=4.0)
    pd.testing.assert_frame_equal(from_video, in_memory)


def _cut_frame_short(segment: Path, k: int, n_bytes: int = 1000) -> None:
    """Make frame ``k`` of an AVI segment undecodable: its chunk (header and index entry)
    says ``n_bytes``, too few for a raw frame (FFmpeg: 'Invalid buffer size')."""
    data = bytearray(segment.read_bytes())
    movi, idx1 = data.index(b"movi"), data.index(b"idx1")
    entry = idx1 + 8 + 16 * k  # (tag, flags, offset from movi, size)
    offset = int.from_bytes(data[entry + 8 : entry + 12], "little")
    for at in (movi + offset + 4, entry + 12):
        data[at : at + 4] = n_bytes.to_bytes(4, "little")
    segment.write_bytes(bytes(data))


def test_track_video_stops_at_a_frame_that_does_not_decode_with_any_workers(tmp_path):
    # frame 7 (the third of the second segment) does not decode: the video reader stops
    # there, and the parallel tracking drops the later segments too, so both give frames 0-6
    frames = _small_frames()
    camera = _camera_folder(tmp_path / "camera", frames)
    _cut_frame_short(camera / "video_0001.avi", 2)
    expected = track_frames(frames[:7])
    for workers in (1, 2):
        pd.testing.assert_frame_equal(track_video(camera, workers=workers), expected)


def test_track_video_in_a_daemonic_process_starts_no_workers(tmp_path, monkeypatch):
    # a Dask worker is daemonic and may not start processes: tracking stays in it
    frames = _small_frames()
    camera = _camera_folder(tmp_path / "camera", frames)
    monkeypatch.setattr(
        diameter.multiprocessing, "current_process", lambda: type("P", (), {"daemon": True})()
    )

    def no_pool(*args, **kwargs):
        raise AssertionError("a process pool was started")

    monkeypatch.setattr(diameter, "ProcessPoolExecutor", no_pool)
    pd.testing.assert_frame_equal(track_video(camera, workers=2), track_frames(frames))


@pytest.mark.parametrize("workers", [0, -1, 1.5, "2"])
def test_track_video_refuses_bad_workers(tmp_path, workers):
    camera = _camera_folder(tmp_path / "camera", _small_frames())
    with pytest.raises(InputError, match="workers: expected an integer >= 1 or None"):
        track_video(camera, workers=workers)


def test_track_video_single_file_and_tiff(tmp_path):
    frames = _small_frames()
    avi = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(avi), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (320, 240), False)
    for frame in frames:
        writer.write(frame)
    writer.release()
    tif = tmp_path / "clip.tif"
    assert cv2.imwritemulti(str(tif), list(frames))
    in_memory = track_frames(frames)
    for source in (avi, tif):
        assert sum(len(c) for c in read_chunks(source, chunk_frames=5)) == len(frames)
        pd.testing.assert_frame_equal(track_video(source, chunk_frames=5), in_memory)


def test_unreadable_or_missing_video_names_the_file(tmp_path):
    garbage = tmp_path / "broken.avi"
    garbage.write_bytes(b"not a video" * 100)
    with pytest.raises(InputError, match="broken.avi"):
        track_video(garbage)
    bad_tif = tmp_path / "broken.tif"
    bad_tif.write_bytes(b"II*\x00garbage")
    with pytest.raises(InputError, match="broken.tif"):
        track_video(bad_tif)
    with pytest.raises(InputError, match="missing.avi"):
        track_video(tmp_path / "missing.avi")
    (tmp_path / "empty_camera").mkdir()
    with pytest.raises(InputError, match="empty_camera"):
        track_video(tmp_path / "empty_camera")


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("frames", "message"),
    [
        (np.zeros((2, 64, 64), np.float32), "frames: expected dtype uint8"),
        (np.zeros((2, 64, 64, 3), np.uint8), r"frames: expected shape \(n, h, w\)"),
        (np.zeros((0, 64, 64), np.uint8), r"frames: expected shape \(n, h, w\)"),
        ([[1, 2], [3, 4]], "frames: expected a numpy array"),
    ],
)
def test_bad_frames(frames, message):
    with pytest.raises(InputError, match=message):
        track_frames(frames)


def test_bad_arguments():
    frames = np.full((1, 64, 64), 200, np.uint8)
    cases = [
        ({"um_per_px": 0.0}, "um_per_px"),
        ({"um_per_px": float("nan")}, "um_per_px"),
        ({"axis": "diagonal"}, "axis"),
        ({"roi": (10, 10, 5, 5)}, "roi"),
        ({"roi": (0, 0, 100, 64)}, "roi"),
        ({"roi": (0, 0, 10, 64), "axis": "vertical"}, "roi"),
        ({"n_lines": 0}, "n_lines"),
        ({"settings": {"band_px": 8}}, "settings"),
    ]
    for kwargs, name in cases:
        with pytest.raises(InputError, match=name):
            track_frames(frames, **kwargs)
    for field, value in [
        ("band_px", 0),
        ("edge_fraction", 1.5),
        ("jumps", "drop"),
        ("min_wall_px", -1),
    ]:
        with pytest.raises(InputError, match=f"TrackerSettings.{field}"):
            TrackerSettings(**{field: value})
    with pytest.raises(InputError, match="chunk_frames"):
        next(read_chunks("anything.avi", chunk_frames=0))


# --- distractor family (benchmarks/scenes.py: a renderer independent of the sim camera) --


FAMILY_SEEDS = (0, 1)


@pytest.mark.parametrize("seed", FAMILY_SEEDS)
@pytest.mark.parametrize("kind", scenes.KINDS)
def test_distractor_family_meets_the_acceptance(kind, seed):
    # A line 3-150 px outside a wall at 0-40 degrees, bubbles on the wall, a cannula and its
    # tie at one end, halo rings, vignetting, fast contractions, defocus, noise, 12/16 bits,
    # thin (2-4 px) low-contrast walls.
    scene = scenes.render(kind, seed, n_frames=12)
    errors = scenes.errors(scene, track_frames(scene.frames, axis=scene.axis))
    limits = {"outer_rms_px": 0.5, "outer_worst_px": 2.0, "inner_rms_px": 1.0}
    assert errors["inner_coverage"] >= 0.98
    for name, limit in limits.items():
        assert errors[name] <= limit, (name, errors)


def _thin_wall_errors(seeds, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Outer and inner errors (px) of every frame of the thin-wall scenes of ``seeds``."""
    outer, inner = [], []
    for seed in seeds:
        scene = scenes.render("thin_wall", seed, n_frames=n_frames)
        table = track_frames(scene.frames, axis=scene.axis)
        outer.append(table["outer_diameter"].to_numpy() - scene.outer_px)
        inner.append(table["inner_diameter"].to_numpy() - scene.inner_px)
    return np.concatenate(outer), np.concatenate(inner)


def test_thin_wall_inner_edge_follows_the_wall_along_the_axis():
    # A 2-4 px wall only 6-12 % darker than a coarsely textured lumen: walking out from the
    # centre stops on a dark speck of the texture on most lines (the inner diameter was
    # 30-200 px too small); the path of the wall's edges along the axis keeps to the wall.
    _, inner = _thin_wall_errors((0, 2), n_frames=8)
    assert np.isfinite(inner).all()
    assert _rms(inner) <= 1.0


@pytest.mark.slow
def test_thin_wall_inner_edge_found_along_the_axis():
    # Ten scenes (120 frames): before the path along the axis no frame had its inner
    # diameter within 1 px and 73 % their outer one. What is reached now (docs/diameter.md;
    # seeds 5 and 9 lose frames in step 2, seed 3 is 0.8 px wide).
    outer, inner = _thin_wall_errors(range(10), n_frames=12)
    with np.errstate(invalid="ignore"):
        assert np.mean(np.abs(outer) <= 1.0) >= 0.85
        assert np.mean(np.abs(inner) <= 1.0) >= 0.75


DEFOCUS_SEEDS = (3, 5, 24, 28)
"""Defocus scenes whose walls (5-12 px) are only 2-3 widths of the blur (PSF 2.9-3.9 px)."""


@pytest.mark.parametrize("seed", DEFOCUS_SEEDS)
def test_walls_a_few_blur_widths_thick_are_fitted_as_blurred_walls(seed):
    # The two edges' lobes of the derivative repel each other: before the fit of the blurred
    # wall model (step 3) these read 0.8-1.9 px RMS too wide (worst 1.3-2.3 px) and the inner
    # diameter 0.9-2.1 px too narrow; a flat wall between two steps does not hold a shaded
    # wall.
    scene = scenes.render("defocus", seed, n_frames=12)
    errors = scenes.errors(scene, track_frames(scene.frames, axis=scene.axis))
    assert errors["outer_rms_px"] <= 0.5 and errors["outer_worst_px"] <= 1.0, errors
    assert errors["inner_coverage"] == 1.0 and errors["inner_rms_px"] <= 1.5, errors


def _shaded_wall_frame(blur_px: float, rng) -> np.ndarray:
    """A 640 x 480 frame of a horizontal vessel: walls 6 px thick from y = 180 and to y =
    300, transmission 0.5 at their outer edge rising linearly to 0.65 at the inner one, lumen
    0.92; blurred by ``blur_px``, 200 grey levels, noise 1."""
    y = np.arange(480, dtype=np.float64)[:, None] + 0.5
    depth = np.minimum(y - 180, 300 - y)  # from the nearer outer edge, inwards
    wall = 0.5 + 0.15 * np.clip(depth / 6, 0, 1)
    image = np.where(depth < 0, 1.0, np.where(depth < 6, wall, 0.92)) * np.ones((1, 640))
    image = cv2.GaussianBlur(image.astype(np.float32), (0, 0), blur_px) * 200
    return np.clip(np.round(image + rng.normal(0, 1, image.shape)), 0, 255).astype(np.uint8)


def test_a_shaded_wall_under_heavy_blur_keeps_its_edges():
    # Walls of 6 px under a PSF of 3 px: the derivative's peaks stand 0.7 px outside the
    # outer edges and 1 px inside the inner ones; the fitted model puts them back.
    rng = np.random.default_rng(3)
    frames = np.stack([_shaded_wall_frame(3.0, rng) for _ in range(4)])
    table = track_frames(frames, axis="horizontal")
    np.testing.assert_allclose(table["outer_diameter"], 120.0, atol=0.3)
    np.testing.assert_allclose(table["inner_diameter"], 108.0, atol=0.6)


PARALLEL_SEEDS = tuple(range(2, 10))
"""Further seeds of the parallel line (the family test has 0 and 1): 5-150 px outside a
wall, 0-5 degrees to it, darker than it, the gap widening as the vessel contracts."""


@pytest.mark.parametrize("seed", PARALLEL_SEEDS)
def test_a_dark_line_parallel_to_the_wall_is_not_taken_for_it(seed):
    # The real suture case: the outermost (and darkest) edge beside the vessel is a line with
    # background between it and the wall; taken as the wall it read 75-145 px too wide.
    scene = scenes.render("parallel_line", seed, n_frames=8)
    errors = scenes.errors(scene, track_frames(scene.frames, axis=scene.axis))
    assert errors["inner_coverage"] == 1.0
    assert errors["outer_rms_px"] <= 0.5 and errors["outer_worst_px"] <= 2.0, errors
    assert errors["inner_rms_px"] <= 1.0, errors


def _band_frame(bands: list[tuple[float, float, float]], rng) -> np.ndarray:
    """A 640 x 480 frame of horizontal bands (top px, bottom px, transmission) on a bright
    background, blurred by 1 px, noise 2 grey levels."""
    y = np.arange(480, dtype=np.float64)[:, None]
    image = np.ones((480, 640))
    for top, bottom, transmission in bands:
        cover = np.clip(np.minimum(y + 1, bottom) - np.maximum(y, top), 0, 1)
        image -= (1 - transmission) * cover
    image = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0) * 200
    return np.clip(np.round(image + rng.normal(0, 2, image.shape)), 0, 255).astype(np.uint8)


def test_inner_missing_reason_says_why_the_inner_diameter_is_missing():
    rng = np.random.default_rng(0)
    frames = np.stack(
        [
            _band_frame([(180, 192, 0.55), (192, 288, 0.93), (288, 300, 0.55)], rng),  # open
            _band_frame([(220, 260, 0.55)], rng),  # walls met: one dark band
            np.clip(200 + rng.normal(0, 2, (480, 640)), 0, 255).astype(np.uint8),  # none
        ]
    )
    table = track_frames(frames, axis="horizontal")
    np.testing.assert_allclose(table["outer_diameter"].iloc[:2], [120.0, 40.0], atol=0.2)
    assert table["inner_diameter"].iloc[0] == pytest.approx(96.0, abs=0.3)
    assert table["inner_diameter"].iloc[1:].isna().all()
    assert table["inner_missing_reason"].tolist() == [
        diameter.INNER_MEASURED,
        diameter.INNER_LUMEN_CLOSED,
        diameter.INNER_NO_VESSEL,
    ]
    assert set(diameter.INNER_MISSING_REASONS) == set(range(5))
    assert table.attrs["units"]["inner_missing_reason"] == "code"


def test_sixteen_bit_frames_keep_their_precision():
    # The same scene at 16 bits and cut to 8 bits: the tracker reads the 16-bit frames as they
    # are (no collapse to 8 bits), and both give the same diameters within the noise.
    scene = scenes.render("16bit", 0, n_frames=6)
    wide = track_frames(scene.frames, axis="horizontal")
    narrow = track_frames((scene.frames >> 8).astype(np.uint8), axis="horizontal")
    assert _rms(wide["outer_diameter"] - scene.outer_px) < 0.3
    assert _rms(narrow["outer_diameter"] - wide["outer_diameter"]) < 0.3
    with pytest.raises(InputError, match="uint8 .* or uint16"):
        track_frames(scene.frames.astype(np.int32))


def test_the_wall_model_fit_recovers_the_edges_and_blur_of_model_walls():
    """Three walls of the model itself (:func:`_wall_basis`): background 1, a wall 0.6
    darker from its outer edge at 0 to its inner edge at 5, 6 or 7 px, a lumen 0.3 above the
    wall, blurred by a Gaussian of 1.5 px; measured 0.5 px too thick (as blur makes them).
    The fit gives the edges and the blur back, free or with the blur given."""
    t = np.arange(-8.0, 16.0)
    inner_px = np.array([5.0, 6.0, 7.0])
    sigma_px = np.full(3, 1.5)
    y = diameter._wall_basis(t, np.zeros(3), inner_px, sigma_px) @ [1.0, -0.6, 0.0, 0.3]
    for sigma in (None, sigma_px):
        outer, inner, blur = diameter._fit_wall(t, y, np.ones_like(y), inner_px + 0.5, sigma)
        np.testing.assert_allclose(outer, 0.0, atol=1e-3)
        np.testing.assert_allclose(inner, inner_px, atol=1e-3)
        np.testing.assert_allclose(blur, 1.5, atol=1e-3)


def test_a_walls_dark_band_ends_where_the_profile_is_back_above_half_way():
    """Window [0, 20): background 1 (the brightest of its outer half), a suture (0.2) at
    u = 3-5 and the wall (0.3, darkest at u = 12) in its inner half. Walking out from the
    wall the profile is back above 0.65 at u = 11: the outer edge is searched from there
    less the derivative's reach (2 sigma = 2 px), u = 9; the suture is not the wall."""
    side = np.ones(30)
    side[3:6] = 0.2
    side[12:17] = 0.3
    start = diameter._wall_band(side[None, None], np.array([[0.0]]), np.array([[20.0]]), 1.0)
    assert start.tolist() == [[9]]
