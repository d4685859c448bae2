"""Normalisation of forces and images (paper 3.1).

Forces are min-max scaled to [0, 1] from the TRAINING targets (the networks end in a sigmoid,
paper 3.3), and images are standardised per RGB channel (paper Eq. 2: mean 0, divided by the
standard deviation) with statistics from training frames. Both are small frozen dataclasses
that turn into plain dicts (`to_dict` / `from_dict`), so a run can store them and turn its
predictions back into newtons.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class ForceScaler:
    """Min-max scaling of forces: y = (f - fmin) / (fmax - fmin)."""

    fmin: float
    fmax: float

    @classmethod
    def fit(cls, forces: np.ndarray) -> ForceScaler:
        """Scaler from the forces of the training targets (in newtons)."""
        forces = np.asarray(forces, dtype=np.float64)
        if forces.size == 0:
            raise ValueError("forces: expected at least one training force, got none")
        if not np.isfinite(forces).all():
            raise ValueError("forces: expected finite values, got NaN or inf")
        fmin, fmax = float(forces.min()), float(forces.max())
        if fmax == fmin:
            raise ValueError(
                f"forces: every training force equals {fmin}; min-max scaling needs fmax > fmin"
            )
        return cls(fmin=fmin, fmax=fmax)

    def transform(self, f):
        """Newtons -> normalised force (numpy array, torch tensor or float)."""
        return (f - self.fmin) / (self.fmax - self.fmin)

    def inverse(self, y):
        """Normalised force -> newtons (numpy array, torch tensor or float)."""
        return y * (self.fmax - self.fmin) + self.fmin

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> ForceScaler:
        return cls(fmin=float(values["fmin"]), fmax=float(values["fmax"]))


@dataclass(frozen=True)
class ImageStats:
    """Per-channel (R, G, B) mean and standard deviation of pixels, in 0..255 units."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    @classmethod
    def fit(
        cls, cache: np.ndarray, rows: np.ndarray, max_frames: int = 20000, seed: int = 0
    ) -> ImageStats:
        """Statistics over the frames `rows` of a uint8 cache (N, H, W, 3).

        `rows` are the training frames (e.g. `window_frame_rows(split.train, window)`); at most
        `max_frames` of them, drawn with `seed`, are read. Sums are exact integers, so the
        result does not depend on chunking.
        """
        if cache.ndim != 4 or cache.shape[-1] != 3:
            raise ValueError(f"cache: expected shape (N, H, W, 3), got {cache.shape}")
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            raise ValueError("rows: expected at least one training frame, got none")
        if rows.min() < 0 or rows.max() >= len(cache):
            raise ValueError(f"rows: expected rows in 0..{len(cache) - 1}")
        if rows.size > max_frames:
            rows = np.random.default_rng(seed).choice(rows, size=max_frames, replace=False)
        rows = np.sort(rows)  # sequential reads of a memory-mapped cache
        total = np.zeros(3, dtype=np.uint64)
        total_sq = np.zeros(3, dtype=np.uint64)
        chunk = 256
        for start in range(0, rows.size, chunk):
            pixels = np.asarray(cache[rows[start : start + chunk]]).reshape(-1, 3)
            total += pixels.sum(axis=0, dtype=np.uint64)
            wide = pixels.astype(np.uint32)
            total_sq += (wide * wide).sum(axis=0, dtype=np.uint64)
        count = float(rows.size * cache.shape[1] * cache.shape[2])
        mean = total.astype(np.float64) / count
        var = np.maximum(total_sq.astype(np.float64) / count - mean**2, 0.0)
        std = np.sqrt(var)
        if (std == 0).any():
            channel = "RGB"[int(np.argmax(std == 0))]
            raise ValueError(
                f"cache: channel {channel} is constant ({mean[int(np.argmax(std == 0))]:.1f}) "
                "over the training frames; it cannot be standardised"
            )
        return cls(mean=tuple(float(m) for m in mean), std=tuple(float(s) for s in std))

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, values: dict) -> ImageStats:
        return cls(
            mean=tuple(float(v) for v in values["mean"]),
            std=tuple(float(v) for v in values["std"]),
        )


def standardize(clips: torch.Tensor, stats: ImageStats) -> torch.Tensor:
    """uint8 clips (B, 3, T, H, W) -> float32 (x - mean) / std per channel (paper Eq. 2).

    Meant to run as late as possible, on the device the clips were moved to, so the loader moves
    uint8 (a quarter of the bytes). The memory format (e.g. channels_last_3d) is kept.
    """
    if clips.dim() != 5 or clips.shape[1] != 3:
        raise ValueError(f"clips: expected shape (B, 3, T, H, W), got {tuple(clips.shape)}")
    mean = torch.tensor(stats.mean, dtype=torch.float32, device=clips.device).view(1, 3, 1, 1, 1)
    inv_std = 1.0 / torch.tensor(stats.std, dtype=torch.float32, device=clips.device)
    return (clips.to(torch.float32) - mean).mul_(inv_std.view(1, 3, 1, 1, 1))
