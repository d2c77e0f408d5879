"""Valve switches: the dP spike at each toggle and how long it lasts, per control law.

Each run: a shipped protocol on the simulated rig with the authors' model, no camera. Per
toggle, the error e = true dP - dP_ref (the protocol's reference, as recorded) from 0.1 s
before the toggle (so that a law that pressurises ahead of the closure pays for it) to 0.5 s
after: the peak |e - e0| (e0 the median error over the 0.5 s before that window) and the
recovery time, from the toggle until |e - e0| stays within 0.1 cmH2O and within 0.05 cmH2O.
Reported: the largest peak, the mean peak and the largest recovery times over the run's
toggles, how far the triggering stage was past the rule's threshold at each toggle (mm; the
"valve" events' ``past_threshold_mm`` where the toggle was scheduled, else the smallest
excess of a stage beyond it: the rule's own), and the RMS error outside the transients
(bench_tracking's 0.5 s after a toggle).

``--compensation`` runs each law with ``controller.valve_compensation`` set to each value
given (``none``: the plain rule; ``feedforward``: the scheduled toggle with the switch
feedforward of ``elps.acquisition.control.valve_switch``).

    python benchmarks/bench_valve.py [--protocols fig4_triad ...] [--kinds offset_free ...]
        [--compensation none feedforward] [--seed N]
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
from elps.acquisition.control.valve_switch import COMPENSATIONS  # noqa: E402
from elps.rundir import read_events  # noqa: E402
from elps.runs import run_metadata  # noqa: E402

BEFORE_S = 0.1
AFTER_S = 0.5


def run(name: str, kind: str, compensation: str, folder: Path, seed: int | None = None) -> Path:
    """Acquire the shipped protocol ``name`` with ``kind`` and ``compensation`` (as
    controller.valve_compensation) on the simulated rig, no camera, in ``folder``; ``seed``
    as --seed."""
    controller = {"model": "reference", "kind": kind, "valve_compensation": compensation}
    protocol = protocol_variant(name, folder, camera={"enabled": False}, controller=controller)
    session.acquire(protocol, folder / "run", progress=False, seed=seed)
    return folder / "run"


def past_threshold_mm(run_dir: Path, ds) -> list[float]:
    """Per toggle, how far the triggering stage was beyond the rule's threshold (mm)."""
    toggle_mm = run_metadata(ds)["protocol"]["rig"]["valve_toggle_mm"]
    out = []
    for event in read_events(run_dir / "events.jsonl"):
        if event["kind"] != "valve":
            continue
        if "past_threshold_mm" in event:
            out.append(event["past_threshold_mm"])
        else:  # the rule's own toggle: the stage just beyond the threshold
            excess = [abs(event[f"x{i}_mm"]) - toggle_mm for i in (1, 2)]
            out.append(min(e for e in excess if e > 0))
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
    parser.add_argument(
        "--compensation", nargs="+", default=["none", "feedforward"], choices=COMPENSATIONS
    )
    parser.add_argument("--seed", type=int, default=None)
    args = parser.parse_args()
    print(
        "| protocol | law | compensation | toggles | dP spike max | mean | back within 0.1 "
        "| within 0.05 | past threshold mm (max) | dP / Pavg RMS w/o transients |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.protocols:
        for kind in args.kinds:
            for compensation in args.compensation:
                with tempfile.TemporaryDirectory(prefix="elps-valve-") as folder:
                    run_dir = run(name, kind, compensation, Path(folder), args.seed)
                    with elps.open_run(run_dir) as ds:
                        s, e = spikes(ds), tracking_errors(ds)
                        past = past_threshold_mm(run_dir, ds)
                print(
                    f"| {name} | {kind} | {compensation} | {s['toggles']} | "
                    f"{s['peak_max']:.3f} | {s['peak_mean']:.3f} | {s['recover_01_s']:.3f} s | "
                    f"{s['recover_005_s']:.3f} s | {max(past):.3f} | "
                    f"{e['dP_rms_quiet']:.4f} / {e['Pavg_rms_quiet']:.4f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
