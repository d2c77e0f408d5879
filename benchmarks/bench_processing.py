"""Processing: accuracy against the simulator's truth, the fig7 ramp figures and speed.

1. Eq. 9 mean flow against the simulator's true mean vessel flow for windows of 1-20 s
   (plain Eq. 9 and with the compliance storage removed), on the fig7 ramp.
2. Synchronisation error of tick and frame times on a run whose device and camera clocks
   are offset and drift by 100 ppm (with and without the known fixed latencies).
3. The fig7 ramp (paper Fig. 7): Q linear in time (R²), tau_w exponential vs linear (R²,
   AIC), Re, Wo and the vessel's share of the drop, with the diameter from the video.
4. Instantaneous flow and peak shear against the truth, for several smoothing spans.
5. Time to process the fig7 run (640x480 video), tracking and the rest apart.
6. The cost of the sites along the vessel (``process_run(sites=...)``) on the quickstart
   run: 0, 3 and 5 sites, interleaved, the median of 3 (``--sites-only``: this alone).

    python benchmarks/bench_processing.py [--run FIG7_RUN_DIR] [--plot fig7.png] [--sites-only]

Without ``--run`` the fig7 ramp is acquired into a temporary directory first (about a
minute and 1.8 GB of video, removed afterwards).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import protocol_variant  # noqa: E402

from elps.acquisition.session import acquire  # noqa: E402
from elps.processing.pipeline import process_run, truth_accuracy  # noqa: E402

WINDOWS_S = (1, 2, 3, 5, 10, 15, 20)
SMOOTHING_S = (0.1, 0.25, 0.5, 1.0)


def eq9_vs_window(run: Path) -> None:
    print("\n## Eq. 9 against the true mean vessel flow (fig7 ramp)\n")
    print(
        "Relative error over the windows carrying at least 5 % of the largest flow; "
        "'of max': error over the largest flow, all windows.\n"
    )
    print(
        "| window s | windows | Eq. 9 max | Eq. 9 median | Eq. 9 max, of max | "
        "corrected max | corrected median | corrected max, of max |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for w in WINDOWS_S:
        r = process_run(run, window_s=w, diameter="truth", write=False, progress=False)
        a = r.attrs["accuracy"]
        e9, ec = a["Q_eq9"], a["Q_mean"]
        print(
            f"| {w} | {e9['windows']} | {e9['rel_max']:.2%} | {e9['rel_median']:.3%} | "
            f"{e9['of_max_max']:.3%} | {ec['rel_max']:.2%} | {ec['rel_median']:.3%} | "
            f"{ec['of_max_max']:.3%} |"
        )


def sync_error(tmp: Path) -> None:
    print("\n## Synchronisation (device offset 4321 s, +100 ppm; camera -250 s, -100 ppm)\n")
    path = protocol_variant(
        "validation",
        tmp,
        rig={"device_clock_offset_s": 4321.0, "device_clock_drift_ppm": 100.0},
        camera={
            "width_px": 160,
            "height_px": 120,
            "um_per_px": 8.0,
            "clock_offset_s": -250.0,
            "clock_drift_ppm": -100.0,
        },
        stages=[{"name": "flow", "duration_s": 120, "dP": 1, "Pavg": 3}],
    )
    run = acquire(path, tmp / "sync_run", progress=False).run_dir
    print("| latencies | tick rms | tick max | frame rms | frame max | dropped frames |")
    print("|---|---|---|---|---|---|")
    for label, kw in (
        ("known (link 0.5 ms, camera 12 ms)", {}),
        ("ignored (0)", {"device_latency_s": 0.0, "camera_latency_s": 0.0}),
    ):
        s = process_run(run, diameter="none", write=False, **kw).sync
        t, f = s["tick_error"], s["frame_error"]
        print(
            f"| {label} | {t['rms_s'] * 1e3:.4f} ms | {t['max_abs_s'] * 1e3:.4f} ms | "
            f"{f['rms_s'] * 1e3:.4f} ms | {f['max_abs_s'] * 1e3:.4f} ms | {s['dropped_frames']} |"
        )
    d = s["device"]
    print(
        f"\nDevice fit: drift {d['drift_ppm']:.3f} ppm, offset {d['offset_s']:.6f} s, "
        f"residual median {d['residual_median_s'] * 1e3:.3f} ms, "
        f"p99 {d['residual_p99_s'] * 1e3:.3f} ms."
    )


def fig7(run: Path, plot: Path | None) -> None:
    print("\n## fig7 ramp (diameter from the video)\n")
    t0 = time.perf_counter()
    r = process_run(run, window_s=5.0, progress=False)
    wall = time.perf_counter() - t0
    ramp = "stage ramp"
    q_lin = r.fit("Q_mean", "linear", ramp)
    tau_lin, tau_exp = r.fit("tau_w", "linear", ramp), r.fit("tau_w", "exponential", ramp)
    w = r.windows
    in_ramp = w["stage_name"] == "ramp"
    print("| figure | value | acceptance |")
    print("|---|---|---|")
    print(f"| Q_mean linear in time, R² | {q_lin.r2:.5f} | >= 0.99 (paper 0.99) |")
    print(
        f"| tau_w exponential R² / AIC | {tau_exp.r2:.3f} / {tau_exp.aic:.1f} | "
        "better than linear (paper 0.75) |"
    )
    print(f"| tau_w linear R² / AIC | {tau_lin.r2:.3f} / {tau_lin.aic:.1f} | (paper 0.54) |")
    print(f"| Re, max over windows | {w['Re'].max():.2f} | < 20 |")
    print(
        f"| Wo, max over windows (f = {r.attrs['womersley_frequency_hz']:.3f} Hz) | "
        f"{w['Wo'].max():.3f} | < 0.8 |"
    )
    wo_1hz = (w["Wo"] * np.sqrt(1 / r.attrs["womersley_frequency_hz"])).max()
    print(f"| Wo at 1 Hz, max | {wo_1hz:.3f} | (upper bound of lymphatic waveforms) |")
    share, true_share = w["vessel_share"][in_ramp].max(), w["true_vessel_share"][in_ramp].max()
    print(
        f"| vessel share of the drop, max over ramp windows | {share:.3%} "
        f"(truth {true_share:.3%}) | < 1 % |"
    )
    outer = r.frames["outer_diameter"] - r.frames["true_outer_diameter"]
    inner = r.frames["inner_diameter"] - r.frames["true_inner_diameter"]
    print(
        f"| diameter error, outer / inner RMS | {np.sqrt(np.mean(outer**2)):.2f} / "
        f"{np.sqrt(np.mean(inner**2)):.2f} um | |"
    )
    tau_err = (w["tau_w"] - w["true_tau_w"])[in_ramp] / w["true_tau_w"][in_ramp]
    print(f"| tau_w against truth (Eq. 11 at the true means), max | {tau_err.abs().max():.2%} | |")
    n = len(r.frames)
    t0 = time.perf_counter()
    process_run(run, window_s=5.0, diameter="none", write=False, progress=False)
    rest = time.perf_counter() - t0
    print("\n## Time to process the fig7 run\n")
    print("| part | wall s |")
    print("|---|---|")
    print(f"| whole run ({n} frames 640x480, {len(r.ticks)} ticks), written | {wall:.1f} |")
    print(f"| without the diameter (read, sync, flow, fits, no writing) | {rest:.2f} |")
    print(
        f"| diameter (decode + track), by difference | {wall - rest:.1f} "
        f"({n / max(wall - rest, 1e-9):.0f} frames/s) |"
    )
    if plot is not None:
        _plot(r, plot)


def instantaneous(run: Path) -> None:
    print("\n## Instantaneous flow and peak shear (fig7 ramp, true diameter)\n")
    print(
        "| smoothing s | compliance model | Q_inst RMS error | relative to RMS flow | "
        "peak tau_w RMS error | largest, of the largest peak |"
    )
    print("|---|---|---|---|---|---|")
    for span in SMOOTHING_S:
        for model in (True, False):
            r = process_run(
                run,
                diameter="truth",
                inst_smoothing_s=span,
                compliance_correction=model,
                write=False,
            )
            a = truth_accuracy(r.ticks, r.windows)
            print(
                f"| {span} | {'yes' if model else 'no (Eq. A.1)'} | "
                f"{a['Q_inst']['rms_uL_min']:.3f} uL/min | {a['Q_inst']['rms_relative']:.2%} | "
                f"{a['tau_w_peak']['rms_dyn_cm2']:.4f} dyn/cm2 | "
                f"{a['tau_w_peak']['max_of_max']:.2%} |"
            )


def _plot(r, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = r.windows[r.windows["stage_name"] == "ramp"]
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    t = np.linspace(w["t_mid_s"].min(), w["t_mid_s"].max(), 200)
    for ax, y, label in (
        (axes[0], "Q_mean", "Q (uL/min)"),
        (axes[1], "tau_w", "tau_w (dyn/cm2)"),
        (axes[2], "inner_diameter", "D (um)"),
    ):
        ax.plot(w["t_mid_s"], w[y], "o", ms=4, label="estimate")
        ax.plot(w["t_mid_s"], w[f"true_{y}"], "k.", ms=3, label="truth")
        for model, style in (("linear", "--"), ("exponential", "-")):
            fit = r.fit(y, model, "stage ramp")
            ax.plot(t, fit.predict(t), style, label=f"{model} R2={fit.r2:.3f}")
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    print(f"\nFigure: {path}")


def sites_cost(tmp: Path, repeats: int = 3) -> None:
    """Section 6: process_run on the quickstart run with 0, 3 and 5 sites."""
    run = acquire("quickstart", tmp / "quickstart", progress=False).run_dir
    counts = (0, 3, 5)
    times: dict[int, list[float]] = {n: [] for n in counts}
    frames = 0
    for _ in range(repeats):
        for n in counts:
            t0 = time.perf_counter()
            frames = len(process_run(run, sites=n, progress=False, write=False).frames)
            times[n].append(time.perf_counter() - t0)
    print(f"\nSites along the vessel: quickstart, {frames} frames, median of {repeats}")
    print("| sites | process_run (s) | frames/s | extra over none (s) |\n|---|---|---|---|")
    base = float(np.median(times[0]))
    for n in counts:
        median = float(np.median(times[n]))
        print(f"| {n} | {median:.2f} | {frames / median:.0f} | {median - base:+.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=None, help="an existing fig7_ramp run dir")
    parser.add_argument("--plot", type=Path, default=None, help="save the ramp figure here")
    parser.add_argument("--sites-only", action="store_true", help="section 6 alone")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the runs' notes are expected here
    tmp = Path(tempfile.mkdtemp(prefix="elps-bench-processing-"))
    try:
        if args.sites_only:
            sites_cost(tmp)
            return
        run = args.run
        if run is None:
            t0 = time.perf_counter()
            run = acquire("fig7_ramp", tmp / "fig7", progress=False).run_dir
            print(f"acquired fig7_ramp in {time.perf_counter() - t0:.0f} s")
        eq9_vs_window(run)
        sync_error(tmp)
        instantaneous(run)
        fig7(run, args.plot)
        sites_cost(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
