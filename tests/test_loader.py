"""ClipDataset and make_loader: clip contents by row, batch shapes, seeded order."""

from __future__ import annotations

import pickle

import numpy as np
import pandas as pd
import pytest
import torch

from bench.data.loader import ClipDataset, make_loader
from bench.data.windows import target_rows


def frames_table() -> pd.DataFrame:
    """Conditions A and B with frames 1..40 each: rows 0..39 and 40..79."""
    rows = [(c, f) for c in ("A", "B") for f in range(1, 41)]
    return pd.DataFrame(rows, columns=["condition", "frame"])


def row_coded_cache(n: int, size: int = 4) -> np.ndarray:
    """A cache whose frame r is filled with the value r (so a clip shows its rows)."""
    return np.broadcast_to(
        np.arange(n, dtype=np.uint8)[:, None, None, None], (n, size, size, 3)
    ).copy()


@pytest.fixture
def dataset() -> ClipDataset:
    frames = frames_table()
    y = (np.arange(80) / 100).astype(np.float32)
    return ClipDataset(row_coded_cache(80), frames, target_rows(frames, 32), 32, y)


def test_one_sample_holds_the_window_of_its_target(dataset):
    assert len(dataset) == 18  # frames 32..40 of A and of B
    sample = dataset[9]  # B's first target: row 71, frame 32 of B
    assert sample["clip"].shape == (3, 32, 4, 4) and sample["clip"].dtype == torch.uint8
    assert sample["clip"][0, :, 0, 0].tolist() == list(range(40, 72))  # B's frames 1..32
    assert sample["row"].dtype == torch.int64 and sample["row"].item() == 71
    assert sample["target"].dtype == torch.float32
    assert sample["target"].item() == pytest.approx(0.71)
    assert sample["frame"].item() == 32 and dataset.conditions[sample["condition"]] == "B"


def test_batched_fetch_matches_single_samples(dataset):
    batch = dataset.__getitems__([0, 9, 17])
    assert batch["clip"].shape == (3, 3, 32, 4, 4) and batch["clip"].dtype == torch.uint8
    assert batch["row"].tolist() == [31, 71, 79]
    assert batch["frame"].tolist() == [32, 32, 40]
    assert [dataset.conditions[c] for c in batch["condition"]] == ["A", "B", "B"]
    torch.testing.assert_close(batch["target"], torch.tensor([0.31, 0.71, 0.79]))
    for k, i in enumerate([0, 9, 17]):
        assert torch.equal(batch["clip"][k], dataset[i]["clip"])
    # A batch comes in the channels_last_3d layout of the cache, no copy made.
    assert batch["clip"].is_contiguous(memory_format=torch.channels_last_3d)


def test_window_16_on_the_same_targets_reads_the_last_16_frames():
    frames = frames_table()
    targets = target_rows(frames, 32)
    cache, y = row_coded_cache(80), np.zeros(80, dtype=np.float32)
    short = ClipDataset(cache, frames, targets, 16, y)
    long = ClipDataset(cache, frames, targets, 32, y)
    assert torch.equal(short[0]["clip"], long[0]["clip"][:, 16:])
    assert short[0]["clip"][0, :, 0, 0].tolist() == list(range(16, 32))


def test_loader_batches_and_seeded_order(dataset):
    loader = make_loader(dataset, 5, shuffle=True, seed=0)
    batches = list(loader)
    assert [b["clip"].shape[0] for b in batches] == [5, 5, 5, 3]
    assert batches[0]["clip"].shape == (5, 3, 32, 4, 4)
    assert batches[0]["target"].shape == (5,) and batches[0]["row"].dtype == torch.int64
    order = torch.cat([b["row"] for b in batches]).tolist()
    assert sorted(order) == dataset.targets.tolist()  # every target once per epoch
    # Each clip's last frame is its target row (the cache codes rows as values).
    for b in batches:
        assert torch.equal(b["clip"][:, 0, -1, 0, 0].long(), b["row"])
    again = [b["row"].tolist() for b in make_loader(dataset, 5, shuffle=True, seed=0)]
    assert sum(again, []) == order
    other_epoch = sum(
        (b["row"].tolist() for b in make_loader(dataset, 5, shuffle=True, seed=0, epoch=1)), []
    )
    other_seed = sum((b["row"].tolist() for b in make_loader(dataset, 5, shuffle=True, seed=1)), [])
    assert other_epoch != order and other_seed != order and other_epoch != other_seed
    in_order = sum((b["row"].tolist() for b in make_loader(dataset, 5, shuffle=False, seed=0)), [])
    assert in_order == dataset.targets.tolist()
    assert len(make_loader(dataset, 5, shuffle=False, seed=0, drop_last=True)) == 3


def test_worker_reads_the_memory_mapped_cache_by_file(tmp_path):
    frames = frames_table()
    path = tmp_path / "frames.u8"
    row_coded_cache(80).tofile(path)
    cache = np.memmap(path, dtype=np.uint8, mode="r", shape=(80, 4, 4, 3))
    assert cache.nbytes == 3840
    ds = ClipDataset(cache, frames, target_rows(frames, 32), 32, np.zeros(80, np.float32))
    # Pickled (as for spawned workers), the dataset carries the file name, not the frames.
    restored = pickle.loads(pickle.dumps(ds))
    assert isinstance(restored.cache, np.memmap) and str(restored.cache.filename) == str(path)
    assert torch.equal(restored[3]["clip"], ds[3]["clip"])
    assert len(pickle.dumps(ds)) < cache.nbytes
    in_worker = [b["row"].tolist() for b in make_loader(ds, 4, shuffle=True, seed=2, num_workers=1)]
    in_process = [b["row"].tolist() for b in make_loader(ds, 4, shuffle=True, seed=2)]
    assert in_worker == in_process
    batch = next(iter(make_loader(ds, 4, shuffle=False, seed=0, num_workers=1)))
    assert batch["clip"][:, 0, :, 0, 0].tolist()[0] == list(range(0, 32))


def test_bad_inputs_are_refused():
    frames = frames_table()
    cache, y = row_coded_cache(80), np.zeros(80, dtype=np.float32)
    with pytest.raises(ValueError, match=r"row 45 \(condition 'B', frame 6\)"):
        ClipDataset(cache, frames, np.array([45]), 32, y)
    with pytest.raises(ValueError, match="holds 79 frames"):
        ClipDataset(cache[:79], frames, np.array([31]), 32, y)
    with pytest.raises(ValueError, match=r"y: expected one force per frame row"):
        ClipDataset(cache, frames, np.array([31]), 32, y[:5])
    with pytest.raises(ValueError, match="uint8"):
        ClipDataset(cache.astype(np.float32), frames, np.array([31]), 32, y)


# --------------------------------------------------------------------------- prefetching


def test_prefetched_keeps_order_and_the_draws_of_a_plain_loop():
    from bench.data.loader import prefetched

    def draws(generator):
        return lambda batch: (batch, torch.rand(3, generator=generator))

    plain_prepare = draws(torch.Generator().manual_seed(5))
    plain = [plain_prepare(b) for b in range(7)]
    ahead = list(prefetched(range(7), draws(torch.Generator().manual_seed(5)), depth=3))
    assert [b for b, _ in ahead] == list(range(7))
    assert all(torch.equal(x, y) for (_, x), (_, y) in zip(plain, ahead))


def test_prefetched_raises_in_the_consumer_at_the_failing_batch():
    from bench.data.loader import prefetched

    def prepare(batch):
        if batch == 3:
            raise ValueError("batch 3 is corrupt")
        return batch * 10

    seen = []
    with pytest.raises(ValueError, match="batch 3 is corrupt"):
        for item in prefetched(range(6), prepare):
            seen.append(item)
    assert seen == [0, 10, 20]


def test_prefetched_stops_its_thread_when_the_consumer_stops_early():
    import threading

    from bench.data.loader import prefetched

    prepared = []
    for item in prefetched(range(1000), lambda b: prepared.append(b) or b, depth=2):
        if item == 2:
            break
    assert not [t for t in threading.enumerate() if t.name == "prefetch"]
    # Three consumed, at most `depth` queued and one more made, waiting for room.
    assert len(prepared) <= 3 + 2 + 1
    with pytest.raises(ValueError, match="depth"):
        next(prefetched(range(3), lambda b: b, depth=0))
