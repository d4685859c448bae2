"""A run outlives its tracking store going away (bench.store.outage): the epochs the store did
not take are kept and written when it answers, a store that never returns leaves the run in a
known state, and `--resume` writes the epochs the checkpoint holds and the store lacks."""

from __future__ import annotations

import socket

import pytest
from mlflow.entities import Metric
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import BAD_REQUEST, INVALID_PARAMETER_VALUE
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.lifecycle import harness
from bench.store.outage import EpochLog, StoreUnreachable, is_unreachable


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _down(what: str = "log-batch") -> MlflowException:
    """What MLflow's REST client raises once its retries against a stopped server are spent."""
    return MlflowException(
        f"API request to http://127.0.0.1:5000/api/2.0/mlflow/runs/{what} failed with exception "
        "HTTPConnectionPool(host='127.0.0.1', port=5000): Max retries exceeded with url: "
        f"/api/2.0/mlflow/runs/{what} (Caused by NewConnectionError(... Connection refused))"
    )


def test_a_real_unanswered_request_counts_as_unreachable_and_a_refusal_does_not(monkeypatch):
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "5")
    client = MlflowClient(tracking_uri=f"http://127.0.0.1:{_closed_port()}")
    with pytest.raises(Exception) as raised:
        client.get_experiment_by_name("visforce-smoke")
    assert is_unreachable(raised.value)
    refused = MlflowException("Max retries exceeded? no: bad value", error_code=BAD_REQUEST)
    assert not is_unreachable(refused)
    assert not is_unreachable(ValueError("Connection refused"))  # not the store's error
    assert is_unreachable(StoreUnreachable("gone"))


class _Client:
    """A client whose store is down for the first `down` writes, then answers."""

    def __init__(self, down: int, logged_steps=()):
        self.down, self.calls, self.written = down, 0, []
        self.logged_steps = list(logged_steps)

    def log_batch(self, run_id, metrics=(), **kwargs):
        self.calls += 1
        if self.calls <= self.down:
            raise _down()
        self.written.append([(m.key, m.value, m.step) for m in metrics])

    def get_metric_history(self, run_id, key):
        return [Metric(key, 0.5, 0, step) for step in self.logged_steps]


def test_epochs_the_store_missed_are_written_in_order_when_it_answers():
    said = []
    log = EpochLog("r1", client=_Client(down=2), say=said.append)
    assert log.log(0, {"val_loss": 0.4}) is False  # write 1 is not answered
    assert log.log(1, {"val_loss": 0.3}) is False  # write 2 (epoch 0, still first) neither
    assert [step for step, _, _ in log.pending] == [0, 1]
    assert log.log(2, {"val_loss": 0.2}) is True  # writes 3, 4 and 5 take epochs 0, 1, 2
    assert log.client.written == [[("val_loss", 0.4, 0)], [("val_loss", 0.3, 1)],
                                  [("val_loss", 0.2, 2)]]  # fmt: skip
    assert log.pending == []
    # One warning for the outage (naming the first epoch kept), one line when it is over.
    assert len(said) == 2 and "epoch 1's metrics are kept" in said[0]
    assert "answers again" in said[1]


def test_a_store_that_does_not_come_back_is_named_with_the_epochs_kept():
    log = EpochLog("r2", client=_Client(down=10), say=lambda text: None)
    log.log(0, {"val_loss": 0.4})
    log.log(1, {"val_loss": 0.3})
    with pytest.raises(StoreUnreachable, match=r"epoch\(s\) 1, 2 of run r2"):
        log.flush()
    assert len(log.pending) == 2  # nothing dropped


def test_a_refusal_is_raised_at_once_and_nothing_is_dropped():
    class Refusing(_Client):
        def log_batch(self, run_id, metrics=(), **kwargs):
            raise MlflowException("bad metric", error_code=INVALID_PARAMETER_VALUE)

    log = EpochLog("r3", client=Refusing(down=0), say=lambda text: None)
    with pytest.raises(MlflowException, match="bad metric"):
        log.log(0, {"val_loss": 0.4})
    assert len(log.pending) == 1


def test_on_resume_the_epochs_the_store_lacks_are_put_back_once():
    client = _Client(down=0, logged_steps=[0, 2, 3])
    log = EpochLog("r4", client=client, say=lambda text: None)
    history = [{"epoch": e, "val_loss": 1.0 / (e + 1), "lr": 1e-3} for e in range(4)]
    assert log.add_missing(history) == 1
    assert log.add_missing(history) == 0  # already kept
    log.flush()
    assert client.written == [[("val_loss", 0.5, 1), ("lr", 1e-3, 1)]]


# --------------------------------------------------------------------------- a whole run


def _config(epochs: int = 3):
    return harness.resolve_config("resnet50", profile="smoke", sets={"epochs": epochs})


def _steps(run_id: str) -> list[int]:
    return sorted(m.step for m in MlflowClient().get_metric_history(run_id, "val_loss"))


@pytest.mark.slow
def test_a_run_whose_store_is_down_for_an_epoch_finishes_with_every_epoch(store, monkeypatch):
    real = MlflowClient.log_batch
    failures = iter([True])  # the first epoch's write fails; everything after is answered

    def flaky(self, run_id, metrics=(), params=(), tags=(), **kwargs):
        if metrics and any(m.key == "val_loss" for m in metrics) and next(failures, False):
            raise _down()
        return real(self, run_id, metrics=metrics, params=params, tags=tags, **kwargs)

    monkeypatch.setattr(MlflowClient, "log_batch", flaky)
    outcome = harness.run(_config(), progress=False)
    assert outcome.status == "FINISHED"
    assert _steps(outcome.run_id) == [0, 1, 2]


@pytest.mark.slow
def test_a_store_that_never_returns_leaves_a_running_run_that_resume_completes(
    store, monkeypatch, capsys
):
    real_batch, real_end = MlflowClient.log_batch, MlflowClient.set_terminated
    state = {"down": False}

    def batch(self, run_id, metrics=(), params=(), tags=(), **kwargs):
        # The store goes away once the first epoch is written, and stays away.
        if state["down"]:
            raise _down()
        if any(m.key == "val_loss" for m in metrics):
            state["down"] = True
        return real_batch(self, run_id, metrics=metrics, params=params, tags=tags, **kwargs)

    def terminated(self, run_id, status=None, end_time=None):
        if state["down"]:
            raise _down("update")
        return real_end(self, run_id, status, end_time)

    monkeypatch.setattr(MlflowClient, "log_batch", batch)
    monkeypatch.setattr(MlflowClient, "set_terminated", terminated)
    with pytest.raises(StoreUnreachable, match=r"epoch\(s\) 2, 3 of run"):
        harness.run(_config(), progress=False)
    err = capsys.readouterr().err
    assert "stays RUNNING there; its checkpoint is kept at" in err and "--resume" in err
    (run,) = MlflowClient().search_runs([harness.experiment_id("visforce-smoke")])
    assert run.info.status == "RUNNING" and _steps(run.info.run_id) == [0]

    # The store answers again. This test's process is alive, so the run is made to look as
    # a dead process's would; `bench runs --stale` ends it KILLED, and --resume finishes it
    # with the epochs its checkpoint holds (all three trained) written back.
    state["down"] = False
    monkeypatch.setattr(MlflowClient, "log_batch", real_batch)
    monkeypatch.setattr(MlflowClient, "set_terminated", real_end)
    MlflowClient().set_tag(run.info.run_id, "bench.pid", "999999")
    assert main(["runs", "--stale"]) == 0
    assert MlflowClient().get_run(run.info.run_id).info.status == "KILLED"
    outcome = harness.run(_config(), resume=run.info.run_id, progress=False)
    assert outcome.run_id == run.info.run_id and outcome.status == "FINISHED"
    assert _steps(run.info.run_id) == [0, 1, 2]
    assert "bench.error" not in MlflowClient().get_run(run.info.run_id).data.tags
