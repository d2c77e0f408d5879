"""Self-contained HTML reports (jinja2): figures embedded as base64 PNG, no external files,
scripts or network access.

:func:`run_html` / :func:`write_html` render a :class:`~elps.reports.content.RunReport`
with the content and order of its PDF (:mod:`elps.reports.pdf`): title, run summary,
warnings and notes, the numbered tables, the numbered figures with their captions, and the
configuration. :func:`cohort_html` renders a cohort's chart and tests
(:mod:`elps.reports.cohort`). Tables come from :mod:`elps.reports.tables`, set the way the
PDF sets them (rules above and below, numbers right-aligned, notes under the table).
"""

from __future__ import annotations

import base64
import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import jinja2
from markupsafe import Markup
from matplotlib.figure import Figure

from elps.reports.style import FONT_FAMILY, html_text
from elps.reports.tables import Table, is_numeric

if TYPE_CHECKING:
    from elps.reports.content import RunReport

PNG_DPI = 100
"""Resolution of the embedded figures (a report figure is then 669 px wide)."""

_STYLE = f"""
body {{ font-family: "{FONT_FAMILY}", Verdana, sans-serif; font-size: 14px; line-height: 1.4;
  max-width: 62em; margin: 2em auto; padding: 0 1em; color: #111; }}
h1 {{ font-size: 1.6em; margin-bottom: 0.1em; }}
p.subtitle {{ color: #444; margin-top: 0; border-bottom: 1px solid #111; padding-bottom: 0.5em; }}
h2 {{ font-size: 1.1em; margin: 1.6em 0 0.4em; }}
table {{ border-collapse: collapse; font-size: 0.85em; margin: 0.3em 0 0.2em;
  border-top: 1.5px solid #111; border-bottom: 1.5px solid #111; }}
caption {{ caption-side: top; text-align: left; padding-bottom: 0.4em; }}
th, td {{ padding: 0.15em 0.6em; text-align: left; vertical-align: top; white-space: nowrap; }}
td.wrap {{ white-space: normal; }}
div.table {{ overflow-x: auto; }}
thead tr:last-child th {{ border-bottom: 1px solid #111; }}
th.group {{ text-align: center; border-bottom: 0.5px solid #111; }}
th.group.empty {{ border-bottom: none; }}
.num {{ text-align: right; font-variant-numeric: tabular-nums; }}
tr.section th {{ padding-top: 0.5em; }}
tbody th {{ font-weight: normal; }}
table.pairs th {{ color: #333; white-space: nowrap; }}
tr.section th {{ font-weight: bold; }}
p.note {{ font-size: 0.8em; margin: 0.1em 0 1.2em; }}
.warning {{ color: #a40000; }}
figure {{ margin: 1.5em 0; }}
figure img {{ max-width: 100%; }}
figcaption, caption {{ font-size: 0.9em; }}
"""

_ENV = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)

_RUN = _ENV.from_string(
    """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{{ title }}</title>
<style>{{ style }}</style></head>
<body>
<h1>{{ title }}</h1>
{% if subtitle %}<p class="subtitle">{{ subtitle }}</p>{% endif %}
<h2>Run summary</h2>
{{ summary }}
<h2>Quality warnings</h2>
{% if warnings %}<ul>{% for w in warnings %}<li class="warning">{{ w }}</li>{% endfor %}</ul>
{% else %}<p>None.</p>{% endif %}
{% if notes %}<h2>Processing notes</h2>
<ul>{% for n in notes %}<li>{{ n }}</li>{% endfor %}</ul>{% endif %}
{% for table in tables %}{{ table }}
{% endfor %}
{% for remark in remarks %}<p>{{ remark }}</p>
{% endfor %}
{% for number, caption, png in figures %}<figure>
<img alt="Figure {{ number }}" src="data:image/png;base64,{{ png }}">
<figcaption><b>Figure {{ number }}.</b> {{ caption }}</figcaption></figure>
{% endfor %}
<h2>Configuration</h2>
{{ settings }}
</body></html>
"""
)

_COHORT = _ENV.from_string(
    """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{{ title }}</title>
<style>{{ style }}</style></head>
<body>
<h1>{{ title }}</h1>
<p class="subtitle">{{ description }}</p>
{% for table in tables[:1] %}{{ table }}
{% endfor %}
{% for number, caption, png in figures %}<figure>
<img alt="Figure {{ number }}" src="data:image/png;base64,{{ png }}">
<figcaption><b>Figure {{ number }}.</b> {{ caption }}</figcaption></figure>
{% endfor %}
{% for table in tables[1:] %}{{ table }}
{% endfor %}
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


def _cell(tag: str, text: str, numeric: bool, span: int = 1, cls: str = "") -> str:
    classes = " ".join(c for c in (cls, "num" if numeric else "") if c)
    attrs = (f' class="{classes}"' if classes else "") + (f' colspan="{span}"' if span > 1 else "")
    return f"<{tag}{attrs}>{html_text(text).replace(chr(10), '<br>')}</{tag}>"


def table_html(table: Table, number: int | None = None) -> Markup:
    """A :class:`~elps.reports.tables.Table` as HTML: the caption (``Table n.``) above,
    group and column headers, the rows (a one-cell row: a section heading) and the notes."""
    n = table.n_columns
    body = [r for r in table.rows if len(r) == n]
    numeric = [k > 0 and bool(body) and all(is_numeric(r[k]) for r in body) for k in range(n)]
    label = f"<b>Table {number}.</b> " if number is not None else ""
    out = [f'<div class="table"><table class="{"pairs" if table.header is None else "grid"}">']
    if table.caption or label:
        out.append(f"<caption>{label}{html_text(table.caption)}</caption>")
    head = []
    if table.groups:
        groups = "".join(
            _cell("th", text, False, span, "group" if text else "group empty")
            for text, span in table.groups
        )
        head.append(f"<tr>{groups}</tr>")
    if table.header is not None:
        labels = "".join(_cell("th", h, numeric[k]) for k, h in enumerate(table.header))
        head.append(f"<tr>{labels}</tr>")
    if head:
        out.append("<thead>" + "".join(head) + "</thead>")
    out.append("<tbody>")
    for row in table.rows:
        if len(row) == 1 and n > 1:
            out.append(f'<tr class="section">{_cell("th", row[0], False, n)}</tr>')
            continue
        cells = [
            _cell("th" if k == 0 else "td", c, numeric[k], cls="wrap" if k in table.wrap else "")
            for k, c in enumerate(row)
        ]
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table></div>")
    out += [f'<p class="note">{html_text(note)}</p>' for note in table.notes]
    return Markup("\n".join(out))


def _figures(figures: Sequence[tuple[str, Figure]]) -> list[tuple[int, Markup, str]]:
    return [
        (k, Markup(html_text(caption)), figure_png_base64(fig))
        for k, (caption, fig) in enumerate(figures, start=1)
    ]


def run_html(report: RunReport) -> str:
    """The run report as one self-contained HTML page."""
    return _RUN.render(
        title=report.title,
        subtitle=report.subtitle,
        style=Markup(_STYLE),
        summary=table_html(report.summary_table),
        warnings=[Markup(html_text(w)) for w in report.warnings],
        notes=[Markup(html_text(n)) for n in report.notes],
        remarks=report.remarks,
        tables=[table_html(t, k) for k, t in enumerate(report.tables, start=1)],
        figures=_figures([(f.caption, f.figure) for f in report.figures]),
        settings=table_html(report.settings),
    )


def write_html(report: RunReport, path: str | Path) -> Path:
    """Write :func:`run_html` to ``path`` (UTF-8)."""
    path = Path(path)
    path.write_text(run_html(report), encoding="utf-8")
    return path


def cohort_html(
    title: str,
    description: str,
    tables: Sequence[Table],
    figures: Sequence[tuple[str, Figure]],
    runs: Sequence[str],
) -> str:
    """A cohort report page: the first table, the figures, the other tables (numbered in
    that order, as in the PDF) and the runs."""
    return _COHORT.render(
        title=title,
        style=Markup(_STYLE),
        description=description,
        tables=[table_html(t, k) for k, t in enumerate(tables, start=1)],
        figures=_figures(figures),
        runs=list(runs),
    )
