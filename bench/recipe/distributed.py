"""One run on several processes: torchrun + DistributedDataParallel.

`torchrun --nproc-per-node N -m bench run ...` (or `bench run ... --nproc N`, which starts
torchrun) sets RANK / WORLD_SIZE / LOCAL_RANK; `Distributed.from_env` joins the process
group (nccl on GPUs, gloo on CPU). The epoch is the single-process epoch, sharded: every
rank draws the same (seed, epoch) order of global batches and takes its slice of each, so
the union of an epoch is exactly the single-process epoch and the global batch is the
profile's batch (docs/architecture.md, "Scaling out"). Rank 0 alone validates, tests,
checkpoints and talks to MLflow; the others train and follow its decisions.

One exception to "the single-process epoch": a last batch with fewer samples than ranks
would leave some rank nothing to train on, so it joins the batch before it
(`merge_short_tail`). Every sample is still seen once per epoch; with one process, or a last
batch of at least `world` samples, the order is exactly the single-process one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Distributed:
    """This process's place in the run: rank, world size, local rank (0 of 1 alone)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls, device_type: str = "cpu") -> Distributed:
        """Join torchrun's process group when WORLD_SIZE > 1; a single process otherwise."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device_type == "cuda" else "gloo")
        return cls(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))

    def barrier(self) -> None:
        if self.active:
            import torch.distributed as dist

            dist.barrier()

    def broadcast(self, value):
        """Rank 0's `value` on every rank (any picklable object)."""
        if not self.active:
            return value
        import torch.distributed as dist

        box = [value]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def sum(self, *values: float) -> list[float]:
        """Element-wise sums over the ranks (float64)."""
        if not self.active:
            return list(values)
        import torch.distributed as dist

        tensor = torch.tensor(values, dtype=torch.float64)
        dist.all_reduce(tensor)
        return tensor.tolist()

    def shard(self, global_batches: list[list[int]]) -> list[tuple[list[int], int, int]]:
        """This rank's slice of each global batch: (indices, offset in the batch, its size).

        A last batch smaller than `world` first joins the one before it
        (`merge_short_tail`); then a batch of n samples is cut into `world` contiguous parts
        as even as possible (`numpy.array_split`), rank r taking part r, so every part holds
        at least one sample.
        """
        shards = []
        for batch in merge_short_tail(global_batches, self.world):
            bounds = np.cumsum([0, *[len(p) for p in np.array_split(batch, self.world)]])
            start, stop = int(bounds[self.rank]), int(bounds[self.rank + 1])
            shards.append((list(batch[start:stop]), start, len(batch)))
        return shards

    def close(self) -> None:
        if self.active:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


def merge_short_tail(global_batches: list[list[int]], world: int) -> list[list[int]]:
    """`global_batches` with a last batch of fewer than `world` samples merged into the one
    before it.

    Such a tail would give some rank an empty slice, and an empty slice has no loss to
    back-propagate while DDP waits for every rank's gradients. Merging (rather than dropping)
    keeps every sample in the epoch, and a tail of at least `world` samples (always the case
    in one process) is left alone, so the single-process order does not change.
    """
    if world < 1:
        raise ValueError(f"world: expected a positive integer, got {world!r}")
    batches = [list(batch) for batch in global_batches]
    if batches and len(batches[-1]) < world:
        if len(batches) == 1:
            raise ValueError(f"world: {len(batches[0])} training samples cannot be shared "
                             f"by {world} processes (at least one each)")  # fmt: skip
        batches[-2:] = [batches[-2] + batches[-1]]
    return batches


def steps_per_epoch(n_samples: int, batch_size: int, world: int = 1) -> int:
    """How many optimiser steps an epoch of `n_samples` in global batches of `batch_size`
    takes on `world` processes: one per batch, less one where `merge_short_tail` merges a
    last batch of fewer than `world` samples into the one before it. What a per-batch
    learning-rate schedule (one-cycle) must plan for, so that it ends where training does."""
    if n_samples < 1 or batch_size < 1:
        raise ValueError(f"expected positive sample and batch counts, got {n_samples} and "
                         f"{batch_size}")  # fmt: skip
    batches, tail = -(-n_samples // batch_size), n_samples % batch_size
    merged = batches > 1 and 0 < tail < world
    return batches - 1 if merged else batches


def loss_weight(shard_size: int, batch_size: int, world: int) -> float:
    """The factor on a rank's mean loss over its `shard_size` samples of a global batch of
    `batch_size`: `shard_size * world / batch_size`.

    DDP averages gradients over the `world` ranks; with this weight the average is the
    gradient of the global batch's mean loss, whatever the split (sum over ranks of
    n_r / N times the shard mean = the mean over all N samples).
    """
    return shard_size * world / batch_size
