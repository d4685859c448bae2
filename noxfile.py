"""Developer and user entry points: `nox -s tests`, `nox -s lint`, `nox -s table1` ... `tables`."""

import nox

nox.options.reuse_existing_virtualenvs = True
nox.options.sessions = ["tests", "lint"]


@nox.session(reuse_venv=True)
def tests(session: nox.Session) -> None:
    """Run the test suite (CPU, synthetic data made by the tests)."""
    session.install("-e", ".[dev]")
    session.run("pytest", *session.posargs)


@nox.session(reuse_venv=True)
def lint(session: nox.Session) -> None:
    """ruff check and ruff format --check."""
    session.install("ruff>=0.5")
    session.run("ruff", "check", ".")
    session.run("ruff", "format", "--check", ".")


def _table(session: nox.Session, which: str) -> None:
    session.install("-e", ".")
    session.run("bench", "table", which, *session.posargs)


@nox.session(reuse_venv=True)
def table1(session: nox.Session) -> None:
    """Regenerate Table 1 (trains what is missing; default profile: quick)."""
    _table(session, "1")


@nox.session(reuse_venv=True)
def table2(session: nox.Session) -> None:
    """Regenerate Table 2."""
    _table(session, "2")


@nox.session(reuse_venv=True)
def table3(session: nox.Session) -> None:
    """Regenerate Table 3."""
    _table(session, "3")


@nox.session(reuse_venv=True)
def table4(session: nox.Session) -> None:
    """Regenerate Table 4."""
    _table(session, "4")


@nox.session(reuse_venv=True)
def table5(session: nox.Session) -> None:
    """Regenerate Table 5."""
    _table(session, "5")


@nox.session(reuse_venv=True)
def tables(session: nox.Session) -> None:
    """Regenerate Tables 1-5 and Figures 3-4."""
    _table(session, "all")
