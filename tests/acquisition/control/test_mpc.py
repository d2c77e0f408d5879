"""Specifications of the paper's MPC (Eqs. 2-7) and Kalman predictor (Eq. 8)."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg

from elps.acquisition.control.model import StateSpaceModel, load_model, reference_model_path
from elps.acquisition.control.mpc import (
    AUTHORS_KALMAN_QN,
    AUTHORS_KALMAN_RN,
    MovingAverage,
    MPCController,
    authors_weights,
    design_authors,
    design_mpc,
    kalman_predictor_gain,
)
from elps.errors import InputError

LOOP_TS_S = 1 / 160

# The gains compiled into the authors' firmware (libraries/Controller/Controller.cpp), printed
# to 4 decimals from the unrounded 300 Hz model with Hp = 5.
AUTHORS_KCA = np.array(
    [
        [40.8164, -127.2078, 2.3730, 30.9358, -0.5276, 4.0696],
        [139.5391, 18.8367, -15.9597, -1.0943, 1.8659, -0.2494],
        [40.7924, -121.2996, 4.2476, 49.9029, 0.2992, 9.1799],
        [138.1453, 18.1990, -25.7855, -1.5859, 5.1213, -0.4680],
        [40.6715, -113.3215, 6.2057, 63.9812, 1.5379, 18.5624],
        [136.3239, 17.1818, -33.1388, -2.1970, 10.6850, -1.3590],
        [40.5204, -104.3995, 7.9034, 71.7480, 2.9913, 30.1929],
        [134.3408, 15.9269, -37.3142, -2.7928, 17.5026, -2.6953],
        [40.3997, -95.6473, 9.0903, 72.8648, 4.4611, 42.0038],
        [132.4511, 14.5944, -38.1274, -3.2609, 24.4807, -4.2123],
    ]
)
AUTHORS_K1 = np.array(
    [
        [-0.0203, -0.0153, 0.0144, 0.0090, 0.0582, 0.0395, 0.1002, 0.0703, 0.1323, 0.0963],
        [0.0186, -0.0124, 0.0030, 0.0011, -0.0356, 0.0283, -0.0823, 0.0615, -0.1245, 0.0932],
    ]
)


@pytest.fixture(scope="module")
def reference() -> StateSpaceModel:
    return load_model(reference_model_path())


@pytest.fixture(scope="module")
def loop_model(reference: StateSpaceModel) -> StateSpaceModel:
    return reference.resample(LOOP_TS_S)


@pytest.fixture(scope="module")
def loop_design(loop_model: StateSpaceModel):
    return design_authors(loop_model, Hp=5)


def tiny_model() -> StateSpaceModel:
    """2 states, 2 inputs, 2 outputs with C = I, so C H = H = [[1, 1], [0, 1]]."""
    return StateSpaceModel(G=np.diag([0.5, 0.8]), H=[[1.0, 1.0], [0.0, 1.0]], C=np.eye(2), Ts=0.1)


# --- prediction matrices (Eqs. 5-6) -------------------------------------------------------


def test_kca_rows_are_C_times_powers_of_G(reference):
    Hp = 4
    gains = design_mpc(reference, Hp, [np.eye(2)] * Hp, [np.eye(2)] * Hp)
    assert gains.Kca.shape == (Hp * 2, 6)
    for i in range(1, Hp + 1):
        expected = reference.C @ np.linalg.matrix_power(reference.G, i)
        np.testing.assert_allclose(gains.Kca[2 * (i - 1) : 2 * i], expected, rtol=1e-12)


def test_kcab_blocks_are_markov_parameters_and_zero_above_diagonal(reference):
    Hp = 4
    gains = design_mpc(reference, Hp, [np.eye(2)] * Hp, [np.eye(2)] * Hp)
    assert gains.Kcab.shape == (Hp * 2, Hp * 2)
    G, H, C = reference.G, reference.H, reference.C
    for i in range(1, Hp + 1):
        for j in range(1, Hp + 1):
            block = gains.Kcab[2 * (i - 1) : 2 * i, 2 * (j - 1) : 2 * j]
            if j <= i:
                np.testing.assert_allclose(
                    block, C @ np.linalg.matrix_power(G, i - j) @ H, rtol=1e-12
                )
            else:
                assert np.all(block == 0.0)


def test_kcab_predicts_the_simulated_forced_response(reference):
    """Y = Kca x0 + Kcab U equals simulating Eq. 1 for Hp steps (y at k+1..k+Hp)."""
    Hp = 5
    gains = design_mpc(reference, Hp, [np.eye(2)] * Hp, [np.eye(2)] * Hp)
    rng = np.random.default_rng(3)
    x0, U = rng.normal(size=6), rng.normal(size=(Hp, 2))
    _, x = reference.simulate(U, x0)
    y_future = x[1:] @ reference.C.T
    np.testing.assert_allclose(
        gains.Kca @ x0 + gains.Kcab @ U.ravel(), y_future.ravel(), rtol=1e-10, atol=1e-12
    )


# --- MPC gain (Eq. 7) ---------------------------------------------------------------------


def test_K1_hand_derived_for_Hp_1():
    """Hp = 1, Q = R = I, B = C H = [[1, 1], [0, 1]]:
    K1 = (B'B + I)^-1 B' = 1/5 [[3, -1], [-1, 2]] [[1, 0], [1, 1]] = [[0.4, -0.2], [0.2, 0.4]]."""
    gains = design_mpc(tiny_model(), 1, np.eye(2), np.eye(2))
    np.testing.assert_allclose(gains.K1, [[0.4, -0.2], [0.2, 0.4]], rtol=1e-12)
    np.testing.assert_allclose(gains.Kca, np.diag([0.5, 0.8]), rtol=1e-12)


def test_K1_hand_derived_for_Hp_1_with_weights():
    """Diagonal B = C H = diag(1, 2), Q = I, R = diag(1, 2): K1 = diag(1/(1+1), 2/(4+2))."""
    model = StateSpaceModel(G=np.eye(2) * 0.9, H=np.diag([1.0, 2.0]), C=np.eye(2), Ts=0.1)
    gains = design_mpc(model, 1, [np.eye(2)], [np.diag([1.0, 2.0])])
    np.testing.assert_allclose(gains.K1, np.diag([0.5, 1 / 3]), rtol=1e-12)


def test_block_diagonal_and_per_step_weights_give_identical_gains(reference):
    Q_blocks, R_blocks = authors_weights(5)
    from_blocks = design_mpc(reference, 5, Q_blocks, R_blocks)
    from_full = design_mpc(
        reference, 5, scipy.linalg.block_diag(*Q_blocks), scipy.linalg.block_diag(*R_blocks)
    )
    from_array = design_mpc(reference, 5, np.stack(Q_blocks), np.stack(R_blocks))
    for other in (from_full, from_array):
        np.testing.assert_array_equal(other.K, from_blocks.K)
        np.testing.assert_array_equal(other.K1, from_blocks.K1)
        np.testing.assert_array_equal(other.Q, from_blocks.Q)
    np.testing.assert_array_equal(from_blocks.K1, from_blocks.K[:2])


def test_authors_weights_follow_the_ramp_with_the_i1_quirk():
    Q_blocks, R_blocks = authors_weights(5)
    expected_q = [(0.5, 0.8), (0.54, 0.76), (0.56, 0.74), (0.58, 0.72), (0.6, 0.7)]
    assert len(Q_blocks) == len(R_blocks) == 5
    for Qi, q in zip(Q_blocks, expected_q, strict=True):
        np.testing.assert_allclose(Qi, np.diag(q), rtol=1e-12)
    for Ri in R_blocks:
        np.testing.assert_array_equal(Ri, np.eye(2))


def test_authors_weights_from_a_custom_spec():
    spec = {
        "Q_diagonal_ramps": {"a": {"first": 1.0, "last": 2.0}, "b": {"first": 0.0, "last": 0.5}},
        "R_diagonal_ramps": {"u1": {"first": 1.0, "last": 3.0}, "u2": {"first": 2.0, "last": 2.0}},
    }
    Q_blocks, R_blocks = authors_weights(2, spec)
    np.testing.assert_allclose(Q_blocks[0], np.diag([1.0, 0.0]))  # quirk: q_first at i = 1
    np.testing.assert_allclose(Q_blocks[1], np.diag([2.0, 0.5]))
    np.testing.assert_allclose(R_blocks[1], np.diag([3.0, 2.0]))
    with pytest.raises(InputError, match="Q_diagonal_ramps"):
        authors_weights(2, {"Q_diagonal_ramps": {"a": {"first": 1.0}}})


def test_authors_design_reproduces_the_firmware_gains(reference):
    """Kca, K1 of the 300 Hz model against the gains printed into the firmware. The authors
    designed from the unrounded model, so agreement is limited by the 4-decimal model: Kca to
    0.031 (entries up to 140), K1 to 0.014 (entries up to 0.13); a 30 % change of R already
    moves K1 by 0.047."""
    gains, _ = design_authors(reference)
    assert np.abs(gains.Kca - AUTHORS_KCA).max() < 0.035
    assert np.abs(gains.K1 - AUTHORS_K1).max() < 0.015
    np.testing.assert_array_equal(np.sign(gains.K1[:, 4:]), np.sign(AUTHORS_K1[:, 4:]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"Q": np.eye(9)}, r"Q: expected a \(10, 10\) block-diagonal matrix or 5 blocks"),
        ({"Q": [np.eye(2)] * 4}, r"Q: .*got shape \(4, 2, 2\)"),
        ({"R": [np.eye(3)] * 5}, r"R: expected a \(10, 10\) .* 5 blocks of shape \(2, 2\)"),
        ({"R": np.eye(10)[::-1] + np.triu(np.ones((10, 10)), 1)}, "R: expected a symmetric"),
        ({"Q": -np.eye(10)}, "Q: expected a positive semi-definite"),
        ({"Q": "heavy"}, "Q: expected"),
        ({"Hp": 0}, "Hp: expected a positive integer"),
        ({"Hp": 2.5}, "Hp: expected a positive integer"),
    ],
)
def test_bad_weights_raise_input_error(reference, kwargs, match):
    args = {"Hp": 5, "Q": [np.eye(2)] * 5, "R": [np.eye(2)] * 5} | kwargs
    with pytest.raises(InputError, match=match):
        design_mpc(reference, **args)


def test_singular_hessian_raises_input_error():
    model = StateSpaceModel(G=np.eye(2) * 0.5, H=np.zeros((2, 2)), C=np.eye(2), Ts=0.1)
    with pytest.raises(InputError, match="not positive definite"):
        design_mpc(model, 2, [np.eye(2)] * 2, [np.zeros((2, 2))] * 2)


# --- Kalman predictor gain (Eq. 8) --------------------------------------------------------


def test_kalman_predictor_gain_scalar_hand_derived():
    """a = 0.5, b = c = 1, q = r = 1: P = 0.25 P - 0.25 P^2 / (P + 1) + 1 gives
    P^2 - 0.25 P - 1 = 0, P = (0.25 + sqrt(4.0625)) / 2; predictor gain L = a P / (P + 1)
    (the filter gain P / (P + 1) would be twice as large)."""
    model = StateSpaceModel(G=[[0.5]], H=[[1.0]], C=[[1.0]], Ts=1.0)
    P = (0.25 + np.sqrt(4.0625)) / 2
    L = kalman_predictor_gain(model, [[1.0]], [[1.0]])
    np.testing.assert_allclose(L, [[0.5 * P / (P + 1)]], rtol=1e-12)


def test_kalman_predictor_gain_matches_python_control_and_stabilises(reference):
    """python-control 0.10's dlqe returns A P C'(C P C' + R)^-1, i.e. the predictor gain."""
    L = kalman_predictor_gain(reference, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN)
    L_control, _, _ = control.dlqe(
        reference.G, reference.H, reference.C, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN
    )
    np.testing.assert_allclose(L, L_control, rtol=1e-9, atol=1e-15)
    assert np.abs(np.linalg.eigvals(reference.G - L @ reference.C)).max() < 0.7


def test_authors_printed_L_matches_qn_identity_not_the_documented_qn(reference):
    """Provenance finding: from the 300 Hz model, the documented Qn = 1e-2 I2 gives an L 71 %
    (relative Frobenius) away from the printed observer_gain_L, whereas Qn = I2 gives 8 %."""
    L_printed = np.asarray(reference.meta["observer_gain_L"])

    def rel(L: np.ndarray) -> float:
        return float(np.linalg.norm(L - L_printed) / np.linalg.norm(L_printed))

    assert rel(kalman_predictor_gain(reference, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN)) > 0.6
    assert rel(kalman_predictor_gain(reference, np.eye(2), AUTHORS_KALMAN_RN)) < 0.1


def test_kalman_gain_bad_shapes(reference):
    with pytest.raises(InputError, match=r"Qn: expected shape \(2, 2\)"):
        kalman_predictor_gain(reference, np.eye(3), AUTHORS_KALMAN_RN)
    with pytest.raises(InputError, match=r"Rn: expected shape \(2, 2\)"):
        kalman_predictor_gain(reference, AUTHORS_KALMAN_QN, 1e-3)


# --- the per-tick controller --------------------------------------------------------------


def test_step_hand_derived_on_tiny_model():
    """Hp = 1, K1 = [[0.4, -0.2], [0.2, 0.4]], L = 0.1 I, x~ = 0, Yd = [1, 1], y = [1, 2]:
    u = K1 [1, 1] = [0.2, 0.6]; x~ <- H u + L y = [0.8, 0.6] + [0.1, 0.2] = [0.9, 0.8];
    then Yd = [1, 1]: u = K1 ([1, 1] - diag(0.5, 0.8) [0.9, 0.8]) = K1 [0.55, 0.36]."""
    ctrl = MPCController(design_mpc(tiny_model(), 1, np.eye(2), np.eye(2)), 0.1 * np.eye(2))
    np.testing.assert_allclose(ctrl.step([1.0, 2.0], [[1.0, 1.0]]), [0.2, 0.6], rtol=1e-12)
    np.testing.assert_allclose(ctrl.x_hat, [0.9, 0.8], rtol=1e-12)
    np.testing.assert_allclose(ctrl.y_hat, [0.9, 0.8], rtol=1e-12)
    u = ctrl.step([0.0, 0.0], [[1.0, 1.0]])
    np.testing.assert_allclose(u, [0.4 * 0.55 - 0.2 * 0.36, 0.2 * 0.55 + 0.4 * 0.36], rtol=1e-12)


def test_saturation_clamps_and_the_observer_sees_the_applied_input():
    """Yd = [100, 100] asks for K1 Yd = [20, 60] V; both clamp to +u_limit_V and the observer
    integrates the clamped u: x~ = H [lim, lim] + L y."""
    gains = design_mpc(tiny_model(), 1, np.eye(2), np.eye(2))
    for limit in (10.0, 0.5):
        ctrl = MPCController(gains, 0.1 * np.eye(2), u_limit_V=limit)
        np.testing.assert_array_equal(ctrl.step([1.0, 2.0], [[100.0, 100.0]]), [limit, limit])
        np.testing.assert_allclose(ctrl.x_hat, [2 * limit + 0.1, limit + 0.2], rtol=1e-12)
        np.testing.assert_array_equal(ctrl.step([0.0, 0.0], [[-1e4, -1e4]]), [-limit, -limit])


def test_controller_bad_inputs(loop_design):
    gains, L = loop_design
    with pytest.raises(InputError, match=r"L: expected shape \(6, 2\)"):
        MPCController(gains, L.T)
    with pytest.raises(InputError, match="u_limit_V"):
        MPCController(gains, L, u_limit_V=0.0)
    ctrl = MPCController(gains, L)
    with pytest.raises(InputError, match=r"Yd: expected shape \(5, 2\)"):
        ctrl.step([0.0, 0.0], np.zeros((4, 2)))
    with pytest.raises(InputError, match=r"y: expected shape \(2,\)"):
        ctrl.step([0.0, 0.0, 0.0], np.zeros((5, 2)))
    with pytest.raises(InputError, match=r"u: expected shape \(2,\)"):
        ctrl.observe([0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="read-only"):
        ctrl.x_hat[0] = 1.0


def test_observer_converges_from_a_wrong_initial_state(loop_model, loop_design):
    _, L = loop_design
    gains = design_mpc(loop_model, 1, np.eye(2), np.eye(2))
    ctrl = MPCController(gains, L)
    rng = np.random.default_rng(7)
    u = rng.normal(scale=0.2, size=(320, 2))  # 2 s of random drive voltages
    y, x = loop_model.simulate(u, x0=rng.normal(scale=0.01, size=6))
    error = []
    for k in range(len(u)):
        error.append(np.linalg.norm(x[k] - ctrl.x_hat))
        ctrl.observe(u[k], y[k])
    assert error[0] > 1e-3
    assert error[-1] < 1e-6 * error[0]
    assert error[160] < 1e-3 * error[0]  # three orders of magnitude within 1 s


def firmware_state_init(G, L, C, y, tol):
    """Controller::stateInit: iterate Eq. 8 with u = 0 from x~ = 0 until |dx~| <= tol."""
    x = np.zeros(G.shape[0])
    while True:
        x_new = G @ x + L @ (y - C @ x)
        if np.linalg.norm(x_new - x) <= tol:
            return x_new
        x = x_new


def test_initialize_is_the_fixed_point_of_the_firmware_iteration(reference):
    """The firmware's case: 300 Hz model and its printed L, y = [dP, Pavg] = [1, 3] cmH2O."""
    L_printed = np.asarray(reference.meta["observer_gain_L"])
    gains, _ = design_authors(reference)
    ctrl = MPCController(gains, L_printed)
    y = np.array([1.0, 3.0])
    x0 = ctrl.initialize(y).copy()
    G, C = reference.G, reference.C
    np.testing.assert_allclose(x0, firmware_state_init(G, L_printed, C, y, 1e-13), rtol=1e-9)
    np.testing.assert_allclose(x0, firmware_state_init(G, L_printed, C, y, 1e-5), atol=1e-4)
    np.testing.assert_allclose(G @ x0 + L_printed @ (y - C @ x0), x0, atol=1e-12)


# --- closed loop on the 160 Hz reference model --------------------------------------------


def run_closed_loop(model, gains, L, reference_of_t, duration_s):
    """The reference model under its own MPC; returns (t, y, u, r) with r[k] the reference at
    tick k and Yd at tick k = r[k+1..k+Hp]."""
    N = int(round(duration_s / model.Ts))
    t = np.arange(N + gains.Hp + 1) * model.Ts
    r = reference_of_t(t)
    ctrl = MPCController(gains, L)
    x = np.zeros(model.n)
    y_log, u_log = np.zeros((N, model.p)), np.zeros((N, model.m))
    for k in range(N):
        y_log[k] = model.C @ x
        u_log[k] = ctrl.step(y_log[k], r[k + 1 : k + 1 + gains.Hp])
        x = model.G @ x + model.H @ u_log[k]
    return t[:N], y_log, u_log, r[:N]


def closed_loop_steady_state(model, gains, L, y_ref):
    """Fixed point of the authors' augmented loop (mpcMimo.m's Gbar) for a constant y_ref:
    [x; x~]+ = [[G, -H K1 Kca], [L C, G - H K1 Kca - L C]] [x; x~] + [H; H] K1 Yd."""
    G, H, C, n = model.G, model.H, model.C, model.n
    HK = H @ gains.K1 @ gains.Kca
    Gbar = np.block([[G, -HK], [L @ C, G - HK - L @ C]])
    drive = np.concatenate([H, H]) @ gains.K1 @ np.tile(y_ref, gains.Hp)
    z = np.linalg.solve(np.eye(2 * n) - Gbar, drive)
    return C @ z[:n]


def test_closed_loop_tracks_a_constant_reference(loop_model, loop_design):
    gains, L = loop_design
    y_ref = np.array([1.0, 3.0])
    _, y, u, _ = run_closed_loop(loop_model, gains, L, lambda t: np.tile(y_ref, (len(t), 1)), 60)
    y_ss = closed_loop_steady_state(loop_model, gains, L, y_ref)
    np.testing.assert_allclose(y[-1], y_ss, atol=1e-6)  # settled at the predicted point
    offset = y_ss - y_ref  # no integral action: a small steady-state error remains
    assert abs(offset[0]) < 0.005 and abs(offset[1]) < 0.03
    assert np.abs(y[-160:] - y_ref).max(axis=0)[1] < 0.03
    assert np.abs(u).max() < 10.0  # never saturated


def test_closed_loop_tracks_a_sine_in_dP(loop_model, loop_design):
    gains, L = loop_design

    def reference_of_t(t):
        return np.column_stack([np.sin(2 * np.pi * 0.2 * t), np.full_like(t, 3.0)])

    _, y, _, r = run_closed_loop(loop_model, gains, L, reference_of_t, 40)
    settled = slice(len(y) // 2, None)  # last 20 s (4 periods)
    rms = np.sqrt(np.mean((y[settled] - r[settled]) ** 2, axis=0))
    assert rms[0] < 0.02  # cmH2O, for a 1 cmH2O amplitude
    assert rms[1] < 0.03


# --- moving average -----------------------------------------------------------------------


def test_moving_average_matches_convolution():
    rng = np.random.default_rng(11)
    signal = rng.normal(size=(5000, 2)).cumsum(axis=0)
    n = 7
    ma = MovingAverage(n, 2)
    out = np.array([ma(sample) for sample in signal])
    for c in range(2):
        full = np.convolve(signal[:, c], np.ones(n) / n)[: len(signal)]
        np.testing.assert_allclose(out[n - 1 :, c], full[n - 1 :], rtol=1e-9, atol=1e-9)
        warm_up = np.cumsum(signal[: n - 1, c]) / np.arange(1, n)
        np.testing.assert_allclose(out[: n - 1, c], warm_up, rtol=1e-12)


def test_moving_average_fill_primes_the_history_like_the_firmware():
    ma = MovingAverage(7, 2)
    ma.fill([1.0, 3.0])
    np.testing.assert_allclose(ma([8.0, 10.0]), [(6 * 1 + 8) / 7, (6 * 3 + 10) / 7])
    with pytest.raises(InputError, match=r"sample: expected shape \(2,\)"):
        ma([1.0])
    with pytest.raises(InputError, match="n_samples"):
        MovingAverage(0, 2)
