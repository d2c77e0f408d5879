"""Contraction detection accuracy and speed, and the Fig. 6b cohort test.

1. Accuracy: simulated vessels (seeds 0..4, 300 s at Pavg 3 cmH2O without flow, stepped at
   160 Hz), sampled at 30 fps with white noise (sigma 2 um) and a drift of 6 um/min, a few
   noise draws each: contractions found / missed / false, EDD and ESD errors against the
   noise-free trace, onset and end-systole time errors, and detection speed.
2. Fig. 6b: the validation protocol (no flow vs steady dP = 1 cmH2O, 5 min each) without
   camera for seeds 0..4 (n = 5 vessels); contraction frequency per stage from each run's
   true inner diameter sampled at 30 fps with noise, the paired two-tailed t-test, effect
   size and Wilcoxon signed-rank test; the frequencies from the simulator's own count of
   onsets beside them.

    python benchmarks/bench_metrics.py [--vessels 5] [--draws 4] [--no-cohort]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).parent))
from _common import protocol_variant  # noqa: E402

from elps import open_run  # noqa: E402
from elps.acquisition.config import VesselConfig  # noqa: E402
from elps.acquisition.session import acquire  # noqa: E402
from elps.acquisition.sim.vessel import SimVessel, draw_vessel  # noqa: E402
from elps.metrics.contractions import find_contractions, summarize_stages  # noqa: E402
from elps.metrics.statistics import compare_stages  # noqa: E402
from elps.runs import run_metadata  # noqa: E402

TICK = 1 / 160
FPS = 30.0
NOISE_UM = 2.0
DRIFT_UM_PER_S = 0.1


def simulate(seed: int, duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    vessel = SimVessel(draw_vessel(VesselConfig(), rng), rng, 0.69e-3)
    n = int(duration_s / TICK)
    d, count = np.empty(n), np.empty(n)
    for k in range(n):
        vessel.step(TICK, 3.0, 0.0)
        d[k], count[k] = vessel.inner_diameter_um, vessel.contraction_count
    return np.arange(n) * TICK, d, count


def camera(t: np.ndarray, d: np.ndarray, seed: int, drift: float = DRIFT_UM_PER_S):
    rng = np.random.default_rng(seed)
    ts = np.arange(t[0], t[-1], 1 / FPS)
    clean = np.interp(ts, t, d) + drift * (ts - t[0])
    return ts, clean, clean + NOISE_UM * rng.standard_normal(ts.size)


def accuracy(vessels: int, draws: int) -> None:
    err = {"EDD": [], "ESD": [], "t_start": [], "t_min": []}
    found_n = missed = false = 0
    wall = trace_s = 0.0
    for seed in range(vessels):
        t, d, count = simulate(seed, 300.0)
        trig = np.flatnonzero(np.diff(count) > 0) + 1
        ends = list(trig[1:]) + [d.size]
        truth = [(a, a + int(np.argmin(d[a:b]))) for a, b in zip(trig, ends, strict=True)]
        truth = [(a, j) for a, j in truth if j < d.size - 1]
        for draw in range(draws):
            ts, clean, noisy = camera(t, d, 100 * seed + draw)
            t0 = time.perf_counter()
            found = find_contractions(noisy, ts)
            wall += time.perf_counter() - t0
            trace_s += ts[-1] - ts[0]
            used = set()
            for a, j in truth:
                k = int(np.argmin(np.abs(found["t_min"].to_numpy() - t[j])))
                if abs(found["t_min"].iloc[k] - t[j]) > 0.3:
                    missed += 1
                    continue
                used.add(k)
                row = found.iloc[k]
                err["EDD"].append(row["EDD"] - np.interp(t[a], ts, clean))
                err["ESD"].append(row["ESD"] - (d[j] + DRIFT_UM_PER_S * t[j]))
                err["t_start"].append(row["t_start"] - t[a])
                err["t_min"].append(row["t_min"] - t[j])
            found_n += len(used)
            false += len(found) - len(used)
    print(f"## Detection accuracy ({vessels} vessels x {draws} noise draws, 300 s each)\n")
    print(f"contractions matched {found_n}, missed {missed}, false {false}\n")
    print("| quantity | mean error | SD | max abs | share within 2 um / 0.1 s |")
    print("|---|---|---|---|---|")
    for key, values in err.items():
        e = np.asarray(values)
        e = e[np.isfinite(e)]
        unit, tol = ("um", 2.0) if key in ("EDD", "ESD") else ("s", 0.1)
        print(
            f"| {key} ({unit}) | {e.mean():+.3f} | {e.std():.3f} | {np.abs(e).max():.3f} "
            f"| {np.mean(np.abs(e) <= tol):.3f} |"
        )
    print(
        f"\nspeed: {wall / trace_s * 60 * 1e3:.1f} ms per minute of 30 fps trace "
        f"({trace_s / wall:.0f}x real time)\n"
    )


def cohort(vessels: int) -> None:
    protocol = protocol_variant("validation", camera={"enabled": False})
    root = Path(tempfile.mkdtemp(prefix="elps-bench-metrics-"))
    tables, truth_rows = {}, []
    sim_wall = metrics_wall = 0.0
    for seed in range(vessels):
        t0 = time.perf_counter()
        run = acquire(protocol, root / f"seed{seed}", seed=seed, progress=False)
        sim_wall += time.perf_counter() - t0
        ds = open_run(run.run_dir)
        t = ds["time"].to_numpy()
        stage = ds["stage"].to_numpy()
        names = [s["name"] for s in run_metadata(ds)["stages"]]
        count = ds["true_contraction_count"].to_numpy()
        onsets = t[np.flatnonzero(np.diff(count) > 0) + 1]
        t0 = time.perf_counter()
        ts, _, noisy = camera(t, ds["true_inner_diameter"].to_numpy(), seed)
        frame_stage = stage[np.clip(np.searchsorted(t, ts), 0, t.size - 1)]
        tables[f"seed{seed}"] = summarize_stages(noisy, ts, frame_stage, names)
        metrics_wall += time.perf_counter() - t0
        for k, name in enumerate(names):
            ticks = t[stage == k]
            n = np.sum((onsets >= ticks[0]) & (onsets <= ticks[-1]))
            truth_rows.append({"vessel": f"seed{seed}", "stage": name, "frequency": n / 5.0})
    table = pd.concat(tables, names=["vessel"])
    truth = pd.DataFrame(truth_rows)
    print(f"## Fig. 6b: contraction frequency, no flow vs dP = 1 cmH2O (n = {vessels})\n")
    freq = table["frequency"].unstack("stage")[["no_flow", "flow"]]
    ref = truth.pivot(index="vessel", columns="stage", values="frequency")[["no_flow", "flow"]]
    print("| vessel | no_flow (/min) | flow (/min) | simulator no_flow | simulator flow |")
    print("|---|---|---|---|---|")
    for v in freq.index:
        print(
            f"| {v} | {freq.loc[v, 'no_flow']:.2f} | {freq.loc[v, 'flow']:.2f} "
            f"| {ref.loc[v, 'no_flow']:.2f} | {ref.loc[v, 'flow']:.2f} |"
        )
    for label, data in (("detected", table), ("simulator count", truth)):
        r = compare_stages(data, "no_flow", "flow")
        print(
            f"\n{label}: n = {r.n}; no flow {r.mean_a:.2f} +- {r.sem_a:.2f} /min, "
            f"flow {r.mean_b:.2f} +- {r.sem_b:.2f} /min (mean +- SEM); difference "
            f"{r.mean_difference:.2f} +- {r.sem_difference:.2f} /min, 95 % CI "
            f"[{r.ci_low:.2f}, {r.ci_high:.2f}]; paired t({r.df}) = {r.t:.2f}, p = {r.p:.4f}; "
            f"d_z = {r.cohen_dz:.2f}, Hedges g_z = {r.hedges_gz:.2f}; Wilcoxon W = "
            f"{r.wilcoxon_statistic:.0f}, p = {r.wilcoxon_p:.4f} ({r.wilcoxon_method})"
        )
    ef = compare_stages(table, "no_flow", "flow", value="EF")
    print(f"\nEF no flow {ef.mean_a:.3f} +- {ef.sem_a:.3f}, flow {ef.mean_b:.3f} +- {ef.sem_b:.3f}")
    print(
        f"\nwall time: {sim_wall:.1f} s for {vessels} simulations (12 min each, no camera), "
        f"{metrics_wall:.2f} s for the metrics of all {vessels} runs"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vessels", type=int, default=5)
    parser.add_argument("--draws", type=int, default=4)
    parser.add_argument("--no-cohort", action="store_true", help="skip the Fig. 6b simulations")
    args = parser.parse_args()
    accuracy(args.vessels, args.draws)
    if not args.no_cohort:
        cohort(args.vessels)


if __name__ == "__main__":
    main()
