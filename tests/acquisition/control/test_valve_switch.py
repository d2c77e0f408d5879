"""Valve-switch feedforward: designed on the rig's switching physics, applied around toggles."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from elps.acquisition.config import RigConfig
from elps.acquisition.control.valve_switch import SwitchCompensated, design_switch_feedforward
from elps.acquisition.sim.rig import SimRig
from elps.acquisition.valve import ValveLogic
from elps.errors import InputError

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

    def __init__(self) -> None:
        self.gains = SimpleNamespace(model=SimpleNamespace(Ts=TS), Hp=5)
        self.u_limit_V = 10.0
        self.steps = 0

    def step(self, y, Yd):
        self.steps += 1
        return np.array([0.1, -0.1])


def test_the_wrapper_adds_the_rows_around_the_predicted_and_the_actual_toggle():
    cfg = RigConfig()
    ff = design_switch_feedforward(cfg, TS)
    law = _Constant()
    wrapped = SwitchCompensated(law, ff, 15.0, cfg.servo_gain_mm_s_per_V)
    assert wrapped.gains is law.gains and wrapped.u_limit_V == 10.0  # the law's attributes
    Yd = np.tile([2.0, 3.0], (5, 1))
    rule = ValveLogic(15.0)  # the loop's
    x, extra, toggle = np.array([14.0, -14.0]), [], None
    for k in range(120):
        if rule.update(*x.tolist()):
            toggle = k
        wrapped.observe_stages(*x.tolist(), rule.on)
        u = wrapped.step(np.zeros(2), Yd)
        extra.append(u - [0.1, -0.1])
        x += rule.drive_voltages(u) * np.asarray(cfg.servo_gain_mm_s_per_V) * TS
    extra = np.array(extra)
    active = np.flatnonzero(np.abs(extra).max(axis=1) > 0)
    assert law.steps == 120
    assert len(active) == len(ff.du_per_cmH2O)  # every row once, in a row of ticks
    np.testing.assert_allclose(extra[active], ff.du_per_cmH2O * 2.0, atol=1e-12)
    # predicted n_before ticks ahead, with the stage motion the rows themselves add
    assert active[0] == toggle - ff.n_before
