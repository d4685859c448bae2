"""What a dataset check reports: a `Problem` (located by file and line), a `DataWarning`,
and the `DatasetError` that carries every problem; with the bounds and text helpers the
label reader, the image checks and the folder scan share (docs/architecture.md "Data")."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

MAX_DIGITS = 9  # frame numbers, angles and codes: int64-safe, far from int()'s digit limit
MAX_FRAME = 10**MAX_DIGITS - 1
PROBLEMS_IN_MESSAGE = 20
SHOWN_CHARS = 80  # longer text from a file is cut in messages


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
        lines += [f"  {p}" for p in self.problems[:PROBLEMS_IN_MESSAGE]]
        if n > PROBLEMS_IN_MESSAGE:
            lines.append(f"  ... and {n - PROBLEMS_IN_MESSAGE} more")
        if self.problems and all(p.kind == "gap" for p in self.problems):
            lines.append(
                "(only gaps: frames without labels or labels without frames; "
                "accept them with --allow-gaps)"
            )
        super().__init__("\n".join(lines))


def describe_os_error(err: OSError) -> str:
    """`PermissionError: Permission denied`: the error's class and the system's words."""
    return f"{type(err).__name__}: {err.strerror or err}"


def clip(text: str) -> str:
    return text if len(text) <= SHOWN_CHARS else f"{text[:SHOWN_CHARS]}..."


def small_int(digits: str) -> int | None:
    """int(digits) for ASCII digits with at most MAX_DIGITS significant figures, else None."""
    significant = digits.lstrip("0")
    return int(significant or "0") if len(significant) <= MAX_DIGITS else None
