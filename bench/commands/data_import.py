"""`bench data import`: one recording of your own rig (video + load-cell log) as one
condition folder (`bench.data.importer`); the command line and its report."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.data.clocks import (
    DEFAULT_MAX_OFFSET,
    WEAK_PEAK,
    ImportRefused,
    OffsetEstimate,
    estimate_offset,
    read_force_log,
)
from bench.data.importer import (
    IMPORT_FILE,
    JPEG_QUALITY,
    TIMESTAMP_COLUMNS,
    ConditionArgs,
    check_output,
    frames_in_span,
    import_record,
    parse_seconds,
    probe_frames,
    probe_video,
    resolve_condition,
    write_condition,
)
from bench.data.layout import OBJECTS
from bench.data.synth.spec import CODE_BY_LUX

_FRAME, _TIME = TIMESTAMP_COLUMNS
HELP = "import one recording (video or frames + load-cell CSV) as a condition folder"
DESCRIPTION = f"""\
Import one recording of your own rig as one condition folder of the dataset layout:
DATASET/<object>_<angle>_<code>/ holding 1.jpg, 2.jpg, ... (JPEG quality {JPEG_QUALITY}),
test.txt (lines N,force,0) and {IMPORT_FILE} (sources, offset, time source, frame counts).

Frames: --video (decoded with OpenCV; frame i at the container's time, CAP_PROP_POS_MSEC,
or at i/F s with --fps F), or --frames FOLDER with --timestamps T.csv, a CSV with a header
and the columns '{_FRAME}' (an image file name in FOLDER) and '{_TIME}' (its time in seconds),
one row per frame in frame order.

Forces: a CSV with a header, at the load cell's own rate and on its own clock.

The clocks are tied by the offset:  VIDEO TIME = FORCE TIME + OFFSET  (seconds). Each
frame's force is the log linearly interpolated at the frame's time minus the offset.

Refusals (exit 2, nothing written) name the argument, file, line or column. Check the
result with `bench data check DATASET`."""


def add_import_parser(commands: argparse._SubParsersAction) -> None:
    """Register `bench data import` on the `bench data` subcommands."""
    parser = commands.add_parser(
        "import",
        help=HELP,
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    frames = parser.add_argument_group("frames (one of --video, or --frames with --timestamps)")
    source = frames.add_mutually_exclusive_group(required=True)
    source.add_argument("--video", type=Path, metavar="X.mp4", help="video file to decode")
    source.add_argument("--frames", type=Path, metavar="FOLDER", help="folder of image files")
    frames.add_argument(
        "--timestamps",
        type=Path,
        metavar="T.csv",
        help=f"with --frames: CSV with columns {','.join(TIMESTAMP_COLUMNS)} (file name, seconds)",
    )
    frames.add_argument(
        "--fps",
        metavar="F",
        help="with --video: time frame i (0-based) at i/F s instead of the container's times",
    )
    frames.add_argument(
        "--allow-short",
        action="store_true",
        help="with --video: import a video that decodes fewer frames than its container "
        "declares (a truncated file), with a warning; without it such a video is refused",
    )
    forces = parser.add_argument_group("forces")
    forces.add_argument("--forces", type=Path, required=True, metavar="F.csv", help="force log CSV")
    forces.add_argument(
        "--time-column", default="t", metavar="COLUMN", help="time column, seconds (default: t)"
    )
    forces.add_argument(
        "--force-column", default="fz", metavar="COLUMN", help="force column, N (default: fz)"
    )
    _add_alignment_arguments(parser)
    _add_condition_arguments(parser)
    parser.set_defaults(func=run_import)


def _add_alignment_arguments(parser: argparse.ArgumentParser) -> None:
    align = parser.add_argument_group("alignment")
    align.add_argument(
        "--offset",
        default="0",
        metavar="SECONDS|auto",
        help="video time = force time + SECONDS (default 0; negative: --offset=-0.4), or "
        "'auto': estimated by correlating |force change| with the video's motion energy",
    )
    align.add_argument(
        "--max-offset",
        metavar="SECONDS",
        help=f"with --offset auto: search -S..+S seconds (default {DEFAULT_MAX_OFFSET:g})",
    )
    align.add_argument(
        "--trim",
        action="store_true",
        help="drop the frames outside the force log's time span (the kept frames are "
        "renumbered 1..N consecutively); without it such frames are refused",
    )


def _add_condition_arguments(parser: argparse.ArgumentParser) -> None:
    condition = parser.add_argument_group("condition")
    condition.add_argument(
        "--object", required=True, help=f"one of {', '.join(OBJECTS)} (any case, spaces allowed)"
    )
    condition.add_argument("--angle", required=True, metavar="DEG", help="whole degrees, 0..90")
    condition.add_argument(
        "--lux",
        required=True,
        metavar="LUX",
        help=", ".join(f"{lux} (code {code})" for lux, code in CODE_BY_LUX.items()),
    )
    condition.add_argument(
        "--out", type=Path, required=True, metavar="DATASET", help="dataset folder (created)"
    )


@dataclass(frozen=True)
class _Plan:
    """The checked arguments of one import."""

    condition: ConditionArgs
    target: Path
    offset: float | None  # None: auto
    max_offset: float
    fps: float | None


def _plan(args: argparse.Namespace) -> _Plan:
    """Every check of the arguments alone, before any file is read."""
    if args.frames is not None and args.timestamps is None:
        raise ImportRefused("--frames needs --timestamps T.csv (the time of each frame)")
    if args.video is not None and args.timestamps is not None:
        raise ImportRefused("--timestamps goes with --frames; a --video has its own frame times")
    if args.frames is not None and args.fps is not None:
        raise ImportRefused("--fps goes with --video; --frames takes its times from --timestamps")
    if args.frames is not None and getattr(args, "allow_short", False):
        raise ImportRefused("--allow-short goes with --video; --frames lists its own frames")
    condition = resolve_condition(args.object, args.angle, args.lux)
    auto = args.offset.strip().lower() == "auto"
    if args.max_offset is not None and not auto:
        raise ImportRefused("--max-offset goes with --offset auto")
    offset = None if auto else parse_seconds(args.offset, "--offset")
    max_offset = (
        DEFAULT_MAX_OFFSET
        if args.max_offset is None
        else parse_seconds(args.max_offset, "--max-offset", positive=True)
    )
    fps = None if args.fps is None else parse_seconds(args.fps, "--fps", positive=True)
    target = check_output(args.out, condition.name)
    return _Plan(condition, target, offset, max_offset, fps)


def import_recording(args: argparse.Namespace) -> Path:
    """Check, align and write one recording; return the condition folder written."""
    plan = _plan(args)
    log = read_force_log(args.forces, args.time_column, args.force_column)
    if args.video is not None:
        source = probe_video(args.video, plan.fps, allow_short=getattr(args, "allow_short", False))
    else:
        source = probe_frames(args.frames, args.timestamps)
    estimate = None
    offset = plan.offset
    if offset is None:
        estimate = estimate_offset(log, source.times, source.energy, plan.max_offset)
        offset = estimate.seconds
        _report_estimate(estimate, plan.max_offset, 1.0 / float(np.median(np.diff(source.times))))
    keep = frames_in_span(source, log, offset, args.trim)
    forces = np.interp(source.times[keep] - offset, log.time, log.force)
    record = import_record(plan.condition, source, log, offset, estimate, keep)
    check_output(args.out, plan.condition.name)  # again: it may have appeared meanwhile
    write_condition(plan.target, source, keep, forces, record)
    dropped = len(source.times) - len(keep)
    print(
        f"wrote {len(keep):,} frames to {plan.target} (offset {offset:+.4f} s, "
        f"times from {source.time_source}"
        + (f"; dropped {dropped} frames outside the force log, renumbered 1..N" if dropped else "")
        + f"); force {forces.min():.4g} .. {forces.max():.4g} N"
    )
    return plan.target


def _report_estimate(estimate: OffsetEstimate, max_offset: float, fps: float) -> None:
    print(
        f"offset auto: {estimate.seconds:+.4f} s (video time = force time + offset; "
        f"normalised correlation peak {estimate.peak:.3f} over {estimate.intervals} frame "
        f"intervals; searched -{max_offset:g}..+{max_offset:g} s; frame period "
        f"{1000 / fps:.2f} ms)"
    )
    if estimate.peak < WEAK_PEAK:
        print(
            f"offset auto: warning: the peak is weak (< {WEAK_PEAK}); check the estimate, or "
            "give --offset in seconds",
            file=sys.stderr,
        )
    if abs(estimate.seconds) > max_offset - 0.5 / fps:
        print(
            "offset auto: warning: the peak is at the edge of the search range; the offset "
            "may lie beyond it: widen --max-offset",
            file=sys.stderr,
        )


def run_import(args: argparse.Namespace) -> int:
    """Exit 0 when written, 2 when refused (nothing written), 1 when writing failed."""
    try:
        import_recording(args)
    except ImportRefused as err:
        print(f"bench data import: refused: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"bench data import: writing failed, nothing kept: {err}", file=sys.stderr)
        return 1
    return 0
