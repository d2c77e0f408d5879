"""Command-line entry points (console scripts of the package)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Sequence

from elps.errors import InputError


def _sigterm_as_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def acquire_main(argv: Sequence[str] | None = None) -> int:
    """``elps-acquire PROTOCOL.yaml [--backend sim] [--out DIR] [--seed N] [--realtime]``."""
    parser = argparse.ArgumentParser(
        prog="elps-acquire",
        description="Run a protocol on the rig (or the simulated rig) and write a run directory.",
    )
    parser.add_argument("protocol", help="protocol YAML file (see docs/protocols.md)")
    parser.add_argument(
        "--backend",
        choices=["sim"],
        default=None,
        help="rig backend (default: the protocol's, normally sim)",
    )
    parser.add_argument(
        "--out", default=None, help="run directory to create (default: runs/<timestamp>_<name>)"
    )
    parser.add_argument(
        "--seed", type=int, default=None, help="vessel and noise seed (default: the protocol's)"
    )
    parser.add_argument(
        "--realtime", action="store_true", help="pace the simulation to the wall clock"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    from elps.acquisition.session import acquire

    try:
        result = acquire(
            args.protocol,
            args.out,
            seed=args.seed,
            backend=args.backend,
            realtime=args.realtime,
            progress=not args.quiet,
        )
    except InputError as exc:
        print(f"elps-acquire: {exc}", file=sys.stderr)
        return 2
    outcome = result.outcome
    if outcome.status != "completed":
        print(f"elps-acquire: run {outcome.status}: {outcome.reason}", file=sys.stderr)
    print(result.run_dir)
    return 0 if outcome.status == "completed" else 1


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m elps.cli COMMAND ...`` for the console scripts (``acquire``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"acquire": acquire_main}
    if not argv or argv[0] not in commands:
        print(f"usage: python -m elps.cli {{{','.join(commands)}}} ...", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
