"""The ``uno32`` backend: the original chipKIT Uno32 firmware, driven as it is.

The firmware's serial protocol (docs: ../shared/reference/uno32_protocol.md, summarised in
docs/link_protocol.md): opening the port resets the board, which prints status lines; one
ASCII byte selects a mode; modes ``i`` and ``c`` take the run length N as a little-endian
uint32 and echo it as a decimal line; then one float32 pair goes to the board per tick and one
CR LF terminated text line comes back per tick; after N - 1 ticks the board sets 0 V, releases
the valve and prints ``Done!``; an interlock prints ``Motor(s) out of range!`` or
``Pressure(s) out of range!`` and halts.

* Mode ``c`` (the published set-up): the MPC runs on the board with the gains compiled into it
  (``control.c_header``). The host only paces the references (Hp + 1 pairs up front,
  one more per line received, the last pair repeated to the end) and logs every line:
  ``run_board_mpc``.
* Modes ``i`` and ``d``: the board applies the voltage pair it receives each tick and prints
  the measurements, so the host can close the loop itself (``Uno32Backend`` under
  ``elps.acquisition.loop.run_protocol``), with a one-tick command delay as on the ``link``
  backend. The board does not switch the valve in these modes.

The original firmware has no stop command. In modes ``i``/``d`` the host's safe state is a
0 V pair (applied at the next tick); in mode ``c`` it is a board reset, done by reopening the
port (opening the port resets the board; the firmware starts with 0 V, valve released).
"""

from __future__ import annotations

import logging
import math
import struct
import time

import numpy as np
import serial
from tqdm import tqdm

from elps.acquisition.backend import Backend, RigReading
from elps.acquisition.hardware.capture import CaptureThread
from elps.acquisition.loop import (
    FLAG_U1_SATURATED,
    FLAG_U2_SATURATED,
    FLAG_VALVE_TOGGLED,
    Interlock,
    RunOutcome,
)
from elps.acquisition.protocol import References
from elps.acquisition.sensors import hsc_counts
from elps.errors import InputError, RigFault
from elps.rundir import RunWriter

log = logging.getLogger(__name__)

BAUD = 921600
MODES = ("c", "i", "d")
DONE = "Done!"
INTERLOCK_LINES = ("Motor(s) out of range!", "Pressure(s) out of range!")
_BOARD_RESET = "board reset by reopening the port: 0 V on both drives, valve released"
PACING_LINE = "Pacing: "
"""Start of the status line by which ``elps-emulate uno32`` says how it ticks: ``Pacing:
lockstep`` (as soon as the host's pair has come) or ``Pacing: realtime``. The board prints
none: it ticks on its timer."""
FIELDS = {"c": 11, "i": 7, "d": 7}
"""Numbers per data line: mode c ``r1 r2  y1 y2  u1 u2  x1 x2  p1 p2  switched``, modes i
and d ``u1 u2  x1 x2  p1 p2  0``."""


def pack_pairs(pairs: np.ndarray) -> bytes:
    """(k, 2) numbers as k little-endian float32 pairs."""
    return np.ascontiguousarray(pairs, dtype="<f4").tobytes()


def status_pacing(lines: list[str]) -> str:
    """The board's pacing (``elps.rundir.PACINGS``) from its status lines: ``lockstep`` when
    one says ``Pacing: lockstep`` (the emulator), else ``realtime`` (the firmware's timer)."""
    said = [line[len(PACING_LINE) :].strip() for line in lines if line.startswith(PACING_LINE)]
    return "lockstep" if "lockstep" in said else "realtime"


def parse_line(line: str, mode: str) -> tuple[str, np.ndarray | None]:
    """Classify one line of the board: ('data', values), ('done', None), ('interlock', None)
    or ('other', None). A data line holds exactly ``FIELDS[mode]`` numbers, the last 0 or 1."""
    text = line.strip()
    if text == DONE:
        return "done", None
    if text in INTERLOCK_LINES:
        return "interlock", None
    parts = text.split()
    if len(parts) != FIELDS[mode]:
        return "other", None
    try:
        values = np.array([float(v) for v in parts])
    except ValueError:
        return "other", None
    if not np.all(np.isfinite(values)) or values[-1] not in (0.0, 1.0):
        return "other", None
    return "data", values


class Uno32Port:
    """The serial conversation with the board (pyserial).

    Parameters
    ----------
    port : serial device, e.g. /dev/ttyUSB0 or the pseudo-terminal of ``elps-emulate uno32``.
    baud : 921600 for the published firmware.
    reset_wait_s : wait after opening the port (the board resets); the original host waited 7 s.
    timeout_s : longest wait for a line during a run.
    start_timeout_s : longest wait for the length echo and for the first line of a run (the
        board estimates its state and waits 3 s before its first tick).
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = BAUD,
        reset_wait_s: float = 7.0,
        timeout_s: float = 0.2,
        start_timeout_s: float = 10.0,
    ) -> None:
        self.port = port
        self.baud = baud
        self.reset_wait_s = reset_wait_s
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self._serial: serial.Serial | None = None
        self._buffer = bytearray()
        self._t0 = time.monotonic()
        self.t_line_s = 0.0
        self.pacing: str | None = None

    def open(self) -> list[str]:
        """Open the port (resetting the board), wait ``reset_wait_s`` and return the status
        lines the board printed meanwhile; ``pacing`` is then what they say
        (``status_pacing``)."""
        self._t0 = time.monotonic()
        self._open_serial()
        time.sleep(self.reset_wait_s)
        self._receive(0.0)
        lines = []
        while b"\n" in self._buffer:
            line = self._take_line()
            if line.strip():
                lines.append(line.strip())
                log.info("board: %s", line.strip())
        self.pacing = status_pacing(lines)
        return lines

    def _receive(self, timeout_s: float) -> None:
        """Append what arrives within ``timeout_s`` (at least one byte, unless none came)."""
        try:
            self._serial.timeout = max(0.0, timeout_s)
            self._buffer += self._serial.read(max(1, self._serial.in_waiting))
        except (serial.SerialException, OSError) as exc:
            raise RigFault(f"link lost: {exc}") from None

    def _take_line(self) -> str:
        end = self._buffer.index(b"\n") + 1
        raw = bytes(self._buffer[:end])
        del self._buffer[:end]
        return raw.decode("ascii", errors="replace").rstrip("\r\n")

    def _open_serial(self) -> None:
        self._buffer.clear()
        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=self.timeout_s)
        except (serial.SerialException, OSError) as exc:
            raise RigFault(f"cannot open {self.port}: {exc}") from None

    def host_time_s(self) -> float:
        """Host time (s since ``open``) of the last line received."""
        return self.t_line_s

    def host_clock_s(self) -> float:
        """Host time now, on the clock of ``host_time_s`` (for the camera's frames)."""
        return time.monotonic() - self._t0

    def write(self, data: bytes) -> None:
        """Send bytes; a lost link is a RigFault."""
        try:
            self._serial.write(data)
        except (serial.SerialException, OSError) as exc:
            raise RigFault(f"link lost while sending to the board: {exc}") from None

    def select(self, mode: str, n_samples: int | None = None) -> None:
        """Send the mode byte, and for modes i and c the length N (uint32) with its echo check."""
        if mode not in MODES:
            raise InputError(f"uno32 mode: expected one of {', '.join(MODES)}, got {mode!r}")
        self.write(mode.encode("ascii"))
        if mode == "d":
            return
        if n_samples is None or not 0 < n_samples < 2**32:
            raise InputError(f"n_samples: expected 1..2^32-1 for mode {mode}, got {n_samples!r}")
        self.write(struct.pack("<I", n_samples))
        echo = self.read_line(self.start_timeout_s)
        if echo.strip() != str(n_samples):
            raise RigFault(
                f"length handshake failed: sent N = {n_samples}, the board echoed {echo!r}"
            )

    def send_pairs(self, pairs: np.ndarray) -> None:
        """Send (k, 2) float32 pairs."""
        self.write(pack_pairs(pairs))

    def read_line(self, timeout_s: float | None = None) -> str:
        """The next line (CR LF stripped); a timeout, a line cut short or a lost link is a
        RigFault."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buffer and (left := deadline - time.monotonic()) > 0:
            self._receive(left)
        self.t_line_s = time.monotonic() - self._t0
        if b"\n" in self._buffer:
            return self._take_line()
        if self._buffer:
            raise RigFault(f"line cut short (no CR LF within the timeout): {bytes(self._buffer)!r}")
        raise RigFault(f"no line from the board for {timeout_s * 1e3:.0f} ms")

    def reset(self) -> None:
        """Reset the board by reopening the port (0 V, valve released). Never raises."""
        try:
            if self._serial is not None:
                self._serial.close()
            self._open_serial()
        except (RigFault, serial.SerialException, OSError) as exc:
            log.warning("board reset failed: %s", exc)

    def close(self) -> None:
        """Close the port."""
        if self._serial is not None:
            self._serial.close()
            self._serial = None


class Uno32Backend(Backend):
    """Host-side control through the firmware's open-loop modes ``i`` (default) or ``d``.

    Each ``step`` sends one voltage pair, which the board applies at its next tick, and
    returns the line of that tick; run it with ``run_protocol(..., command_delay_ticks=1)``
    and a ``DelayCompensatedMPC``. Mode ``i`` asks for N = n_ticks + 2 samples, so that every
    step of the loop gets a line and the board ends with ``Done!`` right after the last one.
    """

    name = "uno32"
    command_delay_ticks = 1

    def __init__(self, board: Uno32Port, n_ticks: int, loop_rate_hz: float, mode: str = "i"):
        if mode not in ("i", "d"):
            raise InputError(f"uno32 mode for host control: expected 'i' or 'd', got {mode!r}")
        self.board = board
        self.mode = mode
        self.n_ticks = n_ticks
        self.tick_s = 1.0 / loop_rate_hz
        self._k = 0
        self._halted = False
        self._events: list[tuple[float, str, str, dict]] = []

    def open(self) -> RigReading:
        """Reset the board, select the mode, send the first (0 V) pair, return line 0."""
        for line in self.board.open():
            self._events.append((self.board.host_time_s(), "device", line, {}))
        self.board.select(self.mode, self.n_ticks + 2 if self.mode == "i" else None)
        self.board.send_pairs(np.zeros((1, 2)))
        return self._reading(self.board.start_timeout_s)

    def _reading(self, timeout_s: float | None = None) -> RigReading:
        line = self.board.read_line(timeout_s)
        kind, values = parse_line(line, self.mode)
        if kind == "interlock":
            self._halted = True
            raise Interlock(f"{line} (reported by the board at tick {self._k})")
        if kind == "done":
            self._halted = True
            raise RigFault(f"the board ended the run early, at tick {self._k}")
        if kind != "data":
            raise RigFault(f"unexpected line from the board at tick {self._k}: {line!r}")
        _, _, x1, x2, p1, p2, _ = values.tolist()
        counts = hsc_counts(np.array([p1, p2]))
        reading = RigReading(
            self._k * self.tick_s, x1, x2, p1, p2, int(counts[0]), int(counts[1]), False
        )
        self._k += 1
        return reading

    @property
    def pacing(self) -> str | None:
        """The board's pacing, once it is open (``Uno32Port.pacing``)."""
        return self.board.pacing

    def step(self, drive_V: np.ndarray, valve_on: bool) -> RigReading:
        """Send the drive pair (V) and return the board's next line."""
        if valve_on:
            raise RigFault(f"mode {self.mode} of the firmware cannot switch the valve")
        self.board.send_pairs(np.asarray(drive_V, float)[None, :])
        return self._reading()

    def host_time_s(self) -> float:
        """Host time of the last line (s since the port was opened)."""
        return self.board.host_time_s()

    def safe_state(self) -> None:
        """A 0 V pair, applied at the board's next tick. Never raises."""
        if self._halted:
            return
        try:
            self.board.send_pairs(np.zeros((1, 2)))
        except RigFault as exc:
            log.warning("0 V pair not sent: %s", exc)

    def close(self) -> None:
        """Mode i: read the board's ``Done!`` (bounded wait); then close the port."""
        if self.mode == "i" and not self._halted:
            try:
                line = self.board.read_line()
                if parse_line(line, self.mode)[0] == "done":
                    self._events.append((self.board.host_time_s(), "device", line, {}))
            except RigFault as exc:
                log.info("no Done! from the board: %s", exc)
        self.board.close()

    def take_events(self) -> list[tuple[float, str, str, dict]]:
        """Board status lines since the last call: (host time s, kind, message, fields)."""
        out, self._events = self._events, []
        return out


def run_board_mpc(
    refs: References,
    board: Uno32Port,
    writer: RunWriter,
    *,
    Hp: int,
    u_limit_V: float = 10.0,
    progress: bool = True,
    capture: CaptureThread | None = None,
) -> RunOutcome:
    """Run the references with the MPC on the board (mode ``c``) and log every line.

    Sends N = n_ticks + 1 (the board runs N - 1 ticks), then the reference pairs
    [dP_ref, Pavg_ref] for steps 0..Hp up front (the board takes the first Hp as its initial
    window), and after line k the pair for step k + Hp + 1 (the last one repeated). Each line
    becomes a control record: references, filtered outputs, u, x, p and the valve as the board
    printed them (%.3f), host arrival time, device time k / loop rate (the board's timer),
    and no observer estimate (NaN; the board does not print it). ``capture`` (the camera) starts
    once the board has reset and stops when the run ends.
    """
    n_ticks = len(refs.t_s)
    tick_s = float(refs.t_s[1] - refs.t_s[0]) if n_ticks > 1 else 1.0
    ref_pad = np.vstack(
        [np.column_stack([refs.dP, refs.Pavg]), np.tile([refs.dP[-1], refs.Pavg[-1]], (Hp + 1, 1))]
    )
    events = writer.events
    status, reason = "completed", None
    safe = None  # how the rig got to its safe state, once it is there
    k, valve, stage = 0, 0.0, -1
    wall0 = time.monotonic()
    bar = tqdm(total=n_ticks, unit="tick", disable=not progress, desc="acquire (uno32 c)")
    board_set_0V = "the board set 0 V on both drives and released the valve"
    try:
        for line in board.open():
            events.write(board.host_time_s(), 0, "device", line)
        writer.update_metadata(pacing=board.pacing)
        if capture is not None:
            capture.start()
        board.select("c", n_ticks + 1)
        board.send_pairs(ref_pad[: Hp + 1])
        while True:
            line = board.read_line(board.start_timeout_s if k == 0 else None)
            kind, v = parse_line(line, "c")
            if kind == "done":
                safe = board_set_0V
                events.write(board.host_time_s(), k, "device", line)
                if k < n_ticks:
                    status, reason = "aborted", f"the board ended after {k} of {n_ticks} ticks"
                break
            if kind == "interlock":
                safe = board_set_0V
                raise Interlock(f"{line} (reported by the board after tick {k - 1})")
            if kind != "data" or k >= n_ticks:
                raise RigFault(f"unexpected line from the board at tick {k}: {line!r}")
            if k + 1 < n_ticks:
                board.send_pairs(ref_pad[k + Hp + 1][None, :])
            t_host = board.host_time_s()
            if refs.stage_index[k] != stage:
                stage = int(refs.stage_index[k])
                events.write(
                    t_host, k, "stage", f"stage {stage}: {refs.stage_names[stage]}", stage=stage
                )
            flags = FLAG_U1_SATURATED * (abs(v[4]) >= u_limit_V)
            flags |= FLAG_U2_SATURATED * (abs(v[5]) >= u_limit_V)
            if v[10] != valve:
                valve = v[10]
                flags |= FLAG_VALVE_TOGGLED
                events.write(
                    t_host,
                    k,
                    "valve",
                    "valve on" if valve else "valve off",
                    valve=int(valve),
                    x1_mm=v[6],
                    x2_mm=v[7],
                )
            writer.control.append(
                (t_host, k * tick_s, k, stage, *v[0:4], math.nan, math.nan, *v[4:10], valve, flags)
            )
            for t_event, message, fields in capture.take_events() if capture else ():
                events.write(t_event, k, "camera", message, **fields)  # live, not at the end
            k += 1
            bar.update(1)
    except Interlock as exc:
        status, reason = "aborted", f"interlock: {exc}"
        events.write(board.host_time_s(), k, "interlock", str(exc))
        log.error("run aborted at tick %d: %s", k, exc)
    except (RigFault, KeyboardInterrupt) as exc:
        board.reset()
        safe = _BOARD_RESET
        status = "aborted"
        reason = (
            "interrupted (SIGINT/SIGTERM)"
            if isinstance(exc, KeyboardInterrupt)
            else f"fault: {exc}"
        )
        events.write(board.host_time_s(), k, "fault", reason)
        log.error("run aborted at tick %d: %s", k, reason)
    except Exception as exc:
        board.reset()
        safe = _BOARD_RESET
        status, reason = "aborted", f"error: {type(exc).__name__}: {exc}"
        events.write(board.host_time_s(), k, "fault", reason)
        raise
    finally:
        if safe is None:
            board.reset()
            safe = _BOARD_RESET
        board.close()
        bar.close()
        frames = dropped = 0
        if capture is not None:
            capture.stop()
            for t_event, message, fields in capture.take_events():
                events.write(t_event, k, "camera", message, **fields)
            frames, dropped = capture.recorder.stored, capture.recorder.dropped_frames
        events.write(board.host_time_s(), k, "safe_state", safe)
        outcome = RunOutcome(status, reason, k, frames, dropped, time.monotonic() - wall0)
        writer.finish(
            status,
            reason,
            ticks=k,
            frames=frames,
            dropped_frames=dropped,
            wall_s=round(outcome.wall_s, 3),
        )
    return outcome
