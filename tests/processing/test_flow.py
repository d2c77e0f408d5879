"""Windowed flow (Eq. 9), compliance storage, shear (Eq. 11), Re, Wo, the vessel's share of
the drop and the instantaneous flow: hand-derived values and the simulator's truth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import small_protocol

from elps.errors import InputError
from elps.processing.flow import (
    Hydraulics,
    dominant_frequency,
    eq9_flow,
    instantaneous_flow,
    reynolds_number,
    stage_windows,
    storage_flow,
    vessel_share,
    wall_shear_stress,
    window_table,
    womersley_number,
)
from elps.processing.reader import read_run
from elps.processing.sync import fit_clock

RATE = 160.0
A_C = 1.67  # mm^2


def test_windows_tile_each_stage_and_never_straddle_a_change_of_stage():
    t = np.arange(round(19 * RATE)) / RATE
    stage = np.where(t < 12, 0, 1)
    win = stage_windows(t, stage, window_s=5.0, min_fraction=0.5)
    assert win[["start", "stop"]].values.tolist() == [[0, 800], [800, 1600], [1920, 2720]]
    assert win["stage"].tolist() == [0, 0, 1]
    np.testing.assert_allclose(win["duration_s"], 5.0)
    # shorter tails (2 s in stage 0, 1.99 s in stage 1) are kept at a lower min_fraction
    win = stage_windows(t, stage, window_s=5.0, min_fraction=0.3)
    assert win[["start", "stop"]].values.tolist() == [
        [0, 800],
        [800, 1600],
        [1600, 1920],
        [1920, 2720],
        [2720, t.size - 1],
    ]
    with pytest.raises(InputError, match="window_s"):
        stage_windows(t, stage, window_s=0)


def _valve_run(n=4000, switch_at=1700, v_mm_s=0.6, delay=0):
    """Stages at +-v with the valve logged on from tick ``switch_at`` (acting ``delay``
    ticks later): syringe 1 pushes into side 1 before and (reversing) still into side 1
    through the swapped valve after."""
    t = np.arange(n) / RATE
    valve = (np.arange(n) >= switch_at).astype(float)
    step = v_mm_s / RATE
    dx1 = np.where(np.arange(n - 1) >= switch_at + delay, -step, step)
    x1 = np.r_[0.0, np.cumsum(dx1)]
    x2 = -x1
    return t, x1, x2, valve


def test_eq9_gives_the_syringe_flow_through_a_valve_switch():
    t, x1, x2, valve = _valve_run()
    win = stage_windows(t, np.zeros(t.size, int), window_s=5.0)
    q = eq9_flow(x1, x2, valve, win, A_C)
    expected = A_C * 0.6 * 60  # A_c / 2 * (v1 - v2), µL/min: 60.12
    np.testing.assert_allclose(q, expected, rtol=1e-12)
    assert win.iloc[2]["start"] < 1700 < win.iloc[2]["stop"]  # the switch is inside window 2
    naive = A_C * (np.diff(x1) - np.diff(x2)).sum() / 2 / (t[-1] - t[0]) * 60
    assert abs(naive) < 0.5 * expected  # without delta the reversed half cancels


def test_eq9_with_the_link_backends_command_delay():
    t, x1, x2, valve = _valve_run(delay=1)
    win = stage_windows(t, np.zeros(t.size, int), window_s=5.0)
    q = eq9_flow(x1, x2, valve, win, A_C, valve_delay_ticks=1)
    np.testing.assert_allclose(q, A_C * 0.6 * 60, rtol=1e-12)
    undelayed = eq9_flow(x1, x2, valve, win, A_C)
    # one increment of 2 * 0.6 / 160 mm counted with the wrong sign in window 2
    assert undelayed[2] == pytest.approx(A_C * 0.6 * 60 - A_C * 2 * 0.6 / RATE / 5 * 60)


def test_window_sums_add_up_to_the_whole_displacement():
    rng = np.random.default_rng(0)
    n = 5000
    t = np.arange(n) / RATE
    x1 = np.cumsum(rng.normal(0, 1e-3, n))
    x2 = np.cumsum(rng.normal(0, 1e-3, n))
    valve = (np.sin(np.arange(n) / 300) > 0).astype(float)
    stage = (t > 13).astype(int)
    win = stage_windows(t, stage, window_s=2.0, min_fraction=0.01)
    q = eq9_flow(x1, x2, valve, win, A_C)
    delta = np.where(valve[:-1] > 0, -1, 1)
    total = A_C / 2 * np.sum(delta * (np.diff(x1) - np.diff(x2))) * 60
    assert win["start"].iloc[0] == 0 and win["stop"].iloc[-1] == n - 1
    np.testing.assert_allclose(np.sum(q * win["duration_s"]), total, rtol=1e-9)


def test_storage_flow_of_rising_pressures():
    hyd = Hydraulics(side_compliance_m3_per_Pa=(1e-11, 2e-11), leak_resistance_Pa_s_per_m3=1e14)
    t = np.arange(2000) / RATE
    p1 = 3 + 0.5 * t  # cmH2O
    p2 = 3 + 0.1 * t
    win = stage_windows(t, np.zeros(t.size, int), window_s=5.0)
    got = storage_flow(p1, p2, t, win, hyd)
    # [C1 dP1/dt - C2 dP2/dt] / 2 + mean(P1 - P2) / (2 R_leak), m^3/s -> µL/min
    stored = (1e-11 * 0.5 - 2e-11 * 0.1) * 98.0665 / 2
    mean_dp = 0.4 * (win["t_start_s"] + win["t_end_s"]).to_numpy() / 2 * 98.0665
    mean_dp -= 0.4 * 98.0665 / RATE / 2  # the left-point sum over the window's ticks
    expected = (stored + mean_dp / (2 * 1e14)) * 1e9 * 60
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_instantaneous_flow_removes_compliance_storage():
    hyd = Hydraulics(side_compliance_m3_per_Pa=(4e-12, 4e-12), leak_resistance_Pa_s_per_m3=1e30)
    t, x1, x2, valve = _valve_run(n=3000, switch_at=10**6, v_mm_s=0.3)
    p1 = 3 + 0.8 * t  # rising dP takes up volume: C (dP1/dt - dP2/dt) / 2
    p2 = np.full(t.size, 3.0)
    q = instantaneous_flow(t, x1, x2, valve, p1, p2, hyd)
    syringe = A_C * 0.3 * 60
    taken = 4e-12 * 0.8 * 98.0665 / 2 * 1e9 * 60
    np.testing.assert_allclose(q, syringe - taken, rtol=1e-9)
    plain = instantaneous_flow(t, x1, x2, valve, p1, p2, hyd, compliance=False)
    np.testing.assert_allclose(plain, syringe, rtol=1e-9)


def test_shear_reynolds_womersley_and_share_by_hand():
    mu, rho = 0.69e-3, 993.0
    # Q = 60 µL/min = 1e-9 m^3/s through D = 1 mm
    assert wall_shear_stress(60.0, 1000.0, mu) == pytest.approx(
        32 * 0.69e-3 * 1e-9 / (np.pi * 1e-9) * 10
    )
    assert wall_shear_stress(60.0, 1000.0, mu) == pytest.approx(0.070282, rel=1e-4)
    assert reynolds_number(-60.0, 1000.0, mu, rho) == pytest.approx(1.8324, rel=1e-4)
    assert womersley_number(1000.0, 1.0, mu, rho) == pytest.approx(1.50353, rel=1e-4)
    # 128 mu L Q / (pi D^4) = 0.14057 Pa across the vessel of a 1 cmH2O drop
    assert vessel_share(60.0, 1000.0, 1.0, 5.0, mu) == pytest.approx(0.14057 / 98.0665, rel=1e-4)
    assert np.isnan(vessel_share(60.0, 1000.0, 0.05, 5.0, mu))  # |dP| too small to divide


def test_hydraulics_from_a_runs_protocol():
    hyd = Hydraulics.from_protocol({"rig": {"plunger_area_mm2": 2.0, "retired_key": 1}})
    assert hyd.plunger_area_mm2 == 2.0 and hyd.vessel_length_mm == 5.0  # defaults filled in
    with pytest.raises(InputError, match="rig/vessel"):
        Hydraulics.from_protocol({"vessel": {"length_mm": -1}})


def test_dominant_frequency_of_a_pumping_vessel():
    rng = np.random.default_rng(1)
    t = np.arange(0, 300, 1 / 30)
    d = 700 - 40 * np.maximum(0, np.sin(2 * np.pi * 0.11 * t)) ** 4 + rng.normal(0, 1, t.size)
    assert dominant_frequency(t, d) == pytest.approx(0.11, abs=0.01)
    assert np.isnan(dominant_frequency(t[:300], d[:300]))  # 10 s: too short for 0.02 Hz


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """Steady flow after a step, then a ramp; no camera (the truth's diameters)."""
    import yaml

    from elps.acquisition.session import acquire

    data = small_protocol(
        {"name": "settle", "duration_s": 5, "dP": 0, "Pavg": 3},
        {"name": "flow", "duration_s": 15, "dP": 1, "Pavg": 3},
        {
            "name": "ramp",
            "duration_s": 15,
            "dP": {"type": "ramp", "start": 1, "end": 2.5},
            "Pavg": 3,
        },
    )
    tmp = tmp_path_factory.mktemp("flow")
    (tmp / "p.yaml").write_text(yaml.safe_dump(data))
    return read_run(acquire(tmp / "p.yaml", tmp / "run", progress=False).run_dir)


def _ticks(run):
    c = run.control
    t = fit_clock(c["t_device_s"], c["t_host_s"], latency_s=0.0005).to_host(c["t_device_s"])
    return pd.DataFrame(
        {
            "t_s": t,
            **{
                k: c[k].to_numpy() for k in ("stage", "x1", "x2", "valve", "p1", "p2", "dP", "Pavg")
            },
        }
    )


def _per_window(values, windows):
    """Plain mean of per-tick values over each window's ticks."""
    v = np.asarray(values)
    return np.array(
        [v[a:b].mean() for a, b in zip(windows.tick_start, windows.tick_stop, strict=True)]
    )


def test_eq9_against_the_simulators_true_mean_flow(sim_run):
    ticks = _ticks(sim_run)
    hyd = Hydraulics.from_protocol(sim_run.protocol)
    truth = sim_run.truth
    frames = pd.DataFrame(
        {
            "t_s": truth["t_true_s"],
            "inner_diameter": truth["inner_diameter"],
            "outer_diameter": truth["outer_diameter"],
        }
    )
    w = window_table(ticks, hyd, frames=frames, window_s=5.0, womersley_frequency_hz=0.1)
    true_q = _per_window(truth["Q_vessel"], w)
    flowing = w["stage"] > 0
    rel9 = np.abs(w["Q_eq9"] - true_q)[flowing] / true_q[flowing]
    rel = np.abs(w["Q_mean"] - true_q)[flowing] / true_q[flowing]
    assert rel9.max() <= 0.02  # acceptance: Eq. 9 within 2 % on 5 s windows
    # with the compliance storage removed: within 0.1 % where the window holds neither the
    # dP step's transient (the window starting at 5 s) nor a valve switch (whose 20 ms closure
    # and the switch feedforward move the syringes without reaching the vessel), 0.6 % there
    t = ticks["t_s"].to_numpy()
    toggles = t[np.flatnonzero(np.diff(ticks["valve"].to_numpy()) != 0) + 1]
    start = w["t_start_s"].to_numpy()
    switched = np.array([np.any((toggles >= a) & (toggles < a + 5.0)) for a in start])
    transient = switched | np.isclose(start, 5.0, atol=0.01)
    assert switched.sum() >= 1 and transient.sum() >= 2  # the fixture has both kinds
    assert rel[~transient[flowing]].max() <= 0.001
    assert rel.max() <= 0.006
    assert rel.max() < rel9.max()
    true_share = _per_window(truth["vessel_share"], w)
    np.testing.assert_allclose(w["vessel_share"][flowing], true_share[flowing], rtol=0.03)
    true_tau = _per_window(truth["tau_w"], w)
    np.testing.assert_allclose(w["tau_w"][flowing], true_tau[flowing], rtol=0.02)
    assert (w["Re"] < 20).all() and (w["Wo"] < 0.8).all()
    assert w.attrs["units"]["Q_mean"] == "uL/min" and w.attrs["units"]["tau_w"] == "dyn/cm2"


def test_instantaneous_flow_against_the_truth(sim_run):
    ticks = _ticks(sim_run)
    hyd = Hydraulics.from_protocol(sim_run.protocol)
    q = instantaneous_flow(ticks.t_s, ticks.x1, ticks.x2, ticks.valve, ticks.p1, ticks.p2, hyd)
    true_q = sim_run.truth["Q_vessel"].to_numpy()
    steady = (ticks["stage"] > 0).to_numpy() & (ticks["t_s"] > 7).to_numpy()
    rms = np.sqrt(np.mean((q - true_q)[steady] ** 2))
    assert rms < 0.02 * np.sqrt(np.mean(true_q[steady] ** 2))
    plain = instantaneous_flow(
        ticks.t_s, ticks.x1, ticks.x2, ticks.valve, ticks.p1, ticks.p2, hyd, compliance=False
    )
    # the ramp fills the compliances: C dP/dt / 2 ~ 1.2 µL/min the syringes push but the
    # vessel never sees; only the model-corrected estimate removes it
    # (away from the valve switch, whose closure is not compliance storage)
    t = ticks["t_s"].to_numpy()
    toggles = t[np.flatnonzero(np.diff(ticks["valve"].to_numpy()) != 0) + 1]
    switching = np.any(np.abs(t[:, None] - toggles[None, :]) < 0.25, axis=1)
    ramp = (ticks["stage"] == 2).to_numpy() & (t > 21) & ~switching
    storage = np.mean(plain - true_q, where=ramp)
    assert storage == pytest.approx(4.05e-12 * 0.1 * 98.0665 / 2 * 6e10, rel=0.2)
    assert abs(np.mean(q - true_q, where=ramp)) < 0.1 * storage
