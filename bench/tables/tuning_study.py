"""`bench study tuning`: the tuning procedure (`bench.recipe.tuning.PROCEDURE`) run for every
model as a fourth study, by the studies' own runner (`bench.tables.studies`):

    bench study tuning [--profile quick] [--models a,b] [--jobs N]
    bench study tuning --check          # each committed run current, and the tuned file as chosen

Every model of the rows of Tables 1 and 2 (or `--models`) is trained at every candidate of
the tuned settings (lr 1e-4, 3e-4 and 1e-3) and every declared seed, at the profile's own
budget, or found in the store (`train_all`: the same run cache and local jobs as the other
studies). A run's score is its validation R2 at its best epoch (`val_r2` at step
`best_epoch`, the weights the run keeps); `bench.recipe.tuning.choose` picks each model's
candidate from those scores alone. The test R2 is shown beside them, for information, and is never read by the
choice.

Writes `results/<profile>/tuning.md` (the procedure in words, every candidate, each model's
choice and why) and `tuning.csv` (one row per run: the candidate, its seed, score, whether
it was chosen, and the identity columns of the other studies, so that `bench runs export`
carries the runs and `--check` recomputes their hashes), then rewrites the tuned file for
the profile (`bench.recipe.tuning.write_tuned`): the choices become the models' defaults.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

from bench.lifecycle.resolve import same_value
from bench.recipe.config import PROFILES
from bench.recipe.diagnostics import COLLAPSE_SPREAD, is_collapsed
from bench.recipe.tuning import (
    PROCEDURE,
    TIE,
    Candidate,
    Choice,
    Procedure,
    TunedEntry,
    choose,
    describe,
    load_tuned,
    tuned_path,
    write_tuned,
)
from bench.tables import studies
from bench.tables.declarations import TABLES

#: The columns of `tuning.csv` after the tuned settings' own: the run's score and choice
#: first, then the columns every study's CSV has (`studies.RUN_COLUMNS`).
SCORE_COLUMNS = ("seed", "val_r2", "best_epoch", "mean_val_r2", "collapsed", "chosen",
                 "test_r2_not_used")  # fmt: skip


def default_models(procedure: Procedure = PROCEDURE) -> tuple[str, ...]:
    """The models the procedure tunes by default: those of its tables' rows, in order."""
    rows = [row for table in procedure.tables for row in TABLES[table].rows]
    return tuple(dict.fromkeys(row.model for row in rows))


def columns(procedure: Procedure = PROCEDURE) -> tuple[str, ...]:
    """`tuning.csv`'s columns: run, model, each tuned setting, the score, then the rest."""
    rest = [c for c in studies.RUN_COLUMNS if c not in ("run", "model", "seed", "test_r2")]
    return ("run", "model", *procedure.settings, *SCORE_COLUMNS, *rest)


def validation_score(client, run: dict, metric: str) -> float:
    """The run's score: `metric` (validation R2) as logged at its best epoch, the epoch whose
    weights it keeps; NaN where it has none (no improving epoch, or not logged)."""
    best = run.get("best_epoch", float("nan"))
    if not math.isfinite(best) or best < 0:
        return float("nan")
    values = [m.value for m in client.get_metric_history(run["store_id"], metric)
              if m.step == int(best)]  # fmt: skip
    return values[-1] if values else float("nan")


@dataclass
class Sweep:
    """A sweep's runs and what the rule chose: per model and candidate, the runs (one per
    seed, in the seeds' order) and their scores; per model, the choice."""

    profile: str
    procedure: Procedure
    models: tuple[str, ...]
    seeds: tuple[int, ...]
    runs: dict[tuple[str, Candidate], list[dict]]
    scores: dict[tuple[str, Candidate], list[float]]
    choices: dict[str, Choice]


def sweep(profile: str, models: tuple[str, ...], seeds: tuple[int, ...], jobs: int | None,
          procedure: Procedure = PROCEDURE) -> Sweep:  # fmt: skip
    """Train (or find) every model x candidate x seed at the procedure's budget for the
    profile (its `epochs`, set on every run so that its hash does not follow the profile's
    own budget), score each run on the validation fold and apply the rule per model."""
    import mlflow

    candidates = procedure.candidates()
    budget = {"epochs": procedure.budget(profile)}
    wanted = [(m, s, {**dict(c), **budget}) for m in models for c in candidates for s in seeds]
    found = iter(studies.train_all(profile, wanted, jobs))
    client = mlflow.MlflowClient()
    runs: dict[tuple[str, Candidate], list[dict]] = {}
    scores: dict[tuple[str, Candidate], list[float]] = {}
    for model in models:
        for candidate in candidates:
            runs[model, candidate] = [next(found) for _ in seeds]
            scores[model, candidate] = [validation_score(client, r, procedure.score)
                                        for r in runs[model, candidate]]  # fmt: skip
    collapsed = {key: any(collapsed_on_validation(client, r) for r in found_runs)
                 for key, found_runs in runs.items()}  # fmt: skip
    choices = {m: choose({c: scores[m, c] for c in candidates}, procedure.paper,
                         [c for c in candidates if collapsed[m, c]])
               for m in models}  # fmt: skip
    return Sweep(profile, procedure, models, seeds, runs, scores, choices)


def collapsed_on_validation(client, run: dict) -> bool:
    """Whether the run's validation predictions at its best epoch are constant
    (`val_pred_spread` there below `COLLAPSE_SPREAD`): the validation fold's verdict, so
    that the choice reads no test prediction. A run without the spread logged (or without
    an improving epoch) is no evidence of a collapse."""
    return is_collapsed(validation_score(client, run, "val_pred_spread"))


def csv_rows(result: Sweep) -> list[dict]:
    """One row per run (`columns`): the candidate's values, seed, score, the candidate's
    mean, whether it was chosen, the test R2 (not used), and the studies' run columns."""
    rows = []
    for (model, candidate), runs in result.runs.items():
        chosen = result.choices[model].candidate == candidate
        mean = result.choices[model].means[candidate]
        down = "yes" if candidate in result.choices[model].collapsed else ""
        base = studies.run_rows(runs, lambda r, c=candidate: f"{r['tags'].get('bench.model')} "
                                f"{describe(c)}")  # fmt: skip
        for row, run, score in zip(base, runs, result.scores[model, candidate]):
            test_r2 = row.pop("test_r2")
            rows.append({**row, **dict(candidate), "val_r2": repr(score),
                         "best_epoch": f"{run.get('best_epoch', float('nan')):.0f}",
                         "mean_val_r2": repr(mean), "collapsed": down,
                         "chosen": "yes" if chosen else "",
                         "test_r2_not_used": repr(test_r2)})  # fmt: skip
    return rows


def procedure_lines(result: Sweep) -> list[str]:
    """The procedure in words: what is tuned, on which models and seeds, at which budget,
    scored how and chosen by which rule, and the paper's values."""
    p, prof = result.procedure, PROFILES[result.profile]
    grid = "; ".join(f"`{name}` in {{{', '.join(f'{v:g}' for v in values)}}}"
                     for name, values in p.settings.items())  # fmt: skip
    paper = describe(tuple(p.paper.items()))
    default = result.models == default_models(p)
    return [
        "## The procedure (bench/recipe/tuning.py, PROCEDURE)", "",
        f"- Tuned: {grid}: {len(p.candidates())} candidate(s), every combination.",
        f"- Models: {', '.join(result.models)}"
        + (f" (every model of the rows of Tables {' and '.join(p.tables)})." if default
           else " (`--models`)."),
        f"- Seeds: {', '.join(map(str, result.seeds))}; every candidate trained at each.",
        f"- Budget: the same for every candidate, {p.budget(result.profile)} epochs ("
        + (f"the procedure's for this profile, whose own budget is {prof.epochs}"
           if result.profile in p.epochs else "the profile's own")
        + f"), patience {prof.patience} (min_delta {prof.min_delta}); the candidates differ "
        "in the tuned settings alone.",
        f"- Score: the run's validation R2 at its best epoch (`{p.score}` logged at step "
        "`best_epoch`: the epoch of lowest validation MSE, whose weights the run keeps).",
        "- Rule: the candidate with the highest mean score over the seeds; a tie (means "
        f"within {TIE:g}) goes to the candidate nearest the paper's values (per setting "
        "|log10(value / paper's)|), then to the first declared. Chosen on the validation "
        "fold: the test R2 below is for information only and is not used. A candidate "
        "that collapsed (a run's validation predictions at its best epoch constant: "
        f"`val_pred_spread` below {COLLAPSE_SPREAD:g}) is not chosen while another learns; "
        "where every candidate collapsed, the one nearest the paper's values is kept.",
        f"- The paper's values: {paper} for every model; `bench table N --setting paper` "
        "renders a table with every row at them.",
    ]  # fmt: skip


def candidate_lines(result: Sweep) -> list[str]:
    """Every candidate's runs: the score per seed, the mean, the choice, and the test R2
    labelled as unused."""
    names = list(result.procedure.settings)
    lines = ["## Candidates", "",
             "| Model | " + " | ".join(names) + " | Seed | Validation R2 (best epoch) | Best "
             "epoch | Mean over seeds | Collapsed | Chosen | Test R2 (information only, not "
             "used for the choice) | MLflow run id |",
             "|---|" + "---|" * len(names) + "---|---|---|---|---|---|---|---|"]  # fmt: skip
    for (model, candidate), runs in result.runs.items():
        choice = result.choices[model]
        mean = choice.means[candidate]
        mark = "**yes**" if choice.candidate == candidate else ""
        down = "yes" if candidate in choice.collapsed else ""
        for seed, run, score in zip(result.seeds, runs, result.scores[model, candidate]):
            values = " | ".join(f"{v:g}" if isinstance(v, float) else str(v)
                                for _, v in candidate)  # fmt: skip
            lines.append(f"| {model} | {values} | {seed} | {score:.4f} | "
                         f"{run.get('best_epoch', float('nan')):.0f} | {mean:.4f} | {down} | "
                         f"{mark} | "
                         f"{run['test_r2']:.4f} | {run['run_id']} |")  # fmt: skip
    return lines


def choice_lines(result: Sweep, written: Path) -> list[str]:
    """Each model's choice against the paper's values, why, and where it was written."""
    p = result.procedure
    paper = tuple(p.paper.items())
    lines = ["## Chosen: each model's default at the " + result.profile + " profile", "",
             f"| Model | Chosen | Mean validation R2 | At the paper's {describe(paper)} | Why |",
             "|---|---|---|---|---|"]  # fmt: skip
    for model, choice in result.choices.items():
        at_paper = choice.means.get(paper, float("nan"))
        lines.append(f"| {model} | {describe(choice.candidate)} | {choice.mean:.4f} | "
                     f"{at_paper:.4f} | {choice.reason(p.paper)} |")  # fmt: skip
    lines += ["", f"Written to `{shown(written)}` for the {result.profile} profile (its other "
              "models' and profiles' entries kept): `bench run` and `bench table` at this "
              "profile now train each model above at its chosen values, unless `--set` says "
              "otherwise.", ""]  # fmt: skip
    return lines


def shown(path: Path) -> str:
    """`path` relative to the working directory where it lies under it, else as it is."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def tuned_entries(result: Sweep) -> dict[str, TunedEntry]:
    """What the tuned file gets: per model the chosen values, the chosen candidate's run ids
    and its mean score."""
    return {m: TunedEntry(c.values, tuple(r["run_id"] for r in result.runs[m, c.candidate]),
                          c.mean)
            for m, c in result.choices.items()}  # fmt: skip


def run_tuning(*, profile: str = "quick", models: tuple[str, ...] | None = None,
               seeds: int | None = None, jobs: int | None = None, out: Path | str = "results",
               command: str | None = None, tuned_file: Path | str | None = None) -> Path:  # fmt: skip
    """Run the sweep, write `<out>/<profile>/tuning.md` and `.csv`, and rewrite the tuned
    file (`tuned_file`, default `tuned_path()`) for `profile`; returns the Markdown's path.
    `seeds`: seeds 0..seeds-1 instead of the procedure's. Raises ValueError naming a bad
    argument."""
    if profile not in PROFILES:
        raise ValueError(f"--profile: unknown profile {profile!r}; known: {list(PROFILES)}")
    if seeds is not None and seeds < 1:
        raise ValueError(f"--seeds: expected at least 1, got {seeds}")
    started = time.monotonic()
    models = default_models() if models is None else tuple(models)
    chosen_seeds = PROCEDURE.seeds if seeds is None else tuple(range(seeds))
    result = sweep(profile, models, chosen_seeds, jobs)
    every = [r for runs in result.runs.values() for r in runs]
    written = write_tuned(profile, tuned_entries(result), tuned_file)
    lines = [f"# Tuning: one procedure for every model ({profile} profile)", "",
             *studies.identity(profile, every), "", *procedure_lines(result), "",
             *choice_lines(result, written), *candidate_lines(result)]  # fmt: skip
    command = command or f"bench study tuning --profile {profile}"
    return studies.write_report(Path(out) / profile / "tuning.md", lines, csv_rows(result),
                                columns(), command, started)  # fmt: skip


def check_tuning(*, profile: str = "quick", out: Path | str = "results", say=print,
                 tuned_file: Path | str | None = None) -> bool:  # fmt: skip
    """`bench study tuning --check`: every run of the committed `tuning.csv` current
    (`studies.check_study`), and the tuned file's entries for `profile` those the CSV marks
    chosen: the same values for every model the CSV holds, and no model the CSV does not
    hold (a choice without its runs). Trains nothing."""
    current = studies.check_study("tuning", profile=profile, out=out, say=say)
    path = Path(out) / profile / "tuning.csv"
    if not path.is_file():
        return False
    with path.open(newline="", encoding="utf-8") as handle:
        chosen = {row["model"]: {k: v for k, v in json.loads(row["sets"]).items()
                                 if k in PROCEDURE.settings}
                  for row in csv.DictReader(handle) if row.get("chosen") == "yes"}  # fmt: skip
    file = tuned_path() if tuned_file is None else Path(tuned_file)
    try:
        entries = load_tuned(file).get(profile, {})
    except ValueError as err:
        say(f"{err}")
        return False
    say(f"{shown(file)} ({profile}):")
    for model in sorted({*chosen, *entries}):
        if model not in chosen:
            say(f"  {model}: stale (tuned to {describe(tuple(entries[model].values.items()))}, "
                f"but {path} chose nothing for it)")  # fmt: skip
            current = False
            continue
        want = chosen[model]
        have = entries[model].values if model in entries else {}
        same = set(want) == set(have) and all(same_value(have[k], v) for k, v in want.items())
        text = describe(tuple(want.items()))
        if same:
            say(f"  {model}: current ({text}, as {path.name} chose)")
        else:
            say(f"  {model}: stale ({path.name} chose {text}; the tuned file has "
                f"{describe(tuple(have.items())) or 'nothing'})")  # fmt: skip
        current = current and same
    return current
