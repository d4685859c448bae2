"""Rankings compared: Kendall's tau between two orders or two scorings of the same models
(`scipy.stats.kendalltau`), and how a reference ranks models against a profile's ranking.
The one place that ranks: the studies (`bench.tables.studies`) and the results page's
comparison with the paper's order (`bench.report.compare`) both use it; and how often a
table's neighbouring rows keep their order seed by seed (`order_agreement`)."""

from __future__ import annotations

import itertools
import statistics

#: The agreement asked of a profile's ranking with a reference's (Kendall's tau): the studies'
#: goal, and the budget curve's for choosing a profile's budget (`reference.chosen_budget`).
TAU_GOAL = 0.67


def kendall_tau(first: list[str], second: list[str]) -> float:
    """Kendall's tau between two rankings of the same items (1: same order, -1: reversed),
    by `scipy.stats.kendalltau` (rankings have no ties, so its tau-b is tau-a)."""
    from scipy.stats import kendalltau

    if sorted(first) != sorted(second) or len(set(first)) != len(first):
        raise ValueError(f"two rankings of the same distinct items expected, got {first} and "
                         f"{second}")  # fmt: skip
    if len(first) < 2:
        return float("nan")
    position = {item: i for i, item in enumerate(second)}
    return float(kendalltau(range(len(first)), [position[item] for item in first]).statistic)


def scores_tau(first: dict[str, float], second: dict[str, float]) -> float:
    """Kendall's tau (`scipy.stats.kendalltau`, tau-b: ties counted as neither) between two
    scorings of the same models, higher scores ranked first."""
    from scipy.stats import kendalltau

    models = sorted(first)
    if sorted(second) != models:
        raise ValueError(f"two scorings of the same models expected, got {models} and "
                         f"{sorted(second)}")  # fmt: skip
    return float(kendalltau([first[m] for m in models], [second[m] for m in models]).statistic)


def compare_rankings(quick: dict[str, list[float]], reference: dict[str, list[float]]) -> dict:
    """How a reference ranks the models against the profile's ranking; `quick` and
    `reference` map each model to its test R2 per seed (the same seeds in the same order).

    Returns per_seed (tau per seed), means (tau of the seeds' means), gaps (reference mean -
    quick mean per model), spread (the quick side's seed std per model; NaN for one seed) and
    flips: (above, below, distance) for each pair that the quick means order one way and the
    reference means the other, `distance` the quick means' difference in the pair's mean
    seed spread."""
    models = list(quick)
    seeds = len(quick[models[0]])
    if any(len(quick[m]) != seeds or len(reference[m]) != seeds for m in models):
        raise ValueError("every model needs one test R2 per seed on both sides")
    per_seed = [scores_tau({m: quick[m][s] for m in models}, {m: reference[m][s] for m in models})
                for s in range(seeds)]  # fmt: skip
    q_mean = {m: statistics.fmean(quick[m]) for m in models}
    r_mean = {m: statistics.fmean(reference[m]) for m in models}
    spread = {m: statistics.stdev(quick[m]) if seeds > 1 else float("nan") for m in models}
    flips = []
    for a, b in itertools.combinations(models, 2):
        above, below = (a, b) if q_mean[a] > q_mean[b] else (b, a)
        if r_mean[below] > r_mean[above]:
            pair_spread = (spread[above] + spread[below]) / 2
            distance = (
                abs(q_mean[above] - q_mean[below]) / pair_spread if pair_spread else float("inf")
            )
            flips.append((above, below, distance))
    return {"per_seed": per_seed, "means": scores_tau(q_mean, r_mean),
            "gaps": {m: r_mean[m] - q_mean[m] for m in models}, "spread": spread,
            "flips": flips, "quick_mean": q_mean, "reference_mean": r_mean}  # fmt: skip


def order_agreement(results: list, column: str = "r2") -> list[tuple[str, str, int, int]]:
    """Neighbouring rows in descending mean `column` order, and in how many of their common
    seeds the upper row's value is above the lower one's: (upper, lower, holds, seeds). A
    collapsed row (`bench.tables.runbook.RowResult.collapsed_seeds`) scores a constant: it takes no place."""
    ranked = [r for r in results if column in r.values and r.values[column] == r.values[column]
              and not r.collapsed_seeds]  # fmt: skip
    ranked.sort(key=lambda r: r.values[column], reverse=True)
    pairs = []
    for upper, lower in zip(ranked, ranked[1:]):
        seeds = sorted(set(upper.per_seed) & set(lower.per_seed))
        holds = sum(upper.per_seed[s][column] > lower.per_seed[s][column] for s in seeds)
        pairs.append((upper.row.key, lower.row.key, holds, len(seeds)))
    return pairs
