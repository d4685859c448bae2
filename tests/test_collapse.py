"""A run knows when it has collapsed (docs/architecture.md, "What a run knows of its
collapse"): the evidence it logs per epoch (prediction spread, gradient norms by layer
group, dead ReLU units) on hand-made modules with numbers worked out by hand; the verdict a
run gets after testing; how a table and the results page mark a collapsed row."""

from __future__ import annotations

import math
from types import SimpleNamespace

import matplotlib
import mlflow  # noqa: F401  (the Markdown names the tracking URI: imported at collection)
import numpy as np
import pandas as pd
import plotly.graph_objects  # noqa: F401  (the page's charts: imported at collection)
import pytest
import torch
import torch.nn as nn

import bench.report.charts as charts
from bench.recipe.config import PROFILES
from bench.recipe.diagnostics import (
    COLLAPSE_SPREAD,
    DeadUnits,
    GradientNorms,
    epoch_evidence,
    is_collapsed,
    note_gradients,
    prediction_spread,
)
from bench.report.build import table_section
from bench.report.compare import pairs
from bench.report.runs import StoredRun, read_tables
from bench.tables.declarations import TABLES
from bench.tables.ranking import order_agreement
from bench.tables.render import render_markdown, table_frame
from bench.tables.runbook import Attempt, RowResult

matplotlib.use("Agg")  # the PNG fallback of the page's charts, as bench.report.charts draws it
import matplotlib.pyplot  # noqa: E402, F401

# --------------------------------------------------------------------------- the spread


def test_the_prediction_spread_is_the_ratio_of_standard_deviations():
    y_true = [0.0, 1.0, 2.0, 3.0]  # population std sqrt(1.25)
    assert prediction_spread(y_true, [0.7, 0.7, 0.7, 0.7]) == 0.0
    assert prediction_spread(y_true, [7.0, 7.5, 8.0, 8.5]) == pytest.approx(0.5)
    assert prediction_spread(y_true, [3.0, 2.0, 1.0, 0.0]) == pytest.approx(1.0)
    assert math.isnan(prediction_spread([0.4, 0.4], [0.1, 0.9]))  # targets without spread
    with pytest.raises(ValueError, match=r"\(3,\) and \(2,\)"):
        prediction_spread([0.0, 1.0, 2.0], [0.0, 1.0])


def test_collapsed_means_a_spread_below_one_percent():
    assert COLLAPSE_SPREAD == 0.01
    assert is_collapsed(0.0) and is_collapsed(0.0099)
    assert not is_collapsed(0.01) and not is_collapsed(0.8)
    assert not is_collapsed(float("nan")), "targets without spread are no evidence"


# --------------------------------------------------------------------------- gradient norms


class TwoGroups(nn.Module):
    """y = b(relu(a(x))): two groups with parameters, one child without any."""

    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Linear(2, 1)
        self.act = nn.ReLU()
        self.b = nn.Linear(1, 1, bias=False)


def test_gradient_norms_are_per_top_level_child_and_averaged_over_steps():
    model = TwoGroups()
    norms = GradientNorms(model)
    assert [name for name, _ in norms.groups] == ["a", "b"], "act has no parameters"
    # Step 1: a's gradients (3, 0) and (4): norm 5; b's (2): norm 2.
    model.a.weight.grad = torch.tensor([[3.0, 0.0]])
    model.a.bias.grad = torch.tensor([4.0])
    model.b.weight.grad = torch.tensor([[2.0]])
    norms.add()
    # Step 2: a's (5, 12) and (0): norm 13; b has no gradient (unused): 0.
    model.a.weight.grad = torch.tensor([[5.0, 12.0]])
    model.a.bias.grad = torch.tensor([0.0])
    model.b.weight.grad = None
    norms.add()
    assert norms.means() == pytest.approx({"grad_norm/a": (5 + 13) / 2, "grad_norm/b": 1.0})


def test_gradient_norms_read_a_real_backward_and_look_through_ddp(tmp_path):
    import torch.distributed as distributed
    from torch.nn.parallel import DistributedDataParallel

    model = nn.Sequential()
    model.add_module("first", nn.Linear(1, 1, bias=False))
    model.add_module("second", nn.Linear(1, 1, bias=False))
    with torch.no_grad():
        model.first.weight.fill_(2.0)
        model.second.weight.fill_(3.0)
    distributed.init_process_group("gloo", init_method=(tmp_path / "store").as_uri(),
                                   rank=0, world_size=1)  # fmt: skip
    try:
        wrapped = DistributedDataParallel(model)
        norms = GradientNorms(wrapped)
        # y = 3 * (2 * x) at x = 1: dy/d(second) = 2 * x = 2, dy/d(first) = 3 * x = 3.
        wrapped(torch.ones(1, 1)).sum().backward()
        norms.add()
    finally:
        distributed.destroy_process_group()
    assert norms.means() == pytest.approx({"grad_norm/first": 3.0, "grad_norm/second": 2.0})
    # The training pass leaves them for the validation pass's evidence, by network.
    note_gradients(wrapped, norms)
    evidence = epoch_evidence(model, [0.0, 1.0], [0.5, 0.5], None)
    assert evidence == pytest.approx(
        {"val_pred_spread": 0.0, "grad_norm/first": 3.0, "grad_norm/second": 2.0}
    )
    assert "grad_norm/first" not in epoch_evidence(model, [0.0, 1.0], [0.5, 0.5], None)


# --------------------------------------------------------------------------- dead units


def test_a_channel_never_above_zero_is_a_dead_unit():
    model = nn.Sequential(nn.Conv3d(4, 4, 1), nn.ReLU())
    with torch.no_grad():  # the convolution passes its input through
        model[0].weight.copy_(torch.eye(4).reshape(4, 4, 1, 1, 1))
        model[0].bias.zero_()
    generator = torch.Generator().manual_seed(0)
    first = torch.randn(2, 4, 3, 5, 5, generator=generator)
    first[:, 2] = -first[:, 2].abs() - 0.1  # channel 2: always negative
    first[:, 3] = -first[:, 3].abs() - 0.1  # channel 3: negative here, positive next
    second = torch.randn(2, 4, 3, 5, 5, generator=generator)
    second[:, 2] = -second[:, 2].abs() - 0.1
    second[:, 3, 0, 0, 0] = 1.0
    with torch.inference_mode(), DeadUnits(model) as units:
        model(first)
        model(second)
    assert units.units == 4 and units.fraction() == 0.25
    assert not model[1]._forward_hooks and not model._forward_pre_hooks, "hooks removed"
    evidence = epoch_evidence(model, [0.0, 1.0], [0.0, 1.0], units)
    assert evidence == {"val_pred_spread": 1.0, "dead_units": 0.25}


class Reused(nn.Module):
    """One ReLU module at two call sites: on x, then on -|x| (never > 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.relu = nn.ReLU()

    def forward(self, x):
        return self.relu(x) + self.relu(-x.abs())


def test_a_reused_relu_counts_each_call_site_as_its_own_units():
    x = torch.tensor([[1.0, -1.0, 2.0], [-1.0, 1.0, -3.0]])  # every channel positive once
    model = Reused()
    with DeadUnits(model) as units:
        model(x)
        model(-x)  # a second forward pass: its calls are the same two call sites
    # 3 channels at call 0 (all alive), 3 at call 1 (all dead): 3 of 6. Keyed by the module
    # alone it would be 0 of 3.
    assert sorted(units.active) == [("relu", 0), ("relu", 1)]
    assert units.units == 6 and units.fraction() == 0.5


def test_a_network_without_relu_modules_logs_no_dead_units():
    model = nn.Sequential(nn.Linear(2, 2), nn.Tanh())
    with DeadUnits(model) as units:
        model(torch.ones(1, 2))
    assert units.fraction() is None
    assert "dead_units" not in epoch_evidence(model, [0.0, 1.0], [0.2, 0.4], units)
    assert np.isclose(epoch_evidence(model, [0.0, 1.0], [0.2, 0.4], units)["val_pred_spread"], 0.2)


# --------------------------------------------------------------------------- the tables


def _run(run_id: str, r2: float, collapsed: str | None, **metrics: float):
    """A FINISHED run as the tables read it: its test R2, its verdict (None: no tag)."""
    tags = {"bench.config_hash": f"hash-{run_id}"}
    if collapsed is not None:
        tags["bench.collapsed"] = collapsed
    return SimpleNamespace(info=SimpleNamespace(run_id=run_id, start_time=0),
                           data=SimpleNamespace(metrics={"test_r2": r2, **metrics}, tags=tags,
                                                params={}))  # fmt: skip


def _row(key: str, runs: list):
    attempts = [Attempt(seed=s, run_id=r.info.run_id, run=r) for s, r in enumerate(runs)]
    per_seed = {s: {"r2": r.data.metrics["test_r2"]} for s, r in enumerate(runs)}
    r2 = [v["r2"] for v in per_seed.values()]
    return RowResult(row=TABLES["1"].row(key), attempts=attempts, per_seed=per_seed,
                     values={"r2": float(np.mean(r2))},
                     stds={"r2": float(np.std(r2, ddof=1))})  # fmt: skip


class _History:
    """`get_metric_history` of a store holding (run id, metric) -> {step: value}."""

    def __init__(self, histories: dict) -> None:
        self.histories = histories

    def get_metric_history(self, run_id: str, key: str):
        steps = self.histories.get((run_id, key), {})
        return [SimpleNamespace(step=s, value=v) for s, v in steps.items()]


@pytest.fixture
def collapsed_table():
    """Table 1's rows (a) (collapsed in both seeds, like the VGG19 rows that saturate their
    sigmoid), (b) and (d) (one seed of (d) logged before the verdict existed)."""
    first = _run("a0", -0.427, "true", test_pred_spread=0.0, best_epoch=1.0, dead_units=0.875,
                 val_pred_spread=0.0, **{"grad_norm/features": 1e-9, "grad_norm/head": 2e-7})  # fmt: skip
    results = [
        _row("a", [first, _run("a1", -0.427, "true", test_pred_spread=0.003)]),
        _row("b", [_run("b0", 0.80, "false"), _run("b1", 0.70, "false")]),
        _row("d", [_run("d0", 0.60, "false"), _run("d1", 0.75, None)]),
    ]
    histories = {("a0", "val_pred_spread"): {0: 0.2, 1: 0.0}, ("a0", "dead_units"): {1: 0.875},
                 ("a0", "grad_norm/features"): {0: 0.5, 1: 1e-9},
                 ("a0", "grad_norm/head"): {0: 0.1, 1: 2e-7}}  # fmt: skip
    book = SimpleNamespace(profile=PROFILES["smoke"], split="random", experiment=None,
                           started_ms=0, client=_History(histories))  # fmt: skip
    return results, book


def test_a_collapsed_row_is_marked_listed_and_left_out_of_the_order(collapsed_table):
    results, book = collapsed_table
    assert [r.collapsed_seeds for r in results] == [[0, 1], [], []]
    assert [a.collapsed for a in results[2].attempts] == [False, None]
    # (a) at -0.427 would be the last neighbour of (d); it takes no place: (b) over (d) alone,
    # holding in seed 0 (0.80 > 0.60), not in seed 1 (0.70 < 0.75).
    assert order_agreement(results) == [("b", "d", 1, 2)]
    frame = table_frame(TABLES["1"], results, book.profile).set_index("key")
    assert list(frame["collapsed"]) == ["true;true", "false;false", "false;"]
    assert list(frame["collapsed_seeds"]) == [2, 0, 0]
    assert frame.loc["a", "r2"] == pytest.approx(-0.427), "the CSV keeps the R2"
    text = render_markdown(TABLES["1"], results, frame, book, seeds=2)
    glance, numbers = text.split("## All numbers")
    assert "| a | (a) VGG19 | collapsed (2/2 seeds) | —" in glance
    assert "| b | (b) ResNet-50 | 0.750 ± 0.071 |" in glance
    assert "-0.427" not in text, "the R2 of a collapsed row is no result"
    # Every number: the R2 cell marked, its difference from the paper's none.
    line = next(ln for ln in numbers.splitlines() if ln.startswith("| a |"))
    paper = float(frame.loc["a", "r2_paper"])
    assert f"| collapsed (2/2 seeds) | {paper:.4f} | — |" in line
    assert "- (b) above (d): 1 of 2 seeds" in numbers and "above (a)" not in text
    assert "The seeds cannot separate (b) from (d) (1 of 2)" in glance
    notes = [ln for ln in glance.splitlines() if ln.startswith("- Collapse")]
    assert notes[0].startswith("- Collapsed: (a) VGG19, 2 of 2 seeds (test_pred_spread, "
                               "std(predictions) / std(targets) on the test fold, below 0.01)")  # fmt: skip
    assert notes[0].endswith(
        "seed 0: test_pred_spread 0, at its best epoch (epoch 2): val_pred_spread 0, dead_units "
        "0.875, group gradient norms 1e-09 (features) to 2e-07 (head); seed 1: "
        "test_pred_spread 0.003, no per-epoch evidence in the store"
    )
    assert notes[1].startswith("- Collapse verdict unknown for rows d:")


# --------------------------------------------------------------------------- the results page


class _Runs:
    """A tracking store in memory: run id -> (test R2, `bench.collapsed` or None)."""

    def __init__(self, runs: dict[str, tuple[float, str | None]]) -> None:
        self.runs = runs

    def find(self, shown_id):
        if shown_id not in self.runs:
            return None
        r2, verdict = self.runs[shown_id]
        tags = {} if verdict is None else {"bench.collapsed": verdict}
        return StoredRun(shown_id, "7", {"test_r2": r2}, tags, 0)

    def predictions(self, run):
        return None

    def history(self, run):
        return None


def test_the_results_page_marks_a_collapsed_row_and_compares_it_with_none(tmp_path):
    folder = tmp_path / "results" / "smoke"
    folder.mkdir(parents=True)
    lines = [
        ("a", "(a) VGG19", -0.427, "true;true;true"),
        ("b", "(b) ResNet-50", 0.70, "false;false;false"),
        ("e", "(e) attention", 0.75, ""),
    ]  # fmt: skip  (e: written before the verdict)
    pd.DataFrame([{"key": k, "label": label, "run_ids": ";".join(f"{k}{s}" for s in range(3)),
                   "r2": r2, "r2_std": 0.0, "collapsed": verdicts}
                  for k, label, r2, verdicts in lines]).to_csv(folder / "table1.csv", index=False)  # fmt: skip
    # a2 is not in the store: the table's own record of its verdict stands.
    runs = {"a0": (-0.427, "true"), "a1": (-0.427, "true"), "b0": (0.6, "false"),
            "b1": (0.7, "false"), "b2": (0.8, "false"), "e0": (0.7, None), "e1": (0.75, None),
            "e2": (0.8, None)}  # fmt: skip
    report = read_tables(folder, _Runs(runs))[0]
    a, b, e = report.rows
    assert [s.collapsed for s in a.seeds] == [True, True, True]
    assert a.collapsed and a.collapse_text == "collapsed (3/3 seeds)"
    assert not b.collapsed and not e.collapsed and [s.collapsed for s in e.seeds] == [None] * 3
    assert [r.key for r in report.measured().rows] == ["b", "e"]
    assert [p.name for p in pairs(report.measured())] == ["e vs b"]
    assert charts._ticks(report, "<br>") == ["(a)<br>collapsed", "(b)", "(e)"]
    assert charts._means(report)["x"] == [1, 2], "a collapsed row has no mean on the chart"
    # a2, not in the store, has no R2 to draw.
    assert charts._seed_points(report, collapsed=True)["x"] == pytest.approx([-0.18, -0.14])
    html = "\n".join(table_section(report, tmp_path / "out", lambda seed: None).body)
    assert "<td>(a) VGG19 [collapsed (3/3 seeds)]</td><td>—</td>" in html
    assert ('<p class="stale">Collapsed (test predictions constant: their spread, '
            "std(predictions) / std(targets), below 0.01): (a) VGG19, collapsed (3/3 seeds). "
            "Its R2 is a constant's") in html  # fmt: skip
    summary = html.split('<div class="summary">', 1)[1].split("</div>", 1)[0]
    assert "(e) " in summary and "(a)" not in summary, "the sentences compare measured rows"


# --------------------------------------------------------------------------- runs


#: A model whose output is one learned constant, whatever the clip (the cheapest run that
#: collapses, deterministically): sigmoid(bias) of a linear layer fed zeros, beside a ReLU
#: whose 3 channels are fed -|frame| - 1 (never > 0: every unit dead).
CONSTANT_MODEL = '''
"""A collapsed force model: one learned constant, whatever the clip."""
import torch
import torch.nn as nn

from bench.contract import check_model_arguments
from bench.registry import register_model


class Constant(nn.Module):
    frames_read = (-1,)

    def __init__(self):
        super().__init__()
        self.level = nn.Linear(1, 1)
        self.gate = nn.ReLU()

    def forward(self, clip):
        frame = clip[:, :, -1]
        dead = self.gate(-frame.abs() - 1.0)
        zeros = frame.new_zeros(len(clip), 1) + dead.mean(dim=(1, 2, 3))[:, None]
        return torch.sigmoid(self.level(zeros)).squeeze(1)


@register_model(family="collapsed")
def constant_force(*, window=32, image_size=112, width=1.0, dropout=0.0):
    check_model_arguments("constant_force", window=window, image_size=image_size, width=width,
                          dropout=dropout)
    return Constant()
'''

ROWS = """
caption = "A collapsed model beside a real one"
rows = [
  { key = "constant", label = "Constant", model = "constant_force" },
  { key = "resnet", label = "ResNet-50", model = "resnet50" },
]
"""


def _history(client, run_id: str, key: str) -> list[float]:
    return [m.value for m in sorted(client.get_metric_history(run_id, key), key=lambda m: m.step)]


@pytest.mark.slow
def test_a_run_that_collapses_is_tagged_and_its_table_row_shows_it(store, registry_guard):
    from mlflow.tracking import MlflowClient

    from bench.cli import main

    (store / "constant_model.py").write_text(CONSTANT_MODEL)
    (store / "rows.toml").write_text(ROWS)
    argv = ["--model-file", str(store / "constant_model.py"), "table", "--rows",
            str(store / "rows.toml"), "--profile", "smoke", "--out", "out", "--jobs", "1"]  # fmt: skip
    assert main(argv) == 0
    frame = pd.read_csv(store / "out" / "smoke" / "rows.csv").set_index("key")
    client = MlflowClient()
    constant = client.get_run(frame.loc["constant", "run_ids"])
    resnet = client.get_run(frame.loc["resnet", "run_ids"])
    # The constant: every prediction the same float, so its spread is exactly 0.
    assert constant.data.tags["bench.collapsed"] == "true"
    assert constant.data.metrics["test_pred_spread"] == 0.0
    epochs = int(constant.data.metrics["epochs_trained"])
    assert _history(client, constant.info.run_id, "val_pred_spread") == [0.0] * epochs
    assert _history(client, constant.info.run_id, "dead_units") == [1.0] * epochs
    # One group with parameters (`level`; `gate` has none): the bias's gradient alone, as
    # the weight's input is 0.
    assert [k for k in constant.data.metrics if k.startswith("grad_norm/")] == ["grad_norm/level"]
    assert all(v > 0 for v in _history(client, constant.info.run_id, "grad_norm/level"))
    # A real model at smoke: not collapsed, its spread that of its predictions.csv.
    assert resnet.data.tags["bench.collapsed"] == "false"
    predictions = pd.read_csv(client.download_artifacts(resnet.info.run_id, "predictions.csv"))
    spread = predictions["y_pred"].std(ddof=0) / predictions["y_true"].std(ddof=0)
    assert resnet.data.metrics["test_pred_spread"] == pytest.approx(spread, rel=1e-5)
    assert spread > COLLAPSE_SPREAD
    assert len(_history(client, resnet.info.run_id, "grad_norm/frame_network")) == epochs
    assert 0 <= resnet.data.metrics["dead_units"] <= 1
    # The table: the R2 kept in the CSV, the verdict beside it, the cell marked.
    assert frame.loc["constant", "r2"] == pytest.approx(constant.data.metrics["test_r2"])
    assert (frame.loc["constant", "collapsed"], frame.loc["resnet", "collapsed"]) == (True, False)
    assert list(frame["collapsed_seeds"]) == [1, 0]
    text = (store / "out" / "smoke" / "rows.md").read_text()
    assert "| constant | Constant | collapsed (1/1 seeds) |" in text
    assert f"| resnet | ResNet-50 | {frame.loc['resnet', 'r2']:.3f} |" in text
    assert "- Collapsed: (constant) Constant, 1 of 1 seeds" in text
    assert "val_pred_spread 0, dead_units 1, group gradient norms" in text
