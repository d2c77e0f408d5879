"""``elps-process`` writes the per-run reports, a cohort report for several runs, and gives
the same results on a Dask cluster as serially."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import yaml
from report_runs import acquire_run

from elps.cli import process_main
from elps.errors import InputError
from elps.processing.pipeline import process_run
from elps.reports.parallel import process_runs


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cohort")
    return [acquire_run(root / f"seed{seed}", seed=seed) for seed in (1, 2)]


STEPS = (
    "reading run",
    "synchronising clocks",
    "flow and shear",
    "trend fits",
    "writing processed/",
    "contractions",
    "writing report: figures",
    "writing report: HTML",
    "writing report: PDF",
)
"""What elps-process says on stderr, in order, for a run without video."""


def test_one_run_gets_its_html_and_pdf_report_and_quiet_says_no_step(runs, capsys):
    assert process_main([str(runs[0]), "--quiet", "--window-s", "2"]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == f"{runs[0]}/processed/report.html"
    assert not [step for step in STEPS if step in captured.err]
    out = runs[0] / "processed"
    assert (out / "report.html").read_text().startswith("<!DOCTYPE html>")
    assert (out / "report.pdf").read_bytes()[:5] == b"%PDF-"


def test_each_step_is_said_on_stderr_as_it_starts(runs, capsys):
    assert process_main([str(runs[1]), "--window-s", "2"]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == f"{runs[1]}/processed/report.html"  # stdout: the result
    said = [line for line in captured.err.splitlines() if line.startswith("run: ")]
    assert [line.removeprefix("run: ") for line in said] == list(STEPS)  # run: the folder


def test_tracking_the_video_is_a_bar_that_says_so(tmp_path, capsys):
    from conftest import small_protocol

    from elps.acquisition.session import acquire

    protocol = tmp_path / "p.yaml"
    stages = {"name": "flow", "duration_s": 2, "dP": 1, "Pavg": 3}
    protocol.write_text(yaml.safe_dump(small_protocol(stages, camera=True)))
    run = acquire(protocol, tmp_path / "run", progress=False).run_dir
    process_run(run, progress=True, write=False)
    err = capsys.readouterr().err
    assert "run: tracking diameter: 100%" in err
    assert "camera:" not in err
    assert (
        err.index("synchronising clocks")
        < err.index("tracking diameter")
        < err.index("run: tracking 5 sites along the vessel")
        < err.index("run: tracking sites 5/5: 100%")
        < err.index("flow and shear")
    )


def _outputs(run):
    out = run / "processed"
    return {
        name: (out / name).read_bytes()
        for name in ("windows.csv", "frames.csv", "fits.csv", "fits.json")
    }


@pytest.mark.slow
def test_several_runs_on_dask_match_serial_and_give_a_cohort(runs, tmp_path, capsys):
    from distributed import LocalCluster

    assert process_main([*map(str, runs), "--quiet", "--scheduler", "serial"]) == 0
    serial = [_outputs(r) for r in runs]
    lines = capsys.readouterr().out.split()
    parent = runs[0].parent.parent
    assert lines == [
        f"{runs[0]}/processed/report.html",
        f"{runs[1]}/processed/report.html",
        str(parent / "cohort" / "cohort_report.html"),
    ]
    serial_tests = (parent / "cohort" / "cohort_tests.csv").read_text()
    assert "frequency" in serial_tests
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
        argv = [*map(str, runs), "--quiet", "--scheduler", cluster.scheduler_address]
        assert process_main([*argv, "--cohort-out", str(tmp_path / "c")]) == 0
    assert capsys.readouterr().out.split()[-1] == str(tmp_path / "c" / "cohort_report.html")
    assert [_outputs(r) for r in runs] == serial
    assert (tmp_path / "c" / "cohort_tests.csv").read_text() == serial_tests
    for run in runs:
        assert (run / "processed" / "report.pdf").stat().st_size > 10_000


def test_a_bad_run_among_several_is_reported_and_the_others_processed(runs, tmp_path, capsys):
    assert process_main([str(tmp_path), str(runs[0]), "--quiet", "--scheduler", "serial"]) == 2
    captured = capsys.readouterr()
    assert "not a run directory" in captured.err
    assert captured.out.split() == [f"{runs[0]}/processed/report.html"]  # no cohort of one run


def test_dask_tasks_return_in_order_with_errors_and_serial_tables(runs, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(processes=False, n_workers=2, dashboard_address=None) as cluster:
        results = process_runs(
            [tmp_path, runs[1]],
            scheduler=cluster.scheduler_address,
            progress=False,
            window_s=2.0,
        )
    assert isinstance(results[0], InputError) and "not a run directory" in str(results[0])
    outcome = results[1]
    assert outcome.run_dir == runs[1] and outcome.html.is_file() and outcome.pdf.is_file()
    serial = process_run(runs[1], window_s=2.0, progress=False, write=False)
    on_disk = pd.read_csv(outcome.processed_dir / "windows.csv")
    np.testing.assert_array_equal(on_disk["Q_mean"], serial.windows["Q_mean"])
    assert list(outcome.metrics.index) == ["no_flow", "flow"]


def test_sites_is_0_or_at_least_3_and_its_default_is_the_pipelines(runs, capsys):
    from elps.cli.process import SITES_DEFAULT_TEXT
    from elps.processing.pipeline import DEFAULT_SITES

    assert SITES_DEFAULT_TEXT == str(DEFAULT_SITES)
    for bad in ("2", "-1", "many"):
        with pytest.raises(SystemExit) as exit_:
            process_main([str(runs[0]), "--sites", bad])
        assert exit_.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "--sites" in err
    assert process_main([str(runs[0]), "--quiet", "--window-s", "2", "--sites", "0"]) == 0
