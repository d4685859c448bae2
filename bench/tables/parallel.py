"""`bench table N --jobs K`: train a table's missing runs as submitit jobs, then render as usual.

The serial regeneration asks the harness for every row in turn, in this process. With
`--jobs K` the configurations of the table's rows x seeds that have no FINISHED run yet
(`bench.harness.find_run`, which never trains) are first submitted through submitit -- a
`LocalExecutor` on this machine or an `AutoExecutor(cluster="slurm")` -- one job per
configuration, each the equivalent of one `bench run` (`train_job`: `resolve_config` and
`run` of the harness). Every job logs to the same tracking store, so once all of them have
ended, the ordinary serial regeneration finds their FINISHED runs and trains nothing
(docs/architecture.md, "Runs, cache, tables" and "Scaling out"). A job that failed is
recorded in the run book, so its rows render as failed, as a failed serial training does.

Threads: `threads` is part of every run's configuration hash (`bench.config.RunConfig`). K
local jobs share this machine's cores, so each gets `max(1, cores // K)` threads (unless
`--threads` says otherwise), as its `threads` setting and as OMP_NUM_THREADS, and the
rendering afterwards asks for runs with that same thread count (`table_threads`).
"""

from __future__ import annotations

import os
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.tables.declarations import Row, Table
from bench.tables.runbook import Attempt, RunBook

EXECUTORS = ("local", "slurm")
#: Default wall-clock limit of one job (minutes); submitit's own local default is 2 minutes.
DEFAULT_TIME_LIMIT_MIN = 24 * 60
#: Seconds between two looks at the jobs' states.
_POLL_S = {"local": 1.0, "slurm": 30.0}


class SubmissionError(RuntimeError):
    """The executor could not be made or refused the jobs (e.g. no Slurm on this machine)."""


@dataclass(frozen=True)
class ParallelOptions:
    """How `bench table --jobs K` submits: K jobs at a time, on which executor, with what.

    `partition` and `cpus_per_job` are Slurm's (`slurm_partition`, `cpus_per_task`);
    `gpus_per_job` is `gpus_per_node` of either executor (None: a local job sees the GPUs
    this process sees, a Slurm job none); `time_limit_min` is `timeout_min` of either.
    """

    jobs: int
    executor: str = "local"
    partition: str | None = None
    gpus_per_job: int | None = None
    time_limit_min: int = DEFAULT_TIME_LIMIT_MIN
    cpus_per_job: int | None = None

    def __post_init__(self) -> None:
        for name, value, low in (("--jobs", self.jobs, 1), ("--time-limit", self.time_limit_min, 1),
                                 ("--gpus-per-job", self.gpus_per_job, 0),
                                 ("--cpus-per-job", self.cpus_per_job, 1)):  # fmt: skip
            if value is not None and (not isinstance(value, int) or value < low):
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"--executor: expected one of {EXECUTORS}, got {self.executor!r}")
        if self.executor == "local":
            for name, value in (("--partition", self.partition),
                                ("--cpus-per-job", self.cpus_per_job)):  # fmt: skip
                if value is not None:
                    raise ValueError(f"{name}: only with --executor slurm (local jobs share "
                                     "this machine; their threads are --threads)")  # fmt: skip


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), as `default_threads` counts."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def table_threads(options: ParallelOptions | None, threads: int | None) -> int | None:
    """The `threads` setting of a table's runs; None: the harness's default (serial only).

    `threads` given wins. Otherwise K local jobs get `max(1, cores // K)` each, so together
    they do not oversubscribe the cores, and a Slurm job gets `--cpus-per-job` (else 1).
    Because `threads` is hashed, the rendering must ask for this same count.
    """
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"--threads: expected an integer >= 1, got {threads!r}")
        return threads
    if options is None:
        return None
    if options.executor == "local":
        return max(1, available_cores() // options.jobs)
    return options.cpus_per_job or 1


def describe_threads(options: ParallelOptions | None, threads: int | None) -> str:
    """One line for the console: the thread count of the table's runs, and why."""
    from bench.config import default_threads

    chosen = table_threads(options, threads)
    if chosen is None:
        return (f"runs use threads={default_threads()} (the default: OMP_NUM_THREADS, else "
                "the cores of this process); threads is part of each run's configuration")  # fmt: skip
    why = "--threads"
    if threads is None and options is not None and options.executor == "local":
        why = f"{available_cores()} cores // --jobs {options.jobs}"
    elif threads is None:
        why = "--cpus-per-job" if options.cpus_per_job else "the Slurm default"
    line = (f"runs use threads={chosen} ({why}); threads is part of each run's configuration: "
            f"render these runs again with --threads {chosen}")  # fmt: skip
    cores = available_cores()
    if options is not None and options.executor == "local" and chosen * options.jobs > cores:
        line += f" (note: {options.jobs} jobs x {chosen} threads > {cores} cores)"
    return line


@dataclass
class Job:
    """One configuration without a FINISHED run, as a submitted job trains it.

    `arguments` are `resolve_config`'s keyword arguments, `expected` the configuration the
    submitter resolved from them (`RunConfig.to_dict()`), `env` the variables the job needs
    (tracking URI, cache, model files, OMP_NUM_THREADS).
    """

    label: str
    arguments: dict[str, Any]
    expected: dict[str, Any]
    experiment: str | None
    env: dict[str, str] = field(default_factory=dict)


def train_job(job: Job) -> dict[str, Any]:
    """The submitted function: one `bench run` (resolve the configuration, train and log it,
    or reuse its FINISHED run) in the job's own process; returns the run's id and status."""
    os.environ.update(job.env)  # for executors whose jobs do not inherit the environment
    from bench import harness

    config = harness.resolve_config(**job.arguments)
    if config.to_dict() != job.expected:
        changed = sorted(k for k, v in config.to_dict().items() if job.expected.get(k) != v)
        raise RuntimeError(f"{job.label}: the job resolved another configuration than the "
                           f"submitter (differs in {', '.join(changed)}); check its environment")  # fmt: skip
    outcome = harness.run(config, experiment=job.experiment, progress=False)
    return {"label": job.label, "run_id": outcome.run_id, "status": outcome.status,
            "reused": bool(outcome.reused)}  # fmt: skip


def job_environment(threads: int) -> dict[str, str]:
    """What every job must see: the tracking store and cache of this process (as absolute
    names, since a job's working directory may differ), its model files, its threads."""
    import mlflow

    from bench.paths import cache_root
    from bench.registry import MODEL_FILES_ENV

    env = {"MLFLOW_TRACKING_URI": _absolute_uri(mlflow.get_tracking_uri()),
           "VISFORCE_CACHE": str(cache_root().resolve()), "OMP_NUM_THREADS": str(threads)}  # fmt: skip
    if os.environ.get(MODEL_FILES_ENV):
        env[MODEL_FILES_ENV] = os.environ[MODEL_FILES_ENV]
    return env


def _absolute_uri(uri: str) -> str:
    """A tracking URI that names the same store from any working directory."""
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return "sqlite:///" + str(Path(uri[len("sqlite:///") :]).resolve())
    if ":" not in uri:  # a bare path (MLflow's file store)
        return Path(uri).resolve().as_uri()
    return uri


def missing_jobs(
    book: RunBook, tables: list[Table], seeds: int, env: dict[str, str]
) -> tuple[list[Job], list[tuple[Row, int]]]:
    """The jobs for the tables' rows x seeds without a FINISHED run (one per configuration:
    rows that share a run share a job), and each job's (row, seed). A configuration that
    cannot be resolved or looked up is left to the serial pass, which reports it."""
    from bench import harness

    jobs: list[Job] = []
    where: list[tuple[Row, int]] = []
    seen: set[tuple] = set()
    for table in tables:
        for row in table.rows:
            for seed in range(seeds):
                if book.key(row, seed) in seen:
                    continue
                seen.add(book.key(row, seed))
                arguments = book.arguments(row, seed)
                if arguments["data"] is not None:
                    arguments["data"] = str(Path(arguments["data"]).expanduser().resolve())
                try:
                    config = harness.resolve_config(**arguments)
                    if harness.find_run(config, experiment=book.experiment) is not None:
                        continue
                except Exception as err:  # refused or unreadable: the rendering says why
                    print(f"not submitted: Table {table.number} row {row.key} seed {seed}: "
                          f"{type(err).__name__}: {err}", flush=True)  # fmt: skip
                    continue
                label = f"Table {table.number} row {row.key} seed {seed}"
                jobs.append(Job(f"{label} ({row.describe(book.profile)})", arguments,
                                config.to_dict(), book.experiment, dict(env)))  # fmt: skip
                where.append((row, seed))
    return jobs, where


def make_executor(options: ParallelOptions, folder: Path, env: dict[str, str], threads: int):
    """The submitit executor of `options`, its jobs' environment exported in their setup."""
    import submitit

    setup = [f"export {name}={shlex.quote(value)}" for name, value in sorted(env.items())]
    if options.executor == "local":
        executor = submitit.LocalExecutor(folder=folder)
        params: dict[str, Any] = {"timeout_min": options.time_limit_min}
        if options.gpus_per_job is not None:
            params["gpus_per_node"] = options.gpus_per_job
        elif "CUDA_VISIBLE_DEVICES" in os.environ:  # submitit would hide every GPU
            setup.append(f"export CUDA_VISIBLE_DEVICES="
                         f"{shlex.quote(os.environ['CUDA_VISIBLE_DEVICES'])}")  # fmt: skip
        else:
            setup.append("unset CUDA_VISIBLE_DEVICES")
        executor.update_parameters(setup=setup, **params)
        return executor
    try:
        executor = submitit.AutoExecutor(folder=folder, cluster="slurm")
    except RuntimeError as err:  # submitit finds no srun: not on a Slurm cluster
        raise SubmissionError(f"--executor slurm: {err}") from err
    params = {"name": "visforce-table", "timeout_min": options.time_limit_min,
              "cpus_per_task": options.cpus_per_job or threads,
              "slurm_array_parallelism": options.jobs, "slurm_setup": setup}  # fmt: skip
    if options.gpus_per_job is not None:
        params["gpus_per_node"] = options.gpus_per_job
    if options.partition is not None:
        params["slurm_partition"] = options.partition
    executor.update_parameters(**params)
    return executor


def _failure(job, err: BaseException) -> str:
    """A failed job in one line: its exception (the last line of the job's traceback) and
    where its log is."""
    text = str(err)
    parts = text.split("----------------------")
    trace = parts[1] if len(parts) >= 3 else text  # submitit's FailedJobError layout
    lines = [line.strip() for line in trace.splitlines() if line.strip()]
    reason = lines[-1] if lines else type(err).__name__
    return f"job {job.job_id} failed: {reason} (log {job.paths.stderr})"


def run_jobs(executor, options: ParallelOptions, jobs: list[Job]) -> list[str | None]:
    """Submit `jobs`, at most `options.jobs` running at once, and wait for all of them;
    returns, per job, None if it ended with a FINISHED run, else why not.

    Slurm runs the whole array with `slurm_array_parallelism` K. submitit's LocalExecutor
    starts every job it is given at once, so local jobs are submitted K at a time, each
    group with `map_array`, the next once the group has ended.
    """
    import submitit

    size = options.jobs if options.executor == "local" else max(1, len(jobs))
    outcomes: list[str | None] = []
    for start in range(0, len(jobs), size):
        group = jobs[start : start + size]
        try:
            submitted = executor.map_array(train_job, group)
        except submitit.core.utils.FailedSubmissionError as err:  # sbatch refused them
            raise SubmissionError(f"--executor {options.executor}: {err}") from err
        label = {id(s): j.label for s, j in zip(submitted, group)}
        try:
            for done in submitit.helpers.as_completed(
                submitted, poll_frequency=_POLL_S[options.executor]
            ):
                _say(done, label[id(done)])
        except KeyboardInterrupt:
            for job in submitted:
                job.cancel(check=False)
            raise
        outcomes += [_outcome(job) for job in submitted]
    return outcomes


def _outcome(job) -> str | None:
    """None for a job that returned a FINISHED run, else the reason it has none."""
    err = job.exception()
    if err is not None:
        return _failure(job, err)
    result = job.result()
    if result.get("status") != "FINISHED":
        return f"job {job.job_id}: run {result.get('run_id')} is {result.get('status')}"
    return None


def _say(job, label: str) -> None:
    reason = _outcome(job)
    state = "done" if reason is None else f"FAILED ({reason})"
    print(f"job {job.job_id} {state}: {label}", flush=True)


def train_missing(
    book: RunBook, tables: list[Table], seeds: int, options: ParallelOptions, threads: int
) -> list[str]:
    """Train the tables' missing configurations as submitit jobs and wait for them all; a
    failed job is recorded in `book`, so its rows render as failed. Returns the failures."""
    from bench.paths import cache_root
    from bench.tracking import experiment_id, open_store

    open_store()  # a new SQLite store is initialised here, not by racing jobs
    env = job_environment(threads)
    jobs, where = missing_jobs(book, tables, seeds, env)
    if not jobs:
        print("every configuration has a FINISHED run: no job to submit", flush=True)
        return []
    experiment_id(book.experiment or f"visforce-{book.profile.name}")
    folder = cache_root() / "submitit" / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    executor = make_executor(options, folder, env, threads)
    print(f"submitting {len(jobs)} job(s) to the {options.executor} executor, {options.jobs} at "
          f"a time, threads={threads} each; logs in {folder}", flush=True)  # fmt: skip
    failures = []
    for (row, seed), reason in zip(where, run_jobs(executor, options, jobs)):
        if reason is not None:
            book.record(row, seed, Attempt(seed=seed, error=reason))
            failures.append(reason)
    print(f"{len(jobs) - len(failures)} of {len(jobs)} job(s) ended with a FINISHED run",
          flush=True)  # fmt: skip
    return failures
