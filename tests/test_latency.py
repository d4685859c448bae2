"""`bench perf latency` (bench.serving.latency): every engine of a model timed per frame, and
the report that says which camera rate each sustains."""

from __future__ import annotations

import re

import pytest

from bench.cli import main
from bench.commands.perf import LATENCY_SIZES


def test_the_commands_sizes_are_the_measured_ones():
    from bench.serving.latency import SIZES

    assert LATENCY_SIZES == tuple(SIZES) == ("quick", "paper")


@pytest.mark.parametrize(
    ("seconds", "budget_s", "min_calls", "expected"),
    [
        # Fast calls: the first and 2 more warm up; 200 calls at most within a long budget.
        (0.001, 10.0, 5, (3, 200)),
        # Over half a second: the first call alone warms up; rounds start at 0, 0.6, ...,
        # 9.6 s, 17 of them before the budget.
        (0.6, 10.0, 5, (1, 17)),
        # The minimum holds past a small budget ...
        (0.6, 1.0, 5, (1, 5)),
        # ... and falls to 3 for calls over a second.
        (1.1, 1.0, 50, (1, 3)),
    ],
)
def test_latency_calls_are_timed_by_the_recipes_loop(
    monkeypatch, seconds, budget_s, min_calls, expected
):
    from bench.recipe import timing
    from bench.serving import latency

    now, calls = [0.0], []
    monkeypatch.setattr(timing.time, "perf_counter", lambda: now[0])

    def step() -> None:
        calls.append(now[0])
        now[0] += seconds

    times = latency.time_calls(step, budget_s=budget_s, min_calls=min_calls)
    warm, timed = expected
    assert len(calls) == warm + timed and len(times) == timed
    assert times == pytest.approx([seconds * 1e3] * timed)


@pytest.mark.slow  # an ONNX export and four engines timed: about 20 s
def test_a_models_engines_are_timed_and_reported(tmp_path):
    out = tmp_path / "latency.md"
    code = main(["perf", "latency", "--models", "resnet50", "--sizes", "quick", "--threads",
                 "1", "--budget-s", "0.05", "--min-calls", "2", "--out", str(out)])  # fmt: skip
    assert code == 0
    text = out.read_text()
    assert text.startswith("# Per-frame latency: which model runs live on this CPU")
    assert "bench perf latency --models resnet50 --sizes quick" in text
    # Every timed engine of the model is a row with its p50 and p99 (ms, one thread) ...
    rows = re.findall(r"^\| resnet50 \| [\d.]+ \| ([\w ]+?) \| ([\d.]+) \| ([\d.]+) \| - \| - \|",
                      text, flags=re.M)  # fmt: skip
    engines = {engine: (float(p50), float(p99)) for engine, p50, p99 in rows}
    assert {"eager fp32", "onnxruntime", "incremental"} <= set(engines)
    assert all(p50 <= p99 for p50, p99 in engines.values())
    # ... and the best of them the rate its p99 sustains (1000 / p99), and whether that is the
    # real dataset's 120 fps.
    best = re.search(r"^\| resnet50 \| quick \| ([\w ]+?) \| 1 \| ([\d.]+) \| ([\d.]+) \| (yes|no) \|$",
                     text, flags=re.M)  # fmt: skip
    engine, p99, fps, live = best.groups()
    assert float(p99) == pytest.approx(min(p for _, p in engines.values()), abs=0.006)
    assert engines[engine][1] == pytest.approx(float(p99), abs=0.006)
    # p99 is shown to 0.01 ms and the rate to 0.1 fps: the rate lies within what the rounded
    # p99 allows.
    assert 1000 / (float(p99) + 0.005) - 0.05 <= float(fps) <= 1000 / (float(p99) - 0.005) + 0.05
    assert live == ("yes" if float(p99) < 1000 / 120 else "no")
