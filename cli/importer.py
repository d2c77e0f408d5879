"""``elps-import``: a recording made elsewhere as a run directory for ``elps-process``."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence

from elps.cli.arguments import (
    EXIT_OK,
    CommandParser,
    command,
    configure_logging,
    existing_file,
    non_empty,
    positive_float,
)


@command("elps-import")
def import_main(argv: Sequence[str] | None = None) -> int:
    """``elps-import SOURCE --um-per-px X [--fps F] [--pressure CSV] [--out RUN_DIR]
    [--quiet]``.

    Writes the recording at SOURCE (a multi-page TIFF, an OME-TIFF, a folder of single-page
    TIFFs, an AVI/MP4 file or a VasoTracker 2 output folder) as a run directory
    (docs/importing.md), all or nothing, and prints its path; ``elps-process RUN_DIR`` then
    makes its report.
    """
    parser = CommandParser(
        prog="elps-import",
        description="Import a recording from another rig (TIFF stack, OME-TIFF, folder of "
        "TIFFs, AVI/MP4, VasoTracker 2 folder) as a run directory for elps-process.",
    )
    parser.add_argument(
        "source",
        type=non_empty("a recording (file or folder)"),
        metavar="SOURCE",
        help="the recording: a TIFF stack, a folder of TIFFs, a video file or a VasoTracker 2 "
        "output folder",
    )
    parser.add_argument(
        "--um-per-px",
        type=positive_float("a pixel size in µm"),
        default=None,
        metavar="X",
        help="calibration, µm per pixel (required unless the OME-TIFF gives its pixel size)",
    )
    parser.add_argument(
        "--fps",
        type=positive_float("a frame rate in frames/s"),
        default=None,
        metavar="F",
        help="frame rate, frames/s, for a recording without frame times",
    )
    parser.add_argument(
        "--pressure",
        type=existing_file("a pressure log (CSV)"),
        default=None,
        metavar="CSV",
        help="pressure log to align with the frames by time (columns: docs/importing.md)",
    )
    parser.add_argument(
        "--out",
        type=non_empty("a run directory to create"),
        default=None,
        metavar="RUN_DIR",
        help="run directory to create (default: SOURCE's name + '-import' here)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    configure_logging(args.debug)
    if not args.debug:
        # What FFmpeg and tifffile say about a file that is not a recording (a missing moov
        # atom, a TIFF without pages) is said again by our one line, naming the file.
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        logging.getLogger("tifffile").setLevel(logging.ERROR)
    from elps.processing.importing import import_recording

    run_dir = import_recording(
        args.source,
        args.um_per_px,
        args.out,
        fps=args.fps,
        pressure=args.pressure,
        progress=not args.quiet,
    )
    print(run_dir)
    return EXIT_OK
