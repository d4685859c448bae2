"""The studies of `bench study` (bench.tables.studies): the rank agreement and the precision
rule by hand, the studies run at smoke scale into a temporary results folder and checked
(slow)."""

from __future__ import annotations

import csv
import math
import re
import statistics
from types import SimpleNamespace

import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.tables import ranking, studies


def test_kendall_tau_by_hand():
    assert ranking.kendall_tau(["a", "b", "c"], ["a", "b", "c"]) == 1.0
    assert ranking.kendall_tau(["a", "b", "c"], ["c", "b", "a"]) == -1.0
    # (a, b) swapped, (a, c) and (b, c) kept: (2 - 1) / 3
    assert ranking.kendall_tau(["a", "b", "c"], ["b", "a", "c"]) == pytest.approx(1 / 3)
    # four items, one adjacent swap: 5 concordant of 6 pairs -> (5 - 1) / 6
    assert ranking.kendall_tau(list("abcd"), list("abdc")) == pytest.approx(4 / 6)
    assert math.isnan(ranking.kendall_tau(["a"], ["a"]))  # one item: no pair to order
    with pytest.raises(ValueError, match="two rankings of the same distinct items"):
        ranking.kendall_tau(["a", "b"], ["a", "c"])


def test_precision_rule_by_hand():
    # fp32 R2 0.4 and 0.6: mean 0.5, sample std sqrt((0.01 + 0.01) / 1) = 0.141421...
    fp32 = [0.4, 0.6]
    assert studies.within_one_std(fp32, [0.55, 0.45])  # mean 0.5: no difference
    assert studies.within_one_std(fp32, [0.6414, 0.6414])  # 0.1414 <= 0.141421
    assert not studies.within_one_std(fp32, [0.6415, 0.6415])  # 0.1415 > 0.141421
    assert studies.within_one_std(fp32, [0.3586])  # below as above; bf16's own std is not used
    assert not studies.within_one_std([0.5], [0.5])  # one fp32 seed: no std, never within
    close, far = (fp32, [0.5, 0.52]), (fp32, [0.7, 0.72])  # 0.01 and 0.21 from fp32's mean
    assert studies.keeps_bf16({"a": close, "b": close})
    assert not studies.keeps_bf16({"a": close, "b": far})  # every model, not most of them


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["fidelity", "--models", "resnet50,nosuchnet"], "unknown model(s) nosuchnet"),
        (["precision", "--models", " , "], "unknown model(s) ' , '"),
        (["fidelity", "--models", "resnet50"], "fidelity ranks models, it needs at least two"),
        (["budget", "--models", "resnet50"], "budget ranks models, it needs at least two"),
    ],
)
def test_bad_models_are_refused_before_anything_runs(tmp_path, capsys, argv, named):
    assert main(["study", *argv, "--out", str(tmp_path)]) == 2
    assert f"bench study: error: --models: {named}" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no report written


def test_the_commands_help_names_each_studys_own_models(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "500")  # argparse breaks a word longer than the width
    assert main(["study", "--help"]) == 0
    shown = " ".join(capsys.readouterr().out.split())
    for name, study in studies.STUDIES.items():
        assert f"{name} {','.join(study.models)}" in shown


# --------------------------------------------------------------------------- smoke scale

SMOKE_EPOCHS = 2  # the smoke profile's budget, without a stopping rule
PRECISION_MODELS = ("resnet50",)  # the study's models at smoke scale
#: The budget study's at smoke scale: three, so that the two rankings can disagree in part; the
#: cheapest of the frame models and TDL (the study's own four cost twice the training).
FIDELITY_MODELS = ("resnet50", "vgg19", "tdl_full")
PRECISION_ROW = re.compile(
    r"^\| (\w+) \| (-?[\d.]+) ± ([\d.]+) \| (-?[\d.]+) \| ([+-][\d.]+) \| (yes|no) \|"
)


@pytest.fixture(scope="module")
def smoke_studies(module_trained_store):
    """`studies.py precision --seeds 2` and `budget --factor 2` on the smoke profile (the
    least each accepts that still has a std and a longer budget), one store for both: a copy
    of the trained smoke store, whose Table 1 runs at seed 0 (fp32, the smoke budget) are
    the studies' own short fp32 runs, found and reused by the run cache."""
    store = module_trained_store
    out = store / "results"
    client = MlflowClient()
    experiment = client.get_experiment_by_name("visforce-smoke")
    before = {r.info.run_id for r in client.search_runs([experiment.experiment_id])}
    # precision side by side (the default: one job per core), budget in this process.
    # resnet50 alone for precision: on a CPU without native bf16 a bf16 step of the 3-D
    # models costs 5-30x its fp32 step, minutes per smoke run.
    precision = ["precision", "--seeds", "2", "--models", ",".join(PRECISION_MODELS)]
    budget = ["budget", "--factor", "2", "--jobs", "1", "--models", ",".join(FIDELITY_MODELS)]
    # Each study runs in this process as `bench study ...` runs it (its process is not what
    # is tested; the precision study's local jobs have their own).
    for argv in (precision, budget):
        assert main(["study", *argv, "--profile", "smoke", "--out", str(out)]) == 0
    runs = client.search_runs([experiment.experiment_id])
    return SimpleNamespace(
        precision=(out / "smoke" / "precision.md").read_text(),
        budget=(out / "smoke" / "budget.md").read_text(),
        folder=out / "smoke",
        runs=runs,
        new=[r for r in runs if r.info.run_id not in before],
    )


def _r2(model: str, seeds, **sets) -> list[float]:
    """test_r2 of the FINISHED run of `model` at smoke with `sets`, per seed: found by its
    configuration, as the studies find theirs (the store holds every smoke table's runs)."""
    from bench.lifecycle import harness, identity

    configs = [harness.resolve_config(model, profile="smoke", seed=s, sets=sets) for s in seeds]
    found = [identity.find_run(config) for config in configs]
    assert all(found), f"{model} {sets}: no FINISHED run for some of seeds {list(seeds)}"
    return [run.data.metrics["test_r2"] for run in found]


@pytest.mark.slow
def test_the_precision_report_applies_the_rule_to_its_runs(smoke_studies):
    assert {r.info.status for r in smoke_studies.runs} == {"FINISHED"}
    # Trained here: resnet50 x 2 precisions x 2 seeds but its fp32 seed 0 (a Table 1 run),
    # and the budget study's 3 long runs; its 3 runs at the smoke budget are Table 1's, reused.
    assert len(smoke_studies.new) == 2 * 2 - 1 + 3
    trained = sorted((r.data.tags["bench.model"], r.data.params["amp"], r.data.params["seed"],
                      r.data.params["epochs"]) for r in smoke_studies.new)  # fmt: skip
    long = str(2 * SMOKE_EPOCHS)
    assert trained == sorted([("resnet50", "off", "1", str(SMOKE_EPOCHS)),
                              ("resnet50", "bf16", "0", str(SMOKE_EPOCHS)),
                              ("resnet50", "bf16", "1", str(SMOKE_EPOCHS)),
                              *((m, "off", "0", long) for m in FIDELITY_MODELS)])  # fmt: skip
    rows = {}
    for line in smoke_studies.precision.splitlines():
        found = PRECISION_ROW.match(line)
        if found:
            rows[found.group(1)] = found.groups()[1:]
    assert list(rows) == list(PRECISION_MODELS)
    r2 = {}
    for model, (m32, s32, m16, diff, within) in rows.items():
        r2[model] = (_r2(model, (0, 1), amp="off"), _r2(model, (0, 1), amp="bf16"))
        fp32, bf16 = r2[model]
        assert len(fp32) == len(bf16) == 2
        assert m32 == f"{statistics.fmean(fp32):.4f}" and s32 == f"{statistics.stdev(fp32):.4f}"
        assert m16 == f"{statistics.fmean(bf16):.4f}"
        assert diff == f"{statistics.fmean(bf16) - statistics.fmean(fp32):+.4f}"
        assert within == ("yes" if studies.within_one_std(fp32, bf16) else "no")
    # The speed of each precision on this CPU, measured before training, decides first.
    faster = re.search(r"bf16 faster than fp32 for every model: \*\*(yes|no)\*\*",
                       smoke_studies.precision).group(1) == "yes"  # fmt: skip
    speed = re.findall(r"^\| (\w+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|$",
                       smoke_studies.precision, flags=re.M)  # fmt: skip
    assert [row[0] for row in speed] == list(PRECISION_MODELS)
    for _, fp32_s, bf16_s, ratio, _ in speed:
        # The steps are shown to the millisecond: their ratio agrees to within that rounding.
        assert float(ratio) == pytest.approx(float(bf16_s) / float(fp32_s), rel=0.05)
    assert faster == all(float(b) < float(f) for _, f, b, _, _ in speed)
    verdict = "keep bf16" if faster and studies.keeps_bf16(r2) else "train in fp32"
    why = "bf16 is slower than fp32 on this CPU" if not faster else "the accuracy rule"
    assert f"**{verdict}** ({why}; the profile now uses `amp=off`)" in smoke_studies.precision


@pytest.mark.slow
def test_each_report_names_its_runs_in_a_csv_that_the_export_reads(smoke_studies):
    from bench.store.runs_io import table_run_ids

    for study in ("precision", "budget"):
        listed = re.findall(r"\| ([0-9a-f]{32}) \|$", getattr(smoke_studies, study), flags=re.M)
        assert len(listed) == {"precision": 2 * 2, "budget": 2 * 3}[study]
        named = table_run_ids(smoke_studies.folder, [study])  # what `bench runs export` reads
        assert list(named) == listed
        assert {r.info.run_id for r in smoke_studies.runs} >= set(listed)


@pytest.mark.slow
def test_the_budget_report_ranks_both_budgets_and_compares_them(smoke_studies):
    models = FIDELITY_MODELS
    # Seed 0 at the smoke budget (fp32, the profile's precision) and at twice it, without
    # a stopping rule (the study's settings).
    short, long = (
        {m: _r2(m, (0,), **sets) for m in models}
        for sets in ({}, {"epochs": 2 * SMOKE_EPOCHS, "patience": 0})
    )
    assert all(len(short[m]) == len(long[m]) == 1 for m in models)
    rank_short = sorted(models, key=lambda m: -short[m][0])
    rank_long = sorted(models, key=lambda m: -long[m][0])
    for m in models:
        row = (f"| {m} | {short[m][0]:.4f} | {SMOKE_EPOCHS} | {rank_short.index(m) + 1} | "
               f"{long[m][0]:.4f} | {2 * SMOKE_EPOCHS} | {rank_long.index(m) + 1} |")  # fmt: skip
        assert row in smoke_studies.budget
    tau = ranking.kendall_tau(rank_short, rank_long)
    assert f"Kendall's tau between the two rankings: **{tau:+.3f}**" in smoke_studies.budget


# --------------------------------------------------------------------------- convergence

#: Test R2 per seed (0, 1) of three models, worked by hand below.
QUICK = {"a": [0.8, 0.6], "b": [0.5, 0.7], "c": [0.1, 0.3]}
CONVERGED = {"a": [0.9, 0.9], "b": [0.95, 0.75], "c": [0.2, 0.4]}
WIDER = {"a": [0.5, 0.5], "b": [0.7, 0.7], "c": [0.0, 0.0]}


def test_compare_rankings_by_hand():
    c = ranking.compare_rankings(QUICK, CONVERGED)
    # seed 0: a > b > c against b > a > c; seed 1: b > a > c against a > b > c: one pair of
    # three swapped each time, (2 - 1) / 3. Means: a 0.7 > b 0.6 > c 0.2 against 0.9 > 0.85
    # > 0.3, the same order.
    assert c["per_seed"] == pytest.approx([1 / 3, 1 / 3])
    assert c["means"] == pytest.approx(1.0)
    assert c["gaps"] == pytest.approx({"a": 0.2, "b": 0.25, "c": 0.1})
    assert c["spread"]["a"] == pytest.approx(math.sqrt(0.02))  # stdev of 0.8 and 0.6
    assert c["flips"] == []
    w = ranking.compare_rankings(QUICK, WIDER)
    # seed 0: a > b > c against b > a > c (1/3); seed 1: b > a > c against the same (1.0).
    assert w["per_seed"] == pytest.approx([1 / 3, 1.0])
    assert w["means"] == pytest.approx(1 / 3)
    ((above, below, distance),) = w["flips"]
    # a's quick mean 0.7 over b's 0.6, in seed spreads of sqrt(0.02) each: 0.1 / 0.1414.
    assert (above, below) == ("a", "b") and distance == pytest.approx(0.1 / math.sqrt(0.02))
    assert w["gaps"] == pytest.approx({"a": -0.2, "b": 0.1, "c": -0.2})


def test_scores_tau_counts_a_tie_as_neither_concordant_nor_discordant():
    # x = (0.7, 0.6, 0.2), y = (0.9, 0.9, 0.3): (a, b) tied in y; (a, c), (b, c) concordant.
    # tau-b = (2 - 0) / sqrt(3 * 2)
    tau = ranking.scores_tau({"a": 0.7, "b": 0.6, "c": 0.2}, {"a": 0.9, "b": 0.9, "c": 0.3})
    assert tau == pytest.approx(2 / math.sqrt(6))
    with pytest.raises(ValueError, match="two scorings of the same models"):
        ranking.scores_tau({"a": 1.0, "b": 0.0}, {"a": 1.0, "c": 0.0})


def test_convergence_lines_name_each_reference_its_taus_goal_and_flips():
    lines = studies.convergence_lines("quick", QUICK, {"converged": CONVERGED, "width 0.25": WIDER})
    text = "\n".join(lines)
    assert (
        lines[0] == "| Model | R2 quick (mean ± std) | R2 converged | gap | R2 width 0.25 | gap |"
    )
    assert "| a | 0.7000 ± 0.1414 | 0.9000 | +0.2000 | 0.5000 | -0.2000 |" in text
    assert (
        "Against converged: Kendall's tau (scipy.stats.kendalltau) seed 0 +0.333, seed 1 "
        "+0.333; on the seeds' means **+1.000**; goal tau >= 0.67: not met."
    ) in text
    assert "Against width 0.25:" in text and "means **+0.333**" in text
    assert "Pairs whose order flips (" in text and "a > b (0.71)" in text
    assert "No pair's order flips on the seeds' means." in text  # the converged side


def test_convergence_asks_for_every_side_seed_and_model_and_reports_them(monkeypatch):
    asked = []

    def fake_train_all(profile, wanted, jobs):
        asked.extend(wanted)
        scores = {"quick": QUICK, "converged": CONVERGED, "wide": WIDER}
        out = []
        for model, seed, sets in wanted:
            side = "converged" if "budgets" in sets else "wide" if "width" in sets else "quick"
            stopped = "rule" if side == "converged" and model != "c" else "budget"
            out.append({"test_r2": scores[side][model][seed], "epochs_trained": 7.0,
                        "epoch_minutes": 2.5,
                        "run_id": f"{side}-{model}-{seed}", "params": {"epochs": "x", "width": "y"},
                        "sets": dict(sets),
                        "tags": {"bench.model": model, "bench.seed": str(seed),
                                 "bench.stopped_by": stopped}})  # fmt: skip
        return out

    monkeypatch.setattr(studies, "train_all", fake_train_all)
    lines, rows = studies.convergence("quick", 2, 1, ("a", "b", "c"))
    assert len(asked) == 3 * 2 * 3  # sides x seeds x models
    assert {tuple(sorted(s.items())) for _, _, s in asked} == {
        (),
        (("budgets", "6,12,24,48,96"), ("epochs", 96)),  # the certified reference
        (("width", 0.25),),
    }
    text = "\n".join(lines)
    assert "converged: the certified reference {'epochs': 96, 'budgets': '6,12,24,48,96'}" in text
    assert "means **+1.000**" in text and "a > b (0.71)" in text
    assert "converged-a-1" in text  # every run listed with its id
    # ... and in the rows of fidelity.csv, whose run_ids `bench runs export` reads.
    assert [r["run_ids"] for r in rows] == [f"{side}-{m}-{s}" for side in ("quick", "converged",
                                            "wide") for m in "abc" for s in (0, 1)]  # fmt: skip
    assert rows[6] == {"run": "a epochs=x width=y", "model": "a", "seed": "0",
                       "sets": '{"budgets": "6,12,24,48,96", "epochs": 96}', "test_r2": 0.9,
                       "epochs_trained": "7", "stopped_by": "rule", "epoch_minutes": "2.5",
                       "config_hash": "?", "code_versions": "", "data_hashes": "",
                       "cpu_kernels": "", "run_ids": "converged-a-0"}  # fmt: skip
    assert "| a epochs=x width=y | 0 | 0.9000 | 7 | rule | 2.5 | ? | converged-a-0 |" in text


def test_epoch_minutes_count_each_epoch_once_across_the_sittings_of_a_continued_run():
    class Metric:
        def __init__(self, step, value):
            self.step, self.value = step, value

    class Client:
        def get_metric_history(self, run_id, key):
            assert (run_id, key) == ("r1", "epoch_seconds")
            # Epoch 1 logged twice: cut off after logging, then redone by the continuation.
            return [Metric(0, 30.0), Metric(1, 45.0), Metric(1, 60.0), Metric(2, 90.0)]

    assert studies._epoch_minutes(Client(), "r1") == (30 + 60 + 90) / 60


@pytest.mark.slow
def test_check_says_each_committed_run_is_current_and_names_a_stale_one(smoke_studies, capsys):
    out = smoke_studies.folder.parent
    assert main(["study", "budget", "--profile", "smoke", "--out", str(out), "--check"]) == 0
    said = capsys.readouterr().out.splitlines()
    assert said[0] == f"{smoke_studies.folder / 'budget.csv'}:"
    assert len(said) == 1 + 2 * 3 and all(line.endswith(": current") for line in said[1:])
    # A run whose committed code fingerprint and hash are not what the code gives now.
    path = smoke_studies.folder / "budget.csv"
    original = path.read_text()
    rows = list(csv.DictReader(original.splitlines()))
    rows[0]["config_hash"], rows[0]["code_versions"] = "0" * 20, "feedfeedfeedfeed"
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    try:
        assert main(["study", "budget", "--profile", "smoke", "--out", str(out), "--check"]) == 1
        line = capsys.readouterr().out.splitlines()[1]
        assert (
            line.startswith("  line 2 (") and ": stale (code fingerprint changed (feedfeed" in line
        )
    finally:
        path.write_text(original)
