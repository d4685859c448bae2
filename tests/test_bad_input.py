"""Bad inputs to `bench table`, `bench run` and `bench list` are refused before anything
trains: one line naming the argument, exit status 2 (`bench list`: the other models listed,
a warning, exit 1), no run in the store and no file written."""

from __future__ import annotations

import dataclasses
import re
import sys
import textwrap

import pytest
import torch
from mlflow.tracking import MlflowClient

from bench import registry
from bench.cli import main
from bench.lifecycle import harness
from bench.tables import regeneration as table_cli
from bench.tables.declarations import TABLES, Row

MODELS = textwrap.dedent(
    '''
    import torch
    import torch.nn as nn

    from bench.contract import check_model_arguments
    from bench.registry import register_model


    class Probe(nn.Module):
        """A linear map of the last frame's channel means, then `finish`."""

        def __init__(self, outputs, finish):
            super().__init__()
            self.linear = nn.Linear(3, outputs)
            self.finish = finish

        def forward(self, clip):
            return self.finish(self.linear(clip[:, :, -1].mean(dim=(2, 3))))


    @register_model(family="bad")
    def two_outputs(*, window=32, image_size=112, width=1.0, dropout=0.0):
        check_model_arguments("two_outputs", window=window, image_size=image_size,
                              width=width, dropout=dropout)
        return Probe(2, torch.sigmoid)


    @register_model(family="bad")
    def about_fifty(*, window=32, image_size=112, width=1.0, dropout=0.0):
        check_model_arguments("about_fifty", window=window, image_size=image_size,
                              width=width, dropout=dropout)
        return Probe(1, lambda x: 50.0 + 0.0 * x.squeeze(1))


    @register_model(family="bad")
    def lacking(*, window=32):
        return Probe(1, lambda x: torch.sigmoid(x).squeeze(1))
    '''
)
MODEL_NAMES = ("two_outputs", "about_fifty", "lacking")
TINY = ["--window", "16", "--image-size", "32", "--width", "0.25"]


@pytest.fixture
def bad_store(tmp_path, monkeypatch):
    """A tracking store of its own, the working directory in tmp."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/bad.db")
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def model_file(bad_store, monkeypatch):
    path = bad_store / "bad_input_models.py"
    path.write_text(MODELS)
    monkeypatch.setenv("VISFORCE_MODEL_FILES", "")  # restored: the command adds the file
    yield path
    for name in MODEL_NAMES:
        registry._REGISTRY.pop(name, None)
        registry._SOURCES.pop(name, None)
    sys.modules.pop("bad_input_models", None)
    registry.reload_plugins()


@pytest.fixture
def trainings(monkeypatch):
    """Every configuration handed to the harness to train, and every parallel submission."""
    calls: list = []
    monkeypatch.setattr(harness, "run", lambda config, **_: calls.append(config))
    monkeypatch.setattr(table_cli, "train_missing", lambda *args, **_: calls.append(args))
    return calls


def _runs() -> list:
    client = MlflowClient()
    ids = [e.experiment_id for e in client.search_experiments()]
    return client.search_runs(ids) if ids else []


#: What a command may print besides its message: the synthetic data's progress bar (made
#: on first use) and MLflow's log lines when it creates a new store.
_PROGRESS = re.compile(r"^synth \w+: |^\d{4}/\d\d/\d\d [\d:]+ INFO mlflow")


def _one_line(text: str) -> str:
    assert "Traceback" not in text
    lines = [line for line in text.strip().splitlines() if not _PROGRESS.match(line)]
    assert len(lines) == 1, text
    return lines[0]


# --------------------------------------------------------------------------- bench table


BAD_ROWS = {
    "model": ('{ key = "late", model = "no_such_model" }', "unknown model 'no_such_model'"),
    "setting": (
        '{ key = "late", model = "tdl_simplified", settings = { no_such_setting = 3 } }',
        "unknown --set key 'no_such_setting'",
    ),
    "epochs": (
        '{ key = "late", model = "tdl_simplified", settings = { epochs = -1 } }',
        "epochs must be an integer >= 1, got -1",
    ),
}


@pytest.mark.parametrize("jobs", ["1", "2"], ids=["serial", "parallel"])
@pytest.mark.parametrize("bad", list(BAD_ROWS))
@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_a_bad_second_toml_row_stops_the_table_before_the_first_trains(
    bad_store, trainings, capsys, bad, jobs
):
    row, message = BAD_ROWS[bad]
    (bad_store / "toys.toml").write_text(
        f'rows = [\n  {{ key = "first", model = "tdl_simplified" }},\n  {row},\n]\n'
    )
    code = main(["table", "--rows", "toys.toml", "--profile", "smoke", "--out", "out",
                 "--jobs", jobs])  # fmt: skip
    assert code == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("bench table: error: Table rows:toys row 'late' seed 0: ")
    assert message in line and line.endswith("(nothing was trained)")
    assert trainings == []  # neither the first row nor a job
    assert not (bad_store / "out").exists()
    assert _runs() == []


def test_a_bad_last_row_of_a_declared_table_stops_it_before_training(
    bad_store, trainings, capsys, monkeypatch
):
    """Table 5 with a last row whose window leaves TDL's scene pathway (alpha 16) no frame."""
    good = TABLES["5"].rows
    late = Row(key="late", label="late", model="tdl_simplified", window=7)
    monkeypatch.setitem(TABLES, "5", dataclasses.replace(TABLES["5"], rows=(*good, late)))
    assert main(["table", "5", "--profile", "smoke", "--seeds", "2", "--out", "out",
                 "--jobs", "1"]) == 2  # fmt: skip
    assert _one_line(capsys.readouterr().err) == (
        "bench table: error: Table 5 row 'late' seed 0: tdl_simplified: the scene pathway "
        "gets no frame: alpha = 16 > window = 7 (nothing was trained)"
    )
    assert trainings == [] and not (bad_store / "out").exists()


@pytest.mark.slow  # 11.5 s in the fast tier (.ci/run at 8f58495): over 5 s
def test_the_check_resolves_each_row_and_seed_once_and_the_rows_reuse_it(bad_store, monkeypatch):
    """Table 5 on smoke: 6 rows of 6 configurations x 2 seeds = 12 resolutions by the
    check, and none again when the rows are trained (12 attempts)."""
    from bench.tables.runbook import RunBook, check_rows, collect

    resolved, trained = [], []
    real = harness.resolve_config

    def counting(*args, **kwargs):
        resolved.append(kwargs["seed"])
        return real(*args, **kwargs)

    monkeypatch.setattr(harness, "resolve_config", counting)
    monkeypatch.setattr(harness, "run", lambda config, **_: trained.append(config) or 1 / 0)
    book = RunBook(profile="smoke", data=None, split="random", experiment=None, progress=False)
    check_rows(book, [TABLES["5"]], 2)
    assert sorted(resolved) == [0] * 6 + [1] * 6
    collect(book, TABLES["5"], 2)
    assert len(resolved) == 12 and len(trained) == 12  # one attempt per row x seed


# --------------------------------------------------------------------------- bench run


@pytest.mark.parametrize(
    ("model", "returned"),
    [("two_outputs", "got shape (2, 2)"), ("about_fifty", "got values 50 .. 50")],
)
def test_a_model_that_breaks_the_output_contract_is_refused_before_a_run(
    model_file, capsys, model, returned
):
    code = main(["--model-file", str(model_file), "run", "--model", model, "--profile", "smoke"])
    assert code == 2
    line = _one_line(capsys.readouterr().err)
    # smoke: window 32, 32x32 frames
    assert line == (
        f"error: model {model}: expected an output of shape (2,) in (0, 1) (a sigmoid) on "
        f"clips of shape (2, 3, 32, 32, 32), {returned}"
    )
    assert _runs() == []


def test_the_output_check_passes_a_contract_model_and_leaves_the_rng_alone():
    from bench.recipe.runtime import Runtime

    config = harness.resolve_config("tdl_simplified", profile="smoke")
    torch.manual_seed(123)
    state = torch.get_rng_state()
    harness.check_model_output(config, Runtime.create("cpu"))
    assert torch.equal(torch.get_rng_state(), state)


def test_the_output_check_leaves_a_model_that_raises_to_the_run(monkeypatch):
    """Its error is the run's to record (FAILED, bench.error), as for any crash in training."""
    from bench.recipe.runtime import Runtime

    class Crashing(torch.nn.Module):
        def forward(self, clip):
            raise RuntimeError("boom")

    config = harness.resolve_config("tdl_simplified", profile="smoke")
    monkeypatch.setattr(registry, "create_model", lambda name, **kwargs: Crashing())
    assert harness.check_model_output(config, Runtime.create("cpu")) is None


def test_resume_of_an_unknown_run_is_one_line(bad_store, capsys):
    run_id = "0123456789abcdef0123456789abcdef"
    code = main(["run", "--model", "tdl_simplified", "--profile", "smoke", "--resume", run_id])
    assert code == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"error: --resume {run_id}: no such run in the tracking store ")
    assert _runs() == []


# --------------------------------------------------------------------------- bench list


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_list_leaves_out_a_factory_without_the_contract_keywords(model_file, capsys):
    code = main(["--model-file", str(model_file), "list", *TINY])
    assert code == 1  # the listing is incomplete
    out, err = capsys.readouterr()
    listed = [line.split()[0] for line in out.splitlines()[2:]]
    assert listed == [n for n in registry.list_models() if n != "lacking"]
    assert "tdl_simplified" in listed and "two_outputs" in listed
    assert _one_line(err) == (
        f"bench list: warning: model lacking (file {model_file.resolve()}) is not listed: its "
        "factory lacks the contract's keywords image_size, width, dropout (TypeError: "
        "lacking() got an unexpected keyword argument 'image_size')"
    )
