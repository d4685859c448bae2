"""The cost model of `bench perf train`: measured steps, predicted runs and tables."""

from __future__ import annotations

import pytest

from bench.cli import main
from bench.recipe import timing
from bench.tables import cost


def _step(train=0.1, recipe=0.125, evaluate=0.05, batch=32) -> cost.StepCost:
    return cost.StepCost("m", "m", train, recipe, evaluate, batch)


def test_makespan_longest_first_on_free_workers():
    # 5, 4, 3, 3 on two workers, longest first: [5, 3] and [4, 3] -> 8 (one worker: 15).
    assert cost.makespan([3, 5, 3, 4], 2, factor=1.0) == 8
    assert cost.makespan([3, 5, 3, 4], 1, factor=1.5) == 15  # alone: no side-by-side factor
    assert cost.makespan([3, 5, 3, 4], 2, factor=1.5) == 12
    assert cost.makespan([10], 4, factor=1.5) == 10  # a single job runs alone
    assert cost.makespan([], 2) == 0.0
    with pytest.raises(ValueError, match="jobs"):
        cost.makespan([1], 0)


def test_a_runs_time_is_epochs_of_training_and_validation_plus_test_and_overhead():
    run = cost.RunCost("m", _step(), train_batches=10, eval_batches=2, test_batches=3, epochs=4)
    # 4 x (10 x 0.125 + 2 x 0.05) + 3 x 0.05 + overhead
    assert run.epoch_seconds == pytest.approx(1.35)
    assert run.seconds == pytest.approx(4 * 1.35 + 0.15 + cost.RUN_OVERHEAD_S)
    step = _step(train=0.1, recipe=0.125)
    assert step.step_share == pytest.approx(0.8)
    assert step.serial_share == 1.0  # no augmentation measured: nothing added to the step
    warped = cost.StepCost("m", "m", 0.1, 0.125, 0.05, 32, augment_seconds=0.025)
    assert warped.serial_share == pytest.approx(0.1 / 0.125)
    assert (step.step_samples_per_s, step.recipe_samples_per_s) == pytest.approx((320, 256))
    # A reference run tests again at each budget on the way: 3 more tests of 3 batches.
    longer = cost.RunCost("m", _step(), 10, 2, 3, epochs=8, budget_tests=3)
    assert longer.seconds == pytest.approx(8 * 1.35 + 4 * 0.15 + cost.RUN_OVERHEAD_S)


def test_a_reference_plan_predicts_each_rows_reference_run(monkeypatch):
    monkeypatch.setattr(cost, "measure_step", lambda config, label, repeats: _step())
    monkeypatch.setattr(cost, "_split_sizes", lambda config: (320, 64, 96))
    plan = cost.plan_tables(["1"], profile="quick", seeds=3, jobs=2, models=["resnet50", "tdl_full"],
                            reference=True, say=lambda m: None)  # fmt: skip
    full, tenth = plan.runs["resnet50"], plan.runs["tdl_full train 0.1"]
    # 96 epochs, tested at 6, 12, 24 and 48 on the way; (f) 960 epochs and 5 budgets before.
    assert (full.epochs, full.budget_tests) == (96, 4)
    assert (tenth.epochs, tenth.budget_tests) == (960, 5)
    assert (full.train_batches, full.eval_batches, full.test_batches) == (10, 2, 3 + 4)
    # Doubled once (a failed certificate): 192 epochs, tested at 6-96 on the way; (f) 1920
    # after 6 budgets. 192 x 1.35 + 6 tests of 7 batches x 0.05 + start-up.
    twice = cost.plan_tables(["1"], profile="quick", seeds=3, jobs=2, models=["resnet50", "tdl_full"],
                             reference=True, doublings=1, say=lambda m: None)  # fmt: skip
    full, tenth = twice.runs["resnet50"], twice.runs["tdl_full train 0.1"]
    assert (full.epochs, full.budget_tests) == (192, 5)
    assert (tenth.epochs, tenth.budget_tests) == (1920, 6)
    assert full.seconds == pytest.approx(192 * 1.35 + 6 * 7 * 0.05 + cost.RUN_OVERHEAD_S)
    with pytest.raises(ValueError, match="--doublings.*--reference"):
        cost.plan_tables(["1"], profile="quick", seeds=3, jobs=2, models=["resnet50"],
                         doublings=1, say=lambda m: None)  # fmt: skip


def test_the_timing_loop_alternates_its_calls(monkeypatch):
    """A spell of load (the machine twice as slow for the 5th to 8th call) falls on both
    steps alike: the share of A (1 s) in B (2 s) stays 1/2. Timed one block after the other,
    B would have had the whole spell: A 1 s, B 4 s, a share of 1/4."""
    now, calls = [0.0], []

    def step(name: str, seconds: float):
        def call() -> None:
            slow = 2 if 4 <= len(calls) <= 7 else 1
            calls.append(name)
            now[0] += seconds * slow

        return call

    class Runtime:
        def synchronize(self) -> None:
            pass

    monkeypatch.setattr(timing.time, "perf_counter", lambda: now[0])
    a, b = timing.median_seconds([step("A", 1.0), step("B", 2.0)], Runtime(), 3, 1)
    # Warm-ups A B, then A B, B A, A B: A timed at calls 2, 5, 6 (1, 2, 2 s), B at 3, 4, 7
    # (2, 4, 4 s).
    assert calls == ["A", "B", "A", "B", "B", "A", "A", "B"]
    assert (a, b) == (2.0, 4.0)
    assert timing.median_seconds([step("C", 0.5)], Runtime(), 3, 1) == [0.5]  # no spell


def _clock(monkeypatch, module):
    """A fake `perf_counter` that only a call moves: `tick(s)` makes a call of `s` seconds."""
    now = [0.0]
    monkeypatch.setattr(module.time, "perf_counter", lambda: now[0])

    def tick(seconds: float):
        def call() -> None:
            now[0] += seconds

        return call

    return tick


class _NoDevice:
    def synchronize(self) -> None:
        pass


def test_the_timing_loop_times_rounds_until_its_budget_and_no_more_than_its_cap(monkeypatch):
    tick = _clock(monkeypatch, timing)
    # 1-second calls, at least 2 rounds, a 5-second budget: rounds start at 0, 1, 2, 3, 4 s.
    (times,) = timing.timed_seconds([tick(1.0)], _NoDevice(), repeats=2, warmup=1, budget_s=5.0)
    assert times == [1.0] * 5
    capped = timing.timed_seconds([tick(1.0)], _NoDevice(), repeats=2, warmup=0, budget_s=5.0,
                                  max_repeats=3)  # fmt: skip
    assert capped == [[1.0] * 3]
    # The minimum holds however long a call is.
    assert timing.timed_seconds([tick(9.0)], _NoDevice(), repeats=2, warmup=0, budget_s=5.0) == [
        [9.0, 9.0]
    ]
    with pytest.raises(ValueError, match="max_repeats must be >= repeats"):
        timing.timed_seconds([tick(1.0)], _NoDevice(), repeats=3, warmup=0, max_repeats=2)


def test_a_table_plan_counts_seeds_and_shared_runs_once():
    a = cost.RunCost("a", _step(), 10, 0, 0, 1)  # 1.25 s + overhead
    b = cost.RunCost("b", _step(), 20, 0, 0, 1)  # 2.5 s + overhead
    plan = cost.TablePlan("smoke", ["x", "y"], seeds=2, jobs=1, runs={"a": a, "b": b},
                          members={"x": ["a", "b"], "y": ["a"]})  # fmt: skip
    over = cost.RUN_OVERHEAD_S
    assert plan.table_seconds("x") == pytest.approx((2 * (3.75 + 2 * over),) * 2)
    assert plan.table_seconds("y")[0] == pytest.approx(2 * (1.25 + over))
    assert plan.all_seconds()[0] == plan.table_seconds("x")[0]  # y's run is x's run


@pytest.mark.slow
def test_bench_perf_train_prints_every_model_of_a_table(tmp_path, capsys):
    code = main(["perf", "train", "--profile", "smoke", "--tables", "2", "--repeats", "1",
                 "--write", "--out", str(tmp_path)])  # fmt: skip
    assert code == 0
    text = (tmp_path / "smoke" / "cost.md").read_text()
    assert text.strip() in capsys.readouterr().out  # printed as written
    for model in ("c3d_densenet3d", "t3d_efficientnet_b0", "t3d_resnet50", "tdl_simplified"):
        line = next(row for row in text.splitlines() if row.startswith(f"| {model} |"))
        bare, recipe, share, augment, floor = (float(c) for c in line.split("|")[2:7])
        assert bare > 0 and recipe > 0 and share == pytest.approx(bare / recipe, rel=0.03, abs=0.01)
        assert augment > 0 and floor == pytest.approx(bare / (bare + augment), abs=0.002)
    assert "| 2 |" in text and "host CPU" in text and "threads per run 1" in text


def test_bench_perf_train_refuses_an_unknown_table(capsys):
    assert main(["perf", "train", "--profile", "smoke", "--tables", "9"]) == 2
    assert "--tables: unknown table(s) ['9']" in capsys.readouterr().err
