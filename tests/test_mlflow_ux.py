"""What the MLflow UI shows of a run: a name that says what differs from the profile, a
description, the dataset as a run input (the runs table's Dataset column), an experiment
description, and the UI address that `bench ui` prints."""

from __future__ import annotations

import dataclasses
import http.server
import json
import threading
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from postgres import free_port  # tests/postgres.py

from bench.cli import main
from bench.commands import run as run_commands
from bench.lifecycle import describe, harness
from bench.recipe.profiles_text import PROFILE_DESCRIPTIONS


@pytest.mark.slow
def test_ablation_run_is_named_described_and_has_its_dataset(store):
    argv = ["run", "--model", "tdl_full", "--profile", "smoke", "--set", "pathways=scene",
            "--set", "augment=false"]  # fmt: skip
    assert main(argv) == 0
    client = MlflowClient()
    experiment = client.get_experiment_by_name("visforce-smoke")
    (found,) = client.search_runs([experiment.experiment_id])
    run = client.get_run(found.info.run_id)
    name, tags = run.info.run_name, run.data.tags
    assert name.startswith("tdl_full-smoke-w32-s0-"), name
    assert "pathways=scene" in name and "augment=False" in name, name
    note = tags["mlflow.note.content"]
    assert "smoke" in note and PROFILE_DESCRIPTIONS["smoke"] in note
    assert tags["bench.data_hash"] in note and tags["bench.resume_command"] in note
    assert "pathways=scene" in note and "augment=False" in note
    (dataset_input,) = run.inputs.dataset_inputs
    dataset = dataset_input.dataset
    assert dataset.name == tags["bench.data_name"] == "synthetic-smoke"
    assert dataset.digest == tags["bench.data_hash"][:16]
    recorded = json.loads(
        Path(client.download_artifacts(run.info.run_id, "config.json")).read_text()
    )
    assert dataset.source_type == "local"
    assert json.loads(dataset.source) == {"uri": recorded["data"]["path"]}
    input_tags = {tag.key: tag.value for tag in dataset_input.tags}
    assert input_tags["mlflow.data.context"] == "random"
    assert input_tags["bench.data_hash"] == tags["bench.data_hash"]
    described = client.get_experiment(experiment.experiment_id).tags
    assert "smoke" in described["mlflow.note.content"]
    assert described["mlflow.experimentKind"] == "custom_model_development"
    page = run_commands._ui_url("http://127.0.0.1:5000", "visforce-smoke", local=True)
    assert page == (
        f"http://127.0.0.1:5000/#/experiments/{experiment.experiment_id}"
        "?workflowType=machine_learning"
    )


def _config(model: str = "tdl_full", **kwargs):
    return harness.resolve_config(model, profile="smoke", **kwargs)


def test_run_names_show_what_differs_from_the_profile():
    assert describe.run_name(_config("tdl_simplified")) == "tdl_simplified-smoke-w32-s0"
    ablation = _config(sets={"pathways": "scene", "augment": False})
    assert describe.run_name(ablation) == "tdl_full-smoke-w32-s0-pathways=scene-augment=False"
    # A setting equal to the profile's, and threads, say nothing; a split other than random does.
    other = _config(seed=2, split="condition:object=sponge", sets={"threads": 2, "epochs": 2})
    assert describe.run_name(other) == "tdl_full-smoke-w32-s2-split=condition:object=sponge"


def test_a_very_long_run_name_is_cut_to_mlflows_limit_and_stays_distinct():
    base = _config()
    many = {f"argument_{i}": "v" * 30 for i in range(20)}
    long = dataclasses.replace(base, model_args=many)
    other = dataclasses.replace(base, model_args={**many, "argument_19": "w" * 30})
    names = [describe.run_name(long), describe.run_name(other)]
    assert all(len(name) <= 250 for name in names) and names[0] != names[1]
    assert names[0].startswith("tdl_full-smoke-w32-s0-argument_0=" + "v" * 30 + "-")
    assert "more-" in names[0]


def _no_server(*args, **kwargs):
    raise AssertionError("bench ui started a server although a tracking server serves the UI")


def test_bench_ui_with_a_tracking_server_prints_its_url_and_starts_nothing(monkeypatch, capsys):
    class Answer(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # the REST call that finds an experiment's id by its name
            known = "get-by-name" in self.path and "visforce-quick" in self.path
            self.send_response(200 if known else 404)
            self.end_headers()
            self.wfile.write(json.dumps({"experiment": {"experiment_id": "7"}}).encode())

        def log_message(self, *args):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Answer)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        uri = f"http://127.0.0.1:{server.server_port}"
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
        monkeypatch.setattr("subprocess.Popen", _no_server)
        assert main(["ui"]) == 0
    finally:
        server.shutdown()
        server.server_close()
    assert f"{uri}/#/experiments/7?workflowType=machine_learning" in capsys.readouterr().out


def test_bench_ui_with_a_tracking_server_that_is_down_prints_the_experiments_list(
    monkeypatch, capsys
):
    uri = f"http://127.0.0.1:{free_port()}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setattr("subprocess.Popen", _no_server)
    assert main(["ui", "--port", "5999"]) == 0
    assert f"{uri}/#/experiments?workflowType=machine_learning" in capsys.readouterr().out


def test_dataset_input_survives_a_racing_run(monkeypatch):
    """Two runs logging the same new dataset at once collide in the store (a unique-key
    error); the retry links the dataset, and a lasting failure never fails the run."""
    import mlflow

    calls, tags = [], {}
    monkeypatch.setattr(describe.time, "sleep", lambda seconds: None)
    monkeypatch.setattr(mlflow, "set_tag", lambda key, value: tags.__setitem__(key, value))

    def collide_once(dataset, context=None, tags=None):
        calls.append(context)
        if len(calls) == 1:
            raise RuntimeError('duplicate key value violates unique constraint "dataset_pk"')

    monkeypatch.setattr(mlflow, "log_input", collide_once)
    describe.log_dataset_input("dataset", "random", "c0ffee")
    assert calls == ["random", "random"] and "bench.dataset_input_error" not in tags

    def always(dataset, context=None, tags=None):
        raise RuntimeError("store down")

    monkeypatch.setattr(mlflow, "log_input", always)
    describe.log_dataset_input("dataset", "random", "c0ffee", attempts=3)
    assert tags["bench.dataset_input_error"] == "RuntimeError: store down"


class _RacedClient:
    """An MLflow client whose experiment another process tags between our read and our
    write, as four runs starting at once in a new experiment do on PostgreSQL."""

    def __init__(self, winner: dict[str, str] | None):
        self.tags: dict[str, str] = {}
        self.winner, self.writes = winner, []

    def get_experiment(self, exp_id):
        return type("Experiment", (), {"tags": dict(self.tags)})()

    def set_experiment_tag(self, exp_id, key, value):
        from mlflow.exceptions import MlflowException

        self.writes.append(key)
        if self.winner is not None:
            self.tags.update(self.winner)
        raise MlflowException('duplicate key value violates unique constraint "experiment_tag_pk"')


def test_an_experiment_tag_lost_to_a_racing_run_keeps_the_winners():
    from mlflow.exceptions import MlflowException

    raced = _RacedClient(winner={"mlflow.note.content": "the other run's"})
    describe.tag_experiment_once(raced, "1", {}, "mlflow.note.content", "ours")
    assert raced.tags == {"mlflow.note.content": "the other run's"}
    assert raced.writes == ["mlflow.note.content"]
    # Already tagged: nothing is written.
    describe.tag_experiment_once(raced, "1", raced.tags, "mlflow.note.content", "ours")
    assert raced.writes == ["mlflow.note.content"]
    # A failure that leaves the tag unset is not swallowed.
    with pytest.raises(MlflowException, match="duplicate key"):
        describe.tag_experiment_once(_RacedClient(winner=None), "1", {}, "mlflow.note.content", "x")


def test_bench_ui_passes_its_workers_to_mlflow_and_refuses_zero(store, monkeypatch, capsys):
    started = []

    class Finished:  # the server, as `server_process_group` sees it: exits at once
        pid = 0

        def __init__(self, command, **kwargs):
            started.append(command)

        def wait(self, timeout=None):
            return 0

    monkeypatch.setattr("subprocess.Popen", Finished)
    monkeypatch.setattr("os.killpg", lambda pid, sig: None)
    assert main(["ui", "--port", "5998", "--workers", "2"]) == 0
    (command,) = started
    assert command[command.index("--workers") + 1] == "2"
    assert command[command.index("--port") + 1] == "5998"
    assert main(["ui", "--port", "5998"]) == 0
    assert "--workers" not in started[1]  # MLflow's own default
    assert main(["ui", "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err


def test_bench_ui_starts_mlflow_without_its_job_runner_unless_the_environment_asks(
    store, monkeypatch
):
    environments = []

    class Finished:  # the server, as `server_process_group` sees it: exits at once
        pid = 0

        def __init__(self, command, env=None, **kwargs):
            environments.append(env)

        def wait(self, timeout=None):
            return 0

    monkeypatch.setattr("subprocess.Popen", Finished)
    monkeypatch.setattr("os.killpg", lambda pid, sig: None)
    monkeypatch.delenv("MLFLOW_SERVER_ENABLE_JOB_EXECUTION", raising=False)
    monkeypatch.setenv("VISFORCE_MARK", "kept")
    assert main(["ui", "--port", "5998"]) == 0
    assert environments[0]["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "false"
    assert environments[0]["VISFORCE_MARK"] == "kept"  # the rest of the environment passes
    monkeypatch.setenv("MLFLOW_SERVER_ENABLE_JOB_EXECUTION", "true")  # the user's own wins
    assert main(["ui", "--port", "5998"]) == 0
    assert environments[1]["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "true"
