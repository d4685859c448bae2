"""benchmarks/before_after.py: a table before and after, row by row, on rows written here."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pandas as pd

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "before_after.py"
_spec = importlib.util.spec_from_file_location("before_after", SCRIPT)
before_after = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(before_after)


def _table(rows):
    return pd.DataFrame([dict(zip(("key", "label", "r2", "r2_std", "epochs_per_seed",
                                   "stopped_by_per_seed"), row, strict=True))
                         for row in rows])  # fmt: skip


def test_each_row_is_matched_by_key_and_its_change_is_counted_in_old_spreads():
    old = _table([("a", "(a) VGG19", -0.427, 0.0, "4;4", "rule;rule"),
                  ("b", "(b) ResNet-50", 0.833, 0.011, "12;12", "budget;budget"),
                  ("z", "(z) gone", 0.5, 0.1, "3;3", "rule;rule")])  # fmt: skip
    new = _table([("b", "(b) ResNet-50", 0.811, 0.011, "12;11", "budget;rule"),
                  ("a", "(a) VGG19", -0.427, 0.0, "4;4", "rule;rule"),
                  ("n", "(n) new", 0.7, float("nan"), "5", "rule")])  # fmt: skip
    lines = before_after.table_lines("table1", old, new)
    assert lines[:2] == ["### table1", ""]
    rows = lines[4:-1]
    # (0.811 - 0.833) / 0.011 = -2.0 spreads; VGG19 the same with no spread at all.
    assert rows[0] == ("| b | (b) ResNet-50 | 0.833 ± 0.011 | 0.811 ± 0.011 | -0.022 | -2.0 | "
                       "12 budget, 12 budget | 12 budget, 11 rule |")  # fmt: skip
    assert rows[1] == ("| a | (a) VGG19 | -0.427 ± 0.000 | -0.427 ± 0.000 | +0.000 | 0 | "
                       "4 rule, 4 rule | 4 rule, 4 rule |")  # fmt: skip
    assert rows[2] == "| n | (n) new | — | 0.700 | — | — | — | 5 rule |"
    assert rows[3] == "| z | (z) gone | 0.500 ± 0.100 | — | — | — | 3 rule, 3 rule | — |"


def test_a_move_from_a_row_without_spread_is_infinite_and_a_missing_file_is_named():
    old = _table([("a", "(a)", -0.427, 0.0, "4", "rule")])
    new = _table([("a", "(a)", -0.4, 0.0, "4", "rule")])
    assert before_after.change(old.iloc[0], new.iloc[0]) == ("+0.027", "∞")
    assert before_after.table_lines("table9", None, new)[2] == "No before file: nothing to compare."


def test_a_committed_table_is_read_from_git_and_an_absent_one_is_none():
    table = before_after.committed("HEAD", "results/quick/table1.csv")
    assert list(table["key"]) == list("abcdefghi")
    assert before_after.committed("HEAD", "results/quick/table99.csv") is None


def test_the_csv_columns_of_stops_read_back_as_the_rendered_cell():
    from bench.tables.stops import format_stops, stops_from_columns, stops_to_columns

    stops = stops_from_columns("12;;9", "budget;budget;rule")  # seed 1 logged no epoch count
    assert stops == [(12, "budget"), (None, "budget"), (9, "rule")]
    assert stops_to_columns(stops) == {"epochs_per_seed": "12;;9",
                                       "stopped_by_per_seed": "budget;budget;rule"}  # fmt: skip
    assert format_stops(stops) == "12 budget, ? budget, 9 rule"
    try:
        stops_from_columns("12;9", "budget")
    except ValueError as error:
        assert "'12;9'" in str(error) and "'budget'" in str(error)
    else:
        raise AssertionError("two epoch counts and one stop were read as a table row")
