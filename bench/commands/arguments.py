"""Argument types and shared options of the `bench` commands: one check per kind of number,
and each option several commands take, declared once.

Each type is an `argparse` type: given to `add_argument(type=...)`, a value it refuses makes
argparse exit with status 2 and `argument --NAME: expected ..., got ...`, naming the option
and the value as typed. `add_profile` is the one `--profile` option. Nothing here imports
torch or the recipe's heavy modules.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def at_least(low: int) -> Callable[[str], int]:
    """The type of an integer >= `low`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(
                f"expected an integer >= {low}, got {text!r}"
            ) from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
        return value

    parse.__name__ = f"integer >= {low}"  # argparse's fallback wording for a bad value
    return parse


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


non_negative_int = at_least(0)


def positive_float(text: str) -> float:
    """A finite number > 0 (not nan, not inf)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


#: The fastest frame rate a source is paced at (high-speed cameras reach a few thousand).
MAX_FRAME_RATE = 10_000.0


def frame_rate(text: str) -> float:
    """Frames per second: a finite number in (0, MAX_FRAME_RATE]."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = math.nan
    if not (math.isfinite(value) and 0 < value <= MAX_FRAME_RATE):
        raise argparse.ArgumentTypeError(
            f"expected frames per second in (0, {MAX_FRAME_RATE:g}], got {text!r}"
        )
    return value


def positive_int_list(text: str) -> list[int]:
    """Comma-separated integers >= 1 (`1,32`)."""
    return [positive_int(part.strip()) for part in text.split(",") if part.strip()]


def name_list(text: str) -> list[str]:
    """Comma-separated names (`vgg19,resnet50`), blanks dropped."""
    return [part.strip() for part in text.split(",") if part.strip()]


__all__ = ["MAX_FRAME_RATE", "at_least", "frame_rate", "name_list", "non_negative_int", "positive_float", "positive_int",
           "positive_int_list"]  # fmt: skip


def add_profile(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    """`--profile {smoke,quick,paper}` (default quick), as every command spells it."""
    from bench.recipe.config import PROFILE_NAMES

    parser.add_argument("--profile", default="quick", choices=PROFILE_NAMES,
                        help=help or "the profile of the runs' scale (default quick)")  # fmt: skip
