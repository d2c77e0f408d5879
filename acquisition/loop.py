"""The control loop, written once for every host-controlled backend.

Each tick, in the firmware's order: read the rig, filter p1 and p2 (7-sample moving average),
check the interlocks, apply the valve rule, compute u = K1 (Yd - Kca x~) from the next Hp
references, swap u1/u2 on the drives while the valve is on, log the tick, then let the rig
advance one tick under those voltages. Any stop (interlock, interrupt, error) puts the rig in
its safe state (0 V, valve released) first and then records why.

With a live feed (``elps.live``), every tick, event and frame is also published, and the
operator's commands are polled once per tick, before the tick: mark, hold / resume, next,
abort (docs/live_feed.md). The loop then runs by a reference index (``ProtocolClock``) apart
from the tick index: a hold stops the reference index while the ticks go on.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from elps.acquisition.backend import Backend
from elps.acquisition.config import SafetyConfig
from elps.acquisition.control.mpc import MovingAverage, MPCController
from elps.acquisition.hardware.capture import (
    FRAME_COLUMNS,
    CaptureThread,
    FrameRecorder,
    SimulatedSource,
)
from elps.acquisition.protocol import References
from elps.acquisition.valve import ValveLogic
from elps.errors import InputError, RigFault
from elps.live import LivePublisher, command_refusal
from elps.rundir import Column, EventLog, RunWriter, TableWriter
from elps.video import VideoWriter

log = logging.getLogger(__name__)

FLAG_U1_SATURATED = 1
FLAG_U2_SATURATED = 2
FLAG_VALVE_TOGGLED = 4
FLAG_INTERLOCK = 8

CONTROL_COLUMNS = (
    Column("t_host_s", "s", "host time the reading arrived, since the run's start"),
    Column("t_device_s", "s", "device clock at the reading"),
    Column("tick", "1", "control tick index"),
    Column("stage", "1", "protocol stage index (metadata lists the names)"),
    Column("dP_ref", "cmH2O", "reference pressure gradient for this tick"),
    Column("Pavg_ref", "cmH2O", "reference mean transmural pressure for this tick"),
    Column("dP", "cmH2O", "measured P1 - P2 after the moving average"),
    Column("Pavg", "cmH2O", "measured (P1 + P2) / 2 after the moving average"),
    Column("dP_hat", "cmH2O", "observer estimate of dP before this tick's update"),
    Column("Pavg_hat", "cmH2O", "observer estimate of Pavg before this tick's update"),
    Column("u1", "V", "controller output for side 1 (drive 2 gets it while the valve is on)"),
    Column("u2", "V", "controller output for side 2 (drive 1 gets it while the valve is on)"),
    Column("x1", "mm", "stage 1 position (encoder)"),
    Column("x2", "mm", "stage 2 position (encoder)"),
    Column("p1", "cmH2O", "pressure sensor 1, unfiltered"),
    Column("p2", "cmH2O", "pressure sensor 2, unfiltered"),
    Column("valve", "1", "1 while the valve is toggled (syringes swapped)"),
    Column("flags", "1", "bits: 1 u1 saturated, 2 u2 saturated, 4 valve toggled, 8 interlock"),
)


CONTROL_NAMES = tuple(c.name for c in CONTROL_COLUMNS)

INTERRUPTED = "interrupted (SIGINT/SIGTERM)"
"""The ``RunOutcome.reason`` of a run stopped by Ctrl-C or SIGTERM."""

OPERATOR_ABORT = "operator abort"
"""The ``RunOutcome.reason`` of a run the operator aborted from the live console."""


@dataclass(frozen=True)
class RunOutcome:
    """How a run ended."""

    status: str
    reason: str | None
    ticks: int
    frames: int
    dropped_frames: int
    wall_s: float

    def require_completed(self, what: str, advice: str) -> None:
        """For a run that had to complete (a preview, an excitation record): KeyboardInterrupt
        if it was interrupted, InputError '<what> was <status> (<reason>); <advice>' if it
        stopped otherwise."""
        if self.reason == INTERRUPTED:
            raise KeyboardInterrupt
        if self.status != "completed":
            raise InputError(f"{what} was {self.status} ({self.reason}); {advice}")


class Interlock(Exception):
    """An interlock tripped; the message says which and by how much."""


class OperatorAbort(Exception):
    """The operator aborted the run; ``fields`` are those of its "operator" event."""

    def __init__(self, fields: dict[str, str]) -> None:
        super().__init__(OPERATOR_ABORT)
        self.fields = fields


class ProtocolClock:
    """The reference index the loop runs by, apart from the tick index.

    ``index`` is the protocol tick whose references the current control tick follows; it
    advances by one per tick unless ``held`` (the references stay at their values and the
    stage stays). ``apply("next")`` jumps to the first tick of the next stage (past the end
    from the last one: the run completes) and ends a hold. ``stage_index``: the stage of
    each protocol tick (``References.stage_index``).
    """

    def __init__(self, stage_index: np.ndarray) -> None:
        self._stage_starts = np.flatnonzero(np.diff(stage_index)) + 1
        self.n_ticks = len(stage_index)
        self.index = 0
        self.held = False

    def advance(self) -> None:
        """After a tick: the next reference, unless held."""
        if not self.held:
            self.index += 1

    def refusal(self, op: str) -> str | None:
        """Why ``op`` cannot apply now (hold while held, resume while not), or None."""
        if op == "hold" and self.held:
            return "already on hold"
        if op == "resume" and not self.held:
            return "not on hold"
        return None

    def apply(self, op: str) -> None:
        """Apply hold, resume or next."""
        if op == "next":
            later = self._stage_starts[self._stage_starts > self.index]
            self.index = int(later[0]) if later.size else self.n_ticks
            self.held = False
        else:
            self.held = op == "hold"


class _LiveEvents:
    """The run's event log, with every event also published on the live feed."""

    def __init__(self, events: EventLog, live: LivePublisher) -> None:
        self._events = events
        self._live = live

    def write(self, t_host_s: float, tick: int, kind: str, message: str, **fields: Any) -> None:
        self._events.write(t_host_s, tick, kind, message, **fields)
        self._live.event(t_host_s, tick, kind, message, **fields)

    def close(self) -> None:
        self._events.close()


def apply_operator_commands(
    live: LivePublisher, clock: ProtocolClock, events: EventLog, t_host_s: float, tick: int
) -> None:
    """Poll the live feed's commands and apply them (``ProtocolClock`` for hold, resume and
    next), each acknowledged with an "operator" event (action, note, client, id); a mark is
    also a "mark" event (note, client, id). A command that ``command_refusal`` or the clock
    refuses is an "operator" event with ``refused`` = the reason and changes nothing. Abort
    raises ``OperatorAbort`` (its event is written once the rig is in its safe state)."""
    for command in live.poll_commands():
        reason = command_refusal(command.op, command.note) or clock.refusal(command.op)
        # what a sender wrote goes to the event log bounded, whatever it was
        fields = {
            "action": command.op[:40],
            "note": command.note if reason is None else command.note[:80],
            "client": command.client[:200],
            "id": command.id[:100],
        }
        if reason is not None:
            log.warning(
                "operator %r from %s refused: %s", fields["action"], fields["client"], reason
            )
            events.write(
                t_host_s,
                tick,
                "operator",
                f"{fields['action']} from {fields['client']} refused: {reason}",
                refused=reason,
                **fields,
            )
            continue
        if command.op == "abort":
            raise OperatorAbort(fields)
        if command.op == "mark":
            events.write(
                t_host_s,
                tick,
                "mark",
                command.note,
                note=command.note,
                client=fields["client"],
                id=fields["id"],
            )
        else:
            clock.apply(command.op)
        log.info("operator %s from %s", command.op, fields["client"])
        events.write(t_host_s, tick, "operator", f"{command.op} from {fields['client']}", **fields)


def check_interlocks(
    x_mm: tuple[float, float], p_cmH2O: tuple[float, float], safety: SafetyConfig
) -> str | None:
    """The firmware's interlocks: stroke and pressure limits. Returns a reason or None."""
    if max(abs(x_mm[0]), abs(x_mm[1])) > safety.stroke_limit_mm:
        return (
            f"Motor(s) out of range: x1 = {x_mm[0]:.3f} mm, x2 = {x_mm[1]:.3f} mm, "
            f"limit {safety.stroke_limit_mm} mm"
        )
    if max(abs(p_cmH2O[0]), abs(p_cmH2O[1])) > safety.pressure_limit_cmH2O:
        return (
            f"Pressure(s) out of range: p1 = {p_cmH2O[0]:.2f}, p2 = {p_cmH2O[1]:.2f} "
            f"cmH2O, limit {safety.pressure_limit_cmH2O} cmH2O"
        )
    return None


def run_protocol(
    refs: References,
    backend: Backend,
    controller: MPCController,
    writer: RunWriter,
    *,
    safety: SafetyConfig,
    moving_average_samples: int = 7,
    valve_toggle_mm: float = 15.0,
    valve: ValveLogic | None = None,
    video: VideoWriter | None = None,
    realtime: bool = False,
    progress: bool = True,
    command_delay_ticks: int = 0,
    capture: CaptureThread | None = None,
    live: LivePublisher | None = None,
) -> RunOutcome:
    """Run the references tick by tick on ``backend`` and record everything in ``writer``.

    Parameters
    ----------
    refs : the protocol sampled at the loop rate (``reference_arrays``).
    backend : the rig.
    controller : MPC + observer, designed at the loop rate.
    writer : the open run directory.
    safety : interlock limits.
    moving_average_samples : length of the p1/p2 moving average (1 disables it).
    valve_toggle_mm : the valve rule's threshold.
    valve : the valve rule to run instead of ``ValveLogic(valve_toggle_mm)`` (a
        ``ScheduledValve`` shared with a switch feedforward); its ``toggle_fields`` go into
        the "valve" events.
    video : where the simulated camera's frames go (None: no video).
    realtime : pace ticks to the wall clock instead of running as fast as possible.
    progress : show a progress bar (stage, simulated time, real-time factor).
    command_delay_ticks : ticks before the backend applies a command (1 on the link backends);
        the controller then gets the references from step k+1+delay on and must account for
        the delay itself (``elps.acquisition.control.delay.DelayCompensatedMPC``).
    capture : a live camera recorded in its own thread (hardware backends), started once
        the backend is open and stopped when the run ends; it never holds up a tick.
    live : the live feed (None: none), closed when the run ends. Every control row, event and
        camera frame is also published, the final status at the end (once metadata.json
        has it), and operator commands are applied once per
        tick (``apply_operator_commands``). A run with holds has more ticks than the
        protocol; ``RunOutcome.ticks`` and the metadata's ``ticks`` count them all.

    A ``RigFault`` from the backend (lost link, device error) ends the run as an interlock
    does: safe state first, then the fault is recorded and the run is ``aborted``, as does an
    operator's abort (reason ``OPERATOR_ABORT``).
    """
    n_ticks = len(refs.t_s)
    Hp = controller.gains.Hp
    rate_hz = 1.0 / (refs.t_s[1] - refs.t_s[0]) if n_ticks > 1 else 1.0
    ref_pad = np.vstack(
        [
            np.column_stack([refs.dP, refs.Pavg]),
            np.tile([refs.dP[-1], refs.Pavg[-1]], (Hp + 1 + command_delay_ticks, 1)),
        ]
    )
    first_ref = 1 + command_delay_ticks
    ma = MovingAverage(moving_average_samples, 2)
    valve = valve if valve is not None else ValveLogic(valve_toggle_mm)
    recorder: FrameRecorder | None = None
    frame_truth: TableWriter | None = None
    if video is not None:
        frames_table = writer.add_table("camera/frames", FRAME_COLUMNS, "camera frame times")
        recorder = FrameRecorder(video, frames_table, wait=not realtime)
        sim_frames = SimulatedSource(backend, video.fps, video.width, video.height)
        if backend.frame_truth_columns:
            frame_truth = writer.add_table(
                "camera/truth", backend.frame_truth_columns, "true diameters per exposure"
            )
    if live is not None:
        writer.events = _LiveEvents(writer.events, live)
        frames_recorder = capture.recorder if capture is not None else recorder
        if frames_recorder is not None:  # the simulated camera's, or the capture thread's
            frames_recorder.on_frame = live.frame
    clock = ProtocolClock(refs.stage_index)
    # per tick, Python lists index faster than arrays and give floats, not NumPy scalars
    dP_ref, Pavg_ref = refs.dP.tolist(), refs.Pavg.tolist()
    stage_of_tick = refs.stage_index.tolist()
    stroke_limit_mm, pressure_limit_cmH2O = safety.stroke_limit_mm, safety.pressure_limit_cmH2O
    lim = controller.u_limit_V
    status, reason = "completed", None
    k = 0
    wall0 = time.monotonic()
    bar = tqdm(
        total=round(n_ticks / rate_hz, 1),
        unit="s",
        disable=not progress,
        desc="acquire",
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}{postfix}]",
    )
    stage = -1
    # the constrained MPC keeps the stages in their stroke: it needs positions and valve
    observe_stages = getattr(controller, "observe_stages", None)
    try:
        reading = backend.open()
        if backend.pacing is not None:  # known from the device's handshake
            writer.update_metadata(pacing=backend.pacing)
        for t_event, kind, message, fields in backend.take_events():
            writer.events.write(t_event, 0, kind, message, **fields)
        if capture is not None:
            recorder = capture.recorder
            capture.start()
        ma.fill([reading.p1_cmH2O, reading.p2_cmH2O])
        p = ma([reading.p1_cmH2O, reading.p2_cmH2O])
        controller.initialize(np.array([p[0] - p[1], 0.5 * (p[0] + p[1])]))
        last_bar = wall0
        while True:
            if live is not None:
                apply_operator_commands(live, clock, writer.events, backend.host_time_s(), k)
            r = clock.index  # the protocol tick whose references this tick follows
            if r >= n_ticks:
                break
            p = ma([reading.p1_cmH2O, reading.p2_cmH2O]) if k else p
            p1, p2 = p.tolist()
            dP, Pavg = p1 - p2, 0.5 * (p1 + p2)
            y = np.array([dP, Pavg])
            if stage_of_tick[r] != stage:
                stage = stage_of_tick[r]
                writer.events.write(
                    backend.host_time_s(),
                    k,
                    "stage",
                    f"stage {stage}: {refs.stage_names[stage]}",
                    stage=stage,
                )
            x1, x2 = reading.x1_mm, reading.x2_mm
            # the message only once a limit is crossed (check_interlocks then decides, as before)
            trip = (
                check_interlocks((x1, x2), (reading.p1_cmH2O, reading.p2_cmH2O), safety)
                if abs(x1) > stroke_limit_mm
                or abs(x2) > stroke_limit_mm
                or abs(reading.p1_cmH2O) > pressure_limit_cmH2O
                or abs(reading.p2_cmH2O) > pressure_limit_cmH2O
                else None
            )
            flags = 0
            if valve.update(reading.x1_mm, reading.x2_mm):
                flags |= FLAG_VALVE_TOGGLED
                writer.events.write(
                    backend.host_time_s(),
                    k,
                    "valve",
                    "valve on" if valve.on else "valve off",
                    valve=int(valve.on),
                    x1_mm=reading.x1_mm,
                    x2_mm=reading.x2_mm,
                    **valve.toggle_fields(),
                )
            y_hat = controller.y_hat
            if trip is None:
                if observe_stages is not None:
                    observe_stages(reading.x1_mm, reading.x2_mm, valve.on)
                if clock.held:  # the references stay where they are over the whole horizon
                    window = np.tile(ref_pad[r], (Hp, 1))
                else:
                    window = ref_pad[r + first_ref : r + first_ref + Hp]
                u = controller.step(y, window)
            else:
                u = np.zeros(2)
                flags |= FLAG_INTERLOCK
            u1, u2 = u.tolist()
            if abs(u1) >= lim:
                flags |= FLAG_U1_SATURATED
            if abs(u2) >= lim:
                flags |= FLAG_U2_SATURATED
            dP_hat, Pavg_hat = y_hat.tolist()
            row = (
                backend.host_time_s(),
                reading.device_time_s,
                k,
                stage,
                dP_ref[r],
                Pavg_ref[r],
                dP,
                Pavg,
                dP_hat,
                Pavg_hat,
                u1,
                u2,
                x1,
                x2,
                reading.p1_cmH2O,
                reading.p2_cmH2O,
                float(valve.on),
                flags,
            )
            writer.control.append(row)
            if live is not None and live.subscribers:
                live.tick(dict(zip(CONTROL_NAMES, row, strict=True)))
            truth = backend.truth_row()
            if truth is not None and writer.truth is not None:
                writer.truth.append(truth)
            if trip is not None:
                raise Interlock(trip)
            reading = backend.step(valve.drive_voltages(u), valve.on)
            for t_event, kind, message, fields in backend.take_events():
                writer.events.write(t_event, k, kind, message, **fields)
            for t_event, message, fields in capture.take_events() if capture else ():
                writer.events.write(t_event, k, "camera", message, **fields)  # live, not at the end
            if video is not None:
                while (item := sim_frames.read()) is not None:
                    recorder.record(*item)
                if frame_truth is not None:
                    for row in backend.take_frame_truth():
                        frame_truth.append(row)
            if realtime:
                lag = wall0 + (k + 1) / rate_hz - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
            if progress and (now := time.monotonic()) - last_bar > 0.25:
                bar.update(round((r + 1) / rate_hz - bar.n, 3))  # protocol time, not ticks
                held = ", held" if clock.held else ""
                bar.set_postfix_str(
                    f"{refs.stage_names[stage]}{held}, "
                    f"{(k + 1) / rate_hz / (now - wall0):.0f}x real time"
                )
                last_bar = now
            k += 1
            clock.advance()
        bar.n = bar.total  # exact, so that the bar ends at 100 % with no time remaining
        bar.refresh()
    except OperatorAbort as exc:
        backend.safe_state()
        status, reason = "aborted", OPERATOR_ABORT
        writer.events.write(
            backend.host_time_s(), k, "operator", f"abort from {exc.fields['client']}", **exc.fields
        )
        log.error("run aborted at tick %d: %s (%s)", k, OPERATOR_ABORT, exc.fields["client"])
    except Interlock as exc:
        backend.safe_state()
        status, reason = "aborted", f"interlock: {exc}"
        writer.events.write(backend.host_time_s(), k, "interlock", str(exc))
        log.error("run aborted at tick %d: %s", k, exc)
    except RigFault as exc:
        backend.safe_state()
        status, reason = "aborted", f"fault: {exc}"
        writer.events.write(backend.host_time_s(), k, "fault", str(exc))
        log.error("run aborted at tick %d: %s", k, exc)
    except KeyboardInterrupt:
        backend.safe_state()
        status, reason = "aborted", INTERRUPTED
        writer.events.write(backend.host_time_s(), k, "fault", reason)
    except Exception as exc:
        backend.safe_state()
        status, reason = "aborted", f"error: {type(exc).__name__}: {exc}"
        writer.events.write(backend.host_time_s(), k, "fault", reason)
        raise
    finally:
        backend.safe_state()
        backend.close()
        for t_event, kind, message, fields in backend.take_events():
            writer.events.write(t_event, k, kind, message, **fields)
        if capture is not None:
            capture.stop()
            for t_event, message, fields in capture.take_events():
                writer.events.write(t_event, k, "camera", message, **fields)
        writer.events.write(
            backend.host_time_s(), k, "safe_state", "0 V on both drives, valve released"
        )
        bar.close()
        if video is not None:
            recorder.close()
        outcome = RunOutcome(
            status,
            reason,
            k,
            recorder.stored if recorder is not None else 0,
            recorder.dropped_frames if recorder is not None else 0,
            time.monotonic() - wall0,
        )
        try:
            writer.finish(
                status,
                reason,
                ticks=outcome.ticks,
                frames=outcome.frames,
                dropped_frames=outcome.dropped_frames,
                wall_s=round(outcome.wall_s, 3),
            )
        finally:
            if live is not None:  # once metadata.json says it too
                live.status(status, reason)
                live.close()
    return outcome
