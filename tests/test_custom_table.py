"""A table of your own in TOML, with a model of your own from a file, through the real
harness on the smoke profile; and the refusals of a bad table file."""

from __future__ import annotations

import textwrap

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench import registry
from bench.cli import main
from bench.tables.custom import load_rows_table

MODEL = textwrap.dedent(
    '''
    import torch
    import torch.nn as nn

    from bench.contract import check_model_arguments
    from bench.registry import register_model


    @register_model(family="toy")
    def toml_toy(*, window=32, image_size=112, width=1.0, dropout=0.0, hidden=8):
        """Toy: a linear head on the last frame's channel means."""
        check_model_arguments("toml_toy", window=window, image_size=image_size, width=width,
                              dropout=dropout)
        head = nn.Sequential(nn.Linear(3, max(1, round(hidden * width))), nn.ReLU(),
                             nn.Linear(max(1, round(hidden * width)), 1))

        class Toy(nn.Module):
            def __init__(self):
                super().__init__()
                self.head = head

            def forward(self, clip):
                return torch.sigmoid(self.head(clip[:, :, -1].mean(dim=(2, 3)))).squeeze(1)

        return Toy()
    '''
)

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
def workspace(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.delenv("VISFORCE_MODEL_FILES", raising=False)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "toy_for_toml.py").write_text(MODEL)
    (tmp_path / "toys.toml").write_text(TABLE)
    yield tmp_path
    registry._REGISTRY.pop("toml_toy", None)
    import sys

    sys.modules.pop("toy_for_toml", None)
    registry.reload_plugins()


@pytest.mark.slow
def test_a_toml_table_of_a_model_file_renders_from_runs(workspace, monkeypatch):
    monkeypatch.setenv("VISFORCE_MODEL_FILES", "")
    argv = ["--model-file", str(workspace / "toy_for_toml.py"), "table", "--rows",
            str(workspace / "toys.toml"), "--profile", "smoke", "--out", "out"]  # fmt: skip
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
