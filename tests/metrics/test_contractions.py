"""Contraction detection and metrics against the simulated vessel's ground truth and against
hand-built traces whose every metric is known in closed form."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from elps.acquisition.config import VesselConfig
from elps.acquisition.sim.vessel import SimVessel, draw_vessel
from elps.errors import InputError
from elps.metrics.contractions import (
    COLUMNS,
    SUMMARY_UNITS,
    find_contractions,
    passive_at_pressure,
    summarize,
    summarize_stages,
)
from elps.units import PA_PER_CMH2O


def _benchmark_module(name: str):
    """benchmarks/NAME.py (baselines.py: the drifting-baseline trace family)."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


baselines = _benchmark_module("baselines")

MU = 0.69e-3
PATH_R = 9.75e10  # pipettes + vessel, Pa s / m^3 (as tests/acquisition/test_vessel.py)
TICK = 1 / 160
FPS = 30.0
NOISE_UM = 2.0
DRIFT_UM_PER_S = 0.1  # slow dilation: 6 um per minute


def simulate(seed: int, duration_s: float, dP_of_t=lambda t: 0.0, **overrides):
    """Step a SimVessel at 160 Hz, Pavg 3; returns (t, true diameter, contraction count)."""
    rng = np.random.default_rng(seed)
    vessel = SimVessel(draw_vessel(VesselConfig(**overrides), rng), rng, MU)
    n = int(round(duration_s / TICK))
    d, count = np.empty(n), np.empty(n)
    for k in range(n):
        vessel.step(TICK, 3.0, dP_of_t(k * TICK) * PA_PER_CMH2O / PATH_R)
        d[k], count[k] = vessel.inner_diameter_um, vessel.contraction_count
    return np.arange(n) * TICK, d, count


def truth_contractions(t, d, count, drift_um_per_s=0.0):
    """One row per trigger: onset, EDD (diameter at the trigger), ESD (the minimum before the
    next trigger) with the drift added, the fraction recovered before the next trigger and
    how long the vessel rested (within 1 % of the depth of its resting diameter) before it."""
    trig = np.flatnonzero(np.diff(count) > 0) + 1
    rows = []
    for k, a in enumerate(trig):
        b = trig[k + 1] if k + 1 < trig.size else d.size
        j = a + int(np.argmin(d[a:b]))
        if j == d.size - 1:  # the minimum is not in the trace
            continue
        edd, esd = d[a], d[j]
        rest = d[a - 1] if k == 0 else d[trig[0] - 1]  # resting diameter before any contraction
        recovered = (d[b] - esd) / (rest - esd) if b < d.size else math.nan
        rested = np.flatnonzero((d[j:b] - esd) / (rest - esd) >= 0.99)
        rest_s = (b - j - rested[0]) * TICK if rested.size and b < d.size else math.nan
        rows.append(
            {
                "t_start": t[a],
                "t_min": t[j],
                "EDD": edd + drift_um_per_s * t[a],
                "ESD": esd + drift_um_per_s * t[j],
                "recovered": recovered,
                "rest_s": rest_s,
            }
        )
    return pd.DataFrame(rows)


def camera_samples(t, d, seed, noise_um=NOISE_UM, drift=DRIFT_UM_PER_S, drop=0.0):
    """Sample at 30 fps, add white noise and a linear drift, drop a fraction of frames."""
    rng = np.random.default_rng(seed)
    ts = np.arange(0.0, t[-1], 1 / FPS)
    clean = np.interp(ts, t, d) + drift * ts
    keep = rng.uniform(size=ts.size) >= drop
    keep[[0, -1]] = True
    noisy = clean + noise_um * rng.standard_normal(ts.size)
    return ts[keep], noisy[keep]


def match(found: pd.DataFrame, truth: pd.DataFrame, within_s: float = 0.3) -> np.ndarray:
    """Index into ``found`` of each truth contraction (by t_min); -1 where none is near."""
    idx = np.full(len(truth), -1)
    for k, tm in enumerate(truth["t_min"]):
        j = int(np.argmin(np.abs(found["t_min"].to_numpy() - tm)))
        if abs(found["t_min"].iloc[j] - tm) <= within_s:
            idx[k] = j
    return idx


@pytest.fixture(scope="module")
def cohort():
    """Three vessels, 200 s at Pavg 3 without flow: true trace and counts."""
    return [simulate(seed, 200.0) for seed in range(3)]


def test_every_contraction_found_and_none_false(cohort):
    for seed, (t, d, count) in enumerate(cohort):
        truth = truth_contractions(t, d, count)
        ts, noisy = camera_samples(t, d, seed, drop=0.02)
        found = find_contractions(noisy, ts)
        assert len(truth) >= 15
        assert len(found) == len(truth)
        idx = match(found, truth)
        assert (idx >= 0).all() and np.unique(idx).size == idx.size


def test_EDD_and_ESD_against_the_noise_free_trace(cohort):
    """Per contraction, |error| <= 2 um for at least 95 % (noise sigma 2 um, 30 fps), no
    systematic error, and no error beyond 4.5 um (docs/metrics.md gives the distribution)."""
    errors = {"EDD": [], "ESD": []}
    for seed, (t, d, count) in enumerate(cohort):
        truth = truth_contractions(t, d, count, DRIFT_UM_PER_S)
        ts, noisy = camera_samples(t, d, seed)
        found = find_contractions(noisy, ts)
        idx = match(found, truth)
        for key in errors:
            errors[key].extend(found[key].to_numpy()[idx] - truth[key].to_numpy())
    for key, e in errors.items():
        e = np.asarray(e)
        e = e[np.isfinite(e)]
        assert e.size >= 45
        assert abs(e.mean()) < 0.3, key
        assert np.mean(np.abs(e) <= 2.0) >= 0.95, key
        assert np.abs(e).max() < 4.5, key


def test_noise_free_trace_gives_the_true_diameters_and_times(cohort):
    t, d, count = cohort[0]
    truth = truth_contractions(t, d, count)
    ts = np.arange(0.0, t[-1], 1 / FPS)
    found = find_contractions(np.interp(ts, t, d), ts)
    assert len(found) == len(truth)
    inner = found.iloc[1:-1]  # onsets and ends inside the trace
    np.testing.assert_allclose(inner["EDD"], truth["EDD"].iloc[1:-1], atol=0.3)
    np.testing.assert_allclose(found["ESD"], truth["ESD"], atol=0.3)
    np.testing.assert_allclose(found["t_min"], truth["t_min"], atol=0.01)
    np.testing.assert_allclose(inner["t_start"], truth["t_start"].iloc[1:-1], atol=0.03)


def test_frequency_is_exact_under_noise_and_drift(cohort):
    for seed, (t, d, count) in enumerate(cohort):
        ts, noisy = camera_samples(t, d, seed + 10, drift=0.3, drop=0.02)
        found = find_contractions(noisy, ts)
        true_onsets = np.count_nonzero(np.diff(count) > 0)
        summary = summarize(found, ts[-1] - ts[0])
        onsets_seen = np.isfinite(found["t_start"]).sum()
        # every onset seen (the trace starts between contractions) unless the last minimum
        # falls past the trace end
        assert onsets_seen in (true_onsets, true_onsets - 1)
        assert summary["frequency"] == pytest.approx(onsets_seen / (ts[-1] - ts[0]) * 60)


def test_double_contractions_are_separate_and_the_first_is_incomplete():
    # a fast pacemaker (30 /min) fires during relaxation (contraction 0.8 s + relaxation 2 s)
    t, d, count = simulate(3, 90.0, frequency_per_min=30, variability=0.0)
    truth = truth_contractions(t, d, count, DRIFT_UM_PER_S)
    ts, noisy = camera_samples(t, d, 3)
    found = find_contractions(noisy, ts)
    assert len(found) == len(truth)
    idx = match(found, truth)
    assert (idx >= 0).all()
    got = found.iloc[idx].reset_index(drop=True)
    interrupted = truth["recovered"] < 0.7
    assert interrupted.sum() >= 20
    assert not got["complete"][interrupted].any()
    # complete means a diastolic rest before the next onset: one that came as the relaxation
    # ended (up to 98 % recovered, no plateau) is not
    no_rest = ~(truth["rest_s"] > 0.5)
    assert no_rest.sum() >= 40
    assert not got["complete"][no_rest].any()
    # an interrupted relaxation ends where the next contraction starts
    inner = np.flatnonzero(interrupted.to_numpy()[:-1])
    np.testing.assert_allclose(
        got["t_end"].to_numpy()[inner], got["t_start"].to_numpy()[inner + 1], atol=1e-9
    )
    assert np.mean(np.abs(got["ESD"] - truth["ESD"]) <= 2.0) >= 0.95
    np.testing.assert_allclose(got["t_start"], truth["t_start"], atol=0.3)


def shape(t, t0, edd, depth, tc, tr):
    """The simulator's contraction: sin^2 fall over tc, cos^2 recovery over tr."""
    x = t - t0
    act = np.where(
        (x >= 0) & (x < tc),
        np.sin(np.pi / 2 * x / tc) ** 2,
        np.where((x >= tc) & (x < tc + tr), np.cos(np.pi / 2 * (x - tc) / tr) ** 2, 0.0),
    )
    return edd - depth * act


def test_hand_built_trace_gives_closed_form_metrics():
    ts = np.arange(0.0, 60.0, 1 / FPS)
    onsets = [5.0, 17.0, 31.0, 44.0]
    tc, tr, edd, esd = 0.8, 2.0, 600.0, 510.0
    d = np.full(ts.size, edd)
    for t0 in onsets:
        d = d - (edd - shape(ts, t0, edd, edd - esd, tc, tr))
    found = find_contractions(d, ts, length_mm=5.0)
    assert list(found.columns) == list(COLUMNS)
    assert len(found) == 4 and found["complete"].all()
    np.testing.assert_allclose(found["t_start"], onsets, atol=1 / FPS)
    np.testing.assert_allclose(found["t_min"], np.add(onsets, tc), atol=0.005)
    np.testing.assert_allclose(found["EDD"], edd, atol=0.2)
    np.testing.assert_allclose(found["ESD"], esd, atol=0.2)
    np.testing.assert_allclose(found["amplitude"], edd - esd, atol=0.3)
    ef = (edd**2 - esd**2) / edd**2  # 0.2775
    np.testing.assert_allclose(found["EF"], ef, atol=1e-3)
    sv_nl = np.pi / 4 * (edd**2 - esd**2) * 1e-12 * 5e-3 * 1e12  # um^2 -> m^2, mm -> m, nL
    np.testing.assert_allclose(found["stroke_volume"], sv_nl, rtol=2e-3)
    np.testing.assert_allclose(found["contraction_time"], tc, atol=1 / FPS)
    # half recovery: cos^2(pi/2 x / tr) = 1/2 at x = tr / 2
    np.testing.assert_allclose(found["half_relaxation_time"], tr / 2, atol=0.01)
    # end: recovered to within 10 % of the depth, cos^2(pi/2 x / tr) = 0.1
    x90 = 2 * tr / np.pi * np.arccos(np.sqrt(0.1))
    np.testing.assert_allclose(found["relaxation_time"], x90, atol=0.02)
    np.testing.assert_allclose(found["t_end"], found["t_min"] + found["relaxation_time"])


def test_contractions_on_a_falling_diastolic_level_are_complete():
    """Four contractions, each relaxing to a plateau, the diastolic level falling from 200 to
    175 um across them (the in-vivo case a 30-s running envelope called half incomplete)."""
    ts = np.arange(0.0, 50.0, 1 / FPS)
    level = 200.0 - 25.0 * ts / ts[-1]
    d = level.copy()
    for t0 in (5.0, 16.0, 27.0, 38.0):
        d = d - level * (1 - shape(ts, t0, 1.0, 0.2, 0.8, 2.0))
    noisy = d + 1.5 * np.random.default_rng(0).standard_normal(ts.size)
    found = find_contractions(noisy, ts)
    assert len(found) == 4 and found["complete"].all()
    x90 = 2 * 2.0 / np.pi * np.arccos(np.sqrt(0.1))  # 90 % of the cos^2 recovery
    np.testing.assert_allclose(found["relaxation_time"], x90, atol=0.1)
    # the same contractions on a trace that rises by 15 % and steps down 10 um in a rest
    step = 10.0 * (ts > 33.0)
    rising = (d / level) * (180 + 27 * ts / ts[-1]) - step
    found = find_contractions(rising + 1.5 * np.random.default_rng(1).standard_normal(ts.size), ts)
    assert len(found) == 4 and found["complete"].all()


@pytest.mark.parametrize("kind", baselines.KINDS)
def test_drifting_and_stepping_baselines_every_contraction_complete(kind):
    """The independent family (benchmarks/baselines.py): baselines drifting 10-20 %, steps,
    noise 1-3 um, every contraction relaxing to a plateau: all found, none false, all
    complete, relaxation times near the shape's own 90 % recovery."""
    errors = []
    for seed in range(8):
        t, noisy, _, truth = baselines.drifting_trace(seed, kind)
        found = find_contractions(noisy, t)
        assert len(found) == len(truth), seed
        idx = match(found, truth)
        assert (idx >= 0).all() and np.unique(idx).size == idx.size, seed
        got = found.iloc[idx]
        assert got["complete"].all(), seed
        errors.extend(got["relaxation_time"].to_numpy() - truth["relaxation_time"].to_numpy())
    errors = np.asarray(errors)
    assert np.abs(errors).max() < 0.6
    assert abs(errors.mean()) < 0.08 and errors.std() < 0.12


def test_a_relaxation_cut_short_before_a_plateau_is_incomplete_on_any_baseline():
    """No diastolic rest before the next onset: incomplete, whether the level falls or not."""
    ts = np.arange(0.0, 40.0, 1 / FPS)
    onsets = (5.0, 7.6, 20.0, 30.0)  # the second starts as the first has recovered ~ 60 %
    for slope in (0.0, -0.8, 0.8):  # um/s
        level = 400.0 + slope * ts
        d = level.copy()
        for t0 in onsets:
            d = d - level * (1 - shape(ts, t0, 1.0, 0.2, 0.8, 2.0))
        found = find_contractions(d + np.random.default_rng(2).standard_normal(ts.size), ts)
        assert found["complete"].tolist() == [False, True, True, True], slope
        assert found["t_end"].iloc[0] == pytest.approx(found["t_start"].iloc[1])


def test_contractions_cut_by_the_trace_ends_or_a_gap_are_incomplete():
    ts = np.arange(0.0, 30.0, 1 / FPS)
    d = 600.0 - sum(600.0 - shape(ts, t0, 600.0, 90.0, 0.8, 2.0) for t0 in (-0.5, 10.0, 20.0, 29.0))
    found = find_contractions(d, ts)
    assert len(found) == 4
    first, _, _, last = (found.iloc[k] for k in range(4))
    # the trace starts during the first contraction: its onset and EDD are unknown
    assert math.isnan(first["t_start"]) and math.isnan(first["EDD"]) and not first["complete"]
    assert first["ESD"] == pytest.approx(510.0, abs=0.3)
    # the trace ends during the last relaxation
    assert math.isnan(last["t_end"]) and not last["complete"]
    assert found["complete"].tolist() == [False, True, True, False]
    assert summarize(found, 30.0)["frequency"] == pytest.approx(3 / 30 * 60)
    # a 2 s gap of untracked frames during the second relaxation
    gapped = d.copy()
    gapped[(ts > 11.5) & (ts < 13.5)] = np.nan
    found = find_contractions(gapped, ts)
    assert len(found) == 4
    assert found["complete"].tolist() == [False, False, True, False]
    assert math.isnan(found["t_end"].iloc[1])


def test_uneven_sampling_with_dropped_frames_and_jitter():
    t, d, count = simulate(4, 120.0)
    rng = np.random.default_rng(0)
    ts = np.arange(0.0, t[-1], 1 / FPS) + rng.uniform(0, 0.004, size=int(t[-1] * FPS) + 1)[:1]
    ts = np.sort(ts + rng.uniform(-0.004, 0.004, ts.size))
    keep = rng.uniform(size=ts.size) > 0.1  # 10 % of frames dropped
    ts = ts[keep & (ts > 0) & (ts < t[-1])]
    noisy = np.interp(ts, t, d) + NOISE_UM * rng.standard_normal(ts.size)
    noisy[rng.uniform(size=ts.size) < 0.02] = np.nan  # untracked frames
    found = find_contractions(noisy, ts)
    truth = truth_contractions(t, d, count)
    assert len(found) == len(truth)
    idx = match(found, truth)
    assert (idx >= 0).all()
    assert np.mean(np.abs(found["ESD"].to_numpy()[idx] - truth["ESD"]) <= 2.0) >= 0.9


def test_noise_estimate_and_automatic_threshold(cohort):
    t, d, _ = cohort[0]
    ts, noisy = camera_samples(t, d, 0)
    found = find_contractions(noisy, ts)
    assert found.attrs["noise_sigma_um"] == pytest.approx(NOISE_UM, rel=0.1)
    assert found.attrs["threshold_um"] == pytest.approx(5 * found.attrs["noise_sigma_um"])
    # pure noise on a drifting baseline: nothing
    quiet = 600 + 0.1 * ts + NOISE_UM * np.random.default_rng(1).standard_normal(ts.size)
    assert len(find_contractions(quiet, ts)) == 0
    # a contraction smaller than the given threshold is ignored
    small = find_contractions(noisy, ts, min_amplitude_um=500.0)
    assert len(small) == 0 and small.attrs["threshold_um"] == 500.0


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"diameter_um": np.ones((3, 3)), "time_s": np.arange(3)}, "diameter_um"),
        ({"diameter_um": np.ones(5), "time_s": np.arange(4)}, "time_s"),
        ({"diameter_um": np.ones(5), "time_s": [0, 1, 1, 2, 3]}, "time_s"),
        ({"diameter_um": np.ones(5), "time_s": [0, 2, 1, 3, 4]}, "time_s"),
        (
            {"diameter_um": np.full(50, 600.0), "time_s": np.arange(50), "plateau_s": -1},
            "plateau_s",
        ),
        ({"diameter_um": np.ones(5), "time_s": [0, 1, np.nan, 2, 3]}, "time_s"),
        ({"diameter_um": [1, 2, -3, 4, 5], "time_s": np.arange(5)}, "diameter_um"),
        ({"diameter_um": [np.nan] * 5, "time_s": np.arange(5)}, "diameter_um"),
        ({"diameter_um": ["a"] * 5, "time_s": np.arange(5)}, "diameter_um"),
        (
            {"diameter_um": np.full(50, 600.0), "time_s": np.arange(50), "length_mm": -1},
            "length_mm",
        ),
        (
            {"diameter_um": np.full(50, 600.0), "time_s": np.arange(50), "smoothing_s": 0},
            "smoothing_s",
        ),
        (
            {"diameter_um": np.full(50, 600.0), "time_s": np.arange(50), "relaxed_fraction": 1.5},
            "relaxed_fraction",
        ),
        ({"diameter_um": np.full(5, 600.0), "time_s": np.arange(5) * 0.01}, "diameter_um"),
    ],
)
def test_bad_input_names_the_argument(kwargs, name):
    with pytest.raises(InputError, match=name):
        find_contractions(**kwargs)


def table(rows):
    return pd.DataFrame(rows, columns=list(COLUMNS))


def test_summarize_against_hand_values():
    base = {"stroke_volume": 1.0, "half_relaxation_time": 1.0, "contraction_time": 0.8}
    names = ("t_start", "t_min", "t_end", "EDD", "ESD", "amplitude", "EF", "relaxation_time",
             "complete")  # fmt: skip
    values = [
        (1, 2, 4, 600, 500, 100, 0.3, 2.0, True),
        (11, 12, 14, 620, 520, 100, 0.2, 3.0, True),
        (np.nan, 0.2, 1.0, np.nan, 510, np.nan, np.nan, 0.8, False),
    ]
    rows = [dict(base, **dict(zip(names, v, strict=True))) for v in values]
    d = np.array([600.0, 500.0, 620.0, 520.0])
    s = summarize(table(rows), 30.0, diameter_um=d, passive_diameter_um=700.0)
    assert set(s) == set(SUMMARY_UNITS)
    assert s["frequency"] == pytest.approx(2 / 30 * 60)  # two onsets seen in 30 s
    assert s["EF"] == pytest.approx(0.25)
    assert s["FPF"] == pytest.approx(0.25 * 4.0)
    assert s["EDD"] == pytest.approx(610.0)
    assert s["ESD"] == pytest.approx(510.0)
    assert s["relaxation_time"] == pytest.approx(2.5)  # complete ones only
    assert s["tone"] == pytest.approx(1 - 610 / 700)
    assert (s["D_mean"], s["D_max"], s["D_min"]) == (560.0, 620.0, 500.0)
    assert (s["n_contractions"], s["n_complete"], s["n_incomplete"]) == (3, 2, 1)
    # time-weighted mean for uneven sampling: 600 for 1 s, then 700 for 9 s
    tw = summarize(table([]), 10.0, diameter_um=[600, 600, 700, 700], time_s=[0, 1, 1.001, 10])
    assert tw["D_mean"] == pytest.approx((600 * 1 + 650 * 0.001 + 700 * 8.999) / 10)


def test_summarize_without_contractions():
    s = summarize(table([]), 60.0, diameter_um=np.full(10, 650.0), passive_diameter_um=700.0)
    assert s["frequency"] == 0 and s["FPF"] == 0 and math.isnan(s["EF"])
    assert s["tone"] == pytest.approx(1 - 650 / 700)  # the mean diameter stands in for EDD
    with pytest.raises(InputError, match="contractions"):
        summarize(pd.DataFrame({"x": [1]}), 60.0)
    with pytest.raises(InputError, match="duration_s"):
        summarize(table([]), 0.0)


def test_summarize_stages_counts_each_stage_and_takes_tone_from_a_passive_stage():
    # 100 s without flow, then 100 s at dP = 1 cmH2O, then a "Ca-free" stage: constant
    t, d, count = simulate(2, 200.0, lambda t: 0.0 if t < 100 else 1.0)
    ts, noisy = camera_samples(t, d, 2, drift=0.0)
    passive = 720.0
    ts = np.concatenate([ts, ts[-1] + 1 / FPS + np.arange(0, 30, 1 / FPS)])
    noisy = np.concatenate(
        [noisy, passive + NOISE_UM * np.random.default_rng(0).standard_normal(900)]
    )
    stage = np.where(ts < 100, 0, np.where(ts < t[-1], 1, 2))
    out = summarize_stages(
        noisy, ts, stage, ["no_flow", "flow", "ca_free"], passive_stage="ca_free", length_mm=5.0
    )
    assert list(out.index) == ["no_flow", "flow", "ca_free"]
    trig_t = t[np.flatnonzero(np.diff(count) > 0) + 1]
    expect = [np.sum(trig_t < 100), np.sum(trig_t >= 100)]
    # every onset except one whose minimum falls past the end of the contracting trace
    assert out.loc["no_flow", "n_contractions"] == expect[0]
    assert out.loc["flow", "n_contractions"] in (expect[1], expect[1] - 1)
    assert out.loc["no_flow", "frequency"] == pytest.approx(expect[0] / 100 * 60, rel=1e-3)
    assert out.loc["ca_free", "n_contractions"] == 0
    assert out["passive_diameter"].iloc[0] == pytest.approx(passive, abs=0.3)
    assert out.loc["no_flow", "tone"] == pytest.approx(
        1 - out.loc["no_flow", "EDD"] / out.loc["no_flow", "passive_diameter"]
    )
    assert out.attrs["units"]["frequency"] == "1/min"
    cohort = pd.concat({"v1": out, "v2": out}, names=["vessel"])
    assert cohort.loc[("v2", "flow"), "frequency"] == out.loc["flow", "frequency"]
    with pytest.raises(InputError, match="passive_stage"):
        summarize_stages(noisy, ts, stage, ["a", "b", "c"], passive_stage="nope")
    with pytest.raises(InputError, match="stage_index"):
        summarize_stages(noisy, ts, stage + 5, ["a", "b", "c"])
    with pytest.raises(InputError, match="stage_index: expected a 1-D array of stage indices"):
        summarize_stages(noisy, ts, ["a"] * len(ts), ["a", "b", "c"])
    with pytest.raises(InputError, match="passive"):
        summarize_stages(
            noisy, ts, stage, ["a", "b", "c"], passive_stage="c", passive_diameter_um=700.0
        )


@pytest.mark.slow
def test_full_simulated_validation_run(tmp_path, write_protocol):
    """A shortened validation protocol, without camera: per-stage frequency from the true
    diameter sampled at 30 fps with noise equals the simulator's count of onsets."""
    from elps import open_run
    from elps.acquisition.session import acquire
    from elps.runs import run_metadata

    protocol = write_protocol(
        {
            "name": "validation_short",
            "seed": 1,
            "camera": {"enabled": False},
            "stages": [
                {"name": "equilibrate", "duration_s": 30, "dP": 0, "Pavg": 3},
                {"name": "no_flow", "duration_s": 120, "dP": 0, "Pavg": 3},
                {"name": "flow", "duration_s": 120, "dP": 1, "Pavg": 3},
            ],
        }
    )
    run = acquire(protocol, tmp_path / "run", progress=False)
    ds = open_run(run.run_dir)
    t = ds["time"].to_numpy()
    d = ds["true_inner_diameter"].to_numpy()
    count = ds["true_contraction_count"].to_numpy()
    stage = ds["stage"].to_numpy()
    ts, noisy = camera_samples(t - t[0], d, 1)
    ts = ts + t[0]
    frame_stage = stage[np.clip(np.searchsorted(t, ts), 0, t.size - 1)]
    names = [s["name"] for s in run_metadata(ds)["stages"]]
    out = summarize_stages(noisy, ts, frame_stage, names)
    onsets = t[np.flatnonzero(np.diff(count) > 0) + 1]
    for k, name in enumerate(names[1:], start=1):
        in_stage = t[stage == k]
        true_n = np.sum((onsets >= in_stage[0]) & (onsets <= in_stage[-1]))
        assert out.loc[name, "n_contractions"] == true_n, name
    assert out.loc["flow", "frequency"] < out.loc["no_flow", "frequency"]


def test_a_trace_without_contractions_gives_a_typed_empty_table_and_a_stage_summary():
    """A run stopped in its first seconds (no contraction yet) is summarised, not an error."""
    t = np.arange(0.0, 3.0, 1 / 30)
    d = np.full_like(t, 200.0)
    table = find_contractions(d, t)
    assert table.empty
    assert table["t_start"].dtype == float and table["complete"].dtype == bool
    summary = summarize_stages(d, t, np.zeros_like(t), ["rest"])
    assert summary.loc["rest", "n_contractions"] == 0
    assert summary.loc["rest", "EDD"] != summary.loc["rest", "EDD"]  # NaN: no diastole seen


def test_traces_too_short_or_too_broken_for_a_contraction():
    """Shorter than one contraction: a typed table (possibly empty), never a crash; tracked
    stretches all shorter than the smoothing window: an error naming the diameter."""
    ts = np.arange(0.0, 1.5, 1 / FPS)
    partial = shape(ts, 0.2, 600.0, 90.0, 0.8, 2.0)  # falls and starts to relax, no plateau
    found = find_contractions(partial, ts)
    assert len(found) <= 1 and not found["complete"].any()
    broken = np.full(300, 600.0)
    broken[np.arange(300) % 10 >= 5] = np.nan  # 5 frames tracked, 5 not, ...
    with pytest.raises(InputError, match="diameter_um: no gap-free stretch"):
        find_contractions(broken, np.arange(300) * 0.1)


def test_the_passive_diameter_follows_the_transmural_pressure_of_each_stage():
    # a Ca-free stage sweeping Pavg 2-6 cmH2O: D = 600 + 20 (Pavg - 3) µm; then two active
    # stages at 10 % tone, at Pavg 5 and 3 (no contraction: the mean diameter is the EDD)
    t = np.arange(0, 90, 1 / 30)
    stage = np.where(t < 30, 0, np.where(t < 60, 1, 2))
    pavg = np.where(stage == 0, 2 + 4 * t / 30, np.where(stage == 1, 5.0, 3.0))
    d = (600 + 20 * (pavg - 3)) * np.where(stage == 0, 1.0, 0.9)
    d += np.random.default_rng(0).normal(0, 0.5, t.size)
    names = ["ca_free", "high", "low"]
    table = summarize_stages(d, t, stage, names, passive_stage="ca_free", pavg_cmH2O=pavg)
    np.testing.assert_allclose(table.loc[["high", "low"], "passive_diameter"], [640, 600], atol=1)
    np.testing.assert_allclose(table.loc[["high", "low"], "tone"], [0.1, 0.1], atol=0.003)
    assert "fitted over Pavg" in table.attrs["passive_source"]
    # without the pressures one passive diameter (the stage's mean) serves every stage: the
    # tone of the high-pressure stage comes out wrong, as before
    flat = summarize_stages(d, t, stage, names, passive_stage="ca_free")
    assert flat["passive_diameter"].nunique() == 1
    assert abs(flat.loc["high", "tone"] - 0.1) > 0.02 and abs(flat.loc["low", "tone"] - 0.1) > 0.02
    assert "no pressures" in flat.attrs["passive_source"]
    given = summarize_stages(d, t, stage, names, passive_diameter_um=600.0)
    assert given.attrs["passive_source"] == "given: 600 µm at every Pavg"
    assert summarize_stages(d, t, stage, names).attrs["passive_source"] == ""


def test_a_passive_ramp_of_one_and_a_half_cmh2o_gives_the_pressure_diameter_line():
    """Passive stage 0: Pavg ramps 2 -> 3.5 cmH2O (1.44 cmH2O over its 2-98 %: above the
    1 cmH2O a relation needs) along D = 500 + 40 Pavg um; stage 1 holds Pavg at 3 cmH2O.
    The line, read at each stage's mean Pavg: 500 + 40 x 2.75 = 610 um and 500 + 40 x 3 =
    620 um (not the passive stage's mean diameter, 610 um, for both)."""
    t = np.arange(200) / 10.0
    stages = np.repeat([0.0, 1.0], 100)
    pavg = np.concatenate([np.linspace(2.0, 3.5, 100), np.full(100, 3.0)])
    d = 500.0 + 40.0 * pavg
    passive, how = passive_at_pressure(d, t, stages, stages == 0, pavg, "passive")
    assert passive[0.0] == pytest.approx(610.0)
    assert passive[1.0] == pytest.approx(620.0)
    assert how.startswith("stage 'passive': D = 500 µm + 40 µm/cmH₂O × Pavg")
