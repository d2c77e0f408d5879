"""Bright-field scenes of a cannulated vessel among distractors, with known diameters.

Written independently of the project's simulated camera (elps.acquisition.sim.camera): its
own optics and its own distractors, so that the diameter tracker is checked on images it was
not tuned on. A scene is a horizontal (or, transposed, vertical) vessel seen in transmission:

- background: illumination ``1 - vignetting * r^2 + gradient * x`` (r: distance from the
  frame's centre over the half-diagonal), times faint halo rings (dust on the optics);
- vessel: a straight tube at a small tilt whose wall is a band of transmission ``wall_t``
  from the outer radius R to the inner radius r (a little darker towards its outer edge),
  and whose lumen passes the light through the walls above and below it (``lumen_t``) and a
  coarse texture; the diameters follow phasic contractions over the frames;
- distractors, each a kind of its own (:data:`KINDS`): a straight line (suture, hair, pin)
  at 0-40 degrees to the axis whose nearest point lies 3-150 px outside a wall, 2-12 px thick,
  darker or lighter than the wall; a line along the whole view nearly parallel to a wall
  (0-5 degrees), 5-150 px outside it and darker than it, static while the wall contracts
  away from it (the suture of a real recording); 1-6 air bubbles (dark rings with a bright
  centre) on or near the outer walls; a dark cannula with its tie at one end; halo rings;
  uneven illumination; thin low-contrast walls; fast contractions; defocus; noise; 12- and
  16-bit frames; and all of them together (but thin walls);
- optics: area-sampled pixels (pixel ``i`` spans ``[i, i + 1)``), a Gaussian point spread
  function, Gaussian noise, rounding to the frame's bit depth.

Truth: outer and inner diameters perpendicular to the vessel axis, pixels, per frame. The
cannula and its tie cover the first ``cannula_px`` columns, where the vessel is not free: the
truth is the free segment's diameter. ``roi`` of each scene leaves nothing out (the tracker
must exclude the cannula itself).

Used by tests/processing/test_diameter.py (fixed seeds) and benchmarks/bench_diameter.py
(fresh seeds each run).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

KINDS = (
    "line",
    "parallel_line",
    "bubbles",
    "cannula",
    "halos",
    "illumination",
    "thin_wall",
    "contraction",
    "defocus",
    "noise",
    "12bit",
    "16bit",
    "all",
)
"""Distractor kinds: each is a plain scene plus that one distractor; "all" combines them
(on 8-bit frames)."""


@dataclass(frozen=True)
class Scene:
    """A rendered sequence: ``frames`` (n, h, w) uint8 or uint16, the true ``outer_px`` and
    ``inner_px`` (n,) perpendicular to the axis, ``axis`` of the vessel, ``kind``, ``seed``."""

    frames: np.ndarray
    outer_px: np.ndarray
    inner_px: np.ndarray
    axis: str
    kind: str
    seed: int


def _coverage(lo: np.ndarray, hi: np.ndarray, height: int) -> np.ndarray:
    """(h, w) fraction of each pixel row [y, y + 1) inside [lo(x), hi(x)] per column."""
    y = np.arange(height, dtype=np.float64)[:, None]
    return np.clip(np.minimum(y + 1, hi[None]) - np.maximum(y, lo[None]), 0.0, 1.0)


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Zero-mean, unit-sigma random field smooth over ``scale_px``."""
    field = cv2.GaussianBlur(rng.normal(size=shape).astype(np.float32), (0, 0), scale_px)
    return field / (field.std() + 1e-12)


def _line_mask(
    shape: tuple[int, int], p0: tuple[float, float], p1: tuple[float, float], width_px: float
) -> np.ndarray:
    """Anti-aliased (h, w) mask of the segment p0-p1 ((x, y) px), ``width_px`` thick."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    d = np.array(p1) - np.array(p0)
    length = np.hypot(*d)
    t = np.clip(((x - p0[0]) * d[0] + (y - p0[1]) * d[1]) / length**2, 0.0, 1.0)
    dist = np.hypot(x - p0[0] - t * d[0], y - p0[1] - t * d[1])
    return np.clip(width_px / 2 + 0.5 - dist, 0.0, 1.0)


def _ring_mask(
    shape: tuple[int, int], centre: tuple[float, float], radius_px: float, width_px: float
) -> np.ndarray:
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    dist = np.abs(np.hypot(x - centre[0], y - centre[1]) - radius_px)
    return np.clip(width_px / 2 + 0.5 - dist, 0.0, 1.0)


def _outer_diameters(rng: np.random.Generator, n: int, fast: bool) -> np.ndarray:
    """Outer diameters (n,) px through phasic contractions (fast: a 4-7-frame period)."""
    diastole = rng.uniform(150.0, 280.0)
    depth = rng.uniform(0.25, 0.45)
    period = rng.uniform(4.0, 7.0) if fast else rng.uniform(12.0, 30.0)
    phase = rng.uniform(0, 2 * np.pi)
    t = np.arange(n)
    # A contraction is a short dip of the outer diameter: (1 - cos)^2 pulses.
    pulse = (0.5 * (1 - np.cos(2 * np.pi * t / period + phase))) ** 3
    outer = diastole * (1 - depth * pulse)
    return outer


def render(kind: str, seed: int, n_frames: int = 24, vertical: bool = False) -> Scene:
    """A scene of ``kind`` (:data:`KINDS`) drawn from ``seed``: ``n_frames`` frames of
    640 x 480 (480 x 640 when ``vertical``)."""
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    rng = np.random.default_rng(seed)
    every = kind == "all"
    h, w = 480, 640
    depth_bits = {"12bit": 12, "16bit": 16}.get(kind, 8)
    full = 2.0**depth_bits - 1

    # Vessel geometry and its course over time.
    outer = _outer_diameters(rng, n_frames, fast=kind == "contraction" or every)
    thin = kind == "thin_wall"
    wall0 = rng.uniform(2.0, 4.0) if thin else rng.uniform(6.0, 16.0)
    # Wall cross-section area kept: thickness * (outer - thickness) constant.
    area = wall0 * (outer[0] - wall0)
    wall = 0.5 * (outer - np.sqrt(np.maximum(outer**2 - 4 * area, 0.0)))
    inner = outer - 2 * wall
    tilt = np.radians(rng.uniform(-3.0, 3.0))
    centre_y = h / 2 + rng.uniform(-30.0, 30.0)
    lumen_t = rng.uniform(0.9, 0.98)
    # A thin wall is 6-12 % darker than the lumen beside it (10-20 % below the background).
    wall_t = lumen_t - rng.uniform(0.06, 0.12) if thin else rng.uniform(0.45, 0.75)
    texture_amp = rng.uniform(0.01, 0.04)
    psf = rng.uniform(0.7, 1.3)
    noise = rng.uniform(1.0, 3.0)
    if kind == "defocus":
        psf = rng.uniform(2.0, 4.0)
    if kind == "noise":
        noise = rng.uniform(6.0, 15.0)
    if every:
        psf, noise = rng.uniform(1.0, 2.5), rng.uniform(3.0, 8.0)
    level = rng.uniform(0.6, 0.85)  # background brightness, fraction of full scale

    # Static background: illumination and halos.
    y, x = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    vignetting, gradient = 0.05, 0.0
    if kind == "illumination" or every:
        vignetting, gradient = rng.uniform(0.25, 0.5), rng.uniform(-0.3, 0.3)
    r2 = ((x - w / 2) ** 2 + (y - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    light = (1 - vignetting * r2) * (1 + gradient * (x / w - 0.5))
    static = np.ones((h, w))
    if kind == "halos" or every:
        for _ in range(rng.integers(3, 8)):
            centre = (rng.uniform(0, w), rng.uniform(0, h))
            ring = _ring_mask((h, w), centre, rng.uniform(20.0, 80.0), rng.uniform(2.0, 5.0))
            static *= 1 - rng.uniform(0.02, 0.06) * cv2.GaussianBlur(ring, (0, 0), 1.5)

    # Distractors in front of the background (outside the vessel).
    cross = np.cos(tilt)
    edge_lo0 = centre_y - outer.max() / 2 / cross + np.tan(tilt) * (x[0] - w / 2)
    edge_hi0 = centre_y + outer.max() / 2 / cross + np.tan(tilt) * (x[0] - w / 2)
    if kind == "parallel_line" or every:
        # A suture or hair along the whole view, nearly parallel to the wall and darker than
        # it, on the side of one wall: it is static while the wall moves away from it as the
        # vessel contracts. ``gap`` is its clearance from the diastolic wall where it is
        # nearest (it runs away from the wall at 0-5 degrees).
        upper = rng.random() < 0.5
        angle = np.radians(rng.uniform(0.0, 5.0))
        thick = rng.uniform(2.0, 12.0)
        sign = -1.0 if upper else 1.0  # away from the vessel
        wall_y = edge_lo0 if upper else edge_hi0
        # The line is nearest to the wall at one end of the view, the left (+1) or the right
        # (-1), and runs away from it towards the other; that end is inside the frame.
        end = rng.choice([1.0, -1.0])
        room = (wall_y if upper else h - wall_y)[0 if end > 0 else w - 1] - thick - 10.0
        gap = rng.uniform(5.0, max(6.0, min(150.0, room)))
        x_near = 0.0 if end > 0 else float(w)
        y_near = wall_y[0 if end > 0 else w - 1] + sign * (gap + thick / 2)
        slope = np.tan(tilt) + end * sign * np.tan(angle)
        p0 = (x_near - 2000.0, y_near - 2000.0 * slope)
        p1 = (x_near + 2000.0, y_near + 2000.0 * slope)
        line_t = wall_t * rng.uniform(0.3, 0.85)
        static *= 1 - (1 - line_t) * _line_mask((h, w), p0, p1, thick)
    if kind == "line" or every:
        upper = rng.random() < 0.5
        gap = rng.uniform(3.0, 150.0)
        angle = np.radians(rng.uniform(0.0, 40.0))
        thick = rng.uniform(2.0, 12.0)
        tip_x = rng.uniform(0.0, w)
        toward = rng.choice([-1.0, 1.0])  # the line runs from its tip to the left or right
        sign = -1.0 if upper else 1.0  # away from the vessel
        wall_y = edge_lo0 if upper else edge_hi0
        tip = (tip_x, wall_y[int(np.clip(tip_x, 0, w - 1))] + sign * (gap + thick / 2))
        far = (tip[0] + toward * 2000 * np.cos(angle), tip[1] + sign * 2000 * np.sin(angle))
        line_t = np.clip(wall_t * rng.uniform(0.4, 1.4), 0.1, 0.93)
        mask = _line_mask((h, w), tip, far, thick)
        static *= 1 - (1 - line_t) * mask
    cannula_px = 0
    if kind == "cannula" or every:
        cannula_px = int(rng.uniform(70.0, 130.0))
        left = rng.random() < 0.5
        span = slice(0, cannula_px) if left else slice(w - cannula_px, w)
        tube = np.zeros((h, w))
        half = outer.max() / 2 * rng.uniform(0.9, 1.2)
        tube[:, span] = _coverage(centre_y - half + 0 * x[0], centre_y + half + 0 * x[0], h)[
            :, span
        ]
        static *= 1 - rng.uniform(0.6, 0.85) * tube
        tie_x = cannula_px - rng.uniform(5.0, 20.0) if left else w - cannula_px + rng.uniform(5, 20)
        tie_w = rng.uniform(6.0, 14.0)
        tie = np.clip(tie_w / 2 + 0.5 - np.abs(x - tie_x), 0, 1) * (
            np.abs(y - centre_y) < half + rng.uniform(10.0, 30.0)
        )
        static *= 1 - rng.uniform(0.6, 0.9) * tie

    bubbles = []
    if kind == "bubbles" or every:
        for _ in range(rng.integers(1, 7)):
            radius = rng.uniform(7.0, 15.0)
            bx = rng.uniform(0.08, 0.92) * w
            upper = rng.random() < 0.5
            # The bubble's outside sits 0-10 px beyond the wall, or overlaps it by up to 3 px.
            offset = radius + rng.uniform(-3.0, 10.0)
            bubbles.append((bx, upper, offset, radius))

    frames = np.empty((n_frames, h, w), np.uint16 if depth_bits > 8 else np.uint8)
    texture = _smooth_field(rng, (h, w), rng.uniform(2.0, 5.0))
    for k in range(n_frames):
        centre = centre_y + np.tan(tilt) * (x[0] - w / 2)
        half_o, half_i = outer[k] / 2 / cross, inner[k] / 2 / cross
        shell = _coverage(centre - half_o, centre + half_o, h) - _coverage(
            centre - half_i, centre + half_i, h
        )
        # The wall is darkest at its outer edge (its tangential path), lighter inwards.
        depth_in = np.abs(y - centre[None]) - half_i
        shade = 1 + 0.15 * np.clip(1 - depth_in / np.maximum(half_o - half_i, 1e-6), 0, 1)
        lumen = _coverage(centre - half_i, centre + half_i, h)
        transmission = (
            1 - (1 - wall_t) * shell / shade - (1 - lumen_t) * lumen + texture_amp * texture * lumen
        )
        image = light * static * transmission
        for bx, upper, offset, radius in bubbles:
            by = centre[int(bx)] + (-1 if upper else 1) * (half_o + offset)
            # A bubble on the wall hides what is under it; at the wall it is the wall's shade.
            ring = _ring_mask((h, w), (bx, by), radius - 1.5, 3.0)
            disc = np.hypot(x - bx, y - by) < radius - 3
            image = image * (1 - 0.55 * ring)
            image = np.where(disc, np.maximum(image, 1.08 * light), image)
        image = cv2.GaussianBlur(image.astype(np.float32), (0, 0), psf)
        image = image * level * full + rng.normal(0.0, noise * full / 255.0, (h, w))
        frames[k] = np.clip(np.round(image), 0, full)

    if vertical:
        frames = np.ascontiguousarray(np.swapaxes(frames, 1, 2))
    return Scene(
        frames, outer.copy(), inner.copy(), "vertical" if vertical else "horizontal", kind, seed
    )


def errors(scene: Scene, table) -> dict:
    """Outer and inner errors of a tracker ``table`` (pixels, rows = frames) on ``scene``:
    outer RMS and worst, the fraction of frames with an inner diameter (every scene's
    lumen is open) and the inner RMS over them."""
    outer = table["outer_diameter"].to_numpy() - scene.outer_px
    inner = table["inner_diameter"].to_numpy() - scene.inner_px
    with np.errstate(invalid="ignore"):
        return {
            "outer_rms_px": float(np.sqrt(np.mean(outer**2))),
            "outer_worst_px": float(np.max(np.abs(outer))),
            "inner_coverage": float(np.isfinite(inner).mean()),
            "inner_rms_px": float(np.sqrt(np.nanmean(inner**2))),
        }
