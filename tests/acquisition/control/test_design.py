"""Controller design (elps-design): gains.json, the C header, gains in runs, the preview."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import small_protocol

import elps
from elps.acquisition.control.c_header import MATRICES, parse_header
from elps.acquisition.control.design import (
    design,
    load_gains,
    preview,
    preview_protocol,
    read_weights,
    save_gains,
    write_gains_header,
    write_offset_free_c,
)
from elps.acquisition.control.model import (
    StateSpaceModel,
    load_model,
    reference_model_path,
)
from elps.acquisition.control.mpc import (
    AUTHORS_KALMAN_QN,
    AUTHORS_KALMAN_RN,
    design_authors,
    design_mpc,
    kalman_predictor_gain,
)
from elps.acquisition.control.offset_free_c import C_SOURCE, format_offset_free_header
from elps.acquisition.session import SerialOptions, acquire
from elps.cli import design_main
from elps.errors import InputError

RATE_HZ = 160.0


@pytest.fixture(scope="module")
def reference():
    return load_model(reference_model_path())


@pytest.fixture(scope="module")
def loop_design(reference):
    return design(reference, rate_hz=RATE_HZ)


def test_defaults_are_the_authors_design_at_the_loop_rate(reference, loop_design):
    loop_model = reference.resample(1 / RATE_HZ)
    gains, L = design_authors(loop_model)
    assert loop_design.rate_hz == pytest.approx(RATE_HZ)
    np.testing.assert_array_equal(loop_design.model.G, loop_model.G)
    np.testing.assert_array_equal(loop_design.gains.K1, gains.K1)
    np.testing.assert_array_equal(loop_design.L, L)
    assert loop_design.Hp == 5
    # the model's own rate when no rate is given: the authors' 300 Hz design
    own = design(reference)
    assert own.rate_hz == pytest.approx(300.0)
    np.testing.assert_array_equal(own.gains.K1, design_authors(reference)[0].K1)


def test_weights_and_kalman_settings_are_applied(reference):
    q = [[1.0, 2.0]] * 5
    r = [[0.5, 0.25]] * 5
    d = design(reference, weights={"Q_diagonal": q, "R_diagonal": r}, kalman=(0.1, [1e-3, 2e-3]))
    expected = design_mpc(reference, 5, [np.diag(v) for v in q], [np.diag(v) for v in r])
    np.testing.assert_allclose(d.gains.K1, expected.K1, rtol=1e-12)
    L = kalman_predictor_gain(reference, 0.1 * np.eye(2), np.diag([1e-3, 2e-3]))
    np.testing.assert_allclose(d.L, L, rtol=1e-12)
    # the authors' ramp rule read from the model's own JSON settings
    spec = {
        "Q_diagonal_ramps": {"a": {"first": 2.0, "last": 2.0}, "b": {"first": 1.0, "last": 1.0}}
    }
    own = design(replace(reference, meta={"mpc_design_used_by_authors": spec}))
    np.testing.assert_allclose(own.gains.Q, np.diag([2.0, 1.0] * 5))
    np.testing.assert_array_equal(design(reference).gains.Q, design_authors(reference)[0].Q)


@pytest.mark.parametrize(
    "weights",
    [
        {"Q_diagonal": [[1.0, 1.0]] * 4},
        {"Q": np.eye(10)},
        {"R_diagonal_ramps": {}},
        {"Hp": 3, "Q_diagonal_ramps": {"a": {"first": 1, "last": 1}}},
        [1.0],
    ],
)
def test_bad_weights_are_refused(reference, weights):
    with pytest.raises(InputError, match="weights"):
        design(reference, weights=weights)


def test_weights_file_with_kalman(reference, tmp_path):
    path = tmp_path / "w.yaml"
    path.write_text("Q_diagonal: [[1, 1], [1, 1], [1, 1], [1, 1], [1, 1]]\nkalman_Qn: 0.5\n")
    weights, kalman = read_weights(path)
    d = design(reference, weights=weights, kalman=kalman)
    np.testing.assert_array_equal(d.Qn, 0.5 * np.eye(2))
    np.testing.assert_array_equal(d.Rn, AUTHORS_KALMAN_RN)
    assert not np.array_equal(d.Qn, AUTHORS_KALMAN_QN)
    (tmp_path / "bad.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(InputError, match="bad.yaml"):
        read_weights(tmp_path / "bad.yaml")


def test_gains_json_round_trip(loop_design, tmp_path):
    path = save_gains(loop_design, tmp_path / "gains.json")
    data = json.loads(path.read_text())
    for key in ("Kca", "Kcab", "K1", "L", "model", "Hp", "Q", "R", "rate_hz"):
        assert key in data
    back = load_gains(path)
    assert back.Hp == loop_design.Hp and back.rate_hz == loop_design.rate_hz
    for name in ("Kca", "Kcab", "K", "K1", "Q", "R"):
        np.testing.assert_array_equal(getattr(back.gains, name), getattr(loop_design.gains, name))
    for name in ("G", "H", "C", "D"):
        np.testing.assert_array_equal(getattr(back.model, name), getattr(loop_design.model, name))
    np.testing.assert_array_equal(back.L, loop_design.L)
    np.testing.assert_array_equal(back.Qn, loop_design.Qn)
    np.testing.assert_array_equal(back.Rn, loop_design.Rn)


def test_header_parses_back_to_the_same_float32_values(loop_design, tmp_path):
    path = write_gains_header(loop_design, tmp_path / "elps_gains.h", "model.json")
    parsed = parse_header(path.read_text())
    firmware = loop_design.firmware()
    assert parsed.Hp == 5 and (parsed.n, parsed.m, parsed.p) == (6, 2, 2)
    for name in MATRICES:
        expected = getattr(firmware, name).astype(np.float32)
        np.testing.assert_array_equal(getattr(parsed, name).astype(np.float32), expected)
        # 9 significant digits: the nearest float32 is the designed one, within float32 rounding
        np.testing.assert_allclose(getattr(parsed, name), getattr(firmware, name), rtol=6e-8)


def _edit(path, tmp_path, **changes):
    data = json.loads(path.read_text())
    for key, value in changes.items():
        data[key] = value(data[key]) if callable(value) else value
    out = tmp_path / "edited.json"
    out.write_text(json.dumps(data))
    return out


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"Hp": 4}, "Kca: expected shape"),
        ({"Hp": 0}, "Hp: expected a positive integer"),
        ({"rate_hz": 300.0}, "rate_hz = 300.0 does not match"),
        ({"K1": lambda a: a[:1]}, r"K1: expected shape \(2, 10\)"),
        ({"L": lambda a: [row[:1] for row in a]}, r"L: expected shape \(6, 2\)"),
        ({"Kca": lambda a: [[2 * v for v in row] for row in a]}, "Kca does not follow"),
        ({"K1": lambda a: [[2 * v for v in row] for row in a]}, "K1 is not the first"),
        ({"format": "other"}, "not a gains file"),
        ({"Q": lambda a: [[float("nan")] * len(a)] * len(a)}, "Q: holds NaN"),
    ],
)
def test_bad_gains_files_are_refused(loop_design, tmp_path, changes, message):
    path = save_gains(loop_design, tmp_path / "gains.json")
    with pytest.raises(InputError, match=message):
        load_gains(_edit(path, tmp_path, **changes))


def test_gains_file_not_json_names_the_file(tmp_path):
    (tmp_path / "gains.json").write_text("{")
    with pytest.raises(InputError, match="gains.json: line 1"):
        load_gains(tmp_path / "gains.json")


def test_loaded_gains_reproduce_the_designed_run_exactly(
    reference, loop_design, write_protocol, tmp_path
):
    stage = {
        "name": "s",
        "duration_s": 2,
        "dP": {"type": "step", "before": 0, "after": 1, "at_s": 0.5},
        "Pavg": 3,
    }
    gains = save_gains(loop_design, tmp_path / "gains.json")
    designed = write_protocol(
        small_protocol(stage, controller={"model": str(reference_model_path()), "kind": "paper"}),
        "a.yaml",
    )
    loaded = write_protocol(small_protocol(stage, controller={"gains": "gains.json"}), "b.yaml")
    a = elps.open_run(acquire(designed, tmp_path / "a", progress=False).run_dir)
    b = elps.open_run(acquire(loaded, tmp_path / "b", progress=False).run_dir)
    for name in ("dP", "Pavg", "u1", "u2", "x1", "x2", "true_dP"):
        np.testing.assert_array_equal(a[name].values, b[name].values)
    meta = json.loads((tmp_path / "b" / "metadata.json").read_text())
    assert meta["gains"]["file"] == str(gains.resolve())
    np.testing.assert_array_equal(meta["gains"]["K1"], loop_design.gains.K1)


def test_runs_refuse_gains_for_another_rate_or_horizon(reference, write_protocol, tmp_path):
    save_gains(design(reference), tmp_path / "g300.json")
    save_gains(design(reference, rate_hz=RATE_HZ, Hp=4), tmp_path / "g4.json")
    rate = write_protocol(small_protocol(controller={"gains": "g300.json"}), "r.yaml")
    with pytest.raises(InputError, match=r"300 Hz but the protocol's loop_rate_hz is 160"):
        acquire(rate, tmp_path / "r", progress=False)
    horizon = write_protocol(small_protocol(controller={"gains": "g4.json"}), "h.yaml")
    with pytest.raises(InputError, match="Hp = 4 but the protocol's controller.Hp is 5"):
        acquire(horizon, tmp_path / "h", progress=False)
    assert not (tmp_path / "r").exists() and not (tmp_path / "h").exists()


def test_a_gains_files_kind_and_disturbance_model_rule_over_the_protocols(
    reference, write_protocol, tmp_path
):
    """With controller.gains, the run uses the file's kind and disturbance model (kind 'auto'
    would otherwise be offset_free with an input disturbance); a protocol that asks for another
    kind or disturbance model explicitly is refused before a run directory exists."""
    save_gains(design(reference, rate_hz=RATE_HZ), tmp_path / "paper.json")
    made = design(reference, rate_hz=RATE_HZ, kind="offset_free", disturbance="output")
    save_gains(made, tmp_path / "of.json")
    for name, file, kind, disturbance in (
        ("p", "paper.json", "paper", None),
        ("o", "of.json", "offset_free", "output"),
    ):
        path = write_protocol(small_protocol(controller={"gains": file}), f"{name}.yaml")
        run = acquire(path, tmp_path / name, progress=False)
        assert run.outcome.status == "completed"
        meta = json.loads((tmp_path / name / "metadata.json").read_text())
        assert meta["controller"]["kind"] == kind
        assert meta["controller"].get("disturbance") == disturbance
    refused = {
        "k": ({"gains": "paper.json", "kind": "offset_free"}, "holds a design of kind 'paper'"),
        "d": ({"gains": "of.json", "disturbance": "input"}, "designed with disturbance = 'output'"),
    }
    for name, (controller, message) in refused.items():
        path = write_protocol(small_protocol(controller=controller), f"{name}.yaml")
        with pytest.raises(InputError, match=message):
            acquire(path, tmp_path / name, progress=False)
        assert not (tmp_path / name).exists()
    # the board (uno32, mode c) runs only the paper law: refused before the port is opened
    board = write_protocol(small_protocol(controller={"gains": "of.json"}), "b.yaml")
    with pytest.raises(InputError, match="of kind 'offset_free', but the uno32 backend in mode c"):
        acquire(board, tmp_path / "b", backend="uno32", serial_options=SerialOptions("/dev/none"))


@pytest.mark.parametrize(
    ("kind", "dP_rms_range"),
    [("offset_free", (0, 0.03)), ("constrained", (0, 0.03)), ("paper", (0.05, 0.4))],
)
def test_preview_tracks_a_step_on_the_simulator(
    reference, write_protocol, tmp_path, kind, dP_rms_range
):
    """The preview runs the design's kind, whatever the protocol's controller.kind says: the
    offset-free laws remove the error the reference model's slow leak mode leaves under the
    paper's law (dP about 0.2 cmH2O low, session.py)."""
    gains = save_gains(design(reference, rate_hz=RATE_HZ, kind=kind), tmp_path / "gains.json")
    protocol = write_protocol(small_protocol(controller={"kind": "paper"}), "p.yaml")
    result = preview(gains, protocol, tmp_path / "run")
    ds = elps.open_run(result.run_dir)
    meta = json.loads((result.run_dir / "metadata.json").read_text())
    assert meta["protocol"]["controller"]["kind"] == meta["controller"]["kind"] == kind
    assert ds.attrs["loop_rate_hz"] == RATE_HZ and "true_dP" in ds
    settled = ds.time.values >= 1.0
    err = (ds.true_dP - ds.dP_ref).values[settled]
    assert result.rms_dP_cmH2O == pytest.approx(np.sqrt(np.mean(err**2)))
    assert dP_rms_range[0] < result.rms_dP_cmH2O < dP_rms_range[1]
    assert result.rms_Pavg_cmH2O < 0.3


def test_the_preview_runs_at_the_designs_rate_and_horizon(reference, write_protocol, tmp_path):
    short = design(reference, rate_hz=RATE_HZ, Hp=4)
    protocol = write_protocol(small_protocol(), "p.yaml")  # controller.Hp 5, loop rate 160 Hz
    checked = preview_protocol(protocol, short)
    assert (checked.loop_rate_hz, checked.controller.Hp) == (RATE_HZ, 4)
    assert not checked.camera.enabled and checked.controller.gains == "gains.json"
    result = preview(save_gains(short, tmp_path / "gains.json"), protocol, tmp_path / "run")
    meta = json.loads((result.run_dir / "metadata.json").read_text())
    assert meta["status"] == "completed" and meta["gains"]["Hp"] == 4
    assert "gains: gains.json" in (tmp_path / "run_protocol.yaml").read_text()


def test_the_kind_and_its_disturbance_model_round_trip_through_gains_json(reference, tmp_path):
    made = design(
        reference, rate_hz=RATE_HZ, kind="constrained", disturbance="output", disturbance_Qn=2e-5
    )
    data = json.loads(save_gains(made, tmp_path / "gains.json").read_text())
    assert (data["kind"], data["disturbance"], data["disturbance_Qn"]) == (
        "constrained",
        "output",
        2e-5,
    )
    loaded = load_gains(tmp_path / "gains.json")
    assert (loaded.kind, loaded.disturbance, loaded.disturbance_Qn) == (
        "constrained",
        "output",
        2e-5,
    )
    np.testing.assert_array_equal(loaded.offset_free().Fx, made.offset_free().Fx)
    # the preview's protocol runs that kind with that disturbance model
    checked = preview_protocol("fig4_triad", loaded)
    assert (checked.controller.kind, checked.controller.disturbance) == ("constrained", "output")
    assert checked.controller.disturbance_Qn == 2e-5
    # a file written before kinds existed is the paper law
    del data["kind"], data["disturbance"], data["disturbance_Qn"]
    (tmp_path / "old.json").write_text(json.dumps(data))
    assert load_gains(tmp_path / "old.json").kind == "paper"
    assert "disturbance" not in json.loads(
        save_gains(design(reference), tmp_path / "p.json").read_text()
    )


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"kind": "pid"}, "edited.json: kind: expected one of paper, offset_free, constrained"),
        ({"disturbance": "state"}, "edited.json: disturbance: expected one of input, output"),
        ({"disturbance_Qn": -1}, "edited.json: disturbance_Qn: expected a positive covariance"),
    ],
)
def test_bad_kind_settings_in_gains_files_are_refused(reference, tmp_path, changes, message):
    path = save_gains(design(reference, kind="offset_free"), tmp_path / "gains.json")
    with pytest.raises(InputError, match=message):
        load_gains(_edit(path, tmp_path, **changes))


def test_an_offset_free_kind_that_cannot_be_designed_is_refused_with_the_reason(tmp_path):
    """An integrating plant cannot tell an output offset from a state at rest: refused at
    design time, and in a gains file that claims it."""
    integrating = StateSpaceModel(
        G=np.diag([1.0, 0.5]), H=[[1.0, 1.0], [0.0, 1.0]], C=np.eye(2), Ts=1 / RATE_HZ
    )
    with pytest.raises(InputError, match="output: the augmented model is not detectable"):
        design(integrating, kind="offset_free", disturbance="output")
    paper = design(integrating)
    assert paper.kind == "paper"  # the paper law needs no disturbance model
    path = save_gains(paper, tmp_path / "gains.json")
    edited = _edit(path, tmp_path, kind="offset_free", disturbance="output")
    with pytest.raises(InputError, match="kind offset_free: disturbance: output: the augmented"):
        load_gains(edited)
    with pytest.raises(InputError, match="kind: expected one of"):
        design(integrating, kind="pid")


def test_the_offset_free_c_files_are_those_of_the_designs_law(reference, tmp_path):
    made = design(reference, rate_hz=RATE_HZ, kind="offset_free")
    header, source = write_offset_free_c(made, tmp_path, "model.json")
    assert source.read_text() == C_SOURCE
    text = header.read_text()
    assert "model: model.json" in text and "input disturbance" in text
    body = text[text.index("#ifndef ELPS_OFFSET_FREE_H") :]
    expected = format_offset_free_header(made.offset_free(), 10.0)
    assert body == expected[expected.index("#ifndef ELPS_OFFSET_FREE_H") :]


def test_a_preview_protocol_is_refused_before_anything_is_written(loop_design, tmp_path):
    with pytest.raises(InputError, match="no sample protocol 'nonexist'"):
        preview_protocol("nonexist", loop_design)
    with pytest.raises(InputError, match="missing.yaml: protocol file not found"):
        preview_protocol(tmp_path / "missing.yaml", loop_design)
    assert list(tmp_path.iterdir()) == []


def test_cli_writes_its_files(write_protocol, tmp_path, capsys):
    protocol = write_protocol(small_protocol(), "p.yaml")
    out = tmp_path / "design"
    code = design_main(
        ["reference", "--rate", "160", "--out", str(out), "--protocol", str(protocol)]
    )
    assert code == 0
    printed = capsys.readouterr().out.splitlines()
    files = ("gains.json", "elps_gains.h", "elps_offset_free.h", "elps_offset_free.c")
    for name in (*files, "preview.png"):
        assert (out / name).stat().st_size > 0
        assert str(out / name) in printed
    assert load_gains(out / "gains.json").rate_hz == RATE_HZ
    assert load_gains(out / "gains.json").kind == "offset_free"  # the default kind
    assert parse_header((out / "elps_gains.h").read_text()).Hp == 5
    assert design_main([str(tmp_path / "missing.json"), "--out", str(out)]) == 2
    assert "missing.json" in capsys.readouterr().err
