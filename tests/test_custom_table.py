"""A table of your own in TOML, with a model of your own from a file, through the real
harness on the smoke profile; and the refusals of a bad table file."""

from __future__ import annotations

import textwrap

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.tables.custom import load_rows_table

TABLE = textwrap.dedent(
    """
    caption = "Two sizes of a toy"
    rows = [
      { key = "small", label = "Toy, hidden 8", model = "toml_toy" },
      { key = "large", label = "Toy, hidden 64", model = "toml_toy", settings = { hidden = 64 } },
      { key = "w16", label = "Toy, window 16", model = "toml_toy", window = 16 },
    ]
    """
)


@pytest.fixture
def workspace(store, toy_model):
    """`toy_for_toml.py` (the model `toml_toy`, loaded by --model-file) and `toys.toml`."""
    toy_model.write("toml_toy", module="toy_for_toml", folder=store, register=False)
    (store / "toys.toml").write_text(TABLE)
    return store


@pytest.mark.slow
def test_a_toml_table_of_a_model_file_renders_from_runs(workspace):
    # --jobs 1: trained in this process (local jobs are test_parallel_tables').
    argv = ["--model-file", str(workspace / "toy_for_toml.py"), "table", "--rows",
            str(workspace / "toys.toml"), "--profile", "smoke", "--out", "out",
            "--jobs", "1"]  # fmt: skip
    assert main(argv) == 0
    frame = pd.read_csv(workspace / "out" / "smoke" / "toys.csv").set_index("key")
    assert list(frame.index) == ["small", "large", "w16"]
    for key in frame.index:
        run = MlflowClient().get_run(frame.loc[key, "run_ids"])
        assert run.data.tags["bench.model"] == "toml_toy"
        assert frame.loc[key, "r2"] == pytest.approx(run.data.metrics["test_r2"])
    large = MlflowClient().get_run(frame.loc["large", "run_ids"])
    assert large.data.params["model_args.hidden"] == "64"
    assert MlflowClient().get_run(frame.loc["w16", "run_ids"]).data.params["window"] == "16"
    assert "Two sizes of a toy" in (workspace / "out" / "smoke" / "toys.md").read_text()


def test_bad_table_files_are_refused_by_name(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('rows = [ { key = "a", model = "vgg19", colour = "red" } ]')
    with pytest.raises(ValueError, match=r"bad.toml: rows\[0\]: unknown keys \['colour'\]"):
        load_rows_table(bad)
    bad.write_text('rows = [ { key = "a", model = "vgg19" }, { key = "a", model = "vgg19" } ]')
    with pytest.raises(ValueError, match=r"repeated: \['a'\]"):
        load_rows_table(bad)
    bad.write_text("rows = [ oops")
    assert main(["table", "--rows", str(bad), "--profile", "smoke"]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main(["table", "--rows", str(tmp_path / "none.toml"), "--profile", "smoke"]) == 2
    assert "does not exist" in capsys.readouterr().err
