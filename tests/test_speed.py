"""Inference speed measured alone, once per architecture and host (`bench.lifecycle.speed`)."""

from __future__ import annotations

import pytest
from mlflow.tracking import MlflowClient

from bench.lifecycle import harness, speed


def test_a_timing_above_one_per_core_is_marked():
    tags = {"bench.timing_cores": "2", "bench.timing_load_before": "0.40"}
    assert not speed.is_loaded({**tags, "bench.timing_load_after": "2.00"})
    assert speed.is_loaded({**tags, "bench.timing_load_after": "2.01"})
    assert not speed.is_loaded({})  # no timing tags: nothing to mark


def test_the_timing_key_ignores_training_settings_and_keeps_the_architecture():
    base = harness.resolve_config("vgg19", profile="smoke", seed=0)
    same = [harness.resolve_config("vgg19", profile="smoke", seed=2),
            harness.resolve_config("vgg19", profile="smoke", sets={"lr": 0.01, "epochs": 3})]  # fmt: skip
    other = [harness.resolve_config("vgg19", profile="smoke", sets={"image_size": 48}),
             harness.resolve_config("vgg19", profile="smoke", sets={"threads": 2}),
             harness.resolve_config("resnet50", profile="smoke")]  # fmt: skip
    assert {speed.timing_key(c) for c in same} == {speed.timing_key(base)}
    assert speed.timing_key(base) not in {speed.timing_key(c) for c in other}


def test_a_models_size_is_counted_once_per_model_and_again_when_it_is_registered_anew(
    monkeypatch,
):
    import bench.recipe.timing
    from bench import registry

    counted: list[tuple[str, float]] = []
    real = bench.recipe.timing.model_summary

    def counting(name, **kwargs):
        counted.append((name, kwargs["width"]))
        return real(name, **kwargs)

    monkeypatch.setattr(bench.recipe.timing, "model_summary", counting)
    monkeypatch.setattr(speed, "_SIZES", {})
    base = harness.resolve_config("resnet50", profile="smoke", seed=0)
    first = speed.model_size(base)
    # Another seed and another learning rate build the same network: counted once.
    assert speed.model_size(harness.resolve_config("resnet50", profile="smoke", seed=1)) == first
    assert speed.model_size(harness.resolve_config("resnet50", profile="smoke",
                                                   sets={"lr": 0.01})) == first  # fmt: skip
    wider = speed.model_size(harness.resolve_config("resnet50", profile="smoke",
                                                    sets={"width": 0.25}))  # fmt: skip
    assert counted == [("resnet50", 0.125), ("resnet50", 0.25)]
    assert first == real("resnet50", **base.model_kwargs())  # the figures themselves
    assert wider["params"] > first["params"]
    # The same name registered with another factory (a model file loaded again): counted anew.
    entry = registry.get_entry("resnet50")
    monkeypatch.setitem(registry._REGISTRY, "resnet50",
                        registry.ModelEntry(entry.name, entry.family,
                                            lambda **kw: entry.factory(**kw), entry.description))  # fmt: skip
    assert speed.model_size(base) == first
    assert counted == [("resnet50", 0.125), ("resnet50", 0.25), ("resnet50", 0.125)]


@pytest.mark.slow
def test_runs_trained_without_timing_are_timed_once_for_all_seeds():
    configs = [harness.resolve_config("vgg19", profile="smoke", seed=s,
                                      sets={"epochs": 1}) for s in (0, 1)]  # fmt: skip
    ids = [harness.run(c, progress=False, time_inference=False).run_id for c in configs]
    client = MlflowClient()
    for run_id in ids:
        run = client.get_run(run_id)
        assert "infer_ms_per_sample_b1" not in run.data.metrics
        assert run.data.metrics["params"] > 0  # the size is logged without timing
    said: list[str] = []
    assert speed.time_runs(configs, say=said.append) == 1  # one architecture, two seeds
    assert said == ["timing vgg19 alone (2 run(s) share it)"]
    timed = [client.get_run(run_id).data for run_id in ids]
    for name in speed.TIMING_METRICS:
        assert timed[0].metrics[name] == timed[1].metrics[name] > 0
    assert timed[0].tags["bench.timing_key"] == speed.timing_key(configs[0])
    assert float(timed[0].tags["bench.timing_load_after"]) >= 0
    assert speed.time_runs(configs, say=said.append) == 0  # nothing left to time


def _attempt(key: str, load_after: str):
    from types import SimpleNamespace

    from bench.tables.runbook import Attempt

    tags = {"bench.timing_key": key, "bench.timing_cpu": "Test CPU", "bench.timing_cores": "2",
            "bench.timing_load_before": "0.50", "bench.timing_load_after": load_after}  # fmt: skip
    return Attempt(seed=0, run_id=key, run=SimpleNamespace(data=SimpleNamespace(tags=tags)))


def test_a_table_marks_the_rows_timed_above_one_load_per_core():
    from bench.tables import render
    from bench.tables.declarations import Row
    from bench.tables.runbook import RowResult

    quiet = RowResult(Row("a", "quiet", "vgg19"), [_attempt("k1", "1.90")])
    busy = RowResult(Row("b", "busy", "vgg19"), [_attempt("k2", "3.10")])
    runs = [a.run for r in (quiet, busy) for a in r.finished]
    (line,) = render._timing_line([quiet, busy], runs)
    assert "on Test CPU; load average 3.10 at most" in line
    assert "† rows b were timed with a load average above one per core" in line
    assert not render._loaded(quiet) and render._loaded(busy)
    assert render._timing_line([quiet], [quiet.finished[0].run])[0].endswith("1.90 at most")
