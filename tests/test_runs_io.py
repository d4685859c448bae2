"""`bench runs export|import` and `bench table N --from DIR`: a committed table's runs as
files, loaded into another store, rendering the same numbers without training.

Table 3 (four rows on the Table 1 (h) run) is rendered from a copy of the trained smoke store
and exported once for the module; each test imports the export into a store of its own.
"""

from __future__ import annotations

import csv
import functools
import json
import os
import shutil
from types import SimpleNamespace

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.lifecycle import harness, identity
from bench.store.runs_io import SOURCE_TAG, export_runs, import_runs, read_export
from bench.tables import regenerate

METRIC_COLUMNS = ["rmse", "mae", "mse", "r2", "rmse_diff", "mae_diff", "mse_diff", "r2_diff"]


@pytest.fixture(scope="module")
def exported(module_trained_store):
    root = module_trained_store  # Table 3's run is there: rendered, not trained
    mp = pytest.MonkeyPatch()
    # The code fingerprint is taken once for the module, so that an edit of the tree while
    # these tests run is not read as a code change.
    mp.setattr(identity, "code_version", functools.cache(identity.code_version))
    # A results folder of Table 3 alone (the store's own results/ holds tests/stores.py's TRAINED).
    regenerate("3", profile="smoke", out_dir=root / "table3", progress=False)
    csv_path = root / "table3" / "smoke" / "table3.csv"
    frame = pd.read_csv(csv_path, dtype={"key": str}).set_index("key")
    run_id = frame.loc["tube", "run_ids"]
    assert main(["runs", "export", "--profile", "smoke", "--results", str(root / "table3")]) == 0
    yield SimpleNamespace(root=root, frame=frame, run_id=run_id,
                          folder=root / "table3" / "smoke" / "runs",
                          original=MlflowClient().get_run(run_id))  # fmt: skip
    mp.undo()


@pytest.fixture
def empty_store(tmp_path, monkeypatch):
    """A new, empty tracking store, and no training possible."""

    def refuse(*args, **kwargs):
        raise AssertionError("a run was trained")

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/empty.db")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(harness, "run", refuse)
    return tmp_path


def _all_runs() -> list:
    client = MlflowClient()
    ids = [e.experiment_id for e in client.search_experiments()]
    return client.search_runs(ids) if ids else []


def _copy(exported, tmp_path):
    shutil.copytree(exported.folder, tmp_path / "export")
    return tmp_path / "export"


def test_export_writes_run_json_metric_histories_small_artifacts_and_an_index(exported):
    folder = exported.folder / exported.run_id
    meta = json.loads((folder / "run.json").read_text())
    original = exported.original
    assert meta["experiment"] == "visforce-smoke"
    assert meta["run_name"] == "tdl_simplified-smoke-w32-s0"
    assert (meta["status"], meta["start_time"], meta["end_time"]) == (
        "FINISHED", original.info.start_time, original.info.end_time)  # fmt: skip
    assert meta["params"] == original.data.params
    assert meta["tags"]["bench.config_hash"] == original.data.tags["bench.config_hash"]
    # Every tag but this machine's checkpoint path, script path and process liveness, and
    # (by default) who ran it on which host (bench.store.redact).
    assert "bench.checkpoint" in original.data.tags and "bench.pid" in original.data.tags
    assert {"mlflow.user", "bench.host", "bench.timing_host"} <= set(original.data.tags)
    assert set(meta["tags"]) == set(original.data.tags) - {
        "bench.checkpoint", "bench.pid", "bench.pid_started", "bench.heartbeat",
        "mlflow.source.name", "mlflow.log-model.history", "mlflow.runName",
        "mlflow.user", "bench.host", "bench.timing_host"}  # fmt: skip
    assert not any(v.startswith("/") for v in meta["tags"].values())
    # The small artifacts only: no weights (model/), no logged model, no figures.
    names = sorted(p.relative_to(folder / "artifacts").as_posix()
                   for p in (folder / "artifacts").rglob("*") if p.is_file())  # fmt: skip
    assert names == meta["artifacts"]
    assert names[:2] == ["config.json", "predictions.csv"] and names[-1] == "trace.csv"
    assert len(names) == 4 and names[2].startswith("split/")
    # Every step of a history: the smoke profile trains 2 epochs (steps 0 and 1).
    with (folder / "metrics.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    val_loss = [r for r in rows if r["key"] == "val_loss"]
    history = MlflowClient().get_metric_history(exported.run_id, "val_loss")
    assert [(int(r["step"]), float(r["value"]), int(r["timestamp"])) for r in val_loss] == sorted(
        (m.step, m.value, m.timestamp) for m in history
    )
    assert len(val_loss) == 2
    index = pd.read_csv(exported.folder / "index.csv", dtype=str)
    assert index.to_dict("records") == [{
        "run_id": exported.run_id, "experiment": "visforce-smoke", "model": "tdl_simplified",
        "config_hash": original.data.tags["bench.config_hash"], "seed": "0",
        "status": "FINISHED", "threads": "1"}]  # fmt: skip


def test_import_then_render_gives_the_same_numbers_without_training(exported, empty_store):
    assert main(["runs", "import", str(exported.folder)]) == 0
    (imported,) = _all_runs()
    assert imported.info.run_id != exported.run_id
    assert imported.data.tags[SOURCE_TAG] == exported.run_id
    assert imported.data.params == exported.original.data.params
    assert imported.data.metrics == exported.original.data.metrics
    assert imported.info.status == "FINISHED"
    history = MlflowClient().get_metric_history(imported.info.run_id, "val_loss")
    assert [m.step for m in history] == [0, 1]
    # The run cache finds the imported run by its configuration hash.
    config = harness.resolve_config("tdl_simplified", profile="smoke", window=32, seed=0)
    assert identity.find_run(config).info.run_id == imported.info.run_id

    md = regenerate("3", profile="smoke", out_dir=empty_store / "again", progress=False,
                    train=False)  # fmt: skip
    again = pd.read_csv(md.with_suffix(".csv"), dtype={"key": str}).set_index("key")
    assert again[METRIC_COLUMNS].equals(exported.frame[METRIC_COLUMNS])
    assert (again["status"] == "finished").all()
    # The table names the original id in this store too, and so does its export.
    assert set(again["run_ids"]) == {exported.run_id}
    export_runs("smoke", empty_store / "again", empty_store / "re-export")
    assert [r.run_id for r in read_export(empty_store / "re-export")] == [exported.run_id]


def test_table_from_an_export_trains_nothing_and_leaves_the_store_alone(
    exported, empty_store, capsys
):
    out = empty_store / "from"
    code = main(["table", "3", "--profile", "smoke", "--from", str(exported.folder),
                 "--out", str(out)])  # fmt: skip
    assert code == 0
    again = pd.read_csv(out / "smoke" / "table3.csv", dtype={"key": str}).set_index("key")
    assert again[METRIC_COLUMNS].equals(exported.frame[METRIC_COLUMNS])
    assert os.environ["MLFLOW_TRACKING_URI"] == f"sqlite:///{empty_store}/empty.db"
    assert _all_runs() == []  # imported into a temporary store, not this one


def test_a_row_without_a_run_in_the_export_is_missing_not_trained(exported, empty_store, capsys):
    code = main(["table", "5", "--profile", "smoke", "--from", str(exported.folder),
                 "--out", str(empty_store / "from")])  # fmt: skip
    assert code == 1  # Table 5 has rows no exported run is
    frame = pd.read_csv(empty_store / "from" / "smoke" / "table5.csv", dtype={"key": str})
    status = dict(zip(frame["key"], frame["status"]))
    assert status["5"] == "finished"  # (5) is the Table 1 (h) run, exported
    assert status["1"] == status["6"] == "missing"


def test_importing_twice_skips_the_runs_already_there(exported, empty_store, capsys):
    assert main(["runs", "import", str(exported.folder)]) == 0
    assert main(["runs", "import", str(exported.folder)]) == 0
    assert "imported 0 run(s)" in capsys.readouterr().out.splitlines()[-1]
    assert len(_all_runs()) == 1
    assert import_runs(exported.folder) == ([], [exported.run_id])


@pytest.mark.parametrize(
    ("target", "content", "message"),
    [
        ("run.json", "{not json", "cannot read it (JSONDecodeError"),
        ("run.json", '{"format": "visforce-run/1"}', "no field 'run_id'"),
        ("metrics.csv", "key,value,step,timestamp\nval_loss,low,0,1\n", "line 2: bad metric"),
    ],
)
def test_a_malformed_export_is_refused_naming_the_file(
    exported, empty_store, capsys, target, content, message
):
    folder = _copy(exported, empty_store)
    path = folder / exported.run_id / target
    path.write_text(content)
    assert main(["runs", "import", str(folder)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and message in err
    assert _all_runs() == []  # nothing imported
    assert main(["table", "3", "--profile", "smoke", "--from", str(folder)]) == 2
    assert str(path) in capsys.readouterr().err


def test_an_export_with_a_wrong_status_or_missing_artifact_is_refused(exported, empty_store):
    folder = _copy(exported, empty_store)
    meta_path = folder / exported.run_id / "run.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "status": "RUNNING"}))
    with pytest.raises(ValueError, match=f"{meta_path}: status 'RUNNING'"):
        import_runs(folder)
    meta_path.write_text(json.dumps(meta))
    (folder / exported.run_id / "artifacts" / "trace.csv").unlink()
    with pytest.raises(ValueError, match="trace.csv: listed in .*run.json, but missing"):
        import_runs(folder)
    (folder / "index.csv").unlink()
    with pytest.raises(ValueError, match="index.csv: no such file"):
        import_runs(folder)


def test_export_refuses_a_table_naming_a_run_the_store_lacks(exported, tmp_path):
    (tmp_path / "smoke").mkdir()
    (tmp_path / "smoke" / "table9.csv").write_text("key,run_ids\na,0123456789abcdef\n")
    with pytest.raises(ValueError, match="run 0123456789abcdef .named in .*table9.csv. is not"):
        export_runs("smoke", tmp_path)
    with pytest.raises(ValueError, match="no table CSV names a run"):
        export_runs("quick", tmp_path)


def _inputs(run) -> list[tuple]:
    return sorted((i.dataset.name, i.dataset.digest, i.dataset.source_type, i.dataset.source,
                   tuple(sorted((t.key, t.value) for t in i.tags)))
                  for i in run.inputs.dataset_inputs)  # fmt: skip


def test_an_imported_run_keeps_its_dataset_input(exported, empty_store):
    original = _inputs(exported.original)
    (name, digest, source_type, source, tags) = original[0]
    assert len(original) == 1 and name == "synthetic-smoke" and source_type == "local"
    data_hash = exported.original.data.tags["bench.data_hash"]
    assert digest == data_hash[:16] and ("bench.data_hash", data_hash) in tags
    assert main(["runs", "import", str(exported.folder)]) == 0
    (imported,) = _all_runs()
    # What the MLflow UI's Dataset column shows: the same input, its folder as the dataset's
    # reference (an export names no path of this machine).
    assert _inputs(MlflowClient().get_run(imported.info.run_id)) == [
        (name, digest, source_type, json.dumps({"uri": f"{name}@{data_hash[:12]}"}), tags)
    ]


def test_an_export_without_inputs_gets_them_from_the_runs_tags(exported, empty_store):
    folder = _copy(exported, empty_store)
    path = folder / exported.run_id / "run.json"
    meta = json.loads(path.read_text())
    del meta["inputs"]  # as exported before inputs were
    path.write_text(json.dumps(meta))
    assert main(["runs", "import", str(folder)]) == 0
    (imported,) = _all_runs()
    data_hash = meta["tags"]["bench.data_hash"]
    assert _inputs(MlflowClient().get_run(imported.info.run_id)) == [(
        "synthetic-smoke", data_hash[:16], "local",
        json.dumps({"uri": f"synthetic-smoke@{data_hash[:12]}"}),
        (("bench.data_hash", data_hash), ("mlflow.data.context", "random")),
    )]  # fmt: skip


def test_a_table_rendered_from_imported_runs_logs_nothing_on_them(exported, tmp_path, monkeypatch):
    # A store of its own in which `bench table` may train (the empty_store fixture refuses):
    # it finds the imported run by its configuration hash and trains nothing.
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/imported.db")
    monkeypatch.chdir(tmp_path)
    assert main(["runs", "import", str(exported.folder)]) == 0
    (imported,) = _all_runs()
    client = MlflowClient()
    before = {k: len(client.get_metric_history(imported.info.run_id, k))
              for k in imported.data.metrics}  # fmt: skip
    assert before["infer_ms_per_sample_b1"] == 1
    # `bench table` trains what is missing (nothing here) and times the runs without timing
    # (none: the imported run came with its figures, though not with the host that took them).
    out = tmp_path / "rendered"
    assert main(["table", "3", "--profile", "smoke", "--out", str(out)]) == 0
    assert [r.info.run_id for r in _all_runs()] == [imported.info.run_id]  # nothing trained
    after = client.get_run(imported.info.run_id)
    assert after.data.metrics == imported.data.metrics
    assert {k: len(client.get_metric_history(imported.info.run_id, k))
            for k in after.data.metrics} == before  # fmt: skip
    assert "bench.timing_host" not in after.data.tags
