"""Contraction detection accuracy and speed, and the Fig. 6b cohort test.

1. Accuracy: simulated vessels (seeds 0..4, 300 s at Pavg 3 cmH2O without flow, stepped at
   160 Hz), sampled at 30 fps with white noise (sigma 2 um) and a drift of 6 um/min, a few
   noise draws each: contractions found / missed / false, EDD and ESD errors against the
   noise-free trace, onset and end-systole time errors, and detection speed.
2. Drifting and stepping baselines (benchmarks/baselines.py, an independent family: baseline
   falling or rising 10-20 %, steps, noise 1-3 um, every contraction relaxing to a plateau):
   contractions found / missed / false, how many are called complete, and the relaxation
   time's error against the shape's own 90 % recovery.
3. Active vs passive: the fig4, fig5, fig7 and quickstart protocols without camera, seeds
   0..4; the true inner diameter sampled at 30 fps with noise, and the measured Pavg at the
   same times: per stage, the true frequency (the simulator's triggers), the detected one
   with Pavg (passive relation fitted and removed) and without, and the false and missed
   contractions.
4. Propagation: simulated vessels with a travelling contraction wave (conduction velocity
   2, 10, 30 mm/s; pacemaker at the x = 0 end, 30 % and 55 % of the length, the far end),
   rendered by the simulated camera over the whole 5.12-mm segment (1280 x 240 px at
   4 um/px, 30 fps, 30 s), diameters at 5 sites (track_sites), per contraction velocity,
   direction and pacemaker against the truth; the cost of 5 sites against one (frames/s).
5. Fig. 6b: the validation protocol (no flow vs steady dP = 1 cmH2O, 5 min each) without
   camera for seeds 0..4 (n = 5 vessels); contraction frequency per stage from each run's
   true inner diameter sampled at 30 fps with noise, the paired two-tailed t-test, effect
   size and Wilcoxon signed-rank test; the frequencies from the simulator's own count of
   onsets beside them.

    python benchmarks/bench_metrics.py [--vessels 5] [--draws 4] [--traces 40] [--seeds 5]
                                       [--no-cohort] [--no-passive] [--no-propagation]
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
from baselines import KINDS, drifting_trace  # noqa: E402

from elps import open_run  # noqa: E402
from elps.acquisition.config import CameraConfig, VesselConfig  # noqa: E402
from elps.acquisition.session import acquire  # noqa: E402
from elps.acquisition.sim.camera import axial_positions_mm, render_frame  # noqa: E402
from elps.acquisition.sim.vessel import SimVessel, draw_vessel  # noqa: E402
from elps.metrics.contractions import find_contractions, summarize_stages  # noqa: E402
from elps.metrics.propagation import propagation  # noqa: E402
from elps.metrics.statistics import compare_stages  # noqa: E402
from elps.processing.diameter import track_frames  # noqa: E402
from elps.processing.sites import track_sites  # noqa: E402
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


def drifting_baselines(traces: int) -> None:
    print(f"## Drifting and stepping baselines ({traces} traces per kind)\n")
    print("| baseline | contractions | missed | false | complete | relaxation time error (s) |")
    print("|---|---|---|---|---|---|")
    for kind in KINDS:
        n = missed = false = complete = 0
        err = []
        for seed in range(traces):
            t, noisy, _, truth = drifting_trace(seed, kind)
            found = find_contractions(noisy, t)
            used = set()
            for _, row in truth.iterrows():
                k = int(np.argmin(np.abs(found["t_min"].to_numpy() - row["t_min"])))
                if abs(found["t_min"].iloc[k] - row["t_min"]) > 0.3:
                    missed += 1
                    continue
                used.add(k)
                complete += bool(found["complete"].iloc[k])
                err.append(found["relaxation_time"].iloc[k] - row["relaxation_time"])
            n += len(truth)
            false += len(found) - len(used)
        e = np.asarray(err)
        e = e[np.isfinite(e)]
        print(
            f"| {kind} | {n} | {missed} | {false} | {complete} | {e.mean():+.3f} +- "
            f"{e.std():.3f} (max abs {np.abs(e).max():.3f}) |"
        )
    print()


def _sim_run(protocol: Path, run_dir: Path, seed: int):
    """Acquire a simulated run: (dataset, tick times s, stage per tick, stage names, true
    contraction onsets s)."""
    run = acquire(protocol, run_dir, seed=seed, progress=False)
    ds = open_run(run.run_dir)
    t = ds["time"].to_numpy()
    names = [s["name"] for s in run_metadata(ds)["stages"]]
    count = ds["true_contraction_count"].to_numpy()
    return ds, t, ds["stage"].to_numpy(), names, t[np.flatnonzero(np.diff(count) > 0) + 1]


def _false_and_missed(
    found: pd.DataFrame, onsets: np.ndarray, end_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """(end-systole times of the false detections, onsets missed): a true onset is found
    when a detected end-systole lies within 2 s after it (one detection per onset); onsets
    within 2 s of the trace end are not required."""
    t_min = found["t_min"].to_numpy()
    used: set[int] = set()
    missed = []
    for onset in onsets:
        near = [
            k for k in np.flatnonzero((t_min >= onset) & (t_min <= onset + 2.0)) if k not in used
        ]
        if near:
            used.add(near[0])
        elif onset + 2.0 < end_s:
            missed.append(onset)
    return np.delete(t_min, sorted(used)), np.asarray(missed)


def passive_active(seeds: int) -> None:
    root = Path(tempfile.mkdtemp(prefix="elps-bench-passive-"))
    print(f"## Active vs passive: detection with and without Pavg (seeds 0..{seeds - 1})\n")
    print(
        "| protocol | stage | minutes | true /min | with Pavg /min | error | without /min "
        "| false with / without | missed with / without |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    totals: dict[str, list[float]] = {}
    for name in ("quickstart", "fig4_triad", "fig5_invivo", "fig7_ramp"):
        protocol = protocol_variant(name, camera={"enabled": False})
        rows: dict[str, list[float]] = {}
        for seed in range(seeds):
            ds, t, stage, names, onsets = _sim_run(protocol, root / f"{name}{seed}", seed)
            ts, _, noisy = camera(t, ds["true_inner_diameter"].to_numpy(), seed, drift=0.0)
            pavg = np.interp(ts, t, ds["Pavg"].to_numpy())
            frame_stage = stage[np.clip(np.searchsorted(t, ts), 0, t.size - 1)]
            outcome = {
                key: _false_and_missed(find_contractions(noisy, ts, **kw), onsets, ts[-1])
                for key, kw in (("with", {"pavg_cmH2O": pavg}), ("without", {}))
            }
            by_stage = {
                key: summarize_stages(noisy, ts, frame_stage, names, **kw)["frequency"]
                for key, kw in (("with", {"pavg_cmH2O": pavg}), ("without", {}))
            }
            for k, stage_name in enumerate(names):
                ticks = t[stage == k]
                lo, hi = ticks[0], ticks[-1] + (t[1] - t[0])

                def within(times: np.ndarray, lo: float = lo, hi: float = hi) -> int:
                    return int(np.count_nonzero((times >= lo) & (times < hi)))

                minutes = (hi - lo) / 60
                (fw, mw), (fo, mo) = (
                    (within(outcome[key][0]), within(outcome[key][1]))
                    for key in ("with", "without")
                )
                acc = rows.setdefault(stage_name, [0.0] * 8)
                for i, value in enumerate(
                    (minutes, within(onsets), by_stage["with"][stage_name] * minutes,
                     by_stage["without"][stage_name] * minutes, fw, fo, mw, mo)
                ):  # fmt: skip
                    acc[i] += value
        for stage_name, (minutes, n, n_with, n_without, fw, fo, mw, mo) in rows.items():
            print(
                f"| {name} | {stage_name} | {minutes:.1f} | {n / minutes:.2f} "
                f"| {n_with / minutes:.2f} | {round((n_with - n) / minutes, 2) + 0.0:+.2f} "
                f"| {n_without / minutes:.2f} | {fw:.0f} / {fo:.0f} | {mw:.0f} / {mo:.0f} |"
            )
            total = totals.setdefault(name, [0.0] * 5)
            for i, value in enumerate((minutes, fw, fo, mw, mo)):
                total[i] += value
    print()
    for name, (minutes, fw, fo, mw, mo) in totals.items():
        print(
            f"{name}: {minutes:.1f} min; false with Pavg {fw:.0f} ({fw / minutes * 10:.2f} per "
            f"10 min), without {fo:.0f} ({fo / minutes * 10:.2f} per 10 min); missed with "
            f"Pavg {mw:.0f}, without {mo:.0f}"
        )
    print()


def _wave_frames(velocity_mm_s: float, pacemaker: float, seed: int, duration_s: float = 30.0):
    """(times s, frames, vessel properties) of a vessel whose contractions travel."""
    config = CameraConfig(width_px=1280, height_px=240, um_per_px=4.0)
    rng = np.random.default_rng(seed)
    cfg = VesselConfig(
        conduction_velocity_mm_s=velocity_mm_s,
        pacemaker_position=pacemaker,
        length_mm=5.12,
        variability=0.0,  # the velocity as configured
    )
    props = draw_vessel(cfg, rng)
    vessel = SimVessel(props, rng, 0.69e-3)
    x = axial_positions_mm(config, props.length_mm)
    times, frames = [], []
    next_frame = 0.0
    for k in range(int(duration_s / TICK)):
        vessel.step(TICK, 3.0, 0.0)
        if (k + 1) * TICK >= next_frame:
            inner = vessel.inner_diameter_along_um(x)
            outer = vessel.outer_diameter_along_um(x)
            frames.append(render_frame(outer, inner, config=config, rng=rng, t_s=(k + 1) * TICK))
            times.append((k + 1) * TICK)
            next_frame += 1 / FPS
    return np.array(times), np.array(frames), props


def propagation_bench() -> None:
    print("## Propagation along the vessel (5 sites, 30 fps, 4 um/px, 30 s per vessel)\n")
    print(
        "| velocity (mm/s) | pacemaker | contractions | velocity error (%) median / max "
        "| direction right | pacemaker error (% of length) max |"
    )
    print("|---|---|---|---|---|---|")
    one = five = 0.0
    n_frames = 0
    for velocity in (2.0, 10.0, 30.0):
        for pacemaker, truth_direction in ((0.0, "+x"), (0.3, "both"), (0.55, "both"), (1.0, "-x")):
            t, frames, props = _wave_frames(velocity, pacemaker, seed=int(velocity * 10))
            t0 = time.perf_counter()
            sites = track_sites(frames, 5, um_per_px=4.0, n_lines=24)
            five += time.perf_counter() - t0
            t0 = time.perf_counter()
            track_frames(frames, 4.0, "horizontal", None, 24)
            one += time.perf_counter() - t0
            n_frames += len(frames)
            d = sites["inner_diameter"].unstack("site").to_numpy().T
            position = np.asarray(sites.attrs["position_px"]) * 4e-3
            out = propagation(d, t, position)
            err = np.abs(out["velocity_mm_s"] / props.conduction_velocity_mm_s - 1) * 100
            pace = np.abs(out["pacemaker_mm"] - pacemaker * props.length_mm) / props.length_mm
            print(
                f"| {props.conduction_velocity_mm_s:.2f} | {pacemaker:.2f} | {len(out)} "
                f"| {np.median(err):.1f} / {err.max():.1f} "
                f"| {(out['direction'] == truth_direction).sum()} of {len(out)} "
                f"| {pace.max() * 100:.1f} |"
            )
    print(
        f"\ntracking speed: one site (24 scan lines) {n_frames / one:.0f} frames/s, five sites "
        f"(24 lines each) {n_frames / five:.0f} frames/s ({five / one:.1f}x the time)\n"
    )


def cohort(vessels: int) -> None:
    protocol = protocol_variant("validation", camera={"enabled": False})
    root = Path(tempfile.mkdtemp(prefix="elps-bench-metrics-"))
    tables, truth_rows = {}, []
    sim_wall = metrics_wall = 0.0
    for seed in range(vessels):
        t0 = time.perf_counter()
        ds, t, stage, names, onsets = _sim_run(protocol, root / f"seed{seed}", seed)
        sim_wall += time.perf_counter() - t0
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
    parser.add_argument("--traces", type=int, default=40, help="drifting traces per kind")
    parser.add_argument("--seeds", type=int, default=5, help="vessels per protocol (passive)")
    parser.add_argument("--no-passive", action="store_true", help="skip active vs passive")
    parser.add_argument("--no-propagation", action="store_true", help="skip propagation")
    parser.add_argument("--no-cohort", action="store_true", help="skip the Fig. 6b simulations")
    args = parser.parse_args()
    accuracy(args.vessels, args.draws)
    drifting_baselines(args.traces)
    if not args.no_passive:
        passive_active(args.seeds)
    if not args.no_propagation:
        propagation_bench()
    if not args.no_cohort:
        cohort(args.vessels)


if __name__ == "__main__":
    main()
