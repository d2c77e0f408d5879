"""The constrained MPC's QP: DAQP against OSQP and PIQP on the same problems.

The QP of ``control.constrained.build_qp`` for the authors' model at 160 Hz (offset-free
design, the authors' weights), default limits plus a rate bound of 0.5 V per tick, at
Hp = 5 and Hp = 20. Two sets of problems:

- ``random``: N random states (estimate, disturbance, references, last command, stage
  positions within 29 mm, valve), many with active bounds, of which the feasible ones are
  kept (a stage moving out fast next to its limit cannot stop within a rate bound); each
  solver gets them in turn (warm starts help little). Agreement: the largest difference of
  each solver's moves from the reference (``exact_solution``: the KKT system on the active
  set of PIQP's solution at eps 1e-11, solved directly and verified: a KKT certificate, so
  where PIQP's active set does not verify, DAQP's may be certified instead, and the count is
  printed), and the largest violation of a hard bound (drive, rate, stage).
- ``closed loop``: the controller on the model itself, tracking dP = 3 sin(2 pi 0.5 t),
  Pavg = 3 + 2 sin(2 pi 0.2 t) beside a stage drifting to its limit: the per-tick solve
  time, warm-started, as in a run.

Times are the solver call alone (update + solve) and, for DAQP, the whole
``ConstrainedMPC.step``; us, median / p99. OSQP and PIQP come with ``pip install
elps[bench]``.

    python benchmarks/bench_qp.py [--states 10000] [--ticks 5000]
"""

from __future__ import annotations

import argparse
import time

import daqp
import numpy as np
import osqp
import piqp
import scipy.sparse as sp

from elps.acquisition.control.constrained import INF, ConstrainedMPC, Limits, build_qp
from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.control.mpc import AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN, authors_weights
from elps.acquisition.control.offset_free import design_offset_free

LOOP_RATE_HZ = 160.0
LIMITS = Limits(du_limit_V=0.5)


def _inf(b):
    """DAQP's +-1e30 as the +-inf of OSQP and PIQP."""
    return np.where(b >= INF, np.inf, np.where(b <= -INF, -np.inf, b))


class Daqp:
    name = "DAQP"

    def __init__(self, qp, lower, upper):
        self.A_valve = qp.A_valve
        self.m = daqp.Model()
        self.m.settings = {"primal_tol": 1e-9}
        self.m.setup(qp.P, qp.q0, qp.A_valve[0], upper, lower, np.zeros(len(upper), np.int32))

    def solve(self, q, lower, upper, valve=None):
        if valve is not None:
            self.m.update(A=self.A_valve[int(valve)])
        self.m.update(f=q, bupper=upper, blower=lower)
        z, _, flag, _ = self.m.solve()
        return z, flag > 0


class Osqp:
    name = "OSQP"

    def __init__(self, qp, lower, upper):
        n_z = qp.P.shape[0]
        full = [np.vstack([np.eye(n_z), A]) for A in qp.A_valve]
        # one sparsity pattern for both valve states, so that a toggle only updates values
        pattern = sp.csc_matrix(((full[0] != 0) | (full[1] != 0)).astype(float))
        pattern.sort_indices()
        cols = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
        self.values = [A[pattern.indices, cols] for A in full]
        A = sp.csc_matrix((self.values[0], pattern.indices, pattern.indptr), shape=pattern.shape)
        self.s = osqp.OSQP()
        self.s.setup(
            P=sp.csc_matrix(np.triu(qp.P)), q=qp.q0, A=A, l=_inf(lower), u=_inf(upper),
            eps_abs=1e-6, eps_rel=1e-6, polishing=True, verbose=False,
        )  # fmt: skip

    def solve(self, q, lower, upper, valve=None):
        if valve is not None:
            self.s.update(Ax=self.values[int(valve)])
        self.s.update(q=q, l=_inf(lower), u=_inf(upper))
        res = self.s.solve()
        return res.x, res.info.status_val == 1


class Piqp:
    name = "PIQP"

    def __init__(self, qp, lower, upper, eps=1e-8):
        n_z = qp.P.shape[0]
        self.n_z = n_z
        self.A_valve = [np.asfortranarray(A) for A in qp.A_valve]
        self.s = piqp.DenseSolver()
        self.s.settings.eps_abs = self.s.settings.eps_rel = eps
        self.s.settings.verbose = False
        lo, hi = self._split(lower, upper)
        self.s.setup(qp.P, qp.q0, None, None, np.asfortranarray(qp.A_valve[0]), *lo, *hi)

    def _split(self, lower, upper):
        n = self.n_z
        return (_inf(lower[n:]),), (_inf(upper[n:]), _inf(lower[:n]), _inf(upper[:n]))

    def solve(self, q, lower, upper, valve=None):
        if valve is not None:
            self.s.update(G=self.A_valve[int(valve)])
        (h_l,), (h_u, x_l, x_u) = self._split(lower, upper)
        self.s.update(c=q, h_l=h_l, h_u=h_u, x_l=x_l, x_u=x_u)
        status = self.s.solve()
        return self.s.result.x.copy(), status == piqp.PIQP_SOLVED


def random_problems(qp, design, n, rng):
    """N random (q, lower, upper, valve) of the QP (module docstring)."""
    model = design.model
    out = []
    for _ in range(n):
        r = np.column_stack([rng.uniform(-10, 10, design.Hp), rng.uniform(0, 20, design.Hp)])
        d = rng.normal(0, 0.05, model.m)
        x_s, _ = design.steady_state(r[0], d)
        xa = np.concatenate([x_s + rng.normal(0, 0.2, model.n) * np.abs(x_s).max(), d])
        u_prev = rng.uniform(-10, 10, model.m)
        x_stage = rng.uniform(-29, 29, 2)
        lower, upper = qp.bounds(xa, u_prev, np.zeros(model.m), x_stage)
        out.append((qp.linear_cost(r.ravel(), xa), lower, upper, bool(rng.integers(2))))
    return out


def violation(qp, z, lower, upper, valve):
    """Largest violation of the hard constraints (drive bounds, rates, stages), V or mm."""
    n_z = qp.P.shape[0]
    Az = qp.A_valve[int(valve)] @ z
    rows = np.concatenate([z, Az])
    soft = np.zeros(len(rows), bool)
    soft[-4 * (qp.n_U // 2) :] = True  # the two pressure blocks (2 Hp rows each)
    soft[n_z - 1] = True  # the slack
    over = np.maximum(rows - upper, lower - rows)
    return float(np.max(np.where(soft, 0.0, over)))


def exact_solution(qp, q, z, lower, upper, valve):
    """The exact optimum, for linear cost ``q``, on the active set of ``z`` (a converged
    solver's solution): the KKT
    system of the constraints within 1e-6 of a bound solved directly, or None when its
    solution is not feasible or a multiplier has the wrong sign (an active set misread).

    The cost is flat along some moves (R = I beside output errors weighed by tens of cmH2O per
    V): an interior-point solution at eps 1e-11 can still be 1e-3 V away, so the reference
    is this exact solve, not the solver's own answer."""
    n_z = qp.P.shape[0]
    M = np.vstack([np.eye(n_z), qp.A_valve[int(valve)]])
    rows = M @ z
    at_upper = (upper < INF) & (np.abs(rows - upper) < 1e-6)
    at_lower = (lower > -INF) & (np.abs(rows - lower) < 1e-6) & ~at_upper
    active = at_upper | at_lower
    Ma = M[active]
    bound = np.where(at_upper, upper, lower)[active]
    k = Ma.shape[0]
    kkt = np.block([[qp.P, Ma.T], [Ma, np.zeros((k, k))]])
    try:
        sol = np.linalg.solve(kkt, np.concatenate([-q, bound]))
    except np.linalg.LinAlgError:
        return None
    z_exact, lam = sol[:n_z], sol[n_z:]
    sign = np.where(at_upper[active], 1.0, -1.0)  # lam >= 0 on an upper bound, <= 0 on a lower
    full = M @ z_exact
    feasible = np.all(full <= upper + 1e-9) and np.all(full >= lower - 1e-9)
    return z_exact if feasible and np.all(sign * lam >= -1e-9) else None


def compare_random(Hp, n_states, rng):
    Q, R = authors_weights(Hp)
    model = load_model(reference_model_path()).resample(1 / LOOP_RATE_HZ)
    design = design_offset_free(model, Hp, Q, R, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN)
    qp = build_qp(design, LIMITS)
    problems, ref = [], []
    _, lower0, upper0, _ = random_problems(qp, design, 1, rng)[0]
    reference = Piqp(qp, lower0, upper0, eps=1e-11)
    second = Daqp(qp, lower0, upper0)
    drawn = from_second = 0
    while len(problems) < n_states:  # keep the feasible ones (module docstring)
        problem = random_problems(qp, design, 1, rng)[0]
        drawn += 1
        z, ok = reference.solve(*problem)
        if not ok:
            continue
        exact = exact_solution(qp, problem[0], z, *problem[1:])
        if exact is None:  # PIQP's active set misread: certify DAQP's instead
            exact = exact_solution(qp, problem[0], second.solve(*problem)[0], *problem[1:])
            from_second += exact is not None
        if exact is not None:
            problems.append(problem)
            ref.append(exact)
    print(
        f"Hp = {Hp}: {n_states} feasible of {drawn} random states; reference from PIQP's "
        f"active set, from DAQP's where PIQP's did not verify: {from_second}",
        flush=True,
    )
    rows = []
    for cls in (Daqp, Osqp, Piqp):
        solver = cls(qp, lower0, upper0)
        times, diffs, worst, fails, valve = [], [], 0.0, 0, False
        for (q, lo, hi, v), z_ref in zip(problems, ref, strict=True):
            toggle, valve = (v if v != valve else None), v
            t0 = time.perf_counter()
            z, ok = solver.solve(q, lo, hi, toggle)
            times.append(time.perf_counter() - t0)
            fails += not ok
            diffs.append(np.abs(z[: qp.n_U] - z_ref[: qp.n_U]).max())
            worst = max(worst, violation(qp, z, lo, hi, v))
        us = np.array(times) * 1e6
        rows.append((Hp, cls.name, np.median(us), np.percentile(us, 99), max(diffs), worst, fails))
    return rows


def closed_loop(Hp, n_ticks):
    """Per-tick DAQP solve and step times (us) of the controller on the model."""
    Q, R = authors_weights(Hp)
    model = load_model(reference_model_path()).resample(1 / LOOP_RATE_HZ)
    design = design_offset_free(model, Hp, Q, R, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN)
    ctrl = ConstrainedMPC(design, LIMITS)
    t = np.arange(n_ticks + Hp + 1) / LOOP_RATE_HZ
    refs = np.column_stack([3 * np.sin(2 * np.pi * 0.5 * t), 3 + 2 * np.sin(2 * np.pi * 0.2 * t)])
    x = np.zeros(model.n)
    ctrl.initialize(model.C @ x)
    solve_us, step_us, u_max = np.empty(n_ticks), np.empty(n_ticks), 0.0
    for k in range(n_ticks):
        ctrl.observe_stages(28.0 + k / n_ticks, -20.0, False)
        start = time.perf_counter()
        u = ctrl.step(model.C @ x, refs[k + 1 : k + 1 + Hp])
        step_us[k] = (time.perf_counter() - start) * 1e6
        solve_us[k] = ctrl.last_solve[0] * 1e6
        u_max = max(u_max, float(np.abs(u).max()))
        x = model.G @ x + model.H @ u
    return solve_us, step_us, u_max


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=10_000)
    parser.add_argument("--ticks", type=int, default=5_000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"random states: {args.states} per horizon; reference: exact_solution")
    print("| Hp | solver | median us | p99 us | max abs diff from reference (V) | "
          "worst hard-bound violation | failures |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for Hp in (5, 20):
        for row in compare_random(Hp, args.states, rng):
            print("| {} | {} | {:.1f} | {:.1f} | {:.2e} | {:.2e} | {} |".format(*row), flush=True)
    print()
    print(f"closed loop on the model, {args.ticks} ticks, DAQP warm-started")
    print("| Hp | solve median us | solve p99 us | step median us | step p99 us | max abs u (V) |")
    print("|---|---|---|---|---|---|")
    for Hp in (5, 20):
        solve_us, step_us, u_max = closed_loop(Hp, args.ticks)
        print(
            f"| {Hp} | {np.median(solve_us):.1f} | {np.percentile(solve_us, 99):.1f} | "
            f"{np.median(step_us):.1f} | {np.percentile(step_us, 99):.1f} | {u_max:.3f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
