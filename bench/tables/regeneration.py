"""`bench table N|all`: regenerate tables (and Figures 3 and 4) from FINISHED MLflow runs."""

from __future__ import annotations

import argparse
import contextlib
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from bench.arguments import at_least
from bench.config import PROFILES
from bench.store.runs_io import export_threads, imported_store
from bench.tables.custom import load_rows_table
from bench.tables.declarations import PAPER_TABLES, TABLES, Table
from bench.tables.figures import write_budget_figure, write_figures
from bench.tables.parallel import (
    DEFAULT_TIME_LIMIT_MIN,
    EXECUTORS,
    ParallelOptions,
    SubmissionError,
    default_jobs,
    describe_threads,
    table_threads,
    train_missing,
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
    book: RunBook, number: str, seeds: int, folder: Path, suffix: str, started: float
) -> tuple[Path, list[RowResult]]:
    table = TABLES[number]
    results = collect(book, table, seeds)
    frame = table_frame(table, results, book.profile)
    folder.mkdir(parents=True, exist_ok=True)
    stem = table.file_stem or f"table{number}"
    csv_path = folder / f"{stem}{suffix}.csv"
    md_path = folder / f"{stem}{suffix}.md"
    frame.to_csv(csv_path, index=False)
    made = made_line(results, book, _command_text(), time.monotonic() - started)
    md_path.write_text(render_markdown(table, results, frame, book, seeds, made), encoding="utf-8")
    return md_path, results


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
    """
    started = time.monotonic()
    numbers = list(PAPER_TABLES) if table == "all" else [str(table)]
    unknown = [n for n in numbers if n not in TABLES]
    if unknown:
        raise ValueError(f"table: expected one of {[*TABLES, 'all']}, got {table!r}")
    if profile not in PROFILES:
        raise ValueError(f"--profile: unknown profile {profile!r}; known: {list(PROFILES)}")
    seeds = PROFILES[profile].seeds if seeds is None else seeds
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"--seeds: expected an integer >= 1, got {seeds!r}")
    if parallel is not None and not train:
        raise ValueError("--jobs: nothing is trained when rendering from stored runs only")
    threads = table_threads(parallel, threads, profile)
    book = RunBook(profile=profile, data=data, split=split, experiment=experiment,
                   progress=progress, threads=threads, train=train)  # fmt: skip
    check_rows(book, [TABLES[n] for n in numbers], seeds)  # before any job or training
    if parallel is not None:
        train_missing(book, [TABLES[n] for n in numbers], seeds, parallel, threads)
    folder = Path(out_dir) / profile
    suffix = output_suffix(split, seeds, PROFILES[profile].seeds)
    last = folder
    for number in numbers:
        last, results = _regenerate_table(book, number, seeds, folder, suffix, started)
        if on_table is not None:
            on_table(last, results)
    if "1" in numbers:
        write_figures(book, folder, suffix)
        write_budget_figure(book, folder, suffix)
    return folder if table == "all" else last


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
) -> bool:
    """Whether the committed `out_dir/<profile>/tableN{suffix}.csv` of Table `table` (or of
    every paper table, "all") is current: every seed's configuration hash recomputed under
    the current code and data (`run_hash`, nothing trained) and compared with the file's.
    `say` gets one line per file and per row (`current`, or `stale` and why). A row's
    `threads` column gives the count it is resolved with (else `threads`, else the default).
    """
    numbers = list(PAPER_TABLES) if table == "all" else [str(table)]
    if any(n not in TABLES for n in numbers):
        raise ValueError(f"table: expected one of {[*TABLES, 'all']}, got {table!r}")
    if profile not in PROFILES:
        raise ValueError(f"--profile: unknown profile {profile!r}; known: {list(PROFILES)}")
    seeds = PROFILES[profile].seeds if seeds is None else seeds
    suffix = output_suffix(split, seeds, PROFILES[profile].seeds)
    books: dict[int | None, RunBook] = {}

    def book(count: int | None) -> RunBook:
        if count not in books:
            books[count] = RunBook(profile=profile, data=data, split=split, experiment=None,
                                   progress=False, threads=count)  # fmt: skip
        return books[count]

    current = True
    for number in numbers:
        stem = TABLES[number].file_stem or f"table{number}"
        path = Path(out_dir) / profile / f"{stem}{suffix}.csv"
        try:
            frame = _committed_table(path)
        except ValueError as err:
            say(f"{err}")
            current = False
            continue
        say(f"{path}:")
        declared = {row.key for row in TABLES[number].rows}
        for record in frame.to_dict("records"):
            ok, text = _check_row(TABLES[number], record, book, threads)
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
    problems = []
    for seed, chash in enumerate(committed):
        if not chash:
            problems.append(f"seed {seed}: no run in the committed table")
            continue
        count = int(counts[seed]) if counts[seed].isdigit() else threads
        try:
            now, data_hash, code = book(count).current_hash(row, seed)
        except Exception as err:  # a row that no longer resolves is stale, not a crash
            problems.append(f"seed {seed}: its configuration does not resolve now "
                            f"({type(err).__name__}: {err})")  # fmt: skip
            continue
        if now != chash:
            why = _what_changed(codes[seed], code, datas[seed], data_hash)
            problems.append(f"seed {seed}: {why}")
        other = _other_kernels(kernels[seed], book(count).profile.cpu_isa)
        if other:
            problems.append(f"seed {seed}: {other}")
    return (False, f"stale ({'; '.join(problems)})") if problems else (True, "current")


def _other_kernels(recorded: str, cpu_isa: str) -> str | None:
    """Why a seed's run, trained with the CPU kernels `recorded` (its `bench.cpu_kernels`),
    is not the run its configuration gives here, or None (the same kernels, or none
    recorded: such a row is judged by its hash alone)."""
    from bench.kernels import expected

    want = expected(cpu_isa)
    if not recorded or recorded == want:
        return None
    return f"trained with other CPU kernels ({recorded}; cpu_isa={cpu_isa} computes with {want})"


def _what_changed(old_code: str, code: str, old_data: str, data: str) -> str:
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


def _parallel_options(args: argparse.Namespace) -> ParallelOptions | None:
    """`--jobs` and its companions as ParallelOptions; None for one job on this machine
    (serial, in this process). Without `--jobs`, local jobs as `default_jobs` says (one per
    usable core for a profile that fixes one thread per run). Raises ValueError, naming
    the option, for a companion without `--jobs` or a bad value."""
    given = {"--executor": args.executor, "--partition": args.partition,
             "--gpus-per-job": args.gpus_per_job, "--time-limit": args.time_limit,
             "--cpus-per-job": args.cpus_per_job}  # fmt: skip
    if args.jobs is None:
        for name, value in given.items():
            if value is not None:
                raise ValueError(f"{name}: only with --jobs K (parallel training)")
        jobs = default_jobs(args.profile)
        return ParallelOptions(jobs=jobs) if jobs > 1 else None
    if args.jobs == 1 and (args.executor or "local") == "local":
        # One local job is the serial regeneration; Slurm-only options are still refused.
        ParallelOptions(jobs=1, partition=args.partition, cpus_per_job=args.cpus_per_job)
        return None
    return ParallelOptions(
        jobs=args.jobs,
        executor=args.executor or "local",
        partition=args.partition,
        gpus_per_job=args.gpus_per_job,
        time_limit_min=DEFAULT_TIME_LIMIT_MIN if args.time_limit is None else args.time_limit,
        cpus_per_job=args.cpus_per_job,
    )


def _command(args: argparse.Namespace) -> int:
    failed: list[str] = []
    try:
        if args.rows is not None:
            if args.which is not None:
                raise ValueError(f"--rows: give either a table ({args.which}) or --rows, not both")
            custom = load_rows_table(args.rows)
            TABLES[custom.number] = custom  # declared for this command, rendered like the rest
            args.which = custom.number
        elif args.which is None:
            raise ValueError("expected a table (1..5, all, holdout) or --rows FILE.toml")
        if args.check:
            return _check_command(args)
        if args.from_dir is not None and args.threads is None:
            args.threads = export_threads(Path(args.from_dir))  # the exported runs' count
        parallel = None if args.from_dir is not None else _parallel_options(args)
        print(describe_threads(parallel, args.threads, args.profile), flush=True)
    except ValueError as err:
        print(f"bench table: error: {err}", file=sys.stderr)
        return 2

    def show(md_path: Path, results: list[RowResult]) -> None:
        print(md_path.read_text(encoding="utf-8"))
        print(f"wrote {md_path} and {md_path.with_suffix('.csv')}")
        # A skipped row (the data cannot hold it) is reported in the table, not a failure.
        failed.extend(
            f"{md_path.stem} ({r.row.key}): {r.reason}"
            for r in results
            if r.status not in ("finished", "skipped")
        )

    store = contextlib.ExitStack()  # --from DIR: a temporary store holding the export
    try:
        if args.from_dir is not None:
            store.enter_context(imported_store(Path(args.from_dir)))
        target = regenerate(args.which, profile=args.profile, data=args.data, seeds=args.seeds,
                            split=args.split, experiment=args.experiment, out_dir=Path(args.out),
                            on_table=show, threads=args.threads, parallel=parallel,
                            train=args.from_dir is None)  # fmt: skip
    except (SubmissionError, ValueError) as err:
        print(f"bench table: error: {err}", file=sys.stderr)
        return 2
    finally:
        store.close()
    if args.which in ("1", "all"):
        folder = target if args.which == "all" else target.parent
        default = PROFILES[args.profile].seeds
        suffix = output_suffix(args.split, args.seeds or default, default)
        for name in ("figure3", "figure4", "figure_budget"):
            path = folder / f"{name}{suffix}.png"
            if path.exists():
                print(f"wrote {path}")
    if failed:
        print(f"{len(failed)} row(s) without a FINISHED run:\n  " + "\n  ".join(failed))
        return 1
    return 0


def _check_command(args: argparse.Namespace) -> int:
    """`bench table N --check`: 0 when every committed row is current, else 1."""
    if args.from_dir is not None:
        raise ValueError("--check: checks the committed tables against this code; not with --from")
    current = check(args.which, profile=args.profile, data=args.data, seeds=args.seeds,
                    split=args.split, out_dir=Path(args.out), threads=args.threads)  # fmt: skip
    print("every row is current" if current else "stale or unreadable tables: render them again")
    return 0 if current else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """`bench table N|all [--profile P] [--data PATH] [--seeds N] [--split S] ...`."""
    parser = subparsers.add_parser(
        "table",
        help="regenerate a paper table from FINISHED MLflow runs (trains what is missing)",
        description="Regenerate the paper's Table N (or all, with Figures 3 and 4): trains the "
        "rows that have no FINISHED run through the harness, then writes "
        "<out>/<profile>/tableN.csv and .md with the paper's values beside ours.",
    )
    parser.add_argument(
        "which",
        nargs="?",
        choices=[*TABLES, "all"],
        help="table number, all (Tables 1-5), or holdout (held-out objects and lights)",
    )
    parser.add_argument(
        "--rows",
        default=None,
        metavar="FILE.toml",
        help="a table of your own: one row per line (key, label, model, window, settings); "
        "written as <out>/<profile>/<file stem>.csv and .md",
    )
    parser.add_argument("--profile", default="quick", choices=list(PROFILES))
    parser.add_argument("--data", default=None, help="dataset folder (default: synthetic)")
    parser.add_argument(
        "--seeds",
        type=at_least(1),
        default=None,
        help="seeds 0..N-1 per row (default: the profile's)",
    )
    parser.add_argument("--split", default="random", help="random | grouped | condition:KEY=VALUE")
    parser.add_argument(
        "--experiment", default=None, help="MLflow experiment (default visforce-<profile>)"
    )
    parser.add_argument("--out", default="results", help="output folder (default results)")
    _register_modes(parser)
    _register_parallel(parser)
    parser.set_defaults(func=_command)


def _register_modes(parser: argparse.ArgumentParser) -> None:
    """`--check`, `--from DIR` and `--threads T`: what is trained, rendered or checked."""
    parser.add_argument(
        "--check",
        action="store_true",
        help="train and write nothing: recompute each committed row's configuration hash "
        "(<out>/<profile>/tableN.csv, the file this table and split would write) under the "
        "current code and data, and print current or stale (and what changed) per row; exit "
        "1 if a row is stale or a file is missing or unreadable",
    )
    parser.add_argument(
        "--from",
        dest="from_dir",
        default=None,
        metavar="DIR",
        help="render from a `bench runs export` folder (e.g. results/<profile>/runs), "
        "imported into a temporary store, training nothing: a row without a run is missing. "
        "Default --threads: the exported runs' count",
    )
    parser.add_argument(
        "--threads",
        type=at_least(1),
        default=None,
        metavar="T",
        help="CPU threads of every run (its `threads` setting). threads is part of each run's "
        "configuration hash, so a table asks for runs with exactly this count: runs trained "
        "with another count are other runs. Default: the serial default (OMP_NUM_THREADS, "
        "else this process's cores); with --jobs K --executor local, cores // K (at least "
        "1), for the jobs and the rendering alike; with --executor slurm, --cpus-per-job "
        "(else 1). The count in use is printed first; to render such a table again (or "
        "extend it) without training anew, pass the same --threads.",
    )


def _register_parallel(parser: argparse.ArgumentParser) -> None:
    """`--jobs K [--executor local|slurm] [--partition P] [--gpus-per-job G] ...`."""
    group = parser.add_argument_group(
        "parallel training (submitit)",
        "With --jobs K, the table's configurations (rows x seeds) without a FINISHED run are "
        "first trained as submitit jobs, one `bench run` per configuration, K at a time, all "
        "logging to the same MLflow tracking store (MLFLOW_TRACKING_URI; for Slurm a shared "
        "server, and VISFORCE_CACHE on a shared filesystem); the table is then rendered from "
        "the store as without --jobs. Job logs and results are kept in "
        "$VISFORCE_CACHE/submitit/<time>-<pid>/. A failed job's rows render as failed and "
        "the command exits 1. Each local job gets --threads threads (default: the profile's "
        "fixed count, else cores // K), as its threads setting and OMP_NUM_THREADS. Local "
        "jobs start longest first, a new one as soon as one ends, and print a line per epoch; "
        "inference is timed afterwards, alone, once per architecture.",
    )
    group.add_argument(
        "--jobs", type=at_least(1), default=None, metavar="K",
        help="train the missing configurations as submitit jobs, at most K at once (default: "
        "one per usable core for a profile with one thread per run, e.g. smoke and quick; "
        "else 1). --jobs 1: one after another in this process",
    )  # fmt: skip
    group.add_argument(
        "--executor", choices=EXECUTORS, default=None,
        help="local: submitit.LocalExecutor on this machine (default); slurm: "
        "submitit.AutoExecutor(cluster='slurm'), one job array",
    )  # fmt: skip
    group.add_argument("--partition", default=None, metavar="P", help="Slurm partition")
    group.add_argument(
        "--gpus-per-job", type=at_least(0), default=None, metavar="G",
        help="GPUs per job (gpus_per_node; default: Slurm 0, local jobs see this process's GPUs)",
    )  # fmt: skip
    group.add_argument(
        "--time-limit", type=at_least(1), default=None, metavar="MIN",
        help=f"wall-clock limit per job in minutes (timeout_min; default {DEFAULT_TIME_LIMIT_MIN})",
    )  # fmt: skip
    group.add_argument(
        "--cpus-per-job", type=at_least(1), default=None, metavar="C",
        help="Slurm CPUs per job (cpus_per_task; default: the runs' --threads)",
    )  # fmt: skip
