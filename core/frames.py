"""Frame sources for tracking: a run's camera folder of ``video_NNNN.avi`` segments (the video
store, :mod:`elps.video`), a multi-page TIFF stack (``cv2.imreadmulti``), or any video file
``cv2.VideoCapture`` reads, each streamed as grey uint8 chunks so that memory stays bounded."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from elps import video
from elps.errors import InputError

_TIFF_SUFFIXES = (".tif", ".tiff")


def _batches(frames: Iterable[np.ndarray], chunk_frames: int) -> Iterator[np.ndarray]:
    batch: list[np.ndarray] = []
    for frame in frames:
        batch.append(frame)
        if len(batch) == chunk_frames:
            yield np.stack(batch)
            batch = []
    if batch:
        yield np.stack(batch)


def _capture_frames(path: Path) -> Iterator[np.ndarray]:
    capture = video.open_capture(path)
    if not capture.isOpened():
        raise InputError(f"{path}: cannot be opened as a video (cv2.VideoCapture)")
    try:
        decoded = 0
        while True:
            ok, image = capture.read()
            if not ok:
                break
            decoded += 1
            yield video.gray(image)
        if decoded == 0:
            raise InputError(f"{path}: opened as a video but no frame decodes")
    finally:
        capture.release()


def _tiff_chunks(path: Path, chunk_frames: int) -> Iterator[np.ndarray]:
    total = frame_count(path)
    for start in range(0, total, chunk_frames):
        count = min(chunk_frames, total - start)
        ok, pages = cv2.imreadmulti(str(path), start, count, flags=cv2.IMREAD_GRAYSCALE)
        if not ok or len(pages) != count:
            raise InputError(f"{path}: pages {start}-{start + count - 1} cannot be read")
        yield np.stack(pages)


def frame_count(source: str | Path) -> int:
    """Frames in a video file, a multi-page TIFF or a run's camera/ folder (its complete
    frames on disk); 0 where a video container does not say."""
    path = Path(source)
    if path.is_dir():
        return video.count_frames(path)
    if not path.is_file():
        raise InputError(f"{path}: no such video file, TIFF or camera folder")
    if path.suffix.lower() in _TIFF_SUFFIXES:
        total = int(cv2.imcount(str(path), cv2.IMREAD_GRAYSCALE))
        if total == 0:
            raise InputError(f"{path}: cannot be read as a (multi-page) TIFF")
        return total
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise InputError(f"{path}: cannot be opened as a video (cv2.VideoCapture)")
        return max(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
    finally:
        capture.release()


def read_chunks(source: str | Path, chunk_frames: int = 256) -> Iterator[np.ndarray]:
    """Stream the grey frames of ``source`` as (k <= chunk_frames, h, w) uint8 stacks, in
    order: a run's camera/ folder of ``video_NNNN.avi`` segments (:func:`elps.video.read_chunks`),
    a multi-page TIFF (``cv2.imreadmulti``) or any video file ``cv2.VideoCapture`` reads."""
    if not (isinstance(chunk_frames, int | np.integer) and chunk_frames >= 1):
        raise InputError(f"chunk_frames: expected an integer >= 1, got {chunk_frames!r}")
    path = Path(source)
    if path.is_dir():
        yield from video.read_chunks(path, chunk_frames)
    elif not path.is_file():
        raise InputError(f"{path}: no such video file, TIFF or camera folder")
    elif path.suffix.lower() in _TIFF_SUFFIXES:
        yield from _tiff_chunks(path, chunk_frames)
    else:
        yield from _batches(_capture_frames(path), chunk_frames)
