"""The recipe: every step that decides a run's result, in the order it happens.

    data          prepare_data       read and check the dataset, pick targets, split (manifest)
    frames        decode_frames      decode every frame once into the uint8 cache
    normalise     fit_normalisation  force min-max and image mean/std from the training fold
                                     (these three: `bench.recipe.prepare`)
    model         build_model        the registered model on the run's `Runtime`, seeded
    optimiser     build_optimizer    Adam on MSE (paper Sec. 4.1), and build_schedule (lr)
    fit           fit                train, validate, checkpoint every epoch (`bench.recipe.
                                     checkpoint`), keep the best, until the stopping rule or
                                     the epoch budget ends it
    test          test_best          best-validation weights on the test fold, Figure 4 trace

`train_and_test` runs the steps after `decode_frames` top to bottom; the harness calls
`prepare_data` and `decode_frames` first, before any MLflow run exists, so bad data never
leaves a FAILED run. This module and everything of the project it imports make up the run
cache's code fingerprint (docs/architecture.md, "The run cache"); orchestration (MLflow,
artifacts, tables, the CLI) lives elsewhere and does not invalidate runs.

Clips arrive as uint8 `(B, 3, T, H, W)` and are standardised (and, for training, augmented)
on the device, as late as possible.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import torch.nn as nn
from tqdm.auto import tqdm

from bench.contract import frames_read
from bench.data.augment import HybridAugment, affine_warp
from bench.data.loader import prefetched
from bench.data.normalize import ImageStats, standardize
from bench.recipe.checkpoint import TrainState, load_checkpoint, save_checkpoint
from bench.recipe.config import MAX_WINDOW, RunConfig
from bench.recipe.diagnostics import (
    DeadUnits,
    GradientNorms,
    epoch_evidence,
    note_gradients,
    prediction_spread,
)
from bench.recipe.distributed import Distributed, loss_weight, steps_per_epoch
from bench.recipe.evaluate import final_metrics, regression_metrics, trace_lag
from bench.recipe.prepare import Normalisation, PreparedData, fit_normalisation
from bench.recipe.runtime import Runtime

# --------------------------------------------------------------------------- model, optimiser


def seed_everything(seed: int) -> None:
    """Python, NumPy and torch RNGs (DataLoader workers are seeded by `make_loader`)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def build_model(config: RunConfig, runtime: Runtime) -> nn.Module:
    """The registered model, its weights drawn from the run's seed, placed by `runtime`."""
    from bench.registry import create_model

    seed_everything(config.seed)
    return runtime.model(create_model(config.model, **config.model_kwargs()))


def build_optimizer(config: RunConfig, model: nn.Module) -> torch.optim.Optimizer:
    return torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)


@dataclass
class Schedule:
    """The learning rate over the epoch budget: cosine annealing stepped per epoch, or
    one-cycle (warm-up then annealing, Smith 2018) stepped per batch; `none` keeps lr."""

    scheduler: torch.optim.lr_scheduler.LRScheduler
    per_batch: bool

    def state_dict(self) -> dict:
        return self.scheduler.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.scheduler.load_state_dict(state)


def build_schedule(config: RunConfig, optimizer, batches_per_epoch: int) -> Schedule | None:
    if config.schedule == "cosine":
        cosine = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config.epochs)
        return Schedule(cosine, per_batch=False)
    if config.schedule == "onecycle":
        total = config.epochs * max(1, batches_per_epoch)
        cycle = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=config.lr, total_steps=total)
        return Schedule(cycle, per_batch=True)
    return None


# --------------------------------------------------------------------------- the loop


@dataclass
class Batches:
    """The clip loaders of a run: training (reshuffled per epoch), validation, test."""

    config: RunConfig
    data: PreparedData
    targets: np.ndarray  # normalised force of every frame
    dist: Distributed = field(default_factory=Distributed)

    def training(self, epoch: int):
        """The training batches of `epoch`: the (seed, epoch) order; under DDP this rank's
        slice of each global batch, tagged with its place in the batch."""
        if not self.dist.active:
            return self.loader(self.data.split.train, shuffle=True, epoch=epoch)
        return self._sharded(epoch)

    def _sharded(self, epoch: int):
        from torch.utils.data import DataLoader

        from bench.data.loader import ClipDataset, make_loader

        rows = self.data.split.train
        # The single-process loader's order, read off an index-only twin of it.
        order = make_loader(_Indices(len(rows)), self.config.batch_size, shuffle=True,
                            seed=self.config.seed, epoch=epoch)  # fmt: skip
        shards = self.dist.shard([list(batch) for batch in order])
        dataset = ClipDataset(self.data.cache, self.data.frames, rows, self.config.window,
                              self.targets)  # fmt: skip
        loader = DataLoader(dataset, batch_sampler=[idx for idx, _, _ in shards],
                            collate_fn=_as_is, num_workers=self.config.num_workers)  # fmt: skip
        for batch, (_, offset, size) in zip(loader, shards):
            yield {**batch, "shard": (offset, size)}

    def loader(self, rows, *, shuffle: bool = False, epoch: int = 0):
        from bench.data.loader import ClipDataset, make_loader

        dataset = ClipDataset(
            self.data.cache, self.data.frames, rows, self.config.window, self.targets
        )
        return make_loader(
            dataset,
            shuffle=shuffle,
            epoch=epoch,
            batch_size=self.config.batch_size,
            seed=self.config.seed,
            num_workers=self.config.num_workers,
        )


class _Indices(torch.utils.data.Dataset):
    """0..n-1, so a loader twin yields the batch order of the real one."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> int:
        return i

    def __getitems__(self, indices):
        return list(indices)


def _as_is(batch):
    return batch


def _prepare(
    batch: dict, runtime: Runtime, stats: ImageStats, augment=None, generator=None, frames=None
):
    """uint8 clips -> standardised (augmented) float clips on the device, in the model's layout.

    `frames`: the window positions the model reads (`bench.contract.frames_read`); only
    those are standardised and warped, the others are zeros. The draws and the values of
    the frames read are the same as with every frame prepared (one transform per clip, each
    frame warped on its own). A DDP shard draws the transforms of its whole global batch and
    keeps its own rows, so every clip gets the transform it gets in a single process.
    """
    uint8 = batch["clip"]
    if frames is not None:
        uint8 = uint8[:, :, frames]
    clips = standardize(uint8.to(runtime.device, non_blocking=True), stats)
    if augment is not None and "shard" in batch and (augment.rotation_deg or augment.shift):
        offset, size = batch["shard"]
        angle, shift = augment.sample(size, generator)
        rows = slice(offset, offset + clips.shape[0])
        clips = affine_warp(clips, angle[rows].to(clips.device), shift[rows].to(clips.device))
    elif augment is not None:
        clips = augment(clips, generator)
    if frames is not None:
        full = clips.new_zeros(batch["clip"].shape)
        full[:, :, frames] = clips
        clips = full
    return runtime.inputs(clips), batch["target"].to(runtime.device).float()


def _frames(model: nn.Module, batch: dict) -> list[int] | None:
    """The positions of the batch's window that `model` reads (None: all of them)."""
    return frames_read(model, batch["clip"].shape[2])


class TrainingDiverged(FloatingPointError):
    """The training loss stopped being a finite number: the run cannot recover from it.

    `epoch` and `batch` count from 1 (as the progress bars do); `loss` is the value seen."""

    def __init__(self, epoch: int, batch: int, loss: float) -> None:
        super().__init__(f"training diverged at epoch {epoch}, batch {batch}: loss {loss} "
                         "(try a lower lr)")  # fmt: skip
        self.epoch, self.batch, self.loss = epoch, batch, loss

    def __reduce__(self):  # pickled by submitit jobs: rebuilt from the fields, not the text
        return type(self), (self.epoch, self.batch, self.loss)


def train_one_epoch(
    model: nn.Module,
    loader,
    optimizer,
    runtime: Runtime,
    stats: ImageStats,
    augment: HybridAugment | None,
    generator: torch.Generator,
    *,
    schedule: Schedule | None = None,
    dist: Distributed | None = None,
    epoch: int = 0,
    progress: bool = True,
    desc: str = "train",
) -> tuple[float, int, float]:
    """One pass over `loader`; returns (mean MSE, samples, seconds), over all ranks.

    A loss that is not finite raises `TrainingDiverged`, naming `epoch` (0-based here,
    1-based in the message) and the batch. On the rank that logs, each step's gradient
    norms by layer group are kept for the epoch's record (`bench.recipe.diagnostics`):
    the gradients are the all-reduced ones there, read after `backward()`."""
    model.train()
    loss_fn = nn.MSELoss()
    total, count = 0.0, 0
    start = time.perf_counter()
    world = dist.world if dist is not None else 1
    norms = GradientNorms(model) if dist is None or dist.is_main else None
    bar = tqdm(loader, desc=desc, leave=False, disable=not progress)

    def prepare(batch: dict) -> tuple:
        return batch, *_prepare(batch, runtime, stats, augment, generator, _frames(model, batch))

    # Loading and augmentation of the next batches run beside this step (one thread, in
    # order, so the augmentation draws are those of a plain loop).
    for number, (batch, clips, targets) in enumerate(prefetched(bar, prepare), start=1):
        with runtime.autocast():
            pred = model(clips)
        loss = loss_fn(pred.float(), targets)
        if not torch.isfinite(loss):
            bar.close()  # the error line is not left behind a half-drawn bar
            raise TrainingDiverged(epoch + 1, number, loss.item())
        optimizer.zero_grad(set_to_none=True)
        if "shard" in batch:
            # DDP averages gradients over ranks; weighting each shard by its share of the
            # global batch makes that average the gradient of the global batch's mean loss.
            (loss * loss_weight(len(targets), batch["shard"][1], world)).backward()
        else:
            loss.backward()
        if norms is not None:
            norms.add()
        optimizer.step()
        if schedule is not None and schedule.per_batch:
            schedule.scheduler.step()
        total += loss.item() * len(targets)
        count += len(targets)
    if dist is not None and dist.active:
        total, count = dist.sum(total, count)
    if norms is not None:
        note_gradients(model, norms)
    return total / max(count, 1), int(count), time.perf_counter() - start


@torch.inference_mode()
def predict(
    model: nn.Module,
    loader,
    runtime: Runtime,
    stats: ImageStats,
    *,
    progress: bool = True,
    desc: str = "eval",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(target rows, y_true, y_pred) over `loader`, model in eval mode."""
    model.eval()
    rows, y_true, y_pred = [], [], []
    bar = tqdm(loader, desc=desc, leave=False, disable=not progress)

    def prepare(batch: dict) -> tuple:
        return batch, *_prepare(batch, runtime, stats, frames=_frames(model, batch))

    for batch, clips, targets in prefetched(bar, prepare):
        with runtime.autocast():
            pred = model(clips)
        rows.append(batch["row"].numpy())
        y_true.append(targets.cpu().numpy())
        y_pred.append(pred.float().cpu().numpy())
    return np.concatenate(rows), np.concatenate(y_true), np.concatenate(y_pred)


def _validate(model, loader, runtime, stats, batches: Batches, progress: bool) -> dict:
    """Validation metrics, computed on rank 0 and handed to every rank (so that all of them
    keep the same best epoch and stop at the same epoch), with the epoch's evidence of
    collapse under "evidence" (`bench.recipe.diagnostics.epoch_evidence`: the prediction
    spread, the dead ReLU units of this pass, the training pass's gradient norms)."""
    val = None
    if batches.dist.is_main:
        with DeadUnits(model) as units:
            _, y_true, y_pred = predict(model, loader, runtime, stats, progress=progress,
                                        desc="validate")  # fmt: skip
        val = regression_metrics(y_true, y_pred)
        val["evidence"] = epoch_evidence(model, y_true, y_pred, units)
    return batches.dist.broadcast(val)


def fit(
    model: nn.Module,
    optimizer,
    state: TrainState,
    *,
    config: RunConfig,
    batches: Batches,
    runtime: Runtime,
    stats: ImageStats,
    checkpoint: Path,
    on_epoch_end: Callable[[dict], None],
    schedule: Schedule | None = None,
    trainer: nn.Module | None = None,
    progress: bool = True,
    on_budget: Callable[[TrainState], None] | None = None,
) -> TrainState:
    """Train from `state.epoch` until the stopping rule or the budget (`config.epochs`) ends
    it, validating and checkpointing after every epoch.

    `trainer` is the module the training pass runs (the DDP wrapper of `model` under
    torchrun; `model` itself otherwise). `on_epoch_end(record)` receives each epoch's record
    (train_loss, val_loss, val_rmse, val_r2, epoch_seconds, lr) after the checkpoint is
    written, so a crash in logging never loses a finished epoch. After an epoch that ends
    one of `config.budgets`, rank 0 calls `on_budget(state)` (`budget_test`).
    """
    augment = HybridAugment(config.rotation_deg, config.shift) if config.augment else None
    val_loader = batches.loader(batches.data.split.val)
    epochs, dist = config.epochs, batches.dist
    bar = tqdm(total=epochs, desc="epochs", initial=state.epoch, disable=not progress)
    while not state.should_stop(config.patience, epochs):
        epoch = state.epoch
        # Order and augmentation of an epoch depend on (seed, epoch) alone, so a resumed run
        # sees the same batches as an uninterrupted one.
        generator = torch.Generator().manual_seed(config.seed * 1000 + epoch)
        lr = optimizer.param_groups[0]["lr"]
        train_loss, samples, seconds = train_one_epoch(
            trainer or model, batches.training(epoch), optimizer, runtime, stats, augment,
            generator, schedule=schedule, dist=dist, epoch=epoch, progress=progress,
            desc=f"epoch {epoch + 1}/{epochs}",
        )  # fmt: skip
        if schedule is not None and not schedule.per_batch:
            schedule.scheduler.step()
        val = _validate(model, val_loader, runtime, stats, batches, progress)
        record = {"epoch": epoch, "train_loss": train_loss, "val_loss": val["mse"],
                  "val_rmse": val["rmse"], "val_r2": val["r2"], "epoch_seconds": seconds,
                  "lr": lr}  # fmt: skip
        record.update(val.get("evidence", {}))
        state.train_samples += samples
        state.end_epoch(record, model, config.min_delta)
        if dist.is_main:
            save_checkpoint(checkpoint, model, optimizer, state, schedule)
            on_epoch_end(record)
            if on_budget is not None and state.epoch in config.budgets:
                on_budget(state)
        dist.barrier()
        bar.update(1)
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val['mse']:.4f}", r2=f"{val['r2']:.3f}")
    bar.close()
    return state


# --------------------------------------------------------------------------- test


FRAME_COLUMNS = ["condition", "object", "angle", "lux", "frame"]


def prediction_frame(
    data: PreparedData, rows, y_true, y_pred, norm: Normalisation | None = None
) -> pd.DataFrame:
    """One row per predicted frame: its condition, frame number, true and predicted force
    (normalised, and in newtons when `norm` is given)."""
    frame = data.frames.loc[rows, FRAME_COLUMNS].reset_index(drop=True)
    frame["y_true"] = np.asarray(y_true).astype(np.float64)
    frame["y_pred"] = np.asarray(y_pred).astype(np.float64)
    if norm is not None:
        frame["y_true_newton"] = norm.force.inverse(frame["y_true"].to_numpy())
        frame["y_pred_newton"] = norm.force.inverse(frame["y_pred"].to_numpy())
    return frame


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


@dataclass
class TestResult:
    predictions: pd.DataFrame  # one row per test target (predictions.csv)
    trace: pd.DataFrame  # Figure 4: 100 consecutive frames (trace.csv)
    metrics: dict[str, float]  # paper Eq. 7-10, overall and per object / angle / light


def test_best(
    model: nn.Module,
    state: TrainState,
    batches: Batches,
    runtime: Runtime,
    norm: Normalisation,
    *,
    progress: bool = True,
) -> TestResult:
    """The best-validation weights on the test fold, and on the Figure 4 trace."""
    data = batches.data
    model.load_state_dict(state.best_weights)
    rows, y_true, y_pred = predict(model, batches.loader(data.split.test), runtime, norm.image,
                                   progress=progress, desc="test")  # fmt: skip
    predictions = prediction_frame(data, rows, y_true, y_pred, norm)
    trace_at, roles = trace_rows(data.frames, data.split, batches.targets)
    rows_t, trace_true, trace_pred = predict(model, batches.loader(trace_at), runtime, norm.image,
                                             progress=False)  # fmt: skip
    trace = prediction_frame(data, rows_t, trace_true, trace_pred)
    trace.insert(len(FRAME_COLUMNS), "role", roles)
    metrics = final_metrics(predictions)
    # How much the predictions vary against the truth: ~0 for a collapsed (constant) model.
    metrics["test_pred_spread"] = prediction_spread(y_true, y_pred)
    # How late the prediction follows the truth over the 100-frame trace (Table 5 (6)).
    metrics["trace_lag_frames"] = trace_lag(trace["y_true"], trace["y_pred"])
    return TestResult(predictions, trace, metrics)


test_best.__test__ = False  # not a pytest test


def budget_test(
    model: nn.Module, state: TrainState, batches: Batches, runtime: Runtime, norm: Normalisation
) -> TestResult:
    """`test_best` in the middle of training: the best-validation weights so far on the test
    fold, then the model's own weights put back exactly, so that the epochs after it train
    as they would have without it (one training read at every budget of `config.budgets`)."""
    current = {k: v.detach().clone() for k, v in model.state_dict().items()}
    try:
        return test_best(model, state, batches, runtime, norm, progress=False)
    finally:
        model.load_state_dict(current)


# --------------------------------------------------------------------------- the recipe


@dataclass
class Trained:
    """What the recipe hands back to the harness to log."""

    model: nn.Module
    state: TrainState
    norm: Normalisation
    test: TestResult
    train_wall_seconds: float


def train_and_test(
    config: RunConfig,
    data: PreparedData,
    runtime: Runtime,
    *,
    checkpoint: Path,
    resume: bool = False,
    on_epoch_end: Callable[[dict], None] = lambda record: None,
    dist: Distributed | None = None,
    progress: bool = True,
    on_budget: Callable[[int, TestResult, TrainState], None] | None = None,
) -> Trained:
    """Normalise, build, fit and test one run (after `prepare_data` and `decode_frames`).

    Under torchrun (`dist` active) every rank trains its shard through DDP; rank 0 alone
    tests, and the other ranks hand back no test result. `on_budget(epochs, result, state)`
    receives the test of each budget of `config.budgets` as training reaches it."""
    dist = dist or runtime.dist
    norm = fit_normalisation(data)
    targets = np.asarray(norm.force.transform(data.frames["force"].to_numpy(np.float64)),
                         dtype=np.float32)  # fmt: skip
    batches = Batches(config, data, targets, dist)
    model = build_model(config, runtime)
    trainer = _data_parallel(model, runtime) if dist.active else None
    optimizer = build_optimizer(config, model)
    # The steps an epoch takes (one fewer under DDP where a short last batch is merged).
    batches_per_epoch = steps_per_epoch(len(data.split.train), config.batch_size, dist.world)
    schedule = build_schedule(config, optimizer, batches_per_epoch)
    state = load_checkpoint(checkpoint, model, optimizer, schedule) if resume else TrainState()

    def tested(state: TrainState) -> None:
        if on_budget is not None:
            on_budget(state.epoch, budget_test(model, state, batches, runtime, norm), state)

    start = time.perf_counter()
    state = fit(model, optimizer, state, config=config, batches=batches, runtime=runtime,
                stats=norm.image, checkpoint=checkpoint, on_epoch_end=on_epoch_end,
                schedule=schedule, trainer=trainer, progress=progress, on_budget=tested)  # fmt: skip
    train_wall = time.perf_counter() - start
    result = (
        test_best(model, state, batches, runtime, norm, progress=progress) if dist.is_main else None
    )
    return Trained(model, state, norm, result, train_wall)


def _data_parallel(model: nn.Module, runtime: Runtime) -> nn.Module:
    """`model` wrapped in DistributedDataParallel (gradients all-reduced, buffers from
    rank 0); on GPUs it runs on this rank's device."""
    from torch.nn.parallel import DistributedDataParallel

    ids = [runtime.device.index] if runtime.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids)
