"""The paper's comparison models (Tables 1 and 2), one file per family.

| family (file)           | models                                   | paper            |
|-------------------------|------------------------------------------|------------------|
| `frame_cnn`             | `vgg19`, `resnet50`                      | Table 1 (a), (b) |
| `cnn_lstm`              | `vgg19_lstm`, `resnet50_lstm`            | Table 1 (c), (d) |
| `c3d_attention_lstm`    | `c3d_attention_lstm`                     | Table 1 (e), [19]|
| `densenet3d`            | `c3d_densenet3d`                         | Table 2          |
| `t3d`                   | `t3d_efficientnet_b0`, `t3d_resnet50`    | Table 2          |

Every factory follows the contract of DESIGN.md: `model(clip)` with `clip` a float tensor
`(B, 3, T, H, W)` returns `(B,)` in (0, 1), the normalised force of the clip's last frame.
Every factory takes keyword arguments `window` (T), `image_size` (H = W), `width` (a
multiplier on every channel and hidden size; 1.0 is the network as published) and `dropout`
(before the regression layer), and refuses what it cannot honour.

This module holds the few pieces of that contract every family shares: how `width` turns
into channel counts, how arguments and clips are checked, how weights are initialised.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn

# One spatial or temporal reduction of a network: (kernel, stride, padding) of a conv or pool.
Reduction = tuple[int, int, int]


def scale_channels(channels: int, width: float) -> int:
    """`channels` of the published network scaled by `width`, rounded, at least 1.

    Plain rounding (no rounding to a multiple of 8 as in EfficientNet's own code) so that a
    parameter count moves with `width` the same way in every family.
    """
    return max(1, round(channels * width))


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


def check_positive_int(model: str, argument: str, value: object) -> None:
    """An int >= 1 (a bool is refused: `True` is no count)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{model}: {argument} must be an int, got {value!r}")
    if value < 1:
        raise ValueError(f"{model}: {argument} must be >= 1, got {value}")


def check_model_arguments(
    model: str, *, window: int, image_size: int, width: float, dropout: float
) -> None:
    """Check the four arguments every model takes; errors name the model and the argument."""
    check_positive_int(model, "window", window)
    check_positive_int(model, "image_size", image_size)
    if isinstance(width, bool) or not isinstance(width, int | float):
        raise TypeError(f"{model}: width must be a number, got {width!r}")
    if not width > 0:
        raise ValueError(f"{model}: width must be > 0 (1.0 = the published network), got {width}")
    if isinstance(dropout, bool) or not isinstance(dropout, int | float):
        raise TypeError(f"{model}: dropout must be a number, got {dropout!r}")
    if not 0 <= dropout < 1:
        raise ValueError(f"{model}: dropout must be in [0, 1), got {dropout}")


def check_probability(model: str, argument: str, value: float) -> None:
    """A drop probability other than `dropout` (e.g. stochastic depth): in [0, 1)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{model}: {argument} must be a number, got {value!r}")
    if not 0 <= value < 1:
        raise ValueError(f"{model}: {argument} must be in [0, 1), got {value}")


def check_clip(model: str, clip: torch.Tensor, *, window: int, image_size: int) -> None:
    """Refuse a clip that is not `(B, 3, window, image_size, image_size)` (the model's build)."""
    expected = (3, window, image_size, image_size)
    if clip.dim() != 5 or tuple(clip.shape[1:]) != expected:
        raise ValueError(
            f"{model} was built for clips (B, {', '.join(map(str, expected))}) "
            f"(channels, window, image_size, image_size); got {tuple(clip.shape)}"
        )


def initialise_weights(model: nn.Module, conv_mode: str = "fan_out") -> None:
    """Kaiming-normal convolutions (ReLU gain), unit-scale zero-shift norms, and small linear
    layers with zero bias, so a fresh model's sigmoid output starts near 0.5.

    `conv_mode` "fan_out" is torchvision's choice for ResNet, VGG and EfficientNet; DenseNet
    uses "fan_in" (torchvision's too): its 1x1 bottlenecks read up to a thousand concatenated
    maps, and fan-out scaling would inflate them layer after layer. LSTMs keep PyTorch's own
    uniform initialisation.
    """
    for module in model.modules():
        if isinstance(module, nn.Conv2d | nn.Conv3d):
            nn.init.kaiming_normal_(module.weight, mode=conv_mode, nonlinearity="relu")
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.BatchNorm2d | nn.BatchNorm3d):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, 0.0, 0.01)
            nn.init.zeros_(module.bias)
