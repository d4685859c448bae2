"""Models from outside the repository: a plug-in package (an entry point of the group
`visforce_bench.models`) and a single file (`--model-file`, `VISFORCE_MODEL_FILES`) register
their models and then work with `bench list`, `bench run`, `bench perf models` like built-in
ones, under the same argument checks; a broken plug-in never breaks the built-in models."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from bench import registry
from bench.cli import main, split_model_files
from bench.lifecycle.fingerprint import code_files

TINY = ["--window", "16", "--image-size", "32", "--width", "0.125"]
SMOKE = ["--profile", "smoke"]


def install_plugin(toy_model, site: Path, entry_points: str, monkeypatch) -> None:
    """A package `mypkg` (registering `plugin_mean`) with a dist-info that declares
    `entry_points`, on sys.path without pip; the registry reads entry points again."""
    (site / "mypkg").mkdir(parents=True)
    (site / "mypkg" / "__init__.py").write_text(toy_model.source("plugin_mean", "plugin"))
    info = site / "mypkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mypkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{registry.ENTRY_POINT_GROUP}]\n{entry_points}\n")
    monkeypatch.syspath_prepend(str(site))
    registry.reload_plugins()


@pytest.fixture
def model_file(store, toy_model):
    """`file_mean_model.py` (registering `file_mean` once loaded) outside the project and the
    cwd."""
    return toy_model.write("file_mean", family="filetoy", module="file_mean_model",
                           folder=store / "elsewhere", register=False)  # fmt: skip


def listed(capsys, *argv: str) -> dict[str, dict]:
    assert main([*argv, "list", "--json", *TINY]) == 0
    return {row["name"]: row for row in json.loads(capsys.readouterr().out)}


# --- entry points -------------------------------------------------------------------------


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_an_entry_point_plugin_is_listed_with_its_family(store, toy_model, monkeypatch, capsys):
    install_plugin(toy_model, store / "site", "mine = mypkg", monkeypatch)
    rows = listed(capsys)
    assert rows["plugin_mean"]["family"] == "plugin"
    assert rows["plugin_mean"]["params"] == 3 * 1 + 1 + 1 * 1 + 1  # hidden 8 * width 0.125
    assert list(rows)[-1] == "plugin_mean", "plug-ins come after the built-in models"
    assert registry.model_source("plugin_mean") == "entry point mine = mypkg"
    assert registry.model_source("tdl_full") == "built-in"
    assert "mypkg/__init__.py" in code_files("plugin_mean")
    with pytest.raises(KeyError, match=r"tdl_full.*\(built-in\); plugin_mean \[entry point"):
        registry.get_entry("plugin_large")


@pytest.mark.slow
def test_an_entry_point_plugin_trains_through_bench_run(store, toy_model, monkeypatch, capsys):
    install_plugin(toy_model, store / "site", "mine = mypkg", monkeypatch)
    assert main(["run", "--model", "plugin_mean", *SMOKE]) == 0
    out = capsys.readouterr().out
    assert "FINISHED" in out and "(reused)" not in out
    run_id = out.split("run ")[-1].split()[0]
    run = MlflowClient().get_run(run_id)
    assert run.data.tags["bench.model"] == "plugin_mean"
    assert 0 <= run.data.metrics["test_mse"] < 1


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_a_broken_entry_point_warns_once_and_built_in_models_still_work(
    store, toy_model, monkeypatch, capsys
):
    entry_points = "broken = nosuchpkg_visforce\nmine = mypkg"
    install_plugin(toy_model, store / "site", entry_points, monkeypatch)
    with pytest.warns(registry.PluginWarning) as caught:
        names = registry.list_models()
    (warning,) = caught
    assert "entry point broken = nosuchpkg_visforce" in str(warning.message)
    assert "ModuleNotFoundError" in str(warning.message)
    assert {"tdl_full", "plugin_mean"} <= set(names)  # the good plug-in loads all the same
    with warnings.catch_warnings():
        warnings.simplefilter("error", registry.PluginWarning)  # no second warning
        assert "tdl_simplified" in listed(capsys)
        with pytest.raises(KeyError, match=r"failed to load: entry point broken = nosuchpkg"):
            registry.get_entry("broken_model")
    assert main(["run", "--model", "broken_model", *SMOKE]) == 2
    assert "No module named 'nosuchpkg_visforce'" in capsys.readouterr().err


# --- model files --------------------------------------------------------------------------


def test_model_file_options_are_taken_out_of_the_arguments():
    argv = ["--model-file", "a.py", "run", "--model-file=b.py", "--model", "m", "--", "x"]
    assert split_model_files(argv) == (["a.py", "b.py"], ["run", "--model", "m", "--", "x"])
    assert split_model_files(["run", "--", "--model-file", "c.py"])[0] == []
    for bad in (["run", "--model-file"], ["--model-file=", "list"]):
        with pytest.raises(ValueError, match="--model-file needs a path"):
            split_model_files(bad)


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_a_model_file_is_listed_and_exported_to_subprocesses(model_file, capsys):
    rows = listed(capsys, "--model-file", str(model_file))
    assert rows["file_mean"]["family"] == "filetoy"
    assert list(rows)[-1] == "file_mean", "a model file comes after the built-in models"
    assert registry.model_source("file_mean") == f"file {model_file}"
    assert os.environ[registry.MODEL_FILES_ENV] == str(model_file)
    # Loading the same file again (the option after the subcommand this time) is a no-op.
    assert main(["list", "--model-file", str(model_file), "--json", *TINY]) == 0
    assert "file_mean" in capsys.readouterr().out
    # The run cache's fingerprint covers the file; its dataclasses pickle by reference.
    assert "file_mean_model.py" in code_files("file_mean")
    module = sys.modules["file_mean_model"]
    assert pickle.loads(pickle.dumps(module.ToySettings(3))) == module.ToySettings(3)


@pytest.mark.slow
def test_a_model_file_trains_is_reused_timed_and_checked(model_file, capsys):
    first = ["--model-file", str(model_file), "run", "--model", "file_mean", *SMOKE]
    assert main(first) == 0
    out = capsys.readouterr().out
    assert "FINISHED" in out and "(reused)" not in out
    assert main(["run", "--model-file", str(model_file), "--model", "file_mean", *SMOKE]) == 0
    assert "(reused)" in capsys.readouterr().out
    perf = ["perf", "models", "--models", "file_mean", "--batch-sizes", "1", "--repeats", "1"]
    assert main(["--model-file", str(model_file), *perf, "--warmup", "0"]) == 0
    assert "file_mean" in capsys.readouterr().out
    # Bad arguments are refused before anything is trained: the configuration's check of
    # width, and the contract helpers the model calls for its own argument.
    for sets, message in (("width=0", "width must be"), ("hidden=0", "file_mean: hidden")):
        argv = ["run", "--model-file", str(model_file), "--model", "file_mean", *SMOKE]
        assert main([*argv, "--set", sets]) == 2
        assert message in capsys.readouterr().err


def test_a_model_file_that_cannot_be_loaded_exits_2_naming_it(
    store, toy_model, monkeypatch, capsys
):
    bad = store / "bad_model.py"
    bad.write_text(toy_model.source("bad_mean", "bad") + "raise RuntimeError('boom')\n")
    shadowing = store / "json.py"
    shadowing.write_text("")
    cases = [
        (["--model-file", str(store / "missing.py"), "list"], "missing.py: no such file"),
        (["list", "--model-file", str(bad)], f"model file {bad}: RuntimeError: boom"),
        # Again: what it registered before failing was taken back, so no "registered twice".
        (["--model-file", str(bad), "list"], f"model file {bad}: RuntimeError: boom"),
        (["list", f"--model-file={shadowing}"], "module name 'json' is already taken"),
        (["list", "--model-file"], "--model-file needs a path"),
    ]
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    assert "bad_model" not in sys.modules and "bad_mean" not in registry.list_models()
    monkeypatch.setenv(registry.MODEL_FILES_ENV, str(store / "gone.py"))
    assert main(["list"]) == 2
    assert "gone.py: no such file (named in $VISFORCE_MODEL_FILES)" in capsys.readouterr().err


@pytest.mark.slow
def test_visforce_model_files_reaches_a_subprocess(model_file, store):
    env = {**os.environ, registry.MODEL_FILES_ENV: str(model_file)}
    command = [sys.executable, "-m", "bench", "run", "--model", "file_mean", *SMOKE]
    done = subprocess.run(command, env=env, cwd=store, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "FINISHED" in done.stdout
