"""The uint8 frame cache: values, reuse without decoding, undecodable JPEGs, interruption."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

import bench.data.cache as frame_cache
from bench.data.cache import build_frame_cache, cache_paths
from bench.data.problems import DatasetError


def write_frames(folder, n: int, height: int = 24, width: int = 24) -> pd.DataFrame:
    """n random JPEGs 1.jpg..n.jpg in `folder` and their frames table."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    rows = []
    for f in range(1, n + 1):
        image = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
        image[: height // 2] //= 3  # some structure, so the resize has something to average
        path = folder / f"{f}.jpg"
        assert cv2.imwrite(str(path), image)
        rows.append(("sponge_0_50", "sponge", 0, 350, f, str(path), 0.1 * f))
    return pd.DataFrame(
        rows, columns=["condition", "object", "angle", "lux", "frame", "path", "force"]
    )


def expected_frame(path: str, size: int) -> np.ndarray:
    rgb = cv2.cvtColor(cv2.imread(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def test_cache_holds_the_inter_area_resized_rgb_frames(tmp_path):
    frames = write_frames(tmp_path / "data", 5, height=24, width=32)
    cache = build_frame_cache(frames, "hash1", 16, cache_dir=tmp_path / "cache", progress=False)
    assert isinstance(cache, np.memmap)
    assert cache.shape == (5, 16, 16, 3) and cache.dtype == np.uint8
    for row, path in enumerate(frames["path"]):
        np.testing.assert_array_equal(cache[row], expected_frame(path, 16))
    with pytest.raises(ValueError, match="read-only"):
        cache[0, 0, 0, 0] = 1
    data_path, sidecar_path = cache_paths("hash1", 16, tmp_path / "cache")
    assert data_path.stat().st_size == 5 * 16 * 16 * 3 and sidecar_path.exists()


def test_second_call_reuses_the_cache_without_decoding(tmp_path, monkeypatch):
    frames = write_frames(tmp_path / "data", 4)
    first = build_frame_cache(frames, "hash2", 8, cache_dir=tmp_path, progress=False)
    data_path, _ = cache_paths("hash2", 8, tmp_path)
    mtime = data_path.stat().st_mtime_ns

    def no_decoding(path, size):
        raise AssertionError("the cache was rebuilt")

    monkeypatch.setattr(frame_cache, "decode_frame", no_decoding)
    second = build_frame_cache(frames, "hash2", 8, cache_dir=tmp_path, progress=False)
    assert data_path.stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(first, second)
    # Another resolution or another dataset hash is another cache.
    with pytest.raises(AssertionError, match="rebuilt"):
        build_frame_cache(frames, "hash2", 12, cache_dir=tmp_path, progress=False)
    with pytest.raises(AssertionError, match="rebuilt"):
        build_frame_cache(frames, "hash3", 8, cache_dir=tmp_path, progress=False)


def test_undecodable_jpegs_are_named_and_leave_no_cache(tmp_path):
    frames = write_frames(tmp_path / "data", 6)
    garbage, empty = frames["path"][1], frames["path"][4]
    with open(garbage, "wb") as fh:
        fh.write(b"this is not a jpeg" * 10)
    open(empty, "wb").close()
    with pytest.raises(ValueError) as caught:
        build_frame_cache(frames, "hash4", 8, cache_dir=tmp_path / "cache", progress=False)
    message = str(caught.value)
    assert f"{garbage}: image does not decode as a JPEG" in message
    assert f"{empty}: image does not decode as a JPEG" in message
    assert frames["path"][0] not in message
    assert isinstance(caught.value, DatasetError)
    assert [p.path for p in caught.value.problems] == [garbage, empty]
    assert list((tmp_path / "cache").iterdir()) == []


def test_interrupted_build_never_looks_complete(tmp_path, monkeypatch):
    frames = write_frames(tmp_path / "data", 200)
    real_decode = frame_cache.decode_frame

    def interrupted(path, size):
        if path.endswith("/150.jpg"):
            raise KeyboardInterrupt
        return real_decode(path, size)

    monkeypatch.setattr(frame_cache, "decode_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_frame_cache(frames, "hash5", 8, cache_dir=tmp_path / "cache", progress=False)
    assert list((tmp_path / "cache").iterdir()) == []
    monkeypatch.setattr(frame_cache, "decode_frame", real_decode)
    cache = build_frame_cache(frames, "hash5", 8, cache_dir=tmp_path / "cache", progress=False)
    np.testing.assert_array_equal(cache[149], expected_frame(frames["path"][149], 8))


def test_a_changed_frame_list_rebuilds(tmp_path):
    frames = write_frames(tmp_path / "data", 6)
    build_frame_cache(frames, "hash6", 8, cache_dir=tmp_path, progress=False)
    fewer = frames.iloc[:3].reset_index(drop=True)
    cache = build_frame_cache(fewer, "hash6", 8, cache_dir=tmp_path, progress=False)
    assert cache.shape == (3, 8, 8, 3)
    np.testing.assert_array_equal(cache[2], expected_frame(frames["path"][2], 8))


def test_bad_arguments():
    frames = pd.DataFrame({"path": ["x.jpg"]})
    with pytest.raises(ValueError, match="image_size"):
        build_frame_cache(frames, "h", 0, progress=False)
    with pytest.raises(ValueError, match="content_hash"):
        build_frame_cache(frames, "", 8, progress=False)
    with pytest.raises(ValueError, match="empty"):
        build_frame_cache(frames.iloc[:0], "h", 8, progress=False)
