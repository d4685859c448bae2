"""The HTML of the results page: a header (provenance, the tables' check status), then one
section per table (chart, narrow table, the sentences, the comparisons), the budget curves
and the studies. Everything it loads lies in its own folder: `plotly.min.js` (one copy for
every chart) and `png/` (the static fallback of each chart). No CDN, no server."""

from __future__ import annotations

import html
import math
from dataclasses import dataclass, field

from bench.report.compare import Pair, mean_interval
from bench.report.provenance import check_summary
from bench.report.runs import ReportRow, ReportTable

PLOTLY_JS = "plotly.min.js"

STYLE = """
body{font-family:system-ui,sans-serif;margin:0 auto;max-width:1100px;padding:0 1em;color:#222}
header{border-bottom:2px solid #1f5fa8;margin-bottom:1em}
dl.facts{display:grid;grid-template-columns:max-content 1fr;gap:.2em 1em;font-size:.9em}
dl.facts dt{font-weight:600}
table{border-collapse:collapse;font-size:.85em;margin:.6em 0}
th,td{border:1px solid #ccc;padding:.2em .5em;text-align:left;vertical-align:top}
th{background:#eef2f8}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.stale{color:#b03a2e;font-weight:600}.current{color:#1e7d32}
section{border-bottom:1px solid #ddd;padding-bottom:1em}
.summary{background:#f6f8fb;border-left:4px solid #1f5fa8;padding:.4em .8em}
nav a{margin-right:.8em}.fallback{font-size:.8em}
"""


@dataclass
class Section:
    """One section of the page: its id, heading, chart (Plotly HTML and PNG), body."""

    id: str
    heading: str
    chart: str = ""  # the Plotly div and its script
    png: str = ""  # path of the static image, relative to the page
    body: list[str] = field(default_factory=list)


def esc(text: object) -> str:
    return html.escape(str(text), quote=True)


def number(value: float, digits: int = 3) -> str:
    return "—" if not math.isfinite(value) else f"{value:.{digits}f}"


def link(text: str, href: str | None) -> str:
    return esc(text) if not href else f'<a href="{esc(href)}">{esc(text)}</a>'


def html_table(header: list[str], rows: list[list[str]], css: str = "") -> str:
    """A table whose cells are HTML already (escape text with `esc` first)."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(rows_cell(c) for c in row) + "</tr>" for row in rows)
    return f'<table class="{css}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def rows_cell(cell: str) -> str:
    numeric = cell[:1] in "+-0123456789" and cell[:2] != "- "
    return f'<td class="num">{cell}</td>' if numeric else f"<td>{cell}</td>"


def _check_cell(text: str) -> str:
    state = text.split(" ", 1)[0]
    css = state if state in ("current", "stale") else ""
    return f'<span class="{css}" title="{esc(text)}">{esc(text)}</span>'


def _seed_cell(row: ReportRow, links) -> str:
    parts = []
    for seed in row.seeds:
        shown = number(seed.r2) if math.isfinite(seed.r2) else "not in store"
        parts.append(f"s{seed.seed} " + link(shown, links(seed)))
    return ", ".join(parts) or "—"


def narrow_table(report: ReportTable, links) -> str:
    """Row, method, mean R2 ± std, its 95% interval, the paper's, per seed (each linked to
    its run), how training stopped, the `--check` status."""
    lines = []
    for row in report.rows:
        _, low, high = mean_interval(row.r2s)
        interval = f"[{number(low)}, {number(high)}]" if math.isfinite(low) else "—"
        std = row.value("r2_std")
        mean = number(row.value("r2")) + (f" ± {number(std)}" if math.isfinite(std) else "")
        lines.append([f"({esc(row.key)})", esc(row.label), mean, interval,
                      number(row.value("r2_paper")), _seed_cell(row, links),
                      esc(row.record.get("training", "")), _check_cell(row.check)])  # fmt: skip
    header = ["Row", "Method", "test R2", "95% interval (seeds)", "R2 paper",
              "per seed (linked to its run)", "training", "--check"]  # fmt: skip
    return html_table(header, lines, "narrow")


def _verdict(c) -> str:
    """Separated only where both intervals exclude 0; else which one covers it."""
    if c.separated:
        return "separated"
    if c.units < 2:
        return "not separated (one unit: no t-interval)"
    covering = [name for name, apart in (("t", c.t_separated), ("bootstrap",
                c.bootstrap_separated)) if not apart]  # fmt: skip
    if len(covering) == 2:
        return "not separated (t and bootstrap intervals cover 0)"
    return f"not separated ({covering[0]} interval covers 0)"


def pairs_table(found: list[Pair]) -> str:
    """One line per pair: the mean R2 difference over units, the Student-t interval over
    units, the cluster bootstrap's interval, P(A>B) with its exact interval, the verdict
    (both intervals must exclude 0), the seed-by-seed order and what it all rests on."""
    lines = []
    for p in found:
        c = p.comparison
        cells = ([f"{c.difference:+.3f}",
                  f"[{c.t_low:+.3f}, {c.t_high:+.3f}]" if c.units > 1 else "— (1 unit)",
                  f"[{c.low:+.3f}, {c.high:+.3f}]",
                  f"{c.p_better:.2f} [{c.p_low:.2f}, {c.p_high:.2f}]", esc(_verdict(c))]
                 if c else [esc(p.why_none), "—", "—", "—", "—"])  # fmt: skip
        rests = (f"{c.units} unit(s) (seeds; {c.splits} distinct split(s)), ≥ {c.windows} "
                 f"test windows in ≥ {c.conditions} conditions per unit, {c.replicates} "
                 "replicates") if c else "—"  # fmt: skip
        lines.append([f"({esc(p.upper.key)}) − ({esc(p.lower.key)})",
                      "neighbours" if p.neighbours else "against the top row", *cells,
                      f"{p.holds} of {p.common} seeds", esc(rests)])  # fmt: skip
    header = ["pair", "kind", "R2 difference (mean over units)", "95% t-interval (units)",
              "95% bootstrap (units, then conditions)", "P(A>B) [95% exact]", "verdict",
              "order held", "rests on"]  # fmt: skip
    return html_table(header, lines, "pairs")


def header(profile: str, facts: list[tuple[str, str]], tables: list[ReportTable],
           sections: list[Section]) -> str:  # fmt: skip
    items = "".join(f"<dt>{esc(k)}</dt><dd>{esc(v)}</dd>" for k, v in facts)
    checks = html_table(["table", "file", "--check"],
                        [[esc(t.title), esc(t.stem + ".csv"), esc(check_summary(t))]
                         for t in tables], "checks")  # fmt: skip
    nav = "".join(f'<a href="#{esc(s.id)}">{esc(s.heading.split(":")[0])}</a>' for s in sections)
    return (f"<header><h1>visforce-bench: the results at a glance ({esc(profile)} profile)"
            f"</h1><dl class=\"facts\">{items}</dl><h3>Are the committed tables current?</h3>"
            f"{checks}<nav>{nav}</nav></header>")  # fmt: skip


def render_section(section: Section) -> str:
    parts = [f'<section id="{esc(section.id)}" class="report-section">',
             f"<h2>{esc(section.heading)}</h2>"]  # fmt: skip
    if section.chart:
        parts.append(f'<div class="chart">{section.chart}</div>')
    if section.png:
        parts.append(f'<noscript><img src="{esc(section.png)}" alt="{esc(section.heading)}">'
                     f'</noscript><p class="fallback">Static image: '
                     f'<a href="{esc(section.png)}">{esc(section.png)}</a></p>')  # fmt: skip
    parts += section.body
    parts.append("</section>")
    return "\n".join(parts)


def document(title: str, top: str, sections: list[Section]) -> str:
    body = "\n".join(render_section(s) for s in sections)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{esc(title)}</title><style>{STYLE}</style>"
            f'<script src="{PLOTLY_JS}"></script></head>\n<body>\n{top}\n{body}\n</body></html>\n')  # fmt: skip


def markdown_tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """The pipe tables of a Markdown file: (header, rows) each, cells as plain text."""
    found, block = [], []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            block.append([c.strip() for c in line.strip().strip("|").split("|")])
            continue
        if len(block) >= 2 and set("".join(block[1])) <= set("-: "):
            found.append((block[0], block[2:]))
        block = []
    return found
