"""The paper tables: declarations, the paper's transcribed values, regeneration from MLflow.

Most tests replace `bench.lifecycle.harness.resolve_config` / `run` with a small stand-in that creates
real MLflow runs (temporary SQLite store) with the harness's tags, metrics and artifacts, so a
table is read back exactly as it would be from trained runs. The tests marked `slow` use the
real harness on the smoke profile.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench import tables
from bench.lifecycle import harness, identity
from bench.recipe.config import PROFILES
from bench.recipe.evaluate import final_metrics
from bench.tables import (
    INFER_B1,
    PAPER_FINAL_TDL,
    TABLE4_SETTINGS,
    TABLES,
    SlowFastSetting,
    load_paper_table,
    output_suffix,
    regenerate,
)

PAPER_TABLE4 = tables.PAPER_DIR / "table4.csv"

# --------------------------------------------------------------------------- the paper's values


def test_paper_values_are_the_printed_ones():
    t1, t2, t3 = load_paper_table("1"), load_paper_table("2"), load_paper_table("3")
    t4, t5 = load_paper_table("4"), load_paper_table("5")
    assert t1.loc["h", "R2"] == 0.9833
    assert t1.loc["h", "Inference time (s)"] == pytest.approx(6.5532e-3, rel=1e-12)
    assert t1.loc["b", "Inference time (s)"] == pytest.approx(9.593e-4, rel=1e-12)
    assert t1.loc["a", "R2"] == -0.0279
    assert t1.loc["g", "MSE"] == 0.0015  # the table prints 0.0015 (the text says 0.0016)
    assert math.isnan(t1.loc["e", "R2"])  # printed as a dash: not reported
    assert t2.loc["t3d_resnet50", "RMSE"] == 0.1225
    assert t2.loc["c3d_densenet3d", "Inference time (s)"] == pytest.approx(5.3426e-2)
    assert t3.loc["papercup", "RMSE"] == 0.0381
    assert t3.loc["tube", "R2"] == 0.9837
    by_label = t4.set_index("Model")
    assert by_label.loc["Alpha = 8, beta = 1/8, tau = 8, batch size = 16", "R2"] == 0.9841
    assert by_label.loc["Alpha = 8, beta = 1/8, tau = 16 (baseline)", "R2"] == 0.9650
    assert t5.loc["2", "R2"] == 0.8224
    assert t5.loc["1", "Inference time (s)"] == pytest.approx(8.2443e-3)


def test_table4_labels_are_the_papers():
    paper = load_paper_table("4")
    assert [row.key for row in TABLES["4"].rows] == list(paper.index)  # same keys, same order
    for row in TABLES["4"].rows:
        assert paper.loc[row.key, "Model"] == row.label


def test_table4_labels_and_keys_are_generated_from_the_settings():
    paper = pd.read_csv(PAPER_TABLE4, dtype={"key": str})
    assert [s.key for s in TABLE4_SETTINGS] == paper["key"].tolist()
    assert [s.label for s in TABLE4_SETTINGS] == paper["Model"].tolist()
    assert [s.baseline for s in TABLE4_SETTINGS].count(True) == 1


def test_table4_label_of_a_setting():
    fast = SlowFastSetting(speed_ratio=8, channel_ratio=1 / 8, tau=8, batch_size=16)
    assert fast.label == "Alpha = 8, beta = 1/8, tau = 8, batch size = 16"
    assert fast.key == "A8_b1-8_t8_bs16"
    baseline = SlowFastSetting(8, 1 / 8, 16, baseline=True)
    assert baseline.label == "Alpha = 8, beta = 1/8, tau = 16 (baseline)"
    assert baseline.key == "A8_b1-8_t16"
    assert SlowFastSetting(8, 1 / 16, 16, 32).label.startswith("Alpha = 8, beta = 1/16,")


# --------------------------------------------------------------------------- declarations


def test_table4_conversion_to_our_names():
    baseline = next(s for s in TABLE4_SETTINGS if s.baseline)
    assert baseline.to_ours() == {"alpha": 16, "beta": 8, "gamma": 0.125}
    assert baseline.batch_size is None
    fast = SlowFastSetting(speed_ratio=8, channel_ratio=1 / 8, tau=8, batch_size=16)
    assert fast.to_ours() == {"alpha": 8, "beta": 8, "gamma": 0.125}


def test_batch1_inference_is_an_ordinary_column_without_a_paper_value():
    for number, table in TABLES.items():
        timed = any(c.name == "infer_s" for c in table.columns)
        assert (INFER_B1 in table.columns) == timed, number
    assert INFER_B1.header == "Inference time b1 (s)" and not INFER_B1.in_paper
    assert "Inference time b1 (s)" not in load_paper_table("1").columns


def test_table4_rows_differ_from_the_baseline_only_where_the_paper_says():
    rows = {row.key: row for row in TABLES["4"].rows}
    expected_sets = {
        "A4_b1-8_t16": {"beta": 4},
        "A8_b1-8_t16": {},
        "A2_b1-8_t16_bs32": {"beta": 2},
        "A16_b1-8_t16_bs32": {"beta": 16},
        "A8_b1-4_t16_bs32": {"gamma": 0.25},
        "A8_b1-2_t16_bs32": {"gamma": 0.5},
        "A8_b1-16_t16_bs32": {"gamma": 0.0625},
        "A8_b1-8_t8_bs16": {"alpha": 8},
        "A8_b1-8_t32_bs32": {"alpha": 32},
    }
    assert {k: dict(r.sets) for k, r in rows.items()} == expected_sets
    assert all(r.model == "tdl_simplified" and r.window == 32 for r in rows.values())
    # Batch sizes relative to the paper's 32: the tau = 8 row halves the profile's batch.
    fast = rows["A8_b1-8_t8_bs16"]
    assert fast.paper_batch_size / 32 == 0.5
    assert fast.run_sets(PROFILES["quick"]) == {"alpha": 8, "batch_size": 16}
    assert fast.run_sets(PROFILES["smoke"]) == {"alpha": 8, "batch_size": 4}
    assert rows["A2_b1-8_t16_bs32"].run_sets(PROFILES["smoke"]) == {"beta": 2}


def test_paper_final_setting_is_the_models_default():
    """Table 4 leaves defaults out of `sets`; that is only right if they are 16, 8, 1/8."""
    from tdl.network import create_tdl

    params = inspect.signature(create_tdl).parameters
    assert {k: params[k].default for k in PAPER_FINAL_TDL} == {
        "alpha": 16,
        "beta": 8,
        "gamma": 0.125,
    }


def _run_arguments(row, profile="quick"):
    return (row.model, row.window, row.run_sets(PROFILES[profile]))


@pytest.mark.parametrize("profile", list(PROFILES))
def test_shared_rows_have_table1s_configuration(profile):
    t1 = {row.key: row for row in TABLES["1"].rows}
    same_as = {
        ("2", "tdl_full"): "g",
        ("2", "tdl_simplified"): "h",
        ("5", "4"): "g",
        ("5", "5"): "h",
        ("4", "A8_b1-8_t16"): "h",
        ("3", "sponge"): "h",
    }
    for (number, key), t1_key in same_as.items():
        row = TABLES[number].row(key)
        assert _run_arguments(row, profile) == _run_arguments(t1[t1_key], profile), (number, key)
    # And they differ from the rows they must differ from.
    assert _run_arguments(TABLES["5"].row("3")) != _run_arguments(t1["g"])
    assert _run_arguments(t1["i"]) != _run_arguments(t1["h"])


def test_shared_rows_resolve_to_one_config_with_the_real_harness():
    t1 = {row.key: row for row in TABLES["1"].rows}

    def resolve(row):
        return harness.resolve_config(
            row.model, profile="smoke", window=row.window, sets=row.run_sets(PROFILES["smoke"])
        )

    assert resolve(TABLES["4"].row("A8_b1-8_t16")) == resolve(t1["h"])
    assert resolve(TABLES["2"].row("tdl_simplified")) == resolve(t1["h"])
    assert resolve(TABLES["5"].row("4")) == resolve(t1["g"])
    fast = resolve(TABLES["4"].row("A8_b1-8_t8_bs16"))
    assert (fast.batch_size, fast.model_args) == (4, {"alpha": 8})
    ablation = resolve(TABLES["5"].row("1"))
    assert (ablation.augment, ablation.model_args) == (False, {"pathways": "scene"})


def test_output_suffix():
    assert output_suffix("random", 1) == ""
    assert output_suffix("grouped", 1) == "_grouped"
    assert output_suffix("condition:object=sponge", 1) == "_condition-object-sponge"
    assert output_suffix("random", 3) == "_seeds3"
    # The profile's own number of seeds needs no suffix; another number does.
    assert output_suffix("random", 3, default_seeds=3) == ""
    assert output_suffix("grouped", 1, default_seeds=3) == "_grouped_seeds1"


# --------------------------------------------------------------------------- a stand-in harness


@dataclass(frozen=True)
class FakeConfig:
    model: str
    profile: str
    window: int
    split: str
    seed: int
    sets: tuple


OBJECTS = ("papercup", "sponge", "stapler", "tube")


class FakeHarness:
    """Creates one real MLflow run per new configuration, as the harness logs it."""

    def __init__(self, tmp_path, *, crash=(), refuse=()):
        from mlflow.tracking import MlflowClient

        self.client = MlflowClient()
        self.artifacts = tmp_path / "artifacts"
        self.trainings: list[FakeConfig] = []
        self.cache: dict[FakeConfig, str] = {}
        self.crash, self.refuse = set(crash), set(refuse)
        self.return_instead: dict[str, str] = {}  # model -> run id handed back instead
        self.resume_killed: list[bool] = []  # what each call asked of a run a stop cut off

    def resolve_config(self, model, *, profile, data, window, split, seed, sets, **_):
        if model in self.refuse:
            raise ValueError(f"the scene pathway gets no frame ({model})")
        return FakeConfig(model, profile, window, split, seed, tuple(sorted(sets.items())))

    def find_run(self, config, *, experiment=None):
        """The run cache's lookup without training, as `identity.find_run`."""
        return self.client.get_run(self.cache[config]) if config in self.cache else None

    def experiment(self, name):
        found = self.client.get_experiment_by_name(name)
        if found is not None:
            return found.experiment_id
        return self.client.create_experiment(name, artifact_location=self.artifacts.as_uri())

    def run(self, config, *, experiment=None, progress=True, resume_killed=False):
        self.resume_killed.append(resume_killed)
        if config.model in self.return_instead:
            run_id = self.return_instead[config.model]
            return SimpleNamespace(run_id=run_id, status="FINISHED", reused=True, metrics={})
        if config in self.cache:
            return SimpleNamespace(
                run_id=self.cache[config], status="FINISHED", reused=True, metrics={}
            )
        self.trainings.append(config)
        exp_id = self.experiment(experiment or f"visforce-{config.profile}")
        run = self.client.create_run(exp_id, tags=self.tags(config))
        run_id = run.info.run_id
        if config.model in self.crash:
            self.client.set_tag(run_id, "bench.error", "RuntimeError: out of memory")
            self.client.set_terminated(run_id, "FAILED")
            raise RuntimeError("out of memory")
        predictions = self.predictions(len(self.trainings))
        metrics = final_metrics(predictions)
        index = len(self.trainings)
        metrics["infer_ms_per_sample_b32"] = 1.5 + index
        metrics["infer_ms_per_sample_b1"] = 4.25 + index
        for name, value in metrics.items():
            self.client.log_metric(run_id, name, value)
        # How training ended: 3 of a budget of 5 epochs; odd seeds stopped by the rule.
        self.client.log_metric(run_id, "epochs_trained", 3)
        self.client.log_param(run_id, "epochs", 5)
        self.client.set_tag(run_id, "bench.stopped_by", "rule" if config.seed % 2 else "budget")
        for epoch, loss in enumerate((0.09, 0.05, 0.03), start=1):
            self.client.log_metric(run_id, "train_loss", loss, step=epoch)
            self.client.log_metric(run_id, "val_loss", loss + 0.01, step=epoch)
            self.client.log_metric(run_id, "val_r2", 1 - 10 * loss, step=epoch)
            self.client.log_metric(run_id, "epoch_seconds", 2.0 + index, step=epoch)
        path = self.artifacts.parent / f"predictions-{run_id}" / "predictions.csv"
        path.parent.mkdir(parents=True)
        predictions.to_csv(path, index=False)
        self.client.log_artifact(run_id, str(path))
        self.client.set_terminated(run_id, "FINISHED")
        self.cache[config] = run_id
        return SimpleNamespace(run_id=run_id, status="FINISHED", reused=False, metrics=metrics)

    @staticmethod
    def tags(config):
        return {
            "bench.model": config.model,
            "bench.profile": config.profile,
            "bench.config_hash": str(hash(config)),
            "bench.split": config.split,
            "bench.split_hash": "split0123",
            "bench.data_hash": "data4567",
            "bench.data_name": "synthetic-smoke",
            "bench.seed": str(config.seed),
            "bench.git_commit": "c0ffee",
            "bench.device": "cpu:x86_64",
            "bench.torch_version": "2.x",
            "bench.cpu_kernels": "aten AVX2; onednn AVX2",
            "bench.libraries": "python 3.x; torch 2.x",
        }

    @staticmethod
    def predictions(index: int) -> pd.DataFrame:
        """Test predictions of 4 objects x 30 frames; the error grows with `index`."""
        rng = np.random.default_rng(index)
        frames = []
        for obj in OBJECTS:
            y_true = np.clip(np.sin(np.linspace(0, 3, 30)) ** 2, 0, 1)
            y_pred = np.clip(y_true + rng.normal(0, 0.01 * index, 30), 0, 1)
            frames.append(
                pd.DataFrame(
                    {
                        "condition": f"{obj}_0_50",
                        "object": obj,
                        "angle": 0,
                        "lux": 350,
                        "frame": np.arange(30) * 2,
                        "y_true": y_true,
                        "y_pred": y_pred,
                        "y_true_newton": 10 * y_true,
                        "y_pred_newton": 10 * y_pred,
                    }
                )
            )
        return pd.concat(frames, ignore_index=True)


def _install(monkeypatch, fake: FakeHarness) -> FakeHarness:
    monkeypatch.setattr(harness, "resolve_config", fake.resolve_config)
    monkeypatch.setattr(harness, "run", fake.run)
    monkeypatch.setattr(identity, "find_run", fake.find_run)
    return fake


@pytest.fixture
def fake(store, monkeypatch):
    return _install(monkeypatch, FakeHarness(store))


def _logged(run_id: str) -> dict[str, float]:
    from mlflow.tracking import MlflowClient

    return MlflowClient().get_run(run_id).data.metrics


# --------------------------------------------------------------------------- regeneration


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_table1_csv_equals_the_logged_metrics(fake, store):
    md_path = regenerate("1", profile="smoke", out_dir=store / "results", progress=False)
    folder = store / "results" / "smoke"
    assert md_path == folder / "table1.md"
    frame = pd.read_csv(folder / "table1.csv", dtype={"key": str})
    assert frame["key"].tolist() == list("abcdefghi")
    assert (frame["status"] == "finished").all()
    for _, record in frame.iterrows():
        logged = _logged(record["run_ids"])
        assert record["rmse"] == logged["test_rmse"]
        assert record["mae"] == logged["test_mae"]
        assert record["mse"] == logged["test_mse"]
        assert record["r2"] == logged["test_r2"]
        assert record["infer_s"] == pytest.approx(logged["infer_ms_per_sample_b32"] / 1000)
        assert record["infer_s_b1"] == pytest.approx(logged["infer_ms_per_sample_b1"] / 1000)
    h = frame.set_index("key").loc["h"]
    assert h["r2_paper"] == 0.9833
    assert h["infer_s_paper"] == pytest.approx(6.5532e-3)
    assert h["r2_diff"] == pytest.approx(h["r2"] - 0.9833)
    assert math.isnan(frame.set_index("key").loc["e", "r2_paper"])
    # The paper has no batch-1 time: no paper value and no difference for it.
    assert "infer_s_b1_paper" not in frame.columns and "infer_s_b1_diff" not in frame.columns
    assert list(frame.columns)[-2:] == ["infer_s_b1", "error"]
    # Figures 3 and 4 of run (h) come with Table 1.
    for name in ("figure3.png", "figure4.png"):
        assert (folder / name).read_bytes()[:4] == b"\x89PNG"
    text = md_path.read_text()
    assert "NOT the paper's scale" in text
    assert "synthetic-smoke (hash data4567)" in text
    assert "seed s trains every row on split s: seed 0 split012" in text
    assert "c0ffee" in text and "cpu:x86_64" in text
    assert "- CPU kernels: aten AVX2; onednn AVX2; libraries: python 3.x; torch 2.x" in text
    for run_id in frame["run_ids"]:
        assert run_id in text
    # The paper has no batch-1 time: the column stands alone, without paper and Diff cells.
    assert "| Diff | Inference time b1 (s) |" in text.replace("\n", " ")
    assert "Inference time b1 (s) paper" not in text
    every_number = text.split("## All numbers")[1]
    h_line = next(line for line in every_number.splitlines() if line.startswith("| h |"))
    b1 = f"{h['infer_s_b1']:.4e}"
    assert h_line.endswith(f"| {b1} |") and not h_line.endswith("| — |")


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_table1_rows_are_trained_with_their_configuration(fake, store):
    regenerate("1", profile="quick", seeds=1, out_dir=store / "results", progress=False)
    trained = {(c.model, c.window, c.sets) for c in fake.trainings}
    assert ("tdl_full", 32, (("train_fraction", 0.1),)) in trained
    assert ("tdl_simplified", 16, ()) in trained
    assert ("tdl_simplified", 32, ()) in trained
    assert len(fake.trainings) == 9
    assert {c.profile for c in fake.trainings} == {"quick"}


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_a_second_regeneration_trains_nothing_and_tables_share_runs(fake, store):
    out = store / "results"
    regenerate("1", profile="smoke", out_dir=out, progress=False)
    assert len(fake.trainings) == 9
    regenerate("2", profile="smoke", out_dir=out, progress=False)
    assert [c.model for c in fake.trainings[9:]] == [
        "c3d_densenet3d",
        "t3d_efficientnet_b0",
        "t3d_resnet50",
    ]
    regenerate("5", profile="smoke", out_dir=out, progress=False)
    assert len(fake.trainings) == 12 + 4  # (1), (2), (3) and our (6) only
    regenerate("3", profile="smoke", out_dir=out, progress=False)
    regenerate("1", profile="smoke", out_dir=out, progress=False)
    assert len(fake.trainings) == 16
    t1 = pd.read_csv(out / "smoke" / "table1.csv", dtype={"key": str}).set_index("key")
    t2 = pd.read_csv(out / "smoke" / "table2.csv", dtype={"key": str}).set_index("key")
    t5 = pd.read_csv(out / "smoke" / "table5.csv", dtype={"key": str}).set_index("key")
    assert t2.loc["tdl_full", "run_ids"] == t1.loc["g", "run_ids"] == t5.loc["4", "run_ids"]
    assert t2.loc["tdl_simplified", "run_ids"] == t1.loc["h", "run_ids"] == t5.loc["5", "run_ids"]
    assert t5.loc["5", "r2"] == t1.loc["h", "r2"]


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_all_writes_every_table_and_both_figures_training_each_configuration_once(fake, store):
    folder = regenerate("all", profile="smoke", out_dir=store / "results", progress=False)
    assert folder == store / "results" / "smoke"
    names = sorted(p.name for p in folder.iterdir())
    assert names == sorted(
        [f"table{n}.{ext}" for n in "12345" for ext in ("csv", "md")]
        + ["figure3.png", "figure4.png", "figure_budget.png"]
    )
    # 9 (Table 1) + 3 (Table 2's baselines) + 0 (Table 3) + 8 (Table 4) + 4 (Table 5 (1)-(3)
    # and our (6))
    assert len(fake.trainings) == 24
    assert len(set(fake.trainings)) == 24


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_a_failing_row_renders_as_failed_and_the_others_render(store, monkeypatch):
    fake = _install(monkeypatch, FakeHarness(store, crash={"vgg19"}))
    regenerate("1", profile="smoke", out_dir=store / "results", progress=False)
    frame = pd.read_csv(store / "results" / "smoke" / "table1.csv", dtype={"key": str})
    frame = frame.set_index("key")
    assert frame.loc["a", "status"] == "failed"
    assert "RuntimeError: out of memory" in frame.loc["a", "error"]
    assert math.isnan(frame.loc["a", "rmse"])
    assert (frame.drop(index=["a"])["status"] == "finished").all()
    assert frame.drop(index=["a"])["rmse"].notna().all()
    text = (store / "results" / "smoke" / "table1.md").read_text()
    assert "failed: seed 0: RuntimeError: out of memory" in text
    assert len(fake.trainings) == 9


def test_a_row_the_configuration_refuses_stops_the_table_before_any_training(store, monkeypatch):
    fake = _install(monkeypatch, FakeHarness(store, refuse={"resnet50"}))
    with pytest.raises(ValueError, match=r"row 'b' seed 0: .*the scene pathway gets no frame"):
        regenerate("1", profile="smoke", out_dir=store / "results", progress=False)
    assert fake.trainings == []  # every row is resolved before the first one trains
    assert not (store / "results" / "smoke" / "table1.csv").exists()


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_a_run_that_is_not_finished_is_never_used(fake, store):
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    exp_id = fake.experiment("visforce-smoke")
    failed = client.create_run(exp_id, tags={"bench.error": "ValueError: nan loss"})
    client.log_metric(failed.info.run_id, "test_rmse", 0.001)
    client.set_terminated(failed.info.run_id, "FAILED")
    running = client.create_run(exp_id)
    client.log_metric(running.info.run_id, "test_rmse", 0.002)
    fake.return_instead = {"vgg19": failed.info.run_id, "resnet50": running.info.run_id}
    regenerate("1", profile="smoke", out_dir=store / "results", progress=False)
    frame = pd.read_csv(store / "results" / "smoke" / "table1.csv", dtype={"key": str})
    frame = frame.set_index("key")
    assert frame.loc["a", "status"] == "failed" and math.isnan(frame.loc["a", "rmse"])
    assert "is FAILED, not FINISHED (ValueError: nan loss)" in frame.loc["a", "error"]
    assert frame.loc["b", "status"] == "failed" and math.isnan(frame.loc["b", "rmse"])
    assert "is RUNNING, not FINISHED" in frame.loc["b", "error"]


def test_table3_reads_each_medium_and_checks_predictions(fake, store):
    regenerate("3", profile="smoke", out_dir=store / "results", progress=False)
    assert len(fake.trainings) == 1  # four rows, one run: Table 1 (h)
    frame = pd.read_csv(store / "results" / "smoke" / "table3.csv").set_index("key")
    run_id = frame.loc["sponge", "run_ids"]
    logged = _logged(run_id)
    for medium in OBJECTS:
        assert frame.loc[medium, "status"] == "finished"
        assert frame.loc[medium, "rmse"] == logged[f"test_rmse_{medium}"]
        assert frame.loc[medium, "r2"] == logged[f"test_r2_{medium}"]
    assert frame.loc["papercup", "rmse_paper"] == 0.0381
    assert list(frame.columns).count("infer_s") == 0  # Table 3 has no inference column
    # The narrow table's RMSE is the medium's (normalised), never the run's whole test fold
    # in newtons: that one number would repeat on all four rows.
    assert frame["rmse_newton"].isna().all()
    first = (store / "results" / "smoke" / "table3.md").read_text().split("## All numbers")[0]
    assert "RMSE (N)" not in first
    for medium in OBJECTS:
        cells = f"| {logged[f'test_r2_{medium}']:.3f} | {logged[f'test_rmse_{medium}']:.3f} |"
        assert cells in first, (medium, first)

    # A logged per-medium metric that disagrees with predictions.csv is not shown.
    from mlflow.tracking import MlflowClient

    MlflowClient().log_metric(run_id, "test_rmse_sponge", 0.5)
    regenerate("3", profile="smoke", out_dir=store / "results", progress=False)
    frame = pd.read_csv(store / "results" / "smoke" / "table3.csv").set_index("key")
    assert frame.loc["sponge", "status"] == "failed"
    assert "predictions.csv gives" in frame.loc["sponge", "error"]
    assert frame.loc["tube", "status"] == "finished"


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_seeds_give_mean_and_std(fake, store):
    regenerate("5", profile="smoke", seeds=2, out_dir=store / "results", progress=False)
    assert sorted({c.seed for c in fake.trainings}) == [0, 1]
    folder = store / "results" / "smoke"
    frame = pd.read_csv(folder / "table5_seeds2.csv", dtype={"key": str}).set_index("key")
    run_ids = frame.loc["2", "run_ids"].split(";")
    assert len(run_ids) == 2
    r2 = [_logged(r)["test_r2"] for r in run_ids]
    assert frame.loc["2", "r2"] == pytest.approx((r2[0] + r2[1]) / 2)
    assert frame.loc["2", "r2_std"] == pytest.approx(abs(r2[0] - r2[1]) / math.sqrt(2))
    assert frame.loc["2", "r2_paper"] == 0.8224
    assert "±" in (folder / "table5_seeds2.md").read_text()


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_table4_trains_its_rows_with_scaled_batch_sizes(fake, store):
    regenerate("1", profile="quick", seeds=1, out_dir=store / "results", progress=False)
    before = len(fake.trainings)
    regenerate("4", profile="quick", seeds=1, out_dir=store / "results", progress=False)
    table4 = fake.trainings[before:]
    assert len(table4) == 8  # the baseline row is Table 1 (h)
    assert ("tdl_simplified", (("alpha", 8), ("batch_size", 16))) in {
        (c.model, c.sets) for c in table4
    }
    # One seed where the quick profile reports three: the file name says so.
    text = (store / "results" / "quick" / "table4_seeds1.md").read_text()
    assert "IS the Table 1 (h) run" in text


def test_split_suffix_and_cli(fake, store, capsys):
    from bench.cli import main

    # --jobs 1: trained in this process, where the fake runs live.
    code = main(["table", "5", "--profile", "smoke", "--split", "grouped", "--out", "out",
                 "--jobs", "1"])  # fmt: skip
    assert code == 0
    assert {c.split for c in fake.trainings} == {"grouped"}
    # A table continues a run that a stop cut off (KILLED, its checkpoint kept).
    assert fake.resume_killed and all(fake.resume_killed)
    printed = capsys.readouterr().out
    assert "out/smoke/table5_grouped.md" in printed
    assert "| 5 | (5) = (4) + lightweight design" in printed
    assert (store / "out" / "smoke" / "table5_grouped.csv").exists()


def test_cli_exit_code_reports_failed_rows(store, monkeypatch, capsys):
    from bench.cli import main

    _install(monkeypatch, FakeHarness(store, crash={"tdl_full"}))
    assert main(["table", "5", "--profile", "smoke", "--out", "out", "--jobs", "1"]) == 1
    assert "without a FINISHED run" in capsys.readouterr().out


def test_unknown_table_and_profile_fail_before_training(fake, store):
    with pytest.raises(ValueError, match="expected one of"):
        regenerate("6", profile="smoke", out_dir=store)
    with pytest.raises(ValueError, match="unknown profile"):
        regenerate("1", profile="huge", out_dir=store)
    assert fake.trainings == []


def test_tables_module_reads_paper_dir():
    assert tables.PAPER_DIR == Path(__file__).resolve().parent.parent / "results" / "paper"
    paper = load_paper_table("1")
    # results/paper/table1.csv as printed: (h) RMSE 0.0313 and R2 0.9833, (a) 2.0052e-3 s per
    # clip, and (e) without R2 (the paper quotes it from [19]: "—").
    assert list(paper.index) == list("abcdefghi")
    assert paper.loc["h", "RMSE"] == 0.0313 and paper.loc["h", "R2"] == 0.9833
    assert paper.loc["a", "Inference time (s)"] == pytest.approx(2.0052e-3)
    assert math.isnan(paper.loc["e", "R2"]) and paper.loc["e", "MSE"] == 0.0091
    assert paper.loc["i", "Method"].startswith("Simplified version of our method")


def test_every_row_has_paper_values_and_every_paper_row_a_row():
    for number, table in TABLES.items():
        if table.in_paper:
            assert set(load_paper_table(number).index) == {row.key for row in table.rows}
    assert not TABLES["holdout"].in_paper  # ours: no paper file to read


def test_holdout_table_declares_every_object_and_light_for_three_models():
    rows = TABLES["holdout"].rows
    assert len(rows) == 3 * (4 + 3)
    splits = {row.split for row in rows if row.model == "tdl_simplified"}
    assert splits == {
        f"condition:object={o}" for o in ("papercup", "sponge", "stapler", "tube")
    } | {f"condition:lux={lux}" for lux in (350, 550, 750)}


# --------------------------------------------------------------------------- end to end


@pytest.fixture
def counted_harness(store, monkeypatch):
    """The real harness on the smoke profile, counting the runs it actually trains."""
    trained: list[str] = []
    real_run = harness.run

    def counting_run(config, **kwargs):
        outcome = real_run(config, **kwargs)
        if not outcome.reused:
            trained.append(outcome.run_id)
        return outcome

    monkeypatch.setattr(harness, "run", counting_run)
    return trained


@pytest.mark.slow
def test_end_to_end_smoke_tables_reuse_runs_and_skip_failed_ones(
    counted_harness, store, monkeypatch
):
    """Two smoke trainings in all: Table 1 (h), and (h) again once its run is FAILED."""
    from mlflow.tracking import MlflowClient

    trained = counted_harness
    out = store / "results"

    def cut(number, *keys):  # a table cut to a few rows, to keep this to a few smoke runs
        table = TABLES[number]
        rows = tuple(table.row(k) for k in keys)
        monkeypatch.setitem(TABLES, number, dataclasses.replace(table, rows=rows))

    cut("1", "h")
    cut("2", "tdl_simplified")
    cut("5", "5")
    regenerate("1", profile="smoke", out_dir=out, progress=False)
    assert len(trained) == 1
    assert (out / "smoke" / "figure3.png").exists() and (out / "smoke" / "figure4.png").exists()
    for number in ("2", "3", "5", "1"):  # Tables 2, 3, 5 reuse (h); a second Table 1 too
        regenerate(number, profile="smoke", out_dir=out, progress=False)
    assert len(trained) == 1

    def table(number):
        frame = pd.read_csv(out / "smoke" / f"table{number}.csv", dtype={"key": str})
        return frame.set_index("key")

    h = table("1").loc["h"]
    assert h["run_ids"] == trained[0]
    assert table("2").loc["tdl_simplified", "run_ids"] == trained[0]
    assert table("5").loc["5", "run_ids"] == trained[0]
    client = MlflowClient()
    logged = client.get_run(trained[0]).data.metrics
    assert h["status"] == "finished"
    assert (h["rmse"], h["mae"], h["mse"], h["r2"]) == (
        logged["test_rmse"],
        logged["test_mae"],
        logged["test_mse"],
        logged["test_r2"],
    )
    assert h["infer_s"] == pytest.approx(logged["infer_ms_per_sample_b32"] / 1e3)
    assert h["r2_paper"] == 0.9833
    table3 = table("3")
    assert (table3["status"] == "finished").all()  # logged per-object metrics = predictions.csv
    assert table3.loc["tube", "r2"] == logged["test_r2_tube"]

    # A run that is no longer FINISHED is never used: Table 3 trains (h) again.
    client.set_terminated(trained[0], "FAILED")
    regenerate("3", profile="smoke", out_dir=out, progress=False)
    assert len(trained) == 2
    assert set(table("3")["run_ids"]) == {trained[1]}


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_smoke_table_over_two_seeds_shows_mean_std_training_and_order(fake, store):
    md_path = regenerate("5", profile="smoke", seeds=2, out_dir=store / "results", progress=False)
    frame = pd.read_csv(md_path.with_suffix(".csv"), dtype={"key": str}).set_index("key")
    text = md_path.read_text()
    # Mean and sample std over the two seeds, from the runs' own metrics.
    r2 = {}
    for key in frame.index:
        ids = frame.loc[key, "run_ids"].split(";")
        r2[key] = [MlflowClient().get_run(i).data.metrics["test_r2"] for i in ids]
        assert frame.loc[key, "r2"] == pytest.approx(np.mean(r2[key]))
        assert frame.loc[key, "r2_std"] == pytest.approx(np.std(r2[key], ddof=1))
    assert " ± " in text
    # How training ended, per row: seed 0 by the budget, seed 1 by the rule (the fake's).
    assert frame.loc["1", "training"] == "epochs 3, 3 of 5; budget 1/2, rule 1/2"
    assert "## Does the order hold seed by seed?" in text
    ranked = sorted(r2, key=lambda k: np.mean(r2[k]), reverse=True)
    upper, lower = ranked[0], ranked[1]
    holds = sum(a > b for a, b in zip(r2[upper], r2[lower]))
    assert f"- ({upper}) above ({lower}): {holds} of 2 seeds" in text


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_holdout_and_grouped_tables_on_smoke(fake, store):
    out = store / "results"
    # The random-split Table 1 first, then the grouped one reads it for the inflation.
    regenerate("1", profile="smoke", out_dir=out, progress=False)
    md = regenerate("1", profile="smoke", split="grouped", out_dir=out, progress=False)
    grouped = pd.read_csv(md.with_suffix(".csv"), dtype={"key": str}).set_index("key")
    random = pd.read_csv(out / "smoke" / "table1.csv", dtype={"key": str}).set_index("key")
    for key in grouped.index:
        assert grouped.loc[key, "r2_random"] == pytest.approx(random.loc[key, "r2"])
        assert grouped.loc[key, "inflation"] == pytest.approx(
            random.loc[key, "r2"] - grouped.loc[key, "r2"]
        )
    assert "Inflation (R2 random - R2 here)" in md.read_text()
    before = len(fake.trainings)
    held = regenerate("holdout", profile="smoke", out_dir=out, progress=False)
    assert len(fake.trainings) == before + 21
    assert {c.split for c in fake.trainings[before:]} >= {"condition:object=sponge"}
    text = held.read_text()
    assert "A table of ours" in text and "| tdl_simplified-objectsponge |" in text
    # Every row holds out its own condition: the header says so, not the default split.
    assert (
        "- Split: per row (each row's `split=`, in its configuration) (protocol tag mixed" in text
    )
    assert "- Split: grouped (protocol tag grouped" in md.read_text()


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_the_first_table_is_the_answer_at_a_glance(fake, store):
    """Table 1 over two seeds: the narrow table per row (R2 and RMSE in newtons, mean ± std,
    the paper's R2, epochs and how each seed stopped, ms per sample), the sentence naming the
    rows the seeds cannot separate, then every number; the CSV keeps the unrounded values."""
    md_path = regenerate("1", profile="smoke", seeds=2, out_dir=store / "results", progress=False)
    frame = pd.read_csv(md_path.with_suffix(".csv"), dtype={"key": str}).set_index("key")
    text = md_path.read_text()
    first, rest = text.split("## All numbers")
    client = MlflowClient()
    r2 = {}
    for key in frame.index:
        runs = [client.get_run(i).data.metrics for i in frame.loc[key, "run_ids"].split(";")]
        r2[key] = [m["test_r2"] for m in runs]
        newton = [m["test_rmse_newton"] for m in runs]
        # The fake's forces in newtons are 10 x the normalised ones.
        assert newton == pytest.approx([10 * m["test_rmse"] for m in runs])
        assert frame.loc[key, "rmse_newton"] == pytest.approx(np.mean(newton))
        assert frame.loc[key, "rmse_newton_std"] == pytest.approx(np.std(newton, ddof=1))
        assert frame.loc[key, "epochs_per_seed"] == "3;3"
        assert frame.loc[key, "stopped_by_per_seed"] == "budget;rule"
        paper = "—" if key == "e" else f"{frame.loc[key, 'r2_paper']:.3f}"
        row = (f"| {key} | {frame.loc[key, 'label']} | {np.mean(r2[key]):.3f} ± "
               f"{np.std(r2[key], ddof=1):.3f} | {np.mean(newton):.3f} ± "
               f"{np.std(newton, ddof=1):.3f} | {paper} | 3 budget, 3 rule | "
               f"{np.mean([m['infer_ms_per_sample_b32'] for m in runs]):.2f} |")  # fmt: skip
        assert row in first.splitlines(), row
    # Only the narrow table before "All numbers": its head, rule and one line per row.
    assert sum(line.startswith("|") for line in first.splitlines()) == 2 + len(frame)
    assert "| 0.983 |" in first  # (h): the paper's 0.9833
    # Neighbours in mean R2 order whose order does not hold in both seeds.
    ranked = sorted(r2, key=lambda k: np.mean(r2[k]), reverse=True)
    close = [f"({u}) from ({d}) ({sum(a > b for a, b in zip(r2[u], r2[d]))} of 2)"
             for u, d in zip(ranked, ranked[1:])
             if sum(a > b for a, b in zip(r2[u], r2[d])) < 2]  # fmt: skip
    if close:
        assert "The seeds cannot separate " + close[0] in first
        assert all(c in first for c in close)
        assert "fewer than 2 of 2 seeds." in first
    else:
        assert "keeps its order in all 2 seeds." in first
    # Every run was started by this regeneration.
    assert f"which trained {2 * len(frame)} of the table's {2 * len(frame)} runs" in first
    assert "| Row | Method | Status | Training | RMSE | RMSE paper |" in rest
    # A second rendering trains nothing and says so.
    regenerate("1", profile="smoke", seeds=2, out_dir=store / "results", progress=False)
    again = md_path.read_text()
    assert f"which trained 0 of the table's {2 * len(frame)} runs" in again
    assert "FINISHED, trained now" not in again
