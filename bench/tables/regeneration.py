"""Tables (and Figures 3 and 4) regenerated from FINISHED MLflow runs, and committed tables
checked against the current code and data: what `bench table N|all` does
(`bench.commands.table`)."""

from __future__ import annotations

import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from bench.recipe.config import PROFILES
from bench.tables.declarations import PAPER_TABLES, TABLE_SETTINGS, TABLES, Table, at_setting
from bench.tables.figures import write_budget_figure, write_figures
from bench.tables.parallel import (
    ParallelOptions,
    table_threads,
    train_missing,
)
from bench.tables.reference import (
    DOUBLINGS,
    certificate_columns,
    chosen_budget,
    reference_lines,
    table_curve,
)
from bench.tables.render import made_line, output_suffix, render_markdown, table_frame
from bench.tables.runbook import RowResult, RunBook, check_rows, collect


def _command_text() -> str:
    """The command line that is regenerating a table, as a user would type it."""
    program = Path(sys.argv[0]).name if sys.argv else ""
    if program in ("bench", "__main__.py"):
        return " ".join(["bench", *map(shlex.quote, sys.argv[1:])])
    return "bench.tables.regenerate()"


def _regenerate_table(
    book: RunBook, table: Table, seeds: int, folder: Path, suffix: str, started: float
) -> tuple[Path, list[RowResult]]:
    results = collect(book, table, seeds)
    frame = table_frame(table, results, book.profile)
    folder.mkdir(parents=True, exist_ok=True)
    stem = table.file_stem or f"table{table.number}"
    csv_path = folder / f"{stem}{suffix}.csv"
    md_path = folder / f"{stem}{suffix}.md"
    extra: list[str] = []
    if book.reference:  # each row's certificate, and the budget curve of the ranking
        certificates = pd.DataFrame.from_records(certificate_columns(book, results))
        frame = pd.concat([frame, certificates], axis=1)
        curve = table_curve(book, results)
        extra = reference_lines(book, results, curve)
        if curve:
            chosen = chosen_budget(curve)
            pd.DataFrame.from_records([
                {"epochs": c["epochs"], "tau_means": c["tau_means"],
                 "tau_per_seed": ";".join(f"{t:.6g}" for t in c["tau_per_seed"]),
                 "rows": c["rows"], "chosen": c["epochs"] == chosen,
                 "uncertified": ";".join(c.get("uncertified", []))} for c in curve
            ]).to_csv(folder / f"{stem}{suffix}_budget_curve.csv", index=False)  # fmt: skip
    frame.to_csv(csv_path, index=False)
    made = made_line(results, book, _command_text(), time.monotonic() - started)
    text = render_markdown(table, results, frame, book, seeds, made)
    md_path.write_text(text + "\n".join(extra) + ("\n" if extra else ""), encoding="utf-8")
    return md_path, results


def _tables_at(table: str, profile: str, setting: str) -> tuple[list[str], list[Table]]:
    """The numbers `table` ("1".."5", "holdout" or "all") stands for and those tables at
    `setting` for `profile` (`at_setting`); ValueError naming a bad argument."""
    numbers = list(PAPER_TABLES) if table == "all" else [str(table)]
    if any(n not in TABLES for n in numbers):
        raise ValueError(f"table: expected one of {[*TABLES, 'all']}, got {table!r}")
    if profile not in PROFILES:
        raise ValueError(f"--profile: unknown profile {profile!r}; known: {list(PROFILES)}")
    if setting not in TABLE_SETTINGS:
        raise ValueError(f"--setting: expected one of {', '.join(TABLE_SETTINGS)}, got "
                         f"{setting!r}")  # fmt: skip
    return numbers, [at_setting(TABLES[n], setting, profile) for n in numbers]


def _seeds(profile: str, seeds: int | None) -> int:
    """`--seeds` (default: the profile's), an integer >= 1; ValueError naming it."""
    seeds = PROFILES[profile].seeds if seeds is None else seeds
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"--seeds: expected an integer >= 1, got {seeds!r}")
    return seeds


def regenerate(
    table: str,
    *,
    profile: str = "quick",
    data: str | None = None,
    seeds: int | None = None,
    split: str = "random",
    experiment: str | None = None,
    out_dir: Path = Path("results"),
    progress: bool = True,
    on_table: Callable[[Path, list[RowResult]], None] | None = None,
    threads: int | None = None,
    parallel: ParallelOptions | None = None,
    train: bool = True,
    setting: str = "tuned",
    reference: bool = False,
    doublings: int = DOUBLINGS,
) -> Path:
    """Train the missing rows of Table `table` ("1".."5" or "all") and write its files.

    Files go to `out_dir/<profile>/`: `tableN{suffix}.csv` and `.md` (suffix from the split
    and the number of seeds, see `output_suffix`); Table 1 and "all" also write
    `figure3{suffix}.png` and `figure4{suffix}.png` from the Table 1 (h) run. Returns the
    Markdown file of the table, or the folder for "all". `on_table` is called with each
    Markdown path and its row results as soon as that table is written. `seeds`: training
    seeds 0..seeds-1 per row, by default the profile's (`Profile.seeds`).

    `threads`: every run's `threads` setting, which is part of its configuration hash (None:
    the harness's default, `default_threads()`). `parallel`: first train the configurations
    without a FINISHED run as submitit jobs (`bench.tables.parallel`), then render as above,
    which then reuses their runs; without `threads`, K local jobs use `cores // K` each, and
    so does the rendering (`table_threads`). `train=False`: train nothing, only look runs up
    (`bench.lifecycle.identity.find_run`); a row without a FINISHED run renders as missing.
    `setting` (`TABLE_SETTINGS`): "tuned", each row at its model's tuned values; "paper",
    every row at the paper's (`at_setting`), written as `tableN_paper_setting{suffix}.*`
    and without the figures, which are the tuned Table 1 (h) run's. `reference`: every row
    is its reference run (`bench.tables.reference`), trained to the profile's last reference
    budget, as `tableN_reference{suffix}.*` with its certificates and the budget curve,
    doubled up to `doublings` times where a certificate fails (`reference_doublings`)."""
    started = time.monotonic()
    numbers, tables = _tables_at(table, profile, setting)
    seeds = _seeds(profile, seeds)
    if parallel is not None and not train:
        raise ValueError("--jobs: nothing is trained when rendering from stored runs only")
    threads = table_threads(parallel, threads, profile)
    book = RunBook(profile=profile, data=data, split=split, experiment=experiment, progress=progress,
                   threads=threads, train=train, reference=reference,
                   doublings=doublings if reference else 0, seeds=seeds)  # fmt: skip
    check_rows(book, tables, seeds)  # before any job or training
    if train:
        _train(book, tables, seeds, parallel, threads)
    folder = Path(out_dir) / profile
    suffix = output_suffix(split, seeds, PROFILES[profile].seeds) + ("_reference" * reference)
    last = _write_tables(book, tables, seeds, folder, suffix, started, on_table)
    if "1" in numbers and setting == "tuned" and not reference:
        write_figures(book, folder, suffix)
        write_budget_figure(book, folder, suffix)
    return folder if table == "all" else last


def _write_tables(book, tables, seeds, folder, suffix, started, on_table) -> Path:
    """Write each table's files (`_regenerate_table`), calling `on_table` after each; the
    last Markdown file (the folder where there is none)."""
    last = folder
    for table_at in tables:
        last, results = _regenerate_table(book, table_at, seeds, folder, suffix, started)
        if on_table is not None:
            on_table(last, results)
    return last


def _train(book: RunBook, tables: list[Table], seeds: int, parallel, threads) -> None:
    """Train what the tables lack before they render: as jobs (`parallel`), or here where a
    reference row may be doubled (the rendering trains the rest); then, at the reference,
    once more for each row whose certificate failed, at twice its budget (`RunBook.deepen`)."""
    while True:
        if parallel is not None:
            train_missing(book, tables, seeds, parallel, threads)
        elif book.doublings:
            for table in tables:
                collect(book, table, seeds)
        if not book.doublings or not book.deepen():
            return


def check(
    table: str,
    *,
    profile: str = "quick",
    data: str | None = None,
    seeds: int | None = None,
    split: str = "random",
    out_dir: Path = Path("results"),
    threads: int | None = None,
    say: Callable[[str], None] = print,
    setting: str = "tuned",
    reference: bool = False,
) -> bool:
    """Whether the committed `out_dir/<profile>/tableN{suffix}.csv` of Table `table` (or of
    every paper table, "all") is current: every seed's configuration hash recomputed under
    the current code and data (`run_hash`, nothing trained) and compared with the file's.
    `say` gets one line per file and per row (`current`, or `stale` and why). A row's
    `threads` column gives the count it is resolved with (else `threads`, else the default).
    `setting`: the table at that setting (`at_setting`), its own file and rows; `reference`:
    the table at its reference (`tableN_reference{suffix}.csv`).
    """
    numbers, tables = _tables_at(table, profile, setting)
    seeds = _seeds(profile, seeds)
    suffix = output_suffix(split, seeds, PROFILES[profile].seeds) + ("_reference" * reference)
    books: dict[int | None, RunBook] = {}

    def book(count: int | None) -> RunBook:
        if count not in books:
            books[count] = RunBook(profile=profile, data=data, split=split, experiment=None,
                                   progress=False, threads=count, reference=reference)  # fmt: skip
        return books[count]

    current = True
    for number, table_at in zip(numbers, tables):
        stem = table_at.file_stem or f"table{number}"
        path = Path(out_dir) / profile / f"{stem}{suffix}.csv"
        try:
            frame = _committed_table(path)
        except ValueError as err:
            say(f"{err}")
            current = False
            continue
        say(f"{path}:")
        declared = {row.key for row in table_at.rows}
        for record in frame.to_dict("records"):
            ok, text = _check_row(table_at, record, book, threads)
            say(f"  {record['key']}: {text}")
            current = current and ok
        for key in sorted(declared - set(frame["key"])):
            say(f"  {key}: stale (declared, but not in the committed table)")
            current = False
    return current


def _committed_table(path: Path) -> pd.DataFrame:
    """A committed table CSV as strings ("" where empty); ValueError naming the file."""
    if not path.is_file():
        raise ValueError(f"{path}: missing (no committed table to check)")
    try:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    except (OSError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise ValueError(f"{path}: unreadable ({type(err).__name__}: {err})") from None
    for column in ("key", "config_hashes"):
        if column not in frame.columns:
            raise ValueError(f"{path}: unreadable: no {column} column (a table rendered before "
                             "tables recorded their configuration hashes; render it again)")  # fmt: skip
    return frame


def _per_seed(text: str, seeds: int) -> list[str]:
    """A per-seed column (";"-joined) as `seeds` values; one value stands for every seed."""
    values = (text or "").split(";")
    if len(values) == seeds:
        return values
    return values * seeds if len(values) == 1 else [""] * seeds


def _check_row(
    table: Table, record: dict, book: Callable[[int | None], RunBook], threads: int | None
) -> tuple[bool, str]:
    """(current, `current` or `stale (...)`) of one committed row."""
    try:
        row = table.row(record["key"])
    except KeyError:
        return False, f"stale (Table {table.number} declares no such row now)"
    if record.get("status") == "skipped":  # no run by design: current while the data agrees
        why = book(threads).skip_reason(row)
        return (True, f"current (skipped: {why})") if why else (
            False, "stale (committed as skipped, but the data holds the row now)")  # fmt: skip
    committed = record["config_hashes"].split(";")
    seeds = len(committed)
    codes = _per_seed(record.get("code_versions", ""), seeds)
    datas = _per_seed(record.get("data_hashes", ""), seeds)
    counts = _per_seed(record.get("threads", ""), seeds)
    kernels = _per_seed(record.get("cpu_kernels", ""), seeds)
    read = _per_seed(record.get("budgets_read", ""), seeds)  # from a reference run, at a budget
    problems = []
    for seed, chash in enumerate(committed):
        if not chash:
            problems.append(f"seed {seed}: no run in the committed table")
            continue
        count = int(counts[seed]) if counts[seed].isdigit() else threads
        try:
            budget = int(read[seed]) if read[seed].isdigit() else None
            now, data_hash, code = _current_hash(book(count), row, seed, budget, chash)
        except Exception as err:  # a row that no longer resolves is stale, not a crash
            problems.append(f"seed {seed}: its configuration does not resolve now "
                            f"({type(err).__name__}: {err})")  # fmt: skip
            continue
        if now != chash:
            why = what_changed(codes[seed], code, datas[seed], data_hash)
            problems.append(f"seed {seed}: {why}")
        other = other_kernels(kernels[seed], book(count).profile.cpu_isa)
        if other:
            problems.append(f"seed {seed}: {other}")
    return (False, f"stale ({'; '.join(problems)})") if problems else (True, "current")


def _current_hash(book: RunBook, row, seed: int, budget: int | None, committed: str):
    """`RunBook.current_hash` of a committed row's seed: of its reference run where it is read
    from one or is one, at the level of doubling that matches `committed` (else the first)."""
    if budget is None and not book.reference:
        return book.current_hash(row, seed)
    first = book.current_hash(row, seed, budget, 0)
    if first[0] == committed:
        return first
    for doublings in range(1, DOUBLINGS + 1):
        found = book.current_hash(row, seed, budget, doublings)
        if found[0] == committed:
            return found
    return first


def other_kernels(recorded: str, cpu_isa: str) -> str | None:
    """Why a seed's run, trained with the CPU kernels `recorded` (its `bench.cpu_kernels`),
    is not the run its configuration gives here, or None (the same kernels, or none
    recorded: such a row is judged by its hash alone)."""
    from bench.recipe.kernels import expected

    want = expected(cpu_isa)
    if not recorded or recorded == want:
        return None
    return f"trained with other CPU kernels ({recorded}; cpu_isa={cpu_isa} computes with {want})"


def what_changed(old_code: str, code: str, old_data: str, data: str) -> str:
    """Why a configuration hash moved, as far as the committed row tells."""
    changed = []
    if old_code and old_code != code:
        changed.append(f"code fingerprint changed ({old_code} -> {code})")
    if old_data and old_data != data:
        changed.append(f"data hash changed ({old_data[:12]} -> {data[:12]})")
    if changed:
        return ", ".join(changed)
    if old_code and old_data:
        return "configuration changed (same code fingerprint and data)"
    return "configuration hash changed (the table records no code version or data hash)"
