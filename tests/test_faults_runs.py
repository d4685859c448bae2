"""The faults tier, how a run ends: signals, a damaged checkpoint, runs racing, a full disk,
a tracking server that stops, `bench ui` stopped by its pid, thread counts, a diverging run.

Each fault runs real `bench` processes on a store of its own and is counted before and after
(tests/faultkit.py); `nox -s faults` runs them and writes results/reliability.md.
"""

from __future__ import annotations

import resource
import shlex
import signal
import time
import urllib.request
from pathlib import Path

import faultkit  # tests/faultkit.py
import psutil
import pytest
from faultkit import SMOKE, Store, Trial
from postgres import free_port  # tests/postgres.py


def fault_sigterm(store: Store) -> Trial:
    child = store.start("run", *SMOKE, "--set", "epochs=4")
    run_id = store.wait_for_epoch()
    child.process.send_signal(signal.SIGTERM)
    code = child.wait(120)
    killed = store.run(run_id)
    named = "SIGTERM" in killed.data.tags.get("bench.error", "")
    said = f"--resume {run_id}" in child.err and "Traceback" not in child.err
    # The command the run recorded continues it.
    command = shlex.split(killed.data.tags.get("bench.resume_command", ""))
    recorded = command[:2] == ["bench", "run"] and "epochs=4" in command
    resumed = store.bench(*command[1:]).returncode if recorded else None
    done = store.run(run_id)
    steps = sorted({m.step for m in store.client().get_metric_history(run_id, "val_loss")})
    store.bench("run", *SMOKE, "--set", "epochs=4", "--force")  # uninterrupted, to compare
    finished = store.new_finished()
    exact = len(finished) == 2 and len(set(finished.values())) == 1
    return Trial(
        "SIGTERM after the first epoch of a 4-epoch run, then the resume command the run "
        "recorded (bench.resume_command)",
        "exit 143, run KILLED with SIGTERM in bench.error, its `--resume RUN_ID` printed "
        "without a traceback; the recorded command is `bench run ... epochs=4 ...` and "
        "finishes the run, bench.error gone, val_loss at epochs 0-3, with the test_r2 of an "
        "uninterrupted run",
        f"exit {code}, run {killed.info.status}, SIGTERM in bench.error: {named}, resume "
        f"printed without a traceback: {said}; recorded command as expected: {recorded}, its "
        f"exit {resumed}, run {done.info.status}, bench.error left: "
        f"{'bench.error' in done.data.tags}, val_loss epochs {steps}; resumed test_r2 equals "
        f"an uninterrupted run's: {exact}",
        code == 143 and killed.info.status == "KILLED" and named and said and resumed == 0
        and done.info.status == "FINISHED" and "bench.error" not in done.data.tags
        and steps == [0, 1, 2, 3] and exact,
    )  # fmt: skip


def fault_sigkill(store: Store) -> Trial:
    child = store.start("run", *SMOKE, "--set", "epochs=4")
    run_id = store.wait_for_epoch()
    child.process.kill()
    child.wait(60)
    unmarked = store.run(run_id).info.status  # nobody marked it
    hinted = "mark it with --stale" in store.bench("runs").stdout
    listed = store.bench("runs", "--stale").stdout
    shown = f"STALE   {run_id}" in listed and f"--resume {run_id}" in listed
    stale = store.run(run_id)
    gone = "process gone" in stale.data.tags.get("bench.error", "")
    resumed = store.bench("run", *SMOKE, "--set", "epochs=4", "--resume", run_id)
    final = store.run(run_id)
    return Trial(
        "SIGKILL after the first epoch, then `bench runs`, `bench runs --stale` and `--resume`",
        "still RUNNING after the kill and `bench runs` says to mark it with --stale; "
        "`--stale` lists it as STALE with its resume command and marks it KILLED (process "
        "gone); the resume finishes it without bench.error",
        f"after the kill {unmarked}, `bench runs` hints --stale: {hinted}; listed as STALE "
        f"with its resume command: {shown}; marked {stale.info.status}, process gone in "
        f"bench.error: {gone}; resume exit {resumed.returncode}, run {final.info.status}, "
        f"bench.error left: {'bench.error' in final.data.tags}",
        unmarked == "RUNNING" and hinted and shown and stale.info.status == "KILLED" and gone
        and resumed.returncode == 0 and final.info.status == "FINISHED"
        and "bench.error" not in final.data.tags,
    )  # fmt: skip


def _killed_run(store: Store, epochs: int) -> str:
    """A run stopped by SIGTERM after its first epoch (KILLED, checkpoint kept): its id."""
    child = store.start("run", *SMOKE, "--set", f"epochs={epochs}")
    run_id = store.wait_for_epoch()
    child.process.send_signal(signal.SIGTERM)
    child.wait(120)
    return run_id


def _resume_damaged(store: Store, damage) -> Trial:
    """Resume a KILLED run after `damage` to its checkpoint (which says what it did)."""
    run_id = _killed_run(store, epochs=4)
    checkpoint = store.root / "cache" / "checkpoints" / f"{run_id}.pt"
    store.fault_starts()
    what = damage(checkpoint)
    resumed = store.bench("run", *SMOKE, "--set", "epochs=4", "--resume", run_id)
    status = store.run(run_id).info.status
    traceback = "Traceback" in resumed.stderr
    observed = (f"exit {resumed.returncode}; run KILLED -> {status}; traceback: {traceback}; "
                f"last line: {faultkit.last_line(resumed.stderr)!r}")  # fmt: skip
    if status == "FINISHED":  # resumed from what it read: compare with an uninterrupted run
        store.bench("run", *SMOKE, "--set", "epochs=4", "--force")
        (uninterrupted,) = store.new_finished().values()
        observed += (f"; test_r2 {store.run(run_id).data.metrics['test_r2']:.6f}, an "
                     f"uninterrupted run's {uninterrupted:.6f}")  # fmt: skip
    return Trial(
        f"the checkpoint of a KILLED run {what}, then `--resume`",
        "refused with a one-line error (exit 2, no traceback); the run stays KILLED",
        observed,
        resumed.returncode == 2 and status == "KILLED" and not traceback,
    )


def fault_checkpoint_truncated(store: Store) -> Trial:
    def truncate(path: Path) -> str:
        size = path.stat().st_size
        with open(path, "r+b") as handle:
            handle.truncate(size // 2)
        return f"truncated to {size // 2} of its {size} bytes"

    return _resume_damaged(store, truncate)


def fault_checkpoint_overwritten(store: Store) -> Trial:
    def overwrite(path: Path) -> str:
        size = path.stat().st_size
        faultkit.overwrite(path, size // 2, 4096)
        return f"overwritten with 4096 random bytes at its middle (size {size} kept)"

    return _resume_damaged(store, overwrite)


@faultkit.on_a_new_store
def fault_two_first_runs(store: Store) -> Trial:
    children = [store.start("run", *SMOKE, "--seed", str(s)) for s in (1, 2)]
    codes = [child.wait() for child in children]
    tracebacks = sum("Traceback" in child.err for child in children)
    finished = store.new_finished()
    seeds = sorted(str(r.data.tags.get("bench.seed")) for r in store.new_runs())
    return Trial(
        "two `bench run` (seeds 1 and 2) started together on a new SQLite store",
        "both exit 0 without a traceback; two FINISHED runs, of seeds 1 and 2",
        f"exit codes {codes}, tracebacks {tracebacks}, FINISHED runs {len(finished)}, seeds "
        f"{seeds}",
        codes == [0, 0] and tracebacks == 0 and len(finished) == 2 and seeds == ["1", "2"],
    )


def fault_identical_twins(store: Store) -> Trial:
    children = [store.start("run", *SMOKE) for _ in range(2)]
    codes = [child.wait() for child in children]
    reused = sum("(reused)" in child.out for child in children)
    new = store.new_runs()
    states = [r.info.status for r in new]
    return Trial(
        "two identical configurations started together",
        "one run trains and FINISHES, the other waits for it and reuses it",
        f"exit codes {codes}; new runs in the store: {states}; reused: {reused}",
        codes == [0, 0] and states == ["FINISHED"] and reused == 1,
    )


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
    lacked = faultkit.missing_artifacts(faultkit.snapshot(store.uri).runs[run_id])
    resumed = store.bench("run", *SMOKE, "--set", "epochs=3", "--resume", run_id)
    final = store.run(run_id)
    complete = not faultkit.missing_artifacts(faultkit.snapshot(store.uri).runs[run_id])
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
    faultkit.wait_for_http(f"http://127.0.0.1:{port}/health", store.server)


def _stop(child: faultkit.Child) -> None:
    if child.process.poll() is None:
        child.process.send_signal(signal.SIGTERM)
        child.wait(120)


def _served(store: Store) -> tuple[int, str]:
    """`store` put behind `bench server` (SQLite backend, the same runs) on a free port:
    (the port, the backend)."""
    port, backend = free_port(), store.uri
    store.uri = f"http://127.0.0.1:{port}"
    _start_server(store, port, backend)
    store.fault_starts()
    return port, backend


def fault_server_down(store: Store) -> Trial:
    port, backend = _served(store)
    store.extra_env.update(faultkit.FEW_RETRIES)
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
        f"exit {code}, traceback: {traceback}, last line {faultkit.last_line(child.err)!r}; "
        f"checkpoint kept: {checkpoint}; with the server back the run is {status}, marked "
        f"stale: {'now KILLED' in listed.stdout}; resume exit {resumed.returncode}, run "
        f"{final}; val_loss steps logged {steps}",
        not traceback and checkpoint and final == "FINISHED" and steps == [0, 1, 2, 3],
    )


def fault_server_restarted(store: Store) -> Trial:
    port, backend = _served(store)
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


def _answers(url: str) -> bool:
    try:
        urllib.request.urlopen(url, timeout=2)
    except OSError:
        return False
    return True


def fault_ui(store: Store) -> Trial:
    notes, ok = [], True
    for stop in (signal.SIGTERM, signal.SIGINT):
        port = free_port()
        ui = store.start("ui", "--port", str(port))
        faultkit.wait_for_http(f"http://127.0.0.1:{port}/health", ui)
        family = psutil.Process(ui.process.pid).children(recursive=True)
        ui.process.send_signal(stop)
        ui.wait(120)
        _, alive = psutil.wait_procs(family, timeout=30)
        for process in alive:  # never leave a server behind
            process.kill()
        serving = _answers(f"http://127.0.0.1:{port}/health")
        notes.append(f"{signal.Signals(stop).name}: {len(family)} server processes, "
                     f"{len(alive)} left, the port still answers: {serving}")  # fmt: skip
        ok &= bool(family) and not alive and not serving
    return Trial(
        "`bench ui` started, then stopped by its pid with SIGTERM, and again with SIGINT",
        "no server process is left and nothing answers on its port",
        "; ".join(notes),
        ok,
    )


def _thread_rules() -> bool:
    """smoke and quick fix one thread (the same numbers on any machine, immune to a busy
    neighbour); the paper profile takes OMP_NUM_THREADS."""
    from unittest import mock

    from bench.lifecycle import harness

    with mock.patch.dict("os.environ", {"OMP_NUM_THREADS": "2"}):
        threads = [harness.resolve_config("tdl_simplified", profile=p).threads
                   for p in ("smoke", "quick", "paper")]  # fmt: skip
    return threads == [1, 1, 2]


def fault_threads(store: Store) -> Trial:
    one = store.bench("run", *SMOKE, "--set", "threads=1")
    two = store.bench("run", *SMOKE, "--set", "threads=2")
    new = store.new_runs()
    r2 = sorted(r.data.metrics["test_r2"] for r in new if r.info.status == "FINISHED")
    threads = sorted(str(r.data.tags.get("bench.threads")) for r in new)
    hashes = len({r.data.tags.get("bench.config_hash") for r in new})
    reused = "(reused)" in two.stdout
    rules = _thread_rules()
    return Trial(
        "the same configuration on 1 and then on 2 threads",
        "two runs with two configuration hashes, trained on 1 and 2 threads: a run is never "
        "reused across thread counts; with OMP_NUM_THREADS=2, smoke and quick still resolve "
        "one thread and the paper profile two",
        f"exits {one.returncode}, {two.returncode}; reused: {reused}; threads {threads}, "
        f"configuration hashes {hashes}; test_r2 " + " and ".join(f"{v:.6f}" for v in r2)
        + f"; smoke 1, quick 1, paper 2 threads under OMP_NUM_THREADS=2: {rules}",
        one.returncode == two.returncode == 0 and not reused and len(r2) == 2
        and threads == ["1", "2"] and hashes == 2 and rules,
    )  # fmt: skip


FAULTS = [
    fault_sigterm,
    fault_sigkill,
    fault_checkpoint_truncated,
    fault_checkpoint_overwritten,
    fault_two_first_runs,
    fault_identical_twins,
    fault_diverging,
    fault_disk_full,
    pytest.param(fault_server_down, marks=pytest.mark.server),
    pytest.param(fault_server_restarted, marks=pytest.mark.server),
    pytest.param(fault_ui, marks=pytest.mark.server),
    fault_threads,
]


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("fault", FAULTS, ids=faultkit.fault_id)
def test_the_fault_is_handled_and_nothing_is_lost(fault, fault_baseline, fault_record, tmp_path):
    result = faultkit.run_fault(fault, fault_baseline, tmp_path / "store", fault_record)
    assert result.trial.ok, f"expected: {result.trial.expected}; observed: {result.trial.observed}"
    assert result.lost == []
