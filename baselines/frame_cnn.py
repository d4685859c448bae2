"""Single-frame CNN regressors: Table 1 (a) VGG19 and (b) "Resnet" (ResNet-50).

Both see only the clip's last frame, the frame whose force is the target, and regress it
with one sigmoid output. At `width=1.0` each network is torchvision's (`vgg19`, `resnet50`,
`weights=None`) with a one-output head: same layers, same parameter names and shapes (the
tests compare state dicts). Below 1.0 the same topology is built with every channel and
hidden size scaled by `width`.

What the paper leaves open, and what is chosen here:
- Which ResNet: He et al.'s ResNet-50 (bottleneck blocks, stages 3/4/6/3).
- VGG-19 without batch normalisation (Simonyan & Zisserman's configuration E, as torchvision's
  `vgg19`); `batch_norm=True` gives `vgg19_bn`'s layout for those who need it to train.
- VGG's classifier (4096-4096) follows an adaptive 7x7 average pool, as in torchvision, so it
  accepts any image of at least 32 pixels (five 2x2 max-pools); the hidden sizes scale with
  `width`. ResNet-50 gets a dropout before its final linear layer (torchvision has none; a
  dropout has no parameters, so the topology is unchanged).
- Weights: Kaiming-normal convolutions, normal(0, 0.01) linear layers, zero biases, so the
  initial output is near 0.5; the last BatchNorm of every ResNet bottleneck starts at zero
  (torchvision's `zero_init_residual=True`), so every residual block starts as the identity
  and an untrained ResNet's output does not drift with depth.

The frame networks here also serve `baselines.cnn_lstm`, through `frame_features`: the
backbone's convolutional features, globally average-pooled, one vector per frame.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from torchvision.models import resnet as tv_resnet
from torchvision.models import vgg as tv_vgg

from bench.contract import (
    FinalNorm,
    Reduction,
    check_clip,
    check_extent,
    check_model_arguments,
    initialise_weights,
    scale_channels,
)
from bench.registry import register_model

# VGG-19, configuration "E" of Simonyan & Zisserman (Table 1): conv widths, "M" = 2x2 max-pool.
VGG19_LAYERS: list[int | str] = [
    64, 64, "M",
    128, 128, "M",
    256, 256, 256, 256, "M",
    512, 512, 512, 512, "M",
    512, 512, 512, 512, "M",
]  # fmt: skip
VGG_HIDDEN = 4096
VGG_SPATIAL_REDUCTIONS: list[Reduction] = [(2, 2, 0)] * 5

# ResNet-50: bottleneck stages (blocks, inner planes); output planes are 4x the inner ones.
RESNET50_STAGES: list[tuple[int, int]] = [(3, 64), (4, 128), (6, 256), (3, 512)]
RESNET_STEM_CHANNELS = 64
# Stem conv 7x7/2, max-pool 3x3/2, the stride-2 3x3 conv of stages 2-4 (padding keeps >= 1).
RESNET_SPATIAL_REDUCTIONS: list[Reduction] = [(7, 2, 3), (3, 2, 1)] + [(3, 2, 1)] * 3


class VGG19(nn.Module):
    """torchvision's VGG-19 with channels and classifier sizes scaled by `width`.

    Attribute names (`features`, `avgpool`, `classifier`) are torchvision's, so at width 1.0
    the state dict matches `torchvision.models.vgg19(num_classes=num_outputs)`. With
    `with_head=False` only `features` is built (a per-frame feature extractor).
    """

    RESIDUAL_BLOCKS: dict[type[nn.Module], FinalNorm] = {}  # none: VGG is a plain stack

    def __init__(
        self,
        *,
        width: float = 1.0,
        dropout: float = 0.5,
        batch_norm: bool = False,
        num_outputs: int = 1,
        with_head: bool = True,
    ) -> None:
        super().__init__()
        layers = [v if v == "M" else scale_channels(v, width) for v in VGG19_LAYERS]
        self.features = tv_vgg.make_layers(layers, batch_norm=batch_norm)
        self.feature_dim = scale_channels(512, width)
        if not with_head:
            return
        hidden = scale_channels(VGG_HIDDEN, width)
        self.avgpool = nn.AdaptiveAvgPool2d((7, 7))
        self.classifier = nn.Sequential(
            nn.Linear(self.feature_dim * 7 * 7, hidden),
            nn.ReLU(True),
            nn.Dropout(p=dropout),
            nn.Linear(hidden, hidden),
            nn.ReLU(True),
            nn.Dropout(p=dropout),
            nn.Linear(hidden, num_outputs),
        )

    def frame_features(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, feature_dim): the last conv block, globally average-pooled."""
        return self.features(images).mean(dim=(2, 3))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = torch.flatten(self.avgpool(self.features(images)), 1)
        return self.classifier(x)


class ResNet50(nn.Module):
    """He et al.'s ResNet-50 built from torchvision's `Bottleneck`, planes scaled by `width`.

    Attribute names are torchvision's (`conv1`, `bn1`, `layer1`..`layer4`, `fc`), so at width
    1.0 the state dict matches `torchvision.models.resnet50(num_classes=num_outputs)`. With
    `with_head=False` the final dropout and `fc` are left out (a per-frame feature extractor).
    """

    # Its residual blocks and their last norm, zeroed at initialisation (bench.contract).
    RESIDUAL_BLOCKS: dict[type[nn.Module], FinalNorm] = {tv_resnet.Bottleneck: "bn3"}

    def __init__(
        self,
        *,
        width: float = 1.0,
        dropout: float = 0.5,
        num_outputs: int = 1,
        with_head: bool = True,
    ) -> None:
        super().__init__()
        block = tv_resnet.Bottleneck
        self.inplanes = scale_channels(RESNET_STEM_CHANNELS, width)
        self.conv1 = nn.Conv2d(3, self.inplanes, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(self.inplanes)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        for index, (blocks, planes) in enumerate(RESNET50_STAGES):
            stride = 1 if index == 0 else 2
            layer = self._make_layer(block, scale_channels(planes, width), blocks, stride)
            setattr(self, f"layer{index + 1}", layer)
        self.feature_dim = self.inplanes
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        if with_head:
            self.dropout = nn.Dropout(p=dropout)
            self.fc = nn.Linear(self.feature_dim, num_outputs)

    def _make_layer(
        self, block: type[tv_resnet.Bottleneck], planes: int, blocks: int, stride: int
    ) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion),
            )
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def frame_features(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, feature_dim): layer4, globally average-pooled."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(images))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.fc(self.dropout(self.frame_features(images)))


FRAME_NETWORKS: dict[str, tuple[type[VGG19] | type[ResNet50], list[Reduction]]] = {
    "vgg19": (VGG19, VGG_SPATIAL_REDUCTIONS),
    "resnet50": (ResNet50, RESNET_SPATIAL_REDUCTIONS),
}


def build_frame_network(
    name: str, *, image_size: int, width: float, dropout: float, **options
) -> nn.Module:
    """A frame network of `FRAME_NETWORKS`, after checking `image_size` survives its pooling.

    `options` go to the network's class (`batch_norm` for VGG, `with_head` for both).
    """
    network_class, reductions = FRAME_NETWORKS[name]
    check_extent(name, "image_size", image_size, reductions)
    network = network_class(width=width, dropout=dropout, **options)
    initialise_weights(network, residual_blocks=network_class.RESIDUAL_BLOCKS)
    return network


class LastFrameRegressor(nn.Module):
    """Regress the force of a clip from its last frame alone: `(B, 3, T, H, W) -> (B,)`."""

    #: The one frame read (`bench.contract.frames_read`): the recipe prepares no other.
    frames_read = (-1,)

    def __init__(self, name: str, frame_network: nn.Module, *, window: int, image_size: int):
        super().__init__()
        self.name = name
        self.window = window
        self.image_size = image_size
        self.frame_network = frame_network

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        check_clip(self.name, clip, window=self.window, image_size=self.image_size)
        return torch.sigmoid(self.frame_network(clip[:, :, -1])).squeeze(1)


@register_model(family="frame_cnn")
def vgg19(
    *,
    window: int = 32,
    image_size: int = 112,
    width: float = 1.0,
    dropout: float = 0.5,
    batch_norm: bool = False,
) -> nn.Module:
    """VGG-19 on the clip's last frame, one sigmoid output (Table 1 (a))."""
    check_model_arguments(
        "vgg19", window=window, image_size=image_size, width=width, dropout=dropout
    )
    network = build_frame_network(
        "vgg19", image_size=image_size, width=width, dropout=dropout, batch_norm=batch_norm
    )
    return LastFrameRegressor("vgg19", network, window=window, image_size=image_size)


@register_model(family="frame_cnn")
def resnet50(
    *, window: int = 32, image_size: int = 112, width: float = 1.0, dropout: float = 0.5
) -> nn.Module:
    """ResNet-50 on the clip's last frame, one sigmoid output (Table 1 (b), "Resnet")."""
    check_model_arguments(
        "resnet50", window=window, image_size=image_size, width=width, dropout=dropout
    )
    network = build_frame_network("resnet50", image_size=image_size, width=width, dropout=dropout)
    return LastFrameRegressor("resnet50", network, window=window, image_size=image_size)
