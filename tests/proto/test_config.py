"""The shared transport flags and the Zenoh config they make."""
from __future__ import annotations

import argparse
import json

from clearance.proto.config import DEFAULT_ENDPOINT, TransportConfig, add_transport_arguments


def _parse(argv, monkeypatch=None):
    p = argparse.ArgumentParser()
    add_transport_arguments(p)
    return TransportConfig.from_args(p.parse_args(argv))


def test_role_defaults():
    tc = _parse([])
    s = dict(tc.zenoh_settings(role="server"))
    assert s["listen/endpoints"] == [DEFAULT_ENDPOINT] and s["connect/endpoints"] == []
    assert s["scouting/multicast/enabled"] is False and s["mode"] == "peer"
    c = dict(tc.zenoh_settings(role="client"))
    assert c["listen/endpoints"] == [] and c["connect/endpoints"] == [DEFAULT_ENDPOINT]
    assert c["transport/shared_memory/transport_optimization/messages"] == ["put"]
    j = json.loads(tc.json5(role="server"))
    assert j["scouting"]["multicast"]["enabled"] is False


def test_flags_and_env(monkeypatch):
    tc = _parse(["--listen", "tcp/127.0.0.1:9000", "-l", "tcp/127.0.0.1:9001", "--mode", "client"])
    s = dict(tc.zenoh_settings(role="server"))
    assert s["listen/endpoints"] == ["tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001"] and s["mode"] == "client"
    monkeypatch.setenv("CLEARANCE_CONNECT", "tcp/10.0.0.2:7447,tcp/10.0.0.3:7447")
    c = dict(_parse([]).zenoh_settings(role="client"))
    assert c["connect/endpoints"] == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    # with a config file only explicit flags override it (plus scouting off)
    f = dict(_parse(["--config", "x.json5"]).zenoh_settings(role="client"))
    assert "connect/endpoints" in f  # from the environment variable
    assert "mode" not in f and "listen/endpoints" not in f and f["scouting/multicast/enabled"] is False
    assert "scouting/multicast/enabled" not in dict(_parse(["--scouting"]).zenoh_settings(role="client"))
