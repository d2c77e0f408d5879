"""Specifications of the simulated bright-field camera (image model, clock, exposures, drops)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import truncnorm

from elps.acquisition.config import CameraConfig
from elps.acquisition.sim.camera import (
    BACKGROUND_GREY,
    DRIFT_PERIOD_S,
    JITTER_TRUNCATION,
    LUMEN_TRANSMISSION,
    WALL_INNER_TRANSMISSION,
    WALL_OUTER_TRANSMISSION,
    CameraClock,
    SimCamera,
    drift_offset_um,
    edge_positions_px,
    render_frame,
)
from elps.errors import InputError

CLEAN = {"noise_sigma": 0.0, "lumen_texture": 0.0}


def _crossing(profile: np.ndarray, level: float, near: float) -> float:
    """Where a profile sampled at pixel centres (i + 0.5) crosses ``level`` near ``near``."""
    for i in range(int(near) - 4, int(near) + 4):
        a, b = profile[i] - level, profile[i + 1] - level
        if a == 0 or a * b < 0:
            return i + 0.5 + a / (a - b)
    raise AssertionError(f"profile does not cross {level} near {near}")


def _measured_edges(image: np.ndarray, truth: tuple[float, ...]) -> list[float]:
    """The four edges of a horizontal vessel, from the axis-averaged profile.

    Outer edges: half-way between the background and the wall-edge brightness; inner edges:
    half-way between the inner wall and the lumen brightness; the illumination at an edge is
    interpolated linearly between the background 8 px outside each outer edge.
    """
    profile = image.astype(float).mean(axis=1)
    rows = [int(truth[0]) - 8, int(truth[3]) + 8]
    edges = []
    for i, edge in enumerate(truth):
        illumination = np.interp(edge, np.add(rows, 0.5), profile[rows])
        if i in (0, 3):
            level = illumination * (1 + WALL_OUTER_TRANSMISSION) / 2
        else:
            level = illumination * (WALL_INNER_TRANSMISSION + LUMEN_TRANSMISSION) / 2
        edges.append(_crossing(profile, level, edge))
    return edges


@pytest.mark.parametrize(
    ("outer_um", "inner_um", "t_s", "offset_um", "blur_sigma_px"),
    [
        (720.0, 640.0, 0.0, 0.0, 1.0),  # default vessel, edges on pixel boundaries
        (701.3, 633.7, 0.0, 1.1, 1.0),  # edges at non-integer pixel positions
        (555.55, 480.9, DRIFT_PERIOD_S / 4, -7.3, 1.0),  # peak drift offset
        (300.25, 260.9, 33.3, 0.0, 1.0),  # small vessel, 10 px walls
        (612.7, 541.1, 5.0, 0.37, 2.5),  # strong blur
    ],
)
def test_edges_of_noise_free_frame_are_at_true_diameters(
    outer_um, inner_um, t_s, offset_um, blur_sigma_px
):
    config = CameraConfig(blur_sigma_px=blur_sigma_px, **CLEAN)
    image = render_frame(
        outer_um,
        inner_um,
        config=config,
        rng=np.random.default_rng(0),
        t_s=t_s,
        center_offset_um=offset_um,
    )
    truth = edge_positions_px(
        outer_um, inner_um, config=config, t_s=t_s, center_offset_um=offset_um
    )
    measured = _measured_edges(image, truth)
    np.testing.assert_allclose(measured, truth, atol=0.05)
    outer_diameter_um = (measured[3] - measured[0]) * config.um_per_px
    inner_diameter_um = (measured[2] - measured[1]) * config.um_per_px
    assert outer_diameter_um == pytest.approx(outer_um, abs=0.1 * config.um_per_px)
    assert inner_diameter_um == pytest.approx(inner_um, abs=0.1 * config.um_per_px)


def test_outer_edges_of_default_frames_are_at_true_diameters_on_average_along_axis():
    config = CameraConfig()
    rng = np.random.default_rng(1)
    truth = edge_positions_px(688.8, 610.2, config=config, t_s=12.0)
    image = render_frame(688.8, 610.2, config=config, rng=rng, t_s=12.0)
    measured = _measured_edges(image, truth)
    np.testing.assert_allclose([measured[0], measured[3]], [truth[0], truth[3]], atol=0.1)


def test_edge_pixel_is_area_sampled_without_blur():
    config = CameraConfig(blur_sigma_px=0.0, illumination_gradient=0.0, **CLEAN)
    # outer edge at row 240 - 100.3 = 139.7: row 139 is 30 % wall, 70 % background
    image = render_frame(401.2, 300.0, config=config, rng=np.random.default_rng(0))
    expected = BACKGROUND_GREY * (0.7 + 0.3 * WALL_OUTER_TRANSMISSION)
    assert image[139, 0] == round(expected)
    assert image[138, 0] == round(BACKGROUND_GREY)
    assert image[140, 0] == round(BACKGROUND_GREY * WALL_OUTER_TRANSMISSION)


def test_wall_is_darker_than_lumen_which_is_darker_than_background():
    config = CameraConfig()
    image = render_frame(720.0, 640.0, config=config, rng=np.random.default_rng(2)).astype(float)
    outer_low, inner_low, inner_high, outer_high = edge_positions_px(720.0, 640.0, config=config)
    rows = np.arange(config.height_px) + 0.5
    background = image[(rows < outer_low - 3) | (rows > outer_high + 3)].mean()
    wall = image[((rows > outer_low + 2) & (rows < inner_low - 2))].mean()
    lumen = image[(rows > inner_low + 3) & (rows < inner_high - 3)].mean()
    assert wall < lumen < background
    assert lumen / background == pytest.approx(LUMEN_TRANSMISSION, abs=0.02)
    assert BACKGROUND_GREY * 0.9 < background < BACKGROUND_GREY * 1.1


def test_noise_std_matches_config_and_is_uncorrelated_between_pixels():
    noisy = CameraConfig(noise_sigma=4.0)
    clean = CameraConfig(noise_sigma=0.0)
    rng = np.random.default_rng(3)
    frames = [render_frame(700.0, 620.0, config=noisy, rng=rng) for _ in range(2)]
    reference = render_frame(700.0, 620.0, config=clean, rng=rng).astype(float)
    residual = frames[0] - reference
    # rounding adds 1/12 grey level^2 to the difference of two rounded images
    assert residual.std() == pytest.approx(math.sqrt(4.0**2 + 1 / 12), rel=0.02)
    assert abs(residual.mean()) < 0.05
    lag1 = np.corrcoef(residual[:, :-1].ravel(), residual[:, 1:].ravel())[0, 1]
    assert abs(lag1) < 0.02
    frame_to_frame = np.corrcoef(residual.ravel(), (frames[1] - reference).ravel())[0, 1]
    assert abs(frame_to_frame) < 0.02


def test_vertical_axis_is_the_transpose_of_horizontal():
    horizontal = CameraConfig()
    vertical = CameraConfig(vessel_axis="vertical", width_px=480, height_px=640)
    a = render_frame(650.0, 580.0, config=horizontal, rng=np.random.default_rng(4), t_s=70.0)
    b = render_frame(650.0, 580.0, config=vertical, rng=np.random.default_rng(4), t_s=70.0)
    assert b.shape == (640, 480)
    np.testing.assert_array_equal(a.T, b)


def test_drift_is_bounded_with_the_configured_peak_rate():
    t = np.linspace(0, 2 * DRIFT_PERIOD_S, 20001)
    offset = np.array([drift_offset_um(ti, 3.0) for ti in t])
    rate_um_per_min = np.gradient(offset, t) * 60
    assert rate_um_per_min.max() == pytest.approx(3.0, rel=1e-4)
    assert np.abs(offset).max() == pytest.approx(
        3.0 / 60 * DRIFT_PERIOD_S / (2 * math.pi), rel=1e-6
    )


@pytest.mark.parametrize(
    ("outer", "inner"), [(0.0, 0.0), (500.0, 501.0), (500.0, -1.0), (np.nan, 1)]
)
def test_bad_diameters_are_refused(outer, inner):
    with pytest.raises(InputError, match="diameter_um"):
        render_frame(outer, inner, config=CameraConfig(), rng=np.random.default_rng(0))


def test_clock_without_jitter_maps_true_time_exactly():
    clock = CameraClock(offset_s=-3.2, drift_ppm=100.0, jitter_s=0.0, rng=np.random.default_rng(0))
    for t in (0.0, 1.0, 3600.0):
        assert clock.timestamp_s(t) == pytest.approx(-3.2 + 1.0001 * t, abs=1e-12)
        assert clock.true_time_s(clock.camera_time_s(t)) == pytest.approx(t, abs=1e-12)


def test_clock_jitter_has_the_truncated_gaussian_std():
    clock = CameraClock(offset_s=5.0, drift_ppm=-40.0, jitter_s=0.002, rng=np.random.default_rng(5))
    t = np.arange(20000) * 0.01
    jitter = np.array([clock.timestamp_s(ti) - clock.camera_time_s(ti) for ti in t])
    expected = 0.002 * truncnorm(-JITTER_TRUNCATION, JITTER_TRUNCATION).std()
    assert jitter.std() == pytest.approx(expected, rel=0.03)
    assert np.abs(jitter).max() <= JITTER_TRUNCATION * 0.002 + 1e-12
    assert abs(jitter.mean()) < 4 * expected / math.sqrt(t.size)


def _small_camera(**overrides: object) -> SimCamera:
    config = CameraConfig(width_px=32, height_px=24, um_per_px=20.0, **overrides)
    return SimCamera(config, np.random.default_rng(6))


def _run(camera: SimCamera, n_frames: int) -> list:
    frames = []
    while len(frames) < n_frames:
        t = camera.next_exposure_true_s
        frames.append(camera.capture(t, 300.0, 260.0))
    return frames


def test_exposures_follow_the_camera_clock_and_timestamps_increase():
    camera = _small_camera(fps=30.0, clock_offset_s=-3.2, clock_drift_ppm=100.0, jitter_s=0.002)
    frames = _run(camera, 3000)
    t_true = np.array([f.t_true_s for f in frames])
    stamps = np.array([f.camera_time_s for f in frames])
    np.testing.assert_allclose(np.diff(t_true), 1 / (30.0 * (1 + 100e-6)), rtol=1e-9)
    assert 0 <= t_true[0] < 1 / 30.0
    assert np.all(np.diff(stamps) > 0)
    jitter = stamps - (-3.2 + (1 + 100e-6) * t_true)
    assert np.abs(jitter).max() <= JITTER_TRUNCATION * 0.002 + 1e-9
    assert [f.frame_index for f in frames] == list(range(3000))


def test_capture_before_the_exposure_is_due_returns_none():
    camera = _small_camera()
    t = camera.next_exposure_true_s
    assert camera.capture(t - 1e-6, 300.0, 260.0) is None
    frame = camera.capture(t + 0.5, 300.0, 260.0)
    assert frame.t_true_s == t and frame.frame_index == 0
    assert camera.next_frame_index == 1


def test_drop_rate_is_consistent_and_drops_leave_gaps_in_the_counter():
    p = 0.1
    frames = _run(_small_camera(drop_probability=p), 5000)
    dropped = np.array([f.dropped for f in frames])
    expected, sd = p * dropped.size, math.sqrt(dropped.size * p * (1 - p))
    assert abs(dropped.sum() - expected) < 4 * sd
    assert all((f.image is None) == f.dropped for f in frames)
    kept = [f for f in frames if not f.dropped]
    assert kept[0].image.shape == (24, 32) and kept[0].image.dtype == np.uint8
    gaps = np.diff([f.frame_index for f in kept]) - 1
    assert gaps.sum() == dropped[kept[0].frame_index : kept[-1].frame_index + 1].sum()


def test_jitter_too_large_for_the_frame_rate_is_refused():
    with pytest.raises(InputError, match="jitter_s"):
        _small_camera(fps=100.0, jitter_s=0.002)
