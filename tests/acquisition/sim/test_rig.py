"""The simulated rig: physics, calibration against the authors' model, sensors and DAC."""

import numpy as np
import pytest

from elps.acquisition.config import RigConfig, VesselConfig
from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.sensors import hsc_counts, hsc_pressure
from elps.acquisition.sim.calibration import frequency_match
from elps.acquisition.sim.rig import (
    SimRig,
    displaced_volume_m3,
    linear_model,
    stored_volume_m3,
)
from elps.acquisition.sim.vessel import SimVessel, draw_vessel, poiseuille_resistance
from elps.units import CMH2O_PER_PSI


@pytest.fixture(scope="module")
def reference():
    return load_model(reference_model_path())


def test_volume_is_conserved_through_valve_switches_contractions_and_leaks():
    cfg = RigConfig(leak_resistance_Pa_s_per_m3=2e12, stiction_mm_s=0.05, cogging_fraction=0.05)
    rng = np.random.default_rng(3)
    vessel = SimVessel(draw_vessel(VesselConfig(frequency_per_min=20), rng), rng, 0.69e-3)
    tick = 1 / 160
    rig = SimRig(cfg, tick, vessel.resistance_Pa_s_per_m3(), rng)
    v0 = vessel.volume_m3()
    errors, volumes = [], []
    for k in range(160 * 40):
        u = np.array([0.3 * np.sin(k / 100), -0.2 * np.cos(k / 77) + 0.05])
        valve = (k // 900) % 2 == 1
        p1, p2 = rig.true_pressures_cmH2O()
        R = 2 * cfg.pipette_resistance_Pa_s_per_m3 + vessel.resistance_Pa_s_per_m3()
        before = vessel.volume_m3()
        vessel.step(tick, 0.5 * (p1 + p2), rig.path_flow_m3_s(R))
        w = (vessel.volume_m3() - before) / tick
        rig.advance(
            rig.dac(u),
            valve,
            w,
            2 * cfg.pipette_resistance_Pa_s_per_m3 + vessel.resistance_Pa_s_per_m3(),
        )
        displaced = displaced_volume_m3(cfg, rig.state)
        accounted = stored_volume_m3(cfg, rig.state) + vessel.volume_m3() - v0
        errors.append(displaced - accounted)
        volumes.append(abs(displaced))
    assert vessel.contraction_count > 5
    # to numerical precision: 1e-9 of the largest displaced volume
    assert np.max(np.abs(errors)) < 1e-9 * max(volumes)


def test_sides_held_at_a_level_read_it_and_the_volume_balance_holds():
    """Both sides open to a reservoir (the zeroing's set-up): the true pressures are the level
    whatever the drives do, the fluid exchanged with the reservoir is accounted for."""
    cfg = RigConfig(sensor_noise_counts=0)
    rig = SimRig(cfg, 1 / 160, 1e11, np.random.default_rng(0))
    for _ in range(50):
        rig.advance(rig.dac(np.array([0.5, 0.2])), False, 0.0, 1e11)
        rig.hold_sides_at(2.0)
    assert rig.true_pressures_cmH2O() == pytest.approx((2.0, 2.0), abs=1e-12)
    assert rig.read(0.0).p1_cmH2O == pytest.approx(2.0, abs=0.011)  # one count
    displaced = displaced_volume_m3(cfg, rig.state)
    assert displaced > 0
    assert stored_volume_m3(cfg, rig.state) == pytest.approx(displaced, rel=1e-9)


@pytest.mark.parametrize(("t_s", "tolerance"), [(0.1, 0.25), (1.0, 0.25)])
def test_differential_step_matches_reference_model(reference, t_s, tolerance):
    """+-0.1 V differential step: dP within 25 % of the authors' model at 0.1 s and 1 s."""
    sim = linear_model(RigConfig(), reference.Ts, poiseuille_resistance(640, 5, 0.69e-3))
    k = int(round(t_s / reference.Ts))
    _, y_ref = reference.step([0.1, -0.1], 1.2)
    _, y_sim = sim.step([0.1, -0.1], 1.2)
    assert y_sim[k, 0] == pytest.approx(y_ref[k, 0], rel=tolerance)


def test_full_nonlinear_rig_reproduces_its_linear_model():
    """With noise and quantisation off, SimRig's pressures equal the linear model's."""
    cfg = RigConfig(sensor_noise_counts=0)
    tick = 1 / 160
    rig = SimRig(cfg, tick, 0.0, np.random.default_rng(0))
    lin = linear_model(cfg, tick)
    u = np.column_stack([0.1 * np.ones(400), -0.05 * np.ones(400)])
    y_lin, _ = lin.simulate(u)
    y = []
    for k in range(400):
        p1, p2 = rig.true_pressures_cmH2O()
        y.append([p1 - p2, 0.5 * (p1 + p2)])
        rig.advance(u[k], False, 0.0, 2 * cfg.pipette_resistance_Pa_s_per_m3)
    np.testing.assert_allclose(y, y_lin, atol=1e-9)


def test_frequency_response_is_close_to_reference_between_half_and_twenty_hz(reference):
    match = frequency_match(RigConfig(), reference, np.array([0.5, 1, 2, 5, 10, 20]))
    main_channels = ["dP<-u1_dB", "dP<-u2_dB", "Pavg<-u1_dB", "Pavg<-u2_dB"]
    assert match[main_channels].abs().to_numpy().max() < 3.0  # dB


def test_hsc_transfer_function_round_trips_and_matches_datasheet_points():
    # 10 % of 2^14 - 1 counts at -1 psi, 90 % at +1 psi, 50 % at 0
    np.testing.assert_array_equal(
        hsc_counts(np.array([-CMH2O_PER_PSI, 0.0, CMH2O_PER_PSI])), [1638, 8192, 14745]
    )
    p = np.linspace(-60, 60, 101)
    lsb = 2 * CMH2O_PER_PSI / (0.8 * 16383)
    assert np.max(np.abs(hsc_pressure(hsc_counts(p)) - p)) <= lsb / 2 + 1e-12
    # out of range saturates at the rails
    assert hsc_counts(np.array([500.0]))[0] == 16383


def test_dac_quantises_to_16_bits_and_clips():
    rig = SimRig(RigConfig(), 1 / 160, 0.0, np.random.default_rng(0))
    step = 20 / 2**16
    out = rig.dac(np.array([0.00011, 12.0]))
    assert out[0] == pytest.approx(round(0.00011 / step) * step)
    assert out[1] == pytest.approx(10.0)


def test_encoder_resolution_and_device_clock():
    cfg = RigConfig(device_clock_offset_s=2.0, device_clock_drift_ppm=100.0)
    rig = SimRig(cfg, 1 / 160, 0.0, np.random.default_rng(0))
    for _ in range(50):
        rig.advance(np.array([0.0123, -0.0071]), False, 0.0, 2 * cfg.pipette_resistance_Pa_s_per_m3)
    r = rig.read(100.0)
    assert r.x1_mm * 2000 == pytest.approx(round(r.x1_mm * 2000))  # 0.5 um steps
    assert r.device_time_s == pytest.approx(2.0 + 100.0 * (1 + 100e-6), abs=1e-6)


def test_stiction_stalls_small_commands():
    cfg = RigConfig(stiction_mm_s=0.5)
    rig = SimRig(cfg, 1 / 160, 0.0, np.random.default_rng(0))
    np.testing.assert_array_equal(
        rig.commanded_speed_m_s(np.array([0.02, 0.05])), [0.0, 0.05 * 20e-3]
    )


def test_shipped_defaults_are_the_calibration_fit(reference):
    """fit_rig on the authors' model lands on the defaults (pipettes share with the vessel)."""
    from elps.acquisition.sim.calibration import fit_rig

    fitted, default = fit_rig(reference), RigConfig()
    for name in (
        "servo_time_constant_s",
        "tubing_inertance_Pa_s2_per_m3",
        "tubing_resistance_Pa_s_per_m3",
    ):
        assert getattr(fitted, name) == pytest.approx(getattr(default, name), rel=0.01), name
    np.testing.assert_allclose(
        fitted.side_compliance_m3_per_Pa, default.side_compliance_m3_per_Pa, rtol=0.01
    )
    vessel = poiseuille_resistance(VesselConfig().passive_diameter_um * 0.92, 5, 0.69e-3)
    assert 2 * fitted.pipette_resistance_Pa_s_per_m3 == pytest.approx(
        2 * default.pipette_resistance_Pa_s_per_m3 + vessel, rel=0.01
    )


def test_sensor_reading_is_the_firmware_conversion_of_quantised_counts():
    cfg = RigConfig(sensor_noise_counts=0.0)
    rig = SimRig(cfg, 1 / 160, 0.0, np.random.default_rng(0))
    rig.state[8], rig.state[9] = 3.1 * 98.0665, -1.7 * 98.0665  # P1, P2 in Pa
    r = rig.read(0.0)
    np.testing.assert_array_equal([r.p1_counts, r.p2_counts], hsc_counts(np.array([3.1, -1.7])))
    np.testing.assert_allclose(
        [r.p1_cmH2O, r.p2_cmH2O], hsc_pressure(np.array([r.p1_counts, r.p2_counts])), atol=1e-12
    )
