"""The paper's model predictive controller and observer (Eqs. 2-8).

Plant (Eq. 1): x[k+1] = G x[k] + H u[k], y[k] = C x[k], with u = [u1, u2] servo voltages (V)
and y = [dP, Pavg] (cmH2O).

MPC (Eqs. 2-7): over a horizon of Hp steps the predicted outputs are
Y = Kca x~ + Kcab U, with

    Kca  = [C G; C G^2; ...; C G^Hp]                    (Hp*p, n)
    Kcab = block lower-triangular, block (i, j) = C G^(i-j) H for j <= i   (Hp*p, Hp*m)

and minimising (Yd - Y)' Q (Yd - Y) + U' R U gives

    U* = K (Yd - Kca x~),    K = (Kcab' Q Kcab + R)^-1 Kcab' Q,

of which only the first move is applied: u = K1 (Yd - Kca x~), K1 = first m rows of K.
Yd stacks the references for steps k+1..k+Hp.

Observer (Eq. 8), a steady-state Kalman *predictor*:

    x~[k+1] = G x~[k] + H u[k] + L (y[k] - C x~[k]).

``MPCController`` runs both once per control tick in the firmware's order (compute u from the
current x~, apply it, then update x~ with u and the filtered y). The firmware's 7-sample moving
average of p1, p2 is ``MovingAverage``. Swapping u1 and u2 while the four-way valve is toggled
is the control loop's job, not this module's: the controller always works in the plant's own
input order.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from elps.acquisition.control.model import StateSpaceModel, load_model, reference_model_path
from elps.errors import InputError

logger = logging.getLogger(__name__)

#: Kalman process-noise covariance of the authors' design (mpcMimo.m), noise entering through H.
AUTHORS_KALMAN_QN = 1e-2 * np.eye(2)
#: Kalman measurement-noise covariance of the authors' design (mpcMimo.m), cmH2O^2.
AUTHORS_KALMAN_RN = 1e-3 * np.diag([0.1413, 0.1413])


@dataclass(frozen=True, eq=False)
class MPCGains:
    """Gains of the unconstrained MPC of Eqs. 2-7 for one model and horizon.

    Attributes
    ----------
    Kca : (Hp*p, n) free-response prediction matrix [C G; ...; C G^Hp].
    Kcab : (Hp*p, Hp*m) forced-response matrix, block (i, j) = C G^(i-j) H for j <= i.
    K : (Hp*m, Hp*p) gain (Kcab' Q Kcab + R)^-1 Kcab' Q.
    K1 : (m, Hp*p) first m rows of K (the applied move).
    Hp : prediction horizon in samples.
    Q : (Hp*p, Hp*p) output-error weight, blkdiag(Q_1..Q_Hp).
    R : (Hp*m, Hp*m) input weight, blkdiag(R_1..R_Hp).
    model : the plant model the gains were designed for (its Ts is the loop period).
    """

    Kca: np.ndarray
    Kcab: np.ndarray
    K: np.ndarray
    K1: np.ndarray
    Hp: int
    Q: np.ndarray
    R: np.ndarray
    model: StateSpaceModel


def _weight_matrix(name: str, value: Any, Hp: int, size: int) -> np.ndarray:
    """Full (Hp*size)^2 weight from a full matrix or a list of Hp (size, size) blocks."""
    full_shape = (Hp * size, Hp * size)
    expected = f"a {full_shape} block-diagonal matrix or {Hp} blocks of shape ({size}, {size})"
    try:
        W = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected {expected}, got {value!r}") from None
    if W.ndim == 3 and W.shape == (Hp, size, size):
        W = scipy.linalg.block_diag(*W)
    elif W.shape != full_shape:
        raise InputError(f"{name}: expected {expected}, got shape {W.shape}")
    if not np.all(np.isfinite(W)):
        raise InputError(f"{name}: holds NaN or inf")
    if not np.allclose(W, W.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(W).max())):
        raise InputError(f"{name}: expected a symmetric weight matrix")
    if np.linalg.eigvalsh(W).min() < -1e-12 * max(1.0, np.abs(W).max()):
        raise InputError(f"{name}: expected a positive semi-definite weight matrix")
    return W


def _check_horizon(Hp: Any) -> int:
    if isinstance(Hp, bool) or not isinstance(Hp, (int, np.integer)) or Hp < 1:
        raise InputError(f"Hp: expected a positive integer horizon (samples), got {Hp!r}")
    return int(Hp)


def prediction_matrices(model: StateSpaceModel, Hp: int) -> tuple[np.ndarray, np.ndarray]:
    """Kca (Hp*p, n) and Kcab (Hp*p, Hp*m) of Eqs. 5-6 for horizon ``Hp``."""
    Hp = _check_horizon(Hp)
    G, H, C = model.G, model.H, model.C
    p, m = model.p, model.m
    CG_powers = [C]  # C G^i for i = 0..Hp
    for _ in range(Hp):
        CG_powers.append(CG_powers[-1] @ G)
    Kca = np.vstack(CG_powers[1:])
    markov = [CGi @ H for CGi in CG_powers[:Hp]]  # C G^i H for i = 0..Hp-1
    Kcab = np.zeros((Hp * p, Hp * m))
    for i in range(Hp):
        for j in range(i + 1):
            Kcab[i * p : (i + 1) * p, j * m : (j + 1) * m] = markov[i - j]
    return Kca, Kcab


def design_mpc(model: StateSpaceModel, Hp: int, Q: Any, R: Any) -> MPCGains:
    """Design the paper's MPC (Eqs. 2-7).

    Parameters
    ----------
    model : plant (G, H, C) at the control-loop rate.
    Hp : prediction horizon in samples.
    Q : output-error weight, either the full (Hp*p, Hp*p) block-diagonal matrix of Eq. 4 or a
        sequence of Hp per-step (p, p) blocks Q_1..Q_Hp.
    R : input weight, the full (Hp*m, Hp*m) matrix or Hp per-step (m, m) blocks R_1..R_Hp.

    Returns
    -------
    MPCGains with K = (Kcab' Q Kcab + R)^-1 Kcab' Q and K1 its first m rows.
    """
    Hp = _check_horizon(Hp)
    Qf = _weight_matrix("Q", Q, Hp, model.p)
    Rf = _weight_matrix("R", R, Hp, model.m)
    Kca, Kcab = prediction_matrices(model, Hp)
    hessian = Kcab.T @ Qf @ Kcab + Rf
    try:
        K = scipy.linalg.solve(hessian, Kcab.T @ Qf, assume_a="pos")
    except np.linalg.LinAlgError:
        raise InputError(
            "Q, R: Kcab' Q Kcab + R is not positive definite; give R positive definite"
        ) from None
    logger.debug("MPC designed: Hp=%d, Ts=%g s, |K1|max=%.4g", Hp, model.Ts, np.abs(K).max())
    return MPCGains(Kca=Kca, Kcab=Kcab, K=K, K1=K[: model.m].copy(), Hp=Hp, Q=Qf, R=Rf, model=model)


def _ramp(spec: dict[str, Any], key: str, Hp: int) -> np.ndarray:
    """(Hp, channels) diagonal values of one ramp spec, with the authors' i = 1 quirk."""
    try:
        ramps = spec[key]
        first = np.array([float(r["first"]) for k, r in ramps.items() if k != "rule"])
        last = np.array([float(r["last"]) for k, r in ramps.items() if k != "rule"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(
            f"spec[{key!r}]: expected a mapping of channels to {{'first': q, 'last': q}} ({exc})"
        ) from None
    i = np.arange(1, Hp + 1)[:, None]
    values = first + (last - first) / Hp * i
    values[0] = first  # the authors' script starts its diagonal with q_first at i = 1
    return values


def authors_weights(
    Hp: int = 5, spec: dict[str, Any] | None = None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The per-step weights Q_1..Q_Hp, R_1..R_Hp of the authors' design (mpcMimo.m).

    Q_i = diag(q_first + (q_last - q_first)/Hp * i) per output, for i = 2..Hp, and
    Q_1 = diag(q_first) (the authors' script does not apply the ramp at i = 1). R_i follows
    the same rule from ``spec['R_diagonal_ramps']`` when given, else it is the 2x2 identity
    (the authors' R ramps run from 1 to 1).

    Parameters
    ----------
    Hp : prediction horizon in samples.
    spec : the ``mpc_design_used_by_authors`` mapping of the reference model JSON (default),
        with ``Q_diagonal_ramps`` = {channel: {'first': q, 'last': q}, ..., 'rule': text}
        in output order.

    Returns
    -------
    (Q_blocks, R_blocks): two lists of Hp diagonal matrices, (p, p) and (m, m).
    """
    Hp = _check_horizon(Hp)
    if spec is None:
        spec = load_model(reference_model_path()).meta["mpc_design_used_by_authors"]
    if not isinstance(spec, dict):
        raise InputError(f"spec: expected a mapping like mpc_design_used_by_authors, got {spec!r}")
    q = _ramp(spec, "Q_diagonal_ramps", Hp)
    r = _ramp(spec, "R_diagonal_ramps", Hp) if "R_diagonal_ramps" in spec else np.ones((Hp, 2))
    return [np.diag(row) for row in q], [np.diag(row) for row in r]


def kalman_predictor_gain(model: StateSpaceModel, Qn: Any, Rn: Any) -> np.ndarray:
    """Steady-state Kalman predictor gain L (n, p) of Eq. 8, like MATLAB ``kalman(sys, Qn, Rn)``.

    Noise model: x[k+1] = G x + H (u + w), y = C x + v, cov(w) = Qn (m, m), cov(v) = Rn (p, p)
    (cmH2O^2), w and v uncorrelated. With P the stabilising solution of the filtering DARE
    P = G P G' - G P C' (C P C' + Rn)^-1 C P G' + H Qn H', the gain is
    L = G P C' (C P C' + Rn)^-1 (the innovation gain of x~[k+1|k]; the filter gain of
    x~[k|k] would be P C' (C P C' + Rn)^-1, without the leading G).
    """
    Qn = np.atleast_2d(np.asarray(Qn, dtype=float))
    Rn = np.atleast_2d(np.asarray(Rn, dtype=float))
    if Qn.shape != (model.m, model.m):
        raise InputError(f"Qn: expected shape ({model.m}, {model.m}), got {Qn.shape}")
    if Rn.shape != (model.p, model.p):
        raise InputError(f"Rn: expected shape ({model.p}, {model.p}), got {Rn.shape}")
    G, H, C = model.G, model.H, model.C
    try:
        P = scipy.linalg.solve_discrete_are(G.T, C.T, H @ Qn @ H.T, Rn)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise InputError(f"Qn, Rn: no stabilising Kalman solution ({exc})") from None
    return G @ P @ C.T @ np.linalg.inv(C @ P @ C.T + Rn)


def design_authors(model: StateSpaceModel, Hp: int = 5) -> tuple[MPCGains, np.ndarray]:
    """The authors' MPC and observer for ``model``: ``authors_weights(Hp)`` and
    L = ``kalman_predictor_gain(model, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN)``.

    Qn, Rn are per-sample covariances, used unchanged at the model's rate. Caveat: the
    observer gain the authors printed (``observer_gain_L`` of the reference JSON) is not
    reproduced from the 300 Hz reference model with these Qn, Rn; it is matched to about 8 %
    with Qn = I2 (100 times larger), so their printed L was likely made with other settings.
    """
    Q_blocks, R_blocks = authors_weights(Hp)
    gains = design_mpc(model, Hp, Q_blocks, R_blocks)
    return gains, kalman_predictor_gain(model, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN)


class MovingAverage:
    """Causal moving average over the last ``n_samples`` samples of ``n_channels`` signals.

    The firmware filters p1 and p2 (cmH2O) with n_samples = 7. While fewer than n_samples
    samples have arrived, the average is over those that have. ``fill`` primes the history
    with one value, as the firmware does with the first pressure reading before its loop.
    The ring is plain Python floats: for two channels, once per control tick, that is a third
    of the cost of the same arithmetic on small NumPy arrays.
    """

    def __init__(self, n_samples: int, n_channels: int) -> None:
        for name, value in (("n_samples", n_samples), ("n_channels", n_channels)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"{name}: expected a positive integer, got {value!r}")
        self._n = int(n_samples)
        self._channels = int(n_channels)
        self._buffer = [[0.0] * self._channels for _ in range(self._n)]
        self._sum = [0.0] * self._channels
        self._count = 0
        self._next = 0

    def fill(self, sample: Any) -> None:
        """Set the whole history to ``sample`` (n_channels,)."""
        values = self._check(sample)
        self._buffer = [list(values) for _ in range(self._n)]
        self._sum = self._column_sums()
        self._count = self._n
        self._next = 0

    def __call__(self, sample: Any) -> np.ndarray:
        """Push ``sample`` (n_channels,) and return the current average (n_channels,)."""
        values = self._check(sample)
        old = self._buffer[self._next]
        self._buffer[self._next] = values
        self._sum = [s + (v - o) for s, v, o in zip(self._sum, values, old, strict=True)]
        self._next += 1
        if self._next == self._n:
            # running sum, recomputed once per lap of the ring so rounding cannot accumulate
            self._next = 0
            self._sum = self._column_sums()
        if self._count < self._n:
            self._count += 1
        count = self._count
        return np.array([s / count for s in self._sum])

    def _column_sums(self) -> list[float]:
        return [sum(column) for column in zip(*self._buffer, strict=True)]

    def _check(self, sample: Any) -> list[float]:
        values = sample.tolist() if isinstance(sample, np.ndarray) else sample
        if isinstance(values, list | tuple) and len(values) == self._channels:
            try:
                return [float(v) for v in values]
            except (TypeError, ValueError):
                pass
        try:
            shape = np.shape(sample)
        except ValueError:  # ragged
            shape = "ragged"
        raise InputError(f"sample: expected shape ({self._channels},), got {shape}")


def clamped(u: np.ndarray, limit_V: float) -> np.ndarray:
    """``u`` (V) clamped to +-``limit_V``: ``u`` itself when inside (the usual case, checked
    in Python: cheaper than two ufuncs on two values), else a new array (NaN stays NaN)."""
    for v in u.tolist():
        if not -limit_V <= v <= limit_V:
            return np.minimum(np.maximum(u, -limit_V), limit_V)
    return u


class MPCController:
    """Per-tick MPC (Eq. 7) with the Kalman predictor of Eq. 8.

    Parameters
    ----------
    gains : from ``design_mpc`` (its model supplies G, H, C).
    L : (n, p) observer gain, e.g. ``kalman_predictor_gain``.
    u_limit_V : each drive voltage is clamped to +-u_limit_V (the DAC's +-10 V).

    ``step`` works in the plant's input order; the control loop swaps u1 and u2 before
    applying them while the valve is toggled (and feeds ``step`` the filtered outputs).
    Unlike the firmware, which updates its observer with the unclamped u, the observer here
    is updated with the clamped (applied) u.
    """

    def __init__(self, gains: MPCGains, L: Any, u_limit_V: float = 10.0) -> None:
        model = gains.model
        L = np.asarray(L, dtype=float)
        if L.shape != (model.n, model.p):
            raise InputError(f"L: expected shape ({model.n}, {model.p}), got {L.shape}")
        if not u_limit_V > 0:
            raise InputError(f"u_limit_V: expected a positive voltage, got {u_limit_V!r}")
        self.gains = gains
        self.L = L
        self.u_limit_V = float(u_limit_V)
        self._C = model.C
        self._H = model.H
        self._K1 = gains.K1
        self._K1Kca = gains.K1 @ gains.Kca
        self._G_minus_LC = model.G - L @ model.C
        self._fixed_point = np.eye(model.n) - self._G_minus_LC
        self._Yd_shape = (gains.Hp, model.p)
        self._y_shape = (model.p,)
        # Per tick, one buffer z = [Yd; x~; y] and two products: u = F z and, while u is not
        # clamped, x~' = M z (Eq. 8 with Eq. 7 substituted); Python's call overhead, not the
        # arithmetic, is the cost of a tick at these sizes.
        n_Yd, p = gains.Hp * model.p, model.p
        self._z = np.zeros(n_Yd + model.n + p)
        self._x = self._z[n_Yd : n_Yd + model.n]  # the estimate lives in the buffer
        self._F = np.hstack([self._K1, -self._K1Kca, np.zeros((model.m, p))])
        self._M = np.hstack([self._H @ self._K1, self._G_minus_LC - self._H @ self._K1Kca, self.L])
        self._x_view = self._x.view()
        self._x_view.flags.writeable = False

    @property
    def x_hat(self) -> np.ndarray:
        """Current state estimate x~ (n,), a read-only view."""
        return self._x_view

    @property
    def y_hat(self) -> np.ndarray:
        """Estimated outputs C x~ (p,) = [dP, Pavg] in cmH2O."""
        return self._C.dot(self._x)

    def initialize(self, y: Any) -> np.ndarray:
        """Set x~ to the observer's fixed point for constant outputs ``y`` and u = 0.

        The firmware iterates Eq. 8 with u = 0 until x~ stops changing; its limit solves
        (I - G + L C) x~ = L y, which is solved here exactly. Returns x~ (read-only view).
        """
        y = self._check_y(y)
        self._x[:] = np.linalg.solve(self._fixed_point, self.L @ y)
        return self._x_view

    def step(self, y: Any, Yd: Any) -> np.ndarray:
        """One control tick.

        Parameters
        ----------
        y : (p,) measured (filtered) outputs [dP, Pavg] at this tick, cmH2O.
        Yd : (Hp, p) references for steps k+1..k+Hp, cmH2O.

        Returns
        -------
        u : (m,) clamped drive voltages in V, u = K1 (Yd - Kca x~) (Eq. 7). x~ is then
            advanced with Eq. 8 using this u and y.
        """
        y = self._check_y(y)
        Yd = np.asarray(Yd, dtype=float)
        if Yd.shape != self._Yd_shape:
            raise InputError(f"Yd: expected shape {self._Yd_shape}, got {Yd.shape}")
        z = self._z
        z[: Yd.size] = Yd.ravel()
        z[-y.size :] = y
        u_free = self._F.dot(z)
        u = clamped(u_free, self.u_limit_V)
        if u is u_free:
            self._x[:] = self._M.dot(z)
        else:
            self._advance(u, y)
        return u

    def observe(self, u: Any, y: Any) -> np.ndarray:
        """Advance x~ with Eq. 8 for an input ``u`` (m,) in V applied by someone else (e.g. 0 V
        after an interlock) and outputs ``y`` (p,) in cmH2O; returns x~ (read-only view)."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self._H.shape[1],):
            raise InputError(f"u: expected shape ({self._H.shape[1]},), got {u.shape}")
        self._advance(u, self._check_y(y))
        return self._x_view

    def _advance(self, u: np.ndarray, y: np.ndarray) -> None:
        x = self._x
        x[:] = self._G_minus_LC.dot(x) + self._H.dot(u) + self.L.dot(y)

    def _check_y(self, y: Any) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        if y.shape != self._y_shape:
            raise InputError(f"y: expected shape {self._y_shape}, got {y.shape}")
        return y


__all__ = [
    "AUTHORS_KALMAN_QN",
    "AUTHORS_KALMAN_RN",
    "MPCController",
    "MPCGains",
    "MovingAverage",
    "authors_weights",
    "clamped",
    "design_authors",
    "design_mpc",
    "kalman_predictor_gain",
    "prediction_matrices",
]
