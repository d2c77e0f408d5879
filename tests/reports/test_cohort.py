"""Cohort reports: vessel names, the stages compared, the paired tests (against scipy) and
the files, with the chart rendered where pdftoppm/Chromium are present."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pypdf
import pytest
from rendering import chromium_images, pdf_pages_as_png
from scipy import stats

from elps.errors import InputError
from elps.reports.cohort import (
    cohort_table,
    cohort_tests,
    common_parent,
    compared_stages,
    vessel_ids,
    write_cohort_report,
    write_runs_cohort,
)
from elps.reports.content import RunOutcome

NO_FLOW = [6.0, 5.2, 7.1, 6.4, 5.8]
FLOW = [4.1, 4.5, 5.0, 4.2, 4.9]


def _metrics(no_flow: float, flow: float) -> pd.DataFrame:
    table = pd.DataFrame(
        {"frequency": [7.0, no_flow, flow], "EF": [0.3, 0.3, 0.2 + flow / 100]},
        index=pd.Index(["equilibrate", "no_flow", "flow"], name="stage"),
    )
    return table


def test_common_parent_and_vessel_ids(tmp_path):
    runs = [tmp_path / "a" / "run", tmp_path / "b" / "run"]
    assert common_parent(runs) == tmp_path
    assert vessel_ids(runs) == ["a/run", "b/run"]
    assert vessel_ids([tmp_path / "x", tmp_path / "y"]) == ["x", "y"]
    assert common_parent([tmp_path / "x"]) == tmp_path
    with pytest.raises(InputError):
        common_parent([])


def test_compared_stages():
    table = cohort_table({"v1": _metrics(6, 4), "v2": _metrics(5, 4)})
    assert compared_stages(table) == ("no_flow", "flow")
    other = cohort_table({"v1": _metrics(6, 4).rename(index={"no_flow": "a", "flow": "b"})})
    assert compared_stages(other) == ("equilibrate", "a")
    assert compared_stages(cohort_table({})) is None


def test_paired_frequency_test_and_files(tmp_path):
    pairs = enumerate(zip(NO_FLOW, FLOW, strict=True))
    metrics = {f"seed{k}": _metrics(a, b) for k, (a, b) in pairs}
    report = write_cohort_report(metrics, tmp_path / "cohort")
    freq = report.tests.loc["frequency"]
    ref = stats.ttest_rel(NO_FLOW, FLOW)
    assert freq["n"] == 5
    assert freq["p"] == pytest.approx(ref.pvalue)
    assert freq["t"] == pytest.approx(ref.statistic)
    assert freq["mean_a"] == pytest.approx(np.mean(NO_FLOW))
    assert freq["sem_b"] == pytest.approx(stats.sem(FLOW))
    assert report.tests.index.tolist() == ["frequency", "EF"]  # the values in the tables
    for path in report.files:
        assert path.is_file()
    records = json.loads((tmp_path / "cohort" / "cohort_tests.json").read_text())
    assert records[0]["value"] == "frequency" and records[0]["p"] == pytest.approx(ref.pvalue)
    csv = pd.read_csv(tmp_path / "cohort" / "cohort_tests.csv", index_col="value")
    assert csv.loc["frequency", "p"] == pytest.approx(ref.pvalue)
    back = pd.read_csv(tmp_path / "cohort" / "cohort_metrics.csv", index_col=["vessel", "stage"])
    assert back.loc[("seed2", "flow"), "frequency"] == FLOW[2]
    # a small cohort's tests, chart and table share one A4 page: Table 1 (the tests), the
    # chart, Table 2 (the metrics)
    (page,) = pypdf.PdfReader(report.out_dir / "cohort_report.pdf").pages
    text = " ".join(page.extract_text().split())
    assert "Table 1. Paired tests between the stages." in text
    assert "Table 2. Contraction metrics per vessel and stage." in text
    assert len(pdf_pages_as_png(report.out_dir / "cohort_report.pdf", tmp_path / "png")) == 1
    assert chromium_images(report.out_dir / "cohort_report.html", tmp_path) == (1, 0)


def test_a_value_with_a_single_complete_pair_is_left_out_of_the_tests():
    """EF is known in both stages for one vessel only: no test of it (a paired test needs
    two pairs); frequency, complete for all five, is tested."""
    pairs = enumerate(zip(NO_FLOW, FLOW, strict=True))
    metrics = {f"seed{k}": _metrics(a, b) for k, (a, b) in pairs}
    for k in range(1, 5):
        metrics[f"seed{k}"].loc["flow", "EF"] = np.nan
    tests = cohort_tests(cohort_table(metrics), "no_flow", "flow")
    assert tests.index.tolist() == ["frequency"]
    assert tests.loc["frequency", "n"] == 5


def _outcomes(tmp_path, seeds):
    """Processed simulated runs of one protocol with these seeds (metadata.json only)."""
    outcomes = []
    for k, (seed, a, b) in enumerate(zip(seeds, NO_FLOW, FLOW, strict=False)):
        run = tmp_path / "runs" / f"seed{k}"
        run.mkdir(parents=True)
        meta = {"backend": "sim", "seed": seed, "protocol": {"name": "validation", "seed": seed}}
        (run / "metadata.json").write_text(json.dumps(meta))
        outcomes.append(
            RunOutcome(
                run_dir=run,
                processed_dir=run / "processed",
                html=run / "processed" / "report.html",
                pdf=run / "processed" / "report.pdf",
                metrics=_metrics(a, b),
                warnings=(),
            )
        )
    return outcomes


def test_the_cohort_of_processed_runs_goes_into_cohort_beside_them(tmp_path):
    report = write_runs_cohort(_outcomes(tmp_path, range(5)))
    assert report.out_dir == tmp_path / "runs" / "cohort"
    assert (tmp_path / "runs" / "cohort" / "cohort_report.pdf").is_file()
    assert report.table.index.get_level_values("vessel").unique().tolist() == [
        f"seed{k}" for k in range(5)
    ]
    assert "one simulated vessel" not in (report.out_dir / "cohort_report.html").read_text()


def test_simulated_runs_of_one_seed_are_named_as_one_vessel(tmp_path, caplog):
    """Re-running the quickstart twice gives the same simulated vessel twice: the report
    says so (and how to give each its own), the log warns."""
    report = write_runs_cohort(_outcomes(tmp_path, [1, 1, 2, 1, 3]))
    html = (report.out_dir / "cohort_report.html").read_text()
    note = "seed0, seed1, seed3 are one simulated vessel (the same protocol and seed 1)"
    assert note in html and "elps-acquire --seed N" in html
    assert note in caplog.text


def test_runs_without_diameter_give_a_cohort_report_without_tests(tmp_path):
    report = write_cohort_report({"a": pd.DataFrame(), "b": pd.DataFrame()}, tmp_path)
    assert report.stages is None and report.tests.empty and report.table.empty
    assert json.loads((tmp_path / "cohort_tests.json").read_text()) == []
    assert "no tests" in (tmp_path / "cohort_report.html").read_text()


def test_the_cohort_compares_the_propagation_velocity_between_stages():
    from elps.reports.cohort import cohort_table, cohort_tests
    from elps.reports.content import with_propagation

    metrics, per_vessel = {}, {"v1": (10.0, 7.0), "v2": (12.0, 8.5), "v3": (9.0, 7.5)}
    for vessel, (no_flow, flow) in per_vessel.items():
        stages = pd.Index(["no_flow", "flow"], name="stage")  # as summarize_stages has it
        table = pd.DataFrame({"frequency": [no_flow / 2, flow / 3]}, index=stages)
        propagation = pd.DataFrame(
            {"velocity_mm_s": [no_flow, flow], "pacemaker_mm": [1.0, flow / 7]},
            index=stages,
        )
        metrics[vessel] = with_propagation(table, propagation)
    assert metrics["v1"].attrs["units"]["velocity_mm_s"] == "mm/s"
    tests = cohort_tests(cohort_table(metrics), "no_flow", "flow")
    row = tests.loc["velocity_mm_s"]
    assert row["n"] == 3 and row["unit"] == "mm/s"
    assert row["mean_difference"] == pytest.approx((3.0 + 3.5 + 1.5) / 3)
    # without sites nothing is added, so camera-less cohorts compare what they did
    plain = pd.DataFrame({"frequency": [6.0]}, index=["no_flow"])
    assert list(with_propagation(plain, pd.DataFrame()).columns) == ["frequency"]
