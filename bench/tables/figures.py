"""Figures 3 and 4 of a regeneration: loss curves and prediction trace of the `FIGURE_ROW` run."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from bench.tables.declarations import FIGURE_ROW, TABLES
from bench.tables.runbook import RunBook


def write_figures(book: RunBook, folder: Path, suffix: str) -> list[Path]:
    """Figures 3 and 4 of the Table 1 (h) run (seed 0) into `folder`; none if it failed."""
    from bench.figures import plot_loss_curve, plot_trace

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
