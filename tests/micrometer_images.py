"""Stage-micrometer images for tests and benchmarks, drawn independently of the estimator
(``elps.processing.micrometer``): hard-edged lines area-sampled on a finer grid, blurred on a
margin that is then cut off, illuminated unevenly, noisy; shortened lines, a scratch, a dust
blob."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

SHAPE = (480, 640)


def ruling_image(
    period_px: float,
    angle_deg: float,
    *,
    seed: int = 0,
    shape: tuple[int, int] = SHAPE,
    line_width_fraction: float = 0.25,
    blur_px: float = 1.0,
    noise: float = 2.0,
    illumination: float = 0.0,
    partial: bool = False,
    scratch: bool = False,
    dust: bool = False,
    contrast: float = 80.0,
    dark_lines: bool = True,
    supersample: int = 4,
) -> np.ndarray:
    """A micrometer image: lines ``period_px`` apart whose normal points ``angle_deg`` from
    the x axis towards y; each line a hard-edged band ``line_width_fraction`` of the period
    wide, averaged over ``supersample``^2 points a pixel, blurred by ``blur_px`` (Gaussian),
    then cropped (so the blur sees no image edge). ``partial``: only every fifth line spans the
    image, the others 60 % of its height; ``illumination``: vignetting and a tilt of that
    depth; ``scratch``: a bright thin line across; ``dust``: a dark blob."""
    rng = np.random.default_rng(seed)
    margin = math.ceil(4 * blur_px) + 1
    h, w = shape[0] + 2 * margin, shape[1] + 2 * margin
    ys, xs = np.mgrid[0 : h * supersample, 0 : w * supersample]
    xs = (xs + 0.5) / supersample - 0.5
    ys = (ys + 0.5) / supersample - 0.5
    a = math.radians(angle_deg)
    across = (xs - w / 2) * math.cos(a) + (ys - h / 2) * math.sin(a)
    along = -(xs - w / 2) * math.sin(a) + (ys - h / 2) * math.cos(a)
    offset = rng.uniform(0, period_px)
    k = np.round((across - offset) / period_px)
    on_line = np.abs(across - offset - k * period_px) <= line_width_fraction * period_px / 2
    if partial:
        on_line &= (k % 5 == 0) | (np.abs(along) <= 0.3 * min(shape))
    img = np.where(on_line, -contrast if dark_lines else contrast, 0.0)
    img = img.reshape(h, supersample, w, supersample).mean(axis=(1, 3)) + 150.0
    yy, xx = np.indices((h, w), dtype=float)
    if scratch:
        b = a + math.radians(rng.uniform(20, 70))
        d = (xx - w * rng.uniform(0.3, 0.7)) * math.cos(b) + (yy - h * rng.uniform(0.3, 0.7)) * (
            math.sin(b)
        )
        img += 60 * np.exp(-0.5 * d**2)
    if dust:
        cx, cy, r = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h, rng.uniform(10, 25)
        img -= 90 * np.exp(-0.5 * ((xx - cx) ** 2 + (yy - cy) ** 2) / r**2)
    if blur_px > 0:
        img = ndimage.gaussian_filter(img, blur_px)
    img = img[margin:-margin, margin:-margin]
    if illumination > 0:
        yy, xx = np.indices(shape, dtype=float)
        gx, gy = rng.uniform(-1, 1, 2)
        u, v = xx / shape[1] - 0.5, yy / shape[0] - 0.5
        img = img * (1 - 2 * illumination * (u**2 + v**2) + 0.5 * illumination * (gx * u + gy * v))
    return np.clip(img + rng.normal(0, noise, shape), 0, 255)


HARD = {
    "blur_px": 1.5,
    "noise": 10.0,
    "illumination": 0.5,
    "partial": True,
    "scratch": True,
    "dust": True,
    "contrast": 40.0,
}
