"""``elps-design`` as a user meets it: bad arguments refused in one line before anything is
written, the output folder written all or nothing, progress on stderr."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from command_runs import assert_refused, run_cli, run_main, snapshot
from conftest import small_protocol

from elps.acquisition.control.design import load_gains
from elps.acquisition.protocol import load_protocol
from elps.acquisition.session import gains_path
from elps.cli import design_main

DEFAULT_OUT = Path("designs") / "elps_identified_model_300Hz"
"""Where ``elps-design reference`` writes: the reference model is a 300 Hz model."""
OFFSET_FREE_FILES = ("gains.json", "elps_gains.h", "elps_offset_free.h", "elps_offset_free.c")
"""What the default kind, offset_free, writes besides the preview."""


@pytest.fixture
def short_preview(write_protocol):
    """A 3 s protocol for the preview (the default fig4_triad runs 180 s)."""
    return str(write_protocol(small_protocol(), "short.yaml"))


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--seed", "-1"], ["argument --seed: expected a non-negative integer, got '-1'"]),
        (["--protocol", "nonexist"], ["no sample protocol 'nonexist'", "fig4_triad"]),
    ],
)
def test_the_issues_commands_are_one_line_and_write_nothing(tmp_path, argv, said):
    assert_refused(run_cli("design", "reference", *argv, cwd=tmp_path), "elps-design", *said)
    assert snapshot(tmp_path) == {}


def test_a_second_run_refuses_before_writing_and_force_replaces(
    tmp_path, short_preview, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    first = run_main(design_main, ["reference", "--protocol", short_preview], capsys)
    assert first.code == 0, first.err
    # stdout: the paths written (where they are now), then the preview's RMS errors
    printed = first.out.splitlines()
    assert printed[:5] == [str(DEFAULT_OUT / n) for n in (*OFFSET_FREE_FILES, "preview.png")]
    assert printed[5].startswith("preview ") and str(DEFAULT_OUT / "preview_run") in printed[5]
    assert "(offset_free)" in printed[5]
    # stderr: what each step does (the preview run with its bar)
    assert "elps-design: preview of the offset_free design (Hp = 5, 300 Hz): test, 3 s" in first.err
    assert "acquire" in first.err and "elps-design: writing preview.png" in first.err
    before = snapshot(tmp_path)

    # the issue's command: refused before it writes, whatever the preview would be
    line = assert_refused(
        run_cli("design", "reference", cwd=tmp_path),
        "elps-design",
        f"{DEFAULT_OUT}: already holds a design",
        "--force",
    )
    assert "preview_run" not in line
    assert snapshot(tmp_path) == before

    again = run_main(design_main, ["reference", "--no-preview", "--force", "--quiet"], capsys)
    assert again.code == 0 and again.err == ""
    assert sorted(p.name for p in DEFAULT_OUT.iterdir()) == sorted(OFFSET_FREE_FILES)
    gains = str(DEFAULT_OUT / "gains.json")
    assert (tmp_path / gains).stat().st_mtime_ns > before[gains][0]
    assert sorted(p.name for p in (tmp_path / "designs").iterdir()) == [DEFAULT_OUT.name]


def test_the_preview_run_names_its_files_where_they_end_up(tmp_path, short_preview, capsys):
    out = tmp_path / "design"
    assert (
        run_main(
            design_main, ["reference", "--out", str(out), "--protocol", short_preview], capsys
        ).code
        == 0
    )
    meta = json.loads((out / "preview_run" / "metadata.json").read_text())
    assert meta["status"] == "completed"
    assert meta["protocol_file"] == str((out / "preview_run_protocol.yaml").resolve())
    assert meta["gains"]["file"] == str((out / "gains.json").resolve())
    # the preview's protocol runs the design's gains from wherever the folder is
    protocol = load_protocol(out / "preview_run_protocol.yaml")
    assert gains_path(protocol) == out / "gains.json"
    assert protocol.loop_rate_hz == load_gains(out / "gains.json").rate_hz == 300.0


def test_a_preview_that_aborts_leaves_nothing_behind(tmp_path, write_protocol, capsys):
    tripping = write_protocol(
        small_protocol(
            {"name": "flow", "duration_s": 20, "dP": 2, "Pavg": 3},
            safety={"stroke_limit_mm": 1.0},
        )
    )
    out = tmp_path / "new" / "design"
    ran = run_main(
        design_main,
        ["reference", "--out", str(out), "--protocol", str(tripping), "--quiet"],
        capsys,
    )
    assert ran.code == 2 and "Traceback" not in ran.err
    assert "preview on" in ran.err and "aborted" in ran.err and "Motor(s) out of range" in ran.err
    assert not (tmp_path / "new").exists()  # nor the folder made for it
    assert ran.out == ""


def test_force_never_replaces_a_folder_that_is_not_a_design(tmp_path, capsys):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("keep me")
    before = snapshot(tmp_path)
    ran = run_main(
        design_main, ["reference", "--out", str(notes), "--force", "--no-preview"], capsys
    )
    assert_refused(ran, "elps-design", f"{notes}: holds files that are not a design")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--rate", "0"], "argument --rate: expected a loop rate in Hz"),
        (["--Hp", "0"], "argument --Hp: expected a positive integer"),
        (["--weights", "missing.yaml"], "argument --weights"),
        (["--out", "afile"], "argument --out"),
        (["--kind", "pid"], "argument --kind: invalid choice: 'pid'"),
        (["--disturbance", "state"], "argument --disturbance: invalid choice: 'state'"),
        (["--disturbance-Qn", "0"], "argument --disturbance-Qn: expected a covariance per tick"),
    ],
)
def test_bad_arguments_are_one_line_and_write_nothing(tmp_path, monkeypatch, capsys, argv, said):
    monkeypatch.chdir(tmp_path)
    Path("afile").write_text("")
    before = snapshot(tmp_path)
    assert_refused(run_main(design_main, ["reference", *argv], capsys), "elps-design", said)
    assert snapshot(tmp_path) == before


def test_ctrl_c_while_writing_leaves_nothing_behind(tmp_path, short_preview, monkeypatch, capsys):
    from elps.acquisition.control import design

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(design, "preview_figure", interrupted)  # after the preview run
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    ran = run_main(design_main, ["reference", "--protocol", short_preview, "--quiet"], capsys)
    assert (ran.code, ran.out, ran.err) == (1, "", "elps-design: interrupted\n")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    ("kind", "files"),
    [
        ("paper", ["elps_gains.h", "gains.json"]),
        ("constrained", ["elps_gains.h", "gains.json"]),
        ("offset_free", sorted(OFFSET_FREE_FILES)),
    ],
)
def test_each_kind_writes_its_gains_and_previews_that_kind(
    tmp_path, short_preview, capsys, kind, files
):
    out = tmp_path / "design"
    ran = run_main(
        design_main,
        ["reference", "--kind", kind, "--out", str(out), "--protocol", short_preview],
        capsys,
    )
    assert ran.code == 0, ran.err
    written = sorted(p.name for p in out.iterdir() if p.is_file())
    assert written == sorted([*files, "preview.png", "preview_run_protocol.yaml"])
    assert load_gains(out / "gains.json").kind == kind
    assert f"preview of the {kind} design" in ran.err
    meta = json.loads((out / "preview_run" / "metadata.json").read_text())
    assert meta["controller"]["kind"] == kind  # the preview ran the designed law
    assert load_protocol(out / "preview_run_protocol.yaml").controller.kind == kind


def test_the_command_kinds_are_the_control_laws():
    from elps.acquisition.control.kinds import KINDS
    from elps.cli.design import KINDS as COMMAND_KINDS

    assert COMMAND_KINDS == KINDS


def test_a_kind_that_cannot_be_designed_is_one_line_and_writes_nothing(
    tmp_path, monkeypatch, capsys
):
    """An integrating plant with an output disturbance: refused with the reason."""
    from elps.acquisition.control.model import StateSpaceModel, save_model

    monkeypatch.chdir(tmp_path)
    model = StateSpaceModel(
        G=[[1.0, 0.0], [0.0, 0.5]], H=[[1.0, 1.0], [0.0, 1.0]], C=[[1.0, 0.0], [0.0, 1.0]], Ts=0.01
    )
    save_model(model, tmp_path / "m.json")
    before = snapshot(tmp_path)
    ran = run_main(design_main, ["m.json", "--disturbance", "output", "--no-preview"], capsys)
    assert_refused(ran, "elps-design", "output: the augmented model is not detectable")
    assert snapshot(tmp_path) == before
