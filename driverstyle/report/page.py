"""The report's page: HTML rendered from the report.json dict, and nothing else.

Every value on the page is a value of that dict, formatted by :func:`fmt` (floats with three
decimals, integers as they are), so the page and report.json cannot disagree.
"""

from __future__ import annotations

import html
import math

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;padding:0 1em;color:#222}
h1{margin-bottom:.2em} h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:.9em}
th,td{border:1px solid #ddd;padding:.25em .6em;white-space:nowrap} th{background:#f3f3f3;text-align:left;white-space:normal;vertical-align:bottom}
.wrap{overflow-x:auto;max-width:100%}
td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{margin:1em 0} img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.9em;color:#555} nav a{margin-right:1em} .note{color:#444} .warning{color:#8a3b00;font-weight:600}
"""


def fmt(value) -> str:
    """Text of one value on the page: ``—`` for None/NaN, floats with three decimals."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _block(block: dict) -> str:
    esc = html.escape
    if block["type"] == "text":
        return f'<p class="note">{esc(block["text"])}</p>'
    if block["type"] == "warning":
        return f'<p class="warning">Warning: {esc(block["text"])}</p>'
    if block["type"] == "figure":
        return (f'<figure><img src="{esc(block["file"])}" alt="{esc(block["caption"])}">'
                f'<figcaption>{esc(block["caption"])}</figcaption></figure>')
    head = "".join(f"<th>{esc(c)}</th>" for c in block["columns"])
    body = "".join(
        "<tr>" + "".join(f'<td{" class=num" if _is_number(v) else ""}>{esc(fmt(v))}</td>' for v in row) + "</tr>"
        for row in block["rows"]
    )
    return f"<h3>{esc(block['title'])}</h3><div class=wrap><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>"


def render_html(report: dict) -> str:
    """The page of ``report`` (the report.json dict); every value goes through :func:`fmt`."""
    esc = html.escape
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{esc(report['title'])}</title><style>{_CSS}</style></head><body>",
             f"<h1>{esc(report['title'])}</h1>",
             "<nav>" + "".join(f'<a href="#{esc(s["id"])}">{esc(s["title"])}</a>' for s in report["sections"]) + "</nav>"]
    for section in report["sections"]:
        parts.append(f'<section id="{esc(section["id"])}"><h2>{esc(section["title"])}</h2>')
        parts.extend(_block(block) for block in section["blocks"])
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts)
