"""One run on two processes with torchrun (gloo on CPU), against a single-process run with
the same global batch."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
import torch.nn as nn
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.recipe.distributed import Distributed, loss_weight, merge_short_tail


def test_shards_cover_each_global_batch_once_in_order():
    batches = [[5, 3, 8, 1, 9], [2, 7]]
    shards = [Distributed(rank=r, world=2).shard(batches) for r in (0, 1)]
    # array_split: 5 -> 3 + 2, 2 -> 1 + 1; offsets and global sizes ride along.
    assert shards[0] == [([5, 3, 8], 0, 5), ([2], 0, 2)]
    assert shards[1] == [([1, 9], 3, 5), ([7], 1, 2)]


def _batches(n: int, size: int) -> list[list[int]]:
    return [list(range(start, min(start + size, n))) for start in range(0, n, size)]


def test_a_tail_of_one_sample_joins_the_batch_before_it():
    # 9 samples in batches of 4: [0-3], [4-7], [8]; two ranks cannot share the last one.
    batches = _batches(9, 4)
    assert merge_short_tail(batches, 2) == [[0, 1, 2, 3], [4, 5, 6, 7, 8]]
    shards = [Distributed(rank=r, world=2).shard(batches) for r in (0, 1)]
    assert shards[0] == [([0, 1], 0, 4), ([4, 5, 6], 0, 5)]
    assert shards[1] == [([2, 3], 2, 4), ([7, 8], 3, 5)]
    # Each global batch is covered once, in order, and the epoch keeps all 9 samples.
    for step in range(2):
        assert shards[0][step][0] + shards[1][step][0] == merge_short_tail(batches, 2)[step]
    assert sorted(i for rank in shards for idx, _, _ in rank for i in idx) == list(range(9))


def test_every_rank_gets_a_sample_of_every_batch():
    # 9 in batches of 4 on 3 ranks: the tail of 1 merges, 4 -> 2 + 1 + 1, 5 -> 2 + 2 + 1.
    sizes = [[len(idx) for idx, _, _ in Distributed(rank=r, world=3).shard(_batches(9, 4))]
             for r in range(3)]  # fmt: skip
    assert sizes == [[2, 2], [1, 2], [1, 1]]
    # 11 in batches of 4 on 3 ranks: a tail of 3 is enough and stays its own batch.
    assert merge_short_tail(_batches(11, 4), 3) == _batches(11, 4)


def test_the_single_process_order_is_never_merged():
    # One process: any tail has at least one sample, so the order is the loader's own.
    assert merge_short_tail(_batches(9, 4), 1) == _batches(9, 4)
    assert Distributed().shard(_batches(9, 4)) == [([0, 1, 2, 3], 0, 4), ([4, 5, 6, 7], 0, 4),
                                                  ([8], 0, 1)]  # fmt: skip
    # A tail of exactly `world` samples is kept: each rank takes one.
    assert merge_short_tail(_batches(10, 4), 2) == _batches(10, 4)


def test_fewer_samples_than_ranks_is_refused():
    with pytest.raises(ValueError, match="world: 1 training samples cannot be shared by 2"):
        merge_short_tail([[0]], 2)
    with pytest.raises(ValueError, match="world"):
        merge_short_tail([[0, 1]], 0)


def test_steps_per_epoch_counts_the_merged_tail_by_hand():
    from bench.recipe.distributed import steps_per_epoch

    assert steps_per_epoch(17, 8, world=1) == 3  # 8 + 8 + 1
    assert steps_per_epoch(17, 8, world=2) == 2  # the tail of 1 joins the second batch
    assert steps_per_epoch(18, 8, world=2) == 3  # a tail of 2 feeds both ranks
    assert steps_per_epoch(16, 8, world=4) == 2  # no tail
    assert steps_per_epoch(5, 8, world=2) == 1  # one batch: nothing to merge into


@pytest.mark.parametrize("world", [1, 2, 3, 4])
def test_steps_per_epoch_is_the_number_of_batches_the_shards_train(world):
    from bench.recipe.distributed import steps_per_epoch

    for n in range(world, 60):
        for batch_size in (4, 5, 8):
            batches = [list(range(i, min(i + batch_size, n))) for i in range(0, n, batch_size)]
            assert steps_per_epoch(n, batch_size, world) == len(merge_short_tail(batches, world))


def test_a_one_cycle_schedule_planned_for_a_merged_tail_ends_on_the_last_step():
    """Two ranks, 17 training clips in batches of 8: two steps an epoch, not three; the
    one-cycle schedule of 3 epochs reaches its final learning rate on the 6th step."""
    from bench.lifecycle import harness
    from bench.recipe.distributed import steps_per_epoch
    from bench.recipe.train import build_schedule

    config = harness.resolve_config("resnet50", profile="smoke",
                                    sets={"schedule": "onecycle", "epochs": 3})  # fmt: skip
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=config.lr)
    schedule = build_schedule(config, optimizer, steps_per_epoch(17, 8, world=2))
    assert schedule.per_batch
    used = []  # the learning rate of each of the 6 steps, stepped after each as the loop does
    for _ in range(3 * 2):
        used.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        schedule.scheduler.step()
    assert used[0] == pytest.approx(config.lr / 25)  # OneCycleLR's initial division factor
    assert max(used) == pytest.approx(config.lr, rel=0.05)
    assert used[-1] == pytest.approx(config.lr / 25 / 1e4)  # the final one, on the last step
    # Planned for three batches an epoch (the merged tail not counted), it would end at 9.
    assert build_schedule(config, optimizer, 3).scheduler.total_steps == 9


def test_loss_weight_by_hand():
    assert loss_weight(3, 4, 2) == 1.5 and loss_weight(1, 4, 2) == 0.5
    assert loss_weight(2, 4, 2) == 1.0  # an even split: DDP's plain average is already right
    assert loss_weight(2, 5, 3) == pytest.approx(1.2)


def _gradient(model: nn.Module, loss: torch.Tensor) -> torch.Tensor:
    model.zero_grad()
    loss.backward()
    return torch.cat([p.grad.flatten() for p in model.parameters()]).clone()


def test_weighted_shard_gradients_average_to_the_full_batch_gradient():
    """Shards of 3 and 1 of a batch of 4: DDP's average over ranks of the weighted shard
    gradients is the gradient of the mean loss over all 4 samples."""
    torch.manual_seed(0)
    model = nn.Linear(3, 1).double()
    x = torch.randn(4, 3, dtype=torch.float64)
    y = torch.randn(4, dtype=torch.float64)

    def mse(rows: slice) -> torch.Tensor:
        return nn.functional.mse_loss(model(x[rows]).squeeze(1), y[rows])

    full = _gradient(model, mse(slice(0, 4)))
    shards = [slice(0, 3), slice(3, 4)]
    weighted = [_gradient(model, mse(s) * loss_weight(s.stop - s.start, 4, 2)) for s in shards]
    assert torch.allclose((weighted[0] + weighted[1]) / 2, full, atol=1e-6, rtol=0)
    # Unweighted, the lone sample would count three times too much: the test can fail.
    plain = [_gradient(model, mse(s)) for s in shards]
    assert not torch.allclose((plain[0] + plain[1]) / 2, full, atol=1e-3, rtol=0)


def _bench(*argv: str) -> subprocess.CompletedProcess:
    """`bench *argv` in a process of its own (torchrun's launcher needs one)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "bench", *argv], env=env, capture_output=True,
                          text=True, timeout=900)  # fmt: skip


@pytest.mark.slow
@pytest.mark.torchrun
def test_two_process_run_is_one_mlflow_run_close_to_a_single_process_run(store):
    common = ["run", "--model", "tdl_simplified", "--profile", "smoke", "--set", "augment=true"]
    assert main(common) == 0  # the single-process reference, in this process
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


@pytest.mark.slow
@pytest.mark.torchrun
def test_without_batchnorm_or_dropout_two_processes_match_one(store):
    """VGG19 has no BatchNorm; with dropout 0 nothing differs by rank, so the two-process run
    follows the single-process one up to the order of floating-point sums."""
    common = ["run", "--model", "vgg19", "--profile", "smoke", "--set", "dropout=0"]
    assert main(common) == 0  # the single-process reference, in this process
    double = _bench(*common, "--nproc", "2")
    assert double.returncode == 0, double.stderr[-3000:]
    client = MlflowClient()
    exp = client.get_experiment_by_name("visforce-smoke")
    runs = {
        r.data.params["world_size"]: r.data.metrics for r in client.search_runs([exp.experiment_id])
    }
    for name in ("train_loss", "val_loss", "test_mse", "test_r2"):
        assert runs["2"][name] == pytest.approx(runs["1"][name], rel=1e-3, abs=1e-5), name
