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
absolute difference of consecutive grayscale frames); see `estimate_offset`.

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

import argparse
import csv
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

from bench.data.layout import LABEL_FILE, OBJECTS, parse_condition_name
from bench.data.synth.spec import CODE_BY_LUX

IMPORT_FILE = "import.json"
JPEG_QUALITY = 95
TIMESTAMP_COLUMNS = ("frame", "time")  # the --timestamps CSV: file name, seconds
DEFAULT_MAX_OFFSET = 5.0  # seconds searched either side of zero by --offset auto
WEAK_PEAK = 0.5  # a normalised correlation peak below this is reported as weak
_ENERGY_SIZE = 160  # motion energy is computed on frames shrunk to this many pixels, at most
_MIN_OVERLAP = 0.5  # auto: a candidate offset must keep this share of the best overlap
_COARSE_STEPS_PER_FRAME = 4  # auto: coarse search step, in frame periods
_FINE_STEPS_PER_FRAME = 40  # auto: fine search step around the coarse peak
_CELLS_PER_CHUNK = 2_000_000  # auto: candidate offsets x frames evaluated at once


class ImportRefused(ValueError):
    """A recording that `bench data import` will not import as it is; the message says why."""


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


# --- CSV files: the force log and the timestamps ------------------------------------------


@dataclass
class CsvColumns:
    """Chosen columns of a CSV file with a header, one entry per data row."""

    path: Path
    values: dict[str, list[str]]  # column name -> the row's text, stripped
    lines: list[int]  # 1-based line of each row, the header being line 1


def read_csv_columns(path: Path, flag: str, columns: tuple[str, ...]) -> CsvColumns:
    """Read `columns` of the CSV at `path` (`flag` names it in messages), keeping line numbers.

    Blank lines are skipped; a row with fewer fields than the header, a missing column and an
    empty file are refused, naming the file and the line.
    """
    where = f"{flag} {path}"
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = [name.strip() for name in next(reader, [])]
            if not any(header):
                raise ImportRefused(f"{where}: empty file (expected a header line)")
            index = _column_index(header, columns, where)
            table = CsvColumns(path, {c: [] for c in columns}, [])
            for row in reader:
                if not any(f.strip() for f in row):
                    continue
                if len(row) < len(header):
                    raise ImportRefused(
                        f"{where}: line {reader.line_num}: {len(row)} field"
                        f"{'s' * (len(row) != 1)}, the header has {len(header)}"
                    )
                table.lines.append(reader.line_num)
                for name, i in index.items():
                    table.values[name].append(row[i].strip())
    except FileNotFoundError:
        raise ImportRefused(f"{where}: file does not exist") from None
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ImportRefused(f"{where}: cannot be read as a UTF-8 CSV file: {err}") from None
    return table


def _column_index(header: list[str], columns: tuple[str, ...], where: str) -> dict[str, int]:
    missing = [c for c in columns if c not in header]
    if missing:
        found = ", ".join(repr(h) for h in header)
        hint = ""
        if len(header) == 1 and any(sep in header[0] for sep in ";\t"):
            hint = " (the header has one field: the file seems not to be comma-separated)"
        raise ImportRefused(
            f"{where}: no column {', '.join(map(repr, missing))}; the columns found are "
            f"{found}{hint}"
        )
    return {c: header.index(c) for c in columns}


def numeric_column(table: CsvColumns, column: str, flag: str) -> np.ndarray:
    """The column as float64; a value that is not a finite number is refused by line."""
    values = np.empty(len(table.lines))
    for i, (text, line) in enumerate(zip(table.values[column], table.lines)):
        try:
            value = float(text)
        except ValueError:
            value = None
        if value is None or not math.isfinite(value):
            what = "not a number" if value is None else "not a finite number"
            raise ImportRefused(
                f"{flag} {table.path}: line {line}, column {column!r}: {text!r} is {what}"
            )
        values[i] = value
    return values


def check_increasing(times: np.ndarray, lines: list[int], where: str, column: str) -> None:
    """Refuse a time column that does not strictly increase, naming the first such line."""
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ImportRefused(
            f"{where}: line {lines[i]}, column {column!r}: time {float(times[i])!r} is not after "
            f"{float(times[i - 1])!r} on line {lines[i - 1]} (times must increase strictly)"
        )


@dataclass(frozen=True)
class ForceLog:
    """The load cell's record: strictly increasing times (its own clock, s) and forces (N)."""

    path: Path
    time: np.ndarray
    force: np.ndarray
    time_column: str
    force_column: str


def read_force_log(path: Path, time_column: str = "t", force_column: str = "fz") -> ForceLog:
    """Read the force log CSV: a header, then one row per sample, time in s, force in N."""
    table = read_csv_columns(path, "--forces", (time_column, force_column))
    time = numeric_column(table, time_column, "--forces")
    force = numeric_column(table, force_column, "--forces")
    if len(time) < 2:
        raise ImportRefused(f"--forces {path}: {len(time)} samples; need at least 2")
    check_increasing(time, table.lines, f"--forces {path}", time_column)
    return ForceLog(path, time, force, time_column, force_column)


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


# --- the offset between the clocks ---------------------------------------------------------


@dataclass(frozen=True)
class OffsetEstimate:
    """`--offset auto`'s answer: video time = force time + seconds."""

    seconds: float
    peak: float  # normalised (Pearson) correlation at the estimate, in [-1, 1]
    intervals: int  # frame intervals that the correlation at the estimate covers


def _box_average(log: ForceLog, centres: np.ndarray, half: float) -> np.ndarray:
    """Mean force over [c - half, c + half] (force clock) for every centre; NaN off the log.

    The mean is a difference of the log's cumulative integral, so a 1 kHz log is averaged
    over a frame period rather than sampled: load-cell noise is not aliased into the frames.
    """
    steps = 0.5 * (log.force[1:] + log.force[:-1]) * np.diff(log.time)
    integral = np.concatenate([[0.0], np.cumsum(steps)])
    upper = np.interp(centres + half, log.time, integral)
    lower = np.interp(centres - half, log.time, integral)
    inside = (centres - half >= log.time[0]) & (centres + half <= log.time[-1])
    return np.where(inside, (upper - lower) / (2 * half), np.nan)


def _correlations(
    log: ForceLog, times: np.ndarray, energy: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(Pearson correlation, intervals used) of |force change| and motion energy per offset."""
    half = 0.5 * float(np.median(np.diff(times)))
    chunk = max(1, _CELLS_PER_CHUNK // len(times))
    corr, count = np.full(len(offsets), np.nan), np.zeros(len(offsets), dtype=np.int64)
    for start in range(0, len(offsets), chunk):
        d = offsets[start : start + chunk, None]
        change = np.abs(np.diff(_box_average(log, times[None, :] - d, half), axis=1))
        valid = np.isfinite(change) & np.isfinite(energy)[None, :]
        n = valid.sum(axis=1)
        a = np.where(valid, change, 0.0)
        e = np.where(valid, energy[None, :], 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            ma, me = a.sum(1) / n, e.sum(1) / n
            da, de = np.where(valid, a - ma[:, None], 0), np.where(valid, e - me[:, None], 0)
            r = (da * de).sum(1) / np.sqrt((da * da).sum(1) * (de * de).sum(1))
        corr[start : start + chunk], count[start : start + chunk] = r, n
    return corr, count


def estimate_offset(
    log: ForceLog, times: np.ndarray, energy: np.ndarray, max_offset: float = DEFAULT_MAX_OFFSET
) -> OffsetEstimate:
    """The offset in [-max_offset, max_offset] that best lines the force log up with the video.

    For each candidate offset d the force log is averaged over each frame's period around
    the frame's time minus d, and the absolute change between consecutive frames is
    correlated (Pearson) with the motion energy of those frames: a press moves the picture
    when the force changes. Candidates whose overlap with the log covers less than half the
    best overlap are skipped (a short overlap correlates by chance). A coarse search in
    quarter frame periods is refined in 1/40 frame periods around its peak. Why not the force
    itself: the picture changes with the force's change, not with its level.
    """
    if len(times) < 3:
        raise ImportRefused(f"--offset auto: {len(times)} frames; need at least 3 to correlate")
    period = float(np.median(np.diff(times)))
    coarse = np.arange(-max_offset, max_offset + 1e-12, period / _COARSE_STEPS_PER_FRAME)
    corr, count = _correlations(log, times, energy, coarse)
    best = _best(corr, count)
    if best is None:
        raise ImportRefused(
            "--offset auto: no candidate offset gives a correlation (the force log does not "
            f"overlap the video within +-{max_offset:g} s, or force or picture never change); "
            "give --offset in seconds"
        )
    step = period / _COARSE_STEPS_PER_FRAME
    fine = coarse[best] + np.arange(-step, step + 1e-12, period / _FINE_STEPS_PER_FRAME)
    fine = fine[np.abs(fine) <= max_offset]
    fine_corr, fine_count = _correlations(log, times, energy, fine)
    fine_best = _best(fine_corr, fine_count, minimum=int(count[best] * _MIN_OVERLAP))
    if fine_best is None:
        return OffsetEstimate(round(float(coarse[best]), 6), float(corr[best]), int(count[best]))
    return OffsetEstimate(
        round(float(fine[fine_best]), 6), float(fine_corr[fine_best]), int(fine_count[fine_best])
    )


def _best(corr: np.ndarray, count: np.ndarray, minimum: int | None = None) -> int | None:
    """Index of the highest correlation among candidates with enough overlap, else None."""
    if minimum is None:
        minimum = int(np.ceil(count.max(initial=0) * _MIN_OVERLAP))
    usable = np.isfinite(corr) & (count >= max(minimum, 2))
    if not usable.any():
        return None
    return int(np.argmax(np.where(usable, corr, -np.inf)))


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


# --- the command ----------------------------------------------------------------------------


_FRAME, _TIME = TIMESTAMP_COLUMNS
HELP = "import one recording (video or frames + load-cell CSV) as a condition folder"
DESCRIPTION = f"""\
Import one recording of your own rig as one condition folder of the dataset layout:
DATASET/<object>_<angle>_<code>/ holding 1.jpg, 2.jpg, ... (JPEG quality {JPEG_QUALITY}),
test.txt (lines N,force,0) and {IMPORT_FILE} (sources, offset, time source, frame counts).

Frames: --video (decoded with OpenCV; frame i at the container's time, CAP_PROP_POS_MSEC,
or at i/F s with --fps F), or --frames FOLDER with --timestamps T.csv, a CSV with a header
and the columns '{_FRAME}' (an image file name in FOLDER) and '{_TIME}' (its time in seconds),
one row per frame in frame order.

Forces: a CSV with a header, at the load cell's own rate and on its own clock.

The clocks are tied by the offset:  VIDEO TIME = FORCE TIME + OFFSET  (seconds). Each
frame's force is the log linearly interpolated at the frame's time minus the offset.

Refusals (exit 2, nothing written) name the argument, file, line or column. Check the
result with `bench data check DATASET`."""


def add_import_parser(commands: argparse._SubParsersAction) -> None:
    """Register `bench data import` on the `bench data` subcommands."""
    parser = commands.add_parser(
        "import",
        help=HELP,
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    frames = parser.add_argument_group("frames (one of --video, or --frames with --timestamps)")
    source = frames.add_mutually_exclusive_group(required=True)
    source.add_argument("--video", type=Path, metavar="X.mp4", help="video file to decode")
    source.add_argument("--frames", type=Path, metavar="FOLDER", help="folder of image files")
    frames.add_argument(
        "--timestamps",
        type=Path,
        metavar="T.csv",
        help=f"with --frames: CSV with columns {','.join(TIMESTAMP_COLUMNS)} (file name, seconds)",
    )
    frames.add_argument(
        "--fps",
        metavar="F",
        help="with --video: time frame i (0-based) at i/F s instead of the container's times",
    )
    frames.add_argument(
        "--allow-short",
        action="store_true",
        help="with --video: import a video that decodes fewer frames than its container "
        "declares (a truncated file), with a warning; without it such a video is refused",
    )
    forces = parser.add_argument_group("forces")
    forces.add_argument("--forces", type=Path, required=True, metavar="F.csv", help="force log CSV")
    forces.add_argument(
        "--time-column", default="t", metavar="COLUMN", help="time column, seconds (default: t)"
    )
    forces.add_argument(
        "--force-column", default="fz", metavar="COLUMN", help="force column, N (default: fz)"
    )
    _add_alignment_arguments(parser)
    _add_condition_arguments(parser)
    parser.set_defaults(func=run_import)


def _add_alignment_arguments(parser: argparse.ArgumentParser) -> None:
    align = parser.add_argument_group("alignment")
    align.add_argument(
        "--offset",
        default="0",
        metavar="SECONDS|auto",
        help="video time = force time + SECONDS (default 0; negative: --offset=-0.4), or "
        "'auto': estimated by correlating |force change| with the video's motion energy",
    )
    align.add_argument(
        "--max-offset",
        metavar="SECONDS",
        help=f"with --offset auto: search -S..+S seconds (default {DEFAULT_MAX_OFFSET:g})",
    )
    align.add_argument(
        "--trim",
        action="store_true",
        help="drop the frames outside the force log's time span (the kept frames are "
        "renumbered 1..N consecutively); without it such frames are refused",
    )


def _add_condition_arguments(parser: argparse.ArgumentParser) -> None:
    condition = parser.add_argument_group("condition")
    condition.add_argument(
        "--object", required=True, help=f"one of {', '.join(OBJECTS)} (any case, spaces allowed)"
    )
    condition.add_argument("--angle", required=True, metavar="DEG", help="whole degrees, 0..90")
    condition.add_argument(
        "--lux",
        required=True,
        metavar="LUX",
        help=", ".join(f"{lux} (code {code})" for lux, code in CODE_BY_LUX.items()),
    )
    condition.add_argument(
        "--out", type=Path, required=True, metavar="DATASET", help="dataset folder (created)"
    )


@dataclass(frozen=True)
class _Plan:
    """The checked arguments of one import."""

    condition: ConditionArgs
    target: Path
    offset: float | None  # None: auto
    max_offset: float
    fps: float | None


def _plan(args: argparse.Namespace) -> _Plan:
    """Every check of the arguments alone, before any file is read."""
    if args.frames is not None and args.timestamps is None:
        raise ImportRefused("--frames needs --timestamps T.csv (the time of each frame)")
    if args.video is not None and args.timestamps is not None:
        raise ImportRefused("--timestamps goes with --frames; a --video has its own frame times")
    if args.frames is not None and args.fps is not None:
        raise ImportRefused("--fps goes with --video; --frames takes its times from --timestamps")
    if args.frames is not None and getattr(args, "allow_short", False):
        raise ImportRefused("--allow-short goes with --video; --frames lists its own frames")
    condition = resolve_condition(args.object, args.angle, args.lux)
    auto = args.offset.strip().lower() == "auto"
    if args.max_offset is not None and not auto:
        raise ImportRefused("--max-offset goes with --offset auto")
    offset = None if auto else parse_seconds(args.offset, "--offset")
    max_offset = (
        DEFAULT_MAX_OFFSET
        if args.max_offset is None
        else parse_seconds(args.max_offset, "--max-offset", positive=True)
    )
    fps = None if args.fps is None else parse_seconds(args.fps, "--fps", positive=True)
    target = check_output(args.out, condition.name)
    return _Plan(condition, target, offset, max_offset, fps)


def import_recording(args: argparse.Namespace) -> Path:
    """Check, align and write one recording; return the condition folder written."""
    plan = _plan(args)
    log = read_force_log(args.forces, args.time_column, args.force_column)
    if args.video is not None:
        source = probe_video(args.video, plan.fps, allow_short=getattr(args, "allow_short", False))
    else:
        source = probe_frames(args.frames, args.timestamps)
    estimate = None
    offset = plan.offset
    if offset is None:
        estimate = estimate_offset(log, source.times, source.energy, plan.max_offset)
        offset = estimate.seconds
        _report_estimate(estimate, plan.max_offset, 1.0 / float(np.median(np.diff(source.times))))
    keep = frames_in_span(source, log, offset, args.trim)
    forces = np.interp(source.times[keep] - offset, log.time, log.force)
    record = import_record(plan.condition, source, log, offset, estimate, keep)
    check_output(args.out, plan.condition.name)  # again: it may have appeared meanwhile
    write_condition(plan.target, source, keep, forces, record)
    dropped = len(source.times) - len(keep)
    print(
        f"wrote {len(keep):,} frames to {plan.target} (offset {offset:+.4f} s, "
        f"times from {source.time_source}"
        + (f"; dropped {dropped} frames outside the force log, renumbered 1..N" if dropped else "")
        + f"); force {forces.min():.4g} .. {forces.max():.4g} N"
    )
    return plan.target


def _report_estimate(estimate: OffsetEstimate, max_offset: float, fps: float) -> None:
    print(
        f"offset auto: {estimate.seconds:+.4f} s (video time = force time + offset; "
        f"normalised correlation peak {estimate.peak:.3f} over {estimate.intervals} frame "
        f"intervals; searched -{max_offset:g}..+{max_offset:g} s; frame period "
        f"{1000 / fps:.2f} ms)"
    )
    if estimate.peak < WEAK_PEAK:
        print(
            f"offset auto: warning: the peak is weak (< {WEAK_PEAK}); check the estimate, or "
            "give --offset in seconds",
            file=sys.stderr,
        )
    if abs(estimate.seconds) > max_offset - 0.5 / fps:
        print(
            "offset auto: warning: the peak is at the edge of the search range; the offset "
            "may lie beyond it: widen --max-offset",
            file=sys.stderr,
        )


def run_import(args: argparse.Namespace) -> int:
    """Exit 0 when written, 2 when refused (nothing written), 1 when writing failed."""
    try:
        import_recording(args)
    except ImportRefused as err:
        print(f"bench data import: refused: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"bench data import: writing failed, nothing kept: {err}", file=sys.stderr)
        return 1
    return 0
