"""Adding a model is one file and a decorator: a model from a temporary module runs through
the smoke harness like a built-in one, and its file is in the run's code fingerprint."""

from __future__ import annotations

import importlib

import pytest
from mlflow.tracking import MlflowClient

from bench import registry
from bench.lifecycle import harness
from bench.lifecycle.fingerprint import code_files, code_version

pytestmark = pytest.mark.slow


@pytest.fixture
def toy_module(store, toy_model, monkeypatch):
    """`toy_force_model.py` (registering `toy_last_frame`), imported from sys.path as any
    module of one's own would be."""
    path = toy_model.write("toy_last_frame", module="toy_force_model", register=False)
    monkeypatch.syspath_prepend(str(path.parent))
    importlib.import_module("toy_force_model")
    return path


def test_a_model_from_a_temporary_module_runs_through_the_harness(toy_module):
    assert "toy_last_frame" in registry.list_models()
    assert registry.model_source("toy_last_frame") == "module toy_force_model"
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
    # A comment in the model's file keeps the fingerprint; a changed statement changes it,
    # so the run is not reused.
    source = toy_module.read_text()
    toy_module.write_text(source + "\n# tuned\n")
    assert code_version("toy_last_frame") == before
    toy_module.write_text(source.replace("hidden=8", "hidden=12"))
    assert code_version("toy_last_frame") != before
    with pytest.raises(ValueError, match="hidden"):
        harness.resolve_config("toy_last_frame", profile="smoke", sets={"hiden": 4})
