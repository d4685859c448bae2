"""The Figure 4 trace: 100 consecutive frames, chosen where the test fold is densest."""

from types import SimpleNamespace

import numpy as np
import pandas as pd

from bench.lifecycle.harness import trace_rows


def _frames() -> pd.DataFrame:
    # Conditions A (rows 0..199) and B (rows 200..399), frames 1..200 each.
    rows = [(c, f) for c in ("A", "B") for f in range(1, 201)]
    return pd.DataFrame(rows, columns=["condition", "frame"])


def test_trace_takes_the_span_with_most_test_targets():
    frames = _frames()
    y = np.zeros(len(frames))
    # Three test targets in B (rows 250, 260, 300), one in A (row 100).
    split = SimpleNamespace(
        train=np.array([231, 232]), val=np.array([233]), test=np.array([100, 250, 260, 300])
    )
    rows, roles = trace_rows(frames, split, y, n=100)
    # Candidates of B are rows 231..399 (frame 32 on); the first span of 100 holding rows
    # 250, 260 and 300 starts at the first candidate, row 231 (ties keep the earliest).
    assert rows[0] == 231 and rows[-1] == 330 and len(rows) == 100
    assert np.all(np.diff(rows) == 1)
    assert roles[0] == "train" and roles[2] == "val" and roles[19] == "test" and roles[3] == "-"
    assert roles.count("test") == 3


def test_trace_never_spans_two_conditions():
    frames = _frames()
    y = np.zeros(len(frames))
    split = SimpleNamespace(train=np.array([]), val=np.array([]), test=np.arange(150, 260))
    rows, _ = trace_rows(frames, split, y, n=100)
    assert frames.condition[rows].nunique() == 1
