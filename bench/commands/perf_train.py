"""`bench perf train`: the command of the training cost model (`bench.tables.cost`): its
arguments, each checked before anything is measured, and the file `--write` writes."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from bench.commands.arguments import add_profile, at_least
from bench.lifecycle.host import available_cores, load_average
from bench.tables.cost import observed_rates, plan_tables, render


def _checked(args: argparse.Namespace) -> tuple[dict, list[str], list[str] | None, Path | None]:
    """(sets, tables, models, the file `--write` writes) of `bench perf train`, each checked
    before anything is measured; a ValueError naming the argument otherwise."""
    from bench.recipe.config import parse_sets
    from bench.registry import list_models
    from bench.tables.declarations import PAPER_TABLES, TABLES

    sets = parse_sets(args.set)
    tables = [t.strip() for t in args.tables.split(",") if t.strip()]
    tables = list(PAPER_TABLES) if tables == ["all"] else tables
    unknown = [t for t in tables if t not in TABLES]
    if unknown or not tables:
        raise ValueError(f"--tables: unknown table(s) {unknown}; known: {list(TABLES)}")
    models = [m.strip() for m in args.models.split(",") if m.strip()] if args.models else None
    missing = sorted(set(models or ()) - set(list_models()))
    if missing:
        raise ValueError(f"--models: no such model {', '.join(missing)}; see `bench list`")
    if args.data is not None and not Path(args.data).is_dir():
        raise ValueError(f"--data {args.data}: no such dataset folder")
    out = None
    if args.write:
        name = args.write_name or "cost.md"
        if Path(name).name != name or not name.endswith(".md"):
            raise ValueError(f"--write-name {name!r}: expected a file name ending in .md "
                             "(it is written in <out>/<profile>/)")  # fmt: skip
        out = Path(args.out) / args.profile / name
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ValueError(f"--out {args.out}: cannot be written ({err.strerror})") from None
        if not os.access(out.parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
            raise ValueError(f"--out {args.out}: {out} cannot be written (permission denied)")
    return sets, tables, models, out


def run_command(args: argparse.Namespace) -> int:
    from bench.recipe.config import PROFILES

    try:
        sets, tables, models, out = _checked(args)
        seeds = args.seeds or PROFILES[args.profile].seeds
        jobs = args.jobs or available_cores()
        before = load_average()
        plan = plan_tables(tables, profile=args.profile, seeds=seeds, jobs=jobs, sets=sets,
                           data=args.data, models=models, expected_epochs=args.expected_epochs,
                           repeats=args.repeats, say=lambda m: print(m, file=sys.stderr, flush=True),
                           reference=args.reference, doublings=args.doublings)  # fmt: skip
        after = load_average()
    except ValueError as err:
        print(f"bench perf train: error: {err}", file=sys.stderr)
        return 2
    settings = _settings(args.profile, sets, data=args.data)
    settings["expected_epochs"] = args.expected_epochs
    settings["reference"], settings["doublings"] = args.reference, args.doublings
    text = render(plan, settings=settings, load=(before, after),
                  observed=observed_rates(plan, plan.configs))  # fmt: skip
    print(text)
    if out is not None:
        sweep = out.parent / "sweep.md"
        if sweep.exists():  # the sizing sweep behind the profile (benchmarks/profile_sweep.py)
            text += "\n" + sweep.read_text(encoding="utf-8").replace("# ", "## ", 1)
        out.write_text(text, encoding="utf-8")
        print(f"wrote {out}", file=sys.stderr)
    return 0


def _settings(profile: str, sets: dict, *, data: str | None) -> dict:
    """The profile's settings with `sets` applied, as a run of it resolves them."""
    from bench.lifecycle.harness import resolve_config

    config = resolve_config("resnet50", profile=profile, data=data, sets=dict(sets))
    return config.to_dict()


def register(perf_subparsers: argparse._SubParsersAction) -> None:
    """`bench perf train [--profile P] [--tables 1,2] [--models a,b] [--set k=v] ...`."""
    parser = perf_subparsers.add_parser(
        "train",
        help="seconds per training step of each table model, and each table's predicted time",
        description="Measure, alone and one configuration at a time, each table "
        "configuration's training step (bare, and through the recipe with loading and "
        "augmentation) and evaluation batch at the profile's settings, then predict each "
        "run's and each table's wall time on --jobs parallel one-thread processes. Writes "
        "<out>/<profile>/cost.md with --write.",
    )

    add_profile(parser)
    parser.add_argument(
        "--tables", default="1,2",
        help="comma-separated tables, or all (default 1,2: every model of the paper)",
    )  # fmt: skip
    parser.add_argument("--models", default=None, help="only these models (comma-separated)")
    parser.add_argument("--data", default=None, help="dataset folder (default: synthetic)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="a setting for every run, as bench run --set (e.g. image_size=32)",
    )  # fmt: skip
    parser.add_argument("--seeds", type=at_least(1), default=None, help="default: the profile's")
    parser.add_argument(
        "--jobs", type=at_least(1), default=None, help="parallel runs (default: the usable cores)"
    )
    parser.add_argument(
        "--expected-epochs", type=at_least(1), default=None, metavar="E",
        help="epochs per run (default: the budget, an upper bound)",
    )  # fmt: skip
    parser.add_argument("--repeats", type=at_least(1), default=3, help="timed repeats (median)")
    parser.add_argument(
        "--reference", action="store_true",
        help="predict each row's certified reference run instead (bench table N --reference: "
        "the profile's last reference budget, each budget tested on the way)",
    )  # fmt: skip
    parser.add_argument(
        "--doublings", type=at_least(0), default=0, metavar="K",
        help="with --reference: each reference run trained to twice its budget K times, as "
        "bench table --reference does where a certificate fails (default 0)",
    )  # fmt: skip
    parser.add_argument("--write", action="store_true", help="write <out>/<profile>/cost.md")
    parser.add_argument("--write-name", default=None, help="file name instead of cost.md")
    parser.add_argument("--out", default="results")
    parser.set_defaults(func=run_command)
