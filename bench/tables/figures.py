"""Figures of a regeneration: Figures 3 and 4 (loss curves and prediction trace of the
`FIGURE_ROW` run) and the budget view (validation R2 by training time, every Table 1 row)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from bench.tables.declarations import FIGURE_ROW, TABLES
from bench.tables.runbook import RunBook


def write_figures(book: RunBook, folder: Path, suffix: str) -> list[Path]:
    """Figures 3 and 4 of the Table 1 (h) run (seed 0) into `folder`; none if it failed."""
    from bench.lifecycle.figures import plot_loss_curve, plot_trace

    number, key = FIGURE_ROW
    attempt = book.attempt(TABLES[number].row(key), 0)
    if attempt.run is None:
        print(f"figures 3 and 4 skipped: Table 1 (h) has no FINISHED run ({attempt.error})")
        return []
    run_id = attempt.run.info.run_id
    losses = {
        name: {m.step: m.value for m in book.client.get_metric_history(run_id, name)}
        for name in ("train_loss", "val_loss")
    }
    history = pd.DataFrame(losses).rename_axis("epoch").reset_index().sort_values("epoch")
    scale = f"{book.profile.name} profile"
    return [
        plot_loss_curve(
            history,
            folder / f"figure3{suffix}.png",
            title=f"Figure 3: MSE loss, TDL simplified ({scale}, run {run_id[:8]})",
        ),
        plot_trace(
            book.trace(run_id),
            folder / f"figure4{suffix}.png",
            n=100,
            title=f"Figure 4: predicted vs true force ({scale}, run {run_id[:8]})",
        ),
    ]


def write_budget_figure(book: RunBook, folder: Path, suffix: str) -> Path | None:
    """`figure_budget{suffix}.png`: validation R2 against cumulative training seconds of
    every Table 1 row's seed-0 run, from its logged per-epoch metrics."""
    from bench.lifecycle.figures import plot_budget

    curves = {}
    for row in TABLES["1"].rows:
        attempt = book.attempt(row, 0)
        if attempt.run is None:
            continue
        run_id = attempt.run.info.run_id
        r2 = {m.step: m.value for m in book.client.get_metric_history(run_id, "val_r2")}
        seconds = {m.step: m.value for m in book.client.get_metric_history(run_id, "epoch_seconds")}
        steps = sorted(set(r2) & set(seconds))
        if steps:
            curves[row.label] = pd.DataFrame(
                {
                    "seconds": pd.Series([seconds[s] for s in steps]).cumsum(),
                    "val_r2": [r2[s] for s in steps],
                }  # fmt: skip
            )
    if not curves:
        return None
    title = f"Validation R2 by training time ({book.profile.name} profile, seed 0)"
    return plot_budget(curves, folder / f"figure_budget{suffix}.png", title=title)
