"""``elps-identify``: a plant model from an excitation record (or a new excitation run)."""

from __future__ import annotations

import dataclasses
import signal
from collections.abc import Sequence
from pathlib import Path

from elps.cli.arguments import (
    EXIT_OK,
    CommandParser,
    command,
    configure_logging,
    directory_to_write,
    float_in,
    non_empty,
    non_negative_int,
    positive_float,
    positive_int,
    sigterm_as_interrupt,
)
from elps.cli.outputs import check_output_folder, one_line_warnings, staged, status_lines
from elps.errors import InputError

DEFAULT_OUT = "identification"
EXCITATION_RUN = "excitation_run"


@command("elps-identify")
def identify_main(argv: Sequence[str] | None = None) -> int:
    """``elps-identify RUN_DIR|CSV [--order 6] [--out DIR] [--force]`` or ``elps-identify
    --excite [--protocol P] [--duration-s 60] [--out DIR] [--force]``: model.json and the
    identification figures (with ``--excite`` also the excitation run).

    Everything is checked before anything is written, and the output folder is written all or
    nothing (``elps.cli.outputs``): an earlier identification there is replaced only with
    ``--force``.
    """
    parser = CommandParser(
        prog="elps-identify",
        description="Identify the rig's model (u1, u2 -> dP, Pavg) from an excitation record; "
        "writes model.json (reference layout) and figures (validation, singular values, "
        "SISO velocity-to-dP model with settling time and flow window). The output folder is "
        "written all or nothing; an earlier identification there is replaced only with --force.",
    )
    parser.add_argument(
        "source",
        nargs="?",
        type=non_empty("a run directory or a CSV file"),
        metavar="RUN_DIR|CSV",
        help="run directory or CSV (t_s, u1, u2, p1, p2 or dP, Pavg)",
    )
    parser.add_argument("--order", type=positive_int, default=6, help="model order (default 6)")
    parser.add_argument(
        "--siso-order",
        type=positive_int,
        default=3,
        help="order of the SISO velocity-to-dP model (default 3)",
    )
    parser.add_argument(
        "--fraction",
        type=float_in(0, 1, "the share of the record that estimates", inclusive=False),
        default=0.5,
        help="share of the record used to estimate; the rest validates (default 0.5)",
    )
    parser.add_argument(
        "--out",
        type=directory_to_write("a folder for the model and figures"),
        default=None,
        help=f"output folder (default: {DEFAULT_OUT}); it must not hold files unless they are "
        "an earlier identification and --force is given",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace an earlier identification in the output folder (once the new one is "
        "complete)",
    )
    parser.add_argument(
        "--excite",
        action="store_true",
        help="first run an open-loop random binary excitation on the simulated rig "
        f"(written to OUT/{EXCITATION_RUN})",
    )
    parser.add_argument(
        "--protocol",
        type=non_empty("a protocol YAML file or a shipped protocol's name"),
        default=None,
        help="--excite: protocol with the rig config",
    )
    parser.add_argument(
        "--duration-s",
        type=positive_float("a record length in s"),
        default=60.0,
        help="--excite: record length in s (default 60)",
    )
    parser.add_argument(
        "--amplitude-V",
        type=positive_float("a drive level in V"),
        default=0.6,
        help="--excite: RBS level, ±V (default 0.6)",
    )
    parser.add_argument(
        "--band-hz",
        type=positive_float("a band edge in Hz"),
        default=30.0,
        help="--excite: RBS band edge in Hz, at most --rate-hz / 2 (default 30)",
    )
    parser.add_argument(
        "--rate-hz",
        type=positive_float("a sampling rate in Hz"),
        default=300.0,
        help="--excite: sampling rate in Hz (default 300)",
    )
    parser.add_argument(
        "--seed", type=non_negative_int, default=None, help="--excite: seed, an integer >= 0"
    )
    parser.add_argument("--quiet", action="store_true", help="no status lines or progress bar")
    args = parser.parse_args(argv)
    configure_logging(args.debug)
    signal.signal(signal.SIGTERM, sigterm_as_interrupt)  # so that it, too, cleans up
    if (args.source is None) == (not args.excite):
        parser.error("give a RUN_DIR or CSV, or --excite (not both)")
    if args.excite and args.band_hz > args.rate_hz / 2:
        parser.error(
            f"argument --band-hz: expected at most the Nyquist frequency --rate-hz / 2 = "
            f"{args.rate_hz / 2:g} Hz, got {args.band_hz:g}"
        )
    say = status_lines("elps-identify", args.quiet)

    from elps.acquisition.identification.workflow import (
        excitation_protocol,
        excitation_run,
        identify_record,
        read_record,
    )

    out = Path(args.out or DEFAULT_OUT)
    if args.source is not None and Path(args.source).resolve().is_relative_to(out.resolve()):
        raise InputError(
            f"{args.source}: lies in the output folder {out}, which would be replaced; "
            "choose another --out"
        )
    check_output_folder(out, force=args.force, marker="model.json", what="an identification")
    if args.excite:
        excitation_protocol(
            args.protocol, duration_s=args.duration_s, rate_hz=args.rate_hz, seed=args.seed
        )
    record = None if args.excite else read_record(args.source)
    with one_line_warnings("elps-identify"), staged(out) as stage:
        if args.excite:
            say(
                f"excitation run: {args.duration_s:g} s of random binary input "
                f"(±{args.amplitude_V:g} V, {args.band_hz:g} Hz band) at {args.rate_hz:g} Hz "
                "on the simulated rig"
            )
            run_dir = excitation_run(
                stage / EXCITATION_RUN,
                args.protocol,
                duration_s=args.duration_s,
                amplitude_V=args.amplitude_V,
                band_hz=args.band_hz,
                rate_hz=args.rate_hz,
                seed=args.seed,
                progress=not args.quiet,
            )
            # the model names its source where it will be, not in the staging folder
            record = dataclasses.replace(read_record(run_dir), source=str(out / EXCITATION_RUN))
        result = identify_record(
            record, args.order, stage, args.fraction, siso_order=args.siso_order, status=say
        )
    written = [out / EXCITATION_RUN] if args.excite else []
    written += [out / path.relative_to(stage) for path in result.files.values()]
    for path in written:
        print(path)
    fit = result.fit_simulation_percent
    print(f"validation fit (free simulation): dP {fit[0]:.1f} %, Pavg {fit[1]:.1f} %")
    if result.siso is not None:
        print(
            f"SISO velocity-to-dP model: 2 % settling time {result.siso.settling_time_s:.3f} s, "
            f"flow window > {result.siso.window_s:.2f} s (paper: about 0.3 s and 5 s)"
        )
    return EXIT_OK
