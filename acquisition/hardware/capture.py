"""Camera capture: frame sources behind one interface, recorded beside the control loop.

A ``FrameSource`` gives frames in capture order: ``read() -> (CameraFrame, host_time_s) |
None``. The frame carries the camera's frame counter (``frame_index``, a gap is a dropped
frame), its camera timestamp (s) and the grayscale image; ``host_time_s`` is when it reached
the host. Three kinds (``open_frame_source`` picks one from ``camera.source``):

* ``OpenCVSource``: a live camera by device index (``0``) or device path (``/dev/video0``),
  or a stream URL (``rtsp://``, ``http://``), through ``cv2.VideoCapture``. ``read`` blocks
  until the next frame; host time is ``time.monotonic()`` at its arrival; colour frames are
  converted to grayscale. Frames are stamped by the backend (``CAP_PROP_POS_MSEC``: a V4L2
  buffer's kernel time, a stream's presentation time) where it does so, else with their
  arrival times. OpenCV does not report a camera's own frame counter, so drops are inferred
  from those stamps (``FrameCounter``): consecutive frames about m periods apart advance the
  counter by m, i.e. m - 1 dropped frames (arrival stamps must then jitter by less than half
  a period).
* ``VideoFileSource``: a video file replayed as a free-running camera: frame i is due i / fps
  (the file's frame rate) after the first read, ``t_camera_s`` = i / fps. Like a camera it
  does not wait for a slow reader: frames overdue by a period or more are skipped, leaving
  gaps in ``frame_index`` (dropped frames).
* ``SimulatedSource``: the simulated rig's camera (``elps.acquisition.sim.camera.SimCamera``),
  which ``SimBackend.step`` exposes in simulated time with simulated arrival times; its
  frames exist only once the simulation has advanced, so ``read`` never blocks and returns
  None when none is pending. It is polled by the control loop on the sim backend.

``FrameRecorder`` stores frames through ``elps.video.VideoWriter`` and logs one
``camera/frames`` row per stored frame (``FRAME_COLUMNS``: frame_index, t_camera_s, t_host_s,
video_index); a frame the encoder refuses (queue full) is not logged, so it too is a gap.
``CaptureThread`` reads a live source in a daemon thread and records what it reads. The
control loop never waits for it; between ``start`` and ``stop`` it only takes the capture's
new events (``take_events``, a list swap under a lock); they share the interpreter lock,
which OpenCV releases while it grabs, decodes, converts and encodes
(``benchmarks/bench_link.py`` measures the loop's timing with a camera beside it). A second
daemon thread watches the frames' arrival: no frame for ``STALL_S`` is a stall (an event and
a warning within ``STALL_S`` + ``STALL_S`` / 4), the next frame ends it (an event with the
gap), and an ended or failed stream is the camera lost for good, so the run goes on without
it. ``elps.processing.gaps`` finds the same gaps afterwards in ``camera/frames``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from elps.acquisition.backend import Backend, CameraFrame
from elps.acquisition.config import CameraConfig
from elps.acquisition.hardware.scheduling import normal_scheduling
from elps.errors import InputError
from elps.rundir import Column, TableWriter
from elps.video import VideoWriter, gray

log = logging.getLogger(__name__)

FRAME_COLUMNS = (
    Column("frame_index", "1", "camera frame counter (gaps are dropped frames)"),
    Column("t_camera_s", "s", "camera clock at exposure"),
    Column("t_host_s", "s", "host time the frame arrived, since the run's start"),
    Column("video_index", "1", "position of the frame in the stored video"),
)

STOP_TIMEOUT_S = 2.0
"""How long ``CaptureThread.stop`` waits for a read in progress to return."""

STALL_S = 1.0
"""Time without a frame (s) after which ``CaptureThread`` reports the camera stalled: 30
periods at 30 fps, far beyond a dropped frame or two."""


class FrameSource(Protocol):
    """A camera: frames in capture order, each with the host time it arrived."""

    fps: float
    width_px: int
    height_px: int

    def read(self) -> tuple[CameraFrame, float] | None:
        """The next frame and its host arrival time (s); None when the source has no more
        (end of stream; the simulated source: none pending)."""

    def close(self) -> None:
        """Release the camera or file."""


def frame_step(dt_s: float, period_s: float) -> int:
    """Counter advance between two frames ``dt_s`` apart at a ``period_s`` frame period:
    the nearest whole number of periods, at least 1 (so ``frame_step - 1`` frames dropped)."""
    return max(1, round(dt_s / period_s))


class FrameCounter:
    """A frame counter for cameras that do not report theirs.

    ``index(t)`` for successive frame timestamps ``t`` (s) counts 0, 1, 2, ... and skips the
    frames that a gap of about m periods implies were dropped. Each step is measured from a
    smoothed estimate of the last exposure, not from its raw stamp: the estimate follows
    the stamps with gain ``TRACKING_GAIN`` per frame, so slow clock drift is followed while
    stamp jitter is averaged out; steps stay right for jitter up to about 0.4 period (raw
    differences would allow 0.25).
    """

    TRACKING_GAIN = 0.1

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._exposure_s: float | None = None
        self._index = 0

    def index(self, t_s: float) -> int:
        """Counter value of the frame stamped ``t_s``."""
        if self._exposure_s is None:
            self._exposure_s = t_s
            return self._index
        step = frame_step(t_s - self._exposure_s, self.period_s)
        predicted_s = self._exposure_s + step * self.period_s
        self._exposure_s = predicted_s + self.TRACKING_GAIN * (t_s - predicted_s)
        self._index += step
        return self._index


class OpenCVSource:
    """A live camera (device index or path) or stream URL through ``cv2.VideoCapture``.

    A device is asked for the camera section's ``width_px``, ``height_px`` and ``fps`` and a
    one-frame driver buffer (so that few frames wait, stale, before the first read); what it
    delivers is what ``width_px``, ``height_px`` and ``fps`` report (``fps`` falls back to the
    configured one when the backend does not tell). Opening reads two frames, to check that
    frames come and whether the backend stamps them. Raises InputError if it cannot be opened
    or delivers no frames.
    """

    def __init__(self, device: int | str, camera: CameraConfig) -> None:
        self.device = device
        self._capture = cv2.VideoCapture(device)
        if not self._capture.isOpened():
            raise InputError(
                f"camera.source {device!r}: OpenCV cannot open this camera or stream "
                "(expected a device index such as 0, a device path or a stream URL)"
            )
        if isinstance(device, int) or str(device).startswith("/dev/"):
            for prop, value in (
                (cv2.CAP_PROP_FRAME_WIDTH, camera.width_px),
                (cv2.CAP_PROP_FRAME_HEIGHT, camera.height_px),
                (cv2.CAP_PROP_FPS, camera.fps),
                (cv2.CAP_PROP_BUFFERSIZE, 1),
            ):
                self._capture.set(prop, value)
        self.width_px = int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height_px = int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = self._capture.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if math.isfinite(fps) and 0 < fps < 1000 else camera.fps
        self._counter = FrameCounter(1.0 / self.fps)
        stamps = []
        for _ in range(2):
            if not self._capture.read()[0]:
                self._capture.release()
                raise InputError(f"camera.source {device!r}: opened, but it delivers no frames")
            stamps.append(self._capture.get(cv2.CAP_PROP_POS_MSEC))
        self.stamped_by_camera = bool(stamps[1] > stamps[0])

    def read(self) -> tuple[CameraFrame, float] | None:
        """Wait for the next frame; None when the camera or stream has ended."""
        ok, image = self._capture.read()
        t_host_s = time.monotonic()
        if not ok:
            return None
        if self.stamped_by_camera:
            t_camera_s = self._capture.get(cv2.CAP_PROP_POS_MSEC) * 1e-3
        else:
            t_camera_s = t_host_s
        frame = CameraFrame(
            self._counter.index(t_camera_s), math.nan, t_camera_s, gray(image), False
        )
        return frame, t_host_s

    def close(self) -> None:
        """Release the camera."""
        self._capture.release()


class VideoFileSource:
    """A video file replayed as a free-running camera at its own frame rate (or ``fps``).

    The replay clock starts at the first ``read``. With ``loop`` the file starts over at its
    end and the counter and camera time go on, as a camera's would. Raises InputError for a
    file OpenCV cannot read or whose frame rate is unknown and not given.
    """

    def __init__(self, path: str | Path, *, fps: float | None = None, loop: bool = False) -> None:
        self.path = Path(path)
        self._capture = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not self._capture.isOpened():
            raise InputError(f"camera.source {str(path)!r}: not a video file OpenCV can read")
        file_fps = self._capture.get(cv2.CAP_PROP_FPS)
        if fps is None:
            if not (math.isfinite(file_fps) and file_fps > 0):
                raise InputError(f"{self.path}: the file does not give its frame rate")
            fps = file_fps
        self.fps = float(fps)
        self.width_px = int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height_px = int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.loop = loop
        self._start_s: float | None = None
        self._next = 0

    def read(self) -> tuple[CameraFrame, float] | None:
        """The next due frame, waiting for its time; None at the end of the file."""
        now = time.monotonic()
        if self._start_s is None:
            self._start_s = now
        newest_due = math.floor((now - self._start_s) * self.fps)
        while self._next < newest_due:  # overdue by a period or more: the camera moved on
            if not self._grab():
                return None
            self._next += 1
        wait_s = self._start_s + self._next / self.fps - time.monotonic()
        if wait_s > 0:
            time.sleep(wait_s)
        if not self._grab():
            return None
        ok, image = self._capture.retrieve()
        t_host_s = time.monotonic()
        if not ok:
            return None
        index = self._next
        self._next += 1
        return CameraFrame(index, math.nan, index / self.fps, gray(image), False), t_host_s

    def _grab(self) -> bool:
        if self._capture.grab():
            return True
        if not self.loop or self._next == 0:
            return False
        self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
        return self._capture.grab()

    def close(self) -> None:
        """Close the file."""
        self._capture.release()


class SimulatedSource:
    """The simulated rig's camera frames as a ``FrameSource`` (see the module docstring):
    ``read`` returns the next frame the simulation has delivered, None when none is pending."""

    def __init__(self, backend: Backend, fps: float, width_px: int, height_px: int) -> None:
        self._backend = backend
        self.fps = fps
        self.width_px = width_px
        self.height_px = height_px
        self._pending: deque[tuple[CameraFrame, float]] = deque()

    def read(self) -> tuple[CameraFrame, float] | None:
        """The next delivered frame and its simulated host arrival time (s), or None."""
        if not self._pending:
            self._pending.extend(self._backend.take_frames())
        return self._pending.popleft() if self._pending else None

    def close(self) -> None:
        """Nothing to release."""


class FaultyCamera:
    """A ``FrameSource`` that breaks on purpose (tests and ``benchmarks/bench_faults.py``, as
    the emulators' ``--fault``): ``source``'s frames until ``at_s`` after the first read,
    then ``fault`` (one of ``FAULTS``): ``stall`` holds the next read for ``stall_s`` (a
    camera that stalls and comes back; a free-running source skips the frames of that time),
    ``hang`` never gives another frame (a hung driver; ``close`` releases the read), ``end``
    ends the stream (a camera switched off), ``fail`` raises OSError (a camera unplugged).
    ``fired_s``: ``time.monotonic()`` when the fault struck (None before)."""

    FAULTS = ("stall", "hang", "end", "fail")

    def __init__(self, source: FrameSource, fault: str, at_s: float, stall_s: float = 2.0):
        if fault not in self.FAULTS:
            raise ValueError(f"fault: expected one of {', '.join(self.FAULTS)}, got {fault!r}")
        self.source = source
        self.fault = fault
        self.at_s = at_s
        self.stall_s = stall_s
        self.fps, self.width_px, self.height_px = source.fps, source.width_px, source.height_px
        self.fired_s: float | None = None
        self._first_s: float | None = None
        self._released = threading.Event()

    def read(self) -> tuple[CameraFrame, float] | None:
        """The source's next frame, or the fault once it is due."""
        now = time.monotonic()
        self._first_s = now if self._first_s is None else self._first_s
        if self.fired_s is None and now - self._first_s >= self.at_s:
            self.fired_s = now
            if self.fault == "stall":
                self._released.wait(self.stall_s)
            elif self.fault == "hang":
                self._released.wait()
                return None
            elif self.fault == "end":
                return None
            else:
                raise OSError("camera unplugged (injected fault)")
        return self.source.read()

    def close(self) -> None:
        """Release a held read and close the source."""
        self._released.set()
        self.source.close()


def open_frame_source(camera: CameraConfig, base_dir: str | Path | None = None) -> FrameSource:
    """The live source ``camera.source`` names: a device index (an integer, or digits), a
    device path (``/dev/...``), a URL (``scheme://...``) or a video file (relative to
    ``base_dir``, the protocol's folder). Raises InputError for 'sim' (the simulated camera
    exists only inside the sim backend) and for what cannot be opened."""
    spec = camera.source
    if spec == "sim":
        raise InputError("camera.source 'sim': the simulated camera has no live source")
    if isinstance(spec, int) or spec.isdigit():
        return OpenCVSource(int(spec), camera)
    if "://" in spec or spec.startswith("/dev/"):
        return OpenCVSource(spec, camera)
    path = Path(spec)
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.is_file():
        raise InputError(
            f"camera.source {spec!r}: no such video file ({path}); expected 'sim', a device "
            "index, a device path, a stream URL or a video file"
        )
    return VideoFileSource(path)


class FrameRecorder:
    """Stores frames in a ``VideoWriter`` and logs their ``FRAME_COLUMNS`` rows in ``table``.

    ``wait``: wait for room in the encoder's queue (an unpaced simulation) instead of
    refusing the frame. Frames are recorded in counter order; ``record`` after ``close`` is
    ignored (a capture thread whose read outlived the run). ``on_frame``, when set, gets
    (host time s, frame counter, image) of every frame recorded, stored or refused (the
    live feed, ``elps.live.LivePublisher.frame``); it is called in the recording thread and
    must not block.
    """

    def __init__(self, video: VideoWriter, table: TableWriter, *, wait: bool = False) -> None:
        self.video = video
        self.table = table
        self.wait = wait
        self.on_frame: Callable[[float, int, np.ndarray], None] | None = None
        self.stored = 0
        self._next_index = 0
        self._closed = False
        self._lock = threading.Lock()

    @property
    def dropped_frames(self) -> int:
        """Frames of the counter, up to the last one seen, that are not in the video: lost
        before the host (counter gaps) or refused by the encoder."""
        return self._next_index - self.stored

    def record(self, frame: CameraFrame, t_host_s: float) -> int | None:
        """Store one frame; its video index, or None if the encoder refused it."""
        with self._lock:
            if self._closed:
                return None
            self._next_index = max(self._next_index, frame.frame_index + 1)
            video_index = self.video.write(frame.image, wait=self.wait)
            if video_index is not None:
                self.table.append((frame.frame_index, frame.camera_time_s, t_host_s, video_index))
                self.stored += 1
        if self.on_frame is not None:
            self.on_frame(t_host_s, frame.frame_index, frame.image)
        return video_index

    def close(self) -> None:
        """Refuse further frames and close the video (re-raises an encoder failure)."""
        with self._lock:
            self._closed = True
        self.video.close()


class CaptureThread:
    """Reads a live ``source`` in a daemon thread and records each frame with ``recorder``.

    ``clock`` is the run's host clock (s since the backend opened, the clock of the control
    stream's ``t_host_s``); the source's ``time.monotonic()`` arrival times are put on it.
    ``events`` collects (host time s, message, fields) of what happened to the capture: a
    stall (no frame for ``stall_s``, default ``STALL_S``) and its end, the end of the
    stream, a failure; each is also logged as a warning when it happens. ``take_events``
    hands out those not yet taken, for the run's event log while the run goes on.
    """

    def __init__(
        self,
        source: FrameSource,
        recorder: FrameRecorder,
        clock: Callable[[], float],
        *,
        stall_s: float | None = None,
    ) -> None:
        self.source = source
        self.recorder = recorder
        self.clock = clock
        self.stall_s = STALL_S if stall_s is None else stall_s
        self.events: list[tuple[float, str, dict]] = []
        self._taken = 0
        self._offset_s = 0.0
        self._last_frame_s = 0.0  # run clock of the last frame (of the start, before any)
        self._stalled = False
        self._lost = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="elps-camera", daemon=True)
        self._watchdog = threading.Thread(
            target=self._watch, name="elps-camera-watchdog", daemon=True
        )

    def start(self) -> None:
        """Start reading (call once the backend's clock runs, i.e. after it opened)."""
        self._offset_s = self.clock() - time.monotonic()
        self._last_frame_s = self.clock()
        self._thread.start()
        self._watchdog.start()

    def take_events(self) -> list[tuple[float, str, dict]]:
        """The events noted since the last call, oldest first."""
        with self._lock:
            new = self.events[self._taken :]
            self._taken = len(self.events)
        return new

    def _run(self) -> None:
        normal_scheduling()  # not at the control loop's real-time priority, if it has one
        try:
            while not self._stop.is_set():
                item = self.source.read()
                if item is None:
                    self._lose("camera stream ended")
                    return
                frame, t_arrival_s = item
                t_host_s = t_arrival_s + self._offset_s
                self.recorder.record(frame, t_host_s)
                with self._lock:
                    gap_s, self._last_frame_s = t_host_s - self._last_frame_s, t_host_s
                    if self._stalled:
                        self._stalled = False
                        self._note(f"camera frames resumed after a {gap_s:.2f} s gap", gap_s=gap_s)
        except Exception as exc:  # reported through events; the control loop goes on
            log.debug("camera capture failed", exc_info=True)  # the warning says it in a line
            self._lose(f"camera capture failed: {type(exc).__name__}: {exc}")

    def _watch(self) -> None:
        """Every quarter of ``stall_s``: a stall starts when no frame came for ``stall_s``."""
        while not self._stop.wait(self.stall_s / 4):
            with self._lock:
                if self._lost:
                    return
                since_s = self.clock() - self._last_frame_s
                if not self._stalled and since_s >= self.stall_s:
                    self._stalled = True
                    self._note(
                        f"camera stalled: no frame for {since_s:.2f} s",
                        last_frame_s=self._last_frame_s,
                    )

    def _lose(self, message: str) -> None:
        with self._lock:
            self._lost = True
            self._note(message, last_frame_s=self._last_frame_s)

    def _note(self, message: str, **fields: float) -> None:
        """Log and keep an event (the caller holds ``_lock``)."""
        log.warning("%s", message)
        self.events.append(
            (
                self.clock(),
                message,
                {
                    "frames": self.recorder.stored,
                    "dropped_frames": self.recorder.dropped_frames,
                    **fields,
                },
            )
        )

    def stop(self) -> None:
        """Stop reading, close the video and release the source. Never raises: an encoder
        failure is logged and noted in ``events``."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(STOP_TIMEOUT_S)
        if self._watchdog.is_alive():
            self._watchdog.join(STOP_TIMEOUT_S)
        stuck = self._thread.is_alive()
        try:
            self.recorder.close()
        except Exception as exc:
            log.error("video writer failed: %s", exc)
            with self._lock:
                self._note(f"video writer failed: {exc}")
        if stuck:
            log.warning(
                "camera read did not return within %.1f s; left to the daemon thread",
                STOP_TIMEOUT_S,
            )
        else:
            self.source.close()
