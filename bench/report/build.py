"""`bench report`: the results page of a profile, built from its committed tables and their
tracked runs (docs/architecture.md, "The results page").

`build_report` reads `results/<profile>/table*.csv`, finds each named run in the tracking
store, computes the comparisons (`bench.report.compare`), draws every chart twice (Plotly for
the page, matplotlib for the PNG fallback) and writes `index.html`, `plotly.min.js` and
`png/` into the output folder.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import bench.report.charts as charts
from bench.recipe.diagnostics import COLLAPSE_SPREAD
from bench.report.compare import named, pairs, sentences
from bench.report.page import (
    PLOTLY_JS,
    Section,
    document,
    esc,
    header,
    html_table,
    markdown_tables,
    narrow_table,
    pairs_table,
)
from bench.report.provenance import Checker, apply_checks, check_table, facts
from bench.report.runs import MlflowSource, ReportTable, SeedRun, Source, read_tables

#: The studies shown when their Markdown is present (`bench study`, `bench perf train`):
#: file stem -> section id (the budget study's is not `budget`, the budget curves' section).
STUDIES = {"fidelity": "fidelity", "budget": "budget-study", "precision": "precision",
           "cost": "cost"}  # fmt: skip
#: An MLflow run id as a study's Markdown writes it.
RUN_ID = re.compile(r"\b[0-9a-f]{32}\b")


def _chart_html(fig, div_id: str) -> str:
    return fig.to_html(full_html=False, include_plotlyjs=False, div_id=div_id,
                       config={"displaylogo": False, "responsive": True})  # fmt: skip


def run_links(out: Path, folder: Path, tracking_ui: str | None) -> Callable[[SeedRun], str | None]:
    """Where a seed's run is linked: its page in the MLflow UI at `tracking_ui`, else its
    exported run.json (`bench runs export`), relative to the page; None without either."""

    def link(seed: SeedRun) -> str | None:
        if tracking_ui and seed.stored is not None:
            base = tracking_ui.rstrip("/")
            return f"{base}/#/experiments/{seed.stored.experiment_id}/runs/{seed.stored.run_id}"
        exported = folder / "runs" / seed.shown_id / "run.json"
        if not exported.is_file():
            return None
        return Path(os.path.relpath(exported.resolve(), out.resolve())).as_posix()

    return link


def table_section(report: ReportTable, out: Path, links) -> Section:
    caption = report.table.caption if report.table is not None else ""
    section = Section(report.stem, f"{report.title}: {caption}" if caption else report.title)
    png = Path("png") / f"{report.stem}.png"
    if report.number == "holdout":
        fig = charts.heatmap_figure(report)
        charts.heatmap_png(report, out / png)
    else:
        fig = charts.table_figure(report)
        charts.table_png(report, out / png)
    section.chart, section.png = _chart_html(fig, f"chart-{report.stem}"), png.as_posix()
    measured = report.measured()  # a collapsed row is ranked and compared with no other
    found = pairs(measured)
    section.body.append(narrow_table(marked(report), links))
    section.body += collapsed_note(report)
    summary = " ".join(esc(s) for s in sentences(measured, found))
    section.body.append(f'<div class="summary"><p>{summary}</p></div>')
    if found:
        section.body += ["<h3>Comparisons: test R2 difference over units (a seed with its "
                         "own split): Student-t interval, paired bootstrap (units, then "
                         "recording conditions), P(A&gt;B)</h3>", pairs_table(found)]  # fmt: skip
    return section


def marked(report: ReportTable) -> ReportTable:
    """`report` as its narrow table shows it: a collapsed row's label says so
    (`ReportRow.collapse_text`) and its mean R2 is left blank, being a constant's."""
    rows = [replace(r, label=f"{r.label} [{r.collapse_text}]",
                    record={**r.record, "r2": "", "r2_std": ""}) if r.collapsed else r
            for r in report.rows]  # fmt: skip
    return replace(report, rows=rows)


def collapsed_note(report: ReportTable) -> list[str]:
    """A paragraph naming the collapsed rows and what that means (none without any)."""
    rows = [r for r in report.rows if r.collapsed]
    if not rows:
        return []
    names = "; ".join(f"{named(r)}, {r.collapse_text}" for r in rows)
    its, row = ("Its", "the row is") if len(rows) == 1 else ("Their", "the rows are")
    return [f'<p class="stale">Collapsed (test predictions constant: their spread, '
            f"std(predictions) / std(targets), below {COLLAPSE_SPREAD:g}): {esc(names)}. {its} "
            f"R2 is a constant's, not a measurement: no mean is shown, and {row} left out of "
            "the comparisons and the sentences.</p>"]  # fmt: skip


def budget_section(report: ReportTable, source: Source, out: Path) -> Section | None:
    """Validation R2 against epoch and against training time, every row, every seed."""
    curves = {}
    for row in report.rows:
        runs = [(s.seed, source.history(s.stored)) for s in row.seeds if s.stored is not None]
        runs = [(seed, frame) for seed, frame in runs if frame is not None]
        if runs:
            curves[f"({row.key}) {row.label}"] = runs
    if not curves:
        return None
    title = f"Budget curves ({report.title}): validation R2 by epoch and by training time"
    section = Section("budget", title, png="png/budget.png")
    section.chart = _chart_html(charts.budget_figure(curves, title), "chart-budget")
    charts.budget_png(curves, title, out / section.png)
    section.body.append('<div class="summary"><p>One colour per row, one line per seed; the '
                        "right panel shows what each epoch cost on this profile's CPU.</p></div>")  # fmt: skip
    return section


def latency_section(report: ReportTable, out: Path) -> Section | None:
    """Inference milliseconds per sample (batch 32 and 1) beside the paper's."""
    rows = [r for r in report.rows if math.isfinite(r.value("infer_s"))]
    if not rows:
        return None
    labels = [f"({r.key})" for r in rows]
    series = {"ours, batch 32": [r.value("infer_s") * 1e3 for r in rows],
              "ours, batch 1": [r.value("infer_s_b1") * 1e3 for r in rows],
              "paper": [r.value("infer_s_paper") * 1e3 for r in rows]}  # fmt: skip
    title = f"Latency ({report.title}): inference ms per sample"
    section = Section("latency", title, png="png/latency.png")
    fig = charts.bars_figure(title, "ms per sample", labels, series)
    fig.update_yaxes(type="log")
    section.chart = _chart_html(fig, "chart-latency")
    charts.bars_png(title, "ms per sample", labels, series, out / section.png, log=True)
    lines = [[f"({esc(r.key)})", esc(r.label), *(f"{v[i]:.3f}" for v in series.values())]
             for i, r in enumerate(rows)]  # fmt: skip
    section.body.append(html_table(["Row", "Method", *series], lines, "narrow"))
    return section


def _leading_number(cell: str) -> float:
    try:
        return float(cell.replace("*", "").split()[0])
    except (ValueError, IndexError):
        return math.nan


def study_section(name: str, path: Path, out: Path, source: Source | None = None) -> Section | None:
    """A study's Markdown (fidelity, precision, cost): its tables, its bold findings, and
    a bar chart of its first table (the R2 columns, else the first two numeric ones).

    With `source`, the MLflow run ids the study names are looked up there; a study that names
    runs the store lacks (an older computation's, or runs never exported) says so first, in
    the page's stale style: its numbers are the Markdown's, not traceable from this page."""
    text = path.read_text(encoding="utf-8")
    tables = markdown_tables(text)
    if not tables:
        return None
    title = next((ln[2:] for ln in text.splitlines() if ln.startswith("# ")), name)
    section = Section(name, title.strip())
    named = sorted(set(RUN_ID.findall(text)))
    missing = [] if source is None else [run for run in named if source.find(run) is None]
    if missing:
        section.body.append(
            f'<p class="stale">{len(missing)} of the {len(named)} runs that '
            f"<code>{esc(path.name)}</code> names are not in the tracking store this page was "
            "built from (an older computation's, or never exported): its numbers are as the "
            "file recorded them, and no run on this page backs them.</p>"
        )
    head, rows = tables[0]
    numeric = [i for i in range(1, len(head))
               if rows and all(math.isfinite(_leading_number(r[i])) for r in rows)]  # fmt: skip
    chosen = [i for i in numeric if "R2" in head[i]] or numeric[:2]
    if chosen:
        labels = [r[0] for r in rows]
        series = {head[i]: [_leading_number(r[i]) for r in rows] for i in chosen}
        section.png = f"png/{name}.png"
        section.chart = _chart_html(charts.bars_figure(title, "", labels, series), f"chart-{name}")
        charts.bars_png(title, "", labels, series, out / section.png)
    found = [ln.strip("- ") for ln in text.splitlines() if "**" in ln and not ln.startswith("|")]
    if found:
        section.body.append(f'<div class="summary"><p>{esc(" ".join(found))}</p></div>')
    section.body += [html_table(h, [[esc(c) for c in r] for r in body], "study")
                     for h, body in tables]  # fmt: skip
    section.body.append(f"<p>From <code>{esc(path.name)}</code>.</p>")
    return section


def build_report(
    profile: str,
    *,
    results: Path = Path("results"),
    out: Path | None = None,
    tracking_ui: str | None = None,
    source: Source | None = None,
    checker: Checker | None | str = "tables",
    experiment: str | None = None,
) -> Path:
    """Write the results page of `profile`; returns its index.html. `checker`: "tables"
    (the tables' own `--check`), None (not checked) or a callable (tests)."""
    folder = Path(results) / profile
    out = Path(out) if out is not None else folder / "report"
    if source is None:
        from bench.store.tracking import experiment_name

        source = MlflowSource(experiment_name(profile, experiment))
    tables = read_tables(folder, source)
    if not tables:
        raise ValueError(f"--profile: no table CSV in {folder} (run `bench table` first)")
    apply_checks(tables, check_table(Path(results), profile) if checker == "tables" else checker)
    out.mkdir(parents=True, exist_ok=True)
    links = run_links(out, folder, tracking_ui)
    sections = [table_section(t, out, links) for t in tables]
    first = next((t for t in tables if t.number == "1" and t.split == "random"), None)
    if first is not None:
        sections += [s for s in (budget_section(first, source, out), latency_section(first, out))
                     if s is not None]  # fmt: skip
    for name, section_id in STUDIES.items():
        if (folder / f"{name}.md").is_file():
            section = study_section(section_id, folder / f"{name}.md", out, source)
            sections += [section] if section is not None else []
    return _write(out, profile, tables, sections)


def _write(out: Path, profile: str, tables: list[ReportTable], sections: list[Section]) -> Path:
    from plotly.offline import get_plotlyjs

    from bench.lifecycle.host import cpu_model
    from bench.store.tracking import git_commit

    (out / PLOTLY_JS).write_text(get_plotlyjs(), encoding="utf-8")
    top = header(profile, facts(tables, profile, git_commit(), cpu_model()), tables, sections)
    page = out / "index.html"
    page.write_text(document(f"visforce-bench results ({profile})", top, sections), "utf-8")
    # An earlier page's image of a section this page no longer has (a study renamed or gone).
    shown = {(out / s.png).resolve() for s in sections if s.png}
    for old in sorted((out / "png").glob("*.png")):
        if old.is_file() and not old.is_symlink() and old.resolve() not in shown:
            old.unlink()
    return page
