"""`bench server`: MLflow's tracking server with a database backend and served artifacts
(`bench.store.server` checks what it is given; docs/architecture.md, "Scaling out")."""

from __future__ import annotations

import argparse
import sys

from bench.commands.arguments import positive_int
from bench.lifecycle.processes import server_process_group
from bench.store.auth import auth_setup
from bench.store.server import (
    artifacts_destination,
    backend_uri,
    check_connects,
    check_exposure,
    check_port,
    probe_url,
    server_command,
    shown_uri,
    tracking_url,
    wait_until_ready,
)


def _cmd_server(args: argparse.Namespace) -> int:
    """Start the server as a child process group, announce its URL once `/health` answers,
    and stop the group however this command ends (the pattern of `bench ui`)."""
    try:
        setup = auth_setup(args.auth_config)
        check_exposure(args.host, setup)
        backend = backend_uri(args.backend_store_uri)
        destination = artifacts_destination(args.artifacts_destination)
        command = server_command(args, backend, destination, auth=setup is not None)
        check_port(args.host, args.port)
        check_connects(backend)  # last: the other checks cost nothing
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    who = f"MLflow basic-auth ({setup.config})" if setup else "none (this machine only)"
    print(f"starting the MLflow server: backend {shown_uri(backend)}, "
          f"artifacts {destination}, authentication {who}", flush=True)  # fmt: skip
    for note in setup.notes if setup else ():
        print(f"note: {note}", flush=True)

    try:
        with server_process_group(command, env=setup.env if setup else None) as server:
            if not wait_until_ready(server, probe_url(args.host, args.port)):
                print(f"error: the MLflow server exited with status {server.returncode} "
                      "before it answered /health (its messages are above)",
                      file=sys.stderr)  # fmt: skip
                return 1
            print("ready; log to it with:", flush=True)
            print(f"export MLFLOW_TRACKING_URI={tracking_url(args.host, args.port)}", flush=True)
            if setup:
                print("with MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD set to a "
                      "user the admin made", flush=True)  # fmt: skip
            return server.wait()
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM/SIGHUP as `Terminated`: a requested stop
        return 0


def register(subparsers) -> None:
    """`bench server --backend-store-uri URI [--artifacts-destination D] [--host H] ...`."""
    p = subparsers.add_parser(
        "server",
        help="start the shared MLflow tracking server (database backend, served artifacts)",
        description="Start `mlflow server` with a database backend store (PostgreSQL: "
        "postgresql://USER@HOST:PORT/DB) and served artifacts, then print the "
        "MLFLOW_TRACKING_URI to log to it. Stopped with this command (Ctrl-C, SIGTERM).",
    )
    p.add_argument(
        "--backend-store-uri",
        required=True,
        metavar="URI",
        help="SQLAlchemy database URI, e.g. postgresql://USER@HOST:PORT/DB",
    )
    p.add_argument(
        "--artifacts-destination",
        default=None,
        metavar="PATH_OR_URI",
        help="where served artifacts are stored (default ./mlartifacts)",
    )
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1; any other needs --auth-config)")  # fmt: skip
    p.add_argument("--port", type=int, default=5000)
    p.add_argument(
        "--workers", type=positive_int, default=None, help="server workers (MLflow's default)"
    )
    p.add_argument(
        "--allowed-hosts",
        default=None,
        help="Host headers MLflow accepts, comma-separated (needed beyond localhost/private IPs)",
    )
    p.add_argument(
        "--auth-config",
        default=None,
        metavar="FILE",
        help="turn on MLflow's basic-auth app with this configuration file (MLflow's "
        "basic_auth.ini format; default $MLFLOW_AUTH_CONFIG_PATH); passwords come from the "
        "file or the environment, never the command line",
    )
    p.set_defaults(func=_cmd_server)
