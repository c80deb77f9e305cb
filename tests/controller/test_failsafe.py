"""Fail-safe with real processes: the server is killed mid-run; the crane must stop and stay stopped.

Server, simulator and controller run as subprocesses on loopback (free ports,
explicit endpoints, multicast scouting off); the test listens to the joint
states and the controller's telemetry over Zenoh.
"""
from __future__ import annotations

import math
import signal
import sys
import time

import numpy as np
import pytest

from clearance.controller.experiment.demo import Proc, free_port
from clearance.controller.law import solve_tcp_ik
from clearance.controller.loop import ControlConfig
from clearance.proto import control
from clearance.server.model.kinematics import DEFAULT_CRANE

SCENE = "failsafe"
PERIOD_S = 0.01
QUERY_WAIT_S = ControlConfig().query_timeout_s


def _wait(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture
def rig(tmp_path):
    import zenoh

    from clearance.proto.config import TransportConfig, zenoh_config

    ports = {k: free_port() for k in ("server", "sim", "control")}
    ep = {k: f"tcp/127.0.0.1:{p}" for k, p in ports.items()}
    M = DEFAULT_CRANE
    a = math.radians(30)
    start = (2.5 * math.cos(a), 2.5 * math.sin(a), 1.0)
    q0 = solve_tcp_ik(M, start, (M.lower + M.upper) / 2)
    py = sys.executable
    server_argv = [py, "-m", "clearance.server.service.daemon", "--listen", ep["server"], "--scene-name", SCENE]
    procs = {
        "server": Proc("server", server_argv, tmp_path / "server.log"),
        "sim": Proc("sim", [py, "-m", "clearance.controller.sim.simulator", "--listen", ep["sim"], "--connect", ep["server"],
                            "--scene-name", SCENE, "--no-truth", "--q0", ",".join(repr(float(x)) for x in q0)],
                    tmp_path / "sim.log"),
        "control": Proc("control", [py, "-m", "clearance.controller.loop", "--listen", ep["control"],
                                    "--connect", ep["server"], "--connect", ep["sim"], "--scene-name", SCENE,
                                    "--goal", f"{start[0]},{-start[1]},{start[2]}"], tmp_path / "control.log"),
    }
    states: list = []
    tel: list = []
    session = None
    try:
        procs["server"].start().wait_for_log("listening on", 60)
        procs["sim"].start()
        procs["control"].start()
        tc = TransportConfig(listen=(), connect=tuple(ep.values()))
        session = zenoh.open(zenoh_config(tc, role="client"))
        key = lambda leaf: control.crane_key(SCENE, "crane", leaf)  # noqa: E731
        subs = [
            session.declare_subscriber(key(control.STATE),
                                       lambda s: states.append(control.JointState.decode(s.payload.to_bytes()))),
            session.declare_subscriber(key(control.TELEMETRY),
                                       lambda s: tel.append(control.Telemetry.decode(s.payload.to_bytes()))),
        ]
        yield {"procs": procs, "states": states, "tel": tel, "server_argv": server_argv, "tmp": tmp_path}
        for s in subs:
            s.undeclare()
    finally:
        for p in procs.values():
            p.stop()
        if session is not None:
            session.close()


def test_killed_server_stops_the_crane_within_two_periods(rig):
    states, tel, procs = rig["states"], rig["tel"], rig["procs"]
    fresh_i = control.TELEMETRY_FIELDS.index("fresh")
    # moving on fresh answers
    _wait(lambda: states and max(abs(v) for v in states[-1].qdot) > 0.05, 30, "the crane to move")
    _wait(lambda: len(tel) > 20 and all(t.row[fresh_i] == 1.0 for t in tel[-20:]), 10, "fresh answers")
    t_kill = time.monotonic()
    procs["server"].proc.send_signal(signal.SIGKILL)
    procs["server"].proc.wait()
    time.sleep(1.0)

    after = [t for t in tel if t.row[0] >= t_kill - PERIOD_S]
    first_miss = next(t for t in after if t.row[fresh_i] == 0.0)
    t_cycle = first_miss.row[0]  # the start of the first cycle without an answer
    # the answer is missing once the query has failed (no server / timeout): the stop goes out then
    t_miss = t_cycle + first_miss.row[control.TELEMETRY_FIELDS.index("rtt_s")]
    assert t_miss - t_kill < 0.1, "the controller noticed the dead server late"
    # within the cycle: the 7 ms wait for an answer (controller.loop: late answers up to it may still be
    # used), plus what a stall of this shared VM adds (the probe sees 2-6 ms stalls on an idle machine)
    assert t_miss - t_cycle <= QUERY_WAIT_S + 0.005
    # every later cycle is a protective stop, its command the stop ramp (controller.stopping): from the last
    # command along its direction to rest at the slowest joint's a_max, never faster (no motion on stale
    # distances: only braking)
    v0 = np.array(next(t for t in reversed(tel) if t.row[0] < t_cycle).qdot_cmd)
    a_max = np.array([0.6, 0.5, 0.6, 0.5])
    T = float(np.max(np.abs(v0) / a_max))
    prev = v0
    for t in after:
        if t.row[0] >= t_cycle:
            assert t.row[fresh_i] == 0.0
            assert t.row[control.TELEMETRY_FIELDS.index("state_code")] == control.STATE_CODES[control.PROTECTIVE_STOP]
            cmd = np.array(t.qdot_cmd)
            assert np.all(np.abs(cmd) <= np.abs(prev) + 1e-12) and np.all(cmd * v0 >= 0.0)  # braking, on the path
            if np.any(cmd):
                np.testing.assert_allclose(cmd / np.linalg.norm(cmd), v0 / np.linalg.norm(v0), atol=1e-9)
            prev = cmd
    assert not np.any(prev)
    # the simulator: at rest once the ramp is down (T = max |v0_j| / a_max_j), and stays there
    rest = [s.rest_since_stamp_s for s in states if s.stamp_s > t_cycle and not math.isnan(s.rest_since_stamp_s)]
    assert rest, "the joints never came to rest"
    t_rest = rest[0]
    assert t_rest - t_miss <= T + 3 * PERIOD_S, f"stopped {1e3 * (t_rest - t_miss):.1f} ms after the first missing answer"
    later = [s for s in states if s.stamp_s > t_rest + PERIOD_S]
    assert later and all(s.qdot == (0.0,) * 4 for s in later)
    q_end = np.array(later[-1].q)
    np.testing.assert_allclose(np.array(later[0].q), q_end, atol=0.0)
    assert procs["control"].alive and procs["sim"].alive
    assert "protective stop" in procs["control"].log()


def test_controller_resumes_only_after_fresh_answers(rig):
    states, tel, procs = rig["states"], rig["tel"], rig["procs"]
    fresh_i = control.TELEMETRY_FIELDS.index("fresh")
    code_i = control.TELEMETRY_FIELDS.index("state_code")
    _wait(lambda: states and max(abs(v) for v in states[-1].qdot) > 0.05, 30, "the crane to move")
    procs["server"].proc.send_signal(signal.SIGKILL)
    procs["server"].proc.wait()
    _wait(lambda: tel and tel[-1].row[code_i] == control.STATE_CODES[control.PROTECTIVE_STOP], 5, "a protective stop")
    time.sleep(0.5)
    n_stopped = len(tel)
    # a new server on the same endpoint: the controller resumes once answers are fresh again
    procs["server"] = Proc("server2", rig["server_argv"], rig["tmp"] / "server2.log").start()
    procs["server"].wait_for_log("listening on", 60)
    _wait(lambda: tel[-1].row[code_i] in (control.STATE_CODES[control.MOVING], control.STATE_CODES[control.REACHED]),
          30, "the controller to resume")
    seq = tel[n_stopped:]
    first_move = next(i for i, t in enumerate(seq) if t.row[code_i] != control.STATE_CODES[control.PROTECTIVE_STOP])
    # resume_after = 2: the cycle before resuming had a fresh answer and still held the stop
    assert seq[first_move - 1].row[fresh_i] == 1.0 and seq[first_move].row[fresh_i] == 1.0
    assert seq[first_move - 1].row[code_i] == control.STATE_CODES[control.PROTECTIVE_STOP]
    assert all(t.qdot_cmd == (0.0,) * 4 for t in seq[:first_move])  # by then the stop ramp was down
    _wait(lambda: max(abs(v) for v in states[-1].qdot) > 0.01, 10, "the crane to move again")
