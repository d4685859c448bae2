"""The certified reference: every row trained once to convergence, read at every budget.

A row's reference run is its profile's configuration with a longer budget and the budgets
it is read at (`bench.recipe.config`, setting `budgets`): the best-validation weights so far
are tested after each. With no stopping rule and a constant learning rate, budget E of the
reference run is the run trained for E epochs, to the last digit (tests/test_budgets.py), so

- the profile's own table is read from the reference runs at the profile's budget where
  they exist (`BudgetRun`), without a second training, and is the same table as if trained;
- the ranking's budget curve (Kendall's tau of each budget's ranking against the
  reference's, each row at its last budget) comes from the same runs (`budget_curve`);
- each row carries its certificate (`certificate`): the last doubling of the budget moved
  the seed-mean test R2 by less than the row's seed spread at the final budget. A row whose
  certificate fails is trained again to twice the budget (`reference_doublings`, at most
  `DOUBLINGS` times): the longer run's budgets hold every shorter one's, so at each of them
  it reads as the shorter run, to the last digit, and only the certificate moves on.

The data-efficiency row (Table 1 (f), a tenth of the targets) takes as many optimiser
steps as a full row, its budgets scaled by 1 / train_fraction, so that it measures data,
not steps (docs/architecture.md, "The certified reference").
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from types import SimpleNamespace

from bench.tables.ranking import TAU_GOAL, compare_rankings

#: A profile's reference budgets are its setting `reference_budgets` (quick: 6 to 96 epochs,
#: the last eight times its budget: resnet50 seed 0 still gained 0.030 test R2 from 48 to 96
#: epochs on the early-stopped recipe).
#: How many times a row whose certificate fails has its reference trained again, to twice
#: the budget (quick: to 192, then 384 epochs); `bench table --reference --doublings N`.
DOUBLINGS = 2
#: With one seed there is no seed spread: the last doubling must then move the test R2 by
#: less than this.
ONE_SEED_TOLERANCE = 0.01
#: The prefix of the metrics of a run read at budget E (`bench.lifecycle.harness.budget_key`).
PREFIX = "budget_{epochs}/"
#: What a run read at a budget does not keep of the whole run's metrics: its length.
WHOLE_RUN_ONLY = ("train_minutes", "converged")


def base_budgets(profile: str) -> tuple[int, ...]:
    """The reference budgets of `profile` at the full training fold."""
    from bench.recipe.config import PROFILES

    return tuple(PROFILES[profile].reference_budgets)


def row_budgets(config, doublings: int = 0) -> tuple[int, ...]:
    """The budgets of `config`'s reference run: its profile's, scaled by 1 / train_fraction
    (`scale`), with its own budget among them so that its table can be read, and the last
    doubled `doublings` times (a reference trained on because its certificate failed)."""
    factor = scale(config)
    budgets = sorted({b * factor for b in base_budgets(config.profile)} | {config.epochs})
    return (*budgets, *(budgets[-1] * 2**k for k in range(1, doublings + 1)))


def readable(config) -> str | None:
    """Why `config` cannot be read from a reference run (None: it can): a stopping rule, a
    schedule over the budget or budgets of its own make its run no prefix of a longer one."""
    if config.patience:
        return f"patience {config.patience}: the stopping rule ends a run before its budget"
    if config.schedule != "none":
        return f"schedule {config.schedule}: the learning rate depends on the budget"
    if config.budgets:
        return "the configuration is itself read at budgets"
    return None


def reference_config(config, doublings: int = 0):
    """`config`'s reference run configuration (the same with the budget of `row_budgets`),
    or None where `readable` refuses or `config` is no `RunConfig` (a test's stand-in)."""
    if not hasattr(config, "budgets") or readable(config) is not None:
        return None
    budgets = row_budgets(config, doublings)
    return dataclasses.replace(config, epochs=budgets[-1], budgets=budgets)


def as_reference(config, doublings: int = 0):
    """`reference_config` of `config`; ValueError, saying why, where it has none."""
    found = reference_config(config, doublings)
    if found is None:
        raise ValueError(f"{config.model}: no reference run: {readable(config)}")
    return found


def reference_sets(config, doublings: int = 0) -> dict[str, object]:
    """The `--set` pairs that turn `config` into its reference run's configuration (what a
    job or a command line resolves it from): `{"epochs": 96, "budgets": "6,12,24,48,96"}`."""
    found = as_reference(config, doublings)
    return {"epochs": found.epochs, "budgets": ",".join(str(b) for b in found.budgets)}


def read_at_budget(config, experiment: str | None = None) -> BudgetRun | None:
    """`config`'s reference run read at `config.epochs` (`BudgetRun`), when the store holds
    a FINISHED one that logged that budget, the shortest first (a doubled reference reads
    the same at that budget); None otherwise (nothing is trained)."""
    from bench.lifecycle import identity

    for doublings in range(DOUBLINGS + 1):
        longer = reference_config(config, doublings)
        if longer is None:
            return None
        run = identity.find_run(longer, experiment=experiment)
        if run is not None and has_budget(run, config.epochs):
            return BudgetRun(run, config.epochs)
    return None


def reference_doublings(configs: list, most: int, train: bool, experiment=None) -> int:
    """How many times the reference of a row (`configs`: its configuration at each seed) is
    doubled. Training (`train`): the first level whose runs are not all FINISHED (to train),
    or whose certificate holds, or that has a collapsed run (more epochs do not mend it);
    `most` at most. Reading only: the longest level with every seed FINISHED (0 without)."""
    from bench.lifecycle import identity

    levels = []
    for doublings in range(most + 1):
        longer = [as_reference(config, doublings) for config in configs]
        runs = [identity.find_run(c, experiment=experiment) for c in longer]
        levels.append(all(run is not None for run in runs))
        if not train:
            continue
        if not levels[-1] or doublings == most or any(collapsed(run) for run in runs):
            return doublings
        found = certificate(runs, longer[0].budgets)
        if found is None or found.holds:
            return doublings
    complete = [k for k, ok in enumerate(levels) if ok]
    return complete[-1] if complete else 0


def trained_lengths(runs: list) -> str:
    """The epochs reference runs trained for, in words: `96 epochs`, `96 or 192 epochs`."""
    found = sorted({int(run.data.params["epochs"]) for run in runs if "epochs" in run.data.params})
    return " or ".join(str(e) for e in found) + " epochs" if found else "its reference budget"


def collapsed(run) -> bool:
    """Whether the FINISHED `run` was found collapsed (its predictions a constant)."""
    return run.data.tags.get("bench.collapsed") == "true"


def has_budget(run, epochs: int) -> bool:
    """Whether the FINISHED `run` logged its test metrics at budget `epochs`."""
    return PREFIX.format(epochs=epochs) + "test_r2" in run.data.metrics


class BudgetRun:
    """A FINISHED reference run read at one of its budgets: MLflow's `Run` as the tables
    read it (`info`, `data.metrics`, `data.params`, `data.tags`), its metrics those of the
    budget, its predictions the budget's (`predictions_artifact`)."""

    def __init__(self, run, epochs: int) -> None:
        if not has_budget(run, epochs):
            raise ValueError(f"run {run.info.run_id} logged no test metrics at budget {epochs}")
        prefix = PREFIX.format(epochs=epochs)
        metrics = {k: v for k, v in run.data.metrics.items()
                   if not k.startswith("budget_") and k not in WHOLE_RUN_ONLY}  # fmt: skip
        metrics.update({k[len(prefix) :]: v for k, v in run.data.metrics.items()
                        if k.startswith(prefix)})  # fmt: skip
        params = {**run.data.params, "epochs": str(epochs), "budgets": "()"}
        tags = {**run.data.tags, "bench.stopped_by": "budget", "bench.read_at_budget": str(epochs)}
        tags.update(budget_verdict(metrics))
        self.source, self.budget, self.info = run, epochs, run.info
        self.data = SimpleNamespace(metrics=metrics, params=params, tags=tags)
        self.predictions_artifact = f"budgets/e{epochs}/predictions.csv"


def budget_verdict(metrics: dict[str, float]) -> dict[str, str]:
    """`bench.collapsed` of a run read at a budget, from that budget's `test_pred_spread`
    (`bench.recipe.diagnostics.is_collapsed`); "" (not known) where it logged none."""
    from bench.recipe.diagnostics import is_collapsed

    spread = metrics.get("test_pred_spread")
    if spread is None:
        return {"bench.collapsed": ""}
    return {"bench.collapsed": "true" if is_collapsed(spread) else "false"}


def predictions_artifact(run) -> str:
    """The artifact that holds `run`'s test predictions (a `BudgetRun`'s are its budget's)."""
    return getattr(run, "predictions_artifact", "predictions.csv")


# --------------------------------------------------------------------------- certificate


@dataclasses.dataclass(frozen=True)
class Certificate:
    """A row's convergence at its reference: the seed-mean test R2 at the last budget and at
    the one before (half of it), their difference, and the seed spread it is held against."""

    final: int  # the last budget, in epochs
    half: int  # the budget before it
    mean_final: float
    mean_half: float
    spread: float  # sample std of the seeds' R2 at the final budget (nan with one seed)
    seeds: int

    @property
    def moved(self) -> float:
        return self.mean_final - self.mean_half

    @property
    def bound(self) -> float:
        """What the last doubling must move the seed-mean R2 by less than."""
        return self.spread if self.seeds > 1 else ONE_SEED_TOLERANCE

    @property
    def holds(self) -> bool:
        return math.isfinite(self.moved) and abs(self.moved) < self.bound

    def text(self) -> str:
        word = "holds" if self.holds else "fails"
        against = "seed spread" if self.seeds > 1 else "one-seed tolerance"
        return (f"{word}: {self.half}->{self.final} epochs moved R2 {self.moved:+.4f}, "
                f"{against} {self.bound:.4f}")  # fmt: skip


def budget_r2(runs: list, epochs: int) -> list[float]:
    """Each run's test R2 at budget `epochs` (nan where it logged none)."""
    key = PREFIX.format(epochs=epochs) + "test_r2"
    return [float(run.data.metrics.get(key, math.nan)) for run in runs]


def certificate(runs: list, budgets: tuple[int, ...]) -> Certificate | None:
    """The certificate of a row from its reference runs (one per seed), read at its last two
    budgets; None without two budgets or without a run."""
    if len(budgets) < 2 or not runs:
        return None
    final = budgets[-1]
    half = final // 2 if final % 2 == 0 and final // 2 in budgets else budgets[-2]
    at_final, at_half = budget_r2(runs, final), budget_r2(runs, half)
    spread = statistics.stdev(at_final) if len(runs) > 1 else math.nan
    return Certificate(final, half, statistics.fmean(at_final), statistics.fmean(at_half),
                       spread, len(runs))  # fmt: skip


def budget_curve(rows: dict[str, tuple[list, int, int]], budgets: tuple[int, ...]) -> list[dict]:
    """Kendall's tau of each budget's ranking of `rows` against the reference's, per seed
    and on the seeds' means (`bench.tables.ranking.compare_rankings`), one record per budget
    of `budgets` (a profile's `base_budgets`). `rows`: label -> (its reference runs, one per
    seed and the same seeds for every row; its budgets' factor, `scale`; its last budget,
    the reference it is ranked against: 192 for a row doubled once at quick)."""
    final = {label: budget_r2(runs, last) for label, (runs, _, last) in rows.items()}
    curve = []
    for epochs in budgets:
        at = {label: budget_r2(runs, epochs * factor) for label, (runs, factor, _) in rows.items()}
        compared = compare_rankings(at, final)
        curve.append({"epochs": epochs, "tau_means": compared["means"],
                      "tau_per_seed": compared["per_seed"], "rows": len(rows)})  # fmt: skip
    return curve


def chosen_budget(curve: list[dict], goal: float = TAU_GOAL) -> int | None:
    """The budget a profile's ranking is chosen at from its budget curve: the smallest
    whose tau on the seeds' means reaches `goal` (`ranking.TAU_GOAL`) there and at every
    longer budget of the curve (a budget that reaches it only to fall below at the next is
    chance, not agreement); None where the curve's last budget does not reach it."""
    chosen = None
    for point in sorted(curve, key=lambda p: p["epochs"], reverse=True):
        if not point["tau_means"] >= goal:  # NaN (fewer than two rows) never reaches it
            break
        chosen = point["epochs"]
    return chosen


def scale(config) -> int:
    """The factor of `config`'s budgets over `BUDGETS` (1 / train_fraction, rounded)."""
    return max(1, round(1 / config.train_fraction))


# --------------------------------------------------------------------------- a table at its reference


def row_certificate(book, result) -> Certificate | None:
    """The certificate of a row of a table rendered at its reference (`RunBook(reference=
    True)`): its FINISHED reference runs read at the budgets its configuration declares."""
    runs = [a.run for a in result.finished]
    if not runs:
        return None
    return certificate(runs, tuple(book.config(result.row, result.finished[0].seed).budgets))


def certificate_columns(book, results: list) -> list[dict]:
    """Per row, the CSV columns of its certificate: `certificate` (holds / fails / empty
    without runs), the budgets compared, `last_doubling` (the seed-mean R2's move) and
    `certificate_bound` (the seed spread, or the one-seed tolerance)."""
    records = []
    for result in results:
        cert = row_certificate(book, result)
        records.append({} if cert is None else {
            "certificate": "holds" if cert.holds else "fails",
            "certificate_budgets": f"{cert.half}->{cert.final}",
            "last_doubling": cert.moved, "certificate_bound": cert.bound,
        })  # fmt: skip
    return records


def table_curve(book, results: list) -> list[dict]:
    """The budget curve of a table at its reference: its rows with a run at every seed (and
    no collapsed seed, whose R2 is no measurement), ranked at each of the profile's
    reference budgets against each row's last (192 epochs for a row doubled once); each
    point names the rows whose certificate fails (`uncertified`), whose last budget is
    not yet a converged value."""
    seeds = {len(r.attempts) for r in results}
    rows, failing = {}, []
    for result in results:
        finished = result.finished
        if not finished or len(finished) != len(result.attempts) or len(seeds) != 1:
            continue
        if any(collapsed(a.run) for a in finished):
            continue
        config = book.config(result.row, 0)  # at the row's reference: its last budget
        rows[result.row.key] = ([a.run for a in finished], scale(config), config.budgets[-1])
        if not row_certificate(book, result).holds:
            failing.append(result.row.key)
    if len(rows) < 2:
        return []
    curve = budget_curve(rows, base_budgets(book.profile.name))
    return [{**point, "uncertified": failing} for point in curve]


def reference_lines(book, results: list, curve: list[dict]) -> list[str]:
    """The Markdown a table at its reference adds: each row's certificate, and the budget
    curve of its ranking."""
    lines = ["", "## Convergence certificate", "",
             "Certified when the last doubling of the budget moved the seed-mean test R2 by "
             f"less than the row's seed spread at the final budget (one seed: by less than "
             f"{ONE_SEED_TOLERANCE}); a row that fails is trained again to twice its budget "
             f"(at most {book.doublings} doubling{'s' * (book.doublings != 1)}), and its row "
             "shows that longer run.", ""]  # fmt: skip
    for result in results:
        cert = row_certificate(book, result)
        lines.append(f"- {result.row.key} {result.row.label}: "
                     + ("no run" if cert is None else cert.text()))  # fmt: skip
    if curve:
        lines += ["", "## Budget curve of the ranking", "",
                  "Kendall's tau of each budget's ranking of the rows against the certified "
                  "reference's, each row at its last budget (rows with every seed and none "
                  "collapsed).", "",
                  "| epochs | tau on the means | tau per seed |", "|---|---|---|"]  # fmt: skip
        for point in curve:
            per_seed = ", ".join(f"{t:+.3f}" for t in point["tau_per_seed"])
            lines.append(f"| {point['epochs']} | {point['tau_means']:+.3f} | {per_seed} |")
        lines += ["", _chosen_line(curve)]
    return lines


def _chosen_line(curve: list[dict]) -> str:
    """The sentence under the budget curve: the budget it chooses (`chosen_budget`), or
    that none is chosen, with what the curve's rows allow it to say."""
    count = curve[0]["rows"]
    pairs = count * (count - 1) // 2
    chosen = chosen_budget(curve)
    where = (f"{count} rows ({pairs} pairs: one pair ordered the other way moves tau by "
             f"{2 / pairs:.3f})")  # fmt: skip
    failing = curve[0].get("uncertified") or []
    provisional = (f" Provisional: {len(failing)} of its rows ({', '.join(failing)}) fail "
                   "their certificate, so their last budget is not yet their converged value "
                   "and the curve may move when they train on."
                   if failing else "")  # fmt: skip
    if chosen is None:
        return (f"Budget chosen from the curve: **none**. No budget's tau on the means reaches "
                f"{TAU_GOAL} and keeps it at every longer budget, over {where}: no budget "
                "of the profile orders these rows as their reference does, so a table at one "
                "is read row by row (each row's score at that budget), not as the "
                "reference's ranking." + provisional)  # fmt: skip
    return (
        f"Budget chosen from the curve: **{chosen} epochs**, the smallest whose tau on "
        f"the means reaches {TAU_GOAL} and keeps it at every longer budget, over {where}."
        + provisional
    )
