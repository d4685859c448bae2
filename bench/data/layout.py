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
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from bench.data.frame_warnings import frame_warnings
from bench.data.images import FrameInfo, check_images
from bench.data.labels import LABEL_FILE, Labels, read_labels
from bench.data.problems import (
    MAX_FRAME,
    DatasetError,
    DataWarning,
    Problem,
    clip,
    describe_os_error,
    small_int,
)
from bench.recipe.paths import cache_root

OBJECTS = ("papercup", "sponge", "stapler", "tube")
LUX_BY_CODE = {50: 350, 70: 550, 75: 550, 100: 750}

FRAME_COLUMNS = ("condition", "object", "angle", "lux", "frame", "path", "force")

# Files that operating systems and file browsers drop into folders; never part of a dataset.
_STRAY_FILES = frozenset({"thumbs.db", "ehthumbs.db", ".ds_store", "desktop.ini"})
_CONDITION_RE = re.compile(r"(?P<object>.+?)_(?P<angle>[0-9]+)_(?P<code>[0-9]+)")
_IMAGE_RE = re.compile(r"(?P<frame>[0-9]+)\.jpe?g", re.IGNORECASE)
_IMAGE_SUFFIXES = (".jpg", ".jpeg")
_MAX_ANGLE = 90


@dataclass(frozen=True)
class Condition:
    """One recording condition: an object pressed at one angle under one light."""

    name: str  # folder name as on disk, e.g. "paper cup_10_75"
    object: str  # canonical, one of OBJECTS
    angle: int  # degrees
    lux: int  # lux, mapped from the illumination code
    path: Path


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
    angle = small_int(match["angle"])
    if angle is None or angle > _MAX_ANGLE:
        raise ValueError(
            f"folder {name!r}: angle {clip(match['angle'])} is not in 0..{_MAX_ANGLE} degrees"
        )
    code = small_int(match["code"])
    if code not in LUX_BY_CODE:
        known = ", ".join(f"{c} ({lux} lux)" for c, lux in LUX_BY_CODE.items())
        raise ValueError(
            f"folder {name!r}: unknown illumination code {clip(match['code'])}; expected {known}"
        )
    return key, angle, LUX_BY_CODE[code]


def _is_stray(name: str) -> bool:
    return name.startswith(".") or name.lower() in _STRAY_FILES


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
    infos: list[FrameInfo] = field(default_factory=list)  # one per usable frame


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
        frame = small_int(match["frame"])
        if frame is None:
            message = f"frame number {clip(match['frame'])} is too large (at most {MAX_FRAME:,})"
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
) -> tuple[Labels | None, Path | None]:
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


def _gaps(listing: _Listing, image_frames: list[int], labels: Labels, label_path: str):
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
    infos = dict(zip(image_frames, check_images([listing.images[f] for f in image_frames], decode)))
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
    warnings = frame_warnings(root, scans) if decode else []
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
