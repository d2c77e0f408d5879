"""Active contraction vs passive distension: the run's own pressure-diameter relation,
estimated from the trace, removes the diameter changes the pressures explain."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from elps.acquisition.config import VesselConfig
from elps.acquisition.sim.vessel import SimVessel, draw_vessel
from elps.errors import InputError
from elps.metrics.contractions import NO_PRESSURE_NOTE, find_contractions, summarize_stages
from elps.metrics.passive import fit_passive, passive_displacement_um

TICK = 1 / 160
FPS = 30.0


def swinging_pavg(t):
    """Pavg swinging 2-4 cmH2O like the quickstart's sines and fig4's stage c (cmH2O)."""
    return 3.0 + 0.7 * np.sin(2 * np.pi * 0.25 * t) + 0.3 * np.sin(2 * np.pi * 0.1 * t + 1.0)


def simulate(seed, duration_s, pavg_of_t):
    """Step a SimVessel at 160 Hz without flow; (t, true diameter, Pavg, onsets)."""
    rng = np.random.default_rng(seed)
    vessel = SimVessel(draw_vessel(VesselConfig(), rng), rng, 0.69e-3)
    t = np.arange(int(round(duration_s / TICK))) * TICK
    pavg = pavg_of_t(t)
    d, count = np.empty(t.size), np.empty(t.size)
    for k in range(t.size):
        vessel.step(TICK, float(pavg[k]), 0.0)
        d[k], count[k] = vessel.inner_diameter_um, vessel.contraction_count
    return t, d, pavg, t[np.flatnonzero(np.diff(count) > 0) + 1]


def frames(t, d, pavg, seed):
    """30 fps with 2 um of diameter noise and 0.01 cmH2O of pressure noise."""
    rng = np.random.default_rng(seed)
    ts = np.arange(0.0, t[-1], 1 / FPS)
    noisy = np.interp(ts, t, d) + 2.0 * rng.standard_normal(ts.size)
    return ts, noisy, np.interp(ts, t, pavg) + 0.01 * rng.standard_normal(ts.size)


def matched(found, onsets, end_s):
    """(false, missed) with a detected end-systole within 2 s after each true onset."""
    t_min = found["t_min"].to_numpy()
    used, missed = set(), 0
    for onset in onsets:
        near = [k for k in np.flatnonzero((t_min >= onset) & (t_min <= onset + 2)) if k not in used]
        if near:
            used.add(near[0])
        elif onset + 2 < end_s:
            missed += 1
    return len(found) - len(used), missed


@pytest.fixture(scope="module")
def swinging():
    return [simulate(seed, 150.0, swinging_pavg) for seed in range(2)]


def test_passive_dips_are_not_contractions_when_pavg_is_given(swinging):
    for seed, (t, d, pavg, onsets) in enumerate(swinging):
        ts, noisy, p = frames(t, d, pavg, seed)
        alone = find_contractions(noisy, ts)
        assert matched(alone, onsets, ts[-1])[0] >= 10  # the dips of Pavg, counted
        assert alone.attrs["note"] == NO_PRESSURE_NOTE and alone.attrs["passive"] is None
        found = find_contractions(noisy, ts, pavg_cmH2O=p)
        assert len(onsets) >= 10
        assert matched(found, onsets, ts[-1]) == (0, 0)
        assert found.attrs["passive"]["applied"]
        assert "fitted" in found.attrs["note"]


def test_the_fitted_relation_is_the_vessels_distensibility(swinging):
    t, d, pavg, _ = swinging[0]
    ts, noisy, p = frames(t, d, pavg, 0)
    fit = fit_passive(noisy, ts, p, excursion_um=6.0)
    # the simulated vessel: resting D = D_passive (1 + 0.03 (Pavg - 3)) (1 - tone)
    rng = np.random.default_rng(0)
    props = draw_vessel(VesselConfig(), rng)
    expected = (
        props.passive_diameter_um * props.distensibility_per_cmH2O * (1 - props.tone_fraction)
    )
    assert fit.slope_um_per_cmH2O == pytest.approx(expected, rel=0.03)
    assert fit.pavg_range_cmH2O == pytest.approx(2.0, rel=0.1)
    assert 0.5 * ts.size < fit.n_samples < ts.size  # contractions left out
    np.testing.assert_allclose(
        passive_displacement_um(fit, [fit.pavg_ref_cmH2O, fit.pavg_ref_cmH2O + 1]),
        [0.0, fit.slope_um_per_cmH2O],
    )


def test_metrics_are_those_of_the_active_component_at_the_onset_pressure(swinging):
    t, d, pavg, onsets = swinging[1]
    ts, noisy, p = frames(t, d, pavg, 1)
    found = find_contractions(noisy, ts, pavg_cmH2O=p, length_mm=5.0)
    clean = np.interp(ts, t, d)
    inner = found[np.isfinite(found["t_start"])]
    # EDD is the measured diameter at the onset
    np.testing.assert_allclose(inner["EDD"], np.interp(inner["t_start"], ts, clean), atol=2.0)
    # ESD: the depth of the activation, at the onset's pressure (the simulator's fraction)
    frac = draw_vessel(VesselConfig(), np.random.default_rng(1)).contraction_fraction
    np.testing.assert_allclose(1 - inner["ESD"] / inner["EDD"], frac, atol=0.01)
    np.testing.assert_allclose(inner["EF"], 1 - (inner["ESD"] / inner["EDD"]) ** 2, rtol=1e-12)
    # frequency per stage exact
    stage = (ts >= 75).astype(int)
    table = summarize_stages(noisy, ts, stage, ["first", "second"], pavg_cmH2O=p)
    true = [np.sum(onsets < 75), np.sum(onsets >= 75)]
    assert table.loc["first", "n_contractions"] == true[0]
    assert table.loc["second", "n_contractions"] in (true[1], true[1] - 1)


def test_held_pressure_leaves_the_detection_as_it_was():
    t, d, pavg, _ = simulate(3, 60.0, lambda t: np.full(t.size, 3.0))
    ts, noisy, p = frames(t, d, pavg, 3)
    alone = find_contractions(noisy, ts)
    held = find_contractions(noisy, ts, pavg_cmH2O=p)
    assert not held.attrs["passive"]["applied"]
    assert "no passive pressure-diameter correction" in held.attrs["note"]
    assert held.attrs["passive"]["slope_um_per_cmH2O"] == 0.0
    pd.testing.assert_frame_equal(held, alone)


def test_unknown_pressures_are_untracked_samples_not_a_crash(swinging):
    t, d, pavg, onsets = swinging[0]
    ts, noisy, p = frames(t, d, pavg, 0)
    p[(ts > 40) & (ts < 43)] = np.nan  # a stretch without pressure: a gap in the active trace
    found = find_contractions(noisy, ts, pavg_cmH2O=p)
    false, _ = matched(found, onsets, ts[-1])
    assert false == 0
    gap = (found["t_min"] > 40) & (found["t_min"] < 43)
    assert not gap.any()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"pavg_cmH2O": np.full(10, 3.0)}, "pavg_cmH2O"),
        ({"pavg_cmH2O": ["a"] * 300}, "pavg_cmH2O"),
        ({"pavg_cmH2O": np.r_[np.inf, np.full(299, 3.0)]}, "pavg_cmH2O"),
        ({"pavg_cmH2O": np.full(300, np.nan)}, "pavg_cmH2O"),
        ({"dP_cmH2O": np.zeros(300)}, "dP_cmH2O"),
        ({"pavg_cmH2O": np.full(300, 3.0), "dP_cmH2O": np.zeros(3)}, "dP_cmH2O"),
    ],
)
def test_bad_pressures_name_the_argument(kwargs, name):
    ts = np.arange(300) / FPS
    d = 600 + np.random.default_rng(0).standard_normal(300)
    with pytest.raises(InputError, match=name):
        find_contractions(d, ts, **kwargs)


def test_dP_enters_the_fit_when_it_moves():
    """An off-centre reading sees the gradient too: D = 600 + 20 (Pavg - 3) + 8 dP."""
    ts = np.arange(0.0, 120.0, 1 / FPS)
    pavg = swinging_pavg(ts)
    dp = 1.0 + 0.8 * np.sin(2 * np.pi * 0.17 * ts)
    d = 600 + 20 * (pavg - 3) + 8 * dp + 1.5 * np.random.default_rng(4).standard_normal(ts.size)
    found = find_contractions(d, ts, pavg_cmH2O=pavg, dP_cmH2O=dp)
    assert len(found) == 0
    passive = found.attrs["passive"]
    assert passive["slope_um_per_cmH2O"] == pytest.approx(20, rel=0.02)
    assert passive["dP_slope_um_per_cmH2O"] == pytest.approx(8, rel=0.05)
    assert len(find_contractions(d, ts, pavg_cmH2O=pavg)) > 0  # Pavg alone leaves dP's dips
    assert math.isnan(fit_passive(d, ts, pavg, excursion_um=4.5).dP_slope_um_per_cmH2O)


def test_a_noise_free_trace_is_fitted_outside_its_contractions_too(swinging):
    """The simulator's true diameter (no noise to scale by): the contractions are still told
    apart by the detection threshold, the rest of the trace fits the relation."""
    t, d, pavg, onsets = swinging[0]
    ts = np.arange(0.0, t[-1], 1 / FPS)
    clean, p = np.interp(ts, t, d), np.interp(ts, t, pavg)
    found = find_contractions(clean, ts, pavg_cmH2O=p)
    assert found.attrs["passive"]["n_samples"] > 0.5 * ts.size
    assert matched(found, onsets, ts[-1]) == (0, 0)
    # each contraction's diameters are referred to its onset's pressure, and its EF is that
    # of the referred diameters: (EDD^2 - ESD^2) / EDD^2
    assert len(found) > 0
    np.testing.assert_allclose(found["EF"], 1 - (found["ESD"] / found["EDD"]) ** 2)


def test_fit_passive_refuses_bad_times_and_excursions():
    ts = np.arange(300) / FPS
    d, p = np.full(300, 600.0), swinging_pavg(ts)
    with pytest.raises(InputError, match="time_s"):
        fit_passive(d, ts[::-1], p, excursion_um=5.0)
    with pytest.raises(InputError, match="time_s"):
        fit_passive(d, ts[:10], p, excursion_um=5.0)
    with pytest.raises(InputError, match="excursion_um"):
        fit_passive(d, ts, p, excursion_um=0.0)
    with pytest.raises(InputError, match="dP_cmH2O"):
        fit_passive(d, ts, p, np.zeros(5), excursion_um=5.0)


def test_a_one_frame_glitch_is_no_contraction_and_stays_in_the_fit():
    """A contraction is a stretch below the fit over 0.5 s, not one frame: a purely passive
    trace, D = 600 + 20 (Pavg - 3) um at 30 fps, with a one-frame drop of 9 um (three times the
    excursion) every 7 s keeps every sample in the fit (the drop, averaged over the 15 frames
    of 0.5 s, is 0.6 um below it)."""
    ts = np.arange(1800) / FPS
    pavg = swinging_pavg(ts)
    d = 600.0 + 20.0 * (pavg - 3.0)
    glitches = np.arange(100, ts.size, 210)
    d[glitches] -= 9.0
    fit = fit_passive(d, ts, pavg, excursion_um=3.0)
    assert fit.n_samples == ts.size
    assert fit.slope_um_per_cmH2O == pytest.approx(20.0, abs=0.2)
