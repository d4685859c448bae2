"""`bench table N --check`: committed rows against the current code and data, nothing trained.

Table 3 (four rows on the Table 1 (h) run) is rendered once for the module from a copy of the
trained smoke store; every test checks its committed CSV, or a copy changed on purpose.
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
from types import SimpleNamespace

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.lifecycle import harness, identity
from bench.tables import regenerate
from bench.tables.runbook import run_hash

KEYS = ("papercup", "sponge", "stapler", "tube")


@pytest.fixture(scope="module")
def smoke_table(module_trained_store):
    root = module_trained_store  # Table 3's run is there: rendered, not trained
    mp = pytest.MonkeyPatch()
    # The code fingerprint is taken once for the module, so that an edit of the tree while
    # these tests run is not read as a code change.
    mp.setattr(identity, "code_version", functools.cache(identity.code_version))
    # A results folder of Table 3 alone (the store's own results/ holds Tables 1-5).
    regenerate("3", profile="smoke", out_dir=root / "table3", progress=False)
    csv = root / "table3" / "smoke" / "table3.csv"
    frame = pd.read_csv(csv, dtype=str, keep_default_na=False).set_index("key")
    yield SimpleNamespace(root=root, results=root / "table3", csv=csv, frame=frame,
                          run_id=frame.loc["tube", "run_ids"])  # fmt: skip
    mp.undo()


@pytest.fixture
def no_training(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the check trained a run")

    monkeypatch.setattr(harness, "run", refuse)


def _check(results, capsys, *extra) -> tuple[int, list[str]]:
    code = main(["table", "3", "--profile", "smoke", "--out", str(results), "--check", *extra])
    return code, capsys.readouterr().out.splitlines()


def _copy(smoke_table, tmp_path):
    """A copy of the committed results, to change."""
    shutil.copytree(smoke_table.results, tmp_path / "results")
    return tmp_path / "results", tmp_path / "results" / "smoke" / "table3.csv"


def test_run_hash_is_the_hash_the_harness_tagged_the_run_with(smoke_table):
    tags = MlflowClient().get_run(smoke_table.run_id).data.tags
    config = harness.resolve_config("tdl_simplified", profile="smoke", window=32, seed=0)
    assert run_hash(config) == (
        tags["bench.config_hash"],
        tags["bench.data_hash"],
        tags["bench.code_version"],
    )


def test_the_csv_names_each_rows_run_hash_code_data_and_threads(smoke_table):
    tags = MlflowClient().get_run(smoke_table.run_id).data.tags
    frame = smoke_table.frame
    assert list(frame.index) == list(KEYS)  # four rows, one run (one seed each)
    assert set(frame["run_ids"]) == {smoke_table.run_id}
    assert set(frame["config_hashes"]) == {tags["bench.config_hash"]}
    assert set(frame["code_versions"]) == {tags["bench.code_version"]}
    assert set(frame["data_hashes"]) == {tags["bench.data_hash"]}
    assert set(frame["threads"]) == {"1"}  # the smoke profile's one thread
    markdown = smoke_table.csv.with_suffix(".md").read_text()
    assert f"| 0 | {tags['bench.config_hash']} | {smoke_table.run_id} | FINISHED" in markdown


def test_a_fresh_table_is_current(smoke_table, no_training, capsys):
    code, lines = _check(smoke_table.results, capsys)
    assert code == 0
    assert lines[0] == f"{smoke_table.csv}:"
    assert lines[1:5] == [f"  {key}: current" for key in KEYS]


def test_another_code_fingerprint_makes_every_row_stale(smoke_table, no_training, monkeypatch,
                                                        capsys):  # fmt: skip
    old = smoke_table.frame.loc["tube", "code_versions"]
    monkeypatch.setattr(identity, "code_version", lambda model=None, **_: "0123456789abcdef")
    code, lines = _check(smoke_table.results, capsys)
    assert code == 1
    expected = f"stale (seed 0: code fingerprint changed ({old} -> 0123456789abcdef))"
    assert lines[1:5] == [f"  {key}: {expected}" for key in KEYS]


def test_other_data_is_named_as_the_change(smoke_table, no_training, monkeypatch, capsys):
    old = smoke_table.frame.loc["tube", "data_hashes"]
    prepare = identity.prepare_data

    def other_data(config, progress=True):
        return dataclasses.replace(prepare(config, progress=progress), content_hash="f" * 64)

    monkeypatch.setattr(identity, "prepare_data", other_data)
    code, lines = _check(smoke_table.results, capsys)
    assert code == 1
    assert lines[1] == f"  papercup: stale (seed 0: data hash changed ({old[:12]} -> ffffffffffff))"


def test_a_row_committed_with_other_threads_is_a_configuration_change(
    smoke_table, no_training, tmp_path, capsys
):
    results, csv = _copy(smoke_table, tmp_path)
    frame = pd.read_csv(csv, dtype=str, keep_default_na=False)
    frame.loc[frame["key"] == "sponge", "threads"] = "2"  # resolved with 2 threads: another hash
    frame.to_csv(csv, index=False)
    code, lines = _check(results, capsys)
    assert code == 1
    assert lines[1:5] == [
        "  papercup: current",
        "  sponge: stale (seed 0: configuration changed (same code fingerprint and data))",
        "  stapler: current",
        "  tube: current",
    ]


def test_rows_missing_from_or_unknown_to_the_declarations_are_stale(
    smoke_table, no_training, tmp_path, capsys
):
    results, csv = _copy(smoke_table, tmp_path)
    frame = pd.read_csv(csv, dtype=str, keep_default_na=False)
    frame = frame[frame["key"] != "tube"]
    frame.loc[frame["key"] == "stapler", "key"] = "glass"
    frame.to_csv(csv, index=False)
    code, lines = _check(results, capsys)
    assert code == 1
    assert "  glass: stale (Table 3 declares no such row now)" in lines
    assert "  stapler: stale (declared, but not in the committed table)" in lines
    assert "  tube: stale (declared, but not in the committed table)" in lines


def test_a_missing_or_unreadable_table_is_named(smoke_table, no_training, tmp_path, capsys):
    code, lines = _check(smoke_table.results, capsys, "--split", "grouped")
    grouped = smoke_table.results / "smoke" / "table3_grouped.csv"
    assert code == 1
    assert lines[0] == f"{grouped}: missing (no committed table to check)"
    results, csv = _copy(smoke_table, tmp_path)
    pd.read_csv(csv).drop(columns=["config_hashes"]).to_csv(csv, index=False)
    code, lines = _check(results, capsys)
    assert code == 1
    assert lines[0].startswith(f"{csv}: unreadable: no config_hashes column")


def test_a_row_without_a_run_is_stale(smoke_table, no_training, tmp_path, capsys):
    results, csv = _copy(smoke_table, tmp_path)
    frame = pd.read_csv(csv, dtype=str, keep_default_na=False)
    frame.loc[frame["key"] == "papercup", "config_hashes"] = ""
    frame.to_csv(csv, index=False)
    code, lines = _check(results, capsys)
    assert code == 1
    assert lines[1] == "  papercup: stale (seed 0: no run in the committed table)"
