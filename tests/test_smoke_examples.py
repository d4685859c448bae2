"""What the smoke data makes of the hold-out rows of the README's tables, on a fresh store.

The smoke data has 8 conditions (4 objects x 2 angles) of 80 frames under one light, 550 lux:
too small for grouped blocks of 4 x window frames, and with two of the hold-out table's three
lights missing and the third under every condition. These tests check what that data makes
of the hold-out rows without training anything; tests/test_readme.py runs the README's
commands themselves.
"""

from __future__ import annotations

import pandas as pd

from bench.cli import main
from bench.tables import TABLES, RunBook

DATA = "synthetic:smoke:seed0"
NO_350 = f"no condition with lux=350 in {DATA} (lux values present: 550)"
ALL_550 = f"holding out lux=550 leaves nothing to train on: every condition of {DATA} has it"


def test_holdout_rows_the_smoke_data_cannot_hold_are_skipped_with_the_reason():
    book = RunBook(profile="smoke", data=None, split="random", experiment=None, progress=False)
    holdout = TABLES["holdout"]
    reasons = {row.key: book.skip_reason(row) for row in holdout.rows}
    for model in ("tdl_simplified", "c3d_attention_lstm", "resnet50"):
        assert reasons[f"{model}-lux350"] == NO_350
        assert reasons[f"{model}-lux550"] == ALL_550
        assert reasons[f"{model}-lux750"] == NO_350.replace("350", "750")
        for obj in ("papercup", "sponge", "stapler", "tube"):
            assert reasons[f"{model}-object{obj}"] is None  # 6 of 8 conditions left to train
    # Not a hold-out split: nothing to skip.
    assert book.skip_reason(TABLES["1"].row("h")) is None


def _rows_file(path, rows: list[str]):
    path.write_text("rows = [\n" + "".join(f"  {row},\n" for row in rows) + "]\n")
    return path


def test_skipped_rows_exit_0_and_render_as_skipped(store, capsys):
    toml = _rows_file(
        store / "lights.toml",
        [
            '{ key = "l350", model = "resnet50", split = "condition:lux=350" }',
            '{ key = "l550", model = "resnet50", split = "condition:lux=550" }',
        ],
    )
    code = main(["table", "--rows", str(toml), "--profile", "smoke", "--out", "out"])
    assert code == 0, capsys.readouterr().out
    frame = pd.read_csv(store / "out" / "smoke" / "lights.csv").set_index("key")
    assert frame["status"].tolist() == ["skipped", "skipped"]
    assert frame.loc["l350", "error"] == NO_350 and frame.loc["l550", "error"] == ALL_550
    text = (store / "out" / "smoke" / "lights.md").read_text()
    assert f"| skipped: {NO_350} |" in text  # the answer, the values table, the runs table
    assert text.count(f"skipped: {ALL_550}") == 3


def test_a_failing_row_beside_a_skipped_one_still_fails(store, capsys):
    toml = _rows_file(
        store / "broken.toml",
        [
            '{ key = "l350", model = "resnet50", split = "condition:lux=350" }',
            # A run that really fails (it diverges), not a row refused before training.
            '{ key = "nope", model = "vgg19", split = "condition:object=sponge", '
            "settings = { lr = 1e9 } }",
        ],
    )
    # --jobs 1: trained in this process (local jobs are test_parallel_tables').
    code = main(["table", "--rows", str(toml), "--profile", "smoke", "--out", "out", "--jobs", "1"])
    printed = capsys.readouterr().out
    assert code == 1
    assert "1 row(s) without a FINISHED run" in printed and "broken (nope)" in printed
    frame = pd.read_csv(store / "out" / "smoke" / "broken.csv").set_index("key")
    assert frame.loc["l350", "status"] == "skipped" and frame.loc["nope", "status"] == "failed"
