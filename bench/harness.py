"""`bench run`: configuration, the run cache, the MLflow run's lifecycle and its artifacts.

What decides a run's numbers is the recipe in `bench.train`; this module only orchestrates:

  resolve the configuration -> prepare the data (checked, split, manifest on disk) ->
  config hash -> reuse a FINISHED run with the same hash, or decode the frames and start an
  MLflow run -> the recipe (`bench.train.train_and_test`) -> measure (`bench.timing`) ->
  log metrics and artifacts -> end the run FINISHED, KILLED (interrupted) or FAILED.
Names of tags, metrics and artifacts are fixed: tables and the MLflow UI depend on them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from bench.config import (
    IN_RUN_NAME,
    PROFILES,
    SETTABLE,
    RunConfig,
    config_hash,
    flatten,
    parse_sets,
    profile_values,
    validate,
)
from bench.fingerprint import code_version
from bench.paths import cache_root
from bench.tracking import TAG_PREFIX, experiment_id, find_finished_run, git_commit
from bench.train import PreparedData, prepare_data, trace_rows


@dataclass
class RunOutcome:
    run_id: str
    status: str
    reused: bool
    metrics: dict[str, float]


# --------------------------------------------------------------------------- configuration


def _profile_values(profile: str) -> dict:
    """The values `profile` gives a RunConfig before the command line (`bench.config`)."""
    return profile_values(profile)


def _split_sets(model: str, sets: dict, values: dict) -> dict:
    """Sort `--set` pairs into configuration keys (into `values`) and model arguments."""
    from bench.registry import model_arguments

    accepted = model_arguments(model)
    model_args = {}
    for key, value in sets.items():
        if key in SETTABLE:
            values[key] = value
        elif key in accepted:
            # A value equal to the model's default is no change: the same run, the same hash.
            if not _same_value(value, accepted[key]):
                model_args[key] = value
        else:
            raise ValueError(
                f"unknown --set key {key!r}. Configuration keys: {', '.join(SETTABLE)}. "
                f"Arguments of {model}: {', '.join(accepted) or '(none)'}"
            )
    return model_args


def resolve_config(
    model: str,
    *,
    profile: str = "quick",
    data: str | None = None,
    window: int | None = None,
    split: str = "random",
    seed: int = 0,
    epochs: int | None = None,
    batch_size: int | None = None,
    sets: dict | None = None,
    device: str = "auto",
    num_workers: int = 0,
) -> RunConfig:
    """The full configuration of a run, validated before anything is trained.

    `sets` holds `--set key=value` pairs: keys of `RunConfig` (lr, train_fraction, augment,
    amp, ...) change the configuration; every other key is a model argument (alpha, beta,
    gamma, pathways, ...). The model is built once on the meta device so that an unknown key
    or an impossible setting fails here, with the model's own message.
    """
    from bench.registry import create_model, get_entry

    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; known profiles: {', '.join(PROFILES)}")
    try:
        get_entry(model)
    except KeyError as err:
        raise ValueError(err.args[0]) from None
    values = _profile_values(profile)
    for key, value in (("window", window), ("epochs", epochs), ("batch_size", batch_size)):
        if value is not None:
            values[key] = value
    model_args = _split_sets(model, dict(sets or {}), values)
    data_value = (
        str(Path(data).expanduser().resolve())
        if data
        else f"synthetic:{PROFILES[profile].synth}:seed{values.get('data_seed', 0)}"
    )
    config = RunConfig(model=model, profile=profile, data=data_value, split=split, seed=seed,
                       model_args=model_args, device=device, num_workers=num_workers,
                       **values)  # fmt: skip
    validate(config)
    import torch

    try:
        with torch.device("meta"):
            create_model(model, **config.model_kwargs())
    except TypeError as err:
        raise ValueError(f"{model}: {err}") from None
    return config


def _same_value(value, default) -> bool:
    if isinstance(default, bool) or isinstance(value, bool):
        return value is default
    if isinstance(default, (int, float)) and isinstance(value, (int, float)):
        return float(value) == float(default)
    if isinstance(default, tuple) and isinstance(value, (list, tuple)):
        return tuple(value) == default
    return value == default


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
    from mlflow.tracking import MlflowClient

    if resume is None:
        cached = None if force else find_finished_run(exp_id, chash)
        if cached is None:
            return None
        print(_summary(cached.info.run_id, "FINISHED", cached.data.metrics, " (reused)"))
        return RunOutcome(cached.info.run_id, "FINISHED", True, dict(cached.data.metrics))
    previous = MlflowClient().get_run(resume)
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
    return None


def find_run(config: RunConfig, *, experiment: str | None = None):
    """The FINISHED run of `config`, or None: the run cache's lookup, never training."""
    import mlflow

    data = prepare_data(config, progress=False)
    chash = config_hash(config, data_hash=data.content_hash, code=code_version(config.model))
    found = mlflow.get_experiment_by_name(experiment or f"visforce-{config.profile}")
    return None if found is None else find_finished_run(found.experiment_id, chash)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (what `timeout`, schedulers and `kill` send), handled as Ctrl-C."""


@contextlib.contextmanager
def _signals_as_interrupt():
    """Turn SIGTERM and SIGHUP into `Terminated` while a run trains (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise Terminated(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _wait_for_twins(exp_id: str, chash: str, resume: str | None) -> None:
    """Mark dead RUNNING runs of this configuration KILLED; wait while a live one (another
    process, possibly on another machine) is still training it."""
    from bench.tracking import STALE_AFTER, sweep_stale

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
    leaves the inference time to a later step that measures alone (`bench.speed`): runs
    trained side by side must not time each other's contention.
    """
    from bench.distributed import Distributed
    from bench.runtime import Runtime
    from bench.tracking import file_lock, open_store
    from bench.train import decode_frames

    dist = Distributed.from_env(resolve_device_type(config.device))
    if not dist.is_main:
        return _follow_rank_zero(config, dist, resume)
    data = prepare_data(config, progress=progress)
    code = code_version(config.model)
    chash = config_hash(config, data_hash=data.content_hash, code=code)
    exp_id = experiment_id(experiment or f"visforce-{config.profile}")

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
        decode_frames(config, data, progress=progress)  # bad images fail here, before any run
        return _tracked_run(config, data, runtime, exp_id, chash, code, resume, progress,
                            time_inference=time_inference)  # fmt: skip


def resolve_device_type(device: str) -> str:
    from bench.runtime import resolve_device

    return resolve_device(device).type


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

    from bench.tracking import Heartbeat, process_tags

    mlflow.set_system_metrics_sampling_interval(5)
    active = mlflow.start_run(run_id=resume, experiment_id=None if resume else exp_id,
                              run_name=None if resume else _run_name(config),
                              log_system_metrics=True)  # fmt: skip
    run_id = active.info.run_id
    runtime.dist.broadcast(run_id)  # under torchrun: the other ranks train this run
    try:
        with _signals_as_interrupt():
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
    base = RunConfig(model=config.model, profile=config.profile, data=config.data,
                     split="random", seed=config.seed, **_profile_values(config.profile))  # fmt: skip
    changed = dict(config.model_args)
    for key in IN_RUN_NAME:
        value = getattr(config, key)
        if not _same_value(value, getattr(base, key)):
            changed[key] = value
    if config.split != base.split:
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
    experiment = client.get_experiment(exp_id)
    if "mlflow.note.content" not in experiment.tags:
        # Plain text: the experiments list shows it unrendered.
        client.set_experiment_tag(exp_id, "mlflow.note.content", (
            f"visforce-bench runs, created for the {profile.name} profile "
            f"({description}). One run per configuration (model and its arguments, "
            "window, split, seed, settings), each with its test metrics, timings, "
            "loss_curve.png (Figure 3), trace.png (Figure 4) and best weights. Tables are "
            f"built from its FINISHED runs: bench table N --profile {profile.name}."
        ))  # fmt: skip
    if "mlflow.experimentKind" not in experiment.tags:  # the UI's classic training view
        client.set_experiment_tag(exp_id, "mlflow.experimentKind", "custom_model_development")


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

    from bench.speed import measure_alone
    from bench.timing import model_summary
    from bench.train import train_and_test

    def log_epoch(record: dict) -> None:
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
    else:  # size only (meta device); the time is measured alone later (bench.speed)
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


# --------------------------------------------------------------------------- commands


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="train, evaluate, time and log one model",
        description="Train, evaluate, time and log one model to MLflow (reuses a FINISHED run "
        "with the same configuration unless --force).",
    )
    p.add_argument("--model", required=True, help="a registered model (see `bench list`)")
    p.add_argument("--profile", default="quick", choices=sorted(PROFILES))
    p.add_argument(
        "--data", default=None, help="dataset folder (default: the built-in synthetic data)"
    )
    p.add_argument("--window", type=int, default=None, help="window (frames per clip): 16 or 32")
    p.add_argument("--split", default="random", help="random | grouped | condition:KEY=VALUE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config key or model argument",
    )
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    p.add_argument(
        "--nproc",
        type=int,
        default=1,
        help="processes of one DDP run (starts torchrun --nproc-per-node N; gloo on CPU, "
        "nccl on GPUs)",
    )
    p.add_argument(
        "--allow-gaps",
        action="store_true",
        help="accept frames without labels (and labels without frames)",
    )
    p.add_argument(
        "--experiment", default=None, help="MLflow experiment (default visforce-<profile>)"
    )
    p.add_argument("--force", action="store_true", help="train anew even if a FINISHED run matches")
    p.add_argument("--resume", default=None, metavar="RUN_ID", help="continue an interrupted run")
    p.set_defaults(func=_cmd_run)

    u = subparsers.add_parser("ui", help="start the MLflow UI on 127.0.0.1")
    u.add_argument("--port", type=int, default=5000)
    u.add_argument("--profile", default="quick", choices=sorted(PROFILES))
    u.add_argument(
        "--experiment", default=None, help="show this experiment (default visforce-<profile>)"
    )
    u.set_defaults(func=_cmd_ui)

    r = subparsers.add_parser("runs", help="list RUNNING runs; --stale marks dead ones KILLED")
    r.add_argument("--stale", action="store_true", help="find runs whose process is gone")
    r.add_argument("--experiment", default=None, help="one experiment (default: all)")
    r.set_defaults(func=_cmd_runs)
    actions = r.add_subparsers(dest="runs_action", metavar="{export,import}")
    e = actions.add_parser(
        "export",
        help="write the runs the committed tables name to files",
        description="Write every run the table CSVs of <results>/<profile>/ name (run_ids) "
        "to <out>: per run run.json (params, tags, status, times), metrics.csv (every "
        "metric history) and its small artifacts (config.json, predictions.csv, trace.csv, "
        "the split manifest; no weights, models or figures), and index.csv.",
    )
    e.add_argument("--profile", default="quick", choices=sorted(PROFILES))
    e.add_argument("--results", default="results", help="tables folder (default results)")
    e.add_argument("--out", default=None, help="default <results>/<profile>/runs")
    e.set_defaults(func=_cmd_runs)
    i = actions.add_parser(
        "import",
        help="load a `bench runs export` folder into the tracking store",
        description="Load the runs of a `bench runs export` folder into the tracking store "
        "(MLFLOW_TRACKING_URI) with their params, tags, metric histories and artifacts, the "
        "original id as tag bench.source_run_id; runs already there are skipped.",
    )
    i.add_argument("folder", metavar="DIR", help="an export folder, e.g. results/quick/runs")
    i.set_defaults(func=_cmd_runs)


def _torchrun(nproc: int, given: list[str]) -> int:
    """Run this very command again under torchrun with `nproc` processes on this machine
    (model files reach the ranks through VISFORCE_MODEL_FILES)."""
    import subprocess

    argv, skip = [], False
    for word in given:
        if skip:
            skip = False
        elif word == "--nproc":
            skip = True
        elif not word.startswith("--nproc="):
            argv.append(word)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc-per-node={nproc}", "-m", "bench", *argv]  # fmt: skip
    return subprocess.call(command)


def _cmd_run(args: argparse.Namespace) -> int:
    from bench.data.layout import DatasetError

    if args.nproc < 1:
        print(f"error: --nproc must be >= 1, got {args.nproc}", file=sys.stderr)
        return 2
    if args.nproc > 1 and "WORLD_SIZE" not in os.environ:
        return _torchrun(args.nproc, getattr(args, "argv", sys.argv[1:]))
    from bench.train import TrainingDiverged

    try:
        sets = parse_sets(args.set)
        if args.allow_gaps:
            sets["allow_gaps"] = True
        config = resolve_config(
            args.model,
            profile=args.profile,
            data=args.data,
            window=args.window,
            split=args.split,
            seed=args.seed,
            epochs=args.epochs,
            batch_size=args.batch_size,
            sets=sets,
            device=args.device,
            num_workers=args.workers,
        )
        outcome = run(config, experiment=args.experiment, force=args.force, resume=args.resume)
    except (ValueError, DatasetError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except TrainingDiverged:  # the run is FAILED and `_tracked_run` printed why
        return 1
    return 0 if outcome.status == "FINISHED" else 1


def _cmd_ui(args: argparse.Namespace) -> int:
    """The MLflow UI as a child process group, stopped with this command however it ends
    (Ctrl-C, SIGTERM, SIGHUP): no server is left behind serving. Prints the URL of the
    default experiment's runs page in MLflow's classic training view. A tracking server
    (an http(s) tracking URI) already serves the UI: its URL is printed, nothing started."""

    import mlflow

    uri = mlflow.get_tracking_uri()
    # The experiment shown: --experiment, else visforce-<--profile> (default quick).
    profile = getattr(args, "profile", None) or "quick"
    name = getattr(args, "experiment", None) or f"visforce-{profile}"
    if uri.startswith(("http://", "https://")):
        print(f"MLflow UI of the tracking server: {_ui_url(uri, name)}", flush=True)
        return 0
    url = _ui_url(f"http://127.0.0.1:{args.port}", name, local=True)
    print(f"MLflow UI for {uri} on {url}", flush=True)
    command = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri,
               "--host", "127.0.0.1", "--port", str(args.port)]  # fmt: skip

    try:
        with server_process_group(command) as server:
            return server.wait()
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM/SIGHUP as `Terminated`: a requested stop
        return 0


@contextlib.contextmanager
def server_process_group(command: list[str]):
    """`command` started as a server in its own process group, stopped (the whole group)
    however the `with` block ends. SIGTERM and SIGHUP arrive as `Terminated`; the handlers
    are installed before the server starts, so a signal during its start still stops it."""
    import subprocess

    def stop(signum=None, frame=None):
        raise Terminated(signal.Signals(signum).name if signum else "")

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGHUP)}
    server = None
    try:
        server = subprocess.Popen(command, env=os.environ.copy(), start_new_session=True)
        yield server
    finally:
        if server is not None:
            _stop_process_group(server)
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _ui_url(base: str, experiment: str, *, local: bool = False) -> str:
    """The UI address of `experiment`'s runs page, `BASE/#/experiments/ID?workflowType=
    machine_learning` (MLflow 3 opens in its GenAI view without the parameter), or of the
    experiments list when the experiment does not exist (or the server does not answer).

    The id is read from the tracking store when `local`, else asked of the server at `base`
    over its REST API with a short timeout (MlflowClient retries for minutes against a
    server that is down)."""
    import urllib.parse
    import urllib.request

    base = base.rstrip("/")
    found = None
    try:
        if local:
            from mlflow.tracking import MlflowClient

            from bench.tracking import open_store

            open_store()  # a new SQLite store is initialised by one process at a time
            known = MlflowClient().get_experiment_by_name(experiment)
            found = known.experiment_id if known and known.lifecycle_stage == "active" else None
        else:
            query = urllib.parse.urlencode({"experiment_name": experiment})
            url = f"{base}/api/2.0/mlflow/experiments/get-by-name?{query}"
            with urllib.request.urlopen(url, timeout=5) as answer:
                known = json.load(answer)["experiment"]
            found = (
                known["experiment_id"]
                if known.get("lifecycle_stage", "active") == "active"
                else None
            )
    except Exception:  # no such experiment, an unreadable store, a server that is down
        found = None
    page = f"experiments/{found}" if found else "experiments"
    return f"{base}/#/{page}?workflowType=machine_learning"


def _stop_process_group(process, grace: float = 10.0) -> None:
    """SIGTERM to the whole group of `process` (the server and its workers), then SIGKILL."""
    import os
    import subprocess

    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            return
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            continue
        try:  # the leader is gone; workers of its group may still be stopping
            os.killpg(process.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.5)


def resume_command(config: RunConfig, run_id: str) -> str:
    """The `bench run` command line that continues `run_id` (same configuration hash)."""
    import shlex

    base = RunConfig(model=config.model, profile=config.profile, data=config.data,
                     split=config.split, seed=config.seed, **_profile_values(config.profile))  # fmt: skip
    words = ["bench", "run", "--model", config.model, "--profile", config.profile,
             "--window", str(config.window), "--split", config.split, "--seed", str(config.seed)]  # fmt: skip
    if not config.data.startswith("synthetic:"):
        words += ["--data", config.data]
    for key in SETTABLE:
        value = getattr(config, key)
        if key not in ("window", "seed", "device", "num_workers") and value != getattr(base, key):
            words += ["--set", f"{key}={value}"]
    words += [item for k, v in config.model_args.items() for item in ("--set", f"{k}={v}")]
    if config.world_size > 1:
        words += ["--nproc", str(config.world_size)]
    return shlex.join([*words, "--resume", run_id])


def _cmd_runs(args: argparse.Namespace) -> int:
    """`bench runs --stale`: RUNNING runs whose process is gone, marked KILLED, with the
    command that continues each. `bench runs export|import`: `bench.runs_io`."""
    if getattr(args, "runs_action", None) is not None:
        from bench.runs_io import command

        return command(args)
    from mlflow.tracking import MlflowClient

    from bench.tracking import is_alive, open_store, running_runs, sweep_stale

    open_store()
    experiments = MlflowClient().search_experiments()
    if args.experiment:
        experiments = [e for e in experiments if e.name == args.experiment]
    ids = [e.experiment_id for e in experiments]
    if args.stale:
        dead, alive = sweep_stale(ids) if ids else ([], [])
    else:  # look only: mark nothing
        found = running_runs(ids) if ids else []
        alive = [r for r in found if is_alive(r)]
        dead = [r for r in found if not is_alive(r)]
    for run in alive:
        tags = run.data.tags
        print(f"RUNNING {run.info.run_id} {tags.get('bench.model', '?')}: alive "
              f"(host {tags.get('bench.host', '?')}, pid {tags.get('bench.pid', '?')})")  # fmt: skip
    for run in dead:
        tags = run.data.tags
        print(f"STALE   {run.info.run_id} {tags.get('bench.model', '?')}: process gone "
              f"(host {tags.get('bench.host', '?')}, pid {tags.get('bench.pid', '?')}), "
              + ("now KILLED" if args.stale else "mark it with --stale"))  # fmt: skip
        print(f"        continue with: {tags.get('bench.resume_command', '(unknown)')}")
    if not dead and not alive:
        print("no RUNNING runs")
    return 0


__all__ = [
    "TAG_PREFIX",
    "PreparedData",
    "RunOutcome",
    "find_finished_run",
    "git_commit",
    "prepare_data",
    "resolve_config",
    "run",
    "trace_rows",
]
