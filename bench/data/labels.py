"""The label file of a condition folder: `test.txt`, one `N,force,dummy` line per frame,
read whole with every bad line a `Problem` naming its line (docs/architecture.md "Data")."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from bench.data.problems import MAX_FRAME, Problem, clip, small_int

LABEL_FILE = "test.txt"
_LINE_BREAK = re.compile(r"\r\n|\r|\n")  # what editors count as lines; not str.splitlines


@dataclass
class Labels:
    """The parsed content of one label file."""

    forces: dict[int, float] = field(default_factory=dict)  # frame -> force, valid lines only
    lines: dict[int, int] = field(default_factory=dict)  # frame -> 1-based line (first seen)
    rejected: set[int] = field(default_factory=set)  # numbered frames with a bad/duplicate line
    problems: list[Problem] = field(default_factory=list)
    undecodable: bool = False  # the file is not UTF-8 text: no line was parsed


def read_labels(data: bytes, path: str) -> Labels:
    """`parse_labels` on the bytes of a label file; bytes that are not UTF-8 are one Problem.

    The problem names the byte offset and the line it falls on. Never raises.
    """
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        before = data[: err.start].decode("utf-8").removeprefix("\ufeff")
        hint = (
            " (it looks like UTF-16; save it as UTF-8)"
            if data[:2] in (b"\xff\xfe", b"\xfe\xff")
            else ""
        )
        message = f"not UTF-8 text ({err.reason} at byte {err.start}){hint}"
        line = len(_LINE_BREAK.split(before))
        return Labels(problems=[Problem(path, line, message=message)], undecodable=True)
    return parse_labels(text, path)


def parse_labels(text: str, path: str) -> Labels:
    """Parse `N,force,dummy` lines; every bad line becomes a Problem at `path:line`.

    Tolerates a UTF-8 BOM, CRLF or CR line ends, spaces around fields and blank lines. A frame
    number that occurs twice is rejected on both lines (which force is right is unknown).
    Lines end at CR, LF or CRLF only (as editors number them), and numbers are plain ASCII
    decimals. Never raises, for any text.
    """
    labels = Labels()
    for line_no, raw in enumerate(_LINE_BREAK.split(text.removeprefix("\ufeff")), start=1):
        line = raw.strip()
        if line:
            _parse_label_line(labels, line, line_no, path)
    return labels


def _parse_label_line(labels: Labels, line: str, line_no: int, path: str) -> None:
    fields = [f.strip() for f in line.split(",")]
    shown = clip(line)

    def bad(message: str) -> None:
        labels.problems.append(Problem(path, line_no, message=message))

    if not (fields[0].isascii() and fields[0].isdigit()):
        bad(f"frame number {clip(fields[0])!r} is not a non-negative integer: {shown!r}")
        return
    frame = small_int(fields[0])
    if frame is None:
        bad(f"frame number {clip(fields[0])} is too large (at most {MAX_FRAME:,}): {shown!r}")
        return
    if frame in labels.lines:
        bad(f"frame {frame} is labelled twice (first on line {labels.lines[frame]})")
        labels.rejected.add(frame)
        labels.forces.pop(frame, None)
        return
    labels.lines[frame] = line_no
    if len(fields) != 3:
        bad(f"expected 3 comma-separated fields N,force,dummy, got {len(fields)}: {shown!r}")
        labels.rejected.add(frame)
        return
    force, dummy = _number(fields[1]), _number(fields[2])
    if force is None or dummy is None:
        which = 0 if force is None else 1
        bad(f"{('force', 'dummy')[which]} {clip(fields[1 + which])!r} is not a number: {shown!r}")
        labels.rejected.add(frame)
        return
    if not math.isfinite(force):
        bad(f"force {clip(fields[1])!r} is not a finite number: {shown!r}")
        labels.rejected.add(frame)
        return
    labels.forces[frame] = force


def _number(text: str) -> float | None:
    """The float written in `text`, or None: plain ASCII only (no '1_000', no non-ASCII digits)."""
    if not text.isascii() or "_" in text:
        return None
    try:
        return float(text)
    except ValueError:
        return None
