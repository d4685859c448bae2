"""`bench data import`: one recording of your own rig (video + load-cell log) as one condition.

A researcher with their own robot, camera and load cell has a video (or a folder of frames
with their times) and a force log on the load cell's own clock and rate (e.g. 1 kHz). This
module turns one such recording into one condition folder of the layout of
docs/architecture.md "Data": `DATASET/<object>_<angle>_<code>/1.jpg ...` and `test.txt` with
`N,force,0` lines, plus `import.json` (the sources, the offset, the time source and the frame
counts) in the same folder.

The two clocks are tied by one number, the offset: **video time = force time + offset**
(seconds). The force of a frame is the force log, linearly interpolated, at the frame's video
time minus the offset. `--offset auto` estimates the offset by cross-correlating the absolute
change of the force between consecutive frames with the video's motion energy (the mean
absolute difference of consecutive grayscale frames); see `bench.data.clocks.estimate_offset`.

Everything that can be refused is refused before anything is written (`ImportRefused`, exit
2, the message names the argument, file, line or column): an unknown object, an angle the
layout cannot read, a lux level without an illumination code, a force log or timestamps CSV
with a missing column, a bad number or a time that does not increase, an unreadable or empty
video, a video that decodes fewer frames than its container declares (a truncated file,
imported only with `--allow-short`), frames outside the force log's time span (dropped only
with `--trim`), and an existing non-empty condition folder. The frames are written to a
hidden staging folder (which the layout ignores) and renamed into place at the end, so an
interrupted import never leaves a half-written condition.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from bench.data.clocks import (
    ForceLog,
    ImportRefused,
    OffsetEstimate,
    check_increasing,
    numeric_column,
    read_csv_columns,
)
from bench.data.labels import LABEL_FILE
from bench.data.layout import OBJECTS, parse_condition_name
from bench.data.synth.spec import CODE_BY_LUX

IMPORT_FILE = "import.json"
JPEG_QUALITY = 95
TIMESTAMP_COLUMNS = ("frame", "time")  # the --timestamps CSV: file name, seconds
_ENERGY_SIZE = 160  # motion energy is computed on frames shrunk to this many pixels, at most


# --- arguments: the condition and the numbers ---------------------------------------------


@dataclass(frozen=True)
class ConditionArgs:
    """The condition the recording becomes: canonical object, degrees, lux and its code."""

    object: str
    angle: int
    lux: int
    code: int

    @property
    def name(self) -> str:
        return f"{self.object}_{self.angle}_{self.code}"


def resolve_condition(obj: str, angle: str, lux: str) -> ConditionArgs:
    """Check --object, --angle and --lux against the layout's own parser.

    The folder name is built and read back by `parse_condition_name`, so the import accepts
    exactly what the reader accepts (objects in any case, with or without spaces).
    """
    lux_value = _parse_int(lux)
    if lux_value not in CODE_BY_LUX:
        levels = ", ".join(f"{lx} (code {c})" for lx, c in CODE_BY_LUX.items())
        raise ImportRefused(f"--lux {lux!r}: not a lux level of the layout; expected {levels}")
    code = CODE_BY_LUX[lux_value]
    try:
        key, _, _ = parse_condition_name(f"{obj}_0_{code}")
    except ValueError:
        raise ImportRefused(
            f"--object {obj!r}: not an object of the layout; expected one of "
            f"{', '.join(OBJECTS)} (any case, spaces allowed, e.g. 'paper cup')"
        ) from None
    degrees = _parse_int(angle)
    try:
        if degrees is None:
            raise ValueError("not written as ASCII digits")
        _, degrees, _ = parse_condition_name(f"{key}_{degrees}_{code}")
    except ValueError as err:
        raise ImportRefused(
            f"--angle {angle!r}: the layout cannot read it as a folder's degree "
            f"(a whole number of degrees written in digits, e.g. 10): {err}"
        ) from None
    return ConditionArgs(key, degrees, lux_value, code)


def _parse_int(text: str) -> int | None:
    text = text.strip()
    return int(text) if text.isascii() and text.isdigit() else None


def parse_seconds(text: str, flag: str, *, positive: bool = False) -> float:
    """A finite number of seconds (or frames per second) given on the command line."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or (positive and value <= 0):
        expected = "a positive number" if positive else "a number of seconds or 'auto'"
        raise ImportRefused(f"{flag} {text!r}: expected {expected}")
    return value


# --- the frames: a video or a folder with a timestamps CSV --------------------------------


@dataclass
class FrameSource:
    """Where the frames come from and when each was taken (video clock, seconds).

    `energy[k]` is the motion energy between frames k and k+1 (len(times) - 1 values).
    """

    kind: str  # "video" or "frames"
    path: Path  # the video, or the frames folder
    times: np.ndarray
    time_source: str  # "container", "fps" or "timestamps"
    energy: np.ndarray
    fps: float | None = None  # --fps, when it timed the frames
    nominal_fps: float | None = None  # what the video container declares
    declared_frames: int | None = None  # the frame count the video container declares
    timestamps: Path | None = None
    files: list[Path] = field(default_factory=list)  # the frames folder's images, in order

    def describe(self) -> dict:
        """The source, as recorded in import.json."""
        source = {"kind": self.kind, "path": str(self.path.absolute())}
        if self.timestamps is not None:
            source["timestamps"] = str(self.timestamps.absolute())
        return source


class _MotionEnergy:
    """Mean absolute difference of consecutive grayscale frames, on shrunken frames."""

    def __init__(self) -> None:
        self.values: list[float] = []
        self._previous: np.ndarray | None = None

    def add(self, frame: np.ndarray) -> None:
        import cv2

        gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        scale = _ENERGY_SIZE / max(gray.shape)
        if scale < 1:
            size = (max(1, round(gray.shape[1] * scale)), max(1, round(gray.shape[0] * scale)))
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        gray = gray.astype(np.float32)
        if self._previous is not None and self._previous.shape == gray.shape:
            self.values.append(float(np.mean(np.abs(gray - self._previous))))
        elif self._previous is not None:  # frames of another size: no comparable difference
            self.values.append(math.nan)
        self._previous = gray


def _open_video(path: Path):
    import cv2

    if not path.is_file():
        raise ImportRefused(f"--video {path}: file does not exist")
    size = path.stat().st_size
    if size == 0:
        raise ImportRefused(f"--video {path}: file is empty (0 bytes)")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise ImportRefused(
            f"--video {path}: OpenCV cannot open it as a video ({size:,} bytes: unreadable, "
            "not a video, or a container without frames)"
        )
    return capture


def probe_video(path: Path, fps: float | None = None, *, allow_short: bool = False) -> FrameSource:
    """Decode the video once: each frame's time and the motion energy, nothing kept.

    Frame i (0-based) is at `CAP_PROP_POS_MSEC` / 1000 read right after decoding it (the
    container's presentation time; OpenCV's FFmpeg backend gives i / fps for a constant-rate
    file), or at i / fps with `--fps`. Container times that do not increase are refused,
    with --fps as the way out. Fewer decoded frames than the container declares (a
    truncated or damaged file) are refused unless `allow_short`, which warns instead.
    """
    import cv2

    capture = _open_video(path)
    energy, times = _MotionEnergy(), []
    try:
        nominal = capture.get(cv2.CAP_PROP_FPS) or None
        declared = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        while True:
            ok, frame = capture.read()
            if not ok or frame is None:
                break
            times.append(capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
            energy.add(frame)
    finally:
        capture.release()
    if not times:
        raise ImportRefused(f"--video {path}: holds no frames that OpenCV can decode (empty)")
    _check_frame_count(path, len(times), declared, allow_short)
    if fps is not None:
        times = [i / fps for i in range(len(times))]
    else:
        _check_container_times(path, np.asarray(times), nominal)
    source = "fps" if fps is not None else "container"
    return FrameSource("video", path, np.asarray(times), source, np.asarray(energy.values), fps,
                       nominal, declared_frames=declared if declared > 0 else None)  # fmt: skip


def _check_frame_count(path: Path, decoded: int, declared: int, allow_short: bool) -> None:
    """Refuse (or, with `allow_short`, warn about) a video that decodes fewer frames than
    its container declares (`CAP_PROP_FRAME_COUNT`): a truncated file otherwise imports
    as a shorter recording without a word. A count the container does not give (0 or
    less) is not checked."""
    if declared <= 0 or decoded >= declared:
        return
    what = f"--video {path}: the container declares {declared} frames but {decoded} decode"
    if not allow_short:
        raise ImportRefused(f"{what} (a truncated or damaged file); pass --allow-short to "
                            f"import the {decoded} that do")  # fmt: skip
    print(f"bench data import: warning: {what}; importing those {decoded} (--allow-short)",
          file=sys.stderr)  # fmt: skip


def _check_container_times(path: Path, times: np.ndarray, nominal: float | None) -> None:
    bad = np.flatnonzero(~np.isfinite(times[1:]) | (np.diff(times) <= 0))
    if bad.size:
        i = int(bad[0]) + 1
        rate = f"{nominal:g}" if nominal else "F"
        raise ImportRefused(
            f"--video {path}: the container's time of frame {i + 1} ({times[i]:.6f} s) is not "
            f"after frame {i}'s ({times[i - 1]:.6f} s); time the frames by their number with "
            f"--fps {rate}"
        )


def probe_frames(folder: Path, timestamps: Path) -> FrameSource:
    """Read the timestamps CSV (columns `frame`, `time`) and decode every image it names once.

    `frame` is an image file name relative to `folder` (any format OpenCV reads), `time` its
    time in seconds on the video clock; rows in frame order, times strictly increasing.
    """
    import cv2

    if not folder.is_dir():
        raise ImportRefused(f"--frames {folder}: not a folder")
    table = read_csv_columns(timestamps, "--timestamps", TIMESTAMP_COLUMNS)
    where = f"--timestamps {timestamps}"
    if not table.lines:
        raise ImportRefused(f"{where}: no rows after the header")
    times = numeric_column(table, "time", "--timestamps")
    check_increasing(times, table.lines, where, "time")
    files, seen, energy = [], {}, _MotionEnergy()
    for name, line in zip(table.values["frame"], table.lines):
        if name in seen:
            raise ImportRefused(f"{where}: line {line}: frame {name!r} is listed twice")
        seen[name] = line
        file = folder / name
        image = cv2.imread(str(file), cv2.IMREAD_COLOR) if file.is_file() else None
        if image is None:
            problem = "cannot be decoded as an image" if file.is_file() else "does not exist"
            raise ImportRefused(f"{where}: line {line}: frame file {file} {problem}")
        energy.add(image)
        files.append(file)
    return FrameSource(
        "frames",
        folder,
        times,
        "timestamps",
        np.asarray(energy.values),
        timestamps=timestamps,
        files=files,
    )


def iter_frames(source: FrameSource) -> Iterator[np.ndarray]:
    """The frames again, in order, as BGR images (the video is decoded a second time)."""
    import cv2

    if source.kind == "frames":
        for file in source.files:
            image = cv2.imread(str(file), cv2.IMREAD_COLOR)
            if image is None:
                raise OSError(f"frame file {file} can no longer be decoded")
            yield image
        return
    capture = _open_video(source.path)
    try:
        for i in range(len(source.times)):
            ok, frame = capture.read()
            if not ok or frame is None:
                raise OSError(f"video {source.path}: frame {i + 1} no longer decodes")
            yield frame
    finally:
        capture.release()


# --- the frames the force log covers -------------------------------------------------------


def frames_in_span(source: FrameSource, log: ForceLog, offset: float, trim: bool) -> np.ndarray:
    """Indices (0-based) of the frames whose force time lies in the log's span.

    Without `trim`, any frame outside is refused with a count and the frames' time ranges.
    The kept frames are contiguous (times increase), so renumbering them 1..N keeps order.
    """
    force_times = source.times - offset
    before = force_times < log.time[0]
    after = force_times > log.time[-1]
    keep = np.flatnonzero(~(before | after))
    outside = len(source.times) - len(keep)
    if outside and (not trim or not len(keep)):
        parts = [
            _range(source.times, mask, word)
            for mask, word in ((before, "before"), (after, "after"))
        ]
        span = f"{log.time[0] + offset:.3f} .. {log.time[-1] + offset:.3f} s"
        advice = "nothing is left to import" if trim else "pass --trim to drop them"
        raise ImportRefused(
            f"{outside} of {len(source.times)} frames lie outside the force log's time span: "
            f"{'; '.join(p for p in parts if p)}; with offset {offset:+.4f} s the log "
            f"{log.path} covers video time {span}; {advice}"
        )
    return keep


def _range(times: np.ndarray, mask: np.ndarray, word: str) -> str:
    index = np.flatnonzero(mask)
    if not index.size:
        return ""
    first, last = int(index[0]), int(index[-1])
    return (
        f"{index.size} {word} it (frames {first + 1}..{last + 1}, video time "
        f"{times[first]:.3f} .. {times[last]:.3f} s)"
    )


# --- writing the condition -----------------------------------------------------------------


def check_output(out: Path, name: str) -> Path:
    """The condition folder to write; refuse a non-empty one or a dataset path that is a file."""
    if out.exists() and not out.is_dir():
        raise ImportRefused(f"--out {out}: exists and is not a folder")
    target = out / name
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise ImportRefused(
            f"--out {out}: condition folder {target} already exists and is not empty; "
            "refusing to overwrite it (remove it, or import into another dataset folder)"
        )
    return target


def write_condition(
    target: Path, source: FrameSource, keep: np.ndarray, forces: np.ndarray, record: dict
) -> None:
    """Write the kept frames as 1.jpg.. with test.txt and import.json, then move them in place.

    The files go to a hidden staging folder beside `target` (names starting with '.' are
    ignored by the layout) that is renamed to `target` at the end, or removed on failure.
    """
    import cv2

    created = not target.parent.exists()
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = target.parent / f".{target.name}.importing-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        wanted = iter(keep.tolist())
        number, next_index = 0, next(wanted)
        for index, frame in enumerate(iter_frames(source)):
            if index != next_index:
                continue
            number += 1
            ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if not ok:
                raise OSError(f"frame {index + 1} could not be encoded as JPEG")
            (staging / f"{number}.jpg").write_bytes(jpeg.tobytes())
            next_index = next(wanted, None)
            if next_index is None:
                break
        lines = [f"{n},{f:.9g},0\n" for n, f in enumerate(forces.tolist(), start=1)]
        (staging / LABEL_FILE).write_text("".join(lines))
        (staging / IMPORT_FILE).write_text(json.dumps(record, indent=2) + "\n")
        if target.exists():
            target.rmdir()  # empty, as check_output found it
        os.replace(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if created and not any(target.parent.iterdir()):
            target.parent.rmdir()
        raise


def import_record(
    condition: ConditionArgs,
    source: FrameSource,
    log: ForceLog,
    offset: float,
    estimate: OffsetEstimate | None,
    keep: np.ndarray,
) -> dict:
    """The content of import.json: where the condition came from and how it was aligned."""
    rate = 1.0 / float(np.median(np.diff(log.time)))
    return {
        "tool": "bench data import",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "condition": condition.name,
        "object": condition.object,
        "angle": condition.angle,
        "lux": condition.lux,
        "source": source.describe(),
        "time_source": source.time_source,
        "fps": source.fps,
        "nominal_fps": source.nominal_fps,
        "forces": {
            "path": str(log.path.absolute()),
            "time_column": log.time_column,
            "force_column": log.force_column,
            "samples": len(log.time),
            "time_span_s": [float(log.time[0]), float(log.time[-1])],
            "median_rate_hz": float(f"{rate:.6g}"),
        },
        "offset": {
            "seconds": offset,
            "convention": "video time = force time + offset",
            "mode": "given" if estimate is None else "auto",
            "peak": None if estimate is None else estimate.peak,
        },
        "frames": {
            "in_source": len(source.times),
            "in_container": source.declared_frames,
            "written": len(keep),
            "dropped_before": int(keep[0]),
            "dropped_after": len(source.times) - int(keep[-1]) - 1,
            "first_source_frame": int(keep[0]) + 1,
            "numbering": "N.jpg is source frame first_source_frame + N - 1",
            "video_time_span_s": [float(source.times[keep[0]]), float(source.times[keep[-1]])],
        },
    }
