"""`clearance view` in a real browser: a real server, simulator and controller, headless Chromium.

One stack for the module (a server of the paper scene, the simulator holding
the crane still, the view; a controller joins later), one browser. Checked on
the page: the canvas shows the scene in the clouds' own colours, each pair's
distance is the server's answer for the same joint state (to the panel's
millimetre), the controller's state, trail and goal, the server stopping and
coming back, and a 1M-point cloud shown decimated.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from integration import browser as web
from integration.conftest import Daemon, free_port, wait_for_server

from clearance.client.client import Client
from clearance.client.view.colors import ROBOT_PALETTE, height_colors
from clearance.proto import control

pytestmark = [pytest.mark.timeout(120)]

SCENE = "itest"
TCP0 = "2.17,1.25,1.0"

if not web.available():
    if os.environ.get("CI"):
        raise RuntimeError(f"the view's browser tests need {web.CHROMIUM} and {web.CHROMEDRIVER} "
                           "(.ci/run installs Debian's chromium and chromium-driver)")
    pytest.skip(f"the view's browser tests drive Debian's headless Chromium, and {web.CHROMIUM} or {web.CHROMEDRIVER} "
                "is not installed: sudo apt-get install -y chromium chromium-driver (.ci/run does)",
                allow_module_level=True)


class Proc:
    """A `clearance ...` subprocess with its log; stopped by its own pid."""

    def __init__(self, log_path: Path, *argv: str) -> None:
        self.log_path = log_path
        self._log = open(log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "clearance.client.cli", *argv], stdout=self._log,
                                     stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for_log(self, text: str, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.log():
            assert self.proc.poll() is None, f"{self.log_path.name} exited {self.proc.returncode}:\n{self.log()[-3000:]}"
            assert time.monotonic() < deadline, f"no {text!r} in {self.log_path.name}:\n{self.log()[-3000:]}"
            time.sleep(0.05)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


class Stack:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.server = Daemon(tmp / "server.log", scene=SCENE).start(60)
        self.ep_sim = f"tcp/127.0.0.1:{free_port()}"
        self.ep_control = f"tcp/127.0.0.1:{free_port()}"
        self.sim = Proc(tmp / "sim.log", "sim", "--listen", self.ep_sim, "--connect", self.server.endpoint,
                        "--scene-name", SCENE, "--no-truth", "--tcp0", TCP0)
        self.sim.wait_for_log("period")
        self.port = free_port()
        self.view = Proc(tmp / "view.log", "view", "--connect", self.server.endpoint, "--connect", self.ep_sim,
                         "--scene-name", SCENE, "--port", str(self.port))
        self.view.wait_for_log("clearance view: open")
        self.url = f"http://127.0.0.1:{self.port}/"
        self.controller: Proc | None = None
        self.client = Client.open(self.server.transport(), scene=SCENE, timeout_s=2.0)
        wait_for_server(self.client)
        self.states: list[control.JointState] = []
        self._sub = self.client.session.declare_subscriber(
            control.crane_key(SCENE, "crane", control.STATE),
            lambda s: self.states.append(control.JointState.decode(s.payload.to_bytes())))
        self.browser = web.Browser()

    def close(self) -> None:
        self.browser.quit()
        self._sub.undeclare()
        self.client.close()
        for p in (self.controller, self.view, self.sim):
            if p is not None:
                assert p.stop() == 0, p.log()[-3000:]  # SIGTERM -> a clean stop
        if self.server.alive:
            self.server.stop()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("view"))
    try:
        yield s
    finally:
        s.close()


DIST = re.compile(r"^(\S+) – (\S+): (> )?(\d+\.\d{3}) m, margin (\d+\.\d{3}) m \((.+)\)$")


def panel_distances(b: web.Browser) -> dict[tuple[str, str], tuple[str, str]]:
    """(a, b) -> (distance text as shown, state) of every pair line of the panel."""
    out = {}
    for p in b.paragraphs():
        m = DIST.match(p)
        if m:
            out[(m.group(1), m.group(2))] = ((m.group(3) or "") + m.group(4), m.group(6))
    return out


def test_the_page_shows_the_scene_and_the_servers_distances(stack):
    b = stack.browser
    t0 = time.monotonic()
    b.get(stack.url)
    b.wait(lambda: len(panel_distances(b)) == 6, 60)
    t_panel = time.monotonic() - t0
    b.dismiss_software_gl_notice()
    # the clouds' own colours: the environment by height (its points as the server holds them), the links'
    env = stack.client.get_cloud("environment")[1]
    env_cols = height_colors(env[:, 2])
    links = np.array(ROBOT_PALETTE[:6])
    img = None

    def drawn() -> bool:
        nonlocal img
        img = web.image(b.png())[:, :860]  # left of the panel
        return web.fraction_near(img, env_cols, 6) > 0.03 and web.fraction_near(img, links, 6) > 0.005

    b.wait(drawn, 60, 0.3)
    t_pixels = time.monotonic() - t0
    (stack.tmp / "view.png").write_bytes(b.png())
    assert img.std() > 20 and (img < 235).any(-1).mean() > 0.05  # not blank
    print(f"\npanel after {t_panel:.1f} s, clouds drawn after {t_pixels:.1f} s; environment colours "
          f"{web.fraction_near(img, env_cols, 6):.3f}, link colours {web.fraction_near(img, links, 6):.3f} of the canvas")
    # the same state: the crane rests (no controller), so its joints do not change
    q = stack.states[-1].q
    assert all(s.q == q for s in stack.states[-50:])
    r = stack.client.distance(robot="crane", q=q)
    shown = panel_distances(b)
    for p in r.pairs:
        want = f"> {1.0:.3f}" if p.clear else f"{p.distance_m:.3f}"
        assert shown[(p.a, p.b)][0] == want, (p.a, p.b, shown[(p.a, p.b)], p.distance_m)
    assert any(not p.clear for p in r.pairs)


def _page(stack: Stack) -> web.Browser:
    """The browser, on the view's page with its pairs shown (each test can run alone)."""
    b = stack.browser
    if not b.driver.current_url.startswith(stack.url):
        b.get(stack.url)
    b.wait(lambda: len(panel_distances(b)) == 6, 60)
    return b


def test_updates_reach_the_page_at_the_views_rate(stack):
    b = _page(stack)
    b.wait(lambda: b.line("updates:") is not None, 30)
    b.driver.execute_script("""window.__mut = 0;
      const p = [...document.querySelectorAll('p')].find(e => e.textContent.startsWith('updates:'));
      new MutationObserver(() => window.__mut++).observe(p, {childList: true, characterData: true, subtree: true});""")
    f0 = int(b.line("updates:").split("frame ")[1])
    time.sleep(3.0)
    line = b.line("updates:")
    f1, muts = int(line.split("frame ")[1]), b.driver.execute_script("return window.__mut")
    rate = float(line.split()[1])
    print(f"\nthe view: {rate} updates/s in its last second; frames {f0} -> {f1} in 3 s; panel text changed "
          f"{muts / 3:.1f} times/s in the browser (software rendering)")
    # 20 a second on average (a loaded machine may hold the view off the CPU for a moment: not per second)
    assert f1 - f0 >= 0.9 * 20 * 3
    assert muts >= 6  # the page follows (at the browser's render rate)


def _publish_goal(stack: Stack, p_world: tuple[float, float, float], leg: str) -> None:
    pub = stack.client.session.declare_publisher(control.crane_key(SCENE, "crane", control.GOAL))
    pub.put(control.Goal(p_world, control.MODE_AVOID, leg).encode())
    pub.undeclare()


def _pixels(b: web.Browser, path: Path) -> dict[str, float]:
    """Fractions of the canvas (left of the panel, without the axes at the bottom left) in the trail's blue
    and the goal's magenta (both shaded or anti-aliased, hence ranges, not exact colours)."""
    png = b.png()
    path.write_bytes(png)  # the last one looked at, for a failure
    img = web.image(png)[:, :860]
    img[-100:, :100] = 255
    r, g, bl = img[..., 0], img[..., 1], img[..., 2]
    # TRAIL_RGB (20, 40, 230) comes out about (93, 120, 223) from viser's line material
    return {"trail": float(((bl > 180) & (bl - r > 90) & (bl - g > 70)).mean()),
            "goal": float(((r > 150) & (bl > 150) & (g < 90)).mean())}


def test_the_controllers_state_trail_and_goal(stack):
    b = _page(stack)
    b.dismiss_software_gl_notice()
    shot = stack.tmp / "view-controller.png"
    # a goal heard is drawn (and said) even before a controller runs; in the open, left of the crane
    _publish_goal(stack, (1.0, -1.5, 1.5), "none")
    b.wait(lambda: b.line("goal:") == "goal: 1.000, -1.500, 1.500 m (world)", 10)
    b.wait(lambda: _pixels(b, shot)["goal"] > 0.0005, 20, 0.3)  # >= 280 pixels
    # the page is the subject here, not the controller's timing: a loaded shared machine (a browser
    # rendering in software beside it) answers later than a real crane's controller allows, so the
    # controller waits as long as its period lets it (late answers used when their reserve allows)
    stack.controller = Proc(stack.tmp / "control.log", "control", "--listen", stack.ep_control, "--connect",
                            stack.server.endpoint, "--connect", stack.ep_sim, "--scene-name", SCENE,
                            "--query-timeout-s", "0.009")
    stack.controller.wait_for_log("clearance control:")
    b.wait(lambda: (b.line("controller:") or "").startswith("controller: idle"), 30)
    _publish_goal(stack, (1.4, 1.9, 1.5), "view-test")  # 1.1 m from the start, away from the box
    b.wait(lambda: (b.line("controller:") or "").startswith("controller: moving"), 20)
    assert b.line("goal:") == "goal: 1.400, 1.900, 1.500 m (world)"
    b.wait(lambda: (b.line("controller:") or "").startswith("controller: reached"), 45)
    line = b.line("controller:")
    assert "leg view-test" in line and "goal error" in line, line
    b.wait(lambda: _pixels(b, shot)["trail"] > 0.0001, 10, 0.3)  # >= 56 pixels: the TCP's way there
    print(f"\n{_pixels(b, shot)} of the canvas after the controller reached its goal")


def test_the_page_says_when_the_server_stops_and_recovers_by_itself(stack):
    b = _page(stack)
    port = stack.server.port
    t0 = time.monotonic()
    stack.server.stop(signal.SIGKILL)
    b.wait(lambda: (b.line("server not answering") or "") != "", 15)
    t_said = time.monotonic() - t0
    if stack.controller is not None:  # its queries go unanswered too: a protective stop
        b.wait(lambda: (b.line("controller:") or "").startswith("controller: protective stop"), 15)
    assert not panel_distances(b)  # no stale distances shown as current
    time.sleep(2.0)
    stack.server = Daemon(stack.tmp / "server2.log", port=port, scene=SCENE).start(60)
    t1 = time.monotonic()
    b.wait(lambda: b.line("server answering") is not None and len(panel_distances(b)) == 6, 30)
    t_back = time.monotonic() - t1
    print(f"\n'server not answering' shown {t_said:.1f} s after the kill; distances back {t_back:.1f} s after the "
          "restart")


def test_a_million_point_cloud_is_shown_decimated(stack):
    b = _page(stack)
    rng = np.random.default_rng(7)
    n = 1_000_000
    survey = np.c_[rng.uniform(-3.0, 0.0, n), rng.uniform(-3.0, 3.0, n), rng.uniform(0.0, 0.05, n)]
    stack.client.put_cloud("survey", survey)
    t0 = time.monotonic()
    b.wait(lambda: b.line("cloud survey:") is not None, 60, 0.3)
    t_shown = time.monotonic() - t0
    assert b.line("cloud survey:") == "cloud survey: 1,000,000 points, decimated: 100,000 shown"
    # and the page still follows the view at its rate
    f0 = int(b.line("updates:").split("frame ")[1])
    time.sleep(3.0)
    f1 = int(b.line("updates:").split("frame ")[1])
    print(f"\n1M-point cloud listed on the page {t_shown:.1f} s after the put; frames advanced {f1 - f0} in 3 s")
    assert f1 - f0 >= 30
    stack.client.delete_cloud("survey")
    b.wait(lambda: b.line("cloud survey:") is None, 30)
