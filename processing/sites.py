"""Diameter at several sites along the vessel: :func:`elps.processing.diameter.track_frames`
on N windows that tile the region of interest along the vessel's axis.

A contraction starts at a pacemaker and travels along the vessel; one diameter per frame
hides that. Each site is an axial window of the ROI (the whole frame by default), tracked on
its own with the same axis and settings, so each site's diameter is the median over its own
scan lines. ``elps.metrics.propagation`` turns the site traces into the wave's direction,
speed and origin.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from elps.errors import InputError
from elps.frames import read_chunks
from elps.processing.diameter import (
    Axis,
    TrackerSettings,
    detect_axis,
    track_frames,
    track_video,
)

SITE_COLUMNS = ("site", "frame")
"""Index levels of :func:`track_sites`'s table."""


def site_windows(
    shape: tuple[int, int], axis: Axis, n_sites: int, roi: tuple[int, int, int, int] | None
) -> list[tuple[int, int, int, int]]:
    """The ROI (x0, y0, x1, y1, ends exclusive; the whole frame by default) cut along the
    vessel's axis into ``n_sites`` windows of equal length (a pixel more for the first ones
    when it does not divide), in order of increasing position along the axis."""
    h, w = shape
    x0, y0, x1, y1 = roi if roi is not None else (0, 0, w, h)
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise InputError(f"roi: expected 0 <= x0 < x1 <= {w} and 0 <= y0 < y1 <= {h}, got {roi}")
    start, stop = (x0, x1) if axis == "horizontal" else (y0, y1)
    edges = start + np.round(np.linspace(0, stop - start, n_sites + 1)).astype(int)
    if np.any(np.diff(edges) < 1):
        raise InputError(
            f"n_sites: {n_sites} windows do not fit in {stop - start} px along the axis"
        )
    if axis == "horizontal":
        return [(int(a), y0, int(b), y1) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return [(x0, int(a), x1, int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _check_sites(n_sites: object) -> int:
    if isinstance(n_sites, bool) or not isinstance(n_sites, int | np.integer) or n_sites < 1:
        raise InputError(f"n_sites: expected a whole number of sites >= 1, got {n_sites!r}")
    return int(n_sites)


def _axis(first_frame: np.ndarray, axis: Axis | Literal["auto"]) -> Axis:
    if axis == "auto":
        return detect_axis(first_frame)
    if axis not in ("horizontal", "vertical"):
        raise InputError(f"axis: expected 'horizontal', 'vertical' or 'auto', got {axis!r}")
    return axis


def _stacked(
    tables: dict[int, pd.DataFrame],
    axis: Axis,
    windows: list[tuple[int, int, int, int]],
    um_per_px: float,
) -> pd.DataFrame:
    out = pd.concat(tables, names=list(SITE_COLUMNS))
    along = 0 if axis == "horizontal" else 1
    out.attrs.update(
        axis=axis,
        windows=windows,
        position_px=[(w[along] + w[along + 2]) / 2 for w in windows],
        um_per_px=float(um_per_px),
        units=dict(tables[0].attrs.get("units", {})),
    )
    return out


def track_sites(
    frames: np.ndarray,
    n_sites: int,
    um_per_px: float = 1.0,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 8,
    settings: TrackerSettings | None = None,
) -> pd.DataFrame:
    """Outer and inner diameter at ``n_sites`` positions along the vessel in each of (n, h, w)
    ``frames``: :func:`~elps.processing.diameter.track_frames` on each window of
    :func:`site_windows`, with ``n_lines`` scan lines per window.

    Returns the tracker's table for every site, stacked: index (``site``, ``frame``), sites
    numbered 0.. in order of increasing position along the axis. ``.attrs``: ``axis``,
    ``windows`` (each site's ROI), ``position_px`` (each window's centre along the axis,
    pixels from the frame's edge; times ``um_per_px`` for µm), ``um_per_px``, and ``units``
    (the tracker's).
    """
    n_sites = _check_sites(n_sites)
    stack = np.asarray(frames)
    if stack.ndim != 3 or stack.shape[0] == 0:
        raise InputError(f"frames: expected a (n, h, w) stack of frames, got shape {stack.shape}")
    axis = _axis(stack[0], axis)
    windows = site_windows(stack.shape[1:], axis, n_sites, roi)
    extra = {"settings": settings} if settings is not None else {}
    tables = {
        k: track_frames(stack, um_per_px, axis, window, n_lines, **extra)
        for k, window in enumerate(windows)
    }
    return _stacked(tables, axis, windows, um_per_px)


def track_video_sites(
    source: str | Path,
    n_sites: int,
    um_per_px: float = 1.0,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 8,
    settings: TrackerSettings | None = None,
    *,
    progress: bool | None = None,
    desc: str = "tracking sites",
) -> pd.DataFrame:
    """:func:`track_sites` on a video file, a TIFF stack or a run's camera folder, streamed:
    :func:`~elps.processing.diameter.track_video` once per site (each pass decodes the
    video again, so memory stays bounded however long the run). Same table; frames numbered
    from 0 in video order. ``progress`` and ``desc``: the tracker's bar, one per site."""
    n_sites = _check_sites(n_sites)
    first = next(read_chunks(source, 1))[0]
    axis = _axis(first, axis)
    windows = site_windows(first.shape, axis, n_sites, roi)
    extra = {"settings": settings} if settings is not None else {}
    tables = {
        k: track_video(
            source,
            um_per_px,
            axis,
            window,
            n_lines,
            progress=progress,
            desc=f"{desc} {k + 1}/{n_sites}",
            **extra,
        )
        for k, window in enumerate(windows)
    }
    return _stacked(tables, axis, windows, um_per_px)
