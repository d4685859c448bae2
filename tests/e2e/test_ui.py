"""`bench ui` in a real browser: headless Chromium, driven by selenium, against a real server.

Run by `nox -s e2e` (which sets VISFORCE_E2E=1 and E2E_SCREENSHOTS), not by `nox -s tests`:
it needs Chromium and chromedriver (Debian: `apt-get install chromium chromium-driver`;
other locations through E2E_CHROMIUM and E2E_CHROMEDRIVER), and it is skipped, saying why,
where they are missing. A temporary store gets two smoke runs (two seeds), `bench ui` serves
it, and the browser checks what a user sees: the runs page lists both runs (with their
dataset), a run page shows `test_r2` and the dataset, and the artifact view renders
`loss_curve.png`. Then `bench ui` is stopped with SIGTERM and no server process may be left.

The MLflow UI is a single-page app that renders after its scripts load: every check waits
for real content (WebDriverWait, polling), never for a fixed time, and the whole browser
check is tried a second time, in a fresh browser, before it fails.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest
from postgres import free_port  # tests/postgres.py

if not os.environ.get("VISFORCE_E2E"):
    pytest.skip(
        "browser test of `bench ui`: run it with `nox -s e2e` (or VISFORCE_E2E=1)",
        allow_module_level=True,
    )
pytest.importorskip("selenium", reason="selenium is not installed (pip install -e '.[e2e]')")

import chromium  # noqa: E402  (tests/e2e/chromium.py)
import psutil  # noqa: E402
from mlflow.tracking import MlflowClient  # noqa: E402
from selenium import webdriver  # noqa: E402
from selenium.common.exceptions import WebDriverException  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

from bench.cli import main  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.server]

#: Seconds for the server to answer /health, and for one page to show what is checked.
SERVER_WAIT, PAGE_WAIT = 300, 120
#: `bench ui` opens `visforce-<--profile>`, quick by default: the runs are logged there so
#: that the URL it prints leads straight to them.
EXPERIMENT = "visforce-quick"

chromium.skip_unless_installed()


@pytest.fixture(scope="module")
def two_runs(module_store):
    """A fresh tracking store and cache with two FINISHED smoke runs (seeds 0 and 1)."""
    root = module_store
    for seed in ("0", "1"):
        argv = ["run", "--model", "tdl_simplified", "--profile", "smoke", "--seed", seed]
        assert main([*argv, "--experiment", EXPERIMENT]) == 0
    client = MlflowClient()
    experiment = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([experiment.experiment_id], order_by=["attributes.start_time"])
    assert [r.info.status for r in runs] == ["FINISHED", "FINISHED"]
    return root, experiment.experiment_id, runs


def _wait_for_server(ui: subprocess.Popen, log: Path, port: int) -> str:
    """The URL `bench ui` printed, once its server answers /health."""
    deadline = time.monotonic() + SERVER_WAIT
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5):
                break
        except OSError:
            if ui.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(
                    f"`bench ui` did not serve:\n{log.read_text()[-3000:]}"
                ) from None
            time.sleep(0.5)
    printed = re.search(r"MLflow UI for \S+ on (http://\S+)", log.read_text())
    assert printed, log.read_text()[-3000:]
    return printed.group(1)


@pytest.fixture(scope="module")
def ui(two_runs):
    """`bench ui --port FREE` as a subprocess: (process, printed URL, its server processes).
    Stopped at the end whatever happened (the last test stops it with SIGTERM itself)."""
    root, _, _ = two_runs
    port, log = free_port(), root / "ui.log"
    with open(log, "w") as out:
        ui = subprocess.Popen([sys.executable, "-m", "bench", "ui", "--port", str(port),
                               "--workers", "1"],
                              stdout=out, stderr=subprocess.STDOUT, cwd=root)  # fmt: skip
    family: list[psutil.Process] = []
    try:
        url = _wait_for_server(ui, log, port)
        family = psutil.Process(ui.pid).children(recursive=True)
        yield ui, url, family
    finally:
        if ui.poll() is None:
            ui.send_signal(signal.SIGTERM)
            try:
                ui.wait(timeout=60)
            except subprocess.TimeoutExpired:
                ui.kill()
        for process in family:  # a server left behind by a failed test: ours, by its pid
            with contextlib.suppress(psutil.Error):
                if process.is_running():
                    process.kill()


def _browser(profile: Path) -> webdriver.Chrome:
    """Headless Chromium with a fresh profile: nothing from an earlier attempt is reused."""
    return chromium.driver(profile, width=1600, page_wait=PAGE_WAIT)


def _show(driver, url: str, *texts: str) -> None:
    """Open `url` and wait until the rendered page shows every one of `texts`."""
    driver.get(url)

    def shown(driver) -> bool:
        page = driver.execute_script("return document.body ? document.body.innerText : ''")
        return all(text in page for text in texts)

    WebDriverWait(driver, PAGE_WAIT, poll_frequency=0.5).until(
        shown, message=f"{url} did not show {texts}"
    )


_IMAGE_SHOWN = """
return Array.from(document.images).some(
    image => image.complete && image.naturalWidth > 0 &&
             (image.alt === arguments[0] || image.src.startsWith('blob:')));
"""


def _check_pages(driver, shots: Path, url: str, experiment_id: str, runs) -> None:
    """The three views a user opens, each checked on real content and photographed."""
    base = url.split("#")[0].rstrip("/")
    names = [run.info.run_name for run in runs]
    _show(driver, url, *names, "synthetic-smoke")  # the runs page, Dataset column included
    driver.save_screenshot(str(shots / "runs.png"))
    run_id = runs[0].info.run_id
    run_page = f"{base}/#/experiments/{experiment_id}/runs/{run_id}"
    _show(driver, f"{run_page}?workflowType=machine_learning", names[0], "test_r2",
          "synthetic-smoke")  # fmt: skip
    driver.save_screenshot(str(shots / "run.png"))
    driver.get(f"{run_page}/artifacts/loss_curve.png?workflowType=machine_learning")
    WebDriverWait(driver, PAGE_WAIT, poll_frequency=0.5).until(
        lambda d: d.execute_script(_IMAGE_SHOWN, "loss_curve.png"),
        message="the artifact view did not render loss_curve.png",
    )
    driver.save_screenshot(str(shots / "artifact.png"))


def _screenshots(tmp_path: Path) -> Path:
    folder = Path(os.environ.get("E2E_SCREENSHOTS") or tmp_path / "screenshots")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def test_bench_ui_prints_the_runs_page_of_the_training_view(two_runs, ui):
    _, experiment_id, _ = two_runs
    _, url, _ = ui
    assert url.endswith(f"/#/experiments/{experiment_id}?workflowType=machine_learning"), url


def test_browser_shows_runs_run_page_and_artifact(two_runs, ui, tmp_path):
    _, experiment_id, runs = two_runs
    _, url, _ = ui
    shots = _screenshots(tmp_path)
    for attempt in (1, 2):  # a second try, in a fresh browser, before failing
        driver = None
        try:
            driver = _browser(Path(tempfile.mkdtemp(dir=tmp_path, prefix="chromium-")))
            _check_pages(driver, shots, url, experiment_id, runs)
            return
        except (WebDriverException, AssertionError) as err:
            if driver is not None:
                with contextlib.suppress(WebDriverException):
                    driver.save_screenshot(str(shots / f"failed-attempt{attempt}.png"))
            if attempt == 2:
                raise
            print(f"browser check failed, trying once more: {type(err).__name__}: {err}")
        finally:
            if driver is not None:
                with contextlib.suppress(WebDriverException):
                    driver.quit()


def test_sigterm_stops_bench_ui_and_leaves_no_server(ui):
    process, url, family = ui
    assert family, "the server runs in child processes of `bench ui`"
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=120) == 0
    _, alive = psutil.wait_procs(family, timeout=60)
    assert alive == [], [p.pid for p in alive]
    with pytest.raises(OSError):
        urllib.request.urlopen(url.split("#")[0] + "health", timeout=5)
