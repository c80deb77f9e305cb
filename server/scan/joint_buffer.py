"""Joint states over time: the robot posed at a cloud's stamp, interpolated between the states around it.

Each joint keeps its own history (``horizon_s`` of it, at least 1 s), so several
publishers of subsets merge by name and each joint is interpolated between its
own samples. ``at(stamp)`` gives q (dof,) at that time: linear between the two
samples around it (a continuous joint along the shorter way round), the newest
one held for a stamp at most ``ahead_s`` past it. Otherwise it raises
``StampOutOfRange`` with a cause:

- ``too_old``: the stamp is before some joint's oldest sample (older than the buffer);
- ``too_new``: it is more than ``ahead_s`` past some joint's newest sample;
- ``gap``: the two samples around it are more than ``max_gap_s`` apart (the states stopped for a while);
- ``no_joint_state``: some joint has no sample at all.

Stamps are integer nanoseconds of the sender's clock (a ROS header stamp); the
cloud and the joint states must share that clock. A sample older than its
joint's newest is refused (counted in ``out_of_order``): a history runs forward.
"""
from __future__ import annotations

import math
import threading
from typing import Iterable, Mapping

import numpy as np

from clearance.proto.errors import InvalidInput

#: Joint history kept by default, seconds (the issue's floor is 1 s).
HORIZON_S = 2.0
#: How far past the newest state a stamp may be and still get it (held), seconds.
AHEAD_S = 0.05
#: Two states farther apart than this are not interpolated between, seconds.
MAX_GAP_S = 0.25
CAUSES = ("too_old", "too_new", "gap", "no_joint_state")


class StampOutOfRange(InvalidInput):
    """No joint state can be given for a stamp; ``cause`` is one of CAUSES."""

    def __init__(self, cause: str, message: str) -> None:
        super().__init__(message)
        self.cause = cause


class _History:
    """One joint's samples: times (ns, increasing) and positions, in growable arrays with the old ones dropped."""

    def __init__(self, capacity: int = 1024) -> None:
        self.t = np.zeros(capacity, dtype=np.int64)
        self.p = np.zeros(capacity)
        self.n = 0

    def add(self, t_ns: int, pos: float, horizon_ns: int) -> bool:
        if self.n and t_ns <= self.t[self.n - 1]:
            return False
        if self.n == len(self.t):
            keep = self.t[: self.n] >= t_ns - horizon_ns
            keep[-1] = True
            first = max(int(np.argmax(keep)) - 1, 0)  # and the one before: a stamp at the horizon is interpolated
            m = self.n - first
            if m == len(self.t):  # all within the horizon: grow
                self.t = np.concatenate([self.t, np.zeros_like(self.t)])
                self.p = np.concatenate([self.p, np.zeros_like(self.p)])
            else:
                self.t[:m], self.p[:m] = self.t[first : self.n], self.p[first : self.n]
                self.n = m
        self.t[self.n], self.p[self.n] = t_ns, pos
        self.n += 1
        return True


class JointStateBuffer:
    """A robot's joint positions over time, by joint name (see the module docstring); thread-safe.

    joints : (dof,) the model's joints, the order of q. continuous : the joints without limits (angles that wrap).
    horizon_s : history kept (>= 1 s). ahead_s, max_gap_s : see the module docstring.
    """

    def __init__(self, joints: Iterable[str], *, continuous: Iterable[str] = (), horizon_s: float = HORIZON_S,
                 ahead_s: float = AHEAD_S, max_gap_s: float = MAX_GAP_S) -> None:
        self.joints = tuple(joints)
        for name, v, lo in (("horizon_s", horizon_s, 1.0), ("ahead_s", ahead_s, 0.0), ("max_gap_s", max_gap_s, 0.0)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo:
                raise InvalidInput(f"joint buffer {name}: expected a finite number of seconds >= {lo:g}, got {v!r}")
        self.horizon_ns = int(horizon_s * 1e9)
        self.ahead_ns = int(ahead_s * 1e9)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self._wrap = np.array([j in set(continuous) for j in self.joints])
        self._h = {j: _History() for j in self.joints}
        self._lock = threading.Lock()
        self.out_of_order = 0

    def add(self, stamp_ns: int, positions: Mapping[str, float]) -> None:
        """Record positions (joint -> rad or m, finite) of the model's joints at stamp_ns; other names are ignored."""
        with self._lock:
            for name, pos in positions.items():
                h = self._h.get(name)
                if h is not None and not h.add(int(stamp_ns), float(pos), self.horizon_ns):
                    self.out_of_order += 1

    def newest_ns(self) -> int | None:
        """The stamp every joint has reached (the oldest of their newest samples), or None before all have one."""
        with self._lock:
            if any(h.n == 0 for h in self._h.values()):
                return None
            return int(min(h.t[h.n - 1] for h in self._h.values()))

    def at(self, stamp_ns: int) -> np.ndarray:
        """q (dof,) float64 at stamp_ns (ns); StampOutOfRange when it cannot be given."""
        return self.at_many(np.array([stamp_ns], dtype=np.int64))[0]

    def at_many(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Q (G, dof) float64 at each of stamps_ns (G,) int64 ns; StampOutOfRange when any cannot be given."""
        s = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        Q = np.empty((len(s), len(self.joints)))
        with self._lock:
            for k, name in enumerate(self.joints):
                h = self._h[name]
                Q[:, k] = self._interpolate(name, h.t[: h.n], h.p[: h.n], s, bool(self._wrap[k]))
        return Q

    def _interpolate(self, name: str, t: np.ndarray, p: np.ndarray, s: np.ndarray, wrap: bool) -> np.ndarray:
        if not len(t):
            raise StampOutOfRange("no_joint_state", f"no joint state of joint {name!r} yet")
        oldest = max(int(t[0]), int(t[-1]) - self.horizon_ns)
        if s.min() < oldest:
            raise StampOutOfRange("too_old", f"stamp {int(s.min())} ns is {(oldest - s.min()) * 1e-9:.3f} s before the "
                                             f"oldest state of joint {name!r} kept "
                                             f"({self.horizon_ns * 1e-9:g} s buffer)")
        if s.max() > t[-1] + self.ahead_ns:
            raise StampOutOfRange("too_new", f"stamp {int(s.max())} ns is {(s.max() - t[-1]) * 1e-9:.3f} s past the "
                                             f"newest state of joint {name!r} (at most {self.ahead_ns * 1e-9:g} s)")
        i = np.clip(np.searchsorted(t, s, side="right"), 1, len(t))  # t[i - 1] <= s < t[i]
        held = i == len(t)
        j = np.minimum(i, len(t) - 1)
        gap = np.where(held, 0, t[j] - t[i - 1])
        if gap.max() > self.max_gap_ns:
            raise StampOutOfRange("gap", f"the states of joint {name!r} around stamp {int(s[np.argmax(gap)])} ns are "
                                         f"{gap.max() * 1e-9:.3f} s apart (at most {self.max_gap_ns * 1e-9:g} s)")
        dp = p[j] - p[i - 1]
        if wrap:  # the shorter way round
            dp = (dp + math.pi) % (2 * math.pi) - math.pi
        w = np.where(held, 0.0, (s - t[i - 1]) / np.maximum(gap, 1))
        return p[i - 1] + w * dp
