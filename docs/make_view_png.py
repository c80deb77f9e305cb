"""Make docs/view.png, the README's picture of the view: `clearance demo --quick --view` in headless Chromium.

    .venv/bin/python docs/make_view_png.py [OUT.png]

Runs the demo (no comparison, no plots) with its live view on a free port, waiting 40 s
before the first leg so that a browser rendering in software is up by then, opens the
page in Debian's headless Chromium (tests/integration/browser.py), and takes the
screenshots until the conventional leg starts, keeping the one of an avoiding leg
where the grabber came closest to the environment (the panel's lines read just after
each picture, the same leg before and after it).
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
                             "--view-port", "0", "--view-wait-s", "40", "--comparison", "off", "--no-plots", "--out", report],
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
        b.wait(lambda: b.line("controller:") is not None, 120)
        b.dismiss_software_gl_notice()
        best = None
        while demo.poll() is None and "conventional" not in (b.line("controller:") or ""):
            before = b.line("controller:") or ""
            png = b.png()
            lines = b.paragraphs()  # the panel's lines in one read, just after the picture
            ctrl = next((x for x in lines if x.startswith("controller:")), "")
            grab = next((x for x in lines if x.startswith("grabber – environment:")), "")
            m = re.match(r"grabber – environment: (\d+\.\d+) m", grab)
            same_leg = ctrl.split(", goal")[0] == before.split(", goal")[0]
            if m and same_leg and ctrl.startswith("controller: moving, leg avoid-"):
                if best is None or float(m.group(1)) < best[0]:
                    best = (float(m.group(1)), png, ctrl)
            time.sleep(0.3)
        assert best is not None, "no grabber distance seen"
        out.write_bytes(best[1])
        print(f"{out}: grabber - environment {best[0]:.3f} m ({best[2]})")
    finally:
        b.quit()
        for line in demo.stdout:
            print(line, end="")
        demo.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "view.png"))
