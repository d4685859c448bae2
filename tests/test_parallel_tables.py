"""`bench table N --jobs K`: the missing configurations trained as submitit jobs, then the table
rendered from the store as the serial path renders it.

The tests marked `slow` run real submitit LocalExecutor jobs with the real harness on the
smoke profile, against a SQLite store and a cache in the test's folder. The others replace
`submitit.AutoExecutor` / `LocalExecutor` with a recording fake (no Slurm needed).
"""

from __future__ import annotations

import dataclasses
import os
import pickle
from pathlib import Path

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench.cli import main
from bench.lifecycle import harness, identity
from bench.tables import TABLES, Column, Row, RunBook, Table, regenerate
from bench.tables import parallel as par
from bench.tables.runbook import Attempt

# A table of two cheap smoke configurations; row "h_again" shares row "h"'s run (one job).
_OURS = tuple(
    Column(name, name.upper(), f"test_{name}", in_paper=False)
    for name in ("rmse", "mae", "mse", "r2")
)
#: Two configurations of a frame model (what the jobs do is tested, not the network:
#: resnet50 trains a smoke step in a third of tdl_simplified's time), one of them twice.
PAR_TABLE = Table(
    number="par",
    caption="Two smoke configurations (test of bench table --jobs).",
    label_header="Run",
    rows=(
        Row("h", "ResNet-50, window 32", "resnet50"),
        Row("h_again", "the same run again", "resnet50"),
        Row("i", "ResNet-50, window 16", "resnet50", window=16),
    ),
    columns=_OURS,
    in_paper=False,
)


def _runs(experiment: str = "visforce-smoke") -> list:
    client = MlflowClient()
    found = client.get_experiment_by_name(experiment)
    return [] if found is None else client.search_runs([found.experiment_id])


def _table(out: Path, number: str, profile: str = "smoke") -> pd.DataFrame:
    return pd.read_csv(out / profile / f"table{number}.csv", dtype={"key": str}).set_index("key")


# --------------------------------------------------------------------------- threads, options


def test_local_jobs_share_the_cores_and_the_rendering_asks_for_the_same_threads(monkeypatch):
    monkeypatch.setattr(par.os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    local = par.ParallelOptions(jobs=4)
    assert par.table_threads(local, None) == 4
    assert par.table_threads(par.ParallelOptions(jobs=32), None) == 1  # never below 1
    assert par.table_threads(par.ParallelOptions(jobs=3), None) == 5
    assert par.table_threads(local, 2) == 2  # --threads wins
    assert par.table_threads(None, None) is None  # serial: the harness's default
    assert par.table_threads(par.ParallelOptions(jobs=2, executor="slurm"), None) == 1
    slurm = par.ParallelOptions(jobs=2, executor="slurm", cpus_per_job=6)
    assert par.table_threads(slurm, None) == 6
    assert "16 cores // --jobs 4" in par.describe_threads(local, None)
    assert "--threads 4" in par.describe_threads(local, None)
    assert "8 jobs x 4 threads > 16 cores" in par.describe_threads(par.ParallelOptions(jobs=8), 4)
    with pytest.raises(ValueError, match="--threads: expected an integer >= 1"):
        par.table_threads(local, 0)


def test_a_profile_with_fixed_threads_keeps_them_and_fills_the_cores_with_jobs(monkeypatch):
    monkeypatch.setattr(par.os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    local = par.ParallelOptions(jobs=4)
    # smoke and quick fix one thread per run: whatever the job count, the hash stays.
    assert par.table_threads(local, None, "smoke") == par.table_threads(local, None, "quick") == 1
    assert par.table_threads(local, None, "paper") == 4  # no fixed count: cores // jobs
    assert par.table_threads(local, 2, "quick") == 2  # --threads still wins
    assert "the quick profile's" in par.describe_threads(local, None, "quick")
    assert "the smoke profile's" in par.describe_threads(None, None, "smoke")
    # Without --jobs: one job per usable core where a run has one thread, else one job.
    assert par.default_jobs("smoke") == par.default_jobs("quick") == 16
    assert par.default_jobs("paper") == 1
    monkeypatch.setattr(par.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert par.default_jobs("quick") == 1


class _CostlyConfig:
    def __init__(self, model, epochs=2, stride=1, fraction=1.0):
        self.model, self.epochs, self.target_stride, self.train_fraction = (
            model, epochs, stride, fraction)  # fmt: skip

    def model_kwargs(self):
        return {"window": 32, "image_size": 32, "width": 0.125}


def test_jobs_are_estimated_by_flops_x_clips_x_epochs():
    from bench.recipe.timing import model_summary

    size = {"window": 32, "image_size": 32, "width": 0.125}
    vgg, resnet = (model_summary(m, **size)["gflops"] for m in ("vgg19_lstm", "resnet50"))
    assert par.estimated_cost(_CostlyConfig("vgg19_lstm")) == pytest.approx(vgg * 2)
    assert par.estimated_cost(_CostlyConfig("resnet50", 4, 2, 0.5)) == pytest.approx(resnet)
    assert vgg > resnet  # the per-frame CNN + LSTM is far heavier than a one-frame CNN


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--executor", "slurm"], "--executor: only with --jobs K"),
        (["--partition", "gpu"], "--partition: only with --jobs K"),
        (["--jobs", "2", "--partition", "gpu"], "--partition: only with --executor slurm"),
        (["--jobs", "2", "--cpus-per-job", "4"], "--cpus-per-job: only with --executor slurm"),
    ],
)
def test_option_errors_name_the_option(store, capsys, argv, message):
    assert main(["table", "3", "--profile", "smoke", *argv]) == 2
    assert message in capsys.readouterr().err
    assert _runs() == []


@pytest.mark.parametrize("argv", [["--jobs", "0"], ["--threads", "0"], ["--time-limit", "x"]])
def test_bad_numbers_are_refused_by_the_parser(store, capsys, argv):
    assert main(["table", "3", "--profile", "smoke", *argv]) == 2
    assert f"argument {argv[0]}" in capsys.readouterr().err


def test_threads_reach_the_run_configuration_and_a_recorded_attempt_is_final(monkeypatch):
    row = TABLES["5"].row("1")
    assert "threads" not in RunBook(profile="smoke", data=None, split="random", experiment=None,
                                    progress=False).arguments(row, 0)["sets"]  # fmt: skip
    book = RunBook(
        profile="smoke", data=None, split="random", experiment=None, progress=False, threads=3
    )
    arguments = book.arguments(row, 0)
    assert arguments["sets"] == {"augment": False, "pathways": "scene", "threads": 3}
    assert harness.resolve_config(**arguments).threads == 3
    monkeypatch.setattr(harness, "run", lambda *a, **k: pytest.fail("must not train"))
    failed = Attempt(seed=0, error="job 7 failed: RuntimeError: boom")
    book.record(row, 0, failed)
    assert book.attempt(row, 0) is failed


# --------------------------------------------------------------------------- a recording executor


class FakeJob:
    """A submitit job that has already ended, with a result or a FailedJobError."""

    def __init__(self, number: int, job, error: str | None):
        self.job_id = str(1000 + number)
        self.job = job
        self.paths = type("Paths", (), {"stderr": Path(f"/jobs/{self.job_id}_0_log.err")})()
        self._error = error

    def done(self) -> bool:
        return True

    def exception(self):
        if self._error is None:
            return None
        from submitit.core.utils import FailedJobError

        trace = f"Traceback (most recent call last):\n  ...\n{self._error}"
        return FailedJobError(f"Job (task=0) failed during processing with trace:\n"
                              f"----------------------\n{trace}\n----------------------\n"
                              "You can check full logs at paths: ...")  # fmt: skip

    def result(self):
        return {"label": self.job.label, "run_id": f"run{self.job_id}", "status": "FINISHED"}

    def cancel(self, check: bool = True) -> None:
        pass


class FakeExecutor:
    """Records how it was made, its parameters and what was submitted to it."""

    made: list[FakeExecutor] = []
    error: str | None = "RuntimeError: CUDA out of memory"

    def __init__(self, folder, cluster=None, **kwargs):
        self.folder, self.cluster, self.kwargs = Path(folder), cluster, kwargs
        self.parameters: dict = {}
        self.submitted: list = []
        self.function = None
        FakeExecutor.made.append(self)

    def update_parameters(self, **parameters):
        self.parameters.update(parameters)

    def map_array(self, function, items):
        self.function = function
        start = len(self.submitted)
        self.submitted += list(items)
        return [FakeJob(start + k, job, self.error) for k, job in enumerate(items)]

    def submit(self, function, item):
        (job,) = self.map_array(function, [item])
        return job


@pytest.fixture
def fake_executor(store, monkeypatch):
    """Both submitit executors replaced by FakeExecutor; no FINISHED run anywhere."""
    import submitit

    FakeExecutor.made = []
    FakeExecutor.error = "RuntimeError: CUDA out of memory"
    monkeypatch.setattr(submitit, "AutoExecutor", FakeExecutor)
    monkeypatch.setattr(submitit, "LocalExecutor", FakeExecutor)
    monkeypatch.setattr(identity, "find_run", lambda config, experiment=None: None)
    return FakeExecutor


def _distinct_configurations(number: str) -> int:
    book = RunBook(profile="smoke", data=None, split="random", experiment=None, progress=False)
    return len({book.key(row, 0) for row in TABLES[number].rows})


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_slurm_executor_gets_partition_gpus_time_limit_and_cpus(
    fake_executor, store, monkeypatch, capsys
):
    trained: list = []
    monkeypatch.setattr(harness, "run", lambda config, **_: trained.append(config))
    # The paper profile leaves threads to the executor (smoke and quick fix one per run).
    code = main(["table", "5", "--profile", "paper", "--out", "out", "--jobs", "3",
                 "--executor", "slurm", "--partition", "gpu-a100", "--gpus-per-job", "1",
                 "--time-limit", "90", "--cpus-per-job", "4"])  # fmt: skip
    assert code == 1  # every job failed: the rows render as failed, as a serial failure does
    (executor,) = fake_executor.made
    assert executor.cluster == "slurm"
    assert executor.folder.parent == store / "cache" / "submitit"
    params = executor.parameters
    from submitit.auto.auto import AutoExecutor  # the real classes, not the fakes
    from submitit.slurm.slurm import SlurmExecutor

    shared, slurm = AutoExecutor._valid_parameters(), SlurmExecutor._valid_parameters()
    assert all(k in shared or k.removeprefix("slurm_") in slurm for k in params), params
    assert params["slurm_partition"] == "gpu-a100"
    assert (params["gpus_per_node"], params["timeout_min"], params["cpus_per_task"]) == (1, 90, 4)
    assert params["slurm_array_parallelism"] == 3  # at most --jobs at once, one array
    setup = params["slurm_setup"]
    assert "export OMP_NUM_THREADS=4" in setup  # threads default to --cpus-per-job
    assert f"export MLFLOW_TRACKING_URI=sqlite:///{store}/mlflow.db" in setup
    assert f"export VISFORCE_CACHE={store / 'cache'}" in setup
    assert executor.function is par.train_job
    assert len(executor.submitted) == _distinct_configurations("5")
    assert {job.arguments["sets"]["threads"] for job in executor.submitted} == {4}
    assert {job.expected["threads"] for job in executor.submitted} == {4}
    assert trained == []  # a failed job is not trained again in this process
    table = _table(store / "out", "5", "paper")
    assert (table["status"] == "failed").all()
    assert table["error"].str.contains("RuntimeError: CUDA out of memory").all()
    assert table["error"].str.contains(r"job 10\d\d failed").all()
    printed = capsys.readouterr().out
    assert "runs use threads=4 (--cpus-per-job)" in printed
    assert "without a FINISHED run" in printed


def test_slurm_without_slurm_is_a_clear_error(store, capsys):
    import shutil

    if shutil.which("srun"):
        pytest.skip("this machine has Slurm")
    argv = ["table", "3", "--profile", "smoke", "--jobs", "2", "--executor", "slurm"]
    assert main(argv) == 2
    assert "--executor slurm: Could not detect" in capsys.readouterr().err


def test_local_jobs_default_to_cores_over_jobs_threads_for_jobs_and_rendering(
    fake_executor, store, monkeypatch, capsys
):
    monkeypatch.setattr(par.os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    fake_executor.error = None  # the jobs end with FINISHED runs; the rendering asks for them
    asked: list = []

    def render_run(config, **_):
        asked.append(config)
        raise RuntimeError("no such run in this test")

    monkeypatch.setattr(harness, "run", render_run)
    # The paper profile does not fix its threads: K local jobs divide the cores.
    assert main(["table", "3", "--profile", "paper", "--out", "out", "--jobs", "2"]) == 1
    (executor,) = fake_executor.made
    assert executor.cluster is None  # LocalExecutor(folder=...)
    assert executor.parameters["timeout_min"] == par.DEFAULT_TIME_LIMIT_MIN
    assert "export OMP_NUM_THREADS=4" in executor.parameters["setup"]
    (job,) = executor.submitted  # Table 3: four rows, one configuration
    assert job.arguments["sets"] == {"threads": 4}
    assert [config.threads for config in asked] == [4]  # the same configuration, rendered
    assert "runs use threads=4 (8 cores // --jobs 2)" in capsys.readouterr().out


@pytest.mark.slow  # over 5 s (docs/testing.md)
def test_without_jobs_a_one_thread_profile_submits_one_job_per_core(
    fake_executor, store, monkeypatch, capsys
):
    monkeypatch.setattr(par.os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    fake_executor.error = None
    monkeypatch.setattr(harness, "run", lambda config, **_: (_ for _ in ()).throw(
        RuntimeError("no such run in this test")))  # fmt: skip
    assert main(["table", "5", "--profile", "smoke", "--out", "out"]) == 1
    (executor,) = fake_executor.made
    assert {job.arguments["sets"]["threads"] for job in executor.submitted} == {1}
    assert "export OMP_NUM_THREADS=1" in executor.parameters["setup"]
    costs = [job.cost for job in executor.submitted]
    assert costs == sorted(costs, reverse=True)  # longest first
    printed = capsys.readouterr().out
    assert "runs use threads=1 (the smoke profile's)" in printed
    assert "8 at a time" in printed
    # --jobs 1: the serial regeneration in this process, no executor.
    fake_executor.made.clear()
    assert main(["table", "5", "--profile", "smoke", "--out", "out", "--jobs", "1"]) == 1
    assert fake_executor.made == []


# --------------------------------------------------------------------------- real local jobs


def _submitit_folders(store: Path) -> list[Path]:
    root = store / "cache" / "submitit"
    return sorted(root.iterdir()) if root.exists() else []


@pytest.mark.slow
def test_local_jobs_train_the_missing_runs_once_and_equal_a_serial_regeneration(
    store, monkeypatch, capsys
):
    monkeypatch.setitem(TABLES, "par", PAR_TABLE)
    argv = ["table", "par", "--profile", "smoke", "--jobs", "2", "--executor", "local",
            "--threads", "1", "--out", "out"]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "runs use threads=1 (--threads)" in printed
    assert "submitting 2 job(s) to the local executor" in printed
    runs = _runs()
    assert len(runs) == 2 and {r.info.status for r in runs} == {"FINISHED"}
    assert {r.data.tags["bench.threads"] for r in runs} == {"1"}
    assert {r.data.params["threads"] for r in runs} == {"1"}
    pids = {r.data.tags["bench.pid"] for r in runs}
    assert str(os.getpid()) not in pids and len(pids) == 2  # trained in two job processes
    # The submitit folder: each job's logs and its result, the run it trained.
    (folder,) = _submitit_folders(store)
    results = [pickle.loads(p.read_bytes()) for p in sorted(folder.glob("*_result.pkl"))]
    assert [outcome for outcome, _ in results] == ["success", "success"]
    assert {r["run_id"] for _, r in results} == {r.info.run_id for r in runs}
    assert len(list(folder.glob("*_log.out"))) == len(list(folder.glob("*_log.err"))) == 2
    assert all("FINISHED" in p.read_text() for p in folder.glob("*_log.out"))
    parallel = _table(store / "out", "par")
    assert (parallel["status"] == "finished").all()
    assert parallel.loc["h", "run_ids"] == parallel.loc["h_again", "run_ids"]
    assert "CPU threads 1" in (store / "out" / "smoke" / "tablepar.md").read_text()

    # Again: nothing is missing, nothing is submitted or trained.
    assert main(argv) == 0
    assert "no job to submit" in capsys.readouterr().out
    assert len(_runs()) == 2 and len(_submitit_folders(store)) == 1

    # A serial regeneration with threads=1 on a fresh store: the same configurations, trained
    # once each in this process, give the same numbers to the last digit.
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{store}/serial.db")
    regenerate("par", profile="smoke", threads=1, out_dir=store / "serial", progress=False)
    serial_runs = _runs()
    assert len(serial_runs) == 2
    assert {r.data.tags["bench.pid"] for r in serial_runs} == {str(os.getpid())}
    hashes = {r.data.tags["bench.config_hash"] for r in runs}
    assert {r.data.tags["bench.config_hash"] for r in serial_runs} == hashes
    serial = _table(store / "serial", "par")
    columns = ["rmse", "mae", "mse", "r2"]
    assert serial[columns].equals(parallel[columns])
    assert (serial[columns].notna()).all().all()


@pytest.fixture
def crashing_model(store, toy_model):
    """`crash_in_job_model.py`, a model whose forward raises, for `--model-file`."""
    return toy_model.write(
        "crash_in_job", family="crash", crash="boom from the job's model", register=False
    )


@pytest.mark.slow
def test_a_failed_local_job_renders_as_failed_and_exits_1(
    store, crashing_model, monkeypatch, capsys
):
    """The job loads the model file through VISFORCE_MODEL_FILES, trains, fails: its row
    renders as failed with the job's error, and nothing is trained again in this process."""
    crash = Row("crash", "a model that crashes", "crash_in_job", window=16)
    table = dataclasses.replace(PAR_TABLE, rows=(crash,))
    monkeypatch.setitem(TABLES, "par", table)
    monkeypatch.setattr(harness, "run", lambda *a, **k: pytest.fail("trained in the parent"))
    argv = ["--model-file", str(crashing_model), "table", "par", "--profile", "smoke",
            "--jobs", "2", "--threads", "1", "--out", "out"]  # fmt: skip
    assert main(argv) == 1
    printed = capsys.readouterr().out
    assert "FAILED (job" in printed and "without a FINISHED run" in printed
    row = _table(store / "out", "par").loc["crash"]
    assert row["status"] == "failed"
    assert "RuntimeError: boom from the job's model" in row["error"]
    (run,) = _runs()
    assert run.info.status == "FAILED"
    assert "boom from the job's model" in run.data.tags["bench.error"]
