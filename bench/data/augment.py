"""The paper's hybrid data augmentation (paper 3.1), for training clips only.

The paper sets a random rotation of 0.15 and horizontal and vertical shifts of 0.125, in the
wording of Keras' ``ImageDataGenerator`` (``rotation_range`` in degrees, ``width_shift_range``
and ``height_shift_range`` as fractions of the size): an angle uniform in [-0.15, 0.15]
degrees and shifts uniform in [-0.125, 0.125] of the width and height, with bilinear
interpolation and the nearest edge pixel as fill (Keras ``fill_mode="nearest"``). The
standardisation the paper lists with them is `bench.data.normalize.standardize`.

A clip is one sample: ONE transform is drawn per clip and applied to all of its T frames, so
the motion between frames (what the temporal models learn from) is untouched. The whole batch
is warped by one ``affine_grid`` / ``grid_sample`` call on the clips' device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class HybridAugment:
    """Random rotation (degrees) and shift (fraction of the size), one draw per clip."""

    rotation_deg: float = 0.15
    shift: float = 0.125

    def __post_init__(self) -> None:
        if not math.isfinite(self.rotation_deg) or self.rotation_deg < 0:
            raise ValueError(
                f"rotation_deg: expected a finite angle >= 0, got {self.rotation_deg!r}"
            )
        if not 0 <= self.shift < 1:
            raise ValueError(f"shift: expected a fraction in [0, 1), got {self.shift!r}")

    def sample(self, batch: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw (angle_deg (B,), shift_xy (B, 2)) uniformly, on the generator's device."""
        draws = torch.rand(batch, 3, generator=generator, device=generator.device) * 2 - 1
        angle_deg = draws[:, 0] * self.rotation_deg
        shift_xy = draws[:, 1:] * self.shift
        return angle_deg, shift_xy

    def __call__(self, clips: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Augmented copy of float clips (B, 3, T, H, W); the identity when both ranges are 0."""
        _check_clips(clips)
        if self.rotation_deg == 0 and self.shift == 0:
            return clips
        angle_deg, shift_xy = self.sample(clips.shape[0], generator)
        return affine_warp(clips, angle_deg.to(clips.device), shift_xy.to(clips.device))


def affine_warp(
    clips: torch.Tensor, angle_deg: torch.Tensor, shift_xy: torch.Tensor
) -> torch.Tensor:
    """Rotate each clip about its centre by angle_deg[b], then move it by shift_xy[b].

    `shift_xy[b] = (sx, sy)` moves the content right by sx * W and down by sy * H pixels;
    a positive angle turns it counter-clockwise as displayed (y axis down). Every frame of a
    clip gets its clip's transform. Pixels that come from outside take the nearest edge pixel.
    """
    _check_clips(clips)
    batch, channels, time, height, width = clips.shape
    if angle_deg.shape != (batch,) or shift_xy.shape != (batch, 2):
        raise ValueError(
            f"angle_deg, shift_xy: expected shapes ({batch},) and ({batch}, 2), got "
            f"{tuple(angle_deg.shape)} and {tuple(shift_xy.shape)}"
        )
    theta = _inverse_map(angle_deg.to(torch.float32), shift_xy.to(torch.float32), height, width)
    frames = clips.reshape(batch, channels * time, height, width)
    grid = F.affine_grid(theta, [batch, channels * time, height, width], align_corners=False)
    warped = F.grid_sample(
        frames.to(torch.float32) if frames.dtype != torch.float32 else frames,
        grid,
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )
    return warped.to(clips.dtype).reshape(batch, channels, time, height, width)


def _inverse_map(
    angle_deg: torch.Tensor, shift_xy: torch.Tensor, height: int, width: int
) -> torch.Tensor:
    """The (B, 2, 3) matrices that `affine_grid` wants: output -> input, normalised coords.

    In pixel units about the centre the forward map is p_out = R(a) p_in + s, so the inverse is
    p_in = R(-a) (p_out - s). Normalised coordinates are pixels scaled by D = diag(2/W, 2/H),
    which turns the matrix into D R(-a) D^-1 and the offset into -D R(-a) s.
    """
    # On screen (y down) a counter-clockwise turn by a is the matrix [[c, s], [-s, c]] in
    # (x, y) pixel coordinates; its inverse R(-a) is [[c, -s], [s, c]].
    a = torch.deg2rad(angle_deg)
    cos, sin = torch.cos(a), torch.sin(a)
    sx = shift_xy[:, 0] * width  # pixels
    sy = shift_xy[:, 1] * height
    # R(-a) in pixel coordinates and the pixel offset -R(-a) s.
    r00, r01, r10, r11 = cos, -sin, sin, cos
    t0 = -(r00 * sx + r01 * sy)
    t1 = -(r10 * sx + r11 * sy)
    theta = torch.stack(
        [
            torch.stack([r00, r01 * height / width, t0 * 2 / width], dim=1),
            torch.stack([r10 * width / height, r11, t1 * 2 / height], dim=1),
        ],
        dim=1,
    )
    return theta


def _check_clips(clips: torch.Tensor) -> None:
    if clips.dim() != 5 or clips.shape[1] != 3:
        raise ValueError(f"clips: expected shape (B, 3, T, H, W), got {tuple(clips.shape)}")
    if not clips.is_floating_point():
        raise ValueError(
            f"clips: expected a float tensor (standardise uint8 clips first), got {clips.dtype}"
        )
