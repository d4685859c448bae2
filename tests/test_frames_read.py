"""Only the frames a model reads are prepared (`bench.contract.frames_read`, `bench.recipe.train`).

A single-frame model reads the window's last frame and TDL the frames its pathways sample
(Eq. 4-5); the recipe standardises and warps those alone and hands the model zeros in the
others. What must not change: the augmentation draws, the values of the frames read, and
so the model's output, to the last bit.
"""

from __future__ import annotations

import pytest
import torch

from bench import registry
from bench.contract import frames_read
from bench.data.augment import HybridAugment
from bench.data.normalize import ImageStats
from bench.recipe.runtime import Runtime
from bench.recipe.train import _prepare

STATS = ImageStats(mean=(120.0, 110.0, 100.0), std=(50.0, 55.0, 60.0))
SMALL = {"window": 32, "image_size": 32, "width": 0.125}


def _batch(seed: int = 0, batch: int = 4) -> dict:
    generator = torch.Generator().manual_seed(seed)
    clip = torch.randint(0, 256, (batch, 3, 32, 32, 32), dtype=torch.uint8, generator=generator)
    clip = clip.contiguous(memory_format=torch.channels_last_3d)  # as the loader makes them
    return {"clip": clip, "target": torch.rand(batch, generator=generator)}


def test_declared_frames_by_model():
    def read(name, **kwargs):
        return frames_read(registry.create_model(name, **{**SMALL, **kwargs}), 32)

    assert read("resnet50") == read("vgg19") == [31]
    assert read("tdl_simplified") == list(range(0, 32, 2))  # alpha 16 / beta 8: every 2nd
    assert read("tdl_full", pathways="scene") == [0, 16]  # the scene pathway alone
    assert read("tdl_full", anchor="end") == list(range(1, 32, 2))
    assert read("vgg19_lstm") is None and read("c3d_densenet3d") is None  # every frame


def test_a_declaration_out_of_the_window_is_refused():
    class Odd(torch.nn.Module):
        frames_read = (31, -1)  # the same frame twice

    with pytest.raises(ValueError, match=r"Odd.frames_read = \(31, -1\): expected distinct"):
        frames_read(Odd(), 32)


@pytest.mark.parametrize("shard", [None, (1, 6)])
def test_the_frames_read_are_prepared_as_when_every_frame_is(shard):
    runtime = Runtime.create("cpu", "off", True, None)
    augment = HybridAugment(rotation_deg=15.0, shift=0.125)  # large, so that warping shows
    batch = _batch()
    if shard is not None:
        batch["shard"] = shard  # rows 1..4 of a global batch of 6
    frames = [0, 5, 31]
    every, _ = _prepare(batch, runtime, STATS, augment, torch.Generator().manual_seed(3))
    generator = torch.Generator().manual_seed(3)
    some, _ = _prepare(batch, runtime, STATS, augment, generator, frames)
    assert some.shape == every.shape
    assert torch.equal(some[:, :, frames], every[:, :, frames])  # to the last bit
    others = [t for t in range(32) if t not in frames]
    assert not some[:, :, others].any()  # zeros where the model does not look
    after = torch.Generator().manual_seed(3)
    _prepare(batch, runtime, STATS, augment, after)
    assert torch.equal(generator.get_state(), after.get_state())  # the same draws consumed


@pytest.mark.parametrize("name", registry.list_models())
def test_a_model_that_declares_its_frames_ignores_every_other(name):
    torch.manual_seed(0)
    model = registry.create_model(name, **SMALL).eval()
    read = frames_read(model, SMALL["window"])
    if read is None:
        pytest.skip(f"{name} reads every frame")
    clip = torch.randn(2, 3, 32, 32, 32, generator=torch.Generator().manual_seed(1))
    other = torch.randn(2, 3, 32, 32, 32, generator=torch.Generator().manual_seed(2))
    other[:, :, read] = clip[:, :, read]
    with torch.no_grad():
        assert torch.equal(model(clip), model(other))
        zeros = torch.zeros_like(clip)
        zeros[:, :, read] = clip[:, :, read]
        assert torch.equal(model(clip), model(zeros))
