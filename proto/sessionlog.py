"""Who connects: sessions a node accepted and logins it refused, in this process's log.

Accepted sessions come from Zenoh's API (link events: the remote address and
its Zenoh id), one INFO line per session opened and closed.

Refused logins have no API: Zenoh (1.10) reports a failed user/password check
only as a DEBUG line of its own Rust log (``zenoh_transport::unicast::
establishment::accept: UsrPwd extension - Recv OpenSyn. Invalid password.``),
which it writes to the process's stdout, preceded by the accepted TCP / TLS
connection it came on (``Accepted TCP connection on <local>: <remote>``). So a
node that authenticates its peers (``transport/auth/usrpwd`` with a
dictionary, or mutual TLS) turns on exactly those two Zenoh log targets,
routes its stdout file descriptor through a pipe, and a reader thread turns
each refusal into a WARNING naming the remote address and the reason
(``refused a session from 127.0.0.1:50310: user/password authentication
failed (invalid password)``). Zenoh's own warnings and errors go to the log
as WARNING lines too; Python's own stdout still reaches the real stdout. This
depends on the text of Zenoh's log lines: ``tests/integration/test_acl.py``
holds it, so a Zenoh upgrade that changes them fails there, not silently.
"""
from __future__ import annotations

import io
import json
import logging
import os
import re
import sys
import threading
import time
from typing import Any

from clearance.proto.session import clean_message

#: The Zenoh log targets turned on (RUST_LOG syntax), besides its warnings and errors.
ZENOH_LOG_FILTER = ("warn,zenoh_transport::unicast::establishment::accept=debug,"
                    "zenoh_link_tcp::unicast=debug,zenoh_link_tls::unicast=debug")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LINE = re.compile(r"^\S+\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?P<thread>\S+\s+)?ThreadId\(\d+\)\s+"
                   r"(?P<target>[\w:]+):\s*(?P<msg>.*)$")
_ACCEPTED = re.compile(r"Accepted (?P<kind>\w+) connection on (?P<local>\S+): (?P<remote>\S+)")

_installed: "RefusalLog | None" = None


def authenticates(cfg: Any) -> bool:
    """True when a zenoh.Config makes this node check its peers' credentials (usrpwd dictionary or mTLS)."""
    def get(path: str) -> Any:
        try:
            return json.loads(cfg.get_json(path))
        except Exception:
            return None

    return bool(get("transport/auth/usrpwd/dictionary_file")) or bool(get("transport/link/tls/enable_mtls"))


class RefusalLog:
    """The stdout pipe and its reader thread (module docstring); one per process."""

    def __init__(self, log: logging.Logger) -> None:
        import zenoh

        self.log = log
        self.refused = 0
        self.quiet_s = 10.0
        self._quiet: dict[tuple[str, str], tuple[float, int]] = {}
        self._last_remote: dict[str, str] = {}  # Zenoh thread name -> the remote of its last accepted connection
        r, w = os.pipe()
        real = os.dup(1)
        sys.stdout.flush()
        os.dup2(w, 1)  # Zenoh's Rust log writes to fd 1
        os.close(w)
        sys.stdout = io.TextIOWrapper(os.fdopen(real, "wb", buffering=0), write_through=True)  # Python's own prints
        self._real_fd = real
        self._thread = threading.Thread(target=self._read, args=(r,), name="clearance-zenoh-log", daemon=True)
        self._thread.start()
        zenoh.init_log_from_env_or(ZENOH_LOG_FILTER)

    def _read(self, fd: int) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(fd, 65536)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for raw in lines:
                try:
                    self.line(_ANSI.sub("", raw.decode("utf-8", "replace")).strip())
                except Exception:  # never let a strange line stop the reader (Zenoh would block on a full pipe)
                    pass

    def line(self, text: str) -> None:
        """One line of Zenoh's log."""
        if not text:
            return
        m = _LINE.match(text)
        if m is None:
            os.write(self._real_fd, (text + "\n").encode())  # not Zenoh's: stdout as it was
            return
        level, thread, target, msg = m.group("level"), (m.group("thread") or "").strip(), m.group("target"), m.group("msg")
        a = _ACCEPTED.search(msg)
        if a is not None:
            self._last_remote[thread] = a.group("remote")
            return
        if target.startswith("zenoh_transport::unicast::establishment::accept") and level == "DEBUG":
            if "new transport link accepted" in msg.lower():
                self._last_remote.pop(thread, None)  # a session opened (watch_sessions logs it)
                return
            remote = self._last_remote.pop(thread, "an unknown address")
            if "early eof" in msg.lower():  # connected and closed before saying anything (a probe, a port scan)
                self.log.info("a connection from %s closed before the Zenoh handshake", remote)
                return
            self.refused += 1
            self._refusal(remote, refusal_reason(msg))
            return
        if level in ("WARN", "ERROR"):
            self.log.warning("zenoh %s: %s", target, clean_message(msg))


    def _refusal(self, remote: str, reason: str) -> None:
        """A WARNING per refusal, at most one per remote host and reason every ``quiet_s`` (a peer that
        retries once a second must not fill the log); the lines left out are counted in the next one."""
        host = remote.rpartition(":")[0] or remote
        key = (host, reason)
        now = time.monotonic()
        last, skipped = self._quiet.get(key, (-1e9, 0))
        if now - last < self.quiet_s:
            self._quiet[key] = (last, skipped + 1)
            return
        if len(self._quiet) > 1024:
            self._quiet.clear()
        self._quiet[key] = (now, 0)
        more = f" ({skipped} more from {host} in the last {now - last:.0f} s)" if skipped else ""
        self.log.warning("refused a session from %s: %s%s", remote, reason, more)


def refusal_reason(msg: str) -> str:
    """Zenoh's reason for refusing a session, in words."""
    low = msg.lower()
    if "usrpwd" in low or "invalid password" in low or "invalid user" in low:
        which = "invalid password" if "invalid password" in low else "unknown user" if "invalid user" in low else \
            clean_message(msg)
        return f"user/password authentication failed ({which})"
    return clean_message(msg)


def watch_refusals(cfg: Any, log: logging.Logger) -> RefusalLog | None:
    """Log refused logins when ``cfg`` (a zenoh.Config) authenticates peers; None when it does not."""
    global _installed
    if not authenticates(cfg):
        return None
    if _installed is None:
        _installed = RefusalLog(log)
    return _installed


def watch_sessions(session: Any, log: logging.Logger) -> Any:
    """One INFO line per session link opened / closed (remote address, Zenoh id). Returns the listener."""

    def on_link(ev: Any) -> None:
        try:
            link = ev.link
            opened = str(ev.kind).endswith("PUT")
            log.info("session %s: %s (zid %s)", "opened" if opened else "closed", link.dst, link.zid)
        except Exception:
            pass

    return session.info.declare_link_events_listener(on_link)
