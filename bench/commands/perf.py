"""Model size and speed commands: `bench list`, `bench perf models`, `bench time`.

- ``bench list [--json]``: every registered model with its family, parameter count and
  GFLOPs per clip, at the paper's size (T=32, 112x112, width 1.0) unless told otherwise.
- ``bench perf models``: the same figures plus milliseconds per sample at several batch
  sizes, at the quick profile's size by default.
- ``bench perf train``: seconds per training step and evaluation batch of a table's models
  at a profile's settings, and the table's predicted wall time (`bench.tables.cost`).
- ``bench time --model NAME``: one model's figures, logged as an MLflow run of its own.

All three measure through `bench.recipe.timing.measure`, the path `bench run` uses after training,
so they agree for the same model and settings (see `bench.recipe.timing` for what is counted).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bench.commands.arguments import (
    name_list,
    non_negative_int,
    positive_float,
    positive_int,
    positive_int_list,
)

# The paper's input size (Sec. 4.1): a 32-frame window of 112x112 frames, full widths.
PAPER_SIZE = {"window": 32, "image_size": 112, "width": 1.0}
#: The `--set` keys of `bench perf models` and `bench time` that set the runtime, not a model:
#: precision and memory format, spelt and checked as `bench run --set` spells and checks them.
RUNTIME_KEYS = ("amp", "channels_last")


def quick_size() -> dict[str, float]:
    """window, image_size and width of the quick profile (`bench.recipe.config.PROFILES["quick"]`)."""
    from bench.recipe.config import PROFILES

    profile = PROFILES["quick"]
    return {"window": profile.window, "image_size": profile.image_size, "width": profile.width}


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
    amp: str = "off",
    device: str = "cpu",
) -> list[dict]:
    """One row per model: params, GFLOPs per clip and ``infer_ms_per_sample_b{N}``.

    Measured by `bench.recipe.timing.measure` on a model built with seed 0, under a `Runtime` with
    the given memory format and autocast precision (`amp`: off | bf16 | fp16).
    """
    import torch

    from bench.recipe.runtime import Runtime
    from bench.recipe.timing import measure
    from bench.registry import get_entry

    runtime = Runtime.create(device, amp, channels_last)
    rows = []
    for name in names:
        kwargs = {"window": window, "image_size": image_size, "width": width}
        figures = measure(name, kwargs, runtime, batch_sizes=batch_sizes, repeats=repeats,
                          warmup=warmup)  # fmt: skip
        row = {"model": name, "family": get_entry(name).family, **figures}
        row["params"] = int(row["params"])
        row["gflops"] = row.pop("gflops_per_clip")
        row.update(
            window=window,
            image_size=image_size,
            width=width,
            threads=torch.get_num_threads(),
            channels_last=channels_last,
            amp=amp,
            repeats=repeats,
            device=runtime.device_name(),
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


def runtime_sets(pairs: Sequence[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """`--set KEY=VALUE` pairs as (amp and channels_last, checked as `bench run` checks them,
    each `RunConfig`'s default when not given; the other pairs, parsed). Raises ValueError
    naming the key."""
    from bench.recipe.config import CONSTRAINTS, SETTINGS, parse_sets

    rest = parse_sets(list(pairs))
    runtime = {key: SETTINGS[key].default for key in RUNTIME_KEYS}
    for key in RUNTIME_KEYS:
        if key in rest:
            runtime[key] = rest.pop(key)
            CONSTRAINTS[key].check(key, runtime[key])
    return runtime, rest


def _add_runtime_sets(parser: argparse.ArgumentParser, what: str = "") -> None:
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help=f"amp=off|bf16|fp16 (autocast), channels_last=true|false{what}, as in bench run",
    )  # fmt: skip


def _add_size_options(parser: argparse.ArgumentParser, defaults: Mapping[str, float]) -> None:
    parser.add_argument("--window", type=positive_int, default=defaults["window"])
    parser.add_argument("--image-size", type=positive_int, default=defaults["image_size"])
    parser.add_argument("--width", type=positive_float, default=defaults["width"])


#: The keywords every factory takes (docs/architecture.md, "The model contract").
CONTRACT_KEYWORDS = ("window", "image_size", "width", "dropout")


def _run_list(args: argparse.Namespace) -> int:
    """Every model that builds at the size asked for; a model that does not (a plug-in
    whose factory breaks the contract) is left out with a one-line warning naming it and
    where it comes from, so one bad plug-in hides none of the others. Exit 1 if any was."""
    from bench.recipe.timing import model_summary
    from bench.registry import list_models

    summaries, left_out = [], 0
    for name in list_models():
        try:
            summaries.append(model_summary(name, window=args.window, image_size=args.image_size,
                                           width=args.width))  # fmt: skip
        except Exception as err:  # a plug-in's factory may raise anything
            print(f"bench list: warning: {not_listed(name, err)}", file=sys.stderr)
            left_out += 1
    status = 1 if left_out else 0
    if args.json:
        print(json.dumps(summaries, indent=2))
        return status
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
    return status


def not_listed(name: str, err: Exception) -> str:
    """Why model `name` is left out of `bench list`, on one line: where it comes from, the
    contract keywords its factory lacks (if any) and the error."""
    import inspect

    from bench.registry import get_entry, model_source

    parameters = inspect.signature(get_entry(name).factory).parameters.values()
    accepted = {p.name for p in parameters if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}
    open_ended = any(p.kind is p.VAR_KEYWORD for p in parameters)
    lacking = [] if open_ended else [k for k in CONTRACT_KEYWORDS if k not in accepted]
    first = (str(err).splitlines() or [""])[0]
    why = f"{type(err).__name__}: {first}"
    if lacking:
        why = f"its factory lacks the contract's keywords {', '.join(lacking)} ({why})"
    return f"model {name} ({model_source(name)}) is not listed: {why}"


def _run_perf_models(args: argparse.Namespace) -> int:
    import torch

    from bench.registry import get_entry, list_models

    names = args.models or list_models()
    for name in names:
        try:
            get_entry(name)
        except KeyError as err:
            print(f"bench perf models: --models: {err.args[0]}", file=sys.stderr)
            return 2
    try:
        precision, rest = runtime_sets(args.set)
        if rest:  # models differ in their arguments: one set would not fit them all
            accepted = ", ".join(RUNTIME_KEYS)
            raise ValueError(f"unknown key {next(iter(rest))!r}; accepted: {accepted}")
    except ValueError as err:
        print(f"bench perf models: --set: {err}", file=sys.stderr)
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
            channels_last=precision["channels_last"],
            amp=precision["amp"],
            device=args.device,
        )
    except ValueError as err:
        print(f"bench perf models: {err}", file=sys.stderr)
        return 2
    finally:
        torch.set_num_threads(threads_before)
    _print_perf_models(args, rows, precision)
    return 0


def _print_perf_models(args: argparse.Namespace, rows: list[dict], precision: dict) -> None:
    """The rows of `bench perf models` as a table, and as CSV at `--csv` when given."""
    print(
        f"# window={args.window} image_size={args.image_size} width={args.width} "
        f"threads={rows[0]['threads']} channels_last={precision['channels_last']} "
        f"amp={precision['amp']} "
        f"repeats={args.repeats}; ms per sample (median), GFLOPs per clip (multiply-add = 2)"
    )
    columns = [
        ("model", "model", ""),
        ("family", "family", ""),
        ("params", "params", ","),
        ("gflops", "GFLOPs", ".3f"),
    ]
    columns += [(f"infer_ms_per_sample_b{b}", f"ms/sample b{b}", ".2f") for b in args.batch_sizes]
    print(_format_table(rows, columns))
    if args.csv:
        path = Path(args.csv)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {path}")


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
        help="params, GFLOPs and ms per sample of each model",
        description="Time inference of each model (eval mode, inference_mode, warm-up, "
        "median of repeats). Default size: the quick profile's.",
    )
    _add_size_options(models_parser, quick_size())
    models_parser.add_argument(
        "--models", type=name_list, default=None, help="comma-separated names (default: all)"
    )
    models_parser.add_argument(
        "--batch-sizes",
        type=positive_int_list,
        default=[1, 8],
        help="comma-separated (default 1,8)",
    )
    models_parser.add_argument("--repeats", type=positive_int, default=10)
    models_parser.add_argument("--warmup", type=non_negative_int, default=2)
    models_parser.add_argument(
        "--threads", type=positive_int, default=None, help="torch threads (default: torch's)"
    )
    _add_runtime_sets(models_parser)
    models_parser.add_argument("--device", default="cpu", help="cpu | cuda | auto")
    models_parser.add_argument("--csv", default=None, help="also write the rows to this CSV")
    models_parser.set_defaults(func=_run_perf_models)

    from bench.commands.perf_train import register as register_train_cost

    register_train_cost(perf_subparsers)
    _register_latency(perf_subparsers)

    time_parser = subparsers.add_parser(
        "time", help="time a model's inference alone, logged as a run"
    )
    time_parser.add_argument("--model", required=True)
    _add_size_options(time_parser, PAPER_SIZE)
    time_parser.add_argument("--batch-sizes", type=positive_int_list, default=[1, 32])
    time_parser.add_argument("--repeats", type=positive_int, default=10)
    time_parser.add_argument("--warmup", type=non_negative_int, default=3)
    _add_runtime_sets(time_parser, " or a model argument")
    time_parser.add_argument("--device", default="auto")
    time_parser.add_argument("--experiment", default="visforce-timing")
    time_parser.set_defaults(func=_run_time)


def _run_time(args: argparse.Namespace) -> int:
    """`bench time`: `measure` one model and log the figures as a run of their own."""
    import mlflow
    import torch

    from bench.recipe.runtime import Runtime
    from bench.recipe.timing import measure
    from bench.registry import get_entry
    from bench.store.tracking import experiment_id, git_commit

    kwargs = {"window": args.window, "image_size": args.image_size, "width": args.width}
    try:
        precision, model_args = runtime_sets(args.set)
        runtime = Runtime.create(args.device, precision["amp"], precision["channels_last"])
        get_entry(args.model)
        with torch.device("meta"):
            get_entry(args.model).factory(**kwargs, **model_args)  # refuse bad arguments early
    except (ValueError, TypeError, KeyError) as err:
        print(f"error: {err.args[0] if isinstance(err, KeyError) else err}", file=sys.stderr)
        return 2
    kwargs.update(model_args)
    figures = measure(args.model, kwargs, runtime, batch_sizes=args.batch_sizes,
                      repeats=args.repeats, warmup=args.warmup)  # fmt: skip
    # Not `mlflow.set_experiment`: it would pin this process's active experiment, and a
    # later `--resume` of a run in another experiment would be refused.
    exp_id = experiment_id(args.experiment)
    with mlflow.start_run(experiment_id=exp_id, run_name=f"time-{args.model}") as active:
        params = {"model": args.model, **precision,
                  "repeats": args.repeats, "window": args.window, "image_size": args.image_size,
                  "width": args.width}  # fmt: skip
        params.update({f"model_args.{k}": v for k, v in model_args.items()})
        mlflow.log_params(params)
        mlflow.set_tags(
            {
                "bench.kind": "timing",
                "bench.model": args.model,
                "bench.device": runtime.device_name(),
                "bench.torch_version": torch.__version__,
                "bench.threads": str(torch.get_num_threads()),
                "bench.git_commit": git_commit(),
            }
        )
        mlflow.log_metrics(figures)
    shown = ", ".join(
        f"batch {b}: {figures[f'infer_ms_per_sample_b{b}']:.3f} ms/sample" for b in args.batch_sizes
    )
    print(f"{args.model} on {runtime.device_name()} ({torch.get_num_threads()} threads): {shown}")
    print(f"logged as run {active.info.run_id} in experiment {args.experiment}")
    return 0


__all__ = ["benchmark_models", "quick_size", "runtime_sets"]


#: The sizes `bench perf latency` times (`bench.serving.latency.SIZES`, which imports torch).
LATENCY_SIZES = ("quick", "paper")


def _register_latency(perf_subparsers) -> None:
    """`bench perf latency [--models ...] [--sizes ...] [--threads ...] [--out FILE]`."""
    p = perf_subparsers.add_parser(
        "latency",
        help="per-frame latency of every model, engine by engine: which runs live",
        description="Time every model's per-frame force at the quick and the paper size, "
        "batch 1, window 32, on eager fp32 (and bf16 where the CPU has it), ONNX Runtime and "
        "incremental inference, on 1 and 2 threads; p50, p99 and the camera rate each "
        "sustains (bench.serving.latency).",
    )
    p.add_argument("--models", nargs="+", default=None, help="default: every model")
    p.add_argument("--sizes", nargs="+", choices=LATENCY_SIZES, default=list(LATENCY_SIZES))
    p.add_argument("--threads", nargs="+", type=positive_int, default=[1, 2])
    p.add_argument("--budget-s", type=float, default=1.5, help="seconds per cell")
    p.add_argument("--min-calls", type=positive_int, default=5)
    p.add_argument("--out", type=Path, default=None, help="write the Markdown report")
    p.add_argument("--untimed-over", type=float, default=None, metavar="GFLOPS",
                   help="list models over GFLOPS per clip with their FLOP floor only, untimed "
                   "(their arithmetic alone rules out the camera's rate)")  # fmt: skip
    p.set_defaults(func=_run_latency)


def _run_latency(args: argparse.Namespace) -> int:
    from bench.serving.latency import measure_all

    report = measure_all(args)
    print(f"wrote {args.out}" if args.out else report)
    return 0
