"""One run on two processes with torchrun (gloo on CPU), against a single-process run with
the same global batch."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from mlflow.tracking import MlflowClient

from bench.distributed import Distributed

pytestmark = pytest.mark.slow


def test_shards_cover_each_global_batch_once_in_order():
    batches = [[5, 3, 8, 1, 9], [2, 7]]
    shards = [Distributed(rank=r, world=2).shard(batches) for r in (0, 1)]
    # array_split: 5 -> 3 + 2, 2 -> 1 + 1; offsets and global sizes ride along.
    assert shards[0] == [([5, 3, 8], 0, 5), ([2], 0, 2)]
    assert shards[1] == [([1, 9], 3, 5), ([7], 1, 2)]


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("VISFORCE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _bench(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench", *argv], env=os.environ.copy(),
                          capture_output=True, text=True, timeout=900)  # fmt: skip


def test_two_process_run_is_one_mlflow_run_close_to_a_single_process_run(store):
    common = ["run", "--model", "tdl_simplified", "--profile", "smoke", "--set", "augment=true"]
    single = _bench(*common)
    assert single.returncode == 0, single.stderr[-3000:]
    double = _bench(*common, "--nproc", "2")
    assert double.returncode == 0, double.stderr[-3000:]
    client = MlflowClient()
    exp = client.get_experiment_by_name("visforce-smoke")
    runs = {r.data.params["world_size"]: r for r in client.search_runs([exp.experiment_id])}
    assert sorted(runs) == ["1", "2"]  # one run per world size, no duplicate from rank 1
    one, two = runs["1"], runs["2"]
    assert two.info.status == "FINISHED"
    assert two.data.tags["bench.config_hash"] != one.data.tags["bench.config_hash"]
    # Same samples per epoch (the union of the shards is the single-process epoch) ...
    assert two.data.metrics["n_train"] == one.data.metrics["n_train"]
    assert two.data.metrics["train_samples_per_s"] > 0
    steps = [m.step for m in client.get_metric_history(two.info.run_id, "val_loss")]
    assert sorted(steps) == [0, 1]
    # ... and the same gradients but for BatchNorm's per-rank statistics (4 clips per rank
    # instead of 8): the losses agree to within about ten percent, not to the digit.
    for name in ("val_loss", "test_mse"):
        a, b = one.data.metrics[name], two.data.metrics[name]
        assert abs(a - b) <= 0.15 * a, (name, a, b)
    assert "--nproc 2" in two.data.tags["bench.resume_command"]


def test_without_batchnorm_or_dropout_two_processes_match_one(store):
    """VGG19 has no BatchNorm; with dropout 0 nothing differs by rank, so the two-process run
    follows the single-process one up to the order of floating-point sums."""
    common = ["run", "--model", "vgg19", "--profile", "smoke", "--set", "dropout=0"]
    assert _bench(*common).returncode == 0
    double = _bench(*common, "--nproc", "2")
    assert double.returncode == 0, double.stderr[-3000:]
    client = MlflowClient()
    exp = client.get_experiment_by_name("visforce-smoke")
    runs = {
        r.data.params["world_size"]: r.data.metrics for r in client.search_runs([exp.experiment_id])
    }
    for name in ("train_loss", "val_loss", "test_mse", "test_r2"):
        assert runs["2"][name] == pytest.approx(runs["1"][name], rel=1e-3, abs=1e-5), name
