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
        choices=["sim", "uno32", "link"],
        default=None,
        help="rig backend (default: the protocol's, normally sim)",
    )
    parser.add_argument(
        "--port", default=None, help="serial device of the uno32/link rig, e.g. /dev/ttyUSB0"
    )
    parser.add_argument(
        "--uno32-mode",
        choices=["c", "i", "d"],
        default="c",
        help="uno32 firmware mode: c = MPC on the board (default), i/d = MPC on the host",
    )
    parser.add_argument(
        "--reset-wait-s",
        type=float,
        default=7.0,
        help="uno32: wait after opening the port while the board resets (default 7)",
    )
    parser.add_argument(
        "--timeout-s",
        type=float,
        default=0.2,
        help="uno32/link: longest wait for the next line/sample before it is a fault",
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
    logging.getLogger("elps.acquisition.uno32").setLevel(logging.INFO)  # board status lines
    from elps.acquisition.session import SerialOptions, acquire

    try:
        result = acquire(
            args.protocol,
            args.out,
            seed=args.seed,
            backend=args.backend,
            realtime=args.realtime,
            progress=not args.quiet,
            serial_options=SerialOptions(
                port=args.port,
                uno32_mode=args.uno32_mode,
                reset_wait_s=args.reset_wait_s,
                timeout_s=args.timeout_s,
            ),
        )
    except InputError as exc:
        print(f"elps-acquire: {exc}", file=sys.stderr)
        return 2
    outcome = result.outcome
    if outcome.status != "completed":
        print(f"elps-acquire: run {outcome.status}: {outcome.reason}", file=sys.stderr)
    print(result.run_dir)
    return 0 if outcome.status == "completed" else 1


def process_main(argv: Sequence[str] | None = None) -> int:
    """``elps-process RUN_DIR [RUN_DIR ...] [--window-s 5] [--diameter auto] [--quiet]``.

    Processes each run in turn (docs/processing.md) and prints its ``processed/`` folder.
    Returns 0 when every run was processed, 2 when any could not be (the others still are).
    """
    parser = argparse.ArgumentParser(
        prog="elps-process",
        description="Synchronise, track diameter, compute windowed flow and shear stress and "
        "trend fits; writes RUN_DIR/processed/.",
    )
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories")
    parser.add_argument(
        "--window-s", type=float, default=5.0, help="window length for Eq. 9, s (default 5)"
    )
    parser.add_argument(
        "--diameter",
        choices=["auto", "video", "truth", "none"],
        default="auto",
        help="diameter source (default auto: the video, else the simulator's truth)",
    )
    parser.add_argument(
        "--no-compliance-correction",
        action="store_true",
        help="Q_mean is Eq. 9 alone (no correction for the compliances' storage)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from elps.processing.pipeline import OUTPUT_DIR, process_run

    code = 0
    for run_dir in args.run_dirs:
        try:
            process_run(
                run_dir,
                window_s=args.window_s,
                diameter=args.diameter,
                compliance_correction=not args.no_compliance_correction,
                progress=not args.quiet,
            )
        except InputError as exc:
            print(f"elps-process: {exc}", file=sys.stderr)
            code = 2
            continue
        print(f"{run_dir.rstrip('/')}/{OUTPUT_DIR}")
    return code


def emulate_main(argv: Sequence[str] | None = None) -> int:
    """``elps-emulate uno32|link PROTOCOL.yaml [--seed N] [--realtime] [--fault KIND@TICK[:ARG]]
    ...``: a device emulator on a pseudo-terminal; prints the port, serves until killed."""
    parser = argparse.ArgumentParser(
        prog="elps-emulate",
        description="Emulate the rig's firmware (uno32 or link) on a pseudo-terminal, backed by "
        "the simulated rig; prints the port to pass to elps-acquire --port.",
    )
    parser.add_argument("device", choices=["uno32", "link"], help="firmware to emulate")
    parser.add_argument("protocol", help="protocol YAML: rig, vessel, loop rate, seed, safety")
    parser.add_argument("--seed", type=int, default=None, help="default: the protocol's")
    parser.add_argument(
        "--realtime", action="store_true", help="tick on a timer at the loop rate (else lockstep)"
    )
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND@TICK[:ARG]",
        help="inject a fault: disconnect, garbage, corrupt, truncate, stall, reset, interlock",
    )
    parser.add_argument("--log", default=None, help="write the device log (JSON lines) here")
    parser.add_argument("--header", default=None, help="uno32: C header of the board's gains")
    parser.add_argument(
        "--start-delay-s", type=float, default=3.0, help="uno32: the board's wait before tick 0"
    )
    parser.add_argument(
        "--board-float",
        choices=["32", "64"],
        default="32",
        help="uno32: the board's arithmetic, float32 like the PIC32 (default) or float64",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    from pathlib import Path

    import numpy as np

    from elps.acquisition.c_header import read_header
    from elps.acquisition.emulator import Fault, LinkEmulator, Uno32Emulator
    from elps.acquisition.protocol import load_protocol, sample_protocol_path

    try:
        path = Path(args.protocol)
        if not path.exists() and path.suffix == "" and path.parent == Path():
            path = sample_protocol_path(path.name)
        protocol = load_protocol(path)
        common = {
            "seed": args.seed,
            "faults": [Fault.parse(f) for f in args.fault],
            "realtime": args.realtime,
            "log_path": args.log,
        }
        if args.device == "uno32":
            gains = read_header(args.header) if args.header else None
            emulator = Uno32Emulator(
                protocol,
                gains=gains,
                start_delay_s=args.start_delay_s,
                board_dtype=np.float32 if args.board_float == "32" else np.float64,
                **common,
            )
        else:
            emulator = LinkEmulator(protocol, **common)
    except InputError as exc:
        print(f"elps-emulate: {exc}", file=sys.stderr)
        return 2
    print(emulator.port, flush=True)
    try:
        emulator.serve()
    except KeyboardInterrupt:
        pass
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m elps.cli COMMAND ...`` for the console scripts (``acquire``, ``process``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"acquire": acquire_main, "process": process_main, "emulate": emulate_main}
    if not argv or argv[0] not in commands:
        print(f"usage: python -m elps.cli {{{','.join(commands)}}} ...", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
