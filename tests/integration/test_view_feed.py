"""The view's data side (client/view/feed.py) against a real server over Zenoh, no browser.

It fetches every cloud once and afterwards only the ones that changed (a put is
noticed from the scene version of a distance reply, not by polling), asks only
pairs it can pose, poses the robot from the joint states it hears, and tells a
silent server from an answering one.
"""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from integration.conftest import Daemon, wait_for_server
from integration.zutil import arm_points, env_points, upload_basic

from clearance.client.client import Client
from clearance.client.view.feed import Feed
from clearance.proto import control

pytestmark = pytest.mark.timeout(90)


class Counting:
    """The view's Client, counting the cloud gets it sends."""

    def __init__(self, client: Client) -> None:
        self._c, self.gets = client, []

    def __getattr__(self, name):
        return getattr(self._c, name)

    def get_cloud(self, name, **kw):
        self.gets.append(name)
        return self._c.get_cloud(name, **kw)


def test_clouds_are_fetched_once_and_again_only_when_they_change(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    writer = client_factory(d)
    upload_basic(writer)
    view = Counting(client_factory(d))
    feed = Feed(view)
    sc = feed.refresh_scene()
    assert sorted(view.gets) == ["arm", "env"] and feed.health.answering
    np.testing.assert_array_equal(sc.points_local["env"], env_points())
    np.testing.assert_array_equal(sc.points_local["arm"], arm_points())
    # the arm is posed by no robot: its pair cannot be asked, and it says so
    asked, unposed = feed.posable_pairs(sc, feed.robot(sc))
    assert asked == [] and [(p.a, p.b) for p in unposed] == [("arm", "env")]
    assert feed.query(sc) is None
    # a new world cloud with no pairs: the stats' scene version shows it; only it is fetched
    feed.scene_stale.clear()
    writer.put_cloud("pallet", env_points(50, seed=3) + [0, 0, 0.5])
    feed.stats()
    assert feed.scene_stale.is_set()
    sc2 = feed.refresh_scene()
    assert view.gets[2:] == ["pallet"] and sc2.version > sc.version
    assert sc2.points_local["env"] is sc.points_local["env"]  # unchanged: kept, not fetched
    writer.delete_cloud("pallet")
    feed.stats()
    assert "pallet" not in feed.refresh_scene().points_local and view.gets[3:] == []


def test_joint_states_pose_the_robot_and_a_silent_server_is_told_apart(tmp_path, client_factory):
    d = Daemon(tmp_path / "daemon.log", scene="paper").start(60)
    port = d.port
    try:
        c = client_factory(d)
        feed = Feed(c)
        feed.subscribe()
        sc = feed.refresh_scene()
        assert feed.query(sc) is None  # no joint state heard yet: nothing posable to ask
        q = (0.4, 0.3, -0.5, 0.2)
        pub = c.session.declare_publisher(control.crane_key("paper", "crane", control.STATE))
        deadline = time.monotonic() + 10
        while "crane" not in feed.states:  # the feed hears the topic (its subscriber is declared)
            pub.put(control.JointState(1, 0.0, time.monotonic(), q, (0.0,) * 4).encode())
            assert time.monotonic() < deadline
            time.sleep(0.05)
        rep = feed.query(sc)
        want = c.distance(robot="crane", q=q, with_poses=True)
        assert [(p.a, p.b, p.distance_m) for p in rep.pairs] == [(p.a, p.b, p.distance_m) for p in want.pairs]
        assert set(rep.pose_matrices()) == {"grabber", "base", "column", "boom", "jib", "telescope"}
        for name, T in want.pose_matrices().items():
            np.testing.assert_array_equal(rep.pose_matrices()[name], T)
        # the same joints and scene: the same answer, not asked again (until REASK_S)
        n = feed.queries
        assert feed.query(sc) is rep and feed.queries == n
        # the server goes: said at the next request (the crane moved); back: answering, the scene fetched again
        d.stop(signal.SIGKILL)
        q2 = (0.41, 0.3, -0.5, 0.2)
        while feed.states["crane"].msg.q != q2:
            pub.put(control.JointState(2, 0.0, time.monotonic(), q2, (0.0,) * 4).encode())
            time.sleep(0.05)
        assert feed.query(sc) is None and not feed.health.answering
        assert "NoServer" in feed.health.error or "RequestTimeout" in feed.health.error
        feed.scene_stale.clear()
        d = Daemon(tmp_path / "daemon2.log", port=port, scene="paper").start(60)
        wait_for_server(c)
        deadline = time.monotonic() + 15
        while feed.stats() is None:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert feed.health.answering and feed.scene_stale.is_set()
        pub.undeclare()
        feed.close()
    finally:
        if d.alive:
            d.stop()


def test_a_taken_port_is_refused_in_one_line(daemon_factory):
    d = daemon_factory("--empty")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "view", "--port", str(port), "--connect",
                            d.endpoint], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"clearance view: cannot start: port {port} on 127.0.0.1 is taken" in r.stderr and "Traceback" not in r.stderr
