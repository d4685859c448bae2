"""The paper's Tables 1-5 as declarations, regenerated from FINISHED MLflow runs.

A table is data (DESIGN.md "Runs, cache, tables"): a list of `Row`s, each a label and the
configuration of its run (model, window, `--set` overrides). `regenerate` asks the harness for
every row's run -- the harness reuses a FINISHED run with the same configuration hash and
trains only what is missing -- then reads the runs back from MLflow and writes
`results/<profile>/tableN.csv` and `tableN.md`, the paper's value beside ours.

Rows that describe the same configuration are declared from one another (Table 2's TDL rows
and Table 5 (4)/(5) are Table 1 (g)/(h)), so they resolve to the same arguments, hence the
same configuration hash, hence the same run: nothing here special-cases them.

The paper's values live in `results/paper/tableN.csv`, transcribed once as printed, with a
`key` column matching the row keys below.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import math
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from fractions import Fraction
from pathlib import Path
from typing import Any

import pandas as pd

from bench.config import PROFILES, Profile

#: The paper's transcribed values (`results/paper/tableN.csv`).
PAPER_DIR = Path(__file__).resolve().parent.parent / "results" / "paper"
#: The paper's batch size (Sec. 4.1); Table 4's batch sizes are taken relative to it.
PAPER_BATCH_SIZE = 32
#: The paper's final hyperparameters (Sec. 4.1), which are also `tdl_*`'s defaults.
PAPER_FINAL_TDL = {"alpha": 16, "beta": 8, "gamma": 1 / 8}
#: Contact media of Table 3, as the data layer names them.
MEDIA = ("papercup", "sponge", "stapler", "tube")


# --------------------------------------------------------------------------- declarations


@dataclass(frozen=True)
class Row:
    """One row of a paper table: its label and the configuration of its run.

    `sets` are the `bench run --set key=value` overrides (model arguments and configuration
    keys), as a sorted tuple of pairs so that a row is hashable. `paper_batch_size` is the
    batch size the paper's row used (Table 4): ours is the profile's batch size scaled by
    `paper_batch_size / 32`, so a row at the paper's 32 runs at the profile's own batch size.
    `medium`, when set, makes the row read that contact medium's test metrics (Table 3).
    """

    key: str
    label: str
    model: str
    window: int = 32
    sets: tuple[tuple[str, object], ...] = ()
    paper_batch_size: int = PAPER_BATCH_SIZE
    medium: str | None = None

    def run_sets(self, profile: Profile) -> dict[str, Any]:
        """The `sets` argument of `resolve_config` for this row under `profile`."""
        sets = dict(self.sets)
        if self.paper_batch_size != PAPER_BATCH_SIZE:
            scaled = profile.batch_size * self.paper_batch_size / PAPER_BATCH_SIZE
            sets["batch_size"] = max(1, round(scaled))
        return sets

    def describe(self, profile: Profile) -> str:
        """The configuration in words: `tdl_simplified window=32 alpha=8 batch_size=16`."""
        parts = [self.model, f"window={self.window}"]
        parts += [f"{k}={_format_setting(v)}" for k, v in sorted(self.run_sets(profile).items())]
        if self.medium:
            parts.append(f"object={self.medium}")
        return " ".join(parts)


@dataclass(frozen=True)
class Column:
    """A metric column: the paper's header, our short name, the MLflow metric it reads."""

    name: str  # our CSV column, e.g. "rmse"
    paper_header: str  # the paper's column header, e.g. "RMSE"
    metric: str  # MLflow metric; "{medium}" is replaced by a Table 3 row's medium
    scale: float = 1.0  # metric * scale = the column's value
    number_format: str = ".4f"


RMSE = Column("rmse", "RMSE", "test_rmse")
MAE = Column("mae", "MAE", "test_mae")
MSE = Column("mse", "MSE", "test_mse")
R2 = Column("r2", "R2", "test_r2")
# The paper does not say at which batch it timed; batch 32 is its training batch size.
INFER_B32 = Column(
    "infer_s", "Inference time (s)", "infer_ms_per_sample_b32", scale=1e-3, number_format=".4e"
)
INFER_B1 = Column("infer_s_b1", "", "infer_ms_per_sample_b1", scale=1e-3, number_format=".4e")


def _medium_column(column: Column) -> Column:
    return dataclasses.replace(column, metric=f"{column.metric}_{{medium}}")


@dataclass(frozen=True)
class Table:
    """A paper table: caption, rows, the paper's metric columns, notes for its header."""

    number: str
    caption: str
    label_header: str
    rows: tuple[Row, ...]
    columns: tuple[Column, ...]
    notes: tuple[str, ...] = ()

    def row(self, key: str) -> Row:
        for row in self.rows:
            if row.key == key:
                return row
        raise KeyError(
            f"Table {self.number} has no row {key!r}; rows: {[r.key for r in self.rows]}"
        )

    @property
    def has_inference(self) -> bool:
        return INFER_B32 in self.columns


@dataclass(frozen=True)
class SlowFastSetting:
    """A Table 4 row in the table's own (SlowFast) names: Alpha, beta, tau, batch size."""

    speed_ratio: int  # SlowFast "Alpha": frame-rate ratio of the two pathways
    channel_ratio: float  # SlowFast "beta": action/scene channel ratio
    tau: int  # SlowFast "tau": scene-pathway frame interval
    batch_size: int | None  # None where the row gives none (the paper's default, 32)

    def to_ours(self) -> dict[str, Any]:
        """Our names (DESIGN.md Notation): alpha = tau, beta = Alpha, gamma = beta."""
        return {"alpha": self.tau, "beta": self.speed_ratio, "gamma": self.channel_ratio}


_TABLE4_LABEL = re.compile(
    r"^Alpha = (?P<alpha>\d+), beta = (?P<beta>\d+(?:/\d+)?), tau = (?P<tau>\d+)"
    r"(?:, batch size = (?P<batch>\d+))?(?: \(baseline\))?$"
)


def parse_table4_label(label: str) -> SlowFastSetting:
    """`"Alpha = 8, beta = 1/8, tau = 8, batch size = 16"` -> its `SlowFastSetting`."""
    match = _TABLE4_LABEL.match(label.strip())
    if match is None:
        raise ValueError(
            f"Table 4 label {label!r}: expected 'Alpha = A, beta = B, tau = T' with an optional "
            f"', batch size = N' and ' (baseline)'"
        )
    batch = match["batch"]
    return SlowFastSetting(
        speed_ratio=int(match["alpha"]),
        channel_ratio=float(Fraction(match["beta"])),
        tau=int(match["tau"]),
        batch_size=int(batch) if batch else None,
    )


def table4_row(key: str, label: str) -> Row:
    """A Table 4 row on tdl_simplified from the paper's label.

    Hyperparameters equal to the paper's final setting (the model's defaults) are left out of
    `sets`, so the baseline row has exactly Table 1 (h)'s arguments and is the same run.
    """
    setting = parse_table4_label(label)
    sets = {k: v for k, v in setting.to_ours().items() if v != PAPER_FINAL_TDL[k]}
    return Row(
        key=key,
        label=label,
        model="tdl_simplified",
        sets=tuple(sorted(sets.items())),
        paper_batch_size=setting.batch_size or PAPER_BATCH_SIZE,
    )


_T1 = {
    row.key: row
    for row in (
        Row("a", "(a) VGG19", "vgg19"),
        Row("b", "(b) ResNet-50", "resnet50"),
        Row("c", "(c) VGG19 + LSTM", "vgg19_lstm"),
        Row("d", "(d) ResNet-50 + LSTM", "resnet50_lstm"),
        Row(
            "e",
            "(e) 3D CNN + attention + LSTM (ours trained; the paper quotes [19])",
            "c3d_attention_lstm",
        ),
        Row(
            "f",
            "(f) TDL full, 10% of the training targets",
            "tdl_full",
            sets=(("train_fraction", 0.1),),
        ),
        Row("g", "(g) TDL full", "tdl_full"),
        Row("h", "(h) TDL simplified", "tdl_simplified"),
        Row("i", "(i) TDL simplified, window 16", "tdl_simplified", window=16),
    )
}

_TABLE4_LABELS = (
    ("A4_b1-8_t16", "Alpha = 4, beta = 1/8, tau = 16"),
    ("A8_b1-8_t16", "Alpha = 8, beta = 1/8, tau = 16 (baseline)"),
    ("A2_b1-8_t16_bs32", "Alpha = 2, beta = 1/8, tau = 16, batch size = 32"),
    ("A16_b1-8_t16_bs32", "Alpha = 16, beta = 1/8, tau = 16, batch size = 32"),
    ("A8_b1-4_t16_bs32", "Alpha = 8, beta = 1/4, tau = 16, batch size = 32"),
    ("A8_b1-2_t16_bs32", "Alpha = 8, beta = 1/2, tau = 16, batch size = 32"),
    ("A8_b1-16_t16_bs32", "Alpha = 8, beta = 1/16, tau = 16, batch size = 32"),
    ("A8_b1-8_t8_bs16", "Alpha = 8, beta = 1/8, tau = 8, batch size = 16"),
    ("A8_b1-8_t32_bs32", "Alpha = 8, beta = 1/8, tau = 32, batch size = 32"),
)

_NO_AUGMENT = (("augment", False),)

TABLES: dict[str, Table] = {
    "1": Table(
        number="1",
        caption="Comparison results with state-of-the-art force estimation methods.",
        label_header="Method",
        rows=tuple(_T1.values()),
        columns=(RMSE, MAE, MSE, R2, INFER_B32),
        notes=(
            "The paper quotes (e) from its reference [19] (no R2); we train our own (e).",
            "(f): the paper's '40000 images' is a seeded 10% subset of the training targets "
            "(`train_fraction=0.1`); validation and test folds are unchanged.",
        ),
    ),
    "2": Table(
        number="2",
        caption="Comparison results with state-of-the-art spatiotemporal methods.",
        label_header="Method",
        rows=(
            Row("c3d_densenet3d", "C3D-DenseNet3D", "c3d_densenet3d"),
            Row("t3d_efficientnet_b0", "T3D-EfficientNet-B0", "t3d_efficientnet_b0"),
            Row("t3d_resnet50", "T3D-ResNet-50", "t3d_resnet50"),
            dataclasses.replace(_T1["g"], key="tdl_full", label="TDL full (= Table 1 (g))"),
            dataclasses.replace(
                _T1["h"], key="tdl_simplified", label="TDL simplified (= Table 1 (h))"
            ),
        ),
        columns=(RMSE, MAE, MSE, R2, INFER_B32),
        notes=("The two TDL rows are the same runs as Table 1 (g) and (h).",),
    ),
    "3": Table(
        number="3",
        caption="The influence of different contact media on the performance of our method.",
        label_header="Contact media",
        rows=tuple(
            dataclasses.replace(_T1["h"], key=medium, label=label, medium=medium)
            for medium, label in zip(MEDIA, ("Paper cup", "Sponge", "Stapler", "Tube"))
        ),
        columns=tuple(_medium_column(c) for c in (RMSE, MAE, MSE, R2)),
        notes=(
            "Every row is the Table 1 (h) run (TDL simplified, window 32), its test samples of "
            "one contact medium: the logged `test_<metric>_<object>` metrics, checked against "
            "the run's predictions.csv.",
        ),
    ),
    "4": Table(
        number="4",
        caption="The influence of different hyperparameters on the performance of our method.",
        label_header="Model",
        rows=tuple(table4_row(key, label) for key, label in _TABLE4_LABELS),
        columns=(RMSE, MAE, MSE, R2),
        notes=(
            "Labels are the paper's, in SlowFast names; converted to ours (DESIGN.md Notation): "
            "`Alpha=a, beta=b, tau=t` is alpha=t, beta=a, gamma=b, on tdl_simplified at "
            "window 32.",
            "Batch sizes are relative to the paper's 32: batch_size = profile batch size x "
            "(the row's batch size) / 32; rows that give none use the paper's default 32.",
            "The baseline row (alpha=16, beta=8, gamma=1/8, batch 32) IS the Table 1 (h) run, "
            "in every profile. (The paper's own baseline row, R2 0.9650, differs from its "
            "Table 1 (h), R2 0.9833.)",
        ),
    ),
    "5": Table(
        number="5",
        caption="Comparison results of ablation experiments.",
        label_header="Method",
        rows=(
            Row(
                "1",
                "(1) scene pathway only, no augmentation",
                "tdl_full",
                sets=(("augment", False), ("pathways", "scene")),
            ),
            Row(
                "2",
                "(2) action pathway only, no augmentation",
                "tdl_full",
                sets=(("augment", False), ("pathways", "action")),
            ),
            Row("3", "(3) both pathways, no augmentation", "tdl_full", sets=_NO_AUGMENT),
            dataclasses.replace(
                _T1["g"], key="4", label="(4) = (3) + hybrid augmentation (= Table 1 (g))"
            ),
            dataclasses.replace(
                _T1["h"], key="5", label="(5) = (4) + lightweight design (= Table 1 (h))"
            ),
        ),
        columns=(R2, INFER_B32),
        notes=("Rows (4) and (5) are the same runs as Table 1 (g) and (h).",),
    ),
}

#: The run whose loss curves and prediction trace are Figures 3 and 4: Table 1 (h).
FIGURE_ROW = ("1", "h")


def load_paper_table(number: str) -> pd.DataFrame:
    """The paper's values of Table `number` as printed: the paper's headers, indexed by key."""
    path = PAPER_DIR / f"table{number}.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path}: the paper's Table {number} is missing")
    frame = pd.read_csv(path, dtype={"key": str}, na_values=["—"], keep_default_na=False)
    table = TABLES[number]
    missing = [c.paper_header for c in table.columns if c.paper_header not in frame.columns]
    if missing or "key" not in frame.columns:
        raise ValueError(f"{path}: expected columns key, {missing}; got {list(frame.columns)}")
    frame = frame.set_index("key")
    unknown = sorted({row.key for row in table.rows} - set(frame.index))
    if unknown:
        raise ValueError(f"{path}: no paper values for Table {number}'s rows {unknown}")
    return frame


# --------------------------------------------------------------------------- runs


@dataclass
class Attempt:
    """One row at one seed: the run it got from the harness, or why it has none."""

    seed: int
    run_id: str | None = None
    reused: bool = False
    error: str | None = None
    run: Any = None  # mlflow.entities.Run, FINISHED


@dataclass
class RowResult:
    """A row's attempts over the seeds and its values (mean and std over FINISHED seeds)."""

    row: Row
    attempts: list[Attempt]
    values: dict[str, float] = field(default_factory=dict)
    stds: dict[str, float] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def finished(self) -> list[Attempt]:
        return [a for a in self.attempts if a.run is not None]

    @property
    def status(self) -> str:
        done = len(self.finished)
        if done == 0 or self.problems:
            return "failed"
        if done == len(self.attempts):
            return "finished"
        return f"partial ({done} of {len(self.attempts)} seeds)"

    @property
    def reason(self) -> str:
        errors = [f"seed {a.seed}: {a.error}" for a in self.attempts if a.error]
        return "; ".join(errors + self.problems)


def _harness():
    """`bench.harness`, looked up when needed so its `run` can be replaced in tests."""
    return importlib.import_module("bench.harness")


class RunBook:
    """The runs one regeneration asked for, so a configuration is sent to the harness once.

    The harness's own cache already trains a configuration only once; this keeps a table
    regeneration from asking twice (Table 3 has four rows on one run).
    """

    def __init__(
        self, *, profile: str, data: str | None, split: str, experiment: str | None, progress: bool
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"--profile: unknown profile {profile!r}; known: {list(PROFILES)}")
        self.profile = PROFILES[profile]
        self.data = data
        self.split = split
        self.experiment = experiment
        self.progress = progress
        self._attempts: dict[tuple, Attempt] = {}
        self._predictions: dict[tuple[str, str], pd.DataFrame] = {}
        self._mlflow = None

    def attempt(self, row: Row, seed: int) -> Attempt:
        sets = row.run_sets(self.profile)
        key = (row.model, row.window, tuple(sorted(sets.items(), key=lambda kv: kv[0])), seed)
        if key not in self._attempts:
            self._attempts[key] = self._run(row, sets, seed)
        return self._attempts[key]

    def _run(self, row: Row, sets: dict[str, Any], seed: int) -> Attempt:
        attempt = Attempt(seed=seed)
        harness = _harness()
        try:
            config = harness.resolve_config(
                row.model,
                profile=self.profile.name,
                data=self.data,
                window=row.window,
                split=self.split,
                seed=seed,
                sets=dict(sets),
            )
            outcome = harness.run(config, experiment=self.experiment, progress=self.progress)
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


def _run_values(book: RunBook, table: Table, row: Row, run) -> tuple[dict[str, float], list[str]]:
    """The row's column values from one FINISHED run, and any disagreement found."""
    metrics = run.data.metrics
    columns = [*table.columns, *([INFER_B1] if table.has_inference else [])]
    values: dict[str, float] = {}
    for column in columns:
        name = column.metric.format(medium=row.medium)
        value = metrics.get(name)
        values[column.name] = float("nan") if value is None else value * column.scale
    problems: list[str] = []
    if row.medium is not None:
        problems = _check_medium(book, row, run, values)
    return values, problems


def _check_medium(book: RunBook, row: Row, run, values: dict[str, float]) -> list[str]:
    """Table 3: recompute the medium's metrics from predictions.csv and compare.

    A metric the run did not log is taken from predictions.csv; a logged one that disagrees
    with it is reported (and the row is not shown as finished).
    """
    from bench.evaluate import regression_metrics

    run_id = run.info.run_id
    try:
        predictions = book.predictions(run_id)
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
    """Ask the harness for every row at seeds 0..seeds-1 and read the FINISHED runs."""
    results = []
    for row in table.rows:
        result = RowResult(row=row, attempts=[book.attempt(row, seed) for seed in range(seeds)])
        per_seed = []
        for attempt in result.finished:
            values, problems = _run_values(book, table, row, attempt.run)
            per_seed.append(values)
            result.problems += problems
        if per_seed and not result.problems:
            frame = pd.DataFrame(per_seed)
            result.values = frame.mean().to_dict()
            result.stds = frame.std(ddof=1).to_dict() if len(frame) > 1 else {}
        results.append(result)
    return results


# --------------------------------------------------------------------------- rendering


def output_suffix(split: str, seeds: int) -> str:
    """File-name suffix: `""` for the paper's protocol and one seed, `_grouped`, `_seeds3`,
    `condition:object=sponge` -> `_condition-object-sponge`."""
    parts = []
    if split != "random":
        parts.append(re.sub(r"[^A-Za-z0-9]+", "-", split).strip("-"))
    if seeds > 1:
        parts.append(f"seeds{seeds}")
    return "".join(f"_{p}" for p in parts)


def _format_setting(value: object) -> str:
    """Binary fractions as the paper writes them (gamma 0.125 -> 1/8); the rest as is."""
    if isinstance(value, float) and 0 < abs(value) < 1:
        fraction = Fraction(value)  # exact: 0.1 has a huge denominator and stays "0.1"
        if fraction.denominator <= 64:
            return f"{fraction.numerator}/{fraction.denominator}"
    return str(value)


def table_frame(table: Table, results: list[RowResult], profile: Profile) -> pd.DataFrame:
    """The CSV of a regenerated table: ours, the paper's and the difference per column."""
    paper = load_paper_table(table.number)
    records = []
    for result in results:
        row = result.row
        record: dict[str, Any] = {
            "key": row.key,
            "label": row.label,
            "paper_label": paper.loc[row.key, table.label_header],
            "configuration": row.describe(profile),
            "status": result.status,
            "seeds": len(result.finished),
            "run_ids": ";".join(a.run_id or "" for a in result.attempts),
        }
        for column in table.columns:
            ours = result.values.get(column.name, float("nan"))
            theirs = float(paper.loc[row.key, column.paper_header])
            record[column.name] = ours
            if len(result.attempts) > 1:
                record[f"{column.name}_std"] = result.stds.get(column.name, float("nan"))
            record[f"{column.name}_paper"] = theirs
            record[f"{column.name}_diff"] = ours - theirs
        if table.has_inference:
            record[INFER_B1.name] = result.values.get(INFER_B1.name, float("nan"))
            if len(result.attempts) > 1:
                record[f"{INFER_B1.name}_std"] = result.stds.get(INFER_B1.name, float("nan"))
        record["error"] = result.reason
        records.append(record)
    return pd.DataFrame.from_records(records)


def _cell(value: float, number_format: str, std: float | None = None, sign: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    text = format(value, ("+" if sign else "") + number_format)
    if std is not None and not math.isnan(std):
        text += " ± " + format(std, number_format)
    return text


def _markdown_escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _one_or_mixed(values: list[str]) -> str:
    unique = sorted({v for v in values if v})
    if not unique:
        return "unknown"
    return unique[0] if len(unique) == 1 else "mixed: " + ", ".join(unique)


def _header(table: Table, results: list[RowResult], book: RunBook, seeds: int) -> list[str]:
    profile = book.profile
    runs = [a.run for r in results for a in r.finished]

    def tag(name: str) -> str:
        return _one_or_mixed([run.data.tags.get(name, "") for run in runs])

    lines = [f"# Table {table.number} ({profile.name} profile): {table.caption}", ""]
    if profile.name != "paper":
        lines += [
            f"> **NOT the paper's scale.** Our columns come from the reduced `{profile.name}` "
            f"profile ({profile.description}: {profile.image_size}x{profile.image_size} images, "
            f"width {profile.width}, {profile.epochs} epochs, batch {profile.batch_size}). The "
            "paper's columns are the paper's own numbers, at its scale (112x112, full width, "
            "200 epochs, 400,000 real images, an RTX 2080 Ti) and on its data. Compare trends, "
            "not digits.",
            "",
        ]
    data_names = tag("bench.data_name")
    lines += [
        f"- Profile: `{profile.name}` (image {profile.image_size}, width {profile.width}, "
        f"epochs {profile.epochs}, batch {profile.batch_size}, lr {profile.lr}, target stride "
        f"{profile.target_stride})",
        f"- Dataset: {data_names} (hash {tag('bench.data_hash')})",
        f"- Split: {book.split} (protocol tag {tag('bench.split')}, split hash "
        f"{tag('bench.split_hash')})",
        f"- Seeds: {seeds} ({', '.join(str(s) for s in range(seeds))})"
        + ("; values are mean ± sample standard deviation over seeds" if seeds > 1 else ""),
        f"- Device: {tag('bench.device')}; torch {tag('bench.torch_version')}",
        f"- Date: {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- Code commit: runs {tag('bench.git_commit')}; table rendered at {_harness().git_commit()}",
        f"- MLflow: tracking URI `{_tracking_uri()}`, experiment "
        f"`{book.experiment or f'visforce-{profile.name}'}`",
    ]
    if table.has_inference:
        lines.append(
            "- Inference time (s): seconds per sample at batch 32 (`infer_ms_per_sample_b32` / "
            "1000; the paper does not state its batch); the `b1` column is batch 1."
        )
    lines.append("- Diff = ours - paper. Only FINISHED MLflow runs enter the table.")
    lines += [f"- {note}" for note in table.notes]
    return lines


def _tracking_uri() -> str:
    import mlflow

    return mlflow.get_tracking_uri()


def render_markdown(
    table: Table, results: list[RowResult], frame: pd.DataFrame, book: RunBook, seeds: int
) -> str:
    """The Markdown of a regenerated table: what the numbers are, the table, the run ids."""
    lines = _header(table, results, book, seeds)
    head = ["Row", table.label_header, "Status"]
    for column in table.columns:
        head += [column.paper_header, f"{column.paper_header} paper", "Diff"]
    if table.has_inference:
        head.append("Inference time b1 (s)")
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for result, (_, record) in zip(results, frame.iterrows()):
        status = result.status
        if result.reason:
            status += ": " + result.reason
        cells = [result.row.key, result.row.label, status]
        for column in table.columns:
            std = record.get(f"{column.name}_std")
            cells += [
                _cell(record[column.name], column.number_format, std),
                _cell(record[f"{column.name}_paper"], column.number_format),
                _cell(record[f"{column.name}_diff"], column.number_format, sign=True),
            ]
        if table.has_inference:
            cells.append(
                _cell(
                    record[INFER_B1.name],
                    INFER_B1.number_format,
                    record.get(f"{INFER_B1.name}_std"),
                )
            )
        lines.append("| " + " | ".join(_markdown_escape(c) for c in cells) + " |")
    lines += [
        "",
        "## Runs",
        "",
        "| Row | Configuration | Seed | MLflow run id | Status |",
        "|---|---|---|---|---|",
    ]
    for result in results:
        for attempt in result.attempts:
            if attempt.run is not None:
                state = "FINISHED, reused" if attempt.reused else "FINISHED, trained now"
            else:
                state = f"failed: {attempt.error}"
            lines.append(
                "| "
                + " | ".join(
                    _markdown_escape(c)
                    for c in (
                        result.row.key,
                        f"`{result.row.describe(book.profile)}`",
                        str(attempt.seed),
                        attempt.run_id or "—",
                        state,
                    )
                )
                + " |"
            )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- figures


def write_figures(book: RunBook, folder: Path, suffix: str) -> list[Path]:
    """Figures 3 and 4 of the Table 1 (h) run (seed 0) into `folder`; none if it failed."""
    from bench.figures import plot_loss_curve, plot_trace

    number, key = FIGURE_ROW
    attempt = book.attempt(TABLES[number].row(key), 0)
    if attempt.run is None:
        print(f"figures 3 and 4 skipped: Table 1 (h) has no FINISHED run ({attempt.error})")
        return []
    run_id = attempt.run.info.run_id
    losses = {
        name: {m.step: m.value for m in book.client.get_metric_history(run_id, name)}
        for name in ("train_loss", "val_loss")
    }
    history = pd.DataFrame(losses).rename_axis("epoch").reset_index().sort_values("epoch")
    scale = f"{book.profile.name} profile"
    paths = [
        plot_loss_curve(
            history,
            folder / f"figure3{suffix}.png",
            title=f"Figure 3: MSE loss, TDL simplified ({scale}, run {run_id[:8]})",
        ),
        plot_trace(
            book.trace(run_id),
            folder / f"figure4{suffix}.png",
            n=100,
            title=f"Figure 4: predicted vs true force ({scale}, run {run_id[:8]})",
        ),
    ]
    return paths


# --------------------------------------------------------------------------- entry points


def _regenerate_table(
    book: RunBook, number: str, seeds: int, folder: Path, suffix: str
) -> tuple[Path, list[RowResult]]:
    table = TABLES[number]
    results = collect(book, table, seeds)
    frame = table_frame(table, results, book.profile)
    folder.mkdir(parents=True, exist_ok=True)
    csv_path = folder / f"table{number}{suffix}.csv"
    md_path = folder / f"table{number}{suffix}.md"
    frame.to_csv(csv_path, index=False)
    md_path.write_text(render_markdown(table, results, frame, book, seeds), encoding="utf-8")
    return md_path, results


def regenerate(
    table: str,
    *,
    profile: str = "quick",
    data: str | None = None,
    seeds: int = 1,
    split: str = "random",
    experiment: str | None = None,
    out_dir: Path = Path("results"),
    progress: bool = True,
    on_table: Callable[[Path, list[RowResult]], None] | None = None,
) -> Path:
    """Train the missing rows of Table `table` ("1".."5" or "all") and write its files.

    Files go to `out_dir/<profile>/`: `tableN{suffix}.csv` and `.md` (suffix from the split
    and the number of seeds, see `output_suffix`); Table 1 and "all" also write
    `figure3{suffix}.png` and `figure4{suffix}.png` from the Table 1 (h) run. Returns the
    Markdown file of the table, or the folder for "all". `on_table` is called with each
    Markdown path and its row results as soon as that table is written.
    """
    numbers = list(TABLES) if table == "all" else [str(table)]
    unknown = [n for n in numbers if n not in TABLES]
    if unknown:
        raise ValueError(f"table: expected one of {[*TABLES, 'all']}, got {table!r}")
    if seeds < 1:
        raise ValueError(f"--seeds: expected at least 1, got {seeds}")
    book = RunBook(
        profile=profile, data=data, split=split, experiment=experiment, progress=progress
    )
    folder = Path(out_dir) / profile
    suffix = output_suffix(split, seeds)
    last = folder
    for number in numbers:
        last, results = _regenerate_table(book, number, seeds, folder, suffix)
        if on_table is not None:
            on_table(last, results)
    if "1" in numbers:
        write_figures(book, folder, suffix)
    return folder if table == "all" else last


def _command(args: argparse.Namespace) -> int:
    failed: list[str] = []

    def show(md_path: Path, results: list[RowResult]) -> None:
        print(md_path.read_text(encoding="utf-8"))
        print(f"wrote {md_path} and {md_path.with_suffix('.csv')}")
        failed.extend(
            f"{md_path.stem} ({r.row.key}): {r.reason}" for r in results if r.status != "finished"
        )

    target = regenerate(
        args.which,
        profile=args.profile,
        data=args.data,
        seeds=args.seeds,
        split=args.split,
        experiment=args.experiment,
        out_dir=Path(args.out),
        on_table=show,
    )
    if args.which in ("1", "all"):
        folder = target if args.which == "all" else target.parent
        suffix = output_suffix(args.split, args.seeds)
        for name in ("figure3", "figure4"):
            path = folder / f"{name}{suffix}.png"
            if path.exists():
                print(f"wrote {path}")
    if failed:
        print(f"{len(failed)} row(s) without a FINISHED run:\n  " + "\n  ".join(failed))
        return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """`bench table N|all [--profile P] [--data PATH] [--seeds N] [--split S] ...`."""
    parser = subparsers.add_parser(
        "table",
        help="regenerate a paper table from FINISHED MLflow runs (trains what is missing)",
        description="Regenerate the paper's Table N (or all, with Figures 3 and 4): trains the "
        "rows that have no FINISHED run through the harness, then writes "
        "<out>/<profile>/tableN.csv and .md with the paper's values beside ours.",
    )
    parser.add_argument("which", choices=[*TABLES, "all"], help="table number, or all")
    parser.add_argument("--profile", default="quick", choices=list(PROFILES))
    parser.add_argument("--data", default=None, help="dataset folder (default: synthetic)")
    parser.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 per row")
    parser.add_argument("--split", default="random", help="random | grouped | condition:KEY=VALUE")
    parser.add_argument(
        "--experiment", default=None, help="MLflow experiment (default visforce-<profile>)"
    )
    parser.add_argument("--out", default="results", help="output folder (default results)")
    parser.set_defaults(func=_command)
