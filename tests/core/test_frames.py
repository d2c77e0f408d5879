"""Frame sources (elps.frames): TIFF stacks keep their frames and their depth."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import tifffile

from elps.frames import frame_count, read_chunks


def _stack(n: int, dtype) -> np.ndarray:
    """n frames of 48 x 64 px, frame k's column x at grey 40 k + x."""
    grey = 40 * np.arange(n)[:, None, None] + np.arange(64)[None, None, :]
    return np.broadcast_to(grey, (n, 48, 64)).astype(dtype)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_short_tifffile_stacks_are_read_as_their_frames(tmp_path, n, dtype):
    # tifffile writes a 3- or 4-frame grey stack as one page of 3 or 4 planes marked RGB;
    # it is read as 3 or 4 grey frames, not as one colour frame.
    frames = _stack(n, dtype)
    path = tmp_path / "stack.tif"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # tifffile's note on that layout
        tifffile.imwrite(path, frames)
    assert frame_count(path) == n
    chunks = list(read_chunks(path, chunk_frames=2))
    assert [len(c) for c in chunks] == [2] * (n // 2) + [1] * (n % 2)
    read = np.concatenate(chunks)
    assert read.dtype == frames.dtype
    np.testing.assert_array_equal(read, frames)


def test_a_colour_page_is_one_frame_of_its_luma(tmp_path):
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 1] = 200  # green: luma 0.587 x 200
    path = tmp_path / "colour.tif"
    tifffile.imwrite(path, rgb)
    assert frame_count(path) == 1
    (read,) = list(read_chunks(path))
    assert read.shape == (1, 48, 64)
    assert abs(int(read[0, 0, 0]) - round(0.587 * 200)) <= 1
