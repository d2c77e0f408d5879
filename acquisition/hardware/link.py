"""The ``link`` backend: host-side control of a thin firmware over a framed binary protocol.

The device only samples and actuates; the host runs the MPC (``elps.acquisition.loop``). Every
tick the device sends a SAMPLE (sequence number, device µs clock, both encoder counts, both raw
pressure counts, valve, status bits) and the host answers with a COMMAND (both DAC codes and
the valve). The device applies a command at its next tick, so a command computed from sample k
acts from tick k+1 on: the host's controller accounts for that one-tick delay
(``control.delay``). The wire format is specified in docs/link_protocol.md; this module
holds the codec (COBS framing, CRC-16/CCITT-FALSE, message layouts) shared with the device
emulator, and ``LinkBackend``.

Any integrity error during a run (bad frame, sequence gap, timeout, device reset, device
watchdog) is a fault: the host sends STOP at once (``safe_state``) and the run ends; the
device's watchdog sets 0 V and releases the valve by itself when commands stop coming.
"""

from __future__ import annotations

import binascii
import gc
import logging
import select
import struct
import time
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np
import serial
from cobs import cobs

from elps.acquisition.backend import Backend, RigReading
from elps.acquisition.config import RigConfig
from elps.acquisition.hardware.scheduling import realtime_scheduling, restore_scheduling
from elps.acquisition.loop import Interlock
from elps.acquisition.sensors import hsc_pressure
from elps.errors import RigFault
from elps.units import M_PER_MM, M_PER_UM

log = logging.getLogger(__name__)

PROTOCOL_VERSION = (1, 1)
"""The host's version; it talks to any 1.x device (1.0 devices send no HELLO_ACK flags)."""
BAUD = 921600
MAX_PAYLOAD_BYTES = 64
READ_CHUNK_BYTES = 4096
WATCHDOG_TICKS = 2
"""Ticks without a command after which a version 1.0 device sets 0 V by itself."""
DELIMITER = b"\x00"

STATUS_WATCHDOG = 0x01
STATUS_CMD_MISSED = 0x02
STATUS_BAD_FRAME = 0x04
STATUS_INTERLOCK = 0x08
STATUS_SENSOR_FAULT = 0x10
STATUS_OVERRUN = 0x20
STATUS_NAMES = {
    STATUS_WATCHDOG: "watchdog",
    STATUS_CMD_MISSED: "command missed",
    STATUS_BAD_FRAME: "bad frame received",
    STATUS_INTERLOCK: "interlock",
    STATUS_SENSOR_FAULT: "sensor fault",
    STATUS_OVERRUN: "tick overrun",
}

RESET_POWER_ON, RESET_WATCHDOG, RESET_BROWNOUT, RESET_OTHER = range(4)

HELLO_FLAG_LOCKSTEP = 0x01
"""HELLO_ACK flag (version 1.1): the device does not tick on a timer but as soon as the host
has answered (an emulator in lockstep); its clock is simulated time."""


class FrameError(ValueError):
    """A frame that fails COBS decoding, its CRC, its length or its message layout."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR)."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(payload: bytes) -> bytes:
    """COBS(payload + CRC-16 big-endian) followed by the 0x00 delimiter."""
    if not 1 <= len(payload) <= MAX_PAYLOAD_BYTES:
        raise ValueError(f"payload of {len(payload)} bytes, expected 1..{MAX_PAYLOAD_BYTES}")
    return cobs.encode(payload + crc16(payload).to_bytes(2, "big")) + DELIMITER


def decode_frame(frame: bytes) -> bytes:
    """The payload of one frame (the bytes between two delimiters); raises FrameError."""
    try:
        raw = cobs.decode(frame)
    except cobs.DecodeError as exc:
        raise FrameError(f"COBS: {exc}") from None
    if len(raw) < 3 or len(raw) > MAX_PAYLOAD_BYTES + 2:
        raise FrameError(f"frame of {len(raw)} bytes decoded, expected 3..{MAX_PAYLOAD_BYTES + 2}")
    payload, crc = raw[:-2], int.from_bytes(raw[-2:], "big")
    if crc16(payload) != crc:
        raise FrameError(f"CRC mismatch (got 0x{crc:04X}, computed 0x{crc16(payload):04X})")
    return payload


class FrameReader:
    """Splits a byte stream into frames at the 0x00 delimiter; bytes before the first
    delimiter seen after a (re)start are kept, so the caller sees them as a bad frame."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes; return the complete frames (delimiter removed, empty ones
        skipped). An over-long run of bytes without a delimiter is returned as one frame."""
        self._buffer += data
        *frames, rest = bytes(self._buffer).split(DELIMITER)
        limit = 2 * (MAX_PAYLOAD_BYTES + 3)
        if len(rest) > limit:
            frames.append(rest)
            rest = b""
        self._buffer = bytearray(rest)
        return [f for f in frames if f]


@dataclass(frozen=True)
class Message:
    """Base of the link's messages: ``TYPE`` byte then ``FORMAT`` (struct, little-endian)."""

    TYPE: ClassVar[int]
    FORMAT: ClassVar[str] = "<"
    SHORT_FORMATS: ClassVar[tuple[str, ...]] = ()
    """Layouts of earlier minor versions: without the trailing fields added since, which
    then take their defaults."""

    def to_payload(self) -> bytes:
        """Type byte and fields."""
        values = [getattr(self, f.name) for f in fields(self)]
        return bytes([self.TYPE]) + struct.pack(self.FORMAT, *values)

    def frame(self) -> bytes:
        """The encoded frame, delimiter included."""
        return encode_frame(self.to_payload())


@dataclass(frozen=True)
class Hello(Message):
    """Host -> device: open a session; the device stops any run and answers HELLO_ACK."""

    TYPE = 0x01
    FORMAT = "<BB"
    version_major: int = PROTOCOL_VERSION[0]
    version_minor: int = PROTOCOL_VERSION[1]


@dataclass(frozen=True)
class Start(Message):
    """Host -> device: zero both encoder counters, clear latched status, start ticking."""

    TYPE = 0x02


@dataclass(frozen=True)
class Stop(Message):
    """Host -> device: at once 0 V on both drives, valve released, stop ticking; the device
    answers STOPPED."""

    TYPE = 0x03


@dataclass(frozen=True)
class Command(Message):
    """Host -> device: the answer to sample ``seq``: DAC codes of drives 1 and 2 (V = code *
    dac_range / 2^(dac_bits-1)) and the valve (0 released, 1 energised), applied at the
    device's next tick."""

    TYPE = 0x10
    FORMAT = "<IhhB"
    seq: int
    dac1: int
    dac2: int
    valve: int


@dataclass(frozen=True)
class HelloAck(Message):
    """Device -> host: protocol version, tick rate, the scales of its numbers and (version
    1.1) ``flags`` (``HELLO_FLAG_LOCKSTEP``). A version 1.0 HELLO_ACK has no flags byte: a
    device answers a 1.0 host in the 1.0 layout."""

    TYPE = 0x81
    FORMAT = "<BBIHHBHB8sB"
    SHORT_FORMATS = ("<BBIHHBHB8s",)
    version_major: int
    version_minor: int
    tick_rate_mHz: int
    encoder_nm_per_count: int
    sensor_range_mpsi: int
    dac_bits: int
    dac_range_mV: int
    watchdog_ticks: int
    firmware: bytes
    flags: int = 0

    def to_payload(self) -> bytes:
        """Type byte and fields; without ``flags`` (which must then be 0) for version 1.0."""
        if self.version_minor > 0:
            return super().to_payload()
        if self.flags:
            raise ValueError(f"HELLO_ACK 1.0 has no flags byte; got flags 0x{self.flags:02X}")
        values = [getattr(self, f.name) for f in fields(self)][:-1]
        return bytes([self.TYPE]) + struct.pack(self.SHORT_FORMATS[0], *values)


@dataclass(frozen=True)
class Stopped(Message):
    """Device -> host: STOP done (0 V, valve released); ``seq`` of the last sample sent."""

    TYPE = 0x83
    FORMAT = "<I"
    seq: int


@dataclass(frozen=True)
class Boot(Message):
    """Device -> host, unsolicited, once after every power-up or reset."""

    TYPE = 0x8F
    FORMAT = "<BBB"
    version_major: int
    version_minor: int
    reset_cause: int


@dataclass(frozen=True)
class Sample(Message):
    """Device -> host, once per tick: ``seq`` (tick number since START), device clock (µs,
    wraps at 2^32), encoder counts, raw 14-bit pressure counts, valve output and status bits."""

    TYPE = 0x90
    FORMAT = "<IIiiHHBB"
    seq: int
    t_us: int
    enc1: int
    enc2: int
    p1_counts: int
    p2_counts: int
    valve: int
    status: int


MESSAGES: dict[int, type[Message]] = {
    cls.TYPE: cls for cls in (Hello, Start, Stop, Command, HelloAck, Stopped, Boot, Sample)
}


def parse_message(payload: bytes) -> Message:
    """The message of a decoded payload; raises FrameError for an unknown type or size."""
    cls = MESSAGES.get(payload[0])
    if cls is None:
        raise FrameError(f"unknown message type 0x{payload[0]:02X}")
    layouts = (cls.FORMAT, *cls.SHORT_FORMATS)
    for layout in layouts:
        if len(payload) - 1 == struct.calcsize(layout):
            return cls(*struct.unpack(layout, payload[1:]))
    sizes = " or ".join(str(struct.calcsize(layout)) for layout in layouts)
    raise FrameError(f"{cls.__name__}: {len(payload) - 1} bytes of fields, expected {sizes}")


def dac_codes(drive_V: np.ndarray, range_V: float = 10.0, bits: int = 16) -> tuple[int, int]:
    """Signed DAC codes of two drive voltages (V), rounded and clipped to the code range."""
    full = 2 ** (bits - 1)
    codes = np.clip(np.rint(np.asarray(drive_V, float) / range_V * full), -full, full - 1)
    return int(codes[0]), int(codes[1])


def counts_to_mm(counts: int, resolution_um: float) -> float:
    """Encoder counts to mm, with the simulated rig's arithmetic (``SimRig.read``), so that
    positions over the link equal the in-process simulator's to the last bit."""
    return counts * (resolution_um * M_PER_UM) / M_PER_MM


def status_text(status: int) -> str:
    """Names of the set status bits, comma separated."""
    return ", ".join(name for bit, name in STATUS_NAMES.items() if status & bit) or "none"


class LinkBackend(Backend):
    """The host side of the link protocol over a serial port (pyserial).

    Parameters
    ----------
    port : serial device (``/dev/ttyACM0``, a pseudo-terminal of ``elps-emulate link``).
    rig : the rig's scales (encoder resolution, sensor range, DAC) the device must report.
    loop_rate_hz : the protocol's loop rate; the device's tick rate must equal it.
    baud : serial baud rate.
    timeout_s : longest wait for the next sample during a run before it is a fault.
    handshake_timeout_s : longest wait for HELLO_ACK and for the first sample.
    realtime_priority : run the thread that opens the backend (the control loop's) under
        SCHED_FIFO at this priority from ``open`` to ``close`` (``hardware.scheduling``);
        None keeps the normal class.

    After ``open``: ``device``, the device's HELLO_ACK, and ``pacing``, ``"lockstep"`` when
    it sets ``HELLO_FLAG_LOCKSTEP``, else ``"realtime"``.
    """

    name = "link"
    command_delay_ticks = 1

    def __init__(
        self,
        port: str,
        rig: RigConfig,
        loop_rate_hz: float,
        *,
        baud: int = BAUD,
        timeout_s: float = 0.2,
        handshake_timeout_s: float = 2.0,
        realtime_priority: int | None = None,
    ) -> None:
        self.port = port
        self.rig = rig
        self.loop_rate_hz = loop_rate_hz
        self.baud = baud
        self.timeout_s = timeout_s
        self.handshake_timeout_s = handshake_timeout_s
        self.realtime_priority = realtime_priority
        self._scheduling: tuple[int, int] | None = None
        self.device: HelloAck | None = None
        self.pacing: str | None = None
        self.missed_deadlines = 0
        self._serial: serial.Serial | None = None
        self._reader = FrameReader()
        self._frames: list[bytes] = []
        self._seq = 0
        self._t0 = time.monotonic()
        self._t_host = 0.0
        self._wraps = 0
        self._last_t_us = 0
        self._stopped = False
        self._device_interlock: str | None = None
        self._events: list[tuple[float, str, str, dict]] = []

    # -- transport -----------------------------------------------------------------------
    def _send(self, message: Message) -> None:
        try:
            self._serial.write(message.frame())
        except (serial.SerialException, OSError) as exc:
            raise RigFault(f"link lost while sending {type(message).__name__}: {exc}") from None

    def _next_message(self, deadline: float, during_run: bool) -> Message | None:
        """The next well-formed message before ``deadline`` (monotonic s), None on timeout.
        During a run a bad frame is a fault; during the handshake it is skipped."""
        while True:
            while self._frames:
                frame = self._frames.pop(0)
                try:
                    return parse_message(decode_frame(frame))
                except FrameError as exc:
                    if during_run:
                        raise RigFault(
                            f"corrupted frame from the device after sample {self._seq}: {exc} "
                            f"({len(frame)} bytes)"
                        ) from None
                    log.info("skipped a bad frame during the handshake: %s", exc)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:  # the port is non-blocking: wait here, then take what has come
                ready, _, _ = select.select([self._serial.fileno()], [], [], remaining)
                data = self._serial.read(READ_CHUNK_BYTES) if ready else b""
            except (serial.SerialException, OSError) as exc:
                raise RigFault(f"link lost after sample {self._seq}: {exc}") from None
            self._frames += self._reader.feed(data)

    # -- session -------------------------------------------------------------------------
    def open(self) -> RigReading:
        """Open the port, shake hands (version and scales), START, and return sample 0.

        Objects allocated so far are frozen out of the cyclic garbage collector
        (``gc.freeze``): its full passes over them stalled the host by up to 0.2 s, longer
        than the sample timeout.
        """
        gc.freeze()
        if self.realtime_priority is not None:
            self._scheduling = realtime_scheduling(self.realtime_priority)
        self._t0 = time.monotonic()
        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=0)
        except (serial.SerialException, OSError) as exc:
            raise RigFault(f"cannot open {self.port}: {exc}") from None
        self._serial.reset_input_buffer()
        deadline = time.monotonic() + self.handshake_timeout_s
        ack = None
        while ack is None and time.monotonic() < deadline:
            self._send(Hello())
            retry = min(deadline, time.monotonic() + 0.25)
            while (msg := self._next_message(retry, during_run=False)) is not None:
                if isinstance(msg, HelloAck):
                    ack = msg
                    break
        if ack is None:
            raise RigFault(
                f"{self.port}: no HELLO_ACK within {self.handshake_timeout_s} s "
                "(is a link firmware or elps-emulate link on this port?)"
            )
        self._check_device(ack)
        if ack.watchdog_ticks > WATCHDOG_TICKS:
            log.warning(
                "the device's watchdog stops the rig after %d ticks without a command, the "
                "protocol's after %d",
                ack.watchdog_ticks,
                WATCHDOG_TICKS,
            )
        self.device = ack
        # a 1.0 device has no flags: it ticks on its timer, as version 1.0 specifies
        self.pacing = "lockstep" if ack.flags & HELLO_FLAG_LOCKSTEP else "realtime"
        firmware = ack.firmware.rstrip(b"\0").decode(errors="replace")
        self._event(
            "device",
            f"link device {firmware}",
            version=f"{ack.version_major}.{ack.version_minor}",
            tick_rate_hz=ack.tick_rate_mHz / 1000,
            watchdog_ticks=ack.watchdog_ticks,
            pacing=self.pacing,
        )
        if self.pacing == "lockstep":
            log.info(
                "the device ticks in lockstep with the host (an emulator): its clock is "
                "simulated time, which processing uses as the run's time base"
            )
        self._send(Start())
        return self._read_sample(0, time.monotonic() + self.handshake_timeout_s)

    def _check_device(self, ack: HelloAck) -> None:
        rig = self.rig
        if ack.version_major != PROTOCOL_VERSION[0]:
            raise RigFault(
                f"device speaks link protocol {ack.version_major}.{ack.version_minor}, "
                f"the host {PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}"
            )
        checks = (
            ("tick rate (Hz)", ack.tick_rate_mHz / 1000, self.loop_rate_hz, 1e-3),
            (
                "encoder resolution (um)",
                ack.encoder_nm_per_count / 1000,
                rig.encoder_resolution_um,
                1e-3,
            ),
            ("sensor range (psi)", ack.sensor_range_mpsi / 1000, rig.sensor_range_psi, 1e-3),
            ("DAC bits", ack.dac_bits, rig.dac_bits, 0.0),
            ("DAC range (V)", ack.dac_range_mV / 1000, rig.dac_range_V, 1e-3),
        )
        for what, device, host, tol in checks:
            if abs(device - host) > tol * max(1.0, abs(host)):
                raise RigFault(f"device {what} is {device:g}, the protocol expects {host:g}")

    def _read_sample(self, expected_seq: int, deadline: float) -> RigReading:
        msg = self._next_message(deadline, during_run=True)
        if msg is None:
            raise RigFault(
                f"no sample from the device for {self.timeout_s * 1e3:.0f} ms "
                f"(expected sample {expected_seq})"
            )
        self._t_host = time.monotonic() - self._t0
        if isinstance(msg, Boot):
            raise RigFault(
                f"device reset during the run (BOOT frame, reset cause {msg.reset_cause}) "
                f"after sample {self._seq}"
            )
        if not isinstance(msg, Sample):
            raise RigFault(f"unexpected {type(msg).__name__} from the device during the run")
        if msg.seq != expected_seq:
            raise RigFault(
                f"sequence gap: expected sample {expected_seq}, got {msg.seq} "
                f"({msg.seq - expected_seq:+d})"
            )
        self._seq = msg.seq
        status = msg.status
        if status & (STATUS_WATCHDOG | STATUS_BAD_FRAME | STATUS_SENSOR_FAULT):
            raise RigFault(f"device status at sample {msg.seq}: {status_text(status)}")
        if status & STATUS_INTERLOCK:
            self._device_interlock = f"device interlock at sample {msg.seq}"
        if status & (STATUS_CMD_MISSED | STATUS_OVERRUN) and msg.seq > 0:
            self.missed_deadlines += bool(status & STATUS_CMD_MISSED)
            self._event("deadline", f"sample {msg.seq}: {status_text(status)}", status=status)
        if msg.t_us < self._last_t_us:
            self._wraps += 1
        self._last_t_us = msg.t_us
        res_um = self.device.encoder_nm_per_count / 1000
        counts = np.array([msg.p1_counts, msg.p2_counts])
        p1, p2 = hsc_pressure(counts, self.rig.sensor_range_psi)
        return RigReading(
            device_time_s=(self._wraps * 2**32 + msg.t_us) * 1e-6,
            x1_mm=counts_to_mm(msg.enc1, res_um),
            x2_mm=counts_to_mm(msg.enc2, res_um),
            p1_cmH2O=float(p1),
            p2_cmH2O=float(p2),
            p1_counts=msg.p1_counts,
            p2_counts=msg.p2_counts,
            valve_on=bool(msg.valve),
        )

    def step(self, drive_V: np.ndarray, valve_on: bool) -> RigReading:
        """Answer the last sample with a command (applied at the device's next tick) and
        return the next sample."""
        if self._device_interlock is not None:
            raise Interlock(self._device_interlock)
        dac1, dac2 = dac_codes(drive_V, self.rig.dac_range_V, self.rig.dac_bits)
        self._send(Command(self._seq, dac1, dac2, int(bool(valve_on))))
        return self._read_sample(self._seq + 1, time.monotonic() + self.timeout_s)

    def host_time_s(self) -> float:
        """Host time (s since ``open``) at which the last sample arrived."""
        return self._t_host

    def host_clock_s(self) -> float:
        """Host time now, on the clock of ``host_time_s`` (for the camera's frames)."""
        return time.monotonic() - self._t0

    def safe_state(self) -> None:
        """Send STOP (0 V, valve released at once); the device's watchdog does the same by
        itself if STOP never arrives. Never raises."""
        if self._serial is None or self._stopped:
            return
        self._stopped = True
        try:
            self._serial.write(Stop().frame())
            self._serial.flush()
        except (serial.SerialException, OSError) as exc:
            log.warning("STOP not sent (%s); the device watchdog stops the rig", exc)

    def close(self) -> None:
        """Wait briefly for STOPPED, then close the port; back to the normal scheduling."""
        if self._scheduling is not None:
            restore_scheduling(self._scheduling)
            self._scheduling = None
        if self._serial is None:
            return
        try:
            deadline = time.monotonic() + 0.2
            while (msg := self._next_message(deadline, during_run=False)) is not None:
                if isinstance(msg, Stopped):
                    self._event("device", f"device stopped after sample {msg.seq}")
                    break
        except RigFault as exc:
            log.info("no STOPPED confirmation: %s", exc)
        self._serial.close()
        self._serial = None

    def take_events(self) -> list[tuple[float, str, str, dict]]:
        """Device events since the last call: (host time s, kind, message, fields)."""
        out, self._events = self._events, []
        return out

    def _event(self, kind: str, message: str, **fields: object) -> None:
        self._events.append((time.monotonic() - self._t0, kind, message, fields))
