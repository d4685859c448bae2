"""`bench runs export|import`: the runs behind committed tables, as small files beside them.

A committed table (`results/<profile>/tableN.csv`) names its runs (`run_ids`). `export_runs`
writes each of them to `results/<profile>/runs/<run id>/`:

- `run.json`: experiment, run name, status, start and end times, params, tags (without this
  machine's paths and process ids, `MACHINE_TAGS`), the list of exported artifacts, the
  dataset inputs (`bench.store.inputs`);
- `metrics.csv`: every metric's whole history (`key,value,step,timestamp`);
- `artifacts/`: `config.json`, `predictions.csv`, `trace.csv`, the split manifest (when
  small) and a reference run's predictions at each budget (`budgets/e<E>/`); never weights, logged models or figures, which can be regenerated or retrained;

and an `index.csv` (run id, experiment, model, config hash, seed, status, threads).

`import_runs` loads such a folder into the current tracking store (MLFLOW_TRACKING_URI) with
the same tags, so the run cache (`bench.lifecycle.identity.find_run`) finds an imported run by its
configuration hash, and records the original id as `bench.source_run_id`: a table names a run
by that id in every store, and importing twice skips the runs already there.
`imported_store` does the same into a temporary store, for `bench table N --from DIR`.

MLflow's client API does the work: mlflow-export-import is no dependency of this project
(its last release predates MLflow 3) and it copies every artifact, weights included.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from bench.store import inputs
from bench.store.redact import redact_folder
from bench.store.runs_check import metric_problem, non_finite, refuse_links, run_problems

FORMAT = "visforce-run/1"
#: The original id of an imported run.
SOURCE_TAG = "bench.source_run_id"
#: Artifacts exported as they are: small, and what tables and figures read.
SMALL_ARTIFACTS = ("config.json", "predictions.csv", "trace.csv")
#: The split manifest folder is exported when its files add up to at most this.
MAX_SPLIT_BYTES = 4 * 2**20
#: Not carried over: it refers to logged models, which are not exported.
DROPPED_TAGS = frozenset({"mlflow.log-model.history", "mlflow.runName"})
#: Not exported: this machine's paths (the checkpoint, the launching script) and the liveness
#: of the process that trained the run, which mean nothing once it has ended elsewhere.
MACHINE_TAGS = frozenset({"bench.checkpoint", "bench.pid", "bench.pid_started",
                          "bench.heartbeat", "mlflow.source.name"})  # fmt: skip
ENDED = ("FINISHED", "FAILED", "KILLED")
METRIC_COLUMNS = ("key", "value", "step", "timestamp")
INDEX_COLUMNS = ("run_id", "experiment", "model", "config_hash", "seed", "status", "threads")
#: run.json: field -> accepted types.
RUN_FIELDS = {"format": (str,), "run_id": (str,), "experiment": (str,), "run_name": (str,),
              "status": (str,), "start_time": (int,), "end_time": (int, type(None)),
              "params": (dict,), "tags": (dict,), "artifacts": (list,)}  # fmt: skip
#: What a run id may be (MLflow's are 32 hex digits): it names a folder and enters a filter.
_RUN_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
#: MLflow's limits per `log_batch` call.
_BATCH_METRICS, _BATCH_PARAMS = 1000, 100


@dataclass
class ExportedRun:
    """One run folder of an export, read and checked."""

    folder: Path
    meta: dict
    metrics: list[tuple[str, float, int, int]]  # key, value, step, timestamp

    @property
    def run_id(self) -> str:
        return self.meta["run_id"]


def original_id(run) -> str:
    """The id a report names `run` by: an imported run's original id (`SOURCE_TAG`), else
    its own, so a report names the same run in every store it is rendered from."""
    return run.data.tags.get(SOURCE_TAG) or run.info.run_id


# --------------------------------------------------------------------------- export


def table_run_ids(folder: Path, tables: list[str] | None = None) -> dict[str, Path]:
    """Every run id named by the table CSVs (`run_ids` column) of `folder` -- only those
    whose file stem `tables` names, when given (e.g. `table1`, `table1_grouped`) -- in
    order, with the first CSV naming it."""
    found: dict[str, Path] = {}
    paths = sorted(Path(folder).glob("*.csv"))
    if tables is not None:
        unknown = sorted(set(tables) - {p.stem for p in paths})
        if unknown:
            raise ValueError(f"--tables: no {', '.join(f'{t}.csv' for t in unknown)} in {folder}")
        paths = [p for p in paths if p.stem in tables]
    for path in paths:
        try:
            with path.open(newline="", encoding="utf-8") as handle:
                rows = list(csv.DictReader(handle))
        except (OSError, UnicodeDecodeError, csv.Error) as err:
            raise ValueError(f"{path}: cannot read this table ({err})") from None
        for row in rows:
            for run_id in filter(None, (row.get("run_ids") or "").split(";")):
                if not _RUN_ID.fullmatch(run_id):
                    raise ValueError(f"{path}: bad run id {run_id!r} in column run_ids")
                found.setdefault(run_id, path)
    return found


def stored_run(client, run_id: str):
    """The run `run_id` of the store: that id, or a run imported from it; None if neither."""
    from mlflow.exceptions import MlflowException

    try:
        run = client.get_run(run_id)
        if run.info.lifecycle_stage == "active":
            return run
    except MlflowException:
        pass
    ids = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(ids, filter_string=f"tags.`{SOURCE_TAG}` = '{run_id}'",
                              max_results=1) if ids else []  # fmt: skip
    return runs[0] if runs else None


def export_runs(
    profile: str = "quick",
    results: Path = Path("results"),
    out: Path | None = None,
    tables: list[str] | None = None,
    *,
    keep_host: bool = False,
) -> Path:
    """Write every run the table CSVs of `results/<profile>/` name (those of `tables` only,
    when given: file stems such as `table1`) to `out` (default `results/<profile>/runs/`),
    one folder per run and `index.csv`; returns `out`. Folders of runs the exported tables
    no longer name are removed. Raises ValueError naming a run the store does not hold (and
    the table naming it), before anything is written. Who ran each run, on which machine,
    and where its files were are left out unless `keep_host` (`bench.store.redact`)."""
    import mlflow
    from mlflow.tracking import MlflowClient

    from bench.store.tracking import open_store

    folder = Path(results) / profile
    named = table_run_ids(folder, tables)
    if not named:
        raise ValueError(f"{folder}: no table CSV names a run (a `run_ids` column)")
    open_store()
    client = MlflowClient()
    runs = {}
    for run_id, table in named.items():
        runs[run_id] = stored_run(client, run_id)
        if runs[run_id] is None:
            raise ValueError(f"run {run_id} (named in {table}) is not in the tracking store "
                             f"{mlflow.get_tracking_uri()}")  # fmt: skip
    out = Path(out) if out is not None else folder / "runs"
    out.mkdir(parents=True, exist_ok=True)
    index = [_export_run(client, run_id, run, out / run_id, keep_host)
             for run_id, run in runs.items()]  # fmt: skip
    for stale in out.iterdir():  # an earlier export's runs that no table names any more
        if stale.is_dir() and stale.name not in runs and (stale / "run.json").exists():
            shutil.rmtree(stale)
    with (out / "index.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=INDEX_COLUMNS)
        writer.writeheader()
        writer.writerows(index)
    return out


def _export_run(client, original: str, run, folder: Path, keep_host: bool = False) -> dict:
    """One run as `folder/{run.json, metrics.csv, artifacts/}`, redacted unless `keep_host`;
    returns its index row."""
    if folder.exists():
        shutil.rmtree(folder)
    artifacts = folder / "artifacts"
    artifacts.mkdir(parents=True)
    exported = _download_small_artifacts(run, artifacts)
    tags = {k: v for k, v in run.data.tags.items() if k not in DROPPED_TAGS | MACHINE_TAGS}
    experiment = client.get_experiment(run.info.experiment_id).name
    meta = {
        "format": FORMAT,
        "run_id": original,
        "experiment": experiment,
        "run_name": run.info.run_name or "",
        "status": run.info.status,
        "start_time": run.info.start_time,
        "end_time": run.info.end_time,
        "params": dict(run.data.params),
        "tags": tags,
        "artifacts": exported,
        "inputs": inputs.exported(run, keep_host),
    }
    (folder / "run.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    with (folder / "metrics.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(METRIC_COLUMNS)
        for key in sorted(run.data.metrics):
            history = client.get_metric_history(run.info.run_id, key)
            for m in sorted(history, key=lambda m: (m.step, m.timestamp)):
                writer.writerow([m.key, repr(float(m.value)), m.step, m.timestamp])
    if not keep_host:
        redact_folder(folder)
    return {"run_id": original, "experiment": experiment, "model": tags.get("bench.model", ""),
            "config_hash": tags.get("bench.config_hash", ""), "seed": tags.get("bench.seed", ""),
            "status": run.info.status, "threads": run.data.params.get("threads", "")}  # fmt: skip


def _download_small_artifacts(run, into: Path) -> list[str]:
    """SMALL_ARTIFACTS, the `split/` folder (if under MAX_SPLIT_BYTES) and each budget's
    SMALL_ARTIFACTS (`budgets/e<E>/predictions.csv`, what a reference run read at budget E
    is rendered from) of `run`, copied into `into`; returns their artifact paths. The run's
    artifact repository is opened once and asked for each file (a download by run id looks
    the run up again for every file)."""
    from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

    repository = get_artifact_repository(run.info.artifact_uri)
    listed = {a.path: a for a in repository.list_artifacts()}
    wanted = [name for name in SMALL_ARTIFACTS if name in listed and not listed[name].is_dir]
    if "split" in listed and listed["split"].is_dir:
        files = [a for a in repository.list_artifacts("split") if not a.is_dir]
        if sum(a.file_size or 0 for a in files) <= MAX_SPLIT_BYTES:
            wanted += [a.path for a in files]
    if "budgets" in listed and listed["budgets"].is_dir:  # a reference run read at budgets
        for budget in repository.list_artifacts("budgets"):
            if budget.is_dir:
                wanted += [a.path for a in repository.list_artifacts(budget.path)
                           if not a.is_dir and Path(a.path).name in SMALL_ARTIFACTS]  # fmt: skip
    for path in wanted:  # to into/<artifact path>
        repository.download_artifacts(path, dst_path=str(into))
    return sorted(wanted)


# --------------------------------------------------------------------------- reading an export


def read_export(folder: Path) -> list[ExportedRun]:
    """Every run of the export in `folder`, checked in full before anything is imported.
    Raises ValueError naming the file that is missing or malformed (and the line)."""
    folder = Path(folder)
    index = folder / "index.csv"
    if not index.is_file():
        raise ValueError(f"{index}: no such file (not a `bench runs export` folder)")
    refuse_links(folder)
    rows = _read_csv(index, INDEX_COLUMNS)
    runs = []
    for line, row in rows:
        run_id = row["run_id"]
        if not _RUN_ID.fullmatch(run_id or ""):
            raise ValueError(f"{index}, line {line}: bad run id {run_id!r}")
        run = _read_run(folder / run_id)
        if run.run_id != run_id:
            raise ValueError(f"{folder / run_id / 'run.json'}: run_id {run.run_id!r}, but "
                             f"{index} lists it as {run_id!r}")  # fmt: skip
        runs.append(run)
    return runs


def _read_csv(path: Path, columns: tuple[str, ...]) -> list[tuple[int, dict]]:
    """(line number, row) of a CSV with at least `columns`; ValueError naming the file."""
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            header = reader.fieldnames or []
            missing = [c for c in columns if c not in header]
            if missing:
                raise ValueError(f"{path}: expected columns {list(columns)}, got {header}")
            return [(number, row) for number, row in enumerate(reader, start=2)]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: cannot read it ({type(err).__name__}: {err})") from None


def _read_run(folder: Path) -> ExportedRun:
    path = folder / "run.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read it ({type(err).__name__}: {err})") from None
    _check_meta(path, meta)
    problems = run_problems(meta)
    if problems:
        raise ValueError(f"{path}: {'; '.join(problems)}")
    for name in meta["artifacts"]:
        if not isinstance(name, str) or Path(name).is_absolute() or ".." in Path(name).parts:
            raise ValueError(f"{path}: bad artifact path {name!r}")
        if not (folder / "artifacts" / name).is_file():
            raise ValueError(f"{folder / 'artifacts' / name}: listed in {path}, but missing")
    return ExportedRun(folder, meta, _read_metrics(folder / "metrics.csv"))


def _check_meta(path: Path, meta) -> None:
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    for name, types in RUN_FIELDS.items():
        if name not in meta:
            raise ValueError(f"{path}: no field {name!r}")
        value = meta[name]
        if isinstance(value, bool) or not isinstance(value, types):
            expected = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise ValueError(f"{path}: field {name!r} must be {expected}, got {value!r}")
    if not meta["experiment"].strip():
        raise ValueError(f"{path}: field 'experiment' is empty: an imported run needs one")
    if meta["format"] != FORMAT:
        raise ValueError(f"{path}: format {meta['format']!r}, expected {FORMAT!r}")
    if "inputs" in meta:  # optional: exports made before inputs were exported have none
        inputs.check(path, meta["inputs"])
    if meta["status"] not in ENDED:
        raise ValueError(f"{path}: status {meta['status']!r}, expected one of {ENDED}")
    for name in ("params", "tags"):
        bad = [k for k, v in meta[name].items() if not isinstance(v, str)]
        if bad:
            raise ValueError(f"{path}: {name} {bad} are not strings")


def _read_metrics(path: Path) -> list[tuple[str, float, int, int]]:
    metrics = []
    for line, row in _read_csv(path, METRIC_COLUMNS):
        try:
            if not row["key"]:
                raise ValueError("empty key")
            metric = (row["key"], float(row["value"]), int(row["step"]), int(row["timestamp"]))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}, line {line}: bad metric ({err})") from None
        problem = metric_problem(*metric)
        if problem:
            raise ValueError(f"{path}, line {line}: {problem}")
        metrics.append(metric)
    return metrics


def export_threads(folder: Path) -> int | None:
    """The `threads` setting every run of the export shares, or None if they differ."""
    counts = {run.meta["params"].get("threads") for run in read_export(folder)}
    only = counts.pop() if len(counts) == 1 else None
    return int(only) if only and only.isdigit() else None


# --------------------------------------------------------------------------- import


def import_runs(
    folder: Path, *, artifact_root: Path | None = None, runs: list[ExportedRun] | None = None
) -> tuple[list[str], list[str]]:
    """Load the export in `folder` into the current tracking store: (original ids imported
    now, original ids already there and skipped). The whole export is checked first, so a
    malformed one imports nothing (`runs`: that export as `read_export` already read it).
    `artifact_root`: where experiments this creates keep their artifacts (default: the
    store's own default, as `bench run` creates them)."""
    from mlflow.tracking import MlflowClient

    from bench.store.tracking import open_store

    runs = read_export(folder) if runs is None else runs
    open_store()
    client = MlflowClient()
    imported, skipped, written = [], [], []
    try:
        for run in runs:
            if stored_run(client, run.run_id) is not None:
                skipped.append(run.run_id)
                continue
            exp_id = _experiment(client, run.meta["experiment"], artifact_root)
            written.append(_import_run(client, run, exp_id))
            imported.append(run.run_id)
    except BaseException:  # all or nothing: the runs this import wrote go again
        for run_id in written:
            client.delete_run(run_id)
        raise
    return imported, skipped


def _experiment(client, name: str, artifact_root: Path | None) -> str:
    from bench.store.tracking import experiment_id

    if artifact_root is None:
        return experiment_id(name)
    found = client.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    location = Path(artifact_root) / re.sub(r"[^A-Za-z0-9_.-]+", "-", name)
    return client.create_experiment(name, artifact_location=location.resolve().as_uri())


def _import_run(client, run: ExportedRun, exp_id: str) -> str:
    """One run, created, filled and ended (its id in this store); the source tag last, so a
    run cut short by an error is deleted and one cut short otherwise is never taken as
    imported."""
    from mlflow.entities import Metric, Param, RunTag

    meta = run.meta
    tags = {k: v for k, v in meta["tags"].items() if k not in DROPPED_TAGS and k != SOURCE_TAG}
    user = {k: v for k, v in tags.items() if k == "mlflow.user"}  # the run's user_id
    created = client.create_run(exp_id, start_time=meta["start_time"], tags=user,
                                run_name=meta["run_name"] or None)  # fmt: skip
    run_id = created.info.run_id
    try:
        params = [Param(k, v) for k, v in meta["params"].items()]
        tag_list = [RunTag(k, v) for k, v in tags.items()]
        metrics = [Metric(k, v, ts, step) for k, v, step, ts in run.metrics]
        for start in range(0, max(len(params), len(tag_list)), _BATCH_PARAMS):
            client.log_batch(run_id, params=params[start : start + _BATCH_PARAMS],
                             tags=tag_list[start : start + _BATCH_PARAMS])  # fmt: skip
        for start in range(0, len(metrics), _BATCH_METRICS):
            client.log_batch(run_id, metrics=metrics[start : start + _BATCH_METRICS])
        inputs.log(client, run_id, meta)  # the UI's Dataset column
        for name in meta["artifacts"]:
            parent = str(Path(name).parent)
            client.log_artifact(run_id, str(run.folder / "artifacts" / name),
                                artifact_path=None if parent == "." else parent)  # fmt: skip
        client.set_tag(run_id, SOURCE_TAG, run.run_id)
        client.set_terminated(run_id, meta["status"], end_time=meta["end_time"])
    except BaseException:
        client.delete_run(run_id)
        raise
    return run_id


@contextlib.contextmanager
def imported_store(folder: Path):
    """A temporary SQLite tracking store holding the export in `folder`, set as
    MLFLOW_TRACKING_URI for the `with` block (and removed after it); yields its URI."""
    import mlflow

    read_export(folder)  # refuse a malformed export before anything is made
    previous = os.environ.get("MLFLOW_TRACKING_URI")
    with tempfile.TemporaryDirectory(prefix="visforce-import-") as tmp:
        uri = f"sqlite:///{tmp}/mlflow.db"
        os.environ["MLFLOW_TRACKING_URI"] = uri
        try:
            if mlflow.get_tracking_uri() != uri:  # mlflow.set_tracking_uri() was called
                raise RuntimeError("the tracking URI is fixed in this process; cannot use a "
                                   "temporary store")  # fmt: skip
            import_runs(folder, artifact_root=Path(tmp) / "artifacts")
            yield uri
        finally:
            if previous is None:
                os.environ.pop("MLFLOW_TRACKING_URI", None)
            else:
                os.environ["MLFLOW_TRACKING_URI"] = previous


def _non_finite_note(runs: list[ExportedRun]) -> str | None:
    """One line naming the metrics of `runs` that are NaN or infinite, per key."""
    keys: dict[str, int] = {}
    for run in runs:
        for key in non_finite(run.metrics):
            keys[key] = keys.get(key, 0) + 1
    if not keys:
        return None
    named = ", ".join(f"{key} in {count} run(s)" for key, count in sorted(keys.items()))
    return f"note: not a finite number: {named}; a table shows such a value as missing"


# --------------------------------------------------------------------------- the command


def command(args) -> int:
    """`bench runs export [--profile P] [--results DIR] [--out DIR]` and `bench runs import
    DIR`: 0 on success, 2 on a refused store, table or export (the message names the file)."""
    import sys

    try:
        if args.runs_action == "export":
            tables = None if args.tables is None else [t for t in args.tables.split(",") if t]
            out = export_runs(args.profile, Path(args.results),
                              None if args.out is None else Path(args.out), tables,
                              keep_host=args.keep_host)  # fmt: skip
            runs = len(read_export(out))
            print(f"exported {runs} run(s) to {out} (index {out / 'index.csv'})")
        else:
            runs = read_export(Path(args.folder))
            imported, skipped = import_runs(Path(args.folder), runs=runs)
            print(f"imported {len(imported)} run(s) from {args.folder}; {len(skipped)} "
                  "already in the store, skipped")  # fmt: skip
            note = _non_finite_note(runs)
            if note:
                print(note)
    except ValueError as err:
        print(f"bench runs {args.runs_action}: error: {err}", file=sys.stderr)
        return 2
    return 0
