"""Direction, velocity and origin of contractions travelling along the simulated vessel."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from elps.acquisition.config import VesselConfig
from elps.acquisition.sim.vessel import SimVessel, draw_vessel
from elps.errors import InputError
from elps.metrics.propagation import (
    _arrival,
    _wave_fit,
    propagation,
    site_distance_mm,
    summarize_propagation,
)

TICK = 1 / 160
FPS = 30.0
LENGTH_MM = 5.0
N_SITES = 5


def site_traces(velocity_mm_s, pacemaker, seed, duration_s=25.0, noise_um=0.3):
    """Diameter at 5 sites tiling the vessel, each the median over 24 scan lines of its
    window (as track_sites measures it), at 30 fps with white noise; (t, d, centres)."""
    rng = np.random.default_rng(seed)
    cfg = VesselConfig(
        conduction_velocity_mm_s=velocity_mm_s, pacemaker_position=pacemaker, variability=0.0
    )
    vessel = SimVessel(draw_vessel(cfg, rng), rng, 0.69e-3)
    edges = np.linspace(0, LENGTH_MM, N_SITES + 1)
    lines = np.concatenate(
        [np.linspace(a, b, 26)[1:-1] for a, b in zip(edges, edges[1:], strict=False)]
    )
    ts, ds = [], []
    next_frame, t = 0.0, 0.0
    while t < duration_s:
        vessel.step(TICK, 3.0, 0.0)
        t += TICK
        if t >= next_frame:
            ts.append(t)
            ds.append(np.median(vessel.inner_diameter_along_um(lines).reshape(N_SITES, 24), 1))
            next_frame += 1 / FPS
    d = np.array(ds).T + noise_um * rng.standard_normal((N_SITES, len(ts)))
    return np.array(ts), d, (edges[:-1] + edges[1:]) / 2


@pytest.mark.parametrize("velocity_mm_s", [2.0, 10.0, 30.0])
@pytest.mark.parametrize(
    ("pacemaker", "direction"), [(0.0, "+x"), (0.3, "both"), (0.55, "both"), (1.0, "-x")]
)
def test_velocity_direction_and_pacemaker_of_each_contraction(velocity_mm_s, pacemaker, direction):
    t, d, x = site_traces(velocity_mm_s, pacemaker, seed=int(velocity_mm_s))
    out = propagation(d, t, x)
    assert len(out) >= 2
    assert (out["n_sites"] == N_SITES).all()
    assert (out["direction"] == direction).all()
    np.testing.assert_allclose(out["velocity_mm_s"], velocity_mm_s, rtol=0.10)
    np.testing.assert_allclose(out["pacemaker_mm"], pacemaker * LENGTH_MM, atol=0.1 * LENGTH_MM)
    assert (out["velocity_se_mm_s"] < 0.1 * velocity_mm_s).all()
    summary = summarize_propagation(out)
    assert summary["n"] == len(out)
    assert summary["velocity_mm_s"] == pytest.approx(velocity_mm_s, rel=0.05)


def test_arrival_times_are_those_of_the_wave():
    t, d, x = site_traces(5.0, 0.0, seed=3, noise_um=0.0)
    out = propagation(d, t, x)
    arrivals = out[[f"arrival_{k}" for k in range(N_SITES)]].to_numpy()
    # a wave from the x = 0 end reaches each site's centre (x - x0) / v after the first
    expected = np.broadcast_to((x - x[0]) / 5.0, arrivals.shape)
    np.testing.assert_allclose(arrivals - arrivals[:, :1], expected, atol=0.002)
    assert out.attrs["position_mm"] == pytest.approx(x.tolist())


def test_three_sites_give_the_least_squares_line_and_its_standard_error():
    """Sites centred at 1, 2, 3 mm (windows 1 mm: distances 0.5, 1.5, 2.5 mm from the end at
    0.5 mm), arrivals 0.10, 0.26, 0.40 s. By hand: slowness 0.3 / 2 = 0.15 s/mm (v = 6.667
    mm/s), t0 = 0.25333 - 0.15 * 1.5 = 0.028333 s, residuals (-1, 2, -1) / 300 s, SSE =
    1/15000 s^2 on 3 - 2 = 1 degree of freedom, SE(slowness) = sqrt(SSE / 1 / 2), SE(v) =
    SE(slowness) / 0.15^2 = 0.2566 mm/s."""
    fit = _wave_fit(np.array([1.0, 2.0, 3.0]), np.array([0.10, 0.26, 0.40]), 1.0, 0.05)
    assert fit["direction"] == "+x"
    assert fit["velocity_mm_s"] == pytest.approx(1 / 0.15)
    assert fit["pacemaker_mm"] == pytest.approx(0.5)
    assert fit["t_pacemaker_s"] == pytest.approx(17 / 600)
    assert fit["velocity_se_mm_s"] == pytest.approx(np.sqrt(1 / 15000 / 2) / 0.15**2)
    assert fit["residual_s"] == pytest.approx(np.sqrt(1 / 15000 / 3))


def test_the_distance_to_a_window_is_its_median_distance():
    # source outside: the distance to the centre; inside: the median of |x - source|
    np.testing.assert_allclose(site_distance_mm(np.array([3.0, -3.0]), 2.0, 0.0), [3.0, 3.0])
    np.testing.assert_allclose(site_distance_mm(np.array([0.0]), 2.0, 0.0), [0.5])
    rng = np.random.default_rng(0)
    samples = np.abs(rng.uniform(-0.6, 1.4, 200001))  # window 2 around 0.4, source at 0
    assert site_distance_mm(np.array([0.4]), 2.0, 0.0)[0] == pytest.approx(
        np.median(samples), abs=0.005
    )


def test_a_contraction_seen_at_too_few_sites_is_not_timed():
    t, d, x = site_traces(10.0, 0.5, seed=4)
    d[2:] = 600.0  # three sites without contractions
    out = propagation(d, t, x)
    assert (out["n_sites"] <= 2).all() and (out["direction"] == "").all()
    assert np.isnan(out["velocity_mm_s"]).all()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"diameter_um": np.ones(300)}, "diameter_um"),
        ({"position_mm": [0.0, 1.0]}, "position_mm"),
        ({"position_mm": [0.0, 2.0, 1.0]}, "position_mm"),
        ({"window_mm": -1.0}, "window_mm"),
        ({"alpha": 2.0}, "alpha"),
        ({"time_s": np.zeros(300)}, "time_s"),
    ],
)
def test_bad_input_names_the_argument(kwargs, name):
    args = {
        "diameter_um": 600 + np.random.default_rng(0).standard_normal((3, 300)),
        "time_s": np.arange(300) / FPS,
        "position_mm": [0.5, 1.5, 2.5],
    }
    with pytest.raises(InputError, match=name):
        propagation(**(args | kwargs))


def test_a_flank_that_rises_however_slowly_is_not_timed():
    """Diameters inside the fitted part of the fall (20-80 % from EDD) but rising by
    0.5 µm/s: no falling flank, so no arrival (NaN), as for a steep rise."""
    row = pd.Series({"EDD": 100.0, "ESD": 90.0, "t_start": 0.0, "t_min": 3.0})
    t = np.arange(4.0)
    assert np.isnan(_arrival(t, 92.0 + 0.5 * t, row))
    assert np.isnan(_arrival(t, 92.0 + 2.0 * t, row))
    # the same points falling at 0.5 µm/s pass half depth (95 µm) 3 s before t = 0
    assert _arrival(t, 93.5 - 0.5 * t, row) == pytest.approx(-3.0)
