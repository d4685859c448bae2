"""The tests' shared stores (tests/stores.py): a copy owns its files and names no path of the
template; the trained smoke store holds a FINISHED run for every row it renders (tests/stores.py `TRAINED`)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pandas as pd
import pytest
import stores
from mlflow.tracking import MlflowClient


def _db(path: Path, rows: list[tuple]) -> Path:
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE runs (id INTEGER, uri VARCHAR(200), note TEXT, size INTEGER)")
        db.executemany("INSERT INTO runs VALUES (?, ?, ?, ?)", rows)
    return path


def test_rewrite_paths_changes_only_values_naming_the_old_folder(tmp_path):
    old, new = tmp_path / "tmpl", tmp_path / "copy"
    database = _db(tmp_path / "m.db", [
        (1, f"file://{old}/mlruns/1/a/artifacts", f"data at {old}/cache/x and {old}/y", 7),
        (2, f"{old}2/mlruns", "no path here", 8),  # a sibling whose name starts the same
        (3, None, None, 9),
    ])  # fmt: skip
    assert stores.rewrite_paths(database, old, new) == 2  # row 1's two text columns
    with sqlite3.connect(database) as db:
        rows = db.execute("SELECT id, uri, note, size FROM runs ORDER BY id").fetchall()
    assert rows == [
        (1, f"file://{new}/mlruns/1/a/artifacts", f"data at {new}/cache/x and {new}/y", 7),
        (2, f"{old}2/mlruns", "no path here", 8),
        (3, None, None, 9),
    ]


def test_copy_cache_leaves_out_what_is_keyed_by_path_or_held_while_running(tmp_path):
    template = tmp_path / "cache"
    for name in ("synthetic/smoke-seed0/a.jpg", "frames/f.npy", "hashes/h.json", "locks/l"):
        (template / name).parent.mkdir(parents=True, exist_ok=True)
        (template / name).write_text(name)
    copy = stores.copy_cache(template, tmp_path / "copy")
    files = sorted(str(p.relative_to(copy)) for p in copy.rglob("*") if p.is_file())
    assert files == ["frames/f.npy", "synthetic/smoke-seed0/a.jpg"]


def test_a_failed_build_is_built_again_and_a_finished_one_is_not(tmp_path):
    calls = []

    def failing(root: Path) -> None:
        calls.append("failing")
        (root / "half").write_text("")
        raise RuntimeError("interrupted")

    def building(root: Path) -> None:
        calls.append("building")
        assert not (root / "half").exists()  # the half-made folder was removed first
        (root / "made").write_text("")

    folder = tmp_path / "template"
    with pytest.raises(RuntimeError, match="interrupted"):
        stores.build_once(folder, failing)
    assert stores.build_once(folder, building) == folder
    assert stores.build_once(folder, failing) == folder  # complete: not built again
    assert calls == ["failing", "building"] and (folder / "made").exists()


def test_a_copy_of_the_trained_store_names_nothing_of_the_template(smoke_template, tmp_path):
    copy = stores.clone_store(smoke_template, tmp_path / "copy")
    template = f"{smoke_template.resolve()}/"
    with sqlite3.connect(copy / "mlflow.db") as db:
        for (table,) in db.execute("SELECT name FROM sqlite_master WHERE type='table'"):
            for column in db.execute(f'PRAGMA table_info("{table}")').fetchall():
                hits = db.execute(
                    f'SELECT count(*) FROM "{table}" WHERE instr("{column[1]}", ?) > 0',
                    (template,),
                ).fetchone()[0]
                assert hits == 0, f"{table}.{column[1]} names the template in {hits} rows"
    with stores.pointed_at(copy):
        client = MlflowClient()
        (experiment,) = [e for e in client.search_experiments() if e.name == "visforce-smoke"]
        run = client.search_runs([experiment.experiment_id], max_results=1)[0]
        location = run.info.artifact_uri.removeprefix("file://")  # a path, or a file URI
        assert location.startswith(f"{copy.resolve()}/")
        local = client.download_artifacts(run.info.run_id, "config.json", str(tmp_path))
        assert Path(local).read_text().startswith("{")


def test_the_trained_store_holds_a_finished_run_for_every_row_it_renders(smoke_runs, tmp_path):
    from bench.tables import regenerate

    # train=False only looks runs up: a row without a FINISHED run would render as missing.
    for number in "135":
        regenerate(number, profile="smoke", out_dir=tmp_path, progress=False, train=False)
        frame = pd.read_csv(tmp_path / "smoke" / f"table{number}.csv", dtype={"key": str})
        assert (frame["status"] == "finished").all(), (number, frame[["key", "status"]])
    # The README's grouped Table 1 and hold-out table: every row that can train has a run
    # (the hold-out's light rows are skipped on smoke data, which has one light).
    regenerate("1", profile="smoke", split="grouped", out_dir=tmp_path, progress=False,
               train=False)  # fmt: skip
    grouped = pd.read_csv(tmp_path / "smoke" / "table1_grouped.csv", dtype={"key": str})
    assert (grouped["status"] == "finished").all() and len(grouped) == 9
    regenerate("holdout", profile="smoke", out_dir=tmp_path, progress=False, train=False)
    held = pd.read_csv(tmp_path / "smoke" / "tableholdout.csv", dtype={"key": str})
    assert sorted(set(held["status"])) == ["finished", "skipped"]
    assert (held["status"] == "finished").sum() == 12
