"""Faults while the crane moves: SIGKILL / SIGSTOP the collision server under a running simulator
and controller (the demo's processes). The controller must command zero velocity (stop flag)
within two periods; after the restart every cloud is restored from the store (checksums equal)
and the controller resumes."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from integration.conftest import free_port, wait_for_server

from clearance.client.client import Client
from clearance.proto import control

pytestmark = pytest.mark.timeout(150)

PERIOD_S = 0.01
SCENE = "paper"
#: The stop's delay in time is asserted only with CLEARANCE_STRICT_DEADLINES=1 (as in test_demo): on
#: this shared, non-preemptive machine a process can be held off the CPU 10-30 ms. In cycles it is
#: always asserted: at most one more moving command after the fault (the stop by the 2nd period).
STRICT = bool(os.environ.get("CLEARANCE_STRICT_DEADLINES"))


class Proc:
    def __init__(self, log_path: Path, *argv: str) -> None:
        self.log_path = log_path
        self._log = open(log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", *argv], stdout=self._log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


class Commands:
    """Every JointCommand the controller publishes: (stamp_s on its monotonic clock, stop, qdot)."""

    def __init__(self, session) -> None:
        self.rows: list[tuple[float, bool, tuple]] = []
        self.states: list[tuple[float, tuple]] = []  # the simulator's (stamp_s, qdot)
        self.events: list = []  # the simulator's ground-truth events
        self.state = ""
        self.reasons: list[tuple[float, str, str]] = []  # the controller's status: (stamp_s, state, reason)
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(control.crane_key(SCENE, "crane", control.COMMAND), self._on_cmd),
            session.declare_subscriber(control.crane_key(SCENE, "crane", control.STATE), self._on_state),
            session.declare_subscriber(control.crane_key(SCENE, "crane", control.EVENTS), self._on_event),
            session.declare_subscriber(control.crane_key(SCENE, "crane", control.STATUS), self._on_status),
        ]

    def _on_state(self, sample) -> None:
        js = control.JointState.decode(sample.payload.to_bytes())
        with self._lock:
            self.states.append((js.stamp_s, js.qdot))

    def _on_event(self, sample) -> None:
        ev = control.Event.decode(sample.payload.to_bytes())
        with self._lock:
            self.events.append(ev)

    def states_since(self, t: float) -> list:
        with self._lock:
            return [r for r in self.states if r[0] > t]

    def _on_cmd(self, sample) -> None:
        c = control.JointCommand.decode(sample.payload.to_bytes())
        with self._lock:
            self.rows.append((c.stamp_s, c.stop, c.qdot))

    def _on_status(self, sample) -> None:
        st = control.Status.decode(sample.payload.to_bytes())
        self.state = st.state
        with self._lock:
            self.reasons.append((st.stamp_s, st.state, st.reason))

    def first_stop_reason(self, t: float) -> str:
        with self._lock:
            return next((r for s, state, r in self.reasons if s > t and state == control.PROTECTIVE_STOP), "")

    def since(self, t: float) -> list:
        with self._lock:
            return [r for r in self.rows if r[0] > t]

    def wait_moving(self, timeout_s: float = 20.0) -> None:
        """Until the controller sends moving commands and the simulator's states reach this session too
        (its link to the simulator may come up a retry later than the one to the controller)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            recent = self.since(time.monotonic() - 0.1)
            states = self.states_since(time.monotonic() - 0.1)
            if len(recent) >= 5 and all(not s for _, s, _ in recent) and any(any(q) for _, _, q in recent) and states:
                return
            time.sleep(0.02)
        raise AssertionError(f"the controller is not moving (state {self.state!r}, {len(self.rows)} commands, "
                             f"{len(self.states)} joint states seen)")


def _stop_latency(cmds: Commands, t_fault: float) -> tuple[float, int]:
    """(time from the fault to the first stop command, moving commands published after the fault)."""
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        after = cmds.since(t_fault)
        first = next((r for r in after if r[1]), None)
        if first is not None:
            moving = [r for r in after if r[0] < first[0] and not r[1]]
            assert all(q == 0.0 for q in first[2]), first
            return first[0] - t_fault, len(moving)
        time.sleep(0.01)
    raise AssertionError("no stop command after the fault")


def _checksums(c: Client) -> dict:
    return {x.name: (x.n_points, x.sha256) for x in c.objects().clouds}


def test_controller_stops_and_resumes_across_server_faults(daemon_factory, tmp_path):
    import zenoh

    from clearance.controller.experiment.demo import DemoConfig, scenario_of
    from clearance.proto.config import TransportConfig, zenoh_config
    from clearance.server.scan.scanner import simulated_environment_cloud
    from clearance.server.scene import load_scene

    store = tmp_path / "store"
    d = daemon_factory("--store", str(store), scene=SCENE)
    sc = scenario_of(DemoConfig())
    with Client.open(d.transport(), scene=SCENE) as c:
        wait_for_server(c)
        c.put_cloud("environment", simulated_environment_cloud(load_scene(None), seed=0),
                    speed_bound_m_s=0.0)  # as the demo does
        before = _checksums(c)
    ep_sim, ep_ctl = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    procs = [
        Proc(tmp_path / "sim.log", "clearance.controller.sim.simulator", "--listen", ep_sim, "--connect", d.endpoint,
             "--scene-name", SCENE, "--q0", ",".join(repr(x) for x in sc.q_start)),
        Proc(tmp_path / "control.log", "clearance.controller.loop", "--listen", ep_ctl, "--connect", d.endpoint,
             "--connect", ep_sim, "--scene-name", SCENE, "--goal", ",".join(repr(x) for x in sc.goal)),
    ]
    session = zenoh.open(zenoh_config(TransportConfig(listen=(), connect=(ep_sim, ep_ctl)), role="client"))
    figures = []
    try:
        cmds = Commands(session)
        cmds.wait_moving()
        for sig in (signal.SIGKILL, signal.SIGSTOP):
            t_fault = time.monotonic()
            d.proc.send_signal(sig)
            latency, moving_after = _stop_latency(cmds, t_fault)
            time.sleep(0.5)
            held = cmds.since(t_fault + latency)
            assert held and all(s and not any(q) for _, s, q in held), "moved while the server was down"
            # the simulator's own view: the joints at rest while the server is down
            # (0.3 s after the fault: the hydraulics' lag has long run out by then)
            resting = cmds.states_since(t_fault + 0.3)
            assert resting and all(not any(qd) for _, qd in resting), \
                f"{sig!r}: joints still moving: {len(resting)} states since the fault + 0.3 s, moving: " \
                f"{[(round(t - t_fault, 3), qd) for t, qd in resting if any(qd)][:5]}; last state at " \
                f"{(cmds.states[-1][0] - t_fault) if cmds.states else None} s after the fault"
            why = cmds.first_stop_reason(t_fault)
            if sig == signal.SIGKILL:
                d.proc.wait(5)
                t_restart = time.monotonic()
                d = daemon_factory("--store", str(store), scene=SCENE, port=d.port)
                t_up = time.monotonic()  # it logged "listening on" (polled every 50 ms)
                with Client.open(d.transport(), scene=SCENE) as c:
                    wait_for_server(c)
                    assert _checksums(c) == before  # every cloud restored, byte for byte
                assert "restored 1 clouds" in d.log()
            else:
                t_restart = t_up = time.monotonic()
                d.proc.send_signal(signal.SIGCONT)
            cmds.wait_moving()
            resumed = next(r[0] for r in cmds.since(t_restart) if not r[1]) - t_restart
            figures.append((signal.Signals(sig).name, latency, moving_after, resumed, t_up - t_restart, why))
            assert moving_after <= 1, f"{sig!r}: {moving_after} moving commands after the fault"
            assert latency <= (2 * PERIOD_S if STRICT else 0.2), f"{sig!r}: first stop {latency * 1e3:.1f} ms after the fault"
        contacts = [e for e in cmds.events if e.kind == "contact_start"]
        assert not contacts, f"contact during the faults: {contacts}"
    finally:
        session.close()
        for p in procs:
            p.stop()
    print("\n" + "\n".join(f"{name}: stop command {lat * 1e3:.1f} ms after the fault ({n} moving commands in "
                           f"between; {why.split(' on ')[0][:60]}), moving again {res:.2f} s after the restart / SIGCONT"
                           + (f" (the server listening after {up:.2f} s, moving {res - up:.2f} s after that)"
                              if name == "SIGKILL" else "")
                           for name, lat, n, res, up, why in figures))
