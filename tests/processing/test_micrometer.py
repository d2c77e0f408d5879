"""µm per pixel from stage-micrometer images drawn independently of the estimator
(tests/micrometer_images.py: hard-edged lines area-sampled on a finer grid, blurred, unevenly
lit, noisy; shortened lines, a scratch, a dust blob), against the period they were drawn with.
Images without a ruling are refused."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from micrometer_images import HARD, SHAPE, ruling_image
from scipy import ndimage

from elps.errors import InputError
from elps.processing.micrometer import (
    _detrended,
    calibrate_scale,
    measure_ruling,
    read_grey_image,
)


def draws(seed: int, n: int) -> list[tuple[float, float]]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(5, 60), rng.uniform(0, 90)) for _ in range(n)]


ACCURACY_CASES = [(False, 0.002), (True, 0.01)]


def check_accuracy(hard: bool, max_error: float, n_images: int, seed: int) -> None:
    """Clean: within 0.2 %; hard (blur, noise, uneven light, short lines, scratch, dust):
    within 1 %. The 95 % interval covers the truth in most images."""
    covered = 0
    cases = draws(seed, n_images)
    for i, (period_px, angle_deg) in enumerate(cases):
        image = ruling_image(period_px, angle_deg, seed=i, **(HARD if hard else {}))
        found = measure_ruling(image)
        error = found.period_px / period_px - 1
        assert abs(error) < max_error, (period_px, angle_deg, found)
        turn = (found.angle_deg - angle_deg + 90) % 180 - 90  # the normal's sign is moot
        assert abs(turn) < 0.5, (period_px, angle_deg, found)
        _, _, (low, high) = found.scale(1.0)
        covered += low <= 1 / period_px <= high
    assert covered >= 0.6 * len(cases)


@pytest.mark.parametrize(("hard", "max_error"), ACCURACY_CASES)
def test_the_period_is_found_at_any_angle_and_spacing(hard, max_error):
    check_accuracy(hard, max_error, 5, seed=1 + hard)


@pytest.mark.slow
@pytest.mark.parametrize(("hard", "max_error"), ACCURACY_CASES)
def test_the_period_is_found_at_any_angle_and_spacing_over_many_images(hard, max_error):
    check_accuracy(hard, max_error, 30, seed=10 + hard)


@pytest.mark.parametrize(
    ("period_px", "angle_deg"), [(5.0, 0.0), (5.3, 45.0), (5.0, 90.0), (60.0, 0.0), (60.0, 45.0)]
)
def test_axis_aligned_and_diagonal_rulings_at_the_extreme_spacings(period_px, angle_deg):
    found = measure_ruling(ruling_image(period_px, angle_deg, seed=3))
    assert found.period_px == pytest.approx(period_px, rel=2e-4)


@pytest.mark.parametrize(
    "style",
    [
        {"line_width_fraction": 0.08, "blur_px": 0.5},  # thin lines: strong harmonics
        {"line_width_fraction": 0.5},  # bars as wide as the gaps
        {"dark_lines": False},  # bright lines on dark
    ],
)
def test_the_lines_shape_and_polarity_do_not_matter(style):
    found = measure_ruling(ruling_image(17.7, 33.0, seed=5, **style))
    assert found.period_px == pytest.approx(17.7, rel=2e-4)


def test_um_per_px_is_the_spacing_over_the_period_with_its_interval():
    found = measure_ruling(ruling_image(12.5, 20.0, seed=2, **HARD))
    um_per_px, se, (low, high) = found.scale(10.0)
    assert um_per_px == pytest.approx(10.0 / found.period_px)
    assert se == pytest.approx(10.0 * found.period_standard_error_px / found.period_px**2)
    assert low < um_per_px < high and high - low == pytest.approx(2 * 1.96 * se, rel=0.15)
    assert um_per_px == pytest.approx(0.8, rel=0.01)


@functools.cache
def blank_images() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    yy, xx = np.indices(SHAPE, dtype=float)
    single = np.full(SHAPE, 150.0)
    single[:, 300:303] = 50.0
    d = (xx - 320) * math.cos(0.7) + (yy - 240) * math.sin(0.7)
    return {
        "uniform": np.full(SHAPE, 128.0),
        "noise": rng.normal(128, 10, SHAPE),
        "illumination only": 100 + 0.3 * xx + 0.2 * yy + rng.normal(0, 1, SHAPE),
        "texture": ndimage.gaussian_filter(rng.normal(0, 50, SHAPE), 4) + 128,
        "one line": single + rng.normal(0, 2, SHAPE),
        "a scratch": 150 + 60 * np.exp(-0.5 * d**2) + rng.normal(0, 2, SHAPE),
        "three lines": ruling_image(200.0, 10.0),
    }


@pytest.mark.parametrize("name", list(blank_images()))
def test_an_image_without_a_ruling_is_refused(name):
    with pytest.raises(InputError, match="no ruling found"):
        measure_ruling(blank_images()[name])


def test_a_tiny_or_non_finite_image_is_refused():
    with pytest.raises(InputError, match="at least 16 x 16"):
        measure_ruling(np.zeros((10, 10)))
    image = ruling_image(10.0, 5.0)
    image[3, 3] = np.nan
    with pytest.raises(InputError, match="finite"):
        measure_ruling(image)


def test_images_are_read_grey_from_png_and_tiff_and_named_when_bad(tmp_path):
    import cv2
    import tifffile

    image = ruling_image(9.0, 70.0, seed=4)
    png = tmp_path / "m.png"
    cv2.imwrite(str(png), np.dstack([image] * 3).astype(np.uint8))  # colour
    tif = tmp_path / "m.tif"
    tifffile.imwrite(tif, (image * 256).astype(np.uint16))
    for path in (png, tif):
        grey = read_grey_image(path)
        assert grey.shape == SHAPE
        assert measure_ruling(grey).period_px == pytest.approx(9.0, rel=1e-3)
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    with pytest.raises(InputError, match=r"notes\.png: not an image"):
        read_grey_image(text)
    with pytest.raises(InputError, match=r"missing\.png: not found"):
        read_grey_image(tmp_path / "missing.png")


def test_calibrate_scale_names_the_image_when_it_holds_no_ruling(tmp_path):
    import cv2

    path = tmp_path / "blank.png"
    cv2.imwrite(str(path), np.full(SHAPE, 128, np.uint8))
    with pytest.raises(InputError, match=r"blank\.png: no ruling found"):
        calibrate_scale(path, 10.0)
    with pytest.raises(InputError, match="spacing_um"):
        calibrate_scale(path, 0.0)


def test_the_detrending_leaves_out_where_a_periods_window_runs_off_either_end():
    """The trend at s is the profile's mean over [s - p/2, s + p/2] (samples 1 px wide, the
    profile from -0.5 to 19.5): with p = 4 px it is defined for s from 1.5 to 17.5 only,
    NaN at 0, 1, 18 and 19. A straight profile less its moving average is 0 elsewhere."""
    s = np.arange(20.0)
    out = _detrended(s, 3.0 + 0.5 * s, 4.0)
    assert np.flatnonzero(np.isnan(out)).tolist() == [0, 1, 18, 19]
    np.testing.assert_allclose(out[2:18], 0.0, atol=1e-12)
