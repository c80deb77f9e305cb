"""Make docs/view.png, the README's picture of the view: `clearance demo --quick --view` in headless Chromium.

    .venv/bin/python docs/make_view_png.py [OUT.png]

Runs the demo (no comparison, no plots) with its live view on a free port, opens the
page in Debian's headless Chromium (tests/integration/browser.py), and takes the
screenshot when the avoiding controller comes round the box on its return leg (the
browser is up by then): the grabber's distance to the environment at its smallest.
"""
from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from integration import browser as web  # noqa: E402


def main(out: Path) -> int:
    report = tempfile.mkdtemp(prefix="clearance-demo-")
    demo = subprocess.Popen([sys.executable, "-m", "clearance.controller.experiment.demo", "--quick", "--view",
                             "--view-port", "0", "--comparison", "off", "--no-plots", "--out", report],
                            stdout=subprocess.PIPE, text=True)
    url = None
    for line in demo.stdout:
        print(line, end="")
        if line.startswith("clearance demo: live view on "):
            url = line.split()[-1]
            break
    if url is None:
        return demo.wait() or 1
    b = web.Browser(1280, 800)
    try:
        b.get(url)
        b.wait(lambda: (b.line("controller:") or "").startswith("controller: moving, leg avoid-return"), 120)
        b.dismiss_software_gl_notice()
        best = None
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and "avoid-return" in (b.line("controller:") or ""):
            png = b.png()  # then the line: the closer in time to the picture
            m = re.match(r"grabber – environment: (\d+\.\d+) m", b.line("grabber – environment:") or "")
            if m and (best is None or float(m.group(1)) < best[0]):
                best = (float(m.group(1)), png)
            time.sleep(0.3)
        assert best is not None, "no grabber distance seen"
        out.write_bytes(best[1])
        print(f"{out}: grabber - environment {best[0]:.3f} m")
    finally:
        b.quit()
        for line in demo.stdout:
            print(line, end="")
        demo.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "view.png"))
