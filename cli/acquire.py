"""``elps-acquire``: run a protocol on the rig or the simulated rig, write a run directory."""

from __future__ import annotations

import logging
import signal
import sys
from collections.abc import Sequence

from elps.cli.arguments import (
    EXIT_INCOMPLETE,
    EXIT_OK,
    RT_PRIORITY_RANGE,
    CommandParser,
    command,
    configure_logging,
    directory_to_write,
    int_in,
    non_empty,
    non_negative_float,
    non_negative_int,
    positive_float,
    sigterm_as_interrupt,
)
from elps.cli.monitor import bind_address, refuse_without_extra


@command("elps-acquire")
def acquire_main(argv: Sequence[str] | None = None) -> int:
    """``elps-acquire PROTOCOL.yaml [--backend sim] [--out DIR] [--seed N] [--realtime]
    [--rt-priority N] [--monitor [HOST:]PORT]``."""
    parser = CommandParser(
        prog="elps-acquire",
        description="Run a protocol on the rig (or the simulated rig) and write a run directory.",
    )
    parser.add_argument(
        "protocol",
        type=non_empty("a protocol YAML file or a shipped protocol's name"),
        metavar="PROTOCOL",
        help="protocol YAML file, or the name of a shipped one (see docs/protocols.md)",
    )
    parser.add_argument(
        "--backend",
        choices=["sim", "uno32", "link"],
        default=None,
        help="rig backend (default: the protocol's, normally sim)",
    )
    parser.add_argument(
        "--port",
        type=non_empty("a serial device"),
        default=None,
        help="serial device of the uno32/link rig, e.g. /dev/ttyUSB0",
    )
    parser.add_argument(
        "--uno32-mode",
        choices=["c", "i", "d"],
        default="c",
        help="uno32 firmware mode: c = MPC on the board (default), i/d = MPC on the host",
    )
    parser.add_argument(
        "--reset-wait-s",
        type=non_negative_float("a time in s"),
        default=7.0,
        help="uno32: wait after opening the port while the board resets (default 7)",
    )
    parser.add_argument(
        "--timeout-s",
        type=positive_float("a time in s"),
        default=0.2,
        help="uno32/link: longest wait for the next line/sample before it is a fault",
    )
    parser.add_argument(
        "--out",
        type=directory_to_write("a run directory to create"),
        default=None,
        help="run directory to create (default: runs/<timestamp>_<name>)",
    )
    parser.add_argument(
        "--seed",
        type=non_negative_int,
        default=None,
        help="vessel and noise seed, an integer >= 0 (default: the protocol's)",
    )
    parser.add_argument(
        "--realtime", action="store_true", help="pace the simulation to the wall clock"
    )
    parser.add_argument(
        "--rt-priority",
        type=int_in(*RT_PRIORITY_RANGE, "a SCHED_FIFO priority"),
        default=None,
        metavar="N",
        help="link backend only: run the control loop under SCHED_FIFO at priority N (1..99). "
        "Needs root, CAP_SYS_NICE or an rtprio limit; without them a warning is logged and the "
        "run goes on in the normal scheduling class (default: normal class)",
    )
    parser.add_argument(
        "--monitor",
        type=bind_address,
        default=None,
        metavar="[HOST:]PORT",
        help="serve the live console (docs/monitor.md) at HOST:PORT (host 127.0.0.1 unless "
        "given; port 0: a free one); its URL is printed on stderr at start. Any address but "
        "loopback needs the token in that URL. Needs the monitor extra",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.monitor is not None:
        refuse_without_extra(parser, "argument --monitor")
    configure_logging(args.debug)
    signal.signal(signal.SIGTERM, sigterm_as_interrupt)
    # a shell starts a background job with SIGINT ignored: kill -INT must still stop the run
    signal.signal(signal.SIGINT, signal.default_int_handler)
    board_log = logging.getLogger("elps.acquisition.hardware.uno32")
    if board_log.getEffectiveLevel() > logging.INFO:  # the board's status lines are shown
        board_log.setLevel(logging.INFO)
    from elps.acquisition.protocol import load_protocol, protocol_path
    from elps.acquisition.session import SerialOptions, acquire, default_run_dir

    if args.rt_priority is not None:
        backend = args.backend or load_protocol(protocol_path(args.protocol)).backend
        if backend != "link":
            given = "--backend" if args.backend else "the protocol's backend"
            parser.error(
                "argument --rt-priority: expected the link backend (only it runs its "
                f"control loop under SCHED_FIFO), but {given} is {backend}"
            )
    out, monitor = args.out, None
    if args.monitor is not None:  # it listens (or refuses) before anything runs or is written
        from elps.monitor import launch

        out = out or default_run_dir(load_protocol(protocol_path(args.protocol)))
        monitor = launch.start(out, *args.monitor)
        print(f"elps-acquire: live console at {monitor.url}", file=sys.stderr, flush=True)
    try:
        result = acquire(
            args.protocol,
            out,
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
            live=monitor is not None,
        )
    finally:
        if monitor is not None:
            monitor.stop()
    outcome = result.outcome
    if outcome.status != "completed":
        print(f"elps-acquire: run {outcome.status}: {outcome.reason}", file=sys.stderr)
    print(result.run_dir)
    return EXIT_OK if outcome.status == "completed" else EXIT_INCOMPLETE
