"""Neighbouring rows compared with a confidence interval: a paired, two-level bootstrap.

The difference in test R2 between two rows of a table, upper minus lower, is the mean over
seeds of each seed's difference. Its spread has two sources, the seeds (training) and the
test windows (the finite test fold), so a replicate resamples both: seeds with replacement,
then, within each drawn seed, that seed's test windows with replacement. The two rows are
paired at both levels: a replicate draws one seed index and one set of windows and scores
both rows on them (the rows of a table share a seed's test windows, `align`), which is what
removes the windows' common difficulty from the difference.

The 95% interval is the percentile interval of the replicates (docs/architecture.md,
"The results page"); a pair is separated when it excludes 0. The resampling is written here
by hand (scipy's `bootstrap` resamples one level); the Generator's seed is fixed, so a page
is the same every time it is built.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

#: Replicates per comparison and the Generator seed.
REPLICATES, SEED = 2000, 20240
#: The columns that name a test window in predictions.csv.
WINDOW_KEY = ("condition", "frame")

#: Per-seed arrays: (y_true, y_pred of the upper row, y_pred of the lower row), one entry per
#: test window, in the same window order for both rows.
SeedArrays = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class Comparison:
    """Upper minus lower in test R2: the estimate, its 95% interval, what it rests on."""

    upper: str
    lower: str
    difference: float
    low: float
    high: float
    seeds: int
    windows: int  # test windows per seed (the smallest seed's count)
    replicates: int  # replicates with every R2 defined (a resample of equal targets has none)

    @property
    def separated(self) -> bool:
        """Whether the interval excludes 0."""
        return bool(self.low > 0 or self.high < 0)

    def text(self) -> str:
        return f"{self.difference:+.3f} [{self.low:+.3f}, {self.high:+.3f}]"


def r2_rows(y: np.ndarray, p: np.ndarray) -> np.ndarray:
    """R2 of each row of (m, n) arrays `y` (truth) and `p` (prediction); nan where the row's
    targets are all equal (no variance to explain)."""
    y, p = np.atleast_2d(y), np.atleast_2d(p)
    ss_res = ((y - p) ** 2).sum(axis=1)
    ss_tot = ((y - y.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)


def seed_difference(y: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> float:
    """One seed's R2 difference on all its test windows."""
    return float(r2_rows(y, upper)[0] - r2_rows(y, lower)[0])


def _window_draws(rng: np.random.Generator, count: int, windows: int) -> np.ndarray:
    """`count` resamples of `windows` test windows with replacement: (count, windows)."""
    return rng.integers(0, windows, size=(count, windows))


def two_level(
    seeds: list[SeedArrays],
    *,
    statistic: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    replicates: int = REPLICATES,
    seed: int = SEED,
) -> np.ndarray:
    """The bootstrap replicates of the mean over seeds of `statistic` (default: the R2
    difference, upper minus lower), paired: one seed draw and one window draw per slot,
    used for both rows. `statistic(y, upper, lower)` takes (m, n) arrays and returns (m,).
    Replicates with an undefined value (nan) are dropped."""
    statistic = statistic or (lambda y, u, lo: r2_rows(y, u) - r2_rows(y, lo))
    rng = np.random.default_rng(seed)
    k = len(seeds)
    drawn = rng.integers(0, k, size=(replicates, k))  # level 1: seeds
    total = np.zeros(replicates)
    for slot in range(k):
        for index, (y, upper, lower) in enumerate(seeds):
            mine = np.flatnonzero(drawn[:, slot] == index)
            if mine.size == 0:
                continue
            windows = _window_draws(rng, mine.size, len(y))  # level 2: one draw, both rows
            total[mine] += statistic(y[windows], upper[windows], lower[windows])
    values = total / k
    return values[np.isfinite(values)]


def paired_difference(
    upper: str,
    lower: str,
    seeds: list[SeedArrays],
    *,
    replicates: int = REPLICATES,
    seed: int = SEED,
) -> Comparison:
    """`Comparison` of two rows from their per-seed arrays (`align`)."""  # fmt: skip
    if not seeds:
        raise ValueError(f"{upper} against {lower}: no seed with test predictions of both rows")
    values = two_level(seeds, replicates=replicates, seed=seed)
    point = float(np.mean([seed_difference(*arrays) for arrays in seeds]))
    low, high = np.percentile(values, [2.5, 97.5]) if values.size else (np.nan, np.nan)
    return Comparison(upper, lower, point, float(low), float(high), len(seeds),
                      min(len(a[0]) for a in seeds), int(values.size))  # fmt: skip


def _columns(upper: pd.DataFrame, lower: pd.DataFrame) -> tuple[str, str]:
    """The truth and prediction columns to score: newtons where both rows have them (R2 is
    the same in newtons as in normalised force, and rows normalised on different training
    targets, Table 1 (f), agree only in newtons), else the normalised force."""
    newtons = ("y_true_newton", "y_pred_newton")
    if all(c in frame.columns for c in newtons for frame in (upper, lower)):
        return newtons
    return "y_true", "y_pred"


def align(upper: pd.DataFrame, lower: pd.DataFrame) -> SeedArrays:
    """One seed's predictions.csv of two rows as arrays over their common test windows
    (matched by condition and frame, in a fixed order). ValueError if they share none or
    disagree about a window's truth."""
    key = [c for c in WINDOW_KEY if c in upper.columns and c in lower.columns]
    if not key:
        raise ValueError(f"predictions.csv names no test window ({', '.join(WINDOW_KEY)})")
    truth, pred = _columns(upper, lower)
    both = (
        upper[[*key, truth, pred]]
        .merge(lower[[*key, truth, pred]], on=key, suffixes=("_u", "_l"))
        .sort_values(key)
    )
    if both.empty:
        raise ValueError("the two rows share no test window")
    if not np.allclose(both[f"{truth}_u"], both[f"{truth}_l"], rtol=1e-4, atol=1e-4):
        raise ValueError("the two rows disagree about a test window's true force")
    return (both[f"{truth}_u"].to_numpy(float), both[f"{pred}_u"].to_numpy(float),
            both[f"{pred}_l"].to_numpy(float))  # fmt: skip


def compare_rows(
    upper: str,
    lower: str,
    upper_seeds: Mapping[int, pd.DataFrame],
    lower_seeds: Mapping[int, pd.DataFrame],
    **options,
) -> Comparison:
    """`Comparison` of two rows from their predictions per seed (seed -> predictions.csv);
    only the seeds both rows have enter."""  # fmt: skip
    common = sorted(set(upper_seeds) & set(lower_seeds))
    arrays = [align(upper_seeds[s], lower_seeds[s]) for s in common]
    return paired_difference(upper, lower, arrays, **options)
