"""Simulated bright-field camera: vessel images, the camera's clock, exposure times and drops.

Image model (one frame, grey levels 0-255). The vessel is a tube whose axis runs along the
image's x axis (``vessel_axis="horizontal"``) or y axis (``"vertical"``). Across the axis, at
continuous pixel coordinate ``y`` (pixel ``i`` covers ``[i, i + 1)``, so the frame spans
``[0, n)``), the transmission relative to the background is

* 1 outside the outer edges (bright background);
* a dark wall between each outer and inner edge: ``WALL_OUTER_TRANSMISSION`` over the outer
  quarter of its thickness, rising smoothly (smoothstep) through the middle half to
  ``WALL_INNER_TRANSMISSION`` over the inner quarter, as in bright-field images of lymphatic
  vessels and arteries, whose darkest line lies just inside the outer edge (flat next to the
  edges, so that the blurred edges stay where they are);
* ``LUMEN_TRANSMISSION`` in the lumen, plus a static texture (std ``lumen_texture`` grey
  levels) fixed to the vessel, stretching with the lumen.

That profile is blurred by a Gaussian PSF of ``blur_sigma_px`` and area-sampled over each
pixel *analytically* (the integral of the normal CDF), so edges sit at exact sub-pixel
positions: for a noise-free frame the profile crosses the half-way level between the
background and the wall at the true outer edge. It is multiplied by the illumination
(``BACKGROUND_GREY`` times a linear ramp falling by ``illumination_gradient`` from the top-left
to the bottom-right corner), Gaussian noise of std ``noise_sigma`` is added and the result is
rounded and clipped to uint8.

Ground-truth convention (see :func:`edge_positions_px`): the vessel's centreline is at
``n / 2 + (center_offset_um + drift_offset_um(t_s)) / um_per_px`` across the axis; the outer
diameter is the distance between the two outer wall edges and the inner diameter the distance
between the two inner edges, both in µm at ``um_per_px``; each wall is a band of thickness
``(outer - inner) / 2``.

Speed: the profile is a 1-D computation across the axis broadcast along it; the illumination,
the texture and a pool of noise (twice the frame in each direction, read at a random offset
each frame) are made once per camera geometry from a fixed seed and cached. So the noise of
successive frames is drawn from one pool: each frame's noise is Gaussian with the right std and
independent between pixels, but two frames can share a shifted copy of the same noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.special import ndtr

from elps.acquisition.backend import CameraFrame
from elps.acquisition.config import CameraConfig
from elps.errors import InputError

BACKGROUND_GREY = 200.0
"""Grey level of the background at the centre of the frame (illumination 1)."""
WALL_OUTER_TRANSMISSION = 0.45
"""Wall brightness just inside the outer edge, relative to the background."""
WALL_INNER_TRANSMISSION = 0.72
"""Wall brightness just outside the inner edge, relative to the background."""
LUMEN_TRANSMISSION = 0.88
"""Mean lumen brightness relative to the background."""
DRIFT_PERIOD_S = 600.0
"""Period of the vessel's transverse drift, s (see :func:`drift_offset_um`)."""
JITTER_TRUNCATION = 3.0
"""Timestamp jitter is Gaussian, truncated at this many standard deviations."""

_TEXTURE_ROWS = 512
_TEXTURE_SIGMA_PX = (3.0, 8.0)  # (across, along the axis): streaks along the vessel
_STATIC_SEED = 0x5EED_CA3E


def drift_offset_um(t_s: float, drift_um_per_min: float) -> float:
    """Transverse offset of the vessel's centreline at time ``t_s``, µm.

    A sinusoid of period ``DRIFT_PERIOD_S`` whose peak rate is ``drift_um_per_min``; its
    amplitude is ``drift_um_per_min / 60 * DRIFT_PERIOD_S / (2 pi)`` (4.8 µm at 3 µm/min), so
    the vessel wanders slowly but stays in frame over hours.
    """
    omega = 2.0 * math.pi / DRIFT_PERIOD_S
    return drift_um_per_min / 60.0 / omega * math.sin(omega * t_s)


def edge_positions_px(
    outer_diameter_um: float,
    inner_diameter_um: float,
    *,
    config: CameraConfig,
    t_s: float = 0.0,
    center_offset_um: float = 0.0,
) -> tuple[float, float, float, float]:
    """True edge positions across the vessel axis, continuous pixel coordinates.

    Returns ``(outer_low, inner_low, inner_high, outer_high)``: rows for a horizontal vessel,
    columns for a vertical one; pixel ``i`` spans ``[i, i + 1)``.
    """
    n_across = config.height_px if config.vessel_axis == "horizontal" else config.width_px
    centre = n_across / 2 + (center_offset_um + drift_offset_um(t_s, config.drift_um_per_min)) / (
        config.um_per_px
    )
    r_outer = outer_diameter_um / 2 / config.um_per_px
    r_inner = inner_diameter_um / 2 / config.um_per_px
    return centre - r_outer, centre - r_inner, centre + r_inner, centre + r_outer


def _ramp(y: np.ndarray, edge: float, sigma_px: float) -> np.ndarray:
    """Integral from -inf to y of a unit step at ``edge`` blurred by a Gaussian of sigma_px."""
    if sigma_px == 0:
        return np.maximum(y - edge, 0.0)
    z = (y - edge) / sigma_px
    return sigma_px * (z * ndtr(z) + np.exp(-0.5 * z * z) / math.sqrt(2 * math.pi))


def _coverage(pixel_edges: np.ndarray, low: float, high: float, sigma_px: float) -> np.ndarray:
    """Mean over each pixel of the indicator of [low, high] blurred by a Gaussian PSF (pixel
    edges along the first axis; ``low`` and ``high`` may be rows of values, one per column)."""
    return np.diff(_ramp(pixel_edges, low, sigma_px) - _ramp(pixel_edges, high, sigma_px), axis=0)


@dataclass(frozen=True)
class _Static:
    illumination: np.ndarray  # (n_across, n_along) float32, grey levels of the background
    texture: np.ndarray  # (_TEXTURE_ROWS, n_along) float32, unit std
    noise: np.ndarray | None  # (2 n_across, 2 n_along) float32: noise_sigma * N(0,1) + 0.5


@lru_cache(maxsize=8)
def _static(n_across: int, n_along: int, gradient: float, noise_sigma: float) -> _Static:
    rng = np.random.default_rng(_STATIC_SEED)
    a = (np.arange(n_across) + 0.5) / n_across
    l_ = (np.arange(n_along) + 0.5) / n_along
    illumination = BACKGROUND_GREY * (1 + gradient * (0.5 - (a[:, None] + l_[None, :]) / 2))
    texture = gaussian_filter(rng.standard_normal((_TEXTURE_ROWS, n_along)), _TEXTURE_SIGMA_PX)
    texture /= texture.std()
    noise = None
    if noise_sigma > 0:
        noise = noise_sigma * rng.standard_normal((2 * n_across, 2 * n_along), np.float32) + 0.5
    arrays = [illumination.astype(np.float32), texture.astype(np.float32), noise]
    for array in arrays:
        if array is not None:
            array.flags.writeable = False
    return _Static(*arrays)


def axial_positions_mm(config: CameraConfig, length_mm: float) -> np.ndarray:
    """Axial position (mm from the vessel's x = 0 end) of each pixel column along the axis,
    the field of view centred on the vessel's middle: where a travelling wave is sampled."""
    n_along = config.width_px if config.vessel_axis == "horizontal" else config.height_px
    return length_mm / 2 + (np.arange(n_along) + 0.5 - n_along / 2) * config.um_per_px * 1e-3


def render_frame(
    outer_diameter_um: float | np.ndarray,
    inner_diameter_um: float | np.ndarray,
    *,
    config: CameraConfig,
    rng: np.random.Generator,
    t_s: float = 0.0,
    center_offset_um: float = 0.0,
) -> np.ndarray:
    """Bright-field image of the cannulated vessel, ``(height_px, width_px)`` uint8.

    Parameters are the true outer and inner diameters (µm; ``0 <= inner <= outer``), each a
    number or one value per pixel along the axis (a contraction travelling along the vessel,
    :func:`axial_positions_mm`), the camera configuration, a generator for the per-frame
    noise, the time ``t_s`` (s) that sets the slow drift of the centreline, and a fixed
    transverse offset of the centreline (µm). The image model and ground-truth convention
    are in the module docstring.
    """
    horizontal = config.vessel_axis == "horizontal"
    n_across, n_along = (
        (config.height_px, config.width_px) if horizontal else (config.width_px, config.height_px)
    )
    outer = np.atleast_1d(np.asarray(outer_diameter_um, dtype=float))
    inner = np.atleast_1d(np.asarray(inner_diameter_um, dtype=float))
    for name, value in (("outer_diameter_um", outer), ("inner_diameter_um", inner)):
        if value.ndim != 1 or value.size not in (1, n_along):
            raise InputError(f"{name}: expected a number or {n_along} values along the axis")
    if not (np.all(np.isfinite(outer)) and np.all(outer > 0)):
        raise InputError(
            f"outer_diameter_um: expected a positive diameter, got {outer_diameter_um}"
        )
    if not (np.all(np.isfinite(inner)) and np.all((0 <= inner) & (inner <= outer))):
        raise InputError(
            f"inner_diameter_um: expected 0 <= inner <= outer ({outer_diameter_um}), "
            f"got {inner_diameter_um}"
        )
    static = _static(n_across, n_along, config.illumination_gradient, config.noise_sigma)
    # edges as rows: one value, or one per column along the axis
    outer_low, inner_low, inner_high, outer_high = edge_positions_px(
        outer[None, :],
        inner[None, :],
        config=config,
        t_s=t_s,
        center_offset_um=center_offset_um,
    )
    sigma = config.blur_sigma_px
    pixel_edges = np.arange(n_across + 1, dtype=float)[:, None]
    centres = pixel_edges[:-1] + 0.5
    in_vessel = _coverage(pixel_edges, outer_low, outer_high, sigma)
    in_lumen = _coverage(pixel_edges, inner_low, inner_high, sigma)
    centre = (outer_low + outer_high) / 2
    r_outer, r_inner = (outer_high - outer_low) / 2, (inner_high - inner_low) / 2
    depth = np.clip(
        (r_outer - np.abs(centres - centre)) / np.maximum(r_outer - r_inner, 1e-12) * 2 - 0.5, 0, 1
    )
    wall = WALL_OUTER_TRANSMISSION + (WALL_INNER_TRANSMISSION - WALL_OUTER_TRANSMISSION) * (
        depth * depth * (3 - 2 * depth)
    )
    profile = (1 + in_vessel * (wall - 1) + in_lumen * (LUMEN_TRANSMISSION - wall)).astype(
        np.float32
    )

    if config.lumen_texture > 0:
        u = (centres - centre) / np.maximum(r_inner, 1e-12)
        rows = np.rint((np.clip(u, -1, 1) + 1) * 0.5 * (_TEXTURE_ROWS - 1)).astype(np.intp)
        weight = (in_lumen * (config.lumen_texture / BACKGROUND_GREY)).astype(np.float32)
        if rows.shape[1] == 1:
            image = np.take(static.texture, rows[:, 0], axis=0)
        else:
            image = np.take_along_axis(static.texture, rows, axis=0)
        image *= weight
        image += profile
        image *= static.illumination
    else:
        image = profile * static.illumination
    if static.noise is None:
        image += 0.5
    else:
        row, col = rng.integers(0, (n_across + 1, n_along + 1))
        image += static.noise[row : row + n_across, col : col + n_along]
    np.clip(image, 0, 255, out=image)
    frame = image.astype(np.uint8)
    return frame if horizontal else np.ascontiguousarray(frame.T)


@dataclass(frozen=True)
class CameraClock:
    """The camera's own clock: ``offset_s + (1 + drift_ppm 1e-6) t_true`` plus timestamp jitter.

    ``jitter_s`` is the std of a Gaussian truncated at ``JITTER_TRUNCATION`` std (so the
    realised std is 0.9866 ``jitter_s``), drawn independently for every timestamp.
    """

    offset_s: float
    drift_ppm: float
    jitter_s: float
    rng: np.random.Generator

    def __post_init__(self) -> None:
        if not self.drift_ppm > -1e6:
            raise InputError(f"camera.clock_drift_ppm: expected > -1e6, got {self.drift_ppm}")
        if not self.jitter_s >= 0:
            raise InputError(f"camera.jitter_s: expected >= 0, got {self.jitter_s}")

    @property
    def rate(self) -> float:
        """Camera seconds per true second."""
        return 1.0 + self.drift_ppm * 1e-6

    def camera_time_s(self, t_true_s: float) -> float:
        """Jitter-free camera time at true time ``t_true_s``, s."""
        return self.offset_s + self.rate * t_true_s

    def true_time_s(self, camera_time_s: float) -> float:
        """True time at which the (jitter-free) camera clock reads ``camera_time_s``, s."""
        return (camera_time_s - self.offset_s) / self.rate

    def timestamp_s(self, t_true_s: float) -> float:
        """The timestamp the camera stamps on an exposure at ``t_true_s``: clock plus jitter, s."""
        jitter = np.clip(self.rng.standard_normal(), -JITTER_TRUNCATION, JITTER_TRUNCATION)
        return self.camera_time_s(t_true_s) + self.jitter_s * float(jitter)


class SimCamera:
    """Simulated free-running camera: exposes every ``1 / fps`` s of its own clock.

    The first exposure falls at a random phase within the first frame period after the
    clock reads ``clock_offset_s``; exposure k is at camera time ``t0 + k / fps``, so the true
    frame period is ``1 / (fps (1 + clock_drift_ppm 1e-6))``. Each exposure is dropped with
    probability ``drop_probability``; a dropped exposure still uses up its frame index, so
    gaps in the counter show drops. Timestamps are strictly increasing because the jitter is
    bounded (``2 * JITTER_TRUNCATION * jitter_s`` must be below the frame period).

    Use from a loop advancing true (simulation) time ``t``::

        while camera.next_exposure_true_s <= t:
            t_exp = camera.next_exposure_true_s
            frame = camera.capture(t_exp, outer_um(t_exp), inner_um(t_exp))
    """

    def __init__(self, config: CameraConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.period_s = 1.0 / config.fps
        if 2 * JITTER_TRUNCATION * config.jitter_s >= self.period_s:
            raise InputError(
                f"camera.jitter_s: {config.jitter_s} s is too large for {config.fps} fps "
                f"(need < {self.period_s / (2 * JITTER_TRUNCATION):.4g} s)"
            )
        self._rng = rng
        self.clock = CameraClock(
            config.clock_offset_s, config.clock_drift_ppm, config.jitter_s, rng
        )
        self._first_camera_s = config.clock_offset_s + float(rng.uniform(0, self.period_s))
        self._frame_index = 0

    @property
    def next_frame_index(self) -> int:
        """Frame counter value of the next exposure."""
        return self._frame_index

    @property
    def next_exposure_true_s(self) -> float:
        """True time of the next exposure, s."""
        return self.clock.true_time_s(self._first_camera_s + self._frame_index * self.period_s)

    def capture(
        self,
        t_true_s: float,
        outer_diameter_um: float | np.ndarray,
        inner_diameter_um: float | np.ndarray,
    ) -> CameraFrame | None:
        """Expose the pending frame if it is due at ``t_true_s``; None if it is not due yet.

        The diameters (µm) must be the vessel's true ones at :attr:`next_exposure_true_s`:
        one each, or one per pixel along the axis (a travelling wave, :func:`render_frame`);
        the frame's ``t_true_s`` is that exposure instant. One frame per call.
        """
        t_exposure = self.next_exposure_true_s
        if t_true_s < t_exposure:
            return None
        index = self._frame_index
        self._frame_index += 1
        timestamp = self.clock.timestamp_s(t_exposure)
        dropped = bool(self._rng.random() < self.config.drop_probability)
        image = None
        if not dropped:
            image = render_frame(
                outer_diameter_um,
                inner_diameter_um,
                config=self.config,
                rng=self._rng,
                t_s=t_exposure,
            )
        return CameraFrame(index, t_exposure, timestamp, image, dropped)
