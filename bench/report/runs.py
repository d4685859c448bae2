"""What the results page is made of: the committed tables of a profile and their runs.

A table is its CSV in `results/<profile>/` (`bench table` wrote it; it names each row's run
per seed, `run_ids`). Each named run is looked up in the tracking store (an imported run by
its `bench.source_run_id`, as the tables name it): its per-seed test R2, its predictions.csv
(for the paired comparisons) and its validation curve (for the budget view). A run the store
does not hold leaves its seed without predictions; the CSV's own numbers still show.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import pandas as pd

from bench.store.runs_io import original_id
from bench.tables.declarations import TABLES, Row, Table

#: `table1.csv`, `table1_grouped.csv`, `tableholdout_seeds1.csv`: number and suffix.
_STEM = re.compile(r"table(?P<number>[0-9]+|holdout)(?P<suffix>(_[A-Za-z0-9-]+)*)")
#: The order of the sections: the paper's tables, then ours.
SECTION_ORDER = ("1", "2", "3", "4", "5", "holdout")


@dataclass
class StoredRun:
    """A run as the store holds it."""

    run_id: str  # its id in this store
    experiment_id: str
    metrics: dict[str, float]
    tags: dict[str, str]
    start_time: int | None = None  # ms since the epoch
    predictions_artifact: str = "predictions.csv"

    def at_budget(self, epochs: int) -> StoredRun:
        """This reference run read at budget `epochs`, as a table read it (its `budgets_read`
        column): the budget's metrics, verdict and predictions (`bench.tables.reference`)."""
        from bench.tables.reference import budget_verdict

        prefix = f"budget_{epochs}/"
        metrics = {k[len(prefix) :]: v for k, v in self.metrics.items() if k.startswith(prefix)}
        tags = {**self.tags, **budget_verdict(metrics)}
        return StoredRun(self.run_id, self.experiment_id, metrics, tags, self.start_time,
                         f"budgets/e{epochs}/predictions.csv")  # fmt: skip


class Source(Protocol):
    """Where the runs come from: a tracking store (`MlflowSource`) or, in tests, memory."""

    def find(self, shown_id: str) -> StoredRun | None: ...
    def predictions(self, run: StoredRun) -> pd.DataFrame | None: ...
    def history(self, run: StoredRun) -> pd.DataFrame | None: ...


@dataclass
class SeedRun:
    """One row at one seed: the run the table names and what the store holds of it."""

    seed: int
    shown_id: str
    r2: float
    stored: StoredRun | None = None
    predictions: pd.DataFrame | None = None
    recorded_collapse: str = ""  # the table CSV's `collapsed` of this seed (true/false/"")

    @property
    def collapsed(self) -> bool | None:
        """Whether the seed's run collapsed (constant test predictions, `bench.collapsed`):
        its stored tag, else what the table recorded; None when neither says."""
        tag = self.stored.tags.get("bench.collapsed", "") if self.stored is not None else ""
        return {"true": True, "false": False}.get(tag or self.recorded_collapse)


@dataclass
class ReportRow:
    key: str
    label: str
    record: dict[str, Any]  # the CSV row
    seeds: list[SeedRun]
    row: Row | None  # its declaration, when the table still declares it
    check: str = "not checked"

    def value(self, column: str) -> float:
        return _number(self.record.get(column))

    @property
    def r2s(self) -> list[float]:
        return [s.r2 for s in self.seeds if math.isfinite(s.r2)]

    @property
    def collapsed_seeds(self) -> list[int]:
        """The seeds whose run collapsed (`SeedRun.collapsed`)."""
        return [s.seed for s in self.seeds if s.collapsed]

    @property
    def collapsed(self) -> bool:
        """Whether any seed collapsed: the row's R2 is then a constant's, not a measurement,
        and it is compared with no other row (docs/architecture.md, "What a run knows of its
        collapse")."""
        return bool(self.collapsed_seeds)

    @property
    def collapse_text(self) -> str:
        """`collapsed (3/3 seeds)`, or "" for a row that did not collapse."""
        count = len(self.collapsed_seeds)
        return f"collapsed ({count}/{len(self.seeds)} seeds)" if count else ""


@dataclass
class ReportTable:
    stem: str
    number: str
    split: str
    seeds: int  # seeds per row the table asked for
    table: Table | None
    rows: list[ReportRow] = field(default_factory=list)

    @property
    def title(self) -> str:
        name = "Hold-out table" if self.number == "holdout" else f"Table {self.number}"
        name += "".join(f", {v}" for v in variants(self.stem))
        return name + ("" if self.split == "random" else f" ({self.split} split)")

    def measured(self) -> ReportTable:
        """This table without its collapsed rows (`ReportRow.collapsed`): what is ranked
        and compared."""
        rows = [r for r in self.rows if not r.collapsed]
        return ReportTable(self.stem, self.number, self.split, self.seeds, self.table, rows)

    @property
    def paired(self) -> bool:
        """Whether its rows share a seed's test windows: not when each row has a split of
        its own (the hold-out table) or reads a medium's subset (Table 3)."""
        rows = [r.row for r in self.rows if r.row is not None]
        return not any(r.split or r.medium for r in rows)


def _number(text: Any) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        return float("nan")
    return value


#: The parts of a table file's name that name a variant of it, not a split: `--setting paper`
#: (`_paper_setting`) and `--reference` (`_reference`); and the budget curve beside the latter.
VARIANTS = {"paper_setting": "the paper's setting", "reference": "at the certified reference"}
NOT_TABLES = ("_budget_curve",)


def variants(stem: str) -> list[str]:
    """The variants `stem` names, in words (`VARIANTS`)."""
    return [words for part, words in VARIANTS.items() if f"_{part}" in stem]


def table_files(folder: Path) -> list[tuple[Path, str, str, int | None]]:
    """The table CSVs of `folder` in section order: (path, number, split, seeds or None);
    a variant of a table (`VARIANTS`) is its own entry, with the split its name gives."""
    found = []
    for path in sorted(Path(folder).glob("table*.csv")):
        match = _STEM.fullmatch(path.stem)
        if match is None or match["number"] not in TABLES or path.stem.endswith(NOT_TABLES):
            continue
        split, seeds = "random", None
        suffix = match["suffix"]
        for part in VARIANTS:
            suffix = suffix.replace(f"_{part}", "")
        for part in filter(None, suffix.split("_")):
            if re.fullmatch(r"seeds[0-9]+", part):
                seeds = int(part[5:])
            elif part.startswith("condition-") and part.count("-") >= 2:
                key, value = part[len("condition-") :].split("-", 1)
                split = f"condition:{key}={value}"
            else:
                split = part
        found.append((path, match["number"], split, seeds))
    rank = {n: i for i, n in enumerate(SECTION_ORDER)}
    return sorted(found, key=lambda f: (rank.get(f[1], 99), f[2] != "random", f[0].name))


def _r2_metric(table: Table | None, row: Row | None) -> str:
    columns = [] if table is None else [c for c in table.columns if c.name == "r2"]
    metric = columns[0].metric if columns else "test_r2"
    return metric.format(medium=row.medium if row is not None else None)


def read_table(path: Path, number: str, split: str, source: Source) -> ReportTable:
    """One committed table and, per row and seed, its run in `source`."""
    frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    table = TABLES.get(number)
    seeds = max((len(ids.split(";")) for ids in frame.get("run_ids", [])), default=0)
    report = ReportTable(path.stem, number, split, seeds, table)
    for record in frame.to_dict("records"):
        try:
            row = table.row(record["key"]) if table is not None else None
        except KeyError:
            row = None
        metric = _r2_metric(table, row)
        runs = []
        ids = (record.get("run_ids") or "").split(";")
        verdicts = (record.get("collapsed") or "").split(";")  # absent before the verdict
        budgets = (record.get("budgets_read") or "").split(";")  # read from reference runs
        for seed, shown in enumerate(ids):
            if not shown:
                continue
            stored = source.find(shown)
            budget = budgets[seed] if len(budgets) == len(ids) else ""
            if stored is not None and budget.isdigit():
                stored = stored.at_budget(int(budget))
            r2 = float("nan") if stored is None else stored.metrics.get(metric, float("nan"))
            recorded = verdicts[seed] if len(verdicts) == len(ids) else ""
            runs.append(SeedRun(seed, shown, r2, stored, recorded_collapse=recorded))
        report.rows.append(ReportRow(record["key"], record.get("label", record["key"]),
                                     record, runs, row))  # fmt: skip
    return report


def load_predictions(tables: list[ReportTable], source: Source) -> None:
    """Each stored seed's predictions.csv, read once per run, for the paired tables."""
    seen: dict[str, pd.DataFrame | None] = {}
    for report in tables:
        if not report.paired:
            continue
        for row in report.rows:
            for seed in row.seeds:
                if seed.stored is None:
                    continue
                key = f"{seed.stored.run_id}:{seed.stored.predictions_artifact}"
                if key not in seen:
                    seen[key] = source.predictions(seed.stored)
                seed.predictions = seen[key]


def read_tables(folder: Path, source: Source) -> list[ReportTable]:
    """Every table CSV of `folder` with its runs and their predictions."""
    tables = [read_table(path, number, split, source)
              for path, number, split, _ in table_files(folder)]  # fmt: skip
    load_predictions(tables, source)
    return tables


class MlflowSource:
    """The runs of the tracking store (MLFLOW_TRACKING_URI), found by the id tables show."""

    def __init__(self, experiment: str | None = None) -> None:
        from mlflow.tracking import MlflowClient

        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
        self.client = MlflowClient()
        found = self.client.search_experiments()
        chosen = [e for e in found if experiment is None or e.name == experiment]
        self.experiments = {e.experiment_id: e.name for e in chosen}
        self._runs: dict[str, StoredRun] = {}
        token = None
        while self.experiments:
            page = self.client.search_runs(list(self.experiments), max_results=1000,
                                           page_token=token)  # fmt: skip
            for run in page:
                if run.info.status == "FINISHED":
                    self._runs.setdefault(original_id(run), self._stored(run))
            token = page.token
            if not token:
                break

    @staticmethod
    def _stored(run) -> StoredRun:
        return StoredRun(run.info.run_id, run.info.experiment_id, dict(run.data.metrics),
                         dict(run.data.tags), run.info.start_time)  # fmt: skip

    def find(self, shown_id: str) -> StoredRun | None:
        return self._runs.get(shown_id)

    def predictions(self, run: StoredRun) -> pd.DataFrame | None:
        import mlflow

        try:
            with tempfile.TemporaryDirectory() as tmp:
                path = mlflow.artifacts.download_artifacts(
                    run_id=run.run_id, artifact_path=run.predictions_artifact, dst_path=tmp
                )
                return pd.read_csv(path)
        except Exception:  # a run without the artifact compares on no windows
            return None

    def history(self, run: StoredRun) -> pd.DataFrame | None:
        """Per epoch: `epoch`, `val_r2`, `seconds` (cumulative training time)."""
        r2 = {m.step: m.value for m in self.client.get_metric_history(run.run_id, "val_r2")}
        seconds = {m.step: m.value
                   for m in self.client.get_metric_history(run.run_id, "epoch_seconds")}  # fmt: skip
        steps = sorted(set(r2) & set(seconds))
        if not steps:
            return None
        frame = pd.DataFrame({"epoch": [s + 1 for s in steps], "val_r2": [r2[s] for s in steps],
                              "seconds": [seconds[s] for s in steps]})  # fmt: skip
        frame["seconds"] = frame["seconds"].cumsum()
        return frame
