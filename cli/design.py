"""``elps-design``: MPC and observer gains, the firmware's C header, a closed-loop preview."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from elps.errors import InputError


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

    from elps.acquisition.control.design import (
        design,
        preview,
        preview_figure,
        read_weights,
        save_gains,
        write_gains_header,
    )
    from elps.acquisition.control.model import load_model, reference_model_path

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
