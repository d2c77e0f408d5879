"""Plant models: the reference JSON, exact ZOH resampling, simulation, bad input."""

from __future__ import annotations

import json

import control
import numpy as np
import pytest
import scipy.linalg

from elps.acquisition.control.model import (
    StateSpaceModel,
    load_model,
    principal_log,
    reference_model_path,
    save_model,
    zoh,
)
from elps.errors import InputError


@pytest.fixture(scope="module")
def reference():
    return load_model(reference_model_path())


def test_reference_model_loads_with_its_provenance(reference):
    assert (reference.n, reference.m, reference.p) == (6, 2, 2)
    assert reference.Ts == pytest.approx(1 / 300)
    assert "elisha-evps" in reference.meta["source"]
    assert reference.meta["mpc_design_used_by_authors"]["Hp"] == 5
    # the physics sheet's calibration points: 0.1 V differential step
    t, y = reference.step([0.1, -0.1], 1.0)
    assert y[30, 0] == pytest.approx(1.31, abs=0.01)
    assert y[300, 0] == pytest.approx(3.54, abs=0.01)


def test_save_load_round_trip_keeps_matrices_and_extra_keys(reference, tmp_path):
    path = save_model(reference, tmp_path / "m.json")
    again = load_model(path)
    for name in ("G", "H", "C", "D"):
        np.testing.assert_array_equal(getattr(again, name), getattr(reference, name))
    assert again.Ts == reference.Ts
    data = json.loads(path.read_text())
    assert data["order"] == 6 and "observer_gain_L" in data


def test_resampling_is_exact_zero_order_hold(reference):
    """Resampled to 160 Hz, the model equals python-control's ZOH of the same continuous plant,
    and a piecewise-constant input held for whole periods gives the same outputs."""
    m160 = reference.resample(1 / 160)
    A, B = reference.continuous()
    sysd = control.c2d(control.ss(A, B, reference.C, reference.D), 1 / 160, method="zoh")
    np.testing.assert_allclose(m160.G, sysd.A, atol=1e-12)
    np.testing.assert_allclose(m160.H, sysd.B, atol=1e-12)
    # 300 Hz -> 100 Hz: input held for 3 samples at 300 Hz equals one sample at 100 Hz
    m100 = reference.resample(1 / 100)
    u100 = np.random.default_rng(0).normal(size=(50, 2))
    y100, _ = m100.simulate(u100)
    y300, _ = reference.simulate(np.repeat(u100, 3, axis=0))
    np.testing.assert_allclose(y100, y300[::3], atol=1e-9)
    back = m160.resample(reference.Ts)
    np.testing.assert_allclose(back.G, reference.G, atol=1e-12)


def test_principal_log_is_scipys_logm_by_eigendecomposition_or_by_logm_itself(reference):
    """The fast path (a diagonalisable matrix: the reference model's [[G, H], [0, I]]) gives
    logm's answer; a defective matrix (a Jordan block) has no eigenvector basis and goes to
    logm, whose answer is exact there."""
    n, m = reference.n, reference.m
    M = np.block([[reference.G, reference.H], [np.zeros((m, n)), np.eye(m)]])
    np.testing.assert_allclose(principal_log(M), scipy.linalg.logm(M).real, rtol=0, atol=1e-13)
    jordan = np.array([[2.0, 1.0], [0.0, 2.0]])
    np.testing.assert_allclose(
        principal_log(jordan), [[np.log(2.0), 0.5], [0.0, np.log(2.0)]], rtol=1e-12
    )


def test_simulation_matches_python_control(reference):
    u = np.random.default_rng(1).normal(size=(200, 2))
    y, x = reference.simulate(u)
    sys = control.ss(reference.G, reference.H, reference.C, reference.D, reference.Ts)
    resp = control.forced_response(sys, U=u.T)
    np.testing.assert_allclose(y, resp.outputs.T, atol=1e-10)
    assert x.shape == (201, 6)


def test_zoh_of_an_integrator_is_exact():
    G, H = zoh(np.zeros((1, 1)), np.ones((1, 1)), 0.25)
    assert G[0, 0] == 1.0 and H[0, 0] == pytest.approx(0.25)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{ not json", "line 1"),
        ('{"Ts_s": 0.01, "G": [[1]], "H": [[1]]}', "missing key(s) C"),
        ('{"Ts_s": 0.01, "G": [[1, 0]], "H": [[1]], "C": [[1]]}', "inconsistent model shapes"),
        ('{"Ts_s": -1, "G": [[1]], "H": [[1]], "C": [[1]]}', "Ts must be > 0"),
        ('{"Ts_s": 0.01, "G": [[NaN]], "H": [[1]], "C": [[1]]}', "NaN or inf"),
        ("[1, 2]", "expected a JSON object"),
    ],
)
def test_bad_model_files_name_the_file_and_the_problem(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(InputError, match="bad.json") as err:
        load_model(path)
    assert message in str(err.value)


def test_missing_model_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "nope.json")


def test_dc_gain_and_stability():
    m = StateSpaceModel(G=[[0.5]], H=[[1.0]], C=[[2.0]], Ts=0.1)
    assert m.dc_gain()[0, 0] == pytest.approx(4.0)
    assert m.is_stable()
    assert not StateSpaceModel(G=[[1.1]], H=[[1.0]], C=[[1.0]], Ts=0.1).is_stable()
