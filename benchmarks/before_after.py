"""Each committed table before and after a recomputation, row by row, as Markdown.

    python benchmarks/before_after.py --before REV [--profile quick] [--tables table1,table2]

BEFORE is the table CSV as committed at git revision REV (`git show REV:results/<profile>/
<table>.csv`); AFTER is the file in the work tree. Rows are matched by their `key`; per row:
the test R2 (mean ± sample std over seeds) before and after, the change of the mean and that
change in the old seed spreads (the old std: how far outside its own seed-to-seed noise a row
moved), and the epochs per seed with how each run stopped. A row on one side only is listed
with a dash on the other. Nothing is trained or read from a tracking store: both sides are
the committed files, which name their runs.
"""

from __future__ import annotations

import argparse
import io
import subprocess
from pathlib import Path

import pandas as pd

from bench.tables.stops import format_stops, stops_from_columns

ROOT = Path(__file__).resolve().parent.parent
TABLES = ("table1", "table1_grouped", "tableholdout_seeds1", "table2", "table3", "table4",
          "table5")  # fmt: skip
#: Columns read as text: a table of one seed per row would otherwise parse its epochs as numbers.
COLUMN_TYPES = {"key": str, "epochs_per_seed": str, "stopped_by_per_seed": str}


def committed(rev: str, path: str) -> pd.DataFrame | None:
    """The CSV at `path` as git revision `rev` has it, or None where that revision lacks it."""
    shown = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True)
    if shown.returncode != 0:
        return None
    return pd.read_csv(io.BytesIO(shown.stdout), dtype=COLUMN_TYPES)


def _r2(row) -> str:
    if row is None or pd.isna(row.get("r2")):
        return "—"
    std = row.get("r2_std")
    return f"{row['r2']:.3f}" + ("" if std is None or pd.isna(std) else f" ± {std:.3f}")


def _epochs(row) -> str:
    """The epochs per seed and how each run stopped, as the rendered table shows them."""
    if row is None or pd.isna(row.get("epochs_per_seed")):
        return "—"
    how = row.get("stopped_by_per_seed")
    stops = stops_from_columns(str(row["epochs_per_seed"]), "" if pd.isna(how) else str(how))
    return format_stops(stops)


def change(before, after) -> tuple[str, str]:
    """(after mean - before mean, that change in before's seed spreads) as text."""
    if before is None or after is None or pd.isna(before.get("r2")) or pd.isna(after.get("r2")):
        return "—", "—"
    delta = float(after["r2"]) - float(before["r2"])
    std = before.get("r2_std")
    if std is None or pd.isna(std):  # one seed: no spread to measure by
        spread = "—"
    elif std == 0:
        spread = "0" if delta == 0 else "∞"
    else:
        spread = f"{delta / float(std):+.1f}"
    return f"{delta:+.3f}", spread


def table_lines(name: str, old: pd.DataFrame | None, new: pd.DataFrame | None) -> list[str]:
    """One table's comparison: a heading and a Markdown table, or why there is none."""
    lines = [f"### {name}", ""]
    if old is None or new is None:
        side = "before" if old is None else "after"
        return [*lines, f"No {side} file: nothing to compare.", ""]
    lines += ["| Row | Method | R2 before | R2 after | change | in old spreads | epochs before "
              "| epochs after |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    old_rows = {str(r["key"]): r for r in old.to_dict("records")}
    new_rows = {str(r["key"]): r for r in new.to_dict("records")}
    for key in [*new_rows, *(k for k in old_rows if k not in new_rows)]:
        before, after = old_rows.get(key), new_rows.get(key)
        label = (after or before)["label"]
        delta, spread = change(before, after)
        lines.append(f"| {key} | {label} | {_r2(before)} | {_r2(after)} | {delta} | {spread} | "
                     f"{_epochs(before)} | {_epochs(after)} |")  # fmt: skip
    return [*lines, ""]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, metavar="REV", help="git revision of BEFORE")
    parser.add_argument("--profile", default="quick")
    parser.add_argument("--tables", default=",".join(TABLES),
                        help="comma-separated file stems (default: %(default)s)")  # fmt: skip
    args = parser.parse_args(argv)
    out = []
    for name in (t for t in args.tables.split(",") if t):
        path = f"results/{args.profile}/{name}.csv"
        current = ROOT / path
        new = pd.read_csv(current, dtype=COLUMN_TYPES) if current.is_file() else None
        out += table_lines(name, committed(args.before, path), new)
    print("\n".join(out))


if __name__ == "__main__":
    main()
