"""`bench runs import` of a hostile or broken export: it follows no link, writes all of an
export or none of it, and names what it refuses (file, line, key) with exit status 2."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.store import runs_io
from bench.tables import render

RUN = "a" * 32
OTHER = "b" * 32


def _write_run(folder: Path, run_id: str, *, meta: dict | None = None,
               metrics: str | None = None) -> Path:  # fmt: skip
    run = folder / run_id
    (run / "artifacts").mkdir(parents=True)
    (run / "artifacts" / "config.json").write_text('{"config": {}}\n')
    record = {
        "format": runs_io.FORMAT, "run_id": run_id, "experiment": "visforce-smoke",
        "run_name": f"run-{run_id[:4]}", "status": "FINISHED", "start_time": 1_000,
        "end_time": 2_000, "params": {"seed": "0"},
        "tags": {"bench.config_hash": "c" * 20, "bench.model": "vgg19"},
        "artifacts": ["config.json"],
    }  # fmt: skip
    record.update(meta or {})
    (run / "run.json").write_text(json.dumps(record))
    (run / "metrics.csv").write_text(metrics or "key,value,step,timestamp\ntest_r2,0.5,0,1500\n")
    return run


def _export(tmp_path: Path, *run_ids: str, **changes) -> Path:
    folder = tmp_path / "export"
    folder.mkdir()
    lines = ["run_id,experiment,model,config_hash,seed,status,threads"]
    for run_id in run_ids or (RUN,):
        _write_run(folder, run_id, **changes)
        lines.append(f"{run_id},visforce-smoke,vgg19,{'c' * 20},0,FINISHED,1")
    (folder / "index.csv").write_text("\n".join(lines) + "\n")
    return folder


def _stored() -> list:
    client = MlflowClient()
    return [run for exp in client.search_experiments()
            for run in client.search_runs([exp.experiment_id])]  # fmt: skip


def _refused(folder: Path, capsys) -> str:
    assert main(["runs", "import", str(folder)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert _stored() == []  # nothing of the export reached the store
    return err


def test_a_plain_export_imports(store, tmp_path, capsys):
    assert main(["runs", "import", str(_export(tmp_path))]) == 0
    (run,) = _stored()
    assert run.data.tags[runs_io.SOURCE_TAG] == RUN and run.data.metrics["test_r2"] == 0.5
    assert "imported 1 run(s)" in capsys.readouterr().out


def test_an_artifact_linked_out_of_the_export_is_refused_and_not_read(store, tmp_path, capsys):
    secret = tmp_path / "secret.txt"
    secret.write_text("root:x:0:0:root:/root:/bin/bash\n")
    folder = _export(tmp_path)
    config = folder / RUN / "artifacts" / "config.json"
    config.unlink()
    config.symlink_to(secret)
    err = _refused(folder, capsys)
    assert err == (f"bench runs import: error: {config}: a symbolic link; an export holds "
                   "plain files and folders only, and nothing a link points to is read")  # fmt: skip


@pytest.mark.parametrize("where", ["run", "artifacts", "metrics"])
def test_a_linked_folder_or_file_anywhere_is_refused(store, tmp_path, capsys, where):
    folder = _export(tmp_path)
    outside = tmp_path / "outside"
    outside.mkdir()
    if where == "run":  # a whole run folder that is a link to one elsewhere
        real = _write_run(outside, OTHER)
        (folder / OTHER).symlink_to(real, target_is_directory=True)
        linked = folder / OTHER
    elif where == "artifacts":
        (folder / RUN / "artifacts" / "etc").symlink_to("/etc", target_is_directory=True)
        linked = folder / RUN / "artifacts" / "etc"
    else:
        (outside / "metrics.csv").write_text("key,value,step,timestamp\n")
        (folder / RUN / "metrics.csv").unlink()
        (folder / RUN / "metrics.csv").symlink_to(outside / "metrics.csv")
        linked = folder / RUN / "metrics.csv"
    assert f"{linked}: a symbolic link" in _refused(folder, capsys)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (dict(metrics=f"key,value,step,timestamp\n{'k' * 1000},1.0,0,1500\n"),
         "metrics.csv, line 2: metric name of 1000 characters (MLflow's limit: 250)"),
        (dict(metrics="key,value,step,timestamp\ntest_r2,1.0,0,100000000000000000000000\n"),
         "metrics.csv, line 2: metric 'test_r2': timestamp 100000000000000000000000 outside"),
        (dict(meta={"tags": {"bad\x00key": "v"}}), "tag name 'bad\\x00key'... holds a NUL"),
        (dict(meta={"params": {"note": "x" * 9000}}),
         "param 'note': a value of 9000 characters (MLflow's limit: 6000; it would be cut"),
        (dict(meta={"start_time": 2_000, "end_time": 1_000}),
         "end_time 1000 is before start_time 2000"),
        (dict(meta={"start_time": 10**23}), "start_time 100000000000000000000000 outside"),
        (dict(meta={"tags": {"mlflow.parentRunId": OTHER}}),
         "tag 'mlflow.parentRunId' names a parent run, which this store does not hold"),
        (dict(meta={"experiment": ""}), "field 'experiment' is empty"),
    ],
)  # fmt: skip
def test_what_the_store_would_refuse_or_cut_is_refused_before_anything_is_written(
    store, tmp_path, capsys, changes, message
):
    # Two runs, the second broken: the first is not imported either.
    folder = _export(tmp_path, OTHER)
    _write_run(folder, RUN, **changes)
    index = folder / "index.csv"
    index.write_text(index.read_text() + f"{RUN},visforce-smoke,vgg19,{'c' * 20},0,FINISHED,1\n")
    err = _refused(folder, capsys)
    assert err.startswith(f"bench runs import: error: {folder / RUN}") and message in err, err


def test_a_write_that_fails_midway_leaves_nothing_imported(store, tmp_path, monkeypatch, capsys):
    folder = _export(tmp_path, OTHER, RUN)
    real = runs_io._import_run
    calls = []

    def second_fails(client, run, exp_id):
        calls.append(run.run_id)
        if len(calls) == 2:
            raise OSError("the store went away")
        return real(client, run, exp_id)

    monkeypatch.setattr(runs_io, "_import_run", second_fails)
    with pytest.raises(OSError, match="the store went away"):
        runs_io.import_runs(folder)
    assert calls == [OTHER, RUN] and _stored() == []  # the first run was taken back


def test_a_nan_metric_is_imported_and_named(store, tmp_path, capsys):
    metrics = "key,value,step,timestamp\ntest_rmse_newton,nan,0,1500\ntest_r2,0.5,0,1500\n"
    assert main(["runs", "import", str(_export(tmp_path, metrics=metrics))]) == 0
    out = capsys.readouterr().out
    assert ("note: not a finite number: test_rmse_newton in 1 run(s); a table shows such a "
            "value as missing") in out  # fmt: skip
    (run,) = _stored()
    assert math.isnan(run.data.metrics["test_rmse_newton"])


def test_a_row_with_a_nan_newton_rmse_renders_it_as_missing_and_names_its_run():
    def attempt(run_id: str, value: float):
        data = SimpleNamespace(metrics={"test_rmse_newton": value}, tags={})
        return SimpleNamespace(shown_id=run_id, run=SimpleNamespace(data=data))

    good = SimpleNamespace(row=SimpleNamespace(key="a", medium=None),
                           finished=[attempt("r0", 1.0), attempt("r1", 3.0)])  # fmt: skip
    bad = SimpleNamespace(row=SimpleNamespace(key="b", medium=None),
                          finished=[attempt("r2", 1.0), attempt("r3", math.nan)])  # fmt: skip
    assert render._newton_rmse(good) == [1.0, 3.0]
    assert render._newton_rmse(bad) == []  # no mean over a NaN seed
    columns = render._seed_columns(bad)
    assert math.isnan(columns["rmse_newton"]) and math.isnan(columns["rmse_newton_std"])
    assert render._seed_columns(good)["rmse_newton_std"] == pytest.approx(math.sqrt(2.0))
    assert render._non_finite_lines([good, bad]) == [
        "- Not a finite number: test_rmse_newton of b (run r3); its row shows RMSE in newtons "
        "as missing (—)"
    ]
    assert render._non_finite_lines([good]) == []


# --------------------------------------------------------------------------- what an export reveals


def test_an_exported_run_names_no_user_host_or_absolute_path(tmp_path):
    from bench.store.redact import redact_folder

    folder = _export(tmp_path, meta={
        "params": {"data": "/home/ana/private/rig-2026", "seed": "0"},
        "tags": {"mlflow.user": "ana", "bench.host": "lab-pc-7", "bench.timing_host": "lab-pc-7",
                 "bench.config_hash": "c" * 20,
                 "bench.resume_command": "bench run --model vgg19 --data /home/ana/private/rig-2026",
                 "mlflow.note.content": "- dataset: `rig-2026` (`/home/ana/private/rig-2026`)\n"
                                        "- cache: /root/.cache/visforce-bench, see http://x/y"},
    })  # fmt: skip
    run = folder / RUN
    (run / "artifacts" / "config.json").write_text(json.dumps({
        "config": {"data": "/home/ana/private/rig-2026"},
        "data": {"path": "/home/ana/private/rig-2026", "name": "rig-2026",
                 "content_hash": "0123456789abcdef" * 4},
    }))  # fmt: skip
    redact_folder(run)
    meta = json.loads((run / "run.json").read_text())
    assert not {"mlflow.user", "bench.host", "bench.timing_host"} & set(meta["tags"])
    reference = "rig-2026@0123456789ab"  # the dataset's name and content hash
    assert meta["params"]["data"] == reference
    assert meta["tags"]["bench.resume_command"] == f"bench run --model vgg19 --data {reference}"
    assert meta["tags"]["mlflow.note.content"] == (
        f"- dataset: `rig-2026` (`{reference}`)\n- cache: <path>, see http://x/y"
    )
    assert meta["tags"]["bench.config_hash"] == "c" * 20  # what the run cache reads: kept
    config = json.loads((run / "artifacts" / "config.json").read_text())
    assert config["config"]["data"] == config["data"]["path"] == reference
    assert runs_io.read_export(folder)[0].meta == meta  # still an export that reads


def test_the_committed_export_names_no_user_host_or_absolute_path():
    root = Path(__file__).resolve().parent.parent / "results" / "quick" / "runs"
    texts = [p.read_text() for p in root.rglob("*.json")]
    assert len(texts) == 2 * len(runs_io.read_export(root)) > 0  # run.json and config.json
    for text in texts:
        assert '"mlflow.user"' not in text and '"bench.host"' not in text
        assert not re.search(r"(?<![\w.:/~-])/(root|home|tmp|work|Users)/", text)
