"""The tuning procedure (bench.recipe.tuning, bench.tables.tuning_study): the choice rule and
the tuned file by hand, the tuned values in resolution (defaults, `--set`, run names, resume
commands, hashes), the paper's setting as a table variant, and a smoke sweep of two models
(slow) whose choice, tuned file and check are read back."""

from __future__ import annotations

import csv
import math
import re

import pytest

from bench.cli import main
from bench.lifecycle import resolve
from bench.lifecycle.describe import run_name
from bench.recipe import tuning
from bench.recipe.config import PROFILES, config_hash
from bench.tables import tuning_study
from bench.tables.declarations import TABLES, at_setting

LOW, MID, PAPER = (("lr", 1e-4),), (("lr", 3e-4),), (("lr", 1e-3),)


@pytest.fixture
def tuned_file(tmp_path, monkeypatch):
    """A tuned file of the test's own, named by VISFORCE_TUNED (not yet written)."""
    path = tmp_path / "tuned.toml"
    monkeypatch.setenv(tuning.TUNED_ENV, str(path))
    return path


# --------------------------------------------------------------------------- the rule


def test_the_rule_takes_the_highest_mean_over_the_seeds():
    # 1e-4: (0.9 + 0.1) / 2 = 0.5; 3e-4: (0.6 + 0.5) / 2 = 0.55; 1e-3: 0.2. The best single
    # seed (1e-4's 0.9) does not decide: the mean does.
    choice = tuning.choose({LOW: [0.9, 0.1], MID: [0.6, 0.5], PAPER: [0.2, 0.2]}, {"lr": 1e-3})
    assert choice.candidate == MID and choice.values == {"lr": 3e-4}
    assert choice.mean == pytest.approx(0.55)
    assert choice.means[LOW] == pytest.approx(0.5) and choice.reason({"lr": 1e-3}) == (
        "highest mean validation score"
    )


def test_a_tie_goes_to_the_candidate_nearest_the_papers_value():
    paper = {"lr": 1e-3}
    # |log10(1e-4 / 1e-3)| = 1, |log10(3e-4 / 1e-3)| = 0.5229: 3e-4 is nearer than 1e-4.
    assert tuning.distance(LOW, paper) == pytest.approx(1.0)
    assert tuning.distance(MID, paper) == pytest.approx(math.log10(10 / 3))
    assert tuning.choose({LOW: [0.5], MID: [0.5], PAPER: [0.1]}, paper).candidate == MID
    both = tuning.choose({LOW: [0.5], MID: [0.2], PAPER: [0.5 - 1e-13]}, paper)  # within TIE
    assert both.candidate == PAPER and both.tied == (LOW, PAPER)
    assert both.reason(paper) == "tie of lr=0.0001, lr=0.001: nearest the paper's lr=0.001"
    # 1e-12 apart is no longer a tie: the higher mean wins however far from the paper.
    assert tuning.choose({LOW: [0.5], PAPER: [0.5 - 2e-12]}, paper).candidate == LOW


def test_a_candidate_without_a_finite_score_is_never_chosen():
    assert tuning.mean_score([0.4, float("nan")]) != tuning.mean_score([0.4, float("nan")])
    assert tuning.choose({LOW: [float("nan")], MID: [-3.0]}, {"lr": 1e-3}).candidate == MID
    with pytest.raises(ValueError, match="no candidate has a finite validation score"):
        tuning.choose({LOW: [float("nan")], MID: [float("inf")]}, {"lr": 1e-3})


def test_a_collapsed_candidate_is_never_chosen_while_another_learns():
    paper = {"lr": 1e-3}
    # VGG19 at quick: 1e-3 collapsed; suppose its constant scored 0.9, above 1e-4's 0.7257.
    choice = tuning.choose({LOW: [0.7257], MID: [-0.3458], PAPER: [0.9]}, paper, [MID, PAPER])
    assert choice.candidate == LOW and choice.mean == 0.7257
    assert choice.collapsed == (MID, PAPER) and not choice.all_collapsed
    assert choice.reason(paper) == ("highest mean validation score among the candidates that "
                                    "learn (lr=0.0003, lr=0.001 collapsed)")  # fmt: skip
    # Every candidate collapsed (VGG19 + LSTM at quick): the paper's value is kept, not the
    # constant nearest R2 0 (1e-3's -0.00003 here, but 3e-4 at -0.0024 would lose as well).
    every = tuning.choose({LOW: [-0.0119], MID: [0.0], PAPER: [-0.00003]}, paper,
                          [LOW, MID, PAPER])  # fmt: skip
    assert every.candidate == PAPER and every.all_collapsed and every.mean == -0.00003
    assert every.reason(paper) == ("every candidate collapsed (constant validation "
                                   "predictions): the one nearest the paper's lr=0.001 kept")  # fmt: skip
    # Without the paper's value among them: the nearest, 3e-4 (0.52 decades against 1).
    assert tuning.choose({LOW: [0.0], MID: [-0.5]}, paper, [LOW, MID]).candidate == MID
    # A learning candidate without a finite score leaves nothing to choose by.
    with pytest.raises(ValueError, match="no candidate has a finite validation score"):
        tuning.choose({LOW: [float("nan")], MID: [0.5]}, paper, [MID])


def test_a_run_collapsed_on_validation_by_its_spread_at_its_best_epoch():
    # val_pred_spread per epoch: 0.5, then 0.004 (below COLLAPSE_SPREAD 0.01), then 0.2.
    client = _Client({"r": {"val_pred_spread": [(0, 0.5), (1, 0.004), (2, 0.2)]}})
    verdict = [tuning_study.collapsed_on_validation(client, {"store_id": "r", "best_epoch": b})
               for b in (0.0, 1.0, 2.0, -1.0)]  # fmt: skip
    assert verdict == [False, True, False, False]  # no improving epoch: no evidence
    assert not tuning_study.collapsed_on_validation(_Client({"r": {}}),
                                                    {"store_id": "r", "best_epoch": 1.0})  # fmt: skip


def test_the_procedure_is_data_and_another_setting_is_added_by_data():
    assert tuning.PROCEDURE.settings == {"lr": (1e-4, 3e-4, 1e-3)}
    assert tuning.PROCEDURE.candidates() == [LOW, MID, PAPER]
    assert tuning.PROCEDURE.seeds == (0,) and tuning.PROCEDURE.paper == {"lr": 1e-3}
    two = tuning.Procedure({"lr": (1e-4, 1e-3), "weight_decay": (0.0, 0.01)}, (0, 1),
                           {"lr": 1e-3, "weight_decay": 0.0})  # fmt: skip
    tuning.check_procedure(two)
    assert two.candidates() == [
        (("lr", 1e-4), ("weight_decay", 0.0)), (("lr", 1e-4), ("weight_decay", 0.01)),
        (("lr", 1e-3), ("weight_decay", 0.0)), (("lr", 1e-3), ("weight_decay", 0.01)),
    ]  # fmt: skip
    # weight decay 0.01 against the paper's 0.0 is 1 apart (not two positive numbers).
    assert tuning.distance((("lr", 1e-3), ("weight_decay", 0.01)), two.paper) == 1.0
    with pytest.raises(ValueError, match="epochs is not tunable"):  # the shared budget
        tuning.check_procedure(tuning.Procedure({"epochs": (2, 4)}, (0,), {"epochs": 2}))
    with pytest.raises(ValueError, match=r"tuning procedure: lr must be a finite number > 0"):
        tuning.check_procedure(tuning.Procedure({"lr": (1e-3, -1.0)}, (0,), {"lr": 1e-3}))
    with pytest.raises(ValueError, match="seeds must be integers >= 0"):
        tuning.check_procedure(tuning.Procedure({"lr": (1e-3,)}, (), {"lr": 1e-3}))


def test_the_budget_is_the_procedures_where_it_declares_one():
    # quick's is declared (12 epochs), so choosing quick's own budget again later leaves the
    # sweep's runs as they are; smoke is not named and trains at its own 2 epochs.
    assert tuning.PROCEDURE.budget("quick") == 12
    assert tuning.PROCEDURE.budget("smoke") == 2
    moved = tuning.Procedure({"lr": (1e-3,)}, (0,), {"lr": 1e-3}, epochs={"smoke": 5})
    assert (moved.budget("smoke"), moved.budget("quick")) == (5, 12)
    for bad in ({"quick": 0}, {"quick": 2.5}, {"nightly": 4}):
        with pytest.raises(ValueError, match="epochs must map profiles"):
            tuning.check_procedure(tuning.Procedure({"lr": (1e-3,)}, (0,), {"lr": 1e-3},
                                                    epochs=bad))  # fmt: skip


def test_the_default_models_are_those_of_tables_1_and_2():
    """Table 2's three 3-D models are tuned too: each appears once, after Table 1's models."""
    assert tuning_study.default_models() == (
        "vgg19",
        "resnet50",
        "vgg19_lstm",
        "resnet50_lstm",
        "c3d_attention_lstm",
        "tdl_full",
        "tdl_simplified",
        "c3d_densenet3d",
        "t3d_efficientnet_b0",
        "t3d_resnet50",
    )


class _Metric:
    def __init__(self, step, value):
        self.step, self.value = step, value


class _Client:
    """The metric history of runs, as MlflowClient.get_metric_history gives it."""

    def __init__(self, history):
        self.history = history

    def get_metric_history(self, run_id, key):
        return [_Metric(s, v) for s, v in self.history[run_id].get(key, [])]


def test_a_runs_score_is_its_validation_r2_at_its_best_epoch():
    # Epoch 1 kept the weights (lowest validation MSE); the last epoch's val_r2 is not it. A
    # continued run logged epoch 1 twice: the later value counts.
    client = _Client({"r": {"val_r2": [(0, 0.1), (1, 0.3), (1, 0.35), (2, 0.2)]}})
    assert tuning_study.validation_score(client, {"store_id": "r", "best_epoch": 1.0},
                                         "val_r2") == 0.35  # fmt: skip
    for run in ({"store_id": "r", "best_epoch": -1.0}, {"store_id": "r"},
                {"store_id": "r", "best_epoch": 5.0}):  # fmt: skip
        assert math.isnan(tuning_study.validation_score(client, run, "val_r2"))


def test_the_sweep_chooses_on_validation_where_test_disagrees(monkeypatch):
    # Hand-made runs: by test R2, a would take 1e-4 (0.9) and b 1e-3 (0.8); by validation R2
    # a's best is 1e-3 (0.7), but it collapsed on validation (spread 0.002), so a takes 3e-4
    # (0.2); b takes 3e-4 (0.6). The choice and the CSV follow validation.
    val = {("a", 1e-4): 0.1, ("a", 3e-4): 0.2, ("a", 1e-3): 0.7,
           ("b", 1e-4): 0.3, ("b", 3e-4): 0.6, ("b", 1e-3): 0.5}  # fmt: skip
    test = {("a", 1e-4): 0.9, ("a", 3e-4): 0.3, ("a", 1e-3): 0.2,
            ("b", 1e-4): 0.1, ("b", 3e-4): 0.2, ("b", 1e-3): 0.8}  # fmt: skip

    def train_all(profile, wanted, jobs):
        assert profile == "smoke" and jobs == 1
        assert {s["epochs"] for _, _, s in wanted} == {2}  # the budget is set on every run
        return [{"run_id": f"{m}{s['lr']}", "store_id": f"{m}{s['lr']}", "best_epoch": 1.0,
                 "test_r2": test[m, s["lr"]], "sets": s, "params": {}, "epochs_trained": 2.0,
                 "tags": {"bench.model": m, "bench.seed": str(seed)}} for m, seed, s in wanted]  # fmt: skip

    import mlflow

    monkeypatch.setattr(tuning_study.studies, "train_all", train_all)
    monkeypatch.setattr(mlflow, "MlflowClient", lambda: None)  # no store is read

    def logged(client, run, metric):
        key = run["tags"]["bench.model"], run["sets"]["lr"]
        if metric == "val_pred_spread":
            return 0.002 if key == ("a", 1e-3) else 0.8
        return val[key]

    monkeypatch.setattr(tuning_study, "validation_score", logged)
    result = tuning_study.sweep("smoke", ("a", "b"), (0,), 1)
    assert {m: c.values for m, c in result.choices.items()} == {"a": {"lr": 3e-4},
                                                                "b": {"lr": 3e-4}}  # fmt: skip
    rows = tuning_study.csv_rows(result)
    assert [(r["model"], r["lr"], r["collapsed"], r["chosen"]) for r in rows] == [
        ("a", 1e-4, "", ""), ("a", 3e-4, "", "yes"), ("a", 1e-3, "yes", ""),
        ("b", 1e-4, "", ""), ("b", 3e-4, "", "yes"), ("b", 1e-3, "", ""),
    ]  # fmt: skip
    assert [float(r["test_r2_not_used"]) for r in rows] == [0.9, 0.3, 0.2, 0.1, 0.2, 0.8]
    entries = tuning_study.tuned_entries(result)
    assert entries["b"] == tuning.TunedEntry({"lr": 3e-4}, ("b0.0003",), 0.6)


# --------------------------------------------------------------------------- the tuned file

GOOD = """\
[smoke.vgg19]
lr = 0.0001
score = 0.8
runs = ["0123456789abcdef0123456789abcdef"]

[quick.resnet50]
lr = 3e-4
"""


def test_a_tuned_file_reads_as_profile_model_settings(tmp_path):
    path = tmp_path / "tuned.toml"
    path.write_text(GOOD)
    found = tuning.load_tuned(path)
    assert found == {
        "smoke": {"vgg19": tuning.TunedEntry({"lr": 1e-4}, ("0123456789abcdef0123456789abcdef",),
                                             0.8)},
        "quick": {"resnet50": tuning.TunedEntry({"lr": 3e-4})},
    }  # fmt: skip
    assert tuning.tuned_values("smoke", "vgg19", path) == {"lr": 1e-4}
    assert tuning.tuned_values("smoke", "resnet50", path) == {}  # none chosen: the profile's
    assert tuning.tuned_values("paper", "vgg19", path) == {}
    assert tuning.load_tuned(tmp_path / "absent.toml") == {}  # nothing chosen yet


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[smoke.vgg19]\nlr = 0.0001\nlr = 0.001\n", r"not valid TOML: .*line 3"),
        ("[fast.vgg19]\nlr = 0.0001\n", r"\[fast\]: unknown profile; known: smoke, quick, paper"),
        ("[smoke]\nvgg19 = 0.0001\n", r"\[smoke\.vgg19\]: expected a table of settings"),
        ("[smoke.vgg19]\nmomentum = 0.9\n", r"smoke\.vgg19\.momentum: not a tunable setting"),
        ("[smoke.vgg19]\nepochs = 4\n", r"smoke\.vgg19\.epochs: not a tunable setting"),
        ("[smoke.vgg19]\nlr = -1\n", r"smoke\.vgg19\.lr must be a finite number > 0, got -1"),
        (
            '[smoke.vgg19]\nlr = "fast"\n',
            r"smoke\.vgg19\.lr must be a finite number > 0, got 'fast'",
        ),
        ('[smoke.vgg19]\nlr = 0.001\nruns = "abc"\n', r"smoke\.vgg19\.runs: expected a list"),
        ("[smoke.vgg19]\nlr = 0.001\nscore = true\n", r"smoke\.vgg19\.score: expected a number"),
    ],
)
def test_a_malformed_tuned_file_is_refused_naming_file_and_key(tmp_path, text, named):
    path = tmp_path / "tuned.toml"
    path.write_text(text)
    with pytest.raises(tuning.TunedFileError, match=re.escape(str(path)) + ": .*" + named):
        tuning.load_tuned(path)


def test_writing_a_profile_keeps_the_others_and_reads_back(tmp_path):
    path = tmp_path / "tuned.toml"
    tuning.write_tuned("smoke", {"vgg19": tuning.TunedEntry({"lr": 1e-4}, ("r1",), -0.25)}, path)
    tuning.write_tuned("quick", {"vgg19": tuning.TunedEntry({"lr": 3e-4}, ("r2", "r3"))}, path)
    tuning.write_tuned("smoke", {"resnet50": tuning.TunedEntry({"lr": 1e-3}, ("r4",))}, path)
    assert tuning.load_tuned(path) == {
        "smoke": {"vgg19": tuning.TunedEntry({"lr": 1e-4}, ("r1",), -0.25),
                  "resnet50": tuning.TunedEntry({"lr": 1e-3}, ("r4",))},
        "quick": {"vgg19": tuning.TunedEntry({"lr": 3e-4}, ("r2", "r3"))},
    }  # fmt: skip
    text = path.read_text()
    assert text.startswith(tuning.HEADER)
    assert '[smoke.resnet50]\nlr = 0.001\nruns = ["r4"]\n' in text
    # The same model again: its entry replaced, not doubled.
    tuning.write_tuned("smoke", {"vgg19": tuning.TunedEntry({"lr": 1e-3}, ("r5",))}, path)
    assert tuning.tuned_values("smoke", "vgg19", path) == {"lr": 1e-3}
    assert path.read_text().count("[smoke.vgg19]") == 1
    path.write_text("[smoke.vgg19]\nlr = oops\n")  # a malformed file is not overwritten
    with pytest.raises(tuning.TunedFileError, match="not valid TOML"):
        tuning.write_tuned("smoke", {"vgg19": tuning.TunedEntry({"lr": 1e-3})}, path)
    assert path.read_text() == "[smoke.vgg19]\nlr = oops\n"


def test_the_committed_tuned_file_is_the_default_and_reads(monkeypatch, tmp_path):
    monkeypatch.delenv(tuning.TUNED_ENV, raising=False)
    assert tuning.tuned_path() == tuning.TUNED_FILE
    assert tuning.TUNED_FILE.name == "tuned.toml" and tuning.TUNED_FILE.is_file()
    tuning.load_tuned()  # well formed (profiles, models and values all checked)
    monkeypatch.setenv(tuning.TUNED_ENV, str(tmp_path / "mine.toml"))
    assert tuning.tuned_path() == tmp_path / "mine.toml"


# --------------------------------------------------------------------------- resolution


def test_a_tuned_value_is_the_models_default_below_set(tuned_file):
    tuning.write_tuned("smoke", {"vgg19": tuning.TunedEntry({"lr": 1e-4}, ("r",))}, tuned_file)
    tuned = resolve.resolve_config("vgg19", profile="smoke")
    assert tuned.lr == 1e-4
    assert resolve.resolve_config("vgg19", profile="smoke", sets={"lr": 1e-3}).lr == 1e-3
    assert resolve.resolve_config("resnet50", profile="smoke").lr == 1e-3  # none: the profile's
    assert resolve.resolve_config("vgg19", profile="quick").lr == 1e-3  # another profile
    # The run's name and resume command compare with the same base: no spurious --set lr.
    assert resolve.changed_settings(tuned, ["lr", "epochs"]) == {}
    assert "lr" not in run_name(tuned)
    command = resolve.resume_command(tuned, "RUN")
    assert "--set" not in command and command.endswith("--seed 0 --resume RUN")
    at_paper = resolve.resolve_config("vgg19", profile="smoke", sets={"lr": 1e-3})
    assert "--set lr=0.001" in resolve.resume_command(at_paper, "RUN")
    assert "lr=0.001" in run_name(at_paper)


def test_a_tuned_value_enters_the_hash_as_the_same_value_set_by_hand(tuned_file):
    by_hand = resolve.resolve_config("vgg19", profile="smoke", sets={"lr": 1e-4})
    untuned = resolve.resolve_config("vgg19", profile="smoke")
    tuning.write_tuned("smoke", {"vgg19": tuning.TunedEntry({"lr": 1e-4})}, tuned_file)
    tuned = resolve.resolve_config("vgg19", profile="smoke")
    assert tuned == by_hand  # the same RunConfig: the sweep's run is the tuned run
    ids = {"data_hash": "d" * 64, "code": "c" * 16}
    assert config_hash(tuned, **ids) == config_hash(by_hand, **ids)
    assert config_hash(tuned, **ids) != config_hash(untuned, **ids)


def test_a_malformed_tuned_file_stops_resolution_and_bench_run(tuned_file, capsys):
    tuned_file.write_text("[smoke.vgg19]\nlr = 0\n")
    with pytest.raises(ValueError, match=re.escape(f"{tuned_file}: smoke.vgg19.lr must be")):
        resolve.resolve_config("resnet50", profile="smoke")
    assert main(["run", "--model", "vgg19", "--profile", "smoke"]) == 2
    assert f"{tuned_file}: smoke.vgg19.lr must be a finite number > 0, got 0" in (
        capsys.readouterr().err
    )


# --------------------------------------------------------------------------- table variants


def test_the_papers_setting_is_a_variant_of_every_row(tuned_file):
    table = TABLES["1"]
    paper = at_setting(table, "paper", "smoke")
    assert paper.file_stem == "table1_paper_setting" and paper.number == "1"
    assert [r.key for r in paper.rows] == [r.key for r in table.rows]
    assert all(dict(r.sets)["lr"] == 1e-3 for r in paper.rows)
    assert dict(paper.row("f").sets) == {"lr": 1e-3, "train_fraction": 0.1}  # its own kept
    assert paper.row("i").window == 16
    assert paper.caption.endswith("Every row at the paper's setting (lr=0.001).")
    assert any(n.startswith("Setting: the paper's, lr=0.001 for every row") for n in paper.notes)
    # Rows declared from one another stay one configuration at the paper's setting.
    t2 = at_setting(TABLES["2"], "paper", "smoke")
    assert t2.row("tdl_full").sets == paper.row("g").sets
    # Tuned, nothing chosen: the table as declared; something chosen: a note names it.
    assert at_setting(table, "tuned", "smoke") is table
    tuning.write_tuned("smoke", {"vgg19": tuning.TunedEntry({"lr": 1e-4})}, tuned_file)
    tuned = at_setting(table, "tuned", "smoke")
    assert tuned.rows == table.rows and tuned.file_stem is None
    assert "vgg19 lr=0.0001; the other models at the profile's" in tuned.notes[-1]
    assert at_setting(table, "tuned", "quick") is table
    with pytest.raises(ValueError, match="--setting: expected one of tuned, paper"):
        at_setting(table, "best", "smoke")
    # At the paper's setting a row of an untuned model is its tuned row's configuration (the
    # same run); a tuned model's row is another configuration.
    smoke = PROFILES["smoke"]
    for key, same in (("b", True), ("a", False)):
        row = table.row(key)
        configs = [resolve.resolve_config(row.model, profile="smoke", sets=r.run_sets(smoke))
                   for r in (row, paper.row(key))]  # fmt: skip
        assert (configs[0] == configs[1]) is same


# --------------------------------------------------------------------------- smoke scale

#: Two models at the three lr candidates, seed 0, the smoke budget: six runs.
SWEEP_MODELS = ("resnet50", "vgg19")


@pytest.fixture(scope="module")
def smoke_sweep(module_store):
    """`bench study tuning --profile smoke --models resnet50,vgg19 --jobs 1` in a store of
    its own, writing a tuned file of its own (VISFORCE_TUNED)."""
    mp = pytest.MonkeyPatch()
    tuned = module_store / "tuned.toml"
    mp.setenv(tuning.TUNED_ENV, str(tuned))
    out = module_store / "results"
    argv = ["study", "tuning", "--profile", "smoke", "--models", ",".join(SWEEP_MODELS),
            "--jobs", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    with (out / "smoke" / "tuning.csv").open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    yield {"out": out, "tuned": tuned, "rows": rows,
           "md": (out / "smoke" / "tuning.md").read_text()}  # fmt: skip
    mp.undo()


def _chosen(rows: list[dict]) -> dict[str, dict]:
    return {r["model"]: r for r in rows if r["chosen"] == "yes"}


@pytest.mark.slow
def test_the_sweep_chooses_each_models_best_validation_score(smoke_sweep):
    from mlflow.tracking import MlflowClient

    rows = smoke_sweep["rows"]
    assert [(r["model"], float(r["lr"]), r["seed"]) for r in rows] == [
        (m, lr, "0") for m in SWEEP_MODELS for lr in (1e-4, 3e-4, 1e-3)
    ]
    client = MlflowClient()
    for row in rows:
        run = client.get_run(row["run_ids"])
        assert run.info.status == "FINISHED" and float(run.data.params["lr"]) == float(row["lr"])
        # The same budget for every candidate: the smoke profile's 2 epochs, no stopping rule.
        assert (run.data.params["epochs"], run.data.params["patience"]) == ("2", "0")
        best = int(run.data.metrics["best_epoch"])
        at_best = [m.value for m in client.get_metric_history(run.info.run_id, "val_r2")
                   if m.step == best]  # fmt: skip
        assert float(row["val_r2"]) == at_best[-1] and row["best_epoch"] == str(best)
        assert float(row["test_r2_not_used"]) == run.data.metrics["test_r2"]
    chosen = _chosen(rows)
    assert list(chosen) == list(SWEEP_MODELS)  # one choice per model
    for model in SWEEP_MODELS:
        own = [r for r in rows if r["model"] == model]
        # The arg-max of the validation column (a tie: the lr nearest 1e-3).
        best = max(own, key=lambda r: (float(r["val_r2"]),
                                       -abs(math.log10(float(r["lr"]) / 1e-3))))  # fmt: skip
        assert chosen[model] is best
        lr = float(best["lr"])
        assert (f"| {model} | lr={lr:g} | {float(best['val_r2']):.4f} | "
                f"{float(own[2]['val_r2']):.4f} |") in smoke_sweep["md"]  # fmt: skip
    assert "Test R2 (information only, not used for the choice)" in smoke_sweep["md"]
    budget = "- Budget: the same for every candidate, 2 epochs (the profile's own), patience 0"
    assert budget in smoke_sweep["md"]


@pytest.mark.slow
def test_the_choice_becomes_the_models_default(smoke_sweep):
    from bench.lifecycle import identity

    chosen = _chosen(smoke_sweep["rows"])
    found = tuning.load_tuned(smoke_sweep["tuned"])
    assert set(found) == {"smoke"} and set(found["smoke"]) == set(SWEEP_MODELS)
    for model, row in chosen.items():
        entry = found["smoke"][model]
        assert entry.values == {"lr": float(row["lr"])} and entry.runs == (row["run_ids"],)
        assert entry.score == float(row["val_r2"])
        config = resolve.resolve_config(model, profile="smoke")
        assert config.lr == float(row["lr"])
        # The chosen candidate's run is the model's default run: the same configuration hash.
        assert identity.find_run(config).info.run_id == row["run_ids"]
        assert "--set" not in resolve.resume_command(config, "RUN") and "lr" not in run_name(config)
        other = 1e-4 if config.lr != 1e-4 else 1e-3
        assert resolve.resolve_config(model, profile="smoke", sets={"lr": other}).lr == other


@pytest.mark.slow
def test_the_check_and_the_export_read_the_sweeps_csv(smoke_sweep, tmp_path, capsys):
    from bench.store.runs_io import table_run_ids

    out = smoke_sweep["out"]
    ids = [r["run_ids"] for r in smoke_sweep["rows"]]
    assert list(table_run_ids(out / "smoke", ["tuning"])) == ids  # what `bench runs export` reads
    assert main(["study", "tuning", "--check", "--profile", "smoke", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert said.count(": current") == len(ids) + len(SWEEP_MODELS)
    # A tuned file that disagrees with the committed choice is stale, and says so.
    changed = tmp_path / "changed.toml"
    changed.write_text(smoke_sweep["tuned"].read_text())
    lr = float(_chosen(smoke_sweep["rows"])["vgg19"]["lr"])
    other = 1e-4 if lr != 1e-4 else 3e-4
    tuning.write_tuned("smoke", {"vgg19": tuning.TunedEntry({"lr": other})}, changed)
    lines: list[str] = []
    assert not tuning_study.check_tuning(profile="smoke", out=out, say=lines.append,
                                         tuned_file=changed)  # fmt: skip
    assert f"  vgg19: stale (tuning.csv chose lr={lr:g}; the tuned file has lr={other:g})" in lines


@pytest.mark.slow
def test_the_papers_setting_renders_beside_the_tuned_table(smoke_sweep, monkeypatch):
    from mlflow.tracking import MlflowClient

    rows, out = smoke_sweep["rows"], smoke_sweep["out"]
    run = {(r["model"], float(r["lr"])): r["run_ids"] for r in rows}
    tuned = out / "forced.toml"  # tuned to candidates other than the paper's, on purpose
    tuning.write_tuned("smoke", {"resnet50": tuning.TunedEntry({"lr": 1e-4}),
                                 "vgg19": tuning.TunedEntry({"lr": 3e-4})}, tuned)  # fmt: skip
    monkeypatch.setenv(tuning.TUNED_ENV, str(tuned))
    table = out / "pair.toml"
    table.write_text('rows = [{ key = "r", model = "resnet50" }, { key = "v", model = "vgg19" }]\n')
    client = MlflowClient()
    experiment = client.get_experiment_by_name("visforce-smoke").experiment_id
    before = len(client.search_runs([experiment]))
    common = ["table", "--rows", str(table), "--profile", "smoke", "--jobs", "1", "--out", str(out)]
    assert main(common) == 0 and main([*common, "--setting", "paper"]) == 0
    assert len(client.search_runs([experiment])) == before  # the sweep's runs, reused
    ids = {}
    for stem in ("pair", "pair_paper_setting"):
        with (out / "smoke" / f"{stem}.csv").open(newline="", encoding="utf-8") as handle:
            ids[stem] = {r["key"]: r["run_ids"] for r in csv.DictReader(handle)}
    assert ids["pair"] == {"r": run["resnet50", 1e-4], "v": run["vgg19", 3e-4]}
    assert ids["pair_paper_setting"] == {"r": run["resnet50", 1e-3], "v": run["vgg19", 1e-3]}
    paper_md = (out / "smoke" / "pair_paper_setting.md").read_text()
    assert paper_md.splitlines()[0].endswith("Every row at the paper's setting (lr=0.001).")
    assert "resnet50 lr=0.0001; vgg19 lr=0.0003" in (out / "smoke" / "pair.md").read_text()
    check = ["table", "--rows", str(table), "--profile", "smoke", "--out", str(out), "--check"]
    assert main([*check, "--setting", "paper"]) == 0 and main(check) == 0
