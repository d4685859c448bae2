"""A run whose loss stops being a number ends FAILED with one line saying where, not with a
traceback; any other error keeps its traceback."""

from __future__ import annotations

import math
import pickle

import pytest
import torch
import torch.nn as nn
from mlflow.tracking import MlflowClient

import bench.recipe.train
from bench.cli import main
from bench.data.normalize import ImageStats
from bench.recipe.runtime import Runtime
from bench.recipe.train import TrainingDiverged, train_one_epoch


def _only_run():
    client = MlflowClient()
    (run,) = client.search_runs([client.get_experiment_by_name("visforce-smoke").experiment_id])
    return run


def test_the_error_names_epoch_batch_and_loss_and_survives_pickling():
    err = TrainingDiverged(2, 7, float("inf"))
    assert str(err) == "training diverged at epoch 2, batch 7: loss inf (try a lower lr)"
    assert isinstance(err, FloatingPointError)
    back = pickle.loads(pickle.dumps(err))  # a submitit job hands its error back pickled
    assert (back.epoch, back.batch, back.loss, str(back)) == (2, 7, math.inf, str(err))


class _NanOnSecondCall(nn.Module):
    """A model whose second forward pass returns NaN: a loss that diverges at batch 2."""

    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(3, 1)
        self.calls = 0

    def forward(self, clips):
        self.calls += 1
        out = torch.sigmoid(self.linear(clips.flatten(1))).squeeze(1)
        return out * float("nan") if self.calls == 2 else out


def test_train_one_epoch_reports_the_epoch_and_batch_that_diverged():
    model = _NanOnSecondCall()
    batch = {"clip": torch.zeros(2, 3, 1, 1, 1, dtype=torch.uint8), "target": torch.ones(2)}
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    stats = ImageStats((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    with pytest.raises(TrainingDiverged) as caught:
        train_one_epoch(model, [batch, batch, batch], optimizer, Runtime.create("cpu"), stats,
                        None, torch.Generator(), epoch=4, progress=False)  # fmt: skip
    # epoch 4 counted from 0 is the fifth; the third batch was never reached.
    assert (caught.value.epoch, caught.value.batch) == (5, 2)
    assert math.isnan(caught.value.loss) and model.calls == 2


def test_a_diverging_run_fails_with_one_line_and_exit_status_1(store, capsys):
    """lr=1e9 makes VGG19's loss NaN within the first epoch of the smoke profile. In this
    process (`bench.cli.main`, what the `bench` script calls and whose status it exits
    with): a traceback would raise out of `main` instead of returning 1."""
    status = main(["run", "--model", "vgg19", "--profile", "smoke", "--set", "lr=1e9"])
    stderr = capsys.readouterr().err
    assert status == 1, stderr[-3000:]
    assert "Traceback" not in stderr
    run = _only_run()
    assert run.info.status == "FAILED"
    error = run.data.tags["bench.error"]
    assert error.startswith("training diverged at epoch 1, batch ") and "loss nan" in error
    failed = [line for line in stderr.splitlines() if "FAILED" in line]
    assert failed == [f"run {run.info.run_id} FAILED: {error}"]


def test_any_other_error_keeps_its_traceback_and_type(store, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("boom in the loop")

    monkeypatch.setattr(bench.recipe.train, "train_one_epoch", boom)
    with pytest.raises(RuntimeError, match="boom in the loop"):
        main(["run", "--model", "vgg19", "--profile", "smoke", "--set", "epochs=1"])
    run = _only_run()
    assert run.info.status == "FAILED"
    assert run.data.tags["bench.error"] == "RuntimeError: boom in the loop"
