"""Controller design from an identified model (issue 3 acceptance), on the simulated rig.

1. An open-loop RBS excitation (±0.6 V, 30 Hz band, 300 Hz) of the default simulated rig,
   identified at n = 6 (first half estimates, second half validates).
2. Gains designed (authors' weights, Hp = 5, at the fig4 protocol's 160 Hz loop rate) from the
   identified model, from the authors' reference model and from the simulator's own 'rig'
   small-signal model, each run on fig4_triad in the simulator (preview): RMS error of the true
   dP and Pavg after the first second. Acceptance: identified <= 1.2 x reference, both outputs.
3. The SISO velocity-to-dP model (Eq. A.1): 2 % settling time and flow window beside the
   paper's ~0.3 s and 5 s.

    python benchmarks/bench_design.py [--duration-s 60] [--seed 0] [--protocol fig4_triad]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

from elps.acquisition.control.design import design, preview, save_gains
from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.identification.workflow import excitation_run, identify_record, read_record
from elps.acquisition.protocol import load_protocol, sample_protocol_path
from elps.acquisition.session import resolve_model

ACCEPT_RATIO = 1.2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=60.0, help="excitation record, s")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--protocol", default="fig4_triad")
    parser.add_argument("--order", type=int, default=6)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="elps-bench-design-"))
    protocol = load_protocol(sample_protocol_path(args.protocol))
    rate_hz = protocol.loop_rate_hz

    t0 = time.perf_counter()
    run = excitation_run(work / "excitation", duration_s=args.duration_s, seed=args.seed)
    t_run = time.perf_counter() - t0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ident = identify_record(read_record(run), args.order, work / "identified")
    t_id = time.perf_counter() - t0
    fit_sim, fit_pred = ident.fit_simulation_percent, ident.fit_prediction_percent
    print(
        f"excitation {args.duration_s:g} s at 300 Hz ({t_run:.1f} s), identification n = "
        f"{args.order} incl. SISO and figures ({t_id:.1f} s)"
    )
    print(
        f"validation fit: free simulation dP {fit_sim[0]:.1f} %, Pavg {fit_sim[1]:.1f} %; "
        f"one-step dP {fit_pred[0]:.1f} %, Pavg {fit_pred[1]:.1f} %\n"
    )

    models = {
        f"identified (n = {args.order})": load_model(ident.files["model"]),
        "reference (authors)": load_model(reference_model_path()),
        "rig (simulator's own)": resolve_model(protocol, "sim"),
    }
    rms = {}
    print(f"| gains designed from | {args.protocol} dP RMS (cmH2O) | Pavg RMS (cmH2O) |")
    print("|---|---|---|")
    for name, model in models.items():
        gains = save_gains(design(model, rate_hz=rate_hz), work / f"{len(rms)}" / "gains.json")
        result = preview(gains, args.protocol, gains.parent / "run", seed=args.seed)
        rms[name] = (result.rms_dP_cmH2O, result.rms_Pavg_cmH2O)
        print(f"| {name} | {rms[name][0]:.4f} | {rms[name][1]:.4f} |")
    ident_rms, ref_rms = list(rms.values())[0], list(rms.values())[1]
    ratios = [a / b for a, b in zip(ident_rms, ref_rms, strict=True)]
    ok = all(r <= ACCEPT_RATIO for r in ratios)
    print(
        f"\nidentified / reference RMS: dP {ratios[0]:.3f}, Pavg {ratios[1]:.3f} "
        f"(acceptance <= {ACCEPT_RATIO}: {'pass' if ok else 'FAIL'})\n"
    )
    siso = ident.siso
    print("| SISO velocity -> dP (Eq. A.1) | this rig (sim) | paper |")
    print("|---|---|---|")
    print(f"| order / validation fit | {siso.model.n} / {siso.fit_percent:.1f} % | - |")
    print(f"| 2 % settling time | {siso.settling_time_s:.3f} s | ~0.3 s |")
    print(f"| flow window (> 10 settling times) | > {siso.window_s:.2f} s | 5 s chosen |")
    print(f"\nfiles in {work}")


if __name__ == "__main__":
    main()
