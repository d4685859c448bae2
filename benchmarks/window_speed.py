"""How fast clips come out of the frame cache, and how fast the cache is built.

Windows/s: a synthetic in-memory cache (no JPEGs) of `--frames` frames at `--size` pixels,
clips of T=`--window` frames in batches of `--batch`, through ClipDataset + make_loader, for
each `--workers` count. Aim (issue "From frames to clips"): at least 2,000 windows/s per core.
Frames/s: build_frame_cache on `--jpegs` small JPEGs written to a temporary folder.

    python benchmarks/window_speed.py [--frames 20000] [--size 112] [--workers 0 1 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from bench.data.cache import build_frame_cache
from bench.data.loader import ClipDataset, make_loader
from bench.data.windows import target_rows


def synthetic_frames(n_frames: int, frames_per_condition: int = 500) -> pd.DataFrame:
    """A frames table of conditions of `frames_per_condition` consecutive frames."""
    condition = [f"sponge_{i // frames_per_condition}_50" for i in range(n_frames)]
    frame = [i % frames_per_condition + 1 for i in range(n_frames)]
    return pd.DataFrame({"condition": condition, "frame": frame})


def windows_per_second(
    cache: np.ndarray, frames: pd.DataFrame, window: int, batch: int, workers: int, n_batches: int
) -> float:
    targets = target_rows(frames, window)
    y = np.zeros(len(frames), dtype=np.float32)
    dataset = ClipDataset(cache, frames, targets, window, y)

    def batches():
        epoch = 0
        while True:  # a new epoch (a new loader) whenever one runs out
            yield from make_loader(
                dataset, batch, shuffle=True, seed=0, epoch=epoch, num_workers=workers
            )
            epoch += 1

    it = batches()
    for _ in range(3):  # warm-up: worker start, first page touches
        next(it)
    start = time.perf_counter()
    seen = 0
    for _ in range(n_batches):
        seen += next(it)["clip"].shape[0]
    return seen / (time.perf_counter() - start)


def cache_frames_per_second(n_jpegs: int, jpeg_size: int, image_size: int, workers: int) -> float:
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "sponge_0_50"
        folder.mkdir()
        paths = []
        # Smooth content with mild noise, closer to camera frames than white noise.
        noise = rng.normal(128, 60, size=(jpeg_size, jpeg_size, 3)).astype(np.float32)
        base = cv2.GaussianBlur(noise, (0, 0), 3)
        for f in range(1, n_jpegs + 1):
            grain = rng.normal(0, 4, size=base.shape).astype(np.float32)
            image = np.clip(np.roll(base, f, axis=1) + grain, 0, 255).astype(np.uint8)
            cv2.imwrite(str(folder / f"{f}.jpg"), image)
            paths.append(str(folder / f"{f}.jpg"))
        frames = pd.DataFrame(
            {"condition": "sponge_0_50", "frame": np.arange(1, n_jpegs + 1), "path": paths}
        )
        start = time.perf_counter()
        build_frame_cache(
            frames,
            "benchmark",
            image_size,
            cache_dir=Path(tmp) / "cache",
            progress=False,
            workers=workers,
        )
        return n_jpegs / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    parser.add_argument("--size", type=int, default=112)
    parser.add_argument("--window", type=int, default=32)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--batches", type=int, default=100)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jpegs", type=int, default=2000)
    parser.add_argument("--jpeg-size", type=int, default=128)
    parser.add_argument(
        "--memmap", action="store_true", help="read the cache from a memory-mapped file"
    )
    args = parser.parse_args()

    print(f"cores: {os.cpu_count()}")
    rng = np.random.default_rng(0)
    cache = rng.integers(0, 256, size=(args.frames, args.size, args.size, 3), dtype=np.uint8)
    frames = synthetic_frames(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        where = "in memory"
        if args.memmap:
            cache.tofile(Path(tmp) / "frames.u8")
            cache = np.memmap(Path(tmp) / "frames.u8", dtype=np.uint8, mode="r", shape=cache.shape)
            where = "memory-mapped"
        print(
            f"windows/s, T={args.window}, {args.size}x{args.size}, batch {args.batch}, "
            f"{args.frames} frames {where} ({cache.nbytes / 2**20:.0f} MiB):"
        )
        for workers in args.workers:
            rate = windows_per_second(cache, frames, args.window, args.batch, workers, args.batches)
            print(f"  num_workers={workers}: {rate:,.0f} windows/s")
        del cache
    for workers in (1, 2):
        rate = cache_frames_per_second(args.jpegs, args.jpeg_size, args.size, workers)
        print(
            f"build_frame_cache, {args.jpegs} JPEGs {args.jpeg_size}x{args.jpeg_size} -> "
            f"{args.size}x{args.size}, {workers} thread(s): {rate:,.0f} frames/s"
        )


if __name__ == "__main__":
    main()
