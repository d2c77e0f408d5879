"""The completeness rule of ``elps.metrics.contractions`` drawn on a falling diastolic level
(docs/img/metrics_plateau.png, shown in docs/metrics.md).

Four contractions on a level falling from 200 to 175 um, each relaxing to a plateau, white
noise 1.5 um at 30 fps (the in-vivo case of issue 13). Each contraction's own following
plateau (shaded, from ``t_rest``) is its reference; ``t_end`` (the dot) is 90 % of the way
back from ESD to it. The former reference, a 30-s running upper envelope (dashed), sits
above the later plateaus, so three of the four never came within 10 % of it.

    python benchmarks/figure_plateau.py [--out docs/img/metrics_plateau.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.ndimage import maximum_filter1d, uniform_filter1d  # noqa: E402

from elps.metrics.contractions import find_contractions  # noqa: E402

FPS = 30.0
ROOT = Path(__file__).resolve().parents[1]


def trace() -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, 50.0, 1 / FPS)
    level = 200.0 - 25.0 * t / t[-1]
    squeeze = np.zeros_like(t)
    for t0 in (5.0, 16.0, 27.0, 38.0):
        x = t - t0
        fall = (x >= 0) & (x < 0.8)
        relax = (x >= 0.8) & (x < 2.8)
        squeeze[fall] += 0.2 * np.sin(np.pi / 2 * x[fall] / 0.8) ** 2
        squeeze[relax] += 0.2 * np.cos(np.pi / 2 * (x[relax] - 0.8) / 2.0) ** 2
    rng = np.random.default_rng(0)
    return t, level * (1 - squeeze) + 1.5 * rng.standard_normal(t.size)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "metrics_plateau.png")
    args = parser.parse_args()
    t, d = trace()
    found = find_contractions(d, t)
    window = round(30.0 * FPS)
    envelope = uniform_filter1d(maximum_filter1d(d, window, mode="nearest"), window, mode="nearest")
    fig, ax = plt.subplots(figsize=(9, 4.0), layout="constrained")
    ax.plot(t, d, color="0.55", lw=0.7, label="diameter")
    ax.plot(t, envelope, "--", color="tab:red", lw=1, label="former reference: 30-s envelope")
    for k, row in found.iterrows():
        ax.axvspan(row["t_rest"], row["t_rest"] + 1.0, color="tab:green", alpha=0.25,
                   label="own following plateau" if k == 0 else None)  # fmt: skip
        end = np.interp(row["t_end"], t, d)
        ax.plot(row["t_end"], end, "o", color="tab:blue", ms=5,
                label="t_end: 90 % back to the plateau" if k == 0 else None)  # fmt: skip
        ax.plot(row["t_min"], row["ESD"], "v", color="k", ms=5, label="ESD" if k == 0 else None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("inner diameter (µm)")
    ax.set_ylim(d.min() - 25, d.max() + 5)
    ax.text(
        0.99, 0.03,
        f"{int(found['complete'].sum())} of {len(found)} complete against their own plateaus",
        transform=ax.transAxes, ha="right", fontsize=9,
    )  # fmt: skip
    ax.legend(loc="lower left", fontsize=8, ncol=3, frameon=False)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
