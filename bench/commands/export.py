"""`bench export RUN_ID --format onnx|pt2`: a run's force model as one file, checked and
logged to the run (`bench.serving.export`). A mistake exits 2 with one line naming the
argument, having logged nothing."""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.commands import reports_usage_errors
from bench.commands.arguments import positive_int
from bench.serving.engines import FORMATS
from bench.serving.export import export_run
from bench.serving.models import UsageError


def register(subparsers) -> None:
    e = subparsers.add_parser(
        "export",
        help="a run's force model as an ONNX or torch.export file, checked and logged",
        description="Export the force model a `bench run` logged as one file (uint8 clips in, "
        "newtons out; dynamic batch), check it against the run's model on the run's first "
        "test clips and log it to the run as export/force_model.onnx (or .pt2), with the "
        "largest difference as a metric.",
    )
    e.add_argument("run_id", metavar="RUN_ID", help="the MLflow run that logged the model")
    e.add_argument("--format", required=True, choices=tuple(FORMATS), dest="fmt",
                   help="onnx (onnxruntime) or pt2 (torch.export.load)")  # fmt: skip
    e.add_argument("--max-clips", type=positive_int, default=64, metavar="N",
                   help="test clips the export is checked on (default 64)")  # fmt: skip
    e.add_argument("--out", type=Path, metavar="FILE", help="also write a copy of the file here")
    e.add_argument("--force", action="store_true", help="--out: replace a file already there")
    e.set_defaults(func=_cmd_export)


@reports_usage_errors()
def _cmd_export(args: argparse.Namespace) -> int:
    """`bench export RUN_ID --format F`: export, check, log, say what was checked."""
    if args.out is not None:
        check_destination(args.out, force=args.force)
    result = export_run(args.run_id, args.fmt, max_clips=args.max_clips, out=args.out)
    print(f"exported run {args.run_id} as {result.fmt}: runs:/{args.run_id}/"
          f"{result.artifact_path}")  # fmt: skip
    print(f"max |exported - run's model| = {result.max_abs_diff_n:.3g} N on {result.checked_on}")
    if result.path is not None:
        print(f"wrote {result.path}")
    return 0


def check_destination(out: Path, *, force: bool) -> None:
    """Refuse `--out` before a minute of exporting: a file already there (unless `force`),
    a folder, or a place this process cannot write."""
    import os

    if out.is_dir():
        raise UsageError(f"--out {out}: is a folder; name the file to write")
    if out.exists() and not force:
        raise UsageError(f"--out {out}: exists; pass --force to replace it")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"--out {out}: cannot be written ({err.strerror or err})") from None
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise UsageError(f"--out {out}: cannot be written (permission denied)")
