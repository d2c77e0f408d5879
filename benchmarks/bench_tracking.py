"""Tracking in the simulator: RMS error of dP and Pavg on the shipped protocols.

For each protocol, the true pressures (simulator ground truth) against the references, over
the whole run after the first second, and outside valve-switch transients (from each valve
toggle for ``TRANSIENT_S``). Also the transients' peak error and how long the dP error stays
more than 0.1 cmH2O away from its level of the 2 s before the toggle. Both controller models
are reported, under the protocol's default control law (``controller.kind: auto``, the
offset-free law on the sim): the simulated rig's own small-signal model ('rig') and the
authors' identified model ('reference', the default on every backend). bench_mismatch.py
compares the laws.

    python benchmarks/bench_tracking.py [--protocols fig4_triad fig5_invivo ...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import protocol_variant  # noqa: E402

import elps  # noqa: E402
from elps.acquisition.session import acquire  # noqa: E402

TRANSIENT_S = 0.5


def tracking_errors(ds) -> dict[str, float]:
    """Error statistics of one run (see module docstring)."""
    rate = ds.attrs["loop_rate_hz"]
    err = np.column_stack([(ds.true_dP - ds.dP_ref).values, (ds.true_Pavg - ds.Pavg_ref).values])
    settled = ds.time.values > 1.0
    toggles = np.flatnonzero(np.diff(ds.valve.values) != 0) + 1
    transient = np.zeros(len(err), bool)
    n_tr = int(TRANSIENT_S * rate)
    durations = []
    for k in toggles:
        transient[k : k + n_tr] = True
        baseline = np.median(err[max(0, k - 4 * n_tr) : k, 0]) if k else 0.0
        above = np.flatnonzero(np.abs(err[k : k + 4 * n_tr, 0] - baseline) > 0.1)
        durations.append((above[-1] + 1) / rate if len(above) else 0.0)

    def rms(mask):
        return np.sqrt(np.mean(err[mask] ** 2, axis=0))

    all_rms, quiet_rms = rms(settled), rms(settled & ~transient)
    peak = np.abs(err[transient]).max(axis=0) if transient.any() else np.zeros(2)
    return {
        "dP_rms": all_rms[0],
        "Pavg_rms": all_rms[1],
        "dP_rms_quiet": quiet_rms[0],
        "Pavg_rms_quiet": quiet_rms[1],
        "toggles": len(toggles),
        "dP_spike_peak": peak[0],
        "Pavg_spike_peak": peak[1],
        "spike_s": max(durations) if durations else 0.0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--protocols", nargs="+", default=["fig4_triad", "fig5_invivo", "fig7_ramp", "validation"]
    )
    parser.add_argument("--models", nargs="+", default=["rig", "reference"])
    args = parser.parse_args()
    print(
        "| protocol | model | dP RMS | Pavg RMS | dP RMS w/o transients | Pavg RMS w/o "
        "transients | valve toggles | spike peak dP / Pavg | spike > 0.1 cmH2O for |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.protocols:
        for model in args.models:
            path = protocol_variant(name, camera={"enabled": False}, controller={"model": model})
            out = Path(tempfile.mkdtemp(prefix="elps-track-")) / "run"
            acquire(path, out, progress=False)
            e = tracking_errors(elps.open_run(out))
            print(
                f"| {name} | {model} | {e['dP_rms']:.3f} | {e['Pavg_rms']:.3f} | "
                f"{e['dP_rms_quiet']:.3f} | {e['Pavg_rms_quiet']:.3f} | {e['toggles']} | "
                f"{e['dP_spike_peak']:.2f} / {e['Pavg_spike_peak']:.2f} | {e['spike_s']:.2f} s |",
                flush=True,
            )


if __name__ == "__main__":
    main()
