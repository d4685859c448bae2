"""Read and check the dataset layout of docs/architecture.md "Data".

One folder per condition, named `[object]_[degree]_[illumination]` (e.g. `papercup_10_75`,
`paper cup_0_50`); in it, images `N.jpg` (N an unpadded integer) and `test.txt` with one
line `N,force,dummy` per image (force in newtons; the third field is unused).

`scan_dataset` walks such a folder and collects every problem it finds (with the file and,
for label files, the line) instead of stopping at the first; `load_dataset` is the strict
entry point used before training, which refuses a dataset that still has problems. A file or
folder that cannot be read is such a problem (kind "unreadable"), never a traceback. With
`decode=True` (what `bench data check` runs) every image is decoded, truncated JPEGs are
problems, and frames of an unusual size, non-square or grayscale frames are `warnings`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from bench.recipe.paths import cache_root

OBJECTS = ("papercup", "sponge", "stapler", "tube")
LUX_BY_CODE = {50: 350, 70: 550, 75: 550, 100: 750}

LABEL_FILE = "test.txt"
FRAME_COLUMNS = ("condition", "object", "angle", "lux", "frame", "path", "force")

# Files that operating systems and file browsers drop into folders; never part of a dataset.
_STRAY_FILES = frozenset({"thumbs.db", "ehthumbs.db", ".ds_store", "desktop.ini"})
_CONDITION_RE = re.compile(r"(?P<object>.+?)_(?P<angle>[0-9]+)_(?P<code>[0-9]+)")
_IMAGE_RE = re.compile(r"(?P<frame>[0-9]+)\.jpe?g", re.IGNORECASE)
_LINE_BREAK = re.compile(r"\r\n|\r|\n")  # what editors count as lines; not str.splitlines
_IMAGE_SUFFIXES = (".jpg", ".jpeg")
_JPEG_MAGIC = b"\xff\xd8\xff"
_JPEG_EOI = b"\xff\xd9"
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers: size
_NO_LENGTH_MARKERS = frozenset({0x00, 0x01, 0xD8, *range(0xD0, 0xD8)})
_MAX_ANGLE = 90
_MAX_DIGITS = 9  # frame numbers, angles and codes: int64-safe, far from int()'s digit limit
_MAX_FRAME = 10**_MAX_DIGITS - 1
_PROBLEMS_IN_MESSAGE = 20
_FILES_NAMED = 5  # a warning names this many files, then gives a count
_SHOWN_CHARS = 80  # longer text from a file is cut in messages


@dataclass(frozen=True)
class Condition:
    """One recording condition: an object pressed at one angle under one light."""

    name: str  # folder name as on disk, e.g. "paper cup_10_75"
    object: str  # canonical, one of OBJECTS
    angle: int  # degrees
    lux: int  # lux, mapped from the illumination code
    path: Path


@dataclass(frozen=True)
class Problem:
    """Something wrong with a dataset, located as precisely as possible."""

    path: str  # the file or folder concerned
    line: int | None  # 1-based line in a label file, else None
    message: str
    # "error"; "gap": an image without a label or a label without an image; "unreadable": the
    # file or folder cannot be read (the message names the OS error)
    kind: str = "error"

    def __str__(self) -> str:
        where = self.path if self.line is None else f"{self.path}:{self.line}"
        return f"{where}: {self.message}"


@dataclass(frozen=True)
class DataWarning:
    """Something unusual but usable: listed by `bench data check`, never blocks training."""

    kind: str  # "size", "non-square", "grayscale" or "condition-sizes"
    path: str  # the condition folder, or the dataset root for "condition-sizes"
    message: str  # names the files: all of them, or a count and the first few
    files: tuple[str, ...] = ()  # every frame file concerned

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


class DatasetError(ValueError):
    """A dataset that cannot be used as it is; `problems` lists every reason."""

    def __init__(self, problems: list[Problem], root: Path | str | None = None):
        self.problems = list(problems)
        self.root = root
        n = len(self.problems)
        where = f" in dataset {root}" if root is not None else ""
        lines = [f"{n} problem{'s' if n != 1 else ''}{where}:"]
        lines += [f"  {p}" for p in self.problems[:_PROBLEMS_IN_MESSAGE]]
        if n > _PROBLEMS_IN_MESSAGE:
            lines.append(f"  ... and {n - _PROBLEMS_IN_MESSAGE} more")
        if self.problems and all(p.kind == "gap" for p in self.problems):
            lines.append(
                "(only gaps: frames without labels or labels without frames; "
                "accept them with --allow-gaps)"
            )
        super().__init__("\n".join(lines))


@dataclass
class DatasetIndex:
    """What `scan_dataset` found: the conditions, every usable frame, and the problems."""

    root: Path
    conditions: list[Condition]  # sorted by (object, angle, lux, name)
    frames: pd.DataFrame  # one row per usable frame, columns FRAME_COLUMNS, time order
    problems: list[Problem]
    label_files: list[Path] = field(default_factory=list, repr=False)
    warnings: list[DataWarning] = field(default_factory=list)  # only with decode=True

    def content_hash(self) -> str:
        """sha256 over every label file and every usable image, bytes and relative path.

        The digest is memoised under `cache_root()/hashes`, keyed by the dataset folder and
        validated by each file's (path, size, mtime_ns, ctime_ns, inode), so a second call on
        an unchanged dataset only stats the files. Size and mtime alone are not enough: two
        same-size frames can swap contents and get their mtimes back (`touch -r`), but the
        write moves their ctime, which no user can set back (docs/architecture.md "Data").
        A file that cannot be read or stat'ed raises DatasetError naming it.
        """
        prefix = len(str(self.root)) + 1
        files = sorted(
            [*map(str, self.label_files), *self.frames["path"]], key=lambda p: p[prefix:]
        )
        try:
            return _content_hash(self.root, files, prefix)
        except OSError as err:
            path = str(err.filename or self.root)
            problem = Problem(
                path, None, message=f"cannot be read: {describe_os_error(err)}", kind="unreadable"
            )
            raise DatasetError([problem], self.root) from err


def _content_hash(root: Path, files: list[str], prefix: int) -> str:
    stats = []
    for path in files:
        st = os.stat(path)
        rel = path[prefix:].replace(os.sep, "/")
        stats.append((rel, st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino))
    fingerprint = hashlib.sha256(json.dumps(stats).encode()).hexdigest()
    memo_path = (
        cache_root() / "hashes" / f"{hashlib.sha256(str(root).encode()).hexdigest()[:32]}.json"
    )
    try:
        memo = json.loads(memo_path.read_text())
        if memo.get("fingerprint") == fingerprint:
            return str(memo["content_hash"])
    except (OSError, ValueError, KeyError, AttributeError):
        pass

    digest = hashlib.sha256()
    for (rel, size, *_), path in zip(stats, files):
        digest.update(rel.encode() + b"\0" + size.to_bytes(8, "little"))
        with open(path, "rb") as fh:
            digest.update(fh.read())
    content_hash = digest.hexdigest()
    memo = {"root": str(root), "fingerprint": fingerprint, "content_hash": content_hash}
    try:  # the memo only saves time: a cache folder that cannot be written is no error
        memo_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = memo_path.with_name(f"{memo_path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(memo))
        os.replace(tmp, memo_path)
    except OSError:
        pass
    return content_hash


def describe_os_error(err: OSError) -> str:
    """`PermissionError: Permission denied`: the error's class and the system's words."""
    return f"{type(err).__name__}: {err.strerror or err}"


def _clip(text: str) -> str:
    return text if len(text) <= _SHOWN_CHARS else f"{text[:_SHOWN_CHARS]}..."


def _small_int(digits: str) -> int | None:
    """int(digits) for ASCII digits with at most _MAX_DIGITS significant figures, else None."""
    significant = digits.lstrip("0")
    return int(significant or "0") if len(significant) <= _MAX_DIGITS else None


def parse_condition_name(name: str) -> tuple[str, int, int]:
    """`"paper cup_10_75"` -> `("papercup", 10, 550)`: canonical object, degrees, lux.

    Object names are matched ignoring case, spaces, underscores and hyphens, so "paper cup",
    "Paper_Cup" and "papercup" are one object; degree and code are ASCII digits. Raises
    ValueError naming the folder, for any text that is not such a name.
    """
    match = _CONDITION_RE.fullmatch(name.strip())
    if match is None:
        raise ValueError(
            f"folder {name!r} does not parse as [object]_[degree]_[illumination] "
            "(e.g. 'papercup_10_75')"
        )
    key = re.sub(r"[\s_\-]+", "", match["object"]).lower()
    if key not in OBJECTS:
        raise ValueError(
            f"folder {name!r}: unknown object {match['object']!r}; expected one of "
            f"{', '.join(OBJECTS)} (written with or without spaces, any case)"
        )
    angle = _small_int(match["angle"])
    if angle is None or angle > _MAX_ANGLE:
        raise ValueError(
            f"folder {name!r}: angle {_clip(match['angle'])} is not in 0..{_MAX_ANGLE} degrees"
        )
    code = _small_int(match["code"])
    if code not in LUX_BY_CODE:
        known = ", ".join(f"{c} ({lux} lux)" for c, lux in LUX_BY_CODE.items())
        raise ValueError(
            f"folder {name!r}: unknown illumination code {_clip(match['code'])}; expected {known}"
        )
    return key, angle, LUX_BY_CODE[code]


@dataclass
class _Labels:
    """The parsed content of one label file."""

    forces: dict[int, float] = field(default_factory=dict)  # frame -> force, valid lines only
    lines: dict[int, int] = field(default_factory=dict)  # frame -> 1-based line (first seen)
    rejected: set[int] = field(default_factory=set)  # numbered frames with a bad/duplicate line
    problems: list[Problem] = field(default_factory=list)
    undecodable: bool = False  # the file is not UTF-8 text: no line was parsed


def read_labels(data: bytes, path: str) -> _Labels:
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
        return _Labels(problems=[Problem(path, line, message=message)], undecodable=True)
    return parse_labels(text, path)


def parse_labels(text: str, path: str) -> _Labels:
    """Parse `N,force,dummy` lines; every bad line becomes a Problem at `path:line`.

    Tolerates a UTF-8 BOM, CRLF or CR line ends, spaces around fields and blank lines. A frame
    number that occurs twice is rejected on both lines (which force is right is unknown).
    Lines end at CR, LF or CRLF only (as editors number them), and numbers are plain ASCII
    decimals. Never raises, for any text.
    """
    labels = _Labels()
    for line_no, raw in enumerate(_LINE_BREAK.split(text.removeprefix("\ufeff")), start=1):
        line = raw.strip()
        if line:
            _parse_label_line(labels, line, line_no, path)
    return labels


def _parse_label_line(labels: _Labels, line: str, line_no: int, path: str) -> None:
    fields = [f.strip() for f in line.split(",")]
    shown = _clip(line)

    def bad(message: str) -> None:
        labels.problems.append(Problem(path, line_no, message=message))

    if not (fields[0].isascii() and fields[0].isdigit()):
        bad(f"frame number {_clip(fields[0])!r} is not a non-negative integer: {shown!r}")
        return
    frame = _small_int(fields[0])
    if frame is None:
        bad(f"frame number {_clip(fields[0])} is too large (at most {_MAX_FRAME:,}): {shown!r}")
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
        bad(f"{('force', 'dummy')[which]} {_clip(fields[1 + which])!r} is not a number: {shown!r}")
        labels.rejected.add(frame)
        return
    if not math.isfinite(force):
        bad(f"force {_clip(fields[1])!r} is not a finite number: {shown!r}")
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


def _is_stray(name: str) -> bool:
    return name.startswith(".") or name.lower() in _STRAY_FILES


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
class _FrameInfo:
    """The verdict on one image file; size and gray only for a decoded, usable image."""

    problem: str | None = None
    kind: str = "error"  # of the problem
    size: tuple[int, int] | None = None  # (width, height)
    gray: bool = False  # a single-channel JPEG, or three equal channels


def _inspect_frame(path: str, decode: bool) -> _FrameInfo:
    """What is wrong with the image at `path`, if anything. Cheap checks unless `decode`."""
    try:
        with open(path, "rb") as fh:
            data = fh.read() if decode else fh.read(len(_JPEG_MAGIC))
    except OSError as err:
        return _FrameInfo(f"image cannot be read: {describe_os_error(err)}", "unreadable")
    if not data:
        return _FrameInfo("image is empty (0 bytes)")
    if not data.startswith(_JPEG_MAGIC):
        return _FrameInfo(f"image is not a JPEG (starts with {data[:4]!r})")
    if not decode:
        return _FrameInfo()
    image, problem, header = decode_jpeg(data)
    if image is None:
        return _FrameInfo(problem)
    size = header.size or (image.shape[1], image.shape[0])
    return _FrameInfo(size=size, gray=header.channels == 1 or _equal_channels(image))


def _equal_channels(image: np.ndarray) -> bool:
    return bool(
        np.array_equal(image[..., 0], image[..., 1])
        and np.array_equal(image[..., 1], image[..., 2])
    )


def _check_images(paths: list[str], decode: bool) -> list[_FrameInfo]:
    """`_inspect_frame` for every path; decoding runs on a thread per core (cv2 drops the GIL)."""
    if not decode or len(paths) < 64:
        return [_inspect_frame(p, decode) for p in paths]
    workers = min(8, os.cpu_count() or 1)
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(_inspect_frame, paths, [decode] * len(paths), chunksize=256))


@dataclass
class _Listing:
    """The files of a condition folder, before any is opened."""

    images: dict[int, str] = field(default_factory=dict)  # frame -> path, first image seen
    duplicated: set[int] = field(default_factory=set)  # frames with two images
    label_names: list[str] = field(default_factory=list)  # test.txt in any case
    problems: list[Problem] = field(default_factory=list)


@dataclass
class _ConditionScan:
    condition: Condition
    frames: list[int] = field(default_factory=list)
    forces: list[float] = field(default_factory=list)
    paths: list[str] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    label_file: Path | None = None
    infos: list[_FrameInfo] = field(default_factory=list)  # one per usable frame


def _list_dir(folder: Path | str) -> list[tuple[str, bool]]:
    """Sorted (name, is a folder) of every entry; raises OSError when unreadable."""
    with os.scandir(folder) as entries:
        return sorted((e.name, e.is_dir()) for e in entries)


def _list_condition(folder: Path) -> _Listing:
    listing = _Listing()
    for name, is_dir in _list_dir(folder):
        if is_dir or _is_stray(name):
            continue
        if name.lower() == LABEL_FILE:
            listing.label_names.append(name)
            continue
        match = _IMAGE_RE.fullmatch(name)
        path = os.path.join(folder, name)
        if match is None:
            if name.lower().endswith(_IMAGE_SUFFIXES):
                listing.problems.append(
                    Problem(path, None, message="image name is not N.jpg (N an integer)")
                )
            continue
        frame = _small_int(match["frame"])
        if frame is None:
            message = f"frame number {_clip(match['frame'])} is too large (at most {_MAX_FRAME:,})"
            listing.problems.append(Problem(path, None, message=message))
        elif frame in listing.images:
            first = Path(listing.images[frame]).name
            message = f"frame {frame} has two images: {first}, {name}"
            listing.problems.append(Problem(path, None, message=message))
            listing.duplicated.add(frame)
        else:
            listing.images[frame] = path
    return listing


def _read_condition_labels(
    folder: Path, names: list[str], problems: list[Problem]
) -> tuple[_Labels | None, Path | None]:
    """The labels of a condition and the file read (None: nothing usable; see `problems`)."""
    if not names:
        problems.append(
            Problem(
                str(folder / LABEL_FILE), None, message="missing test.txt (lines N,force,dummy)"
            )
        )
        return None, None
    if len(names) > 1:
        problems.append(
            Problem(str(folder), None, message=f"several label files: {', '.join(names)}")
        )
    label_file = folder / names[0]
    try:
        with open(label_file, "rb") as fh:
            data = fh.read()
    except OSError as err:
        message = f"label file cannot be read: {describe_os_error(err)}"
        problems.append(Problem(str(label_file), None, message=message, kind="unreadable"))
        return None, None
    labels = read_labels(data, str(label_file))
    problems.extend(labels.problems)
    return (None if labels.undecodable else labels), label_file


def _gaps(listing: _Listing, image_frames: list[int], labels: _Labels, label_path: str):
    """Images without a label, then labels (in line order) without an image."""
    for frame in image_frames:
        if frame not in labels.lines:
            yield Problem(
                listing.images[frame],
                None,
                message=f"image has no label in {LABEL_FILE}",
                kind="gap",
            )
    for frame, line in sorted(labels.lines.items(), key=lambda kv: kv[1]):
        if (
            frame in labels.forces
            and frame not in listing.images
            and frame not in listing.duplicated
        ):
            yield Problem(
                label_path, line, message=f"frame {frame} has a label but no image", kind="gap"
            )


def _scan_condition(condition: Condition, decode: bool) -> _ConditionScan:
    folder = condition.path
    try:
        listing = _list_condition(folder)
    except OSError as err:
        message = f"folder cannot be read: {describe_os_error(err)}"
        return _ConditionScan(
            condition, problems=[Problem(str(folder), None, message=message, kind="unreadable")]
        )
    problems = listing.problems
    image_frames = sorted(f for f in listing.images if f not in listing.duplicated)
    infos = dict(
        zip(image_frames, _check_images([listing.images[f] for f in image_frames], decode))
    )
    for frame, info in infos.items():
        if info.problem is not None:
            problems.append(
                Problem(listing.images[frame], None, message=info.problem, kind=info.kind)
            )
    if not listing.images and not listing.duplicated:
        problems.append(Problem(str(folder), None, message="folder holds no images N.jpg"))

    labels, label_file = _read_condition_labels(folder, listing.label_names, problems)
    if labels is None:
        return _ConditionScan(condition, problems=problems, label_file=label_file)
    problems.extend(_gaps(listing, image_frames, labels, str(label_file)))
    frames = [f for f in image_frames if infos[f].problem is None and f in labels.forces]
    return _ConditionScan(
        condition,
        frames,
        [labels.forces[f] for f in frames],
        [listing.images[f] for f in frames],
        problems,
        label_file,
        [infos[f] for f in frames],
    )


def _find_conditions(root: Path, problems: list[Problem]) -> list[Condition]:
    """The condition folders of `root`, sorted; unparsable or unreadable ones are problems."""
    try:
        entries = _list_dir(root)
    except OSError as err:
        message = f"dataset folder cannot be read: {describe_os_error(err)}"
        problems.append(Problem(str(root), None, message=message, kind="unreadable"))
        return []
    conditions = []
    for name, is_dir in entries:
        if not is_dir or _is_stray(name):
            continue
        try:
            obj, angle, lux = parse_condition_name(name)
        except ValueError as err:
            problems.append(Problem(str(root / name), None, message=str(err)))
            continue
        conditions.append(Condition(name, obj, angle, lux, root / name))
    conditions.sort(key=lambda c: (c.object, c.angle, c.lux, c.name))
    if not conditions:
        problems.append(
            Problem(
                str(root),
                None,
                message="no condition folders [object]_[degree]_[illumination] found",
            )
        )
    return conditions


def _wxh(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"


def _aspect(size: tuple[int, int]) -> str:
    g = math.gcd(*size)
    return f"{size[0] // g}:{size[1] // g}"


def _names(names: list[str], *, base: bool = True) -> str:
    """'a.jpg, b.jpg' or, when many, the first _FILES_NAMED and '... and N more'."""
    shown = [os.path.basename(p) if base else p for p in names[:_FILES_NAMED]]
    more = f", ... and {len(names) - _FILES_NAMED} more" if len(names) > _FILES_NAMED else ""
    return ", ".join(shown) + more


def _frames_are(paths: list[str]) -> str:
    return f"{len(paths)} frame{' is' if len(paths) == 1 else 's are'}"


def _frame_warnings(root: Path, scans: list[_ConditionScan]) -> list[DataWarning]:
    """Frames of another size than the dataset's most common, non-square or grayscale
    frames (per condition), then conditions whose usual frame sizes differ (all are squashed
    to squares in the cache, docs/architecture.md "Data")."""
    counts = Counter(info.size for scan in scans for info in scan.infos if info.size)
    if not counts:
        return []
    usual = max(counts, key=lambda s: (counts[s], s))  # ties: the larger size
    warnings, condition_size = [], {}
    for scan in scans:
        by_size, gray = defaultdict(list), []
        for path, info in zip(scan.paths, scan.infos):
            if info.size:
                by_size[info.size].append(path)
            if info.gray:
                gray.append(path)
        folder = str(scan.condition.path)
        if by_size:
            condition_size[scan.condition.name] = max(by_size, key=lambda s: (len(by_size[s]), s))
        for size, paths in sorted(by_size.items()):
            found = f"{_frames_are(paths)} {_wxh(size)} pixels (width x height)"
            if size != usual:
                message = f"{found}, not the dataset's usual {_wxh(usual)}: {_names(paths)}"
                warnings.append(DataWarning("size", folder, message=message, files=tuple(paths)))
            if size[0] != size[1]:
                message = f"{found}, not square (squashed to square in the cache): {_names(paths)}"
                warnings.append(
                    DataWarning("non-square", folder, message=message, files=tuple(paths))
                )
        if gray:
            message = (
                f"{_frames_are(gray)} grayscale (a single-channel JPEG or three equal "
                f"channels): {_names(gray)}"
            )
            warnings.append(DataWarning("grayscale", folder, message=message, files=tuple(gray)))
    if len(set(condition_size.values())) > 1:
        warnings.append(_condition_size_warning(root, condition_size))
    return warnings


def _condition_size_warning(root: Path, condition_size: dict) -> DataWarning:
    by_size = defaultdict(list)
    for name, size in condition_size.items():
        by_size[size].append(name)
    groups = [
        f"{_wxh(size)} ({_aspect(size)}) in {len(names)} condition{'s' * (len(names) != 1)}: "
        f"{_names(names, base=False)}"
        for size, names in sorted(by_size.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    ]
    message = (
        "conditions differ in frame size (width x height, aspect): "
        + "; ".join(groups)
        + "; the cache squashes every frame to a square"
    )
    return DataWarning("condition-sizes", str(root), message=message)


def _frames_table(scans: list[_ConditionScan]) -> pd.DataFrame:
    columns: dict[str, list] = {c: [] for c in FRAME_COLUMNS}
    for scan in scans:
        condition, n = scan.condition, len(scan.frames)
        columns["condition"] += [condition.name] * n
        columns["object"] += [condition.object] * n
        columns["angle"] += [condition.angle] * n
        columns["lux"] += [condition.lux] * n
        columns["frame"] += scan.frames
        columns["path"] += scan.paths
        columns["force"] += scan.forces
    return pd.DataFrame(
        {
            "condition": pd.Series(columns["condition"], dtype=str),
            "object": pd.Series(columns["object"], dtype=str),
            "angle": np.asarray(columns["angle"], dtype=np.int64),
            "lux": np.asarray(columns["lux"], dtype=np.int64),
            "frame": np.asarray(columns["frame"], dtype=np.int64),
            "path": pd.Series(columns["path"], dtype=str),
            "force": np.asarray(columns["force"], dtype=np.float64),
        }
    )


def scan_dataset(root: Path | str, *, decode: bool = False) -> DatasetIndex:
    """Walk a dataset folder; collect its conditions, usable frames and every problem.

    Never raises for the dataset's content (that is what `problems` is for, unreadable files
    and folders included); raises FileNotFoundError / NotADirectoryError when `root` is not a
    folder. `decode=False` checks images cheaply (empty file, JPEG magic bytes);
    `decode=True` decodes every image, refuses truncated ones and fills `warnings`.
    """
    root = Path(root).expanduser().absolute()
    if not root.exists():
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"dataset path {root} is not a folder")

    problems: list[Problem] = []
    conditions = _find_conditions(root, problems)
    scans = [_scan_condition(condition, decode) for condition in conditions]
    for scan in scans:
        problems.extend(scan.problems)
    label_files = [scan.label_file for scan in scans if scan.label_file is not None]
    warnings = _frame_warnings(root, scans) if decode else []
    return DatasetIndex(root, conditions, _frames_table(scans), problems, label_files, warnings)


def load_dataset(
    root: Path | str, *, allow_gaps: bool = False, decode: bool = False
) -> DatasetIndex:
    """`scan_dataset`, then raise DatasetError if any problem remains.

    With `allow_gaps`, problems of kind "gap" (an image without a label, a label without an
    image) are accepted: the frames concerned are simply not in the index, and windows are
    never built across the missing frame numbers. Unreadable files are never accepted.
    """
    index = scan_dataset(root, decode=decode)
    blocking = [p for p in index.problems if not (allow_gaps and p.kind == "gap")]
    if blocking:
        raise DatasetError(blocking, index.root)
    return index
