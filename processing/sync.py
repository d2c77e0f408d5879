"""Stream synchronisation: the device's and the camera's clocks mapped onto host time.

Every record carries the host time at which it *arrived* and, for the control stream, the
device clock at which it was *taken*; every frame its camera timestamp and its arrival.
Arrival = event + a transport delay that is never negative (a fixed part, the latency, plus
jitter), so host time of arrival against the event's own clock lies on or above a line
whose intercept is the clock offset and whose slope is the clock rate (offset and drift).

- **Device clock** (:func:`fit_clock`, ``method="lower"``): the lower envelope of arrival
  against device time: the line below every point that is highest at the points' mean
  clock (a linear programme, :func:`scipy.optimize.linprog`), i.e. the line through the
  fastest deliveries. A robust pre-fit (:func:`scipy.stats.siegelslopes`) removes records
  that arrived impossibly early (clock glitches) first. Tick times on the host clock are
  that line minus the fixed latency.
- **Camera**: the camera stamps each exposure with jitter, and a free-running camera
  exposes at a fixed rate of its own clock, so first the camera time of each exposure is
  taken from a robust straight line through the timestamps against the frame counter
  (``method="robust_ls"``: Siegel repeated medians, then least squares on the inliers;
  its residuals are the timestamp jitter), which also bridges dropped frames (gaps in the
  counter). Then the lower envelope of arrival against that camera time maps the camera
  clock onto host time; exposure times on the host clock are that minus the camera's
  fixed latency (exposure to arrival: readout and transfer).

The fixed latencies cannot be seen in the timestamps (a constant delay is
indistinguishable from a clock offset), so they are inputs: the link's and the camera's
known minimum delays. Residuals are reported for every fit (:class:`ClockFit`).

A fit only makes sense for clocks that run together, so :func:`fit_clock` refuses one whose
rate (host seconds per clock second) is further than :data:`MAX_RATE_ERROR` from 1
(:class:`ClockRateError`): such a line would silently squeeze or stretch the run. It is the
mark of a device that was not paced in real time: a lockstep emulator, which ticks as soon as
the host has answered, so that 40 s of its clock pass in 3 s of the host's. Such a run says so
in its metadata (``pacing: lockstep``, docs/run_directory.md), and :func:`device_clock` then
times its ticks by the device clock instead (the simulated rig's time, the truth for its
control data); its host-stamped camera frames, if any, cannot be placed on that clock
(the reader ignores them, :mod:`elps.processing.reader`).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linprog
from scipy.stats import siegelslopes

from elps.errors import InputError
from elps.rundir import PACINGS

log = logging.getLogger(__name__)

_MAD_TO_SIGMA = 1.4826
_ROBUST_POINTS = 1000
"""Points (evenly spread) the O(n^2) Siegel pre-fit uses."""
_ENVELOPE_BINS = 4096
"""The lower envelope is found among the lowest point of this many bins of clock time."""
REGULAR_JITTER_FRACTION = 0.25
"""Camera timestamps whose jitter about the frame-counter line exceeds this fraction of the
frame period are not taken as a free-running camera: raw timestamps are used instead."""
MAX_RATE_ERROR = 0.05
"""Largest accepted |rate - 1| of a clock fit (5 %). Crystals differ by tens of ppm, ceramic
resonators by about 0.5 %, an uncalibrated RC oscillator by a few percent (which the fit
corrects); a real-time emulator keeps its clock with the wall clock (4 ppm over a 40 s
rehearsal with 125 overruns on the busy 2-core development VM), while a lockstep emulator's
runs 10-30 times as fast as the host's."""


class ClockRateError(InputError):
    """A clock fit whose rate is too far from the host clock's (:data:`MAX_RATE_ERROR`): the
    clocks did not run together."""


@dataclass(frozen=True)
class ClockFit:
    """A clock mapped onto host time: ``host = host_ref_s + rate (clock - clock_ref_s)``
    for the arrivals' envelope (``lower``) or centre (``robust_ls``); :meth:`to_host`
    subtracts the fixed ``latency_s`` to give the event's host time.

    ``rate``: host seconds per clock second. ``drift_ppm``: how fast the clock runs against
    the host, ppm. ``offset_s``: clock reading at host time 0 of the event. Residuals are
    arrival minus the fitted line, s, over the inliers: ``residual_median_s``,
    ``residual_rms_s`` (about the line), ``residual_p99_s``, ``residual_min_s``,
    ``residual_max_s``; ``n_points`` used, ``n_outliers`` rejected. ``clock_unit``: "s", or
    "frame" for a frame counter (then ``rate`` is the frame period, s). ``method``
    ``"device"`` (:meth:`device_time`) is no fit: the clock itself is the time base, and the
    residuals are NaN.
    """

    name: str
    method: str
    clock_ref_s: float
    host_ref_s: float
    rate: float
    latency_s: float
    n_points: int
    n_outliers: int
    residual_median_s: float
    residual_rms_s: float
    residual_p99_s: float
    residual_min_s: float
    residual_max_s: float
    clock_unit: str = "s"

    @classmethod
    def device_time(
        cls,
        clock_s: np.ndarray,
        host_s: np.ndarray,
        *,
        name: str = "device",
        latency_s: float = 0.0,
    ) -> ClockFit:
        """The clock as the time base (a lockstep run, whose host clock does not follow it):
        rate 1, the first reading at its arrival (both (n,) s, in order); :meth:`to_host`
        then subtracts ``latency_s`` as for a fit."""
        x, y = _checked(clock_s, host_s, name)
        nan = float("nan")
        return cls(
            name=name,
            method="device",
            clock_ref_s=float(x[0]),
            host_ref_s=float(y[0]),
            rate=1.0,
            latency_s=float(latency_s),
            n_points=int(x.size),
            n_outliers=0,
            residual_median_s=nan,
            residual_rms_s=nan,
            residual_p99_s=nan,
            residual_min_s=nan,
            residual_max_s=nan,
        )

    def line(self, clock_s: np.ndarray | float) -> np.ndarray:
        """The fitted line at clock readings ``clock_s`` (host s, latency not removed)."""
        return self.host_ref_s + self.rate * (np.asarray(clock_s, float) - self.clock_ref_s)

    def to_host(self, clock_s: np.ndarray | float) -> np.ndarray:
        """Host time (s) of events stamped ``clock_s`` by this clock."""
        return self.line(clock_s) - self.latency_s

    @property
    def drift_ppm(self) -> float:
        """Clock rate error against the host clock, ppm (positive: the clock runs fast)."""
        return (1.0 / self.rate - 1.0) * 1e6

    @property
    def offset_s(self) -> float:
        """Clock reading at host time 0 (of the event), s."""
        return self.clock_ref_s + (self.latency_s - self.host_ref_s) / self.rate

    def as_dict(self) -> dict[str, float | int | str]:
        """Plain dict of the fit, with ``drift_ppm`` and ``offset_s`` (for a frame counter,
        ``clock_unit`` "frame", ``frame_period_s`` instead)."""
        if self.clock_unit == "frame":
            return {**asdict(self), "frame_period_s": self.rate}
        return {**asdict(self), "drift_ppm": self.drift_ppm, "offset_s": self.offset_s}


def _checked(clock_s: np.ndarray, host_s: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(clock_s, float), np.asarray(host_s, float)
    if x.shape != y.shape or x.ndim != 1:
        raise InputError(
            f"{name}: expected clock and host times of one shape (n,), got {x.shape}, {y.shape}"
        )
    good = np.isfinite(x) & np.isfinite(y)
    x, y = x[good], y[good]
    if x.size < 2 or np.ptp(x) <= 0:
        raise InputError(f"{name}: expected at least 2 finite times spanning a range")
    return x, y


def _siegel(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Repeated-median line (slope, intercept) through an even subsample of the points."""
    pick = np.unique(np.linspace(0, x.size - 1, min(x.size, _ROBUST_POINTS)).astype(int))
    slope, intercept = siegelslopes(y[pick], x[pick])
    return float(slope), float(intercept)


def _lower_envelope(x: np.ndarray, r: np.ndarray) -> tuple[float, float]:
    """(a, b) maximising a + b mean(x) subject to a + b x <= r for every point.

    Solved as a linear programme on the lowest point of each of ``_ENVELOPE_BINS`` bins of
    x; ``a`` is then lowered, if need be, so that the line is below every point.
    """
    xm = float(x.mean())
    scale = float(np.ptp(x)) or 1.0
    u = (x - xm) / scale
    bins = np.minimum(
        ((u - u.min()) / (np.ptp(u) or 1.0) * _ENVELOPE_BINS).astype(int), _ENVELOPE_BINS - 1
    )
    order = np.lexsort((r, bins))
    first = order[np.r_[True, np.diff(bins[order]) != 0]]
    res = linprog(
        c=[-1.0, 0.0],
        A_ub=np.column_stack([np.ones(first.size), u[first]]),
        b_ub=r[first],
        bounds=[(None, None), (None, None)],
        method="highs",
    )
    if res.status != 0:
        raise InputError(f"clock fit: lower envelope not found ({res.message})")
    b = float(res.x[1]) / scale
    a = float(np.min(r - b * (x - xm)))
    return a - b * xm, b


def fit_clock(
    clock_s: np.ndarray,
    host_s: np.ndarray,
    *,
    name: str = "clock",
    method: str = "lower",
    latency_s: float = 0.0,
    outlier_mad: float = 8.0,
    min_scale_s: float = 1e-6,
    clock_unit: str = "s",
    max_rate_error: float | None = MAX_RATE_ERROR,
    source: str | Path | None = None,
) -> ClockFit:
    """Fit host arrival times ``host_s`` against a clock's readings ``clock_s`` (both (n,) s).

    ``method``: ``"lower"`` (the lower envelope, for one-sided transport delays) or
    ``"robust_ls"`` (a robust central line, for two-sided jitter: Siegel repeated medians,
    then least squares on the inliers). Points further than ``outlier_mad`` robust sigmas
    (floored at ``min_scale_s``) from the Siegel line are rejected first: for ``lower``
    only early ones (a delay cannot be negative; long delays are legitimate), for
    ``robust_ls`` both sides. ``latency_s``: the fixed part of the delay (s), subtracted by
    :meth:`ClockFit.to_host`. ``clock_unit``: "s", or "frame" when ``clock_s`` is a frame
    counter. Non-finite pairs are ignored. A clock in seconds whose fitted rate differs from
    1 by more than ``max_rate_error`` (None: any rate) raises :class:`ClockRateError`, naming
    ``source`` (the run) when given.
    """
    if method not in ("lower", "robust_ls"):
        raise InputError(f"method: expected 'lower' or 'robust_ls', got {method!r}")
    x, y = _checked(clock_s, host_s, name)
    x_ref = float(np.median(x))
    slope, intercept = _siegel(x - x_ref, y)
    r0 = y - (intercept + slope * (x - x_ref))
    centre = float(np.median(r0))
    sigma = max(_MAD_TO_SIGMA * float(np.median(np.abs(r0 - centre))), min_scale_s)
    dev = (r0 - centre) / sigma
    inlier = dev > -outlier_mad if method == "lower" else np.abs(dev) < outlier_mad
    xi, ri = x[inlier] - x_ref, r0[inlier]
    if method == "lower":
        a, b = _lower_envelope(xi, ri)
    else:
        b, a = np.polyfit(xi, ri, 1)
    rate = float(slope + b)
    if clock_unit == "s" and max_rate_error is not None and abs(rate - 1.0) > max_rate_error:
        where = f"{source}: " if source is not None else ""
        raise ClockRateError(
            f"{where}{name} clock: {np.ptp(x):.4g} s of it passed in {np.ptp(y):.4g} s of host "
            f"time (rate {rate:.4g} host s per clock s); real clocks differ by parts per "
            f"million, so the two did not run together (accepted: within "
            f"{max_rate_error:.0%} of 1), and fitting one onto the other would squeeze the run"
        )
    residual = ri - (a + b * xi)
    n_out = int((~inlier).sum())
    if n_out:
        log.info("%s: %d of %d points rejected as outliers", name, n_out, x.size)
    return ClockFit(
        name=name,
        method=method,
        clock_ref_s=x_ref,
        host_ref_s=float(intercept + a),
        rate=rate,
        latency_s=float(latency_s),
        n_points=int(inlier.sum()),
        n_outliers=n_out,
        residual_median_s=float(np.median(residual)),
        residual_rms_s=float(np.sqrt(np.mean(residual**2))),
        residual_p99_s=float(np.percentile(residual, 99)),
        residual_min_s=float(residual.min()),
        residual_max_s=float(residual.max()),
        clock_unit=clock_unit,
    )


def device_clock(
    t_device_s: np.ndarray,
    t_host_s: np.ndarray,
    *,
    pacing: str | None,
    latency_s: float = 0.0,
    source: str | Path = "run",
) -> ClockFit:
    """The control stream's tick times: the device clock ``t_device_s`` against the host
    arrivals ``t_host_s`` (both (n,) s) of the run ``source``, by the run's ``pacing``.

    ``"lockstep"``: the device ticked as soon as the host had answered (an emulator), so its
    clock is simulated time that the host clock did not follow; the ticks are timed by the
    device clock (:meth:`ClockFit.device_time`). ``"realtime"``, or None (simulated runs, and
    runs recorded before the pacing was): the lower envelope (:func:`fit_clock`), refused
    with an :class:`ClockRateError` that says what to do when the clocks did not run together.
    ``latency_s``: the link's fixed delay, s.
    """
    if pacing not in (None, *PACINGS):
        raise InputError(f"{source}: pacing {pacing!r}; expected one of {', '.join(PACINGS)}")
    if pacing == "lockstep":
        return ClockFit.device_time(t_device_s, t_host_s, latency_s=latency_s)
    try:
        return fit_clock(t_device_s, t_host_s, name="device", latency_s=latency_s, source=source)
    except ClockRateError as exc:
        raise ClockRateError(
            f"{exc}. A device on its own timer cannot do that: if this is a rehearsal through "
            "elps-emulate without --realtime (lockstep) recorded before runs recorded their "
            f'pacing, add "pacing": "lockstep" to {Path(source) / "metadata.json"} and process '
            "it again, or record it again; otherwise check the device's clock (t_us must count "
            "microseconds)"
        ) from None


@dataclass(frozen=True)
class FrameSync:
    """Exposure times of camera frames on the host clock.

    ``counter``: the frame counter mapped onto camera time (residuals: timestamp jitter;
    None when the camera is not free-running and raw timestamps are used). ``camera``: the
    camera clock mapped onto host time (lower envelope of arrivals, ``latency_s`` the
    camera's fixed latency). ``dropped_frames``: frames missing from the counter.
    """

    counter: ClockFit | None
    camera: ClockFit
    dropped_frames: int

    def exposure_camera_s(self, frame_index: np.ndarray, t_camera_s: np.ndarray) -> np.ndarray:
        """Camera time of each exposure: from the counter line, or the raw timestamps."""
        if self.counter is None:
            return np.asarray(t_camera_s, float)
        return self.counter.line(frame_index)

    def exposure_host_s(self, frame_index: np.ndarray, t_camera_s: np.ndarray) -> np.ndarray:
        """Host time of each exposure, s."""
        return self.camera.to_host(self.exposure_camera_s(frame_index, t_camera_s))


def dropped_frame_count(frame_index: np.ndarray) -> int:
    """Frames missing from a camera's counter (the sum of its gaps)."""
    index = np.asarray(frame_index, float)
    if index.size < 2:
        return 0
    steps = np.diff(index)
    if np.any(steps <= 0):
        raise InputError("frame_index: expected a strictly increasing frame counter")
    return int(np.sum(steps - 1))


def fit_frames(
    frame_index: np.ndarray,
    t_camera_s: np.ndarray,
    t_arrival_s: np.ndarray,
    *,
    latency_s: float = 0.0,
    fps: float | None = None,
    source: str | Path | None = None,
) -> FrameSync:
    """Synchronise camera frames (module docstring): counter -> camera time -> host time.

    ``frame_index``, ``t_camera_s``, ``t_arrival_s``: (n,) frame counter, camera timestamp
    (s) and host arrival time (s) of the frames that arrived. ``latency_s``: the camera's
    fixed exposure-to-arrival delay, s. ``fps``: nominal frame rate, for the free-running
    check (default: from the timestamps). ``source``: the run, named in errors (a camera
    clock that did not run with the host's is a :class:`ClockRateError`).
    """
    index = np.asarray(frame_index, float)
    dropped = dropped_frame_count(index)
    counter = fit_clock(
        index, t_camera_s, name="camera counter", method="robust_ls", clock_unit="frame"
    )
    period_s = 1.0 / fps if fps else counter.rate
    if counter.residual_rms_s > REGULAR_JITTER_FRACTION * period_s:
        log.warning(
            "camera timestamps scatter by %.3g s about a fixed frame rate (> %.0f %% of the "
            "frame period): not a free-running camera; using the raw timestamps",
            counter.residual_rms_s,
            100 * REGULAR_JITTER_FRACTION,
        )
        exposure = np.asarray(t_camera_s, float)
        counter = None
    else:
        exposure = counter.line(index)
    camera = fit_clock(
        exposure, t_arrival_s, name="camera", method="lower", latency_s=latency_s, source=source
    )
    return FrameSync(counter=counter, camera=camera, dropped_frames=dropped)


def to_ticks(
    t_frames_s: np.ndarray,
    values: np.ndarray,
    t_ticks_s: np.ndarray,
    *,
    max_gap_s: float = 0.25,
) -> np.ndarray:
    """Per-frame values linearly interpolated onto tick times (aligning diameter with the
    control stream).

    ``t_frames_s`` (n,) increasing exposure times on the host clock, ``values`` (n,) or
    (n, k) per frame (NaN for frames not measured), ``t_ticks_s`` (m,) host times. A tick is
    NaN when it lies outside the frames' span or when the frames around it (finite values)
    are more than ``max_gap_s`` apart: dropped frames are bridged, long gaps are not.
    Returns (m,) or (m, k).
    """
    t_f = np.asarray(t_frames_s, float)
    v = np.asarray(values, float)
    t = np.asarray(t_ticks_s, float)
    flat = v.ndim == 1
    v2 = v[:, None] if flat else v
    if v2.shape[0] != t_f.size:
        raise InputError(f"values: expected {t_f.size} rows (one per frame), got {v2.shape[0]}")
    out = np.full((t.size, v2.shape[1]), np.nan)
    for j in range(v2.shape[1]):
        ok = np.isfinite(v2[:, j]) & np.isfinite(t_f)
        tf, vf = t_f[ok], v2[ok, j]
        if tf.size < 2:
            continue
        k = np.clip(np.searchsorted(tf, t, side="right"), 1, tf.size - 1)
        inside = (t >= tf[0]) & (t <= tf[-1]) & (tf[k] - tf[k - 1] <= max_gap_s)
        out[inside, j] = np.interp(t[inside], tf, vf)
    return out[:, 0] if flat else out
