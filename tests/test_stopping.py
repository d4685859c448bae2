"""Training to a stated stopping rule: early stopping, the epoch budget, lr schedules, and
the anchor of TDL's sampling."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn as nn
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.lifecycle import harness
from bench.recipe.checkpoint import TrainState
from bench.recipe.train import build_schedule
from bench.registry import create_model

#: The model of the runs whose stopping, schedule and resume are tested, not their network:
#: resnet50 (a frame model) trains a smoke step in a third of tdl_simplified's time
#: (docs/testing.md, "Which model a test trains").
CHEAP = "resnet50"


def _record(epoch: int, val_loss: float) -> dict:
    return {"epoch": epoch, "val_loss": val_loss, "epoch_seconds": 1.0}


def test_stopping_rule_by_hand():
    model = nn.Linear(1, 1)
    state = TrainState()
    stops = []
    # min_delta 0.001: 0.3995 is no improvement on 0.4, nor are 0.41 and 0.42.
    for epoch, loss in enumerate([0.5, 0.4, 0.3995, 0.41, 0.42]):
        state.end_epoch(_record(epoch, loss), model, min_delta=0.001)
        stops.append(state.should_stop(patience=2, epochs=10))
    assert stops == [False, False, False, True, True]
    assert state.stopped_by == "rule" and state.best_epoch == 1 and state.best_val_loss == 0.4
    assert state.epoch == 5 and state.train_seconds == 5.0


def test_budget_ends_training_without_a_rule():
    state = TrainState()
    for epoch, loss in enumerate([0.5, 0.6, 0.7]):
        state.end_epoch(_record(epoch, loss), nn.Linear(1, 1), min_delta=0.0)
    assert not TrainState().should_stop(patience=0, epochs=3)
    assert state.should_stop(patience=0, epochs=3) and state.stopped_by == "budget"


def test_cosine_and_onecycle_schedules():
    config = harness.resolve_config("tdl_simplified", profile="smoke", sets={"epochs": 4})
    model = nn.Linear(1, 1)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    cosine = build_schedule(config.__class__(**{**config.to_dict(), "schedule": "cosine"}),
                            optimizer, batches_per_epoch=5)  # fmt: skip
    lrs = []
    for _ in range(4):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        cosine.scheduler.step()
    # lr_k = lr * (1 + cos(pi k / T)) / 2 with T = 4 epochs
    assert lrs == pytest.approx([1e-3 * (1 + math.cos(math.pi * k / 4)) / 2 for k in range(4)])
    onecycle = build_schedule(config.__class__(**{**config.to_dict(), "schedule": "onecycle"}),
                              torch.optim.Adam(model.parameters(), lr=1e-3), 5)  # fmt: skip
    assert onecycle.per_batch and onecycle.scheduler.total_steps == 4 * 5
    assert build_schedule(config, optimizer, 5) is None  # schedule "none"


@pytest.mark.slow
def test_a_run_logs_how_it_stopped_and_its_history_agrees(store):
    config = harness.resolve_config(
        CHEAP, profile="smoke", sets={"epochs": 6, "patience": 1, "min_delta": 0.0}
    )
    outcome = harness.run(config, progress=False)
    run = MlflowClient().get_run(outcome.run_id)
    losses = [m.value for m in sorted(MlflowClient().get_metric_history(run.info.run_id,
                                                                      "val_loss"),
                                      key=lambda m: m.step)]  # fmt: skip
    trained = int(run.data.metrics["epochs_trained"])
    assert trained == len(losses)
    best = min(range(len(losses)), key=losses.__getitem__)
    assert run.data.metrics["best_epoch"] == best
    # patience 1: it stops right after the first epoch that does not improve.
    worse = [i for i in range(1, len(losses)) if losses[i] >= min(losses[:i])]
    if worse:
        assert run.data.tags["bench.stopped_by"] == "rule" and trained == worse[0] + 1
        assert run.data.metrics["converged"] == 1.0
    else:
        assert run.data.tags["bench.stopped_by"] == "budget" and trained == 6


@pytest.mark.slow
def test_resume_with_a_schedule_reproduces_an_uninterrupted_run(store, monkeypatch):
    import bench.recipe.train

    sets = {"epochs": 3, "schedule": "onecycle"}
    config = harness.resolve_config(CHEAP, profile="smoke", sets=sets)
    whole = harness.run(config, progress=False).metrics
    real, calls = bench.recipe.train.train_one_epoch, {"n": 0}

    def interrupt_second(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(bench.recipe.train, "train_one_epoch", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        harness.run(config, force=True, progress=False)
    monkeypatch.setattr(bench.recipe.train, "train_one_epoch", real)
    client = MlflowClient()
    killed = [r for r in client.search_runs([harness.experiment_id("visforce-smoke")])
              if r.info.status == "KILLED"]  # fmt: skip
    resumed = harness.run(config, resume=killed[0].info.run_id, progress=False).metrics
    for name in ("test_r2", "test_rmse", "best_epoch"):
        assert resumed[name] == whole[name], name


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_a_table_continues_a_run_that_a_stop_cut_off(store, monkeypatch, capsys):
    """What a table's regeneration asks (`resume_killed`): a KILLED run of the configuration
    continues from its checkpoint as the same MLflow run, training only the epochs it had
    left; a checkpoint that fails its check is named and passed over."""
    import bench.recipe.train

    config = harness.resolve_config(CHEAP, profile="smoke", sets={"epochs": 3})
    real, calls = bench.recipe.train.train_one_epoch, {"n": 0}

    def counted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:  # the stop: after the first epoch and its checkpoint
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(bench.recipe.train, "train_one_epoch", counted)
    with pytest.raises(KeyboardInterrupt):
        harness.run(config, progress=False, time_inference=False)
    exp_id = harness.experiment_id("visforce-smoke")
    (killed,) = MlflowClient().search_runs([exp_id], "attributes.status = 'KILLED'")
    run_id, chash = killed.info.run_id, killed.data.tags["bench.config_hash"]
    checkpoint = harness.checkpoint_path(run_id)
    saved = checkpoint.read_bytes()
    checkpoint.write_bytes(saved[: len(saved) // 2])  # truncated: not continued
    assert harness.resumable_run(exp_id, chash) is None
    assert f"not resuming: --resume {run_id}: the checkpoint" in capsys.readouterr().err
    checkpoint.write_bytes(saved)
    calls["n"] = 2  # no second stop
    outcome = harness.run(config, progress=False, time_inference=False, resume_killed=True)
    assert (outcome.run_id, outcome.status, outcome.reused) == (run_id, "FINISHED", False)
    assert calls["n"] == 2 + 2  # epochs 2 and 3 only
    assert f"resuming run {run_id}, which was cut off" in capsys.readouterr().err
    finished = MlflowClient().get_run(run_id)
    assert finished.info.status == "FINISHED" and finished.data.metrics["epochs_trained"] == 3


def _ramp_clip() -> torch.Tensor:
    """A (1, 3, 32, 32, 32) clip whose every pixel of frame k is k: sampled frames show
    their own index."""
    return torch.arange(32, dtype=torch.float32).view(1, 1, 32, 1, 1).expand(1, 3, 32, 32, 32)


def test_anchor_end_puts_each_pathways_last_frame_on_the_labelled_frame():
    clip = _ramp_clip()
    for anchor, scene, action_last in (("start", [0, 16], 30), ("end", [15, 31], 31)):
        model = create_model("tdl_simplified", window=32, image_size=32, width=0.125,
                             anchor=anchor)  # fmt: skip
        scene_frames, action_frames = model.sample_pathways(clip)
        assert scene_frames[0, 0, :, 0, 0].tolist() == scene
        assert action_frames[0, 0, -1, 0, 0].item() == action_last
        # The laterals read the action frames that coincide with the scene frames.
        lateral = model.laterals[0]
        actions = action_frames[0, 0, :, 0, 0].tolist()
        centres = [actions[lateral.offset + lateral.conv.stride[0] * k] for k in range(2)]
        assert centres == scene
    with pytest.raises(ValueError, match="anchor"):
        create_model("tdl_simplified", anchor="middle")


@pytest.mark.slow
def test_bench_run_with_anchor_end_trains_and_records_it(store, monkeypatch):
    import bench.recipe.train

    built, real = [], bench.recipe.train.build_model

    def recording(config, runtime):
        built.append(real(config, runtime))
        return built[-1]

    monkeypatch.setattr(bench.recipe.train, "build_model", recording)
    assert main(["run", "--model", "tdl_simplified", "--profile", "smoke",
                 "--set", "anchor=end"]) == 0  # fmt: skip
    client = MlflowClient()
    (run,) = client.search_runs([harness.experiment_id("visforce-smoke")])
    assert run.info.status == "FINISHED"
    assert run.data.params["model_args.anchor"] == "end"
    assert run.info.run_name == "tdl_simplified-smoke-w32-s0-anchor=end"
    # The model it trained samples from the window's end: scene frames 15 and 31 and the
    # last action frame 31 (the default anchor, start, gives 0, 16 and 30).
    assert built
    for model in built:
        scene, action = model.sample_pathways(_ramp_clip())
        assert scene[0, 0, :, 0, 0].tolist() == [15, 31]
        assert action[0, 0, -1, 0, 0].item() == 31
