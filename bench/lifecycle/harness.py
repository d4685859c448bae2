"""One run: the run cache, the MLflow run's lifecycle and its artifacts.

What decides a run's numbers is the recipe in `bench.train`; this module only orchestrates:

  resolve the configuration -> prepare the data (checked, split, manifest on disk) ->
  config hash -> reuse a FINISHED run with the same hash, or decode the frames and start an
  MLflow run -> the recipe (`bench.train.train_and_test`) -> measure (`bench.timing`) ->
  log metrics and artifacts -> end the run FINISHED, KILLED (interrupted) or FAILED.
Names of tags, metrics and artifacts are fixed: tables and the MLflow UI depend on them.

The configuration comes from `bench.lifecycle.resolve` (`resolve_config`, re-exported here), the command
lines from `bench.commands.run`, the signal handling from `bench.processes`. Tables, studies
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

from bench.config import IN_RUN_NAME, PROFILES, RunConfig, flatten
from bench.lifecycle.host import resolve_device_type
from bench.lifecycle.identity import run_identity
from bench.lifecycle.preflight import (
    check_model_output,
    record_checkpoint_digest,
    resumed_run,
    verify_checkpoint,
)
from bench.lifecycle.resolve import changed_settings, resolve_config, resume_command
from bench.paths import cache_root
from bench.processes import Terminated, signals_as_interrupt
from bench.store.tracking import (
    TAG_PREFIX,
    experiment_id,
    experiment_name,
    find_finished_run,
    git_commit,
)
from bench.train import PreparedData, prepare_data, trace_rows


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
) -> RunOutcome:
    """Train, evaluate, time and log one configuration, or reuse its FINISHED run.

    One configuration trains once: a second process asking for it at the same time waits
    (a lock per config hash) and then reuses the first one's run. `time_inference=False`
    leaves the inference time to a later step that measures alone (`bench.lifecycle.speed`): runs
    trained side by side must not time each other's contention.
    """
    from bench.distributed import Distributed
    from bench.runtime import Runtime
    from bench.store.tracking import file_lock, open_store
    from bench.train import decode_frames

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
    from bench.runtime import Runtime
    from bench.train import decode_frames, train_and_test

    run_id = dist.broadcast(None)
    if run_id is None:
        return RunOutcome("", "FINISHED", True, {})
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
                              run_name=None if resume else _run_name(config),
                              log_system_metrics=True)  # fmt: skip
    run_id = active.info.run_id
    runtime.dist.broadcast(run_id)  # under torchrun: the other ranks train this run
    try:
        with signals_as_interrupt():
            mlflow.set_tags({**_tags(config, data, runtime, chash, code, run_id), **process_tags()})
            if resume is None:
                mlflow.log_params(flatten(config))
                _describe_new_run(config, data, exp_id, run_id)
            with Heartbeat(run_id):
                metrics = _train_and_log(config, data, runtime, run_id, chash, code, resume,
                                         progress, time_inference)  # fmt: skip
    except KeyboardInterrupt as err:
        mlflow.set_tag("bench.error", f"interrupted ({type(err).__name__} {err})".strip())
        mlflow.end_run("KILLED")
        print(f"run {run_id} KILLED; continue it with --resume {run_id}", file=sys.stderr)
        raise
    except BaseException as err:
        from bench.train import TrainingDiverged

        # A diverged run is an outcome of its settings, not a bug: its message says it all.
        diverged = isinstance(err, TrainingDiverged)
        reason = str(err) if diverged else f"{type(err).__name__}: {err}"
        mlflow.set_tag("bench.error", reason[:4000])
        mlflow.end_run("FAILED")
        kept = checkpoint_path(run_id)
        note = f"; the last checkpoint is kept at {kept}" if kept.exists() else ""
        print(f"run {run_id} FAILED{': ' + reason if diverged else ''}{note}", file=sys.stderr)
        raise
    client = mlflow.MlflowClient()
    if resume is not None and "bench.error" in client.get_run(run_id).data.tags:
        client.delete_tag(run_id, "bench.error")  # the interruption is over
    mlflow.end_run("FINISHED")
    print(_summary(run_id, "FINISHED", metrics))
    return RunOutcome(run_id, "FINISHED", False, metrics)


#: MLflow's limit on run names (characters).
_MAX_RUN_NAME = 250


def _differences(config: RunConfig) -> dict:
    """What sets this run apart from its profile: the model arguments, then every setting
    that differs from the profile's value (or RunConfig's default), and a split other than
    `random`. Window and seed are left out (the run name shows them), and so are the
    settings that never change a name's meaning (threads, device, workers, data): the keys
    of `bench.config.IN_RUN_NAME`."""
    changed = {**config.model_args, **changed_settings(config, IN_RUN_NAME)}
    if config.split != "random":
        changed["split"] = config.split
    return changed


def _run_name(config: RunConfig) -> str:
    """`model-profile-wWINDOW-sSEED` and then `-key=value` for each difference from the
    profile, so that runs of one table (e.g. the Table 5 ablations) are told apart in the
    MLflow UI. A name over MLflow's limit keeps its first whole parts and ends with how
    many were left out and a hash of all of them, so two long names still differ."""
    import hashlib

    def text(value) -> str:
        if isinstance(value, (list, tuple)):
            return ",".join(map(str, value))
        return str(value).replace(" ", "")

    head = f"{config.model}-{config.profile}-w{config.window}-s{config.seed}"
    parts = [f"{key}={text(value)}" for key, value in _differences(config).items()]
    name = "-".join([head, *parts])
    if len(name) <= _MAX_RUN_NAME:
        return name
    digest = hashlib.sha256(name.encode()).hexdigest()[:8]
    room = _MAX_RUN_NAME - 20  # room for the suffix "-+NNNmore-<digest>"
    kept, count = head[:room], 0
    for part in parts:
        if len(kept) + 1 + len(part) > room:
            break
        kept, count = f"{kept}-{part}", count + 1
    return f"{kept}-+{len(parts) - count}more-{digest}"


def _log_dataset_input(dataset, context: str, content_hash: str, attempts: int = 4) -> None:
    """`mlflow.log_input`, tolerant of a racing run: two runs logging the same new dataset
    at once make the store's dataset insert collide (a unique-key error); the retry finds
    the dataset the other run created and only links it. A description never fails a run:
    after the last attempt the error is kept in the tag `bench.dataset_input_error`."""
    import mlflow

    for attempt in range(attempts):
        try:
            mlflow.log_input(dataset, context=context, tags={"bench.data_hash": content_hash})
            return
        except Exception as err:  # MlflowException / RestException from the store
            if attempt == attempts - 1:
                mlflow.set_tag("bench.dataset_input_error", f"{type(err).__name__}: {err}"[:500])
                print(f"warning: the dataset input was not logged ({err})", file=sys.stderr)
                return
            time.sleep(0.3 * (attempt + 1))


def _describe_new_run(config: RunConfig, data: PreparedData, exp_id: str, run_id: str) -> None:
    """What the MLflow UI shows about a new run: its dataset as a run input (the runs
    table's Dataset column and filter; digest = the start of the content hash, as MLflow
    limits digests to 36 characters), its description, and the experiment's description
    when it has none yet (the experiment was just created by `run`)."""
    import mlflow
    from mlflow.data.dataset_source_registry import get_dataset_source_from_json
    from mlflow.data.meta_dataset import MetaDataset

    from bench.profiles_text import PROFILE_DESCRIPTIONS

    source = get_dataset_source_from_json(json.dumps({"uri": str(data.path)}), "local")
    dataset = MetaDataset(source, name=data.name, digest=data.content_hash[:16])
    _log_dataset_input(dataset, config.split, data.content_hash)
    profile = PROFILES[config.profile]
    description = PROFILE_DESCRIPTIONS[profile.name]
    changed = ", ".join(f"`{k}={v}`" for k, v in _differences(config).items()) or "nothing"
    mlflow.set_tag("mlflow.note.content", "\n".join([
        f"**{config.model}** on the **{profile.name}** profile ({description}).",
        "",
        f"- dataset: `{data.name}` (`{data.path}`), content hash `{data.content_hash}`",
        f"- split: `{config.split}` (manifest sha256 `{data.split_hash}`)",
        f"- seed: {config.seed}, window: {config.window}",
        f"- differs from the profile: {changed}",
        f"- resume: `{resume_command(config, run_id)}`",
    ]))  # fmt: skip
    client = mlflow.MlflowClient()
    tags = client.get_experiment(exp_id).tags
    # Plain text: the experiments list shows it unrendered.
    _tag_experiment_once(client, exp_id, tags, "mlflow.note.content", (
        f"visforce-bench runs, created for the {profile.name} profile "
        f"({description}). One run per configuration (model and its arguments, "
        "window, split, seed, settings), each with its test metrics, timings, "
        "loss_curve.png (Figure 3), trace.png (Figure 4) and best weights. Tables are "
        f"built from its FINISHED runs: bench table N --profile {profile.name}."
    ))  # fmt: skip
    # The UI's classic training view.
    _tag_experiment_once(client, exp_id, tags, "mlflow.experimentKind",
                         "custom_model_development")  # fmt: skip


def _tag_experiment_once(client, exp_id: str, tags: dict, key: str, value: str) -> None:
    """Set the experiment's tag `key` unless its `tags` (read once by the caller) have it.
    Runs that start at once in a new experiment all find it untagged; on a shared store
    (PostgreSQL) all but the first then fail with a duplicate key. A loser reads the
    experiment again, finds the winner's tag and leaves it; an error that leaves the tag
    unset is raised."""
    from mlflow.exceptions import MlflowException

    if key in tags:
        return
    try:
        client.set_experiment_tag(exp_id, key, value)
    except MlflowException:
        if key not in client.get_experiment(exp_id).tags:
            raise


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

    from bench.lifecycle.speed import measure_alone
    from bench.timing import model_summary
    from bench.train import train_and_test

    def log_epoch(record: dict) -> None:
        # The checkpoint of this epoch is on disk (the recipe writes it first): record its
        # digest, so that `--resume` refuses a checkpoint damaged since (bench.lifecycle.preflight).
        record_checkpoint_digest(checkpoint_path(run_id))
        step = record["epoch"]
        mlflow.log_metrics({k: v for k, v in record.items() if k != "epoch"}, step=step)

    trained = train_and_test(config, data, runtime, checkpoint=checkpoint_path(run_id),
                             resume=resume is not None, on_epoch_end=log_epoch,
                             progress=progress)  # fmt: skip
    state, split = trained.state, data.split
    metrics = dict(trained.test.metrics)
    if time_inference:
        measured, timing_tags = measure_alone(config, runtime, trained.model)
        mlflow.set_tags(timing_tags)
    else:  # size only (meta device); the time is measured alone later (bench.lifecycle.speed)
        summary = model_summary(config.model, **config.model_kwargs())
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
    mlflow.set_tag("bench.stopped_by", state.stopped_by or "budget")
    _log_artifacts(config, data, trained, chash, code)
    return metrics


def _log_artifacts(config: RunConfig, data: PreparedData, trained, chash: str, code: str) -> None:
    """config.json, predictions.csv, trace.csv, Figures 3-4 of the run, split, best weights."""
    import mlflow
    import torch

    from bench.figures import plot_loss_curve, plot_trace
    from bench.force_model import log_force_model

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
