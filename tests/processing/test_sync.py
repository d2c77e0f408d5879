"""Clock synchronisation: synthetic clocks with known offset, drift and delays, and a
simulated run with offsets and 100 ppm drift on both the device and the camera."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
import yaml
from conftest import small_protocol

from elps.errors import InputError
from elps.processing.pipeline import process_run
from elps.processing.reader import read_run
from elps.processing.sync import (
    ClockFit,
    ClockRateError,
    device_clock,
    dropped_frame_count,
    fit_clock,
    fit_frames,
    to_ticks,
)


def _clock(n=20000, rate_hz=160.0, offset_s=1234.5, drift_ppm=100.0, seed=0):
    """True times, the clock's readings (us resolution) and arrivals with one-sided delays."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    clock = np.round((offset_s + (1 + drift_ppm * 1e-6) * t) * 1e6) * 1e-6
    arrival = t + 0.0005 + rng.exponential(0.0003, n)
    return t, clock, arrival


def test_lower_envelope_recovers_offset_drift_and_event_times():
    t, clock, arrival = _clock()
    fit = fit_clock(clock, arrival, latency_s=0.0005)
    assert fit.drift_ppm == pytest.approx(100.0, abs=0.05)
    assert fit.offset_s == pytest.approx(1234.5, abs=1e-5)
    error = fit.to_host(clock) - t
    assert np.max(np.abs(error)) < 2e-5  # the fastest deliveries pin the line to ~us
    assert fit.residual_min_s == pytest.approx(0.0, abs=1e-12)  # a support line
    assert fit.residual_median_s == pytest.approx(0.0003 * np.log(2), rel=0.1)
    # above the support line the residuals are the exponential delays: quantile q at
    # -0.3 ms ln(1 - q), RMS sqrt(2) x 0.3 ms
    assert fit.residual_p99_s == pytest.approx(0.0003 * np.log(100), rel=0.1)
    assert fit.residual_rms_s == pytest.approx(0.0003 * np.sqrt(2), rel=0.1)


def test_lower_envelope_ignores_impossible_early_arrivals_and_long_delays():
    t, clock, arrival = _clock(seed=1)
    arrival = arrival.copy()
    arrival[::997] -= 0.05  # glitches: arrived before they were sent
    arrival[5::301] += 0.2  # a stalled link: late, which is legitimate
    fit = fit_clock(clock, arrival, latency_s=0.0005)
    assert fit.n_outliers == len(arrival[::997])
    good = np.ones(t.size, bool)
    good[::997] = False
    assert np.max(np.abs(fit.to_host(clock[good]) - t[good])) < 2e-5


def test_a_central_fit_would_be_biased_by_one_sided_delays():
    t, clock, arrival = _clock(seed=2)
    central = fit_clock(clock, arrival, method="robust_ls", latency_s=0.0005)
    lower = fit_clock(clock, arrival, method="lower", latency_s=0.0005)
    bias = np.mean(central.to_host(clock) - t)
    assert bias == pytest.approx(0.0003, rel=0.1)  # the mean of the exponential delay
    assert abs(np.mean(lower.to_host(clock) - t)) < 0.1 * bias


def test_camera_frames_dejittered_by_the_counter_and_dropped_frames_bridged():
    rng = np.random.default_rng(3)
    n, fps = 3000, 30.0
    index = np.arange(n)
    keep = rng.random(n) > 0.01
    index = index[keep]
    t_exp = 0.37 + index / (fps * (1 + 100e-6))  # true exposure times
    camera = -3.2 + (1 + 100e-6) * t_exp + np.clip(rng.normal(0, 0.002, index.size), -0.006, 0.006)
    arrival = t_exp + 0.012 + np.abs(rng.normal(0, 0.001, index.size))
    sync = fit_frames(index, camera, arrival, latency_s=0.012, fps=fps)
    assert sync.dropped_frames == n - keep.sum()
    assert sync.counter is not None
    assert sync.counter.residual_rms_s == pytest.approx(0.002, rel=0.1)  # the stamp jitter
    assert sync.camera.drift_ppm == pytest.approx(100.0, abs=3.0)
    error = sync.exposure_host_s(index, camera) - t_exp
    assert np.max(np.abs(error)) < 1e-4
    raw = sync.camera.to_host(camera) - t_exp  # using the jittered stamps directly
    assert np.std(raw) > 10 * np.std(error)


def test_irregular_camera_falls_back_to_raw_timestamps(caplog):
    rng = np.random.default_rng(4)
    t_exp = np.cumsum(rng.uniform(0.01, 0.06, 500))  # triggered, not free-running
    index = np.arange(500)
    arrival = t_exp + 0.012 + np.abs(rng.normal(0, 0.0005, 500))
    sync = fit_frames(index, t_exp + 5.0, arrival, latency_s=0.012, fps=30.0)
    assert sync.counter is None and "raw timestamps" in caplog.text
    assert np.max(np.abs(sync.exposure_host_s(index, t_exp + 5.0) - t_exp)) < 1e-3


def test_to_ticks_interpolates_bridges_drops_and_leaves_long_gaps_empty():
    t_frames = np.r_[np.arange(0, 1, 1 / 30), np.arange(2, 3, 1 / 30)]
    t_frames = np.delete(t_frames, 10)  # one dropped frame: bridged
    values = 100 + 10 * t_frames
    ticks = np.arange(0, 3, 1 / 160)
    out = to_ticks(t_frames, values, ticks, max_gap_s=0.25)
    first_end, last = 29 / 30, 2 + 29 / 30
    inside = (ticks <= first_end) | ((ticks >= 2) & (ticks <= last))
    np.testing.assert_allclose(out[inside], 100 + 10 * ticks[inside])
    assert np.all(np.isnan(out[(ticks > 1.0) & (ticks < 2.0)]))  # the 1 s gap is not bridged
    both = to_ticks(t_frames, np.column_stack([values, 2 * values]), ticks)
    np.testing.assert_allclose(both[:, 1], 2 * out, equal_nan=True)


def test_bad_input_is_refused():
    with pytest.raises(InputError, match="at least 2"):
        fit_clock([1.0], [1.0])
    with pytest.raises(InputError, match="method"):
        fit_clock([0.0, 1.0], [0.0, 1.0], method="mean")
    with pytest.raises(InputError, match="increasing"):
        dropped_frame_count([0, 2, 1])
    with pytest.raises(InputError, match="one per frame"):
        to_ticks([0.0, 1.0], [1.0, 2.0, 3.0], [0.5])


def _lockstep(n=6400, rate_hz=160.0, host_s_per_tick=0.00043, seed=5):
    """A lockstep rehearsal: the device clock (offset 12.5 s) advances a tick per tick while
    the host, which paces it, spends ``host_s_per_tick`` on each (40 s of ticks in 2.75 s)."""
    rng = np.random.default_rng(seed)
    clock = 12.5 + np.arange(n) / rate_hz
    arrival = 0.003 + np.cumsum(rng.exponential(host_s_per_tick, n))
    return clock, arrival


def test_a_clock_fit_that_would_squeeze_the_run_is_refused():
    """40 s of device clock arriving over 2.75 s of host time is no drift (a rate of 1/15):
    the fit is refused, naming the run, rather than squeezing 40 s into 2.75 s."""
    clock, arrival = _lockstep()
    with pytest.raises(ClockRateError) as refused:
        fit_clock(clock, arrival, name="device", source="runs/rehearsal")
    message = str(refused.value)
    assert message.startswith("runs/rehearsal: device clock: 39.99 s of it passed in 2.7")
    assert "rate 0.06" in message and "did not run together" in message
    assert isinstance(refused.value, InputError)  # the command line's one-line message
    _, clock, arrival = _clock(drift_ppm=-1800.0)  # an emulator behind its timer by 0.18 %
    assert fit_clock(clock, arrival).drift_ppm == pytest.approx(-1800.0, abs=0.1)
    slow = 0.5 * clock  # a clock at half the rate, explicitly allowed
    rate = fit_clock(slow, arrival, max_rate_error=None).rate
    assert rate == pytest.approx(2.0 / (1 - 1800e-6), rel=1e-6)
    assert fit_clock(np.arange(100), np.arange(100) / 30, clock_unit="frame").rate > 0


def test_a_lockstep_run_is_timed_by_its_device_clock():
    """``pacing: lockstep``: the ticks are the device clock, the first at its arrival less the
    latency; no fit is made (rate 1, NaN residuals). Without the pacing the same times are
    refused with what to do; an unknown pacing is an input error."""
    clock, arrival = _lockstep()
    fit = device_clock(clock, arrival, pacing="lockstep", latency_s=0.0005, source="run")
    t = fit.to_host(clock)
    assert t[0] == pytest.approx(arrival[0] - 0.0005, abs=1e-12)
    np.testing.assert_allclose(np.diff(t), 1 / 160, atol=1e-9)
    assert t[-1] - t[0] == pytest.approx(40.0 - 1 / 160, abs=1e-9)
    assert fit.method == "device" and fit.rate == 1.0 and np.isnan(fit.residual_p99_s)
    with pytest.raises(ClockRateError, match=r'"pacing": "lockstep" to runs/x/metadata.json'):
        device_clock(clock, arrival, pacing=None, source="runs/x")
    with pytest.raises(ClockRateError, match="elps-emulate without --realtime"):
        device_clock(clock, arrival, pacing="realtime", source="runs/x")
    with pytest.raises(InputError, match="pacing 'fast'; expected one of realtime, lockstep"):
        device_clock(clock, arrival, pacing="fast")
    t_true, clock, arrival = _clock()
    fitted = device_clock(clock, arrival, pacing="realtime", latency_s=0.0005)
    assert fitted.method == "lower"
    assert np.max(np.abs(fitted.to_host(clock) - t_true)) < 2e-5


@pytest.fixture(scope="module")
def offset_run(tmp_path_factory):
    """A simulated run whose device and camera clocks are offset and drift by 100 ppm."""
    from elps.acquisition.session import acquire

    data = small_protocol(
        {"name": "flow", "duration_s": 12, "dP": 1, "Pavg": 3},
        camera=True,
        rig={"device_clock_offset_s": 4321.0, "device_clock_drift_ppm": 100.0},
    )
    data["camera"].update(clock_offset_s=-250.0, clock_drift_ppm=-100.0, drop_probability=0.02)
    tmp = tmp_path_factory.mktemp("sync")
    path = tmp / "protocol.yaml"
    path.write_text(yaml.safe_dump(data))
    return acquire(path, tmp / "run", progress=False).run_dir


def test_simulated_run_aligned_within_1_ms(offset_run):
    result = process_run(offset_run, diameter="truth", write=False)
    sync = result.sync
    assert sync["device"]["drift_ppm"] == pytest.approx(100.0, abs=1.0)
    assert sync["tick_error"]["max_abs_s"] <= 1e-3  # acceptance: <= 1 ms
    assert sync["frame_error"]["max_abs_s"] <= 1e-3
    run = read_run(offset_run)
    assert sync["dropped_frames"] == int(run.frame_truth["dropped"].sum())
    assert sync["dropped_frames"] > 0
    # every frame time is its true exposure on the host clock
    np.testing.assert_allclose(result.frames["t_s"], result.frames["true_t_s"], atol=1e-3)


def test_without_the_fixed_latencies_the_error_is_those_latencies(offset_run):
    result = process_run(
        offset_run, diameter="none", write=False, device_latency_s=0.0, camera_latency_s=0.0
    )
    assert result.sync["tick_error"]["mean_s"] == pytest.approx(0.0005, abs=1e-4)
    assert result.sync["frame_error"]["mean_s"] == pytest.approx(0.012, abs=5e-4)


def test_a_device_clock_without_latency_maps_its_first_reading_onto_its_arrival():
    """No ``latency_s`` given: none is subtracted, the first reading is its arrival."""
    fit = ClockFit.device_time(np.array([12.5, 12.75, 13.0]), np.array([0.003, 0.1, 0.2]))
    assert fit.latency_s == 0.0
    np.testing.assert_allclose(fit.to_host([12.5, 13.0]), [0.003, 0.503], atol=1e-12)


def test_clock_and_host_times_must_be_one_dimensional():
    """Two (2, 3) arrays have one shape but are no (n,) series of times."""
    grid = np.arange(6.0).reshape(2, 3)
    with pytest.raises(InputError, match=r"one shape \(n,\), got \(2, 3\), \(2, 3\)"):
        fit_clock(grid, grid)
    with pytest.raises(InputError, match=r"one shape \(n,\)"):
        ClockFit.device_time(grid, grid)


def test_a_frame_counter_fit_read_back_from_json_is_still_a_frame_period():
    """``as_dict`` of a counter fit rebuilt from its saved fields (as a reader of sync.json
    would) gives ``frame_period_s`` = the rate, not a drift and offset in s."""
    index = np.arange(300)
    camera = 0.5 + index / 30.0
    fit = fit_clock(index, camera, name="counter", method="robust_ls", clock_unit="frame")
    rebuilt = ClockFit(**json.loads(json.dumps(asdict(fit))))
    saved = rebuilt.as_dict()
    assert saved["frame_period_s"] == pytest.approx(1 / 30.0, rel=1e-9)
    assert "drift_ppm" not in saved and "offset_s" not in saved
