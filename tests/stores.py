"""The tests' shared stores, each built once per test run and copied for a test that writes.

Two templates (docs/testing.md, "Shared stores"), each a folder laid out as `store` makes it
(the cwd, its `mlflow.db`, `mlruns/` and `cache/`):

- the **data store**: an empty tracking database, already created (MLflow's schema
  migrations cost seconds per new database), and a cache holding the smoke synthetic
  dataset, its frame cache at the smoke resolution and its random split manifest. Every
  cache entry is content-addressed (the dataset by profile, seed and generator version, the
  frames and the split by the dataset's content hash), so a copy in another folder is found
  and verified as it is. The content-hash memo (`hashes/`) is keyed by the dataset's
  absolute path and is left out: a copy computes its own.
- the **trained smoke store**: the data store holding FINISHED runs of everything in
  `TRAINED`, with their checkpoints, artifacts and logged models, and the tables they
  render under `results/`.

A template is built by the first test that needs it, under a file lock in the run's base
temporary folder, so the xdist workers of one run build it once between them; it is marked
complete last, so a failed build is started again rather than read half-made. MLflow records
absolute paths (artifact locations, the checkpoint tag, the data path in a run's
description), so `clone_store` rewrites every text field of the copied database from the
template's folder to the copy's: nothing in a copy points back into the template.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from filelock import FileLock

#: The sentinel a template's builder writes last.
COMPLETE = ".complete"
#: Cache entries that are never copied: keyed by absolute paths, or held only while running.
NOT_COPIED = ("hashes", "locks", "submitit")

#: What the trained smoke store holds: `bench table` invocations at the smoke profile
#: (`regenerate` keyword arguments), in order: the tables the README's commands and the tests
#: read (Table 1 with Figures 3-4, Table 3 from its (h) runs, Table 5, the grouped Table 1,
#: which reads the random one, and the hold-out table). Tables 2 and 4 are not among them:
#: they would add 11 runs that nothing here reads (tests/test_tables.py covers both in stores
#: of its own).
TRAINED: tuple[dict, ...] = (
    {"table": "1"},
    {"table": "3"},
    {"table": "5"},
    {"table": "1", "split": "grouped"},
    {"table": "holdout"},
)


def shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder a whole test run shares: its base temporary folder, or, under xdist, the
    folder that holds every worker's (`pytest-N/`, not `pytest-N/popen-gw0/`)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def point_at(mp: pytest.MonkeyPatch, root: Path) -> Path:
    """Through `mp`: cwd `root` (MLflow's default artifact root is relative to it), its
    `mlflow.db` as the tracking store and `root/cache` as VISFORCE_CACHE."""
    mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root}/mlflow.db")
    mp.setenv("VISFORCE_CACHE", str(root / "cache"))
    mp.chdir(root)
    return root


@contextlib.contextmanager
def pointed_at(root: Path) -> Iterator[Path]:
    """`point_at` for the block; everything put back afterwards."""
    mp = pytest.MonkeyPatch()
    try:
        yield point_at(mp, root)
    finally:
        mp.undo()


def build_once(folder: Path, build: Callable[[Path], None]) -> Path:
    """`folder`, made by `build(folder)` the first time any process of the run asks for it.

    Built in place (MLflow records the folder's absolute path) under a lock beside it; the
    sentinel is written only after `build` returns, and a folder without it is removed and
    built again."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(folder) + ".lock"):
        if (folder / COMPLETE).is_file():
            return folder
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir()
        build(folder)
        (folder / COMPLETE).write_text("")
    return folder


def copy_cache(template: Path, cache: Path) -> Path:
    """The content-addressed entries of the cache `template` copied into `cache`."""
    cache.mkdir(parents=True, exist_ok=True)
    for entry in template.iterdir():
        if entry.is_dir() and entry.name not in NOT_COPIED:
            shutil.copytree(entry, cache / entry.name, dirs_exist_ok=True)
    return cache


def clone_store(template: Path, dest: Path) -> Path:
    """A copy of the store `template` at `dest` (made if missing), owning its own files."""
    dest.mkdir(parents=True, exist_ok=True)
    for entry in template.iterdir():
        if entry.name == COMPLETE:
            continue
        if entry.name == "cache":
            copy_cache(entry, dest / "cache")
        elif entry.is_dir():
            shutil.copytree(entry, dest / entry.name, dirs_exist_ok=True)
        else:
            shutil.copy2(entry, dest / entry.name)
    if (dest / "mlflow.db").is_file():
        rewrite_paths(dest / "mlflow.db", template, dest)
    return dest


def rewrite_paths(database: Path, old: Path, new: Path) -> int:
    """Every text value of the SQLite `database` that names `old` (as a folder: `old/...`)
    made to name `new` instead; returns how many values changed."""
    before, after = f"{Path(old).resolve()}/", f"{Path(new).resolve()}/"
    changed = 0
    with contextlib.closing(sqlite3.connect(database)) as db:
        tables = [row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        for table in tables:
            for column in db.execute(f'PRAGMA table_info("{table}")').fetchall():
                name, kind = column[1], column[2].upper()
                if not any(word in kind for word in ("CHAR", "TEXT", "CLOB")):
                    continue
                cursor = db.execute(
                    f'UPDATE "{table}" SET "{name}" = replace("{name}", ?, ?) '
                    f'WHERE instr("{name}", ?) > 0',
                    (before, after, before),
                )
                changed += cursor.rowcount
        db.commit()
    return changed


# --------------------------------------------------------------------------- the builders


def build_data_store(root: Path) -> None:
    """An empty tracking store at `root`, and in its cache the smoke synthetic dataset, its
    frames at the smoke resolution and its random split, as `bench run --profile smoke`
    makes them."""
    from mlflow.tracking import MlflowClient

    from bench.lifecycle import harness
    from bench.recipe.prepare import decode_frames, prepare_data

    with pointed_at(root):
        MlflowClient().search_experiments()  # creates the database and its schema
        config = harness.resolve_config("tdl_simplified", profile="smoke")
        data = prepare_data(config, progress=False)
        decode_frames(config, data, progress=False)


def build_trained_store(root: Path, data_store: Path) -> None:
    """The FINISHED smoke runs of every `TRAINED` invocation, trained at `root` (a copy of
    `data_store`), one at a time in this process, with the tables they render in
    `root/results`."""
    from bench.tables import regenerate

    clone_store(data_store, root)
    with pointed_at(root):
        for invocation in TRAINED:
            options = dict(invocation)
            regenerate(options.pop("table"), profile="smoke", out_dir=root / "results",
                       progress=False, **options)  # fmt: skip
