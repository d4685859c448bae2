"""The committed export (results/quick/runs) imported as it is: each run keeps its dataset
input, and timing the table's runs afterwards logs nothing on a run it did not train."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from bench.lifecycle import harness, identity, speed
from bench.store.runs_io import INDEX_COLUMNS, SOURCE_TAG, import_runs

#: Three committed runs imported per test: about 7 s each, setup included.
pytestmark = pytest.mark.slow

COMMITTED = Path(__file__).resolve().parent.parent / "results" / "quick" / "runs"
#: A few committed runs of Table 1 and of the fidelity study (any three folders would do).
SOME = 3


@pytest.fixture
def committed(tmp_path, monkeypatch):
    """The first SOME runs of the committed export, imported into an empty store."""
    with (COMMITTED / "index.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))[:SOME]
    folder = tmp_path / "export"
    folder.mkdir()
    for row in rows:
        shutil.copytree(COMMITTED / row["run_id"], folder / row["run_id"])
    with (folder / "index.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=INDEX_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/store.db")
    monkeypatch.chdir(tmp_path)
    imported, skipped = import_runs(folder)
    assert len(imported) == SOME and skipped == []
    client = MlflowClient()
    ids = [e.experiment_id for e in client.search_experiments()]
    return client.search_runs(ids)


def test_each_committed_run_imports_with_its_dataset_input(committed):
    for run in committed:
        (given,) = run.inputs.dataset_inputs
        data_hash = run.data.tags["bench.data_hash"]
        assert given.dataset.name == run.data.tags["bench.data_name"] == "synthetic-quick"
        assert given.dataset.digest == data_hash[:16]
        tags = {t.key: t.value for t in given.tags}
        assert tags == {"bench.data_hash": data_hash,
                        "mlflow.data.context": run.data.tags["bench.split"]}  # fmt: skip


def test_timing_the_imported_runs_logs_no_second_value(committed, monkeypatch):
    by_id = {run.data.tags[SOURCE_TAG]: run for run in committed}
    # Each configuration finds its imported run, as the run cache does when the code that
    # trained them is current; the configurations themselves only need a model to time.
    configs = [harness.resolve_config(run.data.tags["bench.model"], profile="quick")
               for run in committed]  # fmt: skip
    found = iter(committed)
    monkeypatch.setattr(identity, "find_run", lambda config, experiment=None: next(found))

    def refuse(*args, **kwargs):
        raise AssertionError("an imported run was timed again")

    monkeypatch.setattr(speed, "measure_alone", refuse)
    assert all(speed.has_timing(run) for run in committed)
    assert speed.time_runs(configs) == 0
    client = MlflowClient()
    for source, run in by_id.items():
        again = client.get_run(run.info.run_id)
        assert again.data.metrics == run.data.metrics, source
        for key in speed.TIMING_METRICS:
            assert len(client.get_metric_history(run.info.run_id, key)) == 1
