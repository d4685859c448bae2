"""The certified reference (bench.tables.reference): its budgets, its certificate and the
budget curve on worked numbers, and a table read from reference runs without training."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from bench.lifecycle import harness
from bench.tables import reference
from bench.tables.declarations import R2, Row, Table
from bench.tables.runbook import RunBook, collect

CHEAP = "resnet50"


def _config(**sets):
    return harness.resolve_config(CHEAP, profile="quick", sets=sets)


def test_a_rows_reference_budgets_scale_with_its_share_of_the_data():
    assert reference.row_budgets(_config()) == (6, 12, 24, 48, 96)
    # A tenth of the targets: as many optimiser steps as a full row, and its own budget.
    assert reference.row_budgets(_config(train_fraction=0.1)) == (12, 60, 120, 240, 480, 960)
    longer = reference.reference_config(_config())
    assert (longer.epochs, longer.budgets) == (96, (6, 12, 24, 48, 96))
    assert longer.lr == _config().lr and longer.seed == 0  # nothing else changes


@pytest.mark.parametrize(
    ("sets", "why"),
    [({"patience": 3}, "patience 3"), ({"schedule": "cosine"}, "schedule cosine"),
     ({"budgets": "6"}, "the configuration is itself read at budgets")],
)  # fmt: skip
def test_a_run_that_is_no_prefix_of_a_longer_one_has_no_reference(sets, why):
    config = _config(**sets)
    assert reference.reference_config(config) is None
    with pytest.raises(ValueError, match=f"no reference run: {why}"):
        reference.as_reference(config)


def _run(r2_by_budget: dict[int, float], **metrics):
    data = {f"budget_{e}/test_r2": v for e, v in r2_by_budget.items()}
    data.update({f"budget_{e}/best_epoch": e - 1.0 for e in r2_by_budget})
    data.update(metrics)
    info = SimpleNamespace(run_id="r1")
    return SimpleNamespace(info=info, data=SimpleNamespace(metrics=data, params={"epochs": "96"},
                                                           tags={}))  # fmt: skip


def test_the_certificate_holds_when_the_last_doubling_moves_less_than_the_seed_spread():
    budgets = (6, 12, 24, 48, 96)
    # Seeds at 96 epochs: 0.90, 0.92, 0.94 (sample std 0.02); at 48: 0.89, 0.91, 0.93.
    runs = [_run({48: a, 96: b}) for a, b in ((0.89, 0.90), (0.91, 0.92), (0.93, 0.94))]
    cert = reference.certificate(runs, budgets)
    assert (cert.half, cert.final, cert.seeds) == (48, 96, 3)
    assert cert.moved == pytest.approx(0.01) and cert.spread == pytest.approx(0.02)
    assert cert.holds and cert.text() == (
        "holds: 48->96 epochs moved R2 +0.0100, seed spread 0.0200"
    )
    # Still climbing: +0.07 against a spread of 0.02.
    climbing = [_run({48: a - 0.06, 96: b}) for a, b in ((0.89, 0.90), (0.91, 0.92), (0.93, 0.94))]
    assert not reference.certificate(climbing, budgets).holds
    # One seed: held against the one-seed tolerance (0.01).
    assert reference.certificate([_run({48: 0.895, 96: 0.9})], budgets).holds
    assert not reference.certificate([_run({48: 0.88, 96: 0.9})], budgets).holds
    # Falling by more than the spread fails too.
    falling = [_run({48: b + 0.05, 96: b}) for b in (0.90, 0.92, 0.94)]
    assert not reference.certificate(falling, budgets).holds


def test_the_budget_curve_ranks_every_budget_against_the_last():
    # Three rows, one seed: at 6 epochs the order is reversed, at 12 one pair is swapped.
    rows = {
        "a": ([_run({6: 0.1, 12: 0.5, 96: 0.9})], 1, 96),
        "b": ([_run({6: 0.2, 12: 0.7, 96: 0.8})], 1, 96),
        "c": ([_run({6: 0.3, 12: 0.1, 96: 0.7})], 1, 96),
    }
    curve = reference.budget_curve(rows, (6, 12, 96))
    assert [c["epochs"] for c in curve] == [6, 12, 96]
    assert curve[0]["tau_means"] == pytest.approx(-1.0)
    assert curve[1]["tau_means"] == pytest.approx(1 / 3)  # 2 concordant pairs, 1 discordant
    assert curve[2]["tau_means"] == pytest.approx(1.0) and curve[2]["tau_per_seed"] == [1.0]
    assert [c["rows"] for c in curve] == [3, 3, 3]


def _curve(*taus: float) -> list[dict]:
    return [{"epochs": 6 * 2**k, "tau_means": t, "tau_per_seed": [t], "rows": 4}
            for k, t in enumerate(taus)]  # fmt: skip


def test_the_budget_chosen_from_the_curve_is_the_smallest_that_keeps_the_goal():
    # 6, 12, 24, 48, 96 epochs. Reached at 24 and kept: 24.
    assert reference.chosen_budget(_curve(0.0, 1 / 3, 1.0, 2 / 3 + 0.01, 1.0)) == 24
    # Reached at 6 but lost at 12 (the committed four rows' shape, with a goal of 0.6):
    # 6 is chance; chosen where it is kept to the end, at 96.
    assert reference.chosen_budget(_curve(2 / 3, 1 / 3, 1 / 3, 1 / 3, 2 / 3), goal=0.6) == 96
    # At the goal of 0.67, four rows' 2/3 (5 of 6 pairs) does not reach it: none chosen.
    assert reference.chosen_budget(_curve(2 / 3, 1 / 3, 1 / 3, 1 / 3, 2 / 3)) is None
    assert reference.chosen_budget(_curve(1.0, 1.0, 1.0, 1.0, 0.0)) is None  # lost at the end
    assert reference.chosen_budget(_curve(1.0, float("nan"), 1.0)) == 24  # NaN never reaches
    assert reference.chosen_budget(_curve(1.0, 1.0)) == 6
    line = reference._chosen_line(_curve(0.0, 1.0, 1.0))
    assert "**12 epochs**" in line and "4 rows (6 pairs" in line and "by 0.333" in line
    assert "**none**" in reference._chosen_line(_curve(1.0, 0.0))
    assert "Provisional" not in line
    failing = [{**point, "uncertified": ["b", "c"]} for point in _curve(0.0, 1.0, 1.0)]
    assert "Provisional: 2 of its rows (b, c) fail" in reference._chosen_line(failing)


def test_a_run_read_at_a_budget_has_the_budgets_metrics():
    run = _run({12: 0.7, 96: 0.9}, test_r2=0.9, train_minutes=30.0, params=1000.0)
    run.data.metrics["budget_12/test_rmse"] = 0.2
    read = reference.BudgetRun(run, 12)
    assert read.data.metrics == {"test_r2": 0.7, "test_rmse": 0.2, "best_epoch": 11.0,
                                 "params": 1000.0}  # fmt: skip
    assert read.data.params["epochs"] == "12" and read.data.tags["bench.read_at_budget"] == "12"
    assert reference.predictions_artifact(read) == "budgets/e12/predictions.csv"
    assert read.data.tags["bench.collapsed"] == ""  # the budget logged no spread: not known
    run.data.metrics["budget_12/test_pred_spread"] = 0.0
    assert reference.BudgetRun(run, 12).data.tags["bench.collapsed"] == "true"
    with pytest.raises(ValueError, match="no test metrics at budget 24"):
        reference.BudgetRun(run, 24)
    assert math.isnan(reference.budget_r2([run], 24)[0])


@pytest.mark.slow  # one 8-epoch reference run and the table read from it
def test_a_table_is_read_from_its_reference_runs_without_training(store, monkeypatch):
    table = Table("x", "a reference test", "Model", (Row("a", "ResNet", CHEAP),), (R2,),
                  in_paper=False)  # fmt: skip
    at_reference = RunBook(profile="smoke", data=None, split="random", experiment=None,
                           progress=False, reference=True)  # fmt: skip
    (row,) = collect(at_reference, table, seeds=1)
    run = row.finished[0].run
    assert run.data.params["epochs"] == "8" and row.finished[0].budget is None
    cert = reference.certificate(
        [run], reference.row_budgets(at_reference.config(table.rows[0], 0))
    )
    assert cert.final == 8 and cert.half == 4
    # The smoke table (2 epochs) is then read from it at budget 2: the harness is not asked.
    monkeypatch.setattr(harness, "run", lambda *a, **k: pytest.fail("trained"))
    smoke = RunBook(profile="smoke", data=None, split="random", experiment=None, progress=False)
    (read,) = collect(smoke, table, seeds=1)
    attempt = read.finished[0]
    assert attempt.budget == 2 and attempt.run_id == run.info.run_id
    assert read.values["r2"] == run.data.metrics["budget_2/test_r2"]
    # Its check recomputes the reference run's hash.
    assert smoke.current_hash(table.rows[0], 0, budget=2)[0] == run.data.tags["bench.config_hash"]


TOYS = """
caption = "Two sizes of a toy"
rows = [
  { key = "small", label = "Toy, hidden 32", model = "ref_toy", settings = { hidden = 32 } },
  { key = "large", label = "Toy, hidden 64", model = "ref_toy", settings = { hidden = 64 } },
]
"""


@pytest.mark.slow  # two 8-epoch reference runs of a toy model, the table read from them
def test_bench_table_reference_certifies_rows_and_the_profiles_table_reads_them(
    store, toy_model, capsys
):
    import pandas as pd

    from bench.cli import main

    toy_model.write("ref_toy", module="toy_for_reference", folder=store, register=False)
    (store / "toys.toml").write_text(TOYS)
    base = ["--model-file", str(store / "toy_for_reference.py"), "table", "--rows",
            str(store / "toys.toml"), "--profile", "smoke", "--out", "out", "--jobs", "1"]  # fmt: skip
    assert main([*base, "--reference", "--doublings", "0"]) == 0
    folder = store / "out" / "smoke"
    frame = pd.read_csv(folder / "toys_reference.csv").set_index("key")
    assert set(frame["certificate"]) <= {"holds", "fails"}
    assert (frame["certificate_budgets"] == "4->8").all()
    assert (frame["budgets_read"].isna()).all()  # runs of their own
    curve = pd.read_csv(folder / "toys_reference_budget_curve.csv")
    assert list(curve["epochs"]) == [1, 2, 4, 8] and curve["tau_means"].iloc[-1] == 1.0
    assert curve["chosen"].sum() == 1 and 2 <= curve["rows"].iloc[0] <= len(frame)
    text = (folder / "toys_reference.md").read_text()
    assert "## Convergence certificate" in text and "## Budget curve of the ranking" in text
    assert main([*base, "--reference", "--check"]) == 0
    # The smoke table (2 epochs) is read from the reference runs at budget 2: nothing trains.
    capsys.readouterr()
    assert main(base) == 0
    smoke = pd.read_csv(folder / "toys.csv").set_index("key")
    assert (smoke["budgets_read"] == 2).all()
    assert list(smoke["run_ids"]) == list(frame["run_ids"])
    assert main([*base, "--check"]) == 0
    assert "every row is current" in capsys.readouterr().out
