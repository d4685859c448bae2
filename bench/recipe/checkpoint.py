"""A run's checkpoint: what continues it where it stopped (`TrainState`), written with its
own checksum (`save_checkpoint`) and checked when read (`read_checkpoint`)."""

from __future__ import annotations

import copy
import hashlib
import io
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn as nn

# --------------------------------------------------------------------------- checkpoints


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
    epochs_without_improvement: int = 0
    stopped_by: str | None = None  # "rule" (early stopping) or "budget" (max epochs)

    def end_epoch(self, record: dict, model: nn.Module, min_delta: float) -> None:
        """Book a finished epoch; keep the weights when validation MSE improved by more
        than `min_delta` (the stopping rule's notion of improvement)."""
        self.epoch = record["epoch"] + 1
        self.history.append(record)
        self.train_seconds += record["epoch_seconds"]
        if record["val_loss"] < self.best_val_loss - min_delta:
            self.best_val_loss = record["val_loss"]
            self.best_epoch = record["epoch"]
            self.best_weights = copy.deepcopy({k: v.cpu() for k, v in model.state_dict().items()})
            self.epochs_without_improvement = 0
        else:
            self.epochs_without_improvement += 1

    def should_stop(self, patience: int, epochs: int) -> bool:
        """The stopping rule (`patience` epochs without improvement), else the budget."""
        if patience > 0 and self.epochs_without_improvement >= patience:
            self.stopped_by = "rule"
        elif self.epoch >= epochs:
            self.stopped_by = "budget"
        return self.stopped_by is not None


#: A checkpoint written since it carries its own checksum: {"format": 2, "sha256": hex,
#: "payload": the torch.save bytes of {model, optimizer, schedule, state, torch_rng}}.
CHECKPOINT_FORMAT = 2


class CheckpointError(ValueError):
    """A checkpoint whose contents are not what was written (its checksum differs)."""


def save_checkpoint(path: Path, model: nn.Module, optimizer, state: TrainState, schedule=None):
    """Write the run's state to `path`, with the sha256 of its contents inside the file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(
        {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "schedule": schedule.state_dict() if schedule is not None else None,
            "state": state.__dict__,
            "torch_rng": torch.get_rng_state(),
        },
        buffer,
    )
    payload = buffer.getvalue()
    tmp = path.with_suffix(".tmp")
    torch.save({"format": CHECKPOINT_FORMAT, "sha256": hashlib.sha256(payload).hexdigest(),
                "payload": payload}, tmp)  # fmt: skip
    tmp.replace(path)  # a crash mid-write never leaves a torn checkpoint


def read_checkpoint(path: Path) -> dict:
    """The contents of the checkpoint at `path`, checked against the checksum written inside
    it (CheckpointError naming the file when they differ). A checkpoint from before the
    checksum is read as it is."""
    stored = torch.load(path, map_location="cpu", weights_only=False)
    if not (isinstance(stored, dict) and stored.get("format") == CHECKPOINT_FORMAT):
        return stored
    payload = stored.get("payload")
    if not isinstance(payload, bytes) or hashlib.sha256(payload).hexdigest() != stored.get(
        "sha256"
    ):
        raise CheckpointError(f"{path}: its contents differ from the sha256 written inside it")
    return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=False)


def load_checkpoint(path: Path, model: nn.Module, optimizer, schedule=None) -> TrainState:
    payload = read_checkpoint(path)
    model.load_state_dict(payload["model"])
    optimizer.load_state_dict(payload["optimizer"])
    if schedule is not None and payload.get("schedule") is not None:
        schedule.load_state_dict(payload["schedule"])
    torch.set_rng_state(payload["torch_rng"])
    return TrainState(**payload["state"])
