"""3DCNN + attention + LSTM: Table 1 (e), Shin et al. 2019 (paper ref. [19]).

Shin, Cho, Kim, Ko, Lim and Hwang, "Sequential image-based attention network for inferring
force estimation without haptic sensor", IEEE Access 7 (2019). Their code was never
published; this is a reconstruction from the TDL paper's description ("uses 3DCNN as the
backbone network and introduces an attention mechanism ...; multiple LSTMs are used to predict
the interaction force of multiple continuous images", Sec. 2) and from Shin et al.'s own
abstract (a sequential spatial attention module and a sequential channel attention module,
each with a weighted average pooling). The TDL paper quotes their numbers rather than
retraining them (Sec. 4.3 (1)); this model is what the suite trains in their place.

```
clip (B, 3, T, H, W)
  -> C3D-like backbone: 8 conv3d 3x3x3 (+BN, ReLU) in 5 blocks of 64, 128, 2x256, 2x512, 2x512
     channels, 1x2x2 max-pool after blocks 1-4: time is never strided, T stays T
  -> sequential channel attention: per time step, average pooling and weighted average
     pooling over H x W, a shared MLP (reduction 16), sigmoid, features x= weights
  -> sequential spatial attention: per position, mean and weighted average over channels,
     a 3x7x7 conv over (time, H, W), sigmoid, features x= map
  -> average over H x W per time step -> (B, T, C) -> LSTM (hidden 512) -> last step
  -> Dropout -> Linear(1) -> sigmoid
```

What is left open, and what is chosen here:
- Backbone: C3D's conv layout (Tran et al. 2015: 64, 128, 256x2, 512x2, 512x2) with batch
  norm added (trained from scratch) and C3D's temporal pooling removed, because the LSTM
  needs a feature per frame. Four spatial pools: 112 -> 7 at the paper's size.
- Attention: channel then spatial attention in CBAM's order (Woo et al. 2018), which is the
  pair Shin et al. name. "Sequential": the attention acts on spatio-temporal features, and
  the spatial map is computed by a conv with a temporal extent of 3, so each frame's map sees
  its neighbours. "Weighted average pooling" (Shin et al.'s replacement for CBAM's max-pool
  descriptor): over H x W, weights from a 1x1x1 conv and a softmax over positions; over
  channels, a learned softmax weighting of the channels.
- LSTM: one layer (`lstm_layers`; the "multiple LSTMs" of the description are read as the
  LSTM unrolled over the frames), hidden 512 x width, unidirectional.
- Dropout `dropout` before the regression layer.
- Weights: Kaiming-normal convolutions, unit BN, a small zero-bias regression layer; the
  weighted-average scores start at zero, so both weighted averages start as plain averages.
- Cost: without temporal pooling every conv runs on all T frames: 359 GFLOPs per clip at
  T=32, 112x112 (the heaviest model of the suite, as the paper's 0.34 s per sample suggests).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from bench.contract import (
    Reduction,
    check_clip,
    check_extent,
    check_model_arguments,
    check_positive_int,
    initialise_weights,
    scale_channels,
)
from bench.registry import register_model

# C3D's convolutions (Tran et al. 2015): (channels, convs) per block; a 1x2x2 max-pool
# follows every block but the last.
C3D_BLOCKS: list[tuple[int, int]] = [(64, 1), (128, 1), (256, 2), (512, 2), (512, 2)]
C3D_SPATIAL_REDUCTIONS: list[Reduction] = [(2, 2, 0)] * (len(C3D_BLOCKS) - 1)
LSTM_HIDDEN = 512
ATTENTION_REDUCTION = 16
SPATIAL_ATTENTION_KERNEL = (3, 7, 7)


def conv3d_bn_relu(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(in_channels, out_channels, kernel_size=3, padding=1, bias=False),
        nn.BatchNorm3d(out_channels),
        nn.ReLU(inplace=True),
    )


class C3DBackbone(nn.Module):
    """C3D's conv layers with batch norm and spatial-only pooling: T in, T out."""

    def __init__(self, width: float) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_channels = 3
        for index, (channels, convs) in enumerate(C3D_BLOCKS):
            out_channels = scale_channels(channels, width)
            for _ in range(convs):
                layers.append(conv3d_bn_relu(in_channels, out_channels))
                in_channels = out_channels
            if index < len(C3D_BLOCKS) - 1:
                layers.append(nn.MaxPool3d(kernel_size=(1, 2, 2), stride=(1, 2, 2)))
        self.layers = nn.Sequential(*layers)
        self.out_channels = in_channels

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        return self.layers(clip)


class SequentialChannelAttention(nn.Module):
    """Per-frame channel weights from average and weighted-average pooled features."""

    def __init__(
        self, channels: int, reduction: int = ATTENTION_REDUCTION, hidden: int | None = None
    ) -> None:
        """`hidden`: the MLP's width; by default `channels // reduction` (the published
        network's, where `channels` is its width)."""
        super().__init__()
        hidden = max(1, channels // reduction) if hidden is None else hidden
        # Scores of the H x W positions for the weighted average (no bias: softmax ignores it).
        self.position_scores = nn.Conv3d(channels, 1, kernel_size=1, bias=False)
        self.mlp = nn.Sequential(
            nn.Conv3d(channels, hidden, kernel_size=1),
            nn.ReLU(inplace=True),
            nn.Conv3d(hidden, channels, kernel_size=1),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        batch, channels, frames, height, width = features.shape
        average = features.mean(dim=(3, 4), keepdim=True)
        scores = self.position_scores(features).flatten(3)  # (B, 1, T, H*W)
        weights = scores.softmax(dim=-1).reshape(batch, 1, frames, height, width)
        weighted = (features * weights).sum(dim=(3, 4), keepdim=True)
        gate = torch.sigmoid(self.mlp(average) + self.mlp(weighted))  # (B, C, T, 1, 1)
        return features * gate


class SequentialSpatialAttention(nn.Module):
    """A spatial map per frame from channel-pooled features, with a temporal receptive field."""

    def __init__(self, channels: int, kernel_size: tuple[int, int, int] = SPATIAL_ATTENTION_KERNEL):
        super().__init__()
        self.channel_scores = nn.Parameter(torch.zeros(channels))
        self.conv = nn.Conv3d(2, 1, kernel_size, padding=tuple(k // 2 for k in kernel_size))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        average = features.mean(dim=1, keepdim=True)
        weights = self.channel_scores.softmax(dim=0).view(1, -1, 1, 1, 1)
        weighted = (features * weights).sum(dim=1, keepdim=True)
        gate = torch.sigmoid(self.conv(torch.cat([average, weighted], dim=1)))  # (B,1,T,H,W)
        return features * gate


class C3DAttentionLSTM(nn.Module):
    """C3D-like backbone, channel + spatial attention, LSTM over time, last step regressed."""

    name = "c3d_attention_lstm"

    def __init__(
        self, *, window: int, image_size: int, width: float, dropout: float, lstm_layers: int
    ) -> None:
        super().__init__()
        self.window = window
        self.image_size = image_size
        self.backbone = C3DBackbone(width)
        channels = self.backbone.out_channels
        # The MLP's reduction is of the published width, then scaled as a layer of its own.
        published = max(1, C3D_BLOCKS[-1][0] // ATTENTION_REDUCTION)
        self.channel_attention = SequentialChannelAttention(
            channels, hidden=scale_channels(published, width)
        )
        self.spatial_attention = SequentialSpatialAttention(channels)
        hidden = scale_channels(LSTM_HIDDEN, width)
        self.lstm = nn.LSTM(
            input_size=channels,
            hidden_size=hidden,
            num_layers=lstm_layers,
            batch_first=True,
            dropout=dropout if lstm_layers > 1 else 0.0,
        )
        self.dropout = nn.Dropout(p=dropout)
        self.regressor = nn.Linear(hidden, 1)
        initialise_weights(self)
        # The weighted average pooling starts as a plain average and learns its weights.
        nn.init.zeros_(self.channel_attention.position_scores.weight)

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        check_clip(self.name, clip, window=self.window, image_size=self.image_size)
        features = self.spatial_attention(self.channel_attention(self.backbone(clip)))
        sequence = features.mean(dim=(3, 4)).transpose(1, 2)  # (B, T, C)
        outputs, _ = self.lstm(sequence)
        return torch.sigmoid(self.regressor(self.dropout(outputs[:, -1]))).squeeze(1)


@register_model(family="c3d_attention_lstm")
def c3d_attention_lstm(
    *,
    window: int = 32,
    image_size: int = 112,
    width: float = 1.0,
    dropout: float = 0.5,
    lstm_layers: int = 1,
) -> nn.Module:
    """Shin et al. 2019's 3DCNN + attention + LSTM, reconstructed (Table 1 (e), ref. [19])."""
    name = C3DAttentionLSTM.name
    check_model_arguments(name, window=window, image_size=image_size, width=width, dropout=dropout)
    check_positive_int(name, "lstm_layers", lstm_layers)
    check_extent(name, "image_size", image_size, C3D_SPATIAL_REDUCTIONS)
    return C3DAttentionLSTM(
        window=window,
        image_size=image_size,
        width=width,
        dropout=dropout,
        lstm_layers=lstm_layers,
    )
