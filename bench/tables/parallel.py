"""`bench table N [--jobs K]`: train a table's missing runs as parallel jobs, then render as usual.

By default a profile that fixes one thread per run (smoke, quick) trains its missing runs as
one local process per usable core (`default_jobs`), side by side; `--jobs 1` trains them one
after another in this process.

The serial regeneration asks the harness for every row in turn, in this process. With
`--jobs K` the configurations of the table's rows x seeds that have no FINISHED run yet
(`bench.lifecycle.identity.find_run`, which never trains) and no reference run to be read
at their budget (`bench.tables.reference`) are first submitted through submitit -- a
`LocalExecutor` here or an `AutoExecutor(cluster="slurm")` -- one job per configuration, each
one `bench run` (`train_job`). Every job logs to the same tracking store, so the serial
regeneration then finds their FINISHED runs and trains nothing (docs/architecture.md, "Runs,
cache, tables", "Scaling out"). A failed job is recorded in the run book: its rows render as
failed, as a failed serial training does.

Threads: `threads` is part of every run's configuration hash (`bench.recipe.config.RunConfig`). A
profile that fixes it (one thread: smoke, quick) keeps it whatever the job count, so its
numbers are the same on every machine. Otherwise K local jobs share this machine's cores,
so each gets `max(1, cores // K)` threads (unless `--threads` says otherwise), as its
`threads` setting and as OMP_NUM_THREADS, and the rendering afterwards asks for runs with
that same thread count (`table_threads`).

Jobs are submitted longest first (by the FLOPs of one epoch's training, a cheap estimate of
`bench perf train`'s cost), a new one as soon as one ends, so the cores stay busy to the end.
Inference time is not measured in a job: `bench.lifecycle.speed.time_runs` times each
architecture alone once every job has ended.
"""

from __future__ import annotations

import os
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.lifecycle.host import available_cores
from bench.lifecycle.speed import time_alone
from bench.recipe import kernels
from bench.store.tracking import experiment_name
from bench.tables.declarations import Row, Table
from bench.tables.reference import read_at_budget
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


def default_jobs(profile: str) -> int:
    """Parallel local jobs of `bench table` without `--jobs`: one per usable core for a
    profile that fixes its runs' threads (cores // threads), else 1 (one run at a time,
    with the threads of the machine)."""
    from bench.recipe.config import PROFILES

    fixed = PROFILES[profile].threads
    return max(1, available_cores() // fixed) if fixed else 1


def table_threads(
    options: ParallelOptions | None, threads: int | None, profile: str | None = None
) -> int | None:
    """The `threads` setting of a table's runs; None: the harness's default (serial only).

    `threads` given wins, then the profile's own fixed count. Otherwise K local jobs get
    `max(1, cores // K)` each, so together they do not oversubscribe the cores, and a Slurm
    job gets `--cpus-per-job` (else 1). Because `threads` is hashed, the rendering must ask
    for this same count.
    """
    from bench.recipe.config import PROFILES

    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"--threads: expected an integer >= 1, got {threads!r}")
        return threads
    if options is None:
        return None
    if profile is not None and PROFILES[profile].threads:
        return PROFILES[profile].threads
    if options.executor == "local":
        return max(1, available_cores() // options.jobs)
    return options.cpus_per_job or 1


def describe_threads(
    options: ParallelOptions | None, threads: int | None, profile: str | None = None
) -> str:
    """One line for the console: the thread count of the table's runs, and why."""
    from bench.recipe.config import PROFILES, default_threads

    chosen = table_threads(options, threads, profile)
    fixed = PROFILES[profile].threads if profile is not None else None
    if chosen is None:
        count, why = (
            (fixed, f"the {profile} profile's")
            if fixed
            else (default_threads(), "the default: OMP_NUM_THREADS, else the cores of this process")
        )
        return (f"runs use threads={count} ({why}); threads is part of each run's "
                "configuration")  # fmt: skip
    why = "--threads"
    if threads is None and fixed:
        why = f"the {profile} profile's"
    elif threads is None and options is not None and options.executor == "local":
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
    cost: float = 0.0  # an estimate of its training time (longest first), arbitrary units


def train_job(job: Job) -> dict[str, Any]:
    """The submitted function: one `bench run` (resolve the configuration, train and log it,
    or reuse its FINISHED run) in the job's own process; returns the run's id and status."""
    os.environ.update(job.env)  # for executors whose jobs do not inherit the environment
    from bench.lifecycle import harness

    config = harness.resolve_config(**job.arguments)
    if config.to_dict() != job.expected:
        changed = sorted(k for k, v in config.to_dict().items() if job.expected.get(k) != v)
        raise RuntimeError(f"{job.label}: the job resolved another configuration than the "
                           f"submitter (differs in {', '.join(changed)}); check its environment")  # fmt: skip
    # The inference time is measured later, alone (`bench.lifecycle.speed`), not beside other jobs.
    # A run that a stop cut off (KILLED, its checkpoint kept) continues from its checkpoint.
    outcome = harness.run(
        config, experiment=job.experiment, progress=False, time_inference=False, resume_killed=True
    )
    return {"label": job.label, "run_id": outcome.run_id, "status": outcome.status,
            "reused": bool(outcome.reused)}  # fmt: skip


def job_environment(threads: int, cpu_isa: str = kernels.FLOOR) -> dict[str, str]:
    """What every job must see: this process's tracking store and cache (absolute: a job's
    working directory may differ), model files, tuned file, threads and CPU kernels."""
    import mlflow

    from bench.recipe.paths import cache_root
    from bench.recipe.tuning import TUNED_ENV
    from bench.registry import MODEL_FILES_ENV

    env = {"MLFLOW_TRACKING_URI": _absolute_uri(mlflow.get_tracking_uri()),
           "VISFORCE_CACHE": str(cache_root().resolve()), "OMP_NUM_THREADS": str(threads)}  # fmt: skip
    env.update({k: v for k, v in kernels.environment(cpu_isa).items() if v is not None})
    env.update({k: os.environ[k] for k in (MODEL_FILES_ENV, TUNED_ENV) if os.environ.get(k)})
    return env


def _absolute_uri(uri: str) -> str:  # the same store from any working directory
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return "sqlite:///" + str(Path(uri[len("sqlite:///") :]).resolve())
    if ":" not in uri:  # a bare path (MLflow's file store)
        return Path(uri).resolve().as_uri()
    return uri


def estimated_cost(config) -> float:
    """A cheap stand-in for a run's training time, to submit the longest first: GFLOPs of a
    clip (meta device, nothing computed) x training clips x the epoch budget."""
    from bench.lifecycle.speed import model_size

    try:
        gflops = model_size(config)["gflops"]
    except Exception:  # an estimate only: a model that cannot be counted goes last
        return 0.0
    return gflops * config.train_fraction * config.epochs / config.target_stride


def missing_jobs(
    book: RunBook, tables: list[Table], seeds: int, env: dict[str, str], every: list | None = None
) -> tuple[list[Job], list[tuple[Row, int]]]:
    """The jobs for the tables' rows x seeds without a FINISHED run (one per configuration:
    rows that share a run share a job), longest first, and each job's (row, seed). A
    configuration that cannot be resolved or looked up is left to the serial pass, which
    reports it. `every` (when given) receives every resolved configuration."""
    from bench.lifecycle import harness, identity

    jobs: list[Job] = []
    where: list[tuple[Row, int]] = []
    seen: set[tuple] = set()
    for table in tables:
        for row in table.rows:
            if book.skip_reason(row) is not None:  # the data cannot hold it: the table says why
                continue
            for seed in range(seeds):
                if book.key(row, seed) in seen:
                    continue
                seen.add(book.key(row, seed))
                try:
                    arguments = book.arguments(row, seed)
                    if arguments["data"] is not None:
                        arguments["data"] = str(Path(arguments["data"]).expanduser().resolve())
                    config = harness.resolve_config(**arguments)
                    if every is not None:
                        every.append(config)
                    if identity.find_run(config, experiment=book.experiment) is not None:
                        continue
                    if not book.reference and read_at_budget(config, book.experiment):
                        continue  # read from its reference run (`bench.tables.reference`)
                except Exception as err:  # refused or unreadable: the rendering says why
                    print(f"not submitted: Table {table.number} row {row.key} seed {seed}: "
                          f"{type(err).__name__}: {err}", flush=True)  # fmt: skip
                    continue
                label = f"Table {table.number} row {row.key} seed {seed}"
                jobs.append(Job(f"{label} ({row.describe(book.profile)})", arguments,
                                config.to_dict(), book.experiment, dict(env),
                                estimated_cost(config)))  # fmt: skip
                where.append((row, seed))
    order = sorted(range(len(jobs)), key=lambda k: -jobs[k].cost)  # stable: ties keep order
    return [jobs[k] for k in order], [where[k] for k in order]


def make_executor(options: ParallelOptions, folder: Path, env: dict[str, str], threads: int):
    """The submitit executor of `options`, its jobs' environment exported in their setup."""
    import submitit

    setup = [f"export {name}={shlex.quote(value)}" for name, value in sorted(env.items())]
    setup += [f"unset {name}" for name in kernels.VARIABLES if name not in env]  # native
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
    starts every job it is given at once, so local jobs are submitted one at a time, the
    next as soon as a running one ends, in the given order (longest first), and each
    running job's progress (its epochs, from the tracking store) is printed as it moves.
    """
    import submitit

    if options.executor != "local":
        try:
            submitted = executor.map_array(train_job, jobs)
        except submitit.core.utils.FailedSubmissionError as err:  # sbatch refused them
            raise SubmissionError(f"--executor {options.executor}: {err}") from err
        _wait(submitted, {id(s): j.label for s, j in zip(submitted, jobs)}, options)
        return [_outcome(job) for job in submitted]
    outcomes: list[str | None] = [None] * len(jobs)
    pending = list(range(len(jobs)))
    running: dict[int, Any] = {}  # index -> submitted job
    watch = Progress(jobs)
    try:
        while pending or running:
            while pending and len(running) < options.jobs:
                index = pending.pop(0)
                running[index] = executor.submit(train_job, jobs[index])
                print(f"job {running[index].job_id} started ({len(jobs) - len(pending)} of "
                      f"{len(jobs)}): {jobs[index].label}; log "
                      f"{running[index].paths.stderr}", flush=True)  # fmt: skip
            for index, job in list(running.items()):
                if job.done():
                    outcomes[index] = _outcome(job)
                    _say(job, jobs[index].label)
                    del running[index]
            watch.report({index: job.job_id for index, job in running.items()})
            if running:
                time.sleep(_POLL_S["local"])
    except KeyboardInterrupt:
        for job in running.values():
            job.cancel(check=False)
        raise
    return outcomes


def _wait(submitted: list, label: dict, options: ParallelOptions) -> None:
    import submitit

    try:
        for done in submitit.helpers.as_completed(
            submitted, poll_frequency=_POLL_S[options.executor]
        ):
            _say(done, label[id(done)])
    except KeyboardInterrupt:
        for job in submitted:
            job.cancel(check=False)
        raise


class Progress:
    """One line per running job whenever it finishes an epoch: epochs so far of the budget,
    the last validation R2 and seconds per epoch, read from the tracking store (the job
    logs every epoch there), at most every `every` seconds."""

    def __init__(self, jobs: list[Job], every: float = 10.0) -> None:
        self.jobs = jobs
        self.every = every
        self.last = 0.0
        self.epochs: dict[int, int] = {}
        self.hashes: dict[int, str | None] = {}

    def _hash(self, index: int) -> str | None:
        if index not in self.hashes:
            try:
                from bench.recipe.config import RunConfig
                from bench.tables.runbook import run_hash

                self.hashes[index] = run_hash(RunConfig(**self.jobs[index].expected))[0]
            except Exception:  # progress is a courtesy: a job is never failed by it
                self.hashes[index] = None
        return self.hashes[index]

    def report(self, running: dict[int, str]) -> None:
        now = time.monotonic()
        if not running or now - self.last < self.every:
            return
        self.last = now
        try:
            import mlflow

            client = mlflow.MlflowClient()
            for index, job_id in running.items():
                chash = self._hash(index)
                if chash is not None:
                    self._report_one(client, index, job_id, chash)
        except Exception:  # the store may be busy (SQLite): try again at the next poll
            return

    def _report_one(self, client, index: int, job_id: str, chash: str) -> None:
        job = self.jobs[index]
        experiment = client.get_experiment_by_name(
            experiment_name(job.expected["profile"], job.experiment)
        )
        if experiment is None:
            return
        runs = client.search_runs(
            [experiment.experiment_id],
            filter_string=f"tags.`bench.config_hash` = '{chash}' and attributes.status = 'RUNNING'",
            max_results=1,
        )
        if not runs:
            return
        run = runs[0]
        history = client.get_metric_history(run.info.run_id, "val_loss")
        if len(history) == self.epochs.get(index, 0):
            return
        self.epochs[index] = len(history)
        seconds = client.get_metric_history(run.info.run_id, "epoch_seconds")
        per_epoch = sum(m.value for m in seconds) / max(len(seconds), 1)
        budget = self.jobs[index].expected["epochs"]
        r2 = run.data.metrics.get("val_r2", float("nan"))
        print(f"job {job_id} epoch {len(history)}/{budget} val_r2 {r2:.3f} "
              f"({per_epoch:.0f} s/epoch): {self.jobs[index].label}", flush=True)  # fmt: skip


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
    from bench.recipe.paths import cache_root
    from bench.store.tracking import experiment_id, experiment_name, open_store

    open_store()  # a new SQLite store is initialised here, not by racing jobs
    env = job_environment(threads, book.profile.cpu_isa)
    every: list = []
    jobs, where = missing_jobs(book, tables, seeds, env, every)
    if not jobs:
        print("every configuration has a FINISHED run: no job to submit", flush=True)
        time_alone(every, book.experiment)
        return []
    experiment_id(experiment_name(book.profile.name, book.experiment))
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
    time_alone(every, book.experiment)
    return failures
