"""`bench runs export` of a reference run: its predictions at every budget travel with it
(a table read at budget E renders from `budgets/e<E>/predictions.csv`), its weights never."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench.store.runs_io import export_runs, import_runs


def _log_reference_run(tmp_path) -> str:
    """A FINISHED run shaped like a reference run: predictions at the end and at budgets 6
    and 12, a figure and weights beside them."""
    client = MlflowClient()
    experiment = client.create_experiment("visforce-smoke")
    run = client.create_run(experiment, tags={"bench.model": "resnet50", "bench.seed": "0",
                                              "bench.config_hash": "c0ffee"})  # fmt: skip
    run_id = run.info.run_id
    client.log_param(run_id, "threads", "1")
    client.log_metric(run_id, "budget_6/test_r2", 0.25)
    files = tmp_path / "files"
    for name, text in {"predictions.csv": "y,pred\n1,1\n", "config.json": "{}\n",
                       "e6/predictions.csv": "y,pred\n1,0.5\n",
                       "e12/predictions.csv": "y,pred\n1,0.75\n",
                       "e12/trace.png": "not a small artifact\n",
                       "weights.pt": "weights\n"}.items():  # fmt: skip
        (files / name).parent.mkdir(parents=True, exist_ok=True)
        (files / name).write_text(text)
    client.log_artifact(run_id, str(files / "predictions.csv"))
    client.log_artifact(run_id, str(files / "config.json"))
    client.log_artifact(run_id, str(files / "e6" / "predictions.csv"), "budgets/e6")
    client.log_artifact(run_id, str(files / "e12" / "predictions.csv"), "budgets/e12")
    client.log_artifact(run_id, str(files / "e12" / "trace.png"), "budgets/e12")
    client.log_artifact(run_id, str(files / "weights.pt"), "model")
    client.set_terminated(run_id, "FINISHED")
    return run_id


@pytest.mark.slow  # two tracking stores created and migrated
def test_a_reference_runs_budget_predictions_are_exported_and_imported(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/store.db")
    monkeypatch.chdir(tmp_path)
    run_id = _log_reference_run(tmp_path)
    (tmp_path / "results" / "smoke").mkdir(parents=True)
    pd.DataFrame({"key": ["b"], "run_ids": [run_id]}).to_csv(
        tmp_path / "results" / "smoke" / "table1_reference.csv", index=False)  # fmt: skip
    out = export_runs("smoke", tmp_path / "results")
    meta = json.loads((out / run_id / "run.json").read_text())
    assert meta["artifacts"] == ["budgets/e12/predictions.csv", "budgets/e6/predictions.csv",
                                 "config.json", "predictions.csv"]  # fmt: skip
    assert (out / run_id / "artifacts" / "budgets" / "e6" / "predictions.csv").read_text() == (
        "y,pred\n1,0.5\n")  # fmt: skip
    assert not (out / run_id / "artifacts" / "model").exists()
    # Into another store: the budget's predictions are where a table read at budget 12 looks.
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/other.db")
    import_runs(out)
    client = MlflowClient()
    (imported,) = client.search_runs(
        [client.get_experiment_by_name("visforce-smoke").experiment_id]
    )
    assert imported.info.run_id != run_id
    path = client.download_artifacts(imported.info.run_id, "budgets/e12/predictions.csv",
                                     str(tmp_path / "back"))  # fmt: skip
    assert open(path).read() == "y,pred\n1,0.75\n"
