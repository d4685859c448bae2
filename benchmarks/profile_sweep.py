"""Size the quick profile: for each candidate setting, the cost model's predicted Table 1 time
and the test R2 of two cheap models, so the chosen profile still separates the models.

    python benchmarks/profile_sweep.py train     # trains resnet50 and tdl_simplified per candidate
    python benchmarks/profile_sweep.py predict   # bench perf train per candidate (run it alone)
    python benchmarks/profile_sweep.py report    # writes results/quick/sweep.md

`train` runs each candidate's two models side by side (`bench table --rows`, one thread each,
seed 0) through the harness, so every R2 is a FINISHED MLflow run of the tracking store in use.
`predict` measures every Table 1 configuration at each candidate's settings through
`bench.tables.cost` and keeps the prediction in the cache folder; run it with nothing else running.
`report` reads both back and writes the sweep table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.recipe.paths import cache_root

#: Candidate settings of the quick profile (on top of its declared values).
CANDIDATES: dict[str, dict] = {
    "A: 48 px, stride 8, budget 20, width 0.25": {
        "image_size": 48, "target_stride": 8, "epochs": 20, "width": 0.25},
    "B: 32 px, stride 8, budget 20, width 0.25": {
        "image_size": 32, "target_stride": 8, "epochs": 20, "width": 0.25},
    "C: 32 px, stride 16, budget 20, width 0.25": {
        "image_size": 32, "target_stride": 16, "epochs": 20, "width": 0.25},
    "D: 32 px, stride 16, budget 12, width 0.25": {
        "image_size": 32, "target_stride": 16, "epochs": 12, "width": 0.25},
    "E: 32 px, stride 8, budget 20, width 0.125": {
        "image_size": 32, "target_stride": 8, "epochs": 20, "width": 0.125},
    "F: 32 px, stride 16, budget 20, width 0.125": {
        "image_size": 32, "target_stride": 16, "epochs": 20, "width": 0.125},
    # The quick profile's own values (bench.recipe.config).
    "G: 32 px, stride 8, budget 12, width 0.125 (chosen)": {
        "image_size": 32, "target_stride": 8, "epochs": 12, "width": 0.125},
}  # fmt: skip
MODELS = ("resnet50", "tdl_simplified")
PROFILE = "quick"
SEEDS = 3
JOBS = 2


def _predictions_file() -> Path:
    return cache_root() / "sweep" / "predictions.json"


def _toml(name: str, sets: dict) -> str:
    settings = ", ".join(f"{k} = {json.dumps(v)}" for k, v in sets.items())
    rows = ",\n".join(
        f'  {{ key = "{m}", label = "{m}", model = "{m}", settings = {{ {settings} }} }}'
        for m in MODELS
    )
    return f'caption = "Sizing sweep, candidate {name}"\nrows = [\n{rows},\n]\n'


def _chosen(only: str | None) -> dict[str, dict]:
    """The candidates whose letters are in `only` (e.g. "DE"), else all of them."""
    return {n: s for n, s in CANDIDATES.items() if only is None or n[0] in only}


def train(only: str | None = None) -> None:
    """Both models of every candidate, side by side, seed 0."""
    folder = Path(tempfile.mkdtemp(prefix="sweep-"))
    for number, (name, sets) in enumerate(_chosen(only).items()):
        rows = folder / f"sweep{number}.toml"
        rows.write_text(_toml(name, sets), encoding="utf-8")
        start = time.perf_counter()
        command = [sys.executable, "-m", "bench", "table", "--rows", str(rows), "--profile",
                   PROFILE, "--seeds", "1", "--out", str(folder / "out")]  # fmt: skip
        subprocess.run(command, check=False)
        print(f"{name}: {time.perf_counter() - start:.0f} s", flush=True)


def predict(only: str | None = None) -> None:
    """The cost model's Table 1 time for every candidate (3 seeds on JOBS jobs)."""
    from bench.tables.cost import load_average, plan_tables

    path = _predictions_file()
    found = json.loads(path.read_text()) if path.exists() else {}
    for name, sets in _chosen(only).items():
        before = load_average()
        plan = plan_tables(["1"], profile=PROFILE, seeds=SEEDS, jobs=JOBS, sets=sets,
                           say=lambda m: print(m, flush=True))  # fmt: skip
        core, wall = plan.table_seconds("1")
        found[name] = {"core_s": core, "wall_s": wall, "load": [before, load_average()],
                       "runs": {k: r.seconds for k, r in plan.runs.items()}}  # fmt: skip
        print(f"{name}: Table 1 predicted {wall / 60:.1f} min wall", flush=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(found, indent=2))


def _runs(sets: dict) -> dict:
    """The newest FINISHED sweep run of each model with the candidate's settings, found by
    its params (the sweep precedes the profile's final code, so hashes do not match)."""
    import mlflow

    from bench.recipe.config import PROFILES

    client = mlflow.MlflowClient()
    experiment = client.get_experiment_by_name(f"visforce-{PROFILE}")
    out = {}
    for model in MODELS:
        profile = PROFILES[PROFILE]
        wanted = {"model": model, "threads": 1, "width": profile.width,
                  "image_size": profile.image_size, "target_stride": profile.target_stride,
                  "epochs": profile.epochs, **sets}  # fmt: skip
        query = " and ".join(f"params.{k} = '{v}'" for k, v in wanted.items())
        runs = [] if experiment is None else client.search_runs(
            [experiment.experiment_id], f"{query} and attributes.status = 'FINISHED'",
            order_by=["attributes.start_time DESC"], max_results=1)  # fmt: skip
        out[model] = runs[0] if runs else None
    return out


def report(out: Path) -> None:
    predictions = (
        json.loads(_predictions_file().read_text()) if _predictions_file().exists() else {}
    )
    lines = ["# Sizing the quick profile", "",
             "Each candidate is the quick profile with the settings named, one thread per run. "
             f"Predicted: `bench perf train` (bench.tables.cost) for Table 1, {SEEDS} seeds on {JOBS} "
             "one-thread jobs, every run at its epoch budget (an upper bound). Measured: "
             "resnet50 and tdl_simplified trained side by side at seed 0 (test R2, epochs "
             "trained, how they stopped); every number is a FINISHED MLflow run "
             "(`python benchmarks/profile_sweep.py train|predict|report`).", "",
             "| candidate | predicted Table 1 (min, 3 seeds) | resnet50 R2 | epochs | "
             "tdl_simplified R2 | epochs | run ids |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    versions: set[str] = set()
    for name, sets in CANDIDATES.items():
        runs = _runs(sets)
        cells, ids = [], []
        for model in MODELS:
            run = runs[model]
            if run is None:
                cells += ["not trained", "—"]
                continue
            metrics, tags = run.data.metrics, run.data.tags
            cells += [f"{metrics['test_r2']:.3f}",
                      f"{int(metrics['epochs_trained'])} ({tags.get('bench.stopped_by', '?')}, "
                      f"best {int(metrics['best_epoch']) + 1})"]  # fmt: skip
            ids.append(run.info.run_id[:8])
            versions.add(tags.get("bench.code_version", "?"))
        wall = predictions.get(name, {}).get("wall_s")
        predicted = "not measured" if wall is None else f"{wall / 60:.1f}"
        lines.append(f"| {name} | {predicted} | " + " | ".join(cells) + f" | {', '.join(ids)} |")
    lines += ["", "The sweep's runs were trained while the profile's code was being finished "
              f"(code fingerprints {', '.join(sorted(versions))}); the model and training code "
              "were the same in substance, and no committed table uses them."]  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", choices=("train", "predict", "report"))
    parser.add_argument("--out", default=f"results/{PROFILE}")
    parser.add_argument("--only", default=None, help="candidate letters, e.g. DE (default all)")
    args = parser.parse_args()
    steps = {"train": lambda: train(args.only), "predict": lambda: predict(args.only),
             "report": lambda: report(Path(args.out))}  # fmt: skip
    steps[args.step]()
    return 0


if __name__ == "__main__":
    sys.exit(main())
