"""Headless Chromium through Selenium and Debian's ChromeDriver, for pictures of local pages
(``gnmap view --screenshot``, the UI tests). Loopback only: no background networking, no
component updates, no sync, and Selenium Manager's usage statistics off. Selenium is a ``dev``
dependency: it is imported when a browser is started, never with this module."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


def chromium_available() -> bool:
    """Chromium and ChromeDriver are installed (``scripts/ensure_chromium.sh`` installs them)."""
    return Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()


@contextmanager
def headless_chromium(profile_dir: Path, window_size_px: tuple[int, int] = (1400, 1000)) -> Iterator[Any]:
    """A Selenium WebDriver on a headless Chromium with its profile in ``profile_dir``; quit on exit.

    Raises:
        RuntimeError: Chromium, ChromeDriver or Selenium is missing.
    """
    if not chromium_available():
        raise RuntimeError(f"needs Chromium ({CHROMIUM}) and ChromeDriver ({CHROMEDRIVER}): scripts/ensure_chromium.sh")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError as exc:
        raise RuntimeError("needs selenium (the dev dependencies: pip install -e '.[dev]')") from exc

    os.environ.setdefault("SE_AVOID_STATS", "true")  # Selenium Manager's usage statistics: off
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    width, height = window_size_px
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        # WebGL (the review page's MapLibre) on SwiftShader, Chromium's CPU renderer: Chromium
        # calls it unsafe for untrusted pages; these browsers open the project's own loopback pages
        "--enable-unsafe-swiftshader",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--hide-scrollbars",
        f"--window-size={width},{height}",
        f"--user-data-dir={profile_dir}",
    ):
        options.add_argument(flag)
    driver = webdriver.Chrome(options=options, service=Service(executable_path=CHROMEDRIVER))
    try:
        yield driver
    finally:
        driver.quit()
