"""System identification of the plant model (Eq. 1) from input/output records.

The paper identified the rig with MATLAB's ``ssest``: a subspace estimate refined by
prediction-error minimisation (PEM), from a band-limited random binary input (±0.6 V, 30 Hz
band, 300 Hz sampling), at order n = 6. This module does the same with numpy/scipy only.

Model structure (innovation form; Eq. 1 plus the noise model behind the observer of Eq. 8)::

    x[k+1] = G x[k] + H u[k] + K e[k]
    y[k]   = C x[k] + D u[k] + e[k]

with e white. The one-step predictor is x̂[k+1] = (G - K C) x̂[k] + (H - K D) u[k] + K y[k].

1. Subspace step (MOESP / N4SID / CVA weightings of one LQ-based algorithm, Van Overschee &
   De Moor 1996, Katayama 2005): block Hankel matrices of ``horizon`` past and future samples,
   an LQ factorisation, an SVD giving the extended observability matrix, (G, C) from its shift
   invariance (unstable poles reflected into the unit circle, with a warning), (H, D) by
   linear least squares on the simulation error, K from the state-sequence residual
   covariances through the filter Riccati equation (kept only if it predicts better than
   K = 0), x0 by least squares.
2. PEM step: ``scipy.optimize.least_squares`` (Levenberg-Marquardt) on the whitened one-step
   prediction errors with (G, H, C, K, x0) free (D too when asked), fully parametrised with
   data-driven local coordinates (DDLC: steps orthogonal to the similarity orbit, McKelvey,
   Helmersson & Ribarits 2004) and analytic sensitivities of the predictor for the Jacobian.
   Steps that make G or G - K C unstable are refused inside the optimiser; a result no
   better than the subspace estimate is rejected. ``focus="simulation"`` fixes K = 0 and so
   minimises the free-simulation error instead (an output-error model).

Signals are used as given (no mean removal); remove means or offsets before identifying.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
import scipy.optimize

from elps.acquisition.control.model import StateSpaceModel
from elps.errors import InputError

logger = logging.getLogger(__name__)

Method = Literal["moesp", "n4sid", "cva"]

_POOR_FIT_PERCENT = 50.0
"""A free-simulation fit (%) on the estimation data below this draws a warning."""

_RANK_RTOL = 1e-9
"""Relative singular-value threshold under which an input Hankel matrix is rank deficient."""

_BARRIER_RESIDUAL = 1e100
"""Residual returned for a step to an unstable model, so that the solver refuses the step."""

_CHUNK_SAMPLES = 8192
"""State recursions over longer records run in chunks of this many samples."""

_MIN_COLUMNS_PER_ROW = 2
"""The Hankel matrices need at least this many columns per row for a usable LQ factorisation."""

STATUS_INTERVAL_S = 2.0
"""During the PEM refinement, ``identify``'s ``status`` hears how it goes about this often (s)."""

Status = Callable[[str], None]
"""A progress hook: told in one line what a long computation is doing (the CLI prints it)."""


def silent(text: str) -> None:
    """The ``Status`` of a caller who does not listen."""


# --------------------------------------------------------------------------------------------
# Public helpers: fit, prediction, comparison


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
    """Normalised root-mean-square fit per output, as MATLAB ``compare`` reports it.

    fit = 100 (1 - ||y - y_hat|| / ||y - mean(y)||), per column; 100 is a perfect fit, 0 is
    no better than the mean, and it can be negative.

    Parameters
    ----------
    y : (N, p) or (N,) measured outputs.
    y_hat : predicted or simulated outputs, same shape.

    Returns
    -------
    (p,) fits in percent.
    """
    y = _as_2d(y, "y")
    y_hat = _as_2d(y_hat, "y_hat")
    if y.shape != y_hat.shape:
        raise InputError(f"y_hat has shape {y_hat.shape}; expected the shape of y, {y.shape}")
    spread = np.linalg.norm(y - y.mean(axis=0), axis=0)
    if np.any(spread == 0):
        raise InputError(
            f"output column(s) {np.flatnonzero(spread == 0).tolist()} of y are constant: "
            "the fit is undefined"
        )
    return 100.0 * (1.0 - np.linalg.norm(y - y_hat, axis=0) / spread)


def predict(
    model: StateSpaceModel,
    u: np.ndarray,
    y: np.ndarray,
    k: int = 1,
    x0: np.ndarray | None = None,
) -> np.ndarray:
    """k-step-ahead prediction ŷ[t | t - k] with the innovation form (Kalman predictor).

    The state is filtered with the innovation gain ``model.K`` (a model without K is
    predicted as K = 0, i.e. by free simulation) up to time t - k and propagated k - 1 steps
    with the inputs alone. Samples before any output is available (t < k) are free
    simulation from ``x0``.

    Parameters
    ----------
    model : the identified model (``model.Ts`` must match the data's sample time).
    u : (N, m) inputs; y : (N, p) measured outputs.
    k : prediction horizon in samples, >= 1.
    x0 : (n,) initial predictor state, zeros by default (``compare`` estimates it).

    Returns
    -------
    (N, p) predicted outputs.
    """
    u, y = _check_signals(u, y)
    _check_model_data(model, u, y)
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"prediction horizon k must be an integer >= 1, got {k!r}")
    real = _Realisation.of(model, x0)
    _check_stable(real.G - real.K @ real.C, "model predictor (G - K C)")
    x_pred, _ = real.innovations(u, y)
    Hu = u @ model.H.T
    for _ in range(min(k - 1, u.shape[0])):  # beyond N steps all of it is free simulation
        x_pred = np.vstack([real.x0, x_pred[:-1] @ model.G.T + Hu[:-1]])
    return x_pred @ model.C.T + u @ model.D.T


@dataclass(frozen=True)
class Comparison:
    """Fits of a model on one record, with initial states estimated as MATLAB ``compare`` does.

    fit_simulation_percent, fit_prediction_percent : (p,) fits of free simulation and of
        one-step-ahead prediction, in percent (``fit_percent``).
    y_simulated, y_predicted : (N, p) the model outputs behind those fits.
    x0_simulation, x0_prediction : (n,) the least-squares initial states used.
    """

    fit_simulation_percent: np.ndarray
    fit_prediction_percent: np.ndarray
    y_simulated: np.ndarray
    y_predicted: np.ndarray
    x0_simulation: np.ndarray
    x0_prediction: np.ndarray


def compare(model: StateSpaceModel, u: np.ndarray, y: np.ndarray) -> Comparison:
    """Free-simulation and one-step-prediction fits of ``model`` on the record (u, y).

    The initial state is estimated by least squares for each (on the simulation error for
    the free simulation, on the prediction error for the predictor), so that a validation
    record need not start at rest.

    Parameters
    ----------
    model : StateSpaceModel, ideally with an innovation gain K.
    u : (N, m) inputs; y : (N, p) outputs, same sample time as the model.
    """
    u, y = _check_signals(u, y)
    _check_model_data(model, u, y)
    _check_stable(model.G, "model (G)")
    simulator = _Realisation.of(model, None, with_K=False).least_squares(("x0",), u, y)
    y_sim = y - simulator.innovations(u, y)[1]
    x0_pred = _Realisation.of(model, None).least_squares(("x0",), u, y).x0
    y_pred = predict(model, u, y, 1, x0_pred)
    x0_sim = simulator.x0
    return Comparison(
        fit_simulation_percent=fit_percent(y, y_sim),
        fit_prediction_percent=fit_percent(y, y_pred),
        y_simulated=y_sim,
        y_predicted=y_pred,
        x0_simulation=x0_sim,
        x0_prediction=x0_pred,
    )


# --------------------------------------------------------------------------------------------
# Identification


def singular_values(
    u: np.ndarray, y: np.ndarray, horizon: int, method: Method = "cva"
) -> np.ndarray:
    """Singular values of the weighted subspace matrix, for choosing the model order.

    A gap after the n-th value suggests order n. With ``method="cva"`` they are the
    canonical correlations between future outputs and past data (given future inputs), in
    [0, 1].

    Parameters
    ----------
    u : (N, m) inputs; y : (N, p) outputs.
    horizon : past and future horizon i in samples (the Hankel matrices have i block rows).
    method : weighting, as for ``identify``.

    Returns
    -------
    (i p,) singular values, descending.
    """
    u, y = _check_signals(u, y)
    _check_method(method)
    horizon = _check_horizon(horizon, 1, u, y)
    return _Subspace.of(u, y, horizon, method).s


def identify(
    u: np.ndarray,
    y: np.ndarray,
    Ts: float,
    order: int,
    *,
    method: Method = "cva",
    horizon: int | None = None,
    refine: bool = True,
    estimate_D: bool = False,
    x0: Literal["estimate", "zero"] = "estimate",
    focus: Literal["prediction", "simulation"] = "prediction",
    max_nfev: int = 100,
    status: Status | None = None,
) -> StateSpaceModel:
    """Identify a discrete-time innovation-form state-space model (Eq. 1 with noise model).

    Parameters
    ----------
    u : (N, m) inputs (for the rig: servo-drive voltages in V), one row per sample.
    y : (N, p) outputs (for the rig: [dP, Pavg] in cmH2O).
    Ts : sample time in s (the paper: 1/300 s).
    order : model order n (the paper: 6).
    method : subspace weighting: ``"cva"`` (canonical variate analysis, default: the
        statistically efficient choice, and the best of the three on the DaISy records and the
        rig's model), ``"moesp"`` (PO-MOESP) or ``"n4sid"`` (unweighted).
    horizon : past and future horizon i in samples; default max(ceil(n / p) + 1, 10).
    refine : run the prediction-error refinement after the subspace step.
    estimate_D : estimate the feed-through D; otherwise D = 0 (the rig's outputs do not
        respond within a sample).
    x0 : ``"estimate"`` the initial state of the estimation record, or take it as ``"zero"``.
    focus : ``"prediction"`` (MATLAB's default): minimise one-step prediction errors with K
        free, giving a noise model; ``"simulation"``: minimise free-simulation errors with
        K = 0 (an output-error model, returned with K = None), which favours the free-run fit
        when the disturbance is strongly coloured.
    max_nfev : bound on residual evaluations per least-squares pass of the refinement.
    status : told what is being done: the subspace step, the start of the refinement, then
        every ``STATUS_INTERVAL_S`` the evaluations so far and the lowest cost, and each
        pass's result. It only listens: the model is the same with or without it.

    Returns
    -------
    StateSpaceModel with G, H, C, D, Ts and the innovation gain K (n, p) (None with
    ``focus="simulation"``). ``meta["identification"]`` holds method, focus, horizon, the
    initial state x0 of the estimation record, the innovation covariance, the PEM criterion
    of both steps (mean squared prediction error whitened by the subspace estimate's
    innovation covariance, so the subspace estimate scores p), whether the refinement was
    kept, and the fits (%) on the estimation data.

    Raises
    ------
    InputError
        For NaN/inf, mismatched lengths, Ts <= 0, an order or horizon that the record is too
        short for, or inputs that are not persistently exciting.
    """
    u, y = _check_signals(u, y)
    if not (isinstance(Ts, (int, float, np.number)) and np.isfinite(Ts) and Ts > 0):
        raise InputError(f"sample time Ts must be a finite number > 0 s, got {Ts!r}")
    if not isinstance(order, (int, np.integer)) or order < 1:
        raise InputError(f"model order must be an integer >= 1, got {order!r}")
    if x0 not in ("estimate", "zero"):
        raise InputError(f"x0 must be 'estimate' or 'zero', got {x0!r}")
    if focus not in ("prediction", "simulation"):
        raise InputError(f"focus must be 'prediction' or 'simulation', got {focus!r}")
    _check_method(method)
    order = int(order)
    if horizon is None:
        horizon = _default_horizon(order, y.shape[1])
    horizon = _check_horizon(horizon, order, u, y)
    for j in np.flatnonzero(np.ptp(y, axis=0) == 0):
        raise InputError(f"output y[:, {j}] is constant: there is nothing to identify")
    free = _free_blocks(estimate_D, x0 == "estimate", focus == "prediction")
    say = status or silent

    say(f"subspace step ({method.upper()}, horizon {horizon}) on {u.shape[0]} samples")
    real = _Subspace.of(u, y, horizon, method).realisation(order, u, y, free)
    weight = _whitening(real.innovation_covariance(u, y))
    cost_sub = _cost(real, weight, u, y)
    info: dict = {
        "method": method,
        "focus": focus,
        "horizon": horizon,
        "n_samples": int(u.shape[0]),
        "subspace_cost": cost_sub,
        "refinement": "not run",
    }
    if refine:
        say(f"PEM refinement of the order-{order} model from cost {cost_sub:.6g}")
        refined, cost_ref, outcome = _refine(real, u, y, weight, free, max_nfev, status=status)
        info["refined_cost"] = cost_ref
        info["refinement"] = outcome
        if outcome == "accepted":
            real = refined
    model = real.model(Ts, with_K="K" in free)
    fits = compare(model, u, y)
    info.update(
        x0=real.x0.tolist(),
        innovation_covariance=real.innovation_covariance(u, y).tolist(),
        fit_simulation_percent=fits.fit_simulation_percent.tolist(),
        fit_prediction_percent=fits.fit_prediction_percent.tolist(),
    )
    logger.info(
        "identified order %d (%s, horizon %d): estimation fit %s %% simulated, %s %% predicted",
        order,
        method,
        horizon,
        np.round(fits.fit_simulation_percent, 1).tolist(),
        np.round(fits.fit_prediction_percent, 1).tolist(),
    )
    _warn_if_poor(model, fits)
    return dataclasses.replace(model, meta={"identification": info})


@dataclass(frozen=True)
class OrderSelection:
    """Validation fits of models of several orders (``select_order``).

    orders : the orders tried; fit_percent : (len(orders), p) free-simulation validation
    fits; models : the identified models; best_order : the order of the highest mean fit;
    singular_values : the subspace singular values of the estimation record.
    """

    orders: tuple[int, ...]
    fit_percent: np.ndarray
    models: tuple[StateSpaceModel, ...]
    best_order: int
    singular_values: np.ndarray


def select_order(
    u: np.ndarray,
    y: np.ndarray,
    Ts: float,
    orders: list[int] | tuple[int, ...] | range,
    u_val: np.ndarray,
    y_val: np.ndarray,
    **identify_options,
) -> OrderSelection:
    """Identify a model per order on (u, y) and report its free-simulation fit on (u_val, y_val).

    Parameters
    ----------
    u, y : (N, m), (N, p) estimation record; Ts : sample time in s.
    orders : model orders to try.
    u_val, y_val : validation record (initial state estimated by ``compare``).
    identify_options : passed to ``identify`` (method, horizon, refine, ...). With no
        horizon given, every order uses the horizon of the largest, so the singular values
        reported belong to one factorisation.
    """
    orders = tuple(int(n) for n in orders)
    if not orders:
        raise InputError("orders is empty; expected at least one model order")
    u_val, y_val = _check_signals(u_val, y_val, names=("u_val", "y_val"))
    u, y = _check_signals(u, y)
    identify_options.setdefault("horizon", _default_horizon(max(orders), y.shape[1]))
    models = tuple(identify(u, y, Ts, n, **identify_options) for n in orders)
    fits = np.array([compare(mod, u_val, y_val).fit_simulation_percent for mod in models])
    for n, fit in zip(orders, fits, strict=True):
        logger.info("order %d: validation fit %s %%", n, np.round(fit, 1).tolist())
    sv = singular_values(u, y, identify_options["horizon"], identify_options.get("method", "cva"))
    return OrderSelection(
        orders=orders,
        fit_percent=fits,
        models=models,
        best_order=orders[int(np.argmax(fits.mean(axis=1)))],
        singular_values=sv,
    )


# --------------------------------------------------------------------------------------------
# Input checks


def _as_2d(a: np.ndarray, name: str) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a numeric array") from None
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise InputError(f"{name} has shape {arr.shape}; expected (N, channels) or (N,)")
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise InputError(
            f"{name} holds NaN or inf (first at row {row}, column {col}); "
            "remove or interpolate the bad samples"
        )
    return arr


def _check_signals(
    u: np.ndarray, y: np.ndarray, names: tuple[str, str] = ("u", "y")
) -> tuple[np.ndarray, np.ndarray]:
    u = _as_2d(u, names[0])
    y = _as_2d(y, names[1])
    if u.shape[0] != y.shape[0]:
        raise InputError(
            f"{names[0]} has {u.shape[0]} samples and {names[1]} has {y.shape[0]}; "
            "expected one row per sample in both"
        )
    return u, y


def _check_model_data(model: StateSpaceModel, u: np.ndarray, y: np.ndarray) -> None:
    if u.shape[1] != model.m or y.shape[1] != model.p:
        raise InputError(
            f"data has {u.shape[1]} input(s) and {y.shape[1]} output(s); the model has "
            f"m = {model.m}, p = {model.p}"
        )


def _default_horizon(order: int, p: int) -> int:
    """Past and future horizon: max(ceil(n / p) + 1, 10) samples."""
    return max(-(-order // p) + 1, 10)


def _check_method(method: str) -> None:
    if method not in ("moesp", "n4sid", "cva"):
        raise InputError(f"method must be 'moesp', 'n4sid' or 'cva', got {method!r}")


def _check_stable(F: np.ndarray, what: str) -> None:
    radius = float(np.max(np.abs(np.linalg.eigvals(F))))
    if radius >= 1.0:
        raise InputError(
            f"{what} is unstable (largest pole magnitude {radius:.4f}): its outputs diverge"
        )


def _check_horizon(horizon: int, order: int, u: np.ndarray, y: np.ndarray) -> int:
    """Validate the horizon against the order and record length; check input excitation."""
    N, m = u.shape
    p = y.shape[1]
    if not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise InputError(f"horizon must be an integer >= 1, got {horizon!r}")
    horizon = int(horizon)
    if horizon * p < order + p:
        raise InputError(
            f"horizon {horizon} is too short for order {order} with {p} output(s): need "
            f"horizon >= {-(-order // p) + 1}"
        )
    rows = 2 * horizon * (m + p)
    need = 2 * horizon - 1 + _MIN_COLUMNS_PER_ROW * rows
    if N < need:
        raise InputError(
            f"too few samples: {N} for horizon {horizon} with {m} input(s) and {p} output(s); "
            f"need at least {need} (or a shorter horizon / lower order)"
        )
    _check_excitation(u, 2 * horizon)
    return horizon


def _check_excitation(u: np.ndarray, depth: int) -> None:
    """Raise when an input is constant or the inputs are not persistently exciting."""
    m = u.shape[1]
    for j in range(m):
        if np.ptp(u[:, j]) == 0:
            raise InputError(f"input u[:, {j}] is constant: it does not excite the system")
    rank_so_far = 0
    for j in range(m):
        s = np.linalg.svd(_hankel(u[:, : j + 1], depth), compute_uv=False)
        rank = int(np.sum(s > _RANK_RTOL * s[0]))
        if rank < rank_so_far + depth:
            own = "" if j == 0 else f" or depends linearly on inputs 0..{j - 1}"
            raise InputError(
                f"input u[:, {j}] is not persistently exciting of order {depth} (2 x horizon)"
                f"{own}: its block Hankel matrix adds rank {rank - rank_so_far} of {depth}; "
                "use a richer input (e.g. random binary) or a shorter horizon"
            )
        rank_so_far = rank


def _warn_if_poor(model: StateSpaceModel, fits: Comparison) -> None:
    radius = float(np.max(np.abs(model.poles())))
    if radius >= 1.0:
        warnings.warn(
            f"identified model is unstable: largest pole magnitude {radius:.4f}",
            RuntimeWarning,
            stacklevel=3,
        )
    fit = fits.fit_simulation_percent
    if np.any(fit < _POOR_FIT_PERCENT):
        warnings.warn(
            f"identified model fits the estimation data poorly: free-simulation fit "
            f"{np.round(fit, 1).tolist()} % (one-step prediction "
            f"{np.round(fits.fit_prediction_percent, 1).tolist()} %); try another order, "
            "horizon or a richer input",
            RuntimeWarning,
            stacklevel=3,
        )


# --------------------------------------------------------------------------------------------
# Model parameters and the predictor's sensitivities

_BLOCKS = ("G", "H", "C", "D", "K", "x0")
"""Parameter blocks of a realisation, in the order of the parameter vector."""


@dataclass(frozen=True)
class _Realisation:
    """Innovation-form matrices (G, H, C, D, K) and the initial state x0 of one record.

    Also used for stacked directions in parameter space, each block then carrying a leading
    axis of length q (G (q, n, n), H (q, n, m), ..., x0 (q, n)).
    """

    G: np.ndarray
    H: np.ndarray
    C: np.ndarray
    D: np.ndarray
    K: np.ndarray
    x0: np.ndarray

    @classmethod
    def of(cls, model: StateSpaceModel, x0: np.ndarray | None, with_K: bool = True) -> _Realisation:
        K = model.K if (with_K and model.K is not None) else np.zeros((model.n, model.p))
        x0 = np.zeros(model.n) if x0 is None else np.asarray(x0, float).reshape(model.n)
        return cls(model.G, model.H, model.C, model.D, K, x0)

    def model(self, Ts: float, with_K: bool = True) -> StateSpaceModel:
        K = self.K if with_K else None
        return StateSpaceModel(G=self.G, H=self.H, C=self.C, D=self.D, Ts=Ts, K=K)

    def replace(self, **blocks: np.ndarray) -> _Realisation:
        return _Realisation(**{b: blocks.get(b, getattr(self, b)) for b in _BLOCKS})

    @property
    def n(self) -> int:
        return self.G.shape[-1]

    def vector(self, free: tuple[str, ...]) -> np.ndarray:
        """The free blocks raveled and concatenated (``free`` in ``_BLOCKS`` order)."""
        return np.concatenate([getattr(self, b).ravel() for b in free])

    def directions(self, basis: np.ndarray, free: tuple[str, ...]) -> _Realisation:
        """Stacked directions from the columns of ``basis`` (d, q) in the layout of ``vector``;
        blocks not in ``free`` stay zero."""
        q = basis.shape[1]
        parts = {b: np.zeros((q, *getattr(self, b).shape)) for b in _BLOCKS}
        start = 0
        for b in free:
            shape = getattr(self, b).shape
            size = int(np.prod(shape))
            parts[b] = basis[start : start + size].T.reshape(q, *shape)
            start += size
        return _Realisation(**parts)

    def moved(self, dirs: _Realisation, beta: np.ndarray) -> _Realisation:
        """This realisation plus sum_j beta_j dirs_j."""
        return _Realisation(
            **{b: getattr(self, b) + np.tensordot(beta, getattr(dirs, b), axes=1) for b in _BLOCKS}
        )

    def radius(self) -> float:
        """Largest pole magnitude of G and of the predictor G - K C."""
        return max(
            float(np.max(np.abs(np.linalg.eigvals(self.G)))),
            float(np.max(np.abs(np.linalg.eigvals(self.G - self.K @ self.C)))),
        )

    def innovations(self, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted states x̂[k | k-1] (N, n) and innovations e (N, p)."""
        drive = u @ (self.H - self.K @ self.D).T + y @ self.K.T
        x = _recursion(self.G - self.K @ self.C, drive, self.x0)[:-1]
        return x, y - x @ self.C.T - u @ self.D.T

    def sensitivities(
        self, dirs: _Realisation, u: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Innovations e (N, p) and their derivatives along the q directions ``dirs`` (N, q, p).

        Differentiating the predictor, with s = dx̂ and w = dC x̂ + dD u:
        s[k+1] = (G - K C) s[k] + dG x̂ + dH u + dK e - K w,   s[0] = dx0,   de = -C s - w.
        """
        x, e = self.innovations(u, y)
        p, q = self.C.shape[0], dirs.G.shape[0]
        z = np.hstack([x, u, e])
        drive_maps = np.concatenate(
            [dirs.G - self.K @ dirs.C, dirs.H - self.K @ dirs.D, dirs.K], axis=2
        )
        drive = (z @ drive_maps.transpose(2, 0, 1).reshape(z.shape[1], -1)).reshape(-1, q, self.n)
        s = _recursion(self.G - self.K @ self.C, drive, dirs.x0)[:-1]
        out_maps = np.concatenate([dirs.C, dirs.D], axis=2).transpose(2, 0, 1)
        w = (z[:, : out_maps.shape[0]] @ out_maps.reshape(-1, q * p)).reshape(-1, q, p)
        return e, -(s @ self.C.T) - w

    def least_squares(self, free: tuple[str, ...], u: np.ndarray, y: np.ndarray) -> _Realisation:
        """This realisation with the blocks ``free`` (among H, D, x0, in which the prediction
        error is affine) set to their linear least-squares values."""
        zero = self.replace(**{b: np.zeros_like(getattr(self, b)) for b in free})
        return zero.fitted(zero.directions(np.eye(zero.vector(free).size), free), u, y)

    def fitted(self, dirs: _Realisation, u: np.ndarray, y: np.ndarray) -> _Realisation:
        """This realisation moved along ``dirs`` by the linear least-squares step (exact when
        the prediction error is affine along them)."""
        e, de = self.sensitivities(dirs, u, y)
        J = de.transpose(0, 2, 1).reshape(e.size, -1)
        return self.moved(dirs, np.linalg.lstsq(J, -e.ravel(), rcond=None)[0])

    def innovation_covariance(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        _, e = self.innovations(u, y)
        return e.T @ e / e.shape[0]


def _recursion(F: np.ndarray, drive: np.ndarray, s0: np.ndarray) -> np.ndarray:
    """States of s[k+1] = F s[k] + drive[k], s[0] = s0, for k < N.

    Parameters
    ----------
    F : (n, n) state matrix.
    drive : (N, n) input to one state vector, or (N, q, n) to a stack of q of them.
    s0 : (n,) or (q, n) initial states.

    Returns
    -------
    (N + 1, n) or (N + 1, q, n) states.

    Long records run in chunks of ``_CHUNK_SAMPLES`` to bound the temporaries, each chunk in
    two levels to keep Python loops short: its N samples are cut into about √N blocks of L
    samples; each block's response from rest is computed for all blocks at once (L vectorised
    steps), then the block starts are chained with F^L (N / L steps), then each block's free
    response from its start is added (L vectorised steps). The arithmetic is that of the
    plain recursion, regrouped.
    """
    N = drive.shape[0]
    if N > _CHUNK_SAMPLES:
        s = np.empty((N + 1, *drive.shape[1:]))
        s[0] = s0
        for start in range(0, N, _CHUNK_SAMPLES):
            stop = min(start + _CHUNK_SAMPLES, N)
            s[start : stop + 1] = _recursion(F, drive[start:stop], s[start])
        return s
    shape, n = drive.shape[1:], F.shape[0]
    L = max(1, math.isqrt(N))
    blocks = -(-N // L)
    padded = np.zeros((blocks * L, *shape))
    padded[:N] = drive
    d = padded.reshape(blocks, L, -1, n).transpose(1, 0, 2, 3)  # (L, blocks, q, n)
    Ft = np.ascontiguousarray(F.T)
    local = np.zeros((L + 1, blocks, d.shape[2], n))
    for step in range(L):
        local[step + 1] = (local[step].reshape(-1, n) @ Ft).reshape(local[step].shape) + d[step]
    starts = np.empty((blocks + 1, d.shape[2], n))
    starts[0] = s0.reshape(-1, n)
    jump = np.linalg.matrix_power(F, L).T
    for b in range(blocks):
        starts[b + 1] = starts[b] @ jump + local[L, b]
    free = starts[:-1]
    out = np.empty((L, blocks, d.shape[2], n))
    for step in range(L):
        out[step] = free + local[step]
        free = (free.reshape(-1, n) @ Ft).reshape(free.shape)
    s = np.empty((N + 1, *shape))
    s[:N] = out.transpose(1, 0, 2, 3).reshape(blocks * L, *shape)[:N]
    s[N] = starts[-1].reshape(shape) if N == blocks * L else s[N - 1] @ Ft + drive[N - 1]
    return s


def _whitening(lam: np.ndarray) -> np.ndarray:
    """W (p, p) with W Wᵀ = Λ⁻¹, so that e @ W has unit covariance when cov(e) = Λ."""
    lam = lam + 1e-12 * np.trace(lam) * np.eye(lam.shape[0])
    return np.linalg.inv(np.linalg.cholesky(lam)).T


def _cost(real: _Realisation, weight: np.ndarray, u: np.ndarray, y: np.ndarray) -> float:
    """PEM criterion: mean over samples of ||Wᵀ e[k]||²."""
    _, e = real.innovations(u, y)
    return float(np.mean(np.sum((e @ weight) ** 2, axis=1)))


def _free_blocks(estimate_D: bool, estimate_x0: bool, estimate_K: bool) -> tuple[str, ...]:
    fixed = {"D": not estimate_D, "x0": not estimate_x0, "K": not estimate_K}
    return tuple(b for b in _BLOCKS if not fixed.get(b, False))


def _ddlc_basis(real: _Realisation, free: tuple[str, ...]) -> np.ndarray:
    """Orthonormal basis (d, d - n²) of the complement of the similarity orbit's tangent.

    A similarity x -> (I + Δ) x moves (G, H, C, K, x0) along (GΔ - ΔG, -ΔH, CΔ, -ΔK, -Δx0)
    to first order; steps orthogonal to all n² such directions change the input-output
    behaviour only (data-driven local coordinates, McKelvey, Helmersson & Ribarits 2004).
    """
    n = real.n
    deltas = np.eye(n * n).reshape(n * n, n, n)
    tangent = real.replace(
        G=real.G @ deltas - deltas @ real.G,
        H=-deltas @ real.H,
        C=real.C @ deltas,
        D=np.zeros((n * n, *real.D.shape)),
        K=-deltas @ real.K,
        x0=-deltas @ real.x0,
    )
    T = np.hstack([getattr(tangent, b).reshape(n * n, -1) for b in free]).T
    U, s, _ = np.linalg.svd(T, full_matrices=True)
    rank = int(np.sum(s > 1e-10 * s[0]))
    return U[:, rank:]


# --------------------------------------------------------------------------------------------
# Subspace step


@dataclass(frozen=True)
class _Subspace:
    """LQ factorisation of the Hankel data [Uf; Up; Yp; Yf] and the weighted SVD.

    L is the lower-triangular factor; (U, s) the SVD of the weighted matrix; ``left`` the
    left weighting's inverse W1⁻¹, so that Γ = W1⁻¹ U1 S1^½.
    """

    horizon: int
    m: int
    p: int
    L: np.ndarray
    U: np.ndarray
    s: np.ndarray
    left: np.ndarray

    @classmethod
    def of(cls, u: np.ndarray, y: np.ndarray, horizon: int, method: str) -> _Subspace:
        i, m, p = horizon, u.shape[1], y.shape[1]
        Uh, Yh = _hankel(u, 2 * i), _hankel(y, 2 * i)
        j = Uh.shape[1]
        data = np.vstack([Uh[m * i :], Uh[: m * i], Yh[: p * i], Yh[p * i :]]) / np.sqrt(j)
        L = scipy.linalg.qr(data.T, mode="r", check_finite=False)[0].T
        mi, wi = m * i, (m + p) * i
        L21, L22 = L[mi : mi + wi, :mi], L[mi : mi + wi, mi : mi + wi]
        L32, L33 = L[mi + wi :, mi : mi + wi], L[mi + wi :, mi + wi :]
        if method == "cva":
            cov = L32 @ L32.T + L33 @ L33.T
            left = np.linalg.cholesky(cov + 1e-10 * np.trace(cov) / (p * i) * np.eye(p * i))
            M = scipy.linalg.solve_triangular(left, L32, lower=True)
        elif method == "moesp":
            left, M = np.eye(p * i), L32
        else:
            left = np.eye(p * i)
            M = L32 @ np.linalg.lstsq(L22, np.hstack([L21, L22]), rcond=1e-12)[0]
        U, s, _ = np.linalg.svd(M, full_matrices=False)
        return cls(i, m, p, L, U, s, left)

    def realisation(
        self, order: int, u: np.ndarray, y: np.ndarray, free: tuple[str, ...]
    ) -> _Realisation:
        """(G, C) by shift invariance of Γ, (H, D) by least squares on the simulation error,
        K by the filter Riccati equation (or K = 0 when that predicts better, by the
        determinant of the innovation covariance), x0 by least squares on the prediction
        error."""
        n, m, p = order, self.m, self.p
        gamma = self.left @ self.U[:, :n] * np.sqrt(self.s[:n])
        C = gamma[:p]
        G = np.linalg.lstsq(gamma[:-p], gamma[p:], rcond=None)[0]
        radius = float(np.max(np.abs(np.linalg.eigvals(G))))
        if radius >= 1.0:
            warnings.warn(
                f"subspace estimate is unstable (largest pole magnitude {radius:.4f}); "
                "reflecting its unstable poles into the unit circle and refitting H, D, x0",
                RuntimeWarning,
                stacklevel=3,
            )
            G = _reflect_poles(G)
        zero = _Realisation(G, np.zeros((n, m)), C, np.zeros((p, m)), np.zeros((n, p)), np.zeros(n))
        real = zero.least_squares(tuple(b for b in ("H", "D", "x0") if b in free), u, y)
        candidates = [real]
        if "K" in free:
            candidates.append(real.replace(K=self._kalman_gain(real, gamma, u, y)))
        if "x0" in free:
            candidates = [c.least_squares(("x0",), u, y) for c in candidates]
        # A short past horizon can make the state-sequence K predict worse than none at all.
        return min(candidates, key=lambda c: np.linalg.det(c.innovation_covariance(u, y)))

    def _kalman_gain(
        self, real: _Realisation, gamma: np.ndarray, u: np.ndarray, y: np.ndarray
    ) -> np.ndarray:
        """K from the covariances of the state-sequence residuals via the filter Riccati eq.

        The states X = Γ⁺ (Yf /_Uf Wp) are one linear map of the past data w_p, so successive
        columns share one basis; the residuals of x[k+1] = G x + H u and y = C x + D u give
        the noise covariances (Q, S, R).
        """
        i, m, p, n = self.horizon, self.m, self.p, real.n
        mi, wi = m * i, (m + p) * i
        L22, L32 = self.L[mi : mi + wi, mi : mi + wi], self.L[mi + wi :, mi : mi + wi]
        past = np.vstack([_hankel(u, 2 * i)[:mi], _hankel(y, 2 * i)[: p * i]])
        X = np.linalg.lstsq(gamma, L32 @ np.linalg.lstsq(L22, past, rcond=1e-12)[0], rcond=None)[0]
        uk, yk = u[i : i + X.shape[1]].T, y[i : i + X.shape[1]].T
        W = X[:, 1:] - real.G @ X[:, :-1] - real.H @ uk[:, :-1]
        V = (yk - real.C @ X - real.D @ uk)[:, :-1]
        cov = np.cov(np.vstack([W, V]), bias=True)
        Q, S, R = cov[:n, :n], cov[:n, n:], cov[n:, n:]
        try:
            P = scipy.linalg.solve_discrete_are(real.G.T, real.C.T, Q, R, s=S)
            K = (real.G @ P @ real.C.T + S) @ np.linalg.inv(real.C @ P @ real.C.T + R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            logger.info("Riccati equation for K failed (%s); starting from K = 0", exc)
            return np.zeros((n, p))
        if real.replace(K=K).radius() >= 1.0:
            logger.info("subspace K gives an unstable predictor; starting from K = 0")
            return np.zeros((n, p))
        return K


def _hankel(signal: np.ndarray, rows: int) -> np.ndarray:
    """Block Hankel matrix (rows * channels, N - rows + 1); block row r is signal[r : r + cols]."""
    N, c = signal.shape
    cols = N - rows + 1
    win = np.lib.stride_tricks.sliding_window_view(signal, cols, axis=0)  # (rows, c, cols)
    return win.reshape(rows * c, cols)


def _reflect_poles(G: np.ndarray) -> np.ndarray:
    """G with each eigenvalue λ on or outside the unit circle moved to 1 / conj(λ) (and those
    on the circle to 0.999 λ)."""
    lam, V = np.linalg.eig(G)
    big = np.abs(lam) >= 1.0
    lam[big] = 1.0 / np.conj(lam[big])
    lam[np.abs(lam) >= 1.0] *= 0.999
    return np.real(V @ np.diag(lam) @ np.linalg.inv(V))


# --------------------------------------------------------------------------------------------
# Prediction-error refinement


class _Heartbeat:
    """Passes a PEM pass's residuals through and tells ``status``, at most every
    ``STATUS_INTERVAL_S``, the evaluations so far and the lowest cost among them (the
    criterion of ``_cost``; a refused step to an unstable model never is the lowest)."""

    def __init__(self, status: Status, pass_number: int, n_samples: int, cost: float) -> None:
        self._status, self._pass_number, self._n_samples = status, pass_number, n_samples
        self.evaluations, self.lowest_cost = 0, cost
        self._said_s = time.monotonic()

    def __call__(self, residuals: np.ndarray) -> np.ndarray:
        self.evaluations += 1
        self.lowest_cost = min(self.lowest_cost, float(residuals @ residuals) / self._n_samples)
        now_s = time.monotonic()
        if now_s - self._said_s >= STATUS_INTERVAL_S:
            self._said_s = now_s
            self._status(
                f"PEM pass {self._pass_number}: {self.evaluations} evaluations, "
                f"lowest cost {self.lowest_cost:.6g}"
            )
        return residuals


def _refine(
    start: _Realisation,
    u: np.ndarray,
    y: np.ndarray,
    weight: np.ndarray,
    free: tuple[str, ...],
    max_nfev: int,
    max_passes: int = 4,
    status: Status | None = None,
) -> tuple[_Realisation, float, str]:
    """Minimise the whitened one-step prediction errors (the simulation errors when K is not
    free); returns (realisation, cost, outcome: "accepted" or why not).

    Each pass re-centres the DDLC chart at the current estimate and runs a Levenberg-Marquardt
    solve (MINPACK through ``least_squares``) with the analytic Jacobian; a step to an unstable
    G or G - K C gets huge residuals, which the solver refuses. Passes continue while one
    ends on ``max_nfev`` and still improves. ``status`` hears how each pass goes
    (``_Heartbeat``) and how it ended.
    """
    say = status or silent
    cost_start = _cost(start, weight, u, y)
    best, best_cost = start, cost_start
    for number in range(1, max_passes + 1):
        base = best
        dirs = base.directions(_ddlc_basis(base, free), free)
        beat = _Heartbeat(say, number, u.shape[0], best_cost)

        def residuals(beta, base=base, dirs=dirs, beat=beat):
            real = base.moved(dirs, beta)
            if real.radius() >= 1.0:
                return beat(np.full(y.size, _BARRIER_RESIDUAL))
            return beat((real.innovations(u, y)[1] @ weight).ravel())

        def jacobian(beta, base=base, dirs=dirs):
            _, de = base.moved(dirs, beta).sensitivities(dirs, u, y)
            return (de @ weight).transpose(0, 2, 1).reshape(y.size, -1)

        sol = scipy.optimize.least_squares(
            residuals,
            np.zeros(dirs.G.shape[0]),
            jac=jacobian,
            method="lm",
            x_scale="jac",
            max_nfev=max_nfev,
        )
        cost = 2.0 * sol.cost / u.shape[0]
        candidate = base.moved(dirs, sol.x)
        logger.info(
            "PEM pass: cost %.6g -> %.6g (%s, %d evaluations)",
            best_cost,
            cost,
            sol.message,
            sol.nfev,
        )
        say(f"PEM pass {number}: cost {best_cost:.6g} -> {cost:.6g} in {sol.nfev} evaluations")
        if not (cost < best_cost and candidate.radius() < 1.0):
            break
        gain = (best_cost - cost) / best_cost
        best, best_cost = candidate, cost
        if gain < 1e-6 or sol.status != 0:
            break
    if best is start:
        logger.warning(
            "PEM refinement did not improve on the subspace estimate (cost %.6g); keeping it",
            cost_start,
        )
        return start, cost_start, "rejected: no improvement"
    logger.info("PEM refinement: cost %.6g -> %.6g", cost_start, best_cost)
    return best, best_cost, "accepted"
