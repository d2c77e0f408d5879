"""Every injected fault on both backends: the rig is safe within two ticks, the run directory
is readable and keeps everything up to the fault, and the reason is recorded."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

import elps
from elps.acquisition.hardware.emulator import FAULT_KINDS, Fault, LinkEmulator, Uno32Emulator
from elps.acquisition.protocol import load_protocol
from elps.acquisition.session import SerialOptions, acquire
from elps.errors import InputError

FAULT_TICK = 100
TIMEOUT_S = 2.0
"""The host's sample timeout: generous, so that a loaded machine's pause before the fault is
not a lost device; the ``stall`` fault outlasts it (STALL_S)."""
STALL_S = 4.0

REASONS = {
    ("link", "disconnect"): "fault: link lost",
    ("link", "garbage"): "fault: corrupted frame",
    ("link", "corrupt"): "fault: corrupted frame",
    ("link", "truncate"): "fault: corrupted frame",
    ("link", "stall"): "fault: no sample from the device for 2000 ms",
    ("link", "reset"): "fault: device reset during the run",
    ("link", "interlock"): "interlock: Pressure(s) out of range",
    ("uno32", "disconnect"): "fault: link lost",
    ("uno32", "garbage"): "fault: unexpected line from the board at tick 100",
    ("uno32", "corrupt"): "fault: unexpected line from the board at tick 100",
    ("uno32", "truncate"): "fault: line cut short",
    ("uno32", "stall"): "fault: no line from the board for 2000 ms",
    ("uno32", "reset"): "fault: unexpected line from the board at tick 100: 'ELPS Uno32",
    ("uno32", "interlock"): "interlock: Pressure(s) out of range!",
}


@pytest.mark.parametrize("backend", ["link", "uno32"])
@pytest.mark.parametrize("kind", FAULT_KINDS)
def test_fault_is_safe_within_two_ticks_and_recorded(write_protocol, tmp_path, backend, kind):
    path = write_protocol(
        {
            "name": "fault",
            "seed": 2,
            "camera": {"enabled": False},
            "stages": [{"name": "flow", "duration_s": 2, "dP": 1.0, "Pavg": 3}],
        }
    )
    faults = [Fault.parse(f"{kind}@{FAULT_TICK}:{STALL_S}" if kind == "stall" else f"{kind}@100")]
    if backend == "link":
        emulator = LinkEmulator(load_protocol(path), faults=faults)
    else:
        emulator = Uno32Emulator(load_protocol(path), faults=faults, start_delay_s=0)
    thread = emulator.start()
    opts = SerialOptions(port=emulator.port, reset_wait_s=0.3, timeout_s=TIMEOUT_S)
    run = acquire(path, tmp_path / "run", backend=backend, serial_options=opts, progress=False)
    deadline = time.monotonic() + 30.0  # generous: only a device that never goes safe fails
    while not [e for e in emulator.log if e["kind"] == "safe" and e["tick"] >= FAULT_TICK]:
        assert time.monotonic() < deadline, emulator.log
        time.sleep(0.01)
    emulator.stop()
    thread.join(2)

    # the device: outputs at 0 V, valve released, no later than two ticks after the fault
    safe = [e for e in emulator.log if e["kind"] == "safe" and e["tick"] >= FAULT_TICK][0]
    assert safe["tick"] - FAULT_TICK <= 2, safe

    # the host: aborted with the reason, safe_state last, everything up to the fault kept
    assert run.outcome.status == "aborted"
    assert run.outcome.reason.startswith(REASONS[backend, kind]), run.outcome.reason
    meta = json.loads((run.run_dir / "metadata.json").read_text())
    assert meta["status"] == "aborted" and meta["reason"] == run.outcome.reason
    events = [json.loads(line) for line in (run.run_dir / "events.jsonl").read_text().splitlines()]
    assert events[-1]["kind"] == "safe_state"
    report = [e for e in events if e["kind"] in ("fault", "interlock")]
    assert len(report) == 1 and FAULT_TICK - 1 <= report[0]["tick"] <= FAULT_TICK
    ds = elps.open_run(run.run_dir)
    # a pulled cable loses the bytes in flight: the last line may not reach the host
    assert FAULT_TICK - 1 <= ds.sizes["time"] <= FAULT_TICK + 1
    np.testing.assert_array_equal(ds.tick.values, np.arange(ds.sizes["time"]))
    assert abs(float(ds.dP[60:].mean()) - 1.0) < 0.3  # the good data before the fault


def test_fault_specs_are_checked():
    assert Fault.parse("stall@30:0.25") == Fault("stall", 30, 0.25)
    assert Fault.parse("garbage@5") == Fault("garbage", 5, 16)
    for bad in ("stall", "melt@3", "reset@-1", "stall@x"):
        with pytest.raises(InputError, match="--fault"):
            Fault.parse(bad)
