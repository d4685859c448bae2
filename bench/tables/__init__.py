"""The paper's Tables 1-5, regenerated from FINISHED MLflow runs (`bench table N|all`).

In the spirit of benchopt, the benchmark is declarations and the machinery is generic
(docs/architecture.md "Runs, cache, tables"):

- `bench.tables.declarations`: the tables as data -- `Row`, `Column`, `Table`, `TABLES`,
  `FIGURE_ROW`, the paper's constants, Table 4 as its `SlowFastSetting`s;
- `bench.tables.runbook`: `RunBook`, `collect` -- one harness call per configuration, the
  FINISHED runs read back, the Table 3 medium cross-check;
- `bench.tables.render`: `table_frame` (the CSV) and `render_markdown`, the paper's value
  beside ours; `bench.tables.figures`: Figures 3 and 4;
- `bench.tables.regeneration`: `regenerate` and `check` (the command: `bench.commands.table`).

Every name is re-exported here, so `from bench.tables import X` works for all of them.
"""

from bench.tables.declarations import (
    FIGURE_ROW,
    INFER_B1,
    INFER_B32,
    MAE,
    MEDIA,
    MSE,
    PAPER_BATCH_SIZE,
    PAPER_DIR,
    PAPER_FINAL_TDL,
    R2,
    RMSE,
    TABLE4_SETTINGS,
    TABLES,
    Column,
    Row,
    SlowFastSetting,
    Table,
    format_setting,
    medium_column,
    table4_row,
)
from bench.tables.figures import write_figures
from bench.tables.regeneration import regenerate
from bench.tables.render import load_paper_table, output_suffix, render_markdown, table_frame
from bench.tables.runbook import Attempt, RowResult, RunBook, check_medium, collect

__all__ = [
    "FIGURE_ROW",
    "INFER_B1",
    "INFER_B32",
    "MAE",
    "MEDIA",
    "MSE",
    "PAPER_BATCH_SIZE",
    "PAPER_DIR",
    "PAPER_FINAL_TDL",
    "R2",
    "RMSE",
    "TABLE4_SETTINGS",
    "TABLES",
    "Attempt",
    "Column",
    "Row",
    "RowResult",
    "RunBook",
    "SlowFastSetting",
    "Table",
    "check_medium",
    "collect",
    "format_setting",
    "load_paper_table",
    "medium_column",
    "output_suffix",
    "regenerate",
    "render_markdown",
    "table4_row",
    "table_frame",
    "write_figures",
]
