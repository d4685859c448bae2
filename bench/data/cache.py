"""The uint8 frame cache (DESIGN.md "Data"): every frame decoded once, at the run's resolution.

Frames are decoded from JPEG, converted to RGB and resized with OpenCV's INTER_AREA to
image_size x image_size, and stored in row order of the frames table as one raw uint8 file
(N, H, W, 3) with a JSON sidecar. The pair is keyed by the dataset's content hash and the
resolution, so a second run at the same resolution only memory-maps the file, and windows are
slices of it (`bench.data.loader`), never re-decoded JPEGs.

The data file is written under a temporary name and renamed, and the sidecar (the mark of a
complete cache) is written last the same way, so an interrupted build never looks complete.
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

CACHE_FORMAT = 1
_CHUNK = 64  # frames per decoding task


def cache_paths(
    content_hash: str, image_size: int, cache_dir: Path | None = None
) -> tuple[Path, Path]:
    """(data file, sidecar) of the cache for this dataset and resolution."""
    if cache_dir is None:
        from bench.paths import cache_root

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
    (condition, frame) rows, else the cache is rebuilt. JPEGs that do not decode raise
    `bench.data.layout.DatasetError` (a ValueError) naming every such file.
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
    if not _is_complete(data_path, sidecar_path, expected):
        _build(frames, shape, data_path, sidecar_path, expected, progress, workers)
    return np.memmap(data_path, dtype=np.uint8, mode="r", shape=shape)


def decode_frame(path: str, image_size: int) -> np.ndarray | None:
    """One JPEG as RGB uint8 (S, S, 3), INTER_AREA-resized; None if it does not decode."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    except (OSError, cv2.error):
        return None
    if bgr is None:
        return None
    if bgr.shape[:2] != (image_size, image_size):
        bgr = cv2.resize(bgr, (image_size, image_size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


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
    failures: list[str] = []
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
            raise _decode_error(failures)
        out.flush()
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
) -> tuple[int, list[str]]:
    """Decode rows start .. start+_CHUNK-1 into `out`; return (rows done, undecodable paths)."""
    stop = min(start + _CHUNK, len(paths))
    bad = []
    for row in range(start, stop):
        image = decode_frame(paths[row], image_size)
        if image is None:
            bad.append(paths[row])
        else:
            out[row] = image
    return stop - start, bad


def _sidecar(frames: pd.DataFrame, content_hash: str, shape: tuple[int, ...]) -> dict:
    """What the sidecar of a complete cache for these frames says."""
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


def _is_complete(data_path: Path, sidecar_path: Path, expected: dict) -> bool:
    if not (data_path.exists() and sidecar_path.exists()):
        return False
    try:
        found = json.loads(sidecar_path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return found == expected and data_path.stat().st_size == int(np.prod(expected["shape"]))


def _decode_error(failures: list[str]) -> ValueError:
    message = "image does not decode as a JPEG"
    try:
        from bench.data.layout import DatasetError, Problem
    except ImportError:
        listed = "; ".join(f"{path}: {message}" for path in failures[:20])
        more = f" (and {len(failures) - 20} more)" if len(failures) > 20 else ""
        return ValueError(f"{len(failures)} frame(s) do not decode: {listed}{more}")
    return DatasetError([Problem(path, None, message) for path in failures])
