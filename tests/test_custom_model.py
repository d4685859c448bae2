"""Adding a model is one file and a decorator: a model from a temporary module runs through
the smoke harness like a built-in one, and its file is in the run's code fingerprint."""

from __future__ import annotations

import importlib
import sys
import textwrap

import pytest
from mlflow.tracking import MlflowClient

from bench import harness, registry
from bench.fingerprint import code_files, code_version

pytestmark = pytest.mark.slow

TOY = textwrap.dedent(
    '''
    """A toy force model: mean-pooled last frame, one linear layer, sigmoid."""
    import torch
    import torch.nn as nn

    from bench.contract import check_model_arguments
    from bench.registry import register_model


    class LastFrameMean(nn.Module):
        def __init__(self, hidden):
            super().__init__()
            self.proj = nn.Linear(3, hidden)
            self.out = nn.Linear(hidden, 1)

        def forward(self, clip):
            pooled = clip[:, :, -1].mean(dim=(2, 3))
            return torch.sigmoid(self.out(torch.relu(self.proj(pooled)))).squeeze(1)


    @register_model(family="toy")
    def toy_last_frame(*, window=32, image_size=112, width=1.0, dropout=0.0, hidden=8):
        """Toy: linear layers on the last frame's channel means."""
        check_model_arguments("toy_last_frame", window=window, image_size=image_size,
                              width=width, dropout=dropout)
        return LastFrameMean(max(1, round(hidden * width)))
    '''
)


@pytest.fixture
def toy_module(tmp_path, monkeypatch):
    root = tmp_path / "mine"
    root.mkdir()
    (root / "toy_force_model.py").write_text(TOY)
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.chdir(tmp_path)
    importlib.import_module("toy_force_model")
    yield root / "toy_force_model.py"
    registry._REGISTRY.pop("toy_last_frame", None)
    sys.modules.pop("toy_force_model", None)


def test_a_model_from_a_temporary_module_runs_through_the_harness(toy_module):
    assert "toy_last_frame" in registry.list_models()
    assert "toy_force_model.py" in code_files("toy_last_frame")
    before = code_version("toy_last_frame")
    config = harness.resolve_config("toy_last_frame", profile="smoke", sets={"hidden": 16})
    assert config.model_args == {"hidden": 16}
    outcome = harness.run(config, progress=False)
    run = MlflowClient().get_run(outcome.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["bench.model"] == "toy_last_frame"
    assert 0 <= run.data.metrics["test_mse"] < 1
    # smoke width 0.125: hidden 16 -> 2 units; Linear(3, 2) + Linear(2, 1), by hand
    assert run.data.metrics["params"] == 3 * 2 + 2 + 2 * 1 + 1
    # Editing the model's own file changes the fingerprint, so the run is not reused.
    toy_module.write_text(TOY + "\n# tuned\n")
    assert code_version("toy_last_frame") != before
    with pytest.raises(ValueError, match="hidden"):
        harness.resolve_config("toy_last_frame", profile="smoke", sets={"hiden": 4})
