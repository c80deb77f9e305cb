"""Point cloud processing for scans: crop, the robot's self-filter (selffilter.py), minimum-spacing downsampling.

Downsampling guarantees both (``spacing_m`` = s):

- spacing: no two kept points are closer than s;
- coverage: every input point lies within s of a kept point
  (a maximal independent set of the "closer than s" graph).

It is a greedy selection made parallel: the space is cut into cubic cells of
side 3 s, processed in 8 phases (cell index modulo 2 on each axis). Two cells
of one phase are more than s apart, so all the cells of a phase are decided
at once: first the points already within s of a kept point are dropped (one
vectorised KD-tree query), then in rounds every cell keeps its first free
point (input order: scan order) and drops its points within s of it, until
none is left: a sequential greedy inside each cell, all cells at once.

A guaranteed minimum spacing packs fewer points than a grid of the same
pitch: about 0.65 of a 3 cm grid's count on the paper's scanned scene.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from clearance.proto.errors import InvalidInput
from clearance.server.model.scenario import GRID_SPACING_M, WorkingArea
from clearance.server.scan.selffilter import SELF_PADDING_M, SelfFilter

__all__ = ["SELF_PADDING_M", "SelfFilter", "Crop", "NO_CROP", "downsample", "downsample_indices", "SpacingFilter",
           "process_points", "process_chunks", "PipelineStats", "ScanPipeline"]

#: Cell side of the downsampling, in spacings: larger cells lose fewer points at
#: cell borders (a denser result) but need more rounds; 3 is about the knee.
CELL_FACTOR = 3
#: Above this many query points the KD-tree queries use every core.
_PARALLEL_QUERY = 20000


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

    def mask(self, points_world: np.ndarray) -> np.ndarray:
        """(n,) bool: True for the points inside the region."""
        p = points_world
        keep = (p[:, 2] >= self.z_min_m) & (p[:, 2] <= self.z_max_m)
        if self.area is not None:
            a = self.area
            r2 = p[:, 0] ** 2 + p[:, 1] ** 2
            keep &= (r2 >= a.r_min_m**2) & (r2 <= a.r_max_m**2)
            keep &= np.abs(np.arctan2(p[:, 1], p[:, 0])) <= a.half_angle_rad
        if self.box_lo_m is not None:
            keep &= (p >= np.asarray(self.box_lo_m)).all(axis=1)
        if self.box_hi_m is not None:
            keep &= (p <= np.asarray(self.box_hi_m)).all(axis=1)
        return keep

    def apply(self, points_world: np.ndarray) -> np.ndarray:
        return points_world[self.mask(points_world)]


NO_CROP = Crop(area=None, z_min_m=-math.inf, z_max_m=math.inf)


# ------------------------------------------------------------------ self-filter
# SelfFilter (any served robot: containment and shadow) lives in selffilter.py; imported here for the
# pipelines below and the callers that know it from here.

# ------------------------------------------------------------------ downsampling
def _select(points: np.ndarray, spacing_m: float, kept: Sequence[cKDTree]) -> np.ndarray:
    """Indices (sorted) of the points to keep; none within spacing_m of each other or of ``kept``."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    s = spacing_m
    ijk = np.floor(points / (s * CELL_FACTOR * (1.0 + 1e-9))).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
        raise InvalidInput(f"downsample: the cloud spans too many {s} m cells ({dims.tolist()}); "
                           "crop it first or use a larger spacing")
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    phase = (ijk[:, 0] % 2) * 4 + (ijk[:, 1] % 2) * 2 + ijk[:, 2] % 2
    order = np.lexsort((key, phase))  # stable: input order within a cell
    bounds = np.searchsorted(phase[order], np.arange(9))
    picked: list[np.ndarray] = []
    new_tree: cKDTree | None = None
    n_in_tree = n_picked = 0
    for ph in range(8):
        a, b = bounds[ph], bounds[ph + 1]
        if a == b:
            continue
        idx = order[a:b]
        # Points already within s of a point kept before (other batches, earlier phases).
        if n_picked != n_in_tree:
            new_tree = cKDTree(points[np.concatenate(picked)])
            n_in_tree = n_picked
        covered = np.zeros(len(idx), dtype=bool)
        workers = -1 if len(idx) > _PARALLEL_QUERY else 1
        for tree in (*kept, new_tree):
            if tree is not None and tree.n:
                d, _ = tree.query(points[idx], k=1, distance_upper_bound=s, workers=workers)
                covered |= d < s
        free = idx[~covered]
        # Rounds: every cell of the phase keeps its first free point, which covers
        # the cell's points within s; until no cell has a free point left.
        while len(free):
            k = key[free]
            new_run = np.r_[True, k[1:] != k[:-1]]
            picks = free[new_run]
            picked.append(picks)
            n_picked += len(picks)
            pick_of = points[picks][np.cumsum(new_run) - 1]
            d2 = ((points[free] - pick_of) ** 2).sum(axis=1)
            free = free[d2 >= s * s]
    if not picked:
        return np.zeros(0, dtype=np.int64)
    return np.sort(np.concatenate(picked))


def downsample_indices(points: np.ndarray, spacing_m: float = GRID_SPACING_M) -> np.ndarray:
    """Indices (m,) int64, ascending, of a subset with minimum spacing ``spacing_m`` that covers ``points``.

    points : (n, 3) float64, metres, any frame. See the module docstring for the guarantees.
    """
    return _select(np.ascontiguousarray(points, dtype=np.float64), _check_spacing(spacing_m), ())


def downsample(points: np.ndarray, spacing_m: float = GRID_SPACING_M) -> np.ndarray:
    """(m, 3) float64: the points kept by downsample_indices."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    return pts[downsample_indices(pts, spacing_m)]


class SpacingFilter:
    """Incremental minimum-spacing downsampling: ``add`` batches as they come (scan lines).

    The kept set has the same guarantees over everything added so far: no two
    kept points within spacing_m, every added point within spacing_m of a kept one.
    """

    def __init__(self, spacing_m: float = GRID_SPACING_M) -> None:
        self.spacing_m = _check_spacing(spacing_m)
        self._chunks: list[np.ndarray] = []
        self._n = 0
        self._tree: cKDTree | None = None
        self._tree_n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, points: np.ndarray) -> np.ndarray:
        """Add (m, 3) points; returns the ones newly kept ((k, 3) float64)."""
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if not len(pts):
            return pts
        if self._tree_n != self._n:
            self._tree = cKDTree(self.points())
            self._tree_n = self._n
        got = pts[_select(pts, self.spacing_m, () if self._tree is None else (self._tree,))]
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
