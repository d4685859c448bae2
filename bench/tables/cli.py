"""`bench table N|all`: regenerate tables (and Figures 3 and 4) from FINISHED MLflow runs."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from bench.config import PROFILES
from bench.tables.declarations import TABLES
from bench.tables.figures import write_figures
from bench.tables.render import output_suffix, render_markdown, table_frame
from bench.tables.runbook import RowResult, RunBook, collect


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
    seeds: int | None = None,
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
    Markdown path and its row results as soon as that table is written. `seeds`: training
    seeds 0..seeds-1 per row, by default the profile's (`Profile.seeds`).
    """
    numbers = list(TABLES) if table == "all" else [str(table)]
    unknown = [n for n in numbers if n not in TABLES]
    if unknown:
        raise ValueError(f"table: expected one of {[*TABLES, 'all']}, got {table!r}")
    if profile not in PROFILES:
        raise ValueError(f"--profile: unknown profile {profile!r}; known: {list(PROFILES)}")
    seeds = PROFILES[profile].seeds if seeds is None else seeds
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"--seeds: expected an integer >= 1, got {seeds!r}")
    book = RunBook(
        profile=profile, data=data, split=split, experiment=experiment, progress=progress
    )
    folder = Path(out_dir) / profile
    suffix = output_suffix(split, seeds, PROFILES[profile].seeds)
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
        default = PROFILES[args.profile].seeds
        suffix = output_suffix(args.split, args.seeds or default, default)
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
    parser.add_argument(
        "--seeds", type=int, default=None, help="seeds 0..N-1 per row (default: the profile's)"
    )
    parser.add_argument("--split", default="random", help="random | grouped | condition:KEY=VALUE")
    parser.add_argument(
        "--experiment", default=None, help="MLflow experiment (default visforce-<profile>)"
    )
    parser.add_argument("--out", default="results", help="output folder (default results)")
    parser.set_defaults(func=_command)
