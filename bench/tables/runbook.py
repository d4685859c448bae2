"""The runs of a table regeneration: one harness call per configuration, read back from MLflow.

`collect` asks the harness for every row of a table at every seed -- the harness reuses a
FINISHED run with the same configuration hash and trains only what is missing -- and reads each
column's metric from the FINISHED runs (docs/architecture.md "Runs, cache, tables"). A row with
a contact medium (Table 3) is cross-checked against the run's predictions.csv.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from bench.recipe.config import PROFILES
from bench.store.runs_io import original_id
from bench.tables.declarations import Row, Table
from bench.tables.reference import read_at_budget, reference_doublings, reference_sets

# `bench.lifecycle.harness` and `bench.lifecycle.identity` are imported in the functions
# that call them: they load torch and the recipe, which importing the tables (for every
# `bench` command) does not need. The harness's `run` and `resolve_config` and the
# identity's `find_run` are looked up on their modules when called, so a test that replaces
# them there replaces them here too.


@dataclass
class Attempt:
    """One row at one seed: the run it got from the harness, or why it has none."""

    seed: int
    run_id: str | None = None
    reused: bool = False
    error: str | None = None
    run: Any = None  # mlflow.entities.Run, FINISHED
    missing: bool = False  # not trained on purpose (rendering only) and no run found
    threads: int | None = None  # the configuration's `threads` (part of its hash)
    budget: int | None = None  # read from a reference run at this budget (`BudgetRun`)

    def tag(self, name: str) -> str:
        """A tag of the run ("" without a run): `bench.config_hash`, `bench.data_hash`..."""
        return "" if self.run is None else self.run.data.tags.get(name, "")

    def trained_since(self, started_ms: float) -> bool:
        """Whether its run started at or after `started_ms` (a regeneration's start)."""
        return self.run is not None and self.run.info.start_time >= started_ms

    @property
    def collapsed(self) -> bool | None:
        """The run's verdict (`bench.collapsed`): True (constant test predictions), False, or
        None when unknown (no run, or a run logged before the verdict existed)."""
        return {"true": True, "false": False}.get(self.tag("bench.collapsed"))

    @property
    def shown_id(self) -> str | None:
        """The run id a table names (`bench.store.runs_io.original_id`); without a run, the id
        the harness gave (or None)."""
        return self.run_id if self.run is None else original_id(self.run)


@dataclass
class RowResult:
    """A row's attempts over the seeds and its values (mean and std over FINISHED seeds)."""

    row: Row
    attempts: list[Attempt]
    values: dict[str, float] = field(default_factory=dict)
    stds: dict[str, float] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    per_seed: dict[int, dict[str, float]] = field(default_factory=dict)  # seed -> values
    r2_random: float | None = None  # mean R2 of the same row on the random split (leakage)
    skipped: str | None = None  # why the data cannot hold this row at all; nothing trained

    def training(self) -> str:
        """How training ended, per FINISHED seed: `epochs 9, 12, 14 of 20; rule 3/3`."""
        runs = [a.run for a in self.finished]
        if not runs:
            return "—"
        epochs = [r.data.metrics.get("epochs_trained") for r in runs]
        shown = ", ".join("?" if e is None else str(int(e)) for e in epochs)
        budget = sorted({r.data.params.get("epochs", "?") for r in runs})
        ended = [r.data.tags.get("bench.stopped_by", "budget") for r in runs]
        counts = ", ".join(f"{how} {ended.count(how)}/{len(ended)}" for how in sorted(set(ended)))
        return f"epochs {shown} of {'/'.join(budget)}; {counts}"

    @property
    def finished(self) -> list[Attempt]:
        return [a for a in self.attempts if a.run is not None]

    @property
    def collapsed_seeds(self) -> list[int]:
        """The FINISHED seeds whose run collapsed: a row with any is shown as collapsed."""
        return [a.seed for a in self.finished if a.collapsed]

    @property
    def status(self) -> str:
        if self.skipped is not None:
            return "skipped"
        done = len(self.finished)
        if done == 0 and self.attempts and all(a.missing for a in self.attempts):
            return "missing"
        if done == 0 or self.problems:
            return "failed"
        if done == len(self.attempts):
            return "finished"
        return f"partial ({done} of {len(self.attempts)} seeds)"

    @property
    def reason(self) -> str:
        if self.skipped is not None:
            return self.skipped
        errors = [f"seed {a.seed}: {a.error}" for a in self.attempts if a.error]
        return "; ".join(errors + self.problems)


class RunBook:
    """The runs one regeneration asked for, so a configuration is sent to the harness once.

    The harness's own cache already trains a configuration only once; this keeps a table
    regeneration from asking twice (Table 3 has four rows on one run).
    """

    def __init__(
        self,
        *,
        profile: str,
        data: str | None,
        split: str,
        experiment: str | None,
        progress: bool,
        threads: int | None = None,
        train: bool = True,
        reference: bool = False,
        doublings: int = 0,
        seeds: int = 1,
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"--profile: unknown profile {profile!r}; known: {list(PROFILES)}")
        self.profile = PROFILES[profile]
        self.data = data
        self.split = split
        self.experiment = experiment
        self.progress = progress
        # Every run's `threads` setting (part of its hash); None: the harness's default.
        self.threads = threads
        # False: only look runs up (`find_run`), never train; a row without one is missing.
        self.train = train
        # True: every row is its reference run (`bench.tables.reference`), trained to the
        # reference's budget; False: a row is read from its reference run at the profile's
        # budget where that run is in the store, and trained itself where not.
        self.reference = reference
        # At the reference: how many times a row whose certificate fails is trained again to
        # twice the budget (`bench.tables.reference.reference_doublings`), over `seeds` seeds.
        self.doublings, self.seeds = doublings, seeds
        self._levels: dict[str, tuple[dict, int]] = {}  # by a row's arguments
        # When this regeneration began (ms since the epoch, as MLflow's start times): a run
        # that started later was trained by it, in this process or as one of its jobs.
        self.started_ms = time.time() * 1000
        self._attempts: dict[tuple, Attempt] = {}
        self._configs: dict[str, Any] = {}  # resolved configurations, by their arguments
        self._hashes: dict[tuple, tuple[str, str, str]] = {}
        self._predictions: dict[tuple[str, str], pd.DataFrame] = {}
        self._targets: dict[tuple, tuple[pd.DataFrame, Any]] = {}  # dataset -> frames, targets
        self._prepared: dict[tuple, Any] = {}  # what a configuration hash reads of the data
        self._mlflow = None

    def attempt(self, row: Row, seed: int) -> Attempt:
        key = self.key(row, seed)
        if key not in self._attempts:
            self._attempts[key] = self._run(row, row.run_sets(self.profile), seed,
                                            row.split or self.split)  # fmt: skip
        return self._attempts[key]

    def _config(self, row: Row, sets: dict[str, Any], seed: int, split: str):
        """`resolve_config` of the row's arguments, once per book: `check_rows` resolves
        every row before anything trains, and the rows' attempts reuse what it resolved."""
        from bench.lifecycle import harness

        arguments = self._arguments(row, sets, seed, split)
        key = repr(sorted(arguments.items()))  # repr: a setting may be a list
        if key not in self._configs:
            self._configs[key] = harness.resolve_config(**arguments)
        return self._configs[key]

    def config(self, row: Row, seed: int):
        """The configuration `attempt` trains `row` at `seed` with (ValueError if refused)."""
        return self._config(row, row.run_sets(self.profile), seed, row.split or self.split)

    def _arguments(
        self, row: Row, sets: dict[str, Any], seed: int, split: str, reference: bool = False,
        doublings: int | None = None,
    ) -> dict:  # fmt: skip
        """The keyword arguments of `resolve_config` for `row` at `seed`, the book's
        `threads` (when given) among its `sets`; for a book at the reference (or with
        `reference`), those of the row's reference run (ValueError where it has none),
        doubled `doublings` times (None: as often as `level` says)."""
        from bench.lifecycle import harness

        sets = dict(sets) if self.threads is None else {**sets, "threads": self.threads}
        arguments = dict(model=row.model, profile=self.profile.name, data=self.data,
                         window=row.window, split=split, seed=seed, sets=sets)  # fmt: skip
        if self.reference or reference:
            if doublings is None:
                doublings = self.level(arguments)
            longer = reference_sets(harness.resolve_config(**arguments), doublings)
            arguments["sets"] = {**sets, **longer}
        return arguments

    def level(self, arguments: dict) -> int:
        """How many times the reference of the row of `arguments` is doubled now, from the
        runs in the store (`reference_doublings`); 0 where the book doubles none."""
        from bench.lifecycle import harness

        if not self.doublings:
            return 0
        key = repr(sorted((k, v) for k, v in arguments.items() if k != "seed"))
        if key not in self._levels:
            configs = [harness.resolve_config(**{**arguments, "seed": seed})
                       for seed in range(self.seeds)]  # fmt: skip
            self._levels[key] = (dict(arguments), reference_doublings(
                configs, self.doublings, self.train, self.experiment))  # fmt: skip
        return self._levels[key][1]

    def deepen(self) -> bool:
        """Look the rows' levels (`level`) up again after training: True when a row's rose
        (its certificate failed), whose attempts are then asked for again."""
        before = dict(self._levels)
        self._levels.clear()
        for arguments, _ in before.values():
            self.level(arguments)
        if self._levels == before:
            return False
        self._attempts.clear()
        return True

    def key(self, row: Row, seed: int) -> tuple:
        """What `attempt` files `row` at `seed` under: rows with one key share one run."""
        sets = row.run_sets(self.profile)
        return (row.model, row.window, tuple(sorted(sets.items(), key=lambda kv: kv[0])), seed,
                row.split or self.split)  # fmt: skip

    def arguments(self, row: Row, seed: int) -> dict:
        """The keyword arguments of `resolve_config` that `attempt` resolves `row` with at
        `seed` (so a job elsewhere resolves the very same configuration)."""
        return self._arguments(row, row.run_sets(self.profile), seed, row.split or self.split)

    def record(self, row: Row, seed: int, attempt: Attempt) -> None:
        """Take `attempt` as the outcome of `row` at `seed`: `attempt` then returns it and
        asks the harness nothing (a job that failed elsewhere renders as failed)."""
        self._attempts[self.key(row, seed)] = attempt

    def lookup(self, row: Row, seed: int, split: str):
        """The FINISHED run of `row` at `seed` under another split, without training; None
        when there is none (the grouped Table 1's inflation reads the random runs)."""
        from bench.lifecycle import identity

        try:
            config = self._config(row, row.run_sets(self.profile), seed, split)
            return identity.find_run(config, experiment=self.experiment)
        except Exception:  # no run to compare with is no error of this table
            return None

    def _run(self, row: Row, sets: dict[str, Any], seed: int, split: str) -> Attempt:
        from bench.lifecycle import harness

        attempt = Attempt(seed=seed)
        try:
            config = self._config(row, sets, seed, split)
            attempt.threads = getattr(config, "threads", None)
            read = None if self.reference else read_at_budget(config, self.experiment)
            if read is not None:  # its reference run, at this configuration's budget
                attempt.run_id, attempt.reused = read.info.run_id, True
                attempt.run, attempt.budget = read, read.budget
                return attempt
            if not self.train:
                return self._look_up(config, attempt)
            # A run that a stop cut off continues from its checkpoint.
            outcome = harness.run(
                config, experiment=self.experiment, progress=self.progress, resume_killed=True
            )
        except Exception as err:  # a failing row is reported, the other rows still render
            attempt.error = f"{type(err).__name__}: {err}"
            return attempt
        attempt.run_id, attempt.reused = outcome.run_id, bool(outcome.reused)
        run = self.client.get_run(outcome.run_id)
        if run.info.status != "FINISHED":
            reason = run.data.tags.get("bench.error", "")
            attempt.error = f"run {outcome.run_id} is {run.info.status}, not FINISHED" + (
                f" ({reason})" if reason else ""
            )
            return attempt
        attempt.run = run
        return attempt

    def _look_up(self, config, attempt: Attempt) -> Attempt:
        """`attempt` from the FINISHED run of `config` in the store, training nothing."""
        from bench.lifecycle import identity

        run = identity.find_run(config, experiment=self.experiment)
        if run is None:
            attempt.missing = True
            attempt.error = "no FINISHED run of this configuration in the store (not trained)"
            return attempt
        attempt.run_id, attempt.reused, attempt.run = run.info.run_id, True, run
        return attempt

    def current_hash(
        self, row: Row, seed: int, budget: int | None = None, doublings: int | None = None
    ) -> tuple[str, str, str]:
        """`run_hash` of `row` at `seed` as this book would resolve it now (no training); with
        `budget`, of the reference run it is read from at that budget; a reference run
        doubled `doublings` times (None: `level`'s)."""
        from bench.lifecycle import harness

        key = (*self.key(row, seed), self.threads, budget, doublings)
        if key not in self._hashes:
            arguments = self._arguments(row, row.run_sets(self.profile), seed,
                                        row.split or self.split, reference=budget is not None,
                                        doublings=doublings)  # fmt: skip
            config = harness.resolve_config(**arguments)
            self._hashes[key] = run_hash(config, self._prepared_data(config))
        return self._hashes[key]

    def _prepared_data(self, config):
        """`prepare_data` of `config`, read once for every configuration that reads the data
        alike: the hash takes the dataset's content hash, which the seed and the training
        settings never change, and the dataset and its split are checked as a run checks
        them (a configuration whose data does not load raises here, as it would there)."""
        from bench.lifecycle import identity  # its `prepare_data`, as `run_identity` calls it

        key = identity.data_key(config)
        if key not in self._prepared:
            self._prepared[key] = identity.prepare_data(config, progress=False)
        return self._prepared[key]

    def skip_reason(self, row: Row) -> str | None:
        """Why the book's data cannot hold `row` at all, or None: a held-out condition
        (``condition:KEY=VALUE``) that no frame has, or whose holding out leaves nothing to
        train or validate on. Read from the dataset's frames table before anything is trained.
        A configuration or dataset that does not even load is no skip: its run fails and says
        why."""
        from bench.data.splits import condition_split_problem

        split = row.split or self.split
        if not split.startswith("condition:"):
            return None
        try:
            config = self._config(row, row.run_sets(self.profile), 0, split)
            frames, targets = self._frames_and_targets(config)
            return condition_split_problem(frames, targets, split, data=config.data)
        except Exception:  # reported by the row's run, with the harness's own message
            return None

    def _frames_and_targets(self, config) -> tuple[pd.DataFrame, Any]:
        """The frames table and target rows of `config`'s dataset, as `prepare_data` picks
        them (read once per dataset, allow_gaps and target stride)."""
        key = (config.data, config.allow_gaps, config.target_stride)
        if key not in self._targets:
            from bench.data.layout import load_dataset
            from bench.data.reference import dataset_path
            from bench.data.windows import target_rows
            from bench.recipe.config import MAX_WINDOW

            path = dataset_path(config.data, progress=self.progress)
            frames = load_dataset(path, allow_gaps=config.allow_gaps).frames
            targets = target_rows(frames, max_window=MAX_WINDOW, stride=config.target_stride)
            self._targets[key] = frames, targets
        return self._targets[key]

    @property
    def client(self):
        """One MLflow client, made after the harness has run (same tracking URI)."""
        if self._mlflow is None:
            from mlflow.tracking import MlflowClient

            self._mlflow = MlflowClient()
        return self._mlflow

    def predictions(self, run_id: str, artifact: str = "predictions.csv") -> pd.DataFrame:
        """A CSV artifact of the run: predictions.csv (one row per test sample) by default."""
        if (run_id, artifact) not in self._predictions:
            import mlflow

            with tempfile.TemporaryDirectory() as tmp:
                path = mlflow.artifacts.download_artifacts(
                    run_id=run_id, artifact_path=artifact, dst_path=tmp
                )
                self._predictions[(run_id, artifact)] = pd.read_csv(path)
        return self._predictions[(run_id, artifact)]

    def trace(self, run_id: str) -> pd.DataFrame:
        """The run's dense Figure 4 trace (trace.csv), or its test predictions if it has none."""
        names = {a.path for a in self.client.list_artifacts(run_id)}
        return self.predictions(run_id, "trace.csv" if "trace.csv" in names else "predictions.csv")


def check_rows(book: RunBook, tables: list[Table], seeds: int) -> None:
    """Resolve every row of `tables` at every seed 0..seeds-1 as `attempt` would, training
    nothing: a ValueError naming the table, the row and the seed (and, in the harness's
    message, the setting) for the first that does not resolve. Called before any training,
    so a bad row late in a table stops the table before its first row trains, not after."""
    for table in tables:
        for row in table.rows:
            for seed in range(seeds):
                try:
                    book.config(row, seed)  # rows that share a run resolve once
                except ValueError as err:
                    raise ValueError(f"Table {table.number} row {row.key!r} seed {seed}: {err} "
                                     "(nothing was trained)") from None  # fmt: skip


def run_hash(config, data=None) -> tuple[str, str, str]:
    """(configuration hash, data content hash, code version) of `config`, as `harness.run`
    computes them before it trains (`bench.lifecycle.identity.run_identity`), so a committed
    table can be checked against the current code and data without training. `data`: its
    prepared data when at hand (prepared here otherwise)."""
    from bench.lifecycle import identity

    found = identity.run_identity(config, data)
    return found.config_hash, found.data_hash, found.code


def _run_values(book: RunBook, table: Table, row: Row, run) -> tuple[dict[str, float], list[str]]:
    """The row's column values from one FINISHED run, and any disagreement found."""
    metrics = run.data.metrics
    values: dict[str, float] = {}
    for column in table.columns:
        value = metrics.get(column.metric.format(medium=row.medium))
        values[column.name] = float("nan") if value is None else value * column.scale
    problems: list[str] = []
    if row.medium is not None:
        problems = check_medium(book, row, run, values)
    return values, problems


def check_medium(book: RunBook, row: Row, run, values: dict[str, float]) -> list[str]:
    """Table 3: recompute the medium's metrics from predictions.csv and compare.

    A metric the run did not log is taken from predictions.csv; a logged one that disagrees
    with it is reported (and the row is not shown as finished).
    """
    from bench.recipe.evaluate import regression_metrics
    from bench.tables.reference import predictions_artifact

    run_id = run.info.run_id
    try:
        predictions = book.predictions(run_id, predictions_artifact(run))
    except Exception as err:
        return [f"run {run_id}: cannot read predictions.csv ({type(err).__name__}: {err})"]
    subset = predictions[predictions["object"].astype(str) == row.medium]
    if subset.empty:
        return [f"run {run_id}: predictions.csv has no test sample of object {row.medium!r}"]
    recomputed = regression_metrics(subset["y_true"], subset["y_pred"])
    problems = []
    for name, expected in recomputed.items():
        if name not in values:
            continue
        if math.isnan(values[name]):
            values[name] = expected
        elif not math.isclose(values[name], expected, rel_tol=1e-3, abs_tol=1e-6):
            problems.append(
                f"run {run_id}: logged test_{name}_{row.medium}={values[name]:.6g} but "
                f"predictions.csv gives {expected:.6g}"
            )
    return problems


def collect(book: RunBook, table: Table, seeds: int) -> list[RowResult]:
    """Ask the harness for every row at seeds 0..seeds-1 and read the FINISHED runs; a row
    the data cannot hold (`RunBook.skip_reason`) is skipped, with its reason."""
    results = []
    for row in table.rows:
        skipped = book.skip_reason(row)
        if skipped is not None:  # found before training: no run is asked for
            results.append(RowResult(row=row, attempts=[], skipped=skipped))
            continue
        result = RowResult(row=row, attempts=[book.attempt(row, seed) for seed in range(seeds)])
        for attempt in result.finished:
            values, problems = _run_values(book, table, row, attempt.run)
            result.per_seed[attempt.seed] = values
            result.problems += problems
        if book.split != "random" and any(c.name == "r2" for c in table.columns):
            reference = [book.lookup(row, seed, "random") for seed in range(seeds)]
            r2 = [run.data.metrics.get("test_r2") for run in reference if run is not None]
            result.r2_random = sum(r2) / len(r2) if r2 else float("nan")
        if result.per_seed and not result.problems:
            frame = pd.DataFrame(list(result.per_seed.values()))
            result.values = frame.mean().to_dict()
            result.stds = frame.std(ddof=1).to_dict() if len(frame) > 1 else {}
        results.append(result)
    return results
