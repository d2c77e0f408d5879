"""``elps-identify`` as a user meets it: bad arguments refused in one line before anything is
written, the output folder written all or nothing, progress on stderr."""

from __future__ import annotations

from pathlib import Path

import pytest
from command_runs import assert_refused, run_cli, run_main, snapshot

from elps.acquisition.control.model import load_model
from elps.cli import identify_main

DEFAULT_OUT = Path("identification")
SHORT = ["--duration-s", "2"]
"""An excitation long enough to identify the order-6 model (the default records 60 s)."""


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--seed", "-1"], "argument --seed: expected a non-negative integer, got '-1'"),
        (["--rate-hz", "0"], "argument --rate-hz: expected a sampling rate in Hz"),
    ],
)
def test_bad_excitation_arguments_are_one_line_and_write_nothing(tmp_path, argv, said):
    assert_refused(run_cli("identify", "--excite", *argv, cwd=tmp_path), "elps-identify", said)
    assert snapshot(tmp_path) == {}


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--excite", "--band-hz", "200"], "argument --band-hz: expected at most the Nyquist"),
        (["--excite", "--duration-s", "-5"], "argument --duration-s: expected a record length"),
        (["--excite", "--amplitude-V", "0"], "argument --amplitude-V: expected a drive level"),
        (["--excite", "--order", "0"], "argument --order: expected a positive integer"),
        (["--excite", "--fraction", "1"], "argument --fraction: expected the share"),
        (["--excite", "--protocol", "nonexist"], "no sample protocol 'nonexist'"),
        (["missing.csv"], "missing.csv: not found"),
        ([], "give a RUN_DIR or CSV, or --excite"),
    ],
)
def test_other_bad_arguments_are_one_line_and_write_nothing(
    tmp_path, monkeypatch, capsys, argv, said
):
    monkeypatch.chdir(tmp_path)
    assert_refused(run_main(identify_main, argv, capsys), "elps-identify", said)
    assert snapshot(tmp_path) == {}


def test_a_second_run_refuses_before_writing_and_force_replaces(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    first = run_main(identify_main, ["--excite", *SHORT], capsys)
    assert first.code == 0, first.err
    names = ("excitation_run", "model.json", "validation.png", "singular_values.png", "siso.png")
    assert first.out.splitlines()[:5] == [str(DEFAULT_OUT / name) for name in names]
    # what each step does, on stderr (the excitation run with its bar)
    for step in (
        "elps-identify: excitation run: 2 s of random binary input (±0.6 V, 30 Hz band)",
        "acquire",
        "elps-identify: identifying the order-6 model",
        "elps-identify: subspace step (CVA, horizon 10) on 300 samples",
        "elps-identify: PEM refinement of the order-6 model",
        "elps-identify: PEM pass 1: cost 2 -> ",
        "elps-identify: validating on the other 300 samples",
        "elps-identify: identifying the order-3 SISO model",
        "elps-identify: writing model.json and the figures",
    ):
        assert step in first.err
    # the model names its record where it is, not where it was written first
    assert load_model(DEFAULT_OUT / "model.json").meta["source"] == str(
        DEFAULT_OUT / "excitation_run"
    )
    before = snapshot(tmp_path)

    assert_refused(
        run_main(identify_main, ["--excite", *SHORT], capsys),
        "elps-identify",
        "identification: already holds an identification; give --force",
    )
    assert snapshot(tmp_path) == before

    # the record in the folder to be replaced cannot be its own source
    assert_refused(
        run_main(identify_main, [str(DEFAULT_OUT / "excitation_run"), "--force"], capsys),
        "elps-identify",
        "lies in the output folder identification",
    )
    assert snapshot(tmp_path) == before


def test_force_replaces_an_earlier_identification_once_the_new_one_is_complete(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    (DEFAULT_OUT / "old_run").mkdir(parents=True)
    (DEFAULT_OUT / "model.json").write_text("{}")
    ran = run_main(identify_main, ["--excite", *SHORT, "--force", "--quiet"], capsys)
    assert ran.code == 0 and ran.err == ""
    assert sorted(p.name for p in DEFAULT_OUT.iterdir()) == [
        "excitation_run",
        "model.json",
        "singular_values.png",
        "siso.png",
        "validation.png",
    ]
    assert load_model(DEFAULT_OUT / "model.json").n == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["identification"]  # nothing aside


def test_a_record_too_short_to_identify_leaves_nothing_behind(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    ran = run_main(identify_main, ["--excite", "--duration-s", "0.5", "--quiet"], capsys)
    assert_refused(ran, "elps-identify", "too few samples")
    assert snapshot(tmp_path) == {}


def test_ctrl_c_during_the_excitation_run_leaves_nothing_behind(tmp_path, monkeypatch, capsys):
    from elps.acquisition.identification import workflow

    def interrupted(out, *args, **kwargs):
        (out / "part").mkdir(parents=True)  # as far as it got
        raise KeyboardInterrupt

    monkeypatch.setattr(workflow, "excitation_run", interrupted)
    monkeypatch.chdir(tmp_path)
    ran = run_main(identify_main, ["--excite", "--quiet"], capsys)
    assert (ran.code, ran.out, ran.err) == (1, "", "elps-identify: interrupted\n")
    assert snapshot(tmp_path) == {}
