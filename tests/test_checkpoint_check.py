"""`--resume` refuses a checkpoint damaged since its epoch was written (bench.lifecycle.preflight)."""

from __future__ import annotations

import pytest
import torch

from bench.lifecycle.preflight import record_checkpoint_digest, verify_checkpoint


@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "run.pt"
    torch.save({"model": {"w": torch.ones(64)}, "optimizer": {}, "state": {"epoch": 2},
                "torch_rng": torch.get_rng_state()}, path)  # fmt: skip
    record_checkpoint_digest(path)
    return path


def test_an_intact_checkpoint_passes(checkpoint):
    assert (checkpoint.parent / "run.pt.sha256").read_text().strip()
    verify_checkpoint(checkpoint, "r1", "KILLED")


def test_a_checkpoint_overwritten_in_place_is_refused_by_its_digest(checkpoint):
    data = bytearray(checkpoint.read_bytes())
    data[-40] ^= 0xFF  # same size, one byte changed: it may still load
    checkpoint.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"--resume r1: .* has changed since its epoch was "
                       r"recorded .*the run stays KILLED"):  # fmt: skip
        verify_checkpoint(checkpoint, "r1", "KILLED")


def test_a_truncated_checkpoint_without_digest_is_refused_as_unloadable(checkpoint):
    (checkpoint.parent / "run.pt.sha256").unlink()
    checkpoint.write_bytes(checkpoint.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"does not load \(.*\); the run stays FAILED"):
        verify_checkpoint(checkpoint, "r1", "FAILED")


def test_a_torch_file_that_is_no_checkpoint_is_refused(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="is not a checkpoint of a run"):
        verify_checkpoint(path, "r2", "KILLED")
