"""`bench server` lets no one in without credentials: MLflow's basic-auth app, its
configuration checked before the server starts, and an authenticated server on 127.0.0.1
that refuses the anonymous and the reader what only the writer may do."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import pytest
import stores  # tests/stores.py
from postgres import free_port  # tests/postgres.py

from bench.cli import main
from bench.commands import server as server_command_line
from bench.store import auth
from bench.store.server import server_command

ADMIN_PASSWORD = "an-admin-password-of-this-test"
GOOD = """\
[mlflow]
default_permission = READ
database_uri = sqlite:///{db}
admin_username = admin
admin_password = {password}
authorization_function = mlflow.server.auth:authenticate_request_basic_auth
auth_cache_ttl_seconds = 60
"""


def _config(tmp_path: Path, *, mode: int = 0o600, password: str = ADMIN_PASSWORD, **lines) -> Path:
    text = GOOD.format(db=tmp_path / "auth.db", password=password)
    for key, value in lines.items():
        text = "\n".join(line for line in text.splitlines() if not line.startswith(key))
        if value is not None:
            text += f"\n{key} = {value}\n"
    path = tmp_path / "basic_auth.ini"
    path.write_text(text)
    path.chmod(mode)
    return path


# --------------------------------------------------------------------------- the checks


@pytest.mark.parametrize(
    ("host", "loopback"),
    [("127.0.0.1", True), ("127.5.0.1", True), ("::1", True), ("localhost", True),
     ("0.0.0.0", False), ("::", False), ("10.1.2.3", False), ("evil.example.com", False)],
)  # fmt: skip
def test_only_the_loopback_interfaces_count_as_this_machine(host, loopback):
    assert auth.is_loopback(host) is loopback


def test_a_good_configuration_gives_the_servers_environment(tmp_path):
    path = _config(tmp_path)
    setup = auth.auth_setup(str(path), environ={})
    assert setup.config == path.resolve()
    assert setup.env[auth.CONFIG_ENV] == str(path.resolve())
    assert len(setup.env[auth.SECRET_KEY_ENV]) >= 32  # made for this server
    assert "CSRF secret" in setup.notes[0]
    # A secret in the environment is the server's own: none is made.
    kept = auth.auth_setup(str(path), environ={auth.SECRET_KEY_ENV: "shared"})
    assert auth.SECRET_KEY_ENV not in kept.env and kept.notes == ()
    # MLflow's own variable names the file when the option does not; neither: no auth.
    assert auth.auth_setup(None, environ={auth.CONFIG_ENV: str(path)}).config == path.resolve()
    assert auth.auth_setup(None, environ={}) is None


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(mode=0o644), "holds admin_password but others may read it: chmod 600 it"),
        (dict(password="password1234"), "at least 12 characters and not a well-known default"),
        (dict(password="short"), "at least 12 characters"),
        (dict(default_permission="ALL"), "default_permission 'ALL': expected one of READ, USE"),
        (dict(database_uri=None), "names no database_uri"),
    ],
)
def test_a_configuration_that_would_not_protect_is_refused_naming_the_file(
    tmp_path, change, message
):
    path = _config(tmp_path, **change)
    with pytest.raises(ValueError, match=f"--auth-config {path}") as refused:
        auth.auth_setup(str(path), environ={})
    assert message in str(refused.value)


def test_a_missing_file_a_link_and_a_file_without_the_section_are_refused(tmp_path):
    with pytest.raises(ValueError, match="no such regular file"):
        auth.read_config(tmp_path / "absent.ini")
    target = _config(tmp_path)
    (tmp_path / "link.ini").symlink_to(target)
    with pytest.raises(ValueError, match="a symbolic link is not followed"):
        auth.read_config(tmp_path / "link.ini")
    (tmp_path / "other.ini").write_text("[server]\nport = 1\n")
    with pytest.raises(ValueError, match=r"has no \[mlflow\] section"):
        auth.read_config(tmp_path / "other.ini")


def test_the_admin_password_of_the_environment_is_checked_too(tmp_path):
    path = _config(tmp_path, admin_password=None)
    with pytest.raises(ValueError, match=auth.ADMIN_PASSWORD_ENV):
        auth.auth_setup(str(path), environ={auth.ADMIN_PASSWORD_ENV: "admin"})
    assert auth.auth_setup(str(path), environ={auth.ADMIN_PASSWORD_ENV: ADMIN_PASSWORD})


def test_the_server_command_runs_mlflows_basic_auth_app():
    args = SimpleNamespace(host="127.0.0.1", port=5000, workers=None, allowed_hosts=None)
    plain = server_command(args, "sqlite:///x.db", "/srv/a")
    assert "--app-name" not in plain
    assert server_command(args, "sqlite:///x.db", "/srv/a", auth=True)[-2:] == [
        "--app-name", "basic-auth"
    ]  # fmt: skip


@pytest.fixture
def no_server(monkeypatch):
    def refuse(command, env=None):
        raise AssertionError(f"the server was started: {command}")

    monkeypatch.setattr(server_command_line, "server_process_group", refuse)


@pytest.mark.parametrize("host", ["0.0.0.0", "10.1.2.3", "::"])
def test_listening_beyond_this_machine_needs_authentication(no_server, tmp_path, capsys, host,
                                                            monkeypatch):  # fmt: skip
    monkeypatch.delenv(auth.CONFIG_ENV, raising=False)
    code = main(["server", "--backend-store-uri", f"sqlite:///{tmp_path}/b.db", "--host", host,
                 "--artifacts-destination", str(tmp_path / "artifacts")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: --host {host}: listens beyond this machine")
    assert "--auth-config FILE" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "b.db").exists() and not (tmp_path / "artifacts").exists()


def test_a_refused_request_is_named_in_one_line(monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    monkeypatch.delenv(auth.USERNAME_ENV, raising=False)
    line = auth.refusal(SimpleNamespace(error_code="UNAUTHENTICATED"))
    assert line == ("http://127.0.0.1:5000 asks who you are (401): the credentials in "
                    "MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD are not set")  # fmt: skip
    monkeypatch.setenv(auth.USERNAME_ENV, "reader")
    assert "were refused" in auth.refusal(SimpleNamespace(error_code="UNAUTHENTICATED"))
    assert "user 'reader' (403)" in auth.refusal(SimpleNamespace(error_code="PERMISSION_DENIED"))
    assert auth.refusal(ValueError("other")) is None


# --------------------------------------------------------------------------- a real server


def _request(url: str, user: str | None = None, password: str | None = None,
             body: dict | None = None) -> int:  # fmt: skip
    """The HTTP status of a GET (no body) or POST (JSON body) to the server."""
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, method="GET" if body is None else "POST",
                                     headers={"Content-Type": "application/json"})  # fmt: skip
    if user is not None:
        token = base64.b64encode(f"{user}:{password}".encode()).decode()
        request.add_header("Authorization", f"Basic {token}")
    try:
        with urllib.request.urlopen(request, timeout=60) as reply:
            return reply.status
    except urllib.error.HTTPError as err:
        return err.code
    except (urllib.error.URLError, OSError):  # not listening (yet)
        return 0


@pytest.fixture(scope="module")
def auth_server(tmp_path_factory, smoke_data):
    """An authenticated `bench server` on 127.0.0.1 (SQLite backend), its users made by the
    admin with MLflow's own client: a reader (the default READ) and a writer. Its cache
    holds the smoke dataset and frames already (a copy of the data store's)."""
    root = tmp_path_factory.mktemp("auth-server")
    config = _config(root)
    stores.copy_cache(smoke_data / "cache", root / "cache")
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    env.update(OMP_NUM_THREADS="1", MPLBACKEND="Agg", VISFORCE_CACHE=str(root / "cache"))
    log = (root / "server.log").open("w")
    process = subprocess.Popen(
        [sys.executable, "-m", "bench", "server", "--backend-store-uri",
         f"sqlite:///{root}/backend.db", "--artifacts-destination", str(root / "artifacts"),
         "--port", str(port), "--workers", "1", "--auth-config", str(config)],
        cwd=root, env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while _request(f"{url}/health") != 200:
            assert process.poll() is None, (root / "server.log").read_text()[-3000:]
            assert time.monotonic() < deadline, (root / "server.log").read_text()[-3000:]
            time.sleep(0.5)
        server = SimpleNamespace(url=url, env=env, root=root, log=root / "server.log")
        from mlflow.server import get_app_client

        with _acting_as(server, "admin", ADMIN_PASSWORD):
            users = get_app_client("basic-auth", tracking_uri=url)
            for name in ("reader", "writer"):
                users.create_user(name, name + "-password-123")
        yield server
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
        log.close()


@contextlib.contextmanager
def _acting_as(server, user: str, password: str | None = None):
    """This process as a client of `server`, with `user`'s credentials (MLflow reads them
    from the environment at each request), in the server's folder; everything put back."""
    with pytest.MonkeyPatch.context() as mp:
        for name, value in _as(server, user).items():
            mp.setenv(name, value)
        if password is not None:
            mp.setenv("MLFLOW_TRACKING_PASSWORD", password)
        mp.chdir(server.root)
        yield


def _as(server, user: str | None) -> dict[str, str]:
    env = {**server.env, "MLFLOW_TRACKING_URI": server.url}
    if user is not None:
        env.update(MLFLOW_TRACKING_USERNAME=user, MLFLOW_TRACKING_PASSWORD=f"{user}-password-123")
    return env


@pytest.mark.slow
@pytest.mark.server
def test_an_authenticated_server_refuses_anonymous_and_reader_writes(auth_server):
    # The writer regenerates a table through the server: its one smoke run is trained there.
    with _acting_as(auth_server, "writer"):
        assert main(["table", "3", "--profile", "smoke", "--jobs", "1"]) == 0
    assert (auth_server.root / "results" / "smoke" / "table3.csv").is_file()
    api = f"{auth_server.url}/api/2.0/mlflow"
    writer = ("writer", "writer-password-123")
    found = urllib.request.Request(f"{api}/experiments/get-by-name?experiment_name=visforce-smoke")
    token = base64.b64encode(":".join(writer).encode()).decode()
    found.add_header("Authorization", f"Basic {token}")
    with urllib.request.urlopen(found, timeout=60) as reply:
        experiment = json.loads(reply.read())["experiment"]["experiment_id"]
    search = {"experiment_ids": [experiment], "max_results": 1}
    with urllib.request.urlopen(urllib.request.Request(
            f"{api}/runs/search", data=json.dumps(search).encode(),
            headers={"Content-Type": "application/json",
                     "Authorization": f"Basic {token}"}), timeout=60) as reply:  # fmt: skip
        (run,) = json.loads(reply.read())["runs"]
    run_id = run["info"]["run_id"]
    metric = {"run_id": run_id, "key": "test_rmse_newton", "value": 0.001,
              "timestamp": 0, "step": 0}  # fmt: skip
    writes = {"delete a run": (f"{api}/runs/delete", {"run_id": run_id}),
              "delete the experiment": (f"{api}/experiments/delete",
                                        {"experiment_id": experiment}),
              "log a metric": (f"{api}/runs/log-metric", metric)}  # fmt: skip
    # Nobody: 401 on reading and on every write.
    assert _request(f"{api}/experiments/search?max_results=5") == 401
    for what, (url, body) in writes.items():
        assert _request(url, body=body) == 401, what
    # The reader reads, and is refused every write.
    reader = ("reader", "reader-password-123")
    assert _request(f"{api}/experiments/search?max_results=5", *reader) == 200
    for what, (url, body) in writes.items():
        assert _request(url, *reader, body=body) == 403, what
    # Nothing was changed: the run is FINISHED, alive, without the reader's metric.
    from mlflow import MlflowClient

    with _acting_as(auth_server, "writer"):
        after = MlflowClient(auth_server.url).get_run(run_id)
    assert (after.info.status, after.info.lifecycle_stage) == ("FINISHED", "active")
    assert after.data.metrics["test_rmse_newton"] != 0.001
    # Without credentials `bench` says in one line what to set, and exits 2.
    anonymous = subprocess.run([sys.executable, "-m", "bench", "runs", "--stale"],
                               env=_as(auth_server, None), cwd=auth_server.root,
                               capture_output=True, text=True, timeout=300)  # fmt: skip
    assert anonymous.returncode == 2, anonymous.stdout + anonymous.stderr
    assert anonymous.stderr.strip().splitlines()[-1] == (
        f"bench: {auth_server.url} asks who you are (401): the credentials in "
        "MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD are not set"
    )
