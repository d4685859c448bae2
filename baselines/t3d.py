"""T3D: Temporal 3D ConvNets with Temporal Transition Layers (Table 2).

Diba, Fayyaz, Sharma, Karami, Arzani, Yousefzadeh and Van Gool, "Temporal 3D ConvNets: new
architecture and transfer learning for video classification", arXiv 1711.08200 (2017).
A Temporal Transition Layer (TTL) looks at the features with several temporal depths at once
and then halves the resolution; T3D puts TTLs where its 3D backbone would downsample:

```
TTL: BN -> ReLU -> [conv 1x1x1 | conv 3x3x3 | conv 6x3x3]  (parallel, `ttl_depths`)
     -> concatenate -> conv 1x1x1 (back to the stage's channels) -> avg-pool 2x2x2

t3d_resnet50:        stem -> res2 -> TTL -> res3 -> TTL -> res4 -> TTL -> res5 -> head
t3d_efficientnet_b0: stem -> s1 -> TTL -> s2 -> TTL -> s3 -> TTL -> s4 -> s5 -> TTL -> s6 -> s7
                     -> conv 1x1x1 (1280) -> head
head: global average pool -> Dropout -> Linear(1) -> sigmoid
```

What the paper (and T3D's paper) leave open, and what is chosen here:
- Even temporal depths (6 in the default (1, 3, 6)) cannot be padded symmetrically: a depth-k
  branch is padded (k - 1) // 2 frames before and k // 2 after (6: 2 and 3), zeros, so every
  branch keeps T frames and the branches concatenate. A depth-1 branch is 1x1x1, a deeper one
  k x 3 x 3 (T3D's figure).
- Branch width: T3D's DenseNet uses 128 maps per branch; here 128 x width, capped at the
  TTL's input channels so that a TTL never widens a thin EfficientNet stage (EfficientNet's
  TTLs take 16/24/40/112 channels; ResNet's 256/512/1024 x width, so 128 x width).
- Where the TTLs go: exactly where the backbone downsamples (ResNet-50: before res3, res4,
  res5; EfficientNet-B0: before stages 2, 3, 4 and 6, the stride-2 stages). The TTL's 2x2x2
  pool replaces the backbone's stride there (the stage itself then runs at stride 1), so each
  TTL halves time as well as space.
- 3D ResNet-50 (Hara et al. 2018): stem conv 7x7x7 stride (1, 2, 2), max-pool 3x3x3 stride 2;
  bottleneck blocks 1x1x1 - 3x3x3 - 1x1x1 (torchvision's video `Bottleneck`), layers
  3/4/6/3. Time: T -> T/2 (max-pool) -> /8 (TTLs); `window` >= 15, `image_size` >= 29.
- 3D EfficientNet-B0: MBConv blocks with 3D depthwise kernels k x k x k, squeeze-excitation
  (a quarter of the block's input channels), SiLU, stochastic depth up to
  `stochastic_depth` (B0's 0.2), B0's stage table; stem conv 3x3x3 stride (1, 2, 2), head
  conv 1x1x1 to 1280. Time: T -> /16 (four TTLs); `window` >= 16, `image_size` >= 31.
  Channels are scaled by plain rounding, not rounded to multiples of 8, so that `width`
  scales parameters like everywhere else in the suite. Default dropout 0.2 (B0's).
- Weights: Kaiming-normal convolutions, unit BN, a small zero-bias regression layer; the
  last BN of every residual block (ResNet's bottlenecks, EfficientNet's MBConv blocks that
  keep their width and so add their input) starts at zero, so every residual block starts
  as the identity (PySlowFast's ZERO_INIT_FINAL_BN, torchvision's `zero_init_residual`).
  Without it the residual sums of an untrained 3D ResNet-50 in eval mode (where BN does
  not renormalise) grow through its 16 blocks until the sigmoid saturates: exactly 1.0 in
  float32 on a random clip at T=32, 32x32, width 1/8.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.video import resnet as tv_video_resnet
from torchvision.ops import StochasticDepth

from bench.contract import (
    FinalNorm,
    Reduction,
    check_clip,
    check_extent,
    check_model_arguments,
    check_positive_ints,
    check_probability,
    initialise_weights,
    scale_channels,
)
from bench.registry import register_model

TTL_DEPTHS = (1, 3, 6)
TTL_BRANCH_CHANNELS = 128
TTL_POOL: Reduction = (2, 2, 0)


class TemporalBranch(nn.Module):
    """One TTL branch: a conv of temporal depth `depth` that keeps T, H and W.

    The temporal padding is (depth - 1) // 2 before and depth // 2 after, so even depths
    keep T too; `F.pad` does it because `nn.Conv3d` pads both sides alike.
    """

    def __init__(self, in_channels: int, out_channels: int, depth: int) -> None:
        super().__init__()
        self.depth = depth
        spatial = 1 if depth == 1 else 3
        self.padding = (spatial // 2,) * 4 + ((depth - 1) // 2, depth // 2)  # (W, W, H, H, T, T)
        self.conv = nn.Conv3d(
            in_channels, out_channels, kernel_size=(depth, spatial, spatial), bias=False
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(features, self.padding))


class TemporalTransitionLayer(nn.Module):
    """T3D's TTL: BN-ReLU, parallel convs of several temporal depths, concat, 1x1x1, pool."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        branch_channels: int,
        depths: Sequence[int] = TTL_DEPTHS,
    ) -> None:
        super().__init__()
        self.norm = nn.BatchNorm3d(in_channels)
        self.relu = nn.ReLU(inplace=True)
        self.branches = nn.ModuleList(
            TemporalBranch(in_channels, branch_channels, depth) for depth in depths
        )
        self.fuse = nn.Conv3d(branch_channels * len(depths), out_channels, 1, bias=False)
        kernel, stride, _ = TTL_POOL
        self.pool = nn.AvgPool3d(kernel_size=kernel, stride=stride)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        features = self.relu(self.norm(features))
        features = torch.cat([branch(features) for branch in self.branches], dim=1)
        return self.pool(self.fuse(features))


# ---- 3D ResNet-50 -------------------------------------------------------------------------

RESNET50_STAGES: list[tuple[int, int]] = [(3, 64), (4, 128), (6, 256), (3, 512)]
RESNET_STEM_CHANNELS = 64


def resnet50_3d_stage(in_channels: int, planes: int, blocks: int) -> nn.Sequential:
    """Bottleneck 3D blocks (torchvision's video `Bottleneck` with 3x3x3 convs), stride 1."""
    block = tv_video_resnet.Bottleneck
    out_channels = planes * block.expansion
    downsample = None
    if in_channels != out_channels:
        downsample = nn.Sequential(
            nn.Conv3d(in_channels, out_channels, kernel_size=1, bias=False),
            nn.BatchNorm3d(out_channels),
        )
    conv = tv_video_resnet.Conv3DSimple
    layers = [block(in_channels, planes, conv, stride=1, downsample=downsample)]
    layers += [block(out_channels, planes, conv) for _ in range(1, blocks)]
    return nn.Sequential(*layers)


# ---- 3D EfficientNet-B0 -------------------------------------------------------------------

# EfficientNet-B0 (Tan & Le 2019, Table 1): expand ratio, channels, repeats, stride, kernel.
EFFICIENTNET_B0_STAGES: list[tuple[int, int, int, int, int]] = [
    (1, 16, 1, 1, 3),
    (6, 24, 2, 2, 3),
    (6, 40, 2, 2, 5),
    (6, 80, 3, 2, 3),
    (6, 112, 3, 1, 5),
    (6, 192, 4, 2, 5),
    (6, 320, 1, 1, 3),
]
EFFICIENTNET_STEM_CHANNELS = 32
EFFICIENTNET_HEAD_CHANNELS = 1280


class SqueezeExcitation3d(nn.Module):
    """Channel gates from globally pooled features (Hu et al. 2018), 3D, SiLU inside."""

    def __init__(self, channels: int, squeeze_channels: int) -> None:
        super().__init__()
        self.reduce = nn.Conv3d(channels, squeeze_channels, kernel_size=1)
        self.expand = nn.Conv3d(squeeze_channels, channels, kernel_size=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        scale = features.mean(dim=(2, 3, 4), keepdim=True)
        scale = torch.sigmoid(self.expand(F.silu(self.reduce(scale))))
        return features * scale


class MBConv3d(nn.Module):
    """Inverted residual: 1x1x1 expand, depthwise kxkxk, squeeze-excitation, 1x1x1 project."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        expand_ratio: int,
        kernel_size: int,
        stochastic_depth: float,
        squeeze_channels: int | None = None,
        residual: bool | None = None,
    ) -> None:
        super().__init__()
        hidden = in_channels * expand_ratio
        if squeeze_channels is None:  # the published reduction: a quarter of the block's input
            squeeze_channels = max(1, in_channels // 4)
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers += [
                nn.Conv3d(in_channels, hidden, kernel_size=1, bias=False),
                nn.BatchNorm3d(hidden),
                nn.SiLU(inplace=True),
            ]
        layers += [
            nn.Conv3d(
                hidden,
                hidden,
                kernel_size,
                padding=kernel_size // 2,
                groups=hidden,
                bias=False,
            ),
            nn.BatchNorm3d(hidden),
            nn.SiLU(inplace=True),
            SqueezeExcitation3d(hidden, squeeze_channels),
            nn.Conv3d(hidden, out_channels, kernel_size=1, bias=False),
            nn.BatchNorm3d(out_channels),
        ]
        self.block = nn.Sequential(*layers)
        # Whether the block adds its input: where the published block keeps its width (a
        # reduced width can make a published widening block's widths equal: it stays plain).
        self.residual = in_channels == out_channels if residual is None else residual
        if self.residual and in_channels != out_channels:
            raise ValueError(f"MBConv3d: a residual block needs equal widths, got "
                             f"{in_channels} -> {out_channels}")  # fmt: skip
        self.stochastic_depth = StochasticDepth(stochastic_depth, "row")

    def final_norm(self) -> nn.Module | None:
        """The BN after the projection conv where the block adds its input, else None."""
        return self.block[-1] if self.residual else None

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        out = self.block(features)
        if self.residual:
            out = self.stochastic_depth(out) + features
        return out


# ---- T3D ----------------------------------------------------------------------------------


@dataclass
class Backbone:
    """A 3D backbone cut into stages, for T3D to put TTLs between."""

    stem: nn.Module
    stages: list[nn.Module]
    stage_in_channels: list[int]
    ttl_before: tuple[int, ...]  # indices of the stages that downsample (a TTL precedes them)
    head: nn.Module
    feature_dim: int


# The residual blocks of the backbones and how to find their last norm (bench.contract).
RESIDUAL_BLOCKS: dict[type[nn.Module], FinalNorm] = {
    tv_video_resnet.Bottleneck: "conv3.1",
    MBConv3d: MBConv3d.final_norm,
}


def resnet50_3d(width: float, stochastic_depth: float) -> Backbone:
    """3D ResNet-50 (Hara et al. 2018) without its strides: TTLs downsample instead."""
    del stochastic_depth  # not part of ResNet-50; `t3d_resnet50` does not take the argument
    channels = scale_channels(RESNET_STEM_CHANNELS, width)
    stem = nn.Sequential(
        nn.Conv3d(3, channels, kernel_size=7, stride=(1, 2, 2), padding=3, bias=False),
        nn.BatchNorm3d(channels),
        nn.ReLU(inplace=True),
        nn.MaxPool3d(kernel_size=3, stride=2, padding=1),
    )
    stages, in_channels = [], []
    for blocks, planes in RESNET50_STAGES:
        in_channels.append(channels)
        stages.append(resnet50_3d_stage(channels, scale_channels(planes, width), blocks))
        channels = scale_channels(planes, width) * tv_video_resnet.Bottleneck.expansion
    return Backbone(stem, stages, in_channels, (1, 2, 3), nn.Identity(), channels)


def efficientnet_b0_3d(width: float, stochastic_depth: float) -> Backbone:
    """3D EfficientNet-B0 without its strides: TTLs downsample instead. Each block's
    squeeze-excitation reduction is a quarter of its published input width, scaled as a
    layer of its own (`scale_channels`: a reduction of 4 or 6 channels keeps them)."""
    published = EFFICIENTNET_STEM_CHANNELS  # the block input's width at width 1.0
    channels = scale_channels(EFFICIENTNET_STEM_CHANNELS, width)
    stem = nn.Sequential(
        nn.Conv3d(3, channels, kernel_size=3, stride=(1, 2, 2), padding=1, bias=False),
        nn.BatchNorm3d(channels),
        nn.SiLU(inplace=True),
    )
    total_blocks = sum(repeats for _, _, repeats, _, _ in EFFICIENTNET_B0_STAGES)
    stages, in_channels, ttl_before = [], [], []
    block_index = 0
    for index, (expand, base, repeats, stride, kernel) in enumerate(EFFICIENTNET_B0_STAGES):
        if stride == 2:
            ttl_before.append(index)
        in_channels.append(channels)
        out_channels = scale_channels(base, width)
        blocks = []
        for _ in range(repeats):
            # Stochastic depth grows linearly with depth, as in torchvision's EfficientNet.
            drop = stochastic_depth * block_index / total_blocks
            blocks.append(
                MBConv3d(
                    channels,
                    out_channels,
                    expand_ratio=expand,
                    kernel_size=kernel,
                    stochastic_depth=drop,
                    squeeze_channels=scale_channels(max(1, published // 4), width),
                    residual=published == base,
                )
            )
            channels, published = out_channels, base
            block_index += 1
        stages.append(nn.Sequential(*blocks))
    head_channels = scale_channels(EFFICIENTNET_HEAD_CHANNELS, width)
    head = nn.Sequential(
        nn.Conv3d(channels, head_channels, kernel_size=1, bias=False),
        nn.BatchNorm3d(head_channels),
        nn.SiLU(inplace=True),
    )
    return Backbone(stem, stages, in_channels, tuple(ttl_before), head, head_channels)


# Per backbone: its builder and its reductions of time and of space before the TTLs (the
# stem), and the number of TTLs, each a 2x2x2 average pool.
BACKBONES: dict[
    str, tuple[Callable[[float, float], Backbone], list[Reduction], list[Reduction], int]
] = {
    "resnet50": (resnet50_3d, [(7, 1, 3), (3, 2, 1)], [(7, 2, 3), (3, 2, 1)], 3),
    "efficientnet_b0": (efficientnet_b0_3d, [(3, 1, 1)], [(3, 2, 1)], 4),
}


def backbone_reductions(backbone: str) -> tuple[list[Reduction], list[Reduction]]:
    """(time, space) reductions of T3D with this backbone, stem first, then one per TTL."""
    _, temporal, spatial, ttls = BACKBONES[backbone]
    return temporal + [TTL_POOL] * ttls, spatial + [TTL_POOL] * ttls


class T3D(nn.Module):
    """T3D regressor: a 3D backbone with TTLs where it downsamples, pooled, one sigmoid."""

    def __init__(
        self,
        name: str,
        backbone: str,
        *,
        window: int,
        image_size: int,
        width: float,
        dropout: float,
        ttl_depths: Sequence[int] = TTL_DEPTHS,
        stochastic_depth: float = 0.0,
    ) -> None:
        super().__init__()
        self.name = name
        self.window = window
        self.image_size = image_size
        layout = BACKBONES[backbone][0](width, stochastic_depth)
        self.stem = layout.stem
        layers: list[nn.Module] = []
        for index, (stage, in_channels) in enumerate(
            zip(layout.stages, layout.stage_in_channels, strict=True)
        ):
            if index in layout.ttl_before:
                branch = min(scale_channels(TTL_BRANCH_CHANNELS, width), in_channels)
                layers.append(TemporalTransitionLayer(in_channels, in_channels, branch, ttl_depths))
            layers.append(stage)
        self.features = nn.Sequential(*layers)
        self.head = layout.head
        self.feature_dim = layout.feature_dim
        self.dropout = nn.Dropout(p=dropout)
        self.regressor = nn.Linear(layout.feature_dim, 1)
        initialise_weights(self, residual_blocks=RESIDUAL_BLOCKS)

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        check_clip(self.name, clip, window=self.window, image_size=self.image_size)
        features = self.head(self.features(self.stem(clip)))
        pooled = features.mean(dim=(2, 3, 4))
        return torch.sigmoid(self.regressor(self.dropout(pooled))).squeeze(1)


def _build(
    name: str,
    backbone: str,
    *,
    window: int,
    image_size: int,
    width: float,
    dropout: float,
    ttl_depths: Sequence[int],
    stochastic_depth: float,
) -> T3D:
    check_model_arguments(name, window=window, image_size=image_size, width=width, dropout=dropout)
    check_probability(name, "stochastic_depth", stochastic_depth)
    depths = check_positive_ints(name, "ttl_depths", ttl_depths)
    temporal, spatial = backbone_reductions(backbone)
    check_extent(name, "window", window, temporal)
    check_extent(name, "image_size", image_size, spatial)
    return T3D(
        name,
        backbone,
        window=window,
        image_size=image_size,
        width=width,
        dropout=dropout,
        ttl_depths=depths,
        stochastic_depth=stochastic_depth,
    )


@register_model(family="t3d")
def t3d_efficientnet_b0(
    *,
    window: int = 32,
    image_size: int = 112,
    width: float = 1.0,
    dropout: float = 0.2,
    stochastic_depth: float = 0.2,
    ttl_depths: Sequence[int] = TTL_DEPTHS,
) -> nn.Module:
    """T3D with a 3D EfficientNet-B0 backbone, TTLs before its stride-2 stages (Table 2)."""
    return _build(
        "t3d_efficientnet_b0",
        "efficientnet_b0",
        window=window,
        image_size=image_size,
        width=width,
        dropout=dropout,
        ttl_depths=ttl_depths,
        stochastic_depth=stochastic_depth,
    )


@register_model(family="t3d")
def t3d_resnet50(
    *,
    window: int = 32,
    image_size: int = 112,
    width: float = 1.0,
    dropout: float = 0.5,
    ttl_depths: Sequence[int] = TTL_DEPTHS,
) -> nn.Module:
    """T3D with a 3D ResNet-50 backbone, TTLs before res3, res4 and res5 (Table 2)."""
    return _build(
        "t3d_resnet50",
        "resnet50",
        window=window,
        image_size=image_size,
        width=width,
        dropout=dropout,
        ttl_depths=ttl_depths,
        stochastic_depth=0.0,
    )
