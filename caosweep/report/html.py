"""``index.html`` of a report: one self-contained page (inline CSS, no scripts, no network)
linking every figure, its data file and the summary tables, with the file's provenance."""

from __future__ import annotations

import html
import json

import pandas as pd

from caosweep.report.tables import SUMMARY_COLUMNS, format_cell

_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1300px;
       color: #222; line-height: 1.4; padding: 0 1em; }
h1 { font-size: 1.5em; } h2 { border-bottom: 1px solid #ccc; margin-top: 1.6em; }
figure { margin: 1em 0 2em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.92em; color: #444; max-width: 1100px; }
table { border-collapse: collapse; font-size: 0.88em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 2px 7px; text-align: right; }
th { background: #f1f1f1; } td.l, th.l { text-align: left; }
.note { background: #fff7e0; border-left: 4px solid #e0a800; padding: 4px 10px; }
pre { background: #f6f6f6; padding: 8px; overflow-x: auto; font-size: 0.85em; }
dl { display: grid; grid-template-columns: max-content auto; gap: 2px 14px; }
dt { font-weight: 600; } dd { margin: 0; font-family: monospace; }
td.ns { color: #999; background: #f4f4f4; }
"""


def _e(text) -> str:
    return html.escape(str(text), quote=True)


#: Columns greyed in a summary row whose CAO - stage-1 difference is not significant.
GREYED_IF_NOT_SIGNIFICANT = ("wfe_cao_nm", "wfe_stage1_nm", "wfe_improvement",
                             "wfe_difference")


def html_table(df: pd.DataFrame, titles: dict | None = None) -> str:
    """``df`` as an HTML table (header tooltips from ``titles``); in a summary table the
    WFE cells of a row whose ``wfe_difference`` is "not significant" are greyed."""
    titles = titles or {}
    head = "".join(f'<th title="{_e(titles.get(c, ""))}">{_e(c)}</th>' for c in df.columns)
    body = []
    for _, row in df.iterrows():
        cells = []
        grey = row.get("wfe_difference", "") == "not significant"
        for c, v in row.items():
            cls = ' class="l"' if isinstance(v, str) else ""
            if grey and c in GREYED_IF_NOT_SIGNIFICANT:
                cls = ' class="ns"'
            cells.append(f"<td{cls}>{_e(format_cell(v))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _provenance(attrs: dict) -> str:
    keys = ("sweep_name", "created_utc", "git_commit", "git_dirty", "package_version",
            "schema_version", "host", "platform", "python", "root_seed", "fidelity",
            "spec_path", "spec_hash")
    items = [f"<dt>{_e(k)}</dt><dd>{_e(attrs[k])}</dd>" for k in keys if k in attrs]
    try:
        pk = json.loads(attrs.get("packages", "{}"))
        if pk:
            items.append("<dt>packages</dt><dd>" + _e(", ".join(f"{k} {v}" for k, v in
                                                             sorted(pk.items()))) + "</dd>")
    except (TypeError, json.JSONDecodeError):
        pass
    spec = attrs.get("spec_text", "")
    out = f"<dl>{''.join(items)}</dl>"
    if spec:
        out += f"<h3>Spec</h3><pre>{_e(spec)}</pre>"
    return out


def render_index(title: str, source: str, counts: pd.DataFrame, figures: list,
                 notes: list[str], summary: pd.DataFrame, failures: pd.DataFrame,
                 attrs: dict) -> str:
    """The report page.

    Parameters
    ----------
    title : str
        Page title (the sweep's name).
    source : str
        The results file (shown, not linked).
    counts : pandas.DataFrame
        Jobs per kind and status.
    figures : list of FigureOut
        Written figures, in order.
    notes : list of str
        What is missing or was skipped, one sentence each.
    summary : pandas.DataFrame
        The best-configuration table.
    failures : pandas.DataFrame
        Failed and diverged jobs (key, kind, status, message and parameters).
    attrs : dict
        Root attributes of the results file (provenance).

    Returns
    -------
    str
        The complete HTML document.
    """
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<title>cao-sweep report: {_e(title)}</title><style>{_CSS}</style></head><body>",
             f"<h1>cao-sweep report: sweep <code>{_e(title)}</code></h1>",
             f"<p>Results file <code>{_e(source)}</code>. Data: "
             f"<a href='summary.csv'>summary.csv</a>, <a href='summary.md'>summary.md</a>, "
             f"<a href='heatmaps.csv'>heatmaps.csv</a> (every scalar metric, one row per "
             f"grid cell); each figure's data is in the CSV file of the same name.</p>",
             "<h2>Jobs</h2>", html_table(counts)]
    if notes:
        parts.append("<h2>Notes</h2>")
        parts += [f"<p class='note'>{_e(n)}</p>" for n in notes]
    parts.append("<h2>Contents</h2><ul>")
    parts += [f"<li><a href='#{_e(f.name)}'>{_e(f.title)}</a></li>" for f in figures]
    parts.append("<li><a href='#summary'>Best configuration per (r0, magnitude)</a></li>"
                 "<li><a href='#provenance'>Provenance</a></li></ul>")
    parts.append("<h2>Figures</h2>")
    for f in figures:
        paper = f" (paper: Fig. &ldquo;{_e(f.paper)}&rdquo;)" if f.paper else ""
        data = f" Data: <a href='{_e(f.csv)}'>{_e(f.csv)}</a>." if f.csv else ""
        parts.append(f"<figure id='{_e(f.name)}'><h3>{_e(f.title)}{paper}</h3>"
                     f"<a href='{_e(f.png)}'><img src='{_e(f.png)}' alt='{_e(f.title)}'></a>"
                     f"<figcaption>{_e(f.caption)}{data}</figcaption></figure>")
    if not figures:
        parts.append("<p class='note'>No figure could be drawn yet (see the notes).</p>")
    parts.append("<h2 id='summary'>Best configuration per (r0, magnitude)</h2>")
    parts.append("<p>The CAO job of lowest WFE over every other axis; hover a column "
                 "heading for its meaning. Greyed WFE cells: the CAO and stage-1 WFE differ "
                 "by less than two combined standard errors (not significant).</p>")
    parts.append(html_table(summary, SUMMARY_COLUMNS))
    if len(failures):
        parts.append("<h2>Failed and diverged jobs</h2>")
        parts.append(html_table(failures))
    parts.append("<h2 id='provenance'>Provenance</h2>")
    parts.append(_provenance(attrs))
    parts.append("</body></html>\n")
    return "\n".join(parts)
