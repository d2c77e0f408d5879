"""Zeroing of the pressure sensors before a run, and the offsets applied to every reading.

With the protocol's ``zeroing.enabled`` (``elps.acquisition.config.ZeroingConfig``), the
backend is wrapped in a ``ZeroingBackend``: when the loop opens it, it first holds both drives
at 0 V with the valve released for ``duration_s`` (the rig's own ticks, nothing moves), reads
p1 and p2 while both sides are open to ``level_cmH2O``, and judges each sensor
(``judge_zeroing``): a line fitted to its readings over time must not move by more than
``max_drift_cmH2O`` over the window, their scatter about it must stay within
``max_std_cmH2O``, and the offset (mean - level) within ``max_offset_cmH2O``. A sensor that
fails stops the run with ``ZeroingRefused`` (an ``InputError``, one line naming the sensor and
the numbers) before the first control tick: the loop puts the rig in its safe state and the
run directory, which exists by then, records status ``aborted`` with that reason. Otherwise
the offsets go into the metadata (``sensor_offsets_cmH2O``, the details in
``sensor_zeroing``) and are subtracted from p1 and p2 of every reading from then on, so the
loop, the interlocks and the control stream see corrected pressures (the raw sensor counts
stay as the device sent them). Stored offsets (``zeroing.offsets_cmH2O`` or ``offsets_from``)
are subtracted the same way, without measuring.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from elps.acquisition.backend import Backend, ForwardingBackend, RigReading
from elps.acquisition.config import ZeroingConfig
from elps.errors import InputError
from elps.rundir import RunWriter

log = logging.getLogger(__name__)

SENSORS = ("p1", "p2")


class ZeroingRefused(InputError):
    """The sensors' readings during zeroing were unstable or their offsets implausible."""


@dataclass(frozen=True)
class ZeroingResult:
    """What the zeroing measured, per sensor (p1, p2), cmH2O.

    offsets_cmH2O : mean - level, what is subtracted from every reading.
    mean_cmH2O, std_cmH2O : mean of the readings and their scatter about the fitted line.
    drift_cmH2O : how far the fitted line moves over the window.
    n_samples : readings per sensor; duration_s, level_cmH2O as measured.
    """

    offsets_cmH2O: tuple[float, float]
    mean_cmH2O: tuple[float, float]
    std_cmH2O: tuple[float, float]
    drift_cmH2O: tuple[float, float]
    n_samples: int
    duration_s: float
    level_cmH2O: float

    def metadata(self) -> dict[str, Any]:
        """The run's metadata keys: ``sensor_offsets_cmH2O`` and ``sensor_zeroing``."""
        return {
            "sensor_offsets_cmH2O": list(self.offsets_cmH2O),
            "sensor_zeroing": {
                "source": "measured",
                "offsets_cmH2O": list(self.offsets_cmH2O),
                "mean_cmH2O": list(self.mean_cmH2O),
                "std_cmH2O": list(self.std_cmH2O),
                "drift_cmH2O": list(self.drift_cmH2O),
                "n_samples": self.n_samples,
                "duration_s": self.duration_s,
                "level_cmH2O": self.level_cmH2O,
            },
        }


def judge_zeroing(p_cmH2O: np.ndarray, rate_hz: float, cfg: ZeroingConfig) -> ZeroingResult:
    """Offsets from readings ``p_cmH2O`` (n, 2: p1, p2 in cmH2O, one row a tick at
    ``rate_hz``) taken with both sides open to ``cfg.level_cmH2O``.

    ZeroingRefused naming the first sensor that drifts, scatters or is offset beyond the
    limits of ``cfg``, with the numbers.
    """
    p = np.asarray(p_cmH2O, float)
    n = len(p)
    if n < 3 or p.ndim != 2 or p.shape[1] != 2:
        raise ZeroingRefused(f"zeroing: {n} readings; expected at least 3 of p1 and p2")
    t_s = np.arange(n) / rate_hz
    duration_s = n / rate_hz
    design = np.column_stack([np.ones(n), t_s - t_s.mean()])
    coef, *_ = np.linalg.lstsq(design, p, rcond=None)
    residual = p - design @ coef
    std = np.sqrt(np.sum(residual**2, axis=0) / (n - 2))
    drift = coef[1] * duration_s
    mean = p.mean(axis=0)
    offsets = mean - cfg.level_cmH2O
    for i, name in enumerate(SENSORS):
        where = (
            f"zeroing: sensor {name} over {duration_s:g} s ({n} readings, both sides open to "
            f"{cfg.level_cmH2O:g} cmH2O)"
        )
        if not np.all(np.isfinite(p[:, i])):
            raise ZeroingRefused(f"{where}: readings that are not numbers; nothing moved")
        if abs(drift[i]) > cfg.max_drift_cmH2O:
            raise ZeroingRefused(
                f"{where}: drifts by {drift[i]:+.3f} cmH2O, more than max_drift_cmH2O = "
                f"{cfg.max_drift_cmH2O:g}; the run did not start, nothing moved (let the "
                "pressures settle, check for leaks or a warming sensor, then zero again)"
            )
        if std[i] > cfg.max_std_cmH2O:
            raise ZeroingRefused(
                f"{where}: unstable, std {std[i]:.3f} cmH2O, more than max_std_cmH2O = "
                f"{cfg.max_std_cmH2O:g}; the run did not start, nothing moved (check the "
                "sensor's cable, bubbles and vibration)"
            )
        if abs(offsets[i]) > cfg.max_offset_cmH2O:
            raise ZeroingRefused(
                f"{where}: reads {mean[i]:.3f} cmH2O, an offset of {offsets[i]:+.3f} cmH2O, "
                f"more than max_offset_cmH2O = {cfg.max_offset_cmH2O:g}; the run did not "
                "start, nothing moved (is level_cmH2O right, are both sides open to it?)"
            )
    return ZeroingResult(
        offsets_cmH2O=(float(offsets[0]), float(offsets[1])),
        mean_cmH2O=(float(mean[0]), float(mean[1])),
        std_cmH2O=(float(std[0]), float(std[1])),
        drift_cmH2O=(float(drift[0]), float(drift[1])),
        n_samples=n,
        duration_s=duration_s,
        level_cmH2O=cfg.level_cmH2O,
    )


def zeroing_ticks(cfg: ZeroingConfig, rate_hz: float) -> int:
    """Ticks the device runs before the first control tick: the zeroing's readings (0 when
    the run does not measure)."""
    return max(3, round(cfg.duration_s * rate_hz)) if cfg.enabled else 0


def zeroing_metadata(cfg: ZeroingConfig) -> dict[str, Any]:
    """The metadata keys known before the run: stored offsets and where they came from, or
    None while a measurement is pending (``ZeroingResult.metadata`` replaces them) and when
    the run does not zero."""
    if cfg.offsets_cmH2O is None:
        return {"sensor_offsets_cmH2O": None, "sensor_zeroing": None}
    source = cfg.offsets_from if cfg.offsets_from is not None else "protocol"
    return {
        "sensor_offsets_cmH2O": list(cfg.offsets_cmH2O),
        "sensor_zeroing": {"source": source, "offsets_cmH2O": list(cfg.offsets_cmH2O)},
    }


class ZeroingBackend(ForwardingBackend):
    """``inner`` with p1 and p2 of every reading corrected by the sensor offsets.

    With ``measure`` (the protocol's zeroing section, ``enabled``), ``open`` first measures
    the offsets (module docstring) and calls ``record`` with the metadata keys; else
    ``offsets_cmH2O`` are applied as given. ``run_dir``, named in a refusal, is where the
    run records it. Everything else is forwarded to ``inner``.
    """

    def __init__(
        self,
        inner: Backend,
        *,
        rate_hz: float,
        offsets_cmH2O: Sequence[float] = (0.0, 0.0),
        measure: ZeroingConfig | None = None,
        record: Callable[..., None] | None = None,
        run_dir: Path | None = None,
    ) -> None:
        super().__init__(inner)
        self.command_delay_ticks = inner.command_delay_ticks
        self.rate_hz = rate_hz
        self.offsets_cmH2O = (float(offsets_cmH2O[0]), float(offsets_cmH2O[1]))
        self.measure = measure
        self.record = record
        self.run_dir = run_dir
        self.result: ZeroingResult | None = None
        self._events: list[tuple[float, str, str, dict]] = []

    def _corrected(self, reading: RigReading) -> RigReading:
        o1, o2 = self.offsets_cmH2O
        return reading._replace(p1_cmH2O=reading.p1_cmH2O - o1, p2_cmH2O=reading.p2_cmH2O - o2)

    def open(self) -> RigReading:
        """Open the inner backend; zero the sensors if asked; the corrected reading at tick 0."""
        if self.measure is None:
            return self._corrected(self.inner.open())
        # the simulated rig models the operator's set-up, both sides open to the level, for
        # the zeroing's readings (``SimBackend.open_sides_to``); on hardware it is done by hand
        open_sides_to = getattr(self.inner, "open_sides_to", lambda level_cmH2O: None)
        open_sides_to(self.measure.level_cmH2O)
        try:
            reading = self._zero(self.inner.open())
        finally:
            open_sides_to(None)
        return self._corrected(reading)

    def _zero(self, reading: RigReading) -> RigReading:
        """Read the sensors at 0 V, valve released, for ``measure.duration_s``; return the
        reading of the tick after the last one used."""
        cfg = self.measure
        n = zeroing_ticks(cfg, self.rate_hz)
        log.info("zeroing the pressure sensors: %d readings at 0 V, valve released", n)
        readings = np.empty((n, 2))
        zero_V = np.zeros(2)
        for i in range(n):
            readings[i] = reading.p1_cmH2O, reading.p2_cmH2O
            reading = self.inner.step(zero_V, False)
        try:
            self.result = judge_zeroing(readings, self.rate_hz, cfg)
        except ZeroingRefused as exc:
            if self.run_dir is None:
                raise
            raise ZeroingRefused(f"{exc}; {self.run_dir} records it") from None
        self.offsets_cmH2O = self.result.offsets_cmH2O
        message = "sensors zeroed: offsets p1 {:+.3f}, p2 {:+.3f} cmH2O".format(*self.offsets_cmH2O)
        log.info("%s (std %.3f, %.3f cmH2O)", message, *self.result.std_cmH2O)
        fields = {
            "offsets_cmH2O": list(self.result.offsets_cmH2O),
            "std_cmH2O": list(self.result.std_cmH2O),
            "n_samples": self.result.n_samples,
        }
        # the device's own events (its handshake) came first
        self._events += self.inner.take_events()
        self._events.append((self.inner.host_time_s(), "zeroing", message, fields))
        if self.record is not None:
            self.record(**self.result.metadata())
        return reading

    def step(self, drive_V: np.ndarray, valve_on: bool) -> RigReading:
        """The inner backend's next reading, corrected."""
        return self._corrected(self.inner.step(drive_V, valve_on))

    def take_events(self) -> list[tuple[float, str, str, dict]]:
        """The inner backend's events, after the zeroing's."""
        out, self._events = self._events + self.inner.take_events(), []
        return out


def check_zeroing_backend(cfg: ZeroingConfig, board_mpc: bool) -> None:
    """Refuse, before anything is opened, zeroing on the uno32 board's own MPC (mode c): the
    board controls from its own readings, which the host cannot correct."""
    if board_mpc and (cfg.enabled or cfg.offsets_cmH2O is not None):
        raise InputError(
            "zeroing: the uno32 backend in mode c runs the MPC on the board, from its own "
            "sensor readings, so offsets cannot be applied; expected zeroing.enabled: false "
            "and no stored offsets there, or --uno32-mode i/d, or the link backend"
        )


def with_zeroing(
    backend: Backend, cfg: ZeroingConfig, rate_hz: float, writer: RunWriter
) -> Backend:
    """``backend`` wrapped per the protocol's zeroing section: measured (``enabled``; the
    result goes into ``writer``'s metadata), stored offsets applied, or ``backend`` itself
    when the run does not zero."""
    if cfg.enabled:
        return ZeroingBackend(
            backend,
            rate_hz=rate_hz,
            measure=cfg,
            record=writer.update_metadata,
            run_dir=writer.run_dir,
        )
    if cfg.offsets_cmH2O is not None:
        return ZeroingBackend(backend, rate_hz=rate_hz, offsets_cmH2O=cfg.offsets_cmH2O)
    return backend
