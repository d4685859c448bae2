"""The checks of one frame file: a JPEG's header read without decoding it
(`inspect_jpeg`), a decode that notices a truncated file (`decode_jpeg`), and the verdict
on every image of a folder (`check_images`, decoding on a thread per core)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from bench.data.problems import describe_os_error

_JPEG_MAGIC = b"\xff\xd8\xff"
_JPEG_EOI = b"\xff\xd9"
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers: size
_NO_LENGTH_MARKERS = frozenset({0x00, 0x01, 0xD8, *range(0xD0, 0xD8)})


@dataclass(frozen=True)
class JpegHeader:
    """What the marker segments of a JPEG say, read without decoding (see `inspect_jpeg`)."""

    size: tuple[int, int] | None = None  # (width, height) from the SOF segment
    channels: int | None = None  # components in the SOF segment: 1 grayscale, 3 colour
    truncated: str | None = None  # how the data is cut off, else None
    scan_found: bool = False  # the segments were read intact up to the image data (SOS)


def inspect_jpeg(data: bytes) -> JpegHeader:
    """Walk the marker segments of the JPEG `data` (FF D8 ...) up to the first scan.

    Size and channels come from the SOF segment. The data is truncated when a segment runs
    past its end, or when no end-of-image marker FF D9 follows the first scan: entropy-coded
    data cannot hold FF D9 (a FF in it is written FF 00), so the marker only ends the image.
    A malformed segment length stops the walk without a verdict (left to the decoder). Like
    libjpeg, bytes before a marker are skipped. Never raises (docs/architecture.md "Data").
    """
    size = channels = None
    n, pos = len(data), 2
    while True:
        pos = data.find(b"\xff", pos)
        while 0 <= pos < n and data[pos] == 0xFF:  # fill bytes before the marker code
            pos += 1
        if pos < 0 or pos + 3 > n:
            return JpegHeader(size, channels, f"ends inside its header ({n} bytes)")
        marker, length = data[pos], int.from_bytes(data[pos + 1 : pos + 3], "big")
        if marker in _NO_LENGTH_MARKERS:
            pos += 1
            continue
        if marker == 0xD9 or length < 2:  # no image data, or a broken length: the decoder says
            return JpegHeader(size, channels)
        end = pos + 1 + length
        if end > n:
            return JpegHeader(size, channels, f"ends inside its header ({n} bytes)")
        if marker in _SOF_MARKERS and length >= 8:
            height = int.from_bytes(data[pos + 4 : pos + 6], "big")
            width = int.from_bytes(data[pos + 6 : pos + 8], "big")
            size, channels = ((width, height) if width and height else None), data[pos + 8]
        if marker == 0xDA:
            if data.rfind(_JPEG_EOI, end) < 0:
                missing = f"no end-of-image marker FF D9 after the image data ({n} bytes)"
                return JpegHeader(size, channels, missing, scan_found=True)
            return JpegHeader(size, channels, None, scan_found=True)
        pos = end


def decode_jpeg(data: bytes) -> tuple[np.ndarray | None, str | None, JpegHeader]:
    """(BGR image, None, header) for a complete JPEG, else (None, why, header).

    A truncated JPEG is refused even where OpenCV would decode it: builds differ, and some
    return the top of a cut-off image with only a "Premature end of JPEG file" warning. The
    reasons: "image is truncated: ..." or "image does not decode as a JPEG (N bytes)".
    """
    import cv2

    if not data.startswith(_JPEG_MAGIC):
        return None, f"image does not decode as a JPEG ({len(data)} bytes)", JpegHeader()
    header = inspect_jpeg(data)
    if header.truncated and header.scan_found:
        return None, f"image is truncated: {header.truncated}", header
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        image = None
    if image is None:
        return None, f"image does not decode as a JPEG ({len(data)} bytes)", header
    if header.truncated:
        return None, f"image is truncated: {header.truncated}", header
    return image, None, header


@dataclass(frozen=True)
class FrameInfo:
    """The verdict on one image file; size and gray only for a decoded, usable image."""

    problem: str | None = None
    kind: str = "error"  # of the problem
    size: tuple[int, int] | None = None  # (width, height)
    gray: bool = False  # a single-channel JPEG, or three equal channels


def _inspect_frame(path: str, decode: bool) -> FrameInfo:
    """What is wrong with the image at `path`, if anything. Cheap checks unless `decode`."""
    try:
        with open(path, "rb") as fh:
            data = fh.read() if decode else fh.read(len(_JPEG_MAGIC))
    except OSError as err:
        return FrameInfo(f"image cannot be read: {describe_os_error(err)}", "unreadable")
    if not data:
        return FrameInfo("image is empty (0 bytes)")
    if not data.startswith(_JPEG_MAGIC):
        return FrameInfo(f"image is not a JPEG (starts with {data[:4]!r})")
    if not decode:
        return FrameInfo()
    image, problem, header = decode_jpeg(data)
    if image is None:
        return FrameInfo(problem)
    size = header.size or (image.shape[1], image.shape[0])
    return FrameInfo(size=size, gray=header.channels == 1 or _equal_channels(image))


def _equal_channels(image: np.ndarray) -> bool:
    return bool(
        np.array_equal(image[..., 0], image[..., 1])
        and np.array_equal(image[..., 1], image[..., 2])
    )


def check_images(paths: list[str], decode: bool) -> list[FrameInfo]:
    """`_inspect_frame` for every path; decoding runs on a thread per core (cv2 drops the GIL)."""
    if not decode or len(paths) < 64:
        return [_inspect_frame(p, decode) for p in paths]
    workers = min(8, os.cpu_count() or 1)
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(_inspect_frame, paths, [decode] * len(paths), chunksize=256))
