"""Cohort reports: several runs (one vessel each) compared between two stages.

The paper's Fig. 6b: contraction frequency with no flow and under a steady dP of 1 cmH2O,
n = 5 vessels, paired two-tailed t-test (:func:`elps.metrics.statistics.compare_stages`,
with the Wilcoxon signed-rank test and the effect size beside it). The same paired test is
run for the other :data:`TESTED_VALUES`. :func:`write_cohort_report` writes, into ``cohort/``
under the runs' common parent directory (or a given folder):

    cohort_metrics.csv   one row per vessel and stage: the summarize_stages columns
    cohort_tests.csv     one row per tested value: n, means +- SEM, p, effect size, Wilcoxon
    cohort_tests.json    the same as a JSON list (NaN as null), with the units
    cohort_report.html   the Fig. 6b chart, the tests and the table (self-contained)
    cohort_report.pdf    the same
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from elps.errors import InputError
from elps.metrics.statistics import compare_stages
from elps.reports import figures, tables
from elps.reports.content import METRICS_UNITS, RunOutcome
from elps.reports.html import cohort_html
from elps.reports.pdf import Document, write_pages
from elps.reports.style import laid_out
from elps.rundir import read_metadata

log = logging.getLogger(__name__)

COHORT_DIR = "cohort"
DEFAULT_STAGES = ("no_flow", "flow")
"""The validation protocol's stages (paper section 2.1)."""
TESTED_VALUES = ("frequency", "EF", "FPF", "amplitude", "D_mean", "velocity_mm_s")
"""Per-stage metrics compared between the two stages; ``frequency`` is the Fig. 6b one;
``velocity_mm_s`` the contractions' median propagation velocity (runs with sites; left out
with fewer than two vessels timed in both stages)."""


@dataclass(frozen=True)
class CohortReport:
    """A written cohort report: its folder, the per vessel x stage ``table`` (index levels
    ``vessel``, ``stage``), the ``tests`` (one row per value, index ``value``), the compared
    stages and the files."""

    out_dir: Path
    table: pd.DataFrame
    tests: pd.DataFrame
    stages: tuple[str, str] | None
    files: tuple[Path, ...]


def common_parent(run_dirs: Sequence[str | Path]) -> Path:
    """The deepest directory holding every run directory."""
    if not run_dirs:
        raise InputError("run_dirs: expected at least one run directory")
    paths = [str(Path(p).resolve()) for p in run_dirs]
    parent = Path(os.path.commonpath(paths))
    return parent.parent if str(parent) in paths else parent


def vessel_ids(run_dirs: Sequence[str | Path]) -> list[str]:
    """A name per run: its directory name, or its path under the common parent where the
    names repeat."""
    names = [Path(p).resolve().name for p in run_dirs]
    if len(set(names)) == len(names):
        return names
    parent = common_parent(run_dirs)
    return [str(Path(p).resolve().relative_to(parent)) for p in run_dirs]


def cohort_table(metrics: Mapping[str, pd.DataFrame]) -> pd.DataFrame:
    """The ``summarize_stages`` tables of several vessels as one table (index levels
    ``vessel``, ``stage``); vessels without metrics (no diameter) are left out."""
    present = {v: t for v, t in metrics.items() if len(t)}
    if not present:
        return pd.DataFrame(
            index=pd.MultiIndex.from_tuples([], names=["vessel", "stage"]),
            columns=list(METRICS_UNITS),
        )
    table = pd.concat(present, names=["vessel"])
    table.attrs["units"] = dict(METRICS_UNITS)
    return table


def compared_stages(table: pd.DataFrame) -> tuple[str, str] | None:
    """:data:`DEFAULT_STAGES` when every vessel has both, else the first two stages (in the
    order of the first vessel) that every vessel has; ``None`` when there are not two."""
    if table.empty:
        return None
    by_vessel = table.reset_index().groupby("vessel", sort=False)["stage"].apply(list)
    common = [s for s in by_vessel.iloc[0] if all(s in stages for stages in by_vessel)]
    if all(s in common for s in DEFAULT_STAGES):
        return DEFAULT_STAGES
    return (common[0], common[1]) if len(common) >= 2 else None


def cohort_tests(
    table: pd.DataFrame,
    stage_a: str,
    stage_b: str,
    values: Sequence[str] = TESTED_VALUES,
) -> pd.DataFrame:
    """Paired two-tailed tests (``compare_stages``) of each of ``values`` between ``stage_a``
    and ``stage_b`` across the vessels of ``table`` (:func:`cohort_table`): one row per
    value (index ``value``), the :class:`~elps.metrics.statistics.PairedTest` fields as
    columns, plus ``stage_a``, ``stage_b`` and ``unit``. Values with fewer than two
    complete pairs (or not in the table) are left out."""
    rows = {}
    for value in (v for v in values if v in table):
        pairs = table[value].unstack("stage")[[stage_a, stage_b]].dropna()
        if len(pairs) < 2:
            continue
        result = compare_stages(table, stage_a, stage_b, value=value)
        rows[value] = {
            "stage_a": stage_a,
            "stage_b": stage_b,
            "unit": METRICS_UNITS.get(value, ""),
            **dataclasses.asdict(result),
        }
    out = pd.DataFrame.from_dict(rows, orient="index")
    out.index.name = "value"
    return out


def _json_ready(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value.item() if hasattr(value, "item") else value


def write_cohort_report(
    metrics: Mapping[str, pd.DataFrame],
    out_dir: str | Path,
    *,
    stages: tuple[str, str] | None = None,
    runs: Sequence[str | Path] = (),
    notes: Sequence[str] = (),
) -> CohortReport:
    """Write the cohort report of ``metrics`` ({vessel: summarize_stages table}) into
    ``out_dir`` (module docstring), comparing ``stages`` (default :func:`compared_stages`).
    ``runs``: the run directories, listed in the report; ``notes``: said under the title
    (and logged as warnings)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = cohort_table(metrics)
    stages = compared_stages(table) if stages is None else stages
    tests = cohort_tests(table, *stages) if stages is not None else pd.DataFrame()
    table.to_csv(out / "cohort_metrics.csv")
    tests.to_csv(out / "cohort_tests.csv")
    records = [
        {"value": value, **{k: _json_ready(v) for k, v in row.items()}}
        for value, row in tests.iterrows()
    ]
    (out / "cohort_tests.json").write_text(json.dumps(records, indent=1) + "\n")
    drawings = []
    if stages is not None and "frequency" in tests.index:
        drawings.append(
            (
                f"Contraction frequency, {stages[0]} vs {stages[1]} (cf. Fig. 6b of Kornuta et "
                "al.): one line per vessel, bars the mean ± SEM, the paired two-tailed p.",
                functools.partial(
                    figures.cohort_figure, table, *stages, p=float(tests.loc["frequency", "p"])
                ),
            )
        )
    figs = [(caption, laid_out(draw()), draw) for caption, draw in drawings]
    if stages is None:
        description = "Fewer than two stages common to every vessel: no tests."
    else:
        description = (
            f"{table.index.get_level_values('vessel').nunique()} vessels; paired two-tailed "
            f"t-tests (Wilcoxon signed-rank beside them), {stages[0]} − {stages[1]}."
        )
    for note in notes:
        log.warning("%s", note)
    description = " ".join([description, *notes])
    title = "ELPS cohort report"
    shown = []
    if len(tests):
        shown.append(tables.tests_table(tests, "Paired tests between the stages."))
    if len(table):
        shown.append(tables.metrics_table(table, "Contraction metrics per vessel and stage."))
    (out / "cohort_report.html").write_text(
        cohort_html(title, description, shown, [f[:2] for f in figs], [str(r) for r in runs]),
        encoding="utf-8",
    )
    doc = Document(title)
    doc.title(title, description)
    for number, shown_table in enumerate(shown[:1], start=1):
        doc.table(shown_table, number)
    for number, (caption, fig, draw) in enumerate(figs, start=1):
        doc.figure(fig, draw, number, caption)
    for number, shown_table in enumerate(shown[1:], start=2):
        doc.table(shown_table, number)
    if runs:
        doc.heading("Runs")
        doc.bullets([str(r) for r in runs])
    write_pages(doc.finish(), out / "cohort_report.pdf")
    files = tuple(
        out / name
        for name in (
            "cohort_metrics.csv",
            "cohort_tests.csv",
            "cohort_tests.json",
            "cohort_report.html",
            "cohort_report.pdf",
        )
    )
    return CohortReport(out_dir=out, table=table, tests=tests, stages=stages, files=files)


def write_runs_cohort(
    outcomes: Sequence[RunOutcome], out_dir: str | Path | None = None
) -> CohortReport:
    """The cohort report of processed runs (:func:`elps.reports.content.process_and_report`),
    into ``out_dir`` (default ``cohort/`` under the runs' common parent); vessels are named
    by :func:`vessel_ids`."""
    runs = [o.run_dir for o in outcomes]
    out = Path(out_dir) if out_dir is not None else common_parent(runs) / COHORT_DIR
    vessels = vessel_ids(runs)
    metrics = dict(zip(vessels, (o.metrics for o in outcomes), strict=True))
    return write_cohort_report(metrics, out, runs=runs, notes=same_simulated_vessel(runs, vessels))


def same_simulated_vessel(runs: Sequence[Path], vessels: Sequence[str]) -> list[str]:
    """A note for each group of simulated runs that are one vessel: the same resolved
    protocol and seed give the same simulated vessel, and its repeats add nothing to a
    paired test (``elps-acquire --seed N`` gives each run its own)."""
    groups: dict[tuple[str, object], list[str]] = {}
    for run, vessel in zip(runs, vessels, strict=True):
        meta = read_metadata(Path(run))
        if meta.get("backend") == "sim":
            key = (json.dumps(meta.get("protocol"), sort_keys=True), meta.get("seed"))
            groups.setdefault(key, []).append(vessel)
    return [
        f"{', '.join(same)} are one simulated vessel (the same protocol and seed {seed}): "
        "their differences are the same numbers, and a paired test of them says nothing; "
        "acquire each with its own seed (elps-acquire --seed N)."
        for (_, seed), same in groups.items()
        if len(same) > 1
    ]
