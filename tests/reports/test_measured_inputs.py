"""The inputs that change published numbers (issue 13, item 4): the vessel length and the
passive diameter come from the protocol, the command line or a passive stage, and the report
says where each came from instead of a silent default."""

from __future__ import annotations

import pytest
import yaml
from report_runs import acquire_run

from elps.cli import process_main
from elps.errors import InputError
from elps.processing.pipeline import process_run
from elps.reports.content import build_run_report


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return acquire_run(tmp_path_factory.mktemp("inputs"))


def _summary(run, passive_stage=None, passive_diameter_um=None, **options):
    processed = process_run(run, window_s=2.0, progress=False, write=False, **options)
    report = build_run_report(
        processed, passive_stage=passive_stage, passive_diameter_um=passive_diameter_um
    )
    return processed, report


def test_the_report_says_where_the_vessel_length_came_from(run, tmp_path):
    processed, report = _summary(run)
    assert report.summary["vessel length"] == (
        "5 mm, from the simulated vessel (the simulator's default length)"
    )
    processed, report = _summary(run, vessel_length_mm=10.0)
    assert processed.attrs["hydraulics"]["vessel_length_mm"] == 10.0
    assert report.summary["vessel length"].startswith("10 mm, from the processing's input")
    # stroke volume is a cylinder of that length: twice the length, twice the volume
    if len(report.contractions):
        _, five = _summary(run)
        ratio = report.contractions["stroke_volume"] / five.contractions["stroke_volume"]
        assert ratio.to_numpy() == pytest.approx(2.0)
    written = yaml.safe_load((run / "protocol.yaml").read_text())
    assert "length_mm" not in (written.get("vessel") or {})
    copy = tmp_path / "run"
    import shutil

    shutil.copytree(run, copy)
    written["vessel"] = {**(written.get("vessel") or {}), "length_mm": 5.0}
    (copy / "protocol.yaml").write_text(yaml.safe_dump(written))
    _, report = _summary(copy)
    assert report.summary["vessel length"] == "5 mm, from the protocol (vessel.length_mm)"
    with pytest.raises(InputError, match="vessel_length_mm"):
        process_run(run, vessel_length_mm=-1.0, progress=False, write=False)


def test_the_report_says_where_the_passive_diameter_came_from(run):
    _, none = _summary(run)
    assert none.summary["passive diameter"].startswith("none, so no tone")
    assert none.metrics["tone"].isna().all()
    _, stage = _summary(run, passive_stage="no_flow")
    assert stage.summary["passive diameter"].startswith("the mean diameter of stage 'no_flow'")
    assert "held Pavg" in stage.summary["passive diameter"]
    assert stage.metrics["tone"].notna().all()
    _, given = _summary(run, passive_diameter_um=700.0)
    assert given.summary["passive diameter"] == "given: 700 µm at every Pavg"
    assert (given.metrics["passive_diameter"] == 700.0).all()
    with pytest.raises(InputError, match="passive_stage"):
        _summary(run, passive_stage="no such stage")


def test_elps_process_takes_them_and_refuses_both_passive_sources(run, capsys):
    assert process_main([str(run), "--quiet", "--window-s", "2", "--vessel-length-mm", "9",
                         "--passive-stage", "no_flow"]) == 0  # fmt: skip
    html = (run / "processed" / "report.html").read_text()
    assert "9 mm, from the processing" in html and "the mean diameter of stage" in html
    with pytest.raises(SystemExit) as exit_:
        process_main([str(run), "--passive-stage", "no_flow", "--passive-diameter-um", "600"])
    assert exit_.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_an_unknown_passive_stage_is_refused_before_anything_is_written(tmp_path, capsys):
    run = acquire_run(tmp_path / "fresh")
    assert not (run / "processed").exists()
    assert process_main([str(run), "--quiet", "--passive-stage", "nosuchstage"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'nosuchstage' is not a stage of this run" in err[0]
    assert "no_flow" in err[0]  # the stages it could be
    assert not (run / "processed").exists()
