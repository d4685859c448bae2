"""Windows by target frame: frame numbers worked out by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bench.data.windows import (
    check_targets,
    position_in_segment,
    segment_ids,
    target_rows,
    window_frame_rows,
    window_rows,
)


def frames_table(frames_by_condition: dict[str, list[int]]) -> pd.DataFrame:
    """A minimal frames table: one row per (condition, frame), in the given order."""
    rows = [(c, f) for c, numbers in frames_by_condition.items() for f in numbers]
    return pd.DataFrame(rows, columns=["condition", "frame"])


def test_two_conditions_first_targets_and_windows():
    # A and B each hold frames 1..40: rows 0..39 are A, rows 40..79 are B.
    frames = frames_table({"A": list(range(1, 41)), "B": list(range(1, 41))})
    targets = target_rows(frames, max_window=32)
    # Targets are frames 32..40 of each condition: rows 31..39 and 71..79.
    assert targets.dtype == np.int64
    assert targets.tolist() == list(range(31, 40)) + list(range(71, 80))
    assert frames.loc[targets[0], ["condition", "frame"]].tolist() == ["A", 32]
    # The window of B's first target (row 71) holds B's frames 1..32.
    b_first = int(targets[9])
    window = frames.loc[window_rows(b_first, 32)]
    assert (window["condition"] == "B").all()
    assert window["frame"].tolist() == list(range(1, 33))
    # The window of A's first target holds A's frames 1..32.
    assert window_rows(31, 32).tolist() == list(range(0, 32))


def test_condition_change_starts_a_segment_even_if_numbers_continue():
    frames = frames_table({"A": [1, 2, 3, 4, 5], "B": [6, 7, 8, 9, 10]})
    assert segment_ids(frames).tolist() == [0] * 5 + [1] * 5
    # With a window of 3, frames 3..5 of A and 8..10 of B are targets (rows 2-4, 7-9).
    assert target_rows(frames, max_window=3).tolist() == [2, 3, 4, 7, 8, 9]


def test_gap_splits_a_condition_and_no_window_spans_it():
    # A lacks frame 20: rows 0..18 are frames 1..19, rows 19..38 are frames 21..40.
    frames = frames_table({"A": [f for f in range(1, 41) if f != 20], "B": list(range(1, 41))})
    assert segment_ids(frames).tolist() == [0] * 19 + [1] * 20 + [2] * 40
    assert position_in_segment(frames)[17:21].tolist() == [17, 18, 0, 1]
    # Window 32: neither piece of A (19 and 20 frames) holds a full window; only B has targets.
    assert frames.loc[target_rows(frames, 32), "condition"].unique().tolist() == ["B"]
    # Window 8: A's targets are frames 8..19 and 28..40 (21 + 7 = 28).
    targets = target_rows(frames, 8)
    a_frames = frames.loc[targets[frames.loc[targets, "condition"] == "A"], "frame"]
    assert a_frames.tolist() == list(range(8, 20)) + list(range(28, 41))
    for target in targets:
        numbers = frames.loc[window_rows(int(target), 8), "frame"].to_numpy()
        assert np.array_equal(np.diff(numbers), np.ones(7)), f"window of row {target} spans a gap"


def test_target_stride_counts_from_each_segments_first_target():
    frames = frames_table({"A": list(range(1, 41)), "B": list(range(1, 41))})
    targets = target_rows(frames, max_window=32, stride=4)
    # Frames 32, 36, 40 of A (rows 31, 35, 39) and of B (rows 71, 75, 79).
    assert targets.tolist() == [31, 35, 39, 71, 75, 79]


def test_targets_do_not_depend_on_the_window_in_use():
    frames = frames_table({"A": list(range(1, 41))})
    targets = target_rows(frames, max_window=32)
    # A window-16 run on these targets reads the last 16 frames of each window-32 window.
    for target in targets:
        assert np.array_equal(window_rows(int(target), 16), window_rows(int(target), 32)[16:])
    assert check_targets(frames, targets, 16).tolist() == targets.tolist()


def test_window_frame_rows_is_the_union_of_windows():
    assert window_frame_rows(np.array([5, 6, 20]), 3).tolist() == [3, 4, 5, 6, 18, 19, 20]
    assert window_frame_rows(np.array([], dtype=np.int64), 3).tolist() == []


def test_bad_arguments_are_refused_with_their_name():
    frames = frames_table({"A": list(range(1, 11)), "B": list(range(1, 11))})
    with pytest.raises(ValueError, match="window=4 ending at target row 2"):
        window_rows(2, 4)
    with pytest.raises(ValueError, match="max_window"):
        target_rows(frames, max_window=0)
    with pytest.raises(ValueError, match="stride"):
        target_rows(frames, stride=0)
    # Row 11 is B's frame 2: a window of 4 would reach back into A.
    with pytest.raises(ValueError, match=r"row 11 \(condition 'B', frame 2\)"):
        check_targets(frames, np.array([5, 11]), 4)
    with pytest.raises(ValueError, match="outside the frames table"):
        check_targets(frames, np.array([20]), 1)
    with pytest.raises(ValueError, match="missing column"):
        segment_ids(pd.DataFrame({"frame": [1]}))
