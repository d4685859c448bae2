"""Figures 3 and 4: trace selection on hand-made predictions, and that the plots are PNGs."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from bench.lifecycle.figures import plot_loss_curve, plot_trace, select_trace


def _predictions() -> pd.DataFrame:
    """Two conditions of ten test samples each, frame numbers with gaps (a random split).

    papercup_0_50 is flat at 0.1. sponge_10_75 is 0 except samples 5, 6, 7 (value 1): among
    windows of 4 consecutive samples the variance is 0.25 for starts 3 and 6 (two ones, two
    zeros) and less elsewhere; the earliest, start 3, wins.
    """
    frames = [0, 3, 4, 9, 11, 12, 20, 21, 30, 31]
    bump = [0, 0, 0, 0, 0, 1, 1, 1, 0, 0]
    flat = pd.DataFrame(
        {"condition": "papercup_0_50", "object": "papercup", "frame": frames, "y_true": 0.1}
    )
    contact = pd.DataFrame(
        {"condition": "sponge_10_75", "object": "sponge", "frame": frames, "y_true": bump}
    )
    frame = pd.concat([flat, contact], ignore_index=True)
    frame["y_true"] = frame["y_true"].astype(float)
    frame["y_pred"] = frame["y_true"] + 0.01
    # Shuffled, as a test fold comes out of a loader: selection must sort by (condition, frame).
    return frame.sample(frac=1.0, random_state=3).reset_index(drop=True)


def test_select_trace_picks_the_most_varying_consecutive_window_of_one_condition():
    trace = select_trace(_predictions(), n=4)
    assert list(trace["condition"].unique()) == ["sponge_10_75"]
    assert trace["frame"].tolist() == [9, 11, 12, 20]  # samples 3..6 of sponge, in order
    assert trace["y_true"].tolist() == [0.0, 0.0, 1.0, 1.0]
    assert trace.index.tolist() == [0, 1, 2, 3]


def test_select_trace_returns_fewer_frames_when_no_condition_has_n():
    trace = select_trace(_predictions(), n=100)
    # Both conditions have 10 samples; the sponge one varies, the paper cup one is flat.
    assert len(trace) == 10
    assert trace["condition"].unique().tolist() == ["sponge_10_75"]
    assert trace["frame"].tolist() == [0, 3, 4, 9, 11, 12, 20, 21, 30, 31]


def test_select_trace_skips_a_condition_shorter_than_n():
    predictions = _predictions()
    # A short condition with a large swing must not win over a full-length window.
    short = pd.DataFrame(
        {
            "condition": "tube_30_100",
            "object": "tube",
            "frame": [1, 2, 3],
            "y_true": [0.0, 1.0, 0.0],
            "y_pred": [0.0, 1.0, 0.0],
        }
    )
    trace = select_trace(pd.concat([predictions, short], ignore_index=True), n=5)
    assert len(trace) == 5
    assert trace["condition"].unique().tolist() == ["sponge_10_75"]


def test_select_trace_rejects_missing_columns():
    with pytest.raises(ValueError, match="y_true"):
        select_trace(pd.DataFrame({"condition": ["a"], "frame": [0], "y_pred": [0.5]}))


def _is_png(path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_loss_curve_writes_a_png(tmp_path):
    history = pd.DataFrame(
        {"epoch": [1, 2, 3], "train_loss": [0.09, 0.04, 0.02], "val_loss": [0.1, 0.05, 0.03]}
    )
    path = plot_loss_curve(history, tmp_path / "sub" / "loss.png", title="Figure 3")
    assert path == tmp_path / "sub" / "loss.png"
    assert _is_png(path)
    image = matplotlib.image.imread(path)
    assert image.shape[0] > 100 and image.shape[1] > 100


def test_plot_trace_writes_a_png(tmp_path):
    path = plot_trace(_predictions(), tmp_path / "trace.png", n=4, title="Figure 4")
    assert _is_png(path)
    assert np.asarray(matplotlib.image.imread(path)).ndim == 3


def test_plot_loss_curve_rejects_missing_columns(tmp_path):
    with pytest.raises(ValueError, match="val_loss"):
        plot_loss_curve(
            pd.DataFrame({"epoch": [1], "train_loss": [0.1]}), tmp_path / "x.png", title="t"
        )
