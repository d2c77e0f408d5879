"""Command-line entry points (the package's console scripts), one module per command. They
tie the stages together, so they sit above them: nothing in a stage or the core imports them.

Exit codes, for every command: 0 success; 1 a run that started but did not complete
(``elps-acquire``: aborted or interrupted, its run directory still written and printed);
2 bad input (an argument, a file, a protocol), named in one line on stderr, nothing written.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from elps.cli.acquire import acquire_main
from elps.cli.design import design_main
from elps.cli.emulate import emulate_main
from elps.cli.identify import identify_main
from elps.cli.process import process_main


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m elps.cli COMMAND ...`` for the console scripts (``acquire``, ``process``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {
        "acquire": acquire_main,
        "process": process_main,
        "emulate": emulate_main,
        "design": design_main,
        "identify": identify_main,
    }
    if not argv or argv[0] not in commands:
        print(f"usage: python -m elps.cli {{{','.join(commands)}}} ...", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


__all__ = ["acquire_main", "design_main", "emulate_main", "identify_main", "main", "process_main"]
