"""How much one busy process beside a run slows it, with OpenMP's passive and active waits.

    python benchmarks/contention.py [--model tdl_simplified] [--epochs 2] [--repeats 2]

Each case trains the same smoke configuration (`--force`, so it always trains) in a fresh
`bench run` process against a temporary store, alone or beside one process that busy-loops
on a core, with OpenMP's wait policy left to the library (spin a while, then sleep), PASSIVE
(sleep at once) or ACTIVE (spin), at the default thread count and at one thread (a different
configuration: the thread count is hashed). It prints the training seconds (`epoch_seconds`
summed, from MLflow) and the wall time of the command, the median over repeats, and each
case's ratio to the default run alone. Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _busy_loop() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def _train(model: str, epochs: int, env: dict, threads: int | None = None) -> tuple[float, float]:
    """(training seconds from MLflow, wall seconds) of one forced smoke run."""
    start = time.perf_counter()
    extra = ["--set", f"threads={threads}"] if threads else []
    done = subprocess.run(
        [sys.executable, "-m", "bench", "run", "--model", model, "--profile", "smoke",
         "--set", f"epochs={epochs}", "--force", *extra],
        env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(done.stderr[-2000:])
    run_id = next(w for line in done.stdout.splitlines() for w in line.split()[1:2]
                  if line.startswith("run "))  # fmt: skip
    from mlflow.tracking import MlflowClient

    history = MlflowClient().get_metric_history(run_id, "epoch_seconds")
    return sum(m.value for m in history), wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="tdl_simplified")
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        env = os.environ.copy()
        env.update(
            MLFLOW_TRACKING_URI=f"sqlite:///{tmp}/mlflow.db",
            VISFORCE_CACHE=str(Path(tmp) / "cache"),
        )
        os.environ.update(MLFLOW_TRACKING_URI=env["MLFLOW_TRACKING_URI"])
        _train(args.model, 1, env)  # generate the smoke dataset and frame cache once
        cases = [(policy, busy, threads) for threads in (None, 1) for busy in (False, True)
                 for policy in ("default", "PASSIVE", "ACTIVE")
                 if threads is None or policy == "default"]  # fmt: skip
        results = {}
        for policy, busy, threads in cases:
            case_env = {k: v for k, v in env.items() if k != "OMP_WAIT_POLICY"}
            if policy != "default":
                case_env["OMP_WAIT_POLICY"] = policy
            times = []
            for _ in range(args.repeats):
                other = _busy_loop() if busy else None
                try:
                    times.append(_train(args.model, args.epochs, case_env, threads))
                finally:
                    if other is not None:
                        other.kill()
                        other.wait()
            results[(policy, busy, threads)] = (
                statistics.median(t for t, _ in times),
                statistics.median(w for _, w in times),
            )
    reference = results[("default", False, None)][0]
    print(f"# {args.model}, smoke profile, {args.epochs} epochs, {os.cpu_count()} cores, "
          f"threads {os.environ.get('OMP_NUM_THREADS', 'default')}, median of {args.repeats}")  # fmt: skip
    print("| OMP_WAIT_POLICY | threads | beside a busy process | train s | wall s | "
          "train vs default alone |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for (policy, busy, threads), (train, wall) in results.items():
        print(f"| {policy} | {threads or 'default'} | {'yes' if busy else 'no'} | {train:.1f} | "
              f"{wall:.1f} | {train / reference:.2f}x |")  # fmt: skip


if __name__ == "__main__":
    main()
