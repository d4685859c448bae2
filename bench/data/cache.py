"""The uint8 frame cache (docs/architecture.md "Data"): every frame decoded once, at the run's resolution.

Frames are decoded from JPEG, converted to RGB and resized with OpenCV's INTER_AREA to
image_size x image_size, and stored in row order of the frames table as one raw uint8 file
(N, H, W, 3) with a JSON sidecar. The pair is keyed by the dataset's content hash and the
resolution, so a second run at the same resolution only memory-maps the file, and windows are
slices of it (`bench.data.loader`), never re-decoded JPEGs.

The data file is written under a temporary name and renamed, and the sidecar (the mark of a
complete cache) is written last the same way, so an interrupted build never looks complete.
The sidecar holds the sha256 of the data bytes, checked before every use: a cache whose bytes
changed is said to be corrupt on stderr and rebuilt, never used. A JPEG that does not decode,
is truncated or cannot be read stops the build with a DatasetError naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from bench.data.images import decode_jpeg
from bench.data.problems import DatasetError, Problem, describe_os_error

CACHE_FORMAT = 2  # 2: the sidecar holds `data_sha256`; older caches are rebuilt
_CHUNK = 64  # frames per decoding task
# The checksum is sha256, read in 16 MiB blocks: on the 2-core development machine (SHA-NI)
# sha256 hashed 993 MB/s and blake2b 623 MB/s over 200 MB. Checking it before each use costs
# (page-cached synthetic file, median of 5, shared machine so 780..1,100 MB/s): 0.17 s for the
# quick size (23,054 frames of 48x48x3 = 159 MB, 925 MB/s), so about 17 s (14..20 s) for
# the paper size (408,000 frames of 112x112x3 = 15.4 GB) by that throughput; more where the
# file must come from disk rather than the page cache.
_HASH_BLOCK = 16 * 2**20


def cache_paths(
    content_hash: str, image_size: int, cache_dir: Path | None = None
) -> tuple[Path, Path]:
    """(data file, sidecar) of the cache for this dataset and resolution."""
    if cache_dir is None:
        from bench.recipe.paths import cache_root

        cache_dir = cache_root() / "frames"
    stem = f"{content_hash}_{image_size}px"
    return Path(cache_dir) / f"{stem}.u8", Path(cache_dir) / f"{stem}.json"


def build_frame_cache(
    frames: pd.DataFrame,
    content_hash: str,
    image_size: int,
    *,
    cache_dir: Path | None = None,
    progress: bool = True,
    workers: int | None = None,
) -> np.ndarray:
    """The frames of `frames` (its `path` column) as a read-only uint8 memmap (N, S, S, 3).

    Builds the cache on first use (a tqdm bar when `progress`; `workers` decoding threads,
    default one per core up to 4, as OpenCV releases the GIL while it decodes and resizes) and
    reuses it afterwards: the sidecar must match the hash, the shape and the list of
    (condition, frame) rows, else the cache is rebuilt; and the data file must have the size
    and the sha256 the sidecar records, else it is corrupt: said on stderr and rebuilt. JPEGs
    that do not decode, are truncated or cannot be read raise
    `bench.data.problems.DatasetError` (a ValueError) naming every such file.
    """
    if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 1:
        raise ValueError(f"image_size: expected a positive integer, got {image_size!r}")
    if not content_hash or not isinstance(content_hash, str):
        raise ValueError(f"content_hash: expected a non-empty string, got {content_hash!r}")
    if "path" not in frames.columns:
        raise ValueError("frames: expected a 'path' column with the JPEG of every frame")
    if len(frames) == 0:
        raise ValueError("frames: expected at least one frame, got an empty table")
    shape = (len(frames), image_size, image_size, 3)
    data_path, sidecar_path = cache_paths(content_hash, image_size, cache_dir)
    expected = _sidecar(frames, content_hash, shape)
    if not _verified(data_path, sidecar_path, expected):
        _build(frames, shape, data_path, sidecar_path, expected, progress, workers)
    return np.memmap(data_path, dtype=np.uint8, mode="r", shape=shape)


def decode_frame(path: str, image_size: int) -> np.ndarray | None:
    """One JPEG as RGB uint8 (S, S, 3), INTER_AREA-resized; None if it cannot be read, does
    not decode or is truncated (`bench.data.images.decode_jpeg`)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError:
        return None
    bgr, _, _ = decode_jpeg(data)
    if bgr is None:
        return None
    if bgr.shape[:2] != (image_size, image_size):
        bgr = cv2.resize(bgr, (image_size, image_size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def file_sha256(path: Path | str) -> str:
    """sha256 hex digest of a file, read in _HASH_BLOCK blocks into one reused buffer."""
    digest = hashlib.sha256()
    block = bytearray(_HASH_BLOCK)
    view = memoryview(block)
    with open(path, "rb", buffering=0) as fh:
        while n := fh.readinto(block):
            digest.update(view[:n])
    return digest.hexdigest()


def _array_sha256(array: np.ndarray) -> str:
    """sha256 of a C-contiguous array's bytes, the digest `file_sha256` gives its raw file."""
    flat = array.reshape(-1).view(np.uint8)
    digest = hashlib.sha256()
    for start in range(0, flat.size, _HASH_BLOCK):
        digest.update(flat[start : start + _HASH_BLOCK])
    return digest.hexdigest()


def _build(
    frames: pd.DataFrame,
    shape: tuple[int, int, int, int],
    data_path: Path,
    sidecar_path: Path,
    sidecar: dict,
    progress: bool,
    workers: int,
) -> None:
    data_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = data_path.with_name(f".{data_path.name}.{os.getpid()}.tmp")
    paths = frames["path"].astype(str).tolist()
    image_size = shape[1]
    out = np.memmap(tmp, dtype=np.uint8, mode="w+", shape=shape)
    failures: list[Problem] = []
    decode_chunk = partial(_decode_rows, out, paths, image_size)

    if workers is None:
        workers = min(4, os.cpu_count() or 1)
    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    try:
        with tqdm(total=len(paths), desc="frame cache", unit="frame", disable=not progress) as bar:
            for done, bad in pool.map(decode_chunk, range(0, len(paths), _CHUNK)):
                failures.extend(bad)
                bar.update(done)
        pool.shutdown()
        if failures:
            raise DatasetError(failures)
        out.flush()
        sidecar = {**sidecar, "data_sha256": _array_sha256(out)}
        del out, decode_chunk
        os.replace(tmp, data_path)
        tmp_sidecar = sidecar_path.with_name(f".{sidecar_path.name}.{os.getpid()}.tmp")
        tmp_sidecar.write_text(json.dumps(sidecar, indent=1, sort_keys=True) + "\n")
        os.replace(tmp_sidecar, sidecar_path)
    finally:
        # On an error or Ctrl-C, drop the chunks not yet started instead of decoding them all.
        pool.shutdown(wait=True, cancel_futures=True)
        if tmp.exists():
            tmp.unlink()


def _decode_rows(
    out: np.ndarray, paths: list[str], image_size: int, start: int
) -> tuple[int, list[Problem]]:
    """Decode rows start .. start+_CHUNK-1 into `out`; return (rows done, unusable frames)."""
    stop = min(start + _CHUNK, len(paths))
    bad = []
    for row in range(start, stop):
        image = decode_frame(paths[row], image_size)
        if image is None:
            bad.append(_frame_problem(paths[row]))
        else:
            out[row] = image
    return stop - start, bad


def _frame_problem(path: str) -> Problem:
    """Why `decode_frame` refused `path`: unreadable, truncated or not decodable."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as err:
        return Problem(path, None, f"image cannot be read: {describe_os_error(err)}", "unreadable")
    _, why, _ = decode_jpeg(data)
    return Problem(path, None, why or "image does not decode as a JPEG")


def _sidecar(frames: pd.DataFrame, content_hash: str, shape: tuple[int, ...]) -> dict:
    """What the sidecar of a complete cache for these frames says, but for `data_sha256`."""
    if {"condition", "frame"} <= set(frames.columns):
        keys = frames["condition"].astype(str) + "/" + frames["frame"].astype(str)
    else:
        keys = frames["path"].astype(str)
    rows_sha256 = hashlib.sha256("\n".join(keys).encode("utf-8")).hexdigest()
    return {
        "format": CACHE_FORMAT,
        "content_hash": content_hash,
        "shape": list(shape),
        "dtype": "uint8",
        "layout": "NHWC",
        "color": "RGB",
        "interpolation": "INTER_AREA",
        "rows_sha256": rows_sha256,
    }


def _verified(data_path: Path, sidecar_path: Path, expected: dict) -> bool:
    """True when the cache on disk is complete and its bytes are those the sidecar records.

    No sidecar, or one for other frames or an older format (a cache from before checksums):
    False, quietly. A matching sidecar over a data file of the wrong size or checksum, or one
    that cannot be read: said on stderr, False.
    """
    try:
        found = json.loads(sidecar_path.read_text())
    except (OSError, ValueError):
        return False
    checksum = found.pop("data_sha256", None) if isinstance(found, dict) else None
    if found != expected or not isinstance(checksum, str):
        return False
    n_bytes = int(np.prod(expected["shape"]))
    try:
        size = data_path.stat().st_size
        actual = file_sha256(data_path) if size == n_bytes else None
    except FileNotFoundError:
        return False
    except OSError as err:
        return _corrupt(data_path, f"cannot be read: {describe_os_error(err)}")
    if size != n_bytes:
        return _corrupt(data_path, f"is corrupt ({size:,} bytes, expected {n_bytes:,})")
    if actual != checksum:
        return _corrupt(data_path, "is corrupt (checksum mismatch)")
    return True


def _corrupt(data_path: Path, what: str) -> bool:
    print(f"frame cache {data_path} {what}; rebuilding", file=sys.stderr)
    return False
