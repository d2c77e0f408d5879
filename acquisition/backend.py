"""What the control loop needs from a rig: the backend interface.

A backend owns the device: it reports one ``RigReading`` per tick, applies drive voltages
and the valve command for the next tick, and can be put in a safe state (0 V, valve
released). The simulated rig (``elps.acquisition.sim.backend``) also reports ground truth and camera
frames; hardware backends report frames from their camera source.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from elps.rundir import Column


class RigReading(NamedTuple):
    """What the device reports at one tick (rig units)."""

    device_time_s: float
    x1_mm: float
    x2_mm: float
    p1_cmH2O: float
    p2_cmH2O: float
    p1_counts: int
    p2_counts: int
    valve_on: bool


@dataclass(frozen=True)
class CameraFrame:
    """One exposure: its frame counter, true and camera times (s), image (None if dropped).

    A dropped frame's ``camera_time_s`` is the timestamp it would have carried; a real camera
    reports nothing for it, so log only the frames that were not dropped.
    """

    frame_index: int
    t_true_s: float
    camera_time_s: float
    image: np.ndarray | None
    dropped: bool


class Backend(ABC):
    """A rig driven tick by tick by ``elps.acquisition.loop.run_protocol``."""

    name: str = "backend"
    #: ticks between a command and the tick it takes effect (0: at once, as in the simulator)
    command_delay_ticks: int = 0
    #: how the device ticks, known once ``open`` has returned (``elps.rundir.PACINGS``):
    #: "realtime" or "lockstep"; None where both clocks are simulated (the simulator)
    pacing: str | None = None
    truth_columns: Sequence[Column] = ()
    frame_truth_columns: Sequence[Column] = ()

    @abstractmethod
    def open(self) -> RigReading:
        """Connect, zero the counters, and return the reading at tick 0."""

    @abstractmethod
    def step(self, drive_V: np.ndarray, valve_on: bool) -> RigReading:
        """Apply drive voltages (drive 1, drive 2; V) and the valve for one tick; return the
        reading at the next tick."""

    @abstractmethod
    def host_time_s(self) -> float:
        """Host time (s since the run's start) at which the last reading arrived."""

    @abstractmethod
    def safe_state(self) -> None:
        """0 V on both drives and the valve released. Must not raise."""

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Release the device."""

    def truth_row(self) -> list[float] | None:
        """Simulated runs: a raw record of the true state at the last reading."""
        return None

    def truth_from_raw(self, raw: np.ndarray) -> np.ndarray:
        """Simulated runs: ``truth_columns`` from a block of ``truth_row`` records."""
        return raw

    def take_frames(self) -> list[tuple[CameraFrame, float]]:
        """Camera frames captured since the last call, each with its host arrival time (s)."""
        return []

    def take_events(self) -> list[tuple[float, str, str, dict]]:
        """Device events since the last call (status lines, missed deadlines): (host time s,
        kind, message, extra fields), for the run's events.jsonl."""
        return []


class ForwardingBackend(Backend):
    """A backend that wraps ``inner`` and forwards everything to it; subclasses override
    what they change (``elps.acquisition.control.delay.CommandDelay``,
    ``elps.acquisition.zeroing.ZeroingBackend``)."""

    def __init__(self, inner: Backend) -> None:
        self.inner = inner
        self.name = inner.name
        self.truth_columns: Sequence[Column] = inner.truth_columns
        self.frame_truth_columns: Sequence[Column] = inner.frame_truth_columns

    def __getattr__(self, name: str) -> Any:
        # what a particular backend adds (take_frame_truth, host_clock_s, vessel, ...)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def pacing(self) -> str | None:  # type: ignore[override]
        """The inner backend's pacing."""
        return self.inner.pacing

    def open(self) -> RigReading:
        """The inner backend's first reading."""
        return self.inner.open()

    def step(self, drive_V: np.ndarray, valve_on: bool) -> RigReading:
        """The inner backend's next reading."""
        return self.inner.step(drive_V, valve_on)

    def host_time_s(self) -> float:
        """The inner backend's host time."""
        return self.inner.host_time_s()

    def safe_state(self) -> None:
        """The inner backend's safe state."""
        self.inner.safe_state()

    def close(self) -> None:
        """Close the inner backend."""
        self.inner.close()

    def truth_row(self) -> list[float] | None:
        """The inner backend's truth record."""
        return self.inner.truth_row()

    def truth_from_raw(self, raw: np.ndarray) -> np.ndarray:
        """The inner backend's truth columns."""
        return self.inner.truth_from_raw(raw)

    def take_frames(self) -> list[tuple[CameraFrame, float]]:
        """The inner backend's frames."""
        return self.inner.take_frames()

    def take_events(self) -> list[tuple[float, str, str, dict]]:
        """The inner backend's events."""
        return self.inner.take_events()
