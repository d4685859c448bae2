"""The frame cache is checked by content: a checksum in the sidecar, verified before each use;
truncated, corrupt or unreadable JPEGs are refused by name before any training."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pandas as pd
import pytest

import bench.data.cache as frame_cache
from bench.data.cache import build_frame_cache, cache_paths, file_sha256
from bench.data.problems import DatasetError

FRAME_BYTES = 4 * 4 * 3  # one 4x4 RGB frame in the cache


def write_frames(folder, n: int, size: int = 16) -> pd.DataFrame:
    """n noisy size x size JPEGs 1.jpg..n.jpg and their frames table."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    rows = []
    for f in range(1, n + 1):
        path = folder / f"{f}.jpg"
        assert cv2.imwrite(str(path), rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
        rows.append(("tube_0_75", f, str(path)))
    return pd.DataFrame(rows, columns=["condition", "frame", "path"])


def expected_frame(path: str, size: int) -> np.ndarray:
    rgb = cv2.cvtColor(cv2.imread(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


@pytest.fixture
def counted_decodes(monkeypatch) -> list[str]:
    """The paths decode_frame is called with, from now on."""
    calls: list[str] = []
    real = frame_cache.decode_frame

    def counting(path, size):
        calls.append(path)
        return real(path, size)

    monkeypatch.setattr(frame_cache, "decode_frame", counting)
    return calls


def test_sidecar_records_the_sha256_of_the_cache_bytes(tmp_path):
    frames = write_frames(tmp_path / "d", 3)
    build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    data_path, sidecar_path = cache_paths("h", 4, tmp_path / "c")
    sidecar = json.loads(sidecar_path.read_text())
    assert data_path.stat().st_size == 3 * FRAME_BYTES == 144
    assert sidecar["data_sha256"] == hashlib.sha256(data_path.read_bytes()).hexdigest()
    assert sidecar["format"] == 2


def test_same_size_overwrite_is_named_and_rebuilt(tmp_path, capsys, counted_decodes):
    frames = write_frames(tmp_path / "d", 3)
    build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    data_path, _ = cache_paths("h", 4, tmp_path / "c")
    with open(data_path, "r+b") as fh:  # frame 0 to white, the size unchanged
        fh.write(b"\xff" * FRAME_BYTES)
    assert data_path.stat().st_size == 144
    counted_decodes.clear()

    cache = build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    err = capsys.readouterr().err
    assert f"frame cache {data_path} is corrupt (checksum mismatch); rebuilding" in err
    assert len(counted_decodes) == 3  # every frame decoded again
    for row, path in enumerate(frames["path"]):
        np.testing.assert_array_equal(cache[row], expected_frame(path, 4))
    assert cache[0].max() < 255 or cache[0].min() < 255

    counted_decodes.clear()
    build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    assert counted_decodes == [] and capsys.readouterr().err == ""  # sound again: reused


def test_a_short_cache_file_is_named_and_rebuilt(tmp_path, capsys, counted_decodes):
    frames = write_frames(tmp_path / "d", 3)
    build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    data_path, _ = cache_paths("h", 4, tmp_path / "c")
    with open(data_path, "r+b") as fh:
        fh.truncate(2 * FRAME_BYTES)
    counted_decodes.clear()
    build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    assert f"frame cache {data_path} is corrupt (96 bytes, expected 144); rebuilding" in (
        capsys.readouterr().err
    )
    assert len(counted_decodes) == 3 and data_path.stat().st_size == 144


@pytest.mark.parametrize("old_format", [1, 2])
def test_a_cache_without_checksum_is_rebuilt(tmp_path, capsys, counted_decodes, old_format):
    frames = write_frames(tmp_path / "d", 3)
    build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    _, sidecar_path = cache_paths("h", 4, tmp_path / "c")
    sidecar = json.loads(sidecar_path.read_text())
    del sidecar["data_sha256"]  # what a cache written before checksums holds
    sidecar_path.write_text(json.dumps({**sidecar, "format": old_format}))
    counted_decodes.clear()

    build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    assert len(counted_decodes) == 3
    assert "data_sha256" in json.loads(sidecar_path.read_text())
    assert capsys.readouterr().err == ""  # incomplete, not corrupt: rebuilt without a word


def test_checksums_agree_across_block_boundaries(tmp_path, monkeypatch):
    monkeypatch.setattr(frame_cache, "_HASH_BLOCK", 10)  # 144 bytes: 14 full blocks and 4
    array = np.arange(144, dtype=np.uint8).reshape(3, 4, 4, 3)
    array.tofile(tmp_path / "a.u8")
    digest = hashlib.sha256(bytes(range(144))).hexdigest()
    assert file_sha256(tmp_path / "a.u8") == digest
    assert frame_cache._array_sha256(array) == digest


def test_truncated_and_garbage_jpegs_are_refused_by_name(tmp_path):
    frames = write_frames(tmp_path / "d", 4, size=48)  # half of one is past the JPEG header
    whole = open(frames["path"][1], "rb").read()
    half, garbage = frames["path"][1], frames["path"][2]
    with open(half, "wb") as fh:
        fh.write(whole[: len(whole) // 2])
    with open(garbage, "wb") as fh:
        fh.write(b"\xff\xd8\xff" + np.random.default_rng(1).bytes(500))
    assert frame_cache.decode_frame(half, 4) is None
    assert frame_cache.decode_frame(garbage, 4) is None
    with pytest.raises(DatasetError) as caught:
        build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    assert [(p.path, p.message) for p in caught.value.problems] == [
        (half, "image is truncated: no end-of-image marker FF D9 after the image data "
         f"({len(whole) // 2} bytes)"),
        (garbage, "image does not decode as a JPEG (503 bytes)"),
    ]  # fmt: skip
    assert list((tmp_path / "c").iterdir()) == []


def test_truncated_jpeg_is_refused_even_if_opencv_decodes_it(tmp_path, monkeypatch):
    frames = write_frames(tmp_path / "d", 2)
    path = frames["path"][0]
    data = open(path, "rb").read()
    with open(path, "wb") as fh:
        fh.write(data[:-2])  # everything but the end-of-image marker FF D9
    # Some OpenCV builds decode a cut-off JPEG (the rest gray) with only a warning.
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(DatasetError) as caught:
        build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    assert [p.path for p in caught.value.problems] == [path]
    assert "image is truncated" in caught.value.problems[0].message


def test_an_unreadable_frame_is_refused_by_name(tmp_path, monkeypatch):
    # Tests run as root, who can read a chmod 000 file: make `open` refuse it instead.
    frames = write_frames(tmp_path / "d", 3)
    denied = frames["path"][2]
    real_open = open

    def guarded_open(file, *args, **kwargs):
        if str(file) == denied:
            raise PermissionError(13, "Permission denied", denied)
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(frame_cache, "open", guarded_open, raising=False)
    with pytest.raises(DatasetError) as caught:
        build_frame_cache(frames, "h", 4, cache_dir=tmp_path / "c", progress=False)
    assert [(p.path, p.message, p.kind) for p in caught.value.problems] == [
        (denied, "image cannot be read: PermissionError: Permission denied", "unreadable")
    ]
