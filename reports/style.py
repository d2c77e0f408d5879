"""One look for every report: figure width, fonts, unit symbols and quantity labels.

The stored tables keep ASCII unit names (``um``, ``uL/min``, ``cmH2O``, ``dyn/cm2``: the
run-dir and CSV formats); a report shows them with their symbols (:func:`unit_symbol`).
Labels may hold ``_{...}`` for a subscript (``P_{avg}``, ``τ_{w}``): :func:`mathtext` turns
that into matplotlib text, :func:`html_text` into escaped HTML, so that a label reads the
same in a figure, a PDF table and the HTML page.

Figures are :data:`FIGURE_WIDTH_IN` wide (170 mm, a journal's full text width, which is also
the PDF's text width), in :data:`FONT_FAMILY` at :data:`FONT_PT` / :data:`SMALL_PT` points
at that size.
"""

from __future__ import annotations

import functools
import html
import math
import re
from collections.abc import Callable
from typing import ParamSpec, TypeVar

import matplotlib
import numpy as np
from matplotlib import cbook
from matplotlib.axes import Axes
from matplotlib.figure import Figure, FigureBase
from matplotlib.font_manager import FontProperties
from matplotlib.textpath import text_to_path

P = ParamSpec("P")
R = TypeVar("R")

FIGURE_WIDTH_IN = 6.69
"""Width of every run-report figure, inches (170 mm)."""
COLUMN_WIDTH_IN = 3.35
"""Width of a single-column figure (the cohort chart), inches (85 mm)."""

FONT_FAMILY = "DejaVu Sans"
"""The one font of figures, PDF pages and (first choice of) the HTML page: it ships with
matplotlib and has µ, ², ₂, ⁻, Δ and τ."""
FONT_PT = 8.0
"""Axis labels and table text, points."""
SMALL_PT = 7.0
"""Tick labels, legends, stage names, footnotes, points."""
CAPTION_PT = 8.0
HEADING_PT = 10.0
TITLE_PT = 15.0

RC = {
    "font.family": [FONT_FAMILY],
    "font.size": FONT_PT,
    "axes.labelsize": FONT_PT,
    "axes.titlesize": FONT_PT,
    "axes.linewidth": 0.6,
    "xtick.labelsize": SMALL_PT,
    "ytick.labelsize": SMALL_PT,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "legend.fontsize": SMALL_PT,
    "legend.frameon": False,
    "lines.linewidth": 0.8,
    "mathtext.fontset": "dejavusans",
}
"""matplotlib settings of the report figures (applied while a figure is built: its artists
keep them)."""

STAGE_SHADE = ("#efefef", "#ffffff")
"""Alternating backgrounds of the protocol stages."""

UNIT_SYMBOLS = {
    "um": "µm",
    "uL/min": "µL/min",
    "uL/s": "µL/s",
    "uL": "µL",
    "cmH2O": "cmH₂O",
    "dyn/cm2": "dyn/cm²",
    "um/px": "µm/px",
    "um/min": "µm/min",
    "um/cmH2O": "µm/cmH₂O",
    "1/min": "min⁻¹",
    "deg": "°",
    "1": "",
    "bool": "",
}
"""Stored unit name -> the symbol a report shows (the others are shown as stored)."""

QUANTITIES = {
    "dP": ("ΔP", "cmH2O"),
    "Pavg": ("P_{avg}", "cmH2O"),
    "Q_mean": ("Q", "uL/min"),
    "inner_diameter": ("D", "um"),
    "tau_w": ("τ_{w}", "dyn/cm2"),
    "t_mid_s": ("time", "s"),
    "t_s": ("time", "s"),
}
"""Column -> (symbol, stored unit) of the quantities on the figures' axes (the captions and
tables say what the symbols stand for)."""

_SUB = re.compile(r"_\{([^}]*)\}")


def unit_symbol(unit: str) -> str:
    """The symbol of a stored unit name: ``um`` -> ``µm``, ``cmH2O`` -> ``cmH₂O``, ``1`` ->
    ``""`` (dimensionless)."""
    return UNIT_SYMBOLS.get(unit, unit)


def symbols(text: str) -> str:
    """``text`` with every stored unit name that stands as a word (``5 um``, ``um/px``,
    ``cmH2O``) written with its symbol; not inside an option's name (``--passive-diameter-um``),
    which the reader copies."""
    for name in ("um/px", "um/min", "um/cmH2O", "uL/min", "uL/s", "dyn/cm2", "cmH2O"):
        text = text.replace(name, UNIT_SYMBOLS[name])
    return re.sub(r"(?<![\w/-])(um|uL)(?![\w/])", lambda m: UNIT_SYMBOLS[m.group(1)], text)


def with_unit(label: str, unit: str) -> str:
    """``label (symbol)``, or the label alone for a dimensionless quantity."""
    shown = unit_symbol(unit)
    return f"{label} ({shown})" if shown else label


def quantity(column: str, unit: str | None = None) -> str:
    """Axis or table label of a column: its :data:`QUANTITIES` label with the unit symbol
    (``unit`` overrides the stored one, e.g. ``px`` without a calibration)."""
    label, stored = QUANTITIES.get(column, (column, "1"))
    return with_unit(label, stored if unit is None else unit)


def mathtext(text: str) -> str:
    """``text`` for a matplotlib Text: literal ``$`` escaped, ``_{x}`` as a subscript in the
    text font."""
    return _SUB.sub(lambda m: rf"$_\mathregular{{{m.group(1)}}}$", text.replace("$", r"\$"))


def html_text(text: str) -> str:
    """``text`` as escaped HTML, ``_{x}`` as ``<sub>x</sub>``."""
    return _SUB.sub(r"<sub>\1</sub>", html.escape(text))


def number(value: object, digits: int = 4) -> str:
    """A table cell: floats to ``digits`` significant digits with a true minus sign, ``–``
    for NaN (no value), whole numbers below ten million and text as they are."""
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            return "–"
        if float(value).is_integer() and abs(value) < 1e7:
            return f"{int(value)}".replace("-", "−")
        return f"{value:.{digits}g}".replace("-", "−")
    if isinstance(value, int | np.integer):
        return f"{int(value)}".replace("-", "−")
    return str(value)


def fixed(value: object, decimals: int) -> str:
    """A table cell in fixed notation: ``decimals`` places, a true minus sign, ``–`` for NaN
    (a column of such cells never mixes plain and exponent notation, as ``number`` does for
    values below 1e-4)."""
    if not isinstance(value, int | float | np.integer | np.floating) or isinstance(value, bool):
        return number(value)
    if not math.isfinite(value):
        return "–"
    shown = round(float(value), decimals) or 0.0  # no "−0.0000"
    return f"{shown:.{decimals}f}".replace("-", "−")


def styled(function: Callable[P, R]) -> Callable[P, R]:
    """Run ``function`` (one that builds a figure) under :data:`RC`: artists take their
    fonts and line widths when they are created."""

    @functools.wraps(function)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        with matplotlib.rc_context(RC):
            return function(*args, **kwargs)

    return wrapper


def target(
    fig: FigureBase | None, height_in: float, width_in: float = FIGURE_WIDTH_IN
) -> FigureBase:
    """The figure to draw into: ``fig`` (a Figure or SubFigure the caller placed) or a new
    :data:`FIGURE_WIDTH_IN` x ``height_in`` inch Figure with constrained layout."""
    if fig is not None:
        return fig
    return Figure(figsize=(width_in, height_in), layout="constrained")


def laid_out(fig: Figure) -> Figure:
    """``fig`` with its constrained layout computed once and kept (the layout engine
    removed): saving it again, as PNG or on a PDF page, does not lay it out again."""
    engine = fig.get_layout_engine()
    if engine is not None:
        engine.execute(fig)
        fig.set_layout_engine("none")
    return fig


def style_axes(ax: Axes) -> None:
    """Tick labels in :data:`SMALL_PT` (set on the axes: ticks made at draw time copy them),
    no top and right spines."""
    ax.tick_params(labelsize=SMALL_PT, width=0.6, length=3)
    ax.spines[["top", "right"]].set_visible(False)


@functools.lru_cache(maxsize=8192)
def text_width_pt(text: str, size_pt: float = FONT_PT, weight: str = "normal") -> float:
    """Width of ``text`` (after :func:`mathtext`) set in :data:`FONT_FAMILY`, points
    (remembered: layouts measure the same words again and again)."""
    shown = mathtext(text)
    prop = FontProperties(family=FONT_FAMILY, size=size_pt, weight=weight)
    math = cbook.is_math_text(shown)
    width, _, _ = text_to_path.get_text_width_height_descent(
        shown if math else shown.replace(r"\$", "$"), prop, ismath=math
    )
    return float(width)
