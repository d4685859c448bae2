"""The charts of the results page: a Plotly figure for the page (hover, zoom) and a static PNG
of the same numbers through matplotlib (the fallback, and what a printout shows).

A table's chart has one column per row, in the table's order: the per-seed test R2 as
points, the mean with its 95% Student-t interval, and the paper's value marked beside it. A
collapsed row (`ReportRow.collapsed`: constant test predictions) gets no mean and no
interval: its seeds are drawn in grey and its tick says `collapsed`.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from bench.report.compare import mean_interval
from bench.report.runs import ReportTable

OURS, PAPER, SEEDS, COLLAPSED = "#1f5fa8", "#c0392b", "#7f9fc8", "#9e9e9e"


def _name(row) -> str:
    """A row as the page names it: its label, led by its key unless the label has it."""
    return row.label if row.label.startswith(f"({row.key})") else f"({row.key}) {row.label}"


def _figure():
    import plotly.graph_objects as go

    return go, go.Figure()


def _layout(fig, title: str, y_title: str, height: int = 420) -> None:
    fig.update_layout(title=title, height=height, margin=dict(l=60, r=20, t=50, b=60),
                      yaxis_title=y_title, template="plotly_white", hovermode="closest",
                      legend=dict(orientation="h", y=-0.2))  # fmt: skip


def _seed_points(report: ReportTable, collapsed: bool = False) -> dict[str, list]:
    """The per-seed points of the rows that measured something, or (`collapsed`) of the
    collapsed rows."""
    x, y, text = [], [], []
    for i, row in enumerate(report.rows):
        if row.collapsed != collapsed:
            continue
        count = max(len(row.seeds), 1)
        for j, seed in enumerate(row.seeds):
            if math.isfinite(seed.r2):
                x.append(i - 0.18 + 0.12 * j / count)
                y.append(seed.r2)
                mark = "<br>collapsed: constant predictions" if seed.collapsed else ""
                text.append(f"{_name(row)}<br>seed {seed.seed}: test R2 "
                            f"{seed.r2:.4f}{mark}<br>run {seed.shown_id[:8]}")  # fmt: skip
    return {"x": x, "y": y, "text": text}


def _ticks(report: ReportTable, newline: str) -> list[str]:
    return [f"({r.key})" + (f"{newline}collapsed" if r.collapsed else "") for r in report.rows]


def _means(report: ReportTable) -> dict[str, list]:
    x, y, up, down, text = [], [], [], [], []
    for i, row in enumerate(report.rows):
        if row.collapsed:  # a constant's R2: no mean to show as a result
            continue
        mean, low, high = mean_interval(row.r2s)
        if not math.isfinite(mean):
            mean, low, high = row.value("r2"), math.nan, math.nan
        if not math.isfinite(mean):
            continue
        x.append(i)
        y.append(mean)
        up.append(high - mean if math.isfinite(high) else 0.0)
        down.append(mean - low if math.isfinite(low) else 0.0)
        interval = f"[{low:.4f}, {high:.4f}]" if math.isfinite(low) else "(one seed)"
        text.append(f"{_name(row)}<br>mean test R2 {mean:.4f}<br>95% interval "
                    f"{interval}<br>seeds {len(row.r2s)}")  # fmt: skip
    return {"x": x, "y": y, "up": up, "down": down, "text": text}


def _paper(report: ReportTable) -> dict[str, list]:
    found = [(i, r.value("r2_paper"), r) for i, r in enumerate(report.rows)]
    found = [(i, v, r) for i, v, r in found if math.isfinite(v)]
    return {"x": [i + 0.22 for i, _, _ in found], "y": [v for _, v, _ in found],
            "text": [f"{_name(r)}<br>paper's R2 {v:.4f}" for _, v, r in found]}  # fmt: skip


def table_figure(report: ReportTable):
    """Plotly: per-seed points, mean with interval, the paper's value."""
    go, fig = _figure()
    seeds, means, paper = _seed_points(report), _means(report), _paper(report)
    hover = "%{text}<extra></extra>"
    fig.add_trace(go.Scatter(x=seeds["x"], y=seeds["y"], text=seeds["text"], mode="markers",
                             name="per seed", hovertemplate=hover,
                             marker=dict(color=SEEDS, size=8)))  # fmt: skip
    fig.add_trace(go.Scatter(x=means["x"], y=means["y"], text=means["text"], mode="markers",
                             name="mean, 95% interval", hovertemplate=hover,
                             marker=dict(color=OURS, size=12, symbol="diamond"),
                             error_y=dict(type="data", array=means["up"],
                                          arrayminus=means["down"], color=OURS)))  # fmt: skip
    if paper["x"]:
        fig.add_trace(go.Scatter(x=paper["x"], y=paper["y"], text=paper["text"],
                                 mode="markers", name="paper", hovertemplate=hover,
                                 marker=dict(color=PAPER, size=12, symbol="x")))  # fmt: skip
    collapsed = _seed_points(report, collapsed=True)
    if collapsed["x"]:
        fig.add_trace(go.Scatter(x=collapsed["x"], y=collapsed["y"], text=collapsed["text"],
                                 mode="markers", name="collapsed (constant predictions)",
                                 hovertemplate=hover,
                                 marker=dict(color=COLLAPSED, size=8)))  # fmt: skip
    ticks = list(range(len(report.rows)))
    fig.update_xaxes(tickvals=ticks, ticktext=_ticks(report, "<br>"))
    _layout(fig, f"{report.title}: test R2 per row", "test R2")
    return fig


def table_png(report: ReportTable, path: Path) -> Path:
    plt = _pyplot()
    seeds, means, paper = _seed_points(report), _means(report), _paper(report)
    fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(report.rows) + 2), 4))
    ax.scatter(seeds["x"], seeds["y"], color=SEEDS, s=18, label="per seed")
    ax.errorbar(means["x"], means["y"], yerr=[means["down"], means["up"]], fmt="D",
                color=OURS, label="mean, 95% interval", capsize=3)  # fmt: skip
    if paper["x"]:
        ax.scatter(paper["x"], paper["y"], color=PAPER, marker="x", s=40, label="paper")
    collapsed = _seed_points(report, collapsed=True)
    if collapsed["x"]:
        ax.scatter(collapsed["x"], collapsed["y"], color=COLLAPSED, s=18,
                   label="collapsed (constant predictions)")  # fmt: skip
    ax.set_xticks(range(len(report.rows)), _ticks(report, "\n"),
                  rotation=90 if len(report.rows) > 10 else 0)  # fmt: skip
    ax.set_ylabel("test R2")
    ax.set_title(f"{report.title}: test R2 per row")
    ax.legend(fontsize=8)
    return _save(fig, path)


def heatmap_frame(report: ReportTable, collapsed: bool = False) -> pd.DataFrame:
    """The hold-out table as model x held-out condition (mean test R2; a collapsed row's
    cell is empty). `collapsed`: 1.0 where the row collapsed, else 0.0, instead."""
    cells = []
    for row in report.rows:
        model = row.row.model if row.row else row.key.split("-")[0]
        split = (row.row.split if row.row else "") or row.key
        held = split.removeprefix("condition:").replace("=", " ")
        r2 = float("nan") if row.collapsed else row.value("r2")
        cells.append((model, held, float(row.collapsed) if collapsed else r2))
    frame = pd.DataFrame(cells, columns=["model", "held out", "r2"])
    return frame.pivot_table(index="model", columns="held out", values="r2", sort=False,
                             dropna=False)  # fmt: skip


def _heatmap_text(report: ReportTable, digits: int) -> list[list[str]]:
    """Each cell's text: its R2, `collapsed`, or nothing."""
    grid, marks = heatmap_frame(report), heatmap_frame(report, collapsed=True)
    return [["collapsed" if m == 1 else ("" if math.isnan(v) else f"{v:.{digits}f}")
             for v, m in zip(line, flags)]
            for line, flags in zip(grid.to_numpy(), marks.reindex_like(grid).to_numpy())]  # fmt: skip


def heatmap_figure(report: ReportTable):
    go, fig = _figure()
    grid = heatmap_frame(report)
    text = _heatmap_text(report, 3)
    fig.add_trace(go.Heatmap(z=grid.to_numpy(), x=list(grid.columns), y=list(grid.index),
                             text=text, texttemplate="%{text}", colorscale="RdBu", zmid=0,
                             colorbar=dict(title="R2"),
                             hovertemplate="%{y}, %{x} held out<br>test R2 %{z:.4f}"
                             "<extra></extra>"))  # fmt: skip
    _layout(fig, f"{report.title}: test R2, model x held-out condition", "model")
    return fig


def heatmap_png(report: ReportTable, path: Path) -> Path:
    plt = _pyplot()
    grid = heatmap_frame(report)
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(grid.columns) + 2), 3.5))
    image = ax.imshow(grid.to_numpy(), cmap="RdBu", vmin=-1, vmax=1, aspect="auto")
    ax.set_xticks(range(len(grid.columns)), list(grid.columns), rotation=30, ha="right")
    ax.set_yticks(range(len(grid.index)), list(grid.index))
    for i, line in enumerate(_heatmap_text(report, 2)):
        for j, text in enumerate(line):
            ax.text(j, i, text, ha="center", va="center", fontsize=8)
    fig.colorbar(image, ax=ax, label="test R2")
    ax.set_title(f"{report.title}: test R2")
    return _save(fig, path)


def budget_figure(curves: dict[str, list[tuple[int, pd.DataFrame]]], title: str):
    """Validation R2 against epoch (left) and cumulative training seconds (right): one
    colour per row, one line per seed."""
    import plotly.graph_objects as go
    from plotly.colors import qualitative
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=1, cols=2, subplot_titles=("by epoch", "by training time (s)"))
    for index, (label, runs) in enumerate(curves.items()):
        colour = qualitative.Plotly[index % len(qualitative.Plotly)]
        for number, (seed, frame) in enumerate(runs):
            for col, x in ((1, "epoch"), (2, "seconds")):
                fig.add_trace(go.Scatter(
                    x=frame[x], y=frame["val_r2"], mode="lines+markers", name=label,
                    legendgroup=label, showlegend=(number == 0 and col == 1),
                    line=dict(color=colour), marker=dict(size=4),
                    hovertemplate=f"{label}<br>seed {seed}<br>{x} %{{x:.4g}}<br>val R2 "
                    "%{y:.4f}<extra></extra>"), row=1, col=col)  # fmt: skip
    _layout(fig, title, "validation R2", height=480)
    fig.update_layout(legend=dict(orientation="v", x=1.02, y=1))
    return fig


def budget_png(curves: dict[str, list[tuple[int, pd.DataFrame]]], title: str, path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for index, (label, runs) in enumerate(curves.items()):
        for number, (_, frame) in enumerate(runs):
            for ax, x in zip(axes, ("epoch", "seconds")):
                ax.plot(frame[x], frame["val_r2"], color=colours[index % len(colours)],
                        marker=".", label=label if number == 0 and x == "epoch" else None)  # fmt: skip
    axes[0].set_xlabel("epoch")
    axes[1].set_xlabel("training time (s)")
    axes[0].set_ylabel("validation R2")
    axes[0].set_ylim(-0.5, 1.0)
    fig.suptitle(title)
    fig.legend(fontsize=7, loc="center right")
    fig.subplots_adjust(right=0.78)
    return _save(fig, path)


def bars_figure(title: str, y_title: str, labels: list[str], series: dict[str, list[float]]):
    """Grouped bars: one group per label, one bar per series (e.g. ours and the paper's)."""
    go, fig = _figure()
    for name, values in series.items():
        fig.add_trace(go.Bar(x=labels, y=values, name=name,
                             hovertemplate=f"%{{x}}<br>{name}: %{{y:.4g}}<extra></extra>"))  # fmt: skip
    fig.update_layout(barmode="group")
    _layout(fig, title, y_title)
    return fig


def bars_png(title: str, y_title: str, labels: list[str], series: dict[str, list[float]],
             path: Path, log: bool = False) -> Path:  # fmt: skip
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(labels) + 2), 4))
    width = 0.8 / max(len(series), 1)
    for k, (name, values) in enumerate(series.items()):
        ax.bar([i + k * width for i in range(len(labels))], values, width, label=name)
    ax.set_xticks([i + width * (len(series) - 1) / 2 for i in range(len(labels))], labels,
                  rotation=30, ha="right")  # fmt: skip
    if log:
        ax.set_yscale("log")
    ax.set_ylabel(y_title)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    _pyplot().close(fig)
    return path
