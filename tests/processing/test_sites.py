"""Diameters at several sites along the vessel (elps.processing.sites)."""

from __future__ import annotations

import numpy as np
import pytest

from elps.acquisition.config import CameraConfig
from elps.acquisition.sim.camera import render_frame
from elps.errors import InputError
from elps.processing.diameter import track_frames
from elps.processing.sites import site_windows, track_sites


@pytest.fixture(scope="module")
def stepped():
    """Frames whose inner diameter steps down along the vessel, 560, 520, 480, 440 um over
    four 100-px stretches, and falls in time by 2 um a frame."""
    config = CameraConfig(width_px=400, height_px=200, um_per_px=4.0)  # walls 10 px thick
    rng = np.random.default_rng(3)
    along = np.repeat([560.0, 520.0, 480.0, 440.0], 100)
    frames = np.array([render_frame(along + 80 - k, along - k, config=config, rng=rng)
                       for k in range(0, 20, 2)])  # fmt: skip
    return frames, along


def test_windows_tile_the_roi_along_the_axis():
    assert site_windows((100, 400), "horizontal", 4, None) == [
        (0, 0, 100, 100), (100, 0, 200, 100), (200, 0, 300, 100), (300, 0, 400, 100)
    ]  # fmt: skip
    assert site_windows((90, 40), "vertical", 3, (5, 0, 35, 90)) == [
        (5, 0, 35, 30), (5, 30, 35, 60), (5, 60, 35, 90)
    ]  # fmt: skip


@pytest.mark.parametrize(
    "roi", [(-1, 0, 50, 50), (0, -1, 50, 50), (0, 0, 50, 101), (9, 0, 9, 50), (0, 50, 50, 20)]
)
def test_a_roi_outside_the_frame_or_empty_is_refused(roi):
    expected = r"roi: expected 0 <= x0 < x1 <= 400 and 0 <= y0 < y1 <= 100, got \("
    with pytest.raises(InputError, match=expected):
        site_windows((100, 400), "horizontal", 2, roi)


def test_each_site_measures_its_own_part_of_the_vessel(stepped):
    frames, along = stepped
    table = track_sites(frames, 4, um_per_px=4.0)
    assert table.index.names == ["site", "frame"]
    assert table.attrs["position_px"] == [50.0, 150.0, 250.0, 350.0]
    assert table.attrs["axis"] == "horizontal"
    inner = table["inner_diameter"].unstack("site").to_numpy()
    truth = np.array([along[w[0] : w[2]].mean() for w in table.attrs["windows"]])
    for k in range(frames.shape[0]):
        np.testing.assert_allclose(inner[k], truth - 2 * k, atol=3.0)
    # one site is the whole-frame tracker
    one = track_sites(frames, 1, um_per_px=4.0, n_lines=24)
    whole = track_frames(frames, 4.0, "horizontal", None, 24)
    np.testing.assert_allclose(one.loc[0, "inner_diameter"], whole["inner_diameter"])


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"n_sites": 0}, "n_sites"),
        ({"n_sites": True}, "n_sites"),
        ({"n_sites": 2.5}, "n_sites"),
        ({"n_sites": 500}, "n_sites"),
        ({"n_sites": 2, "axis": "diagonal"}, "axis"),
        ({"n_sites": 2, "roi": (0, 0, 999, 100)}, "roi"),
    ],
)
def test_bad_arguments_name_themselves(stepped, kwargs, name):
    with pytest.raises(InputError, match=name):
        track_sites(stepped[0], **kwargs)
    with pytest.raises(InputError, match=r"frames: expected a \(n, h, w\) stack of frames"):
        track_sites(stepped[0][0], 2)
    with pytest.raises(InputError, match=r"frames: expected a \(n, h, w\) stack of frames"):
        track_sites(np.zeros((0, 120, 160)), 2)


@pytest.mark.slow
def test_a_travelling_wave_filmed_and_tracked_gives_its_velocity_and_origin():
    """End to end: the simulated vessel's wave (8 mm/s from 70 % of its length), rendered
    over the whole segment, tracked at 5 sites, analysed by elps.metrics.propagation."""
    from elps.acquisition.config import VesselConfig
    from elps.acquisition.sim.camera import axial_positions_mm
    from elps.acquisition.sim.vessel import SimVessel, draw_vessel
    from elps.metrics.propagation import propagation

    config = CameraConfig(width_px=1280, height_px=240, um_per_px=4.0)
    rng = np.random.default_rng(5)
    cfg = VesselConfig(conduction_velocity_mm_s=8.0, pacemaker_position=0.7, length_mm=5.12,
                       frequency_per_min=15.0, variability=0.0)  # fmt: skip
    vessel = SimVessel(draw_vessel(cfg, rng), rng, 0.69e-3)
    x = axial_positions_mm(config, 5.12)
    times, frames = [], []
    for k in range(int(12.0 * 160)):
        vessel.step(1 / 160, 3.0, 0.0)
        if k % 5 == 4:  # 32 fps
            inner, outer = vessel.inner_diameter_along_um(x), vessel.outer_diameter_along_um(x)
            frames.append(render_frame(outer, inner, config=config, rng=rng))
            times.append((k + 1) / 160)
    sites = track_sites(np.array(frames), 5, um_per_px=4.0, n_lines=24)
    d = sites["inner_diameter"].unstack("site").to_numpy().T
    out = propagation(d, np.array(times), np.asarray(sites.attrs["position_px"]) * 4e-3)
    assert len(out) >= 2
    assert (out["direction"] == "both").all()
    np.testing.assert_allclose(out["velocity_mm_s"], 8.0, rtol=0.05)
    np.testing.assert_allclose(out["pacemaker_mm"], 0.7 * 5.12, atol=0.05 * 5.12)
