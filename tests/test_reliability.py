"""Every way a run can end leaves an honest state, with real processes on a real SQLite store:
SIGTERM, SIGKILL, two runs racing on a new store, two identical runs at once, bad values,
and `bench ui` stopped by its pid (slow); and the fault suite's counting of a store and its
comparison of two counts (`benchmarks/faults.py`), on a tiny store."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import psutil
import pytest
from mlflow.tracking import MlflowClient
from postgres import free_port  # tests/postgres.py

from bench.cli import main
from bench.lifecycle import harness, identity
from bench.recipe.config import config_hash


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    """Subprocesses (which inherit conftest's `store`) run one thread: two processes share
    the two cores."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def _default_sigint() -> None:
    # A test run started in the background (nohup, `&`, some CI runners) hands an ignored
    # SIGINT to its children; Ctrl-C is only meaningful with the default disposition.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _bench(*argv: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bench", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
        preexec_fn=_default_sigint,
        **kwargs,
    )


def _smoke(*extra: str, model: str = "tdl_simplified") -> list[str]:
    return ["run", "--model", model, "--profile", "smoke", *extra]


#: The model of runs that are not stopped part way: what ends them is tested, not their
#: network, and resnet50 trains a smoke step in a third of tdl_simplified's time. A run that
#: is signalled after its first epoch keeps tdl_simplified, whose six epochs last long enough
#: to be caught in the middle (docs/testing.md, "Which model a test trains").
CHEAP = "resnet50"


def _runs(experiment: str = "visforce-smoke"):
    client = MlflowClient()
    exp = client.get_experiment_by_name(experiment)
    return [] if exp is None else client.search_runs([exp.experiment_id])


def _wait_for_epoch(timeout: float = 240.0):
    """The RUNNING run once it has logged its first epoch."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        for run in _runs():
            if run.info.status == "RUNNING" and "val_loss" in run.data.metrics:
                return run
        time.sleep(0.5)
    raise AssertionError("no run logged an epoch in time")


@pytest.mark.slow
def test_sigterm_leaves_a_killed_run_that_its_command_resumes(store):
    process = _bench(*_smoke("--set", "epochs=6"))
    run = _wait_for_epoch()
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 143, err
    ended = MlflowClient().get_run(run.info.run_id)
    assert ended.info.status == "KILLED"
    assert "SIGTERM" in ended.data.tags["bench.error"]
    assert f"--resume {run.info.run_id}" in err and "Traceback" not in err
    # The recorded command continues it, and a finished resumed run drops its error tag.
    command = ended.data.tags["bench.resume_command"].split()
    assert command[:2] == ["bench", "run"] and "epochs=6" in command
    # Run as the `bench` script runs it (its process is not what is tested here).
    assert main(command[1:]) == 0
    done = MlflowClient().get_run(run.info.run_id)
    assert done.info.status == "FINISHED" and "bench.error" not in done.data.tags
    steps = [m.step for m in MlflowClient().get_metric_history(run.info.run_id, "val_loss")]
    assert sorted(set(steps)) == list(range(6))


@pytest.mark.slow
def test_sigkill_is_found_stale_and_resumed(store, capsys):
    process = _bench(*_smoke("--set", "epochs=4"))
    run = _wait_for_epoch()
    process.kill()
    process.wait(timeout=30)
    assert MlflowClient().get_run(run.info.run_id).info.status == "RUNNING"  # nobody marked it
    assert main(["runs"]) == 0
    assert "mark it with --stale" in capsys.readouterr().out
    assert main(["runs", "--stale"]) == 0
    out = capsys.readouterr().out
    assert f"STALE   {run.info.run_id}" in out and f"--resume {run.info.run_id}" in out
    stale = MlflowClient().get_run(run.info.run_id)
    assert stale.info.status == "KILLED" and "process gone" in stale.data.tags["bench.error"]
    config = harness.resolve_config("tdl_simplified", profile="smoke", sets={"epochs": 4})
    outcome = harness.run(config, resume=run.info.run_id, progress=False)
    resumed = MlflowClient().get_run(outcome.run_id)
    assert resumed.info.status == "FINISHED" and "bench.error" not in resumed.data.tags


@pytest.mark.slow
def test_a_dead_running_run_is_marked_by_the_next_run(store):
    config = harness.resolve_config(CHEAP, profile="smoke")
    chash = identity.run_identity(config).config_hash
    client = MlflowClient()
    exp_id = harness.experiment_id("visforce-smoke")
    ghost = client.create_run(exp_id, tags={"bench.config_hash": chash, "bench.pid": "999999",
                                            "bench.host": socket.gethostname()})  # fmt: skip
    harness.run(config, progress=False)
    assert client.get_run(ghost.info.run_id).info.status == "KILLED"


@pytest.mark.slow
def test_two_first_runs_on_a_new_store_both_finish(new_store):
    first = _bench(*_smoke("--seed", "1", model=CHEAP))
    second = _bench(*_smoke("--seed", "2", model=CHEAP))
    results = [p.communicate(timeout=600) for p in (first, second)]
    for process, (_, err) in zip((first, second), results):
        assert process.returncode == 0, err
        assert "Traceback" not in err
    runs = _runs()
    assert sorted(r.data.tags["bench.seed"] for r in runs) == ["1", "2"]
    assert all(r.info.status == "FINISHED" for r in runs)


@pytest.mark.slow
def test_identical_configurations_at_once_train_once(store):
    first, second = _bench(*_smoke(model=CHEAP)), _bench(*_smoke(model=CHEAP))
    outs = [p.communicate(timeout=600) for p in (first, second)]
    assert [p.returncode for p in (first, second)] == [0, 0], outs
    (run,) = _runs()  # one FINISHED run, not two
    assert run.info.status == "FINISHED"
    assert sum("(reused)" in out for out, _ in outs) == 1


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--set", "epochs=abc"], "epochs must be an integer"),
        (["--set", "lr=abc"], "lr must be a finite number"),
        (["--set", "epochs=1.5"], "epochs must be an integer"),
        (["--set", "lr=inf"], "lr must be a finite number"),
        (["--set", "amp=fp8"], "amp must be one of off, bf16, fp16"),
        (["--set", "threads=0"], "threads must be an integer >= 1"),
        (["--seed", "-1"], "seed must be an integer >= 0, got -1"),
        (["--window", "0"], "window must be an integer in [1, 32], got 0"),
        (["--set", "dropout=1"], "dropout must be a finite number in [0, 1)"),
        (["--split", "condition:object"], "split must be random, grouped or condition"),
    ],
)
def test_bad_values_exit_2_before_any_run(store, capsys, argv, named):
    assert main(_smoke(*argv)) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err
    assert _runs() == []


def test_thread_count_is_part_of_the_configuration(store, monkeypatch):
    one = harness.resolve_config("tdl_simplified", profile="smoke", sets={"threads": 1})
    two = harness.resolve_config("tdl_simplified", profile="smoke", sets={"threads": 2})
    assert config_hash(one, data_hash="d", code="c") != config_hash(two, data_hash="d", code="c")
    # smoke and quick fix one thread (the same numbers on any machine, immune to a busy
    # neighbour); the paper profile takes OMP_NUM_THREADS, else the cores this process may use.
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert harness.resolve_config("tdl_simplified", profile="smoke").threads == 1
    assert harness.resolve_config("tdl_simplified", profile="quick").threads == 1
    assert harness.resolve_config("tdl_simplified", profile="paper").threads == 2


@pytest.mark.slow
@pytest.mark.server
@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT])
def test_bench_ui_leaves_no_server_behind(store, stop):
    port = free_port()
    ui = _bench("ui", "--port", str(port), "--workers", "1")
    deadline = time.time() + 300
    while True:
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2)
            break
        except OSError:
            assert time.time() < deadline and ui.poll() is None, ui.communicate()
            time.sleep(0.5)
    family = psutil.Process(ui.pid).children(recursive=True)
    try:
        assert family  # the server runs in child processes
        ui.send_signal(stop)
        ui.communicate(timeout=60)
        gone, alive = psutil.wait_procs(family, timeout=30)
        assert alive == []
    finally:  # never leave a server behind, even when the test fails
        for process in [psutil.Process(ui.pid), *family] if ui.poll() is None else family:
            try:
                process.kill()
            except psutil.NoSuchProcess:
                pass
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2)


# --------------------------------------------------------------------------- the suite's counting


def _faults_module():
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "faults.py"
    spec = importlib.util.spec_from_file_location("faults", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["faults"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


faults = _faults_module()


def _files(folder: Path, names) -> Path:
    for name in names:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(f"{name}\n")
    return folder


def _finished_run(client, exp_id: str, tmp_path: Path) -> str:
    """A FINISHED run with everything a table needs: val_loss twice, test_r2 once, the six
    run artifacts, a split manifest and a READY force model with two files (9 artifacts)."""
    run_id = client.create_run(exp_id).info.run_id
    for step, value in enumerate((0.4, 0.3)):
        client.log_metric(run_id, "val_loss", value, step=step)
    client.log_metric(run_id, "test_r2", 0.5)
    files = _files(tmp_path / "run", [*faults.RUN_ARTIFACTS, "split/manifest.csv"])
    for name in ("config.json", "predictions.csv", "trace.csv", "loss_curve.png", "trace.png"):
        client.log_artifact(run_id, str(files / name))
    client.log_artifact(run_id, str(files / "model" / "state_dict.pt"), "model")
    client.log_artifact(run_id, str(files / "split" / "manifest.csv"), "split")
    from mlflow.entities import LoggedModelOutput

    model = client.create_logged_model(exp_id, name="force_model", source_run_id=run_id)
    client.log_model_artifacts(model.model_id, str(_files(tmp_path / "m", faults.MODEL_ARTIFACTS)))
    client.finalize_logged_model(model.model_id, "READY")
    client.log_outputs(run_id, [LoggedModelOutput(model.model_id, step=0)])
    client.set_terminated(run_id, "FINISHED")
    return run_id


def test_a_store_is_counted_and_two_counts_compared(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert faults.snapshot(uri) == faults.Snapshot("absent", {})
    assert not (tmp_path / "mlflow.db").exists()  # counting creates no store
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("tiny", artifact_location=str(tmp_path / "artifacts"))
    done = _finished_run(client, exp_id, tmp_path)
    killed = client.create_run(exp_id).info.run_id
    client.log_metric(killed, "val_loss", 0.9, step=0)
    client.log_artifact(killed, str(_files(tmp_path / "k", ["partial.csv"]) / "partial.csv"))
    client.set_terminated(killed, "KILLED")

    before = faults.snapshot(uri)
    assert before.counts() == {"FINISHED": 1, "KILLED": 1, "metric values": 4, "artifacts": 10}
    assert before.describe() == "1 FINISHED, 1 KILLED; 4 metric values; 10 artifacts"
    assert faults.missing_artifacts(before.runs[done]) == []
    assert faults.losses(before, before) == []

    # A new FINISHED run without artifacts, a changed value, a deleted file, a state change.
    bare = client.create_run(exp_id).info.run_id
    client.set_terminated(bare, "FINISHED")
    client.log_metric(done, "test_r2", 0.25)
    (tmp_path / "artifacts" / done / "artifacts" / "trace.png").unlink()
    client.set_terminated(killed, "FAILED")
    after = faults.snapshot(uri)
    assert after.counts() == {"FINISHED": 2, "FAILED": 1, "metric values": 5, "artifacts": 9}
    model = faults.MODEL_ARTIFACTS
    assert sorted(faults.losses(before, after)) == sorted([
        f"run {done}: test_r2 changed from 0.5 to 0.25",
        f"run {done}: artifact trace.png is gone",
        f"run {killed} went from KILLED to FAILED",
        f"FINISHED run {done} lacks trace.png",
        f"FINISHED run {bare} lacks {', '.join(faults.RUN_ARTIFACTS)}, split/, a READY force "
        f"model with {', '.join(model)}",
    ])  # fmt: skip
    # A run resumed to FINISHED loses nothing; a run gone is lost.
    client.set_terminated(killed, "FINISHED")
    resumed = faults.snapshot(uri)
    assert f"run {killed} went from FAILED to FINISHED" not in faults.losses(after, resumed)
    client.delete_run(bare)
    assert f"run {bare} (FINISHED) is gone" in faults.losses(after, faults.snapshot(uri))


def test_a_store_that_does_not_open_is_a_loss(tmp_path):
    (tmp_path / "mlflow.db").write_bytes(b"not a database" * 100)
    broken = faults.snapshot(f"sqlite:///{tmp_path}/mlflow.db")
    assert broken.store.startswith("does not open") and broken.runs == {}
    assert faults.losses(faults.Snapshot("opens", {}), broken) == [f"the store {broken.store}"]


def test_a_cloned_store_names_its_own_folder(tmp_path):
    db = tmp_path / "store.db"
    with sqlite3.connect(db) as con:
        con.execute("CREATE TABLE runs (id INTEGER, artifact_uri TEXT, note VARCHAR(20))")
        con.execute("INSERT INTO runs VALUES (1, '/tmp/t/template/mlruns/1', 'template')")
        con.execute("INSERT INTO runs VALUES (2, 'file:///tmp/t/template/x', NULL)")
    faults._relocate(db, "/tmp/t/template", "/tmp/t/fault")
    with sqlite3.connect(db) as con:
        rows = con.execute("SELECT * FROM runs ORDER BY id").fetchall()
    assert rows == [(1, "/tmp/t/fault/mlruns/1", "template"), (2, "file:///tmp/t/fault/x", None)]


def test_an_export_renamed_for_a_hostile_import_names_the_new_run_everywhere(tmp_path):
    old, new = "a" * 32, "f" * 32
    (tmp_path / old).mkdir()
    (tmp_path / old / "run.json").write_text(json.dumps({"run_id": old, "params": {}}))
    (tmp_path / "index.csv").write_text(f"run_id,experiment\n{old},visforce-smoke\n")
    faults._renamed(tmp_path, old, new)
    assert [p.name for p in tmp_path.iterdir() if p.is_dir()] == [new]
    assert json.loads((tmp_path / new / "run.json").read_text())["run_id"] == new
    assert (tmp_path / "index.csv").read_text() == f"run_id,experiment\n{new},visforce-smoke\n"
    # A store that holds a file with the marker is found; one without it is not.
    store = faults.Store(tmp_path / "store")
    (store.root / "mlruns" / "1").mkdir(parents=True)
    (store.root / "mlflow.db").write_bytes(b"nothing here")
    assert not faults._stored_bytes_hold(store, faults._SECRET)
    (store.root / "mlruns" / "1" / "config.json").write_text(faults._SECRET)
    assert faults._stored_bytes_hold(store, faults._SECRET)
