"""``elps-process``: process runs and write their reports (and a cohort report)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from elps.cli.arguments import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    CommandParser,
    command,
    configure_logging,
    directory_to_write,
    non_empty,
    non_negative_int,
    positive_float,
)
from elps.errors import InputError

SITES_DEFAULT_TEXT = "5"
"""The default of --sites as its help says it (``elps.processing.pipeline.DEFAULT_SITES``,
not imported here: ``--help`` stays quick; a test keeps the two equal)."""


@command("elps-process")
def process_main(argv: Sequence[str] | None = None) -> int:
    """``elps-process RUN_DIR [RUN_DIR ...] [--window-s 5] [--diameter auto] [--sites 5]
    [--vessel-length-mm L] [--passive-stage NAME | --passive-diameter-um D]
    [--scheduler ADDRESS] [--cohort-out DIR] [--quiet]``.

    Processes the runs (docs/processing.md) and writes each one's report (``report.html``,
    ``report.pdf``) into its ``processed/`` folder; several runs in parallel on a Dask
    LocalCluster, or on the cluster at ``--scheduler`` (``serial``: one after the other),
    and then a cohort report (docs/reports.md). Prints each run's ``processed/`` folder, then
    the cohort folder. Returns 0 when every run was processed, 2 when any could not be (the
    others still are).
    """
    parser = CommandParser(
        prog="elps-process",
        description="Synchronise, track diameter, compute windowed flow and shear stress and "
        "trend fits; writes RUN_DIR/processed/ with report.html and report.pdf, and a cohort "
        "report for several runs.",
    )
    parser.add_argument(
        "run_dirs",
        nargs="+",
        type=non_empty("a run directory"),
        metavar="RUN_DIR",
        help="run directories (written by elps-acquire)",
    )
    parser.add_argument(
        "--window-s",
        type=positive_float("a window length in s"),
        default=5.0,
        help="window length for Eq. 9, s (default 5)",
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
        type=positive_float("a frequency in Hz"),
        default=None,
        metavar="F",
        help="frequency of the Womersley number, Hz (default: the diameter's dominant "
        "frequency, the vessel's pumping; runs under 100 s have none, and Wo is then empty)",
    )
    parser.add_argument(
        "--sites",
        type=non_negative_int,
        default=None,
        metavar="N",
        help="sites along the vessel whose diameters time each contraction's propagation "
        "(direction, velocity, pacemaker), when the video is tracked; 0: none, else at least "
        f"3 (default {SITES_DEFAULT_TEXT})",
    )
    parser.add_argument(
        "--vessel-length-mm",
        type=positive_float("a length in mm"),
        default=None,
        metavar="L",
        help="the segment's length between the pipettes, mm, for stroke volume and the "
        "vessel's share of the drop (default: vessel.length_mm of the protocol; the report "
        "says which)",
    )
    passive = parser.add_mutually_exclusive_group()
    passive.add_argument(
        "--passive-stage",
        type=non_empty("a stage name"),
        default=None,
        metavar="NAME",
        help="a Ca-free stage whose diameter is the passive one, for the tone (read at each "
        "stage's Pavg when that stage moved Pavg)",
    )
    passive.add_argument(
        "--passive-diameter-um",
        type=positive_float("a diameter in µm"),
        default=None,
        metavar="D",
        help="the passive diameter, µm, for the tone at every Pavg",
    )
    parser.add_argument(
        "--scheduler",
        type=non_empty("a Dask scheduler address or 'serial'"),
        default=None,
        metavar="ADDRESS",
        help="Dask scheduler of an existing cluster, e.g. tcp://host:8786; 'serial' for no "
        "Dask (default: a local cluster when there are several runs)",
    )
    parser.add_argument(
        "--cohort-out",
        type=directory_to_write("a folder for the cohort report"),
        default=None,
        metavar="DIR",
        help="folder of the cohort report (default: cohort/ under the runs' common parent)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.sites in (1, 2):
        parser.error(f"argument --sites: expected 0 (none) or at least 3, got {args.sites}")
    configure_logging(args.debug)
    from elps.reports.cohort import write_runs_cohort
    from elps.reports.parallel import process_runs

    options = {
        "window_s": args.window_s,
        "diameter": args.diameter,
        "compliance_correction": not args.no_compliance_correction,
        "womersley_frequency_hz": args.womersley_hz,
        **({"sites": args.sites} if args.sites is not None else {}),
        "vessel_length_mm": args.vessel_length_mm,
        "passive_stage": args.passive_stage,
        "passive_diameter_um": args.passive_diameter_um,
    }
    results = process_runs(
        args.run_dirs, scheduler=args.scheduler, progress=not args.quiet, **options
    )
    code = EXIT_OK
    done = []
    for run_dir, result in zip(args.run_dirs, results, strict=True):
        if isinstance(result, InputError):
            print(f"elps-process: {result}", file=sys.stderr)
            code = EXIT_BAD_INPUT
            continue
        done.append(result)
        print(f"{run_dir.rstrip('/')}/{result.processed_dir.name}/report.html")
    if len(done) >= 2:
        cohort = write_runs_cohort(done, args.cohort_out)
        print(cohort.out_dir / "cohort_report.html")
    return code
