"""Processing and reporting many runs, in parallel on a Dask cluster.

:func:`process_runs` runs :func:`elps.reports.content.process_and_report` on every run
directory: one after the other when ``scheduler`` is ``"serial"`` (or for a single run),
else as one task per run on a ``dask.distributed`` cluster -- a
:class:`distributed.LocalCluster` of worker processes by default, or the cluster whose
scheduler listens at ``scheduler`` (``tcp://host:8786``). Each task is the same
deterministic function of its run directory and options as the serial call, so the outputs
are identical. A progress bar (tqdm) counts finished runs.

Dask is an optional dependency (``pip install elps[parallel]``); without it several runs are
processed serially, with a warning.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from elps.errors import InputError
from elps.reports.content import RunOutcome, process_and_report

log = logging.getLogger(__name__)

SERIAL = "serial"


def dask_available() -> bool:
    """Whether dask.distributed can be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def _serial(
    run_dirs: Sequence[str | Path], progress: bool, options: dict[str, Any]
) -> list[RunOutcome | InputError]:
    out: list[RunOutcome | InputError] = []
    bar = tqdm(run_dirs, desc="runs", unit="run", disable=not progress or len(run_dirs) < 2)
    for run_dir in bar:
        try:
            out.append(process_and_report(run_dir, **options))
        except InputError as exc:
            out.append(exc)
    return out


def process_runs(
    run_dirs: Sequence[str | Path],
    *,
    scheduler: str | None = None,
    n_workers: int | None = None,
    progress: bool = True,
    **options: Any,
) -> list[RunOutcome | InputError]:
    """Process and report every run; one result per run, in the order given: its
    :class:`~elps.reports.content.RunOutcome`, or the :class:`~elps.errors.InputError` that
    stopped it (the other runs go on).

    ``scheduler``: ``None`` for a new LocalCluster (``n_workers`` processes, default
    min(runs, CPUs), one thread each), an address for an existing cluster, ``"serial"`` for
    no Dask. ``options``: keyword arguments of :func:`elps.processing.pipeline.process_run`
    (its own progress bar is off on the workers) and of
    :func:`elps.reports.content.process_and_report` (the passive diameter's source).
    """
    run_dirs = list(run_dirs)
    if scheduler == SERIAL or (scheduler is None and len(run_dirs) < 2):
        return _serial(run_dirs, progress, {"progress": progress, **options})
    if not dask_available():
        if scheduler is not None:
            raise InputError(
                f"--scheduler {scheduler}: dask.distributed is not installed "
                "(pip install 'elps[parallel]')"
            )
        log.warning("dask.distributed not installed: processing %d runs serially", len(run_dirs))
        return _serial(run_dirs, progress, {"progress": progress, **options})
    from distributed import Client, LocalCluster, as_completed

    options = {**options, "progress": False}
    if scheduler is None:
        workers = n_workers or max(1, min(len(run_dirs), os.cpu_count() or 1))
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.WARNING,
        )
        client = Client(cluster)
    else:
        cluster = None
        try:
            client = Client(scheduler)
        except (OSError, ValueError) as exc:  # a bad address, or nothing listens (timeout)
            raise InputError(
                f"--scheduler {scheduler}: cannot connect ({exc}); expected the address of a "
                "running Dask scheduler, e.g. tcp://host:8786, or 'serial'"
            ) from None
    try:
        futures = [
            client.submit(process_and_report, str(run_dir), pure=False, **options)
            for run_dir in run_dirs
        ]
        index = {f.key: k for k, f in enumerate(futures)}
        results: dict[int, RunOutcome | InputError] = {}
        bar = tqdm(total=len(futures), desc="runs", unit="run", disable=not progress)
        for future in as_completed(futures):
            k = index[future.key]
            try:
                results[k] = future.result()
            except InputError as exc:
                results[k] = exc
            bar.update()
        bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return [results[k] for k in range(len(futures))]
