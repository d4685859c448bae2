"""A reference whose certificate fails is trained again to twice its budget
(bench.tables.reference.reference_doublings): the level chosen from the runs in the store,
worked on stand-in runs, and a table at its reference that doubles a failing row."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from bench.lifecycle import harness, identity
from bench.tables import reference

CHEAP = "resnet50"


def _configs(seeds: int = 3):
    return [harness.resolve_config(CHEAP, profile="quick", seed=s) for s in range(seeds)]


def test_a_doubled_reference_keeps_every_shorter_budget():
    config = _configs(1)[0]
    assert reference.row_budgets(config, 1) == (6, 12, 24, 48, 96, 192)
    longer = reference.reference_config(config, 2)
    assert (longer.epochs, longer.budgets) == (384, (6, 12, 24, 48, 96, 192, 384))
    assert reference.reference_sets(config, 1) == {"epochs": 192,
                                                   "budgets": "6,12,24,48,96,192"}  # fmt: skip
    # Its certificate compares the last doubling: 96 -> 192.
    runs = [SimpleNamespace(data=SimpleNamespace(metrics={"budget_96/test_r2": 0.80,
                                                          "budget_192/test_r2": 0.81}))]  # fmt: skip
    cert = reference.certificate(runs, longer.budgets[:-1])
    assert (cert.half, cert.final) == (96, 192) and cert.moved == pytest.approx(0.01)


def test_the_budget_curve_ranks_against_each_rows_own_last_budget():
    def run(r2: dict[int, float]):
        metrics = {f"budget_{e}/test_r2": v for e, v in r2.items()}
        return SimpleNamespace(data=SimpleNamespace(metrics=metrics))

    # At 96 epochs b leads a; a, doubled, passes b at 192: its reference is 192.
    rows = {"a": ([run({12: 0.6, 96: 0.80, 192: 0.95})], 1, 192),
            "b": ([run({12: 0.7, 96: 0.90})], 1, 96)}  # fmt: skip
    curve = reference.budget_curve(rows, (12, 96))
    assert [c["tau_means"] for c in curve] == [pytest.approx(-1.0), pytest.approx(-1.0)]
    # Ranked against 96 for both, the 96 point would be +1 by construction.
    rows["a"] = (*rows["a"][:2], 96)
    assert reference.budget_curve(rows, (12, 96))[1]["tau_means"] == pytest.approx(1.0)


def _store(monkeypatch, r2: dict[int, list[float]], collapsed_at: int | None = None):
    """A stand-in store: at each reference length (epochs) in `r2`, a FINISHED run per seed
    whose test R2 is `r2[epochs][seed]` at its last budget and, at the one before, 0.1
    below at 96 epochs (still climbing) and 0.001 below at 192; no run at other lengths."""

    def find_run(config, experiment=None):
        if config.epochs not in r2:
            return None
        final = r2[config.epochs][config.seed]
        half = final - 0.1 if config.epochs == 96 else final - 0.001
        tags = {"bench.collapsed": "true" if config.epochs == collapsed_at else "false"}
        metrics = {f"budget_{config.epochs}/test_r2": final,
                   f"budget_{config.epochs // 2}/test_r2": half}  # fmt: skip
        return SimpleNamespace(data=SimpleNamespace(metrics=metrics, tags=tags))

    monkeypatch.setattr(identity, "find_run", find_run)


def test_the_level_is_the_first_whose_certificate_holds_or_that_is_not_trained(monkeypatch):
    configs = _configs()
    # Nothing trained: the reference itself is what to train.
    _store(monkeypatch, {})
    assert reference.reference_doublings(configs, 2, train=True) == 0
    # At 96 epochs the seeds moved +0.1 against a spread of 0.01: fails; 192 is to train.
    at_96 = [0.80, 0.81, 0.82]
    _store(monkeypatch, {96: at_96})
    assert reference.reference_doublings(configs, 2, train=True) == 1
    assert reference.reference_doublings(configs, 0, train=True) == 0  # never doubled
    # Reading only (an imported export): the longest level with every seed.
    assert reference.reference_doublings(configs, 2, train=False) == 0
    # At 192 it moved +0.001 < 0.01: certified there, 384 is not trained.
    _store(monkeypatch, {96: at_96, 192: [0.90, 0.91, 0.92]})
    assert reference.reference_doublings(configs, 2, train=True) == 1
    assert reference.reference_doublings(configs, 2, train=False) == 1
    # A collapsed reference is not trained on: more epochs do not mend a constant.
    _store(monkeypatch, {96: at_96}, collapsed_at=96)
    assert reference.reference_doublings(configs, 2, train=True) == 0
    # A seed missing at 192 (still training): 192 is the level, for that seed to train.
    _store(monkeypatch, {96: at_96, 192: {0: 0.9, 1: 0.91}})
    _missing = identity.find_run

    def without_seed_2(config, experiment=None):
        return None if (config.epochs, config.seed) == (192, 2) else _missing(config)

    monkeypatch.setattr(identity, "find_run", without_seed_2)
    assert reference.reference_doublings(configs, 2, train=True) == 1
    assert reference.reference_doublings(configs, 2, train=False) == 0
    # The only level in an export is the doubled one: it is read.
    _store(monkeypatch, {192: [0.90, 0.91, 0.92]})
    assert reference.reference_doublings(configs, 2, train=False) == 1


def test_a_table_reads_the_shortest_reference_that_logged_its_budget(monkeypatch):
    config = _configs(1)[0]  # 12 epochs: logged by the 96- and the 192-epoch reference
    asked = []

    def find_run(longer, experiment=None):
        asked.append(longer.epochs)
        if longer.epochs != 192:
            return None
        return SimpleNamespace(info=SimpleNamespace(run_id="r192"), data=SimpleNamespace(
            metrics={"budget_12/test_r2": 0.7}, params={"epochs": "192"}, tags={}))  # fmt: skip

    monkeypatch.setattr(identity, "find_run", find_run)
    read = reference.read_at_budget(config)
    assert read.info.run_id == "r192" and read.data.metrics["test_r2"] == 0.7
    assert asked == [96, 192]


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--no-train", "--jobs", "2"], "--jobs: nothing is trained with --no-train"),
     (["--doublings", "-1"], "argument --doublings: expected an integer >= 0")],
)  # fmt: skip
def test_bad_table_options_are_refused_by_name(extra, message, capsys):
    from bench.cli import main

    assert main(["table", "1", "--reference", *extra]) == 2
    assert message in capsys.readouterr().err


TOY = """
caption = "A toy"
rows = [ { key = "toy", label = "Toy, hidden 32", model = "dbl_toy", settings = { hidden = 32 } } ]
"""


@pytest.mark.slow  # a toy's 8- and 16-epoch reference runs
def test_a_failing_row_is_trained_to_twice_its_budget_and_reads_the_same_on_the_way(
    store, toy_model, monkeypatch, capsys
):
    import pandas as pd

    from bench.cli import main

    # No doubling can move the R2 by less than 0: every certificate fails.
    monkeypatch.setattr(reference, "ONE_SEED_TOLERANCE", 0.0)
    toy_model.write("dbl_toy", module="toy_for_doubling", folder=store, register=False)
    (store / "toy.toml").write_text(TOY)
    base = ["--model-file", str(store / "toy_for_doubling.py"), "table", "--rows",
            str(store / "toy.toml"), "--profile", "smoke", "--out", "out"]  # fmt: skip
    assert main([*base, "--reference", "--doublings", "0", "--jobs", "1"]) == 0
    folder = store / "out" / "smoke"
    short = pd.read_csv(folder / "toy_reference.csv").set_index("key").loc["toy"]
    assert short["certificate"] == "fails" and short["certificate_budgets"] == "4->8"
    assert main([*base, "--reference", "--doublings", "1", "--jobs", "1"]) == 0
    long = pd.read_csv(folder / "toy_reference.csv").set_index("key").loc["toy"]
    assert long["certificate"] == "fails" and long["certificate_budgets"] == "8->16"
    assert long["run_ids"] != short["run_ids"]
    text = (folder / "toy_reference.md").read_text()
    assert "trained with no stopping rule to 16 epochs" in text and "(at most 1 doubling)" in text
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    first, second = client.get_run(short["run_ids"]), client.get_run(long["run_ids"])
    assert second.data.params["epochs"] == "16"
    for epochs in (1, 2, 4, 8):  # the longer run is the shorter one on the way, to the digit
        key = f"budget_{epochs}/test_r2"
        assert second.data.metrics[key] == first.data.metrics[key]
    assert main([*base, "--reference", "--doublings", "1", "--check"]) == 0
    # Rendered from the store alone, at the default doublings: the longest complete level.
    monkeypatch.setattr(harness, "run", lambda *a, **k: pytest.fail("trained"))
    assert main([*base, "--reference", "--no-train"]) == 0
    again = pd.read_csv(folder / "toy_reference.csv").set_index("key").loc["toy"]
    assert again["run_ids"] == long["run_ids"] and again["certificate_budgets"] == "8->16"
    # The smoke table (2 epochs) reads the shortest reference: the 8-epoch run.
    capsys.readouterr()
    assert main(base) == 0
    smoke = pd.read_csv(folder / "toy.csv").set_index("key").loc["toy"]
    assert smoke["budgets_read"] == 2 and smoke["run_ids"] == short["run_ids"]
    assert main([*base, "--check"]) == 0
