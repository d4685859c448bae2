"""Every test runs against its own caches and tracking store, never the user's.

The session gets one store and one cache (`_isolated_environment`). A test that needs a store
of its own asks for `store` (or, for a module that trains once and tests many times,
`module_store`): its cache starts with the smoke dataset, its frames and its split already
made (`smoke_data`). A test that needs trained smoke runs asks for `smoke_runs` (the shared
trained store, to read only) or `trained_store` / `module_trained_store` (a copy of it, to
write); see tests/stores.py and docs/testing.md. Tests that register models ask for
`toy_model` (a small model file) or `registry_guard` (the registry, the plug-in state and the
modules they import, put back afterwards). The faults tier's tests ask for `fault_baseline`
(a store holding one FINISHED run, tests/faultkit.py) and `fault_record` (its report's record).

Tiers (docs/testing.md): a test is `slow` when it took over 5 s in the measured durations, or
when it asks for a trained store (whose first build trains every smoke table); `nox -s fast`
runs the rest. The faults tier (`faults`, also `slow`) runs under `nox -s faults` alone.
"""

from __future__ import annotations

import os
import sys
import textwrap
from pathlib import Path

import pytest

from bench.recipe.kernels import FLOOR, put_in_force

# The kernels of the profiles the tests train (smoke), in force before anything imports
# torch: this process's runs and every subprocess a test starts compute with them, as a
# `bench` command's would (bench.recipe.kernels).
put_in_force(FLOOR)

import faultkit  # noqa: E402  tests/faultkit.py
import faultreport  # noqa: E402  tests/faultreport.py
import stores  # noqa: E402  tests/stores.py (rootdir-relative: tests/ is on sys.path)

#: Fixtures whose first use trains the smoke tables: a test asking for one is slow.
TRAINED_FIXTURES = frozenset(
    {"smoke_template", "smoke_runs", "trained_store", "module_trained_store"}
)


#: The slow tier's files in the order they start (docs/testing.md, "Scheduling"): the
#: longest first, so the short ones fill in behind (longest processing time first), with
#: `--dist loadfile --no-loadscope-reorder` keeping this order. The README test comes first:
#: it builds the trained store (about 350 s into the tier). xdist gives the three workers
#: the first three files and queues the next three behind them at once: behind the README
#: test a short reader of the store (test_stores), behind the other two files that need no
#: trained store; the readers of the store (test_studies, test_runs_io, test_predict,
#: test_table_check) come after those, when it is made.
LONGEST_FIRST = (
    "test_readme.py", "test_serving.py", "test_reliability.py",
    "test_stores.py", "test_server.py", "test_distributed.py",
    "test_studies.py", "test_tables.py", "test_server_auth.py", "test_runs_io.py",
    "test_parallel_tables.py", "test_stopping.py", "test_plugins.py", "test_export.py",
    "test_harness.py", "test_predict.py", "test_table_check.py",
)  # fmt: skip


def pytest_collection_modifyitems(config, items):
    for item in items:
        if TRAINED_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    # A stable sort: each file's tests stay together and in their own order.
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


#: The slow tier's longest chain is the README test: it builds the trained store (CPU-bound,
#: minutes) and then runs the README's commands. Under xdist, every other worker lowers its
#: own priority by this much when it starts its first test, so the README test's worker gets
#: a core whenever it can use one and the others use what it leaves (docs/testing.md,
#: "Scheduling"). Raising one's niceness needs no privilege; nothing is raised back.
YIELD_TO_README = 5
_README_TEST = "test_readme.py::test_every_bench_command_of_the_readme_runs_as_written"
_first_test_seen = False


def pytest_runtest_setup(item):
    global _first_test_seen
    if _first_test_seen or not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    _first_test_seen = True
    readme_here = any(i.nodeid.endswith(_README_TEST) for i in item.session.items)
    if readme_here and not item.nodeid.endswith(_README_TEST):
        os.nice(YIELD_TO_README)


@pytest.fixture(autouse=True, scope="session")
def _isolated_environment(tmp_path_factory):
    root = tmp_path_factory.mktemp("session")
    mp = pytest.MonkeyPatch()
    mp.setenv("VISFORCE_CACHE", str(root / "cache"))
    mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root}/mlflow.db")
    mp.setenv("MPLBACKEND", "Agg")
    yield
    mp.undo()


def _own_store(mp: pytest.MonkeyPatch, root: Path, template: Path | None = None) -> Path:
    """`root` as cwd (MLflow's default artifact root is relative to it), holding the SQLite
    tracking store and the caches; a copy of the store `template` when given."""
    if template is not None:
        stores.clone_store(template, root)
    return stores.point_at(mp, root)


@pytest.fixture(scope="session")
def smoke_data(tmp_path_factory) -> Path:
    """The shared data store (tests/stores.py): an empty tracking database, and the smoke
    dataset, its frames and its split in its cache, made once per test run. Copied, never
    written: `store` copies it."""
    return stores.build_once(stores.shared_root(tmp_path_factory) / "smoke-data",
                             stores.build_data_store)  # fmt: skip


@pytest.fixture(scope="session")
def smoke_template(tmp_path_factory, smoke_data) -> Path:
    """The shared trained smoke store (tests/stores.py, `TRAINED`), built once per test run.
    Never changed: tests read it through `smoke_runs` or change a copy of it."""
    folder = stores.shared_root(tmp_path_factory) / "smoke-runs"
    return stores.build_once(folder, lambda root: stores.build_trained_store(root, smoke_data))


@pytest.fixture
def smoke_runs(smoke_template, monkeypatch) -> Path:
    """The shared trained smoke store as the test's cwd, tracking store and cache, to read
    only: a test that writes a run, a tag or a file into a store asks for `trained_store`.
    The test fails if the tracking database changed while it ran."""
    database = smoke_template / "mlflow.db"
    before = database.read_bytes()
    _own_store(monkeypatch, smoke_template)
    yield smoke_template
    assert database.read_bytes() == before, "a test given smoke_runs to read wrote into it"


@pytest.fixture
def trained_store(smoke_template, tmp_path, monkeypatch) -> Path:
    """`store`, holding a copy of the trained smoke store: the test's to change."""
    return _own_store(monkeypatch, stores.clone_store(smoke_template, tmp_path / "store"))


@pytest.fixture(scope="module")
def module_trained_store(smoke_template, tmp_path_factory) -> Path:
    """`trained_store` shared by the tests of one module."""
    mp = pytest.MonkeyPatch()
    yield _own_store(mp, stores.clone_store(smoke_template, tmp_path_factory.mktemp("trained")))
    mp.undo()


@pytest.fixture
def store(tmp_path, monkeypatch, smoke_data) -> Path:
    """The test's own folder as cwd, with its own SQLite tracking store and cache: a copy of
    the data store (`smoke_data`), so the smoke dataset, its frames and the database's
    schema are there already."""
    return _own_store(monkeypatch, tmp_path, smoke_data)


@pytest.fixture
def new_store(tmp_path, monkeypatch) -> Path:
    """`store` with nothing made yet: no tracking database, an empty cache. For a test of
    what the first command on a machine makes."""
    return _own_store(monkeypatch, tmp_path)


@pytest.fixture(scope="module")
def module_store(tmp_path_factory, smoke_data) -> Path:
    """`store` shared by the tests of one module: what one test trains, the next finds."""
    mp = pytest.MonkeyPatch()
    yield _own_store(mp, tmp_path_factory.mktemp("store"), smoke_data)
    mp.undo()


# --------------------------------------------------------------------------- the faults tier


@pytest.fixture(scope="session")
def fault_record():
    """Where the faults tier records each fault's outcome and counts (tests/faultreport.py
    `Recorder`): the file VISFORCE_FAULTS_RECORD names, stamped with the code's commit when
    the first fault starts (`nox -s faults` sets it and renders results/reliability.md from
    it); without it, nothing is written. One process writes it: the tier runs serially."""
    recorder = faultreport.Recorder(os.environ.get(faultreport.RECORD_ENV))
    yield recorder
    recorder.close()


@pytest.fixture(scope="session")
def fault_baseline(tmp_path_factory, fault_record, smoke_data) -> Path:
    """The faults' baseline store (tests/faultkit.py): the data store holding one FINISHED
    run, `bench run` of `faultkit.BASELINE`, built once per test run. Copied for each fault,
    never written."""
    folder = stores.shared_root(tmp_path_factory) / "fault-baseline"
    return stores.build_once(folder, lambda root: faultkit.build_baseline(root, smoke_data))


# --------------------------------------------------------------------------- the registry


@pytest.fixture
def registry_guard(monkeypatch, tmp_path_factory):
    """The model registry after the test as before it: its models and their sources, the
    model files and plug-in errors it knows, whether it has read the entry points, and no
    module imported from the test's folders left in `sys.modules`. VISFORCE_MODEL_FILES is
    set empty for the test (and restored): `bench --model-file` exports what it loads."""
    from bench import registry

    registry.list_models()  # the built-in models are no model of the test's
    monkeypatch.setenv(registry.MODEL_FILES_ENV, "")
    saved = {name: dict(getattr(registry, name)) for name in _REGISTRY_DICTS}
    flags = {name: getattr(registry, name) for name in _REGISTRY_FLAGS}
    modules = set(sys.modules)
    yield registry
    for name, content in saved.items():
        table = getattr(registry, name)
        table.clear()  # in place: the registry's functions read these dicts by name
        table.update(content)
    for name, value in flags.items():
        setattr(registry, name, value)
    made_here = tmp_path_factory.getbasetemp().resolve()
    for name in set(sys.modules) - modules:
        file = getattr(sys.modules[name], "__file__", None)
        if file and Path(file).resolve().is_relative_to(made_here):
            del sys.modules[name]


_REGISTRY_DICTS = ("_REGISTRY", "_SOURCES", "_PLUGIN_ERRORS", "_MODEL_FILES")
_REGISTRY_FLAGS = ("_loaded", "_files_loaded", "_current_source")

#: A small model: linear layers on the last frame's channel means, `hidden` units (times
#: `width`): Linear(3, h) + Linear(h, 1) has 3h + h + h + 1 parameters.
TOY_SOURCE = textwrap.dedent(
    '''
    """A toy force model: mean-pooled last frame, two linear layers, sigmoid."""
    from dataclasses import dataclass

    import torch
    import torch.nn as nn

    from bench.contract import check_model_arguments, check_positive_int
    from bench.registry import register_model


    @dataclass(frozen=True)
    class ToySettings:
        hidden: int


    class LastFrameMean(nn.Module):
        def __init__(self, hidden):
            super().__init__()
            self.proj = nn.Linear(3, hidden)
            self.out = nn.Linear(hidden, 1)

        def forward(self, clip):
            if CRASH:
                raise RuntimeError(CRASH)
            pooled = clip[:, :, -1].mean(dim=(2, 3))
            return torch.sigmoid(self.out(torch.relu(self.proj(pooled)))).squeeze(1)


    @register_model(family=FAMILY)
    def NAME(*, window=32, image_size=112, width=1.0, dropout=0.0, hidden=8):
        """Toy: linear layers on the last frame's channel means."""
        check_model_arguments("NAME", window=window, image_size=image_size, width=width,
                              dropout=dropout)
        check_positive_int("NAME", "hidden", hidden)
        return LastFrameMean(ToySettings(max(1, round(hidden * width))).hidden)
    '''
)


class ToyModels:
    """Writes toy model files into `folder`; `write` registers them unless told not to."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    @staticmethod
    def source(name: str, family: str = "toy", crash: str | None = None) -> str:
        """The source of a module registering the toy model `name`; with `crash`, its
        forward raises RuntimeError(crash)."""
        text = TOY_SOURCE.replace("FAMILY", repr(family)).replace("CRASH", repr(crash))
        return text.replace("NAME", name)

    def write(
        self,
        name: str,
        *,
        family: str = "toy",
        module: str | None = None,
        folder: Path | None = None,
        crash: str | None = None,
        register: bool = True,
    ) -> Path:
        """`folder/module.py` (default: `<name>_model.py` in this fixture's folder), loaded
        as a model file (registering `name`) unless `register` is false."""
        path = (folder or self.folder) / f"{module or name + '_model'}.py"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.source(name, family, crash))
        if register:
            from bench import registry

            registry.load_model_file(path)
        return path


@pytest.fixture
def toy_model(registry_guard, tmp_path) -> ToyModels:
    """`toy_model.write("mine")` writes a small model file registering `mine` and loads it;
    every model and module the test made is unregistered afterwards (`registry_guard`)."""
    return ToyModels(tmp_path / "models")
