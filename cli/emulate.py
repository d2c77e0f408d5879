"""``elps-emulate``: the uno32 or link firmware on a pseudo-terminal, backed by the sim rig."""

from __future__ import annotations

import signal
from collections.abc import Sequence

from elps.cli.arguments import (
    EXIT_OK,
    RT_PRIORITY_RANGE,
    WATCHDOG_TICKS_RANGE,
    CommandParser,
    command,
    configure_logging,
    existing_file,
    file_to_write,
    int_in,
    non_empty,
    non_negative_float,
    non_negative_int,
    sigterm_as_interrupt,
)


@command("elps-emulate")
def emulate_main(argv: Sequence[str] | None = None) -> int:
    """``elps-emulate uno32|link PROTOCOL.yaml [--seed N] [--realtime] [--fault KIND@TICK[:ARG]]
    [--rt-priority N] [--watchdog-ticks N] ...``: a device emulator on a pseudo-terminal;
    prints the port, serves until killed."""
    from elps.acquisition.hardware.link import WATCHDOG_TICKS

    parser = CommandParser(
        prog="elps-emulate",
        description="Emulate the rig's firmware (uno32 or link) on a pseudo-terminal, backed by "
        "the simulated rig; prints the port to pass to elps-acquire --port.",
    )
    parser.add_argument("device", choices=["uno32", "link"], help="firmware to emulate")
    parser.add_argument(
        "protocol",
        type=non_empty("a protocol YAML file or a shipped protocol's name"),
        metavar="PROTOCOL",
        help="protocol YAML: rig, vessel, loop rate, seed, safety",
    )
    parser.add_argument(
        "--seed",
        type=non_negative_int,
        default=None,
        help="an integer >= 0 (default: the protocol's)",
    )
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
        type=int_in(*RT_PRIORITY_RANGE, "a SCHED_FIFO priority"),
        default=None,
        metavar="N",
        help="serve under SCHED_FIFO at priority N (1..99), nearer a firmware's timer "
        "interrupt. Needs root, CAP_SYS_NICE or an rtprio limit; without them a warning is "
        "logged and the emulator serves in the normal scheduling class (default: normal class)",
    )
    parser.add_argument(
        "--watchdog-ticks",
        type=int_in(*WATCHDOG_TICKS_RANGE, "ticks without a command"),
        default=None,
        metavar="N",
        help="link only: ticks without a command after which the device's watchdog sets 0 V "
        f"and releases the valve (1..255; default {WATCHDOG_TICKS}, the protocol's). A host on "
        "a VM with hypervisor steal may need more; elps-acquire accepts it with a warning "
        "(see docs/link_protocol.md, 'Running on a VM')",
    )
    parser.add_argument(
        "--log",
        type=file_to_write("a file for the device log"),
        default=None,
        help="append the device log (JSON lines) to this file",
    )
    parser.add_argument(
        "--header",
        type=existing_file("a C header file (elps-design's elps_gains.h)"),
        default=None,
        help="uno32: C header of the board's gains",
    )
    parser.add_argument(
        "--start-delay-s",
        type=non_negative_float("a time in s"),
        default=3.0,
        help="uno32: the board's wait before tick 0, s (default 3)",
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
    configure_logging(args.debug)
    signal.signal(signal.SIGTERM, sigterm_as_interrupt)
    import numpy as np

    from elps.acquisition.control.c_header import read_header
    from elps.acquisition.hardware.emulator import Fault, LinkEmulator, Uno32Emulator
    from elps.acquisition.protocol import load_protocol, protocol_path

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
    print(emulator.port, flush=True)
    try:
        emulator.serve()
    except KeyboardInterrupt:  # killed (Ctrl-C, SIGTERM) is how an emulator ends
        pass
    return EXIT_OK
