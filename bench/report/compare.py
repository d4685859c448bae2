"""The comparisons a section states: neighbouring rows (and each row against the top one)
with the intervals of `bench.report.bootstrap` (a Student-t interval over units, a paired
cluster bootstrap, the probability of improvement) beside the seed-by-seed order, and the
sentences that say which are separated: only a pair both intervals separate. A unit is one
seed with its own split (the split varies with the seed). Intervals over seeds use
scipy.stats (Student's t), the agreement of our order with the paper's its Kendall's tau."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from bench.report.bootstrap import Comparison, compare_rows
from bench.report.runs import ReportRow, ReportTable
from bench.tables.ranking import scores_tau


@dataclass
class Pair:
    """Two rows of a table, upper (higher mean R2) first."""

    upper: ReportRow
    lower: ReportRow
    neighbours: bool  # next to each other in R2 order (else: the top row against this one)
    holds: int  # seeds in which the upper row's R2 is above the lower's
    common: int  # seeds both have
    comparison: Comparison | None = None
    why_none: str = ""  # why there is no interval

    @property
    def name(self) -> str:
        return f"{self.upper.key} vs {self.lower.key}"


def mean_interval(values: list[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): the mean over seeds and its Student-t interval (nan with one)."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return (math.nan,) * 3
    mean = float(np.mean(finite))
    if len(finite) < 2:
        return mean, math.nan, math.nan
    half = stats.t.ppf(0.5 + level / 2, len(finite) - 1) * stats.sem(finite)
    return mean, mean - float(half), mean + float(half)


def ranked(report: ReportTable) -> list[ReportRow]:
    """The rows with an R2, in descending mean R2 (the tables' order for the seed counts)."""
    rows = [r for r in report.rows if math.isfinite(r.value("r2"))]
    return sorted(rows, key=lambda r: r.value("r2"), reverse=True)


def _order(upper: ReportRow, lower: ReportRow) -> tuple[int, int]:
    mine = {s.seed: s.r2 for s in upper.seeds if math.isfinite(s.r2)}
    theirs = {s.seed: s.r2 for s in lower.seeds if math.isfinite(s.r2)}
    common = sorted(set(mine) & set(theirs))
    return sum(mine[s] > theirs[s] for s in common), len(common)


def _interval(pair: Pair, paired: bool) -> Pair:
    if not paired:
        pair.why_none = "the rows test on different windows (no pairing)"
        return pair
    upper = {s.seed: s.predictions for s in pair.upper.seeds if s.predictions is not None}
    lower = {s.seed: s.predictions for s in pair.lower.seeds if s.predictions is not None}
    if not set(upper) & set(lower):
        pair.why_none = "no seed with the predictions of both rows in the store"
        return pair
    try:
        pair.comparison = compare_rows(pair.upper.key, pair.lower.key, upper, lower)
    except ValueError as err:
        pair.why_none = str(err)
    return pair


def pairs(report: ReportTable) -> list[Pair]:
    """Neighbouring rows in R2 order, then the top row against each row below its
    neighbour; each with the bootstrap interval where the rows are paired."""
    rows = ranked(report)
    chosen = [(u, lo, True) for u, lo in zip(rows, rows[1:])]
    chosen += [(rows[0], lo, False) for lo in rows[2:]]
    return [_interval(Pair(u, lo, near, *_order(u, lo)), report.paired)
            for u, lo, near in chosen]  # fmt: skip


def kendall(report: ReportTable) -> tuple[float, int] | None:
    """Kendall's tau between our mean R2 and the paper's over the rows that have both."""
    both = [(r.value("r2"), r.value("r2_paper")) for r in report.rows]
    both = [(a, b) for a, b in both if math.isfinite(a) and math.isfinite(b)]
    if len(both) < 3:
        return None
    ours = {str(i): a for i, (a, _) in enumerate(both)}
    paper = {str(i): b for i, (_, b) in enumerate(both)}
    return scores_tau(ours, paper), len(both)


#: Pairs named in one sentence; the rest are counted (the comparisons table lists them all).
NAMED = 4


def named(row: ReportRow) -> str:
    """`(b) ResNet-50`, or the label alone where it starts with its key already."""
    return row.label if row.label.startswith(f"({row.key})") else f"({row.key}) {row.label}"


def _names(found: list[Pair]) -> str:
    texts = []
    for p in found[:NAMED]:
        interval = p.comparison.text() if p.comparison else "no interval"
        texts.append(f"({p.upper.key}) over ({p.lower.key}), {interval}, "
                     f"{p.holds} of {p.common} seeds")  # fmt: skip
    more = len(found) - NAMED
    return "; ".join(texts) + (f"; and {more} more (in the comparisons below)" if more > 0 else "")


def design(found: list[Pair]) -> str:
    """What the intervals rest on: `3 units (seeds, each with its own split)`, or, for runs
    made when every seed shared one split, that the split's variance is not in them."""
    drawn = [p.comparison for p in found if p.comparison]
    if not drawn:
        return "no unit"
    units = sorted({c.units for c in drawn})
    count = str(units[0]) if len(units) == 1 else f"{units[0]}-{units[-1]}"
    count += " unit" if units == [1] else " units"
    if all(c.splits == c.units for c in drawn):
        return f"{count} (seeds, each with its own split)"
    if all(c.splits == 1 for c in drawn):
        return f"{count} (seeds on one shared split: its variance is in no interval)"
    return f"{count} (seeds; some share a split)"


def _paired_sentences(near: list[Pair]) -> list[str]:
    """The separated neighbours and the ones that are not, with what the intervals rest on."""
    said = []
    apart = [p for p in near if p.comparison and p.comparison.separated]
    close = [p for p in near if not (p.comparison and p.comparison.separated)]
    if apart:
        said.append("Separated from the next row down (both the Student-t interval over "
                    f"{design(near)} and the paired bootstrap over units and recording "
                    f"conditions exclude 0): {_names(apart)}.")  # fmt: skip
    if close:
        drawn = [p.comparison for p in close if p.comparison]
        if drawn and all(c.units < 2 for c in drawn):
            why = "one unit gives no t-interval, so no pair is called separated"
        else:
            why = "at least one of the two intervals covers 0" + (
                "" if len(drawn) == len(close) else ", or none is drawn"
            )
        said.append(f"Not separated ({why}; {design(near)}): {_names(close)}.")
    return said


def sentences(report: ReportTable, found: list[Pair]) -> list[str]:
    """Two or three sentences from the numbers: the lead, the separated neighbours and
    the ones that are not, and the order against the paper's."""
    rows = ranked(report)
    if not rows:
        return ["No row of this table has a test R2."]
    top = rows[0]
    said = [f"{named(top)} leads with a mean test R2 of {top.value('r2'):.3f} "
            f"over {len(top.r2s)} seed(s)."]  # fmt: skip
    near = [p for p in found if p.neighbours]
    if report.paired:
        said += _paired_sentences(near)
    else:
        low = rows[-1]
        said.append(f"{named(low)} is last at {low.value('r2'):.3f}. The rows test on different "
                    "windows (each its own subset or held-out condition), so no paired interval "
                    "is drawn; the per-seed order of neighbours is in the comparisons below.")  # fmt: skip
    tau = kendall(report)
    if tau is not None and len(said) < 3:
        said.append(f"Kendall's tau between our order and the paper's: {tau[0]:+.2f} "
                    f"over {tau[1]} rows.")  # fmt: skip
    return said
