"""Who may use the shared tracking server: MLflow's own authentication (`basic-auth` app).

`bench server --auth-config FILE` starts `mlflow server --app-name basic-auth` with FILE as
MLflow's `MLFLOW_AUTH_CONFIG_PATH`: an INI file in MLflow's format (its `[mlflow]` section:
`default_permission`, `database_uri` of the users and permissions, `admin_username` and,
for the first start, `admin_password`). Users, their passwords and their permission per
experiment live in MLflow's own store and are managed with MLflow's own client
(`mlflow.server.get_app_client("basic-auth", tracking_uri)`); nothing here keeps users.

What is checked before the server starts, each refusal naming the file or the variable:

- the file exists, is a regular file and, when it holds a password, is readable by its
  owner only (`chmod 600`): a password in a file the whole machine reads is no secret;
- its `[mlflow]` section names `database_uri`, and `default_permission` is one of MLflow's
  permissions;
- the admin password (the file's `admin_password`, else `MLFLOW_AUTH_ADMIN_PASSWORD`), when
  given, is at least `MIN_PASSWORD` characters and none of the well-known defaults.

Secrets come from the file or the environment, never from the command line (which `ps`
shows to every user). The CSRF secret the app needs (`MLFLOW_FLASK_SERVER_SECRET_KEY`) is
taken from the environment, or made for this server when unset.

Clients authenticate with MLflow's standard variables, `MLFLOW_TRACKING_USERNAME` and
`MLFLOW_TRACKING_PASSWORD`; `refusal` turns the server's 401 or 403 into one line that says
so. TLS is not covered: put the server behind a reverse proxy that terminates it.
"""

from __future__ import annotations

import configparser
import ipaddress
import os
import secrets
import stat
from dataclasses import dataclass, field
from pathlib import Path

#: MLflow's variables: the server's auth configuration, its admin password, its CSRF secret.
CONFIG_ENV = "MLFLOW_AUTH_CONFIG_PATH"
ADMIN_PASSWORD_ENV = "MLFLOW_AUTH_ADMIN_PASSWORD"
SECRET_KEY_ENV = "MLFLOW_FLASK_SERVER_SECRET_KEY"
#: ... and the clients' credentials.
USERNAME_ENV, PASSWORD_ENV = "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"
#: MLflow's permissions (mlflow.server.auth.permissions).
PERMISSIONS = ("READ", "USE", "EDIT", "MANAGE", "NO_PERMISSIONS")
MIN_PASSWORD = 12
#: Passwords that MLflow's docs, older releases or habit have made everyone's.
WELL_KNOWN = frozenset({"password1234", "password", "admin", "changeme", "mlflow"})


@dataclass(frozen=True)
class AuthSetup:
    """The basic-auth app's configuration file and the environment the server starts with."""

    config: Path
    env: dict[str, str] = field(default_factory=dict)
    notes: tuple[str, ...] = ()


def is_loopback(host: str) -> bool:
    """Whether `host` (an interface to bind) is reachable from this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name, or "" / "0.0.0.0"-style wildcards: not loopback
        return False


def _refuse(where: str, why: str) -> ValueError:
    return ValueError(f"{where}: {why}")


def read_config(path: Path) -> configparser.SectionProxy:
    """The `[mlflow]` section of the auth configuration at `path`, checked as the module
    docstring says; a ValueError naming `--auth-config` and the file otherwise."""
    where = f"--auth-config {path}"
    if path.is_symlink() or not path.is_file():
        raise _refuse(where, "no such regular file (a symbolic link is not followed)")
    parser = configparser.ConfigParser(interpolation=None)
    try:
        parser.read_string(path.read_text(encoding="utf-8"), source=str(path))
    except (OSError, UnicodeDecodeError, configparser.Error) as err:
        raise _refuse(
            where, f"not an INI file MLflow reads ({' '.join(str(err).split())})"
        ) from None
    if "mlflow" not in parser:
        raise _refuse(where, "has no [mlflow] section (MLflow's basic_auth.ini format)")
    section = parser["mlflow"]
    if not section.get("database_uri", "").strip():
        raise _refuse(where, "names no database_uri (where MLflow keeps users and permissions)")
    permission = section.get("default_permission", "READ").strip()
    if permission not in PERMISSIONS:
        raise _refuse(where, f"default_permission {permission!r}: expected one of "
                      f"{', '.join(PERMISSIONS)}")  # fmt: skip
    if section.get("admin_password") and path.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise _refuse(where, "holds admin_password but others may read it: chmod 600 it")
    return section


def check_password(password: str, where: str) -> None:
    """Refuse an admin password that is short or well known, naming `where`."""
    if len(password) < MIN_PASSWORD or password.lower() in WELL_KNOWN:
        raise _refuse(where, f"the admin password must be at least {MIN_PASSWORD} characters "
                      "and not a well-known default")  # fmt: skip


def auth_setup(config: str | None, environ: dict[str, str] | None = None) -> AuthSetup | None:
    """The checked setup of `--auth-config` (else `MLFLOW_AUTH_CONFIG_PATH`), or None when
    neither names a file (authentication off)."""
    environ = dict(os.environ if environ is None else environ)
    given = config or environ.get(CONFIG_ENV)
    if not given:
        return None
    path = Path(given).expanduser().resolve()
    section = read_config(Path(given).expanduser())
    notes = []
    if section.get("admin_password"):
        check_password(section["admin_password"], f"--auth-config {path}: admin_password")
    elif environ.get(ADMIN_PASSWORD_ENV):
        check_password(environ[ADMIN_PASSWORD_ENV], ADMIN_PASSWORD_ENV)
    env = {CONFIG_ENV: str(path)}
    if not environ.get(SECRET_KEY_ENV):
        env[SECRET_KEY_ENV] = secrets.token_urlsafe(32)
        notes.append(f"made a CSRF secret for this server; set {SECRET_KEY_ENV} to share one "
                     "between several servers")  # fmt: skip
    return AuthSetup(path, env, tuple(notes))


def refusal(err: BaseException) -> str | None:
    """One line for a request the tracking server refused for want of credentials or of
    permission (MLflow's UNAUTHENTICATED / PERMISSION_DENIED), else None."""
    code = getattr(err, "error_code", None)
    uri = os.environ.get("MLFLOW_TRACKING_URI", "the tracking server")
    if code == "UNAUTHENTICATED":
        named = "were refused" if os.environ.get(USERNAME_ENV) else "are not set"
        return (f"{uri} asks who you are (401): the credentials in {USERNAME_ENV} and "
                f"{PASSWORD_ENV} {named}")  # fmt: skip
    if code == "PERMISSION_DENIED":
        user = os.environ.get(USERNAME_ENV, "?")
        return (f"{uri} refused user {user!r} (403): ask its admin for EDIT on the experiment "
                "(MLflow's basic-auth permissions)")  # fmt: skip
    return None


__all__ = ["AuthSetup", "auth_setup", "check_password", "is_loopback", "read_config",
           "refusal"]  # fmt: skip
