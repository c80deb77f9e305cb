"""Point cloud processing for scans: crop, the robot's self-filter (selffilter.py), minimum-spacing downsampling.

Downsampling guarantees both (``spacing_m`` = s):

- spacing: no two kept points are closer than s;
- coverage: every input point lies closer than s to a kept point
  (a maximal independent set of the "closer than s" graph).

It is the sequential greedy in input order (scan order): a point is kept when
no point kept before it is closer than s. The kept points sit in a hash grid
of cells of side s, so each point looks at its cell and the 26 around it
(server/native/spacing.c): 83k points of a depth frame to 3 cm in about 2 ms.
A batch added to a SpacingFilter is greedy against everything kept before.

A guaranteed minimum spacing packs fewer points than a grid of the same
pitch: the paper's simulated sweep keeps 3995 points at 3 cm, 0.47 of the
3 cm voxels it occupies; on a line, one point per spacing.

The crop and the depth image's pixels placed in the world run in C too
(server/native/framecrop.c): one pass, no (n, 3) temporaries.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.server.model.scenario import GRID_SPACING_M, WorkingArea
from clearance.server.scan.selffilter import SELF_PADDING_M, SelfFilter

__all__ = ["SELF_PADDING_M", "SelfFilter", "Crop", "NO_CROP", "downsample", "downsample_indices", "SpacingFilter",
           "process_points", "process_chunks", "PipelineStats", "ScanPipeline"]

def _check_spacing(spacing_m: float) -> float:
    if isinstance(spacing_m, bool) or not isinstance(spacing_m, (int, float)) or not math.isfinite(spacing_m) or spacing_m <= 0.0:
        raise InvalidInput(f"spacing_m: expected a finite number of metres > 0, got {spacing_m!r}")
    return float(spacing_m)


# ------------------------------------------------------------------ crop
@dataclass(frozen=True)
class Crop:
    """The region kept, world frame: an optional working area and an optional box, within a z band.

    area : annulus sector about the world z-axis (the slew axis), or None.
    box_lo_m, box_hi_m : (3,) an axis-aligned box, or None.
    z_min_m, z_max_m : the height band (the floor's range noise goes slightly below 0).
    """

    area: WorkingArea | None = WorkingArea()
    box_lo_m: tuple[float, float, float] | None = None
    box_hi_m: tuple[float, float, float] | None = None
    z_min_m: float = -0.10
    z_max_m: float = 4.0

    def region(self) -> np.ndarray:
        """(11,) float64, the C kernels' table: z_min, z_max, box lo (3), box hi (3), r_min, r_max, half angle
        (no box: +-inf; no area: 0, inf, inf)."""
        a = self.area
        lo = (-math.inf,) * 3 if self.box_lo_m is None else self.box_lo_m
        hi = (math.inf,) * 3 if self.box_hi_m is None else self.box_hi_m
        area = (0.0, math.inf, math.inf) if a is None else (a.r_min_m, a.r_max_m, a.half_angle_rad)
        return np.array([self.z_min_m, self.z_max_m, *lo, *hi, *area], dtype=np.float64)

    def mask(self, points_world: np.ndarray) -> np.ndarray:
        """(n,) bool: True for the points inside the region (points_world (n, 3) float64, world frame; NaN: out).

        The working area's angle is tested as x >= cos(half angle) |(x, y)|, i.e. |atan2(y, x)| <= half angle
        (server/native/framecrop.c).
        """
        from clearance.server.native import _native

        p = np.ascontiguousarray(points_world, dtype=np.float64).reshape(-1, 3)
        out = np.empty(len(p), dtype=np.uint8)
        _native.crop_mask(p, self.region(), out)
        return out.view(bool)

    def apply(self, points_world: np.ndarray) -> np.ndarray:
        return points_world[self.mask(points_world)]


NO_CROP = Crop(area=None, z_min_m=-math.inf, z_max_m=math.inf)


# ------------------------------------------------------------------ self-filter
# SelfFilter (any served robot: containment and shadow) lives in selffilter.py; imported here for the
# pipelines below and the callers that know it from here.

# ------------------------------------------------------------------ downsampling
def _select(points: np.ndarray, spacing_m: float, prior: np.ndarray) -> np.ndarray:
    """Indices (ascending) of the points kept by the greedy: none closer than spacing_m to one kept before it or to
    ``prior`` ((m, 3), kept before)."""
    from clearance.server.native import _native

    out = np.empty(len(points), dtype=np.uint8)
    try:
        _native.spacing_select(points, spacing_m, prior, out)
    except ValueError as exc:
        raise InvalidInput(f"downsample: {exc}; crop the cloud first or use a larger spacing") from None
    return np.flatnonzero(out)


def downsample_indices(points: np.ndarray, spacing_m: float = GRID_SPACING_M) -> np.ndarray:
    """Indices (m,) int64, ascending, of a subset with minimum spacing ``spacing_m`` that covers ``points``.

    points : (n, 3) float64, metres, any frame. See the module docstring for the guarantees.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    return _select(pts, _check_spacing(spacing_m), _NONE)


def downsample(points: np.ndarray, spacing_m: float = GRID_SPACING_M) -> np.ndarray:
    """(m, 3) float64: the points kept by downsample_indices."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    return pts[downsample_indices(pts, spacing_m)]


_NONE = np.zeros((0, 3))


class SpacingFilter:
    """Incremental minimum-spacing downsampling: ``add`` batches as they come (scan lines).

    The kept set has the same guarantees over everything added so far: no two
    kept points within spacing_m, every added point within spacing_m of a kept one.
    """

    def __init__(self, spacing_m: float = GRID_SPACING_M) -> None:
        self.spacing_m = _check_spacing(spacing_m)
        self._chunks: list[np.ndarray] = []
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, points: np.ndarray) -> np.ndarray:
        """Add (m, 3) points; returns the ones newly kept ((k, 3) float64)."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if not len(pts):
            return pts
        got = pts[_select(pts, self.spacing_m, self.points())]
        if len(got):
            self._chunks.append(got)
            self._n += len(got)
        return got

    def points(self) -> np.ndarray:
        """(n, 3) float64: every kept point, in the order kept."""
        if len(self._chunks) > 1:
            self._chunks = [np.concatenate(self._chunks)]
        return self._chunks[0] if self._chunks else np.zeros((0, 3))


# ------------------------------------------------------------------ whole clouds
def process_points(
    points_world: np.ndarray,
    *,
    crop: Crop | None = None,
    spacing_m: float | None = GRID_SPACING_M,
    self_filter: SelfFilter | None = None,
    q: Sequence[float] | None = None,
    origin_world: Sequence[float] | None = None,
) -> np.ndarray:
    """Crop, self-filter (when given with q) and downsample a whole cloud; (m, 3) float64.

    crop None keeps everything; spacing_m None keeps every point. origin_world : (3,) the sensor's
    origin, for the self-filter's shadow test (None: containment only).
    """
    return process_chunks((points_world,), crop=crop, spacing_m=spacing_m, self_filter=self_filter, q=q,
                          origin_world=origin_world)


def process_chunks(
    chunks: Iterable[np.ndarray],
    *,
    crop: Crop | None = None,
    spacing_m: float | None = GRID_SPACING_M,
    self_filter: SelfFilter | None = None,
    q: Sequence[float] | None = None,
    origin_world: Sequence[float] | None = None,
) -> np.ndarray:
    """process_points over a cloud that comes in chunks ((m_i, 3) each; a point file read in parts), (k, 3) float64.

    Each chunk is cropped and self-filtered on its own and fed to one
    SpacingFilter, so the result has the downsampling guarantees over all the
    chunks together while only one chunk (and the kept points) is in memory.
    A single chunk gives exactly ``downsample`` of it.
    """
    sf = SpacingFilter(spacing_m) if spacing_m is not None else None
    kept: list[np.ndarray] = []
    for chunk in chunks:
        p = np.ascontiguousarray(chunk, dtype=np.float64)
        if crop is not None:
            p = crop.apply(p)
        if self_filter is not None and q is not None:
            p = self_filter.apply(p, q, origin_world=origin_world)
        if not len(p):
            continue
        if sf is not None:
            sf.add(p)
        else:
            kept.append(p)
    if sf is not None:
        return sf.points().copy()
    return np.concatenate(kept) if kept else np.zeros((0, 3))


# ------------------------------------------------------------------ streaming
@dataclass
class PipelineStats:
    """Counters of a ScanPipeline: lines, beams, echoes, after crop, after self-filter, kept; seconds spent."""

    lines: int = 0
    beams: int = 0
    echoes: int = 0
    cropped: int = 0
    filtered: int = 0
    kept: int = 0
    busy_s: float = 0.0


@dataclass
class ScanPipeline:
    """Raw scan lines in, a downsampled environment cloud out, line by line.

    params : the scanner (ScannerParams: mount pose, scan angles).
    crop : region kept (None = all); self_filter : removes the robot's points
        at each line's joint state (lines without q are not self-filtered).
    spacing_m : minimum spacing of the cloud (None = no downsampling).
    batch_points : points buffered before a downsampling step (1 = every line
        on its own; larger batches amortise the per-step overhead).
    """

    params: object
    crop: Crop | None = field(default_factory=Crop)
    self_filter: SelfFilter | None = None
    spacing_m: float | None = GRID_SPACING_M
    batch_points: int = 4096
    stats: PipelineStats = field(default_factory=PipelineStats)

    def __post_init__(self) -> None:
        self._filter = SpacingFilter(self.spacing_m) if self.spacing_m is not None else None
        self._buf: list[np.ndarray] = []
        self._buf_n = 0
        self._all: list[np.ndarray] = []

    def line_points(self, line) -> np.ndarray:
        """Crop and self-filter one ScanLine; (m, 3) float64 world points (not yet downsampled)."""
        import time

        t0 = time.perf_counter()
        p = line.points_world(self.params)
        st = self.stats
        st.lines += 1
        st.beams += len(line.ranges_m)
        st.echoes += len(p)
        if self.crop is not None:
            p = self.crop.apply(p)
        st.cropped += len(p)
        if self.self_filter is not None and line.q is not None:
            p = self.self_filter.apply(p, line.q)
        st.filtered += len(p)
        st.busy_s += time.perf_counter() - t0
        return p

    def add_line(self, line) -> None:
        self.add_points(self.line_points(line))

    def add_lines(self, lines: Iterable) -> "ScanPipeline":
        for ln in lines:
            self.add_line(ln)
        return self

    def add_points(self, points_world: np.ndarray) -> None:
        """Add already cropped / filtered points (world frame)."""
        if not len(points_world):
            return
        self._buf.append(points_world)
        self._buf_n += len(points_world)
        if self._buf_n >= self.batch_points:
            self.flush()

    def flush(self) -> None:
        import time

        if not self._buf:
            return
        t0 = time.perf_counter()
        p = np.concatenate(self._buf)
        self._buf, self._buf_n = [], 0
        if self._filter is not None:
            self._filter.add(p)
            self.stats.kept = len(self._filter)
        else:
            self._all.append(p)
            self.stats.kept += len(p)
        self.stats.busy_s += time.perf_counter() - t0

    def cloud(self) -> np.ndarray:
        """points_world : (n, 3) float64, the environment cloud so far."""
        self.flush()
        if self._filter is not None:
            return self._filter.points().copy()
        return np.concatenate(self._all) if self._all else np.zeros((0, 3))
