"""Operator marks (``events.jsonl`` lines of kind "mark", e.g. from the live console) in the
run report: a thin numbered line on every time-series figure, and a table of the marks
(time, stage, note, who) whose number the figures' captions give."""

from __future__ import annotations

from html import escape

import pytest
from matplotlib.lines import Line2D
from matplotlib.text import Text
from report_runs import acquire_run

from elps.processing.pipeline import process_run
from elps.reports.content import build_run_report, write_run_report
from elps.rundir import EventLog

MARKS = (  # (t_host_s, note, client); the run: no_flow 0-3 s, flow 3-7 s
    (5.25, "drug added (10 µM ACh)", "console@lab-pc"),
    (1.5, "bubble in pipette 1 & <cleared>", "tablet"),
)


@pytest.fixture(scope="module")
def marked(tmp_path_factory):
    run = acquire_run(tmp_path_factory.mktemp("marks"))
    events = EventLog(run / "events.jsonl")  # the run dir's own event writer, appending
    for k, (t, note, client) in enumerate(MARKS):
        events.write(t, int(t * 300), "mark", note, note=note, client=client, id=k + 1)
    events.write(6.0, 1800, "mark", "from a recording")  # an imported mark: no note, client
    events.close()
    processed = process_run(run, window_s=2.0, progress=False)
    return processed, build_run_report(processed)


def test_the_marks_are_listed_in_time_order_with_their_stage_note_and_author(marked):
    _, report = marked
    marks = report.marks
    assert marks["t_s"].tolist() == [1.5, 5.25, 6.0]
    assert marks["stage"].tolist() == ["no_flow", "flow", "flow"]
    assert marks["note"].tolist() == [MARKS[1][1], MARKS[0][1], "from a recording"]
    assert marks["client"].tolist() == ["tablet", "console@lab-pc", ""]
    (table,) = [t for t in report.tables if t.caption == "The operator's marks."]
    assert report.tables[-1] is table
    assert table.header == ("mark", "time (s)", "stage", "note", "who")
    assert table.rows[0] == ("1", "1.5", "no_flow", MARKS[1][1], "tablet")
    assert table.rows[2][-1] == "–"


def test_every_time_series_figure_draws_each_mark_as_a_numbered_line(marked):
    _, report = marked
    number = len(report.tables)  # the marks table is the last
    series = [f for f in report.figures if "operator's marks" in f.caption]
    assert len(series) >= 2  # pressure tracking, window means (and contractions, if any)
    for shown in series:
        assert f"(Table {number})" in shown.caption
        axes = [ax for ax in shown.figure.axes if ax.patch.get_visible()]  # not a twin
        for ax in axes:
            lines = [a for a in ax.get_children() if isinstance(a, Line2D)]
            x = sorted(line.get_xdata()[0] for line in lines if line.get_gid() == "mark")
            assert x == [1.5, 5.25, 6.0]
        labels = [t.get_text() for t in axes[0].texts if isinstance(t, Text)]
        assert [s for s in labels if s in ("1", "2", "3")] == ["1", "2", "3"]
    fits = [f for f in report.figures if f.caption.startswith("Trend fits")]
    assert all("operator's marks" not in f.caption for f in fits)  # not against time


def test_the_html_and_pdf_show_the_marks(marked, tmp_path):
    processed, _ = marked
    write_run_report(processed, tmp_path)
    html = (tmp_path / "report.html").read_text()
    assert "bubble in pipette 1 &amp; &lt;cleared&gt;" in html
    assert "console@lab-pc" in html and escape("The operator's marks.") in html
    assert (tmp_path / "report.pdf").read_bytes()[:5] == b"%PDF-"


def test_a_run_without_marks_has_no_marks_table_nor_lines(tmp_path):
    processed = process_run(acquire_run(tmp_path), window_s=2.0, progress=False, write=False)
    report = build_run_report(processed)
    assert report.marks.empty
    assert not any(t.caption == "The operator's marks." for t in report.tables)
    assert not any("operator's marks" in f.caption for f in report.figures)


def test_the_contractions_join_the_processed_tables_in_their_netcdf(marked):
    import json

    from elps.processing.pipeline import open_processed

    processed, _ = marked
    report = write_run_report(processed)  # into RUN_DIR/processed, beside processed.nc
    tree = open_processed(processed.run_dir)
    try:
        assert {"frames", "ticks", "windows", "fits", "contractions"} <= set(tree.children)
        assert json.loads(tree.attrs["attrs"])["window_s"] == 2.0  # the root kept
        table = tree["contractions"].to_dataset()
        assert table.sizes.get("contraction", 0) == len(report.contractions)
        assert table["t_min"].attrs["units"] == "s"
    finally:
        tree.close()
    write_run_report(processed)  # again: the group is replaced, not refused
