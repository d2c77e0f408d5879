"""Sensor zeroing before a run: the offsets measured with both sides open to a known level are
the sensors' true offsets (simulated rig, ground truth), are stored in the metadata and
subtracted from every reading; an unstable or implausible sensor stops the run before its
first tick with one line naming the sensor and the numbers; stored offsets apply without
measuring; the link and uno32 emulators zero the same way."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import small_protocol

from elps.acquisition.config import ZeroingConfig
from elps.acquisition.hardware.emulator import LinkEmulator, Uno32Emulator
from elps.acquisition.protocol import ProtocolError, load_protocol
from elps.acquisition.session import SerialOptions, acquire
from elps.acquisition.zeroing import ZeroingRefused, check_zeroing_backend, judge_zeroing
from elps.cli import acquire_main
from elps.errors import InputError
from elps.rundir import read_events, read_metadata, read_table

RATE_HZ = 160.0
OFFSETS = (0.8, -0.5)
# a vessel that neither contracts nor distends: with the drives at 0 V the simulated sides
# stay at exactly 0 cmH2O, also over the emulators, whose rigs the zeroing cannot open to the
# level (the sim backend's sides are open to it while zeroing: ``SimBackend.open_sides_to``)
STILL_VESSEL = {"contraction_fraction": 0, "distensibility_per_cmH2O": 0}
# one count of the 14-bit sensor is 0.0107 cmH2O; the noise (1.5 counts) averages out
OFFSET_TOLERANCE_CMH2O = 0.01


def zeroing_protocol(zeroing: dict | None = None, rig: dict | None = None, **top) -> dict:
    return small_protocol(
        {"name": "flow", "duration_s": 2, "dP": 0.5, "Pavg": 3},
        rig={"sensor_offset_cmH2O": list(OFFSETS), **(rig or {})},
        vessel=STILL_VESSEL,
        zeroing={"enabled": True, "duration_s": 1.0, **(zeroing or {})},
        **top,
    )


def sensor_error_cmH2O(run_dir) -> np.ndarray:
    """Mean of (reading - true pressure) over the run, p1 and p2."""
    control, _ = read_table(run_dir / "control.bin")
    truth, _ = read_table(run_dir / "truth.bin")
    return np.array([(control.p1 - truth.P1).mean(), (control.p2 - truth.P2).mean()])


# --- the judgement ------------------------------------------------------------------------


def readings(n: int = 320, mean=(0.3, -0.2), std=0.02, drift_per_s=(0.0, 0.0), seed=0):
    rng = np.random.default_rng(seed)
    t_s = np.arange(n)[:, None] / RATE_HZ
    return np.asarray(mean) + np.asarray(drift_per_s) * t_s + rng.normal(0, std, (n, 2))


def test_offsets_are_the_mean_minus_the_level_with_the_scatter_and_the_count():
    result = judge_zeroing(readings() + 2.0, RATE_HZ, ZeroingConfig(level_cmH2O=2.0))
    np.testing.assert_allclose(result.offsets_cmH2O, (0.3, -0.2), atol=0.005)
    np.testing.assert_allclose(result.std_cmH2O, (0.02, 0.02), rtol=0.15)
    assert result.n_samples == 320 and result.duration_s == pytest.approx(2.0)
    meta = result.metadata()
    assert meta["sensor_offsets_cmH2O"] == list(result.offsets_cmH2O)
    assert meta["sensor_zeroing"]["n_samples"] == 320
    assert meta["sensor_zeroing"]["std_cmH2O"] == list(result.std_cmH2O)


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"drift_per_s": (0.0, 0.2)}, r"sensor p2 .*drifts by \+0\.[34]\d\d cmH2O.*0\.1"),
        ({"std": 0.3}, r"sensor p1 .*unstable, std 0\.\d+ cmH2O.*max_std_cmH2O = 0\.1"),
        ({"mean": (0.1, 7.5)}, r"sensor p2 .*reads 7\.5\d\d cmH2O.*max_offset_cmH2O = 5"),
    ],
)
def test_a_drifting_scattered_or_far_offset_sensor_is_refused_by_name(kwargs, expected):
    with pytest.raises(ZeroingRefused, match=expected) as info:
        judge_zeroing(readings(**kwargs), RATE_HZ, ZeroingConfig())
    assert "\n" not in str(info.value) and "nothing moved" in str(info.value)


def test_a_drift_is_not_mistaken_for_scatter_nor_scatter_for_a_drift():
    """The scatter is about the fitted line: a slow drift within its limit leaves the std at
    the noise, and noise within its limit does not make a drift."""
    result = judge_zeroing(readings(drift_per_s=(0.04, -0.04)), RATE_HZ, ZeroingConfig())
    assert max(result.std_cmH2O) < 0.025
    np.testing.assert_allclose(result.drift_cmH2O, (0.08, -0.08), atol=0.01)


# --- runs on the simulated rig --------------------------------------------------------------


def test_zeroing_measures_the_true_offsets_and_removes_them_from_every_reading(
    write_protocol, tmp_path
):
    path = write_protocol(zeroing_protocol())
    run = acquire(path, tmp_path / "run", progress=False)
    assert run.outcome.status == "completed"
    meta = read_metadata(run.run_dir)
    np.testing.assert_allclose(meta["sensor_offsets_cmH2O"], OFFSETS, atol=OFFSET_TOLERANCE_CMH2O)
    zeroing = meta["sensor_zeroing"]
    assert zeroing["source"] == "measured" and zeroing["n_samples"] == 160
    assert max(zeroing["std_cmH2O"]) < 0.03  # the sensors' noise, 1.5 counts
    np.testing.assert_allclose(sensor_error_cmH2O(run.run_dir), 0, atol=OFFSET_TOLERANCE_CMH2O)
    events = read_events(run.run_dir / "events.jsonl")
    assert events[0]["kind"] == "zeroing" and events[0]["n_samples"] == 160
    # the same rig without zeroing reads its offsets on top of every pressure
    plain = write_protocol(zeroing_protocol({"enabled": False}), "plain.yaml")
    unzeroed = acquire(plain, tmp_path / "plain", progress=False).run_dir
    np.testing.assert_allclose(sensor_error_cmH2O(unzeroed), OFFSETS, atol=OFFSET_TOLERANCE_CMH2O)
    assert read_metadata(unzeroed)["sensor_offsets_cmH2O"] is None


# The offset-free loop's own error in the mean over the last 2 s of the 4 s stage below, on
# the same rig without sensor offsets: measured 0.0012-0.0026 (dP) and 0.0002-0.0010 (Pavg)
# cmH2O at seeds 1-3.
LOOP_RESIDUAL_CMH2O = 0.003


def test_a_zeroed_run_holds_the_true_pressures_within_the_zeroing_uncertainty(
    write_protocol, tmp_path
):
    """On a vessel that distends and contracts (at 0 V its closed sides would not stay at the
    level), opened to 2 cmH2O for the zeroing: the offsets are measured, and the offset-free
    loop (authors' model) holds the true dP and Pavg within 4 standard errors of the zeroing
    (its scatter over its readings) of the references; unzeroed, the true dP is off by the
    offsets' difference."""
    offsets = (0.2, -0.2)

    def hold(zeroing: dict, name: str):
        data = small_protocol(
            {"name": "hold", "duration_s": 4, "dP": 0.5, "Pavg": 3},
            rig={"sensor_offset_cmH2O": list(offsets)},
            zeroing=zeroing,
            controller={"kind": "offset_free", "model": "reference"},
        )
        run_dir = acquire(
            write_protocol(data, f"{name}.yaml"), tmp_path / name, progress=False
        ).run_dir
        truth, _ = read_table(run_dir / "truth.bin")
        last = truth.t_true_s.values > truth.t_true_s.values[-1] - 2.0
        error = (truth.dP.values[last].mean() - 0.5, truth.Pavg.values[last].mean() - 3.0)
        return read_metadata(run_dir), np.array(error)

    meta, error = hold({"enabled": True, "duration_s": 1.0, "level_cmH2O": 2.0}, "zeroed")
    np.testing.assert_allclose(meta["sensor_offsets_cmH2O"], offsets, atol=OFFSET_TOLERANCE_CMH2O)
    zeroing = meta["sensor_zeroing"]
    # each offset is a mean of n readings: standard error std / sqrt(n); dP is their
    # difference, Pavg half their sum
    s1, s2 = np.array(zeroing["std_cmH2O"]) / np.sqrt(zeroing["n_samples"])
    standard_error = np.hypot(s1, s2) * np.array([1.0, 0.5])
    assert np.all(np.abs(error) <= 4 * standard_error + LOOP_RESIDUAL_CMH2O), error
    _, unzeroed = hold({"enabled": False}, "plain")
    assert unzeroed[0] == pytest.approx(-(offsets[0] - offsets[1]), abs=0.01)


def test_a_rig_without_offsets_runs_unchanged_by_default(write_protocol, tmp_path):
    """Default protocols do not zero: the backend is not wrapped and no reading changes."""
    data = small_protocol()
    base = acquire(write_protocol(data), tmp_path / "a", progress=False).run_dir
    data["zeroing"] = {"offsets_cmH2O": [0.0, 0.0]}
    zeroed = acquire(write_protocol(data, "z.yaml"), tmp_path / "b", progress=False).run_dir
    a, _ = read_table(base / "control.bin")
    b, _ = read_table(zeroed / "control.bin")
    np.testing.assert_array_equal(a.to_numpy(), b.to_numpy())


@pytest.mark.parametrize(
    ("rig", "sensor", "why"),
    [
        ({"sensor_noise_counts": 30}, "p1", "unstable"),
        ({"sensor_drift_cmH2O_per_s": [0.0, 0.5]}, "p2", "drifts"),
        ({"sensor_offset_cmH2O": [9.0, 0.0]}, "p1", "offset of"),
    ],
)
def test_an_unstable_sensor_stops_the_run_before_its_first_tick(
    write_protocol, tmp_path, rig, sensor, why
):
    path = write_protocol(zeroing_protocol(rig=rig))
    out = tmp_path / "run"
    with pytest.raises(ZeroingRefused, match=rf"sensor {sensor} .*{why}") as info:
        acquire(path, out, progress=False)
    assert str(out) in str(info.value)
    meta = read_metadata(out)
    assert meta["status"] == "aborted" and f"sensor {sensor}" in meta["reason"]
    assert meta["sensor_offsets_cmH2O"] is None and meta["ticks"] == 0
    control, _ = read_table(out / "control.bin")
    assert len(control) == 0  # not one control tick: the drives stayed at 0 V
    assert read_events(out / "events.jsonl")[-1]["kind"] == "safe_state"


def test_the_command_refuses_an_unstable_sensor_in_one_line(write_protocol, tmp_path, capsys):
    path = write_protocol(zeroing_protocol(rig={"sensor_noise_counts": 30}))
    code = acquire_main([str(path), "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "elps-acquire: zeroing: sensor p1" in err


def test_stored_offsets_apply_without_measuring(write_protocol, tmp_path):
    path = write_protocol(zeroing_protocol({"enabled": False, "offsets_cmH2O": list(OFFSETS)}))
    run = acquire(path, tmp_path / "run", progress=False).run_dir
    meta = read_metadata(run)
    assert meta["sensor_offsets_cmH2O"] == list(OFFSETS)
    assert meta["sensor_zeroing"]["source"] == "protocol"
    np.testing.assert_allclose(sensor_error_cmH2O(run), 0, atol=OFFSET_TOLERANCE_CMH2O)
    assert "zeroing" not in {e["kind"] for e in read_events(run / "events.jsonl")}


def test_offsets_from_a_previous_run_are_read_from_its_metadata(write_protocol, tmp_path):
    first = acquire(write_protocol(zeroing_protocol()), tmp_path / "first", progress=False)
    measured = read_metadata(first.run_dir)["sensor_offsets_cmH2O"]
    path = write_protocol(zeroing_protocol({"enabled": False, "offsets_from": "first"}), "b.yaml")
    protocol = load_protocol(path)
    assert protocol.zeroing.offsets_cmH2O == tuple(measured)
    assert protocol.zeroing.offsets_from == str((tmp_path / "first").resolve())
    run = acquire(path, tmp_path / "second", progress=False).run_dir
    meta = read_metadata(run)
    assert meta["sensor_offsets_cmH2O"] == measured
    assert meta["sensor_zeroing"]["source"] == str((tmp_path / "first").resolve())


@pytest.mark.parametrize(
    ("zeroing", "expected"),
    [
        ({"offsets_cmH2O": [0.1, 0.2]}, r"zeroing\.offsets_cmH2O: stored offsets given while"),
        ({"enabled": False, "offsets_from": "nowhere"}, r"zeroing\.offsets_from: .*nowhere"),
        ({"enabled": False, "offsets_cmH2O": [6.0, 0.0]}, r"zeroing\.offsets_cmH2O: .*at most"),
        ({"duration_s": 0}, r"zeroing\.duration_s"),
    ],
)
def test_bad_zeroing_sections_are_refused_with_the_field(write_protocol, zeroing, expected):
    with pytest.raises(ProtocolError, match=expected):
        load_protocol(write_protocol(zeroing_protocol(zeroing)))


def test_offsets_from_a_run_that_did_not_zero_are_refused(write_protocol, tmp_path):
    acquire(write_protocol(small_protocol()), tmp_path / "plain", progress=False)
    path = write_protocol(zeroing_protocol({"enabled": False, "offsets_from": "plain"}), "b.yaml")
    with pytest.raises(ProtocolError, match=r"sensor_offsets_cmH2O is None; expected the two"):
        load_protocol(path)


def test_the_board_mpc_cannot_apply_offsets():
    with pytest.raises(InputError, match="mode c runs the MPC on the board"):
        check_zeroing_backend(ZeroingConfig(enabled=True), board_mpc=True)
    check_zeroing_backend(ZeroingConfig(enabled=True), board_mpc=False)
    check_zeroing_backend(ZeroingConfig(), board_mpc=True)


# --- the same over the emulators -------------------------------------------------------------


def run_over(emulator, path, out, backend: str, **options) -> object:
    """Acquire ``path`` over ``emulator`` (served in a thread); check that the run completed
    and measured the rig's true offsets; its run directory."""
    emulator.start()
    opts = SerialOptions(port=emulator.port, timeout_s=2.0, **options)
    try:
        run = acquire(path, out, backend=backend, serial_options=opts, progress=False)
    finally:
        emulator.stop()
    assert run.outcome.status == "completed"
    offsets = read_metadata(run.run_dir)["sensor_offsets_cmH2O"]
    # (the uno32 board prints pressures to 0.001 cmH2O)
    np.testing.assert_allclose(offsets, OFFSETS, atol=OFFSET_TOLERANCE_CMH2O)
    return run.run_dir


def test_zeroing_over_the_link_emulator_measures_the_true_offsets(write_protocol, tmp_path):
    path = write_protocol(zeroing_protocol())
    run_dir = run_over(LinkEmulator(load_protocol(path)), path, tmp_path / "link", "link")
    control, _ = read_table(run_dir / "control.bin")
    assert len(control) == 320  # the zeroing's ticks come before the protocol's, not in place


def test_zeroing_over_the_uno32_emulator_in_mode_i(write_protocol, tmp_path):
    """The board counts the zeroing's ticks too: it ends with Done! after the last one."""
    path = write_protocol(zeroing_protocol(controller={"model": "rig"}))
    emulator = Uno32Emulator(load_protocol(path), start_delay_s=0)
    run_dir = run_over(emulator, path, tmp_path / "i", "uno32", uno32_mode="i", reset_wait_s=0.3)
    assert "Done!" in {e["message"] for e in read_events(run_dir / "events.jsonl")}
