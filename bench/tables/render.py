"""A regenerated table as files: the CSV (`table_frame`) and the Markdown (`render_markdown`).

Generic over the declarations: every `Column` of a table gives our value (and its standard
deviation over seeds), the paper's value and the difference, the same way for every column;
a column the paper has no value for (`Column.in_paper` false) has no paper value and no
difference (none in the CSV, "—" in the Markdown).
"""

from __future__ import annotations

import math
import re
import statistics
from datetime import datetime, timezone
from typing import Any

import pandas as pd

from bench.lifecycle.speed import is_loaded
from bench.recipe.config import Profile
from bench.recipe.profiles_text import PROFILE_DESCRIPTIONS
from bench.store.tracking import experiment_name, git_commit
from bench.tables.collapse import collapse_columns, collapse_lines, collapsed_cell
from bench.tables.declarations import PAPER_DIR, TABLES, Table
from bench.tables.ranking import order_agreement
from bench.tables.reference import trained_lengths
from bench.tables.runbook import RowResult, RunBook
from bench.tables.stops import format_stops, seed_stops, stops_to_columns

_NAN = float("nan")


def load_paper_table(number: str) -> pd.DataFrame:
    """The paper's values of Table `number` as printed: the paper's headers, indexed by key."""
    path = PAPER_DIR / f"table{number}.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path}: the paper's Table {number} is missing")
    frame = pd.read_csv(path, dtype={"key": str}, na_values=["—"], keep_default_na=False)
    table = TABLES[number]
    missing = [c.header for c in table.columns if c.in_paper and c.header not in frame.columns]
    if missing or "key" not in frame.columns:
        raise ValueError(f"{path}: expected columns key, {missing}; got {list(frame.columns)}")
    frame = frame.set_index("key")
    unknown = sorted({row.key for row in table.rows} - set(frame.index))
    if unknown:
        raise ValueError(f"{path}: no paper values for Table {number}'s rows {unknown}")
    return frame


def output_suffix(split: str, seeds: int, default_seeds: int = 1) -> str:
    """File-name suffix: `""` for the paper's protocol and the profile's number of seeds,
    `_grouped`, `_seeds1` (another count), `condition:object=sponge` -> `_condition-object-sponge`."""
    parts = []
    if split != "random":
        parts.append(re.sub(r"[^A-Za-z0-9]+", "-", split).strip("-"))
    if seeds != default_seeds:
        parts.append(f"seeds{seeds}")
    return "".join(f"_{p}" for p in parts)


# --------------------------------------------------------------------------- CSV


def _record(table: Table, result: RowResult, paper: pd.DataFrame | None, profile: Profile) -> dict:
    """One CSV row: the row's identity, then per column ours, [std,] paper, diff."""
    row = result.row
    record: dict[str, Any] = {
        "key": row.key,
        "label": row.label,
        "paper_label": "" if paper is None else paper.loc[row.key, table.label_header],
        "configuration": row.describe(profile),
        "status": result.status,
        "seeds": len(result.finished),
        "training": result.training(),
        **_identity(result),
        **_seed_columns(result),
        **collapse_columns(result),
    }
    for column in table.columns:
        ours = result.values.get(column.name, _NAN)
        record[column.name] = ours
        if len(result.attempts) > 1:
            record[f"{column.name}_std"] = result.stds.get(column.name, _NAN)
        if column.in_paper:
            theirs = float(paper.loc[row.key, column.header])
            record[f"{column.name}_paper"] = theirs
            record[f"{column.name}_diff"] = ours - theirs
    if result.r2_random is not None:
        # Leakage: how much the random split flatters the row (paper protocol vs this one).
        record["r2_random"] = result.r2_random
        record["inflation"] = result.r2_random - result.values.get("r2", _NAN)
    record["error"] = result.reason
    return record


#: Per seed, in seed order, joined with ";": which run a row read and what that run was
#: (its configuration hash, code fingerprint, data hash and the CPU kernels it computed
#: with), so that a committed table names its runs and `bench table --check` can tell
#: whether the code, the data or the kernels have moved on.
IDENTITY_COLUMNS = {"run_ids": "", "config_hashes": "bench.config_hash",
                    "code_versions": "bench.code_version", "data_hashes": "bench.data_hash",
                    "cpu_kernels": "bench.cpu_kernels"}  # fmt: skip


def _identity(result: RowResult) -> dict[str, Any]:
    """The row's IDENTITY_COLUMNS and `threads` (one count, or one per seed if they differ)."""
    record = {
        name: ";".join((a.tag(tag) if tag else a.shown_id) or "" for a in result.attempts)
        for name, tag in IDENTITY_COLUMNS.items()
    }
    counts = ["" if a.threads is None else str(a.threads) for a in result.attempts]
    record["threads"] = counts[0] if len(set(counts)) == 1 else ";".join(counts)
    # Per seed, the budget its reference run was read at (empty: a run of its own).
    record["budgets_read"] = ";".join("" if a.budget is None else str(a.budget)
                                      for a in result.attempts)  # fmt: skip
    return record


def _split_line(split: str, results: list[RowResult]) -> str:
    """The header's split: the regeneration's, or "per row" where rows carry their own
    (the hold-out table: each row's `split=` is in its configuration)."""
    own = [r.row.split is not None for r in results]
    if not any(own):
        return split
    if all(own):
        return "per row (each row's `split=`, in its configuration)"
    return f"per row (each row's `split=`, in its configuration; {split} where none)"


def _newton_rmse(result: RowResult) -> list[float]:
    """The FINISHED seeds' test RMSE in newtons (`test_rmse_newton`), in seed order; empty
    when a run has none (a table read per medium, or runs logged before it existed)."""
    if result.row.medium is not None:  # the run's whole test fold is not this medium's
        return []
    values = [a.run.data.metrics.get("test_rmse_newton") for a in result.finished]
    if not values or None in values or not all(math.isfinite(v) for v in values):
        return []  # a seed without a finite value: the mean is missing (`_non_finite_lines`)
    return values


def _non_finite_lines(results: list[RowResult]) -> list[str]:
    """A header line naming each row and run whose `test_rmse_newton` is NaN or infinite."""
    named = [f"{r.row.key} (run {a.shown_id})" for r in results for a in r.finished
             if not math.isfinite(a.run.data.metrics.get("test_rmse_newton", 0.0))]  # fmt: skip
    if not named:
        return []
    return [f"- Not a finite number: test_rmse_newton of {', '.join(named)}; its row shows "
            "RMSE in newtons as missing (—)"]  # fmt: skip


def _seed_columns(result: RowResult) -> dict[str, Any]:
    """CSV columns of the narrow table: RMSE in newtons (mean and sample std over seeds),
    and per seed (";"-joined) the epochs trained and how training ended."""
    newton = _newton_rmse(result)
    stops = seed_stops(result)
    return {
        "rmse_newton": statistics.fmean(newton) if newton else _NAN,
        "rmse_newton_std": statistics.stdev(newton) if len(newton) > 1 else _NAN,
        **stops_to_columns(stops),
    }


def table_frame(table: Table, results: list[RowResult], profile: Profile) -> pd.DataFrame:
    """The CSV of a regenerated table: ours, the paper's and the difference per column."""
    paper = load_paper_table(table.number) if table.in_paper else None
    return pd.DataFrame.from_records([_record(table, r, paper, profile) for r in results])


# --------------------------------------------------------------------------- Markdown


def _cell(value: Any, number_format: str, std: Any = None, sign: bool = False) -> str:
    """A number as the Markdown shows it; "—" where there is none (NaN or absent)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    text = format(value, ("+" if sign else "") + number_format)
    if std is not None and not math.isnan(std):
        text += " ± " + format(std, number_format)
    return text


def _markdown_escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(_markdown_escape(c) for c in cells) + " |"


def _one_or_mixed(values: list[str]) -> str:
    unique = sorted({v for v in values if v})
    if not unique:
        return "unknown"
    return unique[0] if len(unique) == 1 else "mixed: " + ", ".join(unique)


def _scale_warning(profile: Profile, lengths: str | None = None) -> list[str]:
    """The header's warning for a profile other than the paper's scale; `lengths`: at the
    certified reference, the epochs its runs trained for (`trained_lengths`)."""
    if profile.name == "paper":
        return []
    described = (PROFILE_DESCRIPTIONS[profile.name] if lengths is None else
                 f"at its certified reference: every seed of a row trained with no stopping "
                 f"rule to {lengths} and tested at each budget on the way")  # fmt: skip
    return [f"> **NOT the paper's scale.** Our columns come from the reduced `{profile.name}` "
            f"profile ({described}: {profile.image_size}x{profile.image_size} images, width "
            f"{profile.width}, {lengths or f'{profile.epochs} epochs'}, batch "
            f"{profile.batch_size}). The paper's columns are the paper's own numbers, at its "
            "scale (112x112, full width, 200 epochs, 400,000 real images, an RTX 2080 Ti) and "
            "on its data. Compare trends, not digits.", ""]  # fmt: skip


def _split_hashes(results: list[RowResult]) -> str:
    """Each seed's split hash (`seed 0 4329d487, seed 1 0b1c2d3e`; mixed where rows differ)."""
    found = [(a.seed, a.run.data.tags.get("bench.split_hash", "")[:8]) for r in results
             for a in r.finished]  # fmt: skip
    return ", ".join(f"seed {s} {_one_or_mixed([h for t, h in found if t == s])}"
                     for s in sorted({t for t, _ in found})) or "no run"  # fmt: skip


def _header(table: Table, results: list[RowResult], book: RunBook, seeds: int) -> list[str]:
    """What the numbers are: profile, data, split, seeds, device, commits, notes."""
    profile = book.profile
    runs = [a.run for r in results for a in r.finished]

    def tag(name: str) -> str:
        return _one_or_mixed([run.data.tags.get(name, "") for run in runs])

    lines = [f"# Table {table.number} ({profile.name} profile): {table.caption}", ""]
    lengths = trained_lengths(runs) if getattr(book, "reference", False) else None
    lines += _scale_warning(profile, lengths)
    lines += [
        f"- Profile: `{profile.name}` (image {profile.image_size}, width {profile.width}, "
        f"batch {profile.batch_size}, lr {profile.lr}, schedule {profile.schedule}, target "
        f"stride {profile.target_stride}, precision {profile.amp}); training stops when "
        + (
            f"validation MSE has not improved by more than {profile.min_delta} for "
            f"{profile.patience} epochs (the rule) or after {profile.epochs} epochs (the budget)"
            if profile.patience and lengths is None
            else f"its budget of {lengths or f'{profile.epochs} epochs'} is spent (no stopping "
            "rule)"
        ),
        f"- Dataset: {tag('bench.data_name')} (hash {tag('bench.data_hash')})",
        f"- Split: {_split_line(book.split, results)} (protocol tag {tag('bench.split')}; "
        f"seed s trains every row on split s: {_split_hashes(results)})",
        f"- Seeds: {seeds} ({', '.join(str(s) for s in range(seeds))})"
        + ("; values are mean ± sample standard deviation over seeds" if seeds > 1 else ""),
        f"- Device: {tag('bench.device')}; torch {tag('bench.torch_version')}; CPU threads "
        f"{tag('bench.threads')} (part of each run's configuration); host CPU "
        f"{tag('bench.timing_cpu')}",
        f"- CPU kernels: {tag('bench.cpu_kernels')}; libraries: {tag('bench.libraries')}",
        f"- Date: {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- Code commit: runs {tag('bench.git_commit')}; table rendered at {git_commit()}",
        f"- MLflow: tracking URI `{_tracking_uri()}`, experiment "
        f"`{experiment_name(profile.name, book.experiment)}`",
    ]
    lines += [f"- {column.note}" for column in table.columns if column.note]
    lines += _timing_line(results, runs)
    lines += _noise_floor_line(runs)
    lines.append(
        "- Diff = ours - paper. Only FINISHED MLflow runs enter the table."
        if table.in_paper
        else "- A table of ours: the paper has no such table. Only FINISHED MLflow runs enter it."
    )
    lines += [f"- {note}" for note in table.notes]
    return lines + collapse_lines(results, book)


#: Marks an inference time measured with a load average above one per core.
LOADED_MARK = "†"


def _loaded(result: RowResult) -> bool:
    return any(is_loaded(a.run.data.tags) for a in result.finished)


def _timing_line(results: list[RowResult], runs: list) -> list[str]:
    """Where and under what load the inference times were measured (`bench.lifecycle.speed`)."""
    timed = [run for run in runs if "bench.timing_key" in run.data.tags]
    if not timed:
        return []
    loads = [float(run.data.tags.get(f"bench.timing_load_{when}", 0) or 0)
             for run in timed for when in ("before", "after")]  # fmt: skip
    cpu = _one_or_mixed([run.data.tags.get("bench.timing_cpu", "") for run in timed])
    line = (f"- Inference timing: measured alone, once per architecture, on {cpu}; load "
            f"average {max(loads):.2f} at most")  # fmt: skip
    loaded = [r.row.key for r in results if _loaded(r)]
    if loaded:
        line += (f"; {LOADED_MARK} rows {', '.join(loaded)} were timed with a load average "
                 "above one per core: their times are not reliable")  # fmt: skip
    untimed = len(runs) - len(timed)
    if untimed:
        line += f"; {untimed} run(s) record no timing tags (timed before they were kept)"
    return [line]


def _noise_floor_line(runs: list) -> list[str]:
    """The synthetic data's noise floor (meta.json): the best R2 the load-cell noise allows."""
    meta = _synthetic_meta(runs[0]) if runs else None
    floor = (meta or {}).get("noise_floor", {})
    if "r2" not in floor:
        return []
    return [f"- Noise floor of the synthetic data (meta.json): R2 {floor['r2']:.4f}, "
            f"MSE {floor.get('mse', float('nan')):.5f} on normalised force; no model can do "
            "better given the load-cell noise."]  # fmt: skip


def _synthetic_meta(run) -> dict | None:
    """meta.json of the synthetic dataset a run trained on, or None (real data)."""
    import json

    from bench.data.reference import dataset_path, parse_reference

    data = run.data.params.get("data", "")
    try:
        if parse_reference(data) is None:
            return None
        path = dataset_path(data, progress=False)
        return json.loads((path / "meta.json").read_text())
    except Exception:  # the floor is context, not a result: leave it out when unreadable
        return None


def _tracking_uri() -> str:
    """The tracking URI without this machine's paths: `sqlite:///mlflow.db`, or a server's
    scheme, host and port."""
    from urllib.parse import urlsplit

    import mlflow

    uri = mlflow.get_tracking_uri()
    if uri.startswith("sqlite:"):
        return "sqlite:///" + uri.rsplit("/", 1)[-1]
    parts = urlsplit(uri)
    return f"{parts.scheme}://{parts.hostname or ''}" + (f":{parts.port}" if parts.port else "")


def _values_table(table: Table, results: list[RowResult], frame: pd.DataFrame) -> list[str]:
    """The table itself: per column ours (± std), the paper's and the difference."""
    head = ["Row", table.label_header, "Status", "Training"]
    for column in table.columns:
        head += (
            [column.header, f"{column.header} paper", "Diff"]
            if column.in_paper
            else [column.header]
        )
    leakage = "inflation" in frame.columns
    if leakage:
        head += ["R2 random split", "Inflation (R2 random - R2 here)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for result, (_, record) in zip(results, frame.iterrows()):
        status = result.status + (": " + result.reason if result.reason else "")
        cells = [result.row.key, result.row.label, status, result.training()]
        mark = LOADED_MARK if _loaded(result) else ""
        for column in table.columns:
            name, number_format = column.name, column.number_format
            collapsed = collapsed_cell(result) if name == "r2" else None  # not a result
            cell = collapsed or _cell(record[name], number_format, record.get(f"{name}_std"))
            timing = column.metric.startswith("infer_") and cell not in ("—", "")
            cells.append(cell + mark if timing else cell)
            if column.in_paper:  # a collapsed row's R2 differs from the paper's by no result
                diff = _NAN if collapsed else record[f"{name}_diff"]
                cells += [_cell(record[f"{name}_paper"], number_format),
                          _cell(diff, number_format, sign=True)]  # fmt: skip
        if leakage:
            cells += [_cell(record["r2_random"], ".4f"),
                      _cell(record["inflation"], ".4f", sign=True)]  # fmt: skip
        lines.append(_markdown_row(cells))
    return lines


def _summary_table(table: Table, results: list[RowResult], frame: pd.DataFrame) -> list[str]:
    """The answer at a glance: per row R2 and RMSE (mean ± std), the paper's R2, how each
    seed's training ended and the inference time; every other number follows it."""
    names = {column.name: column for column in table.columns}
    r2 = names.get("r2")
    newton = all(_newton_rmse(r) for r in results if r.finished) and any(
        r.finished for r in results
    )
    rmse_name, rmse_head = ("rmse_newton", "RMSE (N)") if newton else ("rmse", "RMSE")
    show_rmse = newton or "rmse" in names
    paper_r2 = r2 is not None and r2.in_paper
    timing = "infer_s" in names
    head = ["Row", table.label_header, *([r2.header] if r2 is not None else [])]
    head += ([rmse_head] if show_rmse else []) + (["R2 paper"] if paper_r2 else [])
    head += ["Epochs per seed (how it stopped)"]
    head += ["Inference (ms/sample, batch 32)"] if timing else []
    lines = [_markdown_row(head), "|" + "---|" * len(head)]
    for result, (_, record) in zip(results, frame.iterrows()):
        cells = [result.row.key, result.row.label]
        if r2 is not None:
            cells.append(collapsed_cell(result) or _cell(record["r2"], ".3f", record.get("r2_std")))
        if show_rmse:
            cells.append(_cell(record[rmse_name], ".3f", record.get(f"{rmse_name}_std")))
        if paper_r2:
            cells.append(_cell(record["r2_paper"], ".3f"))
        stops, why = seed_stops(result), (f": {result.reason}" if result.reason else "")
        cells.append(format_stops(stops) if stops else result.status + why)
        if timing:
            cell = _cell(record["infer_s"] * 1000, ".2f")
            cells.append(cell + (LOADED_MARK if _loaded(result) and cell != "—" else ""))
        lines.append(_markdown_row(cells))
    return lines


def _separation_line(results: list[RowResult], seeds: int) -> list[str]:
    """One sentence: which neighbouring rows (in mean R2 order) the seeds cannot separate,
    i.e. whose order holds in fewer than all of their common seeds."""
    pairs = order_agreement(results) if seeds > 1 else []
    if not pairs:
        return []
    close = [f"({u}) from ({d}) ({h} of {n})" for u, d, h, n in pairs if h < n]
    if not close:
        return [f"Every neighbouring pair of rows, in mean R2 order, keeps its order in all "
                f"{seeds} seeds.", ""]  # fmt: skip
    return [f"The seeds cannot separate {_join(close)}: in R2 order, each pair keeps its "
            f"order in fewer than {seeds} of {seeds} seeds.", ""]  # fmt: skip


def _join(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " or " + items[-1]


def _order_lines(results: list[RowResult], seeds: int) -> list[str]:
    """For each pair of neighbouring rows in R2 order, in how many seeds the order holds."""
    pairs = order_agreement(results) if seeds > 1 else []
    if not pairs:
        return []
    lines = ["## Does the order hold seed by seed?", "",
             "Rows in descending mean R2; for each neighbouring pair, the seeds in which the "
             "upper row's R2 is above the lower row's.", ""]  # fmt: skip
    for upper, lower, holds, common in pairs:
        lines.append(f"- ({upper}) above ({lower}): {holds} of {common} seeds")
    return [*lines, ""]


def _runs_table(results: list[RowResult], book: RunBook) -> list[str]:
    """Every row's configuration hash and MLflow run id per seed, reused or trained now, or
    why it has none."""
    lines = [
        "## Runs",
        "",
        "| Row | Configuration | Seed | Configuration hash | MLflow run id | Status |",
        "|---|---|---|---|---|---|",
    ]
    for result in results:
        if result.skipped is not None:  # no run was asked for: no seed, hash or run id
            dashes = ["—"] * (lines[2].count("|") - 4)  # the columns between these cells
            configuration = f"`{result.row.describe(book.profile)}`"
            state = f"skipped: {result.skipped}"
            lines.append(_markdown_row([result.row.key, configuration, *dashes, state]))
        for attempt in result.attempts:
            if attempt.run is not None:
                now = not attempt.reused or attempt.trained_since(book.started_ms)
                state = "FINISHED, trained now" if now else "FINISHED, reused"
            else:
                state = f"{'missing' if attempt.missing else 'failed'}: {attempt.error}"
            configuration = f"`{result.row.describe(book.profile)}`"
            cells = [result.row.key, configuration, str(attempt.seed),
                     attempt.tag("bench.config_hash") or "—", attempt.shown_id or "—"]  # fmt: skip
            lines.append(_markdown_row([*cells, state]))
    return [*lines, "", "An imported run (`bench runs import`) is named by its original id. "
            "`bench table N --check` recomputes every configuration hash under the current "
            "code and data, training nothing."]  # fmt: skip


def made_line(results: list[RowResult], book: RunBook, command: str, wall_s: float) -> str:
    """The `made` line of `render_markdown`: the command, its wall time so far, and how many
    of the table's runs it trained (started after it began) or reused."""
    attempts = {a.shown_id: a for r in results for a in r.finished}
    trained = sum(a.trained_since(book.started_ms) for a in attempts.values())
    reused = len(attempts) - trained
    return (f"`{command}`, {wall_s / 60:.1f} min wall time from its start to this file, "
            f"which trained {trained} of the table's {len(attempts)} runs and reused "
            f"{reused or 'none'}")  # fmt: skip


def render_markdown(
    table: Table,
    results: list[RowResult],
    frame: pd.DataFrame,
    book: RunBook,
    seeds: int,
    made: str | None = None,
) -> str:
    """The Markdown of a regenerated table: what the numbers are, the answer at a glance,
    every number, the run ids. `made`: a header line saying which command wrote it and in
    how long."""
    lines = _header(table, results, book, seeds)
    lines += [f"- Made by: {made}"] if made else []
    lines += _non_finite_lines(results)
    lines += ["", *_summary_table(table, results, frame), ""]
    lines += _separation_line(results, seeds)
    lines += ["## All numbers", "", "Ours (mean ± sample std over seeds), the paper's and the "
              "difference per column; `" + f"{table.file_stem or f'table{table.number}'}"
              ".csv` keeps them unrounded.", ""]  # fmt: skip
    lines += [*_values_table(table, results, frame), ""]
    lines += _order_lines(results, seeds)
    lines += _runs_table(results, book)
    return "\n".join(lines) + "\n"
