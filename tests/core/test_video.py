"""Specifications of the segmented video store: round trip per codec, segments, drops, crashes."""

from __future__ import annotations

import shutil
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from elps.errors import InputError
from elps.video import (
    CODECS,
    VideoWriter,
    count_frames,
    load_frames,
    read_chunks,
    read_frames,
    segment_path,
    segments,
)

# max |decoded - written| grey levels: HuffYUV stores limited-range yuv422p, Y800 and FFV1
# are lossless
MAX_ERROR = {"Y800": 0, "HFYU": 1, "FFV1": 0, "MJPG": 40}
H, W = 120, 160


def _frames(n: int, seed: int = 0, height: int = H, width: int = W) -> np.ndarray:
    """Bright-field-like frames: smooth horizontal band pattern, a moving edge and noise."""
    rng = np.random.default_rng(seed)
    y = np.arange(height)[:, None]
    frames = []
    for i in range(n):
        base = 150 + 50 * np.sin(2 * np.pi * (y + i) / 40.0) * np.ones((1, width))
        base[: 10 + i % 50] -= 60
        frames.append(np.clip(base + rng.normal(0, 3, (height, width)), 0, 255))
    return np.array(frames).round().astype(np.uint8)


def _write(directory: Path, frames: np.ndarray, **kwargs: object) -> list[int | None]:
    n, height, width = frames.shape
    with VideoWriter(directory, 30.0, width, height, **kwargs) as writer:
        return [writer.write(f) for f in frames]


@pytest.mark.parametrize("codec", CODECS)
def test_round_trip_error_per_codec(tmp_path, codec):
    frames = _frames(12)
    _write(tmp_path, frames, codec=codec)
    decoded = load_frames(tmp_path)
    assert decoded.shape == frames.shape and decoded.dtype == np.uint8
    # gray streams are decoded straight into the chunks, colour ones converted into them
    chunks = list(read_chunks(tmp_path, chunk_frames=5))
    assert [len(c) for c in chunks] == [5, 5, 2]
    np.testing.assert_array_equal(np.concatenate(chunks), decoded)
    error = np.abs(decoded.astype(int) - frames).max()
    assert error <= MAX_ERROR[codec], f"{codec}: max error {error} grey levels"
    if codec == "MJPG":
        assert np.abs(decoded.astype(int) - frames).mean() < 3.0


@pytest.mark.parametrize("codec", CODECS)
def test_segments_decode_with_opencv_as_plain_avi(tmp_path, codec):
    frames = _frames(5)
    _write(tmp_path, frames, codec=codec)
    capture = cv2.VideoCapture(str(segment_path(tmp_path, 0)))
    assert capture.get(cv2.CAP_PROP_FRAME_COUNT) == 5
    assert capture.get(cv2.CAP_PROP_FRAME_WIDTH) == W
    assert capture.get(cv2.CAP_PROP_FRAME_HEIGHT) == H
    # rawvideo has no codec tag in FFmpeg's view, only its pixel format
    tag = cv2.CAP_PROP_CODEC_PIXEL_FORMAT if codec == "Y800" else cv2.CAP_PROP_FOURCC
    assert int(capture.get(tag)).to_bytes(4, "little").decode().upper() == codec
    ok, image = capture.read()
    assert ok and np.abs(image[..., 0].astype(int) - frames[0]).max() <= MAX_ERROR[codec]
    capture.release()


def test_segment_boundaries_and_ranges(tmp_path):
    frames = _frames(20)
    indices = _write(tmp_path, frames, codec="FFV1", segment_frames=7)
    assert indices == list(range(20))
    assert [p.name for p in sorted(tmp_path.iterdir())] == [
        "video_0000.avi",
        "video_0001.avi",
        "video_0002.avi",
    ]
    assert count_frames(tmp_path) == 20
    np.testing.assert_array_equal(load_frames(tmp_path), frames)
    got = list(read_frames(tmp_path, start=5, stop=16))
    assert [i for i, _ in got] == list(range(5, 16))
    np.testing.assert_array_equal(np.array([f for _, f in got]), frames[5:16])
    for start in (1, 6, 7, 13, 19):  # seeks inside and at the start of segments
        np.testing.assert_array_equal(load_frames(tmp_path, start, start + 1)[0], frames[start])
    assert load_frames(tmp_path, 18, 99).shape == (2, H, W)
    assert load_frames(tmp_path, 25).shape == (0, H, W)
    assert [(s.start, s.stop) for s in segments(tmp_path)] == [(0, 7), (7, 14), (14, 20)]
    chunks = list(read_chunks(tmp_path, chunk_frames=6, start=2, stop=17))
    assert [len(c) for c in chunks] == [6, 6, 3]  # chunks run across segment files
    np.testing.assert_array_equal(np.concatenate(chunks), frames[2:17])
    with pytest.raises(InputError, match="chunk_frames"):
        next(read_chunks(tmp_path, chunk_frames=0))
    one_thread = list(read_frames(tmp_path, 3, 12, decode_threads=1))
    np.testing.assert_array_equal(np.array([f for _, f in one_thread]), frames[3:12])


def test_full_queue_drops_frames_without_blocking_and_counts_them(tmp_path, encoder_gate):
    """The encoder held up on frame 0 (by the test's gate), a one-frame queue: frame 1 waits
    in the queue and the other 58 are refused at once, counted as dropped; every accepted
    frame is in the video."""
    frames = _frames(60)
    with VideoWriter(tmp_path, 30.0, W, H, codec="FFV1", queue_frames=1) as writer:
        indices = [writer.write(frames[0])]
        indices += encoder_gate.run_while_shut(lambda: [writer.write(f) for f in frames[1:]])
        dropped = writer.dropped_frames
    assert indices == [0, 1] + [None] * 58 and dropped == 58
    np.testing.assert_array_equal(load_frames(tmp_path), frames[:2])
    assert writer.frames_encoded == 2


def _complete_frames_by_index(path: Path, size: int) -> int:
    """Frames whose chunk ends within the first ``size`` bytes, from the file's idx1 index."""
    data = path.read_bytes()
    movi = data.index(b"movi")
    idx1 = data.index(b"idx1")
    (length,) = struct.unpack("<I", data[idx1 + 4 : idx1 + 8])
    entries = struct.iter_unpack("<4sIII", data[idx1 + 8 : idx1 + 8 + length])
    return sum(movi + offset + 8 + chunk <= size for _, _, offset, chunk in entries)


@pytest.mark.parametrize("codec", ["Y800", "HFYU", "MJPG"])
def test_truncated_segment_yields_only_its_complete_frames(tmp_path, codec):
    frames = _frames(10)
    _write(tmp_path / "full", frames, codec=codec)
    full = segment_path(tmp_path / "full", 0)
    data = full.read_bytes()
    sizes = np.linspace(0, data.index(b"idx1"), 9).astype(int)
    for size in [*sizes, *(sizes[1:] + 1)]:
        cut = tmp_path / f"cut{size}"
        cut.mkdir()
        segment_path(cut, 0).write_bytes(data[:size])
        expected = _complete_frames_by_index(full, size)
        assert count_frames(cut) == expected
        decoded = load_frames(cut)
        assert len(decoded) == expected
        if expected:
            assert np.abs(decoded.astype(int) - frames[:expected]).max() <= MAX_ERROR[codec]


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from elps.video import VideoWriter
    frames = np.load(sys.argv[2])
    writer = VideoWriter(sys.argv[1], 30.0, frames.shape[2], frames.shape[1],
                         codec=sys.argv[3], segment_frames=20)
    for frame in frames:
        assert writer.write(frame) is not None
    while writer.frames_encoded < len(frames):
        time.sleep(0.01)
    print("ready", flush=True)
    time.sleep(60)
    """
)


@pytest.mark.parametrize("codec", ["Y800", "HFYU"])
def test_killed_writer_leaves_closed_segments_readable(tmp_path, codec):
    # random 160x120 frames are ~27 kB in HuffYUV, 19 kB raw: the open segment's 15 frames
    # straddle FFmpeg's 256 KiB output buffer, so the file on disk ends inside a frame
    frames = np.random.default_rng(7).integers(0, 256, (55, H, W), dtype=np.uint8)
    np.save(tmp_path / "frames.npy", frames)
    camera = tmp_path / "camera"
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(camera), str(tmp_path / "frames.npy"), codec],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout.readline().strip() == "ready"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    n = count_frames(camera)
    assert 40 <= n < 55  # two closed segments; part of the open one
    decoded = load_frames(camera)
    assert len(decoded) == n
    assert np.abs(decoded.astype(int) - frames[:n]).max() <= MAX_ERROR[codec]
    assert cv2.VideoCapture(str(segment_path(camera, 1))).get(cv2.CAP_PROP_FRAME_COUNT) == 20


def test_bad_frames_and_arguments_are_refused(tmp_path):
    writer = VideoWriter(tmp_path, 30.0, W, H)
    with pytest.raises(InputError, match="uint8"):
        writer.write(np.zeros((H, W), np.float32))
    with pytest.raises(InputError, match=r"\(120, 160\)"):
        writer.write(np.zeros((W, H), np.uint8))
    writer.close()
    with pytest.raises(InputError, match="after close"):
        writer.write(np.zeros((H, W), np.uint8))
    with pytest.raises(InputError, match="already holds"):
        VideoWriter(tmp_path, 30.0, W, H)
    with pytest.raises(InputError, match="camera.codec"):
        VideoWriter(tmp_path / "x", 30.0, W, H, codec="XVID")
    with pytest.raises(InputError, match="segment_frames"):
        VideoWriter(tmp_path / "y", 30.0, W, H, segment_frames=0)
    with pytest.raises(InputError, match="camera folder"):
        count_frames(tmp_path / "missing")
    with pytest.raises(InputError, match="start"):
        load_frames(tmp_path, 5, 2)


def test_missing_segment_is_reported(tmp_path):
    _write(tmp_path, _frames(6), segment_frames=2)
    shutil.move(segment_path(tmp_path, 1), tmp_path / "elsewhere.avi")
    with pytest.raises(InputError, match="segments missing"):
        count_frames(tmp_path)


def test_waiting_write_never_drops(tmp_path):
    """The unpaced simulator waits for the encoder instead of losing frames."""
    from elps.video import VideoWriter, count_frames

    frame = np.full((48, 64), 100, np.uint8)
    with VideoWriter(tmp_path / "cam", 30, 64, 48, queue_frames=1) as writer:
        indices = [writer.write(frame, wait=True) for _ in range(40)]
    assert indices == list(range(40)) and writer.dropped_frames == 0
    assert count_frames(tmp_path / "cam") == 40
