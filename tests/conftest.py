import os
import shutil
import tempfile

import pytest
from hypothesis import settings

from pwmctl.params import preset

# No test may depend on timing (a first call compiles, and these machines are shared): hypothesis's per-example
# deadline is off for the whole suite. Speed is measured in benchmarks/.
settings.register_profile("pwmctl", deadline=None)
settings.load_profile("pwmctl")


@pytest.fixture(scope="session")
def thesis():
    return preset("omara1992")


# The browser tests' Chromium (Debian's chromium and chromium-driver; .ci/run installs them): they fail without it.
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
# The machine's network is closed: no QUIC, no background requests, no component or sync traffic.
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync")


@pytest.fixture(scope="module")
def browser():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.path.exists(p)]
    if missing:
        pytest.fail(f"{', '.join(missing)} not found: the browser tests need Debian's chromium and chromium-driver "
                    "(apt-get install -y chromium chromium-driver; .ci/run installs them)")
    try:
        from selenium import webdriver
    except ImportError:
        pytest.fail("selenium is not installed: pip install '.[test]'")
    profile = tempfile.mkdtemp(prefix="pwmctl-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.add_argument("--window-size=1200,900")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=webdriver.ChromeService(executable_path=CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
