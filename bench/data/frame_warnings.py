"""What `bench data check` warns about, in words: frames of an unusual size, non-square
or grayscale frames, and conditions whose frame sizes differ (each names its files)."""

from __future__ import annotations

import math
import os
from collections import Counter, defaultdict
from pathlib import Path

from bench.data.problems import DataWarning

FILES_NAMED = 5  # a warning names this many files, then gives a count


def _wxh(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"


def _aspect(size: tuple[int, int]) -> str:
    g = math.gcd(*size)
    return f"{size[0] // g}:{size[1] // g}"


def _names(names: list[str], *, base: bool = True) -> str:
    """'a.jpg, b.jpg' or, when many, the first FILES_NAMED and '... and N more'."""
    shown = [os.path.basename(p) if base else p for p in names[:FILES_NAMED]]
    more = f", ... and {len(names) - FILES_NAMED} more" if len(names) > FILES_NAMED else ""
    return ", ".join(shown) + more


def _frames_are(paths: list[str]) -> str:
    return f"{len(paths)} frame{' is' if len(paths) == 1 else 's are'}"


def frame_warnings(root: Path, scans: list) -> list[DataWarning]:
    """Frames of another size than the dataset's most common, non-square or grayscale
    frames (per condition), then conditions whose usual frame sizes differ (all are squashed
    to squares in the cache, docs/architecture.md "Data"). `scans`: the folder scan's
    conditions (`bench.data.layout`), each with its `condition`, frame `paths` and `infos`."""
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
