"""Command-line entry points (console scripts of the package)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from elps.errors import InputError


def _sigterm_as_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


RT_PRIORITY_RANGE = (1, 99)
"""SCHED_FIFO priorities on Linux (``elps.acquisition.scheduling.realtime_scheduling``)."""

WATCHDOG_TICKS_RANGE = (1, 255)
"""The link device's ``watchdog_ticks`` (a u8 in HELLO_ACK; 0 would disable the watchdog)."""


def _int_in(low: int, high: int, what: str) -> Callable[[str], int]:
    """An argparse ``type``: an integer from ``low`` to ``high``, else an error that says
    what was expected (argparse prefixes the flag)."""

    def parse(text: str) -> int:
        try:
            value: int | None = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(
                f"expected an integer {low}..{high} ({what}), got {text!r}"
            )
        return value

    return parse


def acquire_main(argv: Sequence[str] | None = None) -> int:
    """``elps-acquire PROTOCOL.yaml [--backend sim] [--out DIR] [--seed N] [--realtime]
    [--rt-priority N]``."""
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
    parser.add_argument(
        "--rt-priority",
        type=_int_in(*RT_PRIORITY_RANGE, "a SCHED_FIFO priority"),
        default=None,
        metavar="N",
        help="link backend only: run the control loop under SCHED_FIFO at priority N (1..99). "
        "Needs root, CAP_SYS_NICE or an rtprio limit; without them a warning is logged and the "
        "run goes on in the normal scheduling class (default: normal class)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    logging.getLogger("elps.acquisition.uno32").setLevel(logging.INFO)  # board status lines
    from elps.acquisition.protocol import load_protocol, protocol_path
    from elps.acquisition.session import SerialOptions, acquire

    try:
        if args.rt_priority is not None:
            backend = args.backend or load_protocol(protocol_path(args.protocol)).backend
            if backend != "link":
                given = "--backend" if args.backend else "the protocol's backend"
                parser.error(
                    "argument --rt-priority: expected the link backend (only it runs its "
                    f"control loop under SCHED_FIFO), but {given} is {backend}"
                )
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
                realtime_priority=args.rt_priority,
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
    """``elps-process RUN_DIR [RUN_DIR ...] [--window-s 5] [--diameter auto]
    [--scheduler ADDRESS] [--cohort-out DIR] [--quiet]``.

    Processes the runs (docs/processing.md) and writes each one's report (``report.html``,
    ``report.pdf``) into its ``processed/`` folder; several runs in parallel on a Dask
    LocalCluster, or on the cluster at ``--scheduler`` (``serial``: one after the other),
    and then a cohort report (docs/reports.md). Prints each run's ``processed/`` folder, then
    the cohort folder. Returns 0 when every run was processed, 2 when any could not be (the
    others still are).
    """
    parser = argparse.ArgumentParser(
        prog="elps-process",
        description="Synchronise, track diameter, compute windowed flow and shear stress and "
        "trend fits; writes RUN_DIR/processed/ with report.html and report.pdf, and a cohort "
        "report for several runs.",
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
    parser.add_argument(
        "--womersley-hz",
        type=float,
        default=None,
        metavar="F",
        help="frequency of the Womersley number, Hz (default: the diameter's dominant "
        "frequency, the vessel's pumping; runs under 100 s have none, and Wo is then empty)",
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="Dask scheduler of an existing cluster, e.g. tcp://host:8786; 'serial' for no "
        "Dask (default: a local cluster when there are several runs)",
    )
    parser.add_argument(
        "--cohort-out",
        default=None,
        metavar="DIR",
        help="folder of the cohort report (default: cohort/ under the runs' common parent)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from elps.reports.cohort import write_runs_cohort
    from elps.reports.parallel import process_runs

    options = {
        "window_s": args.window_s,
        "diameter": args.diameter,
        "compliance_correction": not args.no_compliance_correction,
        "womersley_frequency_hz": args.womersley_hz,
    }
    try:
        results = process_runs(
            args.run_dirs, scheduler=args.scheduler, progress=not args.quiet, **options
        )
    except InputError as exc:
        print(f"elps-process: {exc}", file=sys.stderr)
        return 2
    code = 0
    done = []
    for run_dir, result in zip(args.run_dirs, results, strict=True):
        if isinstance(result, InputError):
            print(f"elps-process: {result}", file=sys.stderr)
            code = 2
            continue
        done.append(result)
        print(f"{run_dir.rstrip('/')}/{result.processed_dir.name}/report.html")
    if len(done) >= 2:
        cohort = write_runs_cohort(done, args.cohort_out)
        print(cohort.out_dir / "cohort_report.html")
    return code


def emulate_main(argv: Sequence[str] | None = None) -> int:
    """``elps-emulate uno32|link PROTOCOL.yaml [--seed N] [--realtime] [--fault KIND@TICK[:ARG]]
    [--rt-priority N] [--watchdog-ticks N] ...``: a device emulator on a pseudo-terminal;
    prints the port, serves until killed."""
    from elps.acquisition.link import WATCHDOG_TICKS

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
    parser.add_argument(
        "--rt-priority",
        type=_int_in(*RT_PRIORITY_RANGE, "a SCHED_FIFO priority"),
        default=None,
        metavar="N",
        help="serve under SCHED_FIFO at priority N (1..99), nearer a firmware's timer "
        "interrupt. Needs root, CAP_SYS_NICE or an rtprio limit; without them a warning is "
        "logged and the emulator serves in the normal scheduling class (default: normal class)",
    )
    parser.add_argument(
        "--watchdog-ticks",
        type=_int_in(*WATCHDOG_TICKS_RANGE, "ticks without a command"),
        default=None,
        metavar="N",
        help="link only: ticks without a command after which the device's watchdog sets 0 V "
        f"and releases the valve (1..255; default {WATCHDOG_TICKS}, the protocol's). A host on "
        "a VM with hypervisor steal may need more; elps-acquire accepts it with a warning "
        "(see docs/link_protocol.md, 'Running on a VM')",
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
    if args.watchdog_ticks is not None and args.device != "link":
        parser.error(
            "argument --watchdog-ticks: expected device link (the uno32 firmware has no watchdog)"
        )
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    import numpy as np

    from elps.acquisition.c_header import read_header
    from elps.acquisition.emulator import Fault, LinkEmulator, Uno32Emulator
    from elps.acquisition.protocol import load_protocol, protocol_path

    try:
        protocol = load_protocol(protocol_path(args.protocol))
        common = {
            "seed": args.seed,
            "faults": [Fault.parse(f) for f in args.fault],
            "realtime": args.realtime,
            "log_path": args.log,
            "realtime_priority": args.rt_priority,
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
            watchdog_ticks = WATCHDOG_TICKS if args.watchdog_ticks is None else args.watchdog_ticks
            emulator = LinkEmulator(protocol, watchdog_ticks=watchdog_ticks, **common)
    except InputError as exc:
        print(f"elps-emulate: {exc}", file=sys.stderr)
        return 2
    print(emulator.port, flush=True)
    try:
        emulator.serve()
    except KeyboardInterrupt:
        pass
    return 0


def design_main(argv: Sequence[str] | None = None) -> int:
    """``elps-design MODEL.json [--rate HZ] [--Hp N] [--weights FILE] [--out DIR]
    [--protocol P]``: gains.json, elps_gains.h and a closed-loop preview (preview.png)."""
    parser = argparse.ArgumentParser(
        prog="elps-design",
        description="Design the MPC and observer (Eqs. 2-8) for a plant model; write gains.json, "
        "the firmware's C header and a closed-loop preview on the simulated rig.",
    )
    parser.add_argument("model", help="model JSON (reference layout), or 'reference'")
    parser.add_argument(
        "--rate", type=float, default=None, help="loop rate in Hz (default: the model's own)"
    )
    parser.add_argument("--Hp", type=int, default=5, help="prediction horizon (default 5)")
    parser.add_argument(
        "--weights",
        default=None,
        help="YAML/JSON with Q_diagonal, R_diagonal (or Q_diagonal_ramps), kalman_Qn, kalman_Rn "
        "(default: the authors')",
    )
    parser.add_argument(
        "--out", default=None, help="output directory (default: designs/<model>_<rate>Hz)"
    )
    parser.add_argument(
        "--protocol",
        default="fig4_triad",
        help="protocol for the preview, a YAML file or a shipped name (default fig4_triad)",
    )
    parser.add_argument("--seed", type=int, default=None, help="preview seed")
    parser.add_argument("--no-preview", action="store_true", help="skip the simulated preview")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from elps.acquisition.design import (
        design,
        preview,
        preview_figure,
        read_weights,
        save_gains,
        write_gains_header,
    )
    from elps.acquisition.model import load_model, reference_model_path

    try:
        model_path = reference_model_path() if args.model == "reference" else Path(args.model)
        weights, kalman = read_weights(args.weights) if args.weights else (None, None)
        result = design(
            load_model(model_path), rate_hz=args.rate, Hp=args.Hp, weights=weights, kalman=kalman
        )
        out = (
            Path(args.out)
            if args.out
            else Path("designs") / f"{model_path.stem}_{result.rate_hz:g}Hz"
        )
        gains_file = save_gains(result, out / "gains.json")
        print(gains_file)
        print(write_gains_header(result, out / "elps_gains.h", str(model_path)))
        if not args.no_preview:
            run = preview(gains_file, args.protocol, out / "preview_run", seed=args.seed)
            title = (
                f"{model_path.name} at {result.rate_hz:g} Hz, Hp = {result.Hp}: "
                f"{Path(args.protocol).stem} in the simulator"
            )
            print(preview_figure(run, out / "preview.png", title))
            print(
                f"preview {args.protocol}: RMS error dP {run.rms_dP_cmH2O:.4f} cmH2O, "
                f"Pavg {run.rms_Pavg_cmH2O:.4f} cmH2O (run {run.run_dir})"
            )
    except InputError as exc:
        print(f"elps-design: {exc}", file=sys.stderr)
        return 2
    return 0


def identify_main(argv: Sequence[str] | None = None) -> int:
    """``elps-identify RUN_DIR|CSV [--order 6] [--out DIR]`` or ``elps-identify --excite
    [--protocol P] [--duration-s 60] [--out DIR]``: model.json and the identification figures."""
    parser = argparse.ArgumentParser(
        prog="elps-identify",
        description="Identify the rig's model (u1, u2 -> dP, Pavg) from an excitation record; "
        "writes model.json (reference layout) and figures (validation, singular values, "
        "SISO velocity-to-dP model with settling time and flow window).",
    )
    parser.add_argument(
        "source", nargs="?", help="run directory or CSV (t_s, u1, u2, p1, p2 or dP, Pavg)"
    )
    parser.add_argument("--order", type=int, default=6, help="model order (default 6)")
    parser.add_argument(
        "--siso-order", type=int, default=3, help="order of the SISO velocity-to-dP model"
    )
    parser.add_argument(
        "--fraction",
        type=float,
        default=0.5,
        help="share of the record used to estimate; the rest validates (default 0.5)",
    )
    parser.add_argument("--out", default=None, help="output directory (default: identification)")
    parser.add_argument(
        "--excite",
        action="store_true",
        help="first run an open-loop random binary excitation on the simulated rig "
        "(written to OUT/excitation_run)",
    )
    parser.add_argument("--protocol", default=None, help="--excite: protocol with the rig config")
    parser.add_argument("--duration-s", type=float, default=60.0, help="--excite: record length")
    parser.add_argument("--amplitude-V", type=float, default=0.6, help="--excite: RBS level")
    parser.add_argument("--band-hz", type=float, default=30.0, help="--excite: RBS band edge")
    parser.add_argument("--rate-hz", type=float, default=300.0, help="--excite: sampling rate")
    parser.add_argument("--seed", type=int, default=None, help="--excite: seed")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from elps.acquisition.identification import excitation_run, identify_record, read_record

    if (args.source is None) == (not args.excite):
        parser.error("give a RUN_DIR or CSV, or --excite (not both)")
    out = Path(args.out or "identification")
    try:
        source = args.source
        if args.excite:
            source = excitation_run(
                out / "excitation_run",
                args.protocol,
                duration_s=args.duration_s,
                amplitude_V=args.amplitude_V,
                band_hz=args.band_hz,
                rate_hz=args.rate_hz,
                seed=args.seed,
            )
            print(source)
        result = identify_record(
            read_record(source), args.order, out, args.fraction, siso_order=args.siso_order
        )
    except InputError as exc:
        print(f"elps-identify: {exc}", file=sys.stderr)
        return 2
    for path in result.files.values():
        print(path)
    fit = result.fit_simulation_percent
    print(f"validation fit (free simulation): dP {fit[0]:.1f} %, Pavg {fit[1]:.1f} %")
    if result.siso is not None:
        print(
            f"SISO velocity-to-dP model: 2 % settling time {result.siso.settling_time_s:.3f} s, "
            f"flow window > {result.siso.window_s:.2f} s (paper: about 0.3 s and 5 s)"
        )
    return 0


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


if __name__ == "__main__":
    sys.exit(main())
