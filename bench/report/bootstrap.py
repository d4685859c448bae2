"""Two rows of a table compared over what varies: the unit (a seed with its split) and the
recording conditions of a unit's test windows (docs/architecture.md, "The results page").

**Units.** Seed s trains every model on split s (`bench.recipe.prepare.prepare_data`), so a
unit is one seed with its split: independent of the other units, and paired within itself,
since every row of one seed tests on the same windows (`align`). A unit's difference is
R2(upper) - R2(lower) on all its test windows; the estimate is the mean over units.

**Two intervals, both 95%.**

- Student's t over units (`scipy.stats.ttest_rel` on the per-unit R2 of both rows): each
  unit's difference already carries its split's test fold and its seed's training, so the
  spread of the units is the spread of the whole design. None with one unit.
- A paired, two-level cluster bootstrap (`two_level`): a replicate draws the units with
  replacement, then within each drawn unit its recording conditions with replacement, every
  test window of a drawn condition together (windows of one condition share a light, an
  angle, an object and often frames, so they are not independent draws), and scores both
  rows on the same draws. The percentile interval of the replicates.

**P(A > B)** (Bouthillier et al., "Accounting for Variance in Machine Learning Benchmarks",
MLSys 2021): the probability that the upper row beats the lower on a random realisation of
seed and split, estimated as the fraction of units in which its R2 is higher, a tie counted
half. Its interval is the exact binomial (Clopper-Pearson) one for that count: units are
independent Bernoulli trials of it, and the exact interval keeps its 95% at any number of
units, where a percentile bootstrap over 3 units would call 3 of 3 certain ([1, 1]; the exact
interval is [0.29, 1]). A tie is counted a loss for the lower bound and a win for the upper.

**Separated** only where the more conservative of the two intervals excludes 0, i.e. both do.

The conditions within a unit are resampled by `scipy.stats.bootstrap` (paired over the
per-condition sums R2 is made of, `_condition_sums`); only the first level, which units a
replicate draws, is drawn here, in one call. The Generator's seed is fixed, so a page is the
same every time it is built.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

#: Replicates per comparison and the Generator seed.
REPLICATES, SEED = 2000, 20240
#: The confidence level of every interval.
LEVEL = 0.95
#: The columns that name a test window in predictions.csv; the first is its cluster.
WINDOW_KEY = ("condition", "frame")
#: A resample whose total sum of squares is below this share of its unit's has no variance
#: to explain (all its windows one value, up to rounding): its R2 is undefined.
FLAT = 1e-12

#: One unit's arrays, one entry per test window, in the same window order for both rows:
#: (y_true, y_pred of the upper row, y_pred of the lower row, condition code).
UnitArrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class Comparison:
    """Upper minus lower in test R2 over units: the estimate, its two 95% intervals, the
    probability of improvement and what they rest on."""

    upper: str
    lower: str
    difference: float  # mean over units of the per-unit R2 difference
    differences: tuple[float, ...]  # per unit, in unit (seed) order
    t_low: float  # Student-t interval over units (nan with one unit)
    t_high: float
    low: float  # percentile interval of the cluster bootstrap
    high: float
    p_better: float  # P(upper > lower): units won, ties half
    p_low: float  # its exact binomial interval
    p_high: float
    units: int  # seeds, each a unit
    splits: int  # distinct test folds among the units (= units when each seed has its split)
    windows: int  # test windows of the smallest unit
    conditions: int  # recording conditions of the smallest unit's test windows
    replicates: int  # replicates with every R2 defined (a flat resample has none)

    @property
    def t_separated(self) -> bool:
        return bool(self.t_low > 0 or self.t_high < 0)

    @property
    def bootstrap_separated(self) -> bool:
        return bool(self.low > 0 or self.high < 0)

    @property
    def separated(self) -> bool:
        """Whether both intervals exclude 0 (never with one unit: it has no t-interval)."""
        return self.t_separated and self.bootstrap_separated

    def text(self) -> str:
        """`+0.089, t [-0.011, +0.189], bootstrap [+0.020, +0.150], P(A>B) 1.00 [0.29, 1.00]`"""
        t = f"[{self.t_low:+.3f}, {self.t_high:+.3f}]" if self.units > 1 else "none (1 unit)"
        return (f"{self.difference:+.3f}, t {t}, bootstrap [{self.low:+.3f}, {self.high:+.3f}], "
                f"P(A>B) {self.p_better:.2f} [{self.p_low:.2f}, {self.p_high:.2f}]")  # fmt: skip


def r2_rows(y: np.ndarray, p: np.ndarray) -> np.ndarray:
    """R2 of each row of (m, n) arrays `y` (truth) and `p` (prediction); nan where the row's
    targets are all equal (no variance to explain)."""
    y, p = np.atleast_2d(y), np.atleast_2d(p)
    ss_res = ((y - p) ** 2).sum(axis=1)
    ss_tot = ((y - y.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)


def unit_r2(y: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> tuple[float, float]:
    """One unit's R2 of both rows on all its test windows."""
    return float(r2_rows(y, upper)[0]), float(r2_rows(y, lower)[0])


def _condition_sums(unit: UnitArrays) -> tuple[np.ndarray, ...]:
    """Per condition: windows, sum and sum of squares of the truth (centred on the unit's
    mean, against rounding) and the two rows' residual sums of squares. Any resample of
    whole conditions has its R2 difference in these sums (`_difference_of_sums`)."""
    y, upper, lower, condition = unit
    centred = y - y.mean()
    return (np.bincount(condition).astype(float), np.bincount(condition, centred),
            np.bincount(condition, centred * centred), np.bincount(condition, (y - upper) ** 2),
            np.bincount(condition, (y - lower) ** 2))  # fmt: skip


def _difference_of_sums(flat: float):
    """The statistic of the within-unit bootstrap: R2(upper) - R2(lower) of a resample of
    conditions, (RSS_lower - RSS_upper) / SS_total, from the drawn conditions' sums; nan
    where the draw has no variance (below `flat`)."""

    def statistic(count, total, squares, res_upper, res_lower, axis=-1):
        n, s = count.sum(axis), total.sum(axis)
        ss_tot = squares.sum(axis) - s * s / n
        with np.errstate(divide="ignore", invalid="ignore"):
            value = (res_lower.sum(axis) - res_upper.sum(axis)) / ss_tot
        return np.where(ss_tot > flat, value, np.nan)

    return statistic


def within_unit(unit: UnitArrays, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` replicates of one unit's R2 difference, its conditions resampled with
    replacement (every window of a drawn condition together), paired: both rows are scored
    on each draw. A unit of one condition has one possible draw."""
    sums = _condition_sums(unit)
    ss_unit = float(((unit[0] - unit[0].mean()) ** 2).sum())
    statistic = _difference_of_sums(FLAT * ss_unit)
    if sums[0].size < 2:  # scipy resamples two observations or more; one has one draw
        return np.full(count, statistic(*(s[None] for s in sums))[0])
    with warnings.catch_warnings():  # scipy's own interval is nan where a draw is flat (it
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)  # says so): unused here
        result = stats.bootstrap(sums, statistic, n_resamples=count, vectorized=True,
                                 paired=True, method="percentile", rng=rng)  # fmt: skip
    return np.asarray(result.bootstrap_distribution, dtype=float)


def two_level(
    units: list[UnitArrays], *, replicates: int = REPLICATES, seed: int = SEED
) -> np.ndarray:
    """The bootstrap replicates of the mean over units of the R2 difference: level 1 draws
    `len(units)` units with replacement per replicate, level 2 each drawn unit's conditions
    (`within_unit`, a fresh draw for every slot). Replicates with an undefined R2 (nan) are
    dropped."""
    rng = np.random.default_rng(seed)
    k = len(units)
    drawn = rng.integers(0, k, size=(replicates, k))  # level 1: units
    slots = np.empty(drawn.shape)
    for index, unit in enumerate(units):
        mine = drawn == index
        if mine.any():
            slots[mine] = within_unit(unit, int(mine.sum()), rng)  # level 2: conditions
    values = slots.mean(axis=1)
    return values[np.isfinite(values)]


def t_interval(upper: np.ndarray, lower: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    """The Student-t interval of the mean paired difference over units (`ttest_rel`); nan
    with fewer than two units. Equal differences in every unit give [d, d] (scipy warns of
    its precision there; the interval is still its limit)."""
    if len(upper) < 2:
        return np.nan, np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        found = stats.ttest_rel(upper, lower).confidence_interval(level)
    return float(found.low), float(found.high)


def probability_of_improvement(
    differences: np.ndarray, level: float = LEVEL
) -> tuple[float, float, float]:
    """(P(A>B), low, high): the fraction of units whose difference is positive, a tie (0)
    counted half, and its exact binomial interval (a tie a loss for `low`, a win for
    `high`)."""
    differences = np.asarray(differences, dtype=float)
    n = differences.size
    wins, ties = int((differences > 0).sum()), int((differences == 0).sum())
    low = stats.binomtest(wins, n).proportion_ci(level, method="exact").low
    high = stats.binomtest(wins + ties, n).proportion_ci(level, method="exact").high
    return (wins + ties / 2) / n, float(low), float(high)


def paired_difference(
    upper: str,
    lower: str,
    units: list[UnitArrays],
    *,
    splits: int | None = None,
    replicates: int = REPLICATES,
    seed: int = SEED,
) -> Comparison:
    """`Comparison` of two rows from their per-unit arrays (`align`), in unit order;
    `splits` the number of distinct test folds among them (default: one per unit)."""
    if not units:
        raise ValueError(f"{upper} against {lower}: no seed with test predictions of both rows")
    r2 = np.array([unit_r2(*unit[:3]) for unit in units])
    differences = r2[:, 0] - r2[:, 1]
    values = two_level(units, replicates=replicates, seed=seed)
    tail = 100 * (1 - LEVEL) / 2
    low, high = np.percentile(values, [tail, 100 - tail]) if values.size else (np.nan, np.nan)
    return Comparison(
        upper, lower, float(differences.mean()), tuple(float(d) for d in differences),
        *t_interval(r2[:, 0], r2[:, 1]), float(low), float(high),
        *probability_of_improvement(differences), len(units),
        len(units) if splits is None else splits,
        min(len(u[0]) for u in units), min(int(np.unique(u[3]).size) for u in units),
        int(values.size),
    )  # fmt: skip


def _columns(upper: pd.DataFrame, lower: pd.DataFrame) -> tuple[str, str]:
    """The truth and prediction columns to score: newtons where both rows have them (R2 is
    the same in newtons as in normalised force, and rows normalised on different training
    targets, Table 1 (f), agree only in newtons), else the normalised force."""
    newtons = ("y_true_newton", "y_pred_newton")
    if all(c in frame.columns for c in newtons for frame in (upper, lower)):
        return newtons
    return "y_true", "y_pred"


def align(upper: pd.DataFrame, lower: pd.DataFrame) -> UnitArrays:
    """One unit's predictions.csv of two rows as arrays over their common test windows
    (matched by condition and frame, in a fixed order), with each window's condition as an
    integer code. ValueError if a file lacks those columns, they share no window or
    disagree about a window's truth."""
    for frame in (upper, lower):
        missing = [c for c in WINDOW_KEY if c not in frame.columns]
        if missing:
            raise ValueError(f"predictions.csv has no column {', '.join(missing)}: its test "
                             "windows cannot be matched and grouped by condition")  # fmt: skip
    key = list(WINDOW_KEY)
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
    condition = np.unique(both["condition"].astype(str).to_numpy(), return_inverse=True)[1]
    return (both[f"{truth}_u"].to_numpy(float), both[f"{pred}_u"].to_numpy(float),
            both[f"{pred}_l"].to_numpy(float), condition.astype(np.int64))  # fmt: skip


def compare_rows(
    upper: str,
    lower: str,
    upper_seeds: Mapping[int, pd.DataFrame],
    lower_seeds: Mapping[int, pd.DataFrame],
    **options,
) -> Comparison:
    """`Comparison` of two rows from their predictions per seed (seed -> predictions.csv):
    each seed both rows have is a unit (its own split, shared by both rows)."""
    common = sorted(set(upper_seeds) & set(lower_seeds))
    units = [align(upper_seeds[s], lower_seeds[s]) for s in common]
    folds = {test_fold(upper_seeds[s]) for s in common}
    return paired_difference(upper, lower, units, splits=len(folds), **options)


def test_fold(predictions: pd.DataFrame) -> frozenset:
    """The test windows of one predictions.csv, (condition, frame) each: two seeds with the
    same set were tested on one split (runs made before seeds drew their own)."""
    key = predictions[list(WINDOW_KEY)].astype(str)
    return frozenset(zip(key["condition"], key["frame"]))
