"""The simulated vessel's travelling contraction wave and the camera that renders it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from elps.acquisition.config import CameraConfig, VesselConfig
from elps.acquisition.sim.camera import axial_positions_mm, render_frame
from elps.acquisition.sim.vessel import SimVessel, draw_vessel
from elps.errors import InputError

TICK = 1 / 160


def test_a_wave_draws_from_its_own_stream_and_leaves_the_vessel_as_it_was():
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    plain = draw_vessel(VesselConfig(), a)
    wave = draw_vessel(VesselConfig(conduction_velocity_mm_s=10.0), b)
    assert math.isinf(plain.conduction_velocity_mm_s)
    assert wave.passive_diameter_um == plain.passive_diameter_um
    assert wave.relaxation_time_s == plain.relaxation_time_s
    assert a.standard_normal() == b.standard_normal()  # the parent stream did not move
    assert 0 <= wave.pacemaker_position <= 1 and wave.conduction_velocity_mm_s != 10.0
    again = draw_vessel(VesselConfig(conduction_velocity_mm_s=10.0), np.random.default_rng(7))
    assert again == wave  # seeded
    fixed = draw_vessel(
        VesselConfig(conduction_velocity_mm_s=10.0, pacemaker_position=0.25, variability=0.0),
        np.random.default_rng(7),
    )
    assert (fixed.pacemaker_position, fixed.conduction_velocity_mm_s) == (0.25, 10.0)


def test_the_diameter_along_the_vessel_is_the_pacemakers_delayed():
    cfg = VesselConfig(conduction_velocity_mm_s=4.0, pacemaker_position=0.2, variability=0.0)
    rng = np.random.default_rng(1)
    vessel = SimVessel(draw_vessel(cfg, rng), rng, 0.69e-3)
    x = np.array([1.0, 2.0, 4.0, 6.0])  # mm; the pacemaker at 1 mm, the vessel 5 mm long
    n = int(30 / TICK)
    at_pacemaker, along = np.empty(n), np.empty((n, x.size))
    for k in range(n):
        vessel.step(TICK, 3.0, 0.0)
        at_pacemaker[k] = vessel.inner_diameter_um
        along[k] = vessel.inner_diameter_along_um(x)
    assert vessel.contraction_count >= 2
    np.testing.assert_allclose(along[:, 0], at_pacemaker)
    t = np.arange(1, n + 1) * TICK
    for j, delay in enumerate([0.0, 0.25, 0.75, 1.0]):  # 6 mm is clipped to the 5-mm end
        late = t > 2.0
        expected = np.interp(t[late] - delay, t, at_pacemaker)
        np.testing.assert_allclose(along[late, j], expected, atol=0.05)
    np.testing.assert_allclose(
        vessel.outer_diameter_along_um(x[:1]), [vessel.outer_diameter_um()], rtol=1e-12
    )


def test_the_camera_renders_a_diameter_per_column():
    config = CameraConfig(width_px=320, height_px=120, um_per_px=8.0, noise_sigma=0.0)
    rng = np.random.default_rng(0)
    scalar = render_frame(600.0, 520.0, config=config, rng=rng)
    same = render_frame(np.full(320, 600.0), np.full(320, 520.0), config=config, rng=rng)
    np.testing.assert_array_equal(scalar, same)
    inner = np.where(np.arange(320) < 160, 520.0, 440.0)
    frame = render_frame(inner + 80, inner, config=config, rng=rng)
    np.testing.assert_array_equal(frame[:, :100], scalar[:, :100])
    assert not np.array_equal(frame[:, 220:], scalar[:, 220:])
    positions = axial_positions_mm(config, 5.0)
    assert positions.size == 320 and positions.mean() == pytest.approx(2.5)
    assert np.diff(positions) == pytest.approx(0.008)
    with pytest.raises(InputError, match="inner_diameter_um"):
        render_frame(600.0, np.full(100, 520.0), config=config, rng=rng)
    with pytest.raises(InputError, match="inner_diameter_um"):
        render_frame(np.full(320, 600.0), np.full(320, 620.0), config=config, rng=rng)


def _outer_px_per_column(image: np.ndarray) -> np.ndarray:
    """Outer diameter (px) in each column of a noise-free, evenly lit frame: from the first
    to the last pixel darker than half-way between the background and the outer wall (the
    edge's level; the lumen is brighter than that)."""
    from elps.acquisition.sim.camera import BACKGROUND_GREY, WALL_OUTER_TRANSMISSION

    dark = image < BACKGROUND_GREY * (1 + WALL_OUTER_TRANSMISSION) / 2
    first = np.argmax(dark, axis=0)
    last = image.shape[0] - 1 - np.argmax(dark[::-1], axis=0)
    return (last - first + 1).astype(float)


def test_the_sim_backend_films_the_wave_along_the_vessel():
    from elps.acquisition.config import RigConfig
    from elps.acquisition.sim.backend import SimBackend

    camera = CameraConfig(
        width_px=320, height_px=80, um_per_px=16.0, noise_sigma=0.0, lumen_texture=0.0,
        illumination_gradient=0.0, drift_um_per_min=0.0, drop_probability=0.0,
    )  # fmt: skip
    vessel = VesselConfig(
        conduction_velocity_mm_s=2.0, pacemaker_position=0.0, variability=0.0,
        frequency_per_min=20.0,
    )  # fmt: skip
    backend = SimBackend(RigConfig(), vessel, camera, 300.0, seed=4)
    backend.open()
    columns = axial_positions_mm(camera, backend.vessel.props.length_mm)
    spread = []  # largest difference of the outer diameter along the frame, px
    medians = {}  # frame index -> median inner diameter along the field of view, µm
    for _ in range(int(8 / backend.tick_s)):
        backend.step(np.zeros(2), False)
        for frame, _arrival in backend.take_frames():
            t = frame.t_true_s
            truth = backend.vessel.outer_diameter_along_um(columns, t) / camera.um_per_px
            measured = _outer_px_per_column(frame.image)
            np.testing.assert_allclose(measured, truth, atol=1.5)  # whole pixels, each edge
            spread.append(truth.max() - truth.min())
            inner = backend.vessel.inner_diameter_along_um(columns, t)
            medians[frame.frame_index] = float(np.median(inner))
    truth_rows = np.array(backend.take_frame_truth())
    assert backend.vessel.contraction_count >= 1
    # the wave takes 2.5 s to cross the 5-mm segment at 2 mm/s: mid-wave frames show it
    assert max(spread) > 4.0
    # one diameter per frame in the truth: the median along the field of view
    index = truth_rows[:, 0].astype(int)
    assert set(medians) == set(index)
    np.testing.assert_allclose(truth_rows[:, 3], [medians[k] for k in index], rtol=1e-12)
