"""µm per pixel from an image of a stage micrometer: parallel ruling lines at a known spacing,
in any orientation (``elps-calibrate-scale``; docs/calibration.md).

The estimate, in four steps:

1. Coarse orientation and period: the peak of the 2-D power spectrum of the image (mean
   removed, Hann window), searched between ``MIN_PERIOD_PX`` and a quarter of the image's
   smaller side; a peak at half or a third of its frequency with a good share of its power
   is the fundamental (thin lines have strong harmonics). A peak that does not stand far
   above the spectrum's median is no ruling.
2. Orientation refined, on the disc inscribed in the image (every line's chord through it is
   centred on the normal through the centre, so a small angle error shifts no line): the
   direction across the lines that leaves the most energy at the ruling's frequency and its
   harmonics in the image projected onto it (the profile).
3. The profile: pixels binned by their coordinate across the lines (1 px bins, each sample
   at its pixels' mean coordinate), the slow trend of uneven illumination removed by
   subtracting its moving average over exactly one period (which leaves the ruling's
   harmonics untouched); the period refined as the peak of its periodogram.
4. Line positions: in a Hann window two periods long on each line, the phase of the
   fundamental gives the line's position to a fraction of a pixel, whatever the lines' shape
   or polarity. Windows where the ruling is weak (beyond the ruling's end) are left out; the
   positions are fitted by a line against their index (lines missed in between keep their
   index), outliers (a scratch, dust) are dropped, and the fit repeated at the new period.
   The slope is the period in px, its standard error from the fit's residuals (widened for
   their lag-1 correlation); µm per px is the spacing over it, with a Student-t 95 %
   interval. A period that explains too little of the profile's variance is no ruling.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import scipy.optimize
import scipy.stats
import tifffile

import elps
from elps.errors import InputError
from elps.rundir import utc_now
from elps.scale import ScaleCalibration

log = logging.getLogger(__name__)

MIN_PERIOD_PX = 3.0
"""The shortest line period measured, px (the ruling's fundamental needs 3 samples a cycle)."""
MIN_LINES = 4
"""Fewest ruling lines for a measurement."""
PEAK_TO_MEDIAN_MIN = 1000.0
"""How far the ruling's spectral peak must stand above the median of the searched spectrum
(power ratio). White noise alone peaks at about 20 times its median on a 512 px image; a
ruling of 10 grey levels in noise of 20 reaches about 10^5."""
HARMONIC_SHARE = 0.2
"""A spectral peak at 1/2 or 1/3 of the highest one's frequency with at least this share of
its power makes that the fundamental."""
WEAK_WINDOW_FRACTION = 0.3
"""Windows whose fundamental is weaker than this fraction of the median are not lines."""
OUTLIER_MADS = 4.0
"""Positions farther than this many (scaled) median absolute deviations from the fit are
dropped."""
MAX_SCATTER_PERIODS = 0.1
MIN_PERIODIC_FRACTION = 0.3
"""Least share of the profile's variance that the ruling's period must explain."""
"""A ruling whose line positions scatter about the fit by more than this share of the
period is not regular enough to measure."""


@dataclass(frozen=True)
class RulingMeasurement:
    """The ruling's line period in an image, px, with its uncertainty.

    period_px, period_standard_error_px : the period along the normal to the lines and its
        standard error (from the scatter of the line positions about their fit).
    angle_deg : direction of the normal to the lines, degrees from the image's x axis
        (columns increasing) towards its y axis (rows increasing), in [0, 180).
    n_lines : line positions used in the fit.
    residual_std_px : their scatter about the fit, px.
    """

    period_px: float
    period_standard_error_px: float
    angle_deg: float
    n_lines: int
    residual_std_px: float

    def scale(self, spacing_um: float) -> tuple[float, float, tuple[float, float]]:
        """µm per pixel for a ruling of ``spacing_um``: (value, standard error, 95 % interval)."""
        if not (math.isfinite(spacing_um) and spacing_um > 0):
            raise InputError(f"spacing_um: expected a line spacing > 0 µm, got {spacing_um!r}")
        half_px = scipy.stats.t.ppf(0.975, self.n_lines - 2) * self.period_standard_error_px
        um_per_px = spacing_um / self.period_px
        se = spacing_um * self.period_standard_error_px / self.period_px**2
        low = spacing_um / (self.period_px + half_px)
        high = spacing_um / (self.period_px - half_px) if half_px < self.period_px else math.inf
        return um_per_px, se, (low, high)


def measure_ruling(image: np.ndarray) -> RulingMeasurement:
    """The line period (px) and orientation of a ruling in a grey ``image`` (H, W).

    InputError "no ruling found" (with why) for an image without a regular set of parallel
    lines: blank, noise only, too few lines, or lines too irregular to fit.
    """
    img = np.asarray(image, float)
    if img.ndim != 2 or min(img.shape) < 16 or not np.all(np.isfinite(img)):
        raise InputError(
            f"image of shape {img.shape}: expected a finite grey image of at least 16 x 16 px"
        )
    if np.ptp(img) == 0:
        raise _no_ruling("the image is uniform")
    frequency, angle = _spectral_peak(img)
    h, w = img.shape
    ys, xs = np.indices(img.shape, dtype=float)
    diameter_px = min(h, w) - 1.0
    # the inscribed disc: every line's chord through it is centred on the normal through the
    # centre, so a small error of the angle shifts no line along the normal (in the whole
    # rectangle the lines near its corners are off-centre: they would shift and tilt the fit)
    disc = np.hypot(xs - (w - 1) / 2, ys - (h - 1) / 2) <= diameter_px / 2
    coords = (xs[disc], ys[disc])
    values = img[disc]
    angle = _refine_angle(coords, values, angle, frequency, diameter_px)
    s, profile = _profile(coords, values, angle)
    # within a bin and a half of the 2-D spectrum's frequency
    frequency = _refine_frequency(s, profile, frequency, 1.5 / min(img.shape))
    period_px = 1.0 / frequency
    for _ in range(10):  # each fit's period places the next fit's windows
        fit = _fit_positions(s, profile, period_px)
        converged = abs(fit.period_px - period_px) < 1e-7 * period_px
        period_px = fit.period_px
        if converged:
            break
    return RulingMeasurement(
        period_px=fit.period_px,
        period_standard_error_px=fit.period_standard_error_px,
        angle_deg=math.degrees(angle) % 180.0,
        n_lines=fit.n_lines,
        residual_std_px=fit.residual_std_px,
    )


def _no_ruling(why: str) -> InputError:
    return InputError(f"no ruling found: {why}; expected an image of parallel, evenly spaced lines")


def _spectral_peak(img: np.ndarray) -> tuple[float, float]:
    """(frequency in cycles/px, angle of the normal in rad) of the ruling's fundamental."""
    h, w = img.shape
    window = np.outer(np.hanning(h), np.hanning(w))
    power = np.abs(np.fft.rfft2((img - img.mean()) * window)) ** 2
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    radius = np.hypot(fx, fy)
    searched = (radius >= 4.0 / min(h, w)) & (radius <= 1.0 / MIN_PERIOD_PX)
    if not searched.any():
        raise _no_ruling(f"a {w} x {h} px image is too small")
    masked = np.where(searched, power, 0.0)
    median = float(np.median(power[searched]))
    iy, ix = np.unravel_index(int(np.argmax(masked)), masked.shape)
    peak = float(masked[iy, ix])
    if not peak > PEAK_TO_MEDIAN_MIN * max(median, np.finfo(float).tiny):
        ratio = peak / median if median > 0 else 0.0
        raise _no_ruling(
            f"the strongest periodic component stands only {ratio:.0f} times above the "
            f"spectrum's median (a ruling stands above {PEAK_TO_MEDIAN_MIN:g})"
        )
    f_peak = np.array([fx[0, ix], fy[iy, 0]])
    for m in (3, 2):  # the fundamental, if the highest peak is a harmonic
        sub = f_peak / m
        if np.hypot(*sub) < 4.0 / min(h, w):
            continue
        near = (np.hypot(fx - sub[0], fy - sub[1]) <= 1.5 / min(h, w)) | (
            np.hypot(fx + sub[0], fy + sub[1]) <= 1.5 / min(h, w)
        )
        if near.any() and power[near].max() >= HARMONIC_SHARE * peak:
            f_peak = sub
            break
    frequency = float(np.hypot(*f_peak))
    if frequency * min(h, w) < MIN_LINES:
        raise _no_ruling(f"fewer than {MIN_LINES} lines across the image")
    return frequency, math.atan2(f_peak[1], f_peak[0])


def _grid_then_bounded(objective, centre: float, half_width: float, xatol: float) -> float:
    """The maximum of ``objective`` over ``centre`` +- ``half_width``: the best of a grid (its
    main lobe, not a side lobe), refined within one grid step by a bounded scalar search."""
    grid = np.linspace(centre - half_width, centre + half_width, 25)
    best = grid[int(np.argmax([objective(x) for x in grid]))]
    step = grid[1] - grid[0]
    result = scipy.optimize.minimize_scalar(
        lambda x: -objective(x),
        bounds=(best - step, best + step),
        method="bounded",
        options={"xatol": xatol},
    )
    return float(result.x)


def _refine_angle(
    coords: tuple[np.ndarray, np.ndarray],
    values: np.ndarray,
    angle: float,
    frequency: float,
    extent_px: float,
) -> float:
    """The normal's angle (rad) near ``angle`` at which the projected profile holds the most
    energy at the ruling's frequency and its harmonics: the lines are then not smeared across
    bins. (The energy in a band, not at one frequency, so that the coarse frequency's error
    does not pull the angle.)"""

    def energy(a: float) -> float:
        _, profile = _profile(coords, values, a)
        spectrum = np.abs(np.fft.rfft(profile - profile.mean())) ** 2
        return float(spectrum[np.fft.rfftfreq(len(profile)) >= 0.5 * frequency].sum())

    # the 2-D spectrum's angular resolution, one frequency bin at the ruling's frequency
    half_width = min(0.3, 2.0 / (frequency * extent_px))
    return _grid_then_bounded(energy, angle, half_width, 1e-6)


def _refine_frequency(
    s: np.ndarray, profile: np.ndarray, frequency: float, half_width: float
) -> float:
    """The peak of the profile's periodogram (cycles/px) near the spectrum's ``frequency``."""
    detrended = _detrended(s, profile, 1.0 / frequency)
    valid = np.isfinite(detrended)
    s, detrended = s[valid], detrended[valid]

    def power(f: float) -> float:
        return float(np.abs(np.sum(detrended * np.exp(-2j * np.pi * f * s))) ** 2)

    low = max(frequency - half_width, 1.0 / (s[-1] - s[0]))
    centre = (low + frequency + half_width) / 2
    return _grid_then_bounded(power, centre, frequency + half_width - centre, 1e-9)


def _profile(
    coords: tuple[np.ndarray, np.ndarray], values: np.ndarray, angle: float
) -> tuple[np.ndarray, np.ndarray]:
    """The image projected across the lines: (coordinate s of each 1 px bin's pixels, px;
    their mean grey level), bins without pixels left out."""
    s = coords[0] * math.cos(angle) + coords[1] * math.sin(angle)
    s0 = s.min()
    bins = (s - s0).astype(np.int64)
    count = np.bincount(bins)
    keep = count > 0
    mean_s = np.bincount(bins, weights=s)[keep] / count[keep]
    mean_value = np.bincount(bins, weights=values)[keep] / count[keep]
    return mean_s, mean_value


@dataclass(frozen=True)
class _Fit:
    period_px: float
    period_standard_error_px: float
    n_lines: int
    residual_std_px: float


def _detrended(s: np.ndarray, profile: np.ndarray, period_px: float) -> np.ndarray:
    """``profile`` less its moving average over one period (the illumination's trend)."""
    cumulative = np.concatenate([[0.0], np.cumsum(profile)])
    position = np.concatenate([[s[0] - 0.5], (s[1:] + s[:-1]) / 2, [s[-1] + 0.5]])
    lo = np.interp(s - period_px / 2, position, cumulative)
    hi = np.interp(s + period_px / 2, position, cumulative)
    width = np.interp(s + period_px / 2, position, np.arange(len(position))) - np.interp(
        s - period_px / 2, position, np.arange(len(position))
    )
    trend = (hi - lo) / np.maximum(width, 1e-9)
    inside = (s - period_px / 2 >= position[0]) & (s + period_px / 2 <= position[-1])
    return np.where(inside, profile - trend, np.nan)


def _fit_positions(s: np.ndarray, profile: np.ndarray, period_px: float) -> _Fit:
    """Line positions from the fundamental's phase in each period-long window, fitted by a
    line against their index; see the module docstring."""
    detrended = _detrended(s, profile, period_px)
    valid = np.isfinite(detrended)
    s, detrended = s[valid], detrended[valid]
    omega = 2 * np.pi / period_px
    # a line at x adds cos(omega (s - x)) to the profile: its phase there is -omega x; the
    # global phase puts a window on each line, centred on it
    line0 = -np.angle(np.sum(detrended * np.exp(-1j * omega * s))) / omega
    first = math.ceil((s[0] + period_px - line0) / period_px)
    last = math.floor((s[-1] - period_px - line0) / period_px)
    index = np.arange(first, last + 1)
    if len(index) < MIN_LINES:
        raise _no_ruling(f"{len(index)} line(s) across the profile, fewer than {MIN_LINES}")
    centres = index * period_px + line0
    edges = np.searchsorted(s, np.column_stack([centres - period_px, centres + period_px]))
    positions = np.empty(len(index))
    amplitude = np.empty(len(index))
    for j, (lo, hi) in enumerate(edges):
        # a Hann window two periods long: little leakage of the trend and the harmonics into
        # the fundamental's phase, whatever the window's alignment with the samples
        ds = s[lo:hi] - centres[j]
        taper = np.cos(np.pi * ds / (2 * period_px)) ** 2
        c = np.sum(taper * detrended[lo:hi] * np.exp(-1j * omega * ds))
        positions[j] = centres[j] - np.angle(c) / omega
        amplitude[j] = np.abs(c) / max(taper.sum(), 1e-12)
    strong = amplitude >= WEAK_WINDOW_FRACTION * np.median(amplitude)
    index, positions = index[strong], positions[strong]
    keep = np.ones(len(index), bool)
    for _ in range(5):
        if keep.sum() < MIN_LINES:
            raise _no_ruling(f"{keep.sum()} regularly spaced line(s), fewer than {MIN_LINES}")
        slope, intercept = np.polyfit(index[keep], positions[keep], 1)
        residual = positions - (slope * index + intercept)
        mad = 1.4826 * np.median(np.abs(residual[keep] - np.median(residual[keep])))
        new_keep = np.abs(residual) <= OUTLIER_MADS * max(mad, 1e-3 * period_px)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    k, x = index[keep], positions[keep]
    n = len(k)
    if n < MIN_LINES:
        raise _no_ruling(f"{n} regularly spaced line(s), fewer than {MIN_LINES}")
    slope, intercept = np.polyfit(k, x, 1)
    residual = x - (slope * k + intercept)
    residual_std = float(np.sqrt(np.sum(residual**2) / (n - 2)))
    if residual_std > MAX_SCATTER_PERIODS * slope:
        raise _no_ruling(
            f"line positions scatter by {residual_std:.2f} px about a period of {slope:.2f} px"
        )
    periodic = _periodic_fraction(s, detrended, slope, intercept)
    if periodic < MIN_PERIODIC_FRACTION:
        raise _no_ruling(
            f"a period of {slope:.2f} px explains only {100 * periodic:.0f} % of the profile's "
            f"variance (a ruling: above {100 * MIN_PERIODIC_FRACTION:.0f} %)"
        )
    # neighbouring positions share errors (the pixel grid beats slowly against the ruling,
    # and the windows overlap): fewer independent positions, by their lag-1 correlation
    lag = float(np.sum(residual[:-1] * residual[1:]))
    energy = float(np.sum(residual**2))
    rho = min(max(lag / energy, 0.0), 0.9) if energy > 0 else 0.0
    se = residual_std / math.sqrt(np.sum((k - k.mean()) ** 2)) * math.sqrt((1 + rho) / (1 - rho))
    return _Fit(float(slope), float(se), n, residual_std)


def _periodic_fraction(s: np.ndarray, detrended: np.ndarray, period_px: float, line0: float):
    """Share of the profile's variance that one period's mean waveform (the profile folded at
    ``period_px``, in 1 px phase bins) explains: near 1 for a ruling, about one over the number
    of periods for a single line or a blob, near 0 for noise."""
    n_bins = max(3, round(period_px))
    phase_bin = (np.mod((s - line0) / period_px, 1.0) * n_bins).astype(np.int64) % n_bins
    count = np.bincount(phase_bin, minlength=n_bins)
    folded = np.bincount(phase_bin, weights=detrended, minlength=n_bins) / np.maximum(count, 1)
    total = float(np.sum(detrended**2))
    if total == 0:
        return 0.0
    return 1.0 - float(np.sum((detrended - folded[phase_bin]) ** 2)) / total


def read_grey_image(path: str | Path) -> np.ndarray:
    """A grey image from a file (PNG, TIFF, JPEG, BMP...; colour turned to luma, 16-bit kept).

    InputError naming the file when it is missing or not an image.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a folder" if path.is_dir() else "not found"
        raise InputError(f"{path}: {what}; expected an image file of the micrometer")
    image = None
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            image = tifffile.imread(path, key=0)
        except Exception:  # noqa: BLE001 (tifffile raises many kinds for a bad file)
            image = None
    if image is None:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH)
    if image is None:
        raise InputError(f"{path}: not an image that can be read; expected a PNG, TIFF or JPEG")
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[-1] in (3, 4):
        weights = np.array([0.299, 0.587, 0.114])
        image = image[..., :3] @ weights
    if image.ndim != 2:
        raise InputError(f"{path}: an image of shape {image.shape}; expected a grey 2-D image")
    return image.astype(float)


def calibrate_scale(image_path: str | Path, spacing_um: float) -> ScaleCalibration:
    """The camera's scale from the micrometer image at ``image_path`` whose ruling lines are
    ``spacing_um`` apart (``measure_ruling``), ready for ``elps.scale.save_scale``."""
    if not (math.isfinite(spacing_um) and spacing_um > 0):
        raise InputError(f"spacing_um: expected a line spacing > 0 µm, got {spacing_um!r}")
    path = Path(image_path)
    image = read_grey_image(path)
    try:
        ruling = measure_ruling(image)
    except InputError as exc:  # name the file
        raise InputError(f"{path}: {exc}") from None
    um_per_px, se, ci95 = ruling.scale(spacing_um)
    log.info("%s: period %.5f px, %d lines", path, ruling.period_px, ruling.n_lines)
    return ScaleCalibration(
        um_per_px=um_per_px,
        standard_error_um_per_px=se,
        ci95_um_per_px=ci95,
        spacing_um=float(spacing_um),
        period_px=ruling.period_px,
        period_standard_error_px=ruling.period_standard_error_px,
        angle_deg=ruling.angle_deg,
        n_lines=ruling.n_lines,
        image=str(path.resolve()),
        created_utc=utc_now(),
        package_version=elps.__version__,
    )
