"""Streaming prediction: one force per camera frame, as soon as the frame's window is full.

`bench predict --stream` (`bench.serving.predict`) reads frames one at a time from a video or a
camera (OpenCV), keeps the model's window in a ring buffer and emits the newest frame's force
in newtons, with the time the frame was captured and the time its force was out:

    source (video | camera) --capture thread--> bounded queue (keep the newest)
      --> ring buffer of the window --> predictor (full window, or incremental)
      --> one CSV row per frame (frame, capture_s, emit_s, latency_ms, force, status)
          and a live line on the terminal; at the end p50/p95/p99 latency, frames
          computed / dropped / lost / skipped, and the sustained rate.

Pacing. A camera delivers frames at its own rate; `--realtime` paces a video at its frame
rate the same way (frame i is released at start + i / fps), so a video stands in for a
camera. Without `--realtime` a video is read as fast as the predictor takes frames: every
frame is computed and the latency is the compute time alone.

When the predictor falls behind (paced sources only), the policy is **keep the newest**:
each time the predictor is free it takes every frame that arrived meanwhile into the ring
buffer (so the window never has a hole) and computes the newest due frame only; the older
ones are written as `dropped` (in the window, force not computed). The queue between capture
and predictor holds at most `queue` frames; a frame that would overflow it pushes out the
oldest waiting one, which is written as `lost` (it never reached the window). A frame's
latency is therefore bounded by about two predictions, however slow the model, instead of
growing with the stream. With `--every k` only every k-th frame (counted from the first full
window) is due; the others are `skipped` (in the window, not computed, by choice).

Errors (a source that stalls past `stall_timeout`, one that ends before the first full
window) raise `StreamError`; the CSV written so far stays complete up to the last emitted
frame, since every row is flushed as it is written.
"""

from __future__ import annotations

import csv
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

COLUMNS = ("frame", "capture_s", "emit_s", "latency_ms", "force", "status")
COMPUTED, DROPPED, LOST, SKIPPED = "computed", "dropped", "lost", "skipped"


class StreamError(Exception):
    """The stream cannot go on (it stalled, or ended before its first full window)."""


@dataclass
class Frame:
    index: int
    captured: float  # time.perf_counter() when the frame became available
    image: np.ndarray  # (S, S, 3) uint8 RGB, as the frame cache holds it


# --------------------------------------------------------------------------- sources


@dataclass
class Source:
    """Frames in order and how they arrive. `frames` yields decoded images; `paced` says
    they arrive on their own clock (a camera, or a video with `--realtime`), so the reading
    runs in a thread of its own and the predictor may fall behind. `name` is the argument
    that named the source (for messages), `fps` its frame rate (NaN when unknown)."""

    frames: Iterator[np.ndarray]
    paced: bool
    name: str
    fps: float = float("nan")
    realtime_fps: float | None = None  # pace `frames` at this rate (a video with --realtime)


def paced(images: Iterator[np.ndarray], fps: float) -> Iterator[tuple[float, np.ndarray]]:
    """(release time, image) with image i released at start + i / fps; the next image is
    decoded before waiting, so decoding does not delay the release."""
    start = time.perf_counter()
    for i, image in enumerate(images):
        due = start + i / fps
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        yield time.perf_counter(), image


class _Capture(threading.Thread):
    """Reads a paced source into a bounded deque; overflow pushes out the oldest frame."""

    def __init__(self, source: Source, queue_size: int) -> None:
        super().__init__(daemon=True, name="bench-stream-capture")
        self.source = source
        self.queue: deque[Frame] = deque()
        self.queue_size = queue_size
        self.lost: list[Frame] = []
        self.cond = threading.Condition()
        self.done = False
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            if self.source.realtime_fps:
                timed = paced(self.source.frames, self.source.realtime_fps)
            else:
                timed = ((time.perf_counter(), image) for image in self.source.frames)
            for index, (captured, image) in enumerate(timed):
                with self.cond:
                    if len(self.queue) >= self.queue_size:
                        self.lost.append(self.queue.popleft())
                    self.queue.append(Frame(index, captured, image))
                    self.cond.notify()
        except BaseException as err:  # noqa: BLE001 - handed to the predictor's thread
            self.error = err
        finally:
            with self.cond:
                self.done = True
                self.cond.notify()

    def take(self, timeout: float) -> tuple[list[Frame], list[Frame], bool]:
        """(frames waiting, frames lost since the last take, source ended); waits up to
        `timeout` seconds for at least one frame. Raises StreamError when it waited that long
        for nothing."""
        with self.cond:
            if not self.queue and not self.done:
                self.cond.wait_for(lambda: self.queue or self.done, timeout=timeout)
            if self.error is not None:
                raise self.error
            if not self.queue and not self.done:
                raise StreamError(
                    f"{self.source.name}: no frame for {timeout:g} s (--stall-timeout)"
                )
            frames, lost = list(self.queue), self.lost
            self.queue.clear()
            self.lost = []
            return frames, lost, self.done and not frames


# --------------------------------------------------------------------------- predictors


class WindowPredictor:
    """The newest frame's force from the whole window: one clip (1, 3, T, S, S) per force
    through `predict` (a pyfunc force model, an ONNX Runtime session, ...)."""

    incremental = False

    def __init__(self, predict: Callable[[np.ndarray], np.ndarray], window: int) -> None:
        self._predict = predict
        self.window = window
        self._ring: deque[np.ndarray] = deque(maxlen=window)

    def push(self, image: np.ndarray) -> None:
        self._ring.append(image)

    @property
    def ready(self) -> bool:
        return len(self._ring) == self.window

    def force(self) -> float:
        clip = np.stack(self._ring)  # (T, S, S, 3)
        return float(np.asarray(self._predict(clip.transpose(3, 0, 1, 2)[None])).reshape(-1)[0])


# --------------------------------------------------------------------------- the loop


@dataclass
class StreamReport:
    """What a stream did: per-frame rows and the summary figures."""

    rows: list[dict] = field(default_factory=list)
    frames_read: int = 0
    wall_s: float = 0.0
    interrupted: bool = False  # ended by Ctrl-C (the usual end of a camera stream)

    def count(self, status: str) -> int:
        return sum(1 for row in self.rows if row["status"] == status)

    def latencies_ms(self) -> np.ndarray:
        return np.array([r["latency_ms"] for r in self.rows if r["status"] == COMPUTED])

    def summary(self) -> dict[str, float]:
        latency = self.latencies_ms()
        computed = [r for r in self.rows if r["status"] == COMPUTED]
        span = computed[-1]["emit_s"] - self.rows[0]["capture_s"] if computed else 0.0
        out = {
            "frames_read": float(self.frames_read),
            "frames_computed": float(len(computed)),
            "frames_dropped": float(self.count(DROPPED)),
            "frames_lost": float(self.count(LOST)),
            "frames_skipped": float(self.count(SKIPPED)),
            "sustained_fps": len(computed) / span if span > 0 else float("nan"),
            "wall_s": self.wall_s,
        }
        for q in (50, 95, 99):
            out[f"latency_p{q}_ms"] = (
                float(np.percentile(latency, q)) if len(latency) else float("nan")
            )
        out["latency_max_ms"] = float(latency.max()) if len(latency) else float("nan")
        return out


class _Writer:
    """CSV rows flushed one by one (so an error leaves a complete file), plus the live line."""

    def __init__(self, path: Path | None, live: bool) -> None:
        self._file = path.open("w", newline="") if path is not None else None
        self._csv = csv.DictWriter(self._file, COLUMNS) if self._file else None
        if self._csv:
            self._csv.writeheader()
            self._file.flush()
        self.live = live
        self._last_live = 0.0

    def row(self, row: dict, report: StreamReport) -> None:
        report.rows.append(row)
        if self._csv:
            shown = dict(row)
            for key in ("capture_s", "emit_s", "latency_ms"):
                shown[key] = "" if shown[key] is None else f"{shown[key]:.6f}"
            shown["force"] = "" if shown["force"] is None else repr(shown["force"])
            self._csv.writerow(shown)
            self._file.flush()
        if self.live and row["status"] == COMPUTED and time.perf_counter() - self._last_live > 0.1:
            self._last_live = time.perf_counter()
            print(f"\rframe {row['frame']:>7}  force {row['force']:9.4f} N  latency "
                  f"{row['latency_ms']:7.1f} ms  dropped {report.count(DROPPED)}  "
                  f"lost {report.count(LOST)}", end="", file=sys.stderr, flush=True)  # fmt: skip

    def close(self) -> None:
        if self.live:
            print(file=sys.stderr)
        if self._file:
            self._file.close()


@dataclass(frozen=True)
class Take:
    """What one take of frames gives (`classify`): each frame with a row, in frame order,
    and its status (None: pushed into the window, computed or not decided by `target`), the
    frame whose force is computed (None: no frame of the take is due) and the index of the
    stream's first frame with a full window (None: not yet)."""

    rows: tuple[tuple[int, str | None], ...]
    target: int | None
    first_full: int | None


def classify(
    arrived: list[int], lost: list[int], *, window: int, pushed: int, first_full: int | None,
    every: int,
) -> Take:  # fmt: skip
    """The rows of one take: `arrived` frames (indices, in order) are pushed into a window of
    `window` frames that already holds `pushed`; `lost` ones never reach it.

    A frame before the first full window gets no row (nor does a frame lost before it). From
    the first full window on, every `every`-th frame is due; of the due frames that arrived,
    only the newest is computed: the others are `dropped`, the frames not due `skipped`."""
    events = sorted([(i, LOST) for i in lost] + [(i, None) for i in arrived])
    rows: list[tuple[int, str | None]] = []
    count = pushed
    for index, status in events:
        if status is None:
            count += 1
            if count == window:
                first_full = index
            if count < window:
                continue
        elif first_full is None:
            continue  # lost before the first full window: no row, as any earlier frame
        rows.append((index, status))
    due = [i for i, status in rows if status is None and (i - first_full) % every == 0]
    target = due[-1] if due else None
    statuses = tuple(
        (i, status if status is not None
         else COMPUTED if i == target else DROPPED if (i - first_full) % every == 0 else SKIPPED)
        for i, status in rows
    )  # fmt: skip
    return Take(statuses, target, first_full)


class _Resolver:
    """Pushes each take into the predictor, computes the due frame's force, writes the rows."""

    def __init__(self, predictor, writer: _Writer, report: StreamReport, every: int) -> None:
        self.predictor, self.writer, self.report, self.every = predictor, writer, report, every
        self.start = time.perf_counter()
        self.pushed = 0
        self.first_full: int | None = None

    def take(self, frames: list[Frame], lost: list[Frame]) -> None:
        take = classify([f.index for f in frames], [f.index for f in lost],
                        window=self.predictor.window, pushed=self.pushed,
                        first_full=self.first_full, every=self.every)  # fmt: skip
        self.first_full = take.first_full
        force = emitted = None
        for frame in frames:
            self.predictor.push(frame.image)
            self.pushed += 1
            if frame.index == take.target:
                force, emitted = self.predictor.force(), time.perf_counter()
        captured = {f.index: f.captured for f in [*frames, *lost]}
        for index, status in take.rows:
            computed = status == COMPUTED
            self.writer.row({
                "frame": index,
                "capture_s": captured[index] - self.start,
                "emit_s": emitted - self.start if computed else None,
                "latency_ms": (emitted - captured[index]) * 1e3 if computed else None,
                "force": force if computed else None,
                "status": status,
            }, self.report)  # fmt: skip


def run_stream(
    source: Source,
    predictor,
    *,
    out: Path | None = None,
    every: int = 1,
    queue_size: int = 64,
    stall_timeout: float = 5.0,
    live: bool = False,
) -> StreamReport:
    """Stream `source` through `predictor` (push / ready / force, e.g. `WindowPredictor` or
    `bench.serving.incremental.IncrementalForce`); rows go to `out` as they are known."""
    if every < 1 or queue_size < 1:
        raise ValueError(
            f"run_stream: every and queue_size must be >= 1, got {every}, {queue_size}"
        )
    report = StreamReport()
    writer = _Writer(out, live)
    resolver = _Resolver(predictor, writer, report, every)
    try:
        try:
            _read(source, resolver, report, queue_size, stall_timeout)
        except KeyboardInterrupt:  # Ctrl-C ends a camera stream: report what was streamed
            report.interrupted = True
        report.wall_s = time.perf_counter() - resolver.start
        if resolver.first_full is None:
            raise StreamError(
                f"{source.name}: ended after {report.frames_read} frame(s), before the "
                f"model's window of {predictor.window} frames was full"
            )
    finally:
        writer.close()
    return report


def _read(source: Source, resolver: _Resolver, report: StreamReport, queue_size: int,
          stall_timeout: float) -> None:  # fmt: skip
    """Every frame of `source` through `resolver`: a paced source through the capture
    thread's queue (each take what arrived meanwhile), another one frame at a time."""
    if not source.paced:
        for index, image in enumerate(source.frames):
            report.frames_read += 1
            resolver.take([Frame(index, time.perf_counter(), image)], [])
        return
    capture = _Capture(source, queue_size)
    capture.start()
    while True:
        frames, lost, ended = capture.take(stall_timeout)
        report.frames_read += len(frames) + len(lost)
        if frames or lost:
            resolver.take(frames, lost)
        if ended:
            return


__all__ = ["COLUMNS", "Frame", "Source", "StreamError", "StreamReport", "Take", "WindowPredictor",
           "classify", "paced", "run_stream"]  # fmt: skip
