"""Valve-switch feedforward: designed on the rig's switching physics, applied on exactly the
ticks around a scheduled toggle, selected by controller.valve_compensation."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

import elps
from elps.acquisition.config import ControllerConfig, RigConfig
from elps.acquisition.control.valve_switch import (
    SwitchCompensated,
    compensate_switches,
    design_switch_feedforward,
    resolve_compensation,
)
from elps.acquisition.protocol import ProtocolError, parse_protocol, sample_protocol_path
from elps.acquisition.session import acquire
from elps.acquisition.sim.rig import SimRig
from elps.acquisition.valve import ScheduledValve
from elps.errors import InputError
from elps.rundir import read_events

TS = 1 / 160


def _switch_peak(cfg: RigConfig, feedforward, dP_cmH2O: float = 2.8) -> float:
    """Largest |true dP - dP before| around a toggle of the simulated rig held open loop at
    the steady drive for ``dP_cmH2O`` (valve off), plus ``feedforward`` rows if given."""
    R = 2 * cfg.pipette_resistance_Pa_s_per_m3
    rig = SimRig(cfg, TS, 0.0, np.random.default_rng(0))
    # the differential drive that holds dP_cmH2O: flow dP / R from each syringe
    flow_m3_s = dP_cmH2O * 98.0665 / R
    u = flow_m3_s / (cfg.plunger_area_mm2 * 1e-6) / (np.asarray(cfg.servo_gain_mm_s_per_V) * 1e-3)
    u = np.array([u[0], -u[1]])
    k0, dP = 1600, []
    for k in range(k0 + 80):
        i = k - k0 + (feedforward.n_before if feedforward else 0)
        du = feedforward.du_per_cmH2O[i] * dP_cmH2O if feedforward and 0 <= i < 10 else 0.0
        valve = k >= k0
        command = u + du
        rig.advance(list(command[::-1] if valve else command), valve, 0.0, R)
        p1, p2 = rig.true_pressures_cmH2O()
        dP.append(p1 - p2)
    dP = np.array(dP)
    return float(np.abs(dP[k0 - 20 :] - dP[k0 - 20]).max())


def test_the_feedforward_halves_the_switch_transient_of_the_rig_it_was_designed_on():
    cfg = RigConfig()
    ff = design_switch_feedforward(cfg, TS)
    bare, compensated = _switch_peak(cfg, None), _switch_peak(cfg, ff)
    assert bare == pytest.approx(2.8 * ff.peak_before, rel=0.05)  # about 10 % of dP
    assert compensated == pytest.approx(2.8 * ff.peak_after, rel=0.05)
    assert compensated < 0.55 * bare


def test_a_switch_shorter_than_a_tick_is_refused():
    with pytest.raises(InputError, match="valve_switch_time_s = 0.001: shorter than one tick"):
        design_switch_feedforward(RigConfig(valve_switch_time_s=0.001), TS)


class _Constant:
    """A law that always commands the same (plant order), with the attributes the loop uses."""

    def __init__(self, limits=None) -> None:
        self.gains = SimpleNamespace(model=SimpleNamespace(Ts=TS), Hp=5)
        self.u_limit_V = 10.0
        self.limits = limits
        self.steps = 0

    def step(self, y, Yd):
        self.steps += 1
        return np.array([0.1, -0.1])


def _closed_on_stages(wrapped, valve, ticks=120, x0=(14.0, -14.0)):
    """The loop's order each tick: valve update on the stage positions, then the law; the
    stages move with the drives. Returns (the wrapper's additions per tick, toggle ticks)."""
    Yd = np.tile([2.0, 3.0], (5, 1))
    x, extra, toggles = np.array(x0), [], []
    gain = np.asarray(RigConfig().servo_gain_mm_s_per_V)
    for k in range(ticks):
        if valve.update(*x.tolist()):
            toggles.append(k)
        u = wrapped.step(np.zeros(2), Yd)
        extra.append(u - [0.1, -0.1])
        x += valve.drive_voltages(u) * gain * TS
    return np.array(extra), toggles


def test_the_rows_land_on_exactly_the_ticks_around_the_scheduled_toggle():
    ff = design_switch_feedforward(RigConfig(), TS)
    law = _Constant()
    valve = ScheduledValve(15.0, lead_ticks=ff.n_before)
    wrapped = SwitchCompensated(law, ff, valve)
    assert wrapped.gains is law.gains and wrapped.u_limit_V == 10.0  # the law's attributes
    extra, toggles = _closed_on_stages(wrapped, valve)
    assert law.steps == 120 and len(toggles) == 1
    (toggle,) = toggles
    assert valve.toggle_fields()["scheduled_tick"] == toggle
    active = np.flatnonzero(np.abs(extra).max(axis=1) > 0)
    # every row once, on the ticks toggle - n_before .. toggle + n_after - 1, scaled by dP
    np.testing.assert_array_equal(active, np.arange(len(ff.du_per_cmH2O)) + toggle - ff.n_before)
    np.testing.assert_allclose(extra[active], ff.du_per_cmH2O * 2.0, atol=1e-12)


def test_a_rate_bound_of_the_law_holds_for_the_compensated_commands():
    ff = design_switch_feedforward(RigConfig(), TS)
    valve = ScheduledValve(15.0, lead_ticks=ff.n_before)
    wrapped = SwitchCompensated(_Constant(SimpleNamespace(du_limit_V=0.05)), ff, valve)
    extra, toggles = _closed_on_stages(wrapped, valve)
    assert len(toggles) == 1 and np.abs(extra).max() > 0.05  # the rows do act
    assert np.abs(np.diff(extra, axis=0)).max() <= 0.05 + 1e-12


def test_a_valve_scheduled_too_late_for_the_first_row_is_refused():
    ff = design_switch_feedforward(RigConfig(), TS)
    with pytest.raises(InputError, match="valve.lead_ticks = 1: the feedforward starts 2 ticks"):
        SwitchCompensated(_Constant(), ff, ScheduledValve(15.0, lead_ticks=1))


@pytest.mark.parametrize(
    ("choice", "kind", "backend", "resolved"),
    [
        ("auto", "offset_free", "sim", "feedforward"),
        ("auto", "constrained", "link", "feedforward"),
        ("auto", "paper", "sim", "none"),  # the paper law as published
        ("auto", "paper", "uno32", "none"),
        ("none", "offset_free", "sim", "none"),
        ("feedforward", "paper", "link", "feedforward"),
    ],
)
def test_auto_compensates_the_offset_free_laws_where_the_host_runs_the_valve(
    choice, kind, backend, resolved
):
    cfg = ControllerConfig(valve_compensation=choice)
    assert resolve_compensation(cfg, kind, backend) == resolved
    law, valve = compensate_switches(_Constant(), kind, cfg, RigConfig(), backend, TS)
    assert (valve is None) == (resolved == "none")
    assert isinstance(law, SwitchCompensated) == (resolved == "feedforward")


def test_feedforward_on_the_uno32_board_is_refused():
    cfg = ControllerConfig(valve_compensation="feedforward")
    with pytest.raises(InputError, match="valve_compensation: feedforward needs the host to run"):
        resolve_compensation(cfg, "paper", "uno32")


def test_a_protocol_with_an_unknown_compensation_is_refused_at_its_line():
    text = "name: t\ncontroller:\n  valve_compensation: sometimes\nstages:\n"
    text += "  - {name: s, duration_s: 1, dP: 0, Pavg: 3}\n"
    with pytest.raises(ProtocolError) as info:
        parse_protocol(text, source="bad.yaml")
    message = str(info.value)
    assert "bad.yaml: line 3: controller.valve_compensation: " in message
    assert "'auto', 'none' or 'feedforward'" in message


def _fig4_first_toggle(write_protocol, tmp_path, compensation: str):
    """Fig. 4's first 16 s (its first toggle, at dP = 2.8 cmH2O, 13.4 s in) on the simulated
    rig, offset-free law on the authors' model: (dataset, run metadata, valve events)."""
    data = yaml.safe_load(sample_protocol_path("fig4_triad").read_text())
    data["stages"] = [{**data["stages"][0], "duration_s": 16}]
    data["camera"] = {"enabled": False}
    data["controller"] = {"kind": "offset_free", "valve_compensation": compensation}
    data["seed"] = 1
    path = write_protocol(data, f"{compensation}.yaml")
    run = acquire(path, tmp_path / compensation, progress=False)
    ds = elps.open_run(run.run_dir)
    valve_events = [e for e in read_events(run.run_dir / "events.jsonl") if e["kind"] == "valve"]
    return ds, json.loads(ds.attrs["metadata"]), valve_events


def _switch_spike(ds) -> float:
    """bench_valve's measure: the largest |true dP error - its median before| from 0.1 s
    before the first toggle to 0.5 s after."""
    err = (ds.true_dP - ds.dP_ref).values
    k = int(np.flatnonzero(np.diff(ds.valve.values) != 0)[0]) + 1
    e0 = np.median(err[k - 96 : k - 16])
    return float(np.abs(err[k - 16 : k + 80] - e0).max())


def test_the_compensated_switch_spike_on_fig4_is_about_half(write_protocol, tmp_path):
    """Measured (benchmarks/bench_valve.py, fig4, seeds 0-3): the mean spike falls to
    0.50-0.57 of the plain rule's, the largest to 0.51-0.64; this toggle (seed 1) from 0.290
    to 0.147 cmH2O. The toggle lands on its scheduled tick, recorded in its event."""
    plain, plain_meta, plain_events = _fig4_first_toggle(write_protocol, tmp_path, "none")
    ds, meta, events = _fig4_first_toggle(write_protocol, tmp_path, "feedforward")
    assert plain_meta["controller"]["valve_switch"] == {"compensation": "none"}
    assert meta["controller"]["valve_switch"]["compensation"] == "feedforward"
    assert meta["controller"]["valve_switch"]["lead_ticks"] == 2
    assert len(events) == len(plain_events) == 1
    (event,) = events
    toggle = int(np.flatnonzero(np.diff(ds.valve.values) != 0)[0]) + 1
    assert event["tick"] == event["scheduled_tick"] == toggle
    assert event["decided_tick"] == toggle - 2
    assert abs(event["tick"] - plain_events[0]["tick"]) <= 2  # where the rule toggled
    assert 0 < event["past_threshold_mm"] < 0.1
    assert _switch_spike(ds) < 0.6 * _switch_spike(plain)
