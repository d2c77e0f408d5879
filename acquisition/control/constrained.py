"""Constrained MPC: the offset-free law's cost with the rig's limits, solved exactly each tick.

The decision variables are the Hp moves U (V) and one slack s >= 0 (cmH2O); the cost is the
offset-free one (``control.offset_free``: predictions with the estimated disturbance, R on
the distance from the steady-state targets) plus rho s^2 / 2 + w s, and the constraints are

- input bounds  -u_limit_V <= U <= u_limit_V (the DAC's +-10 V), hard;
- optional rate bounds |u_i - u_(i-1)| <= du_limit_V per tick (u_-1: the last command), hard;
- the stages inside ``stage_limit_mm`` over the horizon, hard: stage j after step i is
  x_j + Ts k_j sum_(l <= i) v_j,l, with v_j the voltage on drive j (u1 and u2 swapped while
  the valve is on, which ``observe_stages`` tells) and k_j the servo gain (mm/s per V). A stage
  already beyond the limit may stay where it is but not go further, so that 0 V stays
  feasible (without a rate bound, the problem is then always feasible);
- the predicted P1 = Pavg + dP/2 and P2 = Pavg - dP/2 within +-``pressure_limit_cmH2O``, soft:
  each may exceed the bound by s, so the problem stays feasible whatever the state.

Without active constraints the solution is the offset-free law's, exactly. The QP (dense, a
few tens of variables) is solved by DAQP (a dual active-set solver for small dense QPs, warm
started from the previous tick's active set). A solver failure or a solve longer than
``time_budget_s`` raises ``RigFault`` naming the reason: the control loop then puts the rig in
its safe state (0 V, valve released) and records why.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import daqp
import numpy as np

from elps.acquisition.control.offset_free import OffsetFreeDesign, OffsetFreeMPC
from elps.errors import InputError, RigFault

log = logging.getLogger(__name__)

INF = 1e30
"""DAQP's infinity for a one-sided constraint."""


@dataclass(frozen=True)
class Limits:
    """The limits of the constrained MPC (module docstring); None leaves one out.

    u_limit_V : drive bound, V.
    du_limit_V : largest change of a drive voltage from one tick to the next, V.
    stage_limit_mm : stage travel bound from centre, mm.
    servo_gain_mm_s_per_V : (k1, k2) stage speed per drive volt, for the stage prediction.
    pressure_limit_cmH2O : soft bound on the predicted |P1|, |P2|, cmH2O.
    slack_weights : (rho, w) of the slack's cost rho s^2 / 2 + w s (s in cmH2O).
    time_budget_s : longest solve before the run stops (None: no limit).
    """

    u_limit_V: float = 10.0
    du_limit_V: float | None = None
    stage_limit_mm: float | None = 29.0
    servo_gain_mm_s_per_V: tuple[float, float] = (20.0, 20.0)
    pressure_limit_cmH2O: float | None = 55.0
    slack_weights: tuple[float, float] = (1e3, 1e4)
    time_budget_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("u_limit_V", "du_limit_V", "stage_limit_mm", "pressure_limit_cmH2O"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise InputError(f"{name}: expected a positive bound, got {value!r}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise InputError(f"time_budget_s: expected a positive time, got {self.time_budget_s!r}")
        if any(not (np.isfinite(k) and k > 0) for k in self.servo_gain_mm_s_per_V):
            raise InputError(
                f"servo_gain_mm_s_per_V: expected two positive gains, got "
                f"{self.servo_gain_mm_s_per_V!r}"
            )
        rho, w = self.slack_weights
        if not (rho > 0 and w >= 0):
            raise InputError(f"slack_weights: expected rho > 0, w >= 0, got {self.slack_weights!r}")


@dataclass(frozen=True, eq=False)
class ConstrainedQP:
    """The dense QP of one design and set of limits: minimise z' P z / 2 + q' z subject to
    lower <= [z; A z] <= upper (the first nz entries bound z itself), z = [U; s].

    q = qy Yd - qx x~a (qx, qy zero on the slack's row except its linear weight q0);
    the bounds of the rows of A are affine in the estimate, the last command (plant order),
    the command in flight (drive order; zero without a command delay) and the stages:
    row bounds = b0 + Bx x~a + Bu u_prev + Bv v_flight + Bs x_stage (+-INF kept).
    ``A_valve`` holds A for the valve off (0) and on (1) (they differ in the stage rows).
    """

    P: np.ndarray
    q0: np.ndarray
    qy: np.ndarray
    qx: np.ndarray
    A_valve: tuple[np.ndarray, np.ndarray]
    lower0: np.ndarray
    upper0: np.ndarray
    Bx: np.ndarray
    Bu: np.ndarray
    Bv: np.ndarray
    Bs: np.ndarray
    n_U: int
    holds_zero: np.ndarray

    def bounds(
        self, xa: np.ndarray, u_prev: np.ndarray, v_flight: np.ndarray, x_stage_mm: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of [z; A z] for this estimate, last command (V, plant order), command
        in flight (V, drive order) and stage positions (mm)."""
        shift = self._B_shift.dot(np.concatenate((xa, u_prev, v_flight, x_stage_mm)))
        n_z = self.P.shape[0]
        lower, upper = self.lower0.copy(), self.upper0.copy()
        for bound, infinite, value, limit in (
            (lower, self._infinite[0], -INF, np.minimum),
            (upper, self._infinite[1], INF, np.maximum),
        ):
            rows = bound[n_z:]
            rows += shift
            rows[infinite] = value  # a one-sided row stays one-sided
            # rows that must admit A z = 0 (a stage past its limit may stop there)
            limit(rows, 0.0, out=rows, where=self.holds_zero)
        return lower, upper

    @cached_property
    def _B_shift(self) -> np.ndarray:
        """[Bx Bu Bv Bs]: one product per tick for the rows' shift."""
        return np.hstack([self.Bx, self.Bu, self.Bv, self.Bs])

    @cached_property
    def _infinite(self) -> tuple[np.ndarray, np.ndarray]:
        """The rows of A without a lower, resp. upper bound."""
        n_z = self.P.shape[0]
        return self.lower0[n_z:] <= -INF, self.upper0[n_z:] >= INF

    def linear_cost(self, Yd: np.ndarray, xa: np.ndarray) -> np.ndarray:
        """q (nz,) for references ``Yd`` (Hp p,) and estimate ``xa``."""
        return self.q0 + self.qy.dot(Yd) - self.qx.dot(xa)


def build_qp(design: OffsetFreeDesign, limits: Limits) -> ConstrainedQP:
    """The QP of the module docstring for an offset-free design (its model at the loop rate)."""
    g, model = design.gains, design.model
    Hp, m, p = g.Hp, model.m, model.p
    n_U = Hp * m
    n_z = n_U + 1
    Ts = model.Ts
    hessian = g.Kcab.T @ g.Q @ g.Kcab + g.R
    # the offset-free cost, (Yd - Kca x - Kd d - Kcab U)' Q (...) + (U - Us)' R (U - Us) with
    # Us = (I kron Tu_r) Yd + (1 kron Tu_d) d, is U' hessian U / 2 - U' (gy Yd - gx x~a) + const
    n_xa = design.A.shape[0]

    def on_xa(*blocks: np.ndarray) -> np.ndarray:
        """Columns for [x~; d~] as given, zero for the measurement filter's states after them
        (they enter only the observer, ``offset_free._observer_model``)."""
        M = np.hstack(blocks)
        return np.hstack([M, np.zeros((M.shape[0], n_xa - M.shape[1]))])

    Qc = g.Kcab.T @ g.Q
    gy = Qc + g.R @ np.kron(np.eye(Hp), design.Tu_r)
    gx = on_xa(Qc @ g.Kca, Qc @ design.Kd - g.R @ np.kron(np.ones((Hp, 1)), design.Tu_d))
    rho, w = limits.slack_weights
    P = np.zeros((n_z, n_z))
    P[:n_U, :n_U] = hessian
    P[-1, -1] = rho
    q0 = np.zeros(n_z)
    q0[-1] = w
    qy = np.zeros((n_z, Hp * p))
    qy[:n_U] = -gy
    qx = np.zeros((n_z, n_xa))
    qx[:n_U] = -gx

    lower = [np.full(n_U, -limits.u_limit_V), [0.0]]
    upper = [np.full(n_U, limits.u_limit_V), [INF]]
    # each block of rows: (A valve off, A valve on) and (lower0, upper0, Bx, Bu, Bv, Bs)
    blocks_A: list[tuple[np.ndarray, np.ndarray]] = []
    blocks_b: list[tuple[np.ndarray, ...]] = []
    holds: list[np.ndarray] = []

    def add(A_off, A_on, lo, hi, Bx=None, Bu=None, Bv=None, Bs=None, holds_zero=False):
        k = A_off.shape[0]
        blocks_A.append((A_off, A_on))
        holds.append(np.full(k, holds_zero))
        zeros = {"Bx": n_xa, "Bu": m, "Bv": m, "Bs": 2}
        given = {"Bx": Bx, "Bu": Bu, "Bv": Bv, "Bs": Bs}
        blocks_b.append(
            (np.asarray(lo, float), np.asarray(hi, float))
            + tuple(np.zeros((k, zeros[b])) if given[b] is None else given[b] for b in zeros)
        )

    if limits.du_limit_V is not None:
        D = np.zeros((n_U, n_z))
        D[:, :n_U] = np.eye(n_U) - np.eye(n_U, k=-m)
        Bu = np.zeros((n_U, m))
        Bu[:m] = np.eye(m)  # u_0 - u_prev
        du = np.full(n_U, limits.du_limit_V)
        add(D, D, -du, du, Bu=Bu)
    if limits.stage_limit_mm is not None:
        # stage j after step i: x_j + Ts k_j sum_(l <= i) v_j,l (v: drive voltages); the
        # command in flight (one tick of delay) moves the stages first
        k_gain = np.asarray(limits.servo_gain_mm_s_per_V, float)
        cumulative = np.tril(np.ones((Hp, Hp)))
        A_pair = []
        for swapped in (False, True):
            drive_of = np.eye(m)[::-1] if swapped else np.eye(m)  # drive j gets u_(drive_of j)
            S = np.zeros((2 * Hp, n_z))
            S[:, :n_U] = Ts * np.kron(cumulative, k_gain[:, None] * drive_of)
            A_pair.append(S)
        lim = np.full(2 * Hp, limits.stage_limit_mm)
        Bs = -np.kron(np.ones((Hp, 1)), np.eye(2))
        Bv = -np.kron(np.ones((Hp, 1)), Ts * np.diag(k_gain))
        add(A_pair[0], A_pair[1], -lim, lim, Bv=Bv, Bs=Bs, holds_zero=True)
    if limits.pressure_limit_cmH2O is not None:
        # P1, P2 of each predicted step: M [dP; Pavg], M = [[1/2, 1], [-1/2, 1]]
        M = np.kron(np.eye(Hp), np.array([[0.5, 1.0], [-0.5, 1.0]]))
        free = M @ on_xa(g.Kca, design.Kd)  # the predictions' part from x~a
        forced = M @ g.Kcab
        lim = np.full(2 * Hp, limits.pressure_limit_cmH2O)
        A_up = np.hstack([forced, -np.ones((2 * Hp, 1))])  # P - s <= lim - free
        A_lo = np.hstack([forced, np.ones((2 * Hp, 1))])  # P + s >= -lim - free
        add(A_up, A_up, np.full(2 * Hp, -INF), lim, Bx=-free)
        add(A_lo, A_lo, -lim, np.full(2 * Hp, INF), Bx=-free)
    if blocks_A:
        A_off = np.vstack([a for a, _ in blocks_A])
        A_on = np.vstack([a for _, a in blocks_A])
        lo, hi, Bx, Bu, Bv, Bs = (np.concatenate(parts) for parts in zip(*blocks_b, strict=True))
    else:
        A_off = A_on = np.zeros((0, n_z))
        lo = hi = np.zeros(0)
        Bx, Bu, Bv, Bs = np.zeros((0, n_xa)), np.zeros((0, m)), np.zeros((0, m)), np.zeros((0, 2))
    return ConstrainedQP(
        P=P,
        q0=q0,
        qy=qy,
        qx=qx,
        A_valve=(A_off, A_on),
        lower0=np.concatenate([*lower, lo]),
        upper0=np.concatenate([*upper, hi]),
        Bx=Bx,
        Bu=Bu,
        Bv=Bv,
        Bs=Bs,
        n_U=n_U,
        holds_zero=np.concatenate(holds) if holds else np.zeros(0, bool),
    )


class ConstrainedMPC(OffsetFreeMPC):
    """Per-tick constrained MPC (module docstring) with the offset-free estimator.

    The interface of ``OffsetFreeMPC`` (its ``step``, with the QP's move in place of the
    explicit law) plus ``observe_stages(x1_mm, x2_mm, valve_on)``, which the control loop calls
    before each ``step`` with the tick's encoder positions and valve. ``step`` raises
    ``RigFault`` when the solver fails or overruns ``limits.time_budget_s``.
    ``last_solve`` holds (solve time s, iterations, exit flag) of the last QP.
    """

    def __init__(
        self,
        design: OffsetFreeDesign,
        limits: Limits,
        command_delay_ticks: int = 0,
        solver_settings: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(design, limits.u_limit_V, command_delay_ticks)
        self.limits = limits
        self.qp = build_qp(design, limits)
        self._valve_on = False
        self._x_stage = np.zeros(2)
        self._no_flight = np.zeros(design.model.m)
        self._solver = daqp.Model()
        lower, upper = self.qp.bounds(self._x, self._u_prev, self._u_prev, self._x_stage)
        self._solver.settings = {
            "primal_tol": 1e-9,
            "iter_limit": 1000,
            **({"time_limit": limits.time_budget_s} if limits.time_budget_s else {}),
            **(solver_settings or {}),
        }
        flag, _ = self._solver.setup(
            self.qp.P, self.qp.q0, self.qp.A_valve[0], upper, lower, np.zeros(len(upper), np.int32)
        )
        if flag < 0:
            raise InputError(
                f"constrained MPC: the QP solver refused the problem (exit flag {flag})"
            )
        self.last_solve: tuple[float, int, int] = (0.0, 0, 0)

    def observe_stages(self, x1_mm: float, x2_mm: float, valve_on: bool) -> None:
        """This tick's stage positions (mm) and valve state, for the stage constraints."""
        self._x_stage[0], self._x_stage[1] = x1_mm, x2_mm
        if bool(valve_on) != self._valve_on:
            self._valve_on = bool(valve_on)
            self._solver.update(A=self.qp.A_valve[int(self._valve_on)])

    def _move(self, Yd: np.ndarray, xa: np.ndarray) -> np.ndarray:
        """The QP's first move (V) within the limits. Raises ``RigFault`` when the solver fails
        or overruns ``limits.time_budget_s``."""
        u_prev = self._u_prev
        if self.command_delay_ticks:  # the last command moves the stages over the next tick
            v_flight = u_prev[::-1] if self._valve_on else u_prev
        else:
            v_flight = self._no_flight
        lower, upper = self.qp.bounds(xa, u_prev, v_flight, self._x_stage)
        self._solver.update(f=self.qp.linear_cost(Yd, xa), bupper=upper, blower=lower)
        start = time.perf_counter()
        z, _, flag, info = self._solver.solve()
        elapsed = time.perf_counter() - start
        self.last_solve = (elapsed, int(info["iterations"]), int(flag))
        if flag < 0:
            raise RigFault(
                f"controller: the QP solver failed (DAQP exit flag {flag}"
                f"{', time limit' if flag == -4 else ''}) after {info['iterations']} iterations"
            )
        budget = self.limits.time_budget_s
        if budget is not None and elapsed > budget:
            raise RigFault(
                f"controller: the QP took {elapsed * 1e6:.0f} us, over its time budget of "
                f"{budget * 1e6:.0f} us"
            )
        return z[: u_prev.size]


__all__ = ["INF", "ConstrainedMPC", "ConstrainedQP", "Limits", "build_qp"]
