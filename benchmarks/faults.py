"""The fault suite: every known way to get a wrong or stuck result, tried from outside.

    python benchmarks/faults.py [--out results/reliability.md] [--only NAMES] [--allow-dirty]

Each fault runs real `bench` processes (smoke profile, one thread) against a tracking store
and cache of its own: a clone of a store that already holds one FINISHED run (so that there
is something to lose), or a new one where the fault is about a new store. The store is
counted just before the fault and after it (runs by state, metric values, artifacts, each
FINISHED run's artifacts and force model present, the store opening), and "nothing lost" is
the comparison of the two, never a sentence written in. A fault is handled when its expected
outcome was observed and nothing was lost.

The report is stamped with the commit of the code under test, taken when the suite starts;
a tree with uncommitted changes to tracked files is refused (`--allow-dirty` runs it anyway
and marks the report dirty). The code under test is the checkout this file is in: its
`bench` processes import it (PYTHONPATH), whatever is installed. It takes several minutes on
a 2-core CPU.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import re
import resource
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
REPORT = REPO / "results" / "reliability.md"
SMOKE = ["--model", "tdl_simplified", "--profile", "smoke"]
#: The FINISHED run every cloned store holds before its fault (a seed no fault uses).
BASELINE = [*SMOKE, "--seed", "7"]
#: What a FINISHED run must have in its artifacts (`bench.lifecycle.harness`), besides `split/`.
RUN_ARTIFACTS = ("config.json", "predictions.csv", "trace.csv", "loss_curve.png", "trace.png",
                 "model/state_dict.pt")  # fmt: skip
#: What its logged force model must have (`bench.force_model`).
MODEL_ARTIFACTS = ("MLmodel", "artifacts/state_dict.pt")
STATES = ("FINISHED", "RUNNING", "KILLED", "FAILED", "SCHEDULED")
#: MLflow's client retries a request for about four minutes by default (7 retries, backoff
#: factor 2); shortened so that a server that stays down fails a request in seconds.
_FEW_RETRIES = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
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
        # id for the life of the process, and every clone of the baseline has the same ids.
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


def _default_signals() -> None:
    # SIGINT back to its default: a suite started in the background (nohup, `&`) passes an
    # ignored SIGINT on to its children, and Ctrl-C could not be tried.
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
        # The suite's own client retries (_FEW_RETRIES) are not passed on: a `bench` process
        # gets MLflow's defaults unless the fault says otherwise.
        inherited = {k: v for k, v in os.environ.items() if k not in _FEW_RETRIES}
        return {**inherited, "MLFLOW_TRACKING_URI": self.uri, "PYTHONPATH": str(REPO),
                "VISFORCE_CACHE": str(self.root / "cache"), "OMP_NUM_THREADS": "1",
                **self.extra_env}  # fmt: skip

    def bench(self, *argv: str, timeout: float = 900) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "bench", *argv], env=self.env,
                              cwd=self.root, capture_output=True, text=True, timeout=timeout)  # fmt: skip

    def start(self, *argv: str, preexec: Callable[[], None] = _default_signals) -> Child:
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


def _relocate(db: Path, old: str, new: str) -> None:
    """Rewrite every text value in the SQLite store `db` that names `old` to name `new`:
    MLflow keeps absolute artifact locations, and a cloned store must point at its own
    files, not at the template's."""
    with contextlib.closing(sqlite3.connect(db)) as con, con:
        tables = [row[0] for row in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]  # fmt: skip
        for table in tables:
            for column in [row[1] for row in con.execute(f'PRAGMA table_info("{table}")')]:
                con.execute(f'UPDATE "{table}" SET "{column}" = replace("{column}", ?, ?) '
                            f'WHERE typeof("{column}") = \'text\' AND instr("{column}", ?) > 0',
                            (old, new, old))  # fmt: skip


def build_template(folder: Path) -> Path:
    """A store with one FINISHED baseline run and a warm cache, for the faults to clone."""
    template = folder / "template"
    template.mkdir()
    done = Store(template).bench("run", *BASELINE)
    if done.returncode != 0:
        raise RuntimeError(f"the baseline run failed: {done.stderr[-2000:]}")
    return template


def clone_store(template: Path, root: Path, *, with_runs: bool = True) -> Store:
    """A store at `root`: the template's runs and cache, or (`with_runs=False`) its cache only."""
    shutil.copytree(template / "cache", root / "cache")
    if with_runs:
        shutil.copy2(template / "mlflow.db", root / "mlflow.db")
        shutil.copytree(template / "mlruns", root / "mlruns")
        _relocate(root / "mlflow.db", str(template), str(root))
    return Store(root)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _wait_for_http(url: str, child: Child | None = None, timeout: float = 300) -> None:
    deadline = time.time() + timeout
    while True:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except OSError:
            if time.time() > deadline or (child is not None and child.process.poll() is not None):
                raise RuntimeError(f"{url} did not answer within {timeout:.0f} s") from None
            time.sleep(0.5)


def _overwrite(path: Path, offset: int, count: int) -> None:
    """Replace `count` bytes of `path` at `offset` with random ones (the size is kept), the
    same bytes every time, so that a fault is repeated exactly."""
    with open(path, "r+b") as handle:
        handle.seek(offset)
        handle.write(random.Random(offset).randbytes(count))


def _last_line(text: str) -> str:
    """The last line of a command's stderr that is a message (not a progress bar, not MLflow's
    own log lines)."""
    lines = [line.strip() for line in re.split(r"[\r\n]", text)]
    said = [line for line in lines if line and "%|" not in line and " INFO " not in line
            and not line.startswith(("\U0001f3c3", "\U0001f9ea"))]  # fmt: skip
    return said[-1][:300] if said else "(nothing)"


@dataclass
class Trial:
    """One fault as tried: what was done, what should happen, what did, and whether it did."""

    did: str
    expected: str
    observed: str
    ok: bool


# --------------------------------------------------------------------------- the faults


def fault_corrupt_cache(store: Store) -> Trial:
    (baseline,) = store.runs()
    (cache_file,) = (store.root / "cache" / "frames").glob("*_32px.u8")
    _overwrite(cache_file, 1000, 4096)
    forced = store.bench("run", *BASELINE, "--force")
    new = list(store.new_finished().values())
    same = len(new) == 1 and new[0] == baseline.data.metrics["test_r2"]
    detected = "corrupt" in forced.stderr + forced.stdout
    return Trial(
        "4096 bytes of the frame cache overwritten (size kept), then the baseline's "
        "`bench run --force`",
        "the corruption is reported, the cache rebuilt, and the forced run's test_r2 equals "
        "the baseline's",
        f"exit {forced.returncode}; corruption reported: {detected}; forced run test_r2 equals "
        f"the uncorrupted run's: {same}",
        forced.returncode == 0 and detected and same,
    )


def _same_size_pair(folder: Path) -> tuple[Path, Path] | None:
    sizes: dict[int, Path] = {}
    for frame in sorted(folder.glob("*.jpg"), key=lambda p: int(p.stem)):
        size = frame.stat().st_size
        if size in sizes and sizes[size].read_bytes() != frame.read_bytes():
            return sizes[size], frame
        sizes[size] = frame
    return None


def _synth(store: Store) -> Path:
    data = store.root / f"data-{time.time_ns()}"
    store.bench("data", "synth", "--out", str(data), "--profile", "smoke")
    return data


def fault_same_size_swap(store: Store) -> Trial:
    data = _synth(store)
    store.bench("run", *SMOKE, "--data", str(data))
    folder = sorted(p for p in data.iterdir() if p.is_dir())[0]
    pair = _same_size_pair(folder)
    if pair is None:
        return Trial("two same-size frames swapped", "", "no same-size pair found", False)
    a, b = pair
    store.fault_starts()
    stats = a.stat(), b.stat()
    content_a, content_b = a.read_bytes(), b.read_bytes()
    a.write_bytes(content_b)
    b.write_bytes(content_a)
    os.utime(a, ns=(stats[0].st_atime_ns, stats[0].st_mtime_ns))
    os.utime(b, ns=(stats[1].st_atime_ns, stats[1].st_mtime_ns))
    again = store.bench("run", *SMOKE, "--data", str(data))
    reused = "(reused)" in again.stdout
    new = store.new_finished()
    return Trial(
        f"after a run on a dataset, the contents of two same-size frames ({a.name}, "
        f"{b.name}) swapped and their mtimes restored; the same command again",
        "the old run is not reused; a new run trains on the new content",
        f"exit {again.returncode}; old run reused: {reused}; new FINISHED runs: {len(new)}",
        again.returncode == 0 and not reused and len(new) == 1,
    )


def fault_sigterm(store: Store) -> Trial:
    child = store.start("run", *SMOKE, "--set", "epochs=4")
    run_id = store.wait_for_epoch()
    child.process.send_signal(signal.SIGTERM)
    code = child.wait(120)
    status = store.run(run_id).info.status
    resumed = store.bench("run", *SMOKE, "--set", "epochs=4", "--resume", run_id)
    store.bench("run", *SMOKE, "--set", "epochs=4", "--force")  # uninterrupted, to compare
    finished = store.new_finished()
    exact = len(finished) == 2 and len(set(finished.values())) == 1
    return Trial(
        "SIGTERM after the first epoch of a 4-epoch run, then `--resume`",
        "exit 143, run KILLED; the resumed run FINISHED with the test_r2 of an uninterrupted run",
        f"exit {code}, run {status}; resume exit {resumed.returncode}; resumed test_r2 equals "
        f"an uninterrupted run's: {exact}",
        code == 143 and status == "KILLED" and resumed.returncode == 0 and exact,
    )


def fault_sigkill(store: Store) -> Trial:
    child = store.start("run", *SMOKE, "--set", "epochs=4")
    run_id = store.wait_for_epoch()
    child.process.kill()
    child.wait(60)
    listed = store.bench("runs", "--stale")
    status = store.run(run_id).info.status
    resumed = store.bench("run", *SMOKE, "--set", "epochs=4", "--resume", run_id)
    final = store.run(run_id).info.status
    return Trial(
        "SIGKILL after the first epoch, then `bench runs --stale` and `--resume`",
        "listed as stale with its resume command and marked KILLED; the resume finishes it",
        f"listed with its resume command: {run_id in listed.stdout and '--resume' in listed.stdout}; "
        f"marked {status}; resume exit {resumed.returncode}, run {final}",
        status == "KILLED" and "--resume" in listed.stdout and final == "FINISHED",
    )


def fault_two_first_runs(store: Store) -> Trial:
    children = [store.start("run", *SMOKE, "--seed", str(s)) for s in (1, 2)]
    codes = [child.wait() for child in children]
    tracebacks = sum("Traceback" in child.err for child in children)
    finished = store.new_finished()
    return Trial(
        "two `bench run` (seeds 1 and 2) started together on a new SQLite store",
        "both exit 0 without a traceback; two FINISHED runs",
        f"exit codes {codes}, tracebacks {tracebacks}, FINISHED runs {len(finished)}",
        codes == [0, 0] and tracebacks == 0 and len(finished) == 2,
    )


def fault_identical_twins(store: Store) -> Trial:
    children = [store.start("run", *SMOKE) for _ in range(2)]
    codes = [child.wait() for child in children]
    reused = sum("(reused)" in child.out for child in children)
    new = store.new_runs()
    return Trial(
        "two identical configurations started together",
        "one run trains, the other waits for it and reuses it",
        f"exit codes {codes}; new runs in the store: {len(new)}; reused: {reused}",
        codes == [0, 0] and len(new) == 1 and reused == 1,
    )


BAD_VALUES = (
    ["--set", "epochs=abc"],
    ["--set", "lr=abc"],
    ["--set", "epochs=1.5"],
    ["--set", "lr=inf"],
    ["--seed", "-1"],
    ["--window", "0"],
    ["--set", "amp=fp8"],
    ["--set", "no_such_key=1"],
    ["--set", "alpha=64"],
    ["--split", "condition:object"],
)


def fault_bad_values(store: Store) -> Trial:
    codes, tracebacks = [], 0
    for argv in BAD_VALUES:
        done = store.bench("run", *SMOKE, *argv)
        codes.append(done.returncode)
        tracebacks += "Traceback" in done.stderr
    new = store.new_runs()
    return Trial(
        f"`bench run` with {len(BAD_VALUES)} bad values: "
        + ", ".join(" ".join(a) for a in BAD_VALUES),
        "each exits 2 without a traceback, before any MLflow run is made",
        f"exit codes {sorted(set(codes))}, tracebacks {tracebacks}, new MLflow runs {len(new)}",
        set(codes) == {2} and tracebacks == 0 and not new,
    )


def _truncate_frame(folder: Path) -> str:
    frame = folder / "5.jpg"
    frame.write_bytes(frame.read_bytes()[: frame.stat().st_size // 2])
    return "truncated JPEG"


def _garbage_frame(folder: Path) -> str:
    (folder / "6.jpg").write_bytes(b"\xff\xd8\xff" + os.urandom(3000))
    return "JPEG magic then garbage"


def _bad_label(folder: Path) -> str:
    lines = (folder / "test.txt").read_text().splitlines()
    lines[3] = "4,abc,0"
    (folder / "test.txt").write_text("\n".join(lines) + "\n")
    return "malformed label line"


def fault_bad_data(store: Store) -> Trial:
    notes, ok = [], True
    for damage in (_truncate_frame, _garbage_frame, _bad_label):
        data = _synth(store)
        what = damage(sorted(p for p in data.iterdir() if p.is_dir())[0])
        done = store.bench("run", *SMOKE, "--data", str(data))
        named = ".jpg" in done.stderr or "test.txt" in done.stderr
        ok &= done.returncode == 2 and named and "Traceback" not in done.stderr
        notes.append(f"{what}: exit {done.returncode}, file named {named}")
    new = store.new_runs()
    return Trial(
        "`bench run` on three damaged datasets: a truncated JPEG, a JPEG header followed by "
        "garbage, a malformed label line",
        "each exits 2 naming the file, without a traceback; no run is left behind",
        "; ".join(notes) + f"; new runs {len(new)}",
        ok and not new,
    )


def fault_ui(store: Store) -> Trial:
    import psutil

    notes, ok = [], True
    for stop in (signal.SIGTERM, signal.SIGINT):
        port = _free_port()
        ui = store.start("ui", "--port", str(port))
        _wait_for_http(f"http://127.0.0.1:{port}/health", ui)
        family = psutil.Process(ui.process.pid).children(recursive=True)
        ui.process.send_signal(stop)
        ui.wait(120)
        _, alive = psutil.wait_procs(family, timeout=30)
        for process in alive:  # never leave a server behind
            process.kill()
        notes.append(f"{signal.Signals(stop).name}: {len(family)} server processes, "
                     f"{len(alive)} left")  # fmt: skip
        ok &= bool(family) and not alive
    return Trial(
        "`bench ui` started, then stopped by its pid with SIGTERM, and again with SIGINT",
        "no server process is left",
        "; ".join(notes),
        ok,
    )


def fault_threads(store: Store) -> Trial:
    one = store.bench("run", *SMOKE, "--set", "threads=1")
    two = store.bench("run", *SMOKE, "--set", "threads=2")
    r2 = sorted(store.new_finished().values())
    reused = "(reused)" in two.stdout
    return Trial(
        "the same configuration on 1 and then on 2 threads",
        "two runs: a run is never reused across thread counts",
        f"exits {one.returncode}, {two.returncode}; reused: {reused}; test_r2 "
        + " and ".join(f"{value:.6f}" for value in r2),
        one.returncode == two.returncode == 0 and not reused and len(r2) == 2,
    )


def _killed_run(store: Store, epochs: int) -> str:
    """A run stopped by SIGTERM after its first epoch (KILLED, checkpoint kept): its id."""
    child = store.start("run", *SMOKE, "--set", f"epochs={epochs}")
    run_id = store.wait_for_epoch()
    child.process.send_signal(signal.SIGTERM)
    child.wait(120)
    return run_id


def _resume_damaged(store: Store, damage: Callable[[Path], str]) -> tuple[str, str, bool]:
    """Resume a KILLED run after `damage` to its checkpoint: (what was done, what happened,
    whether it was refused as expected)."""
    run_id = _killed_run(store, epochs=4)
    checkpoint = store.root / "cache" / "checkpoints" / f"{run_id}.pt"
    store.fault_starts()
    what = damage(checkpoint)
    resumed = store.bench("run", *SMOKE, "--set", "epochs=4", "--resume", run_id)
    status = store.run(run_id).info.status
    traceback = "Traceback" in resumed.stderr
    observed = (f"exit {resumed.returncode}; run KILLED -> {status}; traceback: {traceback}; "
                f"last line: {_last_line(resumed.stderr)!r}")  # fmt: skip
    if status == "FINISHED":  # resumed from what it read: compare with an uninterrupted run
        store.bench("run", *SMOKE, "--set", "epochs=4", "--force")
        (uninterrupted,) = store.new_finished().values()
        observed += (f"; test_r2 {store.run(run_id).data.metrics['test_r2']:.6f}, an "
                     f"uninterrupted run's {uninterrupted:.6f}")  # fmt: skip
    refused = resumed.returncode == 2 and status == "KILLED" and not traceback
    return what, observed, refused


def fault_checkpoint_truncated(store: Store) -> Trial:
    def truncate(path: Path) -> str:
        size = path.stat().st_size
        with open(path, "r+b") as handle:
            handle.truncate(size // 2)
        return f"truncated to {size // 2} of its {size} bytes"

    what, observed, refused = _resume_damaged(store, truncate)
    return Trial(
        f"the checkpoint of a KILLED run {what}, then `--resume`",
        "refused with a one-line error (exit 2, no traceback); the run stays KILLED",
        observed,
        refused,
    )


def fault_checkpoint_overwritten(store: Store) -> Trial:
    def overwrite(path: Path) -> str:
        size = path.stat().st_size
        _overwrite(path, size // 2, 4096)
        return f"overwritten with 4096 random bytes at its middle (size {size} kept)"

    what, observed, refused = _resume_damaged(store, overwrite)
    return Trial(
        f"the checkpoint of a KILLED run {what}, then `--resume`",
        "refused with a one-line error (exit 2, no traceback); the run stays KILLED",
        observed,
        refused,
    )


def fault_disk_full(store: Store) -> Trial:
    # RLIMIT_FSIZE caps every file the process writes, the SQLite store included; the cap is
    # set 256 KiB above the store's size, so that what fails is an artifact write, once the
    # last epoch is logged (its checkpoint, the largest file, is written by then). Python
    # ignores SIGXFSZ, so a write past the cap fails with EFBIG, as one on a full disk fails
    # with ENOSPC.
    child = store.start("run", *SMOKE, "--set", "epochs=3")
    run_id = store.wait_for_epoch(epoch=2)
    limit = Path(store.uri[len("sqlite:///") :]).stat().st_size + 256 * 1024
    resource.prlimit(child.process.pid, resource.RLIMIT_FSIZE, (limit, limit))
    code = child.wait()
    run = store.run(run_id)
    error = run.data.tags.get("bench.error", "(none)")
    traceback = "Traceback" in child.err
    lacked = missing_artifacts(snapshot(store.uri).runs[run_id])
    resumed = store.bench("run", *SMOKE, "--set", "epochs=3", "--resume", run_id)
    final = store.run(run_id)
    complete = not missing_artifacts(snapshot(store.uri).runs[run_id])
    return Trial(
        f"no file of the run's process may grow past {limit} bytes (RLIMIT_FSIZE: writes "
        "fail with EFBIG as on a full disk) from the moment a 3-epoch run has logged its "
        "last epoch; then `--resume` without the limit",
        "the run ends FAILED with the OS error in bench.error, exit 2, no traceback; the "
        "resume finishes it with every artifact",
        f"exit {code}, run {run.info.status}, traceback: {traceback}; bench.error "
        f"{error[:200]!r} (no file named: {'/' not in error}); the FAILED run lacked "
        f"{', '.join(lacked) or 'nothing'}; resume exit {resumed.returncode}, run "
        f"{final.info.status}, artifacts complete: {complete}",
        code == 2 and run.info.status == "FAILED" and "File too large" in error
        and not traceback and final.info.status == "FINISHED" and complete,
    )  # fmt: skip


def _start_server(store: Store, port: int, backend: str) -> None:
    # One worker: the server starts faster on two cores, and one is enough for one client.
    store.server = store.start("server", "--backend-store-uri", backend, "--port", str(port),
                               "--artifacts-destination", str(store.root / "served"),
                               "--workers", "1")  # fmt: skip
    store.cleanups.append(lambda server=store.server: _stop(server))
    _wait_for_http(f"http://127.0.0.1:{port}/health", store.server)


def _stop(child: Child) -> None:
    if child.process.poll() is None:
        child.process.send_signal(signal.SIGTERM)
        child.wait(120)


def _served(store: Store) -> tuple[Store, int, str]:
    """`store` behind `bench server` (SQLite backend, the same runs) on a free port."""
    port, backend = _free_port(), store.uri
    store.uri = f"http://127.0.0.1:{port}"
    _start_server(store, port, backend)
    store.fault_starts()
    return store, port, backend


def fault_server_down(store: Store) -> Trial:
    store, port, backend = _served(store)
    store.extra_env.update(_FEW_RETRIES)
    child = store.start("run", *SMOKE, "--set", "epochs=4")
    run_id = store.wait_for_epoch()
    _stop(store.server)
    code = child.wait()
    checkpoint = (store.root / "cache" / "checkpoints" / f"{run_id}.pt").exists()
    _start_server(store, port, backend)
    status = store.run(run_id).info.status
    listed = store.bench("runs", "--stale")
    resumed = store.bench("run", *SMOKE, "--set", "epochs=4", "--resume", run_id)
    final = store.run(run_id).info.status
    steps = sorted(m.step for m in store.client().get_metric_history(run_id, "val_loss"))
    traceback = "Traceback" in child.err
    return Trial(
        "`bench server` (SQLite backend) stopped after the first epoch of a 4-epoch run "
        "logging to it (client retries shortened to 2); the server started again; "
        "`bench runs --stale`; `--resume`",
        "the run stops with a one-line error, no traceback, its checkpoint kept; once the "
        "server is back it is marked KILLED and the resume finishes it with every epoch's "
        "metrics (val_loss steps 0-3)",
        f"exit {code}, traceback: {traceback}, last line {_last_line(child.err)!r}; "
        f"checkpoint kept: {checkpoint}; with the server back the run is {status}, marked "
        f"stale: {'now KILLED' in listed.stdout}; resume exit {resumed.returncode}, run "
        f"{final}; val_loss steps logged {steps}",
        not traceback and checkpoint and final == "FINISHED" and steps == [0, 1, 2, 3],
    )


def fault_server_restarted(store: Store) -> Trial:
    store, port, backend = _served(store)
    child = store.start("run", *SMOKE, "--set", "epochs=4")
    run_id = store.wait_for_epoch()
    down = time.perf_counter()
    _stop(store.server)
    _start_server(store, port, backend)
    outage = time.perf_counter() - down
    code = child.wait()
    final = store.run(run_id).info.status
    steps = sorted(m.step for m in store.client().get_metric_history(run_id, "val_loss"))
    return Trial(
        "`bench server` stopped after the first epoch of a 4-epoch run and started again at "
        "once (MLflow's default client retries)",
        "the run waits for the server and FINISHES with every epoch's metrics",
        f"server down {outage:.0f} s; exit {code}, run {final}, traceback: "
        f"{'Traceback' in child.err}; val_loss steps logged {steps}",
        code == 0 and final == "FINISHED" and steps == [0, 1, 2, 3],
    )


# --------------------------------------------------------------------------- hostile imports

#: What a hostile export's linked file holds; found nowhere in the store afterwards.
_SECRET = "visforce-secret-8f41c2: root:x:0:0:root:/root:/bin/bash"


def _baseline_export(store: Store, out: Path) -> Path:
    """`bench runs export` of the store's baseline run (named by a table CSV of its own, as a
    table would name it) into `out`, its run id then changed to a new one, so that the store
    would import it as a run it does not hold."""
    (baseline,) = [r for r in store.runs() if r.info.status == "FINISHED"]
    tables = store.root / "results" / "smoke"
    tables.mkdir(parents=True, exist_ok=True)
    (tables / "baseline.csv").write_text(f"row,run_ids\nbaseline,{baseline.info.run_id}\n")
    done = store.bench("runs", "export", "--profile", "smoke", "--results",
                       str(store.root / "results"), "--out", str(out))  # fmt: skip
    if done.returncode != 0:
        raise RuntimeError(f"bench runs export failed: {done.stderr[-2000:]}")
    return _renamed(out, baseline.info.run_id, "f" * 32)


def _renamed(export: Path, old: str, new: str) -> Path:
    """The export's run `old` made run `new` (its folder, run.json and index.csv)."""
    (export / old).rename(export / new)
    meta = json.loads((export / new / "run.json").read_text())
    meta["run_id"] = new
    (export / new / "run.json").write_text(json.dumps(meta, indent=1))
    index = export / "index.csv"
    index.write_text(index.read_text().replace(old, new))
    return export


def _imports(store: Store, export: Path, uri: str | None = None) -> subprocess.CompletedProcess:
    env = {**store.env, **({"MLFLOW_TRACKING_URI": uri} if uri else {})}
    return subprocess.run([sys.executable, "-m", "bench", "runs", "import", str(export)],
                          env=env, cwd=store.root, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


def _hostile_imports(store: Store, did: str, tamper: dict[str, Callable[[Path], str]]) -> Trial:
    """Each of `tamper` applied to a copy of the baseline's export, which is then imported.
    Handled when every import exits 2 with one line naming what it refused (what the tamper
    returns), no traceback and no run reaching the store, and the untampered export imports
    (into a scratch store, not the one counted)."""
    clean = _baseline_export(store, store.root / "exports" / "clean")
    store.fault_starts()
    cases = []
    for name, damage in tamper.items():
        export = store.root / "exports" / name
        shutil.copytree(clean, export, symlinks=True)
        named = damage(export)
        done = _imports(store, export)
        lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
        cases.append((name, done.returncode, len(lines) == 1, named in done.stderr,
                      "Traceback" in done.stderr))  # fmt: skip
    control = _imports(store, clean, f"sqlite:///{store.root / 'scratch.db'}").returncode == 0
    new = store.new_runs()
    observed = "; ".join(f"{name}: exit {code}, one line {one}, named {named}, traceback {tb}"
                         for name, code, one, named, tb in cases)  # fmt: skip
    ok = all(code == 2 and one and named and not tb for _, code, one, named, tb in cases)
    return Trial(
        did,
        "each import exits 2 with one line naming what it refused, no traceback, and no run "
        "of it reaches the store; the untampered export imports",
        f"{observed}; new runs in the store {len(new)}; the untampered export imports: {control}",
        ok and not new and control,
    )


def _secret_file(store: Store) -> Path:
    secret = store.root / "outside" / "passwd"
    secret.parent.mkdir(exist_ok=True)
    secret.write_text(_SECRET + "\n")
    return secret


def _stored_bytes_hold(store: Store, text: str) -> bool:
    """Whether any file of the store (database, artifacts) holds `text`."""
    needle = text.encode()
    places = [store.root / "mlflow.db", *(store.root / "mlruns").rglob("*")]
    return any(p.is_file() and not p.is_symlink() and needle in p.read_bytes() for p in places)


def fault_import_links(store: Store) -> Trial:
    secret = _secret_file(store)

    def file_link(export: Path) -> str:
        target = next(export.glob("*/artifacts/config.json"))
        target.unlink()
        target.symlink_to(secret)
        return str(target.relative_to(export))

    def folder_link(export: Path) -> str:
        artifacts = next(export.glob("*/artifacts"))
        shutil.rmtree(artifacts)
        artifacts.symlink_to(secret.parent, target_is_directory=True)
        return str(artifacts.relative_to(export))

    def metadata_link(export: Path) -> str:
        meta = next(export.glob("*/run.json"))
        copy = store.root / "outside" / "run.json"
        shutil.copy2(meta, copy)
        meta.unlink()
        meta.symlink_to(copy)
        return str(meta.relative_to(export))

    trial = _hostile_imports(store, "`bench runs import` of the baseline's export (as a new run) "
                             "with a symbolic link out of it: an artifact, the artifacts "
                             "folder, run.json", {"an artifact linked out": file_link,
                                                  "the artifacts folder linked out": folder_link,
                                                  "run.json linked out": metadata_link})  # fmt: skip
    leaked = _stored_bytes_hold(store, _SECRET)
    trial.observed += f"; the linked file's text found in the store: {leaked}"
    trial.ok = trial.ok and not leaked
    return trial


def fault_import_out_of_limits(store: Store) -> Trial:
    def long_param(export: Path) -> str:
        meta_path = next(export.glob("*/run.json"))
        meta = json.loads(meta_path.read_text())
        meta["params"]["lr"] = "1" * 6001  # MLflow keeps 6000 characters of a param value
        meta_path.write_text(json.dumps(meta))
        return "param 'lr': a value of 6001 characters"

    def second_run_bad(export: Path) -> str:
        # Two runs, the first good: all or nothing, so neither may be written.
        first = next(p.name for p in export.iterdir() if (p / "run.json").is_file())
        shutil.copytree(export / first, export / ("e" * 32))
        second = export / ("e" * 32) / "run.json"
        meta = json.loads(second.read_text())
        meta["run_id"], meta["end_time"] = "e" * 32, meta["start_time"] - 1
        second.write_text(json.dumps(meta))
        index = (export / "index.csv").read_text().splitlines()
        index.append(index[1].replace(first, "e" * 32))
        (export / "index.csv").write_text("\n".join(index) + "\n")
        return "is before start_time"

    def future_metric(export: Path) -> str:
        metrics = next(export.glob("*/metrics.csv"))
        with metrics.open("a") as handle:
            handle.write(f"val_loss,0.1,99,{2**64}\n")
        return "outside 0.."

    return _hostile_imports(store, "`bench runs import` of the baseline's export (as a new run) "
                            "holding what the store would refuse or cut: a 6001-character "
                            "param value; a second run ending before it starts; a metric "
                            "timestamp of 2**64", {"a param over MLflow's limit": long_param,
                                                   "a good run then a bad one": second_run_bad,
                                                   "a timestamp past 64 bits": future_metric})  # fmt: skip


def fault_import_malformed(store: Store) -> Trial:
    def truncated_meta(export: Path) -> str:
        meta = next(export.glob("*/run.json"))
        meta.write_bytes(meta.read_bytes()[: meta.stat().st_size // 2])
        return f"{meta.relative_to(export)}: cannot read it"

    def bad_metric_line(export: Path) -> str:
        metrics = next(export.glob("*/metrics.csv"))
        lines = metrics.read_text().splitlines()
        lines.insert(2, "val_loss,not-a-number,0,1")
        metrics.write_text("\n".join(lines) + "\n")
        return "line 3"

    def missing_artifact(export: Path) -> str:
        config = next(export.glob("*/artifacts/config.json"))
        config.unlink()
        return "listed in"

    return _hostile_imports(store, "`bench runs import` of the baseline's export (as a new run), "
                            "malformed: run.json cut in half; metrics.csv with a value that is "
                            "no number; an artifact run.json lists, gone",
                            {"run.json cut in half": truncated_meta,
                             "a metric line that is no number": bad_metric_line,
                             "a listed artifact missing": missing_artifact})  # fmt: skip


def fault_diverging(store: Store) -> Trial:
    done = store.bench("run", "--model", "vgg19", "--profile", "smoke", "--set", "lr=1e9")
    (run,) = store.new_runs()
    error = run.data.tags.get("bench.error", "")
    traceback = "Traceback" in done.stderr
    return Trial(
        "`bench run --model vgg19 --profile smoke --set lr=1e9` (a run that diverges)",
        "exit 1, the run FAILED with bench.error naming the epoch, batch and loss, no traceback",
        f"exit {done.returncode}, run {run.info.status}, traceback: {traceback}; bench.error "
        f"{error!r}",
        done.returncode == 1 and run.info.status == "FAILED" and "diverged" in error
        and not traceback,
    )  # fmt: skip


def _edit_frame(frame: Path) -> None:
    """Paint a white square into a frame and save it again as a JPEG."""
    import cv2

    image = cv2.imread(str(frame))
    height, width = image.shape[:2]
    image[height // 4 : height // 2, width // 4 : width // 2] = 255
    cv2.imwrite(str(frame), image)


def _cache_rows(store: Store, data_hash: str) -> np.ndarray:
    path = store.root / "cache" / "frames" / f"{data_hash}_32px.u8"
    return np.fromfile(path, dtype=np.uint8).reshape(-1, 32, 32, 3)


def fault_dataset_edited(store: Store) -> Trial:
    from bench.data.cache import decode_frame

    data = _synth(store)
    store.bench("run", *SMOKE, "--data", str(data))
    (first,) = store.new_runs()
    frame = sorted(p for p in data.iterdir() if p.is_dir())[0] / "40.jpg"
    store.fault_starts()
    _edit_frame(frame)
    again = store.bench("run", *SMOKE, "--data", str(data))
    (second,) = store.new_runs()
    tags = [run.data.tags for run in (first, second)]
    old, new = (_cache_rows(store, t["bench.data_hash"]) for t in tags)
    changed = int((old != new).any(axis=(1, 2, 3)).sum()) if old.shape == new.shape else -1
    edited = decode_frame(str(frame), 32)
    served_new = bool((new == edited).all(axis=(1, 2, 3)).any())
    served_old = bool((old == edited).all(axis=(1, 2, 3)).any())
    hashes = all(tags[0][key] != tags[1][key] for key in ("bench.data_hash", "bench.config_hash"))
    return Trial(
        f"after a run on a dataset, {frame.parent.name}/{frame.name} edited (a white square "
        "painted in, saved again); the same command again",
        "a new content hash, so a new configuration hash and a new run (not reused); its "
        "frame cache holds the edited frame and differs from the old one in that frame only",
        f"exit {again.returncode}; reused: {'(reused)' in again.stdout}; data and config "
        f"hashes both new: {hashes}; second run {second.info.status}; cache rows that differ "
        f"from the first run's: {changed}; edited frame in the new cache: {served_new}, in "
        f"the old: {served_old}",
        again.returncode == 0 and "(reused)" not in again.stdout and hashes
        and second.info.status == "FINISHED" and changed == 1 and served_new
        and not served_old,
    )  # fmt: skip


#: Each fault, and whether it needs a new store (else a clone of the baseline store).
FAULTS: tuple[tuple[Callable[[Store], Trial], bool], ...] = (
    (fault_corrupt_cache, False),
    (fault_same_size_swap, False),
    (fault_dataset_edited, False),
    (fault_sigterm, False),
    (fault_sigkill, False),
    (fault_checkpoint_truncated, False),
    (fault_checkpoint_overwritten, False),
    (fault_two_first_runs, True),
    (fault_identical_twins, False),
    (fault_bad_values, False),
    (fault_bad_data, False),
    (fault_diverging, False),
    (fault_disk_full, False),
    (fault_server_down, False),
    (fault_server_restarted, False),
    (fault_ui, False),
    (fault_threads, False),
    (fault_import_links, False),
    (fault_import_out_of_limits, False),
    (fault_import_malformed, False),
)


# --------------------------------------------------------------------------- running, reporting


@dataclass
class Result:
    name: str
    trial: Trial
    before: Snapshot
    after: Snapshot
    lost: list[str]
    seconds: float

    @property
    def handled(self) -> bool:
        return self.trial.ok and not self.lost


def try_fault(fault: Callable[[Store], Trial], store: Store) -> Result:
    """Count the store, run the fault, count it again, compare."""
    start = time.perf_counter()
    store.before = snapshot(store.uri)
    try:
        trial = fault(store)
        after = snapshot(store.uri)
    except Exception as err:  # a fault that breaks the suite is itself a finding
        trial = Trial(fault.__name__, "", f"suite error: {type(err).__name__}: {err}", False)
        after = snapshot(store.uri)
    finally:
        for cleanup in reversed(store.cleanups):
            with contextlib.suppress(Exception):
                cleanup()
    return Result(fault.__name__, trial, store.before, after, losses(store.before, after),
                  time.perf_counter() - start)  # fmt: skip


def code_state(report: Path) -> tuple[str, list[str]]:
    """(HEAD commit of the checkout under test, tracked files that differ from it), the
    report itself left out: it is what the suite rewrites."""

    def git(*argv: str) -> str:
        return subprocess.run(["git", *argv], cwd=REPO, capture_output=True, text=True,
                              check=True).stdout  # fmt: skip

    commit = git("rev-parse", "HEAD").strip()
    changed = [
        line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()
    ]
    skip = os.path.relpath(report.resolve(), REPO)
    return commit, [path for path in changed if path != skip]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(REPORT))
    parser.add_argument("--only", default=None, help="comma-separated fault names")
    parser.add_argument("--allow-dirty", action="store_true",
                        help="run on uncommitted changes and mark the report dirty")  # fmt: skip
    args = parser.parse_args(argv)
    out = Path(args.out)
    commit, dirty = code_state(out)
    if dirty and not args.allow_dirty:
        print(f"error: tracked files differ from commit {commit}: {', '.join(dirty)}; commit "
              "them, or pass --allow-dirty to mark the report dirty", file=sys.stderr)  # fmt: skip
        return 2
    chosen = [(f, new) for f, new in FAULTS if not args.only or f.__name__ in args.only.split(",")]
    start = time.perf_counter()
    results = _run_all(chosen)
    wall = time.perf_counter() - start
    ended = code_state(out)
    _write_report(out, results, commit, dirty, wall, changed=ended != (commit, dirty))
    return 0 if all(r.handled for r in results) else 1


def _run_all(chosen: list) -> list[Result]:
    sys.path.insert(0, str(REPO))  # the checkout under test, also for this process
    os.environ.update(_FEW_RETRIES)  # counting a store whose server is down must not hang
    folder = Path(tempfile.mkdtemp(prefix="faults-"))
    try:
        template = build_template(folder)
        results = []
        for fault, new_store in chosen:
            root = folder / fault.__name__
            result = try_fault(fault, clone_store(template, root, with_runs=not new_store))
            shutil.rmtree(root, ignore_errors=True)
            print(f"{'ok  ' if result.handled else 'FAIL'} {result.name} ({result.seconds:.0f} s):"
                  f" {result.trial.observed}; lost: {result.lost or 'nothing'}", flush=True)  # fmt: skip
            results.append(result)
        return results
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _section(index: int, result: Result) -> list[str]:
    t = result.trial
    verdict = "handled" if result.handled else "NOT handled"
    lost = "; ".join(result.lost) if result.lost else "nothing"
    return [
        f"### {index}. `{result.name}`: {verdict}",
        "",
        f"- Done: {t.did}",
        f"- Expected: {t.expected}",
        f"- Observed: {t.observed} (expected outcome observed: {'yes' if t.ok else 'no'})",
        f"- Store before the fault: {result.before.describe()}",
        f"- Store after: {result.after.describe()}",
        f"- Lost (the comparison): {lost}",
        f"- Time: {result.seconds:.0f} s",
        "",
    ]


def _write_report(path: Path, results: list[Result], commit: str, dirty: list[str],
                  wall: float, *, changed: bool) -> None:  # fmt: skip
    state = f"`{commit}`" + (f" **with uncommitted changes** ({', '.join(dirty)})" if dirty else "")
    handled = sum(r.handled for r in results)
    lines = [
        "# Reliability: faults tried from outside, and what each left",
        "",
        f"`python benchmarks/faults.py` on code commit {state}, stamped when the suite "
        f"started{'; the tree changed while it ran' if changed else ''}. Real `bench` "
        "processes (smoke profile, one thread each), each fault on a store of its own: a "
        f"clone of a store holding one FINISHED baseline run (`bench run {' '.join(BASELINE)}`"
        "), or a new store where the fault is about one. The store is counted just before "
        "the fault and after it: runs by state, metric values logged, artifact files (the "
        "force model's included), and every FINISHED run checked for its artifacts ("
        + ", ".join(RUN_ARTIFACTS)
        + ", the split manifest, a READY force model with "
        + " and ".join(MODEL_ARTIFACTS)
        + "). Lost is what the second count lacks against "
        "the first: a run, a state (other than a live run ending or an ended run resumed), "
        "a metric value, an artifact, a FINISHED run's value or file, a FINISHED run's "
        "required artifact, or the store opening. Handled: the expected outcome was "
        "observed and nothing was lost.",
        "",
        f"**{handled} of {len(results)} faults handled.** Wall time of the suite: "
        f"{wall / 60:.1f} min ({wall:.0f} s, the baseline run included) on a 2-core CPU.",
        "",
        "Not covered here: unreadable files (PermissionError) cannot be produced as root, who "
        "reads everything; the test suite covers them by making the read fail.",
        "",
        "| # | Fault | Handled | Store before | Store after | Lost |",
        "|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(results, 1):
        cells = [str(i), f"`{r.name}`", "handled" if r.handled else "**NOT handled**",
                 r.before.describe(), r.after.describe(), f"{len(r.lost)} item(s)" if r.lost
                 else "nothing"]  # fmt: skip
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    lines += ["", "## The faults", ""]
    for i, r in enumerate(results, 1):
        lines += _section(i, r)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
