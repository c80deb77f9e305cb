"""Headless Chromium (Debian's `chromium` + `chromium-driver`) driven by selenium, for the view's tests.

Software WebGL (SwiftShader through ANGLE) renders viser's scene without a GPU;
every host but 127.0.0.1 is unresolvable, so a page that needed the internet
would fail here. Selenium is pointed at Debian's chromedriver, so it never tries
to download one.
"""
from __future__ import annotations

import io
import shutil
import tempfile
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
         "--disable-dev-shm-usage", "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")


def available() -> bool:
    return Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()


class Browser:
    """One headless Chromium with a fresh profile; ``quit()`` removes both."""

    def __init__(self, width: int = 1280, height: int = 800) -> None:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        self.profile = tempfile.mkdtemp(prefix="clearance-chromium-")
        o = webdriver.ChromeOptions()
        o.binary_location = CHROMIUM
        for a in (*FLAGS, f"--user-data-dir={self.profile}", f"--window-size={width},{height}"):
            o.add_argument(a)
        self.driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=o)

    def quit(self) -> None:
        try:
            self.driver.quit()
        finally:
            shutil.rmtree(self.profile, ignore_errors=True)

    def get(self, url: str) -> None:
        self.driver.get(url)

    def wait(self, cond, timeout_s: float, poll_s: float = 0.1):
        from selenium.webdriver.support.ui import WebDriverWait

        return WebDriverWait(self.driver, timeout_s, poll_s).until(lambda d: cond())

    def paragraphs(self) -> list[str]:
        """The text of every <p> of the page (viser's Markdown panel lines)."""
        return self.driver.execute_script(
            "return [...document.querySelectorAll('p')].map(p => p.textContent.trim());")

    def line(self, prefix: str) -> str | None:
        """The first panel line starting with prefix."""
        return next((p for p in self.paragraphs() if p.startswith(prefix)), None)

    def dismiss_software_gl_notice(self) -> None:
        """viser's 'Software WebGL rendering detected' notice covers the top-left corner: remove it."""
        self.driver.execute_script("""
          for (const n of document.querySelectorAll('.mantine-Notification-root'))
            if (n.textContent.includes('Software WebGL')) n.remove();""")

    def png(self) -> bytes:
        return self.driver.get_screenshot_as_png()

    def canvas_rect(self) -> tuple[int, int, int, int]:
        """(x, y, w, h) of the 3D canvas, CSS pixels (= screenshot pixels at DPR 1)."""
        r = self.driver.execute_script(
            "const c = document.querySelector('canvas'); if (!c) return null;"
            "const b = c.getBoundingClientRect(); return [b.x, b.y, b.width, b.height];")
        return tuple(int(round(v)) for v in r) if r else (0, 0, 0, 0)


def image(png: bytes) -> np.ndarray:
    """(h, w, 3) int RGB of a PNG."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def fraction_near(img: np.ndarray, colours: np.ndarray, tol: int = 12) -> float:
    """Fraction of the pixels within ``tol`` (per channel) of any of ``colours`` (k, 3)."""
    px = img.reshape(-1, 3)
    cols = np.unique(np.asarray(colours, dtype=int).reshape(-1, 3), axis=0)
    hit = np.zeros(len(px), bool)
    for c in cols:
        hit |= (np.abs(px - c) <= tol).all(axis=1)
    return float(hit.mean())
