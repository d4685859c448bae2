"""MLflow, as the harness and the tables use it: experiments, finding runs, the code commit.

The tracking URI is MLflow's own resolution (`MLFLOW_TRACKING_URI`, else
`sqlite:///mlflow.db` in the working directory), so a shared tracking server is used by
setting one variable (docs/architecture.md, "Scaling out").
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import threading
import time
from pathlib import Path

TAG_PREFIX = "bench."
#: The experiment of a profile's runs: `visforce-<profile>`.
EXPERIMENT_PREFIX = "visforce-"


def experiment_name(profile: str, experiment: str | None = None) -> str:
    """`experiment` when given, else the experiment of `profile`'s runs."""
    return experiment or f"{EXPERIMENT_PREFIX}{profile}"


def git_commit() -> str:
    """The code's git commit, with "-dirty" when tracked files other than the regenerated
    results (`results/`, which a table regeneration itself rewrites) differ from it;
    "unknown" outside git."""
    root = Path(__file__).resolve().parents[2]  # bench/store/tracking.py -> the project
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!results"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("-dirty" if dirty else "")


def find_finished_run(exp_id: str, chash: str):
    """The newest FINISHED run of the experiment with this config hash, or None."""
    from mlflow.tracking import MlflowClient

    runs = MlflowClient().search_runs(
        [exp_id],
        filter_string=f"tags.`bench.config_hash` = '{chash}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    return runs[0] if runs else None


# --------------------------------------------------------------------------- a shared store


def _lock_file(name: str) -> Path:
    import hashlib

    from bench.recipe.paths import cache_root

    folder = cache_root() / "locks"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{hashlib.sha256(name.encode()).hexdigest()[:20]}.lock"


@contextlib.contextmanager
def file_lock(name: str, *, on_wait=None):
    """An exclusive `flock` on a file named after `name`, held for the `with` block.

    The kernel releases it when its holder dies in any way (SIGKILL included), so a crash
    never leaves a stale lock. `on_wait()` is called once if the lock is held elsewhere.
    """
    import fcntl

    with open(_lock_file(name), "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait()
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


_opened: set[str] = set()


def open_store() -> str:
    """Touch the tracking store once per process, so a new SQLite file is initialised by one
    process at a time (two racing alembic migrations fail); returns the tracking URI."""
    import mlflow
    from mlflow.tracking import MlflowClient

    uri = mlflow.get_tracking_uri()
    if uri in _opened:
        return uri
    with file_lock(f"store:{uri}") if uri.startswith("sqlite:") else contextlib.nullcontext():
        MlflowClient().search_experiments(max_results=1)
    _opened.add(uri)
    return uri


def experiment_id(name: str) -> str:
    """The id of experiment `name`, created if it does not exist yet (safe when several
    processes create it at once: the loser of the race reads the winner's)."""
    import mlflow
    from mlflow.exceptions import MlflowException

    uri = open_store()
    for attempt in range(5):
        experiment = mlflow.get_experiment_by_name(name)
        if experiment is not None:
            if experiment.lifecycle_stage == "deleted":
                raise ValueError(
                    f"MLflow experiment {name!r} is deleted; restore it or choose another"
                )
            return experiment.experiment_id
        try:
            with file_lock(f"experiment:{uri}:{name}"):
                if mlflow.get_experiment_by_name(name) is None:
                    return mlflow.create_experiment(name)
        except MlflowException:  # created by another machine in between: read it back
            time.sleep(0.2 * (attempt + 1))
    raise RuntimeError(f"could not create or read MLflow experiment {name!r}")


# --------------------------------------------------------------------------- live runs


#: A run on another host is taken as dead when its heartbeat is older than this (seconds).
STALE_AFTER = float(os.environ.get("VISFORCE_STALE_AFTER", "600"))
HEARTBEAT_EVERY = 60.0


def process_tags() -> dict[str, str]:
    """Who is training: host, pid and the process's start time (a reused pid differs)."""
    import psutil

    return {
        "bench.host": socket.gethostname(),
        "bench.pid": str(os.getpid()),
        "bench.pid_started": f"{psutil.Process().create_time():.3f}",
        "bench.heartbeat": f"{time.time():.0f}",
    }


def is_alive(run) -> bool:
    """Whether the process training a RUNNING `run` still exists.

    On this host: its pid exists and started when the run's process did. Elsewhere: its
    heartbeat (updated every minute) is younger than `STALE_AFTER` seconds.
    """
    import psutil

    tags = run.data.tags
    if tags.get("bench.host") == socket.gethostname() and tags.get("bench.pid"):
        try:
            process = psutil.Process(int(tags["bench.pid"]))
            started = float(tags.get("bench.pid_started", process.create_time()))
            return abs(process.create_time() - started) < 1.0
        except (psutil.NoSuchProcess, ValueError):
            return False
    beat = float(tags.get("bench.heartbeat") or run.info.start_time / 1000)
    return time.time() - beat < STALE_AFTER


def mark_stale(run) -> None:
    """End a RUNNING run whose process is gone as KILLED, saying so in `bench.error`."""
    from mlflow.tracking import MlflowClient

    tags = run.data.tags
    where = f"host {tags.get('bench.host', '?')}, pid {tags.get('bench.pid', '?')}"
    client = MlflowClient()
    client.set_tag(run.info.run_id, "bench.error", f"process gone ({where}); found stale")
    client.set_terminated(run.info.run_id, "KILLED")


def running_runs(exp_ids: list[str], chash: str | None = None) -> list:
    from mlflow.tracking import MlflowClient

    query = "attributes.status = 'RUNNING'"
    if chash is not None:
        query += f" and tags.`bench.config_hash` = '{chash}'"
    return MlflowClient().search_runs(exp_ids, filter_string=query, max_results=1000)


def sweep_stale(exp_ids: list[str], chash: str | None = None) -> tuple[list, list]:
    """(runs found dead and now marked KILLED, runs still alive) among RUNNING runs."""
    dead, alive = [], []
    for run in running_runs(exp_ids, chash):
        if is_alive(run):
            alive.append(run)
        else:
            mark_stale(run)
            dead.append(run)
    return dead, alive


class Heartbeat:
    """Updates `bench.heartbeat` of a run every minute from a daemon thread."""

    def __init__(self, run_id: str, every: float = HEARTBEAT_EVERY) -> None:
        self.run_id, self.every = run_id, every
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="bench-heartbeat", daemon=True)

    def _beat(self) -> None:
        from mlflow.tracking import MlflowClient

        client = MlflowClient()
        while not self._stop.wait(self.every):
            try:
                client.set_tag(self.run_id, "bench.heartbeat", f"{time.time():.0f}")
            except Exception:  # a missed beat only makes the run look older
                pass

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
