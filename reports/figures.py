"""Figures of a processed run and of a cohort (matplotlib, drawn off-screen).

Every function builds its figure without pyplot (no global state, safe in worker threads)
in the report style (:mod:`elps.reports.style`: one width, one font, unit symbols, a legend
above the panels where it covers no data and no label) and returns it; save it with
``fig.savefig(...)``. ``fig``: draw into this Figure or SubFigure instead of a new one (the
PDF places the same figure on its pages). Inputs are the tables of
:class:`elps.processing.pipeline.ProcessedRun` (``ticks``, ``windows``, ``fits``) and of
:mod:`elps.metrics`. Units: time s, pressure cmH2O, syringe position mm, diameter µm, flow
µL/min, wall shear stress dyn/cm², contraction frequency 1/min.

- :func:`tracking_figure`: the paper's Fig. 4/5 -- reference and measured dP and Pavg,
  diameter and valve state against time; :func:`tracking_errors` per stage.
- :func:`recording_figure`: a run without references (an imported recording) -- outer and
  inner diameter and, where recorded, Pavg and dP against time.
- :func:`windows_figure`: Fig. 7 -- window means Q_mean, inner diameter and tau_w (Eq. 9,
  11), the contraction frequency per window, the syringe positions x1, x2 and the valve
  (the panels of the quantities the run has: :func:`window_panels`).
- :func:`fits_figure`: Fig. 8 -- trend fits over the windows they used.
- :func:`contractions_figure`: the diameter trace with the detected contractions.
- :func:`kymograph_figure`: the space-time map of the diameter at several sites along the
  vessel, each contraction's arrivals and pacemaker.
- :func:`cohort_figure`: Fig. 6b -- a value per vessel in two stages, mean ± SEM, paired p.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import FigureBase
from matplotlib.lines import Line2D
from matplotlib.transforms import offset_copy

from elps.errors import InputError
from elps.reports import style
from elps.reports.style import mathtext, number, quantity, styled, target, with_unit

MAX_PLOT_POINTS = 6000
"""Longest line drawn per trace: longer traces are plotted at every k-th sample (the
statistics always use every sample)."""

START_TRANSIENT_S = 1.0
"""Start of a run left out of the tracking errors, s: the pressures rise from 0 to the first
references (about 0.5 s with the reference model's controller)."""

STAGE_LABEL_ROWS = 3
"""Rows the stage names above a panel may take, so that names of short stages do not run
into each other."""

_AXES_WIDTH_FRACTION = 0.86
"""Share of the figure width the panels take (for placing the stage names before layout)."""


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


def _stage_name(stage: int, names: Sequence[str]) -> str:
    return names[stage] if 0 <= stage < len(names) else str(stage)


def _shade_stages(ax: Axes, spans: list[tuple[int, float, float]]) -> None:
    for k, (_, start, end) in enumerate(spans):
        ax.axvspan(start, end, color=style.STAGE_SHADE[k % 2], zorder=0, lw=0)


def _label_stages(
    ax: Axes, spans: list[tuple[int, float, float]], names: Sequence[str], width_in: float
) -> None:
    """The stage names centred above ``ax``, each in the lowest row where it clears the
    names before it (widths measured in the font; the panel assumed
    :data:`_AXES_WIDTH_FRACTION` of ``width_in`` wide)."""
    if not spans:
        return
    t0, t1 = spans[0][1], spans[-1][2]
    pt_per_s = width_in * _AXES_WIDTH_FRACTION * 72.0 / max(t1 - t0, 1e-9)
    row_end = [-np.inf] * STAGE_LABEL_ROWS
    gap_pt = 4.0
    for stage, start, end in spans:
        name = _stage_name(stage, names)
        middle = (start + end) / 2 * pt_per_s
        half = style.text_width_pt(name, style.SMALL_PT) / 2
        row = next(
            (r for r, e in enumerate(row_end) if middle - half >= e + gap_pt),
            int(np.argmin(row_end)),
        )
        row_end[row] = middle + half
        ax.text(
            (start + end) / 2,
            1.0,
            mathtext(name),
            transform=offset_copy(
                ax.get_xaxis_transform(), fig=ax.figure, y=2 + row * 9, units="points"
            ),
            ha="center",
            va="bottom",
            fontsize=style.SMALL_PT,
            color="0.25",
        )


def _width_in(fig: FigureBase) -> float:
    return fig.bbox.width / fig.dpi


def _time_axes(axes: Sequence[Axes], t0: float, t1: float) -> None:
    for ax in axes:
        style.style_axes(ax)
        if t1 > t0:
            ax.set_xlim(t0, t1)
    axes[-1].set_xlabel(quantity("t_s"))


def _legend_above(fig: FigureBase, handles: Sequence) -> None:
    """One legend for the figure, in a row above its panels (constrained layout leaves it
    room), so that it covers no data and no label."""
    if handles:
        fig.legend(
            handles=list(handles),
            loc="outside upper center",
            ncols=len(handles),
            fontsize=style.SMALL_PT,
            handlelength=1.8,
            columnspacing=1.4,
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
        rows[_stage_name(int(stage), stage_names)] = row(ticks[ticks["stage"] == stage])
    rows["all"] = row(ticks)
    table = pd.DataFrame.from_dict(rows, orient="index")
    table.index.name = "stage"
    return table


@styled
def tracking_figure(
    ticks: pd.DataFrame,
    stage_names: Sequence[str],
    *,
    diameter_unit: str = "um",
    marks: pd.DataFrame | None = None,
    fig: FigureBase | None = None,
) -> FigureBase:
    """Fig. 4/5 style: dP and Pavg reference vs measured (cmH2O), the inner (and outer, and
    true where known) diameter (``diameter_unit``) and the valve state against time (s),
    the protocol's stages shaded and named; operator ``marks`` (:func:`draw_marks`)."""
    fig = target(fig, 5.4)
    axes = fig.subplots(4, 1, sharex=True, height_ratios=(3, 3, 3, 1))
    s = _stride(len(ticks))
    t = ticks["t_s"].to_numpy()[s]
    spans = stage_spans(ticks)
    for ax, q in zip(axes[:2], ("dP", "Pavg"), strict=True):
        _shade_stages(ax, spans)
        handles = ax.plot(t, ticks[q].to_numpy()[s], color="C0", label="measured")
        handles += ax.plot(
            t, ticks[f"{q}_ref"].to_numpy()[s], color="k", lw=0.9, ls="--", label="reference"
        )
        ax.set_ylabel(mathtext(quantity(q)))
    _label_stages(axes[0], spans, stage_names, _width_in(fig))
    ax = axes[2]
    _shade_stages(ax, spans)
    for column, options in (
        ("inner_diameter", {"color": "C2", "label": "inner diameter"}),
        ("outer_diameter", {"color": "C1", "label": "outer diameter"}),
        ("true_inner_diameter", {"color": "k", "ls": ":", "label": "inner diameter (truth)"}),
    ):
        if column in ticks and ticks[column].notna().any():
            handles += ax.plot(t, ticks[column].to_numpy()[s], **options)
    ax.set_ylabel(with_unit("diameter", diameter_unit))
    ax = axes[3]
    _shade_stages(ax, spans)
    ax.step(t, ticks["valve"].to_numpy()[s], where="post", color="C3")
    ax.set_ylim(-0.25, 1.25)
    ax.set_yticks([0, 1], ["off", "on"])
    ax.set_ylabel("valve")
    _time_axes(axes, t[0] if t.size else 0.0, t[-1] if t.size else 0.0)
    draw_marks(axes, marks)
    fig.align_ylabels(axes)
    _legend_above(fig, handles)
    return fig


MARK_COLOR = "C4"
"""Colour of the operator marks' lines and numbers."""


def draw_marks(axes: Sequence[Axes], marks: pd.DataFrame | None) -> None:
    """Operator marks (``marks``: ``t_s``, one row each, in order; e.g.
    ``elps.reports.content.operator_marks``) as thin vertical lines across ``axes``, each
    numbered at the top of the first (the number the marks table lists its note under).
    Marks outside the axes' time range are left out."""
    if marks is None or not len(marks):
        return
    lo, hi = axes[0].get_xlim()
    for k, t in enumerate(marks["t_s"].to_numpy(float), 1):
        if not lo <= t <= hi:
            continue
        for ax in axes:
            ax.axvline(t, color=MARK_COLOR, lw=0.6, zorder=1.5, gid="mark")
        axes[0].text(
            t,
            0.97,
            str(k),
            transform=axes[0].get_xaxis_transform(),
            ha="center",
            va="top",
            fontsize=style.SMALL_PT,
            color=MARK_COLOR,
            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
            gid="mark",
        )


def window_frequency(windows: pd.DataFrame, contractions: pd.DataFrame) -> np.ndarray:
    """Contraction frequency per window, 1/min: onsets (finite ``t_start``) with
    ``t_start_s <= t_start < t_end_s``, over the window's ``duration_s``."""
    onsets = contractions["t_start"].to_numpy(float) if len(contractions) else np.array([])
    onsets = np.sort(onsets[np.isfinite(onsets)])
    lo = np.searchsorted(onsets, windows["t_start_s"].to_numpy(float), side="left")
    hi = np.searchsorted(onsets, windows["t_end_s"].to_numpy(float), side="left")
    return (hi - lo) / windows["duration_s"].to_numpy(float) * 60.0


def has_data(table: pd.DataFrame, *columns: str) -> bool:
    """Whether every one of ``columns`` is in ``table`` with at least one finite value."""
    return all(c in table and np.isfinite(table[c].to_numpy(float)).any() for c in columns)


@styled
def recording_figure(
    diameters: pd.DataFrame,
    ticks: pd.DataFrame,
    stage_names: Sequence[str],
    *,
    diameter_unit: str = "um",
    marks: pd.DataFrame | None = None,
    fig: FigureBase | None = None,
) -> FigureBase | None:
    """A run without references (an imported recording): the outer and inner diameter
    (``diameters``: ``t_s``, ``outer_diameter``, ``inner_diameter``, in ``diameter_unit``)
    and, when the ticks have them, Pavg and dP (cmH2O) against time (s), the stages shaded
    and named, operator ``marks`` drawn (:func:`draw_marks`). Panels only of what has data;
    ``None`` when nothing has."""
    columns = [
        (c, options)
        for c, options in (
            ("outer_diameter", {"color": "C1", "label": "outer diameter"}),
            ("inner_diameter", {"color": "C2", "label": "inner diameter"}),
        )
        if has_data(diameters, c)
    ]
    pressures = [q for q in ("Pavg", "dP") if has_data(ticks, q)]
    rows = bool(columns) + len(pressures)
    if not rows:
        return None
    fig = target(fig, 1.0 + 1.4 * rows)
    axes = list(fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0])
    spans = stage_spans(ticks)
    handles: list = []
    panels = iter(axes)
    if columns:
        ax = next(panels)
        _shade_stages(ax, spans)
        s = _stride(len(diameters))
        t = diameters["t_s"].to_numpy()[s]
        for column, options in columns:
            handles += ax.plot(t, diameters[column].to_numpy()[s], **options)
        ax.set_ylabel(with_unit("diameter", diameter_unit))
    s = _stride(len(ticks))
    tt = ticks["t_s"].to_numpy()[s]
    for q, ax in zip(pressures, panels, strict=True):
        _shade_stages(ax, spans)
        ax.plot(tt, ticks[q].to_numpy()[s], color="C0")
        ax.set_ylabel(mathtext(quantity(q)))
    _label_stages(axes[0], spans, stage_names, _width_in(fig))
    times = np.r_[diameters["t_s"].to_numpy(float), ticks["t_s"].to_numpy(float)]
    times = times[np.isfinite(times)]
    _time_axes(axes, times.min() if times.size else 0.0, times.max() if times.size else 0.0)
    draw_marks(axes, marks)
    fig.align_ylabels(axes)
    if len(handles) > 1:
        _legend_above(fig, handles)
    return fig


WINDOW_PANELS = ("Q_mean", "inner_diameter", "tau_w")
"""Window means :func:`windows_figure` draws, in order, where the run has them."""


def window_panels(windows: pd.DataFrame, frequency: bool = False) -> list[str]:
    """The columns :func:`windows_figure` draws a panel of: those of :data:`WINDOW_PANELS`
    with data, then ``frequency`` (the contraction frequency) when asked for."""
    return [c for c in WINDOW_PANELS if has_data(windows, c)] + (["frequency"] if frequency else [])


@styled
def windows_figure(
    windows: pd.DataFrame,
    ticks: pd.DataFrame,
    stage_names: Sequence[str],
    contractions: pd.DataFrame | None = None,
    *,
    diameter_unit: str = "um",
    marks: pd.DataFrame | None = None,
    fig: FigureBase | None = None,
) -> FigureBase | None:
    """Fig. 7 style: per window (at ``t_mid_s``) the mean flow ``Q_mean`` (µL/min, Eq. 9),
    mean inner diameter (``diameter_unit``) and mean wall shear stress ``tau_w`` (dyn/cm²,
    Eq. 11), the contraction frequency per window (1/min, :func:`window_frequency`, when
    ``contractions`` are given), and the syringe positions x1, x2 (mm) with the valve state
    from the ticks. Only the panels of what the run has (:func:`window_panels`; the syringe
    panel when the ticks have x1 and x2); ``None`` when it has none of them. Operator
    ``marks``: :func:`draw_marks`."""
    labels = {
        "Q_mean": quantity("Q_mean"),
        "inner_diameter": quantity("inner_diameter", diameter_unit),
        "tau_w": quantity("tau_w"),
        "frequency": "contractions\n(min⁻¹)",
    }
    panels = [(c, labels[c]) for c in window_panels(windows, contractions is not None)]
    if contractions is not None:
        windows = windows.assign(frequency=window_frequency(windows, contractions))
    syringes = has_data(ticks, "x1", "x2")
    if not panels and not syringes:
        return None
    fig = target(fig, 1.1 * len(panels) + (1.5 if syringes else 0.7))
    axes = fig.subplots(len(panels) + syringes, 1, sharex=True, squeeze=False)[:, 0]
    spans = stage_spans(ticks)
    t = windows["t_mid_s"].to_numpy()
    key: dict[str, Line2D] = {}
    for ax, (column, label) in zip(axes[: len(panels)], panels, strict=True):
        _shade_stages(ax, spans)
        (key["window"],) = ax.plot(
            t, windows[column].to_numpy(), "o-", ms=3, color="C0", label="window mean"
        )
        truth = f"true_{column}"
        if truth in windows and windows[truth].notna().any():
            (key["truth"],) = ax.plot(
                t, windows[truth].to_numpy(), "x", ms=4, mew=0.8, color="k", label="truth"
            )
        ax.set_ylabel(mathtext(label))
    handles = list(key.values())
    _label_stages(axes[0], spans, stage_names, _width_in(fig))
    s = _stride(len(ticks))
    tt = ticks["t_s"].to_numpy()[s]
    if syringes:
        handles += _syringes_and_valve(axes[-1], spans, tt, ticks.iloc[s])
    t0 = min(tt[0] if tt.size else np.inf, t[0] if t.size else np.inf)
    t1 = max(tt[-1] if tt.size else -np.inf, t[-1] if t.size else -np.inf)
    _time_axes(axes, t0, t1)
    draw_marks(axes, marks)
    fig.align_ylabels(axes)
    _legend_above(fig, handles)
    return fig


def _syringes_and_valve(
    ax: Axes, spans: list[tuple[int, float, float]], t: np.ndarray, ticks: pd.DataFrame
) -> list:
    """The syringe positions x1, x2 (mm) and, on a second axis, the valve state in ``ax``;
    the legend handles."""
    _shade_stages(ax, spans)
    handles = ax.plot(t, ticks["x1"].to_numpy(), color="C4", label="syringe 1")
    handles += ax.plot(t, ticks["x2"].to_numpy(), color="C9", label="syringe 2")
    ax.set_ylabel("syringe\nposition (mm)")
    valve = ax.twinx()
    handles += valve.step(
        t, ticks["valve"].to_numpy(), where="post", color="C3", lw=0.6, label="valve"
    )
    valve.set_ylim(-0.25, 1.25)
    valve.set_yticks([0, 1], ["off", "on"])
    valve.set_ylabel("valve")
    valve.tick_params(labelsize=style.SMALL_PT, width=0.6, length=3)
    valve.spines["top"].set_visible(False)
    return handles


@styled
def fits_figure(
    windows: pd.DataFrame, fits: Sequence, *, fig: FigureBase | None = None
) -> FigureBase | None:
    """Fig. 8 style: one panel per fitted quantity and selection (``FitResult`` of
    :mod:`elps.processing.fits`, e.g. ``tau_w`` in ``stage ramp``): the windows used, those
    excluded, and each successful model's curve with its R². ``None`` when no fit
    succeeded."""
    panels: dict[tuple[str, str, str], list] = {}
    for fit in fits:
        if fit.success and fit.used:
            panels.setdefault((fit.y, fit.x, fit.selection), []).append(fit)
    if not panels:
        return None
    cols = 2
    rows = int(np.ceil(len(panels) / cols))
    fig = target(fig, 2.3 * rows)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    by_number = windows.set_index("window")
    for ax, ((y, x, selection), group) in zip(axes[: len(panels)], panels.items(), strict=True):
        style.style_axes(ax)
        used = by_number.loc[sorted({w for f in group for w in f.used})]
        handles = ax.plot(used[x], used[y], "o", ms=3, color="C0", label="windows used")
        excluded = sorted({w for f in group for w in f.excluded})
        if excluded:
            ex = by_number.loc[excluded]
            handles += ax.plot(
                ex[x], ex[y], "o", ms=3, mfc="none", color="C7", label="windows excluded"
            )
        grid = np.linspace(used[x].min(), used[x].max(), 100)
        for k, fit in enumerate(group):
            handles += ax.plot(
                grid,
                fit.predict(grid),
                color=f"C{3 + k}",
                lw=1.2,
                label=f"{fit.model}, R² = {fit.r2:.3f}",
            )
        ax.set_ylabel(mathtext(quantity(y)))
        ax.set_xlabel(mathtext(quantity(x)))
        ax.legend(
            handles=handles,
            title=mathtext(selection),
            title_fontsize=style.SMALL_PT,
            loc="lower left",
            bbox_to_anchor=(0.0, 1.02),
            borderaxespad=0.0,
            ncols=2,
            alignment="left",
        )
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    return fig


@styled
def contractions_figure(
    time_s: np.ndarray,
    diameter_um: np.ndarray,
    contractions: pd.DataFrame,
    ticks: pd.DataFrame | None = None,
    stage_names: Sequence[str] = (),
    *,
    diameter_unit: str = "um",
    marks: pd.DataFrame | None = None,
    fig: FigureBase | None = None,
) -> FigureBase:
    """The inner diameter trace (``diameter_unit`` against s) with each detected contraction
    (:func:`elps.metrics.contractions.find_contractions`): onset and EDD (triangle up),
    end-systole and ESD (triangle down), end of relaxation (bar); incomplete contractions
    hollow. Stages shaded and named from ``ticks`` when given; operator ``marks``
    (:func:`draw_marks`); the key is a legend above the panel."""
    fig = target(fig, 2.7)
    ax = fig.subplots()
    style.style_axes(ax)
    t = np.asarray(time_s, float)
    d = np.asarray(diameter_um, float)
    spans = stage_spans(ticks) if ticks is not None else []
    _shade_stages(ax, spans)
    s = _stride(len(t))
    handles = ax.plot(t[s], d[s], lw=0.7, color="C2", label="inner diameter")
    complete = contractions["complete"].to_numpy(bool)
    for mask, fill in ((complete, None), (~complete, "none")):
        c = contractions[mask]
        onset = ax.plot(c["t_start"], c["EDD"], "^", ms=4, color="C0", mfc=fill)
        systole = ax.plot(c["t_min"], c["ESD"], "v", ms=4, color="C3", mfc=fill)
        if fill is None:
            onset[0].set_label("onset, EDD")
            systole[0].set_label("end-systole, ESD")
            handles += onset + systole
    ends = contractions["t_end"].to_numpy(float)
    ends = ends[np.isfinite(ends)]
    end_d = np.interp(ends, t, d) if ends.size else ends
    handles += ax.plot(ends, end_d, "|", ms=8, mew=1.0, color="k", label="end of relaxation")
    handles.append(
        Line2D([], [], ls="none", marker="^", ms=4, color="0.35", mfc="none", label="incomplete")
    )
    if t.size:
        ax.set_xlim(t[0], t[-1])
    _label_stages(ax, spans, stage_names, _width_in(fig))
    draw_marks([ax], marks)
    ax.set_xlabel(quantity("t_s"))
    ax.set_ylabel(with_unit("inner diameter", diameter_unit))
    _legend_above(fig, handles)
    return fig


@styled
def cohort_figure(
    table: pd.DataFrame,
    stage_a: str,
    stage_b: str,
    value: str = "frequency",
    *,
    p: float | None = None,
    unit: str = "1/min",
    fig: FigureBase | None = None,
) -> FigureBase:
    """Fig. 6b style: ``value`` of each vessel in ``stage_a`` and ``stage_b`` (lines join a
    vessel's pair) and bars of the mean ± SEM. ``table``: one row per vessel and stage
    (``vessel`` and ``stage`` columns or index levels, as for
    :func:`elps.metrics.statistics.compare_stages`); ``p`` is written above the bars. A
    single-column figure (:data:`elps.reports.style.COLUMN_WIDTH_IN`)."""
    flat = table.reset_index() if "vessel" in (table.index.names or []) else table
    for column in ("vessel", "stage", value):
        if column not in flat:
            raise InputError(f"table: no column or index level {column!r}")
    wide = flat.pivot(index="vessel", columns="stage", values=value)
    for stage in (stage_a, stage_b):
        if stage not in wide:
            raise InputError(f"table: no rows of stage {stage!r}")
    wide = wide[[stage_a, stage_b]]
    fig = target(fig, 3.0, style.COLUMN_WIDTH_IN)
    ax = fig.subplots()
    style.style_axes(ax)
    ax.bar(
        [0, 1],
        wide.mean().to_numpy(),
        yerr=wide.sem().to_numpy(),
        capsize=5,
        color=["C0", "C1"],
        alpha=0.5,
        width=0.6,
        error_kw={"elinewidth": 0.8, "capthick": 0.8},
    )
    for _, pair in wide.iterrows():
        ax.plot([0, 1], pair.to_numpy(), "o-", color="k", ms=3, lw=0.6)
    ax.set_xticks([0, 1], [mathtext(stage_a), mathtext(stage_b)])
    ax.set_ylabel(with_unit(value, unit))
    top = np.nanmax(wide.to_numpy()) if np.isfinite(wide.to_numpy()).any() else 1.0
    if p is not None:
        ax.plot([0, 0, 1, 1], [top * 1.05, top * 1.08, top * 1.08, top * 1.05], color="k", lw=0.7)
        ax.text(0.5, top * 1.1, f"p = {p:.3g} (n = {len(wide)})", ha="center", fontsize=7)
        ax.set_ylim(top=top * 1.2)
    return fig


def _arrivals(waves: pd.DataFrame, n_sites: int) -> np.ndarray:
    """(n_contractions, n_sites) half-depth arrival times (s) of a propagation table."""
    return waves[[f"arrival_{k}" for k in range(n_sites)]].to_numpy(float).reshape(-1, n_sites)


def _kymograph_panel(
    ax: Axes,
    time_s: np.ndarray,
    position_mm: np.ndarray,
    diameter: np.ndarray,
    waves: pd.DataFrame,
) -> object:
    """The space-time map on ``ax``: one band per site (edges halfway between sites), with
    the arrivals (dots) and the fitted pacemakers (crosses); returns the image."""
    x = np.asarray(position_mm, float)
    half = np.diff(x) / 2
    edges = np.r_[x[0] - half[0], x[:-1] + half, x[-1] + half[-1]]
    s = _stride(time_s.size)
    image = ax.pcolormesh(
        time_s[s], edges, diameter[:, s][:, :-1], shading="flat", cmap="viridis", rasterized=True
    )
    arrivals = _arrivals(waves, x.size)
    for row in arrivals:
        ax.plot(row, x, "o", ms=2.5, color="white", mec="k", mew=0.4)
    timed = waves[waves["direction"].isin(["+x", "-x", "both"])]
    ax.plot(timed["t_pacemaker_s"], timed["pacemaker_mm"], "x", ms=5, mew=1.2, color="C3")
    ax.set_ylim(edges[0], edges[-1])
    ax.set_ylabel(with_unit("position", "mm"))
    return image


@styled
def kymograph_figure(
    time_s: np.ndarray,
    position_mm: np.ndarray,
    diameter: np.ndarray,
    waves: pd.DataFrame,
    ticks: pd.DataFrame | None = None,
    stage_names: Sequence[str] = (),
    *,
    diameter_unit: str = "um",
    marks: pd.DataFrame | None = None,
    fig: FigureBase | None = None,
) -> FigureBase:
    """Space-time map (kymograph) of the inner diameter (``diameter``: (n_sites, n_frames)
    in ``diameter_unit``) at sites ``position_mm`` along the vessel against ``time_s``,
    with each contraction's arrival at each site (dots) and its fitted pacemaker (cross, at
    the wave's time there) from ``waves`` (:func:`elps.metrics.propagation.propagation`).
    Top: the whole run, stages named from ``ticks``, operator ``marks`` (:func:`draw_marks`);
    below, when a contraction was timed: the first one's wave close up, with its fitted
    arrival line."""
    t = np.asarray(time_s, float)
    d = np.asarray(diameter, float)
    x = np.asarray(position_mm, float)
    timed = waves[waves["direction"].isin(["+x", "-x", "both"])] if len(waves) else waves
    fig = target(fig, 4.6 if len(timed) else 2.5)
    axes = fig.subplots(2 if len(timed) else 1, 1, squeeze=False)[:, 0]
    for ax in axes:
        style.style_axes(ax)
    image = _kymograph_panel(axes[0], t, x, d, waves)
    if t.size:
        axes[0].set_xlim(t[0], t[-1])
    spans = stage_spans(ticks) if ticks is not None else []
    _label_stages(axes[0], spans, stage_names, _width_in(fig))
    draw_marks(axes[:1], marks)
    axes[-1].set_xlabel(quantity("t_s"))
    fig.colorbar(image, ax=list(axes), label=with_unit("inner diameter", diameter_unit))
    handles = [Line2D([], [], ls="none", marker="o", ms=3, color="white", mec="k", label="arrival")]
    if len(timed):
        handles.append(
            Line2D([], [], ls="none", marker="x", ms=5, mew=1.2, color="C3", label="pacemaker")
        )
        wave = timed.iloc[0]
        arrivals = _arrivals(timed.iloc[:1], x.size)[0]
        lo, hi = np.nanmin(arrivals) - 1.0, np.nanmax(arrivals) + 1.0
        near = (t >= lo) & (t <= hi)
        _kymograph_panel(axes[1], t[near], x, d[:, near], timed.iloc[:1])
        line = np.linspace(x[0], x[-1], 100)
        axes[1].plot(
            wave["t_pacemaker_s"] + np.abs(line - wave["pacemaker_mm"]) / wave["velocity_mm_s"],
            line,
            "--",
            color="white",
            lw=0.9,
        )
        axes[1].set_xlim(lo, hi)
        axes[1].set_title(
            f"contraction at {number(wave['t_min'])} s: {number(wave['velocity_mm_s'], 3)} ± "
            f"{number(wave['velocity_se_mm_s'], 2)} mm/s, direction {wave['direction']}",
            fontsize=style.SMALL_PT,
        )
        handles.append(Line2D([], [], ls="--", color="0.3", label="fitted wave"))
    _legend_above(fig, handles)
    return fig
