"""Every test runs against its own caches and tracking store, never the user's."""

import pytest


@pytest.fixture(autouse=True, scope="session")
def _isolated_environment(tmp_path_factory):
    root = tmp_path_factory.mktemp("session")
    mp = pytest.MonkeyPatch()
    mp.setenv("VISFORCE_CACHE", str(root / "cache"))
    mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root}/mlflow.db")
    mp.setenv("MPLBACKEND", "Agg")
    yield
    mp.undo()
