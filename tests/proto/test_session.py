"""Opening a Zenoh session (proto/session.py): endpoint checks, Zenoh's failures in words, the fast refusal.

Real Zenoh sessions on loopback; the failures are Zenoh's own (a port out of range, a port taken by a
socket of this test, nothing listening)."""
from __future__ import annotations

import socket
import time

import pytest

from clearance.proto.config import TransportConfig
from clearance.proto.errors import TransportError
from clearance.proto.session import accepts_tcp, clean_message, endpoint_problem, open_session


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_zenoh_source_locations_are_cut_from_its_messages():
    raw = ("Can not create a new TCP listener bound to tcp/127.0.0.1:39683: [127.0.0.1:39683: Address already in use "
           "(os error 98) at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-link-commons/src/tcp.rs:61.] "
           "at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-links/zenoh-link-tcp/src/unicast.rs:338.")
    assert clean_message(raw) == ("Can not create a new TCP listener bound to tcp/127.0.0.1:39683: 127.0.0.1:39683: "
                                  "Address already in use (os error 98)")


@pytest.mark.parametrize("endpoint, problem", [
    ("tcp/127.0.0.1:7447", None),
    ("tcp/[::1]:7447", None),
    ("tcp/localhost:0", None),
    ("tls/host.example:7447?x=1", None),
    ("unixsock-stream//tmp/z.sock", None),
    ("tcp/127.0.0.1:99999", "port 99999 is not a number from 0 to 65535"),
    ("tcp/127.0.0.1:http", "port http is not a number"),
    ("tcp/127.0.0.1", "expected <host>:<port> after tcp/"),
    ("127.0.0.1:7447", "expected <protocol>/<address>"),
    ("tcp/", "expected <protocol>/<address>"),
])
def test_endpoint_forms(endpoint, problem):
    got = endpoint_problem(endpoint)
    assert (got is None) if problem is None else (problem in got), got


def test_a_bad_endpoint_is_refused_before_zenoh_names_the_flag():
    with pytest.raises(TransportError, match=r"^--listen tcp/127.0.0.1:70000: port 70000 is not a number"):
        open_session(TransportConfig(listen=("tcp/127.0.0.1:70000",), connect=()), role="server")
    with pytest.raises(TransportError, match=r"^--connect tcp:7447: expected <protocol>/<address>"):
        open_session(TransportConfig(listen=(), connect=("tcp:7447",)), role="client")


def test_a_taken_port_is_said_in_words():
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        ep = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        with pytest.raises(TransportError) as err:
            open_session(TransportConfig(listen=(ep,), connect=()), role="server")
    assert str(err.value) == f"--listen {ep}: the address is already in use (another process listens on that port)"


def test_the_default_endpoint_and_the_config_file_are_named_as_such(tmp_path):
    cfg = tmp_path / "peer.json5"
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        ep = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        cfg.write_text('{"mode": "peer", "listen": {"endpoints": ["%s"]}}' % ep)
        with pytest.raises(TransportError) as err:
            open_session(TransportConfig(config_file=str(cfg)), role="server")
    assert str(err.value).startswith(f"--config {cfg} (listen/endpoints) {ep}: the address is already in use")
    cfg.write_text("{mode: peer")
    with pytest.raises(TransportError, match=rf"^--config {cfg}: "):
        open_session(TransportConfig(config_file=str(cfg)), role="server")


def test_nothing_to_connect_to_fails_after_the_timeout_and_says_it_is_unreachable():
    ep = f"tcp/127.0.0.1:{_free_port()}"
    tc = TransportConfig(mode="client", listen=(), connect=(ep,))
    assert accepts_tcp(ep) is False
    with pytest.raises(TransportError) as err:
        open_session(tc, role="client")
    assert str(err.value) == (f"authentication failed or server unreachable: {ep} (--connect: nothing accepts TCP "
                              f"connections at {ep})")


def test_a_peer_that_accepts_tcp_but_refuses_the_session_fails_at_once(tmp_path):
    """A listening socket that is not a Zenoh node: the shipped client configs' 5 s connect timeout
    is not waited out (one attempt, then a TCP probe says the endpoint is up)."""
    with socket.socket() as fake:
        fake.bind(("127.0.0.1", 0))
        fake.listen(16)
        ep = f"tcp/127.0.0.1:{fake.getsockname()[1]}"
        cfg = tmp_path / "client.json5"
        cfg.write_text('{"mode": "client", "connect": {"endpoints": ["%s"], "exit_on_failure": true, "timeout_ms": 5000},'
                       ' "transport": {"unicast": {"open_timeout": 200}}}' % ep)
        t0 = time.perf_counter()
        with pytest.raises(TransportError) as err:
            open_session(TransportConfig(config_file=str(cfg)), role="client")
        elapsed = time.perf_counter() - t0
    assert elapsed < 2.0, elapsed
    assert f"authentication failed or server unreachable: {ep}" in str(err.value)
    assert "accepts TCP connections but refused the Zenoh session" in str(err.value)
