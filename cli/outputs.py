"""What ``elps-design`` and ``elps-identify`` share about their outputs: a folder written all
or nothing, and status lines (and warnings) in one line each on stderr (stdout keeps the paths
written).

The command checks ``--out`` first (``check_output_folder``), then writes everything into a
staging folder beside it (``staged``), which takes the place of ``--out`` only once complete.
A command that stops (bad input found late, an error, Ctrl-C) removes the staging folder and
leaves ``--out`` as it was. An earlier output is replaced only with ``--force``, and only if
it is one (it holds the command's marker file): ``--force`` never deletes anything else.
"""

from __future__ import annotations

import os
import secrets
import shutil
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from elps.errors import InputError


def check_output_folder(out: Path, *, force: bool, marker: str, what: str) -> None:
    """Refuse, before anything is written, an ``out`` the command cannot write.

    ``out`` may be absent or an empty folder. A folder that holds ``what`` (an earlier output,
    recognised by its file ``marker``) is refused without ``force``, naming the way on; any
    other folder with files in it, and a file, are always refused.
    """
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file; expected a folder for {what} (--out)")
    if Path.cwd().is_relative_to(out.resolve()):  # it would be moved away under our feet
        raise InputError(f"{out}: is the current folder or holds it; choose another --out")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not (out / marker).is_file():
        raise InputError(
            f"{out}: holds files that are not {what} (no {marker}); choose another --out "
            "(--force replaces only an earlier output)"
        )
    if not force:
        raise InputError(
            f"{out}: already holds {what}; give --force to replace it, or choose another --out"
        )


@contextmanager
def staged(out: Path) -> Iterator[Path]:
    """An empty staging folder beside ``out``; when the ``with`` block completes it replaces
    ``out`` (an earlier ``out`` is moved aside first and deleted after, so that ``out`` never
    holds a partial output). When the block raises, the staging folder and any folders created
    for it are removed and ``out`` is left as it was."""
    out = out.resolve()
    created = [folder for folder in (out.parent, *out.parent.parents) if not folder.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = _beside(out, "partial")
    stage.mkdir()
    try:
        yield stage
        _replace(out, stage)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        for folder in created:  # innermost first; one that now holds something else stays
            try:
                folder.rmdir()
            except OSError:
                break
        raise


def _replace(out: Path, stage: Path) -> None:
    """Put ``stage`` in the place of ``out`` (absent, empty, or an earlier output)."""
    if not (out.is_dir() and any(out.iterdir())):
        os.replace(stage, out)  # a rename; it takes the place of an empty folder too
        return
    aside = _beside(out, "old")
    os.replace(out, aside)
    try:
        os.replace(stage, out)
    except BaseException:
        os.replace(aside, out)
        raise
    shutil.rmtree(aside, ignore_errors=True)  # the new output is in place whatever happens here


def _beside(out: Path, kind: str) -> Path:
    """A hidden, unused name beside ``out``: ``.NAME.RANDOM.KIND``."""
    while True:
        path = out.with_name(f".{out.name}.{secrets.token_hex(4)}.{kind}")
        if not path.exists():
            return path


def status_lines(prog: str, quiet: bool) -> Callable[[str], None]:
    """The status hook of a command: each line on stderr as ``PROG: TEXT`` (none if ``quiet``)."""

    def say(text: str) -> None:
        if not quiet:
            print(f"{prog}: {text}", file=sys.stderr, flush=True)

    return say


@contextmanager
def one_line_warnings(prog: str) -> Iterator[None]:
    """Python warnings raised inside (the estimator's, numpy's) shown as one line on stderr,
    ``PROG: warning: MESSAGE``, not with the file, line and source line of where they were
    raised."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"{prog}: warning: {message}", file=sys.stderr, flush=True)

    with warnings.catch_warnings():  # restores showwarning on the way out
        warnings.showwarning = show
        yield
