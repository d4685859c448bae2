"""The paper's two figures, drawn from one run's records.

- Figure 3 (paper Sec. 4.3): the MSE loss on the training and validation folds per epoch.
- Figure 4 (paper Sec. 4.8): predicted and true normalised force over 100 consecutive test
  frames.

The functions are pure (data in, PNG file out) and use matplotlib's object API with the Agg
canvas, never `pyplot`, so they hold no global figure state and are safe to call from the
harness for every run as well as from `bench.tables`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

_HISTORY_COLUMNS = ("epoch", "train_loss", "val_loss")
_TRACE_COLUMNS = ("condition", "frame", "y_true", "y_pred")


def _require_columns(frame: pd.DataFrame, columns: tuple[str, ...], argument: str) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ValueError(
            f"{argument}: expected columns {list(columns)}, missing {missing} "
            f"(got {list(frame.columns)})"
        )


def _save(figure: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    figure.savefig(path, format="png", dpi=120)
    return path


def plot_loss_curve(history: pd.DataFrame, path: str | Path, *, title: str) -> Path:
    """Figure 3: MSE loss on the training and validation folds versus the epoch.

    `history` has one row per epoch with columns epoch, train_loss, val_loss (as the harness
    logs them, step = epoch). Returns the path of the PNG written.
    """
    _require_columns(history, _HISTORY_COLUMNS, "history")
    history = history.sort_values("epoch")
    figure = Figure(figsize=(7.0, 4.0), layout="constrained")
    axes = figure.add_subplot()
    axes.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes.plot(history["epoch"], history["train_loss"], marker="o", markersize=3, label="train")
    axes.plot(history["epoch"], history["val_loss"], marker="o", markersize=3, label="validation")
    axes.set_xlabel("epoch")
    axes.set_ylabel("MSE loss")
    axes.set_title(title, fontsize="medium")
    axes.grid(alpha=0.3)
    axes.legend()
    return _save(figure, path)


def select_trace(predictions: pd.DataFrame, n: int = 100) -> pd.DataFrame:
    """The `n` consecutive test samples of one condition whose ground truth varies most.

    The test samples are sorted by (condition, frame); among every window of `n` consecutive
    samples inside one condition, the one with the largest variance of `y_true` is returned
    (so the trace shows contact, not a flat line at rest). The earliest such window wins a
    tie. If no condition has `n` test samples, the window is as long as the largest condition.
    The result keeps the input's columns, sorted, with a fresh 0-based index.
    """
    if n < 1:
        raise ValueError(f"n: expected a positive number of frames, got {n}")
    _require_columns(predictions, _TRACE_COLUMNS, "predictions")
    if predictions.empty:
        raise ValueError("predictions: expected at least one test sample, got none")
    ordered = predictions.sort_values(["condition", "frame"], kind="stable").reset_index(drop=True)
    sizes = ordered.groupby("condition", sort=False).size()
    length = min(n, int(sizes.max()))

    best_start, best_variance = 0, -np.inf
    for _, group in ordered.groupby("condition", sort=False):
        if len(group) < length:
            continue
        y = group["y_true"].to_numpy(dtype=np.float64)
        # Population variance of every window of `length`, from running sums.
        sums = np.concatenate([[0.0], np.cumsum(y)])
        squares = np.concatenate([[0.0], np.cumsum(y * y)])
        mean = (sums[length:] - sums[:-length]) / length
        variance = (squares[length:] - squares[:-length]) / length - mean**2
        start = int(np.argmax(variance))
        if variance[start] > best_variance + 1e-12:
            best_start, best_variance = int(group.index[start]), float(variance[start])
    return ordered.iloc[best_start : best_start + length].reset_index(drop=True)


def plot_trace(predictions: pd.DataFrame, path: str | Path, *, n: int = 100, title: str) -> Path:
    """Figure 4: predicted and true normalised force over `n` consecutive test frames.

    The frames are those of `select_trace`; the x axis counts them from 0, the y axis is the
    normalised force in [0, 1] as in the paper. Returns the path of the PNG written.
    """
    trace = select_trace(predictions, n)
    condition = str(trace["condition"].iloc[0])
    first, last = int(trace["frame"].iloc[0]), int(trace["frame"].iloc[-1])
    figure = Figure(figsize=(7.0, 3.6), layout="constrained")
    axes = figure.add_subplot()
    index = np.arange(len(trace))
    marker = "o" if len(trace) <= 30 else None  # a short trace (small test fold) shows points
    axes.plot(
        index,
        trace["y_true"],
        color="black",
        linewidth=1.5,
        marker=marker,
        markersize=3,
        label="ground truth",
    )
    axes.plot(
        index,
        trace["y_pred"],
        color="tab:red",
        linewidth=1.2,
        linestyle="--",
        marker=marker,
        markersize=3,
        label="prediction",
    )
    label = f"test frame index ({condition}, frames {first}-{last})"
    if "role" in trace.columns:
        # A dense trace (the harness's trace.csv): mark the frames of the test fold.
        test = trace["role"].to_numpy() == "test"
        axes.scatter(
            index[test],
            trace["y_pred"].to_numpy()[test],
            color="tab:red",
            s=14,
            zorder=3,
            label=f"test-fold frames ({int(test.sum())} of {len(trace)})",
        )
        label = f"frame index ({condition}, frames {first}-{last}; unmarked frames are train/val)"
    axes.set_xlim(0, max(len(trace) - 1, 1))
    axes.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes.set_ylim(-0.02, 1.02)
    axes.set_xlabel(label)
    axes.set_ylabel("normalised force")
    axes.set_title(title, fontsize="medium")
    axes.grid(alpha=0.3)
    axes.legend(loc="upper right")
    return _save(figure, path)


def plot_budget(curves: dict[str, pd.DataFrame], path: str | Path, *, title: str = "") -> Path:
    """Validation R2 against cumulative training seconds, one line per model (benchopt-style
    convergence curves): who learns fast, and where each levels off.

    `curves` maps a label to a frame with columns `seconds` (cumulative) and `val_r2`.
    """
    if not curves:
        raise ValueError("curves: expected at least one model's curve, got none")
    figure = Figure(figsize=(7.5, 4.5))
    axes = figure.add_subplot()
    for label, curve in curves.items():
        _require_columns(curve, ("seconds", "val_r2"), f"curves[{label!r}]")
        axes.plot(curve["seconds"], curve["val_r2"], marker="o", markersize=3, label=label)
    axes.set_xlabel("cumulative training time (s)")
    axes.set_ylabel("validation R2")
    axes.set_xscale("log")
    low = min(float(c["val_r2"].min()) for c in curves.values())
    axes.set_ylim(max(low, -0.5) - 0.05, 1.0)
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize=7, loc="lower right")
    axes.set_title(title or "Validation R2 by training time", fontsize=9)
    figure.tight_layout()
    return _save(figure, path)
