"""Speed bounds of clouds, and of each answered pair: how fast a distance can shrink from motion no request posed.

Every cloud has a bound (m/s) on how fast its points can move while no request
poses it (CloudInfo.speed_bound_m_s in ``objects``):

- declared: a scene file's ``speed_bound_m_s``, a cloud put's (CloudRequest,
  ``clearance upload --speed-bound-m-s``), a live layer's (``serve-live``'s
  environment, the ROS 2 bridge's cloud: LIVE_SPEED_BOUND_M_S unless set);
- else 0 for a cloud as the scene or its first put made it (static clouds, an
  uploaded survey, a cloud in a robot link's or a posed frame: its motion is
  its poser's);
- a world cloud replaced without a declared bound (put again, or deleted and
  put again, under a name this server has held) has changed once, so it may
  change again: max(its bound, LIVE_SPEED_BOUND_M_S). The conservative rule;
  declare 0 with the put for a survey that is only corrected.

A live layer declares its bound once and then swaps its cloud into the engine
directly (no put: the bound stays). A pair's ``obstacle_speed_m_s`` is the sum over
its two clouds of each one's bound, counting 0 for a cloud the request poses
(``poses``, or the robot's joints): that motion is the requester's own.

The table is copy-on-write: ``table`` is one immutable mapping per change, so
a request reads one consistent table (and the hot path caches its plan on it).
"""
from __future__ import annotations

import threading
from types import MappingProxyType
from typing import Any, Container, Iterable, Mapping

from clearance.proto.checks import check_name, check_speed
from clearance.proto.messages import LIVE_SPEED_BOUND_M_S, WORLD_FRAME


class SpeedBounds:
    """cloud name -> speed bound (m/s) of the clouds a server holds (module docstring).

    known : the names of the clouds the server holds at start (scene clouds): a later put
        of one of them without a declared bound is a change (the live default).
    live_default_m_s : the bound of a changed world cloud.
    """

    def __init__(self, known: Iterable[str] = (), *, live_default_m_s: float = LIVE_SPEED_BOUND_M_S) -> None:
        self.live_default_m_s = check_speed(live_default_m_s, "live default speed bound")
        self._lock = threading.Lock()
        self._seen = set(known)
        self._table: Mapping[str, float] = MappingProxyType({})

    @property
    def table(self) -> Mapping[str, float]:
        """name -> m/s of every cloud with a bound above 0 (absent: 0); read it once per request."""
        return self._table

    def of(self, name: str) -> float:
        return self._table.get(name, 0.0)

    def declare(self, name: str, bound_m_s: float) -> None:
        """Cloud ``name``'s bound is ``bound_m_s`` from now on (a scene file, a live layer, a restored record)."""
        check_name(name, "cloud name")
        v = check_speed(bound_m_s, f"speed bound of cloud {name!r}")
        with self._lock:
            self._seen.add(name)
            self._set(name, v)

    def bound_of_put(self, name: str, frame: str, declared: float | None) -> float:
        """The bound cloud ``name`` will have after a put (nothing changes yet): the declared one, else the rule."""
        if declared is not None:
            return check_speed(declared, "speed_bound_m_s")
        with self._lock:
            changed = name in self._seen and frame == WORLD_FRAME
            return max(self._table.get(name, 0.0), self.live_default_m_s) if changed else 0.0

    def before_put(self, name: str, bound_m_s: float) -> None:
        """Before the engine swaps the new cloud in: the larger of the old and new bound, so a query on
        either snapshot meanwhile is told no less than its cloud's bound."""
        with self._lock:
            self._set(name, max(self._table.get(name, 0.0), bound_m_s))

    def after_put(self, name: str, bound_m_s: float) -> None:
        """Once the new cloud is the engine's: its bound."""
        with self._lock:
            self._seen.add(name)
            self._set(name, bound_m_s)

    def forget(self, name: str) -> None:
        """Cloud ``name`` was deleted: no bound now, but the name counts as held (a new put is a change)."""
        with self._lock:
            self._set(name, 0.0)

    def _set(self, name: str, v: float) -> None:
        if self._table.get(name, 0.0) == v and (v > 0.0) == (name in self._table):
            return
        t = dict(self._table)
        if v > 0.0:
            t[name] = v
        else:
            t.pop(name, None)
        self._table = MappingProxyType(t)


def pair_speeds(pairs: Iterable[Any], posed: Container[str], table: Mapping[str, float]) -> list[float]:
    """Per pair (a, b: PairSpecs or tuples) its obstacle_speed_m_s: the bounds of its clouds not in ``posed``."""
    out = []
    for p in pairs:
        a, b = (p.a, p.b) if hasattr(p, "a") else p
        out.append((0.0 if a in posed else table.get(a, 0.0)) + (0.0 if b in posed else table.get(b, 0.0)))
    return out
