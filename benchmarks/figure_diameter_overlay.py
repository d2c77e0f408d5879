"""Figure for docs/diameter.md: detected edges drawn on frames, and the real video's trace.

Panels: (a) the real artery (../shared/data/vasotracker_artery, or $ELPS_SHARED_DATA) at the
start, (b) at full constriction, (c) a hard synthetic frame (pin near the wall, bubbles, focus
drift), each with the outer (red) and inner (cyan) edge found on every scan line, lines the
robust combination rejected as crosses; (d) a zoom on the left wall of (a) with ELPS's outer
edge on VasoTracker 2's ten scan lines and where VasoTracker's outer diameters put that edge
(half its diameter from ELPS's centreline: its output holds widths, not positions); (e) outer
and inner diameter over the real video, ELPS against VasoTracker 2's own output.

Run: python benchmarks/figure_diameter_overlay.py [--out docs/img/diameter_overlay_artery.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from bench_diameter import hard_frames, shared_data_dir  # noqa: E402

from elps.acquisition.config import CameraConfig  # noqa: E402
from elps.processing.diameter import (  # noqa: E402
    LineEdges,
    TrackerSettings,
    detect_edges,
    read_chunks,
    track_frames,
)

ROOT = Path(__file__).resolve().parents[1]


def draw(ax: plt.Axes, frame: np.ndarray, edges: LineEdges, k: int, title: str) -> None:
    """Frame ``k`` of ``edges`` with its per-line edges (continuous pixel coordinates)."""
    ax.imshow(frame, cmap="gray", vmin=0, vmax=255, extent=(0, frame.shape[1], frame.shape[0], 0))
    along = edges.geometry.line_center_px
    vertical = edges.geometry.axis == "vertical"
    for name, colour, inlier in (
        ("outer_low_px", "red", edges.outer_inlier),
        ("outer_high_px", "red", edges.outer_inlier),
        ("inner_low_px", "cyan", edges.inner_inlier),
        ("inner_high_px", "cyan", edges.inner_inlier),
    ):
        across = getattr(edges, name)[k]
        keep = inlier[k]
        xy = (across, along) if vertical else (along, across)
        ax.plot(xy[0][keep], xy[1][keep], "|" if vertical else "_", color=colour, ms=7, mew=1.5)
        ax.plot(xy[0][~keep], xy[1][~keep], "x", color="yellow", ms=5, mew=1.2)
    ax.set_title(title, fontsize=9)
    ax.set_axis_off()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=ROOT / "docs" / "img" / "diameter_overlay_artery.png"
    )
    args = parser.parse_args()
    folder = shared_data_dir() / "vasotracker_artery"
    frames = np.concatenate(list(read_chunks(folder / "artery_every5th.tif")))
    theirs = pd.read_csv(folder / "vasotracker2_output_every5th.csv")
    ours = track_frames(frames)
    trough = int(ours["outer_diameter"].rolling(5, center=True).median().idxmin())
    edges = detect_edges(frames[[0, trough]])

    n_hard, k_hard, focus_drift_px = 30, 20, 3.0
    hard, outer_px, _ = hard_frames(n_hard, CameraConfig(), seed=2, focus_drift_px=focus_drift_px)
    defocus_px = focus_drift_px * k_hard / (n_hard - 1)
    hard_edges = detect_edges(hard[k_hard : k_hard + 1])
    hard_table = track_frames(hard)

    # VasoTracker 2's scan lines on this video: rows 46, 92, ..., 460, 20 rows averaged.
    vt_lines = detect_edges(
        frames[:1], roi=(0, 36, 640, 470), n_lines=10, settings=TrackerSettings(band_px=20)
    )
    vt_outer = theirs[[f"od_line{k}" for k in range(10)]].to_numpy()[0]

    fig = plt.figure(figsize=(13, 8.6))
    grid = fig.add_gridspec(2, 3)
    draw(
        fig.add_subplot(grid[0, 0]),
        frames[0],
        edges,
        0,
        f"(a) artery, index 0: outer {ours['outer_diameter'][0]:.1f} px, "
        f"inner {ours['inner_diameter'][0]:.1f} px",
    )
    draw(
        fig.add_subplot(grid[0, 1]),
        frames[trough],
        edges,
        1,
        f"(b) full constriction, index {trough}: outer {ours['outer_diameter'][trough]:.1f}, "
        f"inner {ours['inner_diameter'][trough]:.1f} px",
    )
    error = hard_table["outer_diameter"][k_hard] - outer_px[k_hard]
    draw(
        fig.add_subplot(grid[0, 2]),
        hard[k_hard],
        hard_edges,
        0,
        f"(c) synthetic: pin, bubbles, +{defocus_px:.1f} px defocus; outer error {error:+.2f} px",
    )

    ax = fig.add_subplot(grid[1, 0])
    rows = vt_lines.geometry.line_center_px
    low = vt_lines.outer_low_px[0]
    centre = 0.5 * (low + vt_lines.outer_high_px[0])
    x0, y0 = int(np.nanmin(low)) - 40, 170
    ax.imshow(frames[0], cmap="gray", vmin=0, vmax=255, extent=(0, 640, 512, 0))
    ax.plot(low, rows, "|", color="red", ms=12, mew=2, label="ELPS outer edge")
    ax.plot(centre - vt_outer / 2, rows, "|", color="lime", ms=12, mew=2, label="VasoTracker 2")
    ax.set_xlim(x0, x0 + 90)
    ax.set_ylim(y0 + 150, y0)
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title("(d) left wall of (a), on VasoTracker's scan lines", fontsize=9)
    ax.set_axis_off()

    ax = fig.add_subplot(grid[1, 1:])
    index = np.arange(len(ours))
    ax.plot(index, ours["outer_diameter"], color="C3", label="ELPS outer")
    ax.plot(index, ours["inner_diameter"], color="C0", label="ELPS inner")
    ax.plot(index, theirs["avg_outer_diam_px"], color="C3", ls="--", label="VasoTracker 2 outer")
    ax.plot(index, theirs["avg_inner_diam_px"], color="C0", ls="--", label="VasoTracker 2 inner")
    ax.axvline(trough, color="grey", lw=0.8)
    ax.set_xlabel("frame index (every 5th original frame)")
    ax.set_ylabel("diameter, px")
    ax.set_title("(e) real artery video, 120 frames", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
