"""Discrete-time plant models in the paper's notation (Eq. 1).

    x[k+1] = G x[k] + H u[k],    y[k] = C x[k] + D u[k]

with u = servo-drive voltages [u1, u2] in V and y = [dP, Pavg] in cmH2O for the ELPS rig.
Models load from and save to the JSON layout of the authors' identified model
(``sample_data/models/elps_identified_model.json``): keys ``Ts_s``, ``order``, ``G``, ``H``,
``C``, ``D``; any other keys (observer gain, MPC settings, provenance) are kept in ``meta``.
"""

from __future__ import annotations

import importlib.resources
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from elps.errors import InputError
from elps.files import read_json

_MATRIX_KEYS = ("G", "H", "C", "D")


class ModelDimensions:
    """The dimensions n, m, p of a class holding G (n, n), H (n, m) and C (p, n) of Eq. 1."""

    G: np.ndarray
    H: np.ndarray
    C: np.ndarray

    @property
    def n(self) -> int:
        """Number of states."""
        return self.G.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.H.shape[1]

    @property
    def p(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]


@dataclass(frozen=True, eq=False)
class StateSpaceModel(ModelDimensions):
    """A discrete-time state-space model sampled with zero-order hold every ``Ts`` seconds.

    Parameters
    ----------
    G : (n, n) state matrix.
    H : (n, m) input matrix.
    C : (p, n) output matrix.
    D : (p, m) feed-through matrix; zeros when ``None``.
    Ts : sample time in s.
    K : optional (n, p) innovation (Kalman predictor) gain, when an estimator provided one.
    meta : free-form provenance and settings carried through load/save.
    """

    G: np.ndarray
    H: np.ndarray
    C: np.ndarray
    D: np.ndarray | None = None
    Ts: float = 1.0
    K: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        G = np.atleast_2d(np.asarray(self.G, dtype=float))
        H = np.asarray(self.H, dtype=float)
        C = np.atleast_2d(np.asarray(self.C, dtype=float))
        n = G.shape[0]
        H = H.reshape(n, -1)
        D = np.zeros((C.shape[0], H.shape[1])) if self.D is None else np.asarray(self.D, float)
        D = D.reshape(C.shape[0], H.shape[1])
        if G.shape != (n, n) or C.shape[1] != n:
            raise InputError(
                f"inconsistent model shapes: G {G.shape}, H {H.shape}, C {C.shape}; "
                "expected G (n, n), H (n, m), C (p, n)"
            )
        if not self.Ts > 0:
            raise InputError(f"model sample time Ts must be > 0 s, got {self.Ts!r}")
        for name, value in (("G", G), ("H", H), ("C", C), ("D", D)):
            if not np.all(np.isfinite(value)):
                raise InputError(f"model matrix {name} holds NaN or inf")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "Ts", float(self.Ts))
        if self.K is not None:
            object.__setattr__(self, "K", np.asarray(self.K, dtype=float).reshape(n, -1))

    def poles(self) -> np.ndarray:
        """Eigenvalues of G (discrete-time poles)."""
        return np.linalg.eigvals(self.G)

    def is_stable(self) -> bool:
        """True when every pole lies strictly inside the unit circle."""
        return bool(np.all(np.abs(self.poles()) < 1.0))

    def dc_gain(self) -> np.ndarray:
        """Steady-state gain C (I - G)^-1 H + D, shape (p, m)."""
        return self.C @ np.linalg.solve(np.eye(self.n) - self.G, self.H) + self.D

    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """The continuous-time (A, B) whose exact zero-order-hold sampling gives (G, H).

        Uses the matrix logarithm of the augmented matrix [[G, H], [0, I]]; raises when G has
        eigenvalues on the negative real axis, where no real logarithm exists.
        """
        n, m = self.n, self.m
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:], M[n:, n:] = self.G, self.H, np.eye(m)
        poles = self.poles()
        if np.any((np.abs(poles.imag) < 1e-12) & (poles.real <= 0)):
            raise InputError("G has a pole on the non-positive real axis: no exact ZOH inverse")
        L = principal_log(M)
        L = np.real_if_close(L, tol=1e6).real / self.Ts
        return L[:n, :n], L[:n, n:]

    def resample(self, Ts: float) -> StateSpaceModel:
        """Exact zero-order-hold resampling to sample time ``Ts`` (s).

        The model is taken back to continuous time (``continuous``) and sampled again, so
        that it describes the same plant under piecewise-constant input at the new rate.
        C and D are unchanged; an innovation gain ``K`` is dropped (it depends on the rate).
        """
        if abs(Ts - self.Ts) <= 1e-15 * self.Ts:
            return self
        A, B = self.continuous()
        G, H = zoh(A, B, Ts)
        meta = dict(self.meta)
        meta["resampled_from_Ts_s"] = self.Ts
        return replace(self, G=G, H=H, Ts=float(Ts), K=None, meta=meta)

    def simulate(
        self, u: np.ndarray, x0: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Free simulation.

        Parameters
        ----------
        u : (N, m) inputs, one row per sample.
        x0 : (n,) initial state, zeros by default.

        Returns
        -------
        y : (N, p) outputs, y[k] = C x[k] + D u[k].
        x : (N + 1, n) states, x[0] = x0.
        """
        u = np.asarray(u, dtype=float).reshape(-1, self.m)
        x = np.zeros((u.shape[0] + 1, self.n))
        if x0 is not None:
            x[0] = x0
        Hu = u @ self.H.T
        for k in range(u.shape[0]):
            x[k + 1] = self.G @ x[k] + Hu[k]
        y = x[:-1] @ self.C.T + u @ self.D.T
        return y, x

    def step(self, u_step: np.ndarray, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Response to a constant input ``u_step`` (m,) from rest; returns (t_s, y)."""
        N = int(round(duration_s / self.Ts)) + 1
        y, _ = self.simulate(np.tile(np.asarray(u_step, float), (N, 1)))
        return np.arange(N) * self.Ts, y


def principal_log(M: np.ndarray) -> np.ndarray:
    """The principal logarithm of the real square matrix ``M``, as ``scipy.linalg.logm``.

    By eigendecomposition, M = V diag(w) V^-1 and log M = V diag(log w) V^-1, when the
    eigenvector basis is well conditioned (cond V < 1e4, so that the result is accurate to
    about 1e-12) and reproduces M (residual of M V = V diag(w) within 1e-13 of M); else by
    ``scipy.linalg.logm``, which costs about 0.1 s for the 8 x 8 matrix of a 6th-order model
    (a thousand times the eigendecomposition), paid by every run that resamples its model.
    """
    w, V = np.linalg.eig(M)
    scale = max(1.0, float(np.abs(M).max()))
    if (
        np.all(np.abs(w) > 0)
        and np.linalg.cond(V) < 1e4
        and np.abs(M @ V - V * w).max() <= 1e-13 * scale
    ):
        L = (V * np.log(w.astype(complex))) @ np.linalg.inv(V)
        if np.abs(L.imag).max() <= 1e-10 * max(1.0, float(np.abs(L.real).max())):
            return np.ascontiguousarray(L.real)
    return scipy.linalg.logm(M)


def zoh(A: np.ndarray, B: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of dx/dt = A x + B u: returns (G, H)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * Ts)
    return E[:n, :n], E[:n, n:]


def load_model(path: str | Path) -> StateSpaceModel:
    """Read a model from JSON in the reference layout (``Ts_s``, ``G``, ``H``, ``C``, ``D``)."""
    path = Path(path)
    data = read_json(path, "model file")
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object with keys Ts_s, G, H, C")
    missing = [k for k in ("Ts_s", "G", "H", "C") if k not in data]
    if missing:
        raise InputError(f"{path}: missing key(s) {', '.join(missing)}; expected Ts_s, G, H, C")
    try:
        mats = {k: np.asarray(data[k], dtype=float) for k in _MATRIX_KEYS if k in data}
        K = np.asarray(data["K"], dtype=float) if "K" in data else None
        meta = {k: v for k, v in data.items() if k not in (*_MATRIX_KEYS, "Ts_s", "order", "K")}
        meta["path"] = str(path)
        return StateSpaceModel(Ts=float(data["Ts_s"]), K=K, meta=meta, **mats)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: {exc}") from None
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def model_to_dict(model: StateSpaceModel) -> dict[str, Any]:
    """The JSON-ready dict of a model in the reference layout."""
    out: dict[str, Any] = {k: v for k, v in model.meta.items() if k != "path"}
    out.update(
        Ts_s=model.Ts,
        order=model.n,
        G=model.G.tolist(),
        H=model.H.tolist(),
        C=model.C.tolist(),
        D=model.D.tolist(),
    )
    if model.K is not None:
        out["K"] = model.K.tolist()
    return out


def save_model(model: StateSpaceModel, path: str | Path) -> Path:
    """Write a model as JSON in the reference layout; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(model_to_dict(model), indent=1))
    return path


def reference_model_path() -> Path:
    """Path of the authors' identified model shipped with the package."""
    return Path(str(importlib.resources.files("elps.sample_data") / "models")) / (
        "elps_identified_model.json"
    )
