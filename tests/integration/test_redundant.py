"""Redundant servers: two servers of one scene; kill (or freeze) one mid-run at 100 Hz and every query is still answered.

The client sends each query to every matching server (QueryTarget.ALL, no
consolidation) and takes the first reply; writes go to both and wait for
both. Timing is reported, not asserted (a noisy shared 2-core machine); what
must hold is that no query is lost and every answer is right.
"""
from __future__ import annotations

import signal
import time

import numpy as np
import pytest
from integration.conftest import free_port, wait_for_server
from integration.zutil import pose_z, upload_basic

from clearance.client.client import Client
from clearance.client.errors import ClientError
from clearance.proto.config import TransportConfig

pytestmark = pytest.mark.timeout(120)

DEADLINE_S = 0.010  # the controller's cycle
TIMEOUT_S = 0.5  # a query unanswered by then is lost


def _both(daemon_factory, tmp_path):
    ds = [daemon_factory("--empty", "--store", str(tmp_path / f"store{i}")) for i in range(2)]
    tc = TransportConfig(listen=(), connect=tuple(d.endpoint for d in ds))
    return ds, tc


def _wait_both(c: Client, n: int = 2, timeout_s: float = 10.0) -> None:
    """Until ``n`` servers answer the client's session (declarations propagate asynchronously)."""
    import zenoh

    from clearance.proto import keys

    deadline = time.monotonic() + timeout_s
    while True:
        replies = c.session.get(keys.stats(c.scene), payload=b"\x80", target=zenoh.QueryTarget.ALL,
                                consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)
        if sum(r.ok is not None for r in replies) >= n:
            return
        assert time.monotonic() < deadline, f"fewer than {n} servers answer"
        time.sleep(0.05)


def _run_100hz(c: Client, n: int, at: int, action, expected_m: float) -> tuple[np.ndarray, list]:
    """n queries at 100 Hz, each checked against ``expected_m``; ``action()`` just before query ``at``.

    Returns (round trip per query, s (NaN if failed); failures).
    """
    rtt = np.full(n, np.nan)
    failures = []
    t_next = time.perf_counter()
    for i in range(n):
        if i == at:
            action()
        t0 = time.perf_counter()
        try:
            r = c.distance({"arm": pose_z(0.3)}, timeout_s=TIMEOUT_S)
            rtt[i] = time.perf_counter() - t0
            assert r.pair("arm", "env").distance_m == pytest.approx(expected_m, abs=1e-12)
        except ClientError as exc:
            failures.append((i, repr(exc)))
        t_next += 0.01
        time.sleep(max(0.0, t_next - time.perf_counter()))
    return rtt, failures


def _figures(label: str, rtt: np.ndarray, at: int) -> str:
    ok = rtt[~np.isnan(rtt)]
    around = rtt[max(0, at - 5) : at + 20]
    return (f"{label}: n={rtt.size} answered={ok.size} p50 {np.median(ok) * 1e3:.2f} ms p99 "
            f"{np.percentile(ok, 99) * 1e3:.2f} ms max {ok.max() * 1e3:.2f} ms; deadline (10 ms) misses "
            f"{int((ok > DEADLINE_S).sum())}; queries around the fault (ms): {np.round(around * 1e3, 2).tolist()}")


def test_kill_one_of_two_servers_at_100hz(daemon_factory, tmp_path):
    ds, tc = _both(daemon_factory, tmp_path)
    with Client.open(tc, scene=ds[0].scene) as c:
        _wait_both(c)
        upload_basic(c)  # a write reaches both servers...
        for d in ds:
            with Client.open(d.transport(), scene=d.scene, target="best_matching") as one:
                assert {x.name for x in one.objects().clouds} == {"env", "arm"}  # ...and each has it
        expected = c.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m
        for _ in range(20):
            c.distance({"arm": pose_z(0.3)})

        rtt, failures = _run_100hz(c, 300, 100, lambda: ds[0].proc.send_signal(signal.SIGKILL), expected)
        print("\n" + _figures("SIGKILL one of two", rtt, 100))
        assert failures == [], failures
        assert not ds[0].alive and ds[1].alive

        # restart it from its store: it answers the same, and the pair serves on
        d0 = daemon_factory("--empty", "--store", str(tmp_path / "store0"), port=ds[0].port)
        with Client.open(d0.transport(), scene=d0.scene, target="best_matching") as one:
            wait_for_server(one)
            assert one.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m == expected
        _wait_both(c)  # the first client's session has reconnected to it
        rtt, failures = _run_100hz(c, 200, 100, lambda: ds[1].proc.send_signal(signal.SIGKILL), expected)
        print(_figures("then SIGKILL the other (the restarted one serves)", rtt, 100))
        assert failures == [], failures


def test_freeze_one_of_two_servers_at_100hz(daemon_factory, tmp_path):
    """SIGSTOP: the frozen server's link stays up until the Zenoh lease (10 s), so
    a single-target client would time out; with ALL the other one answers."""
    ds, tc = _both(daemon_factory, tmp_path)
    with Client.open(tc, scene=ds[0].scene) as c:
        _wait_both(c)
        upload_basic(c)
        expected = c.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m
        try:
            rtt, failures = _run_100hz(c, 300, 50, lambda: ds[0].proc.send_signal(signal.SIGSTOP), expected)
        finally:
            ds[0].proc.send_signal(signal.SIGCONT)
        print("\n" + _figures("SIGSTOP one of two (2.5 s frozen)", rtt, 50))
        assert failures == [], failures
        # thawed, it serves again: both answer a write
        _wait_both(c)
        c.put_cloud("extra", [[5.0, 5.0, 5.0]])
        for d in ds:
            with Client.open(d.transport(), scene=d.scene, target="best_matching") as one:
                assert "extra" in {x.name for x in one.objects().clouds}


def test_a_read_takes_a_success_even_when_another_server_answered_an_error_first(daemon_factory):
    """A server that sheds a query (``busy``: its client's ring was full) answers at once with an
    error; the read must not be lost to that while another server answers it: it returns the first
    success, and raises an error only when no server answered with one."""
    import zenoh

    from clearance.client.errors import ServerError
    from clearance.proto import codec, keys
    from clearance.proto.config import zenoh_config
    from clearance.proto.messages import ErrorReply

    d = daemon_factory("--empty")
    ep = f"tcp/127.0.0.1:{free_port()}"
    refuser = zenoh.open(zenoh_config(TransportConfig(listen=(ep,), connect=()), role="server"))
    busy = ErrorReply("busy", "a refusing server (this test)").encode()
    qbl = refuser.declare_queryable(keys.distance(d.scene), lambda q: q.reply_err(busy, encoding=codec.MSGPACK))
    try:
        with Client.open(TransportConfig(listen=(), connect=(d.endpoint, ep)), scene=d.scene) as c:
            wait_for_server(c)
            upload_basic(c)
            expected = c.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m
            _wait_both(c, 1)
            for _ in range(10):  # the refuser answers first: the server computes by brute force (its slow lane)
                r = c.distance({"arm": pose_z(0.3)}, method="brute", timeout_s=5.0)
                assert r.pair("arm", "env").distance_m == pytest.approx(expected, abs=1e-12)
            d.stop()
            deadline = time.monotonic() + 5
            while True:  # the server is gone: the refusal is all there is, and it is raised
                try:
                    c.distance({"arm": pose_z(0.3)}, timeout_s=1.0)
                except ServerError as exc:
                    assert exc.code == "busy" and "refusing server" in exc.message
                    break
                assert time.monotonic() < deadline, "the refusal was never raised"
                time.sleep(0.05)
    finally:
        qbl.undeclare()
        refuser.close()
