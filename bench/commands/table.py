"""`bench table N|all`: regenerate tables (and Figures 3 and 4) from FINISHED MLflow runs
(`bench.tables.regeneration`), check committed ones (`--check`) or render an export
(`--from`)."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from bench.commands.arguments import add_profile, at_least
from bench.recipe.config import PROFILES
from bench.store.runs_io import export_threads, imported_store
from bench.tables.custom import load_rows_table
from bench.tables.declarations import TABLE_SETTINGS, TABLES
from bench.tables.parallel import (
    DEFAULT_TIME_LIMIT_MIN,
    EXECUTORS,
    ParallelOptions,
    SubmissionError,
    default_jobs,
    describe_threads,
)
from bench.tables.reference import DOUBLINGS
from bench.tables.regeneration import check, regenerate
from bench.tables.render import output_suffix
from bench.tables.runbook import RowResult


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


def _which_table(args: argparse.Namespace) -> None:
    """Set `args.which` from `--rows FILE.toml` (declared for this command and rendered like
    the rest) or check it is given; ValueError otherwise."""
    if args.rows is not None:
        if args.which is not None:
            raise ValueError(f"--rows: give either a table ({args.which}) or --rows, not both")
        custom = load_rows_table(args.rows)
        TABLES[custom.number] = custom
        args.which = custom.number
    elif args.which is None:
        raise ValueError("expected a table (1..5, all, holdout) or --rows FILE.toml")


def _command(args: argparse.Namespace) -> int:
    failed: list[str] = []
    try:
        _which_table(args)
        if args.check:
            return _check_command(args)
        if args.from_dir is not None and args.threads is None:
            args.threads = export_threads(Path(args.from_dir))  # the exported runs' count
        if args.no_train and args.jobs is not None:
            raise ValueError("--jobs: nothing is trained with --no-train")
        rendering_only = args.from_dir is not None or args.no_train  # --from trains nothing
        parallel = None if rendering_only else _parallel_options(args)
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
                            train=not (args.from_dir or args.no_train), setting=args.setting,
                            reference=args.reference, doublings=args.doublings)  # fmt: skip
    except (SubmissionError, ValueError) as err:
        print(f"bench table: error: {err}", file=sys.stderr)
        return 2
    finally:
        store.close()
    if args.which in ("1", "all") and args.setting == "tuned" and not args.reference:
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
                    split=args.split, out_dir=Path(args.out), threads=args.threads,
                    setting=args.setting, reference=args.reference)  # fmt: skip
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
    add_profile(parser)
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
    parser.add_argument(
        "--setting",
        choices=TABLE_SETTINGS,
        default="tuned",
        help="tuned (default): each row at its model's tuned values for the profile "
        "(bench/recipe/tuned.toml, written by `bench study tuning`), else the profile's; "
        "paper: every row at the paper's setting (lr 1e-3), written as "
        "<out>/<profile>/tableN_paper_setting.csv and .md (no figures)",
    )
    _register_reference(parser)
    _register_modes(parser)
    _register_parallel(parser)
    parser.set_defaults(func=_command)


def _register_reference(parser: argparse.ArgumentParser) -> None:
    """`--reference` and `--doublings N`: every row as its certified reference run."""
    parser.add_argument(
        "--reference",
        action="store_true",
        help="every row as its certified reference run: trained to the profile's last "
        "reference budget (quick: 96 epochs; Table 1 (f) as many steps) and tested at each "
        "budget on the way, written as <out>/<profile>/tableN_reference.csv and .md with "
        "each row's convergence certificate and the ranking's budget curve "
        "(tableN_reference_budget_curve.csv). Without it, a row whose reference run is in "
        "the store is read from it at the profile's budget instead of being trained",
    )
    parser.add_argument(
        "--doublings",
        type=at_least(0),
        default=DOUBLINGS,
        metavar="N",
        help="with --reference: a row whose certificate fails is trained again to twice "
        f"the budget (quick: 192 epochs, then 384), at most N times (default {DOUBLINGS}; "
        "0: never); its budgets hold the shorter run's, which it reads as to the last digit",
    )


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
        "--no-train",
        action="store_true",
        help="render from the runs in the store only, training nothing: a row without a "
        "FINISHED run is missing; at --reference, each row at its longest reference with "
        "every seed",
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
