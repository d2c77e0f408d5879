"""Device emulators: the uno32 firmware and the link firmware on a pseudo-terminal, backed by
the simulated rig, with fault injection.

Each emulator opens a pseudo-terminal pair and answers on its device side as the firmware
would, so ``elps-acquire ... --backend uno32|link --port /dev/pts/N`` goes end to end through
pyserial and a real serial device file (``elps-emulate uno32|link PROTOCOL`` prints the port).
The physics is ``sim.backend.SimBackend`` with the protocol's rig, vessel, loop rate
and seed (no camera), stepped once per device tick (a late real-time emulator runs it on,
below), so that a run over the emulator compares tick for tick with an in-process run of the
same seed.

Timing: ``realtime=True`` ticks on a timer at the loop rate, as the firmware does; by default
(lockstep) a tick starts as soon as the input it needs has arrived (the uno32 board's next
pair; the link device's command for the previous sample, or after ``lockstep_timeout_s``), so
tests run faster than real time. Either way the simulated rig does not move while the
firmware waits before its first tick (the board's 3 s start delay is wall-clock only).
A lockstep emulator's clock is simulated time that the host clock does not follow, so it
says so: the link emulator by ``HELLO_FLAG_LOCKSTEP`` in HELLO_ACK (link protocol 1.1), the
uno32 emulator by a status line ``Pacing: lockstep`` (``realtime`` on a timer); the host
records it as the run's ``pacing`` and processing times such a run by its device clock.
A real-time link emulator that falls behind its timer (the machine is busy: it is a process,
not a timer interrupt) does what docs/link_protocol.md asks of a tick handler that overran:
when a sample goes out more than half a tick late, the next tick comes one period after it
(not at once, which would leave the host no time to answer) and carries OVERRUN. Meanwhile
the rig runs on (a real one does not wait for its firmware), so that the device clock keeps
with the wall clock to within a tick however busy the machine: its samples then skip the
ticks it missed, and only a run without overruns equals the in-process one tick for tick.

Faults (``Fault.parse('kind@tick[:arg]')``), injected at device tick ``tick``:

==========  ===========================================================================
disconnect  the cable is pulled: the pty closes. The link device keeps ticking and its
            watchdog sets 0 V; the uno32 board, USB-powered, powers down (0 V).
garbage     ``arg`` (16) random bytes go out before this tick's output.
corrupt     one bit of this tick's output flips (uno32: bit 6 of a separator, so the text
            breaks; a flipped digit would pass: the firmware's lines carry no checksum).
truncate    only the first half of this tick's output goes out (link: then a delimiter).
stall       the firmware freezes ``arg`` (1.0) s before this tick: no input, no output.
reset       the device resets: 0 V, valve released; link: BOOT frame, uno32: status lines.
interlock   sensor 1 reads full scale (about +70 cmH2O) from this tick on.
==========  ===========================================================================

Every device-side event (faults, safe states with their tick) is kept in ``log`` and, with
``log_path``, written as JSON lines, so tests can check when the rig went safe.
"""

from __future__ import annotations

import errno
import fcntl
import gc
import json
import logging
import math
import os
import select
import struct
import termios
import threading
import time
import tty
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from elps.acquisition.backend import RigReading
from elps.acquisition.config import CameraConfig
from elps.acquisition.control.c_header import FirmwareGains, format_header, parse_header
from elps.acquisition.control.mpc import MovingAverage
from elps.acquisition.hardware.link import (
    HELLO_FLAG_LOCKSTEP,
    PROTOCOL_VERSION,
    RESET_OTHER,
    RESET_POWER_ON,
    STATUS_BAD_FRAME,
    STATUS_CMD_MISSED,
    STATUS_INTERLOCK,
    STATUS_OVERRUN,
    STATUS_WATCHDOG,
    WATCHDOG_TICKS,
    Boot,
    Command,
    FrameError,
    FrameReader,
    Hello,
    HelloAck,
    Sample,
    Start,
    Stop,
    Stopped,
    decode_frame,
    parse_message,
)
from elps.acquisition.hardware.scheduling import realtime_scheduling, restore_scheduling
from elps.acquisition.hardware.uno32 import DONE, PACING_LINE
from elps.acquisition.loop import check_interlocks
from elps.acquisition.protocol import Protocol
from elps.acquisition.sensors import HSC_COUNTS, hsc_pressure
from elps.acquisition.sim.backend import SimBackend
from elps.acquisition.valve import ValveLogic
from elps.errors import InputError

log = logging.getLogger(__name__)

FAULT_KINDS = ("disconnect", "garbage", "corrupt", "truncate", "stall", "reset", "interlock")
_DEFAULT_ARG = {"garbage": 16, "stall": 1.0}
_TIOCPKT_FLUSHREAD = 0x01
FIRMWARE_ID = b"elps-emu"
BOOT_LINES = (
    "ELPS Uno32 emulator (elps-emulate): chipKIT Uno32 firmware, 921600 8N1",
    "LS7366R decoder 1 configured: x4 quadrature, 32-bit counter",
    "LS7366R decoder 2 configured: x4 quadrature, 32-bit counter",
    "AD5752 DAC configured: +-10 V, both channels powered up at 0 V",
    "Ready: send d, i or c",
)


@dataclass(frozen=True)
class Fault:
    """A fault injected at device tick ``tick``; ``arg`` as the kind reads it."""

    kind: str
    tick: int
    arg: float | None = None

    @classmethod
    def parse(cls, spec: str) -> Fault:
        """``kind@tick`` or ``kind@tick:arg``, e.g. ``stall@300:0.5``."""
        try:
            kind, rest = spec.split("@", 1)
            tick, _, arg = rest.partition(":")
            fault = cls(kind, int(tick), float(arg) if arg else _DEFAULT_ARG.get(kind))
        except ValueError:
            raise InputError(
                f"--fault {spec!r}: expected KIND@TICK[:ARG], e.g. stall@300:0.5"
            ) from None
        if kind not in FAULT_KINDS or fault.tick < 0:
            raise InputError(
                f"--fault {spec!r}: kind must be one of {', '.join(FAULT_KINDS)} and the "
                "tick a non-negative integer"
            )
        if fault.arg is not None and not 0 < fault.arg < math.inf:
            raise InputError(
                f"--fault {spec!r}: ARG must be a finite number > 0 (garbage: bytes, stall: s)"
            )
        return fault


class _Gone(Exception):
    """The emulator was stopped or its cable pulled."""


class _Reset(Exception):
    """The device resets (port reopened, or a reset fault)."""


class PseudoTerminal:
    """The device end of a pseudo-terminal pair; ``port`` is the path the host opens.

    The master runs in packet mode, so that the host's input flush on opening the port
    (pyserial does one in ``open``) is seen here: ``opened`` counts them.
    """

    def __init__(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        os.close(slave)
        fcntl.ioctl(master, termios.TIOCPKT, struct.pack("i", 1))
        os.set_blocking(master, False)
        self.fd = master
        self.opened = 0

    def read(self, timeout_s: float) -> bytes:
        """Bytes from the host within ``timeout_s`` (b'' if none or if no host is there)."""
        if self.fd < 0:
            raise _Gone
        ready, _, _ = select.select([self.fd], [], [], max(0.0, timeout_s))
        if not ready:
            return b""
        try:
            packet = os.read(self.fd, 4096)
        except OSError as exc:
            if exc.errno not in (errno.EIO, errno.EAGAIN):
                raise
            time.sleep(min(max(timeout_s, 0.0), 0.002))  # no host has the port open
            return b""
        if packet[:1] == b"\x00":
            return packet[1:]
        if packet and packet[0] & _TIOCPKT_FLUSHREAD:
            self.opened += 1
        return b""

    def write(self, data: bytes) -> None:
        """Send to the host; bytes nobody reads are lost, as on a UART."""
        if self.fd < 0:
            return
        view = memoryview(data)
        deadline = time.monotonic() + 0.05
        while view and time.monotonic() < deadline:
            try:
                view = view[os.write(self.fd, view) :]
            except OSError as exc:
                if exc.errno != errno.EAGAIN:
                    return
                select.select([], [self.fd], [], 0.005)

    def close(self) -> None:
        """Close the device end: the host's reads and writes fail from now on."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class Emulator:
    """What both emulators share: the simulated rig, the pty, faults and the device log.

    Parameters
    ----------
    protocol : rig, vessel, loop rate, safety limits and (unless ``seed``) the seed.
    seed : overrides the protocol's seed.
    faults : faults to inject.
    realtime : tick on a timer at the loop rate instead of in lockstep with the host.
    lockstep_timeout_s : in lockstep, how long a tick waits for its input at most.
    log_path : also write the device log here, one JSON object a line.
    realtime_priority : serve under SCHED_FIFO at this priority, closer to a firmware's
        timer interrupt (``elps.acquisition.hardware.scheduling``); None keeps the normal class.
    """

    kind = "device"

    def __init__(
        self,
        protocol: Protocol,
        *,
        seed: int | None = None,
        faults: Sequence[Fault] = (),
        realtime: bool = False,
        lockstep_timeout_s: float = 0.5,
        log_path: str | Path | None = None,
        realtime_priority: int | None = None,
    ) -> None:
        self.protocol = protocol
        self.seed = protocol.seed if seed is None else seed
        self.tick_s = 1.0 / protocol.loop_rate_hz
        self.realtime = realtime
        self.lockstep_timeout_s = lockstep_timeout_s
        self.realtime_priority = realtime_priority
        self.faults = list(faults)
        self.log: list[dict[str, Any]] = []
        self._log_file = open(log_path, "a", buffering=1) if log_path else None  # noqa: SIM115
        self.pty = PseudoTerminal()
        self.sim = SimBackend(
            protocol.rig,
            protocol.vessel,
            CameraConfig(enabled=False),
            protocol.loop_rate_hz,
            self.seed,
        )
        self._reading: RigReading | None = None
        self._res_mm = protocol.rig.encoder_resolution_um * 1e-3
        self._offset_mm = (0.0, 0.0)
        self._applied = (np.zeros(2), False)
        self._pressure_fault = False
        self._stop = threading.Event()
        self._rng = np.random.default_rng(self.seed)
        self._t0 = time.monotonic()

    @property
    def port(self) -> str:
        """The pseudo-terminal the host opens."""
        return self.pty.port

    def start(self) -> threading.Thread:
        """Serve in a daemon thread."""
        thread = threading.Thread(target=self.serve, name=f"{self.kind}-emulator", daemon=True)
        thread.start()
        return thread

    def serve(self) -> None:
        """Answer as the device until ``stop`` (or a disconnect fault).

        Objects allocated so far are frozen out of the cyclic garbage collector
        (``gc.freeze``): its full passes over them stalled the tick by up to 0.2 s.
        """
        gc.freeze()
        scheduling = None
        if self.realtime_priority is not None:
            scheduling = realtime_scheduling(self.realtime_priority)
        try:
            self._serve()
        except _Gone:
            pass
        finally:
            if scheduling is not None:
                restore_scheduling(scheduling)
            self.pty.close()
            if self._log_file is not None:
                self._log_file.close()

    def stop(self) -> None:
        """Make ``serve`` return."""
        self._stop.set()

    def _serve(self) -> None:
        raise NotImplementedError

    def record(self, tick: int, kind: str, message: str, **fields: Any) -> None:
        """Add a device-side event (tick, kind, message, wall time since start)."""
        rec = {"t_s": round(time.monotonic() - self._t0, 6), "tick": tick, "kind": kind}
        rec.update(message=message, **fields)
        self.log.append(rec)
        log.info("%s emulator, tick %d: %s: %s", self.kind, tick, kind, message)
        if self._log_file is not None:
            self._log_file.write(json.dumps(rec) + "\n")

    # -- rig -------------------------------------------------------------------------------
    def _sample(self) -> RigReading:
        """The rig's reading at the current tick (taken once per tick)."""
        if self._reading is None:
            self._reading = self.sim.open()
        reading = self._reading
        if self._pressure_fault:
            p1 = float(hsc_pressure(HSC_COUNTS, self.protocol.rig.sensor_range_psi))
            reading = reading._replace(p1_counts=HSC_COUNTS, p1_cmH2O=p1)
        return reading

    def _advance(self) -> None:
        """Step the rig one tick under the applied outputs."""
        drive, valve = self._applied
        self._reading = self.sim.step(drive, valve)

    def _positions_mm(self, reading: RigReading) -> tuple[float, float]:
        """Stage positions (mm) since the counters were last zeroed."""
        return reading.x1_mm - self._offset_mm[0], reading.x2_mm - self._offset_mm[1]

    def _counts(self, reading: RigReading) -> tuple[int, int]:
        x1, x2 = self._positions_mm(reading)
        return round(x1 / self._res_mm), round(x2 / self._res_mm)

    def _zero_counters(self) -> None:
        reading = self._sample()
        self._offset_mm = (reading.x1_mm, reading.x2_mm)

    def _safe(self, tick: int, why: str) -> None:
        """0 V on both drives and the valve released, recorded with the tick."""
        was = self._applied
        self._applied = (np.zeros(2), False)
        self.record(
            tick, "safe", f"0 V, valve released ({why})", before_V=was[0].tolist(), valve=was[1]
        )

    def _take_fault(self, tick: int) -> Fault | None:
        for fault in self.faults:
            if fault.tick == tick:
                self.faults.remove(fault)
                self.record(tick, "fault", f"injected {fault.kind}", arg=fault.arg)
                if fault.kind == "interlock":
                    self._pressure_fault = True
                return fault
        return None

    def _damage(self, fault: Fault | None, data: bytes, corrupt_at: int) -> bytes:
        """This tick's output as a garbage, corrupt or truncate fault leaves it."""
        if fault is None:
            return data
        if fault.kind == "garbage":
            noise = self._rng.integers(1, 256, int(fault.arg), dtype=np.uint8).tobytes()
            return noise.replace(b"\n", b"#") + data
        if fault.kind == "corrupt":
            out = bytearray(data)
            out[corrupt_at] ^= 0x40
            return bytes(out)
        if fault.kind == "truncate":
            return data[: len(data) // 2]
        return data


class LinkEmulator(Emulator):
    """The thin link firmware (docs/link_protocol.md) on a pseudo-terminal.

    ``watchdog_ticks`` (the protocol's 2 by default; reported in HELLO_ACK) can be raised for
    timing studies, so that a run on a busy machine goes on through missed deadlines and
    counts them instead of ending at the first two in a row (``benchmarks/bench_link.py``).
    """

    kind = "link"

    def __init__(
        self, protocol: Protocol, *, watchdog_ticks: int = WATCHDOG_TICKS, **kwargs: Any
    ) -> None:
        if not 1 <= watchdog_ticks <= 255:
            raise InputError(f"watchdog_ticks: expected 1..255 (a u8), got {watchdog_ticks}")
        super().__init__(protocol, **kwargs)
        self.watchdog_ticks = watchdog_ticks
        self._reader = FrameReader()
        self._running = False
        self._seq = 0
        self._cmd: Command | None = None
        self._armed = False
        self._misses = 0
        self._latched = 0
        self._overrun = 0
        self._bad_frame = False
        self._t_start = 0.0
        self._t_origin = 0.0
        self._rig_ticks = 0

    def _serve(self) -> None:
        self._boot(RESET_POWER_ON)
        while not self._stop.is_set():
            if self._running:
                self._tick()
            else:
                self._receive(time.monotonic() + 0.05)

    def _boot(self, cause: int) -> None:
        self._running = False
        self._applied = (np.zeros(2), False)
        self._reader = FrameReader()
        self.pty.write(Boot(*PROTOCOL_VERSION, cause).frame())

    def _receive(self, deadline: float, until_command: int | None = None) -> None:
        """Handle messages until ``deadline`` (or until the command answering sample
        ``until_command`` has arrived)."""
        while not self._stop.is_set():
            data = self.pty.read(deadline - time.monotonic())
            for frame in self._reader.feed(data):
                try:
                    self._handle(parse_message(decode_frame(frame)))
                except FrameError as exc:
                    self._bad_frame = True
                    self.record(self._seq, "bad_frame", str(exc))
            if not self._running:
                if until_command is not None:
                    return
            elif until_command is not None and self._cmd is not None:
                if self._cmd.seq >= until_command:
                    return
            if time.monotonic() >= deadline:
                return
        raise _Gone

    def _handle(self, msg: object) -> None:
        rig = self.protocol.rig
        if isinstance(msg, Hello):
            if self._running:
                self._running = False
                self._safe(self._seq, "HELLO during a run")
            # answer in the host's minor version: a 1.0 host gets the 1.0 layout, no flags
            minor = min(msg.version_minor, PROTOCOL_VERSION[1])
            self.pty.write(
                HelloAck(
                    PROTOCOL_VERSION[0],
                    minor,
                    round(self.protocol.loop_rate_hz * 1000),
                    round(rig.encoder_resolution_um * 1000),
                    round(rig.sensor_range_psi * 1000),
                    rig.dac_bits,
                    round(rig.dac_range_V * 1000),
                    self.watchdog_ticks,
                    FIRMWARE_ID,
                    0 if self.realtime or minor == 0 else HELLO_FLAG_LOCKSTEP,
                ).frame()
            )
        elif isinstance(msg, Start):
            self._zero_counters()
            self._running, self._seq, self._cmd, self._misses = True, 0, None, 0
            self._armed, self._latched, self._overrun, self._bad_frame = False, 0, 0, False
            self._t_start = time.monotonic()
            self.record(0, "start", "START: counters zeroed, ticking")
        elif isinstance(msg, Stop):
            if self._running:
                self._safe(self._seq, "STOP")
            self._running = False
            self.pty.write(Stopped(max(self._seq - 1, 0)).frame())
        elif isinstance(msg, Command):
            if self._running:
                self._cmd = msg
                self._armed = True
        else:
            self._bad_frame = True
            self.record(self._seq, "bad_frame", f"unexpected {type(msg).__name__}")

    def _tick(self) -> None:
        k = self._seq
        if k == 0:
            self._t_start = self._t_origin = time.monotonic()
            self._rig_ticks = 0
        else:
            if self.realtime:
                self._receive(self._t_start + k * self.tick_s)
            else:
                self._receive(time.monotonic() + self.lockstep_timeout_s, until_command=k - 1)
            if not self._running:
                return
        fault = self._take_fault(k)
        if fault is not None and fault.kind in ("stall", "reset", "disconnect"):
            self._fault_before_tick(fault, k)
            if not self._running:
                return
        if self.realtime:
            self._run_on()
        status = self._latched | self._overrun
        self._overrun = 0
        if k > 0:
            status |= self._take_command(k)
        if self._bad_frame:
            status |= STATUS_BAD_FRAME
            self._bad_frame = False
        reading = self._sample()
        if not self._latched & STATUS_INTERLOCK and check_interlocks(
            (reading.x1_mm, reading.x2_mm),
            (reading.p1_cmH2O, reading.p2_cmH2O),
            self.protocol.safety,
        ):
            self._latched |= STATUS_INTERLOCK
            status |= STATUS_INTERLOCK
            self._safe(k, "device interlock")
        enc1, enc2 = self._counts(reading)
        t_us = round(reading.device_time_s * 1e6) % 2**32
        sample = Sample(
            k, t_us, enc1, enc2, reading.p1_counts, reading.p2_counts, int(self._applied[1]), status
        )
        frame = sample.frame()
        data = self._damage(fault, frame, len(frame) // 2)
        if fault is not None and fault.kind == "truncate":
            data += b"\x00"
        self.pty.write(data)
        if self.realtime:
            self._keep_time(k)
        self._advance()
        self._rig_ticks += 1
        self._seq = k + 1

    def _run_on(self) -> None:
        """Real time: the rig does not stop while the firmware is late (an overrun, a stall).
        Before a tick samples it, the rig runs on under the outputs still applied until its
        time is the wall-clock time since START, to the tick, so that the device clock (the
        rig's) keeps with the host's, as a free-running microsecond timer would."""
        due_ticks = round((time.monotonic() - self._t_origin) / self.tick_s)
        for _ in range(due_ticks - self._rig_ticks):
            self._advance()
            self._rig_ticks += 1

    def _keep_time(self, k: int) -> None:
        """After sample ``k`` went out: if it was more than half a tick late, restart the
        timer one period from now and flag OVERRUN in the next sample."""
        due_s, sent_s = self._t_start + k * self.tick_s, time.monotonic()
        next_due_s, overrun = next_tick_due_s(due_s, sent_s, self.tick_s)
        if overrun:
            self._t_start = next_due_s - (k + 1) * self.tick_s
            self._overrun = STATUS_OVERRUN
            self.record(k, "overrun", f"sample {k} went out {(sent_s - due_s) * 1e3:.1f} ms late")

    def _take_command(self, k: int) -> int:
        """Apply the newest command for tick ``k``; the status bits it leaves. Before the
        first command since START the watchdog is not armed: 0 V stay applied, nothing is
        missed."""
        status = 0
        cmd, self._cmd = self._cmd, None
        if cmd is None:
            if not self._armed:
                return 0
            self._misses += 1
            status |= STATUS_CMD_MISSED
            if self._misses >= self.watchdog_ticks and not self._latched & STATUS_WATCHDOG:
                self._latched |= STATUS_WATCHDOG
                self._safe(k, f"watchdog: no command for {self._misses} ticks")
            return status | (self._latched & STATUS_WATCHDOG)
        self._misses = 0
        if cmd.seq != k - 1:
            status |= STATUS_CMD_MISSED
        if not self._latched & (STATUS_WATCHDOG | STATUS_INTERLOCK):
            scale = self.protocol.rig.dac_range_V / 2 ** (self.protocol.rig.dac_bits - 1)
            self._applied = (np.array([cmd.dac1, cmd.dac2]) * scale, bool(cmd.valve))
        return status

    def _fault_before_tick(self, fault: Fault, k: int) -> None:
        if fault.kind == "stall":
            time.sleep(fault.arg)
            self._t_start += fault.arg
            self._receive(time.monotonic())  # input that came during the stall, STOP first
        elif fault.kind == "reset":
            self._safe(k, "device reset")
            self._boot(RESET_OTHER)
        elif fault.kind == "disconnect":
            self.pty.close()
            self.record(k, "disconnect", "cable pulled; ticking on without a host")
            for j in range(k, k + self.watchdog_ticks + 1):
                self._take_command(j)
                time.sleep(self.tick_s)
                self._advance()
            raise _Gone


class Uno32Emulator(Emulator):
    """The original chipKIT firmware (modes d, i, c) on a pseudo-terminal.

    ``gains`` are the matrices compiled into the board (a parsed C header); by default the
    protocol's controller is designed for the ``uno32`` backend as ``elps-acquire`` would
    design it and passed through the C header, so that the board runs the header's float32
    numbers. The board computes in ``board_dtype``: float32 like the PIC32's ``float`` by
    default; float64 takes single-precision rounding out of comparisons with the simulator.

    Parameters (besides ``Emulator``'s)
    -----------------------------------
    gains : the board's matrices.
    boot_s : wall time from a reset to the status lines.
    start_delay_s : the board's wait between zeroing the counters and its first tick (3 s).
    board_dtype : np.float32 (the PIC32) or np.float64.
    """

    kind = "uno32"

    def __init__(
        self,
        protocol: Protocol,
        *,
        gains: FirmwareGains | None = None,
        boot_s: float = 0.05,
        start_delay_s: float = 3.0,
        board_dtype: type[np.floating] = np.float32,
        **kwargs: Any,
    ) -> None:
        super().__init__(protocol, **kwargs)
        self.board_dtype = board_dtype
        if gains is None:
            gains = parse_header(format_header(board_gains(protocol)))
        self.gains = gains
        self.boot_s = boot_s
        self.start_delay_s = start_delay_s
        self._buffer = bytearray()
        self._opened_seen = 0
        self._tick_k = 0

    # -- serial ----------------------------------------------------------------------------
    def _poll(self, timeout_s: float) -> None:
        data = self.pty.read(timeout_s)
        if self.pty.opened != self._opened_seen:
            self._opened_seen = self.pty.opened
            raise _Reset
        self._buffer += data
        if self._stop.is_set():
            raise _Gone

    def _read(self, n: int) -> bytes:
        """Block until ``n`` bytes have come (a reset or a stop interrupts)."""
        while len(self._buffer) < n:
            self._poll(0.05)
        out = bytes(self._buffer[:n])
        del self._buffer[:n]
        return out

    def _wait(self, duration_s: float) -> None:
        """Let wall time pass, still watching for a reset."""
        end = time.monotonic() + duration_s
        while (left := end - time.monotonic()) > 0:
            self._poll(min(left, 0.05))

    def _print(self, line: str, fault: Fault | None = None) -> None:
        data = (line + "\r\n").encode("ascii")
        separator = data.index(b" ") if b" " in data else 0
        self.pty.write(self._damage(fault, data, separator))

    # -- firmware --------------------------------------------------------------------------
    def _serve(self) -> None:
        while True:
            try:
                self._boot()
                self._run_mode()
                while True:  # halted after Done! or an interlock, until the next reset
                    self._poll(0.05)
            except _Reset:
                self._safe(self._tick_k, "board reset")
                self._buffer.clear()

    def _boot(self) -> None:
        self._wait(self.boot_s)
        *status, ready = BOOT_LINES
        for line in status:
            self._print(line)
        self._print(PACING_LINE + ("realtime" if self.realtime else "lockstep"))
        self._print(ready)

    def _run_mode(self) -> None:
        mode = self._read(1).decode("ascii", errors="replace")
        if mode not in "dic":
            self._print(f"Unknown mode {mode!r}")
            return
        n_samples = None
        if mode in "ic":
            n_samples = struct.unpack("<I", self._read(4))[0]
            self._print(str(n_samples))
        self.record(0, "mode", f"mode {mode}", n_samples=n_samples)
        if mode == "c":
            self._run_control(n_samples)
        else:
            self._run_open_loop(mode, n_samples)

    def _read_pair(self) -> np.ndarray:
        return np.frombuffer(self._read(8), dtype="<f4").astype(self.board_dtype)

    def _tick_start(self, k: int, t_start: float) -> Fault | None:
        """Wait for tick ``k`` (the timer, when real-time) and apply faults before it."""
        self._tick_k = k
        if self.realtime:
            self._wait(t_start + k * self.tick_s - time.monotonic())
        fault = self._take_fault(k)
        if fault is None:
            return None
        if fault.kind == "stall":
            self._wait(fault.arg)
        elif fault.kind == "reset":
            raise _Reset
        elif fault.kind == "disconnect":
            self._safe(k, "USB cable pulled: the board powers down")
            self.pty.close()
            raise _Gone
        return fault

    def _interlock(self, k: int, reading: RigReading) -> bool:
        trip = check_interlocks(
            (reading.x1_mm, reading.x2_mm),
            (reading.p1_cmH2O, reading.p2_cmH2O),
            self.protocol.safety,
        )
        if trip is None:
            return False
        self._safe(k, trip)
        self._print(trip.split(":")[0] + "!")
        return True

    def _run_open_loop(self, mode: str, n_samples: int | None) -> None:
        """Modes d and i: apply each pair received, print the measurements."""
        limit = self.protocol.rig.dac_range_V
        if mode == "i":
            self._zero_counters()
            self._wait(self.start_delay_s)
        t_start = time.monotonic()
        k = 0
        while mode == "d" or k < n_samples - 1:
            fault = self._tick_start(k, t_start)
            pair = np.clip(self._read_pair(), -limit, limit)
            self._applied = (pair.astype(float), False)
            reading = self._sample()
            if self._interlock(k, reading):
                return
            x1, x2 = self._positions_mm(reading)
            self._print(
                f"{pair[0]:.3f} {pair[1]:.3f}  {x1:.3f} {x2:.3f}  "
                f"{reading.p1_cmH2O:.3f} {reading.p2_cmH2O:.3f}  0",
                fault,
            )
            self._advance()
            k += 1
        self._safe(k, "Done")
        self._print(DONE)

    def _run_control(self, n_samples: int) -> None:
        """Mode c: the paper's MPC and observer on the board, in ``board_dtype``."""
        g = self.gains
        G, H, C, L, Kca, K1 = (
            np.asarray(a, self.board_dtype) for a in (g.G, g.H, g.C, g.L, g.Kca, g.K1)
        )
        limit = self.board_dtype(self.protocol.rig.dac_range_V)
        window = np.array([self._read_pair() for _ in range(g.Hp)])
        reading = self._sample()
        ma = MovingAverage(self.protocol.controller.moving_average_samples, 2)
        ma.fill([reading.p1_cmH2O, reading.p2_cmH2O])
        y0 = np.array(
            [reading.p1_cmH2O - reading.p2_cmH2O, 0.5 * (reading.p1_cmH2O + reading.p2_cmH2O)]
        )
        fixed = np.eye(g.n) - g.G + g.L @ g.C
        x = np.linalg.solve(fixed, g.L @ y0).astype(self.board_dtype)
        valve = ValveLogic(self.protocol.rig.valve_toggle_mm)
        self._zero_counters()
        self._wait(self.start_delay_s)
        t_start = time.monotonic()
        for k in range(n_samples - 1):
            fault = self._tick_start(k, t_start)
            r_now, window = window[0], np.vstack([window[1:], self._read_pair()])
            reading = self._sample()
            p = ma([reading.p1_cmH2O, reading.p2_cmH2O])
            y = np.array([p[0] - p[1], 0.5 * (p[0] + p[1])], dtype=self.board_dtype)
            if self._interlock(k, reading):
                return
            x1, x2 = self._positions_mm(reading)
            valve.update(x1, x2)
            u = K1 @ (window.ravel() - Kca @ x)
            u_out = np.clip(u, -limit, limit)
            self._applied = (valve.drive_voltages(u_out).astype(float), valve.on)
            x = G @ x + H @ u + L @ (y - C @ x)
            self._print(
                f"{r_now[0]:.3f} {r_now[1]:.3f}  {y[0]:.3f} {y[1]:.3f}  "
                f"{u_out[0]:.3f} {u_out[1]:.3f}  {x1:.3f} {x2:.3f}  "
                f"{reading.p1_cmH2O:.3f} {reading.p2_cmH2O:.3f}  {int(valve.on)}",
                fault,
            )
            self._advance()
        self._safe(n_samples - 1, "Done")
        self._print(DONE)


def next_tick_due_s(due_s: float, sent_s: float, tick_s: float) -> tuple[float, bool]:
    """The device's tick timing rule (docs/link_protocol.md, Device rules).

    ``due_s``: when tick k was due; ``sent_s``: when its SAMPLE went out; ``tick_s``: the
    period (all s, one clock). Returns when tick k+1 is due and whether tick k overran: a
    sample more than half a period late moves the next tick to one period after it, so the
    host always has at least half a period to answer.
    """
    if sent_s - due_s > tick_s / 2:
        return sent_s + tick_s, True
    return due_s + tick_s, False


def board_gains(protocol: Protocol) -> FirmwareGains:
    """The matrices ``elps-acquire`` would design for ``protocol`` on the uno32 backend."""
    from elps.acquisition.session import design_controller, resolve_model

    gains, L = design_controller(protocol, resolve_model(protocol, "uno32"))
    return FirmwareGains.from_design(gains, L)


EMULATORS: dict[str, type[Emulator]] = {"uno32": Uno32Emulator, "link": LinkEmulator}
