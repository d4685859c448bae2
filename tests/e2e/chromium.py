"""Headless Chromium for the browser tests (tests/e2e): where it is, a skip that says how to
get it, and a driver on a fresh profile. Imported after each test module's own VISFORCE_E2E
and selenium checks."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service

CHROMIUM = os.environ.get("E2E_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("E2E_CHROMEDRIVER", "/usr/bin/chromedriver")
ARGUMENTS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--disable-background-networking", "--disable-component-update",
             "--disable-sync", "--no-first-run")  # fmt: skip


def skip_unless_installed() -> None:
    """Skip the calling module, naming what is missing, where Chromium or its driver is."""
    missing = [path for path in (CHROMIUM, CHROMEDRIVER) if not os.access(path, os.X_OK)]
    if missing:
        pytest.skip(f"headless browser missing: {', '.join(missing)} (Debian: apt-get install "
                    "chromium chromium-driver; or set E2E_CHROMIUM / E2E_CHROMEDRIVER)",
                    allow_module_level=True)  # fmt: skip


def driver(profile: Path | str, *, width: int, page_wait: float,
           console: bool = False) -> webdriver.Chrome:  # fmt: skip
    """Headless Chromium on the fresh profile folder `profile` (nothing of an earlier
    browser reused), `width` x 1000 pixels; with `console`, the page's console kept for
    `get_log("browser")`."""
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in (*ARGUMENTS, f"--window-size={width},1000", f"--user-data-dir={profile}"):
        options.add_argument(argument)
    if console:
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    browser = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    browser.set_page_load_timeout(page_wait)
    return browser
