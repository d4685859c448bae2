"""Where and how tensors are computed: device, autocast precision and memory format.

One `Runtime` object owns the three, so the training loop, evaluation and timing say
`with runtime.autocast():` and `runtime.inputs(clips)` instead of threading a device, an amp
mode and a memory-format flag through every call (nanoGPT's `ctx`). Precision and memory
format decide a run's numbers, so this module is part of the run cache's code fingerprint
(docs/architecture.md, "The run cache").
"""

from __future__ import annotations

import platform
from contextlib import nullcontext
from dataclasses import dataclass, field

import torch
import torch.nn as nn

from bench.recipe.distributed import Distributed

AMP_MODES = ("off", "bf16", "fp16")


def resolve_device(device: str) -> torch.device:
    """`auto` -> CUDA when present, else CPU; `cuda` without a GPU is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device not in {"cpu", "cuda"} and not device.startswith("cuda:"):
        raise ValueError(f"--device must be auto, cpu or cuda, got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for but torch sees no CUDA device")
    return torch.device(device)


def to_memory_format(x: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """`x` in channels_last_3d (5-D) or channels_last (4-D) when asked, else unchanged."""
    if not channels_last or x.dim() not in (4, 5):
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


@dataclass(frozen=True)
class Runtime:
    """Device, autocast precision (`amp`: off | bf16 | fp16), memory format and, under
    torchrun, this process's place among the ranks of a run."""

    device: torch.device
    amp: str = "off"
    channels_last: bool = False
    dist: Distributed = field(default_factory=Distributed)

    def __post_init__(self) -> None:
        if self.amp not in AMP_MODES:
            raise ValueError(f"amp must be one of {', '.join(AMP_MODES)}, got {self.amp!r}")
        if self.amp == "fp16" and self.device.type != "cuda":
            raise ValueError("amp=fp16 needs a CUDA device; use amp=bf16 on the CPU")

    @classmethod
    def create(
        cls,
        device: str = "auto",
        amp: str = "off",
        channels_last: bool = False,
        threads: int | None = None,
        dist: Distributed | None = None,
    ) -> Runtime:
        """The runtime of a run; `threads` sets torch's intra-op thread count, which changes
        a CPU run's numbers (it is part of the run's configuration). Under torchrun on GPUs
        each rank takes the GPU of its local rank."""
        if threads is not None:
            torch.set_num_threads(threads)
        dist = dist or Distributed()
        resolved = resolve_device(device)
        if dist.active and resolved.type == "cuda":
            resolved = torch.device("cuda", dist.local_rank)
            torch.cuda.set_device(resolved)
        return cls(resolved, amp, channels_last, dist)

    def autocast(self):
        """The autocast context of the run's precision (a no-op for amp=off)."""
        if self.amp == "off":
            return nullcontext()
        dtype = torch.bfloat16 if self.amp == "bf16" else torch.float16
        return torch.autocast(device_type=self.device.type, dtype=dtype)

    def model(self, model: nn.Module) -> nn.Module:
        """`model` on the device, its weights in the run's memory format."""
        model = model.to(self.device)
        return apply_channels_last(model) if self.channels_last else model

    def inputs(self, clips: torch.Tensor) -> torch.Tensor:
        """A batch of clips already on the device, in the run's memory format."""
        return to_memory_format(clips, self.channels_last)

    def synchronize(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def device_name(self) -> str:
        """`cuda:<GPU name>` or `cpu:<processor>`, as runs are tagged."""
        if self.device.type == "cuda":
            return f"cuda:{torch.cuda.get_device_name(self.device)}"
        return f"cpu:{platform.processor() or platform.machine()}"
