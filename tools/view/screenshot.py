"""Headless Chromium for the viewer: ``screenshot(url, path)`` and a ``browser()`` for tests.

Uses Debian's ``chromium`` and ``chromium-driver`` (``/usr/bin/chromium``,
``/usr/bin/chromedriver``) through Python selenium; nothing is downloaded (the driver's
path is given, so Selenium Manager never runs). Without selenium, ``screenshot`` falls
back to ``chromium --headless --screenshot``.

    from tca.tools.view.screenshot import screenshot
    screenshot("http://127.0.0.1:8765/", "view.png")          # the whole page, as PNG
    screenshot(url, "view.png", height=900, full_page=False,  # the top 1400x900, readable ...
               full_path="view-full.png")                     # ... and the whole page beside it
"""
from __future__ import annotations

import base64
import contextlib
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

from tca import settings

__all__ = ["screenshot", "browser", "capture", "full_name", "find_chromium", "find_chromedriver", "missing",
           "CHROMIUM_FLAGS"]

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage", "--hide-scrollbars", "--force-device-scale-factor=1"]


def _first(paths: list[str | None]) -> str | None:
    for p in paths:
        if p and os.path.isfile(p) and os.access(p, os.X_OK):
            return p
    return None


def find_chromium() -> str | None:
    """The Chromium binary: $TCA_CHROMIUM, Debian's /usr/bin/chromium, or one on PATH."""
    return _first([settings.text("TCA_CHROMIUM"), "/usr/bin/chromium", "/usr/lib/chromium/chromium",
                   shutil.which("chromium"), shutil.which("chromium-browser")])


def find_chromedriver() -> str | None:
    """chromedriver: $TCA_CHROMEDRIVER, Debian's /usr/bin/chromedriver, or one on PATH."""
    return _first([settings.text("TCA_CHROMEDRIVER"), "/usr/bin/chromedriver", shutil.which("chromedriver")])


def missing() -> str | None:
    """Why a selenium-driven browser cannot run here, or None when it can."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "python package selenium is not installed (make test installs it: tools/setup.sh)"
    if find_chromium() is None:
        return "chromium is not installed (Debian package chromium; tools/setup.sh installs it)"
    if find_chromedriver() is None:
        return "chromedriver is not installed (Debian package chromium-driver; tools/setup.sh installs it)"
    return None


@contextlib.contextmanager
def browser(width: int = 1400, height: int = 1000) -> Iterator[Any]:
    """A headless Chromium under selenium with a fresh profile; quit on exit."""
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    why = missing()
    if why:
        raise RuntimeError(why)
    profile = tempfile.mkdtemp(prefix="tca-chromium-")
    opts = Options()
    opts.binary_location = find_chromium() or ""
    for f in CHROMIUM_FLAGS:
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={profile}")
    opts.add_argument(f"--window-size={width},{height}")
    service = Service(executable_path=find_chromedriver(), log_output=subprocess.DEVNULL)
    os.environ.setdefault("SE_AVOID_STATS", "true")
    driver = webdriver.Chrome(service=service, options=opts)
    try:
        driver.set_page_load_timeout(30)
        yield driver
    finally:
        try:
            driver.quit()
        finally:
            shutil.rmtree(profile, ignore_errors=True)


def capture(driver: Any, path: str | os.PathLike, full_page: bool = True,
            size: tuple[int, int] | None = None) -> Path:
    """Write what ``driver`` shows to ``path`` as PNG: the whole page, or (``full_page=False``)
    the top of the page, ``size`` = (width, height) px (default: the window's viewport)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if full_page:
        m = driver.execute_cdp_cmd("Page.getLayoutMetrics", {})
        content = m.get("cssContentSize") or m.get("contentSize")
        w, h = content["width"], content["height"]
    else:
        w, h = size or driver.execute_script("return [window.innerWidth, window.innerHeight]")
        driver.execute_script("window.scrollTo(0, 0)")
    clip = {"x": 0, "y": 0, "width": max(1, int(w)), "height": max(1, int(h)), "scale": 1}
    shot = driver.execute_cdp_cmd("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True,
                                                             "clip": clip})
    path.write_bytes(base64.b64decode(shot["data"]))
    return path


def full_name(path: str | os.PathLike) -> Path:
    """Where the whole-page picture beside ``path`` goes: ``view.png`` -> ``view-full.png``."""
    p = Path(path)
    return p.with_name(f"{p.stem}-full{p.suffix or '.png'}")


def screenshot(url: str, path: str | os.PathLike, *, width: int = 1400, height: int = 1000,
               wait_for: str = "body[data-ready='1']", settle: float = 1.5, timeout: float = 20.0,
               full_page: bool = True, full_path: str | os.PathLike | None = None) -> Path:
    """Load ``url`` in headless Chromium and save a PNG of the page to ``path``.

    Waits for the CSS selector ``wait_for`` (the viewer marks its body ready after its first
    poll), then ``settle`` seconds more so live parts are drawn. ``full_page=False``: only the
    ``width`` x ``height`` viewport at the top; ``full_path``: also the whole page there.
    Returns the path."""
    path = Path(path)
    try:
        import selenium  # noqa: F401
    except ImportError:
        return _screenshot_cli(url, path, width, height, timeout)
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    with browser(width, height) as d:
        d.get(url)
        if wait_for:
            WebDriverWait(d, timeout).until(lambda drv: drv.find_elements(By.CSS_SELECTOR, wait_for))
        time.sleep(settle)
        out = capture(d, path, full_page=full_page, size=(width, height))
        if full_path is not None:
            capture(d, full_path, full_page=True)
        return out


def _screenshot_cli(url: str, path: Path, width: int, height: int, timeout: float) -> Path:
    chromium = find_chromium()
    if chromium is None:
        raise RuntimeError("chromium is not installed (Debian package chromium)")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="tca-chromium-") as profile:
        subprocess.run([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}",
                        f"--screenshot={path}", "--virtual-time-budget=4000", url],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=timeout + 30, check=True)
    return path
