"""A table of your own, declared in TOML: `bench table --rows my_table.toml`.

Each row is one line: its key, label, model, window and settings (`--set` keys and model
arguments), rendered like Tables 1-5 with the same run cache::

    caption = "TDL against my network"
    rows = [
      { key = "tdl", label = "TDL simplified", model = "tdl_simplified" },
      { key = "mine", label = "My network", model = "my_net", settings = { hidden = 64 } },
      { key = "mine16", label = "My network, window 16", model = "my_net", window = 16 },
    ]

(`[[rows]]` array-of-tables syntax works too.) A model of your own is loaded with
`--model-file` or an entry point, as for `bench run`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from bench.tables.declarations import INFER_B1, INFER_B32, MAE, R2, RMSE, Row, Table

ROW_KEYS = ("key", "label", "model", "window", "settings", "split")
#: The paper tables' metric columns, read as ours (no paper value beside them).
COLUMNS = tuple(
    dataclasses.replace(column, in_paper=False, **extra)
    for column, extra in (
        (RMSE, {}),
        (MAE, {}),
        (R2, {}),
        (INFER_B32, {"header": "Inference time b32 (s)"}),
        (INFER_B1, {}),
    )
)


def _toml(path: Path) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"--rows: {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"--rows: cannot read {path}: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"--rows: {path} is not valid TOML: {err}") from None


def _row(path: Path, index: int, entry: object) -> Row:
    where = f"{path}: rows[{index}]"
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected a table like {{ key = ..., model = ... }}")
    unknown = sorted(set(entry) - set(ROW_KEYS))
    missing = [k for k in ("key", "model") if k not in entry]
    if unknown or missing:
        raise ValueError(f"{where}: unknown keys {unknown}, missing {missing}; a row has "
                         f"{', '.join(ROW_KEYS)}")  # fmt: skip
    settings = entry.get("settings", {})
    window = entry.get("window", 32)
    if not isinstance(settings, dict):
        raise ValueError(f"{where}: settings must be a table, got {settings!r}")
    if isinstance(window, bool) or not isinstance(window, int):
        raise ValueError(f"{where}: window must be an integer, got {window!r}")
    key = str(entry["key"])
    return Row(key=key, label=str(entry.get("label", key)), model=str(entry["model"]),
               window=window, sets=tuple(sorted(settings.items())),
               split=entry.get("split"))  # fmt: skip


def load_rows_table(path: str | Path) -> Table:
    """The Table a TOML file declares; errors name the file and the row."""
    path = Path(path)
    document = _toml(path)
    entries = document.get("rows")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: expected a non-empty `rows` list of row tables")
    rows = tuple(_row(path, i, entry) for i, entry in enumerate(entries))
    keys = [row.key for row in rows]
    doubled = sorted({k for k in keys if keys.count(k) > 1})
    if doubled:
        raise ValueError(f"{path}: row keys must be unique; repeated: {doubled}")
    return Table(
        number=f"rows:{path.stem}",
        caption=str(document.get("caption", f"Rows of {path.name}")),
        label_header=str(document.get("label_header", "Row")),
        rows=rows,
        columns=COLUMNS,
        notes=(f"Declared in `{path.name}` (one row per configuration).",),
        in_paper=False,
        file_stem=path.stem,
    )
