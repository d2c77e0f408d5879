"""Frame sources for tracking: a run's camera folder of ``video_NNNN.avi`` segments (the video
store, :mod:`elps.video`), a multi-page TIFF stack (tifffile), or any video file
``cv2.VideoCapture`` reads, each streamed as grey chunks so that memory stays bounded.

Video files decode to uint8. TIFF pages keep their depth: 8-bit pages are uint8, 12- and
16-bit pages uint16 (levels as stored, not rescaled), so that a tracker sees every grey level
the camera recorded; colour pages are turned to their luma. A file of one page whose samples
are stored as separate planes is a stack of that many grey frames: tifffile writes a 3- or
4-frame grey stack (``tifffile.imwrite(path, frames)``) as one page of 3 or 4 planes, marked RGB,
unless told otherwise (a colour camera interleaves its samples)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
import tifffile

from elps import video
from elps.errors import InputError

_TIFF_SUFFIXES = (".tif", ".tiff")
_CV2_GREY_ANY_DEPTH = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH
CAMERA_STACK = "video.tif"
"""A run's camera folder holds its frames either as video segments (:mod:`elps.video`, 8-bit)
or as this one multi-page TIFF (uint16 frames of an imported 12- or 16-bit recording, which
the 8-bit video store cannot hold; docs/run_directory.md)."""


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


def _grey(path: Path, index: int, image: np.ndarray) -> np.ndarray:
    if image.ndim == 3 and image.shape[-1] in (3, 4):
        image = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)
    if image.ndim != 2:
        raise InputError(f"{path}: page {index} has shape {image.shape}; expected a grey image")
    if image.dtype not in (np.uint8, np.uint16):
        raise InputError(
            f"{path}: page {index} holds {image.dtype} samples; expected 8- to 16-bit unsigned "
            "grey (uint8 or uint16)"
        )
    return image


def _planes_are_frames(pages: tifffile.TiffPages) -> bool:
    """A single page of separate sample planes: a short grey stack (module docstring)."""
    if len(pages) != 1:
        return False
    page = pages[0]
    return page.planarconfig == tifffile.PLANARCONFIG.SEPARATE and page.samplesperpixel > 1


def tiff_page(path: Path, index: int, page: tifffile.TiffPage) -> np.ndarray:
    """Page ``index`` of the TIFF at ``path`` as (h, w) uint8 or uint16 grey (colour pages:
    their luma, at their own depth); an :class:`InputError` for any other sample type. A
    compression tifffile cannot decode on its own (LZW, JPEG need imagecodecs) is decoded by
    OpenCV's libtiff, at its depth."""
    try:
        image = page.asarray()
    except ValueError:  # no decoder for its compression in tifffile alone
        image = _cv2_pages(path, index, 1)[0]
    if page.planarconfig == tifffile.PLANARCONFIG.SEPARATE and image.ndim == 3:
        image = np.moveaxis(image, 0, -1)  # colour planes, interleaved for the luma
    return _grey(path, index, image)


def _cv2_pages(path: Path, start: int, count: int) -> list[np.ndarray]:
    ok, pages = cv2.imreadmulti(str(path), start, count, flags=_CV2_GREY_ANY_DEPTH)
    if not ok or len(pages) != count:
        raise InputError(f"{path}: pages {start}-{start + count - 1} cannot be decoded")
    return list(pages)


def _open_tiff(path: Path) -> tifffile.TiffFile:
    try:
        return tifffile.TiffFile(path)
    except (tifffile.TiffFileError, ValueError, OSError) as exc:
        raise InputError(f"{path}: cannot be read as a (multi-page) TIFF ({exc})") from None


def _same_size(path: Path, index: int, image: np.ndarray, shape: tuple[int, ...]) -> None:
    if image.shape != shape:
        raise InputError(
            f"{path}: page {index} is {image.shape[1]}x{image.shape[0]} px, page 0 "
            f"{shape[1]}x{shape[0]} px; expected every frame the same size"
        )


def _tiff_chunks(path: Path, chunk_frames: int) -> Iterator[np.ndarray]:
    with _open_tiff(path) as tif:
        pages = tif.pages
        total = len(pages)
        if total == 0:
            raise InputError(f"{path}: a TIFF with no page; expected at least one frame")
        if _planes_are_frames(pages):
            planes = pages[0].asarray()
            for start in range(0, len(planes), chunk_frames):
                yield np.stack(
                    [_grey(path, 0, plane) for plane in planes[start : start + chunk_frames]]
                )
            return
        first = tiff_page(path, 0, pages[0])
        try:
            pages[0].asarray()
            native = True
        except ValueError:  # its compression is decoded by OpenCV, in chunks (tiff_page)
            native = False
        for start in range(0, total, chunk_frames):
            count = min(chunk_frames, total - start)
            if native:
                images = [tiff_page(path, i, pages[i]) for i in range(start, start + count)]
            else:
                images = _cv2_pages(path, start, count)
            for i, image in enumerate(images):
                images[i] = _grey(path, start + i, image)
                _same_size(path, start + i, images[i], first.shape)
            yield np.stack(images)


def frame_count(source: str | Path) -> int:
    """Frames in a video file, a multi-page TIFF or a run's camera/ folder (its complete
    frames on disk); 0 where a video container does not say."""
    path = Path(source)
    if path.is_dir():
        return video.count_frames(path)
    if not path.is_file():
        raise InputError(f"{path}: no such video file, TIFF or camera folder")
    if path.suffix.lower() in _TIFF_SUFFIXES:
        with _open_tiff(path) as tif:
            total = len(tif.pages)
            if _planes_are_frames(tif.pages):
                total = tif.pages[0].samplesperpixel
        if total == 0:
            raise InputError(f"{path}: a TIFF with no page; expected at least one frame")
        return total
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise InputError(f"{path}: cannot be opened as a video (cv2.VideoCapture)")
        return max(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
    finally:
        capture.release()


def read_chunks(source: str | Path, chunk_frames: int = 256) -> Iterator[np.ndarray]:
    """Stream the grey frames of ``source`` as (k <= chunk_frames, h, w) stacks, in order: a
    run's camera/ folder of ``video_NNNN.avi`` segments (:func:`elps.video.read_chunks`) or any
    video file ``cv2.VideoCapture`` reads (uint8), a multi-page TIFF (tifffile; uint8 or
    uint16 as stored, module docstring)."""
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
