"""``elps-emulate`` as a user meets it: the flags reach the emulator, and every bad argument
is refused in one line (exit code 2) before a pseudo-terminal is opened."""

from __future__ import annotations

import pytest
from command_runs import assert_refused, run_cli, run_main

from elps.acquisition.hardware.emulator import Emulator, Fault, LinkEmulator, Uno32Emulator
from elps.cli import emulate_main
from elps.errors import InputError


@pytest.fixture
def served(monkeypatch):
    """``elps-emulate`` builds its real emulator, which returns at once instead of serving;
    yields the list of emulators built (their pseudo-terminals closed afterwards)."""
    built = []
    monkeypatch.setattr(Emulator, "serve", lambda self: built.append(self))
    yield built
    for emulator in built:
        emulator.pty.close()


def test_emulate_forwards_watchdog_ticks_and_rt_priority(served, capsys):
    assert emulate_main(["link", "quickstart", "--watchdog-ticks", "9", "--rt-priority", "4"]) == 0
    assert emulate_main(["link", "quickstart"]) == 0
    assert emulate_main(["uno32", "quickstart", "--rt-priority", "3", "--start-delay-s", "0"]) == 0
    link, default, board = served
    assert isinstance(link, LinkEmulator) and isinstance(board, Uno32Emulator)
    assert (link.watchdog_ticks, link.realtime_priority) == (9, 4)
    assert (default.watchdog_ticks, default.realtime_priority) == (2, None)  # protocol's 2
    assert board.realtime_priority == 3
    assert capsys.readouterr().out.split() == [link.port, default.port, board.port]


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["link", "--watchdog-ticks", "0"], "--watchdog-ticks: expected an integer 1..255"),
        (["link", "--watchdog-ticks", "256"], "--watchdog-ticks: expected an integer 1..255"),
        (["link", "--watchdog-ticks", "two"], "--watchdog-ticks: expected an integer 1..255"),
        (["uno32", "--watchdog-ticks", "3"], "--watchdog-ticks: expected device link"),
        (["link", "--rt-priority", "0"], "--rt-priority: expected an integer 1..99"),
        (["uno32", "--rt-priority", "100"], "--rt-priority: expected an integer 1..99"),
    ],
)
def test_emulate_refuses_bad_flag_values(served, capsys, argv, expected):
    with pytest.raises(SystemExit) as exc:
        emulate_main([argv[0], "quickstart", *argv[1:]])
    assert exc.value.code == 2 and not served
    assert f"elps-emulate: argument {expected}" in capsys.readouterr().err


def test_a_negative_seed_is_one_line_not_a_traceback():
    """Issue 10, item 2: ``elps-emulate link PROTOCOL --seed -1`` ended in numpy's
    ``ValueError: expected non-negative integer`` after 18 lines of traceback."""
    ran = run_cli("emulate", "link", "quickstart", "--seed", "-1")
    assert_refused(
        ran, "elps-emulate", "argument --seed: expected a non-negative integer, got '-1'"
    )
    assert ran.out == ""  # no port: no emulator


@pytest.fixture
def files(tmp_path):
    (tmp_path / "folder").mkdir()
    (tmp_path / "empty.h").write_text("")
    return tmp_path


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["link", "quickstart", "--seed", "-1"], "argument --seed: expected a non-negative"),
        (["uno32", "quickstart", "--seed", "nan"], "argument --seed: expected a non-negative"),
        (["uno32", "quickstart", "--seed", ""], "argument --seed: expected a non-negative"),
        (["usb", "quickstart"], "argument device: invalid choice: 'usb'"),
        (["link", ""], "argument PROTOCOL: expected a protocol YAML file"),
        (["link", "{tmp}/none.yaml"], "none.yaml: protocol file not found"),
        (["link", "{tmp}/folder"], "folder: cannot read the protocol file"),
        (["link", "quickstart", "--fault", "stall"], "--fault 'stall': expected KIND@TICK"),
        (["link", "quickstart", "--fault", "melt@3"], "kind must be one of disconnect"),
        (["link", "quickstart", "--fault", "stall@-3"], "the tick a non-negative integer"),
        (["link", "quickstart", "--fault", "stall@3:-1"], "ARG must be a finite number > 0"),
        (["link", "quickstart", "--fault", "stall@3:inf"], "ARG must be a finite number > 0"),
        (["link", "quickstart", "--fault", "garbage@3:nan"], "ARG must be a finite number > 0"),
        (["link", "quickstart", "--log", "{tmp}/folder"], "argument --log: expected a file"),
        (["link", "quickstart", "--log", "{tmp}/no/x.log"], "(its folder"),
        (["link", "quickstart", "--log", ""], "argument --log: expected a file"),
        (["uno32", "quickstart", "--header", "{tmp}/none.h"], "(no such file)"),
        (["uno32", "quickstart", "--header", "{tmp}/folder"], "(a directory)"),
        (["uno32", "quickstart", "--header", "{tmp}/empty.h"], "expected float arrays G, H"),
        (["uno32", "quickstart", "--start-delay-s", "-1"], "argument --start-delay-s: expected"),
        (["uno32", "quickstart", "--start-delay-s", "inf"], "a finite number >= 0, got 'inf'"),
        (["uno32", "quickstart", "--board-float", "16"], "argument --board-float: invalid"),
        (["link", "quickstart", "--watchdog-ticks", "-2"], "argument --watchdog-ticks: expected"),
        (["link", "quickstart", "--rt-priority", "x"], "argument --rt-priority: expected"),
        (["link", "quickstart", "--colour"], "unrecognized arguments: --colour"),
        (["link"], "the following arguments are required: PROTOCOL"),
    ],
)
def test_every_bad_argument_is_one_line(served, files, capsys, argv, said):
    ran = run_main(emulate_main, [a.replace("{tmp}", str(files)) for a in argv], capsys)
    assert_refused(ran, "elps-emulate", said)
    assert not served and ran.out == ""


@pytest.mark.parametrize("spec", ["stall@3:0", "garbage@3:-16", "reset@3:nan"])
def test_fault_arguments_are_checked_by_the_library_too(spec):
    with pytest.raises(InputError, match="ARG must be a finite number > 0"):
        Fault.parse(spec)
