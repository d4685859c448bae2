"""The shared MLflow tracking server that several machines log to (`bench server`,
`bench.commands.server`): its command line, checked before it starts.

docs/architecture.md, "Scaling out": every command logs to the tracking URI MLflow resolves,
so a team shares results by pointing `MLFLOW_TRACKING_URI` at one MLflow server with a
database backend. This command starts exactly that server -- MLflow's own `mlflow server`,
no store of ours -- with a database as the backend store and a served artifact store
(`--serve-artifacts`), so clients need no access to the artifact folder or the database,
only HTTP to the server:

    bench server --backend-store-uri postgresql://bench@127.0.0.1:5432/visforce \\
                 --artifacts-destination /srv/visforce/artifacts
    export MLFLOW_TRACKING_URI=http://127.0.0.1:5000     # printed once the server is up
    bench run --model tdl_simplified --profile smoke

The backend is any SQLAlchemy URI MLflow accepts (postgresql, mysql, mssql, sqlite);
PostgreSQL is the documented one: it takes concurrent writers from many runs at once, where
SQLite serialises them. `postgresql://` needs a driver: psycopg2, from
`pip install -e ".[server]"` (used when SQLAlchemy's default, psycopg 3, is absent). Keep
passwords out of the URI, and so out of `ps`: libpq reads `PGPASSWORD` or `~/.pgpass`.

A PostgreSQL database for it, on one machine (Debian: `apt-get install postgresql`, the
programs are in /usr/lib/postgresql/15/bin; PostgreSQL refuses to run as root, so run these
as an ordinary user, e.g. `runuser -u postgres -- ...`):

    initdb -D /srv/visforce/pg --username=bench --auth-local=peer --auth-host=scram-sha-256 \\
           --pwprompt
    pg_ctl -D /srv/visforce/pg -l /srv/visforce/pg.log \\
           -o "-p 5432 -c listen_addresses=127.0.0.1" start
    createdb -h 127.0.0.1 -p 5432 -U bench visforce
    # ... and to stop it: pg_ctl -D /srv/visforce/pg -m fast stop

MLflow creates its tables in the empty database on the first start (one process runs the
migrations before the workers start). The server binds to 127.0.0.1 unless `--host` says
otherwise; when it listens on other interfaces, `--allowed-hosts` names the host names that
clients use (MLflow refuses unknown Host headers). It runs in its own process group and is
stopped with this command however the command ends (Ctrl-C, SIGTERM, SIGHUP), as `bench ui`
does (`bench.commands.server`, `bench.lifecycle.processes.server_process_group`).
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

from bench.store.auth import is_loopback

#: Seconds between two `/health` probes while the server starts.
_PROBE_EVERY = 0.5
#: Interfaces that mean "every interface": clients reach them through the machine's name.
_ANY_INTERFACE = ("0.0.0.0", "::", "")


def backend_uri(uri: str) -> str:
    """`uri` checked as an MLflow database backend, with a database driver that is installed;
    else a ValueError naming the argument.

    A wrong URI would otherwise fail inside the server's workers, after the command has
    started; the checks here fail before anything is started. A `postgresql://` URI names no
    driver, and SQLAlchemy's default for it changed (psycopg2 up to 2.0, psycopg 3 from 2.1):
    when the default is not installed but psycopg2 (the `server` extra) is, psycopg2 is named.
    """
    from mlflow.exceptions import MlflowException
    from mlflow.utils.uri import extract_db_type_from_uri
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    if not uri:
        raise ValueError("--backend-store-uri: expected a database URI, got an empty string")
    try:
        dialect = make_url(uri).get_dialect()
        extract_db_type_from_uri(uri)
    except (ArgumentError, NoSuchModuleError, MlflowException, ValueError) as err:
        message = getattr(err, "message", None) or str(err)
        raise ValueError(
            f"--backend-store-uri: {shown_uri(uri)} is not a database URI MLflow accepts "
            f"(e.g. postgresql://USER@HOST:PORT/DB): {message}"
        ) from None
    try:
        dialect.import_dbapi()
    except ImportError as err:
        import importlib.util

        scheme = urllib.parse.urlparse(uri).scheme
        if scheme == "postgresql" and importlib.util.find_spec("psycopg2") is not None:
            return "postgresql+psycopg2" + uri[len(scheme) :]
        raise ValueError(
            f"--backend-store-uri: {shown_uri(uri)} needs the Python module {err.name!r}, "
            'which is not installed; for PostgreSQL: pip install -e ".[server]" (psycopg2)'
        ) from None
    return uri


#: Seconds a database may take to accept the connection `check_connects` opens.
CONNECT_TIMEOUT_S = 5


def check_connects(uri: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Open one connection to the backend store and close it again, or a ValueError naming
    `--backend-store-uri` and the database's answer. MLflow itself retries an unreachable
    database for about 100 s, through its tracebacks, before the server gives up; this
    says so at once. PostgreSQL and MySQL get a connect timeout of `timeout` seconds."""
    from sqlalchemy import create_engine
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import SQLAlchemyError

    url = make_url(uri)
    backend = url.get_backend_name()
    if backend == "sqlite" and _new_sqlite_file(uri, url.database):
        return  # connecting would create the file, which the server's first start does
    connect_args = {"connect_timeout": int(timeout)} if backend in ("postgresql", "mysql") else {}
    engine = create_engine(uri, connect_args=connect_args)
    try:
        with engine.connect():
            pass
    except (SQLAlchemyError, OSError) as err:
        cause = getattr(err, "orig", None) or err
        reason = " ".join(str(cause).split()) or type(cause).__name__
        raise ValueError(f"--backend-store-uri: cannot connect to {shown_uri(uri)}: "
                         f"{reason}") from None  # fmt: skip
    finally:
        engine.dispose()


def _new_sqlite_file(uri: str, database: str | None) -> bool:
    """Whether the SQLite file `database` of `uri` is yet to be created (in a folder that
    exists; a missing folder is refused, naming the argument)."""
    if not database or database == ":memory:":
        return False
    path = Path(database).expanduser()
    if path.exists():
        return False
    if not path.resolve().parent.is_dir():
        raise ValueError(f"--backend-store-uri: {shown_uri(uri)}: the folder "
                         f"{path.resolve().parent} does not exist")  # fmt: skip
    return True


def shown_uri(uri: str) -> str:
    """`uri` with its password hidden, for messages (a URI may carry one)."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        return repr(make_url(uri).render_as_string(hide_password=True))
    except (ArgumentError, ValueError):
        return "the given URI"


def artifacts_destination(value: str | None) -> str:
    """Where the server keeps artifacts: a URI (`s3://...`, `file:///...`) as given, a path
    made absolute (the server must not depend on its working directory); the default is
    `./mlartifacts`, MLflow's own default, made absolute."""
    if value is not None and not value.strip():
        raise ValueError("--artifacts-destination: expected a folder or a URI, got ''")
    scheme = urllib.parse.urlparse(value).scheme if value else ""
    if len(scheme) > 1:  # a one-letter "scheme" is a Windows drive, i.e. a path
        return value
    folder = Path(value or "mlartifacts").expanduser().resolve()
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"--artifacts-destination: {folder} exists and is not a folder")
    return str(folder)


def tracking_url(host: str, port: int) -> str:
    """The `MLFLOW_TRACKING_URI` clients use: the machine's name when the server listens on
    every interface, else the bound address (IPv6 in brackets)."""
    name = socket.gethostname() if host in _ANY_INTERFACE else host
    return f"http://[{name}]:{port}" if ":" in name else f"http://{name}:{port}"


def probe_url(host: str, port: int) -> str:
    """The address this machine probes for `/health` (loopback for "every interface")."""
    local = {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(host, host)
    return (f"http://[{local}]:{port}" if ":" in local else f"http://{local}:{port}") + "/health"


def check_port(host: str, port: int) -> None:
    """Refuse a port outside 1..65535 or one already taken on `host`, naming `--port`: a
    taken port would otherwise show only as a traceback of a server worker."""
    if not 0 < port < 65536:
        raise ValueError(f"--port: expected 1..65535, got {port}")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            probe.bind((host, port))
        except OSError as err:
            raise ValueError(f"--port: cannot listen on {host}:{port} ({err.strerror})") from None


def server_command(
    args: argparse.Namespace, backend: str, destination: str, *, auth: bool = False
) -> list[str]:
    """The `python -m mlflow server` command line for the parsed `bench server` arguments,
    with `backend` (from `backend_uri`) as the backend store and `destination` (from
    `artifacts_destination`) as the served artifact store; `auth`: MLflow's basic-auth app
    (its configuration comes through the environment, `bench.store.auth`)."""
    command = [
        sys.executable, "-m", "mlflow", "server",
        "--backend-store-uri", backend,
        "--serve-artifacts",
        "--artifacts-destination", destination,
        "--host", args.host,
        "--port", str(args.port),
    ]  # fmt: skip
    if args.workers is not None:
        command += ["--workers", str(args.workers)]
    if args.allowed_hosts:
        command += ["--allowed-hosts", args.allowed_hosts]
    if auth:
        command += ["--app-name", "basic-auth"]
    return command


def check_exposure(host: str, setup) -> None:
    """Refuse to listen beyond this machine without authentication, naming `--host`: a
    server that anyone on the network can write to lets anyone rewrite the results."""
    if setup is None and not is_loopback(host):
        raise ValueError(
            f"--host {host}: listens beyond this machine, and the server would let anyone "
            "who reaches it read, write and delete runs; turn on MLflow's authentication "
            'with --auth-config FILE (README, "A shared tracking server")'
        )


def wait_until_ready(server: subprocess.Popen, url: str) -> bool:
    """Poll `url` (the server's `/health`) until it answers 200: True; False if the server
    exits first. MLflow runs its database migrations before it listens, so the first start
    on an empty database takes a while."""
    while server.poll() is None:
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                if response.status == 200:
                    return True
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(_PROBE_EVERY)
    return False
