"""``elps-design``: the gains of a control law (``--kind``), the firmware's C headers, a
closed-loop preview of that law."""

from __future__ import annotations

import signal
from collections.abc import Sequence
from pathlib import Path

from elps.cli.arguments import (
    EXIT_OK,
    CommandParser,
    command,
    configure_logging,
    directory_to_write,
    existing_file,
    non_empty,
    non_negative_int,
    positive_float,
    positive_int,
    sigterm_as_interrupt,
)
from elps.cli.outputs import check_output_folder, one_line_warnings, staged, status_lines

DESIGN_FILES = ("gains.json", "elps_gains.h")
OFFSET_FREE_FILES = ("elps_offset_free.h", "elps_offset_free.c")
PREVIEW_FILES = ("preview.png",)
KINDS = ("paper", "offset_free", "constrained")
"""``control.kinds.KINDS``, here so that ``--help`` does not import the control stack."""


@command("elps-design")
def design_main(argv: Sequence[str] | None = None) -> int:
    """``elps-design MODEL.json [--kind K] [--disturbance D] [--rate HZ] [--Hp N]
    [--weights FILE] [--out DIR] [--force] [--protocol P]``: gains.json (recording the kind),
    elps_gains.h (the paper law, what the original firmware runs), for ``--kind offset_free``
    elps_offset_free.h and elps_offset_free.c, and a closed-loop preview of the kind
    (preview.png).

    Everything is checked before anything is written, and the output folder is written all or
    nothing (``elps.cli.outputs``): an existing design there is replaced only with ``--force``.
    """
    parser = CommandParser(
        prog="elps-design",
        description="Design a control law (the paper's MPC and observer, Eqs. 2-8, its "
        "offset-free or its constrained variant) for a plant model; write gains.json, the "
        "firmware's C header(s) and a closed-loop preview of that law on the simulated rig. "
        "The output "
        "folder is written all or nothing; an earlier design there is replaced only with "
        "--force.",
    )
    parser.add_argument(
        "model",
        type=non_empty("a model JSON file or 'reference'"),
        metavar="MODEL",
        help="model JSON (reference layout), or 'reference'",
    )
    parser.add_argument(
        "--kind",
        choices=KINDS,
        default="offset_free",
        help="control law: paper (Eqs. 2-8, no integral action), offset_free (default: what "
        "controller.kind auto runs on the host) or constrained (offset-free under the "
        "preview protocol's limits, a QP each tick)",
    )
    parser.add_argument(
        "--disturbance",
        choices=("input", "output"),
        default="input",
        help="offset_free/constrained: the disturbance model, an offset on each drive (input, "
        "default) or on each output",
    )
    parser.add_argument(
        "--disturbance-Qn",
        type=positive_float("a covariance per tick"),
        default=None,
        help="offset_free/constrained: random-walk covariance of the disturbance per tick "
        "(default 1e-5)",
    )
    parser.add_argument(
        "--rate",
        type=positive_float("a loop rate in Hz"),
        default=None,
        help="loop rate in Hz (default: the model's own)",
    )
    parser.add_argument(
        "--Hp", type=positive_int, default=5, help="prediction horizon in samples (default 5)"
    )
    parser.add_argument(
        "--weights",
        type=existing_file("a weights YAML/JSON file"),
        default=None,
        help="YAML/JSON with Q_diagonal, R_diagonal (or Q_diagonal_ramps), kalman_Qn, kalman_Rn "
        "(default: the authors')",
    )
    parser.add_argument(
        "--out",
        type=directory_to_write("a folder for the design"),
        default=None,
        help="output folder (default: designs/<model>_<rate>Hz); it must not hold files "
        "unless they are an earlier design and --force is given",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace an earlier design in the output folder (once the new one is complete)",
    )
    parser.add_argument(
        "--protocol",
        type=non_empty("a protocol YAML file or a shipped protocol's name"),
        default="fig4_triad",
        help="protocol for the preview, a YAML file or a shipped name (default fig4_triad)",
    )
    parser.add_argument(
        "--seed", type=non_negative_int, default=None, help="preview seed, an integer >= 0"
    )
    parser.add_argument("--no-preview", action="store_true", help="skip the simulated preview")
    parser.add_argument("--quiet", action="store_true", help="no status lines or progress bar")
    args = parser.parse_args(argv)
    configure_logging(args.debug)
    signal.signal(signal.SIGTERM, sigterm_as_interrupt)  # so that it, too, cleans up
    say = status_lines("elps-design", args.quiet)

    from elps.acquisition.control.design import (
        design,
        preview,
        preview_figure,
        preview_protocol,
        read_weights,
        relocate_preview,
        save_gains,
        write_gains_header,
        write_offset_free_c,
    )
    from elps.acquisition.control.model import load_model, reference_model_path
    from elps.acquisition.control.offset_free import DEFAULT_DISTURBANCE_QN

    model_path = reference_model_path() if args.model == "reference" else Path(args.model)
    weights, kalman = read_weights(args.weights) if args.weights else (None, None)
    result = design(
        load_model(model_path),
        rate_hz=args.rate,
        Hp=args.Hp,
        weights=weights,
        kalman=kalman,
        kind=args.kind,
        disturbance=args.disturbance,
        disturbance_Qn=args.disturbance_Qn or DEFAULT_DISTURBANCE_QN,
    )  # milliseconds: the checks of the model, weights and kind, not a step to report
    files = DESIGN_FILES + (OFFSET_FREE_FILES if args.kind == "offset_free" else ())
    out = (
        Path(args.out) if args.out else Path("designs") / f"{model_path.stem}_{result.rate_hz:g}Hz"
    )
    check_output_folder(out, force=args.force, marker="gains.json", what="a design")
    if not args.no_preview:
        previewed = preview_protocol(args.protocol, result)
    with one_line_warnings("elps-design"), staged(out) as stage:
        gains_file = save_gains(result, stage / "gains.json")
        write_gains_header(result, stage / "elps_gains.h", str(model_path))
        if args.kind == "offset_free":
            write_offset_free_c(result, stage, str(model_path))
        if not args.no_preview:
            say(
                f"preview of the {args.kind} design (Hp = {result.Hp}, {result.rate_hz:g} Hz): "
                f"{previewed.name}, {previewed.duration_s:g} s in the simulator"
            )
            run = preview(
                gains_file,
                args.protocol,
                stage / "preview_run",
                seed=args.seed,
                progress=not args.quiet,
            )
            say("writing preview.png")
            title = (
                f"{args.kind} on {model_path.name} at {result.rate_hz:g} Hz, Hp = {result.Hp}: "
                f"{Path(args.protocol).stem} in the simulator"
            )
            preview_figure(run, stage / "preview.png", title)
            relocate_preview(run.run_dir, stage, out)
    for name in files + (() if args.no_preview else PREVIEW_FILES):
        print(out / name)
    if not args.no_preview:
        print(
            f"preview {args.protocol} ({args.kind}): RMS error dP {run.rms_dP_cmH2O:.4f} cmH2O, "
            f"Pavg {run.rms_Pavg_cmH2O:.4f} cmH2O (run {out / 'preview_run'})"
        )
    return EXIT_OK
