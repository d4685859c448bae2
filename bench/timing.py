"""Inference timing done the way timm's benchmark does it.

Model in eval mode, `torch.inference_mode`, warm-up passes, device synchronisation around
each timed pass, the median of repeated timings. Reported as milliseconds per sample.
"""

from __future__ import annotations

import statistics
import time
from contextlib import nullcontext

import torch
import torch.nn as nn


def resolve_device(device: str) -> torch.device:
    """`auto` -> CUDA when present, else CPU; `cuda` without a GPU is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device not in {"cpu", "cuda"} and not device.startswith("cuda:"):
        raise ValueError(f"--device must be auto, cpu or cuda, got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for but torch sees no CUDA device")
    return torch.device(device)


def autocast(device: torch.device, amp: str):
    """The autocast context of an `amp` mode (off | bf16 | fp16)."""
    if amp == "off":
        return nullcontext()
    if amp == "fp16" and device.type != "cuda":
        raise ValueError("amp=fp16 needs a CUDA device; use amp=bf16 on the CPU")
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


def to_memory_format(x: torch.Tensor, channels_last: bool) -> torch.Tensor:
    if not channels_last:
        return x
    return x.contiguous(
        memory_format=torch.channels_last_3d if x.dim() == 5 else torch.channels_last
    )


def apply_channels_last(model: nn.Module) -> nn.Module:
    """Put 5-D weights in channels_last_3d and 4-D weights in channels_last, in place.

    `Module.to(memory_format=...)` takes one format for all; models here mix 2-D and 3-D
    convolutions (the LSTM baselines), so each weight gets the format of its rank.
    """
    for param in model.parameters():
        if param.dim() in (4, 5):
            param.data = to_memory_format(param.data, True)
    return model


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_inference(
    model: nn.Module,
    clip_shape: tuple[int, int, int, int],
    batch_sizes: tuple[int, ...] = (1, 32),
    *,
    device: torch.device,
    repeats: int = 10,
    warmup: int = 3,
    amp: str = "off",
    channels_last: bool = False,
) -> dict[int, float]:
    """Median milliseconds per sample of `model` on random clips `(B, *clip_shape)`."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got {repeats} and {warmup}")
    was_training = model.training
    model.eval()
    results: dict[int, float] = {}
    generator = torch.Generator().manual_seed(0)
    try:
        with torch.inference_mode():
            for batch_size in batch_sizes:
                clip = torch.randn((batch_size, *clip_shape), generator=generator).to(device)
                clip = to_memory_format(clip, channels_last)
                timings = []
                for i in range(warmup + repeats):
                    synchronize(device)
                    start = time.perf_counter()
                    with autocast(device, amp):
                        model(clip)
                    synchronize(device)
                    if i >= warmup:
                        timings.append(time.perf_counter() - start)
                results[batch_size] = 1000.0 * statistics.median(timings) / batch_size
    finally:
        model.train(was_training)
    return results
