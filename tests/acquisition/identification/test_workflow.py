"""The identification workflow (elps-identify): excitation run, records, SISO model of
Appendix A, figures and the command line."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pandas as pd
import pytest

import elps
from elps.acquisition.control.design import design
from elps.acquisition.control.model import StateSpaceModel, load_model
from elps.acquisition.identification import estimator
from elps.acquisition.identification.excitation import random_binary
from elps.acquisition.identification.workflow import (
    Record,
    excitation_run,
    frequency_singular_values,
    identify_record,
    mean_syringe_velocity,
    read_record,
    settling_time_s,
    siso_velocity_model,
)
from elps.cli import identify_main
from elps.errors import InputError

TS_S = 1 / 300


@pytest.fixture(scope="module")
def excitation(tmp_path_factory):
    return excitation_run(tmp_path_factory.mktemp("id") / "run", duration_s=8.0, seed=3)


def test_excitation_run_applies_the_rbs_open_loop(excitation):
    ds = elps.open_run(excitation)
    meta = json.loads((excitation / "metadata.json").read_text())
    assert meta["kind"] == "identification" and meta["status"] == "completed"
    assert meta["excitation"]["amplitude_V"] == 0.6 and meta["excitation"]["band_hz"] == 30.0
    expected = random_binary(len(ds.u1), 0.6, 30.0, TS_S, rng=3, n_inputs=2)
    np.testing.assert_array_equal(np.column_stack([ds.u1, ds.u2]), expected)
    assert not ds.valve.values.any()
    # the drives follow the input: stage speed ~ 20 mm/s per V (physics sheet)
    speed = np.diff(ds.true_x1.values) * 300
    assert np.median(speed[expected[:-1, 0] > 0]) == pytest.approx(12.0, rel=0.05)


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"seed": -1}, "seed: expected an integer >= 0, got -1"),
        ({"rate_hz": 0.0}, "rate_hz: expected a positive sampling rate in Hz, got 0.0"),
        ({"duration_s": float("nan")}, "duration_s: expected a positive record length"),
        ({"band_hz": 200.0}, r"band_hz must be in \(0, 150\] Hz"),
    ],
)
def test_excitation_run_refuses_bad_settings_before_writing(tmp_path, setting, message):
    with pytest.raises(InputError, match=message):
        excitation_run(tmp_path / "run", **setting)
    assert list(tmp_path.iterdir()) == []


def test_identify_record_says_each_step_and_listening_changes_nothing(excitation, monkeypatch):
    record = read_record(excitation)
    monkeypatch.setattr(estimator, "STATUS_INTERVAL_S", 0.0)  # a heartbeat every evaluation
    lines: list[str] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        said = identify_record(record, 6, status=lines.append)
        est = record.split(0.5)[0]
        silent = estimator.identify(record.u[est], record.y[est], record.Ts, 6)
    for name in ("G", "H", "C", "K"):
        np.testing.assert_array_equal(getattr(said.model, name), getattr(silent, name))
    steps = [line for line in lines if not re.match(r"PEM pass \d+: \d+ evaluations", line)]
    assert steps[:3] == [
        "identifying the order-6 model (u1, u2 -> dP, Pavg) on the first 1200 samples",
        "subspace step (CVA, horizon 10) on 1200 samples",
        "PEM refinement of the order-6 model from cost 2",
    ]
    assert steps[3].startswith("PEM pass 1: cost 2 -> ")
    assert "validating on the other 1200 samples" in steps
    assert "identifying the order-3 SISO model (syringe velocity -> dP, App. A)" in steps
    # the MIMO model's pass 1 heartbeats: one per evaluation, each with the lowest cost so
    # far, the last with the pass's result
    pattern = r"PEM pass 1: (\d+) evaluations, lowest cost (\S+)"
    mimo = lines[: lines.index(steps[3])]
    beats = [(int(m[1]), float(m[2])) for m in map(re.compile(pattern).match, mimo) if m]
    final = re.match(r"PEM pass 1: cost 2 -> (\S+) in (\d+) evaluations", steps[3])
    assert [n for n, _ in beats] == list(range(1, int(final[2]) + 1))
    costs = [cost for _, cost in beats]
    assert costs == sorted(costs, reverse=True) and costs[0] == pytest.approx(2.0)
    assert costs[-1] == pytest.approx(float(final[1]), rel=1e-5)


def test_record_from_a_run_uses_the_raw_pressures(excitation):
    record = read_record(excitation)
    ds = elps.open_run(excitation)
    assert record.Ts == pytest.approx(TS_S)
    np.testing.assert_array_equal(record.y[:, 0], ds.p1.values - ds.p2.values)
    np.testing.assert_array_equal(record.y[:, 1], 0.5 * (ds.p1.values + ds.p2.values))
    np.testing.assert_array_equal(record.x, np.column_stack([ds.x1, ds.x2]))


def test_record_from_csv(tmp_path):
    t = np.arange(50) * 0.01
    frame = pd.DataFrame({"t_s": t, "u1": np.sin(t), "u2": np.cos(t), "p1": 3 + t, "p2": 3 - t})
    frame.to_csv(tmp_path / "r.csv", index=False)
    record = read_record(tmp_path / "r.csv")
    assert record.Ts == pytest.approx(0.01) and record.x is None
    np.testing.assert_allclose(record.y, np.column_stack([2 * t, np.full(50, 3.0)]))
    frame.drop(columns=["p2"]).to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(InputError, match="p2"):
        read_record(tmp_path / "bad.csv")
    frame.assign(t_s=t**2).to_csv(tmp_path / "uneven.csv", index=False)
    with pytest.raises(InputError, match="uniform"):
        read_record(tmp_path / "uneven.csv")
    with pytest.raises(InputError, match="not found"):
        read_record(tmp_path / "missing.csv")


def test_mean_syringe_velocity_is_eq_A1():
    x = np.array([[0.0, 0.0], [0.1, -0.1], [0.3, -0.3], [0.5, -0.5]])
    # Δx1 = 0.1, 0.2, 0.2 (last repeated); v = (Δx1 - Δx2) / (2 Ts) with Ts = 0.01 s
    np.testing.assert_allclose(mean_syringe_velocity(x, None, 0.01), [10, 20, 20, 20])
    valve = np.array([0, 0, 1, 1])  # δ = -1 while the valve is on
    np.testing.assert_allclose(mean_syringe_velocity(x, valve, 0.01), [10, 20, -20, -20])


def test_settling_time_of_a_first_order_lag():
    # y[k] = 1 - a^k: inside 2 % from the first k with a^k <= 0.02, k = ceil(ln 0.02 / ln a)
    a = 0.9
    model = StateSpaceModel(G=[[a]], H=[[1 - a]], C=[[1.0]], Ts=0.01)
    k = int(np.ceil(np.log(0.02) / np.log(a)))
    assert settling_time_s(model) == pytest.approx(k * 0.01)


def test_frequency_singular_values_of_a_decoupled_plant():
    a, g = np.array([0.9, 0.5]), np.array([4.0, 1.0])
    model = StateSpaceModel(G=np.diag(a), H=np.diag(g * (1 - a)), C=np.eye(2), Ts=0.01)
    freq = np.array([0.01, 1.0, 10.0])
    z = np.exp(2j * np.pi * freq * 0.01)[:, None]
    gains = np.abs(g * (1 - a) / (z - a))
    smax, smin = frequency_singular_values(model, freq)
    np.testing.assert_allclose(smax, gains.max(axis=1), rtol=1e-10)
    np.testing.assert_allclose(smin, gains.min(axis=1), rtol=1e-10)


def test_cli_identifies_a_run_and_the_model_designs(excitation, tmp_path, capsys):
    out = tmp_path / "ident"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        code = identify_main([str(excitation), "--order", "6", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    for name in ("model.json", "validation.png", "singular_values.png", "siso.png"):
        assert (out / name).stat().st_size > 0 and str(out / name) in printed
    model = load_model(out / "model.json")
    assert model.n == 6 and model.Ts == pytest.approx(TS_S) and model.K is not None
    info = model.meta["identification"]
    assert min(info["validation_fit_simulation_percent"]) > 70
    siso = model.meta["siso_velocity_to_dP"]
    assert siso["recommended_window_s"] == pytest.approx(10 * siso["settling_time_2pct_s"])
    assert 0.05 < siso["settling_time_2pct_s"] < 3.0
    assert design(model, rate_hz=160).gains.K1.shape == (2, 10)


def test_cli_refuses_bad_sources(tmp_path, capsys):
    assert identify_main([str(tmp_path / "missing.csv"), "--out", str(tmp_path)]) == 2
    assert "missing.csv" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        identify_main(["--out", str(tmp_path)])


def test_a_command_delay_is_undone_when_reading_the_record(tmp_path):
    # the sim with the link's one-tick delay: the command logged at tick k acts in tick k + 1
    from elps.acquisition.config import CameraConfig, RigConfig, VesselConfig
    from elps.acquisition.control.delay import CommandDelay
    from elps.acquisition.sim.backend import SimBackend

    rig = CommandDelay(SimBackend(RigConfig(), VesselConfig(), CameraConfig(), 300.0, 5))
    run = excitation_run(
        tmp_path / "run", duration_s=2.0, seed=5, backend=rig, command_delay_ticks=1
    )
    ds = elps.open_run(run)
    record = read_record(run)
    logged = np.column_stack([ds.u1, ds.u2])
    np.testing.assert_array_equal(record.u[1:], logged[:-1])
    np.testing.assert_array_equal(record.u[0], [0.0, 0.0])
    # stage 1 moves during tick k with the sign of the input that acted then (20 mm/s per V)
    speed = np.diff(ds.true_x1.values) * 300
    np.testing.assert_allclose(np.median(speed[1:] / record.u[1:-1, 0]), 20.0, rtol=0.05)
    assert np.mean(np.sign(speed) == np.sign(record.u[:-1, 0])) > 0.97
    assert np.mean(np.sign(speed) == np.sign(logged[:-1, 0])) < 0.92


def test_siso_model_is_identified_from_the_syringe_velocity_to_dP():
    """A record whose dP is a known first-order lag of the Eq. A.1 velocity (gain 0.5
    cmH2O per mm/s, pole 0.9) and whose Pavg is another input's lag (gain 2, pole 0.5): the
    Appendix A model is dP's, its gain, pole and 2 % settling time those worked out by hand."""
    rng = np.random.default_rng(7)
    ts, n = 0.01, 3000
    v = np.repeat(rng.choice([-1.0, 1.0], n // 10), 10)  # mm/s, held 10 samples
    other = np.repeat(rng.choice([-1.0, 1.0], n // 7 + 1), 7)[:n]
    dP, pavg = np.zeros(n), np.zeros(n)
    for k in range(n - 1):
        dP[k + 1] = 0.9 * dP[k] + 0.1 * 0.5 * v[k]
        pavg[k + 1] = 0.5 * pavg[k] + 0.5 * 2.0 * other[k]
    x1 = np.r_[0.0, np.cumsum(v[:-1] * ts)]  # Eq. A.1: v = (dx1 - dx2) / (2 Ts)
    record = Record(
        u=np.column_stack([v, other]),
        y=np.column_stack([dP, pavg]),
        Ts=ts,
        x=np.column_stack([x1, -x1]),
    )
    siso = siso_velocity_model(record, order=1)
    assert siso.model.dc_gain()[0, 0] == pytest.approx(0.5, rel=0.01)
    assert np.abs(siso.model.poles()) == pytest.approx([0.9], abs=0.01)
    k = int(np.ceil(np.log(0.02) / np.log(0.9)))  # 1 - 0.9^k within 2 % from k = 38
    assert siso.settling_time_s == pytest.approx(k * ts, abs=1.5 * ts)
    assert siso.fit_percent > 99
