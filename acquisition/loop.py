"""The control loop, written once for every host-controlled backend.

Each tick, in the firmware's order: read the rig, filter p1 and p2 (7-sample moving average),
check the interlocks, apply the valve rule, compute u = K1 (Yd - Kca x~) from the next Hp
references, swap u1/u2 on the drives while the valve is on, log the tick, then let the rig
advance one tick under those voltages. Any stop (interlock, interrupt, error) puts the rig in
its safe state (0 V, valve released) first and then records why.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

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
from elps.rundir import Column, RunWriter, TableWriter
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


INTERRUPTED = "interrupted (SIGINT/SIGTERM)"
"""The ``RunOutcome.reason`` of a run stopped by Ctrl-C or SIGTERM."""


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
    video: VideoWriter | None = None,
    realtime: bool = False,
    progress: bool = True,
    command_delay_ticks: int = 0,
    capture: CaptureThread | None = None,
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
    video : where the simulated camera's frames go (None: no video).
    realtime : pace ticks to the wall clock instead of running as fast as possible.
    progress : show a progress bar (stage, simulated time, real-time factor).
    command_delay_ticks : ticks before the backend applies a command (1 on the link backends);
        the controller then gets the references from step k+1+delay on and must account for
        the delay itself (``elps.acquisition.control.delay.DelayCompensatedMPC``).
    capture : a live camera recorded in its own thread (hardware backends), started once
        the backend is open and stopped when the run ends; it never holds up a tick.

    A ``RigFault`` from the backend (lost link, device error) ends the run as an interlock
    does: safe state first, then the fault is recorded and the run is ``aborted``.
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
    valve = ValveLogic(valve_toggle_mm)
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
        for k in range(n_ticks):
            p = ma([reading.p1_cmH2O, reading.p2_cmH2O]) if k else p
            y = np.array([p[0] - p[1], 0.5 * (p[0] + p[1])])
            if refs.stage_index[k] != stage:
                stage = int(refs.stage_index[k])
                writer.events.write(
                    backend.host_time_s(),
                    k,
                    "stage",
                    f"stage {stage}: {refs.stage_names[stage]}",
                    stage=stage,
                )
            trip = check_interlocks(
                (reading.x1_mm, reading.x2_mm), (reading.p1_cmH2O, reading.p2_cmH2O), safety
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
                )
            y_hat = controller.y_hat
            if trip is None:
                if observe_stages is not None:
                    observe_stages(reading.x1_mm, reading.x2_mm, valve.on)
                u = controller.step(y, ref_pad[k + first_ref : k + first_ref + Hp])
            else:
                u = np.zeros(2)
                flags |= FLAG_INTERLOCK
            lim = controller.u_limit_V
            flags |= FLAG_U1_SATURATED * (abs(u[0]) >= lim) | FLAG_U2_SATURATED * (abs(u[1]) >= lim)
            writer.control.append(
                (
                    backend.host_time_s(),
                    reading.device_time_s,
                    k,
                    stage,
                    refs.dP[k],
                    refs.Pavg[k],
                    y[0],
                    y[1],
                    y_hat[0],
                    y_hat[1],
                    u[0],
                    u[1],
                    reading.x1_mm,
                    reading.x2_mm,
                    reading.p1_cmH2O,
                    reading.p2_cmH2O,
                    float(valve.on),
                    flags,
                )
            )
            truth = backend.truth_row()
            if truth is not None and writer.truth is not None:
                writer.truth.append(truth)
            if trip is not None:
                raise Interlock(trip)
            reading = backend.step(valve.drive_voltages(u), valve.on)
            for t_event, kind, message, fields in backend.take_events():
                writer.events.write(t_event, k, kind, message, **fields)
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
            now = time.monotonic()
            if progress and now - last_bar > 0.25:
                bar.update(round((k + 1) / rate_hz - bar.n, 3))
                bar.set_postfix_str(
                    f"{refs.stage_names[stage]}, {(k + 1) / rate_hz / (now - wall0):.0f}x real time"
                )
                last_bar = now
        k = n_ticks
        bar.n = bar.total  # exact, so that the bar ends at 100 % with no time remaining
        bar.refresh()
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
            for t_event, message, fields in capture.events:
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
        writer.finish(
            status,
            reason,
            ticks=outcome.ticks,
            frames=outcome.frames,
            dropped_frames=outcome.dropped_frames,
            wall_s=round(outcome.wall_s, 3),
        )
    return outcome
