"""The hybrid augmentation: one transform per clip, Keras ranges, exact pixel shifts."""

from __future__ import annotations

import pytest
import torch

from bench.data.augment import HybridAugment, affine_warp


def repeated_frame_clips(batch: int, time: int, size: int, seed: int = 0) -> torch.Tensor:
    """Clips whose T frames are all the same random image (one image per clip)."""
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(batch, 3, 1, size, size, generator=g)
    return image.expand(batch, 3, time, size, size).contiguous()


def test_one_transform_per_clip_same_for_all_its_frames():
    clips = repeated_frame_clips(4, 6, 32)
    # The same image in clips 0 and 1, so only their transforms can make them differ.
    clips[1] = clips[0]
    out = HybridAugment(rotation_deg=5.0, shift=0.125)(clips, torch.Generator().manual_seed(1))
    assert out.shape == clips.shape and out.dtype == clips.dtype
    for b in range(4):
        for t in range(1, 6):
            assert torch.equal(out[b, :, t], out[b, :, 0]), f"clip {b} frame {t} differs"
    assert not torch.allclose(out[0], out[1], atol=1e-3)
    assert not torch.allclose(out[0], clips[0], atol=1e-3)


def test_same_generator_seed_same_augmentation():
    clips = repeated_frame_clips(3, 2, 16)
    augment = HybridAugment()
    a = augment(clips, torch.Generator().manual_seed(7))
    b = augment(clips, torch.Generator().manual_seed(7))
    c = augment(clips, torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_zero_augmentation_is_the_identity():
    clips = repeated_frame_clips(2, 3, 16)
    assert torch.equal(HybridAugment(0.0, 0.0)(clips, torch.Generator()), clips)
    warped = affine_warp(clips, torch.zeros(2), torch.zeros(2, 2))
    torch.testing.assert_close(warped, clips, atol=1e-5, rtol=0)


def test_shift_of_an_eighth_moves_content_8_of_64_pixels():
    g = torch.Generator().manual_seed(0)
    clips = torch.rand(2, 3, 2, 64, 64, generator=g)
    shift = torch.tensor([[0.125, 0.0], [0.0, 0.125]])  # clip 0 right, clip 1 down
    out = affine_warp(clips, torch.zeros(2), shift)
    torch.testing.assert_close(out[0, ..., 8:], clips[0, ..., :56], atol=1e-5, rtol=0)
    torch.testing.assert_close(out[1, ..., 8:, :], clips[1, ..., :56, :], atol=1e-5, rtol=0)
    # What comes in from outside is the nearest edge pixel (Keras fill_mode="nearest").
    left_edge = clips[0, ..., :1].expand(-1, -1, -1, 8)
    torch.testing.assert_close(out[0, ..., :8], left_edge, atol=1e-5, rtol=0)
    top_edge = clips[1, ..., :1, :].expand(-1, -1, 8, -1)
    torch.testing.assert_close(out[1, ..., :8, :], top_edge, atol=1e-5, rtol=0)


def test_quarter_turn_is_counter_clockwise_on_screen():
    g = torch.Generator().manual_seed(0)
    clips = torch.rand(1, 3, 1, 6, 6, generator=g)
    out = affine_warp(clips, torch.tensor([90.0]), torch.zeros(1, 2))
    # torch.rot90 with k=1 over (H, W) moves the top-right corner to the top-left.
    torch.testing.assert_close(out, torch.rot90(clips, 1, dims=(-2, -1)), atol=1e-4, rtol=0)


def test_draws_follow_the_keras_ranges():
    augment = HybridAugment()  # the paper's 0.15 degrees and 0.125 shift
    angle, shift = augment.sample(4000, torch.Generator().manual_seed(0))
    assert angle.abs().max() <= 0.15 and angle.abs().max() > 0.149
    assert shift.abs().max() <= 0.125 and shift.abs().max() > 0.124
    assert abs(angle.mean().item()) < 0.01 and abs(shift.mean().item()) < 0.01
    # Horizontal and vertical shifts are drawn independently.
    assert abs(torch.corrcoef(shift.T)[0, 1].item()) < 0.1


def test_bad_arguments():
    with pytest.raises(ValueError, match="shift"):
        HybridAugment(shift=1.5)
    with pytest.raises(ValueError, match="rotation_deg"):
        HybridAugment(rotation_deg=-1.0)
    with pytest.raises(ValueError, match="float tensor"):
        HybridAugment()(torch.zeros(1, 3, 2, 8, 8, dtype=torch.uint8), torch.Generator())
