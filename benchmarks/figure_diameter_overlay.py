"""Figures for docs/diameter.md: detected edges drawn on frames, the real video's trace, and
the real artery's wall profiles with ELPS's and VasoTracker 2's outer edges.

Overlay figure: (a) the real artery (../shared/data/vasotracker_artery, or $ELPS_SHARED_DATA)
at the start, (b) at full constriction, (c) a hard synthetic frame (pin near the wall,
bubbles, focus drift), (f) a thin low-contrast wall in a textured lumen (benchmarks/scenes.py,
seed 0, its narrowest frame: a zoom on the upper wall), each with the outer (red) and inner
(cyan) edge found on every scan line, lines the robust combination rejected as crosses; (d) a
zoom on the left wall of (a) with ELPS's outer edge and VasoTracker 2's on its ten scan lines
(its edge rule rerun, :func:`bench_diameter.vasotracker_rule`, which reproduces its output);
(e) outer and inner diameter over the real video, ELPS against VasoTracker 2's own output.

Profile figure: (a)-(h) the grey profiles VasoTracker 2 measures (its scan lines, 20 rows
each) across the left and right walls, with ELPS's outer edge, VasoTracker's (21-px boxcars,
its default), its rule with 5-px boxcars, and the edge of the faint outer layer where
:func:`bench_diameter.outer_layer` finds one in that frame; (i) how much wider than ELPS
VasoTracker's rule reads on the real video, and how much wider than the truth on simulated
frames, against its boxcar width; (j) the real outer diameter with that layer counted in
wherever it is found, against ELPS's and VasoTracker's.

Run: python benchmarks/figure_diameter_overlay.py [--out docs/img/diameter_overlay_artery.png]
[--profiles-out docs/img/diameter_profiles_artery.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import scenes  # noqa: E402  (benchmarks/scenes.py: the distractor family)
from bench_diameter import (  # noqa: E402
    VASOTRACKER_SMOOTH_PX,
    artery_paths,
    hard_frames,
    outer_layer,
    sequence,
    vasotracker_rule,
)

from elps.acquisition.config import CameraConfig  # noqa: E402
from elps.processing.diameter import (  # noqa: E402
    LineEdges,
    TrackerSettings,
    detect_edges,
    read_chunks,
    track_frames,
)

ROOT = Path(__file__).resolve().parents[1]
NARROW_BOXCAR_PX = 5
"""VasoTracker's rule with this boxcar is unbiased on simulated frames (bench table 5)."""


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


def vasotracker_lines(frames: np.ndarray) -> LineEdges:
    """ELPS's edges on VasoTracker 2's scan lines of the 512-row artery frames (rows 46, 92,
    ..., 460, each the mean of the 20 rows around it)."""
    return detect_edges(
        frames, roi=(0, 36, 640, 470), n_lines=10, settings=TrackerSettings(band_px=20)
    )


def overlay_figure(frames: np.ndarray, theirs: pd.DataFrame, out: Path) -> None:
    ours = track_frames(frames)
    trough = int(ours["outer_diameter"].rolling(5, center=True).median().idxmin())
    edges = detect_edges(frames[[0, trough]])

    n_hard, k_hard, focus_drift_px = 30, 20, 3.0
    hard, outer_px, _ = hard_frames(n_hard, CameraConfig(), seed=2, focus_drift_px=focus_drift_px)
    defocus_px = focus_drift_px * k_hard / (n_hard - 1)
    hard_edges = detect_edges(hard[k_hard : k_hard + 1])
    hard_table = track_frames(hard)

    vt_lines = vasotracker_lines(frames[:1])
    vt_rows, vt_edges, _ = vasotracker_rule(frames[:1])

    # A thin, low-contrast wall in a coarsely textured lumen (the distractor family's renderer),
    # at its narrowest frame: the inner edges follow the wall along the axis.
    thin = scenes.render("thin_wall", 0, n_frames=12)
    k_thin = int(np.argmin(thin.outer_px))
    thin_edges = detect_edges(thin.frames, axis=thin.axis)
    thin_table = track_frames(thin.frames, axis=thin.axis)
    thin_error = (
        thin_table["outer_diameter"][k_thin] - thin.outer_px[k_thin],
        thin_table["inner_diameter"][k_thin] - thin.inner_px[k_thin],
    )

    fig = plt.figure(figsize=(17, 8.6))
    grid = fig.add_gridspec(2, 4)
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

    ax = fig.add_subplot(grid[0, 3])
    draw(
        ax,
        thin.frames[k_thin],
        thin_edges,
        k_thin,
        f"(f) thin wall ({(thin.outer_px - thin.inner_px)[k_thin] / 2:.1f} px), textured lumen;\n"
        f"errors: outer {thin_error[0]:+.2f}, inner {thin_error[1]:+.2f} px",
    )
    top = float(np.nanmedian(thin_edges.outer_low_px[k_thin]))
    ax.set_xlim(240, 400)
    ax.set_ylim(top + 50, top - 30)

    ax = fig.add_subplot(grid[1, 0])
    low = vt_lines.outer_low_px[0]
    x0, y0 = int(np.nanmin(low)) - 40, 170
    ax.imshow(frames[0], cmap="gray", vmin=0, vmax=255, extent=(0, 640, 512, 0))
    rows = vt_lines.geometry.line_center_px
    ax.plot(low, rows, "|", color="red", ms=12, mew=2, label="ELPS outer edge")
    ax.plot(vt_edges[0, :, 0], vt_rows, "|", color="lime", ms=12, mew=2, label="VasoTracker 2")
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
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def profiles_figure(frames: np.ndarray, theirs: pd.DataFrame, out: Path) -> None:
    # (frame index, VasoTracker scan line): three lines before the constriction (line 4 runs
    # through cells stuck to the right wall), one at its trough (index 57).
    cases = [(0, 2), (0, 7), (0, 4), (57, 6)]
    picked = sorted({k for k, _ in cases})
    lines = vasotracker_lines(frames[picked])
    rows, vt_default, _ = vasotracker_rule(frames[picked])
    vt_narrow = vasotracker_rule(frames[picked], smooth_px=NARROW_BOXCAR_PX)[1]
    edges = detect_edges(frames)
    layer = outer_layer(frames, edges)

    fig = plt.figure(figsize=(15, 10.5))
    grid = fig.add_gridspec(3, 4, height_ratios=(1, 1, 1.1))
    letters = iter("abcdefgh")
    for n, (k, line) in enumerate(cases):
        f = picked.index(k)
        row = rows[line]
        profile = frames[k, row - 10 : row + 10].mean(axis=0)
        x = np.arange(profile.size) + 0.5
        for wall, position in enumerate((lines.outer_low_px, lines.outer_high_px)):
            ax = fig.add_subplot(grid[n // 2, 2 * (n % 2) + wall])
            edge = position[f, line]
            outward = -1.0 if wall == 0 else 1.0
            ax.plot(x, profile, "k.-", ms=3, lw=0.8, label="profile (20 rows)")
            ax.axvline(edge, color="red", lw=1.5, label="ELPS outer edge")
            ax.axvline(vt_default[f, line, wall], color="green", lw=1.5, label="VasoTracker 2")
            ax.axvline(
                vt_narrow[f, line, wall],
                color="C0",
                ls=":",
                lw=1.5,
                label=f"its rule, {NARROW_BOXCAR_PX}-px boxcars",
            )
            width = layer.width_px[wall, k]
            if layer.found[wall, k]:
                ax.axvline(
                    edge + outward * width, color="orange", ls="--", lw=1.5, label="layer's edge"
                )
                note = f"layer {width:.1f} px ({layer.contrast_ratio[wall, k]:.2f})"
            else:
                note = "no layer found"
            lo, hi = sorted((edge + outward * 22, edge - outward * 10))
            ax.set_xlim(lo, hi)
            ax.set_ylim(min(profile[int(lo) : int(hi)].min(), 40) - 5, profile.max() + 8)
            ax.grid(alpha=0.3)
            ax.set_xlabel("x, px")
            ax.set_title(
                f"({next(letters)}) index {k}, row {row}, {('left', 'right')[wall]}: {note}",
                fontsize=8.5,
            )
            if n == 0 and wall == 0:
                ax.set_ylabel("grey level")
                ax.legend(fontsize=7, loc="lower left")

    widths = np.arange(3, 24, 2)
    ours = track_frames(frames)["outer_diameter"].to_numpy()
    sim, sim_outer, *_ = sequence(30, CameraConfig(vessel_axis="vertical"), seed=2)
    real = [np.median(vasotracker_rule(frames, smooth_px=w)[2]) - np.median(ours) for w in widths]
    synthetic = [np.mean(vasotracker_rule(sim, smooth_px=w)[2] - sim_outer) for w in widths]
    ax = fig.add_subplot(grid[2, :2])
    ax.plot(widths, real, "o-", color="C3", label="real artery: rule minus ELPS (medians)")
    ax.plot(widths, synthetic, "s--", color="C0", label="simulated frames: rule minus truth")
    ax.axvline(VASOTRACKER_SMOOTH_PX, color="green", lw=0.8)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("VasoTracker's boxcar width, px (its default: 21)")
    ax.set_ylabel("outer diameter read wider by, px")
    ax.set_title("(i) VasoTracker's rule against its smoothing", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(grid[2, 2:])
    index = np.arange(len(ours))
    with_layer = ours + np.where(layer.found, layer.width_px, 0.0).sum(axis=0)
    ax.plot(index, theirs["avg_outer_diam_px"], color="green", ls="--", label="VasoTracker 2")
    ax.plot(index, with_layer, color="orange", lw=1, label="ELPS + outer layer where found")
    ax.plot(index, ours, color="C3", label="ELPS outer (wall edge)")
    ax.set_xlabel("frame index (every 5th original frame)")
    ax.set_ylabel("outer diameter, px")
    ax.set_title("(j) the outer layer counted in, frame by frame", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=ROOT / "docs" / "img" / "diameter_overlay_artery.png"
    )
    parser.add_argument(
        "--profiles-out", type=Path, default=ROOT / "docs" / "img" / "diameter_profiles_artery.png"
    )
    args = parser.parse_args()
    paths = artery_paths()
    if paths is None:
        raise SystemExit("real artery data not found (set ELPS_SHARED_DATA)")
    frames = np.concatenate(list(read_chunks(paths[0])))
    overlay_figure(frames, pd.read_csv(paths[1]), args.out)
    profiles_figure(frames, pd.read_csv(paths[1]), args.profiles_out)


if __name__ == "__main__":
    main()
