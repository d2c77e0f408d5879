"""The vessel's walls on one camera image, for drawing over it.

The live feed sends frames downscaled to fit a datagram (``elps.live``), and the review mode
reads full frames from the stored video; both are measured here with the tracker of
:mod:`elps.processing.diameter` (:func:`~elps.processing.diameter.detect_edges`, which gives
every scan line's edges as well as the frame's diameters), on an image at most
:data:`MAX_TRACKED_PIXELS` large so that one frame costs about 10 ms.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass

import cv2
import numpy as np

from elps.errors import InputError
from elps.processing.diameter import LineEdges, TrackerSettings, detect_edges

MAX_TRACKED_PIXELS = 60000
"""Largest image measured (and sent to the page), pixels: the feed's frames are about this
size; a larger image (review mode) is downscaled with ``cv2.INTER_AREA`` first."""

LOW_CONFIDENCE = 0.5
"""Tracking confidence (0-1, :mod:`elps.processing.diameter`) below which the page warns."""

JPEG_QUALITY = 85
"""Quality of the JPEG images sent to the page (a greyscale image of ~280 x 210 px is then
about 10 kB)."""


@dataclass(frozen=True)
class TrackedImage:
    """One image as the page shows it, with the walls measured on it.

    ``walls``: {"outer_low", "outer_high", "inner_low", "inner_high"} -> polyline
    ``[[x, y], ...]`` in the pixels of the image sent (``width_px`` x ``height_px``), one
    point per scan line kept by the tracker (empty where the wall was not found).
    Diameters are in µm of the original frame (pixels when the run has no calibration),
    NaN when not measured; ``confidence`` 0-1.
    """

    jpeg_base64: str
    width_px: int
    height_px: int
    walls: dict[str, list[list[float]]]
    outer_diameter_um: float
    inner_diameter_um: float
    confidence: float

    def as_message(self) -> dict:
        """The JSON-ready form the page reads (NaN as None)."""
        return {
            "jpeg": self.jpeg_base64,
            "width": self.width_px,
            "height": self.height_px,
            "walls": self.walls,
            "outer_um": _finite_or_none(self.outer_diameter_um),
            "inner_um": _finite_or_none(self.inner_diameter_um),
            "confidence": _finite_or_none(self.confidence),
        }


def _finite_or_none(value: float) -> float | None:
    return round(float(value), 3) if math.isfinite(value) else None


def fit_to_budget(image: np.ndarray) -> tuple[np.ndarray, float]:
    """``image`` downscaled (``cv2.INTER_AREA``) to at most :data:`MAX_TRACKED_PIXELS`, and
    the scale applied (pixels out per pixel in, 1 when it already fits)."""
    if image.size <= MAX_TRACKED_PIXELS:
        return image, 1.0
    scale = math.sqrt(MAX_TRACKED_PIXELS / image.size)
    size = (max(1, int(image.shape[1] * scale)), max(1, int(image.shape[0] * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), scale


def _settings(scale: float) -> TrackerSettings:
    """The tracker's defaults suit 50-400 px vessels at full size; a downscaled image has
    narrower bands and a narrower smallest vessel in proportion."""
    defaults = TrackerSettings()
    return TrackerSettings(
        band_px=max(2, round(defaults.band_px * scale)),
        min_diameter_px=max(8.0, defaults.min_diameter_px * scale),
    )


def _polyline(along: np.ndarray, across: np.ndarray, keep: np.ndarray, horizontal: bool):
    """[[x, y], ...] of the kept, finite edges of one wall."""
    ok = keep & np.isfinite(across)
    a, c = np.round(along[ok], 1).tolist(), np.round(across[ok], 1).tolist()
    return [list(p) for p in (zip(a, c, strict=True) if horizontal else zip(c, a, strict=True))]


def _walls(edges: LineEdges) -> dict[str, list[list[float]]]:
    along = edges.geometry.line_center_px
    horizontal = edges.geometry.axis == "horizontal"
    return {
        "outer_low": _polyline(along, edges.outer_low_px[0], edges.outer_inlier[0], horizontal),
        "outer_high": _polyline(along, edges.outer_high_px[0], edges.outer_inlier[0], horizontal),
        "inner_low": _polyline(along, edges.inner_low_px[0], edges.inner_inlier[0], horizontal),
        "inner_high": _polyline(along, edges.inner_high_px[0], edges.inner_inlier[0], horizontal),
    }


def track_image(
    image: np.ndarray, scale: float, um_per_px: float | None, axis: str = "auto"
) -> TrackedImage:
    """Walls and diameters of one greyscale ``image`` (2-D uint8) that is ``scale`` times
    the original frame (downscaled px per original px), with ``um_per_px`` the original
    frame's calibration (None: diameters in original pixels). ``axis``: the vessel's
    direction ("horizontal", "vertical") or "auto". An image the tracker cannot measure
    (too small, no vessel) gives empty walls and NaN diameters, not an error: the page goes
    on showing the camera."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise InputError(f"image: expected a 2-D uint8 array, got {image.dtype} {image.shape}")
    image, extra = fit_to_budget(image)
    scale *= extra
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise InputError(f"image: could not be encoded as JPEG ({image.shape})")
    jpeg = base64.b64encode(encoded.tobytes()).decode("ascii")
    empty: dict[str, list[list[float]]] = {
        k: [] for k in ("outer_low", "outer_high", "inner_low", "inner_high")
    }
    try:
        edges = detect_edges(image, axis=axis, settings=_settings(scale))
    except InputError:  # an image too small to hold a vessel: shown without walls
        return TrackedImage(jpeg, image.shape[1], image.shape[0], empty, math.nan, math.nan, 0.0)
    row = edges.per_frame.iloc[0]
    to_um = (um_per_px or 1.0) / scale
    return TrackedImage(
        jpeg,
        image.shape[1],
        image.shape[0],
        _walls(edges),
        float(row["outer_px"]) * to_um,
        float(row["inner_px"]) * to_um,
        float(row["confidence"]) if math.isfinite(row["confidence"]) else 0.0,
    )
