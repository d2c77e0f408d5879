"""``elps-identify``: a plant model from an excitation record (or a new excitation run)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from elps.errors import InputError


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

    from elps.acquisition.identification.workflow import (
        excitation_run,
        identify_record,
        read_record,
    )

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
