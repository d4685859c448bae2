"""Developer and user entry points: `nox -s tests`, `nox -s fast`, `nox -s faults`,
`nox -s lint`, `nox -s table1` ... `tables`."""

import os
import sys
from pathlib import Path

import nox

nox.options.reuse_existing_virtualenvs = True
nox.options.sessions = ["tests", "lint"]

#: The tiers (docs/testing.md): the fast tier is every test not marked `slow`, spread over
#: both cores test by test. Each prints its 30 slowest tests, so a test that has grown slow
#: shows in every run.
FAST_TIER = ("-m", "not slow and not faults", "-n", "2", "--timeout", "120", "--durations", "30")
#: The slow tier, each test file on one worker (its module fixtures and the shared stores of
#: tests/stores.py are built once), the files in the order tests/conftest.py collects them
#: (longest first), with each test's time bounded. Three workers on two cores: about half of
#: a slow test's time is spent waiting (for a server or a subprocess to start, for pip's
#: writes), and a third worker uses it (docs/testing.md, "Measured": 950 s against 1296 s).
SLOW_TIER = ("-m", "slow and not faults", "-n", "3", "--dist", "loadfile",
             "--no-loadscope-reorder", "--timeout", "1800", "--durations", "30")  # fmt: skip
#: The faults tier (`nox -s faults`, docs/testing.md): every test marked `faults`, one at a
#: time (each fault times its own processes, and its report's figures are its own), each
#: bounded at 1800 s. `nox -s tests` leaves it out.
FAULTS_TIER = ("-m", "faults", "--timeout", "1800", "--durations", "30")
#: The report the whole faults tier writes; a selection (`nox -s faults -- -k sigterm`)
#: writes SCRATCH_RELIABILITY instead, leaving the committed one as it is.
RELIABILITY = Path("results") / "reliability.md"
SCRATCH_RELIABILITY = Path(".nox") / "reliability.md"
#: The virtualenv of the `tests` session, which `fast` runs in too.
TESTS_VENV = Path(".nox") / "tests"


@nox.session(reuse_venv=True)
def tests(session: nox.Session) -> None:
    """Run the whole test suite as CI does: the fast tier, then the slow tier on 2 cores."""
    session.install("-e", ".[dev]")
    # With arguments that select tests of one tier only, the other collects none (exit 5).
    codes = [0, 5] if session.posargs else [0]
    session.run("pytest", *FAST_TIER, *session.posargs, success_codes=codes)
    session.run("pytest", *SLOW_TIER, *session.posargs, success_codes=codes)


@nox.session(venv_backend="none")
def fast(session: nox.Session) -> None:
    """Run the fast tier alone (the tests not marked slow), in the `tests` virtualenv."""
    python = TESTS_VENV / "bin" / "python"
    if not python.exists():  # made once, by the session that owns it
        session.run(sys.executable, "-m", "nox", "-s", "tests", "--install-only", external=True)
    session.run(str(python), "-m", "pytest", *FAST_TIER, *session.posargs, external=True)


@nox.session(venv_backend="none")
def faults(session: nox.Session) -> None:
    """Run the faults tier (tests/test_faults_*.py) in the `tests` virtualenv, then write its
    report (tests/faultreport.py): results/reliability.md for the whole tier, .nox/reliability.md
    for a selection. Fails when a fault was not handled."""
    import tempfile

    python = TESTS_VENV / "bin" / "python"
    if not python.exists():  # made once, by the session that owns it
        session.run(sys.executable, "-m", "nox", "-s", "tests", "--install-only", external=True)
    out = SCRATCH_RELIABILITY if session.posargs else RELIABILITY
    with tempfile.TemporaryDirectory(prefix="visforce-faults-") as folder:
        record = str(Path(folder) / "faults.jsonl")
        # A failed fault is still recorded and reported: pytest's 1 is the report's to give.
        session.run(str(python), "-m", "pytest", *FAULTS_TIER, *session.posargs,
                    env={"VISFORCE_FAULTS_RECORD": record}, success_codes=[0, 1],
                    external=True)  # fmt: skip
        session.run(str(python), "tests/faultreport.py", record, str(out), external=True)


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


@nox.session(venv_backend="none")
def report(session: nox.Session) -> None:
    """Regenerate the committed results page of the quick profile (results/quick/report/):
    results/quick/runs imported into a fresh temporary store outside the work tree, then
    `bench report --profile quick` (arguments after `--` pass through), in the `tests`
    virtualenv."""
    import tempfile

    python = TESTS_VENV / "bin" / "python"
    if not python.exists():  # made once, by the session that owns it
        session.run(sys.executable, "-m", "nox", "-s", "tests", "--install-only", external=True)
    session.run(str(python), "-m", "pip", "install", "-q", "-e", ".", external=True)
    root = Path.cwd()
    with tempfile.TemporaryDirectory(prefix="visforce-report-") as store:
        env = {"MLFLOW_TRACKING_URI": f"sqlite:///{store}/mlflow.db"}
        bench = [str(root / python), "-m", "bench"]
        with session.chdir(store):  # the imported runs' artifacts stay in the store's folder
            session.run(*bench, "runs", "import", str(root / "results" / "quick" / "runs"),
                        env=env, external=True)  # fmt: skip
        session.run(*bench, "report", "--profile", "quick", *session.posargs, env=env,
                    external=True)  # fmt: skip
