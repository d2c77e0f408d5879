"""Specifications of the offset-free MPC (control.offset_free) and the choice of control law
(controller.kind)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import small_protocol

import elps
from elps.acquisition.config import ControllerConfig
from elps.acquisition.control.constrained import ConstrainedMPC, Limits
from elps.acquisition.control.delay import DelayCompensatedMPC
from elps.acquisition.control.model import (
    StateSpaceModel,
    load_model,
    reference_model_path,
    save_model,
)
from elps.acquisition.control.mpc import (
    AUTHORS_KALMAN_QN,
    AUTHORS_KALMAN_RN,
    MovingAverage,
    MPCController,
    authors_weights,
    design_authors,
)
from elps.acquisition.control.offset_free import (
    DEFAULT_FILTER_SAMPLES,
    OffsetFreeMPC,
    design_offset_free,
)
from elps.acquisition.protocol import ProtocolError, parse_protocol, sample_protocol_path
from elps.acquisition.session import SerialOptions, acquire
from elps.errors import InputError

LOOP_TS_S = 1 / 160
HP = 5


@pytest.fixture(scope="module")
def loop_model() -> StateSpaceModel:
    return load_model(reference_model_path()).resample(LOOP_TS_S)


def authors_offset_free(model: StateSpaceModel, **kwargs):
    Q, R = authors_weights(HP)
    return design_offset_free(model, HP, Q, R, AUTHORS_KALMAN_QN, AUTHORS_KALMAN_RN, **kwargs)


def tiny_model(G=(0.5, 0.8)) -> StateSpaceModel:
    """2 states, inputs and outputs, C = I, H = [[1, 1], [0, 1]]."""
    return StateSpaceModel(G=np.diag(G), H=[[1.0, 1.0], [0.0, 1.0]], C=np.eye(2), Ts=0.1)


def closed_loop(model, controller, r, input_offset_V, n_ticks, delay_ticks=0):
    """Outputs (n_ticks, p) of ``controller`` on ``model`` with ``input_offset_V`` added to
    each drive (unknown to the controller) and commands applied ``delay_ticks`` late."""
    x = np.zeros(model.n)
    pending = [np.zeros(model.m)] * delay_ticks
    controller.initialize(model.C @ x)
    ys = np.empty((n_ticks, model.p))
    for k in range(n_ticks):
        ys[k] = model.C @ x
        pending.append(controller.step(ys[k], np.tile(r, (HP, 1))))
        x = model.G @ x + model.H @ (pending.pop(0) + input_offset_V)
    return ys


# --- design: hand-derived targets and law -------------------------------------------------


def test_steady_state_target_is_hand_derived_on_tiny_model():
    """(I - G) x = H (u + d), x = r: u_s = H^-1 (I - G) r - d = [0.1, 0.4] - d."""
    design = authors_offset_free(tiny_model())
    x_s, u_s = design.steady_state([1.0, 2.0], [0.1, -0.2])
    np.testing.assert_allclose(x_s, [1.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(u_s, [0.0, 0.6], atol=1e-12)


def test_the_law_at_the_target_applies_the_target_input(loop_model):
    """At (x~, d~) = (x_s, d) with a constant reference the cost is zero at U = Us, so the
    first move is u_s exactly: the law has no offset of its own."""
    design = authors_offset_free(loop_model)
    r, d = np.array([1.0, 3.0]), np.array([0.03, -0.02])
    x_s, u_s = design.steady_state(r, d)
    u = design.Fy @ np.tile(r, HP) - design.Fx @ np.concatenate([x_s, d])
    np.testing.assert_allclose(u, u_s, atol=1e-12)
    # and x_s is a steady state of the model under u_s + d with outputs r
    m = loop_model
    np.testing.assert_allclose(m.G @ x_s + m.H @ (u_s + d), x_s, atol=1e-9)
    np.testing.assert_allclose(m.C @ x_s, r, atol=1e-9)


def test_without_mismatch_the_observer_keeps_the_disturbance_at_zero(loop_model):
    ctrl = OffsetFreeMPC(authors_offset_free(loop_model))
    ys = closed_loop(loop_model, ctrl, np.array([1.0, 3.0]), np.zeros(2), 800)
    np.testing.assert_allclose(ctrl.d_hat, 0.0, atol=1e-9)
    np.testing.assert_allclose(ys[-1], [1.0, 3.0], atol=1e-6)


# --- the LinearMPC.jl-style case: an unmodelled constant input offset -----------------------


@pytest.mark.parametrize("delay_ticks", [0, 1])
def test_unmodelled_input_offset_paper_law_misses_offset_free_holds(loop_model, delay_ticks):
    """The plant is the model plus a constant offset on each drive (-0.03, +0.02 V). After
    10 s at a constant reference the paper's law is off by more than 0.05 cmH2O, the
    offset-free law within 1e-3 cmH2O and its disturbance estimate is the offset."""
    r, offset = np.array([1.0, 3.0]), np.array([-0.03, 0.02])
    gains, L = design_authors(loop_model, HP)
    paper = MPCController(gains, L)
    offset_free = OffsetFreeMPC(authors_offset_free(loop_model), command_delay_ticks=delay_ticks)
    if delay_ticks:
        paper = DelayCompensatedMPC(paper)
    n = int(10 / LOOP_TS_S)
    paper_error = np.abs(closed_loop(loop_model, paper, r, offset, n, delay_ticks)[-1] - r)
    of_error = np.abs(closed_loop(loop_model, offset_free, r, offset, n, delay_ticks)[-1] - r)
    assert paper_error.max() > 0.05
    assert of_error.max() < 1e-3
    np.testing.assert_allclose(offset_free.d_hat, offset, atol=1e-4)


# --- the loop's moving average in the observer's model -----------------------------------


def filtered_closed_loop(model, controller, refs, input_offset_V, filter_samples):
    """True outputs C x (n, p) and the controller's y_hat after each tick (n, p: its
    prediction of the next tick's outputs) on ``model`` with
    ``input_offset_V`` on each drive, the controller seeing the outputs through the loop's
    moving average of ``filter_samples`` ticks (primed with the first reading, as the loop
    does). ``refs`` (n + HP + 1, p)."""
    n = len(refs) - HP - 1
    x = np.zeros(model.n)
    ma = MovingAverage(filter_samples, model.p)
    ma.fill(model.C @ x)
    controller.initialize(model.C @ x)
    ys, y_hats = np.empty((n, model.p)), np.empty((n, model.p))
    for k in range(n):
        ys[k] = model.C @ x
        u = controller.step(ma(ys[k]), refs[k + 1 : k + 1 + HP])
        y_hats[k] = controller.y_hat
        x = model.G @ x + model.H @ (u + input_offset_V)
    return ys, y_hats


def test_the_observer_sees_through_the_loops_moving_average(loop_model):
    """The controller is given the loop's 7-tick average of the outputs, on a sine in dP with
    an unmodelled drive offset. Told of the filter, its estimate of the plant's own outputs
    (y_hat, one tick ahead) converges to them exactly (1e-6 cmH2O after 3 s) and the 2 Hz
    sine is tracked five times closer (0.02 against 0.23 cmH2O at most); the design without
    it is off by more than 1e-3 cmH2O."""
    t = np.arange(int(6 / LOOP_TS_S) + HP + 1) * LOOP_TS_S
    refs = np.column_stack([1 + np.sin(2 * np.pi * 2.0 * t), np.full_like(t, 3.0)])
    offset = np.array([0.02, -0.01])
    late = slice(int(3 / LOOP_TS_S), None)
    estimate_error, tracking_error = {}, {}
    for samples in (1, 7):
        ctrl = OffsetFreeMPC(authors_offset_free(loop_model, filter_samples=samples))
        ys, y_hats = filtered_closed_loop(loop_model, ctrl, refs, offset, 7)
        estimate_error[samples] = np.abs(y_hats[:-1] - ys[1:])[late].max()
        tracking_error[samples] = np.abs(ys - refs[: len(ys)])[late].max()
        if samples == 7:
            np.testing.assert_allclose(ctrl.d_hat, offset, atol=1e-6)
    assert estimate_error[7] < 1e-6 < 1e-3 < estimate_error[1]
    assert tracking_error[7] < tracking_error[1] / 5


def test_the_filter_states_enter_the_observer_only(loop_model):
    """Seven ticks of average on p = 2 outputs: 12 more observer states; the law has zero
    gain on them, the estimated outputs are C x~ + Cd d~ and the measured ones their mean."""
    plain = authors_offset_free(loop_model)
    design = authors_offset_free(loop_model, filter_samples=7)
    n, na = loop_model.n, plain.A.shape[0]
    assert design.A.shape == (na + 12, na + 12) and design.L.shape == (na + 12, 2)
    np.testing.assert_array_equal(design.Fx[:, :na], plain.Fx)
    np.testing.assert_array_equal(design.Fx[:, na:], 0.0)
    np.testing.assert_array_equal(design.Cy[:, :na], plain.Ca)
    np.testing.assert_allclose(design.Ca[:, :n], loop_model.C / 7, rtol=1e-15)
    assert np.all(np.abs(np.linalg.eigvals(design.A - design.L @ design.Ca)) < 1)
    assert design.to_dict()["filter_samples"] == 7


def test_with_the_filter_constrained_without_active_limits_is_the_offset_free_law(loop_model):
    design = authors_offset_free(loop_model, filter_samples=7)
    free, constrained = OffsetFreeMPC(design), ConstrainedMPC(design, Limits())
    t = np.arange(600) * LOOP_TS_S
    refs = np.column_stack([np.sin(2 * np.pi * 0.5 * t), 3 + 0.5 * np.cos(2 * np.pi * 0.2 * t)])
    offset = np.array([0.02, -0.01])
    ys_free, _ = filtered_closed_loop(loop_model, free, refs, offset, 7)
    ys_constrained, _ = filtered_closed_loop(loop_model, constrained, refs, offset, 7)
    np.testing.assert_allclose(ys_constrained, ys_free, atol=1e-9)


def test_output_disturbance_model_removes_an_output_offset():
    """A sensor offset (+0.1 cmH2O on dP) read by an output-disturbance design: the measured
    output reaches the reference (the true one is off by the offset, which no feedback sees)."""
    model = tiny_model()
    ctrl = OffsetFreeMPC(authors_offset_free(model, disturbance="output"))
    x = np.zeros(2)
    r, sensor_offset = np.array([1.0, 2.0]), np.array([0.1, 0.0])
    ctrl.initialize(model.C @ x + sensor_offset)
    for _ in range(400):
        y = model.C @ x + sensor_offset
        x = model.G @ x + model.H @ ctrl.step(y, np.tile(r, (HP, 1)))
    np.testing.assert_allclose(model.C @ x + sensor_offset, r, atol=1e-6)
    np.testing.assert_allclose(ctrl.d_hat, sensor_offset, atol=1e-6)


# --- refusals at design time ----------------------------------------------------------------


def test_output_disturbance_on_an_integrating_plant_is_refused():
    with pytest.raises(InputError, match=r"output: the augmented model is not detectable.*"
                       r"eigenvalue at 1"):  # fmt: skip
        authors_offset_free(tiny_model(G=(1.0, 0.5)), disturbance="output")


def test_input_disturbance_on_an_integrating_plant_is_accepted():
    """The syringes integrate: an input disturbance stays detectable there."""
    design = authors_offset_free(tiny_model(G=(1.0, 0.5)))
    assert np.all(np.abs(np.linalg.eigvals(design.A - design.L @ design.Ca)) < 1)


def test_input_disturbance_through_a_zero_at_one_is_refused():
    """Both inputs act alike (H's columns equal): the DC gain is singular."""
    model = StateSpaceModel(G=np.diag([0.5, 0.8]), H=[[1.0, 1.0], [1.0, 1.0]], C=np.eye(2))
    with pytest.raises(InputError, match=r"input: the augmented model is not detectable.*z = 1"):
        authors_offset_free(model)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"Qd": 0.0}, "Qd: expected a positive definite covariance"),
        ({"Qd": [1e-5, -1e-5]}, "Qd: expected a positive definite covariance"),
        ({"disturbance": "state"}, "disturbance: expected one of input, output"),
        ({"filter_samples": 0}, "filter_samples: expected at least 1 tick"),
        ({"filter_samples": 2.5}, "filter_samples: expected a whole number of ticks"),
    ],
)
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(InputError, match=message):
        authors_offset_free(tiny_model(), **kwargs)


def test_non_square_model_is_refused():
    model = StateSpaceModel(G=np.diag([0.5, 0.8]), H=[[1.0], [0.5]], C=np.eye(2))
    Q, R = [np.eye(2)] * HP, [np.eye(1)] * HP
    with pytest.raises(InputError, match="as many inputs as outputs"):
        design_offset_free(model, HP, Q, R, np.eye(1), np.eye(2))


# --- controller.kind in the protocol and on the simulated rig ------------------------------


def constant_stage_errors(run_dir):
    """Mean true dP error (cmH2O) and vessel flow (uL/min) from 2 s into the run."""
    ds = elps.open_run(run_dir)
    late = ds.time.values >= 2.0
    return (
        float((ds.true_dP - ds.dP_ref).values[late].mean()),
        float(ds.true_Q_vessel.values[late].mean()),
    )


def test_on_the_simulated_rig_the_constant_stage_bias_is_gone(write_protocol, tmp_path):
    """The authors' model on the simulated rig (the quickstart's constant stage, dP 0 and
    Pavg 3): the paper's law holds dP about 0.23 cmH2O low (a reverse flow); offset-free
    within 0.005 cmH2O and 0.5 uL/min from 2 s on."""
    stage = {"name": "constant", "duration_s": 5, "dP": 0, "Pavg": 3}
    errors = {}
    for kind in ("paper", "offset_free"):
        data = small_protocol(stage, controller={"model": "reference", "kind": kind})
        run = acquire(write_protocol(data, f"{kind}.yaml"), tmp_path / kind, progress=False)
        errors[kind] = constant_stage_errors(run.run_dir)
        meta = json.loads((run.run_dir / "metadata.json").read_text())
        assert meta["controller"]["kind"] == kind
    assert errors["paper"][0] < -0.15 and errors["paper"][1] < -5
    assert abs(errors["offset_free"][0]) < 0.005 and abs(errors["offset_free"][1]) < 0.5


def test_default_is_offset_free_on_the_authors_model(write_protocol, tmp_path):
    run = acquire(write_protocol(small_protocol()), tmp_path / "run", progress=False)
    meta = json.loads((run.run_dir / "metadata.json").read_text())
    assert meta["controller"]["kind"] == "offset_free"
    assert meta["controller"]["disturbance"] == "input"
    assert meta["model"]["order"] == 6  # the authors' model, not the rig's own (8 states)
    # 6 model states, 2 disturbances, 2 x 6 past outputs of the 7-tick moving average
    assert np.shape(meta["controller"]["L"]) == (20, 2)
    assert meta["controller"]["filter_samples"] == 7


def test_the_observer_models_the_protocols_moving_average(write_protocol, tmp_path):
    """controller.moving_average_samples: 3 gives 2 x 2 filter states (and the metadata
    says so); the default length is the design's default (gains files, C header)."""
    assert ControllerConfig().moving_average_samples == DEFAULT_FILTER_SAMPLES
    controller = {"kind": "constrained", "moving_average_samples": 3}
    run = acquire(write_protocol(small_protocol(controller=controller)), tmp_path / "run",
                  progress=False)  # fmt: skip
    meta = json.loads((run.run_dir / "metadata.json").read_text())["controller"]
    assert meta["filter_samples"] == 3 and np.shape(meta["L"]) == (12, 2)


@pytest.mark.slow
def test_on_a_stiffer_rig_offset_free_stays_five_times_better(write_protocol, tmp_path):
    """Issue 12's mismatch table, its hardest cell: side compliances halved (a plant faster
    than the authors' model). RMS of the true dP error after 1 s of a constant, a dP step
    and a Pavg sine: offset-free at least 5 times below the paper law (0.24 cmH2O, a bias);
    with the moving average left out of its observer it was 2.6 times (5.5 now)."""
    stages = [
        {"name": "constant", "duration_s": 6, "dP": 1, "Pavg": 3},
        {"name": "step", "duration_s": 6, "dP": {"type": "step", "before": 1, "after": 2,
         "at_s": 2}, "Pavg": 3},
        {"name": "sine", "duration_s": 6, "dP": 1, "Pavg": {"type": "sines", "offset": 3,
         "components": [{"amplitude": 1, "frequency_hz": 0.25}]}},
    ]  # fmt: skip
    rig = {"side_compliance_m3_per_Pa": [2.135e-12, 1.91e-12]}
    rms = {}
    for kind in ("paper", "offset_free"):
        data = small_protocol(*stages, rig=rig, controller={"model": "reference", "kind": kind})
        ds = elps.open_run(acquire(write_protocol(data, f"{kind}.yaml"), tmp_path / kind,
                                   progress=False).run_dir)  # fmt: skip
        err = (ds.true_dP - ds.dP_ref).values[ds.time.values > 1.0]
        rms[kind] = float(np.sqrt(np.mean(err**2)))
    assert rms["offset_free"] * 5 <= rms["paper"]


def test_delayed_offset_free_on_the_sim_holds_the_reference(write_protocol, tmp_path):
    stage = {"name": "constant", "duration_s": 5, "dP": 1, "Pavg": 3}
    path = write_protocol(small_protocol(stage, controller={"kind": "offset_free"}))
    run = acquire(path, tmp_path / "run", command_delay_ticks=1, progress=False)
    dP_error, _ = constant_stage_errors(run.run_dir)
    assert abs(dP_error) < 0.005


def test_unknown_kind_is_a_located_protocol_error():
    text = yaml.safe_dump(small_protocol(controller={"kind": "fancy"}), sort_keys=False)
    with pytest.raises(ProtocolError, match=r"line \d+: controller.kind: expected 'auto'"):
        parse_protocol(text, source="p.yaml")


def test_the_board_runs_only_the_paper_law(write_protocol, tmp_path):
    path = write_protocol(small_protocol(controller={"kind": "offset_free"}))
    with pytest.raises(InputError, match="controller.kind: 'offset_free': the uno32 backend"):
        acquire(
            path,
            tmp_path / "run",
            backend="uno32",
            serial_options=SerialOptions(port="/dev/null"),
            progress=False,
        )
    assert not (tmp_path / "run").exists()


def test_an_undetectable_design_is_refused_before_anything_moves(write_protocol, tmp_path):
    """An integrating plant model with an output disturbance: refused with the reason, and
    no run directory."""
    model = tiny_model(G=(1.0, 0.5))
    save_model(StateSpaceModel(model.G, model.H, model.C, Ts=LOOP_TS_S), tmp_path / "m.json")
    controller = {"model": "m.json", "kind": "offset_free", "disturbance": "output"}
    path = write_protocol(small_protocol(controller=controller))
    with pytest.raises(InputError, match="not detectable"):
        acquire(path, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fig4_triad", "fig5_invivo", "fig7_ramp", "validation"])
def test_shipped_protocols_tracked_within_0_03_with_the_authors_model(tmp_path, name):
    """Issue 12's acceptance: with the authors' model (the default) on the simulated rig, the
    RMS error of the true dP and Pavg is at most 0.03 cmH2O outside valve transients (0.5 s
    after each toggle) and after the first second."""
    data = yaml.safe_load(sample_protocol_path(name).read_text())
    data["camera"] = {"enabled": False}
    path = tmp_path / f"{name}.yaml"
    for csv in sample_protocol_path(name).parent.glob("*.csv"):
        (tmp_path / csv.name).write_bytes(csv.read_bytes())
    path.write_text(yaml.safe_dump(data))
    ds = elps.open_run(acquire(path, tmp_path / "run", progress=False).run_dir)
    assert json.loads(ds.attrs["metadata"])["controller"]["kind"] == "offset_free"
    quiet = ds.time.values > 1.0
    for k in np.flatnonzero(np.diff(ds.valve.values) != 0):
        quiet[k : k + 80] = False
    for y in ("dP", "Pavg"):
        err = (ds[f"true_{y}"] - ds[f"{y}_ref"]).values[quiet]
        assert np.sqrt(np.mean(err**2)) <= 0.03, y
