"""Model size and speed: parameter counts, FLOPs per clip, CPU inference time.

Commands:

- ``bench list [--json]``: every registered model with its family, parameter count and
  GFLOPs per clip, at the paper's size (T=32, 112x112, width 1.0) unless told otherwise.
- ``bench perf models``: the same figures plus CPU milliseconds per clip at several batch
  sizes, timed the way timm's ``benchmark.py`` does it (eval mode, ``inference_mode``,
  warm-up, median of repeats), at the quick profile's size by default.

FLOPs are what ``torch.utils.flop_counter.FlopCounterMode`` counts: a multiply-add is 2
FLOPs, and only matrix products and convolutions count (normalisation, activations and
pooling add nothing). Tools that count multiply-adds (fvcore, thop) report half these.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
import torch.nn as nn
from torch.utils.flop_counter import FlopCounterMode

from bench.registry import get_entry, list_models
from bench.timing import time_inference

# The paper's input size (Sec. 4.1): a 32-frame window of 112x112 frames, full widths.
PAPER_SIZE = {"window": 32, "image_size": 112, "width": 1.0}


def quick_size() -> dict[str, float]:
    """window, image_size and width of the quick profile (`bench.config.PROFILES["quick"]`)."""
    from bench.config import PROFILES

    profile = PROFILES["quick"]
    return {"window": profile.window, "image_size": profile.image_size, "width": profile.width}


def count_parameters(model: nn.Module) -> int:
    """Number of trainable and frozen parameters (BatchNorm buffers excluded)."""
    return sum(parameter.numel() for parameter in model.parameters())


def count_gflops(model: nn.Module, clip_shape: Sequence[int] = (1, 3, 32, 112, 112)) -> float:
    """GFLOPs of one forward pass on a clip of `clip_shape`, divided by its batch size.

    Counted by `FlopCounterMode`, which counts a multiply-add as 2 FLOPs. The model runs
    in eval mode without gradients (its training flag is restored afterwards); the clip is
    made on the model's device, so a model built on the ``meta`` device is counted without
    computing anything.
    """
    parameter = next(model.parameters(), None)
    device = parameter.device if parameter is not None else torch.device("cpu")
    clip = torch.zeros(tuple(clip_shape), device=device)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model(clip)
    finally:
        model.train(was_training)
    return counter.get_total_flops() / 1e9 / clip_shape[0]


def model_summary(
    name: str, window: int = 32, image_size: int = 112, width: float = 1.0, **kwargs
) -> dict:
    """``{name, family, params, gflops}`` of a registered model at the given size.

    The model is first built and counted on the ``meta`` device (shapes only, so even the
    largest network costs no compute); if anything in it cannot run there, it is built
    and counted on the CPU, where a genuine error is raised as such.
    """
    entry = get_entry(name)
    arguments = dict(window=window, image_size=image_size, width=width, **kwargs)
    clip_shape = (1, 3, window, image_size, image_size)
    try:
        with torch.device("meta"):
            model = entry.factory(**arguments)
        gflops = count_gflops(model, clip_shape)
    except Exception:  # meta is only a shortcut: count for real below
        model = entry.factory(**arguments)
        gflops = count_gflops(model, clip_shape)
    return {
        "name": name,
        "family": entry.family,
        "params": count_parameters(model),
        "gflops": gflops,
    }


def benchmark_models(
    names: Sequence[str],
    *,
    window: int,
    image_size: int,
    width: float,
    batch_sizes: Sequence[int] = (1, 8),
    repeats: int = 10,
    warmup: int = 2,
    channels_last: bool = False,
    bf16: bool = False,
) -> list[dict]:
    """One row per model: params, GFLOPs per clip and ``ms_per_clip_b{N}`` per batch size.

    Timed on the CPU by `bench.timing.time_inference` (timm's method); with
    `channels_last` both the model and the clips are in ``channels_last_3d``, with `bf16`
    the forward runs under CPU autocast to bfloat16.
    """
    rows = []
    for name in names:
        entry = get_entry(name)
        torch.manual_seed(0)
        model = entry.factory(window=window, image_size=image_size, width=width)
        row = {
            "model": name,
            "family": entry.family,
            "params": count_parameters(model),
            "gflops": count_gflops(model, (1, 3, window, image_size, image_size)),
        }
        if channels_last:
            model = model.to(memory_format=torch.channels_last_3d)
        milliseconds = time_inference(
            model,
            (3, window, image_size, image_size),
            tuple(batch_sizes),
            device=torch.device("cpu"),
            repeats=repeats,
            warmup=warmup,
            amp="bf16" if bf16 else "off",
            channels_last=channels_last,
        )
        for batch_size, per_clip in milliseconds.items():
            row[f"ms_per_clip_b{batch_size}"] = per_clip
        row.update(
            window=window,
            image_size=image_size,
            width=width,
            threads=torch.get_num_threads(),
            channels_last=channels_last,
            bf16=bf16,
            repeats=repeats,
            torch=torch.__version__,
        )
        rows.append(row)
    return rows


def _format_table(rows: list[dict], columns: Sequence[tuple[str, str, str]]) -> str:
    """Aligned text table; `columns` are (key, header, format spec)."""
    cells = [[header for _, header, _ in columns]]
    cells += [[format(row[key], spec) for key, _, spec in columns] for row in rows]
    widths = [max(len(line[i]) for line in cells) for i in range(len(columns))]
    lines = []
    for line in cells:
        # First two columns (names) left-aligned, numbers right-aligned.
        lines.append(
            "  ".join(
                cell.ljust(w) if i < 2 else cell.rjust(w)
                for i, (cell, w) in enumerate(zip(line, widths))
            ).rstrip()
        )
    return "\n".join(lines)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _int_list(text: str) -> list[int]:
    return [_positive_int(part) for part in text.split(",") if part.strip()]


def _name_list(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


def _add_size_options(parser: argparse.ArgumentParser, defaults: Mapping[str, float]) -> None:
    parser.add_argument("--window", type=_positive_int, default=defaults["window"])
    parser.add_argument("--image-size", type=_positive_int, default=defaults["image_size"])
    parser.add_argument("--width", type=_positive_float, default=defaults["width"])


def _run_list(args: argparse.Namespace) -> int:
    summaries = [
        model_summary(name, window=args.window, image_size=args.image_size, width=args.width)
        for name in list_models()
    ]
    if args.json:
        print(json.dumps(summaries, indent=2))
        return 0
    print(
        f"# window={args.window} image_size={args.image_size} width={args.width}; "
        f"GFLOPs per clip, a multiply-add counted as 2 FLOPs"
    )
    print(
        _format_table(
            summaries,
            [
                ("name", "name", ""),
                ("family", "family", ""),
                ("params", "params", ","),
                ("gflops", "GFLOPs", ".3f"),
            ],
        )
    )
    return 0


def _run_perf_models(args: argparse.Namespace) -> int:
    names = args.models or list_models()
    for name in names:
        try:
            get_entry(name)
        except KeyError as err:
            print(f"bench perf models: --models: {err.args[0]}", file=sys.stderr)
            return 2
    threads_before = torch.get_num_threads()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        rows = benchmark_models(
            names,
            window=args.window,
            image_size=args.image_size,
            width=args.width,
            batch_sizes=args.batch_sizes,
            repeats=args.repeats,
            warmup=args.warmup,
            channels_last=args.channels_last,
            bf16=args.bf16,
        )
    finally:
        torch.set_num_threads(threads_before)
    print(
        f"# window={args.window} image_size={args.image_size} width={args.width} "
        f"threads={rows[0]['threads']} channels_last={args.channels_last} bf16={args.bf16} "
        f"repeats={args.repeats}; CPU ms per clip (median), GFLOPs per clip (multiply-add = 2)"
    )
    columns = [
        ("model", "model", ""),
        ("family", "family", ""),
        ("params", "params", ","),
        ("gflops", "GFLOPs", ".3f"),
    ]
    columns += [(f"ms_per_clip_b{b}", f"ms/clip b{b}", ".2f") for b in args.batch_sizes]
    print(_format_table(rows, columns))
    if args.csv:
        path = Path(args.csv)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {path}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``bench list`` and ``bench perf models`` to the `bench` command."""
    list_parser = subparsers.add_parser(
        "list",
        help="every model: family, parameters, GFLOPs per clip",
        description="List every registered model with its family, parameter count and "
        "GFLOPs per clip (a multiply-add counted as 2 FLOPs). Default size: the paper's.",
    )
    _add_size_options(list_parser, PAPER_SIZE)
    list_parser.add_argument("--json", action="store_true", help="print a JSON list")
    list_parser.set_defaults(func=_run_list)

    perf_parser = subparsers.add_parser("perf", help="benchmarks")
    perf_subparsers = perf_parser.add_subparsers(dest="perf_command", required=True)
    models_parser = perf_subparsers.add_parser(
        "models",
        help="params, GFLOPs and CPU ms per clip of each model",
        description="Time CPU inference of each model (eval mode, inference_mode, warm-up, "
        "median of repeats). Default size: the quick profile's.",
    )
    _add_size_options(models_parser, quick_size())
    models_parser.add_argument(
        "--models", type=_name_list, default=None, help="comma-separated names (default: all)"
    )
    models_parser.add_argument(
        "--batch-sizes", type=_int_list, default=[1, 8], help="comma-separated (default 1,8)"
    )
    models_parser.add_argument("--repeats", type=_positive_int, default=10)
    models_parser.add_argument("--warmup", type=_non_negative_int, default=2)
    models_parser.add_argument(
        "--threads", type=_positive_int, default=None, help="torch threads (default: torch's)"
    )
    models_parser.add_argument(
        "--channels-last", action="store_true", help="channels_last_3d model and clips"
    )
    models_parser.add_argument("--bf16", action="store_true", help="CPU autocast to bfloat16")
    models_parser.add_argument("--csv", default=None, help="also write the rows to this CSV")
    models_parser.set_defaults(func=_run_perf_models)
