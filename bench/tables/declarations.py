"""The paper's Tables 1-5 as declarations: rows, columns, tables and the paper's constants.

A table is data (docs/architecture.md "Runs, cache, tables"): a list of `Row`s, each a label
and the configuration of its run (model, window, `--set` overrides), and the `Column`s it
reports. Nothing here runs or renders anything; `bench.tables.runbook` gets the runs and
`bench.tables.render` writes the files, the same way for every table.

Rows that describe the same configuration are declared from one another (Table 2's TDL rows
and Table 5 (4)/(5) are Table 1 (g)/(h)), so they resolve to the same arguments, hence the
same configuration hash, hence the same run: nothing special-cases them.

The paper's values live in `results/paper/tableN.csv`, transcribed once as printed, with a
`key` column matching the row keys below.

A table is rendered at one of two settings (`TABLE_SETTINGS`, `at_setting`): `tuned`, the
rows as declared, each run at its model's tuned values for the profile
(`bench.recipe.tuning`), or `paper`, the same rows with the paper's values of the tuned
settings added to their `sets` (lr 1e-3 for every model), written beside it as
`tableN_paper_setting.*`. Either is a `Table` like any other: rendering knows no variant.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

from bench.recipe.config import Profile
from bench.recipe.tuning import PROCEDURE, describe, tuned_path, tuned_values

#: The paper's transcribed values (`results/paper/tableN.csv`).
PAPER_DIR = Path(__file__).resolve().parents[2] / "results" / "paper"
#: The paper's batch size (Sec. 4.1); Table 4's batch sizes are taken relative to it.
PAPER_BATCH_SIZE = 32
#: The paper's final hyperparameters (Sec. 4.1), which are also `tdl_*`'s defaults.
PAPER_FINAL_TDL = {"alpha": 16, "beta": 8, "gamma": 1 / 8}
#: Contact media of Table 3, as the data layer names them.
MEDIA = ("papercup", "sponge", "stapler", "tube")


def format_setting(value: object) -> str:
    """Binary fractions as the paper writes them (gamma 0.125 -> 1/8); the rest as is."""
    if isinstance(value, float) and 0 < abs(value) < 1:
        fraction = Fraction(value)  # exact: 0.1 has a huge denominator and stays "0.1"
        if fraction.denominator <= 64:
            return f"{fraction.numerator}/{fraction.denominator}"
    return str(value)


@dataclass(frozen=True)
class Row:
    """One row of a paper table: its label and the configuration of its run.

    `sets` are the `bench run --set key=value` overrides (model arguments and configuration
    keys), as a sorted tuple of pairs so that a row is hashable. `paper_batch_size` is the
    batch size the paper's row used (Table 4): ours is the profile's batch size scaled by
    `paper_batch_size / 32`, so a row at the paper's 32 runs at the profile's own batch size.
    `medium`, when set, makes the row read that contact medium's test metrics (Table 3).
    `split`, when set, is the row's own split protocol (the hold-out table); otherwise the
    regeneration's `--split` applies.
    """

    key: str
    label: str
    model: str
    window: int = 32
    sets: tuple[tuple[str, object], ...] = ()
    paper_batch_size: int = PAPER_BATCH_SIZE
    medium: str | None = None
    split: str | None = None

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
        parts += [f"{k}={format_setting(v)}" for k, v in sorted(self.run_sets(profile).items())]
        if self.medium:
            parts.append(f"object={self.medium}")
        if self.split:
            parts.append(f"split={self.split}")
        return " ".join(parts)


@dataclass(frozen=True)
class Column:
    """A metric column: its header, our short name, the MLflow metric it reads.

    `header` is the column's header in our Markdown and, where `in_paper`, the paper's header
    (the column of `results/paper/tableN.csv` holding the paper's value). A column the paper
    has no value for (`in_paper=False`) has no `_paper` and `_diff` columns in our CSV.
    `note`, when given, is a line of the Markdown header of every table with this column.
    """

    name: str  # our CSV column, e.g. "rmse"
    header: str  # e.g. "RMSE"
    metric: str  # MLflow metric; "{medium}" is replaced by a Table 3 row's medium
    scale: float = 1.0  # metric * scale = the column's value
    number_format: str = ".4f"
    in_paper: bool = True
    note: str = ""


RMSE = Column("rmse", "RMSE", "test_rmse")
MAE = Column("mae", "MAE", "test_mae")
MSE = Column("mse", "MSE", "test_mse")
R2 = Column("r2", "R2", "test_r2")
# The paper does not say at which batch it timed; batch 32 is its training batch size.
INFER_B32 = Column(
    "infer_s",
    "Inference time (s)",
    "infer_ms_per_sample_b32",
    scale=1e-3,
    number_format=".4e",
    note="Inference time (s): seconds per sample at batch 32 (`infer_ms_per_sample_b32` / "
    "1000; the paper does not state its batch); the `b1` column is batch 1.",
)
INFER_B1 = Column(
    "infer_s_b1",
    "Inference time b1 (s)",
    "infer_ms_per_sample_b1",
    scale=1e-3,
    number_format=".4e",
    in_paper=False,
)
#: How many frames the prediction lags the truth over the Figure 4 trace (ours).
LAG = Column(
    "lag_frames",
    "Lag (frames)",
    "trace_lag_frames",
    number_format=".1f",
    in_paper=False,
    note="Lag (frames): the shift of the predicted trace against the true one over the "
    "100-frame Figure 4 trace that correlates best (positive: the prediction is late).",
)


def medium_column(column: Column) -> Column:
    """`column` read per contact medium: `test_rmse` -> `test_rmse_{medium}` (Table 3)."""
    return dataclasses.replace(column, metric=f"{column.metric}_{{medium}}")


@dataclass(frozen=True)
class Table:
    """A paper table: caption, rows, metric columns, notes for its header."""

    number: str
    caption: str
    label_header: str
    rows: tuple[Row, ...]
    columns: tuple[Column, ...]
    notes: tuple[str, ...] = ()
    in_paper: bool = True  # False: a table of ours, with no `results/paper/` values
    file_stem: str | None = None  # output file name without suffix (default tableN)

    def row(self, key: str) -> Row:
        for row in self.rows:
            if row.key == key:
                return row
        raise KeyError(
            f"Table {self.number} has no row {key!r}; rows: {[r.key for r in self.rows]}"
        )


@dataclass(frozen=True)
class SlowFastSetting:
    """A Table 4 row in the table's own (SlowFast) names: Alpha, beta, tau, batch size."""

    speed_ratio: int  # SlowFast "Alpha": frame-rate ratio of the two pathways
    channel_ratio: float  # SlowFast "beta": action/scene channel ratio
    tau: int  # SlowFast "tau": scene-pathway frame interval
    batch_size: int | None = None  # None where the row gives none (the paper's default, 32)
    baseline: bool = False  # the row the paper marks "(baseline)"

    def to_ours(self) -> dict[str, Any]:
        """Our names (docs/architecture.md "Notation"): alpha = tau, beta = Alpha, gamma = beta."""
        return {"alpha": self.tau, "beta": self.speed_ratio, "gamma": self.channel_ratio}

    @property
    def label(self) -> str:
        """The paper's label: `"Alpha = 8, beta = 1/8, tau = 8, batch size = 16"`."""
        beta = format_setting(self.channel_ratio)
        text = f"Alpha = {self.speed_ratio}, beta = {beta}, tau = {self.tau}"
        if self.batch_size is not None:
            text += f", batch size = {self.batch_size}"
        return text + (" (baseline)" if self.baseline else "")

    @property
    def key(self) -> str:
        """The row key: `A8_b1-8_t8_bs16` for the label above."""
        beta = format_setting(self.channel_ratio).replace("/", "-")
        key = f"A{self.speed_ratio}_b{beta}_t{self.tau}"
        return key + (f"_bs{self.batch_size}" if self.batch_size is not None else "")


def table4_row(setting: SlowFastSetting) -> Row:
    """A Table 4 row on tdl_simplified at window 32, keyed and labelled from its setting.

    Hyperparameters equal to the paper's final setting (the model's defaults) are left out of
    `sets`, so the baseline row has exactly Table 1 (h)'s arguments and is the same run.
    """
    sets = {k: v for k, v in setting.to_ours().items() if v != PAPER_FINAL_TDL[k]}
    return Row(
        key=setting.key,
        label=setting.label,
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

#: Table 4's rows in the paper's order (Alpha, beta, tau, batch size).
TABLE4_SETTINGS = (
    SlowFastSetting(4, 1 / 8, 16),
    SlowFastSetting(8, 1 / 8, 16, baseline=True),
    SlowFastSetting(2, 1 / 8, 16, 32),
    SlowFastSetting(16, 1 / 8, 16, 32),
    SlowFastSetting(8, 1 / 4, 16, 32),
    SlowFastSetting(8, 1 / 2, 16, 32),
    SlowFastSetting(8, 1 / 16, 16, 32),
    SlowFastSetting(8, 1 / 8, 8, 16),
    SlowFastSetting(8, 1 / 8, 32, 32),
)

_NO_AUGMENT = (("augment", False),)
_INFERENCE = (INFER_B32, INFER_B1)

TABLES: dict[str, Table] = {
    "1": Table(
        number="1",
        caption="Comparison results with state-of-the-art force estimation methods.",
        label_header="Method",
        rows=tuple(_T1.values()),
        columns=(RMSE, MAE, MSE, R2, *_INFERENCE),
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
        columns=(RMSE, MAE, MSE, R2, *_INFERENCE),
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
        columns=tuple(medium_column(c) for c in (RMSE, MAE, MSE, R2)),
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
        rows=tuple(table4_row(setting) for setting in TABLE4_SETTINGS),
        columns=(RMSE, MAE, MSE, R2),
        notes=(
            "Labels are the paper's, in SlowFast names; converted to ours (docs/architecture.md, Notation): "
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
            Row(
                "6",
                "(6) = (5), each pathway's last frame at the labelled frame (anchor=end; "
                "not in the paper)",
                "tdl_simplified",
                sets=(("anchor", "end"),),
            ),
        ),
        columns=(R2, *_INFERENCE, LAG),
        notes=(
            "Rows (4) and (5) are the same runs as Table 1 (g) and (h).",
            "Row (6) is ours: Eq. 4-5 sample from the window's first frame, so with window 32 "
            "and alpha 16 the scene pathway's newest frame is 15 frames older than the "
            "labelled one; anchor=end aligns every pathway's last frame with it.",
        ),
    ),
}

#: The Tables of the paper, as `bench table all` regenerates them.
PAPER_TABLES = tuple(TABLES)

#: The hold-out table (ours, chuazh-style generalisation): TDL simplified and the two
#: strongest baselines of the quick Table 1, each trained on all conditions but one object
#: (or one illumination) and tested on the held-out ones.
HOLDOUT_MODELS = ("tdl_simplified", "c3d_attention_lstm", "resnet50")
HOLDOUT_CONDITIONS = (
    *(("object", obj) for obj in MEDIA),
    *(("lux", lux) for lux in (350, 550, 750)),
)
_R2_OURS = dataclasses.replace(R2, in_paper=False)
_RMSE_OURS = dataclasses.replace(RMSE, in_paper=False)
TABLES["holdout"] = Table(
    number="holdout",
    caption="Held-out conditions: trained without one object or one illumination, tested on it "
    "(not in the paper).",
    label_header="Model, held out",
    rows=tuple(
        Row(
            f"{model}-{key}{value}",
            f"{model}, {key} {value} held out",
            model,
            split=f"condition:{key}={value}",
        )  # fmt: skip
        for model in HOLDOUT_MODELS
        for key, value in HOLDOUT_CONDITIONS
    ),
    columns=(_R2_OURS, _RMSE_OURS),
    notes=(
        "Every row trains on the other conditions (8 of the 9 remaining folds, the 9th for "
        "validation) and tests on every target of the held-out object or light: no frame of a "
        "held-out condition is seen in training.",
        "Compare R2 with the random-split Table 1 row of the same model (leakage and "
        "generalisation) and with the noise floor of the data.",
        "A row is skipped, with its reason, where the dataset has no condition of the held-out "
        "value or holding it out leaves nothing to train or validate on (the smoke data has "
        "one light, 550 lux); nothing is trained for it.",
    ),
    in_paper=False,
)

#: The run whose loss curves and prediction trace are Figures 3 and 4: Table 1 (h).
FIGURE_ROW = ("1", "h")


#: The settings a table is rendered at (`bench table N --setting S`): each row at its model's
#: tuned values for the profile (the default), or every row at the paper's values.
TABLE_SETTINGS = ("tuned", "paper")
_REPOSITORY = Path(__file__).resolve().parents[2]


def _tuned_file_name() -> str:
    path = tuned_path().resolve()
    return str(path.relative_to(_REPOSITORY)) if path.is_relative_to(_REPOSITORY) else str(path)


def at_setting(table: Table, setting: str, profile: str) -> Table:
    """`table` at `setting` (`TABLE_SETTINGS`) for `profile`.

    "tuned": the table as declared (resolution applies each model's tuned values), with a
    note naming the tuned values in force where the profile has any for its models.
    "paper": every row with the paper's values of the tuned settings in its `sets` (a row's
    own setting of one wins), the caption and a note saying so, written as
    `<stem>_paper_setting`. A row whose model has no tuned value is the same configuration,
    hence the same run, at both settings. ValueError for another setting."""
    stem = table.file_stem or f"table{table.number}"
    paper = dict(PROCEDURE.paper)
    words = describe(tuple(paper.items()))
    if setting == "tuned":
        models = dict.fromkeys(row.model for row in table.rows)
        tuned = {m: tuned_values(profile, m) for m in models}
        tuned = {m: v for m, v in tuned.items() if v}
        if not tuned:
            return table
        named = "; ".join(f"{m} {describe(tuple(v.items()))}" for m, v in tuned.items())
        return dataclasses.replace(table, notes=(*table.notes, (
            f"Setting: each model's tuned values for the {profile} profile where `bench study "
            f"tuning` chose some ({_tuned_file_name()}): {named}; the other models at the "
            f"profile's. `{stem}_paper_setting.md` (`--setting paper`) has every row at the "
            f"paper's {words}.")))  # fmt: skip
    if setting != "paper":
        raise ValueError(f"--setting: expected one of {', '.join(TABLE_SETTINGS)}, got "
                         f"{setting!r}")  # fmt: skip
    rows = tuple(dataclasses.replace(row, sets=tuple(sorted({**paper, **dict(row.sets)}.items())))
                 for row in table.rows)  # fmt: skip
    return dataclasses.replace(
        table, rows=rows, file_stem=f"{stem}_paper_setting",
        caption=f"{table.caption} Every row at the paper's setting ({words}).",
        notes=(*table.notes, f"Setting: the paper's, {words} for every row (`--setting "
               f"paper`), not each model's tuned value; `{stem}.md` is the table at the "
               "tuned values (`bench study tuning`)."),
    )  # fmt: skip
