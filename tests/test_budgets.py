"""One training, every budget: a run with `budgets` tests its best weights so far at each of
them, and budget E of a long run is the run trained for E epochs (no stopping rule, a
constant learning rate)."""

from __future__ import annotations

import mlflow
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench.lifecycle import harness

#: A frame model: a smoke step in a third of tdl_simplified's time (docs/testing.md).
CHEAP = "resnet50"


def test_budgets_are_parsed_and_checked_against_the_epochs():
    config = harness.resolve_config(CHEAP, profile="smoke", sets={"epochs": 4, "budgets": "1,4"})
    assert config.budgets == (1, 4)
    # A resume command writes the tuple back; it reads as the same configuration.
    again = harness.resolve_config(CHEAP, profile="smoke", sets={"epochs": 4, "budgets": "(1, 4)"})
    assert again == config
    assert harness.resolve_config(CHEAP, profile="smoke").budgets == ()
    for bad, message in (("4,1", "ascending distinct"), ("0,2", ">= 1"), ("2,2", "ascending"),
                         ("2,x", "ascending distinct integers"),
                         ("2,5", r"at most the epoch budget \(4\)")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            harness.resolve_config(CHEAP, profile="smoke", sets={"epochs": 4, "budgets": bad})


def _predictions(run_id: str, path: str) -> pd.DataFrame:
    return pd.read_csv(mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=path))


@pytest.mark.slow  # three short smoke runs
def test_a_long_run_read_at_a_budget_is_the_short_run(store):
    long = harness.resolve_config(CHEAP, profile="smoke", sets={"epochs": 3, "budgets": "1,2,3"})
    short = harness.resolve_config(CHEAP, profile="smoke", sets={"epochs": 2})
    first = harness.resolve_config(CHEAP, profile="smoke", sets={"epochs": 1})
    runs = {c.epochs: harness.run(c, progress=False).run_id for c in (long, short, first)}
    client = MlflowClient()
    metrics = client.get_run(runs[3]).data.metrics
    # Budget 2 of the 3-epoch run is the 2-epoch run, to the last digit: its test metrics,
    # its best epoch and its predictions; budget 1 likewise; budget 3 is the run itself.
    for epochs in (1, 2):
        alone = client.get_run(runs[epochs]).data.metrics
        for key in ("test_r2", "test_rmse", "test_mae", "best_epoch"):
            assert metrics[harness.budget_key(epochs, key)] == alone[key], (epochs, key)
        pd.testing.assert_frame_equal(
            _predictions(runs[3], f"budgets/e{epochs}/predictions.csv"),
            _predictions(runs[epochs], "predictions.csv"),
        )
    assert metrics[harness.budget_key(3, "test_r2")] == metrics["test_r2"]
    assert metrics[harness.budget_key(2, "epochs_trained")] == 2
    # The validation curve of the long run's first two epochs is the short run's.
    history = {m.step: m.value for m in client.get_metric_history(runs[3], "val_loss")}
    short_history = {m.step: m.value for m in client.get_metric_history(runs[2], "val_loss")}
    assert {s: history[s] for s in short_history} == short_history
