"""Windows by target frame (docs/architecture.md "Splits", paper 3.1 Eq. 3).

A sample is identified by its TARGET frame: the last frame of its window. Its window holds the
`window` (Δt) frames that end at the target, all from one segment: one condition, with
consecutive frame numbers. A gap in the frame numbers (frames without labels accepted with
`--allow-gaps`) starts a new segment, so no window ever spans a gap or a condition change.

Only frames with a full window of the LARGEST window in use behind them are targets, so runs
with Δt=16 and Δt=32 see the same targets. The functions here work on row numbers of the frames
table (`DatasetIndex.frames`: one row per frame, ordered by condition then frame number), which
are also the row numbers of the frame cache.
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def segment_ids(frames: pd.DataFrame) -> np.ndarray:
    """Segment number (int64, 0, 1, 2, ...) of every row of `frames`.

    A new segment starts at the first row, wherever `condition` changes, and wherever the frame
    number is not the previous row's plus one (a gap, or rows out of order).
    """
    _require_columns(frames, ("condition", "frame"))
    n = len(frames)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    condition = frames["condition"].to_numpy()
    frame = frames["frame"].to_numpy(dtype=np.int64)
    starts = np.ones(n, dtype=bool)
    starts[1:] = (condition[1:] != condition[:-1]) | (frame[1:] != frame[:-1] + 1)
    return np.cumsum(starts, dtype=np.int64) - 1


def position_in_segment(frames: pd.DataFrame) -> np.ndarray:
    """Index of every row within its segment (0 for a segment's first frame), int64."""
    segment = segment_ids(frames)
    n = len(segment)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, segment[1:] != segment[:-1]])
    lengths = np.diff(np.r_[starts, n])
    return np.arange(n, dtype=np.int64) - np.repeat(starts, lengths)


def target_rows(frames: pd.DataFrame, max_window: int = 32, stride: int = 1) -> np.ndarray:
    """Rows that can be targets: sorted int64 row numbers.

    A row is a target when it has `max_window - 1` predecessors in its segment (so every
    window up to `max_window` fits behind it), and it is every `stride`-th such row of its
    segment (λ of paper Eq. 3), counted from the segment's first valid target.
    """
    _require_positive_int(max_window, "max_window")
    _require_positive_int(stride, "stride")
    position = position_in_segment(frames)
    past_first = position - (max_window - 1)
    valid = (past_first >= 0) & (past_first % stride == 0)
    return np.flatnonzero(valid).astype(np.int64)


def window_rows(target_row: int, window: int) -> np.ndarray:
    """Rows of the window that ends at `target_row`: target_row-window+1 .. target_row."""
    _require_positive_int(window, "window")
    first = int(target_row) - window + 1
    if first < 0:
        raise ValueError(
            f"window={window} ending at target row {target_row} would start at row {first}; "
            "expected a target with window-1 rows before it"
        )
    return np.arange(first, int(target_row) + 1, dtype=np.int64)


def window_frame_rows(targets: np.ndarray, window: int) -> np.ndarray:
    """Sorted unique rows seen by the windows of `targets` (e.g. the training frames)."""
    _require_positive_int(window, "window")
    targets = np.asarray(targets, dtype=np.int64)
    if targets.size == 0:
        return np.zeros(0, dtype=np.int64)
    rows = (targets[:, None] + np.arange(-window + 1, 1, dtype=np.int64)[None, :]).ravel()
    return np.unique(rows)


def as_target_array(targets: np.ndarray, n_frames: int) -> np.ndarray:
    """`targets` as int64 rows of a frames table of `n_frames` rows, or a ValueError."""
    targets = np.asarray(targets)
    if targets.ndim != 1 or not np.issubdtype(targets.dtype, np.integer):
        raise ValueError(
            f"targets: expected a 1-D integer array of rows, got shape {targets.shape} "
            f"dtype {targets.dtype}"
        )
    targets = targets.astype(np.int64)
    out_of_range = (targets < 0) | (targets >= n_frames)
    if out_of_range.any():
        bad = int(targets[np.argmax(out_of_range)])
        raise ValueError(f"targets: row {bad} is outside the frames table (0..{n_frames - 1})")
    return targets


def check_targets(frames: pd.DataFrame, targets: np.ndarray, window: int) -> np.ndarray:
    """Validate that every target's window lies inside one segment; return targets as int64.

    Raises ValueError naming the first offending target (its row, condition and frame).
    """
    _require_positive_int(window, "window")
    targets = as_target_array(targets, len(frames))
    short = position_in_segment(frames)[targets] < window - 1
    if short.any():
        bad = int(targets[np.argmax(short)])
        row = frames.iloc[bad]
        raise ValueError(
            f"targets: row {bad} (condition {row['condition']!r}, frame {row['frame']}) has "
            f"fewer than window-1={window - 1} frames before it in its segment; its window "
            "would cross a condition change or a gap"
        )
    return targets


def _require_positive_int(value: int, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")


def _require_columns(frames: pd.DataFrame, columns: tuple[str, ...]) -> None:
    missing = [c for c in columns if c not in frames.columns]
    if missing:
        raise ValueError(
            f"frames: missing column(s) {missing}; expected the frames table of a DatasetIndex "
            "(columns condition, object, angle, lux, frame, path, force)"
        )
