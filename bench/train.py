"""The training loop, top to bottom: Adam on MSE (paper Sec. 4.1), validation every epoch,
best-validation weights kept, a checkpoint after every epoch.

Clips arrive as uint8 `(B, 3, T, H, W)` and are standardised (and, for training, augmented)
on the device, as late as possible.
"""

from __future__ import annotations

import copy
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from tqdm.auto import tqdm

from bench.data.augment import HybridAugment
from bench.data.normalize import ImageStats, standardize
from bench.evaluate import regression_metrics
from bench.timing import autocast, to_memory_format


def seed_everything(seed: int) -> None:
    """Python, NumPy and torch RNGs (DataLoader workers are seeded by `make_loader`)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@dataclass
class TrainState:
    """What a checkpoint holds: enough to continue a run where it stopped."""

    epoch: int = 0  # epochs completed
    best_val_loss: float = float("inf")
    best_epoch: int = -1
    best_weights: dict | None = None
    history: list[dict] = field(default_factory=list)  # one record per completed epoch
    train_seconds: float = 0.0
    train_samples: int = 0


def save_checkpoint(path: Path, model: nn.Module, optimizer, state: TrainState) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "state": state.__dict__,
            "torch_rng": torch.get_rng_state(),
        },
        tmp,
    )
    tmp.replace(path)  # a crash mid-write never leaves a torn checkpoint


def load_checkpoint(path: Path, model: nn.Module, optimizer) -> TrainState:
    payload = torch.load(path, map_location="cpu", weights_only=False)
    model.load_state_dict(payload["model"])
    optimizer.load_state_dict(payload["optimizer"])
    torch.set_rng_state(payload["torch_rng"])
    return TrainState(**payload["state"])


def _prepare(
    batch: dict,
    device: torch.device,
    stats: ImageStats,
    channels_last: bool,
    augment: HybridAugment | None = None,
    generator: torch.Generator | None = None,
):
    """uint8 clips -> standardised (augmented) float clips on the device, in the model's layout."""
    clips = standardize(batch["clip"].to(device, non_blocking=True), stats)
    if augment is not None:
        clips = augment(clips, generator)
    return to_memory_format(clips, channels_last), batch["target"].to(device).float()


def train_one_epoch(
    model: nn.Module,
    loader,
    optimizer,
    *,
    device: torch.device,
    stats: ImageStats,
    augment: HybridAugment | None,
    generator: torch.Generator,
    amp: str = "off",
    channels_last: bool = False,
    progress: bool = True,
    desc: str = "train",
) -> tuple[float, int, float]:
    """One pass over `loader`; returns (mean MSE, samples, seconds)."""
    model.train()
    loss_fn = nn.MSELoss()
    total, count = 0.0, 0
    start = time.perf_counter()
    for batch in tqdm(loader, desc=desc, leave=False, disable=not progress):
        clips, targets = _prepare(batch, device, stats, channels_last, augment, generator)
        with autocast(device, amp):
            pred = model(clips)
        loss = loss_fn(pred.float(), targets)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss became {loss.item()} (try a lower lr)")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += loss.item() * len(targets)
        count += len(targets)
    return total / max(count, 1), count, time.perf_counter() - start


@torch.inference_mode()
def predict(
    model: nn.Module,
    loader,
    *,
    device: torch.device,
    stats: ImageStats,
    amp: str = "off",
    channels_last: bool = False,
    progress: bool = True,
    desc: str = "eval",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(target rows, y_true, y_pred) over `loader`, model in eval mode."""
    model.eval()
    rows, y_true, y_pred = [], [], []
    for batch in tqdm(loader, desc=desc, leave=False, disable=not progress):
        clips, targets = _prepare(batch, device, stats, channels_last)
        with autocast(device, amp):
            pred = model(clips)
        rows.append(batch["row"].numpy())
        y_true.append(targets.cpu().numpy())
        y_pred.append(pred.float().cpu().numpy())
    return np.concatenate(rows), np.concatenate(y_true), np.concatenate(y_pred)


def fit(
    model: nn.Module,
    optimizer,
    state: TrainState,
    *,
    epochs: int,
    make_train_loader: Callable[[int], object],
    val_loader,
    device: torch.device,
    stats: ImageStats,
    augment: HybridAugment | None,
    seed: int,
    amp: str,
    channels_last: bool,
    checkpoint: Path,
    on_epoch_end: Callable[[dict], None],
    progress: bool = True,
) -> TrainState:
    """Train from `state.epoch` to `epochs`, validating and checkpointing after every epoch.

    `on_epoch_end(record)` receives each epoch's record (train_loss, val_loss, val_rmse,
    val_r2, epoch_seconds) after the checkpoint is written, so a crash in logging never loses
    a finished epoch.
    """
    bar = tqdm(
        range(state.epoch, epochs),
        desc="epochs",
        initial=state.epoch,
        total=epochs,
        disable=not progress,
    )
    for epoch in bar:
        # Order and augmentation of an epoch depend on (seed, epoch) alone, so a resumed run
        # sees the same batches as an uninterrupted one.
        generator = torch.Generator().manual_seed(seed * 1000 + epoch)
        train_loss, samples, seconds = train_one_epoch(
            model,
            make_train_loader(epoch),
            optimizer,
            device=device,
            stats=stats,
            augment=augment,
            generator=generator,
            amp=amp,
            channels_last=channels_last,
            progress=progress,
            desc=f"epoch {epoch + 1}/{epochs}",
        )
        _, y_true, y_pred = predict(
            model,
            val_loader,
            device=device,
            stats=stats,
            amp=amp,
            channels_last=channels_last,
            progress=progress,
            desc="validate",
        )
        val = regression_metrics(y_true, y_pred)
        record = {
            "epoch": epoch,
            "train_loss": train_loss,
            "val_loss": val["mse"],
            "val_rmse": val["rmse"],
            "val_r2": val["r2"],
            "epoch_seconds": seconds,
        }
        state.epoch = epoch + 1
        state.history.append(record)
        state.train_seconds += seconds
        state.train_samples += samples
        if val["mse"] < state.best_val_loss:
            state.best_val_loss = val["mse"]
            state.best_epoch = epoch
            state.best_weights = copy.deepcopy({k: v.cpu() for k, v in model.state_dict().items()})
        save_checkpoint(checkpoint, model, optimizer, state)
        on_epoch_end(record)
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val['mse']:.4f}", r2=f"{val['r2']:.3f}")
    return state
