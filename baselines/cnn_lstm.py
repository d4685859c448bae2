"""CNN + LSTM regressors: Table 1 (c) VGG+LSTM and (d) Resnet+LSTM.

Each frame of the clip goes through the same 2D CNN (shared weights: the T frames are folded
into the batch), its convolutional features are globally average-pooled into one vector per
frame, the T vectors run through an LSTM, and the LSTM's output at the last time step (the
target frame) goes through Dropout -> Linear -> sigmoid. Trained end to end.

What the paper leaves open, and what is chosen here:
- The CNNs are those of `baselines.frame_cnn` (VGG-19, ResNet-50) without their classifiers
  (not built, so no parameter sits unused): the per-frame feature is the last conv block,
  globally average-pooled, 512 x width (VGG-19) or 2048 x width (ResNet-50) values. VGG's
  4096-4096 classifier is not used per frame.
- The LSTM: one layer (`lstm_layers`), hidden size 512 x width, unidirectional (the target is
  the last frame, so only the past is read), PyTorch's default initialisation.
- Dropout `dropout` before the regression layer; with `lstm_layers > 1` the same dropout sits
  between LSTM layers.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from baselines.frame_cnn import build_frame_network
from bench.contract import (
    check_clip,
    check_model_arguments,
    check_positive_int,
    initialise_weights,
    scale_channels,
)
from bench.registry import register_model

LSTM_HIDDEN = 512


class CNNLSTMRegressor(nn.Module):
    """A shared per-frame CNN, an LSTM over the frames, the last step regressed."""

    def __init__(
        self,
        name: str,
        frame_network: nn.Module,
        *,
        window: int,
        image_size: int,
        hidden_size: int,
        lstm_layers: int,
        dropout: float,
    ) -> None:
        super().__init__()
        self.name = name
        self.window = window
        self.image_size = image_size
        self.frame_network = frame_network
        self.lstm = nn.LSTM(
            input_size=frame_network.feature_dim,
            hidden_size=hidden_size,
            num_layers=lstm_layers,
            batch_first=True,
            dropout=dropout if lstm_layers > 1 else 0.0,
        )
        self.dropout = nn.Dropout(p=dropout)
        self.regressor = nn.Linear(hidden_size, 1)
        initialise_weights(self.regressor)

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        check_clip(self.name, clip, window=self.window, image_size=self.image_size)
        batch, channels, frames, height, width = clip.shape
        # (B, 3, T, H, W) -> (B*T, 3, H, W): the CNN sees every frame with the same weights.
        images = clip.transpose(1, 2).reshape(batch * frames, channels, height, width)
        features = self.frame_network.frame_features(images).reshape(batch, frames, -1)
        sequence, _ = self.lstm(features)
        return torch.sigmoid(self.regressor(self.dropout(sequence[:, -1]))).squeeze(1)


def _build(
    name: str,
    frame_network_name: str,
    *,
    window: int,
    image_size: int,
    width: float,
    dropout: float,
    lstm_layers: int,
) -> CNNLSTMRegressor:
    check_model_arguments(name, window=window, image_size=image_size, width=width, dropout=dropout)
    check_positive_int(name, "lstm_layers", lstm_layers)
    frame_network = build_frame_network(
        frame_network_name, image_size=image_size, width=width, dropout=dropout, with_head=False
    )
    return CNNLSTMRegressor(
        name,
        frame_network,
        window=window,
        image_size=image_size,
        hidden_size=scale_channels(LSTM_HIDDEN, width),
        lstm_layers=lstm_layers,
        dropout=dropout,
    )


@register_model(family="cnn_lstm")
def vgg19_lstm(
    *,
    window: int = 32,
    image_size: int = 112,
    width: float = 1.0,
    dropout: float = 0.5,
    lstm_layers: int = 1,
) -> nn.Module:
    """VGG-19 features of every frame into an LSTM, last step regressed (Table 1 (c))."""
    return _build(
        "vgg19_lstm",
        "vgg19",
        window=window,
        image_size=image_size,
        width=width,
        dropout=dropout,
        lstm_layers=lstm_layers,
    )


@register_model(family="cnn_lstm")
def resnet50_lstm(
    *,
    window: int = 32,
    image_size: int = 112,
    width: float = 1.0,
    dropout: float = 0.5,
    lstm_layers: int = 1,
) -> nn.Module:
    """ResNet-50 features of every frame into an LSTM, last step regressed (Table 1 (d))."""
    return _build(
        "resnet50_lstm",
        "resnet50",
        window=window,
        image_size=image_size,
        width=width,
        dropout=dropout,
        lstm_layers=lstm_layers,
    )
