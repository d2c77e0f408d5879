"""Accuracy and time of the stage-micrometer scale estimator (``elps.processing.micrometer``).

Draws fresh micrometer images with the tests' independent generator
(tests/micrometer_images.py): line spacing uniform in 5-60 px, the ruling's normal uniform in
0-90 degrees, 640 x 480 px; "clean" (blur 1 px, noise 2 grey levels, contrast 80) and "hard"
(blur 1.5 px, noise 10, contrast 40, uneven illumination, shortened lines, a scratch, a dust
blob). For each set: the relative error of the period (median, 95th percentile, largest), how
often the 95 % interval covers the truth, the stated relative standard error (median), and the
time per image (median; the machine's load inflates it).

    python benchmarks/bench_calibrate_scale.py [--images N] [--seed S]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from micrometer_images import HARD, ruling_image  # noqa: E402

from elps.processing.micrometer import measure_ruling  # noqa: E402


def run(label: str, style: dict, n_images: int, rng: np.random.Generator) -> None:
    errors, covered, rel_se, times, refused = [], 0, [], [], 0
    for _ in range(n_images):
        period_px, angle_deg = rng.uniform(5, 60), rng.uniform(0, 90)
        image = ruling_image(period_px, angle_deg, seed=int(rng.integers(2**31)), **style)
        t0 = time.perf_counter()
        try:
            found = measure_ruling(image)
        except ValueError:
            refused += 1
            continue
        times.append(time.perf_counter() - t0)
        errors.append(abs(found.period_px / period_px - 1))
        _, _, (low, high) = found.scale(1.0)
        covered += low <= 1 / period_px <= high
        rel_se.append(found.period_standard_error_px / found.period_px)
    e = np.array(errors)
    print(
        f"| {label} | {len(e)} | {refused} | {100 * np.median(e):.4f} % | "
        f"{100 * np.percentile(e, 95):.4f} % | {100 * e.max():.4f} % | "
        f"{100 * covered / len(e):.0f} % | {100 * np.median(rel_se):.4f} % | "
        f"{1000 * np.median(times):.0f} ms |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=40, help="images per set (default 40)")
    parser.add_argument("--seed", type=int, default=None, help="default: fresh each run")
    args = parser.parse_args()
    seed = args.seed if args.seed is not None else int(np.random.SeedSequence().entropy % 2**32)
    rng = np.random.default_rng(seed)
    print(f"seed {seed}, {args.images} images per set, 640 x 480 px")
    print(
        "| set | measured | refused | median error | 95th pct | largest | 95 % CI covers "
        "| median stated SE | time/image |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    run("clean", {}, args.images, rng)
    run("hard", HARD, args.images, rng)


if __name__ == "__main__":
    main()
