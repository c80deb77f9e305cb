"""Teleoperation over real Zenoh: `clearance serve` (the paper scene), `clearance sim` (the crane's hydraulics),
`clearance control`; the test is the operator, publishing Twist messages at 50 Hz on ``.../crane/twist`` and
reading the simulator's joint states on ``.../crane/state``. The TCP (forward kinematics of the simulator's q)
moves in the commanded direction at about the commanded speed; when the operator stops publishing, the crane
comes to rest (the simulator's own rest stamp) within the command timeout plus the stop ramp from the speed it
had, plus the loop's own delays (a few periods)."""
from __future__ import annotations

import sys
import threading
import time

import numpy as np

from clearance.controller.experiment.demo import Proc, free_port
from clearance.controller.law import Gains, solve_tcp_ik
from clearance.controller.linalg import BALL_COS
from clearance.controller.stopping import brake_time_s
from clearance.proto import control
from clearance.server.model.kinematics import DEFAULT_CRANE, tcp_position

SCENE = "teleopz"
M = DEFAULT_CRANE
START = (1.3, 1.0, 1.5)  # clear of the paper scene's box (x 2.2..2.6 m, |y| <= 0.6 m, z <= 1.3 m)
TWIST_M_S = np.array([0.0, 0.12, 0.0])  # sideways, well under pdot_max (0.3 m/s)
TIMEOUT_S = 0.1  # --command-timeout-s, the default
PUSH_S = 2.5
#: The loop's delays after the command timeout: the controller's period (it sees the stale command at its next
#: cycle), the command's hop to the simulator, the valve's lag, the simulator's period and its rest test.
LOOP_ALLOWANCE_S = 0.08


def _tcp_jacobian(q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(3, 4) dp_TCP/dq by central differences of the model's forward kinematics."""
    cols = [(tcp_position(M, q + h * e) - tcp_position(M, q - h * e)) / (2 * h) for e in np.eye(len(q))]
    return np.stack(cols, axis=1)


def _procs(tmp_path, ep, q0):
    py = sys.executable
    return [Proc("server", [py, "-m", "clearance.server.service.daemon", "--listen", ep["server"], "--scene-name",
                            SCENE], tmp_path / "server.log"),
            Proc("sim", [py, "-m", "clearance.controller.sim.simulator", "--listen", ep["sim"], "--connect",
                         ep["server"], "--scene-name", SCENE, "--no-truth", "--q0",
                         ",".join(repr(float(x)) for x in q0)], tmp_path / "sim.log"),
            Proc("control", [py, "-m", "clearance.controller.loop", "--listen", ep["control"], "--connect",
                             ep["server"], "--connect", ep["sim"], "--scene-name", SCENE,
                             "--command-timeout-s", str(TIMEOUT_S)], tmp_path / "control.log")]


def test_twists_at_50_hz_move_the_tcp_and_it_comes_to_rest_when_they_stop(tmp_path):
    import zenoh

    from clearance.proto.config import TransportConfig, zenoh_config

    ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "sim", "control")}
    q0 = solve_tcp_ik(M, START, (M.lower + M.upper) / 2)
    procs = _procs(tmp_path, ep, q0)
    states: list = []
    statuses: list = []
    session = None
    try:
        procs[0].start().wait_for_log("listening on", 60)
        for p in procs[1:]:
            p.start()
        session = zenoh.open(zenoh_config(TransportConfig(listen=(), connect=tuple(ep.values())), role="client"))
        key = lambda leaf: control.crane_key(SCENE, "crane", leaf)  # noqa: E731
        subs = [session.declare_subscriber(key(control.STATE), lambda s: states.append(
                    control.JointState.decode(s.payload.to_bytes()))),
                session.declare_subscriber(key(control.STATUS), lambda s: statuses.append(
                    control.Status.decode(s.payload.to_bytes())))]
        pub = session.declare_publisher(key(control.TWIST))
        deadline = time.monotonic() + 30.0
        while not (states and statuses) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert states and statuses, (procs[2].log()[-3000:], procs[1].log()[-2000:])
        time.sleep(0.5)
        p_before = tcp_position(M, np.asarray(states[-1].q))

        stop = threading.Event()

        def operator():  # 50 Hz, each stamped on the shared monotonic clock
            t = time.monotonic()
            while not stop.is_set():
                pub.put(control.Twist(time.monotonic(), tuple(TWIST_M_S), leg="teleop").encode())
                t += 0.02
                time.sleep(max(t - time.monotonic(), 0.0))

        th = threading.Thread(target=operator, daemon=True)
        t_start = time.monotonic()
        th.start()
        time.sleep(PUSH_S)
        stop.set()
        th.join()
        t_last = time.monotonic()  # the last twist's stamp is at most this
        st_release = states[-1]
        time.sleep(1.5)

        moving = [s for s in states if t_start + 1.0 <= s.stamp_s <= t_last]
        p_a, p_b = (tcp_position(M, np.asarray(s.q)) for s in (moving[0], moving[-1]))
        v = (p_b - p_a) / (moving[-1].stamp_s - moving[0].stamp_s)
        leg = [s.state for s in statuses if s.leg == "teleop"]
        assert control.MOVING in leg and not [s for s in statuses if s.state == control.PROTECTIVE_STOP], \
            sorted({(s.state, s.reason) for s in statuses})
        # the commanded direction at about the commanded speed (the hydraulics' deadband and lag: within 25 %)
        assert float(v @ TWIST_M_S) / float(TWIST_M_S @ TWIST_M_S) > 0.75, v
        assert np.linalg.norm(v - TWIST_M_S) < 0.25 * np.linalg.norm(TWIST_M_S), v
        p_end = tcp_position(M, np.asarray(states[-1].q))
        assert (p_end - p_before)[1] > 0.6 * TWIST_M_S[1] * PUSH_S, (p_before, p_end)

        # at rest within the timeout + the ramp from the speed at release (the law's stop time) + the loop's delays
        q_rel, qdot_rel = np.asarray(st_release.q), np.asarray(st_release.qdot)
        g = Gains()
        ramp_s = brake_time_s(qdot_rel, M.a_max, _tcp_jacobian(q_rel), min(g.brake_m_s2, BALL_COS * g.tcp_acc_max_m_s2))
        rest = [s for s in states if s.stamp_s > t_last and np.isfinite(s.rest_since_stamp_s)]
        assert rest, [s.qdot for s in states[-5:]]
        took_s = rest[0].rest_since_stamp_s - t_last
        assert took_s <= TIMEOUT_S + ramp_s + LOOP_ALLOWANCE_S, (took_s, ramp_s)
        assert all(np.isfinite(s.rest_since_stamp_s) for s in states[-20:])  # and it stays at rest
        assert np.all(np.abs(states[-1].qdot) < 1e-3)
        print(f"teleop over zenoh: v {v.round(3)} m/s, at rest {took_s * 1e3:.0f} ms after the last twist "
              f"(timeout {TIMEOUT_S * 1e3:.0f} + ramp {ramp_s * 1e3:.0f} ms)")
        for s in subs:
            s.undeclare()
        pub.undeclare()
    finally:
        for p in procs:
            p.stop()
        if session is not None:
            session.close()
