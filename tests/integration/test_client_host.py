"""A client or controller host with only the base install (zenoh, numpy, msgspec) talks to a real server.

The child process blocks every package of the extras ([server], [demo], [ros2], [view]) before
anything is imported, as a machine without them would; it then queries a real
`clearance serve` over Zenoh, reads the robot model of the shipped scene and runs
the control law on the answer.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.timeout(120)

CHILD = textwrap.dedent(r"""
    import importlib.abc, sys
    BLOCKED = {"scipy", "fcl", "trimesh", "matplotlib", "msgpack", "rosbags", "xxhash", "viser"}

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{name} is not installed on this host (blocked by the test)")
            return None

    sys.meta_path.insert(0, Block())
    endpoint, scene = sys.argv[1], sys.argv[2]
    import numpy as np
    from clearance.client.client import Client
    from clearance.controller.law import ControlLaw
    from clearance.proto.config import TransportConfig
    from clearance.server.scene import robot_from_scene, scene_table

    model = robot_from_scene(scene_table(None), "crane")
    q = np.array([0.4, 0.3, -0.5, 0.2])
    with Client.open(TransportConfig.client(endpoint), scene=scene, timeout_s=5.0) as c:
        c.wait_for_server(30.0)
        r = c.distance(robot="crane", q=q)
    law = ControlLaw(model)
    law.set_goal([2.17, -1.25, 1.0])
    out = law.step(q, r.pairs, 0.01)
    assert np.all(np.isfinite(out.qdot)), out
    loaded = sorted({m.split(".")[0] for m in sys.modules} & (BLOCKED | {"zenoh", "numpy", "msgspec"}))
    print("pairs", len(r.pairs), "min", r.min_distance_m, "loaded", loaded)
""")


def test_the_base_install_queries_a_server_and_runs_the_law(daemon_factory):
    d = daemon_factory()  # the shipped paper scene
    r = subprocess.run([sys.executable, "-c", CHILD, d.endpoint, d.scene], capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "pairs 6" in r.stdout and "loaded ['msgspec', 'numpy', 'zenoh']" in r.stdout, r.stdout


VIEW_CHILD = textwrap.dedent(r"""
    import importlib.abc, sys

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "viser":
                raise ImportError(f"{name} is not installed on this host (blocked by the test)")
            return None

    sys.meta_path.insert(0, Block())
    from clearance.client.cli import main
    sys.exit(main(["view", "--port", "0", "--connect", sys.argv[1]]))
""")


def test_the_view_without_its_extra_says_what_to_install(daemon_factory):
    d = daemon_factory("--empty")
    r = subprocess.run([sys.executable, "-c", VIEW_CHILD, d.endpoint], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "clearance view: cannot start: the view needs the [view] extra (pip install 'clearance[view]')" in r.stderr
    assert "Traceback" not in r.stderr
