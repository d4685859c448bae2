"""The model contract: what every model accepts, how its arguments are checked, how width
becomes channels, how weights start (docs/architecture.md, "The model contract").

Every registered factory (`bench.registry`) builds a module whose `model(clip)`, with `clip`
a float tensor `(B, 3, T, H, W)`, returns `(B,)` strictly inside (0, 1): the normalised force
of the clip's last frame. Every factory takes the keyword arguments `window` (T),
`image_size` (H = W), `width` (a multiplier on every channel and hidden size; 1.0 is the
network as published) and `dropout` (before the regression layer), and refuses what it
cannot honour with a ValueError that names the model and the argument; a wrong type is
refused before a wrong range is looked at, with the same exception type. (An unknown keyword
argument is Python's own TypeError.)

This module holds the pieces of that contract every model file shares, so that the files
in `baselines/` and `tdl/` need nothing of `bench` but this module and `bench.registry`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence

import torch
import torch.nn as nn

# One spatial or temporal reduction of a network: (kernel, stride, padding) of a conv or pool.
Reduction = tuple[int, int, int]

# How to find the last norm of a residual block: the dotted name of a submodule of the block
# ("bn3", "conv3.1"), or a function of the block that returns that norm, or None where this
# block adds no residual (an EfficientNet block that changes the width).
FinalNorm = str | Callable[[nn.Module], "nn.Module | None"]


# ---- width -> channels -------------------------------------------------------------------


#: The narrowest a layer is scaled down to: a layer of the published network that has at
#: least this many channels keeps at least this many at any width.
MIN_CHANNELS = 8


def scale_channels(channels: float, width: float) -> int:
    """`channels` of a layer of the published network (width 1.0) at `width`: rounded, and
    never below ``min(channels, MIN_CHANNELS)``.

    The floor is the width-multiplier convention of MobileNet, EfficientNet and timm: a
    network scaled down keeps at least 8 channels in every layer, except a layer that is
    narrower in the published network by design (an attention score, a squeeze-excitation
    reduction), which keeps its own width. Without it a small width leaves layers of 1-4
    channels that no longer compute what the architecture does. `channels` must be the
    published layer's width, never one already scaled. Plain rounding above the floor (no
    rounding to a multiple of 8 as in EfficientNet's own code), so that a parameter count
    moves with `width` the same way in every family; at width 1.0 every layer is as
    published.
    """
    floor = min(max(1, round(channels)), MIN_CHANNELS)
    return max(floor, round(channels * width))


def ratio_channels(channels: float, ratio: float) -> int:
    """A layer of the published network whose width is `ratio` times another's (TDL's action
    pathway, a squeeze-excitation reduction): rounded, at least 1. A design ratio, applied at
    full width; `scale_channels` then scales the result like any other layer."""
    return max(1, round(channels * ratio))


# ---- extents through downsampling --------------------------------------------------------


def reduced_extent(extent: int, reductions: Sequence[Reduction]) -> list[int]:
    """The extents an axis of length `extent` takes through `reductions`, input first.

    Uses the floor formula of `nn.Conv3d` / `nn.MaxPool3d` / `nn.AvgPool3d` (no ceil mode):
    `(n + 2 * padding - kernel) // stride + 1`.
    """
    extents = [extent]
    for kernel, stride, padding in reductions:
        extents.append((extents[-1] + 2 * padding - kernel) // stride + 1)
    return extents


def _smallest_valid_extent(reductions: Sequence[Reduction]) -> int:
    extent = 1
    while min(reduced_extent(extent, reductions)) < 1:
        extent += 1
    return extent


def check_extent(model: str, argument: str, value: int, reductions: Sequence[Reduction]) -> None:
    """Raise ValueError when `value` frames or pixels do not survive the network's downsampling."""
    extents = reduced_extent(value, reductions)
    if min(extents) < 1:
        chain = " -> ".join(str(e) for e in extents)
        raise ValueError(
            f"{argument}={value} is too small for {model}: its downsampling takes it "
            f"{chain}; {argument} must be at least {_smallest_valid_extent(reductions)}"
        )


# ---- argument checks: ValueError naming the model and the argument, type before range ------


def check_int(model: str, argument: str, value: object) -> None:
    """An int (a bool is refused: `True` is no count)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{model}: {argument} must be an int, got {value!r}")


def check_number(model: str, argument: str, value: object) -> None:
    """A finite int or float (a bool is refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{model}: {argument} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{model}: {argument} must be a finite number, got {value!r}")


def check_positive_int(model: str, argument: str, value: object) -> None:
    """An int >= 1."""
    check_int(model, argument, value)
    if value < 1:
        raise ValueError(f"{model}: {argument} must be >= 1, got {value}")


def check_positive_number(model: str, argument: str, value: object, *, note: str = "") -> None:
    """A finite number > 0; `note` is added to the message after "> 0"."""
    check_number(model, argument, value)
    if not value > 0:
        raise ValueError(f"{model}: {argument} must be > 0{note}, got {value}")


def check_probability(model: str, argument: str, value: object) -> None:
    """A drop probability (`dropout`, stochastic depth): a number in [0, 1)."""
    check_number(model, argument, value)
    if not 0 <= value < 1:
        raise ValueError(f"{model}: {argument} must be in [0, 1), got {value}")


def check_choice(model: str, argument: str, value: object, choices: Sequence[object]) -> None:
    """One of `choices`."""
    if value not in tuple(choices):
        raise ValueError(f"{model}: {argument} must be one of {tuple(choices)}, got {value!r}")


def check_positive_ints(
    model: str, argument: str, value: object, *, length: int | None = None
) -> tuple[int, ...]:
    """A non-empty sequence of ints >= 1 (of `length` entries where given), as a tuple."""
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ValueError(f"{model}: {argument} must be a sequence of ints, got {value!r}")
    if length is not None and len(value) != length:
        raise ValueError(
            f"{model}: {argument} needs {length} values, got {len(value)}: {tuple(value)}"
        )
    if not value:
        raise ValueError(f"{model}: {argument} must hold at least one value")
    for entry in value:
        if isinstance(entry, bool) or not isinstance(entry, int) or entry < 1:
            raise ValueError(f"{model}: every {argument} entry must be an int >= 1, got {entry!r}")
    return tuple(value)


def check_model_arguments(
    model: str, *, window: object, image_size: object, width: object, dropout: object
) -> None:
    """Check the four arguments every model takes: all four types first, then the ranges."""
    check_int(model, "window", window)
    check_int(model, "image_size", image_size)
    check_number(model, "width", width)
    check_number(model, "dropout", dropout)
    check_positive_int(model, "window", window)
    check_positive_int(model, "image_size", image_size)
    check_positive_number(model, "width", width, note=" (1.0 = the published network)")
    check_probability(model, "dropout", dropout)


def check_clip(model: str, clip: torch.Tensor, *, window: int, image_size: int) -> None:
    """Refuse a clip that is not `(B, 3, window, image_size, image_size)` (the model's build)."""
    expected = (3, window, image_size, image_size)
    if clip.dim() != 5 or tuple(clip.shape[1:]) != expected:
        raise ValueError(
            f"{model} was built for clips (B, {', '.join(map(str, expected))}) "
            f"(channels, window, image_size, image_size); got {tuple(clip.shape)}"
        )


# ---- which frames a model reads ------------------------------------------------------------


def frames_read(model: nn.Module, window: int) -> list[int] | None:
    """The positions (0-based, ascending) of a window's frames that `model`'s forward reads,
    or None when it reads them all.

    A model declares them as its attribute `frames_read`: a sequence of positions, negative
    ones counting from the window's end (a single-frame model: ``(-1,)``); a model without
    the attribute reads every frame. The recipe standardises and augments only these frames
    and hands the model zeros in the others (`bench.recipe.train`), so a declaration must be exact:
    the contract test checks that the model's output ignores every other frame. A DDP or
    compiled wrapper is looked through."""
    for wrapped in ("module", "_orig_mod"):
        model = getattr(model, wrapped, model)
    declared = getattr(model, "frames_read", None)
    if declared is None:
        return None
    positions = sorted({int(p) % window for p in declared if -window <= int(p) < window})
    if len(positions) != len(set(declared)) or not positions:
        raise ValueError(f"{type(model).__name__}.frames_read = {tuple(declared)!r}: expected "
                         f"distinct positions in a window of {window} frames")  # fmt: skip
    return positions if len(positions) < window else None


# ---- how weights start -------------------------------------------------------------------

_NORMS = (nn.BatchNorm2d, nn.BatchNorm3d)


def initialise_weights(
    model: nn.Module,
    conv_mode: str = "fan_out",
    *,
    residual_blocks: Mapping[type[nn.Module], FinalNorm] | None = None,
) -> None:
    """Kaiming-normal convolutions (ReLU gain), unit-scale zero-shift norms, and small linear
    layers with zero bias, so a fresh model's sigmoid output starts near 0.5.

    `conv_mode` "fan_out" is torchvision's choice for ResNet, VGG and EfficientNet; DenseNet
    uses "fan_in" (torchvision's too): its 1x1 bottlenecks read up to a thousand concatenated
    maps, and fan-out scaling would inflate them layer after layer. LSTMs keep PyTorch's own
    uniform initialisation.

    `residual_blocks`, where given, then goes to `zero_init_final_norm`. Modules are visited in
    `model.modules()` order and only convolutions and linear layers draw random numbers, so
    the same seed gives the same weights whatever residual blocks are named.
    """
    for module in model.modules():
        if isinstance(module, nn.Conv2d | nn.Conv3d):
            nn.init.kaiming_normal_(module.weight, mode=conv_mode, nonlinearity="relu")
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, _NORMS):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, 0.0, 0.01)
            nn.init.zeros_(module.bias)
    if residual_blocks:
        zero_init_final_norm(model, residual_blocks)


def final_norms(
    model: nn.Module, residual_blocks: Mapping[type[nn.Module], FinalNorm]
) -> Iterable[nn.Module]:
    """The last norm of every residual block of `model`, in `model.modules()` order.

    `residual_blocks` maps a block class to how its last norm is found (see `FinalNorm`);
    a block that finds none (returns None) is skipped. Raises TypeError where the module
    found is no batch norm: that is a mistake in the mapping, not a bad argument.
    """
    for module in model.modules():
        finder = next((f for cls, f in residual_blocks.items() if isinstance(module, cls)), None)
        if finder is None:
            continue
        norm = module.get_submodule(finder) if isinstance(finder, str) else finder(module)
        if norm is None:
            continue
        if not isinstance(norm, _NORMS):
            raise TypeError(
                f"the last norm of {type(module).__name__} should be a batch norm, "
                f"found {type(norm).__name__}"
            )
        yield norm


def zero_init_final_norm(
    model: nn.Module, residual_blocks: Mapping[type[nn.Module], FinalNorm]
) -> int:
    """Start every residual block of `model` as the identity: the scale of its last norm at 0.

    The residual branch then adds nothing until training moves that scale, so an untrained
    deep network neither explodes nor saturates the sigmoid (PySlowFast's ZERO_INIT_FINAL_BN,
    torchvision's `zero_init_residual`; Goyal et al. 2017). Draws no random numbers. Returns
    how many norms were zeroed.
    """
    count = 0
    for norm in final_norms(model, residual_blocks):
        nn.init.zeros_(norm.weight)
        count += 1
    return count
