"""Offset-free MPC: the paper's predictive law on a disturbance-augmented model.

The paper's law (Eqs. 2-8) has no integral action: on a rig that differs from its model (a
leak the model has and the rig has not, a servo gain, a sensor offset) it holds a constant
error. Here the model carries a constant disturbance d (nd = m or p values) that the observer
estimates (Muske & Badgwell 2002, Pannocchia & Rawlings 2003):

    x[k+1] = G x + H u + Bd d,    d[k+1] = d,    y = C x + Cd d

with ``disturbance = "input"`` (the default: Bd = H, Cd = 0, an offset on each drive) or
``"output"`` (Bd = 0, Cd = I, an offset on each output). The augmented pair is detectable
exactly when

    rank [[I - G, -Bd], [C, Cd]] = n + nd,

which ``design_offset_free`` checks, refusing a design that fails it with the reason: an output
disturbance cannot be told from a state at rest on a plant that integrates (G has an eigenvalue
at 1), an input disturbance cannot be seen through a plant with a zero at z = 1.

Each tick, from the estimate (x~, d~):

- the steady-state target of each reference r_i of the horizon, solving
  [[I - G, -H], [C, 0]] [x_s; u_s] = [Bd d~; r_i - Cd d~] (m = p; a unique solution needs
  that matrix non-singular, also checked), i.e. u_s,i = Tu_r r_i + Tu_d d~;
- the paper's cost with the predictions including d~ and the input weight on the deviation
  from the targets,

      min (Yd - Y)' Q (Yd - Y) + (U - Us)' R (U - Us),  Y = Kca x~ + Kcab U + Kd d~,

  whose first move is the linear law u = Fy Yd - Fx x~a, x~a = [x~; d~];
- the Kalman predictor of Eq. 8 on the augmented model, with the authors' noise on the input
  (Qn through H) and a random walk of covariance Qd per sample on d. The outputs it sees are
  the loop's moving average of ``filter_samples`` ticks (``controller.moving_average_samples``,
  7 by default), so its model carries that filter too (``_observer_model``: p (N - 1) more
  states, the past outputs the average still holds); the law and the targets act on the
  plant's own outputs. Unmodelled, the filter's ~(N - 1) / 2 ticks of lag gave a 5.4 Hz
  ripple that grew on a rig faster than its model (docs/identification_and_design.md, "On a
  rig that differs from its model").

At rest on a constant reference the cost reaches zero only at (x~, u) = (x_s, u_s), and the
observer's innovation is zero only when y = C x~ + Cd d~: so the measured outputs equal the
references, whatever constant mismatch made d~ non-zero (as long as the loop converges).
The per-tick work is the paper law's: two matrix-vector products and a clamp, plus the update.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from elps.acquisition.control.model import StateSpaceModel
from elps.acquisition.control.mpc import MPCGains, clamped, design_mpc
from elps.errors import InputError

log = logging.getLogger(__name__)

DISTURBANCE_MODELS = ("input", "output")
#: Random-walk covariance of the disturbance per sample (V^2 for an input disturbance,
#: cmH2O^2 for an output one), tuned on the simulated rig under the authors' model.
DEFAULT_DISTURBANCE_QN = 1e-5
#: The moving average (ticks) on p1, p2 before the controller sees them: the protocol's
#: default ``controller.moving_average_samples`` and the original firmware's.
DEFAULT_FILTER_SAMPLES = 7


@dataclass(frozen=True, eq=False)
class OffsetFreeDesign:
    """An offset-free MPC (module docstring) for one model, horizon and weights.

    gains : the paper's MPC gains of the plant (Kca, Kcab, K, K1, Hp, Q, R, model).
    disturbance : "input" or "output".
    Bd, Cd : (n, nd), (p, nd) disturbance input and output matrices.
    Kd : (Hp p, nd) response of the predicted outputs to d: Y = Kca x + Kcab U + Kd d.
    target : (n + m, n + p) inverse of [[I - G, -H], [C, 0]].
    Tu_r, Tu_d : (m, p), (m, nd): the target input u_s = Tu_r r + Tu_d d.
    Fy : (m, Hp p) gain on the stacked references Yd.
    Fx : (m, na) gain on the augmented estimate: u = Fy Yd - Fx [x~; d~; z~].
    A, B, Ca : the observer's model, (na, na), (na, m), (p, na), na = n + nd + nf: state
        [x~; d~; z~], z the nf = p (filter_samples - 1) past outputs the loop's moving average
        holds; Ca gives the filtered (measured) outputs.
    Cy : (p, na) the plant's outputs C x~ + Cd d~ from the same state (``y_hat``).
    L : (na, p) Kalman predictor gain of that model.
    Qn, Qd, Rn : noise covariances behind L: input (m, m), disturbance (nd, nd), output (p, p).
    filter_samples : length N of the moving average on the measured outputs (1: none).
    Fx has zero columns for z: the law acts from [x~; d~].
    """

    gains: MPCGains
    disturbance: str
    Bd: np.ndarray
    Cd: np.ndarray
    Kd: np.ndarray
    target: np.ndarray
    Tu_r: np.ndarray
    Tu_d: np.ndarray
    Fy: np.ndarray
    Fx: np.ndarray
    A: np.ndarray
    B: np.ndarray
    Ca: np.ndarray
    Cy: np.ndarray
    L: np.ndarray
    Qn: np.ndarray
    Qd: np.ndarray
    Rn: np.ndarray
    filter_samples: int = 1

    @property
    def model(self) -> StateSpaceModel:
        """The plant model at the loop rate."""
        return self.gains.model

    @property
    def Hp(self) -> int:
        """Prediction horizon, samples."""
        return self.gains.Hp

    def steady_state(self, r: Any, d: Any) -> tuple[np.ndarray, np.ndarray]:
        """The target (x_s (n,), u_s (m,)) holding outputs ``r`` (p,) under disturbance ``d``."""
        n = self.model.n
        rhs = np.concatenate([self.Bd @ np.asarray(d, float), np.asarray(r, float) - self.Cd @ d])
        xu = self.target @ rhs
        return xu[:n], xu[n:]

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready matrices of the design (run metadata)."""
        return {
            "kind": "offset_free",
            "disturbance": self.disturbance,
            "Fy": self.Fy.tolist(),
            "Fx": self.Fx.tolist(),
            "L": self.L.tolist(),
            "kalman_Qn": self.Qn.tolist(),
            "kalman_Qd": self.Qd.tolist(),
            "kalman_Rn": self.Rn.tolist(),
            "filter_samples": self.filter_samples,
        }


def disturbance_matrices(model: StateSpaceModel, disturbance: str) -> tuple[np.ndarray, np.ndarray]:
    """(Bd, Cd) of an ``"input"`` (Bd = H, Cd = 0) or ``"output"`` (Bd = 0, Cd = I) model."""
    if disturbance == "input":
        return model.H.copy(), np.zeros((model.p, model.m))
    if disturbance == "output":
        return np.zeros((model.n, model.p)), np.eye(model.p)
    raise InputError(
        f"disturbance: expected one of {', '.join(DISTURBANCE_MODELS)}, got {disturbance!r}"
    )


def _balanced(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(B, t, rank): M = diag(t) B diag(t)^-1 with B balanced, and the rank of M from B's
    singular values. Models in SI units (the simulated rig's: volumes of 1e-12 m^3 beside
    pressures of 100 Pa) span 20 decades; balancing first makes the rank independent of them."""
    B, T = scipy.linalg.matrix_balance(M, permute=False)
    sv = np.linalg.svd(B, compute_uv=False)
    return B, np.diag(T).copy(), int(np.sum(sv > sv[0] * 1e-10))


def _check_square(model: StateSpaceModel) -> None:
    if model.m != model.p:
        raise InputError(
            f"offset-free MPC needs as many inputs as outputs for a unique steady-state target; "
            f"the model has m = {model.m} inputs and p = {model.p} outputs"
        )


def check_detectable(model: StateSpaceModel, Bd: np.ndarray, Cd: np.ndarray, name: str) -> None:
    """Refuse a disturbance model that the outputs cannot tell from the state.

    The augmented pair is detectable (given (C, G) detectable) iff
    rank [[I - G, -Bd], [C, Cd]] = n + nd (nd = p here, so the matrix is square).
    """
    n, nd = model.n, Bd.shape[1]
    _, _, rank = _balanced(np.block([[np.eye(n) - model.G, -Bd], [model.C, Cd]]))
    if rank < n + nd:
        if name == "output":
            why = (
                "G has an eigenvalue at 1 (the plant integrates), so a constant output offset "
                "looks like a state at rest"
            )
        else:
            why = (
                "the plant has a zero at z = 1 (its DC gain is singular), so some constant "
                "input offsets do not show in the outputs"
            )
        raise InputError(
            f"disturbance: {name}: the augmented model is not detectable "
            f"(rank [[I - G, -Bd], [C, Cd]] = {rank}, needs n + nd = {n + nd}): {why}; "
            f"the controller could not remove that offset. Use the other disturbance model "
            f"or another plant model"
        )


def _target_inverse(model: StateSpaceModel) -> np.ndarray:
    n, m, p = model.n, model.m, model.p
    M = np.block([[np.eye(n) - model.G, -model.H], [model.C, np.zeros((p, m))]])
    B, t, rank = _balanced(M)
    if rank < n + m:
        raise InputError(
            "model: its DC gain is singular (a zero at z = 1), so no steady input holds every "
            "constant reference; offset-free control needs a square, invertible DC gain"
        )
    return t[:, None] * np.linalg.inv(B) / t[None, :]


def _observer_model(
    model: StateSpaceModel, Bd: np.ndarray, Cd: np.ndarray, filter_samples: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, Ca) of the observer's model: the plant with the disturbance, and the moving
    average of ``filter_samples`` ticks that the loop applies to p1, p2 before the controller
    sees them (``loop.run_protocol``). Unmodelled, that filter is ~(N - 1) / 2 ticks of phase
    lag the observer does not know of: a ripple that grows on a rig faster than its model.

    The state is [x; d; z] with z_j = C x[k - j] (j = 1..N-1, the past outputs the average
    still holds), and the measured outputs are (C x + sum_j z_j) / N + Cd d.
    """
    if isinstance(filter_samples, bool) or not isinstance(filter_samples, int | np.integer):
        raise InputError(
            f"filter_samples: expected a whole number of ticks, got {filter_samples!r}"
        )
    if filter_samples < 1:
        raise InputError(f"filter_samples: expected at least 1 tick, got {filter_samples}")
    n, m, p, nd = model.n, model.m, model.p, Bd.shape[1]
    nf = p * (filter_samples - 1)
    A = np.zeros((n + nd + nf, n + nd + nf))
    A[:n, :n], A[:n, n : n + nd], A[n : n + nd, n : n + nd] = model.G, Bd, np.eye(nd)
    if nf:
        A[n + nd : n + nd + p, :n] = model.C  # z_1[k+1] = C x[k]
        A[n + nd + p :, n + nd : -p] = np.eye(nf - p)  # z_j[k+1] = z_(j-1)[k]
    B = np.vstack([model.H, np.zeros((nd + nf, m))])
    Ca = np.hstack([model.C, Cd * filter_samples, np.tile(np.eye(p), filter_samples - 1)])
    return A, B, Ca / filter_samples


def _covariance(name: str, value: Any, size: int) -> np.ndarray:
    """(size, size) positive definite covariance from a number q (q I), a diagonal or a matrix."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(
            f"{name}: expected a number, a diagonal or a matrix, not {value!r}"
        ) from None
    a = float(a) * np.eye(size) if a.ndim == 0 else (np.diag(a) if a.ndim == 1 else a)
    if a.shape != (size, size) or not np.all(np.isfinite(a)):
        raise InputError(f"{name}: expected a finite ({size}, {size}) covariance, got {value!r}")
    if not np.allclose(a, a.T) or np.linalg.eigvalsh(a).min() <= 0:
        raise InputError(
            f"{name}: expected a positive definite covariance (a disturbance with no noise is "
            f"never estimated), got {value!r}"
        )
    return a


def design_offset_free(
    model: StateSpaceModel,
    Hp: int,
    Q: Any,
    R: Any,
    Qn: Any,
    Rn: Any,
    *,
    disturbance: str = "input",
    Qd: Any = DEFAULT_DISTURBANCE_QN,
    filter_samples: int = 1,
) -> OffsetFreeDesign:
    """Design the offset-free MPC (module docstring) for ``model`` at its own rate.

    Parameters
    ----------
    model : plant (G, H, C) at the control-loop rate.
    Hp, Q, R : horizon and weights as ``design_mpc`` takes them (R weighs U - Us).
    Qn : (m, m) input-noise covariance (V^2, through H), Rn : (p, p) measurement-noise
        covariance (cmH2O^2), as for the paper's observer.
    disturbance : "input" (default) or "output".
    Qd : disturbance random-walk covariance per sample: a number (q I), a diagonal or a
        matrix; larger estimates the disturbance faster and noisier.
    filter_samples : the moving average (ticks) the loop applies to the outputs before the
        controller sees them (``controller.moving_average_samples``; 1: none), modelled in
        the observer (``_observer_model``).

    Refused with InputError (the reason named): a disturbance model that is not detectable,
    a model with m != p or a singular DC gain, weights ``design_mpc`` refuses, a Qd that is not
    positive definite, noise covariances with no stabilising Kalman solution, a
    ``filter_samples`` that is not a whole number >= 1.
    """
    _check_square(model)
    Bd, Cd = disturbance_matrices(model, disturbance)
    check_detectable(model, Bd, Cd, disturbance)
    target = _target_inverse(model)
    gains = design_mpc(model, Hp, Q, R)
    n, m, p, nd, Hp = model.n, model.m, model.p, Bd.shape[1], gains.Hp
    Qd = _covariance("Qd", Qd, nd)
    Qn = np.atleast_2d(np.asarray(Qn, dtype=float))
    Rn = np.atleast_2d(np.asarray(Rn, dtype=float))
    if Qn.shape != (m, m) or Rn.shape != (p, p):
        raise InputError(f"Qn, Rn: expected shapes ({m}, {m}) and ({p}, {p})")

    # Predicted response to d: step i sees C sum_{j<i} G^j Bd + Cd.
    Kd = np.zeros((Hp * p, nd))
    x_d = np.zeros((n, nd))
    for i in range(Hp):
        x_d = model.G @ x_d + Bd
        Kd[i * p : (i + 1) * p] = model.C @ x_d + Cd
    # Targets: u_s = Tu_r r + Tu_d d, from [x_s; u_s] = target [Bd d; r - Cd d].
    Tu = target[n:]
    Tu_r = Tu[:, n:]
    Tu_d = Tu[:, :n] @ Bd - Tu_r @ Cd
    hessian = gains.Kcab.T @ gains.Q @ gains.Kcab + gains.R
    KR = scipy.linalg.solve(hessian, gains.R, assume_a="pos")[:m]  # first move of Hs^-1 R
    K1 = gains.K1
    Fy = K1 + KR @ np.kron(np.eye(Hp), Tu_r)
    Fd = K1 @ Kd - KR @ np.kron(np.ones((Hp, 1)), Tu_d)
    Fx = np.hstack([K1 @ gains.Kca, Fd])

    A, B, Ca = _observer_model(model, Bd, Cd, filter_samples)
    nf = A.shape[0] - n - nd
    Fx = np.hstack([Fx, np.zeros((m, nf))])
    W = scipy.linalg.block_diag(model.H @ Qn @ model.H.T, Qd, np.zeros((nf, nf)))
    try:
        P = scipy.linalg.solve_discrete_are(A.T, Ca.T, W, Rn)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise InputError(f"Qn, Qd, Rn: no stabilising Kalman solution ({exc})") from None
    L = A @ P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + Rn)
    log.debug("offset-free MPC designed: %s disturbance, Hp=%d, n=%d", disturbance, Hp, n)
    return OffsetFreeDesign(
        gains=gains,
        disturbance=disturbance,
        Bd=Bd,
        Cd=Cd,
        Kd=Kd,
        target=target,
        Tu_r=Tu_r,
        Tu_d=Tu_d,
        Fy=Fy,
        Fx=Fx,
        A=A,
        B=B,
        Ca=Ca,
        Cy=np.hstack([model.C, Cd, np.zeros((p, nf))]),
        L=L,
        Qn=Qn,
        Qd=Qd,
        Rn=Rn,
        filter_samples=filter_samples,
    )


class OffsetFreeMPC:
    """Per-tick offset-free MPC with the augmented Kalman predictor.

    The interface of ``MPCController`` for the control loop (``gains``, ``u_limit_V``,
    ``y_hat``, ``initialize``, ``step``, ``observe``). With ``command_delay_ticks = 1`` (the
    link backends), as ``control.delay.DelayCompensatedMPC`` does for the paper law: the
    estimate is first advanced with the input still in flight and y[k], and the law is applied
    from x~a[k+1|k] to the references for steps k+2..k+Hp+1 that the caller passes.
    The observer is updated with the clamped (applied) input.
    """

    def __init__(
        self, design: OffsetFreeDesign, u_limit_V: float = 10.0, command_delay_ticks: int = 0
    ) -> None:
        if not u_limit_V > 0:
            raise InputError(f"u_limit_V: expected a positive voltage, got {u_limit_V!r}")
        if command_delay_ticks not in (0, 1):
            raise InputError(f"command_delay_ticks: expected 0 or 1, got {command_delay_ticks!r}")
        self.design = design
        self.gains = design.gains
        self.u_limit_V = float(u_limit_V)
        self.command_delay_ticks = command_delay_ticks
        self._Fy = design.Fy
        self._Fx = design.Fx
        self._Cy = design.Cy
        self._B = design.B
        self._L = design.L
        self._A_minus_LC = design.A - design.L @ design.Ca
        self._fixed_point = np.eye(design.A.shape[0]) - self._A_minus_LC
        self._Yd_size = n_Yd = design.Fy.shape[1]
        self._p = p = design.Ca.shape[0]
        n_xa = design.A.shape[0]
        # per tick, one buffer z = [Yd; x~a; y] and two products (``mpc.MPCController``)
        self._z = np.zeros(n_Yd + n_xa + p)
        self._x = self._z[n_Yd : n_Yd + n_xa]  # the estimate lives in the buffer
        self._F = np.hstack([design.Fy, -design.Fx, np.zeros((design.Fy.shape[0], p))])
        self._M = np.hstack(
            [design.B @ design.Fy, self._A_minus_LC - design.B @ design.Fx, self._L]
        )
        # the explicit law; a subclass with its own move (the constrained MPC) runs step's
        # general path
        self._explicit = type(self)._move is OffsetFreeMPC._move
        self._u_prev = np.zeros(design.B.shape[1])  # the last command (in flight with delay)

    @property
    def x_hat(self) -> np.ndarray:
        """Augmented estimate [x~; d~; z~] (na,), a copy (``OffsetFreeDesign``)."""
        return self._x.copy()

    @property
    def d_hat(self) -> np.ndarray:
        """Estimated disturbance d~ (nd,): V per drive (input) or cmH2O per output (output)."""
        n = self.design.model.n
        return self._x[n : n + self.design.Bd.shape[1]].copy()

    @property
    def y_hat(self) -> np.ndarray:
        """Estimated plant outputs C x~ + Cd d~ (p,) = [dP, Pavg] in cmH2O (before the loop's
        moving average)."""
        return self._Cy.dot(self._x)

    def initialize(self, y: Any) -> np.ndarray:
        """Set [x~; d~] to the observer's fixed point for constant outputs ``y`` and u = 0, as
        ``MPCController.initialize`` does: it solves (I - A + L Ca) x~a = L y (non-singular,
        A - L Ca being stable). An offset already in ``y`` at rest shows in d~. Returns x~a."""
        self._x[:] = np.linalg.solve(self._fixed_point, self._L @ self._check_y(y))
        self._u_prev = np.zeros_like(self._u_prev)
        return self.x_hat

    def step(self, y: Any, Yd: Any) -> np.ndarray:
        """One tick: u = Fy Yd - Fx [x~; d~] clamped to +-u_limit_V (V), then the estimate is
        advanced with this u and ``y`` (p,) cmH2O. ``Yd`` (Hp, p) cmH2O: the references for the
        steps the command acts on (k+1.. without delay, k+2.. with one tick of delay)."""
        y = self._check_y(y)
        Yd = np.asarray(Yd, dtype=float).ravel()
        if Yd.shape != (self._Yd_size,):
            raise InputError(
                f"Yd: expected shape ({self._Yd_size // self._p}, {self._p}), got {Yd.shape}"
            )
        x = self._x
        if self._explicit and not self.command_delay_ticks:
            z = self._z
            z[: self._Yd_size] = Yd
            z[-self._p :] = y
            u_free = self._F.dot(z)
            u = clamped(u_free, self.u_limit_V)
            if u is u_free:
                x[:] = self._M.dot(z)
            else:
                x[:] = self._A_minus_LC.dot(x) + self._B.dot(u) + self._L.dot(y)
            self._u_prev = u
            return u
        if self.command_delay_ticks:
            x[:] = self._A_minus_LC.dot(x) + self._B.dot(self._u_prev) + self._L.dot(y)
        u = clamped(self._move(Yd, x), self.u_limit_V)
        if not self.command_delay_ticks:
            x[:] = self._A_minus_LC.dot(x) + self._B.dot(u) + self._L.dot(y)
        self._u_prev = u
        return u

    def _move(self, Yd: np.ndarray, xa: np.ndarray) -> np.ndarray:
        """The unclamped command (V) for references ``Yd`` (Hp p,) from the estimate ``xa``
        (the one the command acts from)."""
        return self._Fy.dot(Yd) - self._Fx.dot(xa)

    def observe(self, u: Any, y: Any) -> np.ndarray:
        """Advance the estimate for an input ``u`` (m,) V applied by someone else (e.g. 0 V
        after an interlock) and outputs ``y`` (p,) cmH2O; returns [x~; d~]."""
        u = np.asarray(u, dtype=float)
        if u.shape != self._u_prev.shape:
            raise InputError(f"u: expected shape {self._u_prev.shape}, got {u.shape}")
        self._x[:] = self._A_minus_LC.dot(self._x) + self._B.dot(u) + self._L.dot(self._check_y(y))
        return self.x_hat

    def _check_y(self, y: Any) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        if y.shape != (self._p,):
            raise InputError(f"y: expected shape ({self._p},), got {y.shape}")
        return y


def offset_free_from(design: Any, settings: Mapping[str, Any] | None = None) -> OffsetFreeDesign:
    """The offset-free MPC with the model, horizon, weights and noise covariances of a paper
    design (``control.design.Design``: from a protocol or a gains.json), plus ``settings``:
    ``disturbance`` ("input"), ``Qd`` (``DEFAULT_DISTURBANCE_QN``) and ``filter_samples``
    (``DEFAULT_FILTER_SAMPLES``: the loop's moving average, ``controller.moving_average_samples``).
    """
    settings = dict(settings or {})
    g = design.gains
    return design_offset_free(
        g.model,
        g.Hp,
        g.Q,
        g.R,
        design.Qn,
        design.Rn,
        disturbance=settings.get("disturbance", "input"),
        Qd=settings.get("Qd", DEFAULT_DISTURBANCE_QN),
        filter_samples=settings.get("filter_samples", DEFAULT_FILTER_SAMPLES),
    )


__all__ = [
    "DEFAULT_DISTURBANCE_QN",
    "DEFAULT_FILTER_SAMPLES",
    "DISTURBANCE_MODELS",
    "OffsetFreeDesign",
    "OffsetFreeMPC",
    "check_detectable",
    "design_offset_free",
    "disturbance_matrices",
    "offset_free_from",
]
