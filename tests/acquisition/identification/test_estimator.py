"""Specifications of system identification (acquisition/identification/estimator.py)."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from elps.acquisition.control.model import StateSpaceModel, load_model, reference_model_path
from elps.acquisition.identification import estimator as identify_module
from elps.acquisition.identification.estimator import (
    compare,
    fit_percent,
    identify,
    predict,
    select_order,
    singular_values,
)
from elps.acquisition.identification.excitation import random_binary
from elps.errors import InputError

# ---------------------------------------------------------------------------------------------
# Test systems


def random_system(seed: int = 0) -> StateSpaceModel:
    """A stable 2-input 2-output 6th-order system: pole pairs 0.95∠0.3, 0.9∠0.9, 0.8∠1.8 rad,
    in a random well-conditioned basis."""
    rng = np.random.default_rng(seed)
    blocks = [
        r * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        for r, a in ((0.95, 0.3), (0.9, 0.9), (0.8, 1.8))
    ]
    T = np.linalg.qr(rng.standard_normal((6, 6)))[0] @ np.diag(rng.uniform(0.5, 2.0, 6))
    G = T @ scipy.linalg.block_diag(*blocks) @ np.linalg.inv(T)
    return StateSpaceModel(G, rng.standard_normal((6, 2)), rng.standard_normal((2, 6)), Ts=0.01)


def kalman_gain(model, Bw):
    """Steady-state predictor gain for process noise Bw w and unit output noise."""
    P = scipy.linalg.solve_discrete_are(model.G.T, model.C.T, Bw @ Bw.T, np.eye(model.p))
    return model.G @ P @ model.C.T @ np.linalg.inv(model.C @ P @ model.C.T + np.eye(model.p))


def record(model, n_samples, rng, noise_fraction=0.02, u=None):
    """(u, y) with white input (or ``u``) and white output noise of ``noise_fraction`` times the
    noise-free output's standard deviation."""
    if u is None:
        u = rng.standard_normal((n_samples, model.m))
    y, _ = model.simulate(u)
    return u, y + noise_fraction * y.std(axis=0) * rng.standard_normal(y.shape)


def frequency_response(model, n_freq=64):
    """(n_freq, p, m) values of C (zI - G)^-1 H + D on z = exp(jω), ω in (0, π)."""
    z = np.exp(1j * np.linspace(0.01, np.pi - 0.01, n_freq))
    eye = np.eye(model.n)
    return np.array([model.C @ np.linalg.solve(zk * eye - model.G, model.H) + model.D for zk in z])


@pytest.fixture(scope="module")
def random_case():
    true = random_system()
    rng = np.random.default_rng(1)
    u, y = record(true, 3000, rng)
    u_val, y_val = record(true, 2000, rng)
    sub = identify(u, y, true.Ts, 6, refine=False)
    ref = identify(u, y, true.Ts, 6)
    return true, (u, y, u_val, y_val), sub, ref


@pytest.fixture(scope="module")
def rig_case():
    """The authors' model excited as in the paper: RBS ±0.6 V, 30 Hz band, 15 s at 300 Hz,
    sensor noise 0.02 cmH2O on both outputs."""
    true = load_model(reference_model_path())
    rng = np.random.default_rng(7)
    u = random_binary(4500, 0.6, 30.0, true.Ts, rng, n_inputs=2)
    u_val = random_binary(4500, 0.6, 30.0, true.Ts, rng, n_inputs=2)
    y = true.simulate(u)[0] + 0.02 * rng.standard_normal((4500, 2))
    y_val = true.simulate(u_val)[0] + 0.02 * rng.standard_normal((4500, 2))
    sub = identify(u, y, true.Ts, 6, refine=False)
    ref = identify(u, y, true.Ts, 6)
    return true, (u, y, u_val, y_val), sub, ref


# ---------------------------------------------------------------------------------------------
# Fit, prediction, comparison


def test_fit_percent_hand_values():
    y = np.array([[1.0, 0.0], [2.0, 2.0], [3.0, 4.0]])
    assert np.allclose(fit_percent(y, y), 100.0)
    assert np.allclose(fit_percent(y, np.tile(y.mean(axis=0), (3, 1))), 0.0)
    # column 0: ||e|| = 1, ||y - mean|| = sqrt(2): 100 (1 - 1/sqrt 2)
    y_hat = y + np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    assert fit_percent(y, y_hat) == pytest.approx([100 * (1 - 1 / np.sqrt(2)), 100.0])
    with pytest.raises(InputError, match="shape"):
        fit_percent(y, y[:2])


def test_predict_without_K_is_free_simulation_and_one_step_is_exact_on_clean_data():
    true = random_system()
    rng = np.random.default_rng(2)
    u = rng.standard_normal((300, 2))
    x0 = rng.standard_normal(6)
    y, _ = true.simulate(u, x0)
    assert np.allclose(predict(true, u, y, 1, x0), y)
    noisy = y + rng.standard_normal(y.shape)
    assert np.allclose(predict(true, u, noisy, 1, x0), y)  # K = None: noise never enters


def test_prediction_over_a_long_record_matches_the_plain_recursion():
    true = random_system()
    rng = np.random.default_rng(11)
    u = rng.standard_normal((20_000, 2))  # several chunks of the internal recursion
    x0 = rng.standard_normal(6)
    assert np.allclose(predict(true, u, np.zeros((20_000, 2)), 1, x0), true.simulate(u, x0)[0])


def test_k_step_prediction_matches_kalman_filter_then_open_loop():
    true = random_system()
    rng = np.random.default_rng(3)
    K = kalman_gain(true, 0.3 * rng.standard_normal((6, 2)))
    model = StateSpaceModel(true.G, true.H, true.C, Ts=true.Ts, K=K)
    u, y = rng.standard_normal((40, 2)), rng.standard_normal((40, 2))
    k, t = 3, 25
    x = np.zeros(6)
    for j in range(t - k + 1):  # filter: x̂[t-k+1 | t-k]
        x = model.G @ x + model.H @ u[j] + K @ (y[j] - model.C @ x)
    for j in range(t - k + 1, t):  # open loop to x̂[t | t-k]
        x = model.G @ x + model.H @ u[j]
    assert predict(model, u, y, k)[t] == pytest.approx(model.C @ x)
    long = predict(model, u, y, k=len(u) + 1)
    assert np.allclose(long, model.simulate(u)[0])  # no data within reach: free simulation


def test_compare_estimates_the_initial_state():
    true = random_system()
    rng = np.random.default_rng(4)
    u = rng.standard_normal((500, 2))
    y, _ = true.simulate(u, 5.0 * rng.standard_normal(6))
    result = compare(true, u, y)
    assert np.allclose(result.fit_simulation_percent, 100.0, atol=1e-6)
    assert np.allclose(result.fit_prediction_percent, 100.0, atol=1e-6)
    assert np.allclose(result.y_simulated, y, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# Identification: known systems


def test_random_system_poles_and_frequency_response_recovered(random_case):
    true, (_, _, u_val, y_val), _, ref = random_case
    est = np.sort_complex(ref.poles())
    for pole in true.poles():
        assert np.min(np.abs(est - pole)) < 5e-3
    err = np.abs(frequency_response(ref) - frequency_response(true))
    assert err.max() / np.abs(frequency_response(true)).max() < 0.01
    assert np.all(compare(ref, u_val, y_val).fit_simulation_percent >= 95.0)


def test_rig_model_identified_from_the_papers_excitation(rig_case):
    true, (_, _, u_val, y_val), sub, ref = rig_case
    assert ref.n == 6 and ref.K.shape == (6, 2) and ref.Ts == true.Ts
    assert np.allclose(ref.D, 0.0)
    assert np.all(compare(ref, u_val, y_val).fit_simulation_percent >= 90.0)
    assert np.all(compare(sub, u_val, y_val).fit_simulation_percent >= 90.0)
    est = ref.poles()
    for pole in true.poles():  # including the slow 0.9985 mode and the 18 Hz pairs
        assert np.min(np.abs(est - pole)) < 1e-3
    assert np.allclose(ref.dc_gain(), true.dc_gain(), rtol=0.01)


@pytest.mark.parametrize("case", ["random_case", "rig_case"])
def test_refinement_never_worse_than_subspace(case, request):
    _, (u, y, u_val, y_val), sub, ref = request.getfixturevalue(case)
    info = ref.meta["identification"]
    assert info["refinement"] == "accepted"
    assert info["refined_cost"] <= info["subspace_cost"]
    val_sub, val_ref = compare(sub, u_val, y_val), compare(ref, u_val, y_val)
    assert np.all(val_ref.fit_prediction_percent >= val_sub.fit_prediction_percent - 0.05)
    assert np.all(val_ref.fit_simulation_percent >= val_sub.fit_simulation_percent - 0.05)


def test_refinement_result_worse_than_subspace_is_rejected(random_case, monkeypatch):
    """An optimiser that ends worse than it started leaves the subspace estimate in place."""
    _, (u, y, _, _), sub, _ = random_case

    def worse(fun, x0, **_):
        x = x0 + 1e-2
        r = fun(x)
        return scipy.optimize.OptimizeResult(
            x=x, cost=0.5 * r @ r, status=1, message="fake", nfev=1
        )

    monkeypatch.setattr(identify_module.scipy.optimize, "least_squares", worse)
    kept = identify(u, y, sub.Ts, 6)
    info = kept.meta["identification"]
    assert info["refinement"].startswith("rejected")
    assert info["refined_cost"] == info["subspace_cost"]
    assert np.allclose(kept.G, sub.G) and np.allclose(kept.K, sub.K)


@pytest.mark.parametrize("method", ["cva", "moesp", "n4sid"])
def test_every_subspace_method_recovers_the_random_system(method, random_case):
    true, (u, y, u_val, y_val), _, _ = random_case
    sub = identify(u, y, true.Ts, 6, method=method, refine=False)
    assert np.all(compare(sub, u_val, y_val).fit_simulation_percent >= 95.0)


def test_feedthrough_and_simulation_focus():
    rng = np.random.default_rng(5)
    base = random_system()
    D = np.array([[0.5, 0.0], [0.0, -0.3]])
    true = StateSpaceModel(base.G, base.H, base.C, D, base.Ts)
    u, y = record(true, 2000, rng)
    u_val, y_val = record(true, 1000, rng)
    model = identify(u, y, true.Ts, 6, estimate_D=True, focus="simulation")
    assert model.K is None
    assert np.allclose(model.D, D, atol=0.02)
    assert np.all(compare(model, u_val, y_val).fit_simulation_percent >= 95.0)


def test_innovation_gain_estimated_for_process_noise():
    """With noise entering the states, the refined K predicts as well as the true Kalman gain."""
    rng = np.random.default_rng(6)
    base = random_system()
    K = kalman_gain(base, 0.3 * rng.standard_normal((6, 2)))
    true = StateSpaceModel(base.G, base.H, base.C, Ts=base.Ts, K=K)

    def innovations_record(n_samples):
        u, e = rng.standard_normal((n_samples, 2)), rng.standard_normal((n_samples, 2))
        x, y = np.zeros(6), np.empty((n_samples, 2))
        for k in range(n_samples):
            y[k] = true.C @ x + e[k]
            x = true.G @ x + true.H @ u[k] + K @ e[k]
        return u, y

    u, y = innovations_record(3000)
    u_val, y_val = innovations_record(2000)
    model = identify(u, y, true.Ts, 6)
    best = compare(true, u_val, y_val).fit_prediction_percent
    assert np.all(compare(model, u_val, y_val).fit_prediction_percent >= best - 0.5)
    lam = np.array(model.meta["identification"]["innovation_covariance"])
    assert np.allclose(lam, np.eye(2), atol=0.1)


def test_order_selection_and_singular_values(random_case):
    true, (u, y, u_val, y_val), _, _ = random_case
    s = singular_values(u, y, 10)
    assert s.shape == (20,) and np.all(np.diff(s) <= 0) and 0 < s[-1] <= s[0] <= 1
    assert s[5] / s[6] > 3 * max(s[k] / s[k + 1] for k in range(6, 19))  # gap after n = 6
    result = select_order(u, y, true.Ts, [2, 6], u_val, y_val, refine=False)
    assert result.orders == (2, 6) and result.fit_percent.shape == (2, 2)
    assert result.best_order == 6
    assert np.all(result.fit_percent[1] > result.fit_percent[0])
    assert np.allclose(result.singular_values, s)


def test_metadata_is_json_ready(random_case):
    _, _, _, ref = random_case
    info = json.loads(json.dumps(ref.meta))["identification"]
    assert info["method"] == "cva" and info["horizon"] == 10 and len(info["x0"]) == 6


# ---------------------------------------------------------------------------------------------
# Warnings


@pytest.mark.filterwarnings("ignore:identified model fits the estimation data poorly")
def test_unstable_subspace_estimate_is_stabilised_with_a_warning():
    true = StateSpaceModel([[1.01, 0.0], [0.0, 0.5]], [[1.0], [1.0]], [[1.0, 1.0]], Ts=1.0)
    rng = np.random.default_rng(8)
    u = rng.standard_normal((400, 1))
    y = true.simulate(u)[0]
    with pytest.warns(RuntimeWarning, match=r"subspace estimate is unstable \(largest pole"):
        model = identify(u, y, 1.0, 2, refine=False)
    assert np.all(np.abs(model.poles()) < 1.0)


def test_poor_fit_warns_with_the_numbers():
    rng = np.random.default_rng(9)
    u, y = rng.standard_normal((600, 1)), rng.standard_normal((600, 1))
    poorly = r"fits the estimation data poorly: free-simulation fit \[-?\d+\.\d\] %"
    with pytest.warns(RuntimeWarning, match=poorly):
        identify(u, y, 1.0, 2)


# ---------------------------------------------------------------------------------------------
# Bad input


@pytest.fixture()
def data():
    rng = np.random.default_rng(10)
    return rng.standard_normal((500, 2)), rng.standard_normal((500, 2))


def test_nan_and_inf_named_with_first_bad_row(data):
    u, y = data
    y = y.copy()
    y[17, 1] = np.nan
    with pytest.raises(InputError, match=r"y holds NaN or inf \(first at row 17, column 1\)"):
        identify(u, y, 0.01, 2)
    u = u.copy()
    u[3, 0] = np.inf
    with pytest.raises(InputError, match=r"u holds NaN or inf \(first at row 3"):
        identify(u, data[1], 0.01, 2)


def test_mismatched_lengths_and_bad_sample_time(data):
    u, y = data
    with pytest.raises(InputError, match="u has 500 samples and y has 499"):
        identify(u, y[:-1], 0.01, 2)
    for Ts in (0.0, -0.01, np.nan):
        with pytest.raises(InputError, match="sample time Ts must be"):
            identify(u, y, Ts, 2)


def test_too_few_samples_and_bad_order_or_horizon(data):
    u, y = data
    with pytest.raises(InputError, match="too few samples: 100"):
        identify(u[:100], y[:100], 0.01, 2)
    with pytest.raises(InputError, match="horizon 2 is too short for order 6"):
        identify(u, y, 0.01, 6, horizon=2)
    with pytest.raises(InputError, match="model order must be an integer >= 1"):
        identify(u, y, 0.01, 0)
    with pytest.raises(InputError, match="method must be"):
        identify(u, y, 0.01, 2, method="pem")
    with pytest.raises(InputError, match="focus must be"):
        identify(u, y, 0.01, 2, focus="both")


def test_inputs_that_do_not_excite_are_named(data):
    u, y = data
    const = u.copy()
    const[:, 1] = 0.3
    with pytest.raises(InputError, match=r"input u\[:, 1\] is constant"):
        identify(const, y, 0.01, 2)
    dependent = u.copy()
    dependent[:, 1] = 2.0 * u[:, 0]
    with pytest.raises(InputError, match=r"input u\[:, 1\] .* depends linearly on inputs 0\.\.0"):
        identify(dependent, y, 0.01, 2)
    flat = y.copy()
    flat[:, 0] = 1.0
    with pytest.raises(InputError, match=r"output y\[:, 0\] is constant"):
        identify(u, flat, 0.01, 2)
    sine = np.column_stack([np.sin(0.3 * np.arange(500)), u[:, 1]])
    with pytest.raises(InputError, match=r"u\[:, 0\] is not persistently exciting of order 20"):
        identify(sine, y, 0.01, 2)


def test_unstable_model_cannot_be_compared(data):
    u, y = data
    model = StateSpaceModel(np.diag([1.2, 0.5]), np.ones((2, 2)), np.eye(2), Ts=0.01)
    with pytest.raises(InputError, match=r"model \(G\) is unstable \(largest pole magnitude 1.2"):
        compare(model, u, y)


# ---------------------------------------------------------------------------------------------
# Real data (DaISy), skipped when ../shared/data is absent


def shared_data() -> Path:
    env = os.environ.get("ELPS_SHARED_DATA")
    return Path(env) if env else Path(__file__).parents[3] / ".." / "shared" / "data"


def daisy(name: str, n_inputs: int, n_estimate: int):
    path = shared_data() / "sysid_daisy" / name
    if not path.is_file():
        pytest.skip(f"{path} not present")
    d = np.loadtxt(path)
    u, y = d[:, :n_inputs], d[:, n_inputs:]
    mu, my = u[:n_estimate].mean(axis=0), y[:n_estimate].mean(axis=0)
    u, y = u - mu, y - my
    return u[:n_estimate], y[:n_estimate], u[n_estimate:], y[n_estimate:]


@pytest.mark.slow
def test_cd_player_arm_validation_fit():
    """2x2 mechanical system, coloured inputs: the output-error refinement reaches the
    targets (>= 70 %, >= 74 %) in free simulation on the last 848 samples."""
    u, y, u_val, y_val = daisy("CD_player_arm.dat", 2, 1200)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        model = identify(u, y, 1.0, 6, focus="simulation")
    fit = compare(model, u_val, y_val).fit_simulation_percent
    assert fit[0] >= 70.0 and fit[1] >= 74.0


@pytest.mark.parametrize(
    ("name", "order", "n_estimate", "target"),
    [("dryer.dat", 4, 500, 85.0), ("robot_arm.dat", 6, 600, 95.0)],
)
def test_siso_daisy_records(name, order, n_estimate, target):
    u, y, u_val, y_val = daisy(name, 1, n_estimate)
    model = identify(u, y, 1.0, order, focus="simulation")
    assert compare(model, u_val, y_val).fit_simulation_percent[0] >= target
