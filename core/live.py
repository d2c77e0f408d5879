"""The live feed of a running acquisition: what the control loop publishes and the monitor reads.

The control loop must never wait for a viewer. It publishes UDP datagrams on loopback with
non-blocking ``sendto`` (a full buffer, a closed or crashed subscriber only drops datagrams)
and polls a non-blocking command socket once per tick, with bounded work per call. The web
server runs in its own process, subscribes to the feed and forwards operator actions as
command datagrams. The run directory stays the durable record; the feed is only for latency
(docs/live_feed.md).

``LIVE_FILE`` (``live.json`` in the run dir, written atomically when the publisher opens)::

    {"format": "elps-live", "version": 1, "pid": int, "host": "127.0.0.1",
     "command_port": int, "secret": str, "started_utc": str}

Wire format: UTF-8 JSON datagrams, at most ``MAX_DATAGRAM_BYTES``, each with ``"type"``:
``ticks`` | ``frame`` | ``event`` | ``status`` and a per-publisher sequence number ``"seq"`` (a
gap is a dropped datagram). A frame datagram is a JSON header line, ``b"\\n"``, then the raw
row-major uint8 pixels (``width * height`` bytes). Ticks go in batches (at most
``TICK_BATCH_S`` of wall time or ``MAX_TICKS_PER_DATAGRAM`` ticks): a JSON header line
(``columns``, ``int_columns``, ``rows``), ``b"\\n"``, then ``rows`` x ``len(columns)``
little-endian float64 values, row-major; formatting numbers as JSON text would cost the
loop about 0.5 µs per value. ``LiveSubscriber.receive`` hands them out as one ``tick``
message per tick. Every datagram to the loop
carries ``"secret"`` from live.json, so only a process that can read the run dir can steer it:
``{"op": "subscribe", "secret": ...}`` or a command ``{"op", "note", "client", "id", "secret"}``.
"""

from __future__ import annotations

import errno
import hmac
import json
import logging
import math
import os
import secrets
import select
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from elps.errors import InputError
from elps.files import read_json
from elps.rundir import _json_default, utc_now, write_json_atomic

log = logging.getLogger(__name__)

LIVE_FILE = "live.json"
LIVE_FORMAT = "elps-live"
LIVE_VERSION = 1
HOST = "127.0.0.1"
MAX_DATAGRAM_BYTES = 60000
MAX_SUBSCRIBERS = 8
SUBSCRIBER_TIMEOUT_S = 5.0
"""A subscriber that has not re-subscribed for this long is dropped."""
RESUBSCRIBE_INTERVAL_S = 1.0
"""How often a ``LiveSubscriber`` re-subscribes by itself (well inside the timeout)."""
MAX_FRAME_RATE_HZ = 15.0
"""Frames published per second of wall time, at most (the camera may run faster)."""
TICK_BATCH_S = 0.02
"""Ticks wait at most this long (wall time, plus one tick) to be sent in one datagram."""
MAX_TICKS_PER_DATAGRAM = 256
MAX_COMMANDS_PER_POLL = 16
"""Datagrams ``poll_commands`` reads per call, at most: the rest wait for the next tick."""
MAX_NOTE_CHARS = 500
OPS = ("mark", "hold", "resume", "next", "abort")
"""The operator actions; ``subscribe`` is handled by the publisher itself."""
_FRAME_HEADER_RESERVE_BYTES = 512
# the send and receive buffers: a few frames' worth, so a short stall of either side drops
# nothing; the OS caps them at net.core.[rw]mem_max
_SOCKET_BUFFER_BYTES = 4 * 1024 * 1024
# a send that fails for these is a dropped datagram, not an error of the run: a full buffer,
# a closed subscriber (ICMP port unreachable, reported on a later call), a datagram too large
_DROPPED = (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED, errno.ENOBUFS, errno.EMSGSIZE)


@dataclass(frozen=True)
class Command:
    """An operator action as the loop receives it.

    op : "mark" | "hold" | "resume" | "next" | "abort" (anything else is refused by the loop).
    note : the mark's text ("" otherwise); ``command_refusal`` says whether it is acceptable.
    client : who sent it, e.g. "http 127.0.0.1:54321" (the browser's address); the sender's
        UDP address ("udp 127.0.0.1:PORT") when the datagram did not say.
    id : unique id chosen by the sender, echoed in the loop's acknowledgement event.
    """

    op: str
    note: str
    client: str
    id: str


def command_refusal(op: str, note: str) -> str | None:
    """Why an operator action must be refused (one line), or None if it is acceptable: an
    unknown op, a note longer than ``MAX_NOTE_CHARS`` characters or holding control
    characters (a line break included). The monitor checks before sending, the loop again."""
    if op not in OPS:
        return f"unknown action {op[:40]!r}; expected one of {', '.join(OPS)}"
    if len(note) > MAX_NOTE_CHARS:
        return f"note of {len(note)} characters; at most {MAX_NOTE_CHARS}"
    if any(ord(c) < 32 or 127 <= ord(c) < 160 for c in note):
        return (
            "note holds control characters (line breaks, tabs, escapes); expected one line of text"
        )
    return None


def _socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for option in (socket.SO_SNDBUF, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, _SOCKET_BUFFER_BYTES)
        except OSError:  # the default buffers work, with more drops under load
            pass
    sock.bind((HOST, 0))
    sock.setblocking(False)
    return sock


def _send(sock: socket.socket, data: bytes, address: tuple[str, int]) -> bool:
    """``sendto`` that never blocks or raises for a dropped datagram; True if it was sent."""
    try:
        sock.sendto(data, address)
        return True
    except OSError as exc:
        if exc.errno not in _DROPPED:
            log.warning("live feed: cannot send to %s:%d: %s", *address, exc)
        return False


class LivePublisher:
    """The loop's side of the feed (see the module docstring). Open it with ``open``.

    ``tick``, ``event``, ``status`` and ``poll_commands`` are called from the control loop;
    ``frame`` may also be called from a capture thread. None of them blocks; with no
    subscriber, ``tick`` and ``frame`` return at once without encoding anything.
    """

    def __init__(self, run_dir: Path, sock: socket.socket, secret: str) -> None:
        self.run_dir = Path(run_dir)
        self._sock = sock
        self._secret = secret
        self.command_port: int = sock.getsockname()[1]
        # address -> monotonic time of its last subscribe; replaced, never mutated, so that
        # the capture thread iterates over a consistent snapshot without a lock
        self._subscribers: dict[tuple[str, int], float] = {}
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._tick_columns: tuple[str, ...] = ()
        self._tick_int_columns: list[str] = []
        self._max_tick_rows = MAX_TICKS_PER_DATAGRAM
        self._ticks: list[list[float]] = []
        self._ticks_since_s = 0.0
        self._frame_lock = threading.Lock()
        self._last_frame_s = -math.inf
        self._status_sent = False
        self._closed = False

    @classmethod
    def open(cls, run_dir: str | Path) -> LivePublisher:
        """Bind a UDP socket on 127.0.0.1 (a free port, non-blocking) and write ``live.json``
        in ``run_dir`` (which must exist)."""
        run_dir = Path(run_dir)
        sock = _socket()
        secret = secrets.token_hex(16)
        publisher = cls(run_dir, sock, secret)
        try:
            write_json_atomic(
                run_dir / LIVE_FILE,
                {
                    "format": LIVE_FORMAT,
                    "version": LIVE_VERSION,
                    "pid": os.getpid(),
                    "host": HOST,
                    "command_port": publisher.command_port,
                    "secret": secret,
                    "started_utc": utc_now(),
                },
            )
        except OSError:
            sock.close()
            raise
        try:  # the secret steers the run: for the operator's account only
            os.chmod(run_dir / LIVE_FILE, 0o600)
        except OSError:  # a file system without modes (a network share): as it is
            pass
        log.info("live feed on udp %s:%d", HOST, publisher.command_port)
        return publisher

    @property
    def subscribers(self) -> int:
        """How many subscribers the feed goes to now."""
        return len(self._subscribers)

    def _publish(self, message: dict[str, Any], payload: bytes = b"") -> None:
        subscribers = self._subscribers
        if not subscribers or self._closed:
            return
        with self._seq_lock:
            self._seq += 1
            message["seq"] = self._seq
        data = json.dumps(message, default=_json_default, allow_nan=True).encode()
        if payload:
            data += b"\n" + payload
        if len(data) > MAX_DATAGRAM_BYTES:
            log.warning(
                "live feed: %s message of %d bytes not sent (limit %d)",
                message["type"],
                len(data),
                MAX_DATAGRAM_BYTES,
            )
            return
        for address in subscribers:
            _send(self._sock, data, address)

    def tick(self, row: Mapping[str, float]) -> None:
        """Publish one control tick: the control row by column name (numbers), plus
        ``wall_unix_s`` (``time.time()`` now, for the page's latency). Sent in batches of
        at most ``TICK_BATCH_S``; an event or the status sends the ticks before it."""
        if not self._subscribers:
            self._ticks.clear()  # nobody to send them to, now or when one subscribes later
            return
        columns = tuple(row)
        if columns != self._tick_columns:
            self._flush_ticks()
            self._tick_columns = columns
            self._tick_int_columns = [
                name for name, value in row.items() if isinstance(value, int | np.integer)
            ]
            # the rows of a batch and its header (the column names) fit one datagram
            header_bytes = 256 + sum(len(name) + 4 for name in columns) * 2
            self._max_tick_rows = max(
                1,
                min(
                    MAX_TICKS_PER_DATAGRAM,
                    (MAX_DATAGRAM_BYTES - header_bytes) // (8 * (len(columns) + 1)),
                ),
            )
        values = list(row.values())
        values.append(time.time())
        self._ticks.append(values)
        if len(self._ticks) == 1:
            self._ticks_since_s = time.monotonic()
        elif (
            len(self._ticks) >= self._max_tick_rows
            or time.monotonic() - self._ticks_since_s >= TICK_BATCH_S
        ):
            self._flush_ticks()

    def flush(self) -> None:
        """Send the ticks waiting for their batch now (the loop need not: its next tick, an
        event or the status sends them)."""
        self._flush_ticks()

    def _flush_ticks(self) -> None:
        if not self._ticks:
            return
        header = {
            "type": "ticks",
            "columns": [*self._tick_columns, "wall_unix_s"],
            "int_columns": self._tick_int_columns,
            "rows": len(self._ticks),
        }
        block = np.asarray(self._ticks, dtype="<f8")
        self._ticks = []
        self._publish(header, block.tobytes())

    def frame(self, t_host_s: float, index: int, image: np.ndarray) -> None:
        """Publish a camera frame (2-D, or BGR turned gray), at most ``MAX_FRAME_RATE_HZ``
        per second of wall time (the others are skipped), downscaled with ``cv2.INTER_AREA``
        so that header and pixels fit one datagram; the message's ``scale`` is downscaled
        pixels per original pixel. Thread-safe."""
        if not self._subscribers:
            return
        now = time.monotonic()
        with self._frame_lock:  # the loop and a capture thread may both publish frames
            if now - self._last_frame_s < 1.0 / MAX_FRAME_RATE_HZ:
                return
            self._last_frame_s = now
        image = np.asarray(image)
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if image.dtype != np.uint8:
            image = np.clip(image, 0, 255).astype(np.uint8)
        height, width = image.shape
        scale = downscale_factor(width, height)
        if scale < 1.0:
            size = (max(1, int(width * scale)), max(1, int(height * scale)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            scale = size[0] / width
        message = {
            "type": "frame",
            "t_host_s": float(t_host_s),
            "index": int(index),
            "scale": scale,
            "width": image.shape[1],
            "height": image.shape[0],
            "original_width": width,
            "original_height": height,
        }
        self._publish(message, np.ascontiguousarray(image).tobytes())

    def event(self, t_host_s: float, tick: int, kind: str, message: str, **fields: Any) -> None:
        """Publish an event as ``events.jsonl`` records it (t_host_s, tick, kind, message,
        fields)."""
        self._flush_ticks()
        record: dict[str, Any] = {
            "type": "event",
            "t_host_s": float(t_host_s),
            "tick": int(tick),
            "kind": kind,
            "message": message,
        }
        record.update(fields)
        self._publish(record)

    def status(self, status: str, reason: str | None) -> None:
        """Publish how the run ended ("completed" / "aborted" and the reason)."""
        self._status_sent = True
        self._flush_ticks()
        self._publish({"type": "status", "status": status, "reason": reason})

    def poll_commands(self) -> list[Command]:
        """The operator commands that arrived since the last call, without waiting; reads at
        most ``MAX_COMMANDS_PER_POLL`` datagrams. Handles subscriptions itself (at most
        ``MAX_SUBSCRIBERS``; one silent for ``SUBSCRIBER_TIMEOUT_S`` is dropped). Datagrams
        without the right secret or malformed are logged and ignored. Commands are passed on
        as sent: the loop checks them with ``command_refusal``."""
        commands: list[Command] = []
        now = time.monotonic()
        subscribers = self._subscribers
        if any(now - seen > SUBSCRIBER_TIMEOUT_S for seen in subscribers.values()):
            subscribers = {a: t for a, t in subscribers.items() if now - t <= SUBSCRIBER_TIMEOUT_S}
            self._subscribers = subscribers
        for _ in range(MAX_COMMANDS_PER_POLL):
            try:
                data, address = self._sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
            except BlockingIOError:
                break
            except OSError as exc:  # ICMP from a closed subscriber: nothing was received
                if exc.errno == errno.ECONNREFUSED:
                    continue
                log.warning("live feed: cannot read commands: %s", exc)
                break
            request = self._parse_request(data, address)
            if request is None:
                continue
            if request["op"] == "subscribe":
                self._subscribe(address, now)
                continue
            client = request.get("client") or f"udp {address[0]}:{address[1]}"
            commands.append(
                Command(request["op"], request.get("note", ""), client, request.get("id", ""))
            )
        return commands

    def _parse_request(self, data: bytes, address: tuple[str, int]) -> dict[str, Any] | None:
        try:
            request = json.loads(data)
        except (UnicodeDecodeError, ValueError):
            request = None
        if not isinstance(request, dict):
            log.warning("live feed: ignored a datagram from %s:%d: not a JSON object", *address)
            return None
        secret = request.get("secret")
        if not isinstance(secret, str) or not hmac.compare_digest(
            secret.encode(), self._secret.encode()
        ):
            log.warning("live feed: ignored a datagram from %s:%d: wrong secret", *address)
            return None
        bad = [
            key
            for key in ("op", "note", "client", "id")
            if not isinstance(request.get(key, ""), str)
        ]
        if bad or not request.get("op"):
            log.warning(
                "live feed: ignored a datagram from %s:%d: expected string fields op, note, "
                "client, id",
                *address,
            )
            return None
        return request

    def _subscribe(self, address: tuple[str, int], now: float) -> None:
        subscribers = self._subscribers
        if address not in subscribers and len(subscribers) >= MAX_SUBSCRIBERS:
            log.warning(
                "live feed: refused subscriber %s:%d (already %d)", *address, MAX_SUBSCRIBERS
            )
            return
        self._subscribers = {**subscribers, address: now}

    def close(self) -> None:
        """Send a final status if none was sent (``"closed"``: the run's metadata.json says
        how it ended) and close the socket; ``live.json`` stays."""
        if self._closed:
            return
        if not self._status_sent:
            self.status("closed", "the feed closed without a final status; see metadata.json")
        self._closed = True
        self._sock.close()


def downscale_factor(width_px: int, height_px: int) -> float:
    """The factor (<= 1) by which a ``width_px`` x ``height_px`` uint8 frame is scaled so that
    it fits one datagram with its header."""
    budget = MAX_DATAGRAM_BYTES - _FRAME_HEADER_RESERVE_BYTES
    if width_px * height_px <= budget:
        return 1.0
    return math.sqrt(budget / (width_px * height_px))


def read_live_file(run_dir: str | Path) -> dict[str, Any]:
    """The checked contents of a run's ``live.json``; InputError naming the file otherwise."""
    path = Path(run_dir) / LIVE_FILE
    if not path.exists():
        raise InputError(
            f"{path}: not found; expected the live feed file of a run acquired with a monitor "
            "(elps-acquire --monitor)"
        )
    info = read_json(path, "live feed file")
    if (
        not isinstance(info, dict)
        or info.get("format") != LIVE_FORMAT
        or info.get("version") != LIVE_VERSION
        or not isinstance(info.get("command_port"), int)
        or not 0 < info["command_port"] < 65536
        or not isinstance(info.get("secret"), str)
        or not isinstance(info.get("host"), str)
    ):
        raise InputError(
            f"{path}: expected an {LIVE_FORMAT} version {LIVE_VERSION} object with host, "
            "command_port (an integer port) and secret (a string)"
        )
    return info


class LiveSubscriber:
    """The monitor's side of the feed: subscribes to the run in ``run_dir`` (its ``live.json``;
    InputError naming the file if it is missing or invalid) and receives its messages."""

    def __init__(self, run_dir: str | Path) -> None:
        info = read_live_file(run_dir)
        self.run_dir = Path(run_dir)
        self.address = (info["host"], info["command_port"])
        self._secret = info["secret"]
        self._sock = _socket()
        self._last_subscribe_s = -math.inf
        self._subscribe()

    def _subscribe(self) -> None:
        self._last_subscribe_s = time.monotonic()
        _send(
            self._sock,
            json.dumps({"op": "subscribe", "secret": self._secret}).encode(),
            self.address,
        )

    def receive(self, timeout_s: float) -> list[dict[str, Any]]:
        """The messages that arrived since the last call, waiting at most ``timeout_s`` for
        the first. Each is a dict with ``"type"``: tick | frame | event | status; a frame's
        ``"image"`` is a 2-D uint8 array. Re-subscribes at least once a second by itself."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        messages: list[dict[str, Any]] = []
        while True:
            now = time.monotonic()
            if now - self._last_subscribe_s >= RESUBSCRIBE_INTERVAL_S:
                self._subscribe()
            try:
                data = self._sock.recv(MAX_DATAGRAM_BYTES + 1)
            except BlockingIOError:
                if messages:
                    return messages
                wait_s = min(deadline - now, RESUBSCRIBE_INTERVAL_S)
                if wait_s <= 0:
                    return messages
                select.select([self._sock], [], [], wait_s)
                continue
            except ConnectionRefusedError:  # the publisher is gone (its run ended)
                if not messages and time.monotonic() < deadline:
                    time.sleep(min(0.05, deadline - time.monotonic()))
                    continue
                return messages
            messages += _parse_message(data)

    def send(self, op: str, *, note: str = "", client: str = "") -> str:
        """Send an operator command to the loop; returns its id (the loop's "operator" event
        carries it). Not checked here: check with ``command_refusal`` first."""
        command_id = secrets.token_hex(8)
        data = json.dumps(
            {"op": op, "note": note, "client": client, "id": command_id, "secret": self._secret}
        ).encode()
        if len(data) > MAX_DATAGRAM_BYTES:
            raise InputError(
                f"note: {len(note)} characters do not fit one command; at most {MAX_NOTE_CHARS}"
            )
        _send(self._sock, data, self.address)
        return command_id

    def close(self) -> None:
        """Close the socket (the publisher drops the subscription after its timeout)."""
        self._sock.close()


def _parse_message(data: bytes) -> list[dict[str, Any]]:
    """The messages of a feed datagram (a frame's pixels as ``"image"``, a batch of ticks as
    one ``tick`` message each); none if it is malformed."""
    split = data.find(b"\n")
    header = data if split < 0 else data[:split]
    payload = data[split + 1 :] if split >= 0 else b""
    try:
        message = json.loads(header)
    except (UnicodeDecodeError, ValueError):
        message = None
    kind = message.get("type") if isinstance(message, dict) else None
    if kind in ("event", "status"):
        return [message]
    if kind == "frame":
        width, height = message.get("width"), message.get("height")
        if isinstance(width, int) and isinstance(height, int) and width * height == len(payload):
            message["image"] = np.frombuffer(payload, dtype=np.uint8).reshape(height, width)
            return [message]
    if kind == "ticks":
        ticks = _parse_ticks(message, payload)
        if ticks is not None:
            return ticks
    log.debug("live feed: ignored a malformed datagram of %d bytes", len(data))
    return []


def _parse_ticks(header: dict[str, Any], payload: bytes) -> list[dict[str, Any]] | None:
    columns, int_columns, rows = (header.get(k) for k in ("columns", "int_columns", "rows"))
    if not (
        isinstance(columns, list)
        and all(isinstance(c, str) for c in columns)
        and isinstance(int_columns, list)
        and set(int_columns) <= set(columns)
        and isinstance(rows, int)
        and rows * len(columns) * 8 == len(payload)
    ):
        return None
    block = np.frombuffer(payload, dtype="<f8").reshape(rows, len(columns)).tolist()
    ticks = []
    for values in block:
        tick = {"type": "tick", "seq": header.get("seq")}
        tick.update(zip(columns, values, strict=True))
        try:
            for name in int_columns:
                tick[name] = int(tick[name])
        except (ValueError, OverflowError):  # not a whole number
            return None
        ticks.append(tick)
    return ticks
