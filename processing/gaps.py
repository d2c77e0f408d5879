"""Camera gaps: stretches of a run with no frame on disk (a camera that stalled, or was lost).

A gap is a time of at least ``min_gap_s`` (s, host time) between two consecutive frames of
``camera/frames``, between the first control tick and the first frame, or between the last
frame and the last tick (the camera lost for good, or until the run ended). Diameters, and
so shear stress, are missing there (``elps.processing.sync.to_ticks`` leaves ticks far from
a frame without one); processing lists the gaps in its notes and results
(``ProcessedRun.attrs["camera_gaps"]``) and the report warns of them. The acquisition writes
``camera`` events for the same stalls while the run goes on
(``elps.acquisition.hardware.capture.CaptureThread``); the gaps here are found from the
frames alone, so that they hold for killed runs and older runs too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from elps.processing.reader import RunData

MIN_GAP_S = 1.0
"""Shortest gap reported (s): the acquisition's stall time (``capture.STALL_S``), 30 frame
periods at 30 fps, far beyond a dropped frame or two."""

LISTED_GAPS = 10
"""Gaps listed one by one in the notes; the rest are counted."""


@dataclass(frozen=True)
class CameraGap:
    """No frame from ``start_s`` to ``end_s`` (s, host time since the run's start).

    ``start_s``: the last frame before the gap (the first tick, if the gap opens the run);
    ``end_s``: the first frame after it (the last tick, if no frame came again: ``lost``).
    ``missing_frames``: frames the camera's rate puts inside the gap (about).
    """

    start_s: float
    end_s: float
    missing_frames: int
    lost: bool

    @property
    def duration_s(self) -> float:
        """Length of the gap (s)."""
        return self.end_s - self.start_s

    def as_dict(self) -> dict[str, float | int | bool]:
        """The fields as a JSON-ready dict (``CameraGap(**d)`` makes it again)."""
        return asdict(self)


def camera_gaps(
    frame_t_s: Sequence[float] | np.ndarray,
    run_start_s: float,
    run_end_s: float,
    fps: float,
    *,
    min_gap_s: float = MIN_GAP_S,
) -> tuple[CameraGap, ...]:
    """The gaps of at least ``min_gap_s`` between frames arriving at ``frame_t_s`` (s, host
    time) in a run recorded from ``run_start_s`` to ``run_end_s`` (its first and last tick, s)
    by a camera at ``fps`` (frames/s). Frames outside the run's span and non-finite times are
    ignored; a run without frames is one gap, lost."""
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a finite rate > 0 frames/s, got {fps!r}")
    t = np.sort(np.asarray(frame_t_s, dtype=float))
    t = t[np.isfinite(t) & (t >= run_start_s) & (t <= run_end_s)]
    edges = np.concatenate([[run_start_s], t, [run_end_s]])
    gaps = []
    for i in np.flatnonzero(np.diff(edges) >= min_gap_s):
        start_s, end_s = float(edges[i]), float(edges[i + 1])
        lost = i + 1 == len(edges) - 1
        # frames due strictly between two frames; between a frame and the run's edge, all
        inside = round((end_s - start_s) * fps) - (0 < i < len(edges) - 2)
        gaps.append(CameraGap(start_s, end_s, max(0, inside), lost))
    return tuple(gaps)


def run_camera_gaps(run: RunData, *, min_gap_s: float = MIN_GAP_S) -> tuple[CameraGap, ...]:
    """The camera gaps of a run (``camera_gaps`` over its frames table, the span of its
    control stream and the camera rate in its metadata); none for a run without a camera or
    without ticks."""
    if run.frames is None or not len(run.control):
        return ()
    fps = float((run.metadata.get("camera") or {}).get("fps") or math.nan)
    t_ticks = run.control["t_host_s"].to_numpy()
    if not math.isfinite(fps):  # the frames' own median period (1 frame/s without one)
        t_frames = run.frames["t_host_s"].to_numpy()
        period = float(np.median(np.diff(t_frames))) if len(t_frames) > 1 else 0.0
        fps = 1.0 / period if period > 0 else 1.0
    return camera_gaps(
        run.frames["t_host_s"].to_numpy(), t_ticks[0], t_ticks[-1], fps, min_gap_s=min_gap_s
    )


def _gap_text(gap: CameraGap) -> str:
    end = "the end of the run (camera lost)" if gap.lost else f"{gap.end_s:.2f} s"
    return f"{gap.start_s:.2f} s to {end}, {gap.duration_s:.2f} s, ~{gap.missing_frames} frames"


def gap_notes(gaps: Sequence[CameraGap]) -> list[str]:
    """One note per gap (the first ``LISTED_GAPS``; the rest counted in one more)."""
    notes = [f"camera gap: no frame from {_gap_text(g)}" for g in gaps[:LISTED_GAPS]]
    if len(gaps) > LISTED_GAPS:
        notes.append(f"camera gaps: {len(gaps) - LISTED_GAPS} more")
    return notes


def gap_warning(gaps: Sequence[CameraGap]) -> str | None:
    """One sentence for the report's quality warnings, or None without gaps."""
    if not gaps:
        return None
    longest = max(gaps, key=lambda g: g.duration_s)
    total_s = sum(g.duration_s for g in gaps)
    lost = " the camera was lost before the end of the run;" if gaps[-1].lost else ""
    return (
        f"{len(gaps)} camera gap(s) without frames ({total_s:.2f} s in all;{lost} the longest "
        f"from {_gap_text(longest)}): no diameter or shear stress there"
    )
