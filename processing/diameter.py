"""Outer and inner vessel diameter from bright-field video, frame by frame.

Method (docs/diameter.md describes it in full, with figures and measured accuracy):

1. Scan lines. ``n_lines`` bands of ``band_px`` pixels, spread evenly along the vessel axis
   inside the region of interest, are each averaged along the axis into one intensity
   profile across the vessel. The axis is the one given, or the one :func:`detect_axis`
   finds on the first frame.
2. Coarse vessel, lumen first. On each line (averaged with its two neighbours along the
   axis), the dark bands; the lumen is a bright stretch between two bands with no band
   inside it nearly as deep as they are, and the vessel's walls are those two bands: a dark
   object outside a wall (suture, pin, hair, bubble, cannula) with background between it and
   the wall is not one of them while the wall lies between it and the lumen. Of the possible
   pairs, the one whose bands are alike, have background outside and the dimmer lumen inside,
   and enclose a wide lumen (:func:`_lumen_walls`); each wall's coarse outer edge is where its
   band meets the background. A line without a lumen (a closed vessel) falls back to the
   strongest bright-to-dark edge at least ``min_diameter_px`` left of the strongest
   dark-to-bright edge. For each wall, the straight course along the axis that the most lines
   lie on (within ``coarse_tolerance_fraction`` of the profile; proposed by pairs of lines)
   is the wall's: lines that cross a pin or a bubble lie elsewhere. A least-squares line
   through those lines' edges gives every line a coarse edge.
3. Outer edges. Within ``search_fraction`` of the coarse diameter (at least
   ``min_search_px``) of each coarse edge, the outermost falling (low side) / rising (high
   side) derivative extremum that reaches ``edge_fraction`` of the window's strongest,
   refined to sub-pixel position by the vertex of the parabola through the three samples
   around it. For a blurred step this is where the profile crosses half-way from background
   to wall: the edge itself, at any blur. This is the wall's own boundary; a much fainter
   layer outside it (adventitia) is not counted in: it is resolved only in sharp focus
   (docs/diameter.md, "Where is the outer boundary?"). Lines whose two outer edges differ in
   contrast by more than ``min_edge_balance`` allows are dropped (a wall out of view). Under
   blur the inner edge's lobe pulls the outer peak outwards; that shift is computed from the
   two edges' heights, their distance and the blur (from the outer lobes) and removed
   (:func:`_deblend`). In a stack whose walls are less than ``_FIT_BLUR_RATIO`` widths of
   the image's blur thick (defocus), each frame's wall profile, averaged over the lines, is
   fitted with a wall of unknown edges, levels and linear shading convolved with a Gaussian
   (:func:`_fitted_walls`), which places both edges of that wall.
4. Inner edges. None on a line whose lumen is closed (``closed_lumen_fraction``). Walking
   out from each line's centre, the first sample darker than the
   lumen (median grey of the central quarter on that side) by ``inner_level_fraction`` of the
   lumen-to-wall contrast; then the nearest rising-gradient peak within ``inner_refine_px``,
   parabola-refined, taken at a derivative scale of ``inner_sigma_wall_fraction`` of the
   line's wall rounded up to a multiple of 0.25 px below ``edge_sigma_px`` (within
   [``min_inner_sigma_px``, ``edge_sigma_px``]): the wall brightens towards the lumen before
   the step into it, and a wider derivative merges the two into one peak inside the wall.
   In stacks where the lumen's texture is strong against the wall's step (low clarity),
   specks of texture stop the walk: there each wall's inner edge is the optimal path along
   the axis through the lines' rising edges (dynamic programming, :func:`_inner_path`) that
   keeps the wall's thickness. Thin walls have both edges freed of each other's pull.
5. Robust combination. Per frame, Siegel's repeated-median line through the per-line
   diameters along the axis (a tapering vessel is not an outlier; up to half of the lines
   may be wrong); lines further than ``outlier_mad`` robust sigmas from it are rejected; the
   inliers, moved along that line to the middle of the scanned length, are averaged. The
   tilt of the vessel, from a least-squares line through the inlier centres, turns widths
   measured across the scan lines into diameters perpendicular to the vessel (divided by
   sqrt(1 + slope^2)). Too few agreeing lines (``min_line_fraction``) or too faint edges
   (``min_edge_snr``) give NaN.
6. Temporal consistency. A frame whose diameter departs from both neighbours, in the same
   direction, by more than ``jump_mad`` robust sigmas of the frame-to-frame change is a
   jump: flagged with its confidence halved (``jumps="flag"``) or set to NaN
   (``jumps="reject"``). A steep but monotonic change (a contraction) is not a jump. Each
   wall's position is tested the same way (a wall that jumps onto something else for a frame
   while the diameter hides it). An optional centred running median over ``smooth_frames``
   frames (off by default).

Confidence per frame: the fraction of the lines that agree, times an edge-contrast score
(the outer edges' gradient over the derivative's noise, saturating at ``full_contrast_snr``).
Positions are continuous pixel coordinates in which pixel ``i`` spans ``[i, i + 1)``, the
convention of :func:`elps.acquisition.sim.camera.edge_positions_px`.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pandas as pd
from scipy.special import ndtr
from tqdm.auto import tqdm

from elps import video
from elps.errors import InputError
from elps.frames import frame_count, read_chunks

log = logging.getLogger(__name__)

Axis = Literal["horizontal", "vertical"]

_MAD_TO_SIGMA = 1.4826
"""Scale from a median absolute deviation to a normal standard deviation."""


_INNER_SCALE_STEP_PX = 0.25
"""Spacing of the derivative scales tried for inner edges (step 4), pixels."""

COLUMNS_UNITS = {
    "outer_diameter": "um",
    "inner_diameter": "um",
    "confidence": "1",
    "inner_confidence": "1",
    "center": "um",
    "tilt_deg": "deg",
    "n_lines_outer": "1",
    "n_lines_inner": "1",
    "outer_spread": "um",
    "inner_spread": "um",
    "edge_snr": "1",
    "jump": "bool",
    "inner_missing_reason": "code",
}
"""Columns of the tables of :func:`track_frames` / :func:`track_video` and their units ("um"
reads "px" when ``um_per_px`` is 1). ``center`` is the vessel's centreline across the axis
(from the left / top image edge); ``*_spread`` the robust sigma of the per-line diameters
about their trend; ``n_lines_*`` the lines that agree; ``edge_snr`` the outer edges' gradient
over the noise; ``jump`` the temporal-consistency flag; ``inner_missing_reason`` why
``inner_diameter`` is NaN (:data:`INNER_MISSING_REASONS`; 0 where it is measured)."""

INNER_MEASURED, INNER_NO_VESSEL, INNER_LUMEN_CLOSED, INNER_EDGES_DISAGREE, INNER_JUMP = range(5)
INNER_MISSING_REASONS = {
    INNER_MEASURED: "measured",
    INNER_NO_VESSEL: "no vessel: the outer diameter is not measured either",
    INNER_LUMEN_CLOSED: "lumen closed: the walls meet (no lumen brighter than the wall)",
    INNER_EDGES_DISAGREE: "lumen open but too few scan lines agree on its edges",
    INNER_JUMP: "rejected as a temporal jump (TrackerSettings.jumps='reject')",
}
"""Codes of the ``inner_missing_reason`` column and their meaning."""


@dataclass(frozen=True)
class TrackerSettings:
    """Parameters of the method (module docstring, steps 1-6); defaults suit 50-400 px vessels.

    band_px: pixels averaged along the axis per scan line.
    edge_sigma_px: Gaussian width across the vessel of the derivative (and of the smoothing
        used for inner edges), pixels.
    edge_fraction: an outer-edge extremum counts if it reaches this fraction of the strongest
        one in its window.
    search_fraction: outer search windows reach this fraction of the coarse diameter either
        side of the coarse edges ...
    min_search_px: ... and at least this many pixels.
    coarse_tolerance_fraction: a line's coarse edge agrees with a straight course along the
        axis within this fraction of the profile's length.
    min_diameter_px: narrowest vessel looked for (a pin is narrower), pixels.
    inner_level_fraction: fraction of the lumen-to-wall contrast below the lumen that marks
        the wall when walking out from the centre.
    inner_refine_px: radius of the search for the rising-gradient peak of an inner edge.
    inner_sigma_wall_fraction: the rising gradient of an inner edge is taken at the smallest
        of the scales ``edge_sigma_px``, ``edge_sigma_px`` - 0.25, ... not below this fraction
        of the line's wall (outer edge to the level crossing) ...
    min_inner_sigma_px: ... and not below this scale, pixels.
    min_wall_px: thinnest wall looked for (inner edges lie at least this far inside).
    thin_wall_px: walls thinner than this (outer edge to the inner level crossing) have their
        outer edge taken at ``min_inner_sigma_px`` (the inner edge's lobe is within reach).
    outlier_mad: lines further than this many robust sigmas from the frame's trend are
        rejected.
    min_spread_px: floor of that robust sigma, pixels (noise-free frames have a sigma of 0).
    min_line_fraction: a frame where fewer than this fraction of the lines (and fewer than
        2) agree gives NaN.
    min_edge_snr: frames whose edge SNR is below this (no vessel in view) give NaN.
    min_edge_balance: a line whose weaker outer edge has less than this fraction of the
        stronger one's gradient is not measured (one wall out of view, a pin).
    full_contrast_snr: edge SNR at which the contrast score reaches 1.
    closed_lumen_fraction: a frame whose lumen is brighter than its walls by less than this
        fraction of the background's contrast to them (median over the lines) has its inner
        diameter missing because the lumen is closed (``inner_missing_reason``).
    jump_mad: temporal jump threshold, robust sigmas of the frame-to-frame change.
    jumps: "flag" (keep the value, halve the confidence) or "reject" (NaN).
    smooth_frames: centred running-median window over frames; 0 or 1: no smoothing.
    """

    band_px: int = 8
    edge_sigma_px: float = 1.5
    edge_fraction: float = 0.5
    search_fraction: float = 0.05
    min_search_px: float = 6.0
    coarse_tolerance_fraction: float = 0.01
    min_diameter_px: float = 20.0
    inner_level_fraction: float = 0.3
    inner_refine_px: int = 3
    inner_sigma_wall_fraction: float = 0.1
    min_inner_sigma_px: float = 0.75
    min_wall_px: float = 3.0
    thin_wall_px: float = 6.0
    outlier_mad: float = 3.5
    min_spread_px: float = 0.5
    min_line_fraction: float = 0.25
    min_edge_snr: float = 4.0
    min_edge_balance: float = 0.35
    full_contrast_snr: float = 10.0
    closed_lumen_fraction: float = 0.15
    jump_mad: float = 6.0
    jumps: Literal["flag", "reject"] = "flag"
    smooth_frames: int = 0

    def __post_init__(self) -> None:
        positive = (
            "band_px",
            "edge_sigma_px",
            "search_fraction",
            "min_search_px",
            "coarse_tolerance_fraction",
            "min_diameter_px",
            "inner_refine_px",
            "inner_sigma_wall_fraction",
            "min_inner_sigma_px",
            "thin_wall_px",
            "outlier_mad",
            "min_spread_px",
            "min_edge_snr",
            "full_contrast_snr",
            "closed_lumen_fraction",
            "jump_mad",
        )
        for name in positive:
            value = getattr(self, name)
            if not (np.isscalar(value) and value > 0):
                raise InputError(f"TrackerSettings.{name}: expected > 0, got {value!r}")
        for name in (
            "edge_fraction",
            "inner_level_fraction",
            "min_edge_balance",
            "min_line_fraction",
        ):
            value = getattr(self, name)
            if not (np.isscalar(value) and 0 < value <= 1):
                raise InputError(f"TrackerSettings.{name}: expected in (0, 1], got {value!r}")
        for name in ("band_px", "inner_refine_px", "smooth_frames"):
            if not isinstance(getattr(self, name), int | np.integer):
                raise InputError(f"TrackerSettings.{name}: expected an integer")
        for name in ("min_wall_px", "smooth_frames"):
            value = getattr(self, name)
            if not (np.isscalar(value) and value >= 0):
                raise InputError(f"TrackerSettings.{name}: expected >= 0, got {value!r}")
        if self.jumps not in ("flag", "reject"):
            raise InputError(
                f"TrackerSettings.jumps: expected 'flag' or 'reject', got {self.jumps!r}"
            )


@dataclass(frozen=True)
class ScanGeometry:
    """Where the scan lines lie in the image.

    ``axis`` is the vessel's direction; ``line_start_px`` (L,) the first pixel of each band
    along the axis (a row for a vertical vessel, a column for a horizontal one), each band
    ``band_px`` wide; ``cross_start_px`` / ``cross_stop_px`` bound the profiles across the
    vessel (the ROI, stop exclusive).
    """

    axis: Axis
    line_start_px: np.ndarray
    band_px: int
    cross_start_px: int
    cross_stop_px: int

    @property
    def line_center_px(self) -> np.ndarray:
        """(L,) position of each scan line along the vessel axis, continuous pixels."""
        return self.line_start_px + self.band_px / 2.0


@dataclass(frozen=True)
class LineEdges:
    """Per-line edges of a stack of frames, for overlays and diagnostics.

    Positions (n_frames, n_lines) are across the vessel, continuous image coordinates (pixel
    ``i`` spans ``[i, i + 1)``; x for a vertical vessel, y for a horizontal one); "low" is the
    side nearer to 0. NaN where an edge was not found. ``outer_inlier`` / ``inner_inlier``
    mark the lines kept by the robust combination; ``per_frame`` holds the frame values in
    pixels before the temporal step.
    """

    geometry: ScanGeometry
    outer_low_px: np.ndarray
    outer_high_px: np.ndarray
    inner_low_px: np.ndarray
    inner_high_px: np.ndarray
    outer_inlier: np.ndarray
    inner_inlier: np.ndarray
    per_frame: pd.DataFrame = field(repr=False)


def _check_frames(frames: np.ndarray) -> np.ndarray:
    if not isinstance(frames, np.ndarray):
        raise InputError(
            f"frames: expected a numpy array (n, h, w) of uint8 or uint16, got {type(frames)}"
        )
    if frames.dtype not in (np.uint8, np.uint16):
        raise InputError(
            f"frames: expected dtype uint8 (8-bit grey) or uint16 (12- or 16-bit grey), "
            f"got {frames.dtype}"
        )
    if frames.ndim == 2:
        frames = frames[None]
    if frames.ndim != 3 or min(frames.shape) == 0:
        raise InputError(f"frames: expected shape (n, h, w) with n, h, w > 0, got {frames.shape}")
    return frames


def _gaussian(profiles: np.ndarray, sigma_px: float, order: int) -> np.ndarray:
    """Gaussian (order 0) or Gaussian-derivative (order 1) filter along the last axis."""
    radius = max(1, int(np.ceil(4 * sigma_px)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-(x**2) / (2 * sigma_px**2))
    g /= g.sum()
    kernel = g if order == 0 else x / sigma_px**2 * g  # cv2 correlates: this is d/dx
    flat = np.ascontiguousarray(profiles, dtype=np.float32).reshape(-1, profiles.shape[-1])
    out = cv2.filter2D(
        flat, cv2.CV_32F, kernel.astype(np.float32)[None, :], borderType=cv2.BORDER_REPLICATE
    )
    return out.reshape(profiles.shape)


def _gaussian_span(profiles: np.ndarray, sigma_px: float, x0: int, x1: int) -> np.ndarray:
    """Gaussian derivative of (n, L, X) ``profiles`` over samples [x0, x1) only: the filter
    runs on that span plus its kernel's reach, so the values equal those of
    ``_gaussian(profiles, sigma_px, 1)[..., x0:x1]``."""
    reach = max(1, int(np.ceil(4 * sigma_px)))
    lo, hi = max(0, x0 - reach), min(profiles.shape[-1], x1 + reach)
    return _gaussian(profiles[..., lo:hi], sigma_px, order=1)[..., x0 - lo : x1 - lo]


def _derivative_noise_gain(sigma_px: float) -> float:
    """Standard deviation of the Gaussian-derivative output per unit white input noise."""
    radius = max(1, int(np.ceil(4 * sigma_px)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-(x**2) / (2 * sigma_px**2))
    return float(np.linalg.norm(x / sigma_px**2 * g / g.sum()))


_AXIS_LINES = 16
"""Scan lines laid along each candidate direction by :func:`detect_axis`."""


def detect_axis(frame: np.ndarray, sigma_px: float = 2.0) -> Axis:
    """The vessel's direction in a (h, w) uint8 or uint16 frame: "vertical" or "horizontal".

    The vessel is the structure with a lumen: scan lines are laid along each direction in
    turn and the lumen found on each (step 2 of the method); the direction along which more
    lines agree on the lumen's width (within 10 % of their median) is the vessel's, if they
    are at least half the lines and 3 more than along the other. A cannula's tie or a pin
    across the vessel is one dark band, with no lumen. Otherwise (a closed vessel, thin
    low-contrast walls whose lumen is found on few lines, no vessel), the gradient energy of the
    frame's two projections decides: a vertical vessel makes the column means vary strongly
    across x while the row means hardly vary (the projections' mean slopes removed, so a
    linear illumination gradient does not count); ``sigma_px`` is that derivative's scale.
    """
    frames = _check_frames(np.asarray(frame))[:1]
    agreeing = {}
    for axis in ("vertical", "horizontal"):
        geometry = scan_geometry(frames.shape[1:], axis, None, _AXIS_LINES, _DEFAULT.band_px)
        profiles = _band_profiles(frames, geometry)
        low, high = _lumen_walls(profiles, _DEFAULT.min_diameter_px, _BAND_FRACTION)
        width = (high - low)[0]
        typical = np.median(width[np.isfinite(width)]) if np.isfinite(width).any() else np.nan
        with np.errstate(invalid="ignore"):
            agreeing[axis] = int((np.abs(width - typical) <= 0.1 * typical).sum())
    vertical, horizontal = agreeing["vertical"], agreeing["horizontal"]
    if max(vertical, horizontal) >= _AXIS_LINES // 2 and abs(vertical - horizontal) >= 3:
        found: Axis = "vertical" if vertical > horizontal else "horizontal"
        log.debug("lines agreeing on a lumen: vertical %d, horizontal %d", vertical, horizontal)
        return found
    image = frames[0].astype(np.float32)
    energy = []
    for axis in (0, 1):  # axis 0: column means, a profile across x (vertical vessel)
        slope = _gaussian(image.mean(axis=axis)[None], sigma_px, order=1)[0]
        energy.append(float(np.var(slope)))
    found = "vertical" if energy[0] >= energy[1] else "horizontal"
    log.debug("projection gradient energy across x %.3g, across y %.3g: %s", *energy, found)
    return found


def scan_geometry(
    shape: tuple[int, int],
    axis: Axis,
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    band_px: int = 8,
) -> ScanGeometry:
    """Lay ``n_lines`` bands of ``band_px`` pixels evenly along ``axis`` inside ``roi``.

    ``shape`` is the frame's (h, w); ``roi`` is (x0, y0, x1, y1) pixels, ends exclusive (the
    whole frame when None).
    """
    h, w = shape
    if axis not in ("horizontal", "vertical"):
        raise InputError(f"axis: expected 'auto', 'horizontal' or 'vertical', got {axis!r}")
    if not isinstance(n_lines, int | np.integer) or n_lines < 1:
        raise InputError(f"n_lines: expected an integer >= 1, got {n_lines!r}")
    try:
        x0, y0, x1, y1 = (0, 0, w, h) if roi is None else (int(v) for v in roi)
    except (TypeError, ValueError) as error:
        raise InputError(f"roi: expected (x0, y0, x1, y1) integers, got {roi!r}") from error
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise InputError(
            f"roi: expected (x0, y0, x1, y1) with 0 <= x0 < x1 <= {w} and "
            f"0 <= y0 < y1 <= {h}, got {roi!r}"
        )
    along = (y0, y1) if axis == "vertical" else (x0, x1)
    cross = (x0, x1) if axis == "vertical" else (y0, y1)
    if along[1] - along[0] < band_px:
        raise InputError(
            f"roi: {along[1] - along[0]} px along the vessel, expected >= band_px ({band_px})"
        )
    if cross[1] - cross[0] < 16:
        raise InputError(f"roi: {cross[1] - cross[0]} px across the vessel, expected >= 16")
    starts = np.linspace(along[0], along[1] - band_px, n_lines).round().astype(np.intp)
    return ScanGeometry(axis, starts, band_px, cross[0], cross[1])


def _band_profiles(frames: np.ndarray, geometry: ScanGeometry) -> np.ndarray:
    """(n, L, X) float32: each band's mean along the axis, X across the vessel (ROI only).

    For a horizontal vessel each band is transposed (cv2.transpose) so that it is summed
    over rows as for a vertical one: numpy sums short strided rows several times slower.
    """
    b = geometry.band_px
    c0, c1 = geometry.cross_start_px, geometry.cross_stop_px
    n, n_lines = frames.shape[0], geometry.line_start_px.size
    if geometry.axis == "vertical":
        bands = np.stack(
            [frames[:, start : start + b, c0:c1] for start in geometry.line_start_px], axis=1
        )
    else:
        bands = np.empty((n, n_lines, b, c1 - c0), frames.dtype)
        for k, frame in enumerate(frames):
            for i, start in enumerate(geometry.line_start_px):
                cv2.transpose(frame[c0:c1, start : start + b], dst=bands[k, i])
    out = np.empty((n, n_lines, c1 - c0), np.float32)
    wide = frames.dtype == np.uint16 or b > 257  # a uint16 sum would overflow
    total = bands.sum(axis=2, dtype=np.uint32 if wide else np.uint16)
    np.multiply(total, np.float32(1.0 / b), out=out, casting="unsafe")
    return out


def _parabolic(values: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Sub-sample position of the extremum at ``idx``: vertex of the parabola through
    samples idx-1, idx, idx+1 (offset clipped to +-0.5)."""
    i = np.clip(idx, 1, values.shape[-1] - 2)[..., None]
    y0, y1, y2 = (np.take_along_axis(values, i + k, axis=-1)[..., 0] for k in (-1, 0, 1))
    denom = y0 - 2 * y1 + y2
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(denom != 0, 0.5 * (y0 - y2) / denom, 0.0)
    return i[..., 0] + np.clip(offset, -0.5, 0.5)


def _outermost_peak(
    strength: np.ndarray, lo: np.ndarray, hi: np.ndarray, fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """First (lowest-index) local maximum of ``strength`` (n, L, U) in [lo, hi) (n, L) that
    reaches ``fraction`` of the window's largest maximum (which must be > 0).

    Returns (sub-sample position, strength at the peak); NaN / 0 where there is none.
    """
    u = np.arange(strength.shape[-1])
    peak = np.zeros(strength.shape, bool)
    peak[..., 1:-1] = (strength[..., 1:-1] >= strength[..., :-2]) & (
        strength[..., 1:-1] > strength[..., 2:]
    )
    peak &= (u >= lo[..., None]) & (u < hi[..., None])
    best = np.where(peak, strength, 0.0).max(axis=-1)
    peak &= strength >= np.maximum(fraction * best, np.finfo(np.float32).tiny)[..., None]
    idx = np.argmax(peak, axis=-1)
    found = peak.any(axis=-1)
    pos = np.where(found, _parabolic(strength, idx), np.nan)
    value = np.where(found, np.take_along_axis(strength, idx[..., None], axis=-1)[..., 0], 0.0)
    return pos, value


def _first_below(
    profile: np.ndarray, start: np.ndarray, stop: np.ndarray, level: np.ndarray
) -> np.ndarray:
    """Walking down from index ``start`` to ``stop`` (exclusive), the first index where
    ``profile`` (n, L, U) is below ``level`` (n, L); -1 if it never is (or is at ``start``)."""
    u = np.arange(profile.shape[-1])
    below = (u <= start[..., None]) & (u > stop[..., None]) & (profile < level[..., None])
    idx = profile.shape[-1] - 1 - np.argmax(below[..., ::-1], axis=-1)
    return np.where(below.any(axis=-1) & (idx < start), idx, -1)


def _wall_band(side: np.ndarray, lo: np.ndarray, hi: np.ndarray, sigma_px: float) -> np.ndarray:
    """The dark band of one wall in ``side`` (n, L, U), the smoothed profile in the wall's
    inward coordinate u, whose outer edge the window [lo, hi) (n, L) is searched for.

    The band's darkest sample lies in the window's inner half (past its middle, the coarse
    edge: no further, so that a textured lumen darker than a faint wall is not taken); the
    background level is the brightest sample of the window's outer half. Walking
    out from the darkest sample, the band ends where the profile is back above half-way
    between the two: a dark object beyond that (a suture, a pin, a bubble, a cannula) has
    background between it and the wall and is not the wall. Returns the first u the outer
    edge may lie at: the band's end less the derivative's reach.
    """
    u = np.arange(side.shape[-1])
    middle = 0.5 * (lo + hi)
    inner_half = (u >= middle[..., None]) & (u < hi[..., None])
    dark = np.argmin(np.where(inner_half, side, np.inf), axis=-1)
    wall = np.take_along_axis(side, dark[..., None], axis=-1)[..., 0]
    outer_half = (u >= lo[..., None]) & (u < middle[..., None])
    background = np.where(outer_half, side, -np.inf).max(axis=-1)
    level = 0.5 * (wall + background)
    bright = (u < dark[..., None]) & (side > level[..., None])
    end = side.shape[-1] - 1 - np.argmax(bright[..., ::-1], axis=-1)
    end = np.where(bright.any(axis=-1), end, 0)
    return np.maximum(end - int(np.ceil(2 * sigma_px)), 0)


def _peak_near(strength: np.ndarray, centre: np.ndarray, radius: int) -> np.ndarray:
    """Sub-sample position of the local maximum of ``strength`` (n, L, U) nearest to index
    ``centre`` (n, L) within ``radius`` samples (the window's largest value if it holds no
    local maximum), parabola-refined; NaN where ``centre`` < 0."""
    offsets = np.arange(-radius, radius + 1)
    idx = np.clip(centre[..., None] + offsets, 1, strength.shape[-1] - 2)
    here, before, after = (np.take_along_axis(strength, idx + k, axis=-1) for k in (0, -1, 1))
    is_peak = (here >= before) & (here > after)
    nearest = np.argmin(np.where(is_peak, np.abs(offsets), radius + 1), axis=-1)
    pick = np.where(is_peak.any(axis=-1), nearest, np.argmax(here, axis=-1))
    best = np.take_along_axis(idx, pick[..., None], axis=-1)[..., 0]
    return np.where(centre >= 0, _parabolic(strength, best), np.nan)


def _nanmedian_rows(values: np.ndarray) -> np.ndarray:
    """Median of each row of a 2-D array, ignoring NaN (NaN for an all-NaN row); much faster
    than ``np.nanmedian`` on many short rows."""
    ordered = np.sort(values, axis=1)  # NaN sort last
    count = np.isfinite(values).sum(axis=1)
    lo = np.clip((count - 1) // 2, 0, None)[:, None]
    hi = np.clip(count // 2, 0, values.shape[1] - 1)[:, None]
    mid = 0.5 * (np.take_along_axis(ordered, lo, 1) + np.take_along_axis(ordered, hi, 1))[:, 0]
    return np.where(count > 0, mid, np.nan)


def _line_fit(values: np.ndarray, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Siegel's repeated-median straight line through each row of ``values`` (n, L), NaN =
    missing, against ``position`` (L,): slope = median over i of the median over j of the
    pairwise slopes; intercept (at the mean position) = median of the levelled values. It
    withstands up to half of the lines being wrong. Returns (slope (n,), intercept (n,))."""
    n, n_lines = values.shape
    y = position - position.mean()
    slope = np.zeros(n)
    if n_lines > 1:
        dy = y[None, :] - y[:, None]
        np.fill_diagonal(dy, np.nan)
        with np.errstate(invalid="ignore"):
            pairwise = (values[:, None, :] - values[:, :, None]) / dy
        per_line = _nanmedian_rows(pairwise.reshape(n * n_lines, n_lines)).reshape(n, n_lines)
        slope = np.nan_to_num(_nanmedian_rows(per_line))
    return slope, _nanmedian_rows(values - slope[:, None] * y)


def _robust_trend(
    values: np.ndarray, position: np.ndarray, k_mad: float, floor: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Robust straight-line combination of per-line values along the vessel.

    ``values`` (n, L), NaN = missing, measured at ``position`` (L,) along the axis. Per row, a
    repeated-median line (:func:`_line_fit`) allows for a tapering vessel; values further
    than ``k_mad`` robust sigmas (1.4826 MAD of the residuals, at least ``floor``) from it are
    outliers. Returns (inlier mask (n, L), mean of the inliers moved along the line to the
    mean position, residual sigma (not floored), inlier count).
    """
    slope, intercept = _line_fit(values, position)
    levelled = values - slope[:, None] * (position - position.mean())
    with np.errstate(invalid="ignore"):
        residual = np.abs(levelled - intercept[:, None])
        spread = _MAD_TO_SIGMA * _nanmedian_rows(residual)
        inlier = residual <= k_mad * np.maximum(spread, floor)[:, None]
    count = inlier.sum(axis=1)
    with np.errstate(all="ignore"):
        mean = np.where(inlier, levelled, 0).sum(axis=1) / count
    return inlier, np.where(count > 0, mean, np.nan), spread, count


_BAND_WINDOW_PX = 48
"""Reach either side of a dark band within which its surroundings' brightest level is taken
(step 2): wider than a wall, narrower than a lumen seen with its far wall."""

_LEVEL_SIGMA_PX = 6.0
"""Smoothing of the profile whose running maxima are a band's surroundings (step 2), pixels:
more than the bands' own, since the lumen's texture has bright specks."""

_LUMEN_STEP_PX = 3
"""The lumen search (step 2) works on profiles averaged over this many samples."""

_EDGE_REACH_PX = 48
"""Reach of the walk out from a wall's darkest sample to its outer edge (step 2), pixels."""

_BAND_FRACTION = 0.1
"""Dark bands shallower than this fraction of their line's deepest are not looked at."""

_MAX_BANDS = 8
"""Darkest bands kept per scan line for the lumen search (step 2)."""

_LUMEN_WIDE_FRACTION = 0.15
"""Lumens narrower than this fraction of the profile's length score less, in proportion."""

_LUMEN_CLEAR_FRACTION = 0.75
"""A lumen holds no band deeper than this fraction of the shallower of its two walls."""


def _running_max(values: np.ndarray, reach: int, side: Literal["before", "after"]) -> np.ndarray:
    """Maximum of (..., X) ``values`` over [x - reach, x] ("before") or [x, x + reach]."""
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1, values.shape[-1])
    kernel = np.ones((1, reach + 1), np.uint8)
    anchor = (reach, 0) if side == "before" else (0, 0)
    return cv2.dilate(flat, kernel, anchor=anchor).reshape(values.shape)


def _lumen_walls(
    profiles: np.ndarray, min_diameter_px: float, band_fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per line of (n, L, X) ``profiles``, the vessel's two walls found from its lumen.

    On each profile (halved and smoothed), a dark band is a local minimum with its depth
    below the brightest level within ``_BAND_WINDOW_PX`` on either side ("outside" and
    "inside" depths); bands shallower than ``band_fraction`` of the line's deepest are
    texture. Each line is first averaged with its two neighbours along the axis (the wall
    is continuous along the vessel, the lumen's texture is not). The lumen is a bright
    stretch between two bands at least ``min_diameter_px`` / 2 apart with no band inside it
    deeper than ``_LUMEN_CLEAR_FRACTION`` of the shallower of the two, and its walls are
    those two bands: a dark object beyond a wall, with background between it and the wall,
    cannot be one of them while the wall lies between it and the lumen. Of those pairs, the
    one scored highest by depth x balance (two walls of one vessel are alike; a suture or pin
    is not like the wall beside it) x each band's outward asymmetry (a wall has background
    outside and the dimmer lumen inside; the background between a suture and the wall is
    not a lumen) x width (up to ``_LUMEN_WIDE_FRACTION`` of the profile: a bright stripe
    between two dark layers of one wall is not a lumen). Each wall's coarse outer edge is
    where its band, walked out from its darkest sample, is back half-way up to the
    background outside it.

    Returns (low, high) outer-edge sample positions (n, L); NaN where a line holds no such
    pair (a closed vessel, no vessel).
    """
    n, n_lines, width = profiles.shape
    q = _LUMEN_STEP_PX
    m = width // q
    flat = np.ascontiguousarray(profiles[..., : m * q]).reshape(-1, m * q)
    sub = cv2.resize(flat, (m, flat.shape[0]), interpolation=cv2.INTER_AREA)
    sub = sub.reshape(n, n_lines, m)
    if n_lines >= 3:
        # Each line with its neighbours along the axis: the lumen's texture averages out,
        # a wall (continuous along the vessel) does not.
        padded = np.concatenate([sub[:, :1], sub, sub[:, -1:]], axis=1)
        sub = (padded[:, :-2] + padded[:, 1:-1] + padded[:, 2:]) / 3.0
    smooth = _gaussian(sub, 2.0 / q, order=0)
    # The levels around a band from a smoother profile: the lumen's texture has bright specks.
    broad = _gaussian(sub, _LEVEL_SIGMA_PX / q, order=0)
    reach = _BAND_WINDOW_PX // (2 * q)
    before = _running_max(broad, reach, "before")
    after = _running_max(broad, reach, "after")
    minimum = np.zeros(smooth.shape, bool)
    minimum[..., 1:-1] = (smooth[..., 1:-1] <= smooth[..., :-2]) & (
        smooth[..., 1:-1] < smooth[..., 2:]
    )
    depth = np.where(minimum, np.minimum(before, after) - smooth, 0.0)
    depth = np.where(depth >= band_fraction * depth.max(axis=-1, keepdims=True), depth, 0.0)
    k = min(_MAX_BANDS, smooth.shape[-1])
    pos = np.sort(np.argpartition(-depth, k - 1, axis=-1)[..., :k], axis=-1)
    # The levels a band lies between, for scoring, from twice as far: a narrow gap of
    # background between a suture and the wall is dimmer than the background beyond it.
    far_before = _running_max(broad, 2 * reach, "before")
    far_after = _running_max(broad, 2 * reach, "after")
    d, out_lo, out_hi, level = (
        np.take_along_axis(a, pos, axis=-1) for a in (depth, far_before, far_after, smooth)
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        # Low wall: outside is before it; high wall: outside is after it. A wall has the
        # background outside and the dimmer lumen inside.
        asym_lo = np.clip((out_lo - level) / (out_hi - level), 0, 2)
        asym_hi = np.clip((out_hi - level) / (out_lo - level), 0, 2)
    # Every pair a < b of the k bands with no band inside as deep as the shallower, scored by
    # the walls' depths below the lumen between them.
    deep_lo = out_hi - level  # as the low wall: its lumen is after it
    deep_hi = out_lo - level
    score = np.zeros(d.shape[:-1] + (k, k))
    for i in range(k - 1):
        inside = np.zeros(d.shape[:-1])
        for j in range(i + 1, k):
            ok = (
                (np.minimum(d[..., i], d[..., j]) > 0)
                & (inside < _LUMEN_CLEAR_FRACTION * np.minimum(d[..., i], d[..., j]))
                & (pos[..., j] - pos[..., i] >= 0.5 * min_diameter_px / q)
            )
            shallower = np.minimum(deep_lo[..., i], deep_hi[..., j])
            # A lumen is wide: a bright stripe between two dark layers of one wall is not one.
            wide = np.minimum(1.0, (pos[..., j] - pos[..., i]) / (_LUMEN_WIDE_FRACTION * m))
            with np.errstate(invalid="ignore", divide="ignore"):  # NaN scores are set to 0
                balance = shallower / np.maximum(deep_lo[..., i], deep_hi[..., j])
                value = shallower * balance * asym_lo[..., i] * asym_hi[..., j] * wide
            score[..., i, j] = np.where(ok & (shallower > 0), np.nan_to_num(value), 0.0)
            inside = np.maximum(inside, d[..., j])
    flat = score.reshape(score.shape[:-2] + (k * k,))
    pick = np.argmax(flat, axis=-1)
    best_score = np.take_along_axis(flat, pick[..., None], axis=-1)[..., 0]
    found = best_score > 0
    edges = []
    walls = (((pick // k)[..., None], before, -1), ((pick % k)[..., None], after, 1))
    steps = np.arange(1, _EDGE_REACH_PX // q + 1)
    for j, outside, step in walls:
        centre = np.take_along_axis(pos, j, axis=-1)[..., 0]
        floor = np.take_along_axis(level, j, axis=-1)[..., 0]
        top = np.take_along_axis(outside, centre[..., None], axis=-1)[..., 0]
        mid = 0.5 * (floor + top)
        # Walking out from the band's darkest sample (only as far as a wall reaches).
        walk = np.clip(centre[..., None] + step * steps, 0, smooth.shape[-1] - 1)
        bright = np.take_along_axis(smooth, walk, axis=-1) > mid[..., None]
        first = np.argmax(bright, axis=-1)
        cross = np.where(bright.any(axis=-1), centre + step * (first + 1), centre)
        cross = np.clip(cross, 0, smooth.shape[-1] - 1)
        # Interpolate between the last dark and the first bright sample; sample k of the
        # decimated profile is the mean of the samples qk ... qk + q - 1.
        inside = np.clip(cross - step, 0, smooth.shape[-1] - 1)
        y0 = np.take_along_axis(smooth, inside[..., None], axis=-1)[..., 0]
        y1 = np.take_along_axis(smooth, cross[..., None], axis=-1)[..., 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.clip((mid - y0) / (y1 - y0), 0, 1)
        edges.append(np.where(found, q * (inside + step * frac) + 0.5 * (q - 1), np.nan))
    return edges[0], edges[1]


def _deblend(
    strength: np.ndarray,
    sign: float,
    outer_u: np.ndarray,
    inner_u: np.ndarray,
    sigma_px: float,
    usable: np.ndarray,
    both: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """One wall's edges (n, L) freed of each other's pull under blur.

    ``sign`` x ``strength`` (n, L, U) is the falling derivative at ``sigma_px`` in one wall's
    inward coordinate u, ``outer_u`` its peak (the measured outer edge) and ``inner_u`` the
    rising one's (the inner edge). Blurred, the wall is a falling step (height c) at a and a
    rising one (c') at b: the derivative is c g(u - a) - c' g(u - b) with g a Gaussian of the
    total blur sigma, whose falling peak lies outwards of a by delta solving c delta g(delta) =
    c' (delta - w) g(delta - w), w = b - a: up to a pixel per wall when the wall is not much
    thicker than the blur. sigma is found per frame from the outer lobes (median over the
    lines of the fall of the derivative 2 samples outside each peak), c and c' from the two
    peaks' heights. With ``both`` (a wall thinner than the blur: the two peaks repel each
    other) the inner edge is freed as well, the two offsets and w found together in a few
    rounds; otherwise only the outer edge moves (w is then the peaks' distance). Lines not
    ``usable`` are left alone. Returns (outer, inner, the total blur's variance per frame
    (n,), at least ``sigma_px`` squared).
    """
    width = strength.shape[-1]
    take = lambda a, i: sign * np.take_along_axis(a, i[..., None], axis=-1)[..., 0]  # noqa: E731
    peak = np.clip(np.round(np.nan_to_num(outer_u)), 2, width - 1).astype(np.intp)
    s0, s2 = take(strength, peak), take(strength, peak - 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        usable = usable & np.isfinite(outer_u) & np.isfinite(inner_u) & (s0 > 0) & (s2 > 0)
        spread = ((peak - 2 - outer_u) ** 2 - (peak - outer_u) ** 2) / (
            2 * (np.log(s0) - np.log(s2))
        )
    spread = np.where(usable & (spread > 0), spread, np.nan)
    var = np.maximum(np.nan_to_num(_nanmedian_rows(spread), nan=sigma_px**2), sigma_px**2)
    var = var[:, None]
    # The two steps' heights from the two peaks' (the inner one at this scale too).
    inner = np.clip(np.round(np.nan_to_num(inner_u)), 0, width - 1).astype(np.intp)
    rise = -take(strength, inner)
    measured = inner_u - outer_u
    w = measured
    delta_in = np.zeros_like(w)
    g0 = 1.0 / np.sqrt(2 * np.pi * var)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        for _ in range(4 if both else 1):
            gw = g0 * np.exp(-(w**2) / (2 * var))
            det = g0**2 - gw**2
            c = (g0 * s0 + gw * rise) / det
            c_in = (g0 * rise + gw * s0) / det
            delta = _peak_offset(c, c_in, w, var)
            if both:
                delta_in = _peak_offset(c_in, c, w, var)
                w = measured + delta + delta_in
        limit = (0.5 if both else 0.25) * w
        ok = (
            usable
            & (c > 0)
            & (c_in > 0)
            & np.isfinite(delta + delta_in)
            & (np.abs(delta) < limit)
            & (np.abs(delta_in) < limit)
        )
    return (
        np.where(ok, outer_u - delta, outer_u),
        np.where(ok, inner_u + delta_in, inner_u),
        var[:, 0],
    )


def _peak_offset(c: np.ndarray, c_other: np.ndarray, w: np.ndarray, var: np.ndarray):
    """Offset delta from its step of the peak of c g(d) - c_other g(d - w) (Gaussians of
    variance ``var``, steps w apart): the root near 0 of c d g(d) = c_other (d - w) g(d - w),
    by Newton's method."""
    delta = np.zeros_like(w)
    for _ in range(4):
        e0 = np.exp(-(delta**2) / (2 * var))
        e1 = np.exp(-((delta - w) ** 2) / (2 * var))
        h = c * delta * e0 - c_other * (delta - w) * e1
        dh = c * e0 * (1 - delta**2 / var) - c_other * e1 * (1 - (delta - w) ** 2 / var)
        delta = delta - h / dh
    return delta


_FIT_REACH_PX = 12
"""Samples outside a wall's outer edge and inside its inner edge that the wall model is
fitted to (step 3): the background and lumen levels, past the widest blur's lobes."""

_FIT_BLUR_FRAMES = 16
"""Frames (at most about) per stack and wall whose fits with a free blur give its median."""

_FIT_STARTS = (0.6, 0.8, 1.0)
"""Starting wall thicknesses of the model fit, fractions of the measured one: the measured
wall is too thick under blur (the two edges' lobes repel), and from the measured thickness
the fit can settle in a wrong minimum."""


def _wall_basis(t: np.ndarray, a: np.ndarray, c: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(B, T, 4) basis of the blurred wall model at ``t`` (T,): 1, a step at ``a``, a ramp
    from ``a`` to ``c`` and a step at ``c`` (B,), each convolved with a Gaussian ``sigma``
    (B,). Any wall whose grey varies linearly from its outer to its inner edge, between a
    flat background and a flat lumen, is a linear combination of these."""
    s = sigma[:, None]
    ua, uc = t - a[:, None], t - c[:, None]
    pa, pc = ndtr(ua / s), ndtr(uc / s)
    norm = s / np.sqrt(2 * np.pi)  # sigma^2 times the Gaussian's peak density
    ramp = ua * (pa - pc) + norm * (np.exp(-0.5 * (ua / s) ** 2) - np.exp(-0.5 * (uc / s) ** 2))
    return np.stack([np.ones_like(pa), pa, ramp, pc], axis=-1)


def _wall_residual(params: np.ndarray, t: np.ndarray, y: np.ndarray, weight: np.ndarray):
    """Weighted residual (B, T + 3) of the best linear combination of :func:`_wall_basis` at
    the nonlinear ``params`` (B, 3: outer edge, inner edge, blur) against ``y`` (B, T), and
    three penalties that keep the wall physical: darker than the background at its outer
    edge, darker than the lumen at its inner edge, and not darkening towards the lumen."""
    basis = _wall_basis(t, params[:, 0], params[:, 1], params[:, 2]) * weight[..., None]
    target = y * weight
    transposed = basis.transpose(0, 2, 1)
    normal = transposed @ basis + 1e-9 * np.eye(4)
    coef = np.linalg.solve(normal, transposed @ target[..., None])[..., 0]
    fitted = (basis @ coef[..., None])[..., 0] - target
    scale = np.sqrt(weight.sum(axis=1, keepdims=True))
    thick = (params[:, 1] - params[:, 0])[:, None]
    penalty = np.concatenate(
        [
            np.maximum(coef[:, 1:2], 0),  # wall above the background at its outer edge
            np.maximum(-coef[:, 2:3] * thick, 0),  # wall darkening towards the lumen
            np.maximum(-coef[:, 3:4], 0),  # lumen below the wall at its inner edge
        ],
        axis=1,
    )
    return np.concatenate([fitted, scale * penalty], axis=1)


def _fit_wall(
    t: np.ndarray,
    y: np.ndarray,
    weight: np.ndarray,
    thickness: np.ndarray,
    sigma: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Outer and inner edge (B,) of a blurred wall fitted to profiles ``y`` (B, T) at ``t``
    (T,), in the wall's inward coordinate, ``weight`` (B, T) 0 or 1, measured thickness
    ``thickness`` (B,): the model of :func:`_wall_basis` (edges and blur by Levenberg-Marquardt
    from each of :data:`_FIT_STARTS`, the levels and the ramp by linear least squares); the
    best of the starts. NaN where no fit converged."""
    n = y.shape[0]
    starts = np.concatenate(
        [np.stack([np.zeros(n), f * thickness, np.full(n, 1.5)], axis=1) for f in _FIT_STARTS]
    )
    k = len(_FIT_STARTS)
    t_b, y_b, w_b = t, np.tile(y, (k, 1)), np.tile(weight, (k, 1))
    thick_b = np.tile(thickness, k)
    lower = np.tile([-_FIT_REACH_PX / 2, 0.5, 0.3], (k * n, 1))
    upper = np.tile([_FIT_REACH_PX / 2, np.inf, _FIT_REACH_PX / 3], (k * n, 1))
    # Blur pushes a wall's two measured edges apart, never together: the inner edge lies no
    # deeper than measured (a shaded wall's inner step is otherwise ill-determined: the ramp
    # takes it over).
    upper[:, 1] = thick_b
    if sigma is not None:
        lower[:, 2] = upper[:, 2] = starts[:, 2] = np.tile(sigma, k)
    params = starts
    residual = _wall_residual(params, t_b, y_b, w_b)
    cost = (residual**2).sum(axis=1)
    damping = np.full(params.shape[0], 1.0)
    step_px = 1e-3
    for _ in range(15):
        jac = np.stack(
            [
                (_wall_residual(params + step_px * np.eye(3)[j], t_b, y_b, w_b) - residual)
                / step_px
                for j in range(3)
            ],
            axis=-1,
        )
        jtj = jac.transpose(0, 2, 1) @ jac
        grad = (jac.transpose(0, 2, 1) @ residual[..., None])[..., 0]
        lm = jtj + damping[:, None, None] * (
            np.eye(3) * np.diagonal(jtj, axis1=1, axis2=2)[:, None]
        )
        delta = np.linalg.solve(lm + 1e-12 * np.eye(3), -grad[..., None])[..., 0]
        trial = np.clip(params + np.clip(delta, -1.0, 1.0), lower, upper)
        # ... and not less than half as deep (a step and a ramp then mimic one blurred step).
        trial[:, 1] = np.maximum(trial[:, 1], trial[:, 0] + 0.5 * thick_b)
        trial_residual = _wall_residual(trial, t_b, y_b, w_b)
        trial_cost = (trial_residual**2).sum(axis=1)
        better = trial_cost < cost
        params = np.where(better[:, None], trial, params)
        residual = np.where(better[:, None], trial_residual, residual)
        cost = np.where(better, trial_cost, cost)
        damping = np.where(better, damping / 3, damping * 4)
    best = np.argmin(cost.reshape(k, n), axis=0)
    chosen = params.reshape(k, n, 3)[best, np.arange(n)]
    ok = np.isfinite(chosen).all(axis=1)
    return np.where(ok, chosen[:, 0], np.nan), np.where(ok, chosen[:, 1], np.nan), chosen[:, 2]


def _wall_profiles(
    full: np.ndarray, outer_u: np.ndarray, inner_u: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per frame, one wall's profile averaged over the lines (median), aligned on each line's
    outer edge: ``full`` (n, L, X) profiles in the wall's inward coordinate, ``outer_u`` and
    ``inner_u`` (n, L) its edges. Returns (t (T,), profile (n, T), weight (n, T), median
    thickness (n,)); the weight is 0 past _FIT_REACH_PX inside the inner edge."""
    n, n_lines, width = full.shape
    with np.errstate(invalid="ignore"):
        thick = inner_u - outer_u
        valid = np.isfinite(thick) & (thick > 0)
    thickness = _nanmedian_rows(np.where(valid, thick, np.nan))
    top = np.nanmax(thickness) if np.isfinite(thickness).any() else 0.0
    t = np.arange(-_FIT_REACH_PX, np.ceil(top) + _FIT_REACH_PX + 1, dtype=np.float64)
    x = np.nan_to_num(outer_u)[..., None] + t
    i0 = np.clip(np.floor(x), 0, width - 2).astype(np.intp)
    frac = np.clip(x - i0, 0, 1)
    values = (1 - frac) * np.take_along_axis(full, i0, -1) + frac * np.take_along_axis(
        full, i0 + 1, -1
    )
    values = np.where(valid[..., None], values, np.nan)
    profile = _nanmedian_rows(values.transpose(0, 2, 1).reshape(-1, n_lines)).reshape(n, -1)
    with np.errstate(invalid="ignore"):
        weight = (t <= (thickness + _FIT_REACH_PX)[:, None]) & np.isfinite(profile)
    return t, np.nan_to_num(profile), weight.astype(np.float64), thickness


_FIT_BLUR_RATIO = 4.0
"""A stack's walls are fitted as blurred walls (step 3) where their measured thickness is
under this many widths of the image's blur (median over its frames, lines and walls)."""


def _blurred_walls(
    outer_u: list[np.ndarray],
    inner_u: list[np.ndarray],
    blur_var: list[np.ndarray],
    s: TrackerSettings,
) -> bool:
    """Whether a stack's walls are within reach of the image's blur: their measured thickness
    (inner edge ``inner_u`` less outer edge ``outer_u``, per wall (n, L)) under
    :data:`_FIT_BLUR_RATIO` times the image's blur (from the outer lobes' total blur,
    ``blur_var`` per wall (n,), less the derivative's ``edge_sigma_px``), median over the
    stack; thin walls (under ``thin_wall_px``) have their own step."""
    thick = np.concatenate([i - u for u, i in zip(outer_u, inner_u, strict=True)], axis=1)
    image_blur = [np.sqrt(np.maximum(v - s.edge_sigma_px**2, 1e-6)) for v in blur_var]
    ratio = thick / np.repeat(np.stack(image_blur, axis=1), outer_u[0].shape[1], axis=1)
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(ratio) & (thick > 0)
    if not finite.any():
        return False
    return bool(
        np.median(ratio[finite]) < _FIT_BLUR_RATIO and np.median(thick[finite]) >= s.thin_wall_px
    )


def _fitted_walls(
    sides: list[np.ndarray], outer_u: list[np.ndarray], inner_u: list[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Both walls' edges (n, L) moved to those of the blurred-wall model (:func:`_fit_wall`)
    fitted to each frame's profile of each wall averaged over the lines
    (:func:`_wall_profiles`): the outer edge by the fit's offset, the inner edge to the fitted
    thickness from the measured outer edge (a frame's wall has one thickness along the
    scanned length). ``sides`` (n, L, X) are the profiles in each wall's inward coordinate,
    ``outer_u``, ``inner_u`` its edges there. The blur is fitted per frame and wall, then
    fixed to the median over the stack and both walls, and the edges fitted again (one focus
    over a few frames; a free blur trades against the edges). Frames without a fit keep their
    edges."""
    fits = [_wall_profiles(*wall) for wall in zip(sides, outer_u, inner_u, strict=True)]
    has = [np.isfinite(thickness) for *_, thickness in fits]
    if not any(h.any() for h in has):
        return outer_u, inner_u
    # The blur from a few frames: it is one focus, and its median needs no more.
    few = [np.flatnonzero(h)[:: max(1, int(h.sum()) // _FIT_BLUR_FRAMES)] for h in has]
    blur = [
        _fit_wall(t, profile[f], weight[f], thickness[f])[2]
        for (t, profile, weight, thickness), f in zip(fits, few, strict=True)
    ]
    common = float(np.nanmedian(np.concatenate(blur)))
    moved_outer, moved_inner = [], []
    for (t, profile, weight, thickness), h, outer, inner in zip(
        fits, has, outer_u, inner_u, strict=True
    ):
        fixed = np.full(int(h.sum()), common)
        shift_out, shift_in = np.full(h.size, np.nan), np.full(h.size, np.nan)
        shift_out[h], shift_in[h], _ = _fit_wall(t, profile[h], weight[h], thickness[h], fixed)
        ok = np.isfinite(shift_out)[:, None]
        moved_outer.append(np.where(ok, outer + shift_out[:, None], outer))
        moved_inner.append(np.where(ok & np.isfinite(inner), outer + shift_in[:, None], inner))
    return moved_outer, moved_inner


_INNER_CANDIDATES = 8
"""Rising edges per line and wall offered to the inner wall's path (step 4)."""

_PATH_STEP_PX = 2.0
"""Change of a wall's thickness between neighbouring lines at which the path's cost of that
change saturates (step 4), pixels."""

_PATH_SKIP_COST = 0.8
"""Cost of a line without an inner edge on the path (a candidate of strength 0.2 costs as
much); entering or leaving such a line costs half a saturated change."""

_WALK_BONUS = 0.3
"""Cost taken off the rising edge that the walk from the lumen's centre reaches (step 4)."""

_TEXTURE_RATIO = (6.5, 7.5)
"""Wall-to-lumen contrast over the lumen texture's robust sigma (the median over a stack's
frames of each frame's median over lines and walls) from which the walk's edge is preferred,
and at which it is sure (step 4)."""


def _take(values: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return np.take_along_axis(values, idx, axis=-1)


def _inner_path(
    rising: np.ndarray,
    walk: np.ndarray,
    outer_u: np.ndarray,
    mid_u: np.ndarray,
    line_open: np.ndarray,
    trust: np.ndarray,
    s: TrackerSettings,
) -> np.ndarray:
    """One wall's inner edge on every line (n, L), as a sample index of ``rising`` (n, L, U)
    (the rising derivative in the wall's inward coordinate u); -1 where there is none.

    Candidates are the line's ``_INNER_CANDIDATES`` - 1 strongest local maxima of ``rising``
    between ``outer_u`` + ``min_wall_px`` and the lumen's centre ``mid_u``, and the peak the
    walk from the centre reaches (``walk``, a sample index, -1: none). The inner wall is one
    continuous line along the vessel: the edges chosen on all the lines together are the
    optimal path (dynamic programming, Viterbi) whose cost is each edge's weakness (1 - its
    strength over the line's strongest; the walk's edge ``_WALK_BONUS`` + 2 ``trust`` less)
    plus, between neighbouring lines, the change of the wall's thickness (saturating at 1 at
    ``_PATH_STEP_PX``); a line may have no edge on the path (``_PATH_SKIP_COST``). A rising
    edge of the lumen's texture is as strong as the wall's on some lines but lies at another
    thickness on each, so the path leaves it. Frames whose ``trust`` (n,), 0-1, is 1 keep the
    walk's edges as they are.
    """
    unsure = trust < 1
    if not unsure.all():
        # Where the walk is sure, it is kept on every line, however ragged the lumen's edge.
        chosen = walk.copy()
        if unsure.any():
            chosen[unsure] = _inner_path(
                rising[unsure],
                walk[unsure],
                outer_u[unsure],
                mid_u[unsure],
                line_open[unsure],
                trust[unsure],
                s,
            )
        return chosen
    n, n_lines, width = rising.shape
    u = np.arange(width)
    peak = np.zeros(rising.shape, bool)
    peak[..., 1:-1] = (rising[..., 1:-1] >= rising[..., :-2]) & (
        rising[..., 1:-1] > rising[..., 2:]
    )
    with np.errstate(invalid="ignore"):
        inside = (u >= (outer_u + s.min_wall_px)[..., None]) & (u <= mid_u[..., None])
    value = np.where(peak & inside & line_open[..., None], rising, 0.0)
    # The walk's edge is always a candidate (the last one), whatever its strength.
    walked = np.round(_peak_near(rising, walk, s.inner_refine_px))
    walked = np.where(walk >= 0, walked, -1).astype(np.intp)
    np.put_along_axis(value, np.clip(walked, 0, None)[..., None], 0.0, axis=-1)
    k = min(_INNER_CANDIDATES, width)
    idx = np.argpartition(-value, k - 2, axis=-1)[..., : k - 1]
    strength = _take(value, idx)
    walk_strength = np.where(
        walked >= 0, _take(rising, np.clip(walked, 0, None)[..., None])[..., 0], 0
    )
    idx = np.concatenate([idx, walked[..., None]], axis=-1)
    strength = np.concatenate(
        [strength, np.maximum(walk_strength, 1e-9)[..., None] * (walked >= 0)[..., None]], axis=-1
    )
    present = strength > 0
    best = strength.max(axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        cost = np.where(present, 1.0 - np.clip(strength / best, 0, 1), np.inf)
    is_walk = np.zeros(idx.shape, bool)
    is_walk[..., -1] = True
    cost -= (_WALK_BONUS + 2.0 * trust[:, None, None]) * is_walk
    thickness = np.where(present, idx - outer_u[..., None], np.nan)
    # Viterbi over the lines; state k is the k-th candidate, state K no edge on that line.
    skip = np.full((n, n_lines, 1), _PATH_SKIP_COST)
    unary = np.concatenate([cost, skip], axis=-1)
    total = unary[:, 0]
    back = np.zeros((n, n_lines, k + 1), np.intp)
    switch = np.full((n, k + 1, k + 1), 0.5)
    switch[:, k, k] = 0.0
    for i in range(1, n_lines):
        change = np.abs(thickness[:, i - 1, :, None] - thickness[:, i, None, :])
        switch[:, :k, :k] = np.nan_to_num(np.minimum(change / _PATH_STEP_PX, 1.0), nan=1.0)
        step = total[:, :, None] + switch
        back[:, i] = np.argmin(step, axis=1)
        total = step.min(axis=1) + unary[:, i]
    state = np.empty((n, n_lines), np.intp)
    state[:, -1] = np.argmin(total, axis=1)
    for i in range(n_lines - 1, 0, -1):
        state[:, i - 1] = _take(back[:, i], state[:, i, None])[:, 0]
    chosen = _take(np.concatenate([idx, np.full((n, n_lines, 1), -1)], axis=-1), state[..., None])
    return chosen[..., 0]


def _edge_pair(grad: np.ndarray, min_diameter_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Per line of (n, L, X) derivative profiles (on every other sample, for speed), the
    strongest falling edge at least ``min_diameter_px`` left of the strongest rising edge
    (the pair with the largest rise minus fall): the vessel's outer edges where no lumen is
    seen (a closed vessel is one dark band). Returns (low, high) sample positions."""
    sub = np.ascontiguousarray(grad[..., ::2])
    gap = max(1, int(np.ceil(min_diameter_px / 2)))
    best_fall = np.minimum.accumulate(sub, axis=-1)
    rise = np.argmax(sub[..., gap:] - best_fall[..., :-gap], axis=-1) + gap
    before = np.arange(sub.shape[-1]) <= (rise - gap)[..., None]
    fall = np.argmin(np.where(before, sub, np.inf), axis=-1)
    return 2.0 * fall, 2.0 * rise


_MAX_COURSE_LINES = 12
"""Beyond this many lines, straight courses are proposed by pairs of every other line."""

_MAX_TILT_SLOPE = np.tan(np.radians(20.0))

_MAX_TAPER_SLOPE = np.tan(np.radians(2.0))
"""Largest angle between the two walls' courses across the scan lines (step 2)."""
"""Steepest course of a wall across the scan lines that step 2 considers (the method holds
to about 15 degrees)."""


def _consensus(
    edge: np.ndarray,
    position: np.ndarray,
    tolerance_px: float,
    near_slope: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One edge (n, L) per line, NaN = none, made one straight course along the axis.

    Every pair of lines proposes a straight course (the wall's tilt, a taper) no steeper than
    ``_MAX_TILT_SLOPE`` (and, given ``near_slope`` (n,), within ``_MAX_TAPER_SLOPE`` of it: the
    other wall's); the course that most lines lie within ``tolerance_px`` of is the wall's:
    lines crossing a pin or a bubble lie elsewhere, and at a different place on each line. A
    least-squares line through those lines' edges along ``position`` (L,) gives every line's
    edge. Returns (edges (n, L), lines on the course (n,), its slope (n,)).
    """
    i, j = np.triu_indices(edge.shape[1], k=1)
    if edge.shape[1] > _MAX_COURSE_LINES:
        # Courses proposed by pairs of every other line only (their slopes are as good).
        even = (i % 2 == 0) & (j % 2 == 0)
        i, j = i[even], j[even]
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (edge[:, j] - edge[:, i]) / (position[j] - position[i])
        course = edge[:, i, None] + slope[..., None] * (position - position[i, None])
        near = np.abs(edge[:, None, :] - course) <= tolerance_px
        allowed = np.abs(slope) <= _MAX_TILT_SLOPE
        if near_slope is not None:
            allowed &= np.abs(slope - near_slope[:, None]) <= _MAX_TAPER_SLOPE
    near &= allowed[..., None]
    best = np.argmax(near.sum(axis=-1), axis=-1)
    member = np.take_along_axis(near, best[:, None, None], axis=1)[:, 0].astype(np.float64)
    count = member.sum(axis=1, keepdims=True)
    values = np.nan_to_num(edge)
    with np.errstate(invalid="ignore", divide="ignore"):
        centre = (member * position).sum(axis=1, keepdims=True) / count
        y = position - centre
        sxx = (member * y**2).sum(axis=1, keepdims=True)
        mean = (member * values).sum(axis=1, keepdims=True) / count
        fit = np.where(sxx > 0, (member * y * (values - mean)).sum(axis=1, keepdims=True) / sxx, 0)
    return mean + fit * y, count[:, 0], fit[:, 0]


def _measure(frames: np.ndarray, geometry: ScanGeometry, s: TrackerSettings) -> LineEdges:
    """Per-line edges and per-frame robust diameters (pixels) of a stack; no temporal step.

    Each wall is worked on in its own coordinate ``u`` that runs inwards, from outside the
    vessel towards its centre (the high side's profiles are mirrored), so one code path
    serves both walls: a falling edge in ``u`` is the outer edge, a rising one the inner.
    """
    profiles = _band_profiles(frames, geometry)
    n, n_lines, width = profiles.shape
    grad = _gaussian(profiles, s.edge_sigma_px, order=1)

    # Step 2, coarse vessel.
    line_pos = geometry.line_center_px
    wall_low, wall_high = _lumen_walls(profiles, s.min_diameter_px, _BAND_FRACTION)
    no_lumen = ~(np.isfinite(wall_low) & np.isfinite(wall_high))
    if no_lumen.any():
        fall, rise = _edge_pair(grad, s.min_diameter_px)
        wall_low, wall_high = (
            np.where(no_lumen, fall, wall_low),
            np.where(no_lumen, rise, wall_high),
        )
    tolerance = s.coarse_tolerance_fraction * width
    coarse_low, count_low, slope_low = _consensus(wall_low, line_pos, tolerance)
    coarse_high, count_high, slope_high = _consensus(wall_high, line_pos, tolerance)
    # The two walls of a vessel are nearly parallel: the wall fewer lines agree on is sought
    # again among courses parallel to the other's within _MAX_TAPER_SLOPE.
    low_again, low_found, _ = _consensus(wall_low, line_pos, tolerance, slope_high)
    high_again, high_found, _ = _consensus(wall_high, line_pos, tolerance, slope_low)
    again_low = ((count_low < count_high) & (low_found >= 2))[:, None]
    again_high = ((count_high < count_low) & (high_found >= 2))[:, None]
    coarse_low = np.where(again_low, low_again, coarse_low)
    coarse_high = np.where(again_high, high_again, coarse_high)
    reach = np.maximum(s.search_fraction * (coarse_high - coarse_low), s.min_search_px)
    centre = np.clip(np.round(0.5 * (coarse_low + coarse_high)), 0, width - 1)
    low_window = (np.floor(coarse_low - reach), np.minimum(np.ceil(coarse_low + reach), centre))
    high_window = (np.maximum(np.floor(coarse_high - reach), centre), np.ceil(coarse_high + reach))
    low_window, high_window = (
        np.clip(w, 0, width - 1).astype(np.intp) for w in (low_window, high_window)
    )
    centre = centre.astype(np.intp)

    # Step 3, outer edges, in each line's window. Low wall: samples [a0, a1), u = x - a0;
    # high wall: samples [b0, b1), u = b1 - 1 - x (these crops reach the centre, for step 4).
    a0, a1 = int(low_window[0].min()), int(centre.max()) + 1
    b0, b1 = int(centre.min()), int(high_window[1].max()) + 1
    falling = (-grad[..., a0:a1], np.flip(grad[..., b0:b1], -1))
    smooth = _gaussian(profiles[..., a0:b1], s.edge_sigma_px, order=0)
    sides = (smooth[..., : a1 - a0], np.flip(smooth[..., b0 - a0 :], -1))
    outer_u, outer_edge = [], []
    for strength, side, lo, hi in (
        (falling[0], sides[0], low_window[0] - a0, low_window[1] - a0 + 1),
        (falling[1], sides[1], b1 - 1 - high_window[1], b1 - 1 - high_window[0] + 1),
    ):
        band_lo = _wall_band(side, lo, hi, s.edge_sigma_px)
        lo = np.maximum(lo, band_lo)
        u, edge = _outermost_peak(strength[..., : int(hi.max()) + 1], lo, hi, s.edge_fraction)
        outer_u.append(u)
        outer_edge.append(edge)
    # The two walls of a vessel have comparable contrast; a lopsided pair is one wall and
    # something else (the other wall out of view, a pin).
    edge_low, edge_high = outer_edge
    with np.errstate(invalid="ignore", divide="ignore"):
        balanced = np.minimum(edge_low, edge_high) >= s.min_edge_balance * np.maximum(
            edge_low, edge_high
        )
    u_low, u_high = (np.where(balanced, u, np.nan) for u in outer_u)
    outer_low = a0 + u_low
    outer_high = b1 - 1 - u_high

    # Step 4, inner edges, on the crop [a0, b1) smoothed like the derivative.
    found = np.isfinite(outer_low) & np.isfinite(outer_high)
    lo_x = np.where(found, outer_low - a0, 0.0)
    hi_x = np.where(found, outer_high - a0, 0.0)
    mid_x = np.round(0.5 * (lo_x + hi_x)).astype(np.intp)
    crosses, openness, clarity = [], [], []
    for side, outer_u, mid_u, quarter in (
        (sides[0], u_low, mid_x, (0.25, 0.5)),
        (sides[1], u_high, b1 - 1 - a0 - mid_x, (0.5, 0.75)),
    ):
        samples = np.round(lo_x[..., None] + (hi_x - lo_x)[..., None] * np.linspace(*quarter, 9))
        grey = np.take_along_axis(smooth, samples.astype(np.intp), axis=-1)
        lumen = np.median(grey, axis=-1)
        texture = _MAD_TO_SIGMA * np.median(np.abs(grey - lumen[..., None]), axis=-1)
        u = np.arange(side.shape[-1])
        in_wall = (u >= outer_u[..., None]) & (u <= mid_u[..., None])
        wall = np.where(in_wall, side, np.inf).min(axis=-1)
        level = lumen - s.inner_level_fraction * (lumen - wall)
        # How open the lumen is: its grey above the wall's, over the background's (just
        # outside the outer edge) above the wall's; about 0 where the walls meet.
        just_out = np.clip(np.nan_to_num(outer_u) - 3, 0, side.shape[-1] - 1).astype(np.intp)
        outside = np.take_along_axis(side, just_out[..., None], axis=-1)[..., 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            openness.append((lumen - wall) / (outside - wall))
            clarity.append((lumen - wall) / texture)
        start = np.where(found, np.minimum(mid_u, side.shape[-1] - 1), 0)
        stop = np.where(found, np.floor(outer_u + s.min_wall_px), 0).astype(np.intp)
        crosses.append(_first_below(side, start, stop, level))
    # No inner edges on a line whose lumen is closed (the walls meet): what the walk finds
    # there is noise.
    with np.errstate(invalid="ignore"):
        line_open = np.minimum(*openness) >= s.closed_lumen_fraction
    crosses = [np.where(line_open, c, -1) for c in crosses]
    # The inner wall is one continuous line along the vessel: the path of its edges along
    # the lines that keeps the wall's thickness (dynamic programming).
    # The walk is sure where the wall's step into the lumen is large against the lumen's
    # texture (median over the lines and walls, then over the stack); below that, texture
    # dips cross its level and only the path along the axis tells the wall from them.
    with np.errstate(invalid="ignore"):
        clear = _nanmedian_rows(np.concatenate(clarity, axis=1))
        # The stack's clarity, not each frame's: a contracting thin wall thickens and its
        # clarity rises while the texture that stops the walk stays.
        clear = np.full_like(clear, np.nanmedian(clear) if np.isfinite(clear).any() else 0.0)
        trust = np.clip(
            (np.nan_to_num(clear) - _TEXTURE_RATIO[0]) / (_TEXTURE_RATIO[1] - _TEXTURE_RATIO[0]),
            0.0,
            1.0,
        )
    crosses = [
        _inner_path(-f, c, outer_u, mid_u, line_open, trust, s)
        for f, c, outer_u, mid_u in zip(
            falling, crosses, (u_low, u_high), (mid_x, b1 - 1 - a0 - mid_x), strict=True
        )
    ]
    # The rising-gradient peak nearest the crossing, at a derivative scale that resolves the
    # step into the lumen from the wall's own brightening towards it: the smallest of
    # edge_sigma_px, edge_sigma_px - 0.25, ..., min_inner_sigma_px not below
    # inner_sigma_wall_fraction of the line's wall. A wider derivative merges the two into
    # one peak inside the wall.
    inner_u = [_peak_near(-f, c, s.inner_refine_px) for f, c in zip(falling, crosses, strict=True)]
    finer_scales = np.arange(
        s.edge_sigma_px - _INNER_SCALE_STEP_PX, s.min_inner_sigma_px - 1e-9, -_INNER_SCALE_STEP_PX
    )
    for sigma in finer_scales:
        for k, (cross, outer_u, length) in enumerate(
            ((crosses[0], u_low, a1 - a0), (crosses[1], u_high, b1 - b0))
        ):
            with np.errstate(invalid="ignore"):
                finer = (cross >= 0) & (s.inner_sigma_wall_fraction * (cross - outer_u) <= sigma)
            if not finer.any():
                continue
            # Only the samples the refinement can reach, [u0, u1) in u.
            u0 = max(0, int(cross[finer].min()) - s.inner_refine_px - 1)
            u1 = min(length, int(cross[finer].max()) + s.inner_refine_px + 2)
            if k == 0:
                rising = _gaussian_span(profiles, sigma, a0 + u0, a0 + u1)
            else:
                rising = -np.flip(_gaussian_span(profiles, sigma, b1 - u1, b1 - u0), -1)
            fine_u = u0 + _peak_near(rising, np.where(finer, cross - u0, -1), s.inner_refine_px)
            inner_u[k] = np.where(finer, fine_u, inner_u[k])
    # A thin wall's two edges lie within the derivative's reach of each other: at
    # edge_sigma_px the inner edge's lobe pulls the outer peak outwards. Such walls (outer
    # edge to the crossing under thin_wall_px) have their outer edge at min_inner_sigma_px.
    thins = []
    for k, (cross, outer_u) in enumerate(((crosses[0], u_low), (crosses[1], u_high))):
        with np.errstate(invalid="ignore"):
            thin = (cross >= 0) & np.isfinite(outer_u) & (cross - outer_u < s.thin_wall_px)
        thins.append(thin)
        if not thin.any():
            continue
        near = np.where(thin, np.round(np.nan_to_num(outer_u)), -1).astype(np.intp)
        u0 = max(0, int(near[thin].min()) - s.inner_refine_px - 1)
        u1 = int(near[thin].max()) + s.inner_refine_px + 2
        if k == 0:
            fall = -_gaussian_span(profiles, s.min_inner_sigma_px, a0 + u0, a0 + u1)
            u_low = np.where(thin, u0 + _peak_near(fall, near - u0, 1), u_low)
        else:
            fall = np.flip(_gaussian_span(profiles, s.min_inner_sigma_px, b1 - u1, b1 - u0), -1)
            u_high = np.where(thin, u0 + _peak_near(fall, near - u0, 1), u_high)
    # Under blur each wall's inner edge pulls its outer peak outwards (and a thin wall's
    # outer edge its inner peak inwards): removed on the whole profiles (the lobe outside an
    # edge may lie outside the crop), u + offset. Thin walls at their finer scale, both edges;
    # a thick wall's inner edge is not moved (in the simulated camera the wall brightens
    # towards the lumen before the step, which the two-step model does not hold).
    thin_any = any(t.any() for t in thins)
    fine = _gaussian(profiles, s.min_inner_sigma_px, order=1) if thin_any else None
    edges_u, blur_var = [], []
    for k, (u, i, c, off) in enumerate(
        ((u_low, inner_u[0], crosses[0], a0), (u_high, inner_u[1], crosses[1], width - b1))
    ):
        sign = -1.0 if k == 0 else 1.0
        with np.errstate(invalid="ignore"):
            thick = (c >= 0) & (c - u >= s.thin_wall_px)
        full = grad if k == 0 else np.flip(grad, -1)
        u, _, var = _deblend(full, sign, u + off, i + off, s.edge_sigma_px, thick)
        blur_var.append(var)
        if fine is not None and thins[k].any():
            full = fine if k == 0 else np.flip(fine, -1)
            thin_u, thin_i, _ = _deblend(
                full, sign, u, i + off, s.min_inner_sigma_px, thins[k], True
            )
            u, i = thin_u, np.where(thins[k], thin_i - off, i)
        edges_u.append(u)
        inner_u[k] = i
    # Under defocus a wall of a few blur widths is shaded, not flat, and both edges come out
    # too far apart (outer 1-2 px too wide, inner 1-2 px too narrow): there the walls are the
    # model of a wall convolved with the blur, fitted to each frame's averaged profile.
    offsets = (a0, width - b1)
    inner_full = [i + off for i, off in zip(inner_u, offsets, strict=True)]
    if _blurred_walls(edges_u, inner_full, blur_var, s):
        sides = [profiles, np.flip(profiles, -1)]
        edges_u, inner_full = _fitted_walls(sides, edges_u, inner_full)
        inner_u = [i - off for i, off in zip(inner_full, offsets, strict=True)]
    edges_u = [u - off for u, off in zip(edges_u, offsets, strict=True)]
    u_low, u_high = edges_u
    inner_low = a0 + inner_u[0]
    inner_high = b1 - 1 - inner_u[1]
    outer_low = a0 + u_low
    outer_high = b1 - 1 - u_high
    outer_in, outer_w, outer_spread, n_outer = _robust_trend(
        outer_high - outer_low, line_pos, s.outlier_mad, s.min_spread_px
    )
    inner_in, inner_w, inner_spread, n_inner = _robust_trend(
        inner_high - inner_low, line_pos, s.outlier_mad, s.min_spread_px
    )

    # Step 5, tilt: least-squares line through the inlier centres.
    centres = 0.5 * (outer_low + outer_high)
    weight = outer_in.astype(np.float64)
    with np.errstate(all="ignore"):
        mean_pos = (weight * line_pos).sum(axis=1) / weight.sum(axis=1)
        mean_centre = np.where(outer_in, centres, 0).sum(axis=1) / weight.sum(axis=1)
        dy = np.where(outer_in, line_pos - mean_pos[:, None], 0)
        dc = np.where(outer_in, centres - mean_centre[:, None], 0)
        slope = (dy * dc).sum(axis=1) / (dy**2).sum(axis=1)
    slope = np.where(np.isfinite(slope), slope, 0.0)
    cos_tilt = 1.0 / np.sqrt(1.0 + slope**2)

    # Confidence: outer-edge gradient over the derivative's noise; the profile noise is the
    # median absolute second difference (of a subsample, for speed), 1.4826 / sqrt(6) of it.
    second = np.abs(np.diff(profiles[:, ::3], 2, axis=-1)).reshape(n, -1)[:, ::2]
    noise = _MAD_TO_SIGMA * np.median(second, axis=1) / np.sqrt(6)
    edge = _nanmedian_rows(np.where(outer_in, 0.5 * (edge_low + edge_high), np.nan))
    snr = edge / (noise * _derivative_noise_gain(s.edge_sigma_px) + 1e-3)
    contrast = np.clip(np.nan_to_num(snr) / s.full_contrast_snr, 0.0, 1.0)
    visible = np.nan_to_num(snr) >= s.min_edge_snr
    min_lines = max(2.0, s.min_line_fraction * n_lines)
    lumen_open = _nanmedian_rows(np.where(found, np.minimum(*openness), np.nan))
    outer_ok = visible & (n_outer >= min_lines)
    inner_ok = visible & (n_inner >= min_lines)

    offset = geometry.cross_start_px + 0.5  # sample i is the centre of pixel [i, i + 1)
    per_frame = pd.DataFrame(
        {
            "outer_px": np.where(outer_ok, outer_w * cos_tilt, np.nan),
            "inner_px": np.where(inner_ok, inner_w * cos_tilt, np.nan),
            "confidence": np.where(outer_ok, n_outer / n_lines * contrast, 0.0),
            "inner_confidence": np.where(inner_ok, n_inner / n_lines * contrast, 0.0),
            "inner_missing_reason": np.select(
                [inner_ok, ~outer_ok, lumen_open < s.closed_lumen_fraction],
                [INNER_MEASURED, INNER_NO_VESSEL, INNER_LUMEN_CLOSED],
                INNER_EDGES_DISAGREE,
            ),
            "center_px": np.where(outer_ok, mean_centre + offset, np.nan),
            "tilt_deg": np.degrees(np.arctan(slope)),
            "n_lines_outer": n_outer,
            "n_lines_inner": n_inner,
            "outer_spread_px": outer_spread * cos_tilt,
            "inner_spread_px": inner_spread * cos_tilt,
            "edge_snr": snr,
        }
    )
    return LineEdges(
        geometry,
        outer_low + offset,
        outer_high + offset,
        inner_low + offset,
        inner_high + offset,
        outer_in,
        inner_in,
        per_frame,
    )


def _jumps(series: np.ndarray, k_mad: float) -> np.ndarray:
    """Frames that depart from both neighbours, in the same direction, by more than ``k_mad``
    robust sigmas of the frame-to-frame change (a spike; a step or a ramp is not one)."""
    flag = np.zeros(series.shape, bool)
    step = np.diff(series)
    finite = step[np.isfinite(step)]
    if finite.size < 3:
        return flag
    sigma = max(_MAD_TO_SIGMA * float(np.median(np.abs(finite - np.median(finite)))), 1e-3)
    before, after = step[:-1], -step[1:]  # x[i] - x[i-1], x[i] - x[i+1]
    with np.errstate(invalid="ignore"):
        flag[1:-1] = (np.sign(before) == np.sign(after)) & (
            np.minimum(np.abs(before), np.abs(after)) > k_mad * sigma
        )
    return flag


def _finish(per_frame: pd.DataFrame, um_per_px: float, s: TrackerSettings) -> pd.DataFrame:
    """Temporal step (module docstring, step 6), units and column names."""
    outer = per_frame["outer_px"].to_numpy(float)
    inner = per_frame["inner_px"].to_numpy(float)
    confidence = per_frame["confidence"].to_numpy(float)
    inner_confidence = per_frame["inner_confidence"].to_numpy(float)
    # Each wall on its own too: a one-frame jump of the whole vessel, or of one wall that the
    # other's hides in the diameter, is no motion of the tissue.
    centre = per_frame["center_px"].to_numpy(float)
    jump = _jumps(outer, s.jump_mad) | _jumps(inner, s.jump_mad)
    jump |= _jumps(centre - 0.5 * outer, s.jump_mad) | _jumps(centre + 0.5 * outer, s.jump_mad)
    reason = per_frame["inner_missing_reason"].to_numpy(int)
    if s.jumps == "reject":
        reason = np.where(jump & np.isfinite(inner), INNER_JUMP, reason)
        outer, inner = np.where(jump, np.nan, outer), np.where(jump, np.nan, inner)
        confidence, inner_confidence = (
            np.where(jump, 0.0, c) for c in (confidence, inner_confidence)
        )
    else:
        confidence, inner_confidence = (
            np.where(jump, 0.5 * c, c) for c in (confidence, inner_confidence)
        )
    if s.smooth_frames > 1:
        outer, inner = (
            pd.Series(v).rolling(s.smooth_frames, center=True, min_periods=1).median().to_numpy()
            for v in (outer, inner)
        )
        reason = np.where(np.isfinite(inner), INNER_MEASURED, reason)
    out = pd.DataFrame(
        {
            "outer_diameter": outer * um_per_px,
            "inner_diameter": inner * um_per_px,
            "confidence": confidence,
            "inner_confidence": inner_confidence,
            "center": per_frame["center_px"].to_numpy(float) * um_per_px,
            "tilt_deg": per_frame["tilt_deg"].to_numpy(float),
            "n_lines_outer": per_frame["n_lines_outer"].to_numpy(int),
            "n_lines_inner": per_frame["n_lines_inner"].to_numpy(int),
            "outer_spread": per_frame["outer_spread_px"].to_numpy(float) * um_per_px,
            "inner_spread": per_frame["inner_spread_px"].to_numpy(float) * um_per_px,
            "edge_snr": per_frame["edge_snr"].to_numpy(float),
            "jump": jump,
            "inner_missing_reason": reason,
        }
    )
    out.index.name = "frame"
    length = "px" if um_per_px == 1.0 else "um"
    out.attrs["units"] = {c: (length if u == "um" else u) for c, u in COLUMNS_UNITS.items()}
    out.attrs["um_per_px"] = um_per_px
    return out


def _check_scale(um_per_px: float) -> float:
    if not (np.isscalar(um_per_px) and np.isfinite(um_per_px) and um_per_px > 0):
        raise InputError(f"um_per_px: expected a finite number > 0, got {um_per_px!r}")
    return float(um_per_px)


def _geometry(
    first: np.ndarray,
    axis: Axis | Literal["auto"],
    roi: tuple[int, int, int, int] | None,
    n_lines: int,
    settings: TrackerSettings,
) -> ScanGeometry:
    if not isinstance(settings, TrackerSettings):
        raise InputError(f"settings: expected a TrackerSettings, got {type(settings)}")
    if axis == "auto":
        axis = detect_axis(first)
    geometry = scan_geometry(first.shape, axis, roi, n_lines, settings.band_px)
    across = geometry.cross_stop_px - geometry.cross_start_px
    if across < settings.min_diameter_px + 8:
        raise InputError(
            f"roi: {across} px across the vessel, expected more than "
            f"TrackerSettings.min_diameter_px + 8 ({settings.min_diameter_px + 8:g})"
        )
    return geometry


_DEFAULT = TrackerSettings()
_CHUNK_FRAMES = 256
"""Frames measured at once: large enough for numpy's vector loops, small enough for cache."""


def detect_edges(
    frames: np.ndarray,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    settings: TrackerSettings = _DEFAULT,
) -> LineEdges:
    """Per-line outer and inner edges of (n, h, w) uint8 or uint16 ``frames``, pixels (see
    :class:`LineEdges`); the arguments are those of :func:`track_frames`."""
    frames = _check_frames(frames)
    return _measure(frames, _geometry(frames[0], axis, roi, n_lines, settings), settings)


def track_frames(
    frames: np.ndarray,
    um_per_px: float = 1.0,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    settings: TrackerSettings = _DEFAULT,
) -> pd.DataFrame:
    """Outer and inner diameter of the vessel in each of (n, h, w) uint8 or uint16 ``frames``.

    ``um_per_px``: calibration, µm per pixel (diameters come out in pixels when it is 1).
    ``axis``: the vessel's direction, "horizontal", "vertical" or "auto" (:func:`detect_axis`
    on the first frame). ``roi``: (x0, y0, x1, y1) pixels, ends exclusive. ``n_lines``: scan
    lines. ``settings``: the method's parameters (:class:`TrackerSettings`).

    Returns one row per frame (index ``frame``, from 0) with the columns of
    :data:`COLUMNS_UNITS`; their units are in ``attrs["units"]``. Works through the frames
    ``_CHUNK_FRAMES`` at a time, so the working memory stays bounded.
    """
    frames = _check_frames(frames)
    chunks = (frames[k : k + _CHUNK_FRAMES] for k in range(0, frames.shape[0], _CHUNK_FRAMES))
    return track_chunks(chunks, um_per_px, axis, roi, n_lines, settings)


def track_chunks(
    chunks: Iterable[np.ndarray],
    um_per_px: float = 1.0,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    settings: TrackerSettings = _DEFAULT,
) -> pd.DataFrame:
    """:func:`track_frames` over a stream of (k, h, w) uint8 or uint16 frame stacks, holding
    one stack at a time; the axis and scan lines are set on the first frame. Same table,
    frames numbered from 0 across the stacks."""
    um_per_px = _check_scale(um_per_px)
    geometry = None
    tables = []
    for chunk in chunks:
        chunk = _check_frames(chunk)
        if geometry is None:
            geometry = _geometry(chunk[0], axis, roi, n_lines, settings)
            shape = chunk.shape[1:]
        elif chunk.shape[1:] != shape:
            raise InputError(
                f"frames: expected every frame of shape {shape}, got {chunk.shape[1:]}"
            )
        tables.append(_measure(chunk, geometry, settings).per_frame)
    if not tables:
        raise InputError("frames: expected at least one frame, the stream held none")
    return _finish(pd.concat(tables, ignore_index=True), um_per_px, settings)


def _track_segment(
    segment: video.Segment, geometry: ScanGeometry, settings: TrackerSettings
) -> pd.DataFrame:
    """Per-frame values (pixels, before the temporal step) of one segment file of a camera
    folder: one worker's share of :func:`track_video`. Fewer rows than frames when a frame
    does not decode (reading stops there)."""
    chunks = video.read_chunks([segment], _CHUNK_FRAMES, decode_threads=1)
    tables = [_measure(c, geometry, settings).per_frame for c in chunks]
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()


def _worker_count(workers: int | None, n_spans: int) -> int:
    if workers is not None and not (isinstance(workers, int | np.integer) and workers >= 1):
        raise InputError(f"workers: expected an integer >= 1 or None, got {workers!r}")
    if multiprocessing.current_process().daemon:
        return 1  # a daemonic process (a Dask worker, a pool's child) may not start others
    if "fork" not in multiprocessing.get_all_start_methods():
        return 1
    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    return max(1, min(int(workers), n_spans))


def _track_segments(
    segments: list[video.Segment],
    geometry: ScanGeometry,
    settings: TrackerSettings,
    workers: int,
    bar: tqdm,
) -> list[pd.DataFrame] | None:
    """:func:`_track_segment` of every segment in ``workers`` forked processes (fork: nothing
    of the caller's script is run again, unlike spawn); None when the pool cannot run."""
    results: dict[int, pd.DataFrame] = {}
    try:
        context = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            futures = {
                pool.submit(_track_segment, seg, geometry, settings): seg.start for seg in segments
            }
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                bar.update(len(results[futures[future]]))
    except (BrokenProcessPool, OSError) as error:
        folder = segments[0].path.parent
        log.warning("%s: parallel tracking failed (%s); tracking in this process", folder, error)
        return None
    return [results[seg.start] for seg in segments]


def _track_folder(
    segments: list[video.Segment],
    um_per_px: float,
    axis: Axis | Literal["auto"],
    roi: tuple[int, int, int, int] | None,
    n_lines: int,
    settings: TrackerSettings,
    workers: int,
    bar: tqdm,
) -> pd.DataFrame | None:
    """A camera folder tracked segment by segment in parallel; None to fall back to one
    process. Frames after one that does not decode are dropped, as in one process."""
    um_per_px = _check_scale(um_per_px)
    first = next(video.read_chunks(segments, 1, 0, 1))[0]
    geometry = _geometry(first, axis, roi, n_lines, settings)
    tables = _track_segments(segments, geometry, settings, workers, bar)
    if tables is None:
        return None
    kept = []
    for segment, table in zip(segments, tables, strict=True):
        kept.append(table)
        if len(table) < segment.n_frames:
            break
    return _finish(pd.concat(kept, ignore_index=True), um_per_px, settings)


def track_video(
    source: str | Path,
    um_per_px: float = 1.0,
    axis: Axis | Literal["auto"] = "auto",
    roi: tuple[int, int, int, int] | None = None,
    n_lines: int = 24,
    settings: TrackerSettings = _DEFAULT,
    *,
    chunk_frames: int = 256,
    workers: int | None = None,
    progress: bool | None = None,
    desc: str = "tracking diameter",
) -> pd.DataFrame:
    """:func:`track_frames` on a video file, a multi-page TIFF or a run's camera/ folder of
    segments, decoded and tracked ``chunk_frames`` frames at a time so that memory stays
    bounded. ``workers``: processes that decode and track a camera folder's segments side by
    side (None: one per CPU; always 1 where processes cannot be forked or inside a daemonic
    process such as a Dask worker; the result is the same table as with 1). ``progress``:
    show a tqdm bar (None: only when there is more than one chunk), labelled ``desc``.
    Returns the table of :func:`track_frames`, frames numbered from 0 in video order."""
    folder = Path(source).is_dir()
    segments = video.segments(source) if folder else []
    total = sum(s.n_frames for s in segments) if folder else frame_count(source)
    if folder and total == 0:
        raise InputError(f"{source}: holds no readable frame (expected video_0000.avi, ...)")
    n_workers = _worker_count(workers, max(len(segments), 1))
    show = total > chunk_frames if progress is None else progress
    with tqdm(total=total or None, unit="frame", disable=not show, desc=desc) as bar:
        if n_workers > 1:
            tracked = _track_folder(
                segments, um_per_px, axis, roi, n_lines, settings, n_workers, bar
            )
            if tracked is not None:
                return tracked
            bar.reset()

        def counted() -> Iterator[np.ndarray]:
            for chunk in read_chunks(source, chunk_frames):
                yield chunk
                bar.update(len(chunk))

        return track_chunks(counted(), um_per_px, axis, roi, n_lines, settings)
