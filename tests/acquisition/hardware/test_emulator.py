"""End to end through pseudo-terminals: ``elps-emulate`` as the device, ``elps-acquire`` as the
host, pyserial between them; the data agree with in-process simulator runs of the same seed."""

from __future__ import annotations

import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np
import pytest
import yaml
from conftest import small_protocol

import elps
from elps.acquisition.hardware.emulator import LinkEmulator, Uno32Emulator, next_tick_due_s
from elps.acquisition.hardware.link import (
    HELLO_FLAG_LOCKSTEP,
    STATUS_CMD_MISSED,
    STATUS_OVERRUN,
    STATUS_WATCHDOG,
    Command,
    FrameReader,
    Hello,
    HelloAck,
    Sample,
    Start,
    decode_frame,
    parse_message,
)
from elps.acquisition.hardware.uno32 import Uno32Port, status_pacing
from elps.acquisition.protocol import load_protocol, sample_protocol_path
from elps.acquisition.session import SerialOptions, acquire
from elps.cli import acquire_main
from elps.processing.pipeline import process_run
from elps.runs import run_metadata

PRINT_QUANTUM = 0.0005  # the firmware prints %.3f
EXACT = ("tick", "stage", "dP_ref", "Pavg_ref", "x1", "x2", "valve", "flags", "t_device_s")
FLOAT = ("dP", "Pavg", "dP_hat", "Pavg_hat", "u1", "u2", "p1", "p2")
PRINTED = ("dP_ref", "Pavg_ref", "dP", "Pavg", "u1", "u2", "x1", "x2", "p1", "p2")
REPLY_TIMEOUT_S = 10.0
"""Longest wait for a reply that must come (a sample, a HELLO_ACK): generous, so that a
loaded machine is slow, not failing; a reply that never comes still fails the test."""
SILENT_TICK_S = 0.5
"""Lockstep: how long the device waits for a command before it ticks without one. The
watchdog tests' silences last this per tick (a few ticks a test) and their answers must
beat it: half a second, so that a test descheduled on a loaded machine still answers in
time (at 0.1 s, a pause of the test's thread longer than that is a 'command missed' the
test did not cause)."""


def fig4(write_protocol, stage_s: float | None) -> object:
    """The shipped fig4 protocol, stages shortened to ``stage_s``, no camera, and the rig's
    own model and the paper's law (what the board runs) on every backend (so that all runs use
    the same gains)."""
    data = yaml.safe_load(sample_protocol_path("fig4_triad").read_text())
    data["camera"] = {"enabled": False}
    data["controller"] = {"model": "rig", "kind": "paper"}
    if stage_s is not None:
        for stage in data["stages"]:
            stage["duration_s"] = stage_s
    return write_protocol(data)


class EmulatorProcess:
    """``python -m elps.cli emulate ...`` in a subprocess; ``port`` is what it printed."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "elps.cli", "emulate", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.port = self.proc.stdout.readline().strip()
        assert self.port.startswith("/dev/pts/"), self.proc.stderr.read()

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


def run_over(kind: str, path, out, *emulator_args: str) -> object:
    emulator = EmulatorProcess(kind, str(path), *emulator_args)
    try:
        argv = [str(path), "--backend", kind, "--port", emulator.port, "--out", str(out)]
        argv += ["--quiet", "--reset-wait-s", "0.5", "--timeout-s", str(REPLY_TIMEOUT_S)]
        assert acquire_main(argv) == 0
    finally:
        emulator.close()
    return elps.open_run(out)


def assert_link_equals_sim(link, sim) -> None:
    assert link.sizes["time"] == sim.sizes["time"]
    for name in EXACT:
        np.testing.assert_array_equal(link[name].values, sim[name].values, err_msg=name)
    for name in FLOAT:  # raw counts -> cmH2O by another formula: last-bit differences
        np.testing.assert_allclose(link[name].values, sim[name].values, atol=1e-9, err_msg=name)


def test_link_run_equals_the_in_process_run_with_the_links_delay(write_protocol, tmp_path):
    path = fig4(write_protocol, 4)
    link = run_over("link", path, tmp_path / "link")
    sim = elps.open_run(
        acquire(path, tmp_path / "sim", command_delay_ticks=1, progress=False).run_dir
    )
    assert link.attrs.get("backend", "link") == "link"
    assert link.attrs["pacing"] == "lockstep" and sim.attrs["pacing"] == ""
    assert_link_equals_sim(link, sim)
    assert link.sizes["time"] == 3 * 4 * 160


def test_uno32_run_equals_the_in_process_run_to_the_printed_digit(write_protocol, tmp_path):
    """Board arithmetic in float64 (float32 gains from the header): every printed number is
    the simulator's to within the %.3f print quantum; the board paced by the host used the
    references of the right ticks."""
    path = fig4(write_protocol, 4)
    board = run_over(
        "uno32", path, tmp_path / "uno32", "--start-delay-s", "0", "--board-float", "64"
    )
    sim = elps.open_run(acquire(path, tmp_path / "sim", progress=False).run_dir)
    assert board.sizes["time"] == sim.sizes["time"] == 3 * 4 * 160
    assert run_metadata(board)["pacing"] == "lockstep"
    for name in ("tick", "stage", "valve"):
        np.testing.assert_array_equal(board[name].values, sim[name].values, err_msg=name)
    for name in PRINTED:
        err = np.abs(board[name].values - sim[name].values).max()
        assert err <= PRINT_QUANTUM + 1e-9, (name, err)
    assert np.isnan(board.dP_hat.values).all()  # the board does not print its estimate


def test_host_control_through_mode_i_tracks_like_the_delayed_sim(write_protocol, tmp_path):
    """Mode i: the host runs the MPC, the board applies each pair at its next tick. The host
    sees p and x rounded to %.3f, so the run departs from the simulator's by a few print
    quanta only."""
    path = write_protocol(
        {
            "name": "mode_i",
            "seed": 3,
            "camera": {"enabled": False},
            "controller": {"model": "rig"},
            "stages": [{"name": "a", "duration_s": 3, "dP": 1.0, "Pavg": 3}],
        }
    )
    emulator = Uno32Emulator(load_protocol(path), start_delay_s=0)
    emulator.start()
    opts = SerialOptions(
        port=emulator.port, uno32_mode="i", reset_wait_s=0.3, timeout_s=REPLY_TIMEOUT_S
    )
    run = acquire(path, tmp_path / "i", backend="uno32", serial_options=opts, progress=False)
    emulator.stop()
    assert run.outcome.status == "completed"
    board = elps.open_run(run.run_dir)
    sim = elps.open_run(
        acquire(path, tmp_path / "sim", command_delay_ticks=1, progress=False).run_dir
    )
    for name in ("p1", "p2", "x1", "x2"):
        assert np.abs(board[name].values - sim[name].values).max() < 0.05, name
    assert abs(float(board.dP[-160:].mean()) - 1.0) < 0.05


def test_a_lockstep_rehearsal_is_processed_on_the_device_clock(write_protocol, tmp_path):
    """The README's rehearsal: ``elps-emulate link`` (lockstep, the default) and
    ``elps-acquire --backend link``. The 12 s protocol passes in a fraction of that on the
    host; the run records ``pacing: lockstep`` and processing times its ticks by the device
    clock (one tick per period, whatever the host's times), so they span the protocol and
    each 6 s stage holds its 5 s window."""
    path = write_protocol(
        small_protocol(
            {"name": "rest", "duration_s": 6, "dP": 0, "Pavg": 3},
            {"name": "flow", "duration_s": 6, "dP": 1, "Pavg": 3},
        )
    )
    rehearsal = run_over("link", path, tmp_path / "rehearsal")
    assert run_metadata(rehearsal)["pacing"] == "lockstep"
    # elps.open_run's time axis is the device's clock too (the README's plotting snippet),
    # however long the host took (how much faster than real time: bench_link.py)
    device_s = rehearsal.t_device_s.values - float(rehearsal.t_device_s[0])
    np.testing.assert_allclose(device_s, np.arange(12 * 160) / 160, atol=1e-6)
    np.testing.assert_allclose(rehearsal.time.values - float(rehearsal.time[0]), device_s)
    result = process_run(tmp_path / "rehearsal", write=False, progress=False)
    t_s = result.ticks["t_s"].to_numpy()
    np.testing.assert_allclose(t_s - t_s[0], device_s, atol=1e-9)
    assert any(n.startswith("lockstep run") for n in result.attrs["notes"])
    assert result.sync["device"]["method"] == "device"
    windows = result.windows
    assert list(windows["stage_name"]) == ["rest", "flow"]
    np.testing.assert_allclose(windows["t_start_s"] - t_s[0], [0, 6], atol=2 / 160)
    np.testing.assert_allclose(windows["t_end_s"] - windows["t_start_s"], 5, atol=2 / 160)
    assert not [n for n in result.attrs["notes"] if "no window" in n]


def test_a_realtime_link_run_records_its_pacing_and_is_fitted(write_protocol, tmp_path):
    """``--realtime``: the device ticks on its timer, the run says ``pacing: realtime`` and
    processing fits the device clock onto the host's (rate 1 within the emulator's timing)."""
    path = write_protocol(small_protocol({"name": "a", "duration_s": 1.5, "dP": 0, "Pavg": 3}))
    emulator = LinkEmulator(load_protocol(path), realtime=True, watchdog_ticks=255)
    emulator.start()
    opts = SerialOptions(port=emulator.port, timeout_s=REPLY_TIMEOUT_S)
    try:
        run = acquire(path, tmp_path / "rt", backend="link", serial_options=opts, progress=False)
    finally:
        emulator.stop()
    assert run.outcome.status == "completed"
    assert run_metadata(elps.open_run(run.run_dir))["pacing"] == "realtime"
    device = process_run(run.run_dir, write=False, progress=False).sync["device"]
    assert device["method"] == "lower" and abs(device["rate"] - 1) < 0.01


@pytest.mark.parametrize("realtime", [False, True])
def test_hello_ack_says_whether_the_emulator_ticks_in_lockstep(realtime):
    """A 1.1 host learns the pacing from HELLO_ACK's flags; a 1.0 host gets the 1.0 layout."""
    emulator = LinkEmulator(_idle_protocol(), realtime=realtime, watchdog_ticks=255)
    with link_session(emulator) as (port, receive, ack):
        assert (ack.version_major, ack.version_minor) == (1, 1)
        assert ack.flags == (0 if realtime else HELLO_FLAG_LOCKSTEP)
        port.write(Hello(1, 0).frame())
        old = receive(HelloAck)
        assert (old.version_minor, old.flags, len(old.to_payload())) == (0, 0, 23)


@pytest.mark.parametrize("realtime", [False, True])
def test_the_uno32_emulator_says_its_pacing_in_a_status_line(realtime):
    emulator = Uno32Emulator(_idle_protocol(), realtime=realtime)
    emulator.start()
    board = Uno32Port(emulator.port, reset_wait_s=0.3)
    try:
        lines = board.open()
    finally:
        board.close()
        emulator.stop()
    expected = "realtime" if realtime else "lockstep"
    assert f"Pacing: {expected}" in lines and board.pacing == expected
    assert status_pacing(["Ready: send d, i or c"]) == "realtime"  # the real board's timer


@contextmanager
def link_session(emulator: LinkEmulator):
    """Serve ``emulator`` in a thread, open its port, shake hands and START; yields the port,
    ``receive(kind)`` (the next message of that kind, within ``REPLY_TIMEOUT_S``) and the
    HELLO_ACK. On exit the port closes and the emulator stops."""
    import serial

    thread = emulator.start()
    port = serial.Serial(emulator.port, 921600, timeout=0.1)
    reader = FrameReader()
    queue: list = []

    def receive(kind):
        deadline = time.monotonic() + REPLY_TIMEOUT_S
        while True:
            while queue:
                msg = parse_message(decode_frame(queue.pop(0)))
                if isinstance(msg, kind):
                    return msg
            assert time.monotonic() < deadline, f"no {kind.__name__} in {REPLY_TIMEOUT_S} s"
            queue.extend(reader.feed(port.read(max(1, port.in_waiting))))

    try:
        port.write(Hello().frame())
        ack = receive(HelloAck)
        port.write(Start().frame())
        yield port, receive, ack
    finally:
        port.close()
        emulator.stop()
        thread.join(REPLY_TIMEOUT_S)
    assert not thread.is_alive(), "the emulator did not stop"


def _idle_protocol():
    data = {"name": "w", "stages": [{"name": "a", "duration_s": 10, "dP": 0, "Pavg": 0}]}
    return elps.acquisition.protocol.parse_protocol(yaml.safe_dump(data))


@pytest.mark.parametrize("watchdog_ticks", [2, 3])
def test_device_watchdog_and_missed_command_bits(watchdog_ticks):
    """The host answers samples 0..3, then goes silent. Command 3 takes effect at tick 4;
    samples 5.. say 'command missed' (command 3 still applied); at the ``watchdog_ticks``-th
    tick without a command (the protocol's 2: tick 6) the device sets 0 V, releases the
    valve and says so. HELLO_ACK reports the count."""
    emulator = LinkEmulator(
        _idle_protocol(), lockstep_timeout_s=SILENT_TICK_S, watchdog_ticks=watchdog_ticks
    )
    trip = 4 + watchdog_ticks
    with link_session(emulator) as (port, receive, ack):
        assert ack.watchdog_ticks == watchdog_ticks
        for k in range(4):
            sample = receive(Sample)
            assert sample.seq == k and sample.status == 0
            port.write(Command(k, 1000, -1000, 1).frame())
        assert receive(Sample).status == 0 and emulator.log[-1]["kind"] == "start"
        for k in range(5, trip):
            sample = receive(Sample)
            assert (sample.seq, sample.status, sample.valve) == (k, STATUS_CMD_MISSED, 1)
        sample = receive(Sample)
        assert sample.seq == trip and sample.status & STATUS_WATCHDOG and sample.valve == 0
        safe = [e for e in emulator.log if e["kind"] == "safe"]
        assert safe[0]["tick"] == trip and "watchdog" in safe[0]["message"]
        assert safe[0]["before_V"] == pytest.approx([1000 * 10 / 32768, -1000 * 10 / 32768])
        port.write(Command(trip, 1000, 1000, 0).frame())
        assert receive(Sample).status & STATUS_WATCHDOG  # latched until the next START


def test_watchdog_is_armed_by_the_first_command_not_by_start():
    """No command for samples 0..4: 0 V held, nothing flagged, no watchdog. The first command
    (answering sample 4) acts at tick 5 and arms the watchdog: silence then trips it at the
    second tick without a command (7)."""
    emulator = LinkEmulator(_idle_protocol(), lockstep_timeout_s=SILENT_TICK_S)
    with link_session(emulator) as (port, receive, _):
        for k in range(5):
            sample = receive(Sample)
            assert (sample.seq, sample.status, sample.valve) == (k, 0, 0)
        port.write(Command(4, 1000, -1000, 1).frame())
        sample = receive(Sample)
        assert (sample.seq, sample.status, sample.valve) == (5, 0, 1)
        assert not [e for e in emulator.log if e["kind"] == "safe"]
        assert receive(Sample).status == STATUS_CMD_MISSED  # sample 6
        sample = receive(Sample)
        assert sample.seq == 7 and sample.status & STATUS_WATCHDOG and sample.valve == 0
        safe = [e for e in emulator.log if e["kind"] == "safe"]
        assert safe[0]["tick"] == 7 and "watchdog" in safe[0]["message"]


def test_tick_timing_rule():
    T = 1 / 160
    assert next_tick_due_s(0.0, 0.001, T) == (T, False)
    assert next_tick_due_s(0.0, T / 2, T) == (T, False)
    assert next_tick_due_s(0.0, 0.004, T) == (0.004 + T, True)  # > T/2 late: restart


def test_a_late_realtime_tick_is_flagged_and_not_followed_by_a_burst():
    """The emulator stalls 30 ms after sample 20 (its process is descheduled): sample 21 goes
    out late, so the timer restarts from it and sample 22 says OVERRUN. The rig did not wait:
    sample 21's device clock is 30 ms on, as a real device's would be. The host answers every
    sample at once; a long watchdog keeps a busy machine's own misses from ending the test
    (whose other overruns, if any, are not checked)."""
    emulator = LinkEmulator(_idle_protocol(), realtime=True, watchdog_ticks=255)
    step = emulator.sim.step

    def slow_step(drive, valve):
        if emulator._seq == 20:
            time.sleep(0.03)
        return step(drive, valve)

    emulator.sim.step = slow_step
    status, t_us = [], []
    with link_session(emulator) as (port, receive, _):
        for k in range(30):
            sample = receive(Sample)
            assert sample.seq == k
            status.append(sample.status)
            t_us.append(sample.t_us)
            port.write(Command(k, 0, 0, 0).frame())
    assert status[22] & STATUS_OVERRUN
    assert (t_us[21] - t_us[20]) * 1e-6 >= 0.03 - 1 / 160  # the rig ran on, to the tick
    late = [e["message"] for e in emulator.log if e["kind"] == "overrun" and e["tick"] == 21]
    assert len(late) == 1 and float(late[0].split()[4]) >= 30 - 1000 / 160, late  # ms


@pytest.mark.slow
def test_full_fig4_over_both_links(write_protocol, tmp_path):
    """The whole fig4 protocol (3 min, 28 800 ticks). Link: equal to the delayed in-process
    run. Uno32 with the PIC32's float32 arithmetic: single-precision rounding flips a sensor
    count now and then, so the runs part by a few counts at most."""
    path = fig4(write_protocol, None)
    link = run_over("link", path, tmp_path / "link")
    sim_d = elps.open_run(
        acquire(path, tmp_path / "sim_d", command_delay_ticks=1, progress=False).run_dir
    )
    assert_link_equals_sim(link, sim_d)
    board = run_over("uno32", path, tmp_path / "uno32", "--start-delay-s", "0")
    sim = elps.open_run(acquire(path, tmp_path / "sim", progress=False).run_dir)
    assert board.sizes["time"] == sim.sizes["time"] == 28800
    count_cmH2O = 2 * 70.30696 / 0.8 / 16383
    for name in ("p1", "p2"):
        err = np.abs(board[name].values - sim[name].values)
        assert err.max() < 4 * count_cmH2O, name
    for name in ("dP", "Pavg"):
        err = board[name].values - sim[name].values
        assert np.sqrt(np.mean(err**2)) < 0.01, name
    np.testing.assert_array_equal(
        np.flatnonzero(np.diff(board.valve.values)), np.flatnonzero(np.diff(sim.valve.values))
    )
