"""Three studies that say how far the reduced quick profile can be believed, run by
`bench study` (`bench.commands.study`) as the tables are run by `bench table`:

    bench study precision   [--profile quick] [--seeds 3] [--models a,b]
    bench study fidelity    [--profile quick] [--seeds 2] [--models a,b]
    bench study budget      [--profile quick] [--factor 4] [--models a,b]
    bench study fidelity --check                 # each committed run: current, or stale and why
    bench study tuning      [--profile quick] [--models a,b]   # bench.tables.tuning_study

precision: bf16 autocast against fp32 for tdl_simplified, resnet50 and c3d_attention_lstm over
  the seeds. Each precision's training step is measured alone on this CPU first (bf16 is only
  faster where the CPU has native bf16: AMX, AVX512-BF16); a model's bf16 runs are trained
  where one is predicted under --max-run-min. The profile keeps bf16 only if it is faster for
  every model and, for all of them, bf16's mean test R2 is within one fp32 seed-std of fp32's
  mean. Writes `results/<profile>/precision.md`.
fidelity: resnet50, c3d_densenet3d, t3d_resnet50, tdl_full and tdl_simplified (or --models)
  on seeds 0..--seeds-1 (default 2) at the profile's settings, against two references: the
  certified reference (`bench.tables.reference`: the profile's last reference budget, no
  stopping rule) and twice the width (0.25) with the profile's budget. Per reference: Kendall's tau (scipy) of the
  rankings by test R2 per seed and on the seeds' means, each model's R2 gap to it, and the
  pairs whose order flips with their distance in seed spreads. Writes
  `results/<profile>/fidelity.md`.
budget: resnet50, c3d_densenet3d, tdl_full and tdl_simplified (or --models) at the profile's
  budget and at `factor` times its epochs (no stopping rule), seed 0, ranked by test R2 in
  each; Kendall's tau of the two rankings. Writes `results/<profile>/budget.md`.

Every number comes from a FINISHED MLflow run (same cache as `bench run` and `bench table`), and
each report lists its run ids, also in `<study>.csv` beside it (one row per run: its model,
seed and settings, and the identity columns of the tables' CSVs), so that `bench runs export`
carries a study's runs with the tables' and `check_study` tells, as `bench table --check`
does, whether the current code and data still give each run's configuration hash. A study
first resolves all its configurations; those without a FINISHED run are trained as the tables
train theirs (`bench.tables.parallel`): one local job per usable core for a one-thread
profile, longest first, `jobs=1` one after another in this process. The inference times are
then measured alone (`bench.lifecycle.speed`).
"""

from __future__ import annotations

import csv
import json
import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from bench.lifecycle import harness
from bench.lifecycle.identity import find_run
from bench.recipe.config import PROFILES
from bench.store.runs_io import original_id
from bench.store.tracking import git_commit
from bench.tables import parallel
from bench.tables.ranking import TAU_GOAL, compare_rankings, kendall_tau

PRECISION_MODELS = ("tdl_simplified", "resnet50", "c3d_attention_lstm")
FIDELITY_MODELS = ("resnet50", "c3d_densenet3d", "tdl_full", "tdl_simplified")
CONVERGENCE_MODELS = ("resnet50", "c3d_densenet3d", "t3d_resnet50", "tdl_full", "tdl_simplified")


def references(profile: str) -> dict[str, dict]:
    """What the profile's ranking is judged against (`--set` overrides): the certified
    reference (the runs of `bench table 1 --reference`) and twice the quick width."""
    from bench.tables.reference import base_budgets

    budgets = sorted({*base_budgets(profile), PROFILES[profile].epochs})
    return {"converged": {"epochs": budgets[-1], "budgets": ",".join(map(str, budgets))},
            "width 0.25": {"width": 0.25}}  # fmt: skip


def train_all(profile: str, wanted: list[tuple[str, int, dict]], jobs: int | None) -> list[dict]:
    """The FINISHED run of each (model, seed, sets) of `wanted`, as {"run_id", metrics...}
    (an imported run: its original id; "store_id": its id in this store).

    Configurations without one are trained first: `jobs` (default: one per usable core for
    a one-thread profile) local submitit jobs at a time, longest first, or in this process
    with `jobs=1`. A job that fails stops the study with its reason."""
    arguments = [{"model": m, "profile": profile, "seed": s, "sets": dict(sets)}
                 for m, s, sets in wanted]  # fmt: skip
    configs = [harness.resolve_config(**a) for a in arguments]
    count = parallel.default_jobs(profile) if jobs is None else jobs
    missing = [k for k, c in enumerate(configs) if find_run(c) is None]
    if missing and count > 1:
        _train_side_by_side(profile, [arguments[k] for k in missing],
                            [configs[k] for k in missing], count)  # fmt: skip
        parallel.time_alone(configs, None)
    import mlflow

    client = mlflow.MlflowClient()
    results = []
    for config, (_, _, sets) in zip(configs, wanted):
        # Reuses, or trains here with --jobs 1 (a run a stop cut off continues).
        outcome = harness.run(config, progress=False, resume_killed=True)
        run = client.get_run(outcome.run_id)
        # Metrics first: a metric may share a name with a key here ("params": the count).
        results.append({**run.data.metrics, **outcome.metrics, "run_id": original_id(run),
                        "store_id": run.info.run_id, "tags": run.data.tags,
                        "params": run.data.params, "sets": dict(sets),
                        "epoch_minutes": _epoch_minutes(client, run.info.run_id)})  # fmt: skip
    return results


def _epoch_minutes(client, run_id: str) -> float:
    """The run's training time: its epochs' logged seconds (train and validate), summed over
    every sitting of a run that was cut off and continued, once per epoch, in minutes."""
    last = {m.step: m.value for m in client.get_metric_history(run_id, "epoch_seconds")}
    return sum(last.values()) / 60


def identity(profile: str, runs: list[dict]) -> list[str]:
    """Header lines naming what the study's runs are: profile, data, split, code, host."""
    p = PROFILES[profile]

    def tag(name: str) -> str:
        values = sorted({r["tags"].get(name, "") for r in runs} - {""})
        return values[0] if len(values) == 1 else ("mixed: " + ", ".join(values) if values
                                                    else "unknown")  # fmt: skip

    return [f"- Profile `{profile}`: image {p.image_size}, width {p.width}, batch "
            f"{p.batch_size}, target stride {p.target_stride}, budget {p.epochs} epochs, "
            f"patience {p.patience} (min_delta {p.min_delta}), threads {p.threads}",
            f"- Dataset: {tag('bench.data_name')} (hash {tag('bench.data_hash')}); split "
            f"{tag('bench.split')} (hash {tag('bench.split_hash')})",
            f"- Runs' code commit {tag('bench.git_commit')}, fingerprint "
            f"{tag('bench.code_version')}; report written at {git_commit()}; host CPU "
            f"{tag('bench.timing_cpu')}; torch {tag('bench.torch_version')}",
            "- Tracking: MLflow experiment `visforce-" + profile + "` (`bench runs export` "
            "carries the runs)"]  # fmt: skip


#: The columns of `<study>.csv`: one row per run a report lists. Its `run_ids` column is what
#: `bench runs export` reads from every CSV of the results folder, so an export carries a
#: study's runs with the tables' and `bench runs import` brings the study back; `sets` (the
#: study's settings of the run, JSON) and the identity columns are what `check_study` reads.
RUN_COLUMNS = ("run", "model", "seed", "sets", "test_r2", "epochs_trained", "stopped_by",
               "epoch_minutes", "config_hash", "code_versions", "data_hashes", "cpu_kernels",
               "run_ids")  # fmt: skip


def run_rows(runs: list[dict], label) -> list[dict]:
    """Every run of a study as a row of RUN_COLUMNS: what it is (`label(run)`), its seed and
    settings, test R2, epochs, how it ended, its identity (configuration hash, code
    fingerprint, data hash, CPU kernels) and run id."""
    return [{"run": label(r), "model": r["tags"].get("bench.model", "?"),
             "seed": r["tags"].get("bench.seed", "?"),
             "sets": json.dumps(r.get("sets", {}), sort_keys=True), "test_r2": r["test_r2"],
             "epochs_trained": f"{r.get('epochs_trained', float('nan')):.0f}",
             "stopped_by": r["tags"].get("bench.stopped_by", "budget"),
             "epoch_minutes": f"{r.get('epoch_minutes', float('nan')):.1f}",
             "config_hash": r["tags"].get("bench.config_hash", "?"),
             "code_versions": r["tags"].get("bench.code_version", ""),
             "data_hashes": r["tags"].get("bench.data_hash", ""),
             "cpu_kernels": r["tags"].get("bench.cpu_kernels", ""), "run_ids": r["run_id"]}
            for r in runs]  # fmt: skip


def runs_section(rows: list[dict]) -> list[str]:
    """The report's list of its runs (`run_rows`): what each is, its configuration hash and
    run id, how it ended."""
    lines = ["## Runs", "", "| Run | Seed | Test R2 | Epochs | Stopped by | Training min | "
             "Configuration hash | MLflow run id |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['run']} | {r['seed']} | {r['test_r2']:.4f} | "
                     f"{r['epochs_trained']} | {r['stopped_by']} | {r['epoch_minutes']} | "
                     f"{r['config_hash']} | {r['run_ids']} |")  # fmt: skip
    lines += [
        "",
        "Training min: the sum of the run's logged epoch seconds (train and validate, "
        "at the profile's threads), over every sitting of a run that was continued.",
    ]
    return lines


def _train_side_by_side(profile: str, arguments: list[dict], configs: list, count: int) -> None:
    from bench.recipe.paths import cache_root
    from bench.store.tracking import experiment_id, open_store

    options = parallel.ParallelOptions(jobs=count)
    threads = parallel.table_threads(options, None, profile)
    open_store()  # a new SQLite store is initialised here, not by racing jobs
    experiment_id(f"visforce-{profile}")
    env = parallel.job_environment(threads, PROFILES[profile].cpu_isa)
    jobs = [parallel.Job(f"{c.model} seed {c.seed} amp={c.amp}" + (f" epochs={c.epochs}"
                         if c.epochs != PROFILES[profile].epochs else ""),
                         a, c.to_dict(), None, dict(env), parallel.estimated_cost(c))
            for a, c in zip(arguments, configs)]  # fmt: skip
    jobs.sort(key=lambda j: -j.cost)
    folder = cache_root() / "submitit" / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    executor = parallel.make_executor(options, folder, env, threads)
    print(f"submitting {len(jobs)} job(s), {count} at a time, threads={threads} each; logs in "
          f"{folder}", flush=True)  # fmt: skip
    failures = [r for r in parallel.run_jobs(executor, options, jobs) if r is not None]
    if failures:
        raise SystemExit("study stopped: " + "; ".join(failures))


def convergence_lines(profile: str, quick: dict[str, list[float]],
                      references: dict[str, dict[str, list[float]]]) -> list[str]:  # fmt: skip
    """The report's comparison: a table of means per model and side, then per reference its
    taus, the goal and the flipped pairs."""
    models = list(quick)
    compared = {name: compare_rankings(quick, scores) for name, scores in references.items()}
    header = f"| Model | R2 {profile} (mean ± std) |" + "".join(
        f" R2 {name} | gap |" for name in references
    )
    lines = [header, "|---|---|" + "---|---|" * len(references)]
    for m in models:
        mean, std = _mean_std(quick[m])
        row = f"| {m} | {mean:.4f} ± {std:.4f} |"
        for name in references:
            c = compared[name]
            row += f" {c['reference_mean'][m]:.4f} | {c['gaps'][m]:+.4f} |"
        lines.append(row)
    for name, c in compared.items():
        seeds = ", ".join(f"seed {s} {t:+.3f}" for s, t in enumerate(c["per_seed"]))
        met = all(t >= TAU_GOAL for t in (*c["per_seed"], c["means"]))
        lines += ["", f"Against {name}: Kendall's tau (scipy.stats.kendalltau) {seeds}; on the "
                  f"seeds' means **{c['means']:+.3f}**; goal tau >= {TAU_GOAL}: "
                  f"{'met' if met else 'not met'}."]  # fmt: skip
        if c["flips"]:
            lines.append("Pairs whose order flips (the profile's order first; distance of the "
                         "profile's means in seed spreads): " + "; ".join(
                             f"{a} > {b} ({d:.2f})" for a, b, d in c["flips"]) + ".")  # fmt: skip
        else:
            lines.append("No pair's order flips on the seeds' means.")
    return lines


def convergence(profile: str, seeds: int, jobs: int | None = None,
                models: tuple[str, ...] = CONVERGENCE_MODELS) -> list[str]:  # fmt: skip
    """Train (or find) every run of the profile and its references, and report them."""
    refs = references(profile)
    sides = {profile: {}, **refs}
    wanted = [(m, s, sets) for sets in sides.values() for s in range(seeds) for m in models]
    found = iter(train_all(profile, wanted, jobs))
    runs = {side: {m: [] for m in models} for side in sides}
    for side in sides:
        for _ in range(seeds):
            for m in models:
                runs[side][m].append(next(found))
    r2 = {side: {m: [r["test_r2"] for r in runs[side][m]] for m in models} for side in sides}
    lines = [
        f"# Fidelity of the {profile} profile: its ranking against {' and '.join(refs)}",
        "",
        f"Seeds 0..{seeds - 1}. `{profile}`: the profile's own settings; converged: the "
        f"certified reference {refs['converged']} (no stopping rule; its convergence "
        f"certificate per model is in `bench table 1 --reference`); width 0.25: "
        f"{refs['width 0.25']}.",
        "",
    ]
    lines += convergence_lines(profile, r2[profile], {k: r2[k] for k in refs})
    every = [r for side in sides for m in models for r in runs[side][m]]
    rows = run_rows(every, lambda r: f"{r['tags'].get('bench.model')} epochs="
                    f"{r['params']['epochs']} width={r['params']['width']}")  # fmt: skip
    lines += ["", *runs_section(rows)]
    lines[2:2] = [*identity(profile, every), ""]
    return lines, rows


def _mean_std(values: list[float]) -> tuple[float, float]:
    std = statistics.stdev(values) if len(values) > 1 else float("nan")
    return statistics.fmean(values), std


def within_one_std(fp32: list[float], bf16: list[float]) -> bool:
    """The precision rule for one model: bf16's mean test R2 lies within one fp32 seed-std
    (the sample std over seeds) of fp32's mean. One fp32 seed has no std: never within."""
    (m32, s32), (m16, _) = _mean_std(fp32), _mean_std(bf16)
    return abs(m16 - m32) <= s32


def keeps_bf16(r2: dict[str, tuple[list[float], list[float]]]) -> bool:
    """The profile keeps bf16 only if `within_one_std` holds for every model of `r2`
    ({model: (fp32 test R2 per seed, bf16 test R2 per seed)})."""
    return all(within_one_std(fp32, bf16) for fp32, bf16 in r2.values())


def step_speed(profile: str, models: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """Seconds of one bare training step per model and precision ({model: {amp: s}}), at the
    profile's settings, measured alone on this CPU before anything is trained."""
    from bench.tables.cost import measure_step

    speed: dict[str, dict[str, float]] = {}
    for model in models:
        for amp in ("off", "bf16"):
            config = harness.resolve_config(model, profile=profile, seed=0, sets={"amp": amp})
            step = measure_step(config, repeats=1, warmup=1, bare_only=True)
            speed.setdefault(model, {})[amp] = step.train_step_seconds
            print(f"{model} amp={amp}: {step.train_step_seconds:.3f} s a training step", flush=True)
    return speed


def run_minutes(profile: str, model: str, step_s: float) -> float:
    """A run's training minutes at its epoch budget, from its step: step x batches x epochs."""
    from bench.recipe.prepare import prepare_data

    config = harness.resolve_config(model, profile=profile, seed=0, sets={})
    train = len(prepare_data(config, progress=False).split.train)
    return step_s * -(-train // config.batch_size) * config.epochs / 60


def precision(profile: str, seeds: int, jobs: int | None = None,
              models: tuple[str, ...] = PRECISION_MODELS, max_run_min: float = 60.0) -> list[str]:  # fmt: skip
    """bf16 against fp32: each precision's training step measured on this CPU, then the runs
    (a model's bf16 runs only where one is predicted under `max_run_min` minutes), the rule."""
    speed = step_speed(profile, models)
    cost = {m: run_minutes(profile, m, speed[m]["bf16"]) for m in models}
    affordable = [m for m in models if cost[m] <= max_run_min]
    wanted = [(m, s, {"amp": a}) for m in models for a in ("off", "bf16")
              for s in range(seeds) if a == "off" or m in affordable]  # fmt: skip
    every = train_all(profile, wanted, jobs)
    found = iter(every)
    lines = [f"# Precision: bf16 autocast against fp32 ({profile} profile, seeds 0-{seeds - 1})",
             "", *identity(profile, every), "",
             "## Speed on this CPU", "",
             f"One bare training step (forward, MSE, backward, Adam; batch "
             f"{PROFILES[profile].batch_size}, one thread), measured alone before training; "
             f"a bf16 run predicted above {max_run_min:g} minutes at the budget is not trained.",
             "", "| Model | fp32 step (s) | bf16 step (s) | bf16 / fp32 | bf16 run at the budget "
             "(min, predicted) |", "|---|---|---|---|---|"]  # fmt: skip
    for m in models:
        ratio = speed[m]["bf16"] / speed[m]["off"]
        lines.append(f"| {m} | {speed[m]['off']:.3f} | {speed[m]['bf16']:.3f} | {ratio:.2f} | "
                     f"{cost[m]:.1f}{'' if m in affordable else ' (not trained)'} |")  # fmt: skip
    faster = all(speed[m]["bf16"] < speed[m]["off"] for m in models)
    lines += ["", f"bf16 faster than fp32 for every model: **{'yes' if faster else 'no'}**.", "",
              "## Accuracy", "", "Test R2, mean ± sample std over seeds; seconds of training "
              "per run (mean).", "",
              "| Model | fp32 R2 | bf16 R2 | bf16 - fp32 | within one fp32 std | fp32 s | bf16 s |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    r2 = {}
    for model in models:
        amps = ("off", "bf16") if model in affordable else ("off",)
        runs = {amp: [next(found) for _ in range(seeds)] for amp in amps}
        seconds = {a: statistics.fmean(r["train_minutes"] * 60 for r in runs[a]) for a in runs}
        m32, s32 = _mean_std([r["test_r2"] for r in runs["off"]])
        if model not in affordable:
            lines.append(f"| {model} | {m32:.4f} ± {s32:.4f} | not trained | — | — | "
                         f"{seconds['off']:.0f} | — |")  # fmt: skip
            continue
        r2[model] = tuple([r["test_r2"] for r in runs[a]] for a in ("off", "bf16"))
        m16, _ = _mean_std(r2[model][1])
        close = within_one_std(*r2[model])
        lines.append(f"| {model} | {m32:.4f} ± {s32:.4f} | {m16:.4f} | {m16 - m32:+.4f} | "
                     f"{'yes' if close else 'no'} | {seconds['off']:.0f} | {seconds['bf16']:.0f} "
                     "|")  # fmt: skip
    keep = faster and len(r2) == len(models) and keeps_bf16(r2)
    why = ("bf16 is slower than fp32 on this CPU" if not faster else
           "a model's bf16 runs were not trained" if len(r2) < len(models) else
           "the accuracy rule")  # fmt: skip
    lines += ["", "Rule: bf16 exists for speed, so it is kept only if it is faster than fp32 for "
              f"every model here and its mean test R2 is within one fp32 seed-std for all "
              f"{len(models)}: **{'keep bf16' if keep else 'train in fp32'}** ({why}; the "
              f"profile now uses `amp={PROFILES[profile].amp}`).", ""]  # fmt: skip
    rows = run_rows(every, lambda r: f"{r['tags'].get('bench.model')} amp={r['params']['amp']}")
    return [*lines, *runs_section(rows)], rows


def budget(
    profile: str, factor: int, jobs: int | None = None, models: tuple[str, ...] = FIDELITY_MODELS
) -> list[str]:
    budget = PROFILES[profile].epochs
    settings = ({}, {"epochs": budget * factor, "patience": 0})
    found = iter(train_all(profile, [(m, 0, s) for s in settings for m in models], jobs))
    short = {m: next(found) for m in models}
    long = {m: next(found) for m in models}
    rank_short = sorted(models, key=lambda m: -short[m]["test_r2"])
    rank_long = sorted(models, key=lambda m: -long[m]["test_r2"])
    tau = kendall_tau(rank_short, rank_long)
    lines = [f"# The {profile} profile's ranking against {factor}x its budget",
             "", f"Code commit {git_commit()}. Seed 0; `{profile}`: its own budget ({budget} "
             f"epochs, stopping rule as the profile sets it); long: {budget * factor} epochs, no "
             "stopping rule.", "",
             f"| Model | R2 {profile} | epochs | rank | R2 long | epochs | rank | runs |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for m in models:
        lines.append(f"| {m} | {short[m]['test_r2']:.4f} | {short[m]['epochs_trained']:.0f} | "
                     f"{rank_short.index(m) + 1} | {long[m]['test_r2']:.4f} | "
                     f"{long[m]['epochs_trained']:.0f} | {rank_long.index(m) + 1} | "
                     f"{short[m]['run_id'][:8]}, {long[m]['run_id'][:8]} |")  # fmt: skip
    lines += ["", f"Kendall's tau between the two rankings: **{tau:+.3f}** (1: same order).", ""]
    rows = run_rows([*short.values(), *long.values()],
                    lambda r: f"{r['tags'].get('bench.model')} epochs={r['params']['epochs']}")  # fmt: skip
    lines += runs_section(rows)
    lines[2:2] = [*identity(profile, [*short.values(), *long.values()]), ""]
    return lines, rows


# --------------------------------------------------------------------------- the runner


@dataclass(frozen=True)
class Study:
    """One study, declared: its default models and seeds, and what the models must be."""

    name: str
    models: tuple[str, ...]
    seeds: int  # the default number of seeds (budget: seed 0 alone)
    ranks: bool  # a study that ranks models needs at least two


STUDIES = {
    "precision": Study("precision", PRECISION_MODELS, 3, ranks=False),
    "fidelity": Study("fidelity", CONVERGENCE_MODELS, 2, ranks=True),
    "budget": Study("budget", FIDELITY_MODELS, 1, ranks=True),
}


def run_study(name: str, *, profile: str = "quick", seeds: int | None = None, factor: int = 4,
              models: tuple[str, ...] | None = None, max_run_min: float = 60.0,
              jobs: int | None = None, out: Path | str = "results",
              command: str | None = None) -> Path:  # fmt: skip
    """Train (or find) the runs of study `name` and write `<out>/<profile>/<name>.md` and
    `.csv`; returns the Markdown's path. Raises ValueError naming a bad argument."""
    study = STUDIES[name]
    models = study.models if models is None else models
    if study.ranks and len(models) < 2:
        raise ValueError(f"--models: {name} ranks models, it needs at least two")
    if seeds is not None and seeds < 1:
        raise ValueError(f"--seeds: expected at least 1, got {seeds}")
    started = time.monotonic()
    if name == "precision":
        lines, rows = precision(profile, seeds or study.seeds, jobs, models, max_run_min)
    elif name == "fidelity":
        lines, rows = convergence(profile, seeds or study.seeds, jobs, models)
    else:
        lines, rows = budget(profile, factor, jobs, models)
    command = command or f"bench study {name} --profile {profile}"
    return write_report(Path(out) / profile / f"{name}.md", lines, rows, RUN_COLUMNS, command,
                        started)  # fmt: skip


def write_report(path: Path, lines: list[str], rows: list[dict], columns, command: str,
                 started: float) -> Path:  # fmt: skip
    """Write a study's report `path` (Markdown: `lines`, with the line saying which command
    made it and in how long, `started` its `time.monotonic()`) and its runs beside it
    (`path` as .csv: `rows` under `columns`); returns `path`."""
    lines = list(lines)
    lines.insert(2, f"Made by `{command}` in {(time.monotonic() - started) / 60:.1f} min wall "
                 "time (training the runs it found missing, then timing them alone).")  # fmt: skip
    lines.insert(3, "")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with path.with_suffix(".csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path


def check_study(name: str, *, profile: str = "quick", out: Path | str = "results",
                say=print) -> bool:  # fmt: skip
    """Each run a committed `<name>.csv` lists: its configuration hash recomputed under the
    current code and data (nothing is trained) and said `current`, or `stale` and why, as
    `bench table --check` says it of a table's rows. False if one is stale or the file is
    missing."""
    from bench.lifecycle import identity
    from bench.tables.regeneration import other_kernels, what_changed

    path = Path(out) / profile / f"{name}.csv"
    if not path.is_file():
        say(f"{path}: missing (run `bench study {name} --profile {profile}`)")
        return False
    with path.open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    say(f"{path}:")
    current, prepared = True, {}  # the data prepared once per `identity.data_key`
    for number, row in enumerate(rows, start=2):
        what = f"  line {number} ({row.get('run', '?')}, seed {row.get('seed', '?')})"
        if "sets" not in row:
            say(f"{what}: stale (written before studies recorded their settings)")
            current = False
            continue
        try:
            config = harness.resolve_config(row["model"], profile=profile,
                                            seed=int(row["seed"]), sets=json.loads(row["sets"]))  # fmt: skip
            key = identity.data_key(config)
            if key not in prepared:
                prepared[key] = identity.prepare_data(config, progress=False)
            ident = identity.run_identity(config, prepared[key])
        except Exception as err:  # a run that no longer resolves is stale, not a crash
            say(f"{what}: stale (its configuration does not resolve now: {err})")
            current = False
            continue
        problems = []
        if ident.config_hash != row["config_hash"]:
            problems.append(what_changed(row.get("code_versions", ""), ident.code,
                                          row.get("data_hashes", ""), ident.data_hash))  # fmt: skip
        other = other_kernels(row.get("cpu_kernels", ""), config.cpu_isa)
        if other:
            problems.append(other)
        current = current and not problems
        say(f"{what}: " + (f"stale ({'; '.join(problems)})" if problems else "current"))
    return current
