"""The one measuring path: parameters, FLOPs per clip and inference time of a model.

`bench run` (after training), `bench time` and `bench perf models` all call `measure`, so the
three report the same figures for the same model and settings:

- parameters: every parameter tensor's size (BatchNorm buffers excluded);
- FLOPs: what `torch.utils.flop_counter.FlopCounterMode` counts on a copy built on the
  ``meta`` device (shapes only: no compute, and the fused LSTM op, which the counter misses on
  real CPU tensors, is counted). A multiply-add is 2 FLOPs; normalisation, activations and
  pooling add nothing. Tools that count multiply-adds (fvcore, thop) report half these;
- inference time, as timm's ``benchmark.py`` does it: eval mode, ``inference_mode``, warm-up
  passes, device synchronisation around each timed pass, the median of repeats, in
  milliseconds per sample, under the run's `Runtime` (precision and memory format).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence

import torch
import torch.nn as nn
from torch.utils.flop_counter import FlopCounterMode

from bench.recipe.runtime import Runtime
from bench.registry import get_entry


def count_parameters(model: nn.Module) -> int:
    """Number of trainable and frozen parameters (BatchNorm buffers excluded)."""
    return sum(parameter.numel() for parameter in model.parameters())


def count_gflops(model: nn.Module, clip_shape: Sequence[int] = (1, 3, 32, 112, 112)) -> float:
    """GFLOPs of one forward pass on a clip of `clip_shape`, divided by its batch size.

    The model runs in eval mode without gradients (its training flag is restored
    afterwards); the clip is made on the model's device, so a model built on the ``meta``
    device is counted without computing anything.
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

    Built and counted on the ``meta`` device; if anything in it cannot run there, it is
    built and counted on the CPU, where a genuine error is raised as such.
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


def timed_seconds(
    calls,
    runtime: Runtime,
    *,
    repeats: int,
    warmup: int,
    budget_s: float = 0.0,
    max_repeats: int | None = None,
) -> list[list[float]]:
    """Wall seconds of every timed call of each of `calls`: `warmup` untimed calls of each,
    then rounds of one timed call of each, alternating (A B, B A, A B, ...) so that a spell of
    load from the rest of the machine falls on all alike, not on one block; the device
    synchronised around each timed call (a GPU runs asynchronously). At least `repeats`
    rounds, then more while the timed rounds have lasted under `budget_s`, at most
    `max_repeats`. The one timing loop of runs (`time_inference`), of the cost model
    (`bench.tables.cost`) and of the latency report (`bench.serving.latency`)."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got {repeats} and {warmup}")
    if max_repeats is not None and max_repeats < repeats:
        raise ValueError(f"max_repeats must be >= repeats ({repeats}), got {max_repeats}")
    for _ in range(warmup):
        for call in calls:
            call()
    timings: list[list[float]] = [[] for _ in calls]
    started, rounds = time.perf_counter(), 0
    while rounds < repeats or (
        time.perf_counter() - started < budget_s and (max_repeats is None or rounds < max_repeats)
    ):
        order = range(len(calls)) if rounds % 2 == 0 else reversed(range(len(calls)))
        for index in order:
            runtime.synchronize()
            start = time.perf_counter()
            calls[index]()
            runtime.synchronize()
            timings[index].append(time.perf_counter() - start)
        rounds += 1
    return timings


def median_seconds(calls, runtime: Runtime, repeats: int, warmup: int) -> list[float]:
    """Median wall seconds of each of `calls` over `repeats` alternating timed rounds after
    `warmup` calls of each (`timed_seconds`)."""
    timings = timed_seconds(calls, runtime, repeats=repeats, warmup=warmup)
    return [statistics.median(t) for t in timings]


def time_inference(
    model: nn.Module,
    clip_shape: tuple[int, int, int, int],
    batch_sizes: Sequence[int] = (1, 32),
    *,
    runtime: Runtime,
    repeats: int = 10,
    warmup: int = 3,
) -> dict[int, float]:
    """Median milliseconds per sample of `model` (already placed by `runtime.model`) on
    random clips `(B, *clip_shape)`."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got {repeats} and {warmup}")
    was_training = model.training
    model.eval()
    results: dict[int, float] = {}
    generator = torch.Generator().manual_seed(0)
    try:
        with torch.inference_mode():
            for batch_size in batch_sizes:
                clip = torch.randn((batch_size, *clip_shape), generator=generator)
                clip = runtime.inputs(clip.to(runtime.device))

                def forward(clip=clip) -> None:
                    with runtime.autocast():
                        model(clip)

                (seconds,) = median_seconds([forward], runtime, repeats, warmup)
                results[batch_size] = 1000.0 * seconds / batch_size
    finally:
        model.train(was_training)
    return results


def measure(
    name: str,
    model_kwargs: dict,
    runtime: Runtime,
    *,
    batch_sizes: Sequence[int] = (1, 32),
    repeats: int = 10,
    warmup: int = 3,
    model: nn.Module | None = None,
) -> dict[str, float]:
    """Params, GFLOPs per clip and `infer_ms_per_sample_b{N}` of a registered model.

    `model`: the (trained) network to time; by default one is built with seed 0. Either way
    it is placed by `runtime.model` (device, memory format per weight rank) before timing.
    """
    if model is None:
        torch.manual_seed(0)
        model = get_entry(name).factory(**model_kwargs)
    model = runtime.model(model)
    clip_shape = (3, model_kwargs["window"], model_kwargs["image_size"], model_kwargs["image_size"])
    summary = model_summary(name, **model_kwargs)
    milliseconds = time_inference(
        model, clip_shape, tuple(batch_sizes), runtime=runtime, repeats=repeats, warmup=warmup
    )
    figures = {"params": float(summary["params"]), "gflops_per_clip": summary["gflops"]}
    figures.update({f"infer_ms_per_sample_b{b}": ms for b, ms in milliseconds.items()})
    return figures
