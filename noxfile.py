"""Developer and user entry points: `nox -s tests`, `nox -s lint`, `nox -s table1` ... `tables`."""

import os

import nox

nox.options.reuse_existing_virtualenvs = True
nox.options.sessions = ["tests", "lint"]


@nox.session(reuse_venv=True)
def tests(session: nox.Session) -> None:
    """Run the test suite (CPU, synthetic data made by the tests)."""
    session.install("-e", ".[dev]")
    session.run("pytest", *session.posargs)


@nox.session(reuse_venv=True)
def e2e(session: nox.Session) -> None:
    """Browser test of `bench ui` in headless Chromium (tests/e2e; not part of `tests`).

    Needs Chromium and chromedriver (Debian: chromium, chromium-driver). Screenshots go to
    $E2E_SCREENSHOTS, by default .nox/e2e-screenshots."""
    session.install("-e", ".[dev,e2e]")
    shots = os.environ.get("E2E_SCREENSHOTS") or os.path.abspath(".nox/e2e-screenshots")
    env = {"VISFORCE_E2E": "1", "E2E_SCREENSHOTS": shots}
    session.run("pytest", "tests/e2e", *session.posargs, env=env)


@nox.session(reuse_venv=True)
def lint(session: nox.Session) -> None:
    """ruff check and ruff format --check."""
    session.install("ruff>=0.5")
    session.run("ruff", "check", ".")
    session.run("ruff", "format", "--check", ".")


#: `nox -s table1` ... `nox -s table5` and `nox -s tables`: session name -> (`bench table`
#: argument, docstring).
_TABLE_SESSIONS = {
    "table1": ("1", "Regenerate Table 1 (trains what is missing; default profile: quick)."),
    **{f"table{n}": (n, f"Regenerate Table {n}.") for n in "2345"},
    "tables": ("all", "Regenerate Tables 1-5 and Figures 3-4."),
}


def _table_session(which: str, doc: str):
    def session(session: nox.Session) -> None:
        session.install("-e", ".")
        session.run("bench", "table", which, *session.posargs)

    session.__doc__ = doc
    return session


for _name, (_which, _doc) in _TABLE_SESSIONS.items():
    nox.session(name=_name, reuse_venv=True)(_table_session(_which, _doc))
