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
    start = time.perf_counter()
    first_full: list[int] = []  # index of the first frame with a full window

    def rel(t: float) -> float:
        return t - start

    pushed = [0]  # frames pushed into the window so far

    def resolve(frames: list[Frame], lost: list[Frame]) -> None:
        """Push `frames` (in order) into the window, computing the newest due one right
        after it is pushed (the frames after it are not due); write every frame's row, in
        frame order."""
        events = sorted([(f, LOST) for f in lost] + [(f, None) for f in frames],
                        key=lambda e: e[0].index)  # fmt: skip
        rows: list[tuple[Frame, str | None]] = []
        count = pushed[0]
        for frame, status in events:
            if status is None:
                count += 1
                if count == predictor.window:
                    first_full.append(frame.index)
                if count < predictor.window:
                    continue
            elif not first_full:
                continue  # lost before the first full window: no row, as any earlier frame
            rows.append((frame, status))

        def due(frame: Frame) -> bool:
            return (frame.index - first_full[0]) % every == 0

        newest_due = [f for f, s in rows if s is None and due(f)]
        target = newest_due[-1] if newest_due else None
        force = emitted = None
        for frame in frames:
            predictor.push(frame.image)
            pushed[0] += 1
            if frame is target:
                force = predictor.force()
                emitted = time.perf_counter()
        for frame, status in rows:
            if status is None:
                status = COMPUTED if frame is target else DROPPED if due(frame) else SKIPPED
            computed = status == COMPUTED
            writer.row({
                "frame": frame.index,
                "capture_s": rel(frame.captured),
                "emit_s": rel(emitted) if computed else None,
                "latency_ms": (emitted - frame.captured) * 1e3 if computed else None,
                "force": force if computed else None,
                "status": status,
            }, report)  # fmt: skip

    try:
        try:
            if source.paced:
                capture = _Capture(source, queue_size)
                capture.start()
                while True:
                    frames, lost, ended = capture.take(stall_timeout)
                    report.frames_read += len(frames) + len(lost)
                    if frames or lost:
                        resolve(frames, lost)
                    if ended:
                        break
            else:
                for index, image in enumerate(source.frames):
                    report.frames_read += 1
                    resolve([Frame(index, time.perf_counter(), image)], [])
        except KeyboardInterrupt:  # Ctrl-C ends a camera stream: report what was streamed
            report.interrupted = True
        report.wall_s = time.perf_counter() - start
        if not first_full:
            raise StreamError(
                f"{source.name}: ended after {report.frames_read} frame(s), before the "
                f"model's window of {predictor.window} frames was full"
            )
    finally:
        writer.close()
    return report


__all__ = ["COLUMNS", "Frame", "Source", "StreamError", "StreamReport", "WindowPredictor",
           "paced", "run_stream"]  # fmt: skip
