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


# ---- the checksum inside a checkpoint (bench.recipe.checkpoint.save_checkpoint) -----------------------


def _saved(tmp_path):
    from bench.recipe.checkpoint import TrainState, save_checkpoint

    model = torch.nn.Linear(4, 1)
    optimizer = torch.optim.Adam(model.parameters())
    path = tmp_path / "run.pt"
    save_checkpoint(path, model, optimizer, TrainState(epoch=3))
    return path, model


def test_a_checkpoint_carries_the_sha256_of_its_contents_and_reads_back(tmp_path):
    import hashlib

    from bench.recipe.checkpoint import CHECKPOINT_FORMAT, read_checkpoint

    path, model = _saved(tmp_path)
    stored = torch.load(path, weights_only=False)
    assert stored["format"] == CHECKPOINT_FORMAT == 2
    assert stored["sha256"] == hashlib.sha256(stored["payload"]).hexdigest()
    payload = read_checkpoint(path)
    assert payload["state"]["epoch"] == 3
    assert torch.equal(payload["model"]["weight"], model.weight.detach())
    verify_checkpoint(path, "r3", "KILLED")  # no digest beside it: the one inside suffices


def test_a_checkpoint_whose_contents_changed_is_refused_without_a_digest_beside_it(tmp_path):
    from bench.recipe.checkpoint import CheckpointError, read_checkpoint

    path, _ = _saved(tmp_path)
    stored = torch.load(path, weights_only=False)
    payload = bytearray(stored["payload"])
    payload[-100] ^= 0x01  # one bit, deep in the weights' bytes
    torch.save({**stored, "payload": bytes(payload)}, path)  # its recorded sha256 kept
    assert not (tmp_path / "run.pt.sha256").exists()
    with pytest.raises(CheckpointError, match=r"run\.pt: its contents differ from the sha256"):
        read_checkpoint(path)
    with pytest.raises(ValueError, match=r"--resume r4: the checkpoint .*run\.pt differs from "
                       r"the sha256 written inside it .*the run stays KILLED"):  # fmt: skip
        verify_checkpoint(path, "r4", "KILLED")


def test_a_checkpoint_from_before_the_checksum_still_loads(checkpoint):
    from bench.recipe.checkpoint import read_checkpoint

    assert read_checkpoint(checkpoint)["state"] == {"epoch": 2}
