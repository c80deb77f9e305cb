"""`clearance view`: a live 3D view of a running server in the browser (http://127.0.0.1:8080 by default).

Shows every cloud of the server (static clouds coloured by height, the robot's
link clouds posed where the server posed them for the newest joint state), a
line between the closest points of each monitored pair coloured by its state,
the TCP trail and goal of a running controller, and a side panel with every
pair's distance and margin, the server's latency and the controller's state.
The page is served by viser from its own wheel (no internet needed).

Two threads: the update loop (``--rate-hz``, 20 by default: one distance query,
one batch of viser messages) and the scene thread (the server's stats about once
a second; the clouds fetched again only when the scene changed, see feed.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import threading
import time
from collections import deque
from typing import Any

from clearance.proto.config import TransportConfig, add_log_level_argument, add_transport_arguments, command_main
from clearance.proto.errors import ClearanceError
from clearance.proto.lifecycle import Lifecycle, configure_logging

log = logging.getLogger("clearance.view")

DEFAULT_PORT = 8080
#: Where the view's Zenoh session listens unless --listen (or --config) says: any free loopback port.
LISTEN_DEFAULT = "tcp/127.0.0.1:0"
#: How often the scene thread asks for the server's stats (and looks for scene changes), seconds.
STATS_PERIOD_S = 1.0
#: Least time between two scene fetches while the server does not answer, seconds.
RETRY_S = 0.5


class MissingExtra(ClearanceError):
    """viser (the [view] extra) is not installed."""

    code = "missing_extra"


class Viewer(Lifecycle):
    """The `clearance view` process: a Feed (the server and the crane's topics) drawn by a View (viser)."""

    process_name = "clearance view"
    _log = log

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.should_exit = threading.Event()
        self.client: Any = None
        self.feed: Any = None
        self.view: Any = None
        self._shown: dict = {}  # name -> ShownCloud, built by the scene thread
        self._made: dict = {}  # name -> (points it was made of, frame, z range, ShownCloud)
        self._scene: Any = None
        self._drawn: dict | None = None
        self._ticks: deque[float] = deque(maxlen=200)
        self._trail_seq = 0
        self.frames = 0
        self._threads: list[threading.Thread] = []

    # -------------------------------------------------------------- startup
    def startup(self) -> None:
        try:
            import viser  # noqa: F401  the [view] extra
        except ImportError as exc:
            raise MissingExtra(f"the view needs the [view] extra (pip install 'clearance[view]'): {exc}") from None
        from clearance.client.client import Client
        from clearance.client.view.draw import View
        from clearance.client.view.feed import Feed

        a = self.args
        tc = TransportConfig.from_args(a)
        if tc.listen is None and tc.config_file is None:
            # listen on a free loopback port, so that peers which only reach the server (a goal's
            # publisher, say) find the view by Zenoh's gossip and send to it: peers do not route
            tc = dataclasses.replace(tc, listen=(LISTEN_DEFAULT,))
        self.client = Client(None, transport=tc, scene=a.scene_name or "paper", timeout_s=1.0)
        self.feed = Feed(self.client, robot=a.robot, trail_len=max(2, int(a.trail_s * 100)))
        self.feed.subscribe()
        self.view = View(a.host, a.port, title=f"clearance: {self.client.scene}")
        t = threading.Thread(target=self._scene_loop, name="clearance-view-scene", daemon=True)
        t.start()
        self._threads.append(t)
        log.info("clearance view: serving %s (scene %r, %g Hz, at most %d points per cloud)", self.view.url,
                 self.client.scene, a.rate_hz, a.max_points)
        print(f"clearance view: open {self.view.url}", flush=True)

    def shutdown(self) -> None:
        self.should_exit.set()
        for t in self._threads:
            t.join(timeout=5.0)
        if self.view is not None:
            self.view.stop()
        if self.feed is not None:
            self.feed.close()
        if self.client is not None:
            self.client.close()
        log.info("clearance view: stopped")

    # ------------------------------------------------------------ the scene
    def _scene_loop(self) -> None:
        feed = self.feed
        next_stats = 0.0
        last_fetch = -math.inf
        was_answering = None
        while not self.should_exit.is_set():
            now = time.monotonic()
            try:
                if now >= next_stats:
                    feed.stats()
                    next_stats = now + STATS_PERIOD_S
                if feed.scene_stale.is_set() and now - last_fetch >= RETRY_S:
                    last_fetch = now
                    sc = feed.refresh_scene()
                    if sc is not None:
                        self._shown = self._prepare(sc)
                        self._scene = sc
            except Exception:  # a bug, or a reply the view cannot read: say it, keep going
                log.exception("scene thread")
            if feed.health.answering != was_answering:
                was_answering = feed.health.answering
                log.info("clearance view: server %s", "answering" if was_answering else
                         f"not answering ({feed.health.error})")
            wait = next_stats - time.monotonic()
            if feed.scene_stale.is_set():  # a fetch is due: retry soon, without spinning
                self.should_exit.wait(max(0.01, min(wait, last_fetch + RETRY_S - time.monotonic())))
            else:  # until the next stats, or until a reply of another scene version marks it stale
                feed.scene_stale.wait(max(0.0, wait))

    def _prepare(self, sc: Any) -> dict:
        """ShownClouds of a scene, static clouds coloured over the height range of them all. A cloud
        whose points (the same array: the feed keeps unchanged ones), frame and range did not change
        keeps its ShownCloud, so it is not sent again."""
        import numpy as np

        from clearance.client.view.clouds import shown_cloud

        static = [p for n, p in sc.points_local.items() if sc.frame_of(n) == "world" and len(p)]
        z = (float(min(p[:, 2].min() for p in static)), float(max(p[:, 2].max() for p in static))) if static else None
        out, made, k = {}, {}, 0
        for c in sc.objects.clouds:
            pts = sc.points_local.get(c.name)
            if pts is None:
                continue
            old = self._made.get(c.name)
            if old is not None and old[0] is pts and old[1:3] == (c.frame, z):
                s = old[3]
            else:
                s = shown_cloud(c.name, c.frame, np.asarray(pts), max_points=self.args.max_points, index=k, z_range=z)
            out[c.name], made[c.name] = s, (pts, c.frame, z, s)
            k += c.frame != "world"
        self._made = made
        return out

    # ------------------------------------------------------------ updates
    def serve_forever(self) -> None:
        period = 1.0 / self.args.rate_hz
        t_next = time.monotonic()
        while not self.should_exit.is_set():
            try:
                self.tick()
            except Exception:
                log.exception("update")
            t_next += period
            delay = t_next - time.monotonic()
            if delay < -period:  # fell behind (a big cloud sent): do not try to catch up
                t_next = time.monotonic()
            self.should_exit.wait(max(0.0, delay))

    def rate_hz(self) -> float:
        """Updates in the last second."""
        now = time.monotonic()
        return float(sum(1 for t in self._ticks if now - t <= 1.0))

    def tick(self) -> None:
        """One update: a distance query at the newest joint state, then the scene and panel of every browser."""
        feed, view = self.feed, self.view
        sc, shown = self._scene, self._shown
        if shown is not self._drawn:
            view.set_clouds(shown)
            self._drawn = shown
        reply = feed.query(sc) if sc is not None and feed.health.answering else None
        robot = feed.robot(sc) if sc is not None else None
        self._ticks.append(time.monotonic())
        self.frames += 1
        with view.server.atomic():  # one update arrives as one
            if reply is not None:
                view.pose_clouds(reply.pose_matrices())
                view.set_pair_lines(reply.pairs)
            elif not feed.health.answering:
                view.set_pair_lines(())  # no current distance: no line
            seq = feed.trail_seq.get(robot, 0) if robot is not None else 0
            if seq != self._trail_seq:  # new telemetry: the trail grew
                self._trail_seq = seq
                view.set_trail(feed.trail(robot) if robot is not None else _empty_trail())
            view.set_goal(feed.goal(robot) if robot is not None else None)
            view.set_text(**self._panel(sc, shown, reply, robot))

    def _panel(self, sc: Any, shown: dict, reply: Any, robot: str | None) -> dict[str, str]:
        """The panel's sections for View.set_text."""
        from clearance.client.view import panel

        feed, now = self.feed, time.monotonic()
        js = feed.states.get(robot) if robot is not None else None
        unposed = feed.posable_pairs(sc, robot)[1] if sc is not None else []  # to say why they are not asked
        return dict(
            server=panel.server_md(feed.health, feed.last_stats, sc, now, feed.last_error),
            pairs=panel.pairs_md(reply if feed.health.answering else None, sc, unposed),
            controller=panel.controller_md(robot, feed.status(robot) if robot else None,
                                           None if js is None else now - js.at_s, feed.goal(robot) if robot else None),
            clouds=panel.clouds_md(shown.values()),
            footer=panel.footer_md(self.rate_hz(), self.frames),
        )


def _empty_trail() -> Any:
    import numpy as np

    return np.zeros((0, 3))


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from clearance.client.view.clouds import DEFAULT_MAX_POINTS

    parser.add_argument("--host", default="127.0.0.1", help="address the page is served on (0.0.0.0: every interface)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="port of the page (0: any free one)")
    parser.add_argument("--rate-hz", type=float, default=20.0, help="updates per second (distance queries and redraws)")
    parser.add_argument("--max-points", type=int, default=DEFAULT_MAX_POINTS,
                        help="points per cloud sent to the browser; bigger clouds are shown decimated")
    parser.add_argument("--robot", default=None,
                        help="robot whose joint states pose its clouds (default: the first one heard)")
    parser.add_argument("--trail-s", type=float, default=30.0, help="length of the TCP trail, seconds of telemetry")
    add_log_level_argument(parser)
    add_transport_arguments(parser)


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    if not (args.rate_hz > 0 and args.max_points > 0):
        print(f"clearance view: expected --rate-hz > 0 and --max-points > 0, got {args.rate_hz}, {args.max_points}",
              file=sys.stderr)
        return 2
    return Viewer(args).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance view", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
