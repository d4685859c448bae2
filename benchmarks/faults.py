"""The fault suite: every known way to get a wrong or stuck result, tried from outside.

    python benchmarks/faults.py [--out results/reliability.md]

Each fault runs real `bench` processes (smoke profile) against a real SQLite store and cache
of its own, then checks what the store holds. The report has one row per fault: what was
done, what happened, and what was lost (which must be nothing: every FINISHED run from
before the fault is still there with the same metrics, and no wrong run was reused).
It takes a few minutes on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

SMOKE = ["--model", "tdl_simplified", "--profile", "smoke"]


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@dataclass
class Store:
    """A tracking store, a cache and the environment of the processes that use them."""

    root: Path

    @property
    def env(self) -> dict[str, str]:
        return {
            **os.environ,
            "MLFLOW_TRACKING_URI": f"sqlite:///{self.root}/mlflow.db",
            "VISFORCE_CACHE": str(self.root / "cache"),
            "OMP_NUM_THREADS": "1",
        }

    def bench(self, *argv: str, timeout: float = 900) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "bench", *argv], env=self.env,
                              cwd=self.root, capture_output=True, text=True, timeout=timeout)  # fmt: skip

    def start(self, *argv: str) -> subprocess.Popen:
        # SIGINT back to its default: a suite started in the background (nohup, `&`)
        # passes an ignored SIGINT on to its children, and Ctrl-C could not be tried.
        return subprocess.Popen([sys.executable, "-m", "bench", *argv], env=self.env,
                                cwd=self.root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, preexec_fn=_default_sigint)  # fmt: skip

    def runs(self) -> list:
        os.environ["MLFLOW_TRACKING_URI"] = self.env["MLFLOW_TRACKING_URI"]
        from mlflow.tracking import MlflowClient

        client = MlflowClient()
        ids = [e.experiment_id for e in client.search_experiments()]
        return client.search_runs(ids) if ids else []

    def finished(self) -> dict[str, float]:
        """run id -> test_r2 of every FINISHED run."""
        return {r.info.run_id: r.data.metrics.get("test_r2") for r in self.runs()
                if r.info.status == "FINISHED"}  # fmt: skip

    def wait_for_epoch(self, timeout: float = 300) -> str:
        deadline = time.time() + timeout
        while time.time() < deadline:
            for run in self.runs():
                if run.info.status == "RUNNING" and "val_loss" in run.data.metrics:
                    return run.info.run_id
            time.sleep(0.5)
        raise RuntimeError("no run logged an epoch")


@dataclass
class Outcome:
    fault: str
    happened: str
    lost: str
    ok: bool


def _lost(before: dict[str, float], after: dict[str, float]) -> str:
    gone = [rid for rid, r2 in before.items() if after.get(rid) != r2]
    return "nothing" if not gone else f"{len(gone)} FINISHED run(s) changed or gone: {gone}"


def fault_corrupt_cache(store: Store) -> Outcome:
    first = store.bench("run", *SMOKE)
    before = store.finished()
    (cache_file,) = (store.root / "cache" / "frames").glob("*_32px.u8")
    with open(cache_file, "r+b") as handle:  # same size, other bytes
        handle.seek(1000)
        handle.write(os.urandom(4096))
    forced = store.bench("run", *SMOKE, "--force")
    after = store.finished()
    new = [rid for rid in after if rid not in before]
    same = len(new) == 1 and after[new[0]] == next(iter(before.values()))
    detected = "corrupt" in forced.stderr + forced.stdout
    return Outcome(
        "frame cache bytes overwritten (size kept), then `bench run --force`",
        f"corruption reported: {detected}; cache rebuilt; forced run test_r2 equals the "
        f"uncorrupted run's: {same}",
        _lost(before, after),
        first.returncode == 0 and forced.returncode == 0 and detected and same,
    )


def fault_same_size_swap(store: Store) -> Outcome:
    data = store.root / "data"
    store.bench("data", "synth", "--out", str(data), "--profile", "smoke")
    store.bench("run", *SMOKE, "--data", str(data))
    before = store.finished()
    folder = sorted(p for p in data.iterdir() if p.is_dir())[0]
    frames = sorted(folder.glob("*.jpg"), key=lambda p: int(p.stem))
    sizes: dict[int, Path] = {}
    pair = None
    for frame in frames:
        size = frame.stat().st_size
        if size in sizes and sizes[size].read_bytes() != frame.read_bytes():
            pair = (sizes[size], frame)
            break
        sizes[size] = frame
    if pair is None:
        return Outcome("two same-size frames swapped", "no same-size pair found", "n/a", False)
    a, b = pair
    stats = a.stat(), b.stat()
    content_a, content_b = a.read_bytes(), b.read_bytes()
    a.write_bytes(content_b)
    b.write_bytes(content_a)
    os.utime(a, ns=(stats[0].st_atime_ns, stats[0].st_mtime_ns))
    os.utime(b, ns=(stats[1].st_atime_ns, stats[1].st_mtime_ns))
    again = store.bench("run", *SMOKE, "--data", str(data))
    after = store.finished()
    reused = "(reused)" in again.stdout
    return Outcome(
        f"contents of two same-size frames swapped ({a.name}, {b.name}), mtimes restored",
        f"old run reused: {reused}; a new run trained on the new content: {len(after) == 2}",
        _lost(before, after),
        again.returncode == 0 and not reused and len(after) == 2,
    )


def fault_sigterm(store: Store) -> Outcome:
    process = store.start("run", *SMOKE, "--set", "epochs=4")
    run_id = store.wait_for_epoch()
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    status = next(r.info.status for r in store.runs() if r.info.run_id == run_id)
    resumed = store.bench("run", *SMOKE, "--set", "epochs=4", "--resume", run_id)
    store.bench("run", *SMOKE, "--set", "epochs=4", "--force")  # uninterrupted, to compare
    finished = store.finished()
    exact = len(set(finished.values())) == 1 and len(finished) == 2
    return Outcome(
        "SIGTERM during training, then `--resume`",
        f"exit {process.returncode}, run {status}; resumed run FINISHED with the test_r2 of "
        f"an uninterrupted run: {exact}",
        "nothing (the checkpoint of the last finished epoch is kept)",
        process.returncode == 143 and status == "KILLED" and resumed.returncode == 0 and exact,
    )


def fault_sigkill(store: Store) -> Outcome:
    process = store.start("run", *SMOKE, "--set", "epochs=4")
    run_id = store.wait_for_epoch()
    process.kill()
    process.wait(timeout=60)
    listed = store.bench("runs", "--stale")
    status = next(r.info.status for r in store.runs() if r.info.run_id == run_id)
    resumed = store.bench("run", *SMOKE, "--set", "epochs=4", "--resume", run_id)
    return Outcome(
        "SIGKILL during training, then `bench runs --stale` and `--resume`",
        f"listed as stale with its resume command: {run_id in listed.stdout}; marked "
        f"{status}; resumed: exit {resumed.returncode}",
        "nothing",
        status == "KILLED" and resumed.returncode == 0 and "--resume" in listed.stdout,
    )


def fault_two_first_runs(store: Store) -> Outcome:
    processes = [store.start("run", *SMOKE, "--seed", str(s)) for s in (1, 2)]
    results = [p.communicate(timeout=900) for p in processes]
    codes = [p.returncode for p in processes]
    tracebacks = sum("Traceback" in err for _, err in results)
    finished = store.finished()
    return Outcome(
        "two `bench run` started together on a new SQLite store",
        f"exit codes {codes}, tracebacks {tracebacks}, FINISHED runs {len(finished)}",
        "nothing",
        codes == [0, 0] and tracebacks == 0 and len(finished) == 2,
    )


def fault_identical_twins(store: Store) -> Outcome:
    processes = [store.start("run", *SMOKE) for _ in range(2)]
    results = [p.communicate(timeout=900) for p in processes]
    reused = sum("(reused)" in out for out, _ in results)
    runs = store.runs()
    return Outcome(
        "two identical configurations started together",
        f"runs in the store: {len(runs)}; trained once, the other waited and reused: {reused == 1}",
        "nothing",
        len(runs) == 1 and reused == 1,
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


def fault_bad_values(store: Store) -> Outcome:
    store.bench("run", *SMOKE)
    before = store.finished()
    codes, tracebacks = [], 0
    for argv in BAD_VALUES:
        done = store.bench("run", *SMOKE, *argv)
        codes.append(done.returncode)
        tracebacks += "Traceback" in done.stderr
    after = store.runs()
    return Outcome(
        f"{len(BAD_VALUES)} bad command-line values ({', '.join(' '.join(a) for a in BAD_VALUES)})",
        f"exit codes {sorted(set(codes))}, tracebacks {tracebacks}, new MLflow runs "
        f"{len(after) - len(before)}",
        _lost(before, store.finished()),
        set(codes) == {2} and tracebacks == 0 and len(after) == len(before),
    )


def _bad_dataset(
    store: Store, damage: Callable[[Path], str]
) -> tuple[str, subprocess.CompletedProcess]:
    data = store.root / f"data-{time.time_ns()}"
    store.bench("data", "synth", "--out", str(data), "--profile", "smoke")
    folder = sorted(p for p in data.iterdir() if p.is_dir())[0]
    what = damage(folder)
    return what, store.bench("run", *SMOKE, "--data", str(data))


def fault_bad_data(store: Store) -> Outcome:
    def truncate(folder: Path) -> str:
        frame = folder / "5.jpg"
        frame.write_bytes(frame.read_bytes()[: frame.stat().st_size // 2])
        return "truncated JPEG"

    def garbage(folder: Path) -> str:
        (folder / "6.jpg").write_bytes(b"\xff\xd8\xff" + os.urandom(3000))
        return "JPEG magic then garbage"

    def label(folder: Path) -> str:
        lines = (folder / "test.txt").read_text().splitlines()
        lines[3] = "4,abc,0"
        (folder / "test.txt").write_text("\n".join(lines) + "\n")
        return "malformed label line"

    store.bench("run", *SMOKE)
    before = store.finished()
    notes, ok = [], True
    for damage in (truncate, garbage, label):
        what, done = _bad_dataset(store, damage)
        named = ".jpg" in done.stderr or "test.txt" in done.stderr
        ok &= done.returncode == 2 and named and "Traceback" not in done.stderr
        notes.append(f"{what}: exit {done.returncode}, file named {named}")
    failed = [r for r in store.runs() if r.info.status != "FINISHED"]
    ok &= not failed
    return Outcome(
        "bad data: truncated JPEG, JPEG header + garbage, malformed label line",
        "; ".join(notes) + f"; FAILED runs left: {len(failed)}",
        _lost(before, store.finished()),
        ok,
    )


def fault_ui(store: Store) -> Outcome:
    import psutil

    notes, ok = [], True
    for stop in (signal.SIGTERM, signal.SIGINT):
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        ui = store.start("ui", "--port", str(port))
        deadline = time.time() + 300
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2)
                break
            except OSError:
                if time.time() > deadline:
                    raise RuntimeError("the MLflow UI did not answer within 300 s") from None
                time.sleep(0.5)
        family = psutil.Process(ui.pid).children(recursive=True)
        ui.send_signal(stop)
        ui.communicate(timeout=120)
        _, alive = psutil.wait_procs(family, timeout=30)
        notes.append(f"{signal.Signals(stop).name}: {len(family)} server processes, "
                     f"{len(alive)} left")  # fmt: skip
        ok &= bool(family) and not alive
    return Outcome("`bench ui` stopped by its pid", "; ".join(notes), "nothing", ok)


def fault_threads(store: Store) -> Outcome:
    one = store.bench("run", *SMOKE, "--set", "threads=1")
    two = store.bench("run", *SMOKE, "--set", "threads=2")
    r2 = sorted(store.finished().values())
    return Outcome(
        "the same configuration on 1 and on 2 threads",
        f"two runs, none reused across thread counts: {'(reused)' not in two.stdout}; "
        f"test_r2 {r2[0]:.6f} and {r2[-1]:.6f}",
        "nothing",
        one.returncode == two.returncode == 0 and "(reused)" not in two.stdout,
    )


FAULTS = (fault_corrupt_cache, fault_same_size_swap, fault_sigterm, fault_sigkill,
          fault_two_first_runs, fault_identical_twins, fault_bad_values, fault_bad_data,
          fault_ui, fault_threads)  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/reliability.md")
    parser.add_argument("--only", default=None, help="comma-separated fault names")
    args = parser.parse_args()
    chosen = [f for f in FAULTS if not args.only or f.__name__ in args.only.split(",")]
    outcomes = []
    for fault in chosen:
        root = Path(tempfile.mkdtemp(prefix="fault-"))
        start = time.perf_counter()
        try:
            outcome = fault(Store(root))
        except Exception as err:  # a fault that breaks the suite is itself a finding
            outcome = Outcome(
                fault.__name__, f"suite error: {type(err).__name__}: {err}", "?", False
            )
        finally:
            shutil.rmtree(root, ignore_errors=True)
        print(f"{'ok  ' if outcome.ok else 'FAIL'} {fault.__name__} ({time.perf_counter() - start:.0f} s): "
              f"{outcome.happened}", flush=True)  # fmt: skip
        outcomes.append(outcome)
    _write_report(Path(args.out), outcomes)
    return 0 if all(o.ok for o in outcomes) else 1


def _write_report(path: Path, outcomes: list[Outcome]) -> None:
    from bench.tracking import git_commit

    lines = [
        "# Reliability: faults tried from outside, and what each left",
        "",
        f"`python benchmarks/faults.py` at code commit {git_commit()}: real `bench` processes "
        "(smoke profile, one thread each) on a real SQLite store and cache per fault. "
        f"{sum(o.ok for o in outcomes)} of {len(outcomes)} faults handled.",
        "",
        "Not covered here: unreadable files (PermissionError) cannot be produced as root, who "
        "reads everything; the test suite covers them by making the read fail.",
        "",
        "| Fault | What happened | What was lost | Handled |",
        "|---|---|---|---|",
    ]
    for o in outcomes:
        cells = [o.fault, o.happened, o.lost, "yes" if o.ok else "**no**"]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
