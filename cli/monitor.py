"""``elps-monitor``: the live console of a run being recorded, or the review of a finished one
(docs/monitor.md). Also the ``--monitor`` address type that ``elps-acquire`` shares."""

from __future__ import annotations

import argparse
import signal
from collections.abc import Sequence

from elps.cli.arguments import (
    EMPTY,
    EXIT_OK,
    CommandParser,
    command,
    configure_logging,
    non_empty,
    sigterm_as_interrupt,
)

DEFAULT_HOST = "127.0.0.1"


def bind_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (an IPv6 host in brackets, ``[::1]:8000``) as (host, port); host
    127.0.0.1 when not given, port 0 for a free one."""
    host, _, port_text = text.rpartition(":")
    host = host.strip("[]") if host else DEFAULT_HOST
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if text == "" or not 0 <= port <= 65535 or (text.count(":") > 1 and "]" not in text):
        raise argparse.ArgumentTypeError(
            "expected [HOST:]PORT, a port 0..65535 (0: a free one) after an optional host, "
            f"got {EMPTY if text == '' else repr(text)}"
        )
    return host, port


def refuse_without_extra(parser: argparse.ArgumentParser, option: str | None = None) -> None:
    """One line naming the ``monitor`` extra (exit 2) when the server's modules are missing;
    ``option``, when given, is the argument that asked for the server."""
    from elps.monitor import missing_dependencies

    missing = missing_dependencies()
    if missing:
        parser.error(f"{option}: {missing}" if option else missing)


@command("elps-monitor")
def monitor_main(argv: Sequence[str] | None = None) -> int:
    """``elps-monitor RUN_DIR [--bind HOST:PORT]``."""
    parser = CommandParser(
        prog="elps-monitor",
        description="Watch and steer a run being recorded (a run started with a live feed), "
        "or review a finished run with a time slider, in a browser.",
    )
    parser.add_argument(
        "run_dir", type=non_empty("a run directory"), metavar="RUN_DIR", help="the run directory"
    )
    parser.add_argument(
        "--bind",
        type=bind_address,
        default=(DEFAULT_HOST, 0),
        metavar="[HOST:]PORT",
        help="where the page is served (default 127.0.0.1 and a free port); any address but "
        "loopback needs the token printed in the URL",
    )
    args = parser.parse_args(argv)
    configure_logging(args.debug)
    refuse_without_extra(parser)
    signal.signal(signal.SIGTERM, sigterm_as_interrupt)
    from elps.monitor.launch import needs_token, new_token
    from elps.monitor.server import bind, serve
    from elps.monitor.sources import LiveSource, ReviewSource, run_is_live
    from elps.rundir import read_metadata

    read_metadata(args.run_dir)  # InputError: not a run directory
    live = run_is_live(args.run_dir)
    source = LiveSource(args.run_dir) if live else ReviewSource(args.run_dir)
    host, port = args.bind
    sock = bind(host, port)
    token = new_token() if needs_token(host) else None
    what = "live console of" if live else "review of"

    def ready(url: str) -> None:
        print(f"elps-monitor: {what} {args.run_dir} at {url} (Ctrl-C stops it)", flush=True)

    try:
        serve(source, sock, token, ready)
    except KeyboardInterrupt:
        pass
    return EXIT_OK
