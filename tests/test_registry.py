"""The model registry, FLOP/parameter counting and the `bench list` / `bench perf models` commands."""

from __future__ import annotations

import csv
import json

import pytest
import torch.nn as nn

import bench.registry as registry
from bench.cli import build_parser, main
from bench.recipe.config import PROFILES
from bench.recipe.timing import count_gflops, count_parameters, model_summary

PAPER_MODELS = {
    "vgg19",
    "resnet50",
    "vgg19_lstm",
    "resnet50_lstm",
    "c3d_attention_lstm",
    "c3d_densenet3d",
    "t3d_efficientnet_b0",
    "t3d_resnet50",
    "tdl_full",
    "tdl_simplified",
}
TINY_SIZE = ["--window", "16", "--image-size", "32", "--width", "0.125"]


@pytest.fixture
def tdl_only(monkeypatch):
    """A registry that loads only the TDL module (independent of the baselines)."""
    monkeypatch.setattr(registry, "_MODEL_MODULES", ("tdl.network",))
    monkeypatch.setattr(registry, "_loaded", False)


# --- registry ---------------------------------------------------------------------------


def test_registry_builds_tdl_by_name(tdl_only):
    assert {"tdl_full", "tdl_simplified"} <= set(registry.list_models())
    entry = registry.get_entry("tdl_simplified")
    assert entry.family == "tdl"
    assert entry.description.startswith("TDL simplified")
    model = registry.create_model("tdl_simplified", window=16, image_size=32, width=0.125)
    assert model.window == 16
    assert model.scene_stem.conv.out_channels == 8  # 64 / 2 * 0.125 = 4, held at 8
    assert model.action_stem.conv.out_channels == 4  # 64 / 2 / 8 = 4 as published, kept


def test_unknown_model_names_the_known_ones(tdl_only):
    with pytest.raises(KeyError, match=r"unknown model 'tdl_large'; known models: .*tdl_full"):
        registry.create_model("tdl_large")


def test_a_name_registered_twice_is_refused(registry_guard):
    def tiny_net(**kwargs):
        return nn.Identity()

    registry.register_model(tiny_net)
    assert registry.get_entry("tiny_net").family == "test_registry"
    registry.register_model(tiny_net)  # the same factory again: no error

    def other(**kwargs):
        return nn.Identity()

    other.__name__ = "tiny_net"
    with pytest.raises(ValueError, match="'tiny_net' is registered twice"):
        registry.register_model(family="x")(other)


def test_all_paper_models_are_registered():
    assert set(registry.list_models()) == PAPER_MODELS


# --- counting ---------------------------------------------------------------------------


def test_count_parameters_and_gflops_by_hand():
    # Conv3d 3 -> 4, kernel 1x1x1, with bias: 3*4 weights + 4 biases = 16 parameters.
    # On a (3, 2, 4, 4) clip: 4 outputs * 2*4*4 positions * 3 multiply-adds = 384 MACs,
    # which FlopCounterMode counts as 2 FLOPs each (the bias add is not counted).
    model = nn.Conv3d(3, 4, kernel_size=1)
    assert count_parameters(model) == 16
    assert count_gflops(model, (1, 3, 2, 4, 4)) == pytest.approx(768e-9)
    # Per clip: a batch of 5 counts the same.
    assert count_gflops(model, (5, 3, 2, 4, 4)) == pytest.approx(768e-9)


def test_count_gflops_restores_training_mode():
    model = nn.Sequential(nn.Conv3d(3, 2, kernel_size=1), nn.BatchNorm3d(2))
    count_gflops(model, (2, 3, 1, 2, 2))
    assert model.training


def test_model_summary_counts_on_meta_as_on_cpu(tdl_only):
    summary = model_summary("tdl_full", window=16, image_size=32, width=0.125)
    model = registry.create_model("tdl_full", window=16, image_size=32, width=0.125)
    assert summary == {
        "name": "tdl_full",
        "family": "tdl",
        "params": count_parameters(model),
        "gflops": pytest.approx(count_gflops(model, (1, 3, 16, 32, 32))),
    }


# --- bench list -------------------------------------------------------------------------


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_bench_list_json(tdl_only, capsys):
    assert main(["list", "--json", *TINY_SIZE]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert isinstance(rows, list)
    by_name = {row["name"]: row for row in rows}
    assert set(by_name["tdl_full"]) == {"name", "family", "params", "gflops"}
    assert by_name["tdl_full"]["family"] == "tdl"
    model = registry.create_model("tdl_simplified", window=16, image_size=32, width=0.125)
    assert by_name["tdl_simplified"]["params"] == count_parameters(model)
    assert by_name["tdl_simplified"]["gflops"] == pytest.approx(
        count_gflops(model, (1, 3, 16, 32, 32))
    )


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_bench_list_table_at_the_papers_size(tdl_only, capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "window=32 image_size=112 width=1.0" in out
    lines = {line.split()[0]: line.split() for line in out.splitlines()[2:]}
    assert lines["tdl_full"][1:] == ["tdl", "33,560,521", "7.231"]
    assert lines["tdl_simplified"][1:] == ["tdl", "8,409,701", "1.985"]


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_bench_list_all_ten_models(capsys):
    assert main(["list", "--json", *TINY_SIZE]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {row["name"] for row in rows} == PAPER_MODELS
    assert all(row["params"] > 0 and row["gflops"] > 0 for row in rows)


# --- bench perf models ------------------------------------------------------------------


def test_bench_perf_models_writes_rows(tdl_only, tmp_path, capsys):
    path = tmp_path / "perf.csv"
    argv = ["perf", "models", "--models", "tdl_simplified", *TINY_SIZE]
    argv += ["--batch-sizes", "1,2", "--repeats", "2", "--warmup", "0", "--threads", "1"]
    assert main([*argv, "--csv", str(path)]) == 0
    out = capsys.readouterr().out
    assert "ms/sample b1" in out and "ms/sample b2" in out
    (row,) = list(csv.DictReader(path.open()))
    assert row["model"] == "tdl_simplified"
    assert int(row["params"]) == count_parameters(
        registry.create_model("tdl_simplified", window=16, image_size=32, width=0.125)
    )
    assert float(row["infer_ms_per_sample_b1"]) > 0
    assert float(row["infer_ms_per_sample_b2"]) > 0
    assert (row["window"], row["image_size"], row["width"], row["threads"]) == (
        "16",
        "32",
        "0.125",
        "1",
    )


def test_bench_perf_models_takes_precision_as_bench_run_does(tdl_only, tmp_path, capsys):
    path = tmp_path / "perf.csv"
    argv = ["perf", "models", "--models", "tdl_simplified", *TINY_SIZE, "--batch-sizes", "1"]
    argv += ["--repeats", "1", "--warmup", "0", "--threads", "1", "--csv", str(path)]
    assert main([*argv, "--set", "amp=bf16", "--set", "channels_last=true"]) == 0
    assert "channels_last=True amp=bf16" in capsys.readouterr().out
    (row,) = list(csv.DictReader(path.open()))
    assert (row["amp"], row["channels_last"]) == ("bf16", "True") and "bf16" not in row
    assert main([*argv, "--set", "amp=fp32"]) == 2
    assert "amp must be one of off, bf16, fp16, got 'fp32'" in capsys.readouterr().err
    assert main([*argv, "--set", "alpha=8"]) == 2  # a model argument fits one model only
    assert "unknown key 'alpha'; accepted: amp, channels_last" in capsys.readouterr().err
    for old in ("--bf16", "--channels-last"):  # one spelling: the old flags are gone
        with pytest.raises(SystemExit):
            build_parser().parse_args(["perf", "models", old])
        with pytest.raises(SystemExit):
            build_parser().parse_args(["time", "--model", "tdl_simplified", old])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["time", "--model", "tdl_simplified", "--amp", "bf16"])
    capsys.readouterr()


def test_bench_perf_models_refuses_unknown_names(tdl_only, capsys):
    assert main(["perf", "models", "--models", "tdl_full,tdl_huge", *TINY_SIZE]) == 2
    assert "unknown model 'tdl_huge'" in capsys.readouterr().err


def test_bench_perf_models_defaults_to_the_quick_profile():
    quick = PROFILES["quick"]
    args = build_parser().parse_args(["perf", "models"])
    assert (args.window, args.image_size, args.width) == (
        quick.window,
        quick.image_size,
        quick.width,
    )
    assert args.batch_sizes == [1, 8]
