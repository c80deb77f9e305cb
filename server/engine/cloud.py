"""A named point cloud in its local frame, with its bounding box and lazily built indexes."""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from clearance.proto.messages import WORLD_FRAME
from clearance.server.native.solids import Solid


@dataclass(frozen=True, eq=False)
class Cloud:
    """An immutable point cloud.

    points_local : (n, 3) float64, metres, in the cloud's own frame ``frame``
        (read-only; ``T_world_<frame>`` poses it in a query).
    version : increases by one each time a cloud of this name is replaced.
    box_min_local, box_max_local : (3,) tight axis-aligned box in the local frame.
    solid : the closed solid the points sample (local frame), or None (an open surface: a scan, a
        mesh that is not closed); another cloud's points inside it make a pair penetrating.
    """

    name: str
    points_local: np.ndarray
    frame: str = WORLD_FRAME
    version: int = 1
    solid: Solid | None = None
    box_min_local: np.ndarray = field(init=False)
    box_max_local: np.ndarray = field(init=False)
    _indexes: dict = field(init=False, repr=False, default_factory=dict)
    _lock: Any = field(init=False, repr=False, default_factory=threading.Lock)

    def __post_init__(self) -> None:
        pts = self.points_local
        if pts.flags.writeable:
            pts = pts.copy()
            pts.flags.writeable = False
            object.__setattr__(self, "points_local", pts)
        object.__setattr__(self, "box_min_local", pts.min(axis=0))
        object.__setattr__(self, "box_max_local", pts.max(axis=0))

    @property
    def size(self) -> int:
        return int(self.points_local.shape[0])

    @property
    def is_static(self) -> bool:
        """True when the cloud is fixed in the world frame (pose defaults to identity)."""
        return self.frame == WORLD_FRAME

    def index(self, kind: str, build: Callable[[np.ndarray], Any]) -> Any:
        """The index of ``kind`` for this cloud, built once on first use (thread-safe)."""
        idx = self._indexes.get(kind)
        if idx is None:
            with self._lock:
                idx = self._indexes.get(kind)
                if idx is None:
                    idx = build(self.points_local)
                    self._indexes[kind] = idx
        return idx
