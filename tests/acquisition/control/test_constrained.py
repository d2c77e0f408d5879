"""Specifications of the constrained MPC (control.constrained)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from conftest import small_protocol

import elps
from elps.acquisition.control.constrained import ConstrainedMPC, Limits, build_qp
from elps.acquisition.control.model import StateSpaceModel, load_model, reference_model_path
from elps.acquisition.control.mpc import AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN, authors_weights
from elps.acquisition.control.offset_free import OffsetFreeMPC, design_offset_free
from elps.acquisition.session import acquire
from elps.errors import InputError, RigFault

LOOP_TS_S = 1 / 160
NO_LIMITS = {"stage_limit_mm": None, "pressure_limit_cmH2O": None}


@pytest.fixture(scope="module")
def loop_model() -> StateSpaceModel:
    return load_model(reference_model_path()).resample(LOOP_TS_S)


def offset_free_design(model, Hp=5):
    Q, R = authors_weights(Hp)
    return design_offset_free(model, Hp, Q, R, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN)


def box_qp_by_enumeration(P, q, lower, upper):
    """min z'Pz/2 + q'z on lower <= z <= upper, by trying every active set: each variable at
    its lower bound, its upper bound or free; the optimum is the best feasible candidate."""
    best, best_cost = None, np.inf
    for pattern in itertools.product((-1, 0, 1), repeat=len(q)):
        fixed = np.array(pattern) != 0
        z = np.where(np.array(pattern) < 0, lower, upper).astype(float)
        free = ~fixed
        if free.any():
            rhs = -q[free] - P[np.ix_(free, fixed)] @ z[fixed]
            z[free] = np.linalg.solve(P[np.ix_(free, free)], rhs)
        if np.all(z >= lower - 1e-12) and np.all(z <= upper + 1e-12):
            cost = 0.5 * z @ P @ z + q @ z
            if cost < best_cost:
                best, best_cost = z, cost
    return best


def test_without_active_limits_it_is_the_offset_free_law(loop_model):
    design = offset_free_design(loop_model)
    free, constrained = OffsetFreeMPC(design), ConstrainedMPC(design, Limits())
    t = np.arange(1000) * LOOP_TS_S
    refs = np.column_stack([np.sin(2 * np.pi * 0.5 * t), 3 + 0.5 * np.cos(2 * np.pi * 0.2 * t)])
    x = np.zeros(loop_model.n)
    for ctrl in (free, constrained):
        ctrl.initialize(loop_model.C @ x)
    for k in range(len(t) - 6):
        y = loop_model.C @ x
        u = constrained.step(y, refs[k + 1 : k + 6])
        np.testing.assert_allclose(u, free.step(y, refs[k + 1 : k + 6]), atol=1e-9)
        x = loop_model.G @ x + loop_model.H @ u


def test_input_bounds_give_the_qp_optimum_not_the_clipped_law(loop_model):
    """Hp = 2, bounds only: a 4-variable box QP whose optimum the enumeration of active sets
    gives. A reference out of reach (dP -30, Pavg 60 cmH2O): the law clipped at +-1 V is not
    that optimum (u1 -0.254 V clipped against -0.339 V optimal)."""
    design = offset_free_design(loop_model, Hp=2)
    limits = Limits(u_limit_V=1.0, **NO_LIMITS)
    ctrl = ConstrainedMPC(design, limits)
    ctrl.initialize(np.zeros(2))
    Yd = np.tile([-30.0, 60.0], (2, 1))
    xa = ctrl.x_hat
    u = ctrl.step(np.zeros(2), Yd)
    qp = build_qp(design, limits)
    P, q = qp.P[:4, :4], qp.linear_cost(Yd.ravel(), xa)[:4]
    expected = box_qp_by_enumeration(P, q, np.full(4, -1.0), np.full(4, 1.0))
    np.testing.assert_allclose(u, expected[:2], atol=1e-9)
    clipped = np.clip(design.Fy @ Yd.ravel() - design.Fx @ xa, -1, 1)
    assert np.abs(clipped - expected[:2]).max() > 0.05
    assert np.all(np.abs(u) <= 1.0)


@pytest.mark.parametrize(("valve_on", "drive_of_stage_1"), [(False, 0), (True, 1)])
def test_a_stage_stops_at_its_limit_whichever_input_drives_it(
    loop_model, valve_on, drive_of_stage_1
):
    """Stage 1 at 28.9 mm, limit 29 mm, 20 mm/s per V: a reference that pushes hard may move
    it by at most 0.1 mm in the tick, i.e. 0.8 V on the drive that feeds stage 1 (u1, or u2
    while the valve is on)."""
    ctrl = ConstrainedMPC(offset_free_design(loop_model), Limits(pressure_limit_cmH2O=None))
    ctrl.initialize(np.zeros(2))
    ctrl.observe_stages(28.9, 0.0, valve_on)
    sign = 1 if drive_of_stage_1 == 0 else -1  # u1 > 0 pushes dP up; u2 > 0 pushes it down
    u = ctrl.step(np.zeros(2), np.tile([sign * 20.0, 10.0], (5, 1)))
    drive_1 = u[drive_of_stage_1]
    assert 28.9 + LOOP_TS_S * 20.0 * drive_1 <= 29.0 + 1e-9
    assert drive_1 == pytest.approx(0.8, abs=1e-6)


def test_rate_bounds_hold(loop_model):
    ctrl = ConstrainedMPC(offset_free_design(loop_model), Limits(du_limit_V=0.05, **NO_LIMITS))
    ctrl.initialize(np.zeros(2))
    u_prev = np.zeros(2)
    for _ in range(20):
        u = ctrl.step(np.zeros(2), np.tile([5.0, 3.0], (5, 1)))
        assert np.all(np.abs(u - u_prev) <= 0.05 + 1e-9)
        u_prev = u
    assert np.abs(u).max() == pytest.approx(1.0, abs=1e-6)  # 20 ticks of 0.05 V


def test_the_soft_pressure_limit_keeps_the_problem_feasible(loop_model):
    """A 0.5 cmH2O pressure bound with Pavg = 3 asked: no input meets it within the horizon,
    the slack takes the rest, and the solver still answers."""
    ctrl = ConstrainedMPC(offset_free_design(loop_model), Limits(pressure_limit_cmH2O=0.5))
    ctrl.initialize(np.array([0.0, 3.0]))
    u = ctrl.step(np.array([0.0, 3.0]), np.tile([0.0, 3.0], (5, 1)))
    assert ctrl.last_solve[2] > 0 and np.all(np.isfinite(u))


def test_a_stage_past_its_limit_may_stop_but_not_go_further(loop_model):
    """Stage 1 at 35 mm, limit 29: the problem stays feasible; the drive that feeds stage 1
    may pull it back or hold it, never push it further out."""
    ctrl = ConstrainedMPC(offset_free_design(loop_model), Limits(pressure_limit_cmH2O=None))
    ctrl.initialize(np.zeros(2))
    ctrl.observe_stages(35.0, 0.0, False)
    u = ctrl.step(np.zeros(2), np.tile([20.0, 10.0], (5, 1)))
    assert ctrl.last_solve[2] > 0 and u[0] <= 1e-9


def test_an_infeasible_problem_raises_a_rig_fault_with_the_reason(loop_model):
    """A stage rushing at its limit under a rate bound cannot stop in time: 1 V (0.125 mm per
    tick) at 0.01 mm from the limit, and the drive may drop by only 0.05 V a tick."""
    limits = Limits(du_limit_V=0.05, pressure_limit_cmH2O=None)
    ctrl = ConstrainedMPC(offset_free_design(loop_model), limits)
    ctrl.initialize(np.zeros(2))
    for _ in range(20):  # ramp u1 up to 1 V at the rate bound
        u = ctrl.step(np.zeros(2), np.tile([20.0, 0.0], (5, 1)))
    assert u[0] == pytest.approx(1.0, abs=1e-6)
    ctrl.observe_stages(28.99, 0.0, False)
    with pytest.raises(RigFault, match="controller: the QP solver failed"):
        ctrl.step(np.zeros(2), np.tile([20.0, 0.0], (5, 1)))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"u_limit_V": 0.0}, "u_limit_V: expected a positive bound"),
        ({"du_limit_V": -1.0}, "du_limit_V: expected a positive bound"),
        ({"stage_limit_mm": float("nan")}, "stage_limit_mm: expected a positive bound"),
        ({"time_budget_s": 0.0}, "time_budget_s: expected a positive time"),
        ({"servo_gain_mm_s_per_V": (20.0, 0.0)}, "servo_gain_mm_s_per_V: expected two"),
        ({"slack_weights": (0.0, 1.0)}, "slack_weights: expected rho > 0"),
    ],
)
def test_bad_limits_are_refused(kwargs, message):
    with pytest.raises(InputError, match=message):
        Limits(**kwargs)


def test_on_the_sim_the_constrained_kind_runs_and_is_recorded(write_protocol, tmp_path):
    path = write_protocol(small_protocol(controller={"kind": "constrained", "du_limit_V": 0.5}))
    run = acquire(path, tmp_path / "run", progress=False)
    assert run.outcome.status == "completed"
    meta = json.loads((run.run_dir / "metadata.json").read_text())
    assert meta["controller"]["kind"] == "constrained"
    assert meta["controller"]["limits"]["du_limit_V"] == 0.5
    assert meta["controller"]["limits"]["time_budget_s"] is None  # 'auto' on the sim


def test_a_solve_over_its_time_budget_stops_the_run_safely(write_protocol, tmp_path):
    controller = {"kind": "constrained", "qp_time_budget_s": 1e-9}
    run = acquire(write_protocol(small_protocol(controller=controller)), tmp_path / "run",
                  progress=False)  # fmt: skip
    assert run.outcome.status == "aborted"
    assert "over its time budget of 0 us" in run.outcome.reason
    kinds = [json.loads(line)["kind"] for line in (run.run_dir / "events.jsonl").open()]
    assert "fault" in kinds and kinds[-1] == "safe_state"


def test_on_the_sim_the_stages_stop_at_their_limit(write_protocol, tmp_path):
    """dP 3 cmH2O for 15 s with the valve rule off (toggle at 100 mm): the flow drives stage 1
    about 1.8 mm/s outwards. Offset-free, it passes 20 mm; constrained with stage_limit_mm 10
    it stops there (the flow then stops too) and the run still completes. The command delay
    of the link backends is applied, so the stage prediction must count the command in flight."""
    stage = {"name": "flow", "duration_s": 15, "dP": 3, "Pavg": 3}
    x_max = {}
    for kind in ("offset_free", "constrained"):
        controller = {"kind": kind, "stage_limit_mm": 10.0}
        data = small_protocol(stage, controller=controller, rig={"valve_toggle_mm": 100.0})
        run = acquire(
            write_protocol(data, f"{kind}.yaml"),
            tmp_path / kind,
            command_delay_ticks=1,
            progress=False,
        )
        assert run.outcome.status == "completed"
        ds = elps.open_run(run.run_dir)
        assert ds.valve.values.max() == 0
        x_max[kind] = float(np.abs(np.column_stack([ds.x1.values, ds.x2.values])).max())
    assert x_max["offset_free"] > 20.0
    # within 10 um: the stage model leaves out the servo lag (0.8 ms) and the encoder's 0.5 um
    assert 9.5 < x_max["constrained"] <= 10.01
