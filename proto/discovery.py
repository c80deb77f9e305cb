"""Which scene a client talks to when it is given no ``--scene-name``: the one whose server answers.

Every server holds a liveliness token ``clearance/<scene>/v1/alive`` while it serves. A client given
no scene asks Zenoh for the tokens of ``clearance/*/v1/alive``: exactly one scene -> that one; none
-> NoServer saying so (and, when the session reached no Zenoh node at all, that it did not); two or
more -> SeveralScenes naming them, so that the user picks one with ``--scene-name``.
"""
from __future__ import annotations

import time
from typing import Any

from clearance.proto import keys
from clearance.proto.config import TransportConfig
from clearance.proto.errors import NoServer, RequestError
from clearance.proto.session import AUTH_OR_UNREACHABLE, connect_endpoints, connected_to_no_one, open_session

#: The liveliness tokens of every scene's server of this protocol version.
ALIVE_ANY = f"{keys.ROOT}/*/v{keys.PROTOCOL_VERSION}/{keys.ALIVE}"
#: How long a session just opened is given for the tokens to arrive before "none" is believed, seconds
#: (Zenoh sends the peer's declarations right after the link is up, not before open returns).
SETTLE_S = 0.3


class SeveralScenes(RequestError):
    """More than one scene's server answers: the client must be told which (``--scene-name``)."""

    code = "several_scenes"


def scene_of_key(key: str) -> str:
    """``<scene>`` of ``clearance/<scene>/v1/alive``."""
    return str(key).split("/")[1]


def scenes_alive(session: Any, *, timeout_s: float = 1.0, settle_s: float = SETTLE_S) -> list[str]:
    """The scenes whose server holds its liveliness token, sorted; asked again for up to ``settle_s``
    while none is seen on a session connected to some node."""
    deadline = time.monotonic() + settle_s
    while True:
        replies = session.liveliness().get(ALIVE_ANY, timeout=timeout_s)
        names = sorted({scene_of_key(r.ok.key_expr) for r in replies if r.ok is not None})
        if names or time.monotonic() >= deadline or connected_to_no_one(session):
            return names
        time.sleep(0.05)


def choose_scene(names: list[str], where: str) -> str:
    """The one scene of ``names``; NoServer when there is none, SeveralScenes when there are more."""
    if len(names) == 1:
        return names[0]
    if not names:
        raise NoServer(f"no server answered: no scene's server holds a liveliness token ({ALIVE_ANY}) {where}; "
                       "start one (clearance serve), or check --connect")
    listed = ", ".join(repr(n) for n in names)
    raise SeveralScenes(f"{len(names)} scenes answer {where}: {listed}; say which with --scene-name "
                        f"(e.g. --scene-name {names[0]})")


def find_scene(tc: TransportConfig, *, timeout_s: float = 1.0) -> str:
    """The scene of the one server reachable with the transport flags ``tc``, over a session of its own
    (closed before returning). TransportError when no session opens; NoServer, SeveralScenes as
    ``choose_scene``."""
    endpoints = ", ".join(connect_endpoints(tc)) or "the endpoints of the config file"
    session = open_session(tc, role="client")
    try:
        names = scenes_alive(session, timeout_s=timeout_s)
        if not names and connected_to_no_one(session):
            raise NoServer(f"no server answered: this session is connected to no Zenoh node "
                           f"({AUTH_OR_UNREACHABLE}: {endpoints})")
        return choose_scene(names, f"via {endpoints}")
    finally:
        session.close()


def scene_from_args(args: Any, *, timeout_s: float = 1.0) -> str:
    """``--scene-name``, or the one scene answering on the network (``find_scene``)."""
    if getattr(args, "scene_name", None):
        return args.scene_name
    return find_scene(TransportConfig.from_args(args), timeout_s=timeout_s)
