"""`bench report [--profile P] [--out DIR] [--tracking-ui URL]`: the results page of a
profile (`bench.report`), a static folder that opens from the file system. A mistake in the
arguments exits 2 with one line naming the argument, having written nothing."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from urllib.parse import urlparse

from bench.commands import reports_usage_errors
from bench.commands.arguments import add_profile


def http_url(text: str) -> str:
    """An http(s) URL with a host, e.g. http://127.0.0.1:5000 (the MLflow UI)."""
    parsed = urlparse(text)
    if parsed.scheme not in ("http", "https") or not parsed.netloc:
        raise argparse.ArgumentTypeError(f"expected an http:// or https:// URL, got {text!r}")
    return text


def register(subparsers) -> None:
    r = subparsers.add_parser(
        "report",
        help="the results page of a profile: charts, tables, intervals, provenance (static HTML)",
        description="Write <results>/<profile>/report/index.html (and plotly.min.js, png/) "
        "from the profile's committed tables and their runs in the tracking store "
        "(MLFLOW_TRACKING_URI; `bench runs import results/<profile>/runs` fills an empty one). "
        "The page opens from the file system, with no server and no network.",
    )
    add_profile(r)
    r.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder (default <results>/<profile>/report)")  # fmt: skip
    r.add_argument("--tracking-ui", type=http_url, default=None, metavar="URL",
                   help="link each run to its page in the MLflow UI at URL (e.g. the address "
                   "`bench ui` prints); default: to its exported run.json")  # fmt: skip
    r.add_argument("--results", type=Path, default=Path("results"), metavar="DIR",
                   help="the results folder holding <profile>/table*.csv (default results)")  # fmt: skip
    r.add_argument("--experiment", default=None,
                   help="MLflow experiment of the runs (default visforce-<profile>)")  # fmt: skip
    r.add_argument("--no-check", action="store_true",
                   help="do not run the tables' --check (the header then says not checked)")  # fmt: skip
    r.set_defaults(func=_cmd_report)


@reports_usage_errors(ValueError)
def _cmd_report(args: argparse.Namespace) -> int:
    from bench.report import build_report

    folder = args.results / args.profile
    if not folder.is_dir():
        raise ValueError(f"--results: no folder {folder} (no tables of profile {args.profile})")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out}: is a file; name a folder")
    started = time.monotonic()
    page = build_report(args.profile, results=args.results, out=args.out,
                        tracking_ui=args.tracking_ui, experiment=args.experiment,
                        checker=None if args.no_check else "tables")  # fmt: skip
    size = sum(p.stat().st_size for p in page.parent.rglob("*") if p.is_file())
    print(f"wrote {page} ({size / 1e6:.1f} MB with its assets) in "
          f"{time.monotonic() - started:.1f} s")  # fmt: skip
    return 0
