"""The shared argument types, the one-line parser errors and every command's safety net."""

from __future__ import annotations

import argparse
import errno

import pytest
from command_runs import run_main

from elps.cli import acquire_main, design_main, emulate_main, identify_main, main, process_main
from elps.cli.arguments import (
    EMPTY,
    CommandParser,
    command,
    directory_to_write,
    existing_file,
    file_to_write,
    float_in,
    int_in,
    non_empty,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
)
from elps.errors import InputError


@pytest.mark.parametrize(
    ("parse", "text", "value"),
    [
        (non_negative_int, "0", 0),
        (non_negative_int, "12345678901234567890", 12345678901234567890),  # numpy takes it
        (positive_int, "1", 1),
        (int_in(1, 99, "a priority"), "99", 99),
        (positive_float("a time in s"), "0.25", 0.25),
        (positive_float("a time in s"), "1e-3", 1e-3),
        (non_negative_float("a time in s"), "0", 0.0),
        (float_in(0, 1, "a fraction"), "1", 1.0),
        (float_in(0, 1, "a fraction", inclusive=False), "0.5", 0.5),
        (non_empty("a name"), "x", "x"),
    ],
)
def test_types_accept_what_they_say(parse, text, value):
    assert parse(text) == value


@pytest.mark.parametrize(
    ("parse", "text", "message"),
    [
        (non_negative_int, "-1", "expected a non-negative integer, got '-1'"),
        (non_negative_int, "1.5", "expected a non-negative integer, got '1.5'"),
        (non_negative_int, "seven", "expected a non-negative integer, got 'seven'"),
        (non_negative_int, "", f"expected a non-negative integer, got {EMPTY}"),
        (positive_int, "0", "expected a positive integer, got '0'"),
        (int_in(1, 99, "a priority"), "100", "expected an integer 1..99 (a priority), got '100'"),
        (positive_float("a time in s"), "0", "expected a time in s, a finite number > 0, got '0'"),
        (positive_float("a time in s"), "-2", "a finite number > 0, got '-2'"),
        (positive_float("a time in s"), "nan", "a finite number > 0, got 'nan'"),
        (positive_float("a time in s"), "inf", "a finite number > 0, got 'inf'"),
        (positive_float("a time in s"), "1e999", "a finite number > 0, got '1e999'"),
        (positive_float("a time in s"), "5s", "a finite number > 0, got '5s'"),
        (non_negative_float("a time in s"), "-0.1", "a finite number >= 0, got '-0.1'"),
        (non_negative_float("a time in s"), "-inf", "a finite number >= 0, got '-inf'"),
        (float_in(0, 1, "a fraction"), "1.01", "a fraction, a number from 0 to 1, got '1.01'"),
        (
            float_in(0, 1, "a fraction", inclusive=False),
            "0",
            "a fraction, a number strictly between 0 and 1, got '0'",
        ),
        (float_in(0, 1, "a fraction"), "nan", "a number from 0 to 1, got 'nan'"),
        (non_empty("a name"), "", f"expected a name, got {EMPTY}"),
    ],
)
def test_types_refuse_saying_what_was_expected(parse, text, message):
    with pytest.raises(argparse.ArgumentTypeError) as exc:
        parse(text)
    assert str(exc.value).startswith("expected ") and str(exc.value).endswith(message)


def test_path_types(tmp_path):
    folder, file = tmp_path / "folder", tmp_path / "file.txt"
    folder.mkdir()
    file.write_text("x")
    assert existing_file("a header")(str(file)) == str(file)
    assert file_to_write("a log")(str(tmp_path / "new.log")) == str(tmp_path / "new.log")
    assert file_to_write("a log")(str(file)) == str(file)  # appended to
    for new in (folder, tmp_path / "new", tmp_path / "new" / "deeper"):
        assert directory_to_write("a run directory")(str(new)) == str(new)
    refused = [
        (existing_file("a header"), "", EMPTY),
        (existing_file("a header"), folder, f"got '{folder}' (a directory)"),
        (existing_file("a header"), tmp_path / "none.h", "(no such file)"),
        (file_to_write("a log"), folder, f"got '{folder}' (a directory)"),
        (file_to_write("a log"), tmp_path / "no" / "x.log", f"its folder {tmp_path / 'no'} does"),
        (directory_to_write("a run directory"), "", EMPTY),
        (directory_to_write("a run directory"), file, f"({file} is a file)"),
        (directory_to_write("a run directory"), file / "run", f"({file} is a file)"),
    ]
    for parse, text, said in refused:
        with pytest.raises(argparse.ArgumentTypeError) as exc:
            parse(str(text))
        assert said in str(exc.value)


def _parser() -> CommandParser:
    parser = CommandParser(prog="elps-test")
    parser.add_argument("--seed", type=non_negative_int)
    return parser


def test_parser_errors_are_one_line_and_exit_2(capsys):
    for argv, said in [
        (["--seed", "-1"], "elps-test: argument --seed: expected a non-negative integer, got '-1'"),
        (["--seed"], "elps-test: argument --seed: expected one argument"),
        (["--colour", "red"], "elps-test: unrecognized arguments: --colour red"),
    ]:
        with pytest.raises(SystemExit) as exc:
            _parser().parse_args(argv)
        assert exc.value.code == 2
        assert capsys.readouterr().err == said + "\n"
    assert _parser().parse_args(["--seed", "3", "--debug"]).debug


def _failing(exc: BaseException):
    @command("elps-test")
    def failing_main(argv):
        _parser().parse_args(argv)
        raise exc

    return failing_main


@pytest.mark.parametrize(
    ("exc", "code", "line"),
    [
        (InputError("model.json: line 3: A: expected 6 rows"), 2, "model.json: line 3"),
        (KeyboardInterrupt(), 1, "elps-test: interrupted"),
        (
            PermissionError(errno.EACCES, "Permission denied", "runs/x"),
            1,
            "elps-test: [Errno 13] Permission denied: 'runs/x'",
        ),
        (
            ValueError("2 validation errors\n  rate_hz\n    must be > 0"),
            3,
            "elps-test: internal error: ValueError: 2 validation errors rate_hz must be > 0 (",
        ),
        (
            ZeroDivisionError("division by zero"),
            3,
            "elps-test: internal error: ZeroDivisionError: division by zero (run again with "
            "--debug or ELPS_DEBUG=1 for the traceback)",
        ),
    ],
)
def test_the_safety_net_ends_every_failure_in_one_line(exc, code, line, capsys, monkeypatch):
    monkeypatch.delenv("ELPS_DEBUG", raising=False)
    ran = run_main(_failing(exc), [], capsys)
    assert ran.code == code and len(ran.err.splitlines()) == 1
    assert line in ran.err and "Traceback" not in ran.err


def test_debug_shows_the_traceback_of_an_internal_error(capsys, monkeypatch):
    monkeypatch.delenv("ELPS_DEBUG", raising=False)
    ran = run_main(_failing(ZeroDivisionError("division by zero")), ["--debug"], capsys)
    assert ran.code == 3 and ran.err.startswith("Traceback")
    assert ran.err.splitlines()[-1].startswith("elps-test: internal error: ZeroDivisionError")
    monkeypatch.setenv("ELPS_DEBUG", "1")
    assert "Traceback" in run_main(_failing(ZeroDivisionError()), [], capsys).err
    monkeypatch.setenv("ELPS_DEBUG", "0")
    assert "Traceback" not in run_main(_failing(ZeroDivisionError()), [], capsys).err


def test_argparse_exits_pass_through(capsys):
    with pytest.raises(SystemExit) as exc:
        _failing(ZeroDivisionError())(["--seed", "x"])
    assert exc.value.code == 2


def test_every_command_has_the_net():
    mains = {
        "elps-acquire": acquire_main,
        "elps-process": process_main,
        "elps-emulate": emulate_main,
        "elps-design": design_main,
        "elps-identify": identify_main,
    }
    assert {prog: m.command_prog for prog, m in mains.items()} == {p: p for p in mains}


def test_an_internal_error_inside_a_command_is_one_line(monkeypatch, capsys):
    from elps.acquisition import session

    def broken(*args, **kwargs):
        raise RuntimeError("the simulator's state went NaN")

    monkeypatch.setattr(session, "acquire", broken)
    monkeypatch.delenv("ELPS_DEBUG", raising=False)
    ran = run_main(acquire_main, ["quickstart", "--quiet"], capsys)
    assert ran.code == 3 and "Traceback" not in ran.err
    assert ran.err.splitlines() == [
        "elps-acquire: internal error: RuntimeError: the simulator's state went NaN (run again "
        "with --debug or ELPS_DEBUG=1 for the traceback)"
    ]


def test_python_m_elps_cli_names_its_commands(capsys):
    ran = run_main(main, ["aquire"], capsys)
    assert ran.code == 2
    commands = "acquire,process,emulate,design,identify,import,calibrate-scale,monitor"
    assert ran.err == f"usage: python -m elps.cli {{{commands}}} ...\n"
