"""Figures of a processed run and of a cohort (matplotlib, drawn off-screen).

Every function returns a :class:`matplotlib.figure.Figure` built without pyplot (no global
state, safe in worker threads); save it with ``fig.savefig(...)``. Inputs are the tables of
:class:`elps.processing.pipeline.ProcessedRun` (``ticks``, ``windows``, ``fits``) and of
:mod:`elps.metrics`. Units: time s, pressure cmH2O, position mm, diameter um, flow uL/min,
wall shear stress dyn/cm2, contraction frequency 1/min.

- :func:`tracking_figure`: the paper's Fig. 4/5 -- reference and measured dP and Pavg,
  diameter and valve state against time, with :func:`tracking_errors` per stage.
- :func:`windows_figure`: Fig. 7 -- window means Q_mean, inner diameter and tau_w (Eq. 9,
  11), the contraction frequency per window, the stage positions x1, x2 and the valve.
- :func:`fits_figure`: Fig. 8 -- trend fits over the windows they used.
- :func:`contractions_figure`: the diameter trace with the detected contractions.
- :func:`cohort_figure`: Fig. 6b -- a value per vessel in two stages, mean +- SEM, paired p.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from elps.errors import InputError

MAX_PLOT_POINTS = 6000
"""Longest line drawn per trace: longer traces are plotted at every k-th sample (the
statistics always use every sample)."""

START_TRANSIENT_S = 1.0
"""Start of a run left out of the tracking errors, s: the pressures rise from 0 to the first
references (about 0.5 s with the reference model's controller)."""

_STAGE_SHADE = ("#f2f2f2", "#ffffff")


def _stride(n: int) -> slice:
    return slice(None, None, max(1, int(np.ceil(n / MAX_PLOT_POINTS))))


def stage_spans(ticks: pd.DataFrame) -> list[tuple[int, float, float]]:
    """(stage index, start s, end s) of each run of equal ``ticks.stage``, in order."""
    if ticks.empty:
        return []
    stage = ticks["stage"].to_numpy()
    t = ticks["t_s"].to_numpy()
    cut = np.flatnonzero(np.diff(stage) != 0) + 1
    starts = np.r_[0, cut]
    stops = np.r_[cut, stage.size]
    return [
        (int(stage[a]), float(t[a]), float(t[b - 1])) for a, b in zip(starts, stops, strict=True)
    ]


def _shade_stages(ax, spans: list[tuple[int, float, float]], names: Sequence[str], label: bool):
    for k, (stage, start, end) in enumerate(spans):
        ax.axvspan(start, end, color=_STAGE_SHADE[k % 2], zorder=0)
        if label:
            name = names[stage] if 0 <= stage < len(names) else str(stage)
            ax.text(
                (start + end) / 2,
                1.01,
                name,
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="bottom",
                fontsize=7,
            )


def tracking_errors(
    ticks: pd.DataFrame, stage_names: Sequence[str], *, skip_s: float = START_TRANSIENT_S
) -> pd.DataFrame:
    """Tracking error (measured minus reference) of dP and Pavg per stage, cmH2O.

    ``ticks``: columns ``t_s``, ``stage``, ``dP``, ``dP_ref``, ``Pavg``, ``Pavg_ref``; the
    ticks of the first ``skip_s`` seconds of the run (the start-up filling) are left out.
    Returns one row per stage present (index ``stage``, the name) with ``n_ticks`` and, for
    ``dP`` and ``Pavg``, the ``*_mean_error``, ``*_rms_error`` and ``*_max_abs_error`` over
    its ticks, plus a row ``all`` over the whole run.
    """
    missing = [c for c in ("t_s", "stage", "dP", "dP_ref", "Pavg", "Pavg_ref") if c not in ticks]
    if missing:
        raise InputError(f"ticks: missing columns {missing}")
    if len(ticks):
        ticks = ticks[ticks["t_s"] >= ticks["t_s"].iloc[0] + skip_s]

    def row(part: pd.DataFrame) -> dict[str, float]:
        out: dict[str, float] = {"n_ticks": len(part)}
        for q in ("dP", "Pavg"):
            e = (part[q] - part[f"{q}_ref"]).to_numpy(float)
            e = e[np.isfinite(e)]
            out[f"{q}_mean_error"] = float(e.mean()) if e.size else np.nan
            out[f"{q}_rms_error"] = float(np.sqrt(np.mean(e**2))) if e.size else np.nan
            out[f"{q}_max_abs_error"] = float(np.abs(e).max()) if e.size else np.nan
        return out

    rows = {}
    for stage in pd.unique(ticks["stage"]):
        name = stage_names[int(stage)] if 0 <= int(stage) < len(stage_names) else str(stage)
        rows[name] = row(ticks[ticks["stage"] == stage])
    rows["all"] = row(ticks)
    table = pd.DataFrame.from_dict(rows, orient="index")
    table.index.name = "stage"
    return table


def tracking_figure(
    ticks: pd.DataFrame, stage_names: Sequence[str], errors: pd.DataFrame | None = None
) -> Figure:
    """Fig. 4/5 style: dP and Pavg reference vs measured (cmH2O), the inner (and outer, and
    true where known) diameter (um) and the valve state against time (s); the whole run's
    RMS tracking errors in the titles (``errors`` from :func:`tracking_errors`)."""
    errors = tracking_errors(ticks, stage_names) if errors is None else errors
    fig = Figure(figsize=(8.0, 8.0), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True, height_ratios=(3, 3, 3, 1))
    s = _stride(len(ticks))
    t = ticks["t_s"].to_numpy()[s]
    spans = stage_spans(ticks)
    for ax, q in zip(axes[:2], ("dP", "Pavg"), strict=True):
        _shade_stages(ax, spans, stage_names, label=ax is axes[0])
        ax.plot(t, ticks[q].to_numpy()[s], color="C0", lw=0.8, label="measured")
        ax.plot(t, ticks[f"{q}_ref"].to_numpy()[s], color="k", lw=1.0, ls="--", label="reference")
        rms = errors.loc["all", f"{q}_rms_error"]
        ax.set_ylabel(f"{q} (cmH2O)")
        # above the stage names on the first axes, which sit just over its top edge
        pad = 14 if ax is axes[0] else 4
        ax.set_title(f"{q}: RMS tracking error {rms:.3f} cmH2O", fontsize=8, loc="right", pad=pad)
    axes[0].legend(loc="upper left", fontsize=7)
    ax = axes[2]
    _shade_stages(ax, spans, stage_names, label=False)
    for column, style in (
        ("inner_diameter", {"color": "C2", "label": "inner"}),
        ("outer_diameter", {"color": "C1", "label": "outer"}),
        ("true_inner_diameter", {"color": "k", "ls": ":", "label": "inner (truth)"}),
    ):
        if column in ticks and ticks[column].notna().any():
            ax.plot(t, ticks[column].to_numpy()[s], lw=0.8, **style)
    ax.set_ylabel("diameter (um)")
    if ax.lines:
        ax.legend(loc="upper left", fontsize=7)
    ax = axes[3]
    ax.step(t, ticks["valve"].to_numpy()[s], where="post", color="C3", lw=0.8)
    ax.set_ylim(-0.2, 1.2)
    ax.set_yticks([0, 1], ["off", "on"])
    ax.set_ylabel("valve")
    ax.set_xlabel("time (s)")
    return fig


def window_frequency(windows: pd.DataFrame, contractions: pd.DataFrame) -> np.ndarray:
    """Contraction frequency per window, 1/min: onsets (finite ``t_start``) with
    ``t_start_s <= t_start < t_end_s``, over the window's ``duration_s``."""
    onsets = contractions["t_start"].to_numpy(float) if len(contractions) else np.array([])
    onsets = np.sort(onsets[np.isfinite(onsets)])
    lo = np.searchsorted(onsets, windows["t_start_s"].to_numpy(float), side="left")
    hi = np.searchsorted(onsets, windows["t_end_s"].to_numpy(float), side="left")
    return (hi - lo) / windows["duration_s"].to_numpy(float) * 60.0


def windows_figure(
    windows: pd.DataFrame,
    ticks: pd.DataFrame,
    stage_names: Sequence[str],
    contractions: pd.DataFrame | None = None,
) -> Figure:
    """Fig. 7 style: per window (at ``t_mid_s``) the mean flow ``Q_mean`` (uL/min, Eq. 9),
    mean inner diameter (um) and mean wall shear stress ``tau_w`` (dyn/cm2, Eq. 11), the
    contraction frequency per window (1/min, :func:`window_frequency`, when ``contractions``
    are given), and the stage positions x1, x2 (mm) and the valve state from the ticks."""
    panels = [
        ("Q_mean", "Q mean (uL/min)"),
        ("inner_diameter", "D mean (um)"),
        ("tau_w", "tau_w mean (dyn/cm2)"),
    ]
    if contractions is not None:
        panels.append(("frequency", "contractions (1/min)"))
        windows = windows.assign(frequency=window_frequency(windows, contractions))
    fig = Figure(figsize=(8.0, 2.0 * len(panels) + 1.6), layout="constrained")
    axes = fig.subplots(len(panels) + 1, 1, sharex=True, height_ratios=(3,) * len(panels) + (2,))
    spans = stage_spans(ticks)
    t = windows["t_mid_s"].to_numpy()
    for ax, (column, label) in zip(axes[:-1], panels, strict=True):
        _shade_stages(ax, spans, stage_names, label=ax is axes[0])
        ax.plot(t, windows[column].to_numpy(), "o-", ms=3, lw=0.8, color="C0", label="measured")
        truth = f"true_{column}"
        if truth in windows and windows[truth].notna().any():
            ax.plot(t, windows[truth].to_numpy(), "x", ms=3, color="k", label="truth")
        ax.set_ylabel(label)
    if len(axes[0].lines) > 1:
        axes[0].legend(loc="upper left", fontsize=7)
    ax = axes[-1]
    s = _stride(len(ticks))
    tt = ticks["t_s"].to_numpy()[s]
    ax.plot(tt, ticks["x1"].to_numpy()[s], lw=0.8, color="C4", label="x1")
    ax.plot(tt, ticks["x2"].to_numpy()[s], lw=0.8, color="C5", label="x2")
    ax.set_ylabel("stage (mm)")
    valve = ax.twinx()
    valve.step(tt, ticks["valve"].to_numpy()[s], where="post", color="C3", lw=0.6, alpha=0.7)
    valve.set_ylim(-0.2, 1.2)
    valve.set_yticks([0, 1], ["valve off", "valve on"], fontsize=7)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_xlabel("time (s)")
    return fig


def fits_figure(windows: pd.DataFrame, fits: Sequence) -> Figure | None:
    """Fig. 8 style: one panel per fitted quantity and selection (``FitResult`` of
    :mod:`elps.processing.fits`, e.g. ``tau_w`` in ``stage ramp``): the windows used, those
    excluded, and each successful model's curve with its R2. ``None`` when no fit
    succeeded."""
    panels: dict[tuple[str, str, str], list] = {}
    for fit in fits:
        if fit.success and fit.used:
            panels.setdefault((fit.y, fit.x, fit.selection), []).append(fit)
    if not panels:
        return None
    cols = 2
    rows = int(np.ceil(len(panels) / cols))
    fig = Figure(figsize=(8.0, 2.2 * rows + 0.4), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    by_number = windows.set_index("window")
    for ax, ((y, x, selection), group) in zip(axes[: len(panels)], panels.items(), strict=True):
        used = by_number.loc[sorted({w for f in group for w in f.used})]
        ax.plot(used[x], used[y], "o", ms=3, color="C0")
        excluded = sorted({w for f in group for w in f.excluded})
        if excluded:
            ex = by_number.loc[excluded]
            ax.plot(ex[x], ex[y], "o", ms=3, mfc="none", color="C7", label="excluded")
        grid = np.linspace(used[x].min(), used[x].max(), 100)
        for k, fit in enumerate(group):
            ax.plot(
                grid,
                fit.predict(grid),
                color=f"C{3 + k}",
                lw=1.2,
                label=f"{fit.model}, R2 = {fit.r2:.2f}",
            )
        ax.set_title(f"{y}, {selection}", fontsize=8)
        ax.set_xlabel(x, fontsize=8)
        ax.legend(fontsize=7)
        ax.tick_params(labelsize=7)
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    return fig


def contractions_figure(
    time_s: np.ndarray,
    diameter_um: np.ndarray,
    contractions: pd.DataFrame,
    ticks: pd.DataFrame | None = None,
    stage_names: Sequence[str] = (),
) -> Figure:
    """The diameter trace (um against s) annotated with each detected contraction
    (:func:`elps.metrics.contractions.find_contractions`): onset and EDD (triangle up),
    end-systole and ESD (triangle down), end of relaxation (bar); incomplete ones hollow.
    Stages shaded from ``ticks`` when given."""
    fig = Figure(figsize=(8.0, 3.6), layout="constrained")
    ax = fig.subplots()
    if ticks is not None:
        _shade_stages(ax, stage_spans(ticks), stage_names, label=True)
    s = _stride(len(time_s))
    ax.plot(np.asarray(time_s)[s], np.asarray(diameter_um)[s], lw=0.7, color="C2")
    complete = contractions["complete"].to_numpy(bool)
    for mask, fill in ((complete, None), (~complete, "none")):
        c = contractions[mask]
        ax.plot(c["t_start"], c["EDD"], "^", ms=4, color="C0", mfc=fill)
        ax.plot(c["t_min"], c["ESD"], "v", ms=4, color="C3", mfc=fill)
    ends = contractions["t_end"].to_numpy(float)
    ends = ends[np.isfinite(ends)]
    end_d = np.interp(ends, time_s, diameter_um) if ends.size else ends
    ax.plot(ends, end_d, "|", ms=8, color="k")
    ax.set_title(
        f"{len(contractions)} contractions ({int(complete.sum())} complete): "
        "onset/EDD ^, end-systole/ESD v, end |",
        fontsize=8,
        loc="right",
    )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("inner diameter (um)")
    return fig


def cohort_figure(
    table: pd.DataFrame,
    stage_a: str,
    stage_b: str,
    value: str = "frequency",
    *,
    p: float | None = None,
    unit: str = "1/min",
) -> Figure:
    """Fig. 6b style: ``value`` of each vessel in ``stage_a`` and ``stage_b`` (lines join a
    vessel's pair) and bars of the mean +- SEM. ``table``: one row per vessel and stage
    (``vessel`` and ``stage`` columns or index levels, as for
    :func:`elps.metrics.statistics.compare_stages`); ``p`` is written above the bars."""
    flat = table.reset_index() if "vessel" in (table.index.names or []) else table
    for column in ("vessel", "stage", value):
        if column not in flat:
            raise InputError(f"table: no column or index level {column!r}")
    wide = flat.pivot(index="vessel", columns="stage", values=value)
    for stage in (stage_a, stage_b):
        if stage not in wide:
            raise InputError(f"table: no rows of stage {stage!r}")
    wide = wide[[stage_a, stage_b]]
    fig = Figure(figsize=(4.0, 4.0), layout="constrained")
    ax = fig.subplots()
    means = wide.mean()
    sems = wide.sem()
    ax.bar(
        [0, 1],
        means.to_numpy(),
        yerr=sems.to_numpy(),
        capsize=6,
        color=["C0", "C1"],
        alpha=0.6,
        width=0.6,
    )
    for _, pair in wide.iterrows():
        ax.plot([0, 1], pair.to_numpy(), "o-", color="k", ms=3, lw=0.7)
    ax.set_xticks([0, 1], [stage_a, stage_b])
    ax.set_ylabel(f"{value} ({unit})")
    top = np.nanmax(wide.to_numpy()) if np.isfinite(wide.to_numpy()).any() else 1.0
    if p is not None:
        ax.plot([0, 0, 1, 1], [top * 1.05, top * 1.08, top * 1.08, top * 1.05], color="k", lw=0.8)
        ax.text(0.5, top * 1.1, f"p = {p:.3g} (n = {len(wide)})", ha="center", fontsize=8)
        ax.set_ylim(top=top * 1.2)
    ax.set_title(f"{value}: mean +- SEM, one line per vessel", fontsize=8)
    return fig
