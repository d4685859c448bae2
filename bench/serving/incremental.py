"""Incremental inference for streaming: encode each frame once, run the temporal head per frame.

A model that encodes every frame on its own before a temporal head (the CNN + LSTM
baselines, the last-frame CNNs) does not need its whole window recomputed when one frame
arrives: the new frame is encoded once, its feature vector kept in the stream's ring
buffer, and only the head runs on the buffer:

    new frame (3, S, S) uint8 -> standardised with the run's mean/std -> encode -> (F,)
    ring of the newest `context` features (context, F) -> head -> normalised force
      -> newtons (the run's inverse force min-max)

The result equals the full-window forward (`ForceModel.predict_newtons` on the window's
clip) up to floating-point rounding; `tests/test_stream.py` holds it to 1e-5.

How a network opts in (no registry change): it has two methods and one attribute,

    stream_context: int                       # how many of the newest frames the head reads
    stream_encode(frames) -> features         # (N, 3, S, S) standardised float -> (N, F)
    stream_head(features) -> output           # (B, stream_context, F) -> (B,), as forward()

and `incremental_parts(network)` finds them. The built-in models with a per-frame split get
the same three from their existing parts here, read from the network's own attributes:
`baselines.cnn_lstm.CNNLSTMRegressor` (frame_network.frame_features -> LSTM -> dropout ->
regressor -> sigmoid; context = the window) and `baselines.frame_cnn.LastFrameRegressor`
(the frame network on the last frame -> sigmoid; context = 1, so only the newest frame is
ever encoded). Networks without a split (the 3-D CNNs, TDL) return None: the stream runs
their full window per computed frame.

This module serves trained networks; nothing of training imports it, so it is no part of
any run's code fingerprint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn


@dataclass(frozen=True)
class IncrementalParts:
    """The per-frame encoder and the temporal head of a network, and how much the head reads."""

    context: int
    encode: Callable[[torch.Tensor], torch.Tensor]
    head: Callable[[torch.Tensor], torch.Tensor]
    source: str  # "protocol" (the network's own methods) or the built-in class it came from


def _cnn_lstm_parts(network: nn.Module) -> IncrementalParts:
    def head(features: torch.Tensor) -> torch.Tensor:
        sequence, _ = network.lstm(features)
        last = network.dropout(sequence[:, -1])
        return torch.sigmoid(network.regressor(last)).squeeze(1)

    return IncrementalParts(
        int(network.window), network.frame_network.frame_features, head, "CNNLSTMRegressor"
    )


def _last_frame_parts(network: nn.Module) -> IncrementalParts:
    def head(features: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(features[:, -1]).squeeze(1)

    return IncrementalParts(1, network.frame_network, head, "LastFrameRegressor")


def _builtin_parts() -> dict[type, Callable[[nn.Module], IncrementalParts]]:
    from baselines.cnn_lstm import CNNLSTMRegressor
    from baselines.frame_cnn import LastFrameRegressor

    return {CNNLSTMRegressor: _cnn_lstm_parts, LastFrameRegressor: _last_frame_parts}


def incremental_parts(network: nn.Module) -> IncrementalParts | None:
    """The network's encoder/head split: its own protocol methods first, else a built-in
    class's parts, else None (no split: run the full window)."""
    encode = getattr(network, "stream_encode", None)
    head = getattr(network, "stream_head", None)
    if callable(encode) and callable(head):
        context = getattr(network, "stream_context", None)
        if not isinstance(context, int) or context < 1:
            raise ValueError(
                f"{type(network).__name__}.stream_context: expected a positive int (how many "
                f"of the newest frames stream_head reads), got {context!r}"
            )
        return IncrementalParts(context, encode, head, "protocol")
    for cls, parts in _builtin_parts().items():
        if type(network) is cls:
            return parts(network)
    return None


class IncrementalForce:
    """Forces of a stream from a `ForceModel` whose network has an encoder/head split.

    `push(frame)` takes one (S, S, 3) uint8 RGB frame in order; `force()` gives the newest
    frame's force in newtons once `window` frames were pushed. Frames are encoded lazily and
    once: only the newest `context` frames ever are (a last-frame model encodes one frame per
    force, a CNN+LSTM each frame once), in one batch for the frames pushed since the last
    force. The ring holds `window` frames, as the model's clip does.
    """

    def __init__(self, force_model, parts: IncrementalParts) -> None:
        self.model = force_model
        self.parts = parts
        self.window = int(force_model.window)
        self.context = min(parts.context, self.window)
        stats = force_model.stats
        self._mean = torch.tensor(stats.mean, dtype=torch.float32).view(1, 3, 1, 1)
        self._inv_std = 1.0 / torch.tensor(stats.std, dtype=torch.float32).view(1, 3, 1, 1)
        self._images: list[np.ndarray] = []
        self._features: list[torch.Tensor | None] = []
        self.encoded = 0  # frames encoded so far (a check that each is encoded at most once)

    def push(self, frame: np.ndarray) -> None:
        self._images.append(frame)
        self._features.append(None)
        if len(self._images) > self.window:
            del self._images[0], self._features[0]

    @property
    def ready(self) -> bool:
        return len(self._images) == self.window

    @torch.inference_mode()
    def force(self) -> float:
        """The newest frame's force in newtons (the window must be full)."""
        if not self.ready:
            raise RuntimeError(f"force(): {len(self._images)} of {self.window} frames pushed")
        first = self.window - self.context
        missing = [i for i in range(first, self.window) if self._features[i] is None]
        if missing:
            batch = torch.from_numpy(np.stack([self._images[i] for i in missing]))
            batch = batch.permute(0, 3, 1, 2).to(torch.float32)  # (N, 3, S, S)
            batch = (batch - self._mean) * self._inv_std
            with self.model.runtime.autocast():
                features = self.parts.encode(batch).float()
            for row, i in enumerate(missing):
                self._features[i] = features[row]
            self.encoded += len(missing)
        ring = torch.stack(self._features[first:])[None]  # (1, context, F)
        with self.model.runtime.autocast():
            output = self.parts.head(ring).float()
        normalised = output.cpu().numpy().astype(np.float64)
        return float(np.asarray(self.model.scaler.inverse(normalised)).reshape(-1)[0])


__all__ = ["IncrementalForce", "IncrementalParts", "incremental_parts"]
