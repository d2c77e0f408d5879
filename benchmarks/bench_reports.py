"""Processing and reporting time: the validation run alone, and a cohort of 5 validation runs
(seeds 0-4, camera disabled, diameter from the simulator's truth), serial vs Dask.

    python benchmarks/bench_reports.py [--runs RUN_DIR ...] [--workers N]

Without ``--runs`` the 5 runs are simulated first (minutes; not timed). Each timing is the
wall time of ``elps.reports.parallel.process_runs`` (processing, per-run HTML + PDF report)
plus the cohort report (several runs); the Dask timing includes starting and stopping the
LocalCluster (one worker process per run, at most one per CPU).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import protocol_variant  # noqa: E402

from elps.reports.cohort import write_runs_cohort  # noqa: E402
from elps.reports.parallel import process_runs  # noqa: E402


def simulate(n: int) -> list[Path]:
    from elps.acquisition.session import acquire

    protocol = protocol_variant("validation", camera={"enabled": False})
    root = Path(tempfile.mkdtemp(prefix="elps-bench-reports-"))
    return [acquire(protocol, root / f"seed{s}", seed=s, progress=False).run_dir for s in range(n)]


def timed(runs: list[Path], dask: bool, workers: int | None) -> tuple[float, list]:
    from distributed import LocalCluster

    t0 = time.perf_counter()
    if dask:
        n = workers or min(len(runs), os.cpu_count() or 1)
        with LocalCluster(
            n_workers=n, threads_per_worker=1, dashboard_address=None, silence_logs=logging.WARNING
        ) as cluster:
            results = process_runs(runs, scheduler=cluster.scheduler_address, progress=False)
    else:
        results = process_runs(runs, scheduler="serial", progress=False)
    if len(runs) > 1:
        write_runs_cohort(results, Path(tempfile.mkdtemp(prefix="elps-bench-cohort-")))
    return time.perf_counter() - t0, results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="*", type=Path, default=None)
    parser.add_argument("--workers", type=int, default=None, help="Dask workers (default: CPUs)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    runs = args.runs or simulate(5)
    print(f"## Processing + reporting ({os.cpu_count()} CPUs)\n")
    print("| runs | serial (s) | Dask LocalCluster (s) | speed-up | identical outputs |")
    print("|---|---|---|---|---|")
    for group in (runs[:1], runs):
        serial_s, serial = timed(group, False, args.workers)
        outputs = [(r.processed_dir / "windows.csv").read_bytes() for r in serial]
        dask_s, parallel = timed(group, True, args.workers)
        same = outputs == [(r.processed_dir / "windows.csv").read_bytes() for r in parallel]
        print(
            f"| {len(group)} | {serial_s:.1f} | {dask_s:.1f} | {serial_s / dask_s:.2f} | {same} |"
        )


if __name__ == "__main__":
    main()
