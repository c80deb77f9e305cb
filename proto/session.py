"""Opening a Zenoh session: the one place every process does it, with errors in words.

``open_session(tc, role=...)`` checks the endpoints the flags (or the config
file) give, opens the session, and turns Zenoh's failures into one
``TransportError`` that names the flag and the endpoint and says what is wrong
(``--listen tcp/127.0.0.1:99999: port 99999 is not a number from 0 to 65535``),
never a source path of Zenoh's build.

A session that must connect (``connect/exit_on_failure``; the shipped client
configs) and whose peer refuses it -- a wrong user or password, a certificate
it does not accept -- fails in milliseconds, not after the connect timeout:
Zenoh is asked for a single attempt first; when that fails although every
endpoint accepts TCP connections, the session was refused and retrying cannot
help. Otherwise (nothing listens yet: a server still starting) the configured
timeout applies. Either way the error says ``authentication failed or server
unreachable: <endpoint>`` and which of the two it found.
"""
from __future__ import annotations

import errno
import json
import os
import re
import socket
from typing import Any

from clearance.proto.config import DEFAULT_ENDPOINT, TransportConfig, zenoh_config
from clearance.proto.errors import TransportError

#: Source locations Zenoh appends to its messages (``at /root/.cargo/.../lib.rs:62.``).
_SOURCE_AT = re.compile(r"\s*\bat\s+\S+?\.rs:\d+\.?")
#: Protocols whose address is <host>:<port>.
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")
#: Zenoh's defaults of connect/exit_on_failure and connect/timeout_ms, per mode.
_EXIT_ON_FAILURE = {"router": False, "peer": False, "client": True}
_TIMEOUT_MS = {"router": -1, "peer": -1, "client": 0}
_ERRNO_WORDS = {
    errno.EADDRINUSE: "the address is already in use (another process listens on that port)",
    errno.EADDRNOTAVAIL: "that address is not one of this machine's (cannot assign requested address)",
    errno.EACCES: "permission denied (a port below 1024 needs privileges)",
    errno.ECONNREFUSED: "connection refused: nothing listens there",
    errno.ENETUNREACH: "network unreachable",
    errno.EHOSTUNREACH: "no route to the host",
}
AUTH_OR_UNREACHABLE = "authentication failed or server unreachable"


def clean_message(text: str) -> str:
    """Zenoh's error text without its source locations, brackets and doubled spaces."""
    t = _SOURCE_AT.sub("", str(text))
    t = t.replace("[", " ").replace("]", " ")
    return re.sub(r"\s+", " ", t).strip(" .!")


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with an endpoint's form, in words; None when it looks right."""
    proto, sep, rest = str(endpoint).partition("/")
    if not sep or not proto or not rest:
        return "expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447"
    if proto not in _HOST_PORT:
        return None  # unixsock-stream, serial, vsock, ...: Zenoh judges those
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, colon, port = addr.rpartition(":")
    if not colon or not host or not port:
        return f"expected <host>:<port> after {proto}/, got {addr!r}"
    if not port.isdigit() or int(port) > 65535:
        return f"port {port} is not a number from 0 to 65535"
    return None


def _config_endpoints(cfg: Any, path: str) -> list[str]:
    try:
        v = json.loads(cfg.get_json(path))
    except Exception:
        return []
    if isinstance(v, dict):  # mode-dependent lists
        return [e for lst in v.values() if isinstance(lst, list) for e in lst]
    return [e for e in v if isinstance(e, str)] if isinstance(v, list) else []


def endpoint_sources(tc: TransportConfig, cfg: Any, *, role: str) -> dict[str, list[tuple[str, str]]]:
    """{"listen": [(flag, endpoint)], "connect": [...]}: every endpoint and where it came from."""
    out: dict[str, list[tuple[str, str]]] = {}
    for kind in ("listen", "connect"):
        given = getattr(tc, kind)
        if given is not None:
            out[kind] = [(f"--{kind}", e) for e in given]
        elif tc.config_file:
            out[kind] = [(f"--config {tc.config_file} ({kind}/endpoints)", e) for e in _config_endpoints(cfg, f"{kind}/endpoints")]
        else:
            default = (DEFAULT_ENDPOINT,) if (kind == "listen") == (role == "server") else ()
            out[kind] = [(f"the default --{kind}", e) for e in default]
    return out


def _mode_of(cfg: Any) -> str:
    try:
        m = json.loads(cfg.get_json("mode"))
    except Exception:
        m = None
    return m if m in _EXIT_ON_FAILURE else "peer"


def _connect_setting(cfg: Any, name: str, mode: str, defaults: dict) -> Any:
    try:
        v = json.loads(cfg.get_json(f"connect/{name}"))
    except Exception:
        v = None
    if isinstance(v, dict):
        v = v.get(mode)
    return defaults[mode] if v is None else v


def _host_port(endpoint: str) -> tuple[str, int] | None:
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls", "ws"):
        return None
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, _, port = addr.rpartition(":")
    if not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def accepts_tcp(endpoint: str, timeout_s: float = 0.5) -> bool | None:
    """Whether something accepts a TCP connection at the endpoint (None: not a TCP-based endpoint)."""
    hp = _host_port(endpoint)
    if hp is None:
        return None
    try:
        with socket.create_connection(hp, timeout=timeout_s):
            return True
    except OSError:
        return False


def _words(text: str) -> str:
    """The failure in words, from Zenoh's (cleaned) message."""
    m = re.search(r"os error (\d+)", text)
    if m:
        n = int(m.group(1))
        return _ERRNO_WORDS.get(n, os.strerror(n).lower())
    low = text.lower()
    if "invalid port value" in low:
        return "the port is not a number from 0 to 65535"
    if "failed to lookup address" in low or "name or service not known" in low:
        return "the host name does not resolve"
    if "invalid socket address" in low:
        return "expected <host>:<port>"
    m = re.search(r"unicast not supported for (\S+) protocol", low)
    if m:
        return f"unknown protocol {m.group(1)!r} (expected tcp, udp, tls, quic, ws, unixsock-stream, ...)"
    return text


def _refused_text(endpoints: list[str]) -> str:
    """Which of the two 'authentication failed or server unreachable' is: a TCP probe of each endpoint."""
    up = [e for e in endpoints if accepts_tcp(e)]
    down = [e for e in endpoints if e not in up]
    parts = []
    if up:
        parts.append(f"{', '.join(up)} accept{'s' if len(up) == 1 else ''} TCP connections but refused the Zenoh "
                     "session: a wrong user or password, a certificate it does not accept, or not a Zenoh node")
    if down:
        parts.append(f"nothing accepts TCP connections at {', '.join(down)}")
    return "; ".join(parts)


def explain(exc: BaseException, sources: dict[str, list[tuple[str, str]]]) -> str:
    """One line for a failed zenoh.open: the flag, the endpoint, what is wrong."""
    text = clean_message(str(exc))
    every = sources.get("listen", []) + sources.get("connect", [])
    connecting = "unable to connect to any of" in text.lower() or "new tcp link" in text.lower() or \
        "connection refused" in text.lower()
    if connecting:
        named = [(f, e) for f, e in sources.get("connect", []) if e in text] or sources.get("connect", [])
        eps = [e for _, e in named]
        flags = sorted({f for f, _ in named})
        return f"{AUTH_OR_UNREACHABLE}: {', '.join(eps)} ({'; '.join(flags)}: {_refused_text(eps)})"
    named = [(f, e) for f, e in every if e in text]
    if not named and len(every) == 1:
        named = every
    what = _words(text)
    if not named:
        return what
    return "; ".join(f"{f} {e}" for f, e in named) + f": {what}"


def build_config(tc: TransportConfig, *, role: str) -> Any:
    """The zenoh.Config of the flags, its errors (a bad --config file, a malformed endpoint) in words."""
    if tc.config_file and not os.path.isfile(tc.config_file):
        raise TransportError(f"--config {tc.config_file}: no such file")
    for kind in ("listen", "connect"):
        for e in getattr(tc, kind) or ():
            problem = endpoint_problem(e)
            if problem:
                raise TransportError(f"--{kind} {e}: {problem}")
    try:
        cfg = zenoh_config(tc, role=role)
    except Exception as exc:
        where = f"--config {tc.config_file}" if tc.config_file else "the Zenoh config of the flags"
        raise TransportError(f"{where}: {clean_message(str(exc))}") from None
    for kind, pairs in endpoint_sources(tc, cfg, role=role).items():
        for flag, e in pairs:
            problem = endpoint_problem(e)
            if problem:
                raise TransportError(f"{flag} {e}: {problem}")
    return cfg


def open_session(tc: TransportConfig, *, role: str = "client") -> Any:
    """An open zenoh.Session for the flags; TransportError (one line, in words) when it cannot be.

    role : "server" (listens on the default endpoint unless told otherwise) or
        "client" (connects to it); see proto.config.zenoh_config.
    """
    import zenoh

    cfg = build_config(tc, role=role)
    sources = endpoint_sources(tc, cfg, role=role)
    connect = [e for _, e in sources.get("connect", [])]
    mode = _mode_of(cfg)
    must_connect = bool(_connect_setting(cfg, "exit_on_failure", mode, _EXIT_ON_FAILURE))
    timeout_ms = _connect_setting(cfg, "timeout_ms", mode, _TIMEOUT_MS)
    if connect and must_connect and timeout_ms != 0:
        # One attempt first: a refused session (a wrong password) fails at once instead of
        # being retried until the timeout; a peer that is not up yet gets the full timeout.
        first = zenoh_config(tc, role=role)
        first.insert_json5("connect/timeout_ms", "0")
        try:
            return zenoh.open(first)
        except Exception as exc:
            if not all(accepts_tcp(e) for e in connect):
                pass  # something is not up (yet): retry for the configured timeout below
            else:
                raise TransportError(explain(exc, sources)) from None
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        raise TransportError(explain(exc, sources)) from None


def connect_endpoints(tc: TransportConfig, *, role: str = "client") -> list[str]:
    """The endpoints a session of these flags connects to (flags, config file or default)."""
    try:
        cfg = zenoh_config(tc, role=role)
    except Exception:
        return list(tc.connect or ())
    return [e for _, e in endpoint_sources(tc, cfg, role=role)["connect"]]


def connected_to_no_one(session: Any) -> bool:
    """True when the session has no Zenoh node to talk to (no peer, no router)."""
    try:
        info = session.info
        return not info.peers_zid() and not info.routers_zid()
    except Exception:
        return False
