"""The tables of the reports as both formats show them (:mod:`elps.reports.html`,
:mod:`elps.reports.pdf`): text cells already formatted (numbers to 4 significant digits,
units with their symbols, ``–`` for no value), a caption and footnotes, so that the HTML page
and the PDF hold the same table.

Cells and labels may hold the ``_{...}`` subscript markup of :mod:`elps.reports.style`.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import pandas as pd

from elps.reports.style import fixed, number, symbols, unit_symbol, with_unit

NO_VALUE = "–"
"""Cell of a value that is not defined (NaN in the data)."""

NO_METRICS = "No diameter in this run: no contraction metrics."
NOT_MADE = (
    "{n} trend fit(s) not made: too few windows in their selection (fits.csv gives each "
    "one's reason)."
)


@dataclass(frozen=True)
class Table:
    """A report table.

    ``header``: the column labels, the row labels' column first (``None``: no header row,
    e.g. a list of label-value pairs). ``groups``: labels spanning columns above the header,
    as (label, number of columns), from the first column on ("" for none). ``rows``: the
    cells, one tuple per row, each as long as the header; a row of one cell is a section
    heading across the table. ``notes``: footnotes under it.
    ``wrap``: columns whose text may wrap (the others keep to one line).
    """

    caption: str
    header: tuple[str, ...] | None
    rows: tuple[tuple[str, ...], ...]
    groups: tuple[tuple[str, int], ...] = ()
    notes: tuple[str, ...] = ()
    wrap: tuple[int, ...] = ()

    @property
    def n_columns(self) -> int:
        if self.header is not None:
            return len(self.header)
        return max((len(r) for r in self.rows), default=0)


METRIC_LABELS = {
    "duration_s": "duration",
    "n_contractions": "contractions",
    "n_complete": "complete contractions",
    "n_incomplete": "incomplete contractions",
    "frequency": "contraction frequency",
    "EF": "ejection fraction EF",
    "FPF": "fractional pump flow FPF",
    "EDD": "end-diastolic diameter EDD",
    "ESD": "end-systolic diameter ESD",
    "amplitude": "amplitude = EDD − ESD",
    "stroke_volume": "stroke volume",
    "contraction_time": "contraction time",
    "relaxation_time": "relaxation time",
    "half_relaxation_time": "half-relaxation time",
    "D_mean": "mean diameter",
    "D_max": "largest diameter",
    "D_min": "smallest diameter",
    "passive_diameter": "passive diameter",
    "tone": "tone = 1 − EDD / passive diameter",
    "velocity_mm_s": "propagation velocity (median)",
    "pacemaker_mm": "pacemaker position (median)",
}
"""Row labels of the contraction metrics (``summarize_stages`` columns)."""

NEEDS_PASSIVE = (
    "needs the diameter of a passive (Ca²⁺-free) stage, which this run does not mark; in "
    "Python: summarize_stages(..., passive_stage=NAME) or passive_diameter_um=D"
)
"""Why the passive diameter and the tone are empty."""


def _row_label(name: str, units: Mapping[str, str], labels: Mapping[str, str]) -> str:
    return with_unit(labels.get(name, name), units.get(name, "1"))


def metrics_table(metrics: pd.DataFrame, caption: str) -> Table:
    """The Table 2-style contraction metrics: one row per quantity (units from
    ``metrics.attrs["units"]``), one column per stage; with a (vessel, stage) index (a
    cohort), the vessels span their stages. Rows without any value say why in a footnote
    (the passive diameter and the tone without a passive stage)."""
    units = metrics.attrs.get("units", {})
    notes = []
    rows = []
    for name in metrics.columns:
        values = metrics[name]
        label = _row_label(name, units, METRIC_LABELS)
        if name in ("passive_diameter", "tone") and not values.notna().any():
            label += " ᵃ"
            if not notes:
                notes.append(f"ᵃ Not computed: {NEEDS_PASSIVE}.")
        # a stage's duration from its samples (5.9994 s at a camera clock's drift) to 3 digits
        digits = 3 if name == "duration_s" else 4
        rows.append((label, *(number(v, digits) for v in values)))
    if metrics.isna().to_numpy().any():
        notes.append(f"{NO_VALUE} no value: no contraction (or no complete one) in the stage.")
    groups: tuple[tuple[str, int], ...] = ()
    stages = [str(k) for k in metrics.index]
    if metrics.index.nlevels == 2:
        outer = metrics.index.get_level_values(0)
        groups = (("", 1), *((str(v), len(list(g))) for v, g in itertools.groupby(outer)))
        stages = [str(k) for k in metrics.index.get_level_values(1)]
    return Table(
        caption=caption,
        header=("", *stages),
        rows=tuple(rows),
        groups=groups,
        notes=tuple(notes),
    )


def tracking_table(tracking: pd.DataFrame, caption: str, skip_s: float) -> Table:
    """The pressure tracking errors (:func:`elps.reports.figures.tracking_errors`): one row
    per stage and one for the whole run; mean, RMS and largest magnitude of the error of ΔP
    and of P_avg, cmH₂O."""
    rows = []
    for stage, row in tracking.iterrows():
        cells = [number(row["n_ticks"])]
        for q in ("dP", "Pavg"):
            cells += [fixed(row[f"{q}_{k}_error"], 4) for k in ("mean", "rms", "max_abs")]
        rows.append(("whole run" if stage == "all" else str(stage), *cells))
    unit = unit_symbol("cmH2O")
    return Table(
        caption=caption,
        header=("stage", "ticks", "mean", "RMS", "max |e|", "mean", "RMS", "max |e|"),
        groups=(("", 2), (f"ΔP error ({unit})", 3), (f"P_{{avg}} error ({unit})", 3)),
        rows=tuple(rows),
        notes=(
            f"Error = measured − reference; the first {number(skip_s)} s of the run (the "
            "start-up filling) left out.",
        ),
    )


FIT_LABELS = {
    "Q_mean": "flow Q",
    "tau_w": "wall shear stress τ_{w}",
    "inner_diameter": "inner diameter D",
}
"""Names of the quantities the default trend fits are made of."""


def fits_table(fits: pd.DataFrame, caption: str, units: Mapping[str, str], not_made: int) -> Table:
    """The trend fits made: quantity, windows, model, n, R², AICc and RMSE (in the
    quantity's unit); footnotes give each model's formula and count the fits not made."""
    rows = []
    for _, fit in fits.iterrows():
        rows.append(
            (
                FIT_LABELS.get(str(fit["y"]), str(fit["y"])),
                str(fit["selection"]),
                str(fit["model"]),
                number(fit["n"]),
                number(fit["r2"], 3),
                number(fit["aicc"]),
                f"{number(fit['rmse'], 3)} {unit_symbol(units.get(fit['y'], '1'))}".strip(),
            )
        )
    formulas = {}
    for _, fit in fits.iterrows():
        formula = str(fit.get("formula", ""))
        formulas.setdefault(str(fit["model"]), formula.replace(str(fit["y"]), "y", 1))
    notes = [f"{model}: {formula}." for model, formula in formulas.items() if formula]
    notes += [NOT_MADE.format(n=not_made)] if not_made else []
    return Table(
        caption=caption,
        header=("quantity", "windows", "model", "n", "R²", "AICc", "RMSE"),
        rows=tuple(rows),
        notes=tuple(notes),
    )


def propagation_table(per_stage: pd.DataFrame, caption: str) -> Table:
    """The contractions' propagation per stage (``elps.reports.content.stage_propagation``):
    contractions timed and simultaneous, median velocity and its interquartile range, the
    share of each direction and the median pacemaker position."""
    rows = []
    for stage, row in per_stage.iterrows():
        rows.append(
            (
                str(stage),
                number(row["n"]),
                number(row["n_simultaneous"]),
                number(row["velocity_mm_s"], 3),
                number(row["velocity_iqr_mm_s"], 2),
                *(number(100 * row[k], 3) for k in ("share_plus_x", "share_minus_x", "share_both")),
                number(row["pacemaker_mm"], 3),
            )
        )
    return Table(
        caption=caption,
        header=("stage", "timed", "at once", "median", "IQR", "+x", "−x", "both", "pacemaker"),
        groups=(("", 3), ("velocity (mm/s)", 2), ("direction (% of timed)", 3), ("", 1)),
        rows=tuple(rows),
        notes=(
            "Timed: contractions whose arrivals at 3 or more sites fit a wave; at once: the "
            "tracked region contracted simultaneously as far as the arrivals resolve. "
            "Direction +x: towards increasing position along the axis (away from the frame's "
            "first column, or row); both: from a pacemaker between the sites. Pacemaker: "
            "median position, mm from the frame's first column (row); at or beyond an end "
            f"for waves from outside the field of view. {NO_VALUE}: no timed contraction.",
        ),
    )


def marks_table(marks: pd.DataFrame, caption: str) -> Table:
    """The operator's marks (``elps.reports.content.operator_marks``), numbered as the
    figures' lines: time (s), stage, the note, and who made it."""
    rows = tuple(
        (
            str(k),
            number(round(float(mark["t_s"]), 2)),
            str(mark["stage"]),
            symbols(str(mark["note"])) or NO_VALUE,
            str(mark["client"]) or NO_VALUE,
        )
        for k, (_, mark) in enumerate(marks.iterrows(), 1)
    )
    return Table(
        caption=caption,
        header=("mark", with_unit("time", "s"), "stage", "note", "who"),
        rows=rows,
        wrap=(3,),
    )


def pairs_table(pairs: Mapping[str, str], caption: str) -> Table:
    """Label-value pairs (the run summary) as a two-column table without a header."""
    return Table(
        caption=caption,
        header=None,
        rows=tuple((label, symbols(value)) for label, value in pairs.items()),
        wrap=(1,),
    )


SETTING_UNITS = (
    ("_cmH2O_per_s", "cmH₂O/s"),
    ("_um_per_px", "µm/px"),
    ("_Pa_s2_per_m3", "Pa s²/m³"),
    ("_Pa_s_per_m3", "Pa s/m³"),
    ("_m3_per_Pa", "m³/Pa"),
    ("_mm_s_per_V", "mm/s per V"),
    ("_per_min_per_cmH2O", "min⁻¹ per cmH₂O"),
    ("_um_per_min", "µm/min"),
    ("_per_cmH2O", "per cmH₂O"),
    ("_per_min", "min⁻¹"),
    ("_dyn_cm2", "dyn/cm²"),
    ("_kg_m3", "kg/m³"),
    ("_mm_s", "mm/s"),
    ("_Pa_s", "Pa s"),
    ("_cmH2O", "cmH₂O"),
    ("_mm2", "mm²"),
    ("_psi", "psi"),
    ("_ppm", "ppm"),
    ("_counts", "counts"),
    ("_hz", "Hz"),
    ("_mm", "mm"),
    ("_um", "µm"),
    ("_px", "px"),
    ("_V", "V"),
    ("_s", "s"),
)
"""Unit suffixes of the configuration's field names (longest first) and how the settings
table writes them."""


_UNIT_WORDS = {"um": "µm", "uL": "µL", "cmH2O": "cmH₂O"}
"""Unit names inside a setting's words, written with their symbols."""


def _words(name: str) -> str:
    return " ".join(_UNIT_WORDS.get(w, w) for w in name.strip("_").split("_") if w)


def setting_label(key: str) -> str:
    """A configuration field's name as the settings table shows it: words, its unit suffix
    in parentheses (``passive_diameter_um`` -> ``passive diameter (µm)``; ``um_per_px`` ->
    ``µm/px``); names with capitals (``Hp``, ``Q_diagonal``) keep their symbols."""
    padded = "_" + key
    for suffix, unit in SETTING_UNITS:
        if padded.endswith(suffix):
            words = _words(padded[: -len(suffix)])
            return f"{words} ({unit})" if words else unit
    return _words(padded)


def _flatten(prefix: str, value: Any) -> list[tuple[str, str]]:
    if isinstance(value, Mapping):
        return [
            pair for k, v in value.items() for pair in _flatten(f"{prefix}{setting_label(k)}: ", v)
        ]
    label = prefix.removesuffix(": ")
    if isinstance(value, list | tuple):
        return [(label, ", ".join(number(v) for v in value))]
    return [(label, number(value))]


def configuration_table(sections: Mapping[str, Any], caption: str) -> Table:
    """The resolved configuration: one section heading per section (rig, vessel, ...), then
    one row per setting (:func:`setting_label`; nested keys joined by colons) with its
    value."""
    rows: list[tuple[str, ...]] = []
    for section, content in sections.items():
        rows.append((section,))
        if isinstance(content, Mapping):
            rows += _flatten("", content)
        else:
            rows.append(("", str(content)))
    return Table(caption=caption, header=("setting", "value"), rows=tuple(rows), wrap=(1,))


def is_numeric(cell: str) -> bool:
    """Whether a cell reads as a number (right-aligned), ``–`` included."""
    text = cell.replace("−", "-").split(" ")[0]
    if text == NO_VALUE:
        return True
    try:
        float(text)
    except ValueError:
        return False
    return True


def tests_table(tests: pd.DataFrame, caption: str) -> Table:
    """Paired tests (``elps.reports.cohort.cohort_tests``), one row per value: n, each
    stage's mean ± SEM, the mean difference with its confidence interval, t (df), p,
    Cohen's d_z and the Wilcoxon signed-rank p (p_W). Means in the value's unit."""
    rows = []
    for value, test in tests.iterrows():
        rows.append(
            (
                with_unit(str(value), str(test.get("unit", "1"))),
                number(test["n"]),
                f"{number(test['mean_a'], 3)} ± {number(test['sem_a'], 2)}",
                f"{number(test['mean_b'], 3)} ± {number(test['sem_b'], 2)}",
                f"{number(test['mean_difference'], 3)} "
                f"[{number(test['ci_low'], 3)}, {number(test['ci_high'], 3)}]",
                f"{number(test['t'], 3)} ({number(test['df'])})",
                number(test["p"], 2),
                number(test["cohen_dz"], 3),
                number(test["wilcoxon_p"], 3),
            )
        )
    first = tests.iloc[0] if len(tests) else {}
    a, b = str(first.get("stage_a", "a")), str(first.get("stage_b", "b"))
    level = number(100 * float(first.get("confidence", 0.95)), 3)
    return Table(
        caption=caption,
        header=(
            "value",
            "n",
            a,
            b,
            f"difference [{level} % CI]",
            "t (df)",
            "p",
            "d_{z}",
            "p_{W}",
        ),
        rows=tuple(rows),
        notes=(
            f"Means ± SEM over the vessels; difference {a} − {b}; p: paired t-test, d_{{z}}: "
            "Cohen's effect size, p_{W}: Wilcoxon signed-rank test, all two-tailed.",
        ),
    )
