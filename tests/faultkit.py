"""The faults tier's machinery: a store counted before and after a fault, the stores and the
processes a fault uses, and a fault tried on its store (the tier's record and report are
tests/faultreport.py's).

Each fault (tests/test_faults_data.py, tests/test_faults_runs.py) runs real `bench`
processes (smoke profile, one thread) against a tracking store and cache of its own: a copy
of the faults' baseline store, which holds one FINISHED run (`BASELINE`, built once per test
run, tests/conftest.py `fault_baseline`), so that there is something to lose; or a new one
where the fault is about a new store. The store is counted just before the fault and after
it (runs by state, metric values, artifacts, each FINISHED run's artifacts and force model
present, the store opening), and "nothing lost" is the comparison of the two, never a
sentence written in. A fault is handled when its expected outcome was observed and nothing
was lost.

The code under test is the checkout this file is in: its `bench` processes import it
(PYTHONPATH), whatever is installed.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from unittest import mock

import stores  # tests/stores.py

REPO = Path(__file__).resolve().parent.parent
SMOKE = ["--model", "tdl_simplified", "--profile", "smoke"]
#: The FINISHED run every copied store holds before its fault (a seed no fault uses).
BASELINE = [*SMOKE, "--seed", "7"]
#: What a FINISHED run must have in its artifacts (`bench.lifecycle.harness`), besides `split/`.
RUN_ARTIFACTS = ("config.json", "predictions.csv", "trace.csv", "loss_curve.png", "trace.png",
                 "model/state_dict.pt")  # fmt: skip
#: What its logged force model must have (`bench.force_model`).
MODEL_ARTIFACTS = ("MLmodel", "artifacts/state_dict.pt")
STATES = ("FINISHED", "RUNNING", "KILLED", "FAILED", "SCHEDULED")
#: MLflow's client retries a request for about four minutes by default (7 retries, backoff
#: factor 2); shortened so that a server that stays down fails a request in seconds.
FEW_RETRIES = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
               "MLFLOW_HTTP_REQUEST_TIMEOUT": "10"}  # fmt: skip


# --------------------------------------------------------------------------- counting a store


@dataclass(frozen=True)
class RunRecord:
    """What the store holds of one run: state, metrics (latest value and number of logged
    values per key) and artifact files (path -> bytes; the force model's under
    `model:<id>/`, with `model:<id>` -> its status)."""

    status: str
    metrics: dict[str, float]
    points: dict[str, int]
    artifacts: dict[str, int]
    models: dict[str, str]


@dataclass(frozen=True)
class Snapshot:
    """A store as counted: `store` is "opens", "absent" (no store yet) or why it did not open."""

    store: str
    runs: dict[str, RunRecord]

    def counts(self) -> dict[str, int]:
        by_state = Counter(r.status for r in self.runs.values())
        return {
            **{state: by_state[state] for state in STATES if by_state[state]},
            "metric values": sum(sum(r.points.values()) for r in self.runs.values()),
            "artifacts": sum(len(r.artifacts) for r in self.runs.values()),
        }

    def describe(self) -> str:
        if self.store != "opens":
            return f"store {self.store}"
        counts = self.counts()
        states = ", ".join(f"{counts[s]} {s}" for s in STATES if s in counts) or "no runs"
        return (f"{states}; {counts['metric values']} metric values; "
                f"{counts['artifacts']} artifacts")  # fmt: skip


def snapshot(uri: str) -> Snapshot:
    """Count the store at `uri` (a SQLite file that does not exist yet is "absent", and is
    not created by counting it)."""
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///") :]).exists():
        return Snapshot("absent", {})
    from mlflow.tracking import MlflowClient

    try:
        client = MlflowClient(tracking_uri=uri)
        ids = [e.experiment_id for e in client.search_experiments()]
        runs = client.search_runs(ids, max_results=10_000) if ids else []
        records = {run.info.run_id: _record(client, run) for run in runs}
    except Exception as err:  # what a broken store says is the finding
        return Snapshot(f"does not open ({type(err).__name__}: {str(err)[:200]})", {})
    return Snapshot("opens", records)


def _record(client, run) -> RunRecord:
    from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

    run_id = run.info.run_id
    points = {key: len(client.get_metric_history(run_id, key)) for key in run.data.metrics}
    artifacts = _listing(lambda path: client.list_artifacts(run_id, path))
    models = {}
    for output in run.outputs.model_outputs if run.outputs else []:
        model = client.get_logged_model(output.model_id)
        models[model.model_id] = str(model.status)
        # Listed from its location, not by id: MLflow caches a model's artifact store by its
        # id for the life of the process, and every copy of the baseline has the same ids.
        repo = get_artifact_repository(model.artifact_location, tracking_uri=client.tracking_uri)
        found = _listing(repo.list_artifacts)
        artifacts.update({f"model:{model.model_id}/{path}": size for path, size in found.items()})
    return RunRecord(run.info.status, dict(run.data.metrics), points, artifacts, models)


def _listing(list_folder: Callable, folder: str | None = None) -> dict[str, int]:
    """Every file under `folder` of an artifact store, path -> bytes."""
    files = {}
    for item in list_folder(folder):
        if item.is_dir:
            files.update(_listing(list_folder, item.path))
        else:
            files[item.path] = item.file_size or 0
    return files


def missing_artifacts(record: RunRecord) -> list[str]:
    """What a FINISHED run lacks: a required artifact absent or empty, no split manifest,
    or no READY force model with its own files."""
    have = {path for path, size in record.artifacts.items() if size > 0}
    missing = [path for path in RUN_ARTIFACTS if path not in have]
    if not any(path.startswith("split/") for path in have):
        missing.append("split/")
    complete = [m for m, status in record.models.items() if status.endswith("READY")
                and all(f"model:{m}/{p}" in have for p in MODEL_ARTIFACTS)]  # fmt: skip
    if not complete:
        missing.append("a READY force model with " + ", ".join(MODEL_ARTIFACTS))
    return missing


#: State changes a run may make during a fault: a live run ends, an ended run is resumed.
_ALLOWED = {
    ("RUNNING", "FINISHED"),
    ("RUNNING", "KILLED"),
    ("RUNNING", "FAILED"),
    ("KILLED", "FINISHED"),
    ("FAILED", "FINISHED"),
}


def _same(a: float | None, b: float | None) -> bool:
    return a == b or (a is not None and b is not None and math.isnan(a) and math.isnan(b))


def _run_losses(run_id: str, old: RunRecord, new: RunRecord | None) -> list[str]:
    """What the run lost between two counts: itself, its state, a metric value, an artifact."""
    if new is None:
        return [f"run {run_id} ({old.status}) is gone"]
    lost = []
    if old.status != new.status and (old.status, new.status) not in _ALLOWED:
        lost.append(f"run {run_id} went from {old.status} to {new.status}")
    for key, count in old.points.items():
        if new.points.get(key, 0) < count:
            lost.append(f"run {run_id}: {key} had {count} values, now {new.points.get(key, 0)}")
        elif old.status == "FINISHED" and not _same(old.metrics[key], new.metrics.get(key)):
            lost.append(f"run {run_id}: {key} changed from {old.metrics[key]} to "
                        f"{new.metrics.get(key)}")  # fmt: skip
    for path, size in old.artifacts.items():
        if path not in new.artifacts:
            lost.append(f"run {run_id}: artifact {path} is gone")
        elif old.status == "FINISHED" and new.artifacts[path] != size:
            lost.append(f"run {run_id}: artifact {path} changed size ({size} -> "
                        f"{new.artifacts[path]} bytes)")  # fmt: skip
    return lost


def losses(before: Snapshot, after: Snapshot) -> list[str]:
    """Everything `after` lost against `before`; empty means nothing was lost. Also counted
    as lost: a store that no longer opens, and a FINISHED run (old or new) without its
    artifacts, as a table would read it."""
    if after.store != "opens":
        return [f"the store {after.store}"]
    lost = []
    for run_id, old in before.runs.items():
        lost += _run_losses(run_id, old, after.runs.get(run_id))
    for run_id, new in after.runs.items():
        if new.status == "FINISHED" and (missing := missing_artifacts(new)):
            lost.append(f"FINISHED run {run_id} lacks {', '.join(missing)}")
    return lost


# --------------------------------------------------------------------------- stores and processes


def default_signals() -> None:
    """SIGINT back to its default in a child: a test run started in the background (nohup,
    `&`) passes an ignored SIGINT on to its children, and Ctrl-C could not be tried."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@dataclass
class Child:
    """A `bench` process started in the background, its output in files."""

    process: subprocess.Popen
    out_path: Path
    err_path: Path

    def wait(self, timeout: float = 900) -> int:
        return self.process.wait(timeout=timeout)

    @property
    def out(self) -> str:
        return self.out_path.read_text(errors="replace")

    @property
    def err(self) -> str:
        return self.err_path.read_text(errors="replace")


@dataclass
class Store:
    """A tracking store, a cache and the environment of the processes that use them."""

    root: Path
    uri: str = ""
    extra_env: dict[str, str] = field(default_factory=dict)
    before: Snapshot | None = None
    server: Child | None = None  # the `bench server` the store is behind, if any
    cleanups: list[Callable[[], None]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.uri = self.uri or f"sqlite:///{self.root}/mlflow.db"

    @property
    def env(self) -> dict[str, str]:
        # The counting's own client retries (FEW_RETRIES) are not passed on: a `bench`
        # process gets MLflow's defaults unless the fault says otherwise.
        inherited = {k: v for k, v in os.environ.items() if k not in FEW_RETRIES}
        return {**inherited, "MLFLOW_TRACKING_URI": self.uri, "PYTHONPATH": str(REPO),
                "VISFORCE_CACHE": str(self.root / "cache"), "OMP_NUM_THREADS": "1",
                **self.extra_env}  # fmt: skip

    def bench(self, *argv: str, timeout: float = 900) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "bench", *argv], env=self.env,
                              cwd=self.root, capture_output=True, text=True, timeout=timeout)  # fmt: skip

    def start(self, *argv: str, preexec: Callable[[], None] = default_signals) -> Child:
        logs = self.root / "logs"
        logs.mkdir(exist_ok=True)
        stem = logs / f"{time.time_ns()}"
        out, err = stem.with_suffix(".out"), stem.with_suffix(".err")
        with open(out, "w") as stdout, open(err, "w") as stderr:
            process = subprocess.Popen([sys.executable, "-m", "bench", *argv], env=self.env,
                                       cwd=self.root, stdout=stdout, stderr=stderr,
                                       preexec_fn=preexec)  # fmt: skip
        return Child(process, out, err)

    def fault_starts(self) -> None:
        """The fault is injected now: the counts before it are taken here."""
        self.before = snapshot(self.uri)

    def client(self):
        from mlflow.tracking import MlflowClient

        return MlflowClient(tracking_uri=self.uri)

    def runs(self) -> list:
        client = self.client()
        ids = [e.experiment_id for e in client.search_experiments()]
        return client.search_runs(ids, max_results=10_000) if ids else []

    def run(self, run_id: str):
        return self.client().get_run(run_id)

    def new_runs(self) -> list:
        """The runs that were not in the store when the fault started."""
        known = self.before.runs if self.before else {}
        return [r for r in self.runs() if r.info.run_id not in known]

    def new_finished(self) -> dict[str, float]:
        """run id -> test_r2 of every new FINISHED run."""
        return {r.info.run_id: r.data.metrics.get("test_r2") for r in self.new_runs()
                if r.info.status == "FINISHED"}  # fmt: skip

    def wait_for_epoch(self, epoch: int = 0, timeout: float = 300) -> str:
        """The id of the new RUNNING run once it has logged validation for `epoch` (from 0)."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            for run in self.new_runs():
                if run.info.status == "RUNNING" and "val_loss" in run.data.metrics:
                    steps = self.client().get_metric_history(run.info.run_id, "val_loss")
                    if max(m.step for m in steps) >= epoch:
                        return run.info.run_id
            time.sleep(0.2)
        raise RuntimeError(f"no run logged epoch {epoch} within {timeout:.0f} s")


def build_baseline(root: Path, data_store: Path) -> None:
    """The faults' baseline store at `root`: a copy of the data store (tests/stores.py)
    holding one FINISHED run, `bench run BASELINE`, trained by a `bench` process."""
    stores.clone_store(data_store, root)
    done = Store(root).bench("run", *BASELINE)
    if done.returncode != 0:
        raise RuntimeError(f"the baseline run failed: {done.stderr[-2000:]}")


def fault_id(fault: Callable) -> str:
    """A fault's name in the tests' ids and the report: its function's, less `fault_`."""
    return fault.__name__.removeprefix("fault_")


def on_a_new_store(fault: Callable) -> Callable:
    """Mark `fault` as one about a new store: it gets the baseline's cache and no tracking
    store, instead of a copy of the baseline store."""
    fault.new_store = True
    return fault


def store_for(fault: Callable, baseline: Path, root: Path) -> Store:
    """The store `fault` runs on at `root`: a copy of the baseline store (tests/stores.py
    `clone_store`), or its cache alone for a fault `on_a_new_store`."""
    if getattr(fault, "new_store", False):
        stores.copy_cache(baseline / "cache", root / "cache")
    else:
        stores.clone_store(baseline, root)
    return Store(root)


def overwrite(path: Path, offset: int, count: int) -> None:
    """Replace `count` bytes of `path` at `offset` with random ones (the size is kept), the
    same bytes every time, so that a fault is repeated exactly."""
    with open(path, "r+b") as handle:
        handle.seek(offset)
        handle.write(random.Random(offset).randbytes(count))


def wait_for_http(url: str, child: Child | None = None, timeout: float = 300) -> None:
    deadline = time.time() + timeout
    while True:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except OSError:
            if time.time() > deadline or (child is not None and child.process.poll() is not None):
                raise RuntimeError(f"{url} did not answer within {timeout:.0f} s") from None
            time.sleep(0.5)


def last_line(text: str) -> str:
    """The last line of a command's stderr that is a message (not a progress bar, not MLflow's
    own log lines)."""
    lines = [line.strip() for line in re.split(r"[\r\n]", text)]
    said = [line for line in lines if line and "%|" not in line and " INFO " not in line
            and not line.startswith(("\U0001f3c3", "\U0001f9ea"))]  # fmt: skip
    return said[-1][:300] if said else "(nothing)"


# --------------------------------------------------------------------------- trying a fault


@dataclass
class Trial:
    """One fault as tried: what was done, what should happen, what did, and whether it did."""

    did: str
    expected: str
    observed: str
    ok: bool


@dataclass
class Result:
    """A fault's trial and the store's counts around it; `error` is what the fault raised."""

    name: str
    trial: Trial
    before: Snapshot
    after: Snapshot
    lost: list[str]
    seconds: float
    error: BaseException | None = None

    @property
    def handled(self) -> bool:
        return self.trial.ok and not self.lost


def try_fault(name: str, fault: Callable[[Store], Trial], store: Store) -> Result:
    """Count the store, run the fault, count it again, compare. A fault that raises is not
    handled: its error is the trial's observation (and the result's `error`)."""
    start = time.perf_counter()
    error = None
    with mock.patch.dict(os.environ, FEW_RETRIES):  # counting a store whose server is down
        store.before = snapshot(store.uri)
        try:
            trial = fault(store)
        except Exception as err:
            error = err
            trial = Trial(name, "", f"error: {type(err).__name__}: {err}", False)
        try:  # counted before the cleanups stop the server a store may be behind
            after = snapshot(store.uri)
        finally:
            for cleanup in reversed(store.cleanups):
                with contextlib.suppress(Exception):
                    cleanup()
    return Result(name, trial, store.before, after, losses(store.before, after),
                  time.perf_counter() - start, error)  # fmt: skip


def run_fault(fault: Callable[[Store], Trial], baseline: Path, root: Path, record) -> Result:
    """`fault` tried on its store at `root` (`store_for`) and its result recorded; what the
    fault raised is raised again. The store is removed when the fault was handled, and kept
    for a look when it was not."""
    result = try_fault(fault_id(fault), fault, store_for(fault, baseline, root))
    record.add(result)
    if result.error is not None:
        raise result.error
    if result.handled:
        shutil.rmtree(root, ignore_errors=True)
    return result
