"""A run acquired through the link backend, with the link emulator as the device, and
processed: the link's one-tick command delay is the valve delay of Eq. 9; the processed flow
agrees with a recomputation from the run's raw table and with the simulator's truth of the
same run made in process (a lockstep link run and an in-process run with the link's delay
hold the same data, tests/acquisition/hardware/test_emulator.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

import elps
from elps.acquisition.hardware.emulator import LinkEmulator
from elps.acquisition.protocol import load_protocol, sample_protocol_path
from elps.acquisition.session import SerialOptions, acquire
from elps.cli import process_main
from elps.processing.pipeline import open_processed, process_run

STAGE_S = 12.0
TOGGLE_MM = 2.0
"""The valve rule's threshold, lowered from the rig's 15 mm so that the valve switches in
most windows: the valve delay then changes every such window's Eq. 9 flow."""
REPLY_TIMEOUT_S = 10.0
"""The host's sample timeout: generous, so that a loaded machine is slow, not failing."""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(link run dir, in-process twin run dir): the fig4 stages at STAGE_S each, no camera,
    the rig's own model and the paper's law (the gains of every backend alike)."""
    tmp = tmp_path_factory.mktemp("link_run")
    data = yaml.safe_load(sample_protocol_path("fig4_triad").read_text())
    data["camera"] = {"enabled": False}
    data["controller"] = {"model": "rig", "kind": "paper"}
    data["rig"] = {"valve_toggle_mm": TOGGLE_MM}
    for stage in data["stages"]:
        stage["duration_s"] = STAGE_S
    path = tmp / "fig4.yaml"
    path.write_text(yaml.safe_dump(data))
    emulator = LinkEmulator(load_protocol(path))
    thread = emulator.start()
    options = SerialOptions(port=emulator.port, reset_wait_s=0.3, timeout_s=REPLY_TIMEOUT_S)
    try:
        link = acquire(path, tmp / "link", backend="link", serial_options=options, progress=False)
    finally:
        emulator.stop()
        thread.join(REPLY_TIMEOUT_S)
    assert link.outcome.status == "completed"
    twin = acquire(path, tmp / "twin", command_delay_ticks=1, progress=False)
    return link.run_dir, twin.run_dir


@pytest.fixture(scope="module")
def processed(runs):
    return process_run(runs[0], write=False, progress=False)


def eq9_by_hand(run_dir, windows, area_mm2: float, delay_ticks: int) -> np.ndarray:
    """Eq. 9 per window from the raw control table: Q = A / 2 * sum of
    delta * (dx1 - dx2) / duration, where increment k (tick k to k + 1) has the valve state
    logged ``delay_ticks`` earlier (delta -1 while it is on), in µL/min."""
    ds = elps.open_run(run_dir)
    x1, x2, valve = ds.x1.values, ds.x2.values, ds.valve.values > 0.5
    acting = np.r_[[valve[0]] * delay_ticks, valve[: len(valve) - delay_ticks]]
    q = []
    for start, stop, duration_s in zip(
        windows.tick_start, windows.tick_stop, windows.duration_s, strict=True
    ):
        k = np.arange(start, stop)
        delta = np.where(acting[k], -1.0, 1.0)
        dx_mm = (x1[k + 1] - x1[k]) - (x2[k + 1] - x2[k])
        q.append(area_mm2 * np.sum(delta * dx_mm) / (2 * duration_s) * 60)
    return np.array(q)


def test_the_link_run_says_its_command_delay_and_processing_uses_it(runs, processed):
    meta = json.loads((runs[0] / "metadata.json").read_text())
    assert meta["backend"] == "link" and meta["command_delay_ticks"] == 1
    assert processed.attrs["backend"] == "link" and processed.attrs["valve_delay_ticks"] == 1
    # one window of 5 s in each whole 5 s of each stage, each on its stage's ticks
    assert list(processed.windows.stage) == [0, 0, 1, 1, 2, 2]
    np.testing.assert_allclose(processed.windows.duration_s, 5.0, atol=1 / 160)


def test_eq9_flow_takes_the_valve_state_one_tick_late(runs, processed):
    """Q_eq9 of every window equals Eq. 9 computed here from x1, x2 and the valve with the
    state logged one tick before each increment; without the delay it would differ in every
    window where the valve switched."""
    windows = processed.windows
    assert (windows.valve_switches > 0).sum() >= 4
    area = processed.attrs["hydraulics"]["plunger_area_mm2"]
    delayed = eq9_by_hand(runs[0], windows, area, delay_ticks=1)
    np.testing.assert_allclose(windows.Q_eq9, delayed, rtol=1e-9)
    undelayed = eq9_by_hand(runs[0], windows, area, delay_ticks=0)
    switched = windows.valve_switches.to_numpy() > 0
    assert np.all(np.abs(undelayed - delayed)[switched] > 1e-3 * np.abs(delayed[switched]))
    np.testing.assert_allclose(undelayed[~switched], delayed[~switched], rtol=1e-9)


def test_processed_flow_agrees_with_the_truth_of_the_same_run(runs, processed):
    """The in-process twin holds the link run's data tick for tick, and beside it the
    simulator's truth: the link run's compliance-corrected window flows are within 3 % of the
    true mean vessel flow (1.6 % at most here) and its per-tick flow within 8 % RMS of the
    true flow (4 % here). Eq. 9 alone, without the flow stored in the compliance, is within
    6 % (4.9 %)."""
    link, twin = (elps.open_run(r) for r in runs)
    for name in ("x1", "x2", "valve", "p1", "p2"):
        np.testing.assert_allclose(link[name].values, twin[name].values, atol=1e-9, err_msg=name)
    truth = process_run(runs[1], write=False, progress=False)
    true_q = truth.windows.true_Q_mean.to_numpy()
    np.testing.assert_allclose(processed.windows.Q_mean, true_q, rtol=0.03)
    np.testing.assert_allclose(processed.windows.Q_eq9, true_q, rtol=0.06)
    true_inst = truth.ticks.true_Q_vessel.to_numpy()
    q_err = processed.ticks.Q_inst.to_numpy() - true_inst
    assert np.sqrt(np.mean(q_err**2)) < 0.08 * np.sqrt(np.mean(true_inst**2))


def test_elps_process_writes_the_link_runs_results(runs, processed):
    """``elps-process`` on the link run: exit 0, and the windows it wrote are the ones above
    (the valve delay is taken from the run, not from an option)."""
    assert process_main([str(runs[0]), "--quiet"]) == 0
    windows = open_processed(runs[0])["windows"].to_dataset()
    np.testing.assert_allclose(windows["Q_eq9"].values, processed.windows.Q_eq9, rtol=1e-12)
