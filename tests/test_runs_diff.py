"""`bench runs diff`: runs of two exports paired by experiment and params, compared metric by
metric, on exports written here by hand (bench.store.runs_diff)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from bench.cli import main
from bench.store.runs_diff import diff_lines, history, last_value, pair_runs, same
from bench.store.runs_io import read_export


def _write_export(folder: Path, runs: list[dict]) -> Path:
    """An export folder with one run per dict: id, name, params, metrics [(key, value, step)]."""
    folder.mkdir(parents=True)
    with (folder / "index.csv").open("w", newline="") as handle:
        index = csv.writer(handle)
        index.writerow(["run_id", "experiment", "model", "config_hash", "seed", "status",
                        "threads"])  # fmt: skip
        for run in runs:
            params = run["params"]
            index.writerow([run["id"], "visforce-quick", params["model"], "h", params["seed"],
                            "FINISHED", "1"])  # fmt: skip
            meta = {"format": "visforce-run/1", "run_id": run["id"],
                    "experiment": run.get("experiment", "visforce-quick"),
                    "run_name": run["name"], "status": "FINISHED", "start_time": 1_000,
                    "end_time": 2_000, "params": params,
                    "tags": {"bench.stopped_by": run.get("stopped", "rule")},
                    "artifacts": []}  # fmt: skip
            (folder / run["id"]).mkdir()
            (folder / run["id"] / "run.json").write_text(json.dumps(meta))
            with (folder / run["id"] / "metrics.csv").open("w", newline="") as out:
                rows = csv.writer(out)
                rows.writerow(["key", "value", "step", "timestamp"])
                for stamp, (key, value, step) in enumerate(run["metrics"], start=1_000):
                    rows.writerow([key, repr(value), step, stamp])
    return folder


def _run(run_id, model, seed, r2, losses, epochs, **params):
    metrics = [("val_loss", loss, step) for step, loss in enumerate(losses)]
    metrics += [("test_r2", r2, 0), ("epochs_trained", float(epochs), 0)]
    return {
        "id": run_id,
        "name": f"{model}-quick-s{seed}",
        "params": {"model": model, "seed": str(seed), "width": "0.125", **params},
        "metrics": metrics,
    }


@pytest.fixture
def exports(tmp_path):
    before = _write_export(tmp_path / "before", [
        _run("a0", "resnet50", 0, 0.820722188987682, [0.5, 0.25], 2),
        _run("t0", "tdl_full", 0, 0.6, [0.5, 0.4, 0.3], 3),
        _run("v0", "vgg19", 0, -0.4, [0.7], 1),
    ])  # fmt: skip
    after = _write_export(tmp_path / "after", [
        _run("b0", "resnet50", 0, 0.820722188987682, [0.5, 0.25], 2, new_setting="x"),
        _run("u0", "tdl_full", 0, 0.65, [0.5, 0.35, 0.3, 0.2], 4, new_setting="x"),
        _run("r1", "resnet50", 1, 0.8, [0.5], 1, new_setting="x"),
    ])  # fmt: skip
    return before, after


def test_runs_pair_by_the_params_both_sides_record(exports):
    before, after = (read_export(folder) for folder in exports)
    pairs, alone_before, alone_after = pair_runs(before, after)
    # new_setting, recorded by every run after the change and none before, is left out.
    assert [(p.before.run_id, p.after.run_id) for p in pairs] == [("a0", "b0"), ("t0", "u0")]
    assert [r.run_id for r in alone_before] == ["v0"]
    assert [r.run_id for r in alone_after] == ["r1"]


def test_the_report_says_which_runs_are_the_same_to_the_last_digit(exports):
    lines = diff_lines(*exports)
    assert lines[0] == ("2 run(s) paired; 1 give the same test_r2 to the last digit, 1 differ")
    resnet = next(line for line in lines if line.startswith("| resnet50-quick-s0 "))
    assert resnet == ("| resnet50-quick-s0 | 2 rule | 2 rule | 0.820722188987682 | "
                      "0.820722188987682 | +0 | yes | yes |")  # fmt: skip
    tdl = next(line for line in lines if line.startswith("| tdl_full-quick-s0 "))
    # 0.65 - 0.6 = +0.05; the loss histories differ from the second epoch on.
    assert tdl == "| tdl_full-quick-s0 | 3 rule | 4 rule | 0.6 | 0.65 | +0.05 | no | no |"
    assert "Only in BEFORE (1): vgg19-quick-s0" in lines
    assert "Only in AFTER (1): resnet50-quick-s1" in lines


def test_a_metric_one_side_lacks_is_shown_missing_and_not_the_same(tmp_path):
    old = _run("a0", "resnet50", 0, 0.5, [0.5], 1)
    new = _run("b0", "resnet50", 0, 0.5, [0.5], 1)
    new["metrics"].append(("test_mae", 0.25, 0))
    lines = diff_lines(
        _write_export(tmp_path / "before", [old]),
        _write_export(tmp_path / "after", [new]),
        metrics=("test_r2", "test_mae"),
    )
    assert lines[0].startswith("1 run(s) paired; 0 give the same test_r2, test_mae")
    assert lines[4] == (
        "| resnet50-quick-s0 | 1 rule | 1 rule | 0.5 | 0.5 | +0 | yes | — | 0.25 | — | no | yes |"
    )


def test_values_and_histories_are_read_at_their_last_record(tmp_path):
    run = _run("a0", "resnet50", 0, 0.5, [0.9, 0.8], 2)
    run["metrics"] += [("test_r2", 0.75, 0), ("val_loss", 0.7, 1)]  # logged again, later
    [read] = read_export(_write_export(tmp_path / "x", [run]))
    assert last_value(read, "test_r2") == 0.75
    assert history(read) == [0.9, 0.7]
    assert last_value(read, "absent") is None
    assert same(float("nan"), float("nan")) and not same(0.1, math.nextafter(0.1, 1))


def test_two_runs_of_one_configuration_on_a_side_are_refused(tmp_path):
    before = _write_export(
        tmp_path / "before",
        [_run("a0", "resnet50", 0, 0.5, [0.5], 1), _run("a1", "resnet50", 0, 0.6, [0.5], 1)],
    )
    after = _write_export(tmp_path / "after", [_run("b0", "resnet50", 0, 0.5, [0.5], 1)])
    with pytest.raises(ValueError, match="BEFORE: runs a0 and a1 have the same experiment"):
        diff_lines(before, after)


def test_the_command_prints_the_report_and_names_a_malformed_export(exports, capsys):
    before, after = exports
    assert main(["runs", "diff", str(before), str(after)]) == 0
    assert "2 run(s) paired; 1 give the same test_r2" in capsys.readouterr().out
    (after / "u0" / "metrics.csv").write_text("key,value,step,timestamp\ntest_r2,oops,0,1\n")
    assert main(["runs", "diff", str(before), str(after)]) == 2
    err = capsys.readouterr().err
    assert "bench runs diff: error:" in err and "u0/metrics.csv, line 2: bad metric" in err


def test_a_model_argument_some_runs_record_keeps_their_configurations_apart(tmp_path):
    plain, beta = (
        _run("p", "tdl_simplified", 0, 0.5, [0.5], 1),
        _run("q", "tdl_simplified", 0, 0.4, [0.5], 1),
    )
    beta["params"]["model_args.beta"] = "4"
    again = [dict(run, id=run["id"] + "2") for run in (beta, plain)]
    before = _write_export(tmp_path / "before", [plain, beta])
    pairs, alone_before, alone_after = pair_runs(read_export(before), read_export(
        _write_export(tmp_path / "after", again)))  # fmt: skip
    assert [(p.before.run_id, p.after.run_id) for p in pairs] == [("q", "q2"), ("p", "p2")]
    assert alone_before == alone_after == []


def test_a_model_argument_on_one_side_only_is_compared_not_left_out(tmp_path):
    """BEFORE holds a run with `model_args.beta` and one without; AFTER only the plain run:
    the argument still tells BEFORE's two runs apart (only a param that every run of one side
    records and none of the other is left out)."""
    plain, beta = (_run(i, "tdl_simplified", 0, r2, [0.5], 1) for i, r2 in (("p", 0.5), ("q", 0.4)))
    beta["params"]["model_args.beta"] = "4"
    before = read_export(_write_export(tmp_path / "before", [plain, beta]))
    after = read_export(_write_export(tmp_path / "after", [dict(plain, id="p2")]))
    pairs, alone_before, alone_after = pair_runs(before, after)
    assert [(p.before.run_id, p.after.run_id) for p in pairs] == [("p", "p2")]
    assert [r.run_id for r in alone_before] == ["q"] and alone_after == []
