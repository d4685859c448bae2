"""`bench run`: one harness that trains, evaluates, times and logs every model to MLflow.

The order of a run, as `run()` reads top to bottom:
  resolve the configuration -> load and check the data -> split (manifest on disk) ->
  config hash -> reuse a FINISHED run with the same hash, or start an MLflow run ->
  frame cache, normalisation -> train (validate, checkpoint every epoch) ->
  test the best-validation weights -> time inference -> log metrics and artifacts.
Names of tags, metrics and artifacts are fixed: tables and the MLflow UI depend on them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench.config import (
    AMP_MODES,
    MAX_WINDOW,
    PROFILES,
    SETTABLE,
    RunConfig,
    code_version,
    config_hash,
    flatten,
    parse_sets,
)
from bench.paths import cache_root

TAG_PREFIX = "bench."


@dataclass
class RunOutcome:
    run_id: str
    status: str
    reused: bool
    metrics: dict[str, float]


# --------------------------------------------------------------------------- configuration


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
    from bench.registry import create_model, get_entry, model_arguments

    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; known profiles: {', '.join(PROFILES)}")
    prof = PROFILES[profile]
    try:
        get_entry(model)
    except KeyError as err:
        raise ValueError(err.args[0]) from None
    sets = dict(sets or {})
    values = {
        "window": prof.window,
        "epochs": prof.epochs,
        "batch_size": prof.batch_size,
        "lr": prof.lr,
        "image_size": prof.image_size,
        "width": prof.width,
        "target_stride": prof.target_stride,
        "timing_repeats": prof.timing_repeats,
        "amp": prof.amp,
        "channels_last": prof.channels_last,
    }
    for key, value in (("window", window), ("epochs", epochs), ("batch_size", batch_size)):
        if value is not None:
            values[key] = value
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
    data_value = (
        str(Path(data).expanduser().resolve())
        if data
        else f"synthetic:{prof.synth}:seed{values.get('data_seed', 0)}"
    )
    config = RunConfig(
        model=model,
        profile=profile,
        data=data_value,
        split=split,
        seed=seed,
        model_args=model_args,
        device=device,
        num_workers=num_workers,
        **values,
    )
    _validate(config)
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


def _validate(config: RunConfig) -> None:
    checks = [
        (1 <= config.window <= MAX_WINDOW, f"window must be in 1..{MAX_WINDOW}", config.window),
        (config.epochs >= 1, "epochs must be >= 1", config.epochs),
        (config.batch_size >= 1, "batch_size must be >= 1", config.batch_size),
        (config.lr > 0, "lr must be > 0", config.lr),
        (config.image_size >= 16, "image_size must be >= 16", config.image_size),
        (config.width > 0, "width must be > 0", config.width),
        (config.target_stride >= 1, "target_stride must be >= 1", config.target_stride),
        (0 < config.train_fraction <= 1, "train_fraction must be in (0, 1]", config.train_fraction),
        (config.amp in AMP_MODES, f"amp must be one of {', '.join(AMP_MODES)}", config.amp),
        (config.timing_repeats >= 1, "timing_repeats must be >= 1", config.timing_repeats),
        (
            config.split in {"random", "grouped"} or config.split.startswith("condition:"),
            "split must be random, grouped or condition:KEY=VALUE",
            config.split,
        ),
    ]
    for ok, message, value in checks:
        if not ok:
            raise ValueError(f"{message}, got {value!r}")
    for key in ("augment", "channels_last", "allow_gaps"):
        if not isinstance(getattr(config, key), bool):
            raise ValueError(f"{key} must be true or false, got {getattr(config, key)!r}")


# --------------------------------------------------------------------------- data


@dataclass
class PreparedData:
    path: Path
    name: str
    content_hash: str
    frames: pd.DataFrame
    split: object  # bench.data.splits.Split
    split_path: Path
    split_hash: str


def prepare_data(config: RunConfig, *, progress: bool = True) -> PreparedData:
    """Load and check the dataset, pick the targets and the split (cheap: no decoding)."""
    from bench.data.layout import load_dataset
    from bench.data.splits import load_or_make_split
    from bench.data.synth import ensure_synthetic
    from bench.data.windows import target_rows

    if config.data.startswith("synthetic:"):
        _, synth_profile, seed_text = config.data.split(":")
        path = ensure_synthetic(synth_profile, seed=int(seed_text[4:]), progress=progress)
        name = f"synthetic-{synth_profile}"
    else:
        path = Path(config.data)
        name = path.name
    index = load_dataset(path, allow_gaps=config.allow_gaps)
    content_hash = index.content_hash()
    targets = target_rows(index.frames, max_window=MAX_WINDOW, stride=config.target_stride)
    if len(targets) < 10:
        raise ValueError(
            f"{path}: only {len(targets)} target frames with {MAX_WINDOW} frames behind them "
            f"(target_stride {config.target_stride}); a 10-fold split needs at least 10"
        )
    split, split_path, split_hash = load_or_make_split(
        index.frames,
        targets,
        config.split,
        seed=0,  # one split for every seed: seeds vary training, not the folds
        content_hash=content_hash,
        window=MAX_WINDOW,
    )
    if config.train_fraction < 1:
        split = split.subsample_train(config.train_fraction, seed=config.seed)
    return PreparedData(path, name, content_hash, index.frames, split, split_path, split_hash)


def trace_rows(
    frames: pd.DataFrame, split, y: np.ndarray, n: int = 100
) -> tuple[np.ndarray, list[str]]:
    """`n` consecutive frames for Figure 4, and the split role of each.

    Test targets are sparse (a tenth of every `target_stride`-th frame), so `n` consecutive
    test frames rarely exist. The trace is instead `n` consecutive frames (each with a full
    window behind it) of one condition: the span holding the most test targets, then the one
    whose force varies most. Each frame is labelled train / val / test / - (not a target), so
    the figure can show which of its frames the model was tested on.
    """
    from bench.data.windows import target_rows

    candidates = target_rows(frames, max_window=MAX_WINDOW, stride=1)
    n = min(n, len(candidates))
    # Candidate rows that follow each other by 1 belong to one segment (a new segment's
    # first MAX_WINDOW - 1 frames are never candidates), so a span is valid when it is dense.
    dense = candidates[n - 1 :] - candidates[: len(candidates) - n + 1] == n - 1
    is_test = np.isin(candidates, split.test).astype(np.int64)
    tests = np.concatenate([[0], np.cumsum(is_test)])
    test_count = tests[n:] - tests[:-n]
    values = y[candidates].astype(np.float64)
    sums = np.concatenate([[0.0], np.cumsum(values)])
    squares = np.concatenate([[0.0], np.cumsum(values**2)])
    variance = (squares[n:] - squares[:-n]) / n - ((sums[n:] - sums[:-n]) / n) ** 2
    score = np.where(dense, test_count + np.clip(variance, 0, 1), -np.inf)
    start = int(np.argmax(score))
    rows = candidates[start : start + n]
    role = {int(r): name for name in ("train", "val", "test") for r in getattr(split, name)}
    return rows, [role.get(int(r), "-") for r in rows]


# --------------------------------------------------------------------------- tracking


def git_commit() -> str:
    """The code's git commit, with "-dirty" when tracked files differ from it; "unknown" outside git."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("-dirty" if dirty else "")


def experiment_id(name: str) -> str:
    import mlflow

    experiment = mlflow.get_experiment_by_name(name)
    if experiment is None:
        return mlflow.create_experiment(name)
    if experiment.lifecycle_stage == "deleted":
        raise ValueError(f"MLflow experiment {name!r} is deleted; restore it or choose another")
    return experiment.experiment_id


def find_finished_run(exp_id: str, chash: str):
    """The newest FINISHED run of the experiment with this config hash, or None."""
    from mlflow.tracking import MlflowClient

    runs = MlflowClient().search_runs(
        [exp_id],
        filter_string=f"tags.`bench.config_hash` = '{chash}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    return runs[0] if runs else None


def checkpoint_path(run_id: str) -> Path:
    return cache_root() / "checkpoints" / f"{run_id}.pt"


def _summary(run_id: str, status: str, metrics: dict, note: str = "") -> str:
    keys = ("test_r2", "test_rmse", "test_mae", "test_rmse_newton", "infer_ms_per_sample_b1")
    shown = " ".join(f"{k}={metrics[k]:.4f}" for k in keys if k in metrics)
    return f"run {run_id} {status}{note}: {shown}"


# --------------------------------------------------------------------------- the run


def run(
    config: RunConfig,
    *,
    experiment: str | None = None,
    force: bool = False,
    resume: str | None = None,
    progress: bool = True,
) -> RunOutcome:
    """Train, evaluate, time and log one configuration, or reuse its FINISHED run."""
    import mlflow
    import torch
    from mlflow.tracking import MlflowClient

    data = prepare_data(config, progress=progress)
    code = code_version(config.model)
    chash = config_hash(config, data_hash=data.content_hash, code=code)
    exp_name = experiment or f"visforce-{config.profile}"
    exp_id = experiment_id(exp_name)
    client = MlflowClient()

    if resume is None and not force:
        cached = find_finished_run(exp_id, chash)
        if cached is not None:
            print(_summary(cached.info.run_id, "FINISHED", cached.data.metrics, " (reused)"))
            return RunOutcome(cached.info.run_id, "FINISHED", True, dict(cached.data.metrics))
    if resume is not None:
        previous = client.get_run(resume)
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

    from bench.timing import resolve_device

    device = resolve_device(config.device)
    mlflow.set_system_metrics_sampling_interval(5)
    active = mlflow.start_run(
        run_id=resume,
        experiment_id=None if resume else exp_id,
        run_name=None
        if resume
        else f"{config.model}-{config.profile}-w{config.window}-s{config.seed}",
        log_system_metrics=True,
    )
    run_id = active.info.run_id
    try:
        if resume is None:
            mlflow.log_params(flatten(config))
        mlflow.set_tags(
            {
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
                "bench.device": _device_name(device),
                "bench.torch_version": torch.__version__,
                "bench.threads": str(torch.get_num_threads()),
                "bench.checkpoint": str(checkpoint_path(run_id)),
            }
        )
        metrics = _train_and_evaluate(config, data, device, run_id, chash, code, resume, progress)
    except KeyboardInterrupt:
        mlflow.set_tag("bench.error", "interrupted (KeyboardInterrupt)")
        mlflow.end_run("KILLED")
        print(f"run {run_id} KILLED; continue it with --resume {run_id}", file=sys.stderr)
        raise
    except BaseException as err:
        mlflow.set_tag("bench.error", f"{type(err).__name__}: {err}"[:4000])
        mlflow.end_run("FAILED")
        print(
            f"run {run_id} FAILED; the last checkpoint is kept at {checkpoint_path(run_id)}",
            file=sys.stderr,
        )
        raise
    mlflow.end_run("FINISHED")
    print(_summary(run_id, "FINISHED", metrics))
    return RunOutcome(run_id, "FINISHED", False, metrics)


def _device_name(device) -> str:
    import platform

    import torch

    if device.type == "cuda":
        return f"cuda:{torch.cuda.get_device_name(device)}"
    return f"cpu:{platform.processor() or platform.machine()}"


def _train_and_evaluate(
    config: RunConfig,
    data: PreparedData,
    device,
    run_id: str,
    chash: str,
    code: str,
    resume: str | None,
    progress: bool,
) -> dict[str, float]:
    import mlflow
    import torch

    from bench.data.augment import HybridAugment
    from bench.data.cache import build_frame_cache
    from bench.data.loader import ClipDataset, make_loader
    from bench.data.normalize import ForceScaler, ImageStats
    from bench.evaluate import final_metrics
    from bench.figures import plot_loss_curve, plot_trace
    from bench.perf import count_parameters, model_summary
    from bench.registry import create_model
    from bench.timing import apply_channels_last, time_inference
    from bench.train import TrainState, fit, load_checkpoint, predict, seed_everything

    frames, split = data.frames, data.split
    cache = build_frame_cache(frames, data.content_hash, config.image_size, progress=progress)
    forces = frames["force"].to_numpy(np.float64)
    scaler = ForceScaler.fit(forces[split.train])
    y = np.asarray(scaler.transform(forces), dtype=np.float32)
    stats = ImageStats.fit(cache, split.train, seed=0)

    def dataset(targets):
        return ClipDataset(cache, frames, targets, config.window, y)

    train_set = dataset(split.train)
    loader_kw = {
        "batch_size": config.batch_size,
        "seed": config.seed,
        "num_workers": config.num_workers,
    }
    val_loader = make_loader(dataset(split.val), shuffle=False, **loader_kw)
    test_loader = make_loader(dataset(split.test), shuffle=False, **loader_kw)

    seed_everything(config.seed)
    model = create_model(config.model, **config.model_kwargs()).to(device)
    if config.channels_last:
        apply_channels_last(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    ckpt = checkpoint_path(run_id)
    state = load_checkpoint(ckpt, model, optimizer) if resume else TrainState()
    augment = HybridAugment(config.rotation_deg, config.shift) if config.augment else None

    def log_epoch(record: dict) -> None:
        step = record["epoch"]
        mlflow.log_metrics({k: v for k, v in record.items() if k != "epoch"}, step=step)

    start = time.perf_counter()
    state = fit(
        model,
        optimizer,
        state,
        epochs=config.epochs,
        make_train_loader=lambda epoch: make_loader(
            train_set, shuffle=True, epoch=epoch, **loader_kw
        ),
        val_loader=val_loader,
        device=device,
        stats=stats,
        augment=augment,
        seed=config.seed,
        amp=config.amp,
        channels_last=config.channels_last,
        checkpoint=ckpt,
        on_epoch_end=log_epoch,
        progress=progress,
    )
    train_wall = time.perf_counter() - start

    model.load_state_dict(state.best_weights)
    rows, y_true, y_pred = predict(
        model,
        test_loader,
        device=device,
        stats=stats,
        amp=config.amp,
        channels_last=config.channels_last,
        progress=progress,
        desc="test",
    )
    predictions = frames.loc[rows, ["condition", "object", "angle", "lux", "frame"]].reset_index(
        drop=True
    )
    predictions["y_true"] = y_true.astype(np.float64)
    predictions["y_pred"] = y_pred.astype(np.float64)
    predictions["y_true_newton"] = scaler.inverse(predictions["y_true"].to_numpy())
    predictions["y_pred_newton"] = scaler.inverse(predictions["y_pred"].to_numpy())

    metrics = final_metrics(predictions)

    # Figure 4: the best model over 100 consecutive frames (see `trace_rows`).
    rows_t, roles = trace_rows(frames, split, y)
    _, trace_true, trace_pred = predict(
        model,
        make_loader(dataset(rows_t), shuffle=False, **loader_kw),
        device=device,
        stats=stats,
        amp=config.amp,
        channels_last=config.channels_last,
        progress=False,
    )
    trace = frames.loc[rows_t, ["condition", "object", "angle", "lux", "frame"]].reset_index(
        drop=True
    )
    trace["role"] = roles
    trace["y_true"] = trace_true.astype(np.float64)
    trace["y_pred"] = trace_pred.astype(np.float64)
    timing = time_inference(
        model,
        (3, config.window, config.image_size, config.image_size),
        (1, 32),
        device=device,
        repeats=config.timing_repeats,
        amp=config.amp,
        channels_last=config.channels_last,
    )
    metrics.update(
        {
            "infer_ms_per_sample_b1": timing[1],
            "infer_ms_per_sample_b32": timing[32],
            "train_samples_per_s": state.train_samples / max(state.train_seconds, 1e-9),
            "train_minutes": train_wall / 60,
            "params": float(count_parameters(model)),
            # Counted on a meta-device copy, as `bench list` does: no compute, and the fused
            # LSTM op (which FlopCounterMode misses on real CPU tensors) is counted.
            "gflops_per_clip": model_summary(config.model, **config.model_kwargs())["gflops"],
            "best_epoch": float(state.best_epoch),
            "n_train": float(len(split.train)),
            "n_val": float(len(split.val)),
            "n_test": float(len(split.test)),
        }
    )
    mlflow.log_metrics(metrics)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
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
            "normalisation": {
                "force_min": scaler.fmin,
                "force_max": scaler.fmax,
                "image_mean": list(stats.mean),
                "image_std": list(stats.std),
            },
            "best_epoch": state.best_epoch,
        }
        (out / "config.json").write_text(json.dumps(description, indent=2, default=str))
        predictions.to_csv(out / "predictions.csv", index=False)
        history = pd.DataFrame(state.history)
        title = f"{config.model} ({config.profile} profile, {data.name})"
        plot_loss_curve(history, out / "loss_curve.png", title=title)
        trace.to_csv(out / "trace.csv", index=False)
        plot_trace(trace, out / "trace.png", title=title)
        for name in ("config.json", "predictions.csv", "trace.csv", "loss_curve.png", "trace.png"):
            mlflow.log_artifact(str(out / name))
        mlflow.log_artifact(str(data.split_path), artifact_path="split")
        for sidecar in data.split_path.parent.glob(data.split_path.stem + "*"):
            if sidecar != data.split_path:
                mlflow.log_artifact(str(sidecar), artifact_path="split")
        torch.save(state.best_weights, out / "state_dict.pt")
        mlflow.log_artifact(str(out / "state_dict.pt"), artifact_path="model")
    return metrics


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

    t = subparsers.add_parser("time", help="time a model's inference alone, logged as a run")
    t.add_argument("--model", required=True)
    t.add_argument("--window", type=int, default=32)
    t.add_argument("--image-size", type=int, default=112)
    t.add_argument("--width", type=float, default=1.0)
    t.add_argument("--batch-sizes", default="1,32")
    t.add_argument("--repeats", type=int, default=10)
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="model argument")
    t.add_argument("--amp", default="off", choices=AMP_MODES)
    t.add_argument("--channels-last", action="store_true")
    t.add_argument("--device", default="auto")
    t.add_argument("--experiment", default="visforce-timing")
    t.set_defaults(func=_cmd_time)

    u = subparsers.add_parser("ui", help="start the MLflow UI on 127.0.0.1")
    u.add_argument("--port", type=int, default=5000)
    u.set_defaults(func=_cmd_ui)


def _cmd_run(args: argparse.Namespace) -> int:
    from bench.data.layout import DatasetError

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
    except (ValueError, DatasetError, FileNotFoundError, NotADirectoryError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0 if outcome.status == "FINISHED" else 1


def _cmd_time(args: argparse.Namespace) -> int:
    import mlflow
    import torch

    from bench.perf import count_parameters, model_summary
    from bench.registry import create_model
    from bench.timing import apply_channels_last, resolve_device, time_inference

    try:
        batch_sizes = tuple(int(b) for b in args.batch_sizes.split(","))
        model_args = parse_sets(args.set)
        device = resolve_device(args.device)
        model = create_model(
            args.model,
            window=args.window,
            image_size=args.image_size,
            width=args.width,
            **model_args,
        ).to(device)
    except (ValueError, TypeError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.channels_last:
        apply_channels_last(model)
    shape = (3, args.window, args.image_size, args.image_size)
    timing = time_inference(
        model,
        shape,
        batch_sizes,
        device=device,
        repeats=args.repeats,
        amp=args.amp,
        channels_last=args.channels_last,
    )
    mlflow.set_experiment(args.experiment)
    with mlflow.start_run(run_name=f"time-{args.model}") as active:
        mlflow.log_params(
            {
                "model": args.model,
                "window": args.window,
                "image_size": args.image_size,
                "width": args.width,
                "amp": args.amp,
                "channels_last": args.channels_last,
                "repeats": args.repeats,
                **{f"model_args.{k}": v for k, v in model_args.items()},
            }
        )
        mlflow.set_tags(
            {
                "bench.kind": "timing",
                "bench.model": args.model,
                "bench.device": _device_name(device),
                "bench.torch_version": torch.__version__,
                "bench.threads": str(torch.get_num_threads()),
                "bench.git_commit": git_commit(),
            }
        )
        metrics = {f"infer_ms_per_sample_b{b}": ms for b, ms in timing.items()}
        metrics["params"] = float(count_parameters(model))
        metrics["gflops_per_clip"] = model_summary(
            args.model,
            window=args.window,
            image_size=args.image_size,
            width=args.width,
            **model_args,
        )["gflops"]
        mlflow.log_metrics(metrics)
    shown = ", ".join(f"batch {b}: {ms:.3f} ms/sample" for b, ms in timing.items())
    print(f"{args.model} on {_device_name(device)} ({torch.get_num_threads()} threads): {shown}")
    print(f"logged as run {active.info.run_id} in experiment {args.experiment}")
    return 0


def _cmd_ui(args: argparse.Namespace) -> int:
    import mlflow

    uri = mlflow.get_tracking_uri()
    print(f"MLflow UI for {uri} on http://127.0.0.1:{args.port}")
    command = [
        sys.executable,
        "-m",
        "mlflow",
        "ui",
        "--backend-store-uri",
        uri,
        "--host",
        "127.0.0.1",
        "--port",
        str(args.port),
    ]
    return subprocess.call(command, env=os.environ.copy())


__all__ = ["RunOutcome", "prepare_data", "resolve_config", "run"]
