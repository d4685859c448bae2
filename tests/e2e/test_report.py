"""The results page (`bench report`) in a real browser: headless Chromium, from file://.

Run by `nox -s e2e` (VISFORCE_E2E=1, E2E_SCREENSHOTS), not by `nox -s tests`; it needs
Chromium and chromedriver (Debian: `apt-get install chromium chromium-driver`; other places
through E2E_CHROMIUM and E2E_CHROMEDRIVER) and the committed page of the quick profile
(results/quick/report/, `nox -s report`). It checks what a reader meets: every section the
results hold, every chart drawn (Plotly's SVG in it), no error in the console, every script,
image and fetched file from the page's own folder, a hover that shows a row's numbers; and it
keeps a screenshot of each section in E2E_SCREENSHOTS.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import pytest

if not os.environ.get("VISFORCE_E2E"):
    pytest.skip(
        "browser test of the results page: run it with `nox -s e2e` (or VISFORCE_E2E=1)",
        allow_module_level=True,
    )
pytest.importorskip("selenium", reason="selenium is not installed (pip install -e '.[e2e]')")

import chromium  # noqa: E402  (tests/e2e/chromium.py)
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

from bench.report.build import STUDIES  # noqa: E402
from bench.report.runs import table_files  # noqa: E402

pytestmark = [pytest.mark.browser]

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "results" / "quick"
PAGE = RESULTS / "report" / "index.html"
PAGE_WAIT = 60

chromium.skip_unless_installed()
if not PAGE.is_file():
    pytest.skip(f"{PAGE} is missing: `nox -s report` writes it", allow_module_level=True)


def _expected_sections() -> list[str]:
    ids = [path.stem for path, *_ in table_files(RESULTS)]
    ids += ["budget", "latency"]  # both from Table 1, which the quick results hold
    return ids + [
        section for name, section in STUDIES.items() if (RESULTS / f"{name}.md").is_file()
    ]


@pytest.fixture(scope="module")
def browser():
    profile = tempfile.TemporaryDirectory(prefix="visforce-e2e-report-")
    driver = chromium.driver(profile.name, width=1400, page_wait=PAGE_WAIT, console=True)
    try:
        driver.get(PAGE.as_uri())
        WebDriverWait(driver, PAGE_WAIT).until(
            lambda d: (
                d.execute_script("return document.readyState") == "complete"
                and d.execute_script("return typeof window.Plotly") == "object"
            )
        )
        yield driver
    finally:
        driver.quit()
        profile.cleanup()


def test_every_section_is_present(browser):
    ids = [s.get_attribute("id") for s in browser.find_elements(By.CSS_SELECTOR, "section")]
    assert ids == _expected_sections()
    header = browser.find_element(By.TAG_NAME, "header").text
    for fact in ("Profile", "Data", "Code commit of the runs", "CPU", "Page built", "--check"):
        assert fact in header


def test_every_chart_is_drawn_with_no_console_error(browser):
    charts = browser.find_elements(By.CSS_SELECTOR, "div.chart div[id^='chart-']")
    assert len(charts) == len(_expected_sections())
    WebDriverWait(browser, PAGE_WAIT).until(
        lambda d: all(c.find_elements(By.CSS_SELECTOR, "svg.main-svg") for c in charts)
    )
    for chart in charts:
        assert "js-plotly-plot" in chart.get_attribute("class"), chart.get_attribute("id")
        marks = chart.find_elements(By.CSS_SELECTOR, "path.point, rect, .heatmaplayer image, "
                                    ".scatterlayer path.js-line")  # fmt: skip
        assert marks, f"{chart.get_attribute('id')} drew nothing"
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == []


def test_everything_loads_from_the_pages_own_folder(browser):
    folder = PAGE.parent.as_uri() + "/"
    resources = browser.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)"
    )
    scripts = browser.execute_script(
        "return Array.from(document.scripts).filter(s => s.src).map(s => s.src)"
    )
    assert scripts == [folder + "plotly.min.js"]
    # Chromium keeps no resource timing for file:// loads; whatever it keeps is local
    assert all(r.startswith(folder) for r in resources), resources
    images = browser.execute_script(
        "return Array.from(document.querySelectorAll('a[href$=\".png\"]')).map(a => a.href)"
    )
    assert len(images) == len(_expected_sections())
    for url in images:
        assert url.startswith(folder + "png/"), url
        width = browser.execute_async_script(
            "const done = arguments[1]; const image = new Image();"
            "image.onload = () => done(image.naturalWidth); image.onerror = () => done(0);"
            "image.src = arguments[0];", url)  # fmt: skip
        assert width > 0, url


def test_a_hover_shows_a_rows_numbers(browser):
    chart = browser.find_element(By.ID, "chart-table1")
    browser.execute_script("arguments[0].scrollIntoView({block: 'center'})", chart)
    point = chart.find_elements(By.CSS_SELECTOR, ".scatterlayer .trace .points path.point")[0]
    ActionChains(browser).move_to_element(point).perform()
    WebDriverWait(browser, 20).until(
        lambda d: chart.find_elements(By.CSS_SELECTOR, ".hoverlayer .hovertext")
    )
    text = chart.find_element(By.CSS_SELECTOR, ".hoverlayer .hovertext").text
    assert re.search(r"seed \d: test R2 -?\d\.\d{4}", text), text
    assert re.search(r"run [0-9a-f]{8}", text), text
    shots = os.environ.get("E2E_SCREENSHOTS")
    if shots:
        Path(shots).mkdir(parents=True, exist_ok=True)
        browser.save_screenshot(str(Path(shots) / "report-hover-table1.png"))


def test_a_screenshot_per_section(browser):
    shots = Path(os.environ.get("E2E_SCREENSHOTS") or tempfile.mkdtemp(prefix="e2e-report-"))
    shots.mkdir(parents=True, exist_ok=True)
    for section in browser.find_elements(By.CSS_SELECTOR, "section"):
        browser.execute_script("arguments[0].scrollIntoView({block: 'start'})", section)
        path = shots / f"report-{section.get_attribute('id')}.png"
        assert browser.save_screenshot(str(path)), path
        assert path.stat().st_size > 10_000, path
