"""Self-contained HTML reports (jinja2): figures embedded as base64 PNG, no external files,
scripts or network access.

:func:`run_html` / :func:`write_html` render a :class:`~elps.reports.content.RunReport`;
:func:`cohort_html` a cohort's chart and tests (:mod:`elps.reports.cohort`).
"""

from __future__ import annotations

import base64
import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import jinja2
import pandas as pd
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from elps.reports.content import RunReport

PNG_DPI = 90
"""Resolution of the embedded figures."""

_STYLE = """
body { font-family: sans-serif; max-width: 60em; margin: 2em auto; color: #222; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: right; }
th { background: #f0f0f0; }
table.summary th, table.summary td { text-align: left; }
.warning { color: #a40000; }
img { max-width: 100%; }
pre { background: #f6f6f6; padding: 0.5em; font-size: 0.8em; overflow-x: auto; }
"""

_ENV = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)

_RUN = _ENV.from_string(
    """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{{ title }}</title>
<style>{{ style }}</style></head>
<body>
<h1>{{ title }}</h1>
<h2>Run summary</h2>
<table class="summary">
{% for label, value in summary.items() %}<tr><th>{{ label }}</th><td>{{ value }}</td></tr>
{% endfor %}</table>
<h2>Quality warnings</h2>
{% if warnings %}<ul>{% for w in warnings %}<li class="warning">{{ w }}</li>{% endfor %}</ul>
{% else %}<p>None.</p>{% endif %}
{% if notes %}<h3>Processing notes</h3>
<ul>{% for n in notes %}<li>{{ n }}</li>{% endfor %}</ul>{% endif %}
<h2>Contraction metrics per stage (Table 2)</h2>
{% if metrics %}{{ metrics | safe }}{% else %}<p>No diameter: no contraction metrics.</p>{% endif %}
<h2>Pressure tracking errors (measured minus reference, cmH2O)</h2>
{{ tracking | safe }}
{% for caption, png in figures %}<figure>
<img alt="{{ caption }}" src="data:image/png;base64,{{ png }}">
<figcaption>{{ caption }}</figcaption></figure>
{% endfor %}
<h2>Trend fits</h2>
{% if fits %}{{ fits | safe }}{% else %}<p>No fits.</p>{% endif %}
{% if fits_not_made %}<p>{{ fits_not_made }} fit(s) not made: too few windows in their
selection (fits.csv gives each one's reason).</p>{% endif %}
<h2>Configuration</h2>
<pre>{{ configuration }}</pre>
</body></html>
"""
)

_COHORT = _ENV.from_string(
    """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{{ title }}</title>
<style>{{ style }}</style></head>
<body>
<h1>{{ title }}</h1>
<p>{{ description }}</p>
<h2>Tests</h2>
{{ tests | safe }}
{% for caption, png in figures %}<figure>
<img alt="{{ caption }}" src="data:image/png;base64,{{ png }}">
<figcaption>{{ caption }}</figcaption></figure>
{% endfor %}
<h2>Per vessel and stage</h2>
{{ table | safe }}
<h2>Runs</h2>
<ul>{% for run in runs %}<li>{{ run }}</li>{% endfor %}</ul>
</body></html>
"""
)


def figure_png_base64(fig: Figure, dpi: int = PNG_DPI) -> str:
    """The figure as a PNG, base64-encoded (ASCII) for a ``data:`` URL."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def with_units(table: pd.DataFrame, units: dict[str, str] | None = None) -> pd.DataFrame:
    """``table`` with each column named ``name [unit]`` from ``units`` (default
    ``table.attrs["units"]``; dimensionless "1" left out)."""
    units = table.attrs.get("units", {}) if units is None else units
    return table.rename(
        columns={c: f"{c} [{units[c]}]" for c in table.columns if units.get(c, "1") != "1"}
    )


def table_html(table: pd.DataFrame, transpose: bool = False) -> str:
    """An HTML table of ``table`` (floats to 4 significant digits, units in the column
    headers by :func:`with_units`), transposed (quantities as rows) if asked."""
    if table.empty:
        return ""
    shown = with_units(table)
    return (shown.T if transpose else shown).to_html(
        float_format=lambda v: f"{v:.4g}", na_rep="", border=0
    )


def run_html(report: RunReport) -> str:
    """The run report as one self-contained HTML page."""
    return _RUN.render(
        title=report.title,
        style=_STYLE,
        summary=report.summary,
        warnings=report.warnings,
        notes=report.notes,
        metrics=table_html(report.metrics, transpose=True),
        tracking=table_html(report.tracking),
        figures=[(caption, figure_png_base64(fig)) for caption, fig in report.figures],
        fits=table_html(report.fits) if len(report.fits) else "",
        fits_not_made=report.fits_not_made,
        configuration=report.configuration,
    )


def write_html(report: RunReport, path: str | Path) -> Path:
    """Write :func:`run_html` to ``path`` (UTF-8)."""
    path = Path(path)
    path.write_text(run_html(report), encoding="utf-8")
    return path


def cohort_html(
    title: str,
    description: str,
    tests: pd.DataFrame,
    table: pd.DataFrame,
    figures: Sequence[tuple[str, Figure]],
    runs: Sequence[str],
) -> str:
    """A cohort report page: the tests table, figures, the per-vessel table and the runs."""
    return _COHORT.render(
        title=title,
        style=_STYLE,
        description=description,
        tests=table_html(tests),
        table=table_html(table, transpose=True),
        figures=[(caption, figure_png_base64(fig)) for caption, fig in figures],
        runs=list(runs),
    )
