"""A real, throwaway PostgreSQL server for tests: `postgres_database`, a module fixture
(import `postgres_database_fixture` into a test module to use it).

It is what `bench server` is for (docs/architecture.md, "Scaling out"): a shared MLflow
server with a database backend. The test cluster is made with PostgreSQL's own programs,
`initdb`, `pg_ctl` and `createdb`, in a temporary folder, on a free local port, with its
unix socket in that folder, so it never touches a system cluster. PostgreSQL refuses to run
as root; as root, the server runs as the `postgres` user (`runuser -u postgres --`) and
owns its folder. Without the programs the tests are skipped, saying why, unless
`VISFORCE_REQUIRE_POSTGRES=1` (set by `.ci/run`, which installs them) makes that a failure.
"""

from __future__ import annotations

import os
import pwd
import re
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

#: Where Debian and Ubuntu put each major version's programs.
_DEBIAN_BINS = Path("/usr/lib/postgresql")
_PROGRAMS = ("initdb", "pg_ctl", "createdb")
#: The database superuser made by `initdb`, and the database the tests use.
SUPERUSER, DATABASE = "bench", "visforce"


@dataclass(frozen=True)
class Postgres:
    """A running test cluster: where it listens, and the database made for the tests."""

    bin_dir: Path
    root: Path
    port: int
    host: str = "127.0.0.1"
    user: str = SUPERUSER
    database: str = DATABASE

    @property
    def uri(self) -> str:
        """The SQLAlchemy URI of the test database (`bench server --backend-store-uri`)."""
        return f"postgresql://{self.user}@{self.host}:{self.port}/{self.database}"


def find_bin_dir() -> Path | None:
    """The folder holding initdb, pg_ctl and createdb: `$PG_BIN`, else the folder of the
    `pg_ctl` on PATH (links followed), else the newest /usr/lib/postgresql/N/bin."""
    candidates = []
    if os.environ.get("PG_BIN"):
        candidates.append(Path(os.environ["PG_BIN"]))
    on_path = shutil.which("pg_ctl")
    if on_path:
        candidates.append(Path(on_path).resolve().parent)
    versions = sorted(
        _DEBIAN_BINS.glob("*/bin"),
        key=lambda p: [int(n) for n in re.findall(r"\d+", p.parent.name)] or [0],
        reverse=True,
    )
    candidates += versions
    for folder in candidates:
        if all((folder / name).is_file() for name in _PROGRAMS):
            return folder
    return None


def server_user() -> str | None:
    """The user the cluster runs as: None for "this user"; as root, `postgres` if it exists."""
    if os.geteuid() != 0:
        return None
    try:
        pwd.getpwnam("postgres")
    except KeyError:
        return ""
    return "postgres"


def _as_user(user: str | None, command: list[str]) -> list[str]:
    return command if user is None else ["runuser", "-u", user, "--", *command]


def free_port() -> int:
    """A TCP port nobody listens on right now, on 127.0.0.1."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _run(command: list[str], what: str, log: Path | None = None) -> None:
    """Run a PostgreSQL program; fail naming `what`, with its output and the server log."""
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        tail = log.read_text(errors="replace")[-3000:] if log and log.exists() else ""
        raise RuntimeError(
            f"{what} failed ({done.returncode}): {' '.join(command)}\n"
            f"{done.stdout}{done.stderr}\n{tail}"
        )


def _skip_or_fail(reason: str) -> None:
    if os.environ.get("VISFORCE_REQUIRE_POSTGRES") == "1":
        pytest.fail(f"{reason} (VISFORCE_REQUIRE_POSTGRES=1)")
    pytest.skip(reason)


def start_postgres(root: Path, bin_dir: Path, user: str | None) -> Postgres:
    """initdb a cluster in `root/data` (trust auth: local and throwaway), start it on a free
    port with its socket in `root`, and create the test database."""
    data, log = root / "data", root / "postgres.log"
    _run(_as_user(user, [str(bin_dir / "initdb"), "-D", str(data), f"--username={SUPERUSER}",
                         "--auth=trust", "--encoding=UTF8", "--locale=C", "--no-sync"]),
         "initdb")  # fmt: skip
    port = free_port()
    options = f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off"
    _run(_as_user(user, [str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w",
                         "-t", "60", "-o", options, "start"]), "pg_ctl start", log)  # fmt: skip
    server = Postgres(bin_dir=bin_dir, root=root, port=port)
    try:
        _run([str(bin_dir / "createdb"), "-h", server.host, "-p", str(port), "-U", SUPERUSER,
              DATABASE], "createdb", log)  # fmt: skip
    except BaseException:
        stop_postgres(server, user)
        raise
    return server


def stop_postgres(server: Postgres, user: str | None) -> None:
    """`pg_ctl stop -m fast` (immediate if that fails): the cluster ends with the tests."""
    data = str(server.root / "data")
    for mode in ("fast", "immediate"):
        done = subprocess.run(
            _as_user(user, [str(server.bin_dir / "pg_ctl"), "-D", data, "-m", mode, "-w",
                            "-t", "60", "stop"]),
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        if done.returncode == 0:
            return


@pytest.fixture(scope="module", name="postgres_database")
def postgres_database_fixture() -> Iterator[Postgres]:
    """A started PostgreSQL cluster with an empty database, stopped and deleted afterwards."""
    bin_dir = find_bin_dir()
    if bin_dir is None:
        _skip_or_fail(
            "PostgreSQL programs (initdb, pg_ctl, createdb) not found on PATH, in $PG_BIN or "
            f"in {_DEBIAN_BINS}/N/bin; install them with apt-get install postgresql"
        )
    user = server_user()
    if user == "":
        _skip_or_fail("running as root and there is no 'postgres' user to run PostgreSQL as")
    # Not under pytest's tmp_path: its parents are private to root, the server user must
    # reach this folder. mkdtemp makes it 0700; chown gives it to the server user.
    root = Path(tempfile.mkdtemp(prefix="visforce-pg-"))
    if user is not None:
        entry = pwd.getpwnam(user)
        os.chown(root, entry.pw_uid, entry.pw_gid)
    try:
        server = start_postgres(root, bin_dir, user)
        try:
            yield server
        finally:
            stop_postgres(server, user)
    finally:
        shutil.rmtree(root, ignore_errors=True)
