"""Frames and windows from a video or a dataset folder, as the frame cache holds them.

A frame is decoded as `bench.data.cache.decode_frame` decodes it (OpenCV BGR -> INTER_AREA
resize to the model's resolution -> RGB uint8), so a model sees at prediction what it saw in
training. `clips_at` builds the model's clips, uint8 (k, 3, T, S, S), from frames ending at
given indices: `slide` uses it on a stream of frames, `bench.serving.export` on a run's test
targets.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from bench.serving.models import UsageError

#: Frame rate of the real dataset (docs/architecture.md "Data"), for folders without meta.json.
DATASET_FPS = 120.0


def to_model_frame(bgr: np.ndarray, image_size: int) -> np.ndarray:
    """One decoded BGR image as the frame cache stores it: INTER_AREA-resized to
    image_size x image_size (when it is not already), RGB uint8 (`decode_frame`)."""
    import cv2

    if bgr.shape[:2] != (image_size, image_size):
        bgr = cv2.resize(bgr, (image_size, image_size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def open_video(path: Path, image_size: int) -> tuple[Iterator[np.ndarray], float]:
    """(the frames of a video file as the cache would hold them, its frame rate or NaN)."""
    import cv2

    if not path.is_file():
        raise UsageError(f"--video {path}: no such file")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise UsageError(f"--video {path}: cannot be opened as a video")
    return read_frames(capture, image_size), capture_fps(capture)


def declared_frames(path: Path) -> int | None:
    """The frame count a video's container declares (`CAP_PROP_FRAME_COUNT`), or None when
    it declares none."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    try:
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if capture.isOpened() else 0
    finally:
        capture.release()
    return count if count > 0 else None


def short_video(path: Path, read: int, *, allow_short: bool) -> str | None:
    """A line for a video that gave fewer frames than its container declares (a truncated
    or damaged file): raised as a UsageError naming `--video`, or with `allow_short` returned
    as a warning to print; None when the counts agree or the container gives none."""
    declared = declared_frames(path)
    if declared is None or read >= declared:
        return None
    line = (f"--video {path}: {read} of the {declared} frames its container declares could "
            "be read (a truncated or damaged file)")  # fmt: skip
    if not allow_short:
        raise UsageError(f"{line}; pass --allow-short to use the {read} frames")
    return f"warning: {line}; the trace ends at frame {read - 1}"


def read_frames(capture, image_size: int) -> Iterator[np.ndarray]:
    """The frames of an opened `cv2.VideoCapture` as the cache would hold them, until it
    gives no more; the capture is released at the end."""
    try:
        while True:
            ok, bgr = capture.read()
            if not ok:
                return
            yield to_model_frame(bgr, image_size)
    finally:
        capture.release()


def capture_fps(capture) -> float:
    """The frame rate an opened `cv2.VideoCapture` reports, or NaN when it reports none."""
    import cv2

    fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
    return fps if fps > 0 else float("nan")


def dataset_segments(path: Path, *, allow_gaps: bool) -> tuple[pd.DataFrame, list[np.ndarray]]:
    """(the frames table of a dataset folder, the rows of each segment: one condition with
    consecutive frame numbers, so no window crosses a condition change or a gap)."""
    from bench.data.layout import load_dataset
    from bench.data.problems import DatasetError
    from bench.data.windows import segment_ids

    try:
        frames = load_dataset(path, allow_gaps=allow_gaps).frames
    except (DatasetError, OSError) as err:
        raise UsageError(f"--data {path}: {err}") from err
    if frames.empty:
        raise UsageError(f"--data {path}: the dataset has no frames")
    segment = segment_ids(frames)
    starts = np.flatnonzero(np.r_[True, segment[1:] != segment[:-1]])
    return frames, np.split(np.arange(len(frames)), starts[1:])


def decode_rows(frames: pd.DataFrame, rows: np.ndarray, image_size: int) -> Iterator[np.ndarray]:
    """The frames of `rows`, decoded by the cache's own `decode_frame`, in order."""
    from bench.data.cache import decode_frame

    for path in frames["path"].to_numpy()[rows]:
        image = decode_frame(str(path), image_size)
        if image is None:
            raise UsageError(f"--data: frame {path} cannot be read or does not decode")
        yield image


def dataset_fps(path: Path) -> float:
    """The frame rate in the synthetic dataset's meta.json, else the real dataset's 120."""
    try:
        return float(json.loads((path / "meta.json").read_text())["spec"]["fps"])
    except (OSError, ValueError, KeyError, TypeError):
        return DATASET_FPS


# --------------------------------------------------------------------------- the window


def slide(
    frames: Iterable[np.ndarray],
    window: int,
    batch_size: int,
    predict: Callable[[np.ndarray], np.ndarray],
) -> Iterator[tuple[int, float]]:
    """(frame index, force) of every frame with window-1 frames before it, in order.

    Frames are kept only as long as a window needs them (window-1 + batch_size at a time),
    so a long video never sits in memory whole. Each batch is one uint8 (k, 3, T, S, S)
    array of `clips_at`.
    """
    buffer: list[np.ndarray] = []
    first = 0  # index of buffer[0]
    for frame in frames:
        buffer.append(frame)
        if len(buffer) == window - 1 + batch_size:
            yield from _predict_buffer(buffer, first, window, predict)
            del buffer[:batch_size]
            first += batch_size
    if len(buffer) >= window:
        yield from _predict_buffer(buffer, first, window, predict)


def _predict_buffer(buffer, first, window, predict) -> Iterator[tuple[int, float]]:
    clips = clips_at(buffer.__getitem__, range(window - 1, len(buffer)), window)
    forces = predict(clips)
    for j in range(len(clips)):
        yield first + j + window - 1, float(forces[j])


def clips_at(frame: Callable[[int], np.ndarray], ends: Sequence[int], window: int) -> np.ndarray:
    """The clips of `window` frames ending at each index of `ends`, uint8 (k, 3, T, S, S)
    (the layout of the training loader's clips); `frame(i)` gives frame i as (S, S, 3)."""
    ends = list(ends)
    if not ends:
        return np.empty((0, 3, window, 0, 0), dtype=np.uint8)
    size = frame(ends[0]).shape[0]
    clips = np.empty((len(ends), 3, window, size, size), dtype=np.uint8)
    for i, end in enumerate(ends):
        for j, index in enumerate(range(end - window + 1, end + 1)):
            clips[i, :, j] = frame(index).transpose(2, 0, 1)
    return clips


__all__ = ["DATASET_FPS", "capture_fps", "clips_at", "dataset_fps", "dataset_segments",
           "declared_frames", "short_video",
           "decode_rows", "open_video", "read_frames", "slide", "to_model_frame"]  # fmt: skip
