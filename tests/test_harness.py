"""`bench run` end to end on the smoke profile, against a temporary SQLite tracking store: one
for the module (`module_store`), so the smoke dataset is generated once."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient
from sklearn.metrics import mean_absolute_error, mean_squared_error, r2_score

from bench.cli import main
from bench.lifecycle import harness
from bench.recipe.timing import model_summary

pytestmark = pytest.mark.slow


def _run(*extra: str) -> int:
    return main(["run", "--model", "tdl_simplified", "--profile", "smoke", *extra])


def _runs(experiment: str = "visforce-smoke"):
    client = MlflowClient()
    exp = client.get_experiment_by_name(experiment)
    return client.search_runs([exp.experiment_id], order_by=["attributes.start_time ASC"])


def test_run_logs_everything_and_metrics_match_predictions(module_store, capsys):
    assert _run() == 0
    out = capsys.readouterr().out
    (run,) = _runs()
    assert run.info.status == "FINISHED" and run.info.run_id in out
    tags, params, metrics = run.data.tags, run.data.params, run.data.metrics
    for tag in (
        "bench.model",
        "bench.profile",
        "bench.config_hash",
        "bench.split_hash",
        "bench.data_hash",
        "bench.git_commit",
        "bench.device",
        "bench.torch_version",
        "bench.cpu_kernels",
        "bench.libraries",
    ):
        assert tags.get(tag), tag
    # The smoke profile pins the x86-64 floor (bench.recipe.kernels), and the run computed with it.
    assert tags["bench.cpu_kernels"] == "aten AVX2; onednn AVX2" and params["cpu_isa"] == "avx2"
    assert tags["bench.cpu"]
    assert tags["bench.libraries"].startswith("python ") and "; torch " in tags["bench.libraries"]
    assert tags["bench.model"] == "tdl_simplified" and tags["bench.profile"] == "smoke"
    assert params["window"] == "32" and params["batch_size"] == "8" and params["epochs"] == "2"
    for name in (
        "test_rmse",
        "test_mae",
        "test_mse",
        "test_r2",
        "test_rmse_newton",
        "test_mae_newton",
        "test_r2_papercup",
        "test_r2_sponge",
        "test_r2_stapler",
        "test_r2_tube",
        "infer_ms_per_sample_b1",
        "infer_ms_per_sample_b32",
        "train_samples_per_s",
        "params",
        "gflops_per_clip",
    ):
        assert np.isfinite(metrics[name]), name
    # The same GFLOPs as `bench list` reports for the smoke size.
    summary = model_summary("tdl_simplified", window=32, image_size=32, width=0.125)
    assert metrics["gflops_per_clip"] == pytest.approx(summary["gflops"])
    assert metrics["params"] == summary["params"]
    client = MlflowClient()
    history = client.get_metric_history(run.info.run_id, "val_loss")
    assert [m.step for m in history] == [0, 1]
    for name in ("train_loss", "val_rmse", "val_r2", "epoch_seconds"):
        assert len(client.get_metric_history(run.info.run_id, name)) == 2
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {
        "config.json",
        "predictions.csv",
        "loss_curve.png",
        "trace.png",
        "split",
        "model",
    } <= artifacts

    local = client.download_artifacts(run.info.run_id, "predictions.csv", str(module_store))
    pred = pd.read_csv(local)
    assert list(pred.columns) == [
        "condition",
        "object",
        "angle",
        "lux",
        "frame",
        "y_true",
        "y_pred",
        "y_true_newton",
        "y_pred_newton",
    ]
    assert len(pred) == metrics["n_test"]
    assert metrics["test_mse"] == pytest.approx(
        mean_squared_error(pred.y_true, pred.y_pred), rel=1e-9
    )
    assert metrics["test_rmse"] == pytest.approx(
        np.sqrt(mean_squared_error(pred.y_true, pred.y_pred)), rel=1e-9
    )
    assert metrics["test_mae"] == pytest.approx(
        mean_absolute_error(pred.y_true, pred.y_pred), rel=1e-9
    )
    assert metrics["test_r2"] == pytest.approx(r2_score(pred.y_true, pred.y_pred), rel=1e-9)
    sponge = pred[pred.object == "sponge"]
    assert metrics["test_r2_sponge"] == pytest.approx(
        r2_score(sponge.y_true, sponge.y_pred), rel=1e-9
    )
    assert metrics["test_rmse_newton"] == pytest.approx(
        np.sqrt(mean_squared_error(pred.y_true_newton, pred.y_pred_newton)), rel=1e-9
    )
    config = json.loads(
        open(client.download_artifacts(run.info.run_id, "config.json", str(module_store))).read()
    )
    assert config["config_hash"] == tags["bench.config_hash"]
    assert config["split"]["sha256"] == tags["bench.split_hash"]


def test_repeat_reuses_and_force_reproduces_exactly(module_store, capsys):
    before = _runs()
    assert _run() == 0
    assert "reused" in capsys.readouterr().out
    assert len(_runs()) == len(before)  # nothing trained

    assert _run("--force") == 0
    runs = _runs()
    assert len(runs) == len(before) + 1
    first, forced = runs[0].data.metrics, runs[-1].data.metrics
    for name in ("test_rmse", "test_mae", "test_mse", "test_r2", "test_r2_sponge"):
        assert forced[name] == first[name], name  # to the last digit on the CPU
    assert runs[-1].data.tags["bench.config_hash"] == runs[0].data.tags["bench.config_hash"]


def test_interrupted_run_is_not_finished_and_resume_finishes(module_store, monkeypatch):
    import bench.recipe.train

    real = bench.recipe.train.train_one_epoch
    calls = {"n": 0}

    def interrupt_second_epoch(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(bench.recipe.train, "train_one_epoch", interrupt_second_epoch)
    config = harness.resolve_config("tdl_simplified", profile="smoke", seed=7)
    with pytest.raises(KeyboardInterrupt):
        harness.run(config, progress=False)
    interrupted = _runs()[-1]
    assert interrupted.info.status == "KILLED"
    assert (
        "bench.test_r2" not in interrupted.data.metrics
        and "test_r2" not in interrupted.data.metrics
    )
    assert len(MlflowClient().get_metric_history(interrupted.info.run_id, "val_loss")) == 1
    # A new command does not reuse the unfinished run ...
    assert (
        harness.find_finished_run(
            interrupted.info.experiment_id, interrupted.data.tags["bench.config_hash"]
        )
        is None
    )
    monkeypatch.setattr(bench.recipe.train, "train_one_epoch", real)
    # ... and --resume continues it from the checkpoint of epoch 1.
    outcome = harness.run(config, resume=interrupted.info.run_id, progress=False)
    assert outcome.run_id == interrupted.info.run_id and outcome.status == "FINISHED"
    resumed = MlflowClient().get_run(interrupted.info.run_id)
    assert resumed.info.status == "FINISHED"
    assert [m.step for m in MlflowClient().get_metric_history(resumed.info.run_id, "val_loss")] == [
        0,
        1,
    ]


def test_bad_input_fails_before_training(module_store, capsys):
    before = len(_runs())
    assert _run("--set", "no_such_key=1") == 2
    err = capsys.readouterr().err
    assert "no_such_key" in err and "train_fraction" in err  # names the key and lists known ones
    assert main(["run", "--model", "no_such_model", "--profile", "smoke"]) == 2
    err = capsys.readouterr().err
    assert "no_such_model" in err and "tdl_simplified" in err
    assert (
        _run("--set", "alpha=64") == 2
    )  # the scene pathway would get no frame of a 32-frame window
    err = capsys.readouterr().err
    assert "64" in err and "32" in err
    assert _run("--set", "train_fraction=1.5") == 2
    assert "train_fraction" in capsys.readouterr().err
    assert len(_runs()) == before  # no MLflow run was even started


def test_bench_time_logs_a_timing_run(module_store, capsys):
    argv = ["time", "--model", "tdl_simplified", "--image-size", "32", "--width", "0.125"]
    assert main([*argv, "--batch-sizes", "1,2", "--repeats", "2", "--experiment", "t"]) == 0
    out = capsys.readouterr().out
    (run,) = _runs("t")
    assert run.info.run_id in out and run.data.tags["bench.kind"] == "timing"
    assert run.data.metrics["infer_ms_per_sample_b1"] > 0
    assert run.data.metrics["infer_ms_per_sample_b2"] > 0
    assert run.data.metrics["params"] == 152509  # tdl_simplified at width 0.125, 8-channel floor
    assert (run.data.params["amp"], run.data.params["channels_last"]) == ("off", "False")
    assert main([*argv, "--set", "alpha=64"]) == 2  # impossible setting: refused, nothing logged
    assert "64" in capsys.readouterr().err and len(_runs("t")) == 1
    assert main([*argv, "--set", "amp=half"]) == 2  # checked as `bench run --set amp` is
    assert "amp must be one of off, bf16, fp16, got 'half'" in capsys.readouterr().err
    precision = ["--set", "amp=bf16", "--set", "channels_last=true", "--set", "alpha=8"]
    precision += ["--batch-sizes", "1", "--repeats", "1", "--experiment", "t"]
    assert main([*argv, *precision]) == 0
    bf16 = next(r for r in _runs("t") if r.info.run_id != run.info.run_id)
    assert (bf16.data.params["amp"], bf16.data.params["channels_last"]) == ("bf16", "True")
    assert bf16.data.params["model_args.alpha"] == "8"  # the rest of --set: model arguments
