"""Running a command as a user does, in-process or as ``python -m elps.cli``, and what a
refusal must look like: exit code 2, one line on stderr naming the argument, no traceback."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Ran:
    """How a command ended: exit code, stdout, stderr."""

    code: int
    out: str
    err: str


def run_main(main: Callable[[Sequence[str]], int], argv: Sequence[str], capsys) -> Ran:
    """Call a command's ``main`` with ``argv``; an argparse exit counts as its exit code."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return Ran(code, captured.out, captured.err)


def record_calls(monkeypatch, module: object, name: str) -> list[tuple]:
    """Replace ``module.name`` by a function that records its positional arguments, so that
    a test can check a refused command never reached it; the list of those calls."""
    calls: list[tuple] = []
    monkeypatch.setattr(module, name, lambda *args, **kwargs: calls.append(args))
    return calls


def run_cli(*argv: str, cwd: Path | None = None, shell: str | None = None) -> Ran:
    """``python -m elps.cli ARGV...`` in a subprocess (or the bash line ``shell``, in which
    ``ELPS`` stands for ``python -m elps.cli``). A command that should have refused but
    goes on (an emulator serves until killed) is stopped after 60 s."""
    if shell is not None:
        command = ["bash", "-c", shell.replace("ELPS", f"{sys.executable} -m elps.cli")]
    else:
        command = [sys.executable, "-m", "elps.cli", *argv]
    proc = subprocess.run(command, capture_output=True, text=True, cwd=cwd, timeout=60)
    return Ran(proc.returncode, proc.stdout, proc.stderr)


def assert_refused(ran: Ran, prog: str, *said: str) -> str:
    """Exit code 2, stderr one line ``PROG: ...`` holding each of ``said``, no traceback;
    returns that line."""
    assert ran.code == 2, ran
    assert "Traceback" not in ran.err
    lines = ran.err.splitlines()
    assert len(lines) == 1, ran.err
    assert lines[0].startswith(f"{prog}: "), lines[0]
    for text in said:
        assert text in lines[0]
    return lines[0]


def snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    """Every file and folder under ``folder``, with its modification time (ns) and content:
    equal snapshots before and after a command show that it wrote nothing."""
    return {
        str(path.relative_to(folder)): (
            path.stat().st_mtime_ns,
            path.read_bytes() if path.is_file() else b"",
        )
        for path in sorted(folder.rglob("*"))
    }
