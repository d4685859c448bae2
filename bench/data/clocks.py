"""The load cell's side of a recording: its CSV columns, its force log, and the offset that
ties its clock to the video's (`bench data import`, `bench.data.importer`).

**video time = force time + offset** (seconds). `estimate_offset` finds the offset by
cross-correlating the absolute change of the force between consecutive frames with the
video's motion energy. Everything refused raises `ImportRefused`, whose message names the
argument, file, line or column.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_MAX_OFFSET = 5.0  # seconds searched either side of zero by --offset auto
WEAK_PEAK = 0.5  # a normalised correlation peak below this is reported as weak
_MIN_OVERLAP = 0.5  # auto: a candidate offset must keep this share of the best overlap
_COARSE_STEPS_PER_FRAME = 4  # auto: coarse search step, in frame periods
_FINE_STEPS_PER_FRAME = 40  # auto: fine search step around the coarse peak
_CELLS_PER_CHUNK = 2_000_000  # auto: candidate offsets x frames evaluated at once


class ImportRefused(ValueError):
    """A recording that `bench data import` will not import as it is; the message says why."""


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
