"""Read and check the dataset layout of DESIGN.md "Data".

One folder per condition, named `[object]_[degree]_[illumination]` (e.g. `papercup_10_75`,
`paper cup_0_50`); in it, images `N.jpg` (N an unpadded integer) and `test.txt` with one
line `N,force,dummy` per image (force in newtons; the third field is unused).

`scan_dataset` walks such a folder and collects every problem it finds (with the file and,
for label files, the line) instead of stopping at the first; `load_dataset` is the strict
entry point used before training, which refuses a dataset that still has problems.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from bench.paths import cache_root

OBJECTS = ("papercup", "sponge", "stapler", "tube")
LUX_BY_CODE = {50: 350, 70: 550, 75: 550, 100: 750}

LABEL_FILE = "test.txt"
FRAME_COLUMNS = ("condition", "object", "angle", "lux", "frame", "path", "force")

# Files that operating systems and file browsers drop into folders; never part of a dataset.
_STRAY_FILES = frozenset({"thumbs.db", "ehthumbs.db", ".ds_store", "desktop.ini"})
_CONDITION_RE = re.compile(r"^(?P<object>.+?)_(?P<angle>\d+)_(?P<code>\d+)$")
_IMAGE_RE = re.compile(r"^(?P<frame>\d+)\.jpe?g$", re.IGNORECASE)
_IMAGE_SUFFIXES = (".jpg", ".jpeg")
_JPEG_MAGIC = b"\xff\xd8\xff"
_MAX_ANGLE = 90
_PROBLEMS_IN_MESSAGE = 20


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
    kind: str = "error"  # "gap": an image without a label or a label without an image

    def __str__(self) -> str:
        where = self.path if self.line is None else f"{self.path}:{self.line}"
        return f"{where}: {self.message}"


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

    def content_hash(self) -> str:
        """sha256 over every label file and every usable image, bytes and relative path.

        The digest is memoised under `cache_root()/hashes`, keyed by the dataset folder and
        validated by each file's (path, size, mtime_ns), so a second call on an unchanged
        dataset only stats the files.
        """
        prefix = len(str(self.root)) + 1
        files = sorted(
            [*map(str, self.label_files), *self.frames["path"]], key=lambda p: p[prefix:]
        )
        stats = []
        for path in files:
            st = os.stat(path)
            stats.append((path[prefix:].replace(os.sep, "/"), st.st_size, st.st_mtime_ns))
        fingerprint = hashlib.sha256(json.dumps(stats).encode()).hexdigest()

        memo_dir = cache_root() / "hashes"
        memo_path = memo_dir / f"{hashlib.sha256(str(self.root).encode()).hexdigest()[:32]}.json"
        try:
            memo = json.loads(memo_path.read_text())
            if memo.get("fingerprint") == fingerprint:
                return str(memo["content_hash"])
        except (OSError, ValueError, KeyError):
            pass

        digest = hashlib.sha256()
        for (rel, size, _), path in zip(stats, files):
            digest.update(rel.encode() + b"\0" + size.to_bytes(8, "little"))
            with open(path, "rb") as fh:
                digest.update(fh.read())
        content_hash = digest.hexdigest()

        memo_dir.mkdir(parents=True, exist_ok=True)
        tmp = memo_path.with_name(f"{memo_path.name}.{os.getpid()}.tmp")
        tmp.write_text(
            json.dumps(
                {"root": str(self.root), "fingerprint": fingerprint, "content_hash": content_hash}
            )
        )
        os.replace(tmp, memo_path)
        return content_hash


def parse_condition_name(name: str) -> tuple[str, int, int]:
    """`"paper cup_10_75"` -> `("papercup", 10, 550)`: canonical object, degrees, lux.

    Object names are matched ignoring case, spaces, underscores and hyphens, so "paper cup",
    "Paper_Cup" and "papercup" are one object. Raises ValueError naming the folder.
    """
    match = _CONDITION_RE.match(name.strip())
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
    angle = int(match["angle"])
    if angle > _MAX_ANGLE:
        raise ValueError(f"folder {name!r}: angle {angle} is not in 0..{_MAX_ANGLE} degrees")
    code = int(match["code"])
    if code not in LUX_BY_CODE:
        known = ", ".join(f"{c} ({lux} lux)" for c, lux in LUX_BY_CODE.items())
        raise ValueError(f"folder {name!r}: unknown illumination code {code}; expected {known}")
    return key, angle, LUX_BY_CODE[code]


@dataclass
class _Labels:
    """The parsed content of one label file."""

    forces: dict[int, float] = field(default_factory=dict)  # frame -> force, valid lines only
    lines: dict[int, int] = field(default_factory=dict)  # frame -> 1-based line (first seen)
    rejected: set[int] = field(default_factory=set)  # numbered frames with a bad/duplicate line
    problems: list[Problem] = field(default_factory=list)


def parse_labels(text: str, path: str) -> _Labels:
    """Parse `N,force,dummy` lines; every bad line becomes a Problem at `path:line`.

    Tolerates a UTF-8 BOM, CRLF or CR line ends, spaces around fields and blank lines. A frame
    number that occurs twice is rejected on both lines (which force is right is unknown).
    """
    labels = _Labels()
    text = text.removeprefix("\ufeff")
    for line_no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        fields = [f.strip() for f in line.split(",")]

        def bad(message: str, _line_no: int = line_no) -> None:
            labels.problems.append(Problem(path, _line_no, message))

        if not (fields[0].isascii() and fields[0].isdigit()):
            bad(f"frame number {fields[0]!r} is not a non-negative integer: {line!r}")
            continue
        frame = int(fields[0])
        if frame in labels.lines:
            bad(f"frame {frame} is labelled twice (first on line {labels.lines[frame]})")
            labels.rejected.add(frame)
            labels.forces.pop(frame, None)
            continue
        labels.lines[frame] = line_no
        if len(fields) != 3:
            bad(f"expected 3 comma-separated fields N,force,dummy, got {len(fields)}: {line!r}")
            labels.rejected.add(frame)
            continue
        try:
            force = float(fields[1])
            float(fields[2])
        except ValueError:
            which = 1 if _is_number(fields[1]) else 0
            bad(f"{('force', 'dummy')[which]} {fields[1 + which]!r} is not a number: {line!r}")
            labels.rejected.add(frame)
            continue
        if not math.isfinite(force):
            bad(f"force {fields[1]!r} is not a finite number: {line!r}")
            labels.rejected.add(frame)
            continue
        labels.forces[frame] = force
    return labels


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _is_stray(name: str) -> bool:
    return name.startswith(".") or name.lower() in _STRAY_FILES


def _image_problem(path: str, decode: bool) -> str | None:
    """Why the image at `path` is unusable, or None. Cheap checks unless `decode`."""
    try:
        if decode:
            data = Path(path).read_bytes()
        else:
            with open(path, "rb") as fh:
                data = fh.read(len(_JPEG_MAGIC))
    except OSError as err:
        return f"image cannot be read: {err.strerror or err}"
    if not data:
        return "image is empty (0 bytes)"
    if not data.startswith(_JPEG_MAGIC):
        return f"image is not a JPEG (starts with {data[:4]!r})"
    if decode:
        import cv2

        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error:
            image = None
        if image is None:
            return f"image does not decode as a JPEG ({len(data)} bytes)"
    return None


def _check_images(paths: list[str], decode: bool) -> list[str | None]:
    """`_image_problem` for every path; decoding runs on a thread per core (cv2 drops the GIL)."""
    if not decode or len(paths) < 64:
        return [_image_problem(p, decode) for p in paths]
    workers = min(8, os.cpu_count() or 1)
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(_image_problem, paths, [decode] * len(paths), chunksize=256))


@dataclass
class _ConditionScan:
    condition: Condition
    frames: list[int]
    forces: list[float]
    paths: list[str]
    problems: list[Problem]
    label_file: Path | None


def _scan_condition(condition: Condition, decode: bool) -> _ConditionScan:
    folder = condition.path
    problems: list[Problem] = []
    images: dict[int, str] = {}
    duplicated: set[int] = set()
    label_candidates: list[str] = []
    with os.scandir(folder) as entries:
        names = sorted((e.name, e.is_dir()) for e in entries)
    for name, is_dir in names:
        if is_dir or _is_stray(name):
            continue
        if name.lower() == LABEL_FILE:
            label_candidates.append(name)
            continue
        match = _IMAGE_RE.match(name)
        if match is None:
            if name.lower().endswith(_IMAGE_SUFFIXES):
                problems.append(
                    Problem(str(folder / name), None, "image name is not N.jpg (N an integer)")
                )
            continue
        frame = int(match["frame"])
        if frame in images:
            first = Path(images[frame]).name
            problems.append(
                Problem(str(folder / name), None, f"frame {frame} has two images: {first}, {name}")
            )
            duplicated.add(frame)
            continue
        images[frame] = os.path.join(folder, name)

    image_frames = sorted(f for f in images if f not in duplicated)
    verdicts = _check_images([images[f] for f in image_frames], decode)
    good_images: list[int] = []
    for frame, verdict in zip(image_frames, verdicts):
        if verdict is None:
            good_images.append(frame)
        else:
            problems.append(Problem(images[frame], None, verdict))
    if not images and not duplicated:
        problems.append(Problem(str(folder), None, "folder holds no images N.jpg"))

    label_file: Path | None = None
    if not label_candidates:
        problems.append(
            Problem(str(folder / LABEL_FILE), None, "missing test.txt (lines N,force,dummy)")
        )
        return _ConditionScan(condition, [], [], [], problems, None)
    if len(label_candidates) > 1:
        problems.append(
            Problem(str(folder), None, f"several label files: {', '.join(label_candidates)}")
        )
    label_file = folder / label_candidates[0]
    label_path = str(label_file)
    try:
        text = label_file.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        problems.append(Problem(label_path, None, f"not UTF-8 text ({err.reason})"))
        return _ConditionScan(condition, [], [], [], problems, label_file)
    labels = parse_labels(text, label_path)
    problems.extend(labels.problems)

    for frame in image_frames:
        if frame not in labels.lines:
            problems.append(
                Problem(images[frame], None, f"image has no label in {LABEL_FILE}", kind="gap")
            )
    for frame, force_line in sorted(labels.lines.items(), key=lambda kv: kv[1]):
        if frame in labels.forces and frame not in images and frame not in duplicated:
            problems.append(
                Problem(
                    label_path, force_line, f"frame {frame} has a label but no image", kind="gap"
                )
            )

    frames = [f for f in good_images if f in labels.forces]
    return _ConditionScan(
        condition,
        frames,
        [labels.forces[f] for f in frames],
        [images[f] for f in frames],
        problems,
        label_file,
    )


def scan_dataset(root: Path | str, *, decode: bool = False) -> DatasetIndex:
    """Walk a dataset folder; collect its conditions, usable frames and every problem.

    Never raises for the dataset's content (that is what `problems` is for); raises
    FileNotFoundError / NotADirectoryError when `root` is not a folder. `decode=False` checks
    images cheaply (empty file, JPEG magic bytes); `decode=True` decodes every image.
    """
    root = Path(root).expanduser().absolute()
    if not root.exists():
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"dataset path {root} is not a folder")

    problems: list[Problem] = []
    conditions: list[Condition] = []
    with os.scandir(root) as entries:
        folders = sorted(e.name for e in entries if e.is_dir() and not _is_stray(e.name))
    for name in folders:
        try:
            obj, angle, lux = parse_condition_name(name)
        except ValueError as err:
            problems.append(Problem(str(root / name), None, str(err)))
            continue
        conditions.append(Condition(name, obj, angle, lux, root / name))
    conditions.sort(key=lambda c: (c.object, c.angle, c.lux, c.name))
    if not conditions:
        problems.append(
            Problem(str(root), None, "no condition folders [object]_[degree]_[illumination] found")
        )

    columns: dict[str, list] = {c: [] for c in FRAME_COLUMNS}
    label_files: list[Path] = []
    for condition in conditions:
        scan = _scan_condition(condition, decode)
        problems.extend(scan.problems)
        if scan.label_file is not None:
            label_files.append(scan.label_file)
        n = len(scan.frames)
        columns["condition"] += [condition.name] * n
        columns["object"] += [condition.object] * n
        columns["angle"] += [condition.angle] * n
        columns["lux"] += [condition.lux] * n
        columns["frame"] += scan.frames
        columns["path"] += scan.paths
        columns["force"] += scan.forces

    frames = pd.DataFrame(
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
    return DatasetIndex(root, conditions, frames, problems, label_files)


def load_dataset(
    root: Path | str, *, allow_gaps: bool = False, decode: bool = False
) -> DatasetIndex:
    """`scan_dataset`, then raise DatasetError if any problem remains.

    With `allow_gaps`, problems of kind "gap" (an image without a label, a label without an
    image) are accepted: the frames concerned are simply not in the index, and windows are
    never built across the missing frame numbers.
    """
    index = scan_dataset(root, decode=decode)
    blocking = [p for p in index.problems if not (allow_gaps and p.kind == "gap")]
    if blocking:
        raise DatasetError(blocking, index.root)
    return index


def check_summary(index: DatasetIndex) -> dict:
    """The JSON of `bench data check --json` (issue 2): conditions, frame counts, problems.

    `force_min` / `force_max` are null for a condition without usable frames.
    """
    frames = index.frames
    by_condition = frames.groupby("condition", sort=False)["force"].agg(["size", "min", "max"])
    conditions = []
    for c in index.conditions:
        if c.name in by_condition.index:
            row = by_condition.loc[c.name]
            n, fmin, fmax = int(row["size"]), float(row["min"]), float(row["max"])
        else:
            n, fmin, fmax = 0, None, None
        conditions.append(
            {
                "name": c.name,
                "object": c.object,
                "angle": c.angle,
                "lux": c.lux,
                "n_frames": n,
                "force_min": fmin,
                "force_max": fmax,
            }
        )
    return {
        "root": str(index.root),
        "n_conditions": len(index.conditions),
        "n_frames": len(frames),
        "conditions": conditions,
        "problems": [
            {"path": p.path, "line": p.line, "message": p.message} for p in index.problems
        ],
    }
