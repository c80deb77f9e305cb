"""One sensor frame to an environment layer: crop, the robot's own points out at the frame's time, spacing.

A ``SensorFrame`` is a cloud already in the world frame (a PointCloud2 or a
depth image placed by its frame's pose) with its header stamp, the sensor's
origin (the frame's origin: for the self-filter's shadow test) and, for a
spinning LiDAR, each point's time since the stamp. ``StampedFilter`` poses the
robot for it from a JointStateBuffer: at the stamp, or per time block of
``block_s`` (each block at its points' mean time) when the points carry times. ``process``
then crops, self-filters and downsamples it. The ROS 2 bridge and ``clearance
upload`` (a bag's cloud with the bag's joint states) share it.

A frame mounted on a robot link (scan/mounts.py: a wrist camera) is posed
first (``joint_states_of``), placed by its link at those joint states
(``place_mounted``: each time block by its own, with its own origin), and
carries them (``posed``), so the self-filter runs at the very states that
placed it.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.server.scan.joint_buffer import JointStateBuffer
from clearance.server.scan.selffilter import CONTAINED, SHADOWED, SelfFilter

#: Per-point times are grouped into blocks of this many seconds, each posed at its points' mean time
#: (an Ouster's 2048 columns in 0.1 s: 100 columns a block; 1.5 rad/s moves a link 1 m out by 4 mm in 2.5 ms).
BLOCK_S = 0.005


@dataclass(frozen=True, eq=False)
class SensorFrame:
    """points_world : (n, 3) float64, metres, world frame. stamp_ns : the header stamp (the sender's clock).

    origin_world : (3,) the sensor's origin (None: unknown, no shadow test). t_rel_ns : (n,) int64, each point's
    time since the stamp (None: all at the stamp). n_dropped : points without a return (NaN, zero depth).
    n_outside : points the crop took before (a depth image cropped as it was placed: depth_points_world).
    posed : (Q (G, dof), group (n,) int or None), the joint states that placed a mounted frame (None: posed by
    ``process``'s pose); origin_world is then (G, 3) with a group, one origin per joint state.
    """

    points_world: np.ndarray
    stamp_ns: int
    origin_world: np.ndarray | None = None
    t_rel_ns: np.ndarray | None = None
    n_dropped: int = 0
    n_outside: int = 0
    posed: tuple[np.ndarray, np.ndarray | None] | None = None

    def subset(self, mask: np.ndarray) -> "SensorFrame":
        """The frame's points where mask ((n,) bool) is True (np.compress: a quarter of boolean indexing's time)."""
        t = None if self.t_rel_ns is None else self.t_rel_ns[mask]
        pts = np.compress(mask, self.points_world, axis=0)
        posed = self.posed
        if posed is not None and posed[1] is not None:
            posed = (posed[0], posed[1][mask])
        return SensorFrame(pts, self.stamp_ns, self.origin_world, t, self.n_dropped,
                           self.n_outside + len(self.points_world) - len(pts), posed)


@dataclass
class FrameResult:
    """What became of one frame: the points kept and the counts on the way (in, after the crop, removed as the
    robot's, contained / shadowed, kept), the joint states it was posed at ((G, dof)), the self-filter's seconds."""

    points_world: np.ndarray
    n_in: int
    n_cropped: int
    n_contained: int = 0
    n_shadowed: int = 0
    Q: np.ndarray | None = None
    filter_s: float = 0.0


class StampedFilter:
    """A robot's SelfFilter posed at each frame's time from a JointStateBuffer (see the module docstring).

    shadow : use the frame's origin for the shadow test. block_s : the per-point time blocks.
    """

    def __init__(self, self_filter: SelfFilter, buffer: JointStateBuffer, *, shadow: bool = True,
                 block_s: float = BLOCK_S) -> None:
        if not (isinstance(block_s, (int, float)) and math.isfinite(block_s) and block_s > 0):
            raise InvalidInput(f"time block: expected a number of seconds > 0, got {block_s!r}")
        self.self_filter = self_filter
        self.buffer = buffer
        self.shadow = shadow
        self.block_ns = max(int(block_s * 1e9), 1)

    def joint_states(self, frame: SensorFrame) -> tuple[np.ndarray, np.ndarray | None]:
        """(Q (G, dof), group (n,) int or None) for the frame; StampOutOfRange when the buffer cannot pose it."""
        return joint_states_of(self.buffer, frame, self.block_ns)

    def classify(self, frame: SensorFrame, Q: np.ndarray, group: np.ndarray | None) -> np.ndarray:
        """(n,) codes of selffilter (KEPT, CONTAINED, SHADOWED) of the frame's points at Q (per group, with one
        origin per group when the frame has them: a mounted sensor's time blocks)."""
        origin = frame.origin_world if self.shadow else None
        if origin is None or np.ndim(origin) == 1:
            return self.self_filter.classify(frame.points_world, Q, origin_world=origin, group=group)
        if group is None:
            return self.self_filter.classify(frame.points_world, Q, origin_world=origin[0])
        codes = np.zeros(len(frame.points_world), dtype=np.uint8)
        for g in range(len(Q)):  # the shadow test's origin moves with the link: one call per block
            mine = np.flatnonzero(group == g)
            if len(mine):
                codes[mine] = self.self_filter.classify(frame.points_world[mine], Q[g], origin_world=origin[g])
        return codes


def joint_states_of(buffer: JointStateBuffer, frame: SensorFrame,
                    block_ns: int = int(BLOCK_S * 1e9)) -> tuple[np.ndarray, np.ndarray | None]:
    """(Q (G, dof), group (n,) int or None): the joint states at the frame's stamp, or one per time block of block_ns
    (each at its points' mean time) when its points carry times; StampOutOfRange when the buffer cannot pose it."""
    if frame.t_rel_ns is None or not len(frame.t_rel_ns):
        return buffer.at(frame.stamp_ns)[None, :], None
    t = frame.t_rel_ns
    _, group = np.unique((t - t.min()) // block_ns, return_inverse=True)
    # each block at its points' mean time (a column block of one time: exactly that time)
    mean = np.bincount(group, weights=t.astype(np.float64)) / np.bincount(group)
    return buffer.at_many(frame.stamp_ns + np.round(mean).astype(np.int64)), group


def place_mounted(cols: tuple[np.ndarray, np.ndarray, np.ndarray], T_world_frame: np.ndarray,
                  group: np.ndarray | None) -> np.ndarray:
    """(n, 3) world points of a mounted frame's columns x, y, z ((n,) each, frame coordinates) placed by
    T_world_frame (G, 4, 4), point i by T_world_frame[group[i]] (group None: G = 1)."""
    from clearance.server.scan.pointcloud2 import transform_columns

    if group is None:
        return transform_columns(T_world_frame[0], cols)
    out = np.empty((len(cols[0]), 3), dtype=np.float64)
    for g in range(len(T_world_frame)):
        mine = np.flatnonzero(group == g)
        out[mine] = transform_columns(T_world_frame[g], tuple(c[mine] for c in cols))
    return out


def process(frame: SensorFrame, *, crop: Any = None, spacing_m: float | None = None,
            stamped: StampedFilter | None = None,
            pose: Callable[[SensorFrame], tuple[np.ndarray, np.ndarray | None] | None] | None = None) -> FrameResult:
    """Crop, self-filter and downsample one frame.

    stamped : the robot's filter (None: nothing is removed as the robot's). pose : the cropped frame -> (Q (G, dof),
    group (n,) or None), or None to leave this frame unfiltered; default stamped.joint_states, which raises
    StampOutOfRange when the buffer cannot pose the frame (so does this, then). A frame cropped before (n_outside)
    counts its points in n_in; a frame that carries its joint states (posed: mounted) is filtered at those.
    """
    from clearance.server.scan.cloudproc import downsample

    n_in = len(frame.points_world) + frame.n_outside
    if crop is not None:
        frame = frame.subset(crop.mask(frame.points_world))
    res = FrameResult(frame.points_world, n_in, len(frame.points_world))
    posed = frame.posed
    if posed is None and stamped is not None and len(frame.points_world):
        posed = (pose or stamped.joint_states)(frame)
    if posed is not None and stamped is not None:
        Q, group = posed
        t0 = time.perf_counter()
        codes = stamped.classify(frame, Q, group)
        res.filter_s = time.perf_counter() - t0
        res.Q = Q
        res.n_contained = int(np.count_nonzero(codes == CONTAINED))
        res.n_shadowed = int(np.count_nonzero(codes == SHADOWED))
        frame = frame.subset(codes == 0)
    pts = frame.points_world
    res.points_world = downsample(pts, spacing_m) if spacing_m is not None and len(pts) else pts
    return res
