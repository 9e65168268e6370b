"""A real headless Chromium driven by Selenium, for the operator console's tests and benchmark.

The browser is the system's (Debian's `chromium` and `chromium-driver`, which .ci/run installs): nothing is
downloaded. `chromium_or_skip()` skips a test on a machine without them, naming the packages.
"""

from __future__ import annotations

import shutil

import pytest

CHROMIUM = ("chromium", "chromium-browser", "google-chrome")
DRIVER = ("chromedriver", "chromium-driver")


def _first(names: tuple[str, ...]) -> str | None:
    return next((path for path in map(shutil.which, names) if path), None)


def chromium_or_skip():
    """A headless Chromium WebDriver (a 1280x900 window); skips the test when the browser or its driver is missing."""
    browser, driver = _first(CHROMIUM), _first(DRIVER)
    if browser is None or driver is None:
        pytest.skip("needs the system Chromium and its driver: apt-get install chromium chromium-driver")
    return chromium(browser, driver)


def chromium(browser: str | None = None, driver: str | None = None, window: tuple[int, int] = (1280, 900)):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = browser or _first(CHROMIUM)
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={window[0]},{window[1]}"):
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(driver or _first(DRIVER)), options=options)
