"""Force min-max scaling and per-channel image standardisation (paper 3.1)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bench.data.normalize import ForceScaler, ImageStats, standardize


def test_force_scaler_maps_training_range_to_unit_interval_and_back():
    scaler = ForceScaler.fit(np.array([0.5, -0.5, 1.5, 1.0]))
    assert (scaler.fmin, scaler.fmax) == (-0.5, 1.5)
    f = np.array([-0.5, 0.5, 1.5, 2.5])
    y = scaler.transform(f)
    np.testing.assert_allclose(y, [0.0, 0.5, 1.0, 1.5])  # a test force may exceed the range
    np.testing.assert_allclose(scaler.inverse(y), f)
    t = torch.tensor([0.0, 0.25, 1.0])
    torch.testing.assert_close(scaler.inverse(t), torch.tensor([-0.5, 0.0, 1.5]))
    torch.testing.assert_close(scaler.transform(scaler.inverse(t)), t)
    assert ForceScaler.from_dict(scaler.to_dict()) == scaler


def test_force_scaler_refuses_a_constant_or_empty_force():
    with pytest.raises(ValueError, match="fmax > fmin"):
        ForceScaler.fit(np.array([0.2, 0.2]))
    with pytest.raises(ValueError, match="at least one"):
        ForceScaler.fit(np.array([]))
    with pytest.raises(ValueError, match="finite"):
        ForceScaler.fit(np.array([0.0, np.nan]))


def test_image_stats_by_hand():
    # Three frames of 1 x 2 pixels; the stats use frames 0 and 2 only.
    cache = np.zeros((3, 1, 2, 3), dtype=np.uint8)
    cache[0, 0, :, 0] = [0, 10]  # R over frames 0 and 2: 0, 10, 20, 30
    cache[2, 0, :, 0] = [20, 30]
    cache[0, 0, :, 1] = [100, 100]  # G: 100, 100, 200, 200
    cache[2, 0, :, 1] = [200, 200]
    cache[:, 0, :, 2] = 255  # B: constant 255 ...
    cache[2, 0, 1, 2] = 251  # ... except one pixel: 255, 255, 255, 251
    cache[1] = 77  # not a training frame
    stats = ImageStats.fit(cache, np.array([0, 2]))
    np.testing.assert_allclose(stats.mean, [15.0, 150.0, 254.0])
    np.testing.assert_allclose(stats.std, [np.sqrt(125.0), 50.0, np.sqrt(3.0)])
    assert ImageStats.from_dict(stats.to_dict()) == stats


def test_image_stats_refuses_a_constant_channel():
    cache = np.full((2, 2, 2, 3), 9, dtype=np.uint8)
    cache[0, 0, 0, 0] = 1
    cache[0, 0, 0, 2] = 1
    with pytest.raises(ValueError, match="channel G is constant"):
        ImageStats.fit(cache, np.array([0, 1]))


def test_standardize_gives_zero_mean_unit_std_on_the_fitted_frames():
    rng = np.random.default_rng(0)
    cache = rng.integers(0, 256, size=(40, 8, 8, 3), dtype=np.uint8)
    cache[..., 1] //= 4  # a different range per channel
    stats = ImageStats.fit(cache, np.arange(20))
    # Frames 0..19 as 4 clips of 5 frames, in the (B, 3, T, H, W) loader layout.
    clips = torch.from_numpy(cache[:20].reshape(4, 5, 8, 8, 3)).permute(0, 4, 1, 2, 3)
    out = standardize(clips, stats)
    assert out.dtype == torch.float32 and out.shape == (4, 3, 5, 8, 8)
    per_channel = out.transpose(0, 1).reshape(3, -1).double()
    torch.testing.assert_close(
        per_channel.mean(1), torch.zeros(3, dtype=torch.float64), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        per_channel.std(1, unbiased=False), torch.ones(3, dtype=torch.float64), atol=1e-5, rtol=0
    )
    # The value of one pixel by hand.
    expected = (float(cache[0, 0, 0, 1]) - stats.mean[1]) / stats.std[1]
    assert out[0, 1, 0, 0, 0].item() == pytest.approx(expected, rel=1e-5)


def test_image_stats_subsample_is_seeded():
    rng = np.random.default_rng(1)
    cache = rng.integers(0, 256, size=(50, 4, 4, 3), dtype=np.uint8)
    a = ImageStats.fit(cache, np.arange(50), max_frames=10, seed=3)
    b = ImageStats.fit(cache, np.arange(50), max_frames=10, seed=3)
    c = ImageStats.fit(cache, np.arange(50), max_frames=10, seed=4)
    assert a == b and a != c


def test_standardize_refuses_wrong_shape():
    with pytest.raises(ValueError, match=r"\(B, 3, T, H, W\)"):
        standardize(torch.zeros(2, 4, 8, 8, dtype=torch.uint8), ImageStats((0, 0, 0), (1, 1, 1)))
