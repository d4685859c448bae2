"""One run: the run cache, the MLflow run's lifecycle and its artifacts.

What decides a run's numbers is the recipe in `bench.recipe.train`; this module only orchestrates:

  resolve the configuration -> prepare the data (checked, split, manifest on disk) ->
  config hash -> reuse a FINISHED run with the same hash, or decode the frames and start an
  MLflow run -> the recipe (`bench.recipe.train.train_and_test`) -> measure (`bench.recipe.timing`) ->
  log metrics and artifacts -> end the run FINISHED, KILLED (interrupted) or FAILED.
Names of tags, metrics and artifacts are fixed: tables and the MLflow UI depend on them.

The configuration comes from `bench.lifecycle.resolve` (`resolve_config`, re-exported here), the command
lines from `bench.commands.run`, the signal handling from `bench.lifecycle.processes`. Tables, studies
and tests call `run`, `find_run` and `resolve_config` as attributes of this module, so that a
test can replace them here.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from bench.lifecycle.describe import describe_new_run, run_name
from bench.lifecycle.host import cpu_model, library_versions, resolve_device_type
from bench.lifecycle.identity import run_identity
from bench.lifecycle.preflight import (
    check_model_output,
    record_checkpoint_digest,
    resumed_run,
    verify_checkpoint,
)
from bench.lifecycle.processes import Terminated, signals_as_interrupt
from bench.lifecycle.resolve import resolve_config, resume_command
from bench.recipe import kernels
from bench.recipe.config import RunConfig, flatten
from bench.recipe.paths import cache_root
from bench.recipe.prepare import PreparedData, prepare_data
from bench.recipe.train import trace_rows
from bench.store.outage import EpochLog, end_run_or_keep, is_unreachable, store_uri
from bench.store.tracking import (
    TAG_PREFIX,
    experiment_id,
    experiment_name,
    find_finished_run,
    git_commit,
)


@dataclass
class RunOutcome:
    run_id: str
    status: str
    reused: bool
    metrics: dict[str, float]


# --------------------------------------------------------------------------- the run


def checkpoint_path(run_id: str) -> Path:
    return cache_root() / "checkpoints" / f"{run_id}.pt"


def _summary(run_id: str, status: str, metrics: dict, note: str = "") -> str:
    keys = ("test_r2", "test_rmse", "test_mae", "test_rmse_newton", "infer_ms_per_sample_b1")
    shown = " ".join(f"{k}={metrics[k]:.4f}" for k in keys if k in metrics)
    return f"run {run_id} {status}{note}: {shown}"


def _existing_outcome(exp_id: str, chash: str, force: bool, resume: str | None):
    """The outcome of a run that needs no training (reused or already finished), else None;
    refuses a `--resume` that cannot continue."""
    if resume is None:
        cached = None if force else find_finished_run(exp_id, chash)
        if cached is None:
            return None
        print(_summary(cached.info.run_id, "FINISHED", cached.data.metrics, " (reused)"))
        return RunOutcome(cached.info.run_id, "FINISHED", True, dict(cached.data.metrics))
    previous = resumed_run(resume)
    if previous.data.tags.get("bench.config_hash") != chash:
        raise ValueError(
            f"run {resume} was started with another configuration "
            f"(config hash {previous.data.tags.get('bench.config_hash')}, now {chash}); "
            "resume it with the same command line"
        )
    if previous.info.status == "FINISHED":
        print(_summary(resume, "FINISHED", previous.data.metrics, " (already finished)"))
        return RunOutcome(resume, "FINISHED", True, dict(previous.data.metrics))
    if not checkpoint_path(resume).exists():
        raise ValueError(f"run {resume} has no checkpoint at {checkpoint_path(resume)}")
    verify_checkpoint(checkpoint_path(resume), resume, previous.info.status)
    return None


def resumable_run(exp_id: str, chash: str) -> str | None:
    """The newest KILLED run of this config hash whose checkpoint verifies (a run that a stop
    cut off: Ctrl-C, SIGTERM, or SIGKILL found stale), or None. A checkpoint that fails its
    check is named and passed over: the configuration is then trained anew."""
    from mlflow.tracking import MlflowClient

    killed = MlflowClient().search_runs(
        [exp_id],
        filter_string=f"tags.`bench.config_hash` = '{chash}' and attributes.status = 'KILLED'",
        order_by=["attributes.start_time DESC"],
    )
    for run in killed:
        run_id = run.info.run_id
        if not checkpoint_path(run_id).exists():
            continue
        try:
            verify_checkpoint(checkpoint_path(run_id), run_id, "KILLED")
        except ValueError as err:
            print(f"not resuming: {err}", file=sys.stderr)
            continue
        return run_id
    return None


def _continued_run(exp_id: str, chash: str) -> str | None:
    """`resumable_run`, said so when there is one (asked once no FINISHED run was found)."""
    run_id = resumable_run(exp_id, chash)
    if run_id is not None:
        print(f"resuming run {run_id}, which was cut off (KILLED, its checkpoint verified)",
              file=sys.stderr)  # fmt: skip
    return run_id


def _wait_for_twins(exp_id: str, chash: str, resume: str | None) -> None:
    """Mark dead RUNNING runs of this configuration KILLED; wait while a live one (another
    process, possibly on another machine) is still training it."""
    from bench.store.tracking import STALE_AFTER, sweep_stale

    announced = False
    while True:
        dead, alive = sweep_stale([exp_id], chash)
        for run in dead:
            print(f"run {run.info.run_id} was RUNNING but its process is gone: marked KILLED; "
                  f"continue it with --resume {run.info.run_id}", file=sys.stderr)  # fmt: skip
        if not alive:
            return
        if resume in {r.info.run_id for r in alive}:
            raise ValueError(f"run {resume} is still being trained by a live process "
                             f"(pid {alive[0].data.tags.get('bench.pid', '?')})")  # fmt: skip
        if not announced:
            print(f"waiting for run {alive[0].info.run_id}, which trains the same "
                  "configuration in another process", file=sys.stderr)  # fmt: skip
            announced = True
        time.sleep(min(30.0, STALE_AFTER / 10))


def run(
    config: RunConfig,
    *,
    experiment: str | None = None,
    force: bool = False,
    resume: str | None = None,
    progress: bool = True,
    time_inference: bool = True,
    resume_killed: bool = False,
) -> RunOutcome:
    """Train, evaluate, time and log one configuration, or reuse its FINISHED run.

    One configuration trains once: a second process asking for it at the same time waits
    (a lock per config hash) and then reuses the first one's run. `time_inference=False`
    leaves the inference time to a later step that measures alone (`bench.lifecycle.speed`): runs
    trained side by side must not time each other's contention. `resume_killed`: with no
    FINISHED run to reuse, continue the newest KILLED run of the configuration from its
    checkpoint (`resumable_run`) instead of starting it anew, as `--resume` would; what a
    table's regeneration does after a stop (one process only: torchrun's ranks are told
    `--resume` on their command line).
    """
    from bench.recipe.distributed import Distributed
    from bench.recipe.prepare import decode_frames
    from bench.recipe.runtime import Runtime
    from bench.store.tracking import file_lock, open_store

    dist = Distributed.from_env(resolve_device_type(config.device))
    if not dist.is_main:
        return _follow_rank_zero(config, dist, resume)
    if resume is not None:
        resumed_run(resume)  # an unknown id is refused before the data is prepared
    data = prepare_data(config, progress=progress)
    ident = run_identity(config, data)
    chash, code = ident.config_hash, ident.code
    exp_id = experiment_id(experiment_name(config.profile, experiment))

    def waiting() -> None:
        print(f"waiting: another process holds configuration {chash}", file=sys.stderr)

    with file_lock(f"config:{open_store()}:{chash}", on_wait=waiting):
        _wait_for_twins(exp_id, chash, resume)
        existing = _existing_outcome(exp_id, chash, force, resume)
        if existing is not None:
            dist.broadcast(None)  # the other ranks have nothing to train
            return existing
        if resume_killed and resume is None and not force and dist.world == 1:
            # No FINISHED run: a KILLED one whose checkpoint verifies (checked there) goes on.
            resume = _continued_run(exp_id, chash)
        kernels.verify(config.cpu_isa)  # before training: refused in one line otherwise
        runtime = Runtime.create(config.device, config.amp, config.channels_last, config.threads,
                                 dist)  # fmt: skip
        if config.sync_bn and runtime.device.type != "cuda":
            raise ValueError("sync_bn=true needs GPUs (SyncBatchNorm has no CPU implementation)")
        check_model_output(config, runtime)  # a model that breaks the contract: no run
        decode_frames(config, data, progress=progress)  # bad images fail here, before any run
        return _tracked_run(config, data, runtime, exp_id, chash, code, resume, progress,
                            time_inference=time_inference)  # fmt: skip


def _follow_rank_zero(config: RunConfig, dist, resume: str | None) -> RunOutcome:
    """A rank other than 0 under torchrun: wait for rank 0's run (it prepared the data and
    the frame cache and started the MLflow run), then train this rank's shards of it."""
    from bench.recipe.prepare import decode_frames
    from bench.recipe.runtime import Runtime
    from bench.recipe.train import train_and_test

    run_id = dist.broadcast(None)
    if run_id is None:
        return RunOutcome("", "FINISHED", True, {})
    kernels.verify(config.cpu_isa)
    data = prepare_data(config, progress=False)
    decode_frames(config, data, progress=False)
    runtime = Runtime.create(config.device, config.amp, config.channels_last, config.threads,
                             dist)  # fmt: skip
    train_and_test(config, data, runtime, checkpoint=checkpoint_path(run_id),
                   resume=resume is not None, progress=False)  # fmt: skip
    return RunOutcome(run_id, "FINISHED", False, {})


def _tracked_run(
    config, data, runtime, exp_id, chash, code, resume, progress, *, time_inference: bool = True
) -> RunOutcome:
    """One MLflow run around the recipe; it ends FINISHED, KILLED (Ctrl-C, SIGTERM, SIGHUP;
    resumable) or FAILED, and a RUNNING run left by SIGKILL is found by `is_alive`."""
    import mlflow

    from bench.store.tracking import Heartbeat, process_tags

    mlflow.set_system_metrics_sampling_interval(5)
    active = mlflow.start_run(run_id=resume, experiment_id=None if resume else exp_id,
                              run_name=None if resume else run_name(config),
                              log_system_metrics=True)  # fmt: skip
    run_id = active.info.run_id
    runtime.dist.broadcast(run_id)  # under torchrun: the other ranks train this run
    try:
        with signals_as_interrupt():
            mlflow.set_tags({**_tags(config, data, runtime, chash, code, run_id), **process_tags()})
            if resume is None:
                mlflow.log_params(flatten(config))
                describe_new_run(config, data, exp_id, run_id)
            with Heartbeat(run_id):
                metrics = _train_and_log(config, data, runtime, run_id, chash, code, resume,
                                         progress, time_inference)  # fmt: skip
    except KeyboardInterrupt as err:
        reason = f"interrupted ({type(err).__name__} {err})".strip()
        if end_run_or_keep("KILLED", {"bench.error": reason}):
            print(f"run {run_id} KILLED; continue it with --resume {run_id}", file=sys.stderr)
        else:
            print(_left_running(config, run_id), file=sys.stderr)
        raise
    except BaseException as err:
        _end_after_failure(config, run_id, err)
        raise
    client = mlflow.MlflowClient()
    if resume is not None and "bench.error" in client.get_run(run_id).data.tags:
        client.delete_tag(run_id, "bench.error")  # the interruption is over
    mlflow.end_run("FINISHED")
    print(_summary(run_id, "FINISHED", metrics))
    return RunOutcome(run_id, "FINISHED", False, metrics)


def _end_after_failure(config: RunConfig, run_id: str, err: BaseException) -> None:
    """End the active run after `err`: FAILED with its reason, or KILLED (resumable) when
    the tracking store stopped answering, which is no fault of the run; left RUNNING, and
    said so, when the store does not answer even now."""
    from bench.recipe.train import TrainingDiverged

    # A diverged run is an outcome of its settings, not a bug: its message says it all.
    diverged = isinstance(err, TrainingDiverged)
    reason = str(err) if diverged else f"{type(err).__name__}: {err}"
    status = "KILLED" if is_unreachable(err) else "FAILED"
    if not end_run_or_keep(status, {"bench.error": reason[:4000]}):
        print(_left_running(config, run_id), file=sys.stderr)
        return
    kept = checkpoint_path(run_id)
    note = f"; the last checkpoint is kept at {kept}" if kept.exists() else ""
    if status == "KILLED":
        note += f"; continue it with --resume {run_id}"
    print(f"run {run_id} {status}{': ' + reason if diverged else ''}{note}", file=sys.stderr)


def _left_running(config: RunConfig, run_id: str) -> str:
    """What a run that could not be ended in its store is left as, and how it goes on."""
    kept = checkpoint_path(run_id)
    where = f"its checkpoint is kept at {kept}" if kept.exists() else "it has no checkpoint yet"
    return (
        f"run {run_id}: {store_uri()} did not answer, so it stays RUNNING there; {where}. "
        f"Once the store answers: bench runs --stale (marks it KILLED), then "
        f"{resume_command(config, run_id)}"
    )


def _tags(config: RunConfig, data: PreparedData, runtime, chash: str, code: str, run_id: str):
    import torch

    return {
        "bench.model": config.model,
        "bench.profile": config.profile,
        "bench.config_hash": chash,
        "bench.split_hash": data.split_hash,
        "bench.split": config.split,
        "bench.seed": str(config.seed),
        "bench.data_hash": data.content_hash,
        "bench.data_name": data.name,
        "bench.code_version": code,
        "bench.git_commit": git_commit(),
        "bench.device": runtime.device_name(),
        "bench.torch_version": torch.__version__,
        "bench.threads": str(torch.get_num_threads()),
        "bench.cpu_kernels": kernels.in_force(),
        "bench.cpu": cpu_model(),
        "bench.libraries": library_versions(),
        "bench.checkpoint": str(checkpoint_path(run_id)),
        "bench.resume_command": resume_command(config, run_id),
    }


def _train_and_log(
    config: RunConfig,
    data: PreparedData,
    runtime,
    run_id: str,
    chash: str,
    code: str,
    resume: str | None,
    progress: bool,
    time_inference: bool = True,
) -> dict[str, float]:
    """The recipe, then the measurements; every metric and artifact logged to the active run."""
    import mlflow

    from bench.lifecycle.speed import measure_alone, model_size
    from bench.recipe.train import train_and_test

    # What the store does not take while it is down is kept and written when it answers
    # (bench.store.outage); on --resume, the epochs the checkpoint holds and it lacks.
    epochs = EpochLog(run_id)

    def log_epoch(record: dict) -> None:
        # The checkpoint of this epoch is on disk (the recipe writes it first): record its
        # digest, so that `--resume` refuses a checkpoint damaged since (bench.lifecycle.preflight).
        record_checkpoint_digest(checkpoint_path(run_id))
        epochs.log(record["epoch"], {k: v for k, v in record.items() if k != "epoch"})

    trained = train_and_test(config, data, runtime, checkpoint=checkpoint_path(run_id),
                             resume=resume is not None, on_epoch_end=log_epoch,
                             progress=progress, on_budget=log_budget)  # fmt: skip
    if resume is not None:
        epochs.add_missing(trained.state.history)
    epochs.flush()
    state, split = trained.state, data.split
    metrics = dict(trained.test.metrics)
    if time_inference:
        measured, timing_tags = measure_alone(config, runtime, trained.model)
        mlflow.set_tags(timing_tags)
    else:  # size only (meta device); the time is measured alone later (bench.lifecycle.speed)
        summary = model_size(config)
        measured = {"params": float(summary["params"]), "gflops_per_clip": summary["gflops"]}
    metrics.update(measured)
    metrics.update(
        {
            "train_samples_per_s": state.train_samples / max(state.train_seconds, 1e-9),
            "train_minutes": trained.train_wall_seconds / 60,
            "best_epoch": float(state.best_epoch),
            # How training ended: the stopping rule (converged) or the epoch budget.
            "epochs_trained": float(state.epoch),
            "converged": 1.0 if state.stopped_by == "rule" else 0.0,
            "n_train": float(len(split.train)),
            "n_val": float(len(split.val)),
            "n_test": float(len(split.test)),
        }
    )
    mlflow.log_metrics(metrics)
    mlflow.set_tags({"bench.stopped_by": state.stopped_by or "budget", **_verdict(metrics)})
    _log_artifacts(config, data, trained, chash, code)
    return metrics


def budget_key(epochs: int, metric: str) -> str:
    """The MLflow key of `metric` of the run read at budget `epochs`: `budget_12/test_r2`."""
    return f"budget_{epochs}/{metric}"


def log_budget(epochs: int, result, state) -> None:
    """One budget of `config.budgets`: its test metrics and best epoch as `budget_E/...`, its
    test predictions as `budgets/e<E>/predictions.csv` (what the tables and the results page
    read of the run at that budget)."""
    import mlflow

    metrics = {**result.metrics, "best_epoch": float(state.best_epoch), "epochs_trained": epochs}
    mlflow.log_metrics({budget_key(epochs, k): float(v) for k, v in metrics.items()})
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "predictions.csv"
        result.predictions.to_csv(path, index=False)
        mlflow.log_artifact(str(path), artifact_path=f"budgets/e{epochs}")


def _verdict(metrics: dict[str, float]) -> dict[str, str]:
    """`bench.collapsed`: "true" when the test predictions are constant within the declared
    tolerance (`bench.recipe.diagnostics.COLLAPSE_SPREAD`), else "false". A run logged before
    the verdict existed has no such tag, and is neither."""
    from bench.recipe.diagnostics import is_collapsed

    collapsed = is_collapsed(metrics.get("test_pred_spread", float("nan")))
    return {"bench.collapsed": "true" if collapsed else "false"}


def _log_artifacts(config: RunConfig, data: PreparedData, trained, chash: str, code: str) -> None:
    """config.json, predictions.csv, trace.csv, Figures 3-4 of the run, split, best weights."""
    import mlflow
    import torch

    from bench.force_model import log_force_model
    from bench.lifecycle.figures import plot_loss_curve, plot_trace

    description = {
        "config": config.to_dict(),
        "config_hash": chash,
        "code_version": code,
        "data": {"path": str(data.path), "name": data.name, "content_hash": data.content_hash},
        "split": {
            "protocol": config.split,
            "sha256": data.split_hash,
            "file": data.split_path.name,
        },
        "normalisation": trained.norm.to_dict(),
        "best_epoch": trained.state.best_epoch,
    }
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        (out / "config.json").write_text(json.dumps(description, indent=2, default=str))
        trained.test.predictions.to_csv(out / "predictions.csv", index=False)
        title = f"{config.model} ({config.profile} profile, {data.name})"
        plot_loss_curve(pd.DataFrame(trained.state.history), out / "loss_curve.png", title=title)
        trained.test.trace.to_csv(out / "trace.csv", index=False)
        plot_trace(trained.test.trace, out / "trace.png", title=title)
        for name in ("config.json", "predictions.csv", "trace.csv", "loss_curve.png", "trace.png"):
            mlflow.log_artifact(str(out / name))
        mlflow.log_artifact(str(data.split_path), artifact_path="split")
        for sidecar in data.split_path.parent.glob(data.split_path.stem + "*"):
            if sidecar != data.split_path:
                mlflow.log_artifact(str(sidecar), artifact_path="split")
        torch.save(trained.state.best_weights, out / "state_dict.pt")
        mlflow.log_artifact(str(out / "state_dict.pt"), artifact_path="model")
        log_force_model(config, data, trained, description, out / "state_dict.pt")


__all__ = [
    "TAG_PREFIX",
    "PreparedData",
    "RunOutcome",
    "Terminated",
    "find_finished_run",
    "git_commit",
    "prepare_data",
    "resolve_config",
    "resume_command",
    "run",
    "trace_rows",
]
