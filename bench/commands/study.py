"""`bench study precision|fidelity|budget|tuning`: the studies of how far a reduced profile can
be believed (`bench.tables.studies`) and the tuning procedure (`bench.tables.tuning_study`),
run, rendered and checked as the tables are."""

from __future__ import annotations

import argparse
import shlex
import sys

from bench.commands.arguments import add_profile, at_least


def register(subparsers) -> None:
    """Add `bench study NAME [--profile P] [--seeds N] [--models a,b] ... [--check]`."""
    p = subparsers.add_parser(
        "study",
        help="a study of the profile's trust (precision, fidelity, budget) or the tuning of "
        "every model (tuning)",
        description="Train (or find) a study's runs and write results/<profile>/<study>.md "
        "and .csv (its runs, which `bench runs export` carries); --check says, per run, "
        "whether the current code and data still give its configuration hash. tuning also "
        "rewrites the tuned file (bench/recipe/tuned.toml, or $VISFORCE_TUNED) for the "
        "profile: each model's chosen values become its default there.",
    )
    p.add_argument("study", choices=("precision", "fidelity", "budget", "tuning"))
    add_profile(p)
    p.add_argument("--seeds", type=at_least(1), default=None,
                   help="seeds 0..N-1 (default: precision 3, fidelity 2; budget: seed 0; "
                   "tuning: the procedure's, seed 0)")  # fmt: skip
    p.add_argument("--factor", type=at_least(2), default=4,
                   help="budget: the long runs' epochs, in budgets (default 4)")  # fmt: skip
    p.add_argument("--models", default=None,
                   help="comma-separated models (default: the study's own, named in its "
                   "report: precision tdl_simplified,resnet50,c3d_attention_lstm; fidelity "
                   "resnet50,c3d_densenet3d,t3d_resnet50,tdl_full,tdl_simplified; budget "
                   "resnet50,c3d_densenet3d,tdl_full,tdl_simplified; tuning every model of "
                   "Tables 1 and 2's rows)")  # fmt: skip
    p.add_argument("--max-run-min", type=float, default=60.0,
                   help="precision: a model's bf16 runs are trained only if one is predicted "
                   "under this many minutes (default: %(default)s)")  # fmt: skip
    p.add_argument("--jobs", type=at_least(1), default=None,
                   help="local jobs side by side (default: one per usable core for a "
                   "one-thread profile; 1: one run after another in this process)")  # fmt: skip
    p.add_argument("--out", default="results", help="results folder (default results)")
    p.add_argument("--check", action="store_true",
                   help="train nothing: recompute each committed run's configuration hash and "
                   "print current or stale (and why) per run; exit 1 if one is stale")  # fmt: skip
    p.set_defaults(func=_command)


def _models(text: str | None) -> tuple[str, ...] | None:
    """The comma-separated `--models`, each a known model; ValueError naming the others."""
    if text is None:
        return None
    from bench.registry import list_models

    models = tuple(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    unknown = [m for m in models if m not in list_models()]
    if not models or unknown:
        raise ValueError(f"--models: unknown model(s) {', '.join(unknown) or repr(text)}; "
                         f"known: {', '.join(list_models())}")  # fmt: skip
    return models


def _command(args: argparse.Namespace) -> int:
    if args.study == "tuning":
        return _tuning(args)
    from bench.tables import studies

    if args.check:
        return 0 if studies.check_study(args.study, profile=args.profile, out=args.out) else 1
    try:
        models = _models(args.models)
        command = " ".join(["bench", *map(shlex.quote, args.argv)])
        path = studies.run_study(args.study, profile=args.profile, seeds=args.seeds,
                                 factor=args.factor, models=models, max_run_min=args.max_run_min,
                                 jobs=args.jobs, out=args.out, command=command)  # fmt: skip
    except ValueError as err:
        print(f"bench study: error: {err}", file=sys.stderr)
        return 2
    print(path.read_text())
    return 0


def _tuning(args: argparse.Namespace) -> int:
    """`bench study tuning`: the sweep, its report, and the tuned file rewritten (said)."""
    from bench.recipe.tuning import tuned_path
    from bench.tables import tuning_study

    try:
        if args.check:
            current = tuning_study.check_tuning(profile=args.profile, out=args.out)
            return 0 if current else 1
        models = _models(args.models)
        command = " ".join(["bench", *map(shlex.quote, args.argv)])
        path = tuning_study.run_tuning(profile=args.profile, models=models, seeds=args.seeds,
                                       jobs=args.jobs, out=args.out, command=command)  # fmt: skip
    except ValueError as err:
        print(f"bench study: error: {err}", file=sys.stderr)
        return 2
    print(path.read_text())
    print(f"wrote {path}, {path.with_suffix('.csv')} and the tuned values of the "
          f"{args.profile} profile to {tuned_path()}")  # fmt: skip
    return 0
