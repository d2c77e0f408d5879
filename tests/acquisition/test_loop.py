"""The control loop on the simulated rig: tracking, valve, interlocks and safe stops."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import small_protocol

import elps
from elps.acquisition.config import RigConfig, SafetyConfig
from elps.acquisition.loop import FLAG_INTERLOCK, check_interlocks
from elps.acquisition.protocol import sample_protocol_path
from elps.acquisition.session import SerialOptions, acquire
from elps.acquisition.sim.rig import leak_travel_mm
from elps.acquisition.valve import ValveLogic
from elps.errors import InputError


def events(run_dir):
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def test_fig4_protocol_is_tracked_within_a_tenth_of_a_cmH2O(write_protocol, tmp_path):
    """The shipped fig4 triad: RMS error of the true pressures <= 0.1 cmH2O, valve
    transients (0.5 s after each toggle) excluded, on both outputs and in every stage."""
    data = yaml.safe_load(sample_protocol_path("fig4_triad").read_text())
    data["camera"] = {"enabled": False}
    run = acquire(write_protocol(data), tmp_path / "run", progress=False)
    assert run.outcome.status == "completed"
    ds = elps.open_run(run.run_dir)
    quiet = ds.time.values > 1.0
    for k in np.flatnonzero(np.diff(ds.valve.values) != 0):
        quiet[k : k + 80] = False
    for stage in range(3):
        mask = quiet & (ds.stage.values == stage)
        for y in ("dP", "Pavg"):
            err = (ds[f"true_{y}"] - ds[f"{y}_ref"]).values[mask]
            assert np.sqrt(np.mean(err**2)) < 0.1, (stage, y)


def test_valve_toggles_at_15_mm_and_swaps_the_drives(write_protocol, tmp_path):
    path = write_protocol(small_protocol({"name": "flow", "duration_s": 25, "dP": 3, "Pavg": 3}))
    run = acquire(path, tmp_path / "run", progress=False)
    ds = elps.open_run(run.run_dir)
    toggles = np.flatnonzero(np.diff(ds.valve.values) != 0) + 1
    assert len(toggles) >= 1
    k = toggles[0]
    x = max(abs(ds.x1.values[k]), abs(ds.x2.values[k]))
    assert 15.0 < x < 15.1
    # while the valve is on, the syringe that was pushing now pulls: x1 turns around
    assert (
        np.sign(np.diff(ds.x1.values[k - 50 : k])).mean()
        == -np.sign(np.diff(ds.x1.values[k + 50 : k + 100])).mean()
    )
    assert any(e["kind"] == "valve" for e in events(run.run_dir))
    # the flow keeps its direction: the true dP stays at its reference through the switch
    assert float(abs(ds.true_dP[k + 80 :].mean() - 3)) < 0.1


def test_valve_rule_needs_a_zero_crossing_before_toggling_again():
    v = ValveLogic(15.0)
    assert v.update(15.5, -15.5) and v.on
    assert not v.update(16.0, -16.0)  # no zero crossing since
    assert not v.update(0.5, -0.5)
    assert not v.update(-0.5, 0.5)  # both crossed zero
    assert v.update(-15.2, 15.2) and not v.on
    np.testing.assert_array_equal(v.drive_voltages(np.array([1.0, 2.0])), [1.0, 2.0])
    v.update(0.0, 0.0)
    v.update(15.1, 0.0)
    np.testing.assert_array_equal(v.drive_voltages(np.array([1.0, 2.0])), [2.0, 1.0])


def test_leak_travel_predicts_the_plunger_drift_at_a_held_pressure(write_protocol, tmp_path):
    # a leaky rig, a still vessel: x1 + x2 drifts by the leaked volume over the plunger area
    data = small_protocol(
        {"name": "hold", "duration_s": 20, "dP": 0, "Pavg": 3},
        rig={"leak_resistance_Pa_s_per_m3": 7e12},
        vessel={"contraction_fraction": 0.0},
    )
    run = acquire(write_protocol(data), tmp_path / "run", progress=False)
    ds = elps.open_run(run.run_dir)
    a, b = np.searchsorted(ds.time.values, [5.0, 19.9])
    drift_mm = float((ds.x1 + ds.x2)[b] - (ds.x1 + ds.x2)[a])
    rig = RigConfig(leak_resistance_Pa_s_per_m3=7e12)
    predicted_mm = leak_travel_mm(rig, ds.Pavg_ref.values[a:b], 160.0)
    # 2 Pavg / Rleak over the plunger area, Pavg = 3 cmH2O for 14.9 s
    hand_mm = 2 * 3 * 98.0665 * 14.9 / 7e12 / (rig.plunger_area_mm2 * 1e-6) * 1e3
    assert predicted_mm == pytest.approx(hand_mm, rel=1e-3)
    assert drift_mm == pytest.approx(predicted_mm, rel=0.02)


def test_a_run_longer_than_the_leak_allows_is_warned_and_stops_at_the_stroke_limit(
    write_protocol, tmp_path, caplog
):
    data = small_protocol(
        {"name": "flow", "duration_s": 80, "dP": 1, "Pavg": 3},
        rig={"leak_resistance_Pa_s_per_m3": 7e11},
    )
    run = acquire(write_protocol(data), tmp_path / "run", progress=False)
    assert "take about 40 mm of plunger travel" in caplog.text
    assert run.outcome.status == "aborted" and "Motor(s) out of range" in run.outcome.reason


def test_stroke_interlock_stops_the_run_safely_and_leaves_a_readable_run(write_protocol, tmp_path):
    data = small_protocol(
        {"name": "flow", "duration_s": 20, "dP": 2, "Pavg": 3}, safety={"stroke_limit_mm": 2.0}
    )
    run = acquire(write_protocol(data), tmp_path / "run", progress=False)
    assert run.outcome.status == "aborted"
    assert "Motor(s) out of range" in run.outcome.reason
    meta = json.loads((run.run_dir / "metadata.json").read_text())
    assert meta["status"] == "aborted" and "interlock" in meta["reason"]
    ds = elps.open_run(run.run_dir)
    assert ds.sizes["time"] == run.outcome.ticks + 1
    last = ds.isel(time=-1)
    assert int(last.flags) & FLAG_INTERLOCK
    assert float(last.u1) == 0.0 and float(last.u2) == 0.0
    assert max(abs(float(last.x1)), abs(float(last.x2))) > 2.0
    kinds = [e["kind"] for e in events(run.run_dir)]
    assert kinds[-2:] == ["interlock", "safe_state"]


def test_pressure_interlock_trips_on_the_pressure_limit():
    safety = SafetyConfig(pressure_limit_cmH2O=10)
    assert check_interlocks((0.0, 0.0), (9.9, -9.9), safety) is None
    reason = check_interlocks((0.0, 0.0), (3.0, 10.5), safety)
    assert "Pressure(s) out of range" in reason and "10.50" in reason
    assert "Motor" in check_interlocks((30.5, 0.0), (0.0, 0.0), SafetyConfig())


def test_same_seed_same_run_other_seed_other_vessel(write_protocol, tmp_path):
    path = write_protocol(small_protocol())
    a = elps.open_run(acquire(path, tmp_path / "a", progress=False).run_dir)
    b = elps.open_run(acquire(path, tmp_path / "b", progress=False).run_dir)
    c = elps.open_run(acquire(path, tmp_path / "c", seed=7, progress=False).run_dir)
    np.testing.assert_array_equal(a.p1.values, b.p1.values)
    assert not np.array_equal(a.true_inner_diameter.values, c.true_inner_diameter.values)


@pytest.mark.parametrize("model", ["reference", "rig"])
def test_controller_model_choice_is_recorded(write_protocol, tmp_path, model):
    data = small_protocol(controller={"model": model})
    run = acquire(write_protocol(data), tmp_path / "run", progress=False)
    meta = json.loads((run.run_dir / "metadata.json").read_text())
    assert meta["model"]["Ts_s"] == pytest.approx(1 / 160)
    assert meta["model"]["order"] == (6 if model == "reference" else 8)


@pytest.mark.parametrize(
    ("backend", "options", "message"),
    [
        ("sim", SerialOptions(realtime_priority=5), "realtime_priority: only the link backend"),
        ("link", SerialOptions(), "--port: the link backend needs a serial port"),
        ("uno32", SerialOptions(port="/dev/null", uno32_mode="x"), "--uno32-mode x: expected"),
        ("can", SerialOptions(), "--backend can: expected one of"),
    ],
)
def test_bad_backend_options_are_refused_before_anything_runs(
    write_protocol, tmp_path, backend, options, message
):
    path = write_protocol(small_protocol())
    with pytest.raises(InputError, match=message):
        acquire(path, tmp_path / "run", backend=backend, serial_options=options, progress=False)
    assert not (tmp_path / "run").exists()
