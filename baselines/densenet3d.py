"""3D DenseNet-121: Table 2 "C3D-Desnet3D".

A DenseNet-BC (Huang et al. 2017) with every 2D operation made 3D, as in Hara, Kataoka and
Satoh 2018 ("Can spatiotemporal 3D CNNs retrace the history of 2D CNNs and ImageNet?", their
3D-ResNets-PyTorch `densenet.py`) and Diba et al.'s DenseNet3D (the T3D paper):

```
clip (B, 3, T, H, W)
  -> conv 7x7x7, stride (1, 2, 2), 64 ch -> BN -> ReLU -> max-pool 3x3x3 stride 2
  -> dense block 6  -> transition -> dense block 12 -> transition
  -> dense block 24 -> transition -> dense block 16 -> BN -> ReLU
  -> global average pool -> Dropout -> Linear(1) -> sigmoid
dense layer: BN-ReLU-conv 1x1x1 (bn_size x growth) - BN-ReLU-conv 3x3x3 (growth), concatenated
transition:  BN-ReLU-conv 1x1x1 (compression 0.5) - avg-pool 2x2x2 stride 2
```

What the paper leaves open, and what is chosen here:
- DenseNet-121's configuration: growth rate 32, blocks (6, 12, 24, 16), 64 initial features,
  bn_size 4, compression 0.5. `width` scales the growth rate and the initial features (so
  every layer's channels); bn_size and compression are ratios and stay.
- Temporal stride of the stem: 1 (Hara et al.'s default `conv1_t_stride=1`); time is halved
  by the stem's max-pool and by each of the three transitions, T -> T/16 overall (32 -> 2).
  So `window` must be at least 15 and `image_size` at least 29.
- No dropout inside dense layers (Hara et al.'s default); `dropout` before the regression
  layer. Weights: Kaiming-normal convolutions (fan-in, as torchvision's DenseNet), unit BN, a
  small zero-bias regression layer.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from bench.contract import (
    Reduction,
    check_clip,
    check_extent,
    check_model_arguments,
    initialise_weights,
    scale_channels,
)
from bench.registry import register_model

DENSENET121_BLOCKS = (6, 12, 24, 16)
GROWTH_RATE = 32
INITIAL_FEATURES = 64
BN_SIZE = 4
COMPRESSION = 0.5

STEM_TEMPORAL = (7, 1, 3)  # kernel, stride, padding of the stem conv along time
STEM_SPATIAL = (7, 2, 3)
STEM_POOL = (3, 2, 1)  # max-pool 3x3x3, stride 2 in time and space
TRANSITION_POOL = (2, 2, 0)
TEMPORAL_REDUCTIONS: list[Reduction] = [STEM_TEMPORAL, STEM_POOL] + [TRANSITION_POOL] * 3
SPATIAL_REDUCTIONS: list[Reduction] = [STEM_SPATIAL, STEM_POOL] + [TRANSITION_POOL] * 3


class DenseLayer3d(nn.Module):
    """BN-ReLU-conv1x1x1-BN-ReLU-conv3x3x3; its `growth_rate` new maps join its input."""

    def __init__(self, in_channels: int, growth_rate: int, bn_size: int) -> None:
        super().__init__()
        bottleneck = bn_size * growth_rate
        self.layers = nn.Sequential(
            nn.BatchNorm3d(in_channels),
            nn.ReLU(inplace=True),
            nn.Conv3d(in_channels, bottleneck, kernel_size=1, bias=False),
            nn.BatchNorm3d(bottleneck),
            nn.ReLU(inplace=True),
            nn.Conv3d(bottleneck, growth_rate, kernel_size=3, padding=1, bias=False),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.cat([features, self.layers(features)], dim=1)


class DenseBlock3d(nn.Sequential):
    def __init__(self, layers: int, in_channels: int, growth_rate: int, bn_size: int) -> None:
        super().__init__(
            *(
                DenseLayer3d(in_channels + index * growth_rate, growth_rate, bn_size)
                for index in range(layers)
            )
        )
        self.out_channels = in_channels + layers * growth_rate


class Transition3d(nn.Sequential):
    """BN-ReLU-conv1x1x1 (channel compression), then 2x2x2 average pooling."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            nn.BatchNorm3d(in_channels),
            nn.ReLU(inplace=True),
            nn.Conv3d(in_channels, out_channels, kernel_size=1, bias=False),
            nn.AvgPool3d(kernel_size=2, stride=2),
        )


class DenseNet3D(nn.Module):
    """3D DenseNet-BC regressor; `block_config` etc. default to DenseNet-121."""

    name = "c3d_densenet3d"

    def __init__(
        self,
        *,
        window: int,
        image_size: int,
        width: float = 1.0,
        dropout: float = 0.5,
        block_config: tuple[int, ...] = DENSENET121_BLOCKS,
        growth_rate: int = GROWTH_RATE,
        initial_features: int = INITIAL_FEATURES,
        bn_size: int = BN_SIZE,
        compression: float = COMPRESSION,
    ) -> None:
        super().__init__()
        self.window = window
        self.image_size = image_size
        growth = scale_channels(growth_rate, width)
        channels = scale_channels(initial_features, width)
        (t_kernel, t_stride, t_pad), (s_kernel, s_stride, s_pad) = STEM_TEMPORAL, STEM_SPATIAL
        self.stem = nn.Sequential(
            nn.Conv3d(
                3,
                channels,
                kernel_size=(t_kernel, s_kernel, s_kernel),
                stride=(t_stride, s_stride, s_stride),
                padding=(t_pad, s_pad, s_pad),
                bias=False,
            ),
            nn.BatchNorm3d(channels),
            nn.ReLU(inplace=True),
            nn.MaxPool3d(kernel_size=STEM_POOL[0], stride=STEM_POOL[1], padding=STEM_POOL[2]),
        )
        stages: list[nn.Module] = []
        for index, layers in enumerate(block_config):
            block = DenseBlock3d(layers, channels, growth, bn_size)
            stages.append(block)
            channels = block.out_channels
            if index < len(block_config) - 1:
                compressed = int(channels * compression)
                stages.append(Transition3d(channels, compressed))
                channels = compressed
        self.features = nn.Sequential(*stages)
        self.head = nn.Sequential(nn.BatchNorm3d(channels), nn.ReLU(inplace=True))
        self.feature_dim = channels
        self.dropout = nn.Dropout(p=dropout)
        self.regressor = nn.Linear(channels, 1)
        initialise_weights(self, conv_mode="fan_in")

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        check_clip(self.name, clip, window=self.window, image_size=self.image_size)
        features = self.head(self.features(self.stem(clip)))
        pooled = features.mean(dim=(2, 3, 4))
        return torch.sigmoid(self.regressor(self.dropout(pooled))).squeeze(1)


@register_model(family="densenet3d")
def c3d_densenet3d(
    *, window: int = 32, image_size: int = 112, width: float = 1.0, dropout: float = 0.5
) -> nn.Module:
    """3D DenseNet-121 (growth 32, blocks 6/12/24/16; Hara et al. 2018), Table 2."""
    name = DenseNet3D.name
    check_model_arguments(name, window=window, image_size=image_size, width=width, dropout=dropout)
    check_extent(name, "window", window, TEMPORAL_REDUCTIONS)
    check_extent(name, "image_size", image_size, SPATIAL_REDUCTIONS)
    return DenseNet3D(window=window, image_size=image_size, width=width, dropout=dropout)
