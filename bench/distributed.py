"""One run on several processes: torchrun + DistributedDataParallel.

`torchrun --nproc-per-node N -m bench run ...` (or `bench run ... --nproc N`, which starts
torchrun) sets RANK / WORLD_SIZE / LOCAL_RANK; `Distributed.from_env` joins the process
group (nccl on GPUs, gloo on CPU). The epoch is the single-process epoch, sharded: every
rank draws the same (seed, epoch) order of global batches and takes its slice of each, so
the union of an epoch is exactly the single-process epoch and the global batch is the
profile's batch (docs/architecture.md, "Scaling out"). Rank 0 alone validates, tests,
checkpoints and talks to MLflow; the others train and follow its decisions.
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

        A batch of n samples is cut into `world` contiguous parts as even as possible
        (`numpy.array_split`), rank r taking part r.
        """
        shards = []
        for batch in global_batches:
            bounds = np.cumsum([0, *[len(p) for p in np.array_split(batch, self.world)]])
            start, stop = int(bounds[self.rank]), int(bounds[self.rank + 1])
            shards.append((list(batch[start:stop]), start, len(batch)))
        return shards

    def close(self) -> None:
        if self.active:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()
