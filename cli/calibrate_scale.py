"""``elps-calibrate-scale``: µm per pixel from an image of a stage micrometer."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from elps.cli.arguments import (
    EXIT_OK,
    CommandParser,
    command,
    configure_logging,
    existing_file,
    file_to_write,
    positive_float,
)


@command("elps-calibrate-scale")
def calibrate_scale_main(argv: Sequence[str] | None = None) -> int:
    """``elps-calibrate-scale IMAGE --spacing-um S [--out scale.json] [--force]``.

    Measures the ruling's line period in IMAGE (``elps.processing.micrometer``), prints µm per
    pixel with its standard error and 95 % interval in one line, and with ``--out`` writes the
    calibration file (``elps.scale``) that a protocol's ``camera.um_per_px`` can name.
    """
    parser = CommandParser(
        prog="elps-calibrate-scale",
        description="Measure µm per pixel from an image of a stage micrometer (parallel lines "
        "at a known spacing, any orientation).",
    )
    parser.add_argument(
        "image",
        type=existing_file("an image of the micrometer"),
        metavar="IMAGE",
        help="image of the stage micrometer (PNG, TIFF, JPEG, BMP; grey or colour)",
    )
    parser.add_argument(
        "--spacing-um",
        type=positive_float("the ruling's line spacing in µm"),
        required=True,
        metavar="S",
        help="distance between neighbouring ruling lines, µm (e.g. 10 for a 0.01 mm ruling)",
    )
    parser.add_argument(
        "--out",
        type=file_to_write("a JSON file to write"),
        default=None,
        metavar="FILE",
        help="write the calibration here (e.g. scale.json), for camera.um_per_px: FILE",
    )
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    args = parser.parse_args(argv)
    configure_logging(args.debug)
    from elps.errors import InputError
    from elps.processing.micrometer import calibrate_scale
    from elps.scale import save_scale

    if args.out is not None and Path(args.out).exists() and not args.force:  # before the work
        raise InputError(f"--out {args.out}: already exists; give --force to replace it")

    scale = calibrate_scale(args.image, args.spacing_um)
    low, high = scale.ci95_um_per_px
    line = (
        f"{scale.um_per_px:.6g} um/px (standard error {scale.standard_error_um_per_px:.2g}, "
        f"95 % interval {low:.6g} to {high:.6g}): period {scale.period_px:.6g} px over "
        f"{scale.n_lines} lines, normal at {scale.angle_deg:.2f} deg"
    )
    if args.out is not None:
        save_scale(args.out, scale, force=args.force)
        line += f"; written to {args.out}"
    print(line)
    return EXIT_OK
