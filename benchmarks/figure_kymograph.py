"""A space-time map (kymograph) of the inner diameter along a simulated vessel whose
contractions travel from a pacemaker, with the propagation analysis on top
(docs/img/metrics_kymograph.png, shown in docs/metrics.md).

The simulated camera renders the whole 5.12-mm segment (1280 x 240 px at 4 um/px, 30 fps);
``track_sites`` measures 32 sites for the map and 5 for ``propagation``, whose arrivals
(dots) and fitted wave (lines from the pacemaker) are drawn over it.

    python benchmarks/figure_kymograph.py [--out docs/img/metrics_kymograph.png]
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_metrics import _wave_frames  # noqa: E402

from elps.metrics.propagation import propagation  # noqa: E402
from elps.processing.sites import track_sites  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
UM_PER_PX = 4.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "metrics_kymograph.png")
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)  # the tracker's, on empty scan lines
    t, frames, props = _wave_frames(5.0, 0.3, seed=2, duration_s=16.0)
    fine = track_sites(frames, 32, um_per_px=UM_PER_PX, n_lines=4)
    sites = track_sites(frames, 5, um_per_px=UM_PER_PX, n_lines=24)
    d = sites["inner_diameter"].unstack("site").to_numpy().T
    x = np.asarray(sites.attrs["position_px"]) * UM_PER_PX * 1e-3
    waves = propagation(d, t, x)
    kymo = fine["inner_diameter"].unstack("site").to_numpy().T
    fig, ax = plt.subplots(figsize=(9, 3.8), layout="constrained")
    image = ax.imshow(
        kymo, aspect="auto", origin="lower", cmap="viridis",
        extent=(t[0], t[-1], 0, props.length_mm),
    )  # fmt: skip
    fig.colorbar(image, ax=ax, label="inner diameter (µm)")
    xs = np.linspace(0, props.length_mm, 200)
    for k, row in waves.iterrows():
        arrivals = row[[f"arrival_{j}" for j in range(x.size)]].to_numpy(float)
        ax.plot(arrivals, x, "o", color="white", ms=4, mec="k", mew=0.5,
                label="arrival at a site (5 sites)" if k == 0 else None)  # fmt: skip
        t0 = row["t_pacemaker_s"]  # the fitted wave's time at its source
        ax.plot(t0 + np.abs(xs - row["pacemaker_mm"]) / row["velocity_mm_s"], xs, "w--", lw=1,
                label="fitted wave" if k == 0 else None)  # fmt: skip
        ax.text(row["t_min"] + 0.2, 0.15,
                f"{row['velocity_mm_s']:.2f} ± {row['velocity_se_mm_s']:.2f} mm/s",
                color="white", fontsize=8)  # fmt: skip
    ax.axhline(props.pacemaker_position * props.length_mm, color="tab:red", lw=0.8, ls=":",
               label="true pacemaker")  # fmt: skip
    ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position along the vessel (mm)")
    ax.set_title(
        f"true conduction velocity {props.conduction_velocity_mm_s:.2f} mm/s, pacemaker at "
        f"{props.pacemaker_position * props.length_mm:.2f} mm",
        fontsize=10,
    )
    ax.legend(loc="upper right", fontsize=8)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
