"""`bench server` against a real PostgreSQL: the shared tracking server of docs/architecture.md,
"Scaling out". Every check goes through the server's REST API, as a second machine would:
four runs at once, the run cache, the tables, stale-run detection, and the server's stop."""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import psutil
import pytest
import stores  # tests/stores.py
from mlflow.tracking import MlflowClient
from postgres import free_port, postgres_database_fixture  # noqa: F401  (postgres_database)

from bench.cli import main

pytestmark = [pytest.mark.slow, pytest.mark.postgres, pytest.mark.server]

EXPERIMENT = "visforce-smoke"
SMOKE = ("run", "--model", "tdl_simplified", "--profile", "smoke")


@dataclass
class TrackingServer:
    """A `bench server` process, its URL, its log and the processes it started."""

    process: subprocess.Popen
    url: str
    log: Path
    cache: Path
    children: list[int] = field(default_factory=list)

    def env(self) -> dict[str, str]:
        """The environment of a client on "another machine": only the URL is shared."""
        return {**os.environ, "MLFLOW_TRACKING_URI": self.url, "VISFORCE_CACHE": str(self.cache),
                "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}  # fmt: skip

    def client(self) -> MlflowClient:
        return MlflowClient(tracking_uri=self.url)

    def runs(self) -> list:
        exp = self.client().get_experiment_by_name(EXPERIMENT)
        return [] if exp is None else self.client().search_runs([exp.experiment_id])


def _healthy(url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError):
        return False


def _wait_for_health(server: TrackingServer, timeout: float = 180.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if server.process.poll() is not None:
            raise AssertionError(f"bench server exited early:\n{server.log.read_text()[-4000:]}")
        if _healthy(server.url):
            return
        time.sleep(0.5)
    raise AssertionError(f"no /health in {timeout:.0f} s:\n{server.log.read_text()[-4000:]}")


def _gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.fixture(scope="module")
def server(postgres_database, tmp_path_factory, smoke_data):
    """`bench server` on the test database, artifacts and cache in tmp, on a free port. The
    clients' cache holds the smoke dataset and frames already (a copy of the data store's)."""
    root = tmp_path_factory.mktemp("server")
    stores.copy_cache(smoke_data / "cache", root / "cache")
    port = free_port()
    command = [sys.executable, "-m", "bench", "server", "--backend-store-uri",
               postgres_database.uri, "--artifacts-destination", str(root / "artifacts"),
               "--port", str(port), "--workers", "2"]  # fmt: skip
    log = root / "server.log"
    with open(log, "w") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, cwd=root)
    handle = TrackingServer(process, f"http://127.0.0.1:{port}", log, root / "cache")
    try:
        _wait_for_health(handle)
        handle.children = [p.pid for p in psutil.Process(process.pid).children(recursive=True)]
        yield handle
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
        for pid in handle.children:  # only if the command failed to stop its own group
            if not _gone(pid):
                os.kill(pid, signal.SIGKILL)


def _bench(server: TrackingServer, *argv: str) -> SimpleNamespace:
    """`bench *argv` run in this process as a client of the server (its environment and
    folder, `TrackingServer.env`): exit status and what it printed."""
    out, err = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as mp:
        for name, value in server.env().items():
            mp.setenv(name, value)
        mp.chdir(server.cache.parent)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(list(argv))
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def test_four_concurrent_runs_finish_and_are_read_back(server, tmp_path, record_property):
    """Four seeds at once all end FINISHED in PostgreSQL with served artifacts; the same
    command again reuses its run, `bench runs --stale` finds nothing, and Table 3 (whose one
    configuration is the seed-0 run) is written from the server without training."""
    started = time.perf_counter()
    processes = [
        subprocess.Popen(
            [sys.executable, "-m", "bench", *SMOKE, "--seed", str(seed)],
            env=server.env(),
            cwd=server.cache.parent,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        for seed in range(4)
    ]
    outputs = [p.communicate(timeout=600) for p in processes]
    wall = time.perf_counter() - started
    record_property("four_concurrent_runs_wall_s", round(wall, 1))
    print(f"\nfour concurrent smoke runs through bench server: {wall:.1f} s wall")
    for seed, (process, (out, err)) in enumerate(zip(processes, outputs)):
        assert process.returncode == 0, f"seed {seed}:\n{out}\n{err[-4000:]}"
    runs = server.runs()
    assert sorted(r.data.tags["bench.seed"] for r in runs) == ["0", "1", "2", "3"]
    assert {r.info.status for r in runs} == {"FINISHED"}
    seed0 = next(r for r in runs if r.data.tags["bench.seed"] == "0")
    names = {a.path for a in server.client().list_artifacts(seed0.info.run_id)}
    assert {"predictions.csv", "config.json", "model"} <= names
    stored = list((server.cache.parent / "artifacts").rglob("predictions.csv"))
    assert len(stored) == 4, "artifacts are not in the server's --artifacts-destination"

    again = _bench(server, *SMOKE, "--seed", "0")
    assert again.returncode == 0, again.stderr[-4000:]
    assert f"run {seed0.info.run_id} FINISHED (reused)" in again.stdout
    stale = _bench(server, "runs", "--stale")
    assert stale.returncode == 0 and "no RUNNING runs" in stale.stdout, stale.stderr[-4000:]

    table = _bench(server, "table", "3", "--profile", "smoke", "--out", str(tmp_path))
    assert table.returncode == 0, table.stdout[-4000:] + table.stderr[-4000:]
    after = server.runs()
    assert len(after) == 4, (
        "bench table 3 trained a run; code versions: "
        f"{sorted({r.data.tags['bench.code_version'] for r in after})}"
    )
    markdown = (tmp_path / "smoke" / "table3.md").read_text()
    assert markdown.count(f"{seed0.info.run_id} | FINISHED, reused") == 4
    assert (tmp_path / "smoke" / "table3.csv").stat().st_size > 0


def test_sigkilled_run_is_found_stale_and_marked_killed_through_the_server(server):
    """A run SIGKILLed after its first epoch stays RUNNING in the store; `bench runs` sees
    that its process is gone, and `bench runs --stale` ends it KILLED over REST."""
    process = subprocess.Popen([sys.executable, "-m", "bench", *SMOKE, "--seed", "0",
                                "--set", "epochs=40"], env=server.env(),
                               cwd=server.cache.parent, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        run = _wait_for_first_epoch(server, process)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    run_id = run.info.run_id
    assert server.client().get_run(run_id).info.status == "RUNNING"

    looked = _bench(server, "runs")
    assert looked.returncode == 0, looked.stderr[-4000:]
    assert f"STALE   {run_id}" in looked.stdout and "mark it with --stale" in looked.stdout
    assert server.client().get_run(run_id).info.status == "RUNNING"  # looking marks nothing

    swept = _bench(server, "runs", "--stale")
    assert swept.returncode == 0, swept.stderr[-4000:]
    assert f"STALE   {run_id}" in swept.stdout and "now KILLED" in swept.stdout
    ended = server.client().get_run(run_id)
    assert ended.info.status == "KILLED"
    assert "found stale" in ended.data.tags["bench.error"]
    assert f"--resume {run_id}" in swept.stdout


def _wait_for_first_epoch(server: TrackingServer, process: subprocess.Popen, timeout=240.0):
    """The RUNNING run of `process` once its first epoch's metrics are in the store."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert process.poll() is None, f"the run exited ({process.returncode}) before an epoch"
        for run in server.runs():
            mine = run.data.tags.get("bench.pid") == str(process.pid)
            if mine and run.info.status == "RUNNING" and "val_loss" in run.data.metrics:
                return run
        time.sleep(0.5)
    raise AssertionError("the run logged no epoch in time")


def test_sigterm_stops_the_server_and_leaves_no_process(server):
    """SIGTERM to `bench server` stops MLflow's whole process group (server and workers)."""
    assert server.children, "bench server started no server process"
    group = os.getpgid(server.children[0])
    server.process.send_signal(signal.SIGTERM)
    assert server.process.wait(timeout=60) == 0
    deadline = time.time() + 10
    while time.time() < deadline and not all(_gone(pid) for pid in server.children):
        time.sleep(0.2)
    assert all(_gone(pid) for pid in server.children)
    left = [p.pid for p in psutil.process_iter() if _pgid(p.pid) == group and not _gone(p.pid)]
    assert left == [], f"processes of the server's group still running: {left}"
    assert not _healthy(server.url)
    log = server.log.read_text()
    assert f"export MLFLOW_TRACKING_URI={server.url}" in log


def _pgid(pid: int) -> int | None:
    try:
        return os.getpgid(pid)
    except ProcessLookupError:
        return None
