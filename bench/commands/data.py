"""`bench data check|index|synth`: validate a dataset, list its frames, write the synthetic one."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from bench.commands.arguments import add_profile

# A human summary lists at most this many problems; `--json` always lists them all.
_PROBLEMS_SHOWN = 100


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser(
        "data", help="check, index, synthesise or import a dataset", description=__doc__
    )
    commands = data.add_subparsers(dest="data_command", required=True, metavar="SUBCOMMAND")

    check = commands.add_parser(
        "check",
        help="validate a dataset folder (decodes every image)",
        description="Validate a dataset folder: every image decoded, every label line parsed. "
        "Exit 0 without problems, 1 with (unreadable files and truncated JPEGs are problems). "
        "Warnings (frames of an unusual size, non-square or grayscale frames) are listed "
        "after the problems and do not change the exit code.",
    )
    check.add_argument("path", type=Path, help="dataset folder ([object]_[degree]_[lux]/...)")
    check.add_argument("--json", action="store_true", help="print the summary as JSON")
    check.set_defaults(func=run_check)

    index = commands.add_parser(
        "index",
        help="write one CSV row per frame, in time order",
        description="Write condition,object,angle,lux,frame,path,force for every frame. "
        "A dataset with problems is refused.",
    )
    index.add_argument("path", type=Path, help="dataset folder")
    index.add_argument("--csv", type=Path, required=True, metavar="OUT", help="CSV to write")
    index.add_argument(
        "--allow-gaps",
        action="store_true",
        help="accept images without labels and labels without images (they are left out)",
    )
    index.add_argument(
        "--decode", action="store_true", help="decode every image (slower, catches corrupt JPEGs)"
    )
    index.set_defaults(func=run_index)

    synth = commands.add_parser(
        "synth",
        help="write the built-in synthetic dataset",
        description="Write the synthetic dataset (the real layout plus meta.json).",
    )
    synth.add_argument("--out", type=Path, required=True, help="folder to write (new or empty)")
    add_profile(synth, "the synthetic dataset's profile (default quick)")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--image-size", type=int, default=None, help="pixels (default: 128)")
    synth.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    synth.set_defaults(func=run_synth)

    from bench.commands.data_import import add_import_parser  # numpy and the layout; cv2 on use

    add_import_parser(commands)


def _scan_or_exit(path: Path, command: str, **kwargs):
    from bench.data.layout import scan_dataset

    try:
        return scan_dataset(path, **kwargs)
    except (FileNotFoundError, NotADirectoryError) as err:
        print(f"bench data {command}: {err}", file=sys.stderr)
        return None


def run_check(args: argparse.Namespace) -> int:
    """Exit 1 with problems (unreadable files included), else 0; warnings never count."""
    index = _scan_or_exit(args.path, "check", decode=True)
    if index is None:
        return 2
    summary = check_summary(index)
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 1 if index.problems else 0

    _print(
        f"{summary['root']}: {summary['n_conditions']} conditions, {summary['n_frames']:,} frames"
    )
    width = max((len(c["name"]) for c in summary["conditions"]), default=0)
    for c in summary["conditions"]:
        forces = (
            f"force {c['force_min']:.4g} .. {c['force_max']:.4g} N"
            if c["n_frames"]
            else "no frames"
        )
        _print(
            f"  {c['name']:<{width}}  {c['object']:<8} {c['angle']:>2} deg {c['lux']:>3} lux"
            f"  {c['n_frames']:>7,} frames  {forces}"
        )
    if index.problems:
        _print_listed("problem", index.problems)
    else:
        print("no problems")
    if index.warnings:
        _print_listed("warning", index.warnings)
    return 1 if index.problems else 0


def _print_listed(noun: str, items: list) -> None:
    """'N problems:' and the first _PROBLEMS_SHOWN of them, one a line."""
    print(f"{len(items)} {noun}{'s' if len(items) != 1 else ''}:")
    for item in items[:_PROBLEMS_SHOWN]:
        _print(f"  {item}")
    if len(items) > _PROBLEMS_SHOWN:
        print(f"  ... and {len(items) - _PROBLEMS_SHOWN} more (--json lists them all)")


def _print(line: str) -> None:
    """print, with file names that are not valid UTF-8 shown as \\xNN escapes, not a crash."""
    try:
        raw = line.encode("utf-8", "surrogateescape")  # undo how os.scandir decoded them
    except UnicodeEncodeError:
        raw = line.encode("utf-8", "backslashreplace")
    encoding = sys.stdout.encoding or "utf-8"
    text = raw.decode("utf-8", "backslashreplace")
    print(text.encode(encoding, "backslashreplace").decode(encoding))


def run_index(args: argparse.Namespace) -> int:
    from bench.data.layout import load_dataset
    from bench.data.problems import DatasetError

    try:
        index = load_dataset(args.path, allow_gaps=args.allow_gaps, decode=args.decode)
    except (FileNotFoundError, NotADirectoryError) as err:
        print(f"bench data index: {err}", file=sys.stderr)
        return 2
    except DatasetError as err:
        print(f"bench data index: refused: {err}", file=sys.stderr)
        return 1
    args.csv.parent.mkdir(parents=True, exist_ok=True)
    index.frames.to_csv(args.csv, index=False)
    print(f"wrote {len(index.frames):,} frames of {len(index.conditions)} conditions to {args.csv}")
    return 0


def run_synth(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from bench.data.synth import SYNTH_PROFILES, generate

    spec = replace(SYNTH_PROFILES[args.profile], seed=args.seed)
    if args.image_size is not None:
        if args.image_size < 32:
            print(f"bench data synth: --image-size {args.image_size}: need >= 32", file=sys.stderr)
            return 2
        spec = replace(spec, image_size=args.image_size)
    start = time.perf_counter()
    try:
        meta = generate(args.out, spec, workers=args.workers)
    except (FileExistsError, NotADirectoryError, ValueError) as err:
        print(f"bench data synth: {err}", file=sys.stderr)
        return 1
    seconds = time.perf_counter() - start
    floor = meta["noise_floor"]
    print(
        f"wrote {meta['n_frames']:,} frames of {len(meta['conditions'])} conditions to {args.out} "
        f"in {seconds:.1f} s ({meta['n_frames'] / seconds:,.0f} frames/s); "
        f"noise floor MSE {floor['mse']:.3g}, R2 {floor['r2']:.6f}"
    )
    return 0


def warning_json(warning) -> dict:
    """One `DataWarning` in the JSON summary: kind, path, message, how many files and the
    first few of them."""
    from bench.data.frame_warnings import FILES_NAMED

    return {
        "kind": warning.kind,
        "path": warning.path,
        "message": warning.message,
        "n_files": len(warning.files),
        "files": list(warning.files[:FILES_NAMED]),
    }


def check_summary(index) -> dict:
    """The JSON of `bench data check --json`: conditions, frame counts, problems,
    then `warnings` (each: kind, path, message, n_files and the first few files).

    `force_min` / `force_max` are null for a condition without usable frames.
    """
    frames = index.frames
    by_condition = frames.groupby("condition", sort=False)["force"].agg(["size", "min", "max"])
    conditions = []
    for c in index.conditions:
        if c.name in by_condition.index:
            row = by_condition.loc[c.name]
            n, fmin, fmax = int(row["size"]), float(row["min"]), float(row["max"])
        else:
            n, fmin, fmax = 0, None, None
        conditions.append(
            {
                "name": c.name,
                "object": c.object,
                "angle": c.angle,
                "lux": c.lux,
                "n_frames": n,
                "force_min": fmin,
                "force_max": fmax,
            }
        )
    return {
        "root": str(index.root),
        "n_conditions": len(index.conditions),
        "n_frames": len(frames),
        "conditions": conditions,
        "problems": [
            {"path": p.path, "line": p.line, "message": p.message} for p in index.problems
        ],
        "warnings": [warning_json(w) for w in index.warnings],
    }
