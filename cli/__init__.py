"""Command-line entry points (the package's console scripts), one module per command. They
tie the stages together, so they sit above them: nothing in a stage or the core imports them.

Exit codes, for every command (``elps.cli.arguments``):

- 0: success.
- 1: the work started but did not complete: an ``elps-acquire`` run aborted (a rig fault, an
  interlock) or interrupted, its run directory still written and printed; Ctrl-C or SIGTERM;
  the system refused a read or write (disk full, no permission), named in one line.
- 2: bad input (an argument, a file, a protocol, a run directory), named in one line on
  stderr with what was expected; nothing is written (``elps-process`` still processes the
  other runs it was given).
- 3: internal error (a bug): one line on stderr; ``--debug`` or ``ELPS_DEBUG=1`` shows the
  traceback.

No command shows a traceback otherwise: each ``main`` has the safety net of
``elps.cli.arguments.command``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from elps.cli.acquire import acquire_main
from elps.cli.arguments import EXIT_BAD_INPUT
from elps.cli.calibrate_scale import calibrate_scale_main
from elps.cli.design import design_main
from elps.cli.emulate import emulate_main
from elps.cli.identify import identify_main
from elps.cli.importer import import_main
from elps.cli.monitor import monitor_main
from elps.cli.process import process_main


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m elps.cli COMMAND ...``: the console scripts without their ``elps-`` prefix
    (``acquire``, ``process``, ``emulate``, ``design``, ``identify``, ``import``, ``monitor``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {
        "acquire": acquire_main,
        "process": process_main,
        "emulate": emulate_main,
        "design": design_main,
        "identify": identify_main,
        "import": import_main,
        "calibrate-scale": calibrate_scale_main,
        "monitor": monitor_main,
    }
    if not argv or argv[0] not in commands:
        print(f"usage: python -m elps.cli {{{','.join(commands)}}} ...", file=sys.stderr)
        return EXIT_BAD_INPUT
    return commands[argv[0]](argv[1:])


__all__ = [
    "acquire_main",
    "calibrate_scale_main",
    "design_main",
    "emulate_main",
    "identify_main",
    "import_main",
    "main",
    "monitor_main",
    "process_main",
]
