"""The simulated vessel's physiology (DESIGN.md physics sheet)."""

import numpy as np
import pytest

from elps.acquisition.config import VesselConfig
from elps.acquisition.sim.vessel import (
    SimVessel,
    draw_vessel,
    poiseuille_resistance,
    wall_shear_stress_dyn_cm2,
)
from elps.units import PA_PER_CMH2O

MU = 0.69e-3
PATH_R = 9.75e10  # pipettes + vessel, Pa s / m^3
TICK = 1 / 160


def run(vessel: SimVessel, duration_s: float, dP_of_t, Pavg: float = 3.0):
    d = []
    for k in range(int(duration_s / TICK)):
        q = dP_of_t(k * TICK) * PA_PER_CMH2O / PATH_R
        vessel.step(TICK, Pavg, q)
        d.append(vessel.inner_diameter_um)
    return np.array(d)


def make(seed: int, **overrides) -> SimVessel:
    rng = np.random.default_rng(seed)
    return SimVessel(draw_vessel(VesselConfig(**overrides), rng), rng, MU)


def test_steady_flow_lowers_contraction_frequency_in_every_vessel():
    for seed in range(5):
        still, flowing = make(seed), make(seed)
        run(still, 300, lambda t: 0.0)
        run(flowing, 300, lambda t: 1.0)
        assert still.contraction_count >= 15  # a few per minute
        assert flowing.contraction_count < 0.8 * still.contraction_count


def test_dP_ramp_to_3_cmH2O_inhibits_pumping_and_dilates():
    v = make(0)
    d = run(v, 240, lambda t: 0.0 if t < 60 else min(3.0, (t - 60) / 180 * 3))
    n = 160 * 60
    count_before = v.contraction_count
    d_last = run(v, 60, lambda t: 3.0)
    assert v.contraction_count == count_before  # pumping stopped
    assert d_last.mean() > 1.1 * d[:n].mean()  # mean diameter rises
    assert np.ptp(d_last) < 0.02 * d_last.mean()  # no contractions left


def test_contractions_eject_tens_of_percent():
    v = make(1)
    d = run(v, 60, lambda t: 0.0)
    edd, esd = np.percentile(d, 99), d.min()
    ef = (edd**2 - esd**2) / edd**2
    assert 0.15 < ef < 0.5


def test_vessels_differ_by_seed_and_repeat_by_seed():
    a, b, a2 = make(1), make(2), make(1)
    assert a.props != b.props
    assert a.props == a2.props
    np.testing.assert_array_equal(run(a, 20, lambda t: 0.0), run(a2, 20, lambda t: 0.0))


def test_wall_area_is_conserved():
    v = make(4)
    areas = []
    for _ in range(4000):
        v.step(TICK, 3.0, 0.0)
        areas.append(np.pi / 4 * (v.outer_diameter_um() ** 2 - v.inner_diameter_um**2))
    np.testing.assert_allclose(areas, v.props.wall_area_um2, rtol=1e-12)


def test_poiseuille_formulas_against_hand_values():
    # 600 um, 1 cm, water at 37 C: R = 128 mu L / (pi D^4)
    assert poiseuille_resistance(600, 10, MU) == pytest.approx(
        128 * MU * 0.01 / (np.pi * 600e-6**4)
    )
    # 1 uL/s through 600 um: tau = 32 mu Q / (pi D^3), in dyn/cm^2 (x10 from Pa)
    assert wall_shear_stress_dyn_cm2(1e-9, 600, MU) == pytest.approx(
        10 * 32 * MU * 1e-9 / (np.pi * 600e-6**3)
    )


def test_vessel_holds_about_one_percent_of_the_drop():
    v = make(0)
    share = poiseuille_resistance(v.resting_diameter_um(3.0), v.props.length_mm, MU) / PATH_R
    assert share < 0.015
