"""`bench run`, `bench runs` and `bench ui`: the command lines of the run lifecycle.

The commands parse their arguments and hand over: the configuration and its run to
`resolve_config` (`bench.lifecycle.resolve`) and `run`, both looked up on
`bench.lifecycle.harness` when called (tests replace them there), a server to
`bench.lifecycle.processes`. `bench run --nproc N` starts this very command again under torchrun. Importing this module loads neither torch nor the recipe: only `bench run` needs them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from bench.commands.arguments import add_profile, positive_int
from bench.lifecycle.processes import server_process_group
from bench.recipe.config import parse_sets
from bench.store.tracking import experiment_name


def register(subparsers) -> None:
    """Add `bench run`, `bench ui` and `bench runs [export|import]` to the `bench` command."""
    _add_run_parser(subparsers)
    _add_ui_parser(subparsers)
    _add_runs_parser(subparsers)


def _add_run_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="train, evaluate, time and log one model",
        description="Train, evaluate, time and log one model to MLflow (reuses a FINISHED run "
        "with the same configuration unless --force).",
    )
    p.add_argument("--model", required=True, help="a registered model (see `bench list`)")
    add_profile(p)
    p.add_argument(
        "--data", default=None, help="dataset folder (default: the built-in synthetic data)"
    )
    p.add_argument("--window", type=int, default=None, help="window (frames per clip): 16 or 32")
    p.add_argument("--split", default="random", help="random | grouped | condition:KEY=VALUE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config key or model argument",
    )
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    p.add_argument(
        "--nproc",
        type=int,
        default=1,
        help="processes of one DDP run (starts torchrun --nproc-per-node N; gloo on CPU, "
        "nccl on GPUs)",
    )
    p.add_argument(
        "--allow-gaps",
        action="store_true",
        help="accept frames without labels (and labels without frames)",
    )
    p.add_argument(
        "--experiment", default=None, help="MLflow experiment (default visforce-<profile>)"
    )
    p.add_argument("--force", action="store_true", help="train anew even if a FINISHED run matches")
    p.add_argument("--resume", default=None, metavar="RUN_ID", help="continue an interrupted run")
    p.set_defaults(func=_cmd_run)


def _add_ui_parser(subparsers) -> None:
    u = subparsers.add_parser("ui", help="start the MLflow UI on 127.0.0.1")
    u.add_argument("--port", type=int, default=5000)
    u.add_argument(
        "--workers", type=positive_int, default=None, help="server workers (MLflow's default)"
    )
    add_profile(u, "show this profile's experiment (default quick)")
    u.add_argument(
        "--experiment", default=None, help="show this experiment (default visforce-<profile>)"
    )
    u.set_defaults(func=_cmd_ui)


def _add_runs_parser(subparsers) -> None:
    r = subparsers.add_parser("runs", help="list RUNNING runs; --stale marks dead ones KILLED")
    r.add_argument("--stale", action="store_true", help="find runs whose process is gone")
    r.add_argument("--experiment", default=None, help="one experiment (default: all)")
    r.set_defaults(func=_cmd_runs)
    actions = r.add_subparsers(dest="runs_action", metavar="{export,import,diff}")
    e = actions.add_parser(
        "export",
        help="write the runs the committed tables name to files",
        description="Write every run the table CSVs of <results>/<profile>/ name (run_ids) "
        "to <out>: per run run.json (params, tags, status, times), metrics.csv (every "
        "metric history) and its small artifacts (config.json, predictions.csv, trace.csv, "
        "the split manifest; no weights, models or figures), and index.csv.",
    )
    add_profile(e, "export the runs of results/<profile>/ (default quick)")
    e.add_argument("--results", default="results", help="tables folder (default results)")
    e.add_argument("--out", default=None, help="default <results>/<profile>/runs")
    e.add_argument("--keep-host", action="store_true",
                   help="keep who ran each run, its host and its absolute paths (left out by "
                   "default: the dataset is named by its name and content hash)")  # fmt: skip
    e.add_argument("--tables", default=None, metavar="STEMS",
                   help="only these tables' runs, comma-separated file stems (e.g. "
                   "table1,table1_grouped; default: every table CSV of the folder)")  # fmt: skip
    e.set_defaults(func=_cmd_runs_io)
    i = actions.add_parser(
        "import",
        help="load a `bench runs export` folder into the tracking store",
        description="Load the runs of a `bench runs export` folder into the tracking store "
        "(MLFLOW_TRACKING_URI) with their params, tags, metric histories and artifacts, the "
        "original id as tag bench.source_run_id; runs already there are skipped.",
    )
    i.add_argument("folder", metavar="DIR", help="an export folder, e.g. results/quick/runs")
    i.set_defaults(func=_cmd_runs_io)
    d = actions.add_parser(
        "diff",
        help="compare the runs of two exports configuration by configuration",
        description="Pair each run of AFTER with the run of BEFORE that has its experiment "
        "and params (a param that every run of one side records and none of the other is "
        "left out; the configuration hash holds the code "
        "fingerprint, so it cannot pair runs across a code change) and print, per pair, the "
        "metrics before and after, whether each is the same float, the epochs trained and "
        "whether the validation-loss histories are the same; then the runs without a partner.",
    )
    d.add_argument("before", metavar="BEFORE", help="an export folder (the older runs)")
    d.add_argument("after", metavar="AFTER", help="an export folder (the newer runs)")
    d.add_argument("--metric", action="append", default=None, metavar="KEY",
                   help="a metric to compare (repeatable; default test_r2)")  # fmt: skip
    d.set_defaults(func=_cmd_runs_diff)


def _torchrun(nproc: int, given: list[str]) -> int:
    """Run this very command again under torchrun with `nproc` processes on this machine
    (model files reach the ranks through VISFORCE_MODEL_FILES)."""
    import subprocess

    argv, skip = [], False
    for word in given:
        if skip:
            skip = False
        elif word == "--nproc":
            skip = True
        elif not word.startswith("--nproc="):
            argv.append(word)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc-per-node={nproc}", "-m", "bench", *argv]  # fmt: skip
    return subprocess.call(command)


def _cmd_run(args: argparse.Namespace) -> int:
    from bench.data.problems import DatasetError

    if args.nproc < 1:
        print(f"error: --nproc must be >= 1, got {args.nproc}", file=sys.stderr)
        return 2
    if args.nproc > 1 and "WORLD_SIZE" not in os.environ:
        return _torchrun(args.nproc, getattr(args, "argv", sys.argv[1:]))
    from bench.lifecycle import harness
    from bench.recipe.train import TrainingDiverged

    try:
        sets = parse_sets(args.set)
        if args.allow_gaps:
            sets["allow_gaps"] = True
        config = harness.resolve_config(
            args.model,
            profile=args.profile,
            data=args.data,
            window=args.window,
            split=args.split,
            seed=args.seed,
            epochs=args.epochs,
            batch_size=args.batch_size,
            sets=sets,
            device=args.device,
            num_workers=args.workers,
        )
        outcome = harness.run(
            config, experiment=args.experiment, force=args.force, resume=args.resume
        )
    except (ValueError, DatasetError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except TrainingDiverged:  # the run is FAILED and `harness.run` printed why
        return 1
    return 0 if outcome.status == "FINISHED" else 1


def _cmd_ui(args: argparse.Namespace) -> int:
    """The MLflow UI as a child process group, stopped with this command however it ends
    (Ctrl-C, SIGTERM, SIGHUP): no server is left behind serving. Prints the URL of the
    default experiment's runs page in MLflow's classic training view. A tracking server
    (an http(s) tracking URI) already serves the UI: its URL is printed, nothing started."""

    import mlflow

    uri = mlflow.get_tracking_uri()
    # The experiment shown: --experiment, else visforce-<--profile> (default quick).
    profile = getattr(args, "profile", None) or "quick"
    name = experiment_name(profile, getattr(args, "experiment", None))
    if uri.startswith(("http://", "https://")):
        print(f"MLflow UI of the tracking server: {_ui_url(uri, name)}", flush=True)
        return 0
    url = _ui_url(f"http://127.0.0.1:{args.port}", name, local=True)
    print(f"MLflow UI for {uri} on {url}", flush=True)
    command = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri,
               "--host", "127.0.0.1", "--port", str(args.port)]  # fmt: skip
    if getattr(args, "workers", None) is not None:
        command += ["--workers", str(args.workers)]

    try:
        with server_process_group(command) as server:
            return server.wait()
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM/SIGHUP as `Terminated`: a requested stop
        return 0


def _ui_url(base: str, experiment: str, *, local: bool = False) -> str:
    """The UI address of `experiment`'s runs page, `BASE/#/experiments/ID?workflowType=
    machine_learning` (MLflow 3 opens in its GenAI view without the parameter), or of the
    experiments list when the experiment does not exist (or the server does not answer).

    The id is read from the tracking store when `local`, else asked of the server at `base`
    over its REST API with a short timeout (MlflowClient retries for minutes against a
    server that is down)."""
    import urllib.parse
    import urllib.request

    base = base.rstrip("/")
    found = None
    try:
        if local:
            from mlflow.tracking import MlflowClient

            from bench.store.tracking import open_store

            open_store()  # a new SQLite store is initialised by one process at a time
            known = MlflowClient().get_experiment_by_name(experiment)
            found = known.experiment_id if known and known.lifecycle_stage == "active" else None
        else:
            query = urllib.parse.urlencode({"experiment_name": experiment})
            url = f"{base}/api/2.0/mlflow/experiments/get-by-name?{query}"
            with urllib.request.urlopen(url, timeout=5) as answer:
                known = json.load(answer)["experiment"]
            found = (
                known["experiment_id"]
                if known.get("lifecycle_stage", "active") == "active"
                else None
            )
    except Exception:  # no such experiment, an unreadable store, a server that is down
        found = None
    page = f"experiments/{found}" if found else "experiments"
    return f"{base}/#/{page}?workflowType=machine_learning"


def _cmd_runs_io(args: argparse.Namespace) -> int:
    """`bench runs export|import`: `bench.store.runs_io`."""
    from bench.store.runs_io import command

    return command(args)


def _cmd_runs_diff(args: argparse.Namespace) -> int:
    """`bench runs diff BEFORE AFTER`: `bench.store.runs_diff`."""
    from bench.store.runs_diff import command

    return command(args)


def _cmd_runs(args: argparse.Namespace) -> int:
    """`bench runs [--stale]`: RUNNING runs; with --stale, those whose process is gone are
    marked KILLED, with the command that continues each."""
    from mlflow.tracking import MlflowClient

    from bench.store.tracking import is_alive, open_store, running_runs, sweep_stale

    uri = open_store()
    experiments = MlflowClient().search_experiments()
    if args.experiment:
        named = [e for e in experiments if e.name == args.experiment]
        if not named:  # a mistyped name would otherwise look like "no RUNNING runs"
            known = ", ".join(sorted(e.name for e in experiments)) or "(none)"
            print(f"error: --experiment: no experiment named {args.experiment!r} in {uri}; "
                  f"known: {known}", file=sys.stderr)  # fmt: skip
            return 2
        experiments = named
    ids = [e.experiment_id for e in experiments]
    if args.stale:
        dead, alive = sweep_stale(ids) if ids else ([], [])
    else:  # look only: mark nothing
        found = running_runs(ids) if ids else []
        alive = [r for r in found if is_alive(r)]
        dead = [r for r in found if not is_alive(r)]
    for run in alive:
        tags = run.data.tags
        print(f"RUNNING {run.info.run_id} {tags.get('bench.model', '?')}: alive "
              f"(host {tags.get('bench.host', '?')}, pid {tags.get('bench.pid', '?')})")  # fmt: skip
    for run in dead:
        tags = run.data.tags
        print(f"STALE   {run.info.run_id} {tags.get('bench.model', '?')}: process gone "
              f"(host {tags.get('bench.host', '?')}, pid {tags.get('bench.pid', '?')}), "
              + ("now KILLED" if args.stale else "mark it with --stale"))  # fmt: skip
        print(f"        continue with: {tags.get('bench.resume_command', '(unknown)')}")
    if not dead and not alive:
        print("no RUNNING runs")
    return 0
