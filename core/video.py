"""Segmented, appendable grayscale video store of a run directory's ``camera/`` folder.

Layout: frames go, in order, into segment files ``video_0000.avi``, ``video_0001.avi``, ... of
``segment_frames`` frames each (the last one may be shorter). A frame's *video index* is its
position in that sequence, counted from 0 across segments; the camera's frame counter and
timestamps are logged beside the video by the acquisition, keyed by the video index that
:meth:`VideoWriter.write` returns. The files are plain AVI (OpenCV/FFmpeg), one grayscale
stream, intra-only codecs, so each file is readable by any FFmpeg-based tool:

============  ===========================================  ======================================
codec         what it stores                               error
============  ===========================================  ======================================
``"Y800"``    raw 8-bit gray (``rawvideo``), the default   lossless; fastest to write and read
``"HFYU"``    HuffYUV, FFmpeg ``yuv422p`` (limited range)  near-lossless: at most 1 grey level
``"FFV1"``    FFV1, native 8-bit gray                      lossless
``"MJPG"``    Motion JPEG                                  lossy: ~2 mean, ~15 max grey levels
============  ===========================================  ======================================

Size and speed (640x480 simulated frames, whose sensor noise barely compresses; one core):
Y800 307 kB/frame, ~10 000 frames/s decoded; HuffYUV ~250 kB, ~300-400 frames/s; FFV1
~150 kB, ~110-180 frames/s. Smoother real bright-field video compresses better with the
last two. Streams FFmpeg decodes to 8-bit gray (Y800, FFV1) are read without a colour
conversion (:func:`open_capture`).

Crash behaviour. A segment is closed (FFmpeg writes its index and header counts) when the next
one is opened, so a killed process loses only the open segment's tail: the frames still in the
writer's queue (at most ``queue_frames``) and the bytes still in FFmpeg's output buffer
(256 KiB: about one 640x480 HuffYUV frame, more frames when they are small). The open segment
has no index and may end inside a frame. FFmpeg decodes such a truncated last frame into
garbage without an error, so the reader never trusts the decoder's end: it walks the file's
RIFF chunks and reads only the frames whose chunk lies entirely on disk. The same rule makes the
store readable while it is being written. Durability is against the death of the process, not
against a power cut (files are not fsync'ed).
"""

from __future__ import annotations

import logging
import queue
import re
import struct
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Literal

import cv2
import numpy as np

from elps.errors import InputError, RigFault

log = logging.getLogger(__name__)

Codec = Literal["Y800", "HFYU", "FFV1", "MJPG"]
CODECS: tuple[str, ...] = ("Y800", "HFYU", "FFV1", "MJPG")
_GRAY8 = int.from_bytes(b"Y800", "little")
"""``CAP_PROP_CODEC_PIXEL_FORMAT`` of a stream FFmpeg decodes to 8-bit gray."""
SEGMENT_PATTERN = "video_{:04d}.avi"
_SEGMENT_RE = re.compile(r"video_(\d+)\.avi")
_STOP = object()


def segment_path(directory: str | Path, segment: int) -> Path:
    """Path of segment number ``segment`` (0-based) in a camera directory."""
    return Path(directory) / SEGMENT_PATTERN.format(segment)


class VideoWriter:
    """Append grayscale frames to a segmented video store, encoding in a background thread.

    ``write`` never blocks: it puts the frame on a bounded queue that one encoder thread drains;
    when the queue is full the frame is dropped and counted in :attr:`dropped_frames`.
    OpenCV releases the GIL while it encodes, so the caller's loop keeps running meanwhile.
    Close it (or use it as a context manager): an unclosed writer leaves its last segment as a
    crash would.

    Parameters
    ----------
    directory:
        The camera folder (created if missing); it must not hold video segments already.
    fps:
        Nominal frame rate written into the files' headers, frames/s (playback only; the
        real timing is the logged per-frame timestamps).
    width, height:
        Frame size in pixels; every frame must be a ``(height, width)`` uint8 array.
    codec:
        ``"Y800"`` (default), ``"HFYU"``, ``"FFV1"`` or ``"MJPG"``, see the module docstring.
    segment_frames:
        Frames per segment file, the most a killed process can lose at once.
    queue_frames:
        Capacity of the queue between the caller and the encoder thread, frames.
    """

    def __init__(
        self,
        directory: str | Path,
        fps: float,
        width: int,
        height: int,
        codec: Codec = "Y800",
        segment_frames: int = 1800,
        queue_frames: int = 64,
    ) -> None:
        if codec not in CODECS:
            raise InputError(f"camera.codec: expected one of {CODECS}, got {codec!r}")
        for name, value in (
            ("width", width),
            ("height", height),
            ("segment_frames", segment_frames),
            ("queue_frames", queue_frames),
        ):
            if int(value) != value or value < 1:
                raise InputError(f"VideoWriter {name}: expected a positive integer, got {value!r}")
        if not fps > 0:
            raise InputError(f"VideoWriter fps: expected a positive frame rate, got {fps!r}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        if _segment_files(self.directory):
            raise InputError(f"{self.directory}: already holds video segments; use a new folder")
        self.fps = float(fps)
        self.width = int(width)
        self.height = int(height)
        self.codec = codec
        self.segment_frames = int(segment_frames)
        self._queue: queue.Queue[object] = queue.Queue(maxsize=int(queue_frames))
        self._next_index = 0
        self._dropped = 0
        self._encoded = 0
        self._error: BaseException | None = None
        self._closed = False
        self._segment = 0
        self._cv_writer = self._open_segment(0)
        self._thread = threading.Thread(target=self._run, name="elps-video-writer", daemon=True)
        self._thread.start()

    @property
    def dropped_frames(self) -> int:
        """Frames refused by :meth:`write` because the encoder queue was full."""
        return self._dropped

    @property
    def frames_encoded(self) -> int:
        """Frames handed to the encoder so far (the rest of the accepted ones are queued)."""
        return self._encoded

    def write(self, frame: np.ndarray, wait: bool = False) -> int | None:
        """Queue one ``(height, width)`` uint8 frame; return its video index, or None if dropped.

        With ``wait`` the call waits for room in the queue instead of dropping the frame: for
        a simulation that is not paced to the wall clock, where waiting costs only speed.
        The frame is copied, so the caller may reuse its buffer. Raises InputError for a frame
        of the wrong shape or dtype and RigFault if the encoder thread has failed.
        """
        if self._closed:
            raise InputError(f"{self.directory}: write() after close()")
        if self._error is not None:
            raise RigFault(f"video writer for {self.directory} stopped") from self._error
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.shape != (self.height, self.width):
            raise InputError(
                f"video frame: expected a ({self.height}, {self.width}) uint8 array, "
                f"got {frame.shape} {frame.dtype}"
            )
        try:
            if wait:
                while True:
                    try:
                        self._queue.put(frame.copy(), timeout=1.0)
                        break
                    except queue.Full:
                        if not self._thread.is_alive():
                            raise RigFault(f"video writer for {self.directory} stopped") from (
                                self._error
                            )
            else:
                self._queue.put_nowait(frame.copy())
        except queue.Full:
            self._dropped += 1
            return None
        index = self._next_index
        self._next_index += 1
        return index

    def close(self) -> None:
        """Encode every queued frame, close the open segment; re-raise an encoder failure."""
        if self._closed:
            return
        self._closed = True
        while self._thread.is_alive():
            try:
                self._queue.put(_STOP, timeout=0.1)
                break
            except queue.Full:  # a live encoder drains it; a dead one leaves the loop
                continue
        self._thread.join()
        if self._error is not None:
            raise RigFault(f"video writer for {self.directory} failed") from self._error

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _open_segment(self, segment: int) -> cv2.VideoWriter:
        path = segment_path(self.directory, segment)
        writer = cv2.VideoWriter(
            str(path),
            cv2.CAP_FFMPEG,
            cv2.VideoWriter_fourcc(*self.codec),
            self.fps,
            (self.width, self.height),
            False,
        )
        if not writer.isOpened():
            raise InputError(
                f"{path}: OpenCV/FFmpeg cannot open a {self.width}x{self.height} "
                f"{self.codec} writer"
            )
        return writer

    def _run(self) -> None:
        in_segment = 0
        try:
            while (item := self._queue.get()) is not _STOP:
                if in_segment == self.segment_frames:
                    self._cv_writer.release()
                    self._segment += 1
                    self._cv_writer = self._open_segment(self._segment)
                    in_segment = 0
                self._cv_writer.write(item)
                in_segment += 1
                self._encoded += 1
        except BaseException as error:  # surfaced to the caller by write() and close()
            log.exception("video encoder thread for %s failed", self.directory)
            self._error = error
        finally:
            self._cv_writer.release()


@dataclass(frozen=True)
class Segment:
    """One segment file as found on disk: its complete frames are the video indices
    ``[start, stop)``; ``width`` and ``height`` from its header (0 when it has none)."""

    path: Path
    first_index: int
    n_frames: int
    width: int
    height: int

    @property
    def start(self) -> int:
        return self.first_index

    @property
    def stop(self) -> int:
        return self.first_index + self.n_frames


def _segment_files(directory: Path) -> list[Path]:
    numbered = sorted(
        (int(m.group(1)), p)
        for p in directory.glob("video_*.avi")
        if (m := _SEGMENT_RE.fullmatch(p.name))
    )
    for expected, (number, path) in enumerate(numbered):
        if number != expected:
            raise InputError(f"{path}: expected segment number {expected} (segments missing)")
    return [path for _, path in numbered]


def _scan_avi(path: Path) -> tuple[int, int, int]:
    """Complete video-frame chunks of an AVI file, and the frame size from its header.

    Walks the RIFF structure linearly, descending into every RIFF/LIST container without
    trusting the container sizes (an unclosed file has placeholders there), and counts the
    ``NNdc``/``NNdb`` chunks whose data lies entirely within the file.
    Returns (n_frames, width, height); width and height are 0 when the header is missing.
    """
    n_frames = width = height = 0
    size = path.stat().st_size
    with path.open("rb") as f:
        offset = 0
        while offset + 8 <= size:
            f.seek(offset)
            chunk_id, chunk_size = struct.unpack("<4sI", f.read(8))
            if chunk_id in (b"RIFF", b"LIST"):
                offset += 12
                continue
            end = offset + 8 + chunk_size
            if end > size:
                break
            if chunk_id == b"avih" and chunk_size >= 40:
                width, height = struct.unpack("<II", f.read(40)[32:40])
            elif chunk_id[2:] in (b"dc", b"db") and chunk_id[:2].isdigit() and chunk_size > 0:
                n_frames += 1
            offset = end + (chunk_size & 1)
    return n_frames, width, height


def _segments(directory: str | Path) -> list[Segment]:
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: expected a camera folder holding video_NNNN.avi files")
    segments = []
    first = 0
    for path in _segment_files(directory):
        n_frames, width, height = _scan_avi(path)
        segments.append(Segment(path, first, n_frames, width, height))
        first += n_frames
    return segments


def count_frames(directory: str | Path) -> int:
    """Number of frames readable from a camera folder (complete frames on disk)."""
    return sum(s.n_frames for s in _segments(directory))


def _check_range(start: int, stop: int | None) -> None:
    if start < 0 or (stop is not None and stop < start):
        raise InputError(
            f"frame range: expected 0 <= start <= stop, got start={start}, stop={stop}"
        )


def segments(directory: str | Path) -> list[Segment]:
    """The segment files of a camera folder that hold complete frames, in order: units of work
    that decode independently (:func:`read_chunks` reads them without scanning again)."""
    return [s for s in _segments(directory) if s.n_frames]


def open_capture(path: str | Path, decode_threads: int | None = None) -> cv2.VideoCapture:
    """``cv2.VideoCapture`` of a video file (FFmpeg backend) that hands out 8-bit gray
    streams as they are decoded, (h, w), with no conversion to BGR and back; other streams
    come as BGR. ``decode_threads``: FFmpeg's decoding threads (None: its choice)."""
    params = [] if decode_threads is None else [cv2.CAP_PROP_N_THREADS, decode_threads]
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, params)
    if capture.isOpened() and int(capture.get(cv2.CAP_PROP_CODEC_PIXEL_FORMAT)) == _GRAY8:
        capture.set(cv2.CAP_PROP_CONVERT_RGB, 0)
    return capture


def gray(image: np.ndarray) -> np.ndarray:
    """A decoded or captured frame as (h, w) uint8 gray: as it is, or the luma of a BGR image
    (exactly the grey level where the three channels are equal)."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _read(
    segments: Sequence[Segment],
    start: int,
    stop: int,
    decode_threads: int | None,
    into: Callable[[int], np.ndarray] | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, frame)`` for indices in [start, stop); ``into(index)`` gives the (h, w) array
    to decode that frame into (gray streams are decoded straight into it), None a new one."""
    for seg in segments:
        first, last = max(start, seg.first_index), min(stop, seg.first_index + seg.n_frames)
        if first >= last:
            continue
        capture = open_capture(seg.path, decode_threads)
        try:
            skip = first - seg.first_index
            if skip and not capture.set(cv2.CAP_PROP_POS_FRAMES, skip):
                for _ in range(skip):
                    capture.grab()
            for index in range(first, last):
                out = None if into is None else into(index)
                ok, image = capture.read() if out is None else capture.read(out)
                if not ok:
                    log.warning("%s: frame %d does not decode; stopping there", seg.path, index)
                    return
                if out is None:
                    yield index, gray(image)
                else:
                    if not np.shares_memory(image, out):
                        out[...] = gray(image)
                    yield index, out
        finally:
            capture.release()


def _stop(segments: Sequence[Segment], start: int, stop: int | None) -> int:
    """The end of the range [start, stop) within ``segments`` (stop None: their last frame)."""
    _check_range(start, stop)
    end = segments[-1].stop if segments else 0
    return max(start, end if stop is None else min(stop, end))


def read_frames(
    directory: str | Path,
    start: int = 0,
    stop: int | None = None,
    *,
    decode_threads: int | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """Iterate ``(video index, (height, width) uint8 frame)`` for indices in ``[start, stop)``.

    ``stop=None`` reads to the last complete frame on disk. Decoding stops early (with a logged
    warning) at a frame that does not decode. ``decode_threads``: FFmpeg's decoding threads
    (None: FFmpeg's choice, one per CPU; 1 where several readers run side by side).
    """
    segments = _segments(directory)
    return _read(segments, start, _stop(segments, start, stop), decode_threads)


def read_chunks(
    source: str | Path | Sequence[Segment],
    chunk_frames: int = 256,
    start: int = 0,
    stop: int | None = None,
    *,
    decode_threads: int | None = None,
) -> Iterator[np.ndarray]:
    """Frames ``[start, stop)`` of a camera folder, or of some of its :func:`segments`, as
    consecutive ``(k <= chunk_frames, height, width)`` uint8 stacks, each a new array that
    frames are decoded straight into (no per-frame copies); ``stop=None`` reads to the last
    frame of ``source``; the early stop and ``decode_threads`` are those of :func:`read_frames`."""
    if not (isinstance(chunk_frames, int | np.integer) and chunk_frames >= 1):
        raise InputError(f"chunk_frames: expected an integer >= 1, got {chunk_frames!r}")
    segments = _segments(source) if isinstance(source, str | Path) else list(source)
    stop = _stop(segments, start, stop)
    height, width = next(((s.height, s.width) for s in segments if s.width), (0, 0))
    chunk, first = np.empty((0, height, width), np.uint8), start

    def into(index: int) -> np.ndarray:
        nonlocal chunk, first
        if index - first >= len(chunk):
            size = min(chunk_frames, stop - index)
            chunk, first = np.empty((size, height, width), np.uint8), index
        return chunk[index - first]

    n = 0
    for index, _ in _read(segments, start, stop, decode_threads, into):
        n = index - first + 1
        if n == len(chunk):
            yield chunk
    if 0 < n < len(chunk):
        yield chunk[:n]


def load_frames(directory: str | Path, start: int = 0, stop: int | None = None) -> np.ndarray:
    """Frames ``[start, stop)`` of a camera folder as one ``(n, height, width)`` uint8 array.

    An empty range gives shape ``(0, height, width)`` (``(0, 0, 0)`` when no header is on disk).
    """
    segments = _segments(directory)
    stop = _stop(segments, start, stop)
    height, width = next(((s.height, s.width) for s in segments if s.width), (0, 0))
    chunks = read_chunks(segments, max(stop - start, 1), start, stop)
    return next(chunks, np.empty((0, height, width), np.uint8))
