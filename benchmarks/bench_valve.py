"""Valve switches: the dP spike at each toggle and how long it lasts, per control law.

Each run: a shipped protocol on the simulated rig with the authors' model, no camera. Per
toggle, the error e = true dP - dP_ref (the protocol's reference, as recorded) from 0.1 s
before the toggle (so that a law that pressurises ahead of the closure pays for it) to 0.5 s
after: the peak |e - e0| (e0 the median error over the 0.5 s before that window) and the
recovery time, from the toggle until |e - e0| stays within 0.1 cmH2O and within 0.05 cmH2O.
Reported: the largest peak, the mean peak and the largest recovery times over the run's
toggles, and the RMS error outside the transients (bench_tracking's 0.5 s after a toggle).

With ``--feedforward``, each law runs wrapped in the valve-switch feedforward
(``elps.acquisition.control.valve_switch``: designed on the rig's switching physics, added to
the law's commands around each predicted toggle; not wired into runs yet).

    python benchmarks/bench_valve.py [--protocols fig4_triad ...] [--kinds offset_free ...]
        [--feedforward] [--seed N]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import protocol_variant  # noqa: E402
from bench_tracking import tracking_errors  # noqa: E402

import elps  # noqa: E402
from elps.acquisition import session  # noqa: E402
from elps.acquisition.control.valve_switch import (  # noqa: E402
    SwitchCompensated,
    design_switch_feedforward,
)

BEFORE_S = 0.1
AFTER_S = 0.5


def run(name: str, kind: str, feedforward: bool = False, seed: int | None = None) -> Path:
    """Acquire the shipped protocol ``name`` with ``kind`` on the simulated rig, no camera;
    with ``feedforward``, the law wrapped in ``SwitchCompensated``; ``seed`` as --seed."""
    protocol = protocol_variant(
        name, camera={"enabled": False}, controller={"model": "reference", "kind": kind}
    )
    out = Path(tempfile.mkdtemp(prefix="elps-valve-")) / "run"
    original = session.build_controller

    def compensated(kind, design, cfg, delay=0, rig=None, hardware=False):
        law = original(kind, design, cfg, delay, rig, hardware)
        ff = design_switch_feedforward(rig, design.model.Ts)
        return SwitchCompensated(law, ff, rig.valve_toggle_mm, rig.servo_gain_mm_s_per_V)

    if feedforward:
        session.build_controller = compensated
    try:
        session.acquire(protocol, out, progress=False, seed=seed)
    finally:
        session.build_controller = original
    return out


def spikes(ds) -> dict[str, float]:
    """Per-toggle peaks and recovery times of a run (module docstring)."""
    rate = ds.attrs["loop_rate_hz"]
    err = (ds.true_dP - ds.dP_ref).values
    toggles = np.flatnonzero(np.diff(ds.valve.values) != 0) + 1
    before, after = int(BEFORE_S * rate), int(AFTER_S * rate)
    peaks, recover_01, recover_005 = [], [], []
    for k in toggles:
        if k - before - after < 0 or k + after > len(err):
            continue
        e0 = np.median(err[k - before - after : k - before])
        window = np.abs(err[k - before : k + after] - e0)
        peaks.append(window.max())
        for limit, out in ((0.1, recover_01), (0.05, recover_005)):
            outside = np.flatnonzero(window[before:] > limit)
            out.append((outside[-1] + 1) / rate if len(outside) else 0.0)
    return {
        "toggles": len(peaks),
        "peak_max": max(peaks),
        "peak_mean": float(np.mean(peaks)),
        "recover_01_s": max(recover_01),
        "recover_005_s": max(recover_005),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocols", nargs="+", default=["fig4_triad"])
    parser.add_argument("--kinds", nargs="+", default=["offset_free"])
    parser.add_argument("--feedforward", action="store_true")
    parser.add_argument("--seed", type=int, default=None)
    args = parser.parse_args()
    print(
        "| protocol | law | toggles | dP spike max | mean | back within 0.1 "
        "| within 0.05 | dP / Pavg RMS w/o transients |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in args.protocols:
        for kind in args.kinds:
            ds = elps.open_run(run(name, kind, args.feedforward, args.seed))
            s, e = spikes(ds), tracking_errors(ds)
            print(
                f"| {name} | {kind}{' + feedforward' * args.feedforward} | {s['toggles']} | "
                f"{s['peak_max']:.3f} | "
                f"{s['peak_mean']:.3f} | {s['recover_01_s']:.3f} s | {s['recover_005_s']:.3f} s | "
                f"{e['dP_rms_quiet']:.4f} / {e['Pavg_rms_quiet']:.4f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
