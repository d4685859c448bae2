"""Clips from the frame cache as a torch Dataset and DataLoader (docs/architecture.md "Data").

A sample is one target frame: its window is the `window` contiguous rows of the uint8 cache
that end at the target (`bench.data.windows`), so a clip is one slice of the cache, never a
re-decoded JPEG. Clips stay uint8 on the way to the device (a quarter of the bytes of float32);
`bench.data.normalize.standardize` converts them there.

A batch is fetched by `ClipDataset.__getitems__` into one preallocated array. Clips come out
with shape (B, 3, T, H, W) and the strides of ``torch.channels_last_3d`` (the cache is stored
channels-last), which measured fastest for the 3-D models on this kind of CPU (`bench perf models --channels-last`);
call ``.contiguous()`` for the default layout.
"""

from __future__ import annotations

import mmap
import queue
import random
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np
import pandas as pd
import torch
from torch.utils.data import DataLoader, Dataset, get_worker_info

from bench.data.windows import check_targets


class ClipDataset(Dataset):
    """Windows of `window` frames ending at each target row, with the target's force.

    `cache` is the (N, H, W, 3) uint8 frame cache, `frames` its frames table (same rows),
    `targets` the target rows of one role of a split, and `y` the normalised force of every
    frame row (float32, length N). Each sample carries its target's row, frame number and
    condition (an index into `self.conditions`, the condition names in row order). Batch it with `make_loader`: as `__getitems__` returns a collated
    batch, the default ``collate_fn`` does not apply.
    """

    def __init__(
        self,
        cache: np.ndarray,
        frames: pd.DataFrame,
        targets: np.ndarray,
        window: int,
        y: np.ndarray,
    ) -> None:
        if cache.ndim != 4 or cache.shape[-1] != 3 or cache.dtype != np.uint8:
            raise ValueError(
                f"cache: expected a uint8 array (N, H, W, 3), got {cache.dtype} {cache.shape}"
            )
        if len(cache) != len(frames):
            raise ValueError(
                f"cache: holds {len(cache)} frames but the frames table has {len(frames)} rows"
            )
        y = np.asarray(y, dtype=np.float32)
        if y.shape != (len(frames),):
            raise ValueError(
                f"y: expected one force per frame row, shape ({len(frames)},), got {y.shape}"
            )
        self.cache = cache
        self.window = int(window)
        self.targets = check_targets(frames, targets, self.window)
        self.y = y
        codes, names = pd.factorize(frames["condition"], sort=False)
        self.conditions = [str(name) for name in names]
        self._condition = torch.tensor(np.asarray(codes, dtype=np.int64))
        self._frame = torch.tensor(
            frames["frame"].to_numpy(dtype=np.int64)
        )  # a copy: pandas may hand out a read-only view
        self._clip_shape = (self.window, *cache.shape[1:])

    def __len__(self) -> int:
        return int(self.targets.size)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        target = int(self.targets[i])
        clip = np.array(self.cache[target - self.window + 1 : target + 1])  # (T, H, W, 3)
        return {
            "clip": torch.from_numpy(clip).permute(3, 0, 1, 2),
            "target": torch.tensor(self.y[target], dtype=torch.float32),
            "row": torch.tensor(target, dtype=torch.int64),
            "frame": self._frame[target],
            "condition": self._condition[target],
        }

    def __getitems__(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        """A whole batch: one (B, T, H, W, 3) buffer filled with contiguous cache slices."""
        rows = self.targets[np.asarray(indices, dtype=np.int64)]
        clips = _empty_batch((len(rows), *self._clip_shape))
        buffer = clips.numpy()
        first = rows - self.window + 1
        cache = self.cache
        for k in range(len(rows)):
            buffer[k] = cache[first[k] : rows[k] + 1]
        return {
            "clip": clips.permute(0, 4, 1, 2, 3),
            "target": torch.from_numpy(self.y[rows]),
            "row": torch.from_numpy(rows),
            "frame": self._frame[rows],
            "condition": self._condition[rows],
        }

    def __getstate__(self) -> dict:
        # A memory-mapped cache travels to DataLoader workers as its file name, not its bytes.
        state = self.__dict__.copy()
        cache = self.cache
        if isinstance(cache, np.memmap) and isinstance(cache.base, mmap.mmap) and cache.filename:
            state["cache"] = ("memmap", cache.filename, cache.offset, cache.shape)
        return state

    def __setstate__(self, state: dict) -> None:
        cache = state["cache"]
        if isinstance(cache, tuple) and cache[0] == "memmap":
            _, filename, offset, shape = cache
            state["cache"] = np.memmap(
                filename, dtype=np.uint8, mode="r", offset=offset, shape=shape
            )
        self.__dict__.update(state)


def make_loader(
    dataset: ClipDataset,
    batch_size: int,
    *,
    shuffle: bool,
    seed: int,
    epoch: int = 0,
    num_workers: int = 0,
    drop_last: bool = False,
) -> DataLoader:
    """A DataLoader whose order (and worker seeds) follow from (seed, epoch) alone.

    Batches are dicts {"clip": uint8 (B, 3, T, H, W), "target": float32 (B,), "row", "frame",
    "condition": int64 (B,)}; memory is pinned when CUDA is available.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size: expected a positive integer, got {batch_size!r}")
    generator = torch.Generator()
    generator.manual_seed(int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0]))
    # With workers: keep them across the loader's epochs and let each prepare batches ahead,
    # so a GPU is not left waiting for clips (order and seeds do not depend on either).
    ahead = {"persistent_workers": True, "prefetch_factor": 4} if num_workers > 0 else {}
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        generator=generator,
        num_workers=num_workers,
        collate_fn=_batch_as_is,
        pin_memory=torch.cuda.is_available(),
        drop_last=drop_last,
        worker_init_fn=_seed_worker,
        **ahead,
    )


def _empty_batch(shape: tuple[int, ...]) -> torch.Tensor:
    """A uint8 tensor; in a DataLoader worker, in shared memory, so no copy on the way back.

    In the main process the buffer comes from numpy, whose large allocations are backed by
    huge pages where the kernel allows it: about 4x faster to fill than `torch.empty` here.
    """
    if get_worker_info() is None:
        return torch.from_numpy(np.empty(shape, dtype=np.uint8))
    storage = torch.UntypedStorage._new_shared(int(np.prod(shape)))
    return torch.empty(0, dtype=torch.uint8).set_(storage).view(shape)


def _batch_as_is(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """`__getitems__` already returns a collated batch."""
    return batch


def _seed_worker(worker_id: int) -> None:
    """Seed numpy and random in a worker from the seed torch derived for it."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def prefetched(batches: Iterable, prepare: Callable, depth: int = 2) -> Iterator:
    """`prepare(batch)` for every batch of `batches`, in order, each made in a background
    thread while the consumer works on the previous ones (at most `depth` ahead).

    Loading, standardisation and augmentation then run beside the training step instead of
    before it, off its critical path. `prepare` is called in one thread, in the batches'
    order, so a random generator it draws from gives exactly the draws of a plain loop. An
    exception in `prepare` or in `batches` is raised in the consumer, at the batch it
    concerns; a consumer that stops early (break, exception) stops the thread.
    """
    if depth < 1:
        raise ValueError(f"depth: expected an integer >= 1, got {depth!r}")
    ready: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                ready.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for batch in batches:
                if not put((True, prepare(batch))):
                    return
        except BaseException as err:  # handed to the consumer, raised there
            put((False, err))
            return
        put((True, done))

    thread = threading.Thread(target=work, name="prefetch", daemon=True)
    thread.start()
    try:
        while True:
            ok, item = ready.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        thread.join()
