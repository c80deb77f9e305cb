"""The fallback over real Zenoh: `clearance serve` (the paper scene; its plan worker), `clearance sim`, `clearance
control`; a wall and the ground uploaded as clouds (tests/controller/test_fallback.py's trap). The law stalls at
the wall, the controller backs off, asks the server for a plan, follows it and reports reached (slow: ~55 s
real time)."""
from __future__ import annotations

import math
import sys
import time

import pytest

from clearance.controller.experiment.demo import Proc, free_port
from clearance.controller.experiment.motion_scenarios import Mover
from clearance.controller.law import solve_tcp_ik
from clearance.proto import control
from clearance.server.model.kinematics import DEFAULT_CRANE

SCENE = "fallbackz"
LINKS = ("grabber", "boom", "jib", "telescope")
WALL = Mover("wall", (2.8, 0.1, 1.3), (2.2, 0.0, 0.65))
GROUND = Mover("ground", (8.0, 8.0, 0.1), (0.0, 0.0, -0.05))
A = math.radians(30.0)
START, GOAL = (2.5 * math.cos(A), 2.5 * math.sin(A), 1.0), (2.5 * math.cos(A), -2.5 * math.sin(A), 1.0)


@pytest.mark.slow
def test_stall_plan_follow_reached_over_zenoh(tmp_path):
    import zenoh

    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig, zenoh_config

    ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "sim", "control")}
    q0 = solve_tcp_ik(DEFAULT_CRANE, START, (DEFAULT_CRANE.lower + DEFAULT_CRANE.upper) / 2)
    py = sys.executable
    procs = [Proc("server", [py, "-m", "clearance.server.service.daemon", "--listen", ep["server"], "--scene-name",
                             SCENE], tmp_path / "server.log"),
             Proc("sim", [py, "-m", "clearance.controller.sim.simulator", "--listen", ep["sim"], "--connect",
                          ep["server"], "--scene-name", SCENE, "--no-truth", "--q0", ",".join(repr(float(x)) for x in q0)],
                  tmp_path / "sim.log"),
             Proc("control", [py, "-m", "clearance.controller.loop", "--listen", ep["control"], "--connect", ep["server"],
                              "--connect", ep["sim"], "--scene-name", SCENE], tmp_path / "control.log")]
    statuses: list = []
    session = None
    try:
        procs[0].start().wait_for_log("listening on", 60)
        session = zenoh.open(zenoh_config(TransportConfig(listen=(), connect=tuple(ep.values())), role="client"))
        client = Client(session, scene=SCENE, timeout_s=10.0)
        for m, spacing in ((WALL, 0.03), (GROUND, 0.1)):
            pts = m.points_local(spacing) + m.centre_at(0.0)
            client.put_cloud(m.name, pts, pairs=[(link, m.name, 0.10) for link in LINKS])
        for p in procs[1:]:
            p.start()
        key = lambda leaf: control.crane_key(SCENE, "crane", leaf)
        sub = session.declare_subscriber(key(control.STATUS),
                                         lambda s: statuses.append(control.Status.decode(s.payload.to_bytes())))
        pub = session.declare_publisher(key(control.GOAL))
        deadline = time.monotonic() + 30.0
        while not statuses and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        pub.put(control.Goal(GOAL, control.MODE_AVOID, "trap").encode())
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and not (statuses and statuses[-1].leg == "trap"
                                                   and statuses[-1].state == control.REACHED):
            time.sleep(0.1)
        seen = [s.state for s in statuses if s.leg == "trap"]
        log = (tmp_path / "control.log").read_text()
        said = "\n".join(line for line in log.splitlines() if "fallback" in line or "WARNING" in line)
        assert control.PLANNING in seen and control.FOLLOWING in seen, (sorted(set(seen)), said[-4000:])
        assert seen[-1] == control.REACHED, (sorted(set(seen)), said[-4000:])
        assert "fallback: plan 1 in" in log
        # (protective stops may come between: a late or missing distance answer on a loaded machine is one)
        sub.undeclare()
        pub.undeclare()
        client.close()
    finally:
        for p in procs:
            p.stop()
        if session is not None:
            session.close()
