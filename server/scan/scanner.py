"""A simulated rotating 2D laser scanner (the paper's SICK LMS511 on a nodding shaft), ray cast against true geometry.

Frames (method.md, "The laser scanner"):

- ``mount``: fixed in the world by ``T_world_mount``; origin at the scanner's
  optical centre on the shaft axis, x towards the working area at encoder
  angle 0 (horizontal), y along the (horizontal) shaft axis, z up.
- ``scanner``: the 2D scanner, ``T_mount_scanner = Ry(encoder_rad)``; its scan
  plane is its xy-plane, which contains the shaft axis. A positive encoder
  angle tilts the scanner's x-axis down towards the floor.
- A beam at scan angle ``alpha`` points along ``(cos alpha, sin alpha, 0)`` in the
  scanner frame; a range ``r`` gives ``p_scanner = r (cos alpha, sin alpha, 0)``.

So each scan line (one revolution of the scanner's mirror, 0.25 deg apart) is
a fan across the working area at one depression angle, and the shaft's
rotation (about 5 deg/s at 25 Hz: 0.2 deg per line) sweeps the fan over it.
Occlusion is real: every beam stops at the first surface it meets (floor
plane, boxes, the crane's own link meshes), so the far side of an obstacle
gets no points and the point density falls with distance (the paper's Fig. 3).

Ray casting is an own vectorised caster (numpy): planes, axis-aligned boxes
(slab test) and triangle meshes (Moller-Trumbore behind a bounding-box
prefilter in the mesh's frame); trimesh's ray module needs rtree / embree,
which this project does not install. A full paper sweep (about 205 000 rays)
costs about 0.1 s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Iterator, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.proto.messages import ScanLineMessage
from clearance.server.model.kinematics import DEFAULT_CRANE, CraneModel, link_poses
from clearance.server.model.scenario import BoxObstacle

#: Beams closer than this to a surface's plane are treated as grazing misses.
_EPS = 1e-9


# ------------------------------------------------------------------ parameters
@dataclass(frozen=True)
class ScannerParams:
    """The scanner, its shaft and its mounting pose. SI units, radians.

    mount_xyz_m : (3,) origin of the mount frame (the optical centre), world frame.
        Default: beside the crane's slew axis, 0.5 m to its right, 2.0 m up,
        above the box top (1.3 m): it sees the box's front and top; the back,
        the far sides and the floor behind the box are occluded.
    mount_yaw_rad : heading of the mount's x-axis about world z (0 = +x, the
        working area).
    scan_min_rad, scan_max_rad, scan_step_rad : the scan fan (LMS511: 190 deg field
        of view, 0.25 deg resolution).
    scan_rate_hz : scan lines per second (25 Hz).
    rotation_rate_rad_s : shaft speed (about 5 deg/s: 0.2 deg between lines).
    encoder_start_rad, encoder_end_rad : the sweep's encoder range (depression of
        the scan fan): 8..62 deg covers the paper's working area and the box top.
    range_min_m, range_max_m : echoes outside are dropped (no return).
    range_noise_m : standard deviation of the Gaussian range noise (of the order
        of the LMS511 data sheet's statistical error).
    """

    mount_xyz_m: tuple[float, float, float] = (0.0, -0.5, 2.0)
    mount_yaw_rad: float = 0.0
    scan_min_rad: float = math.radians(-95.0)
    scan_max_rad: float = math.radians(95.0)
    scan_step_rad: float = math.radians(0.25)
    scan_rate_hz: float = 25.0
    rotation_rate_rad_s: float = math.radians(5.0)
    encoder_start_rad: float = math.radians(8.0)
    encoder_end_rad: float = math.radians(62.0)
    range_min_m: float = 0.7
    range_max_m: float = 40.0
    range_noise_m: float = 0.006

    def __post_init__(self) -> None:
        for name in ("scan_step_rad", "scan_rate_hz", "rotation_rate_rad_s", "range_max_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise InvalidInput(f"ScannerParams.{name}: expected a finite number > 0, got {v!r}")
        if not self.scan_min_rad < self.scan_max_rad:
            raise InvalidInput(f"ScannerParams: expected scan_min_rad < scan_max_rad, got {self.scan_min_rad} >= {self.scan_max_rad}")
        if not (0.0 <= self.range_min_m < self.range_max_m):
            raise InvalidInput(f"ScannerParams: expected 0 <= range_min_m < range_max_m, got {self.range_min_m}, {self.range_max_m}")
        if not (math.isfinite(self.range_noise_m) and self.range_noise_m >= 0.0):
            raise InvalidInput(f"ScannerParams.range_noise_m: expected a number >= 0, got {self.range_noise_m!r}")

    @property
    def T_world_mount(self) -> np.ndarray:
        """(4, 4) pose of the mount frame in the world."""
        c, s = math.cos(self.mount_yaw_rad), math.sin(self.mount_yaw_rad)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = self.mount_xyz_m
        return T

    @property
    def scan_angles_rad(self) -> np.ndarray:
        """(n_beams,) float64 scan angles of one line, scan_min_rad upwards."""
        n = int(math.floor((self.scan_max_rad - self.scan_min_rad) / self.scan_step_rad + 1e-9)) + 1
        return self.scan_min_rad + self.scan_step_rad * np.arange(n)

    @property
    def n_beams(self) -> int:
        return len(self.scan_angles_rad)

    @property
    def encoder_step_rad(self) -> float:
        """Shaft rotation between two scan lines (the cloud's vertical resolution)."""
        return self.rotation_rate_rad_s / self.scan_rate_hz

    @property
    def n_lines(self) -> int:
        """Scan lines of one sweep from encoder_start_rad to encoder_end_rad."""
        return int(math.floor(abs(self.encoder_end_rad - self.encoder_start_rad) / self.encoder_step_rad + 1e-9)) + 1

    @property
    def sweep_s(self) -> float:
        return self.n_lines / self.scan_rate_hz


# ------------------------------------------------------------------ geometry
def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def T_mount_scanner(encoder_rad: float) -> np.ndarray:
    """(4, 4) pose of the scanner in the mount frame at one encoder angle (radians)."""
    T = np.eye(4)
    T[:3, :3] = _rot_y(encoder_rad)
    return T


def beam_directions_world(T_world_mount: np.ndarray, encoder_rad: float, scan_angles_rad: np.ndarray) -> np.ndarray:
    """(n_beams, 3) unit beam directions, world frame, of one scan line."""
    R = T_world_mount[:3, :3] @ _rot_y(encoder_rad)
    d_scanner = np.column_stack([np.cos(scan_angles_rad), np.sin(scan_angles_rad), np.zeros(len(scan_angles_rad))])
    return d_scanner @ R.T


def ranges_to_points(
    ranges_m: np.ndarray, scan_angles_rad: np.ndarray, encoder_rad: float, T_world_mount: np.ndarray
) -> np.ndarray:
    """points_world : (m, 3) float64 of one scan line; beams without an echo (NaN range) are dropped.

    ranges_m : (n_beams,) metres along each beam; scan_angles_rad : (n_beams,);
    encoder_rad : the shaft angle of the line; T_world_mount : (4, 4).
    """
    r = np.asarray(ranges_m, dtype=np.float64)
    ok = np.isfinite(r)
    d = beam_directions_world(T_world_mount, encoder_rad, np.asarray(scan_angles_rad, dtype=np.float64)[ok])
    return d * r[ok, None] + T_world_mount[:3, 3]


# ------------------------------------------------------------------ ray casting
def _ray_aabb(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(m,) entry distance of rays o + t d (t > 0) into the box [lo, hi]; inf on a miss.

    o : (3,) or (m, 3); d : (m, 3). A ray starting inside gets its exit distance.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - o) * inv
        t2 = (hi - o) * inv
    # d == 0 along an axis: the ray is inside that slab for all t, or never.
    inside = (o >= lo) & (o <= hi)
    zero = d == 0.0
    tmin_ax = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax_ax = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    tmin = tmin_ax.max(axis=1)
    tmax = tmax_ax.min(axis=1)
    hit = (tmax >= tmin) & (tmax > _EPS)
    t = np.where(tmin > _EPS, tmin, tmax)
    return np.where(hit, t, np.inf)


@dataclass(frozen=True)
class Plane:
    """The plane n . x = offset_m (n unit, world frame); hit from either side."""

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset_m: float = 0.0

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        n = np.asarray(self.normal, dtype=np.float64)
        den = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.offset_m - o @ n) / den
        return np.where((np.abs(den) > _EPS) & (t > _EPS), t, np.inf)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box [lo_m, hi_m], world frame."""

    lo_m: tuple[float, float, float]
    hi_m: tuple[float, float, float]

    @classmethod
    def of(cls, box: BoxObstacle) -> "Box":
        return cls(tuple(box.lo), tuple(box.hi))  # type: ignore[arg-type]

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        return _ray_aabb(o, d, np.asarray(self.lo_m, dtype=np.float64), np.asarray(self.hi_m, dtype=np.float64))


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh posed in the world: triangles_local (k, 3, 3), metres, T_world_local (4, 4)."""

    triangles_local: np.ndarray
    T_world_local: np.ndarray
    _lo: np.ndarray = field(init=False, repr=False)
    _hi: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        tri = np.asarray(self.triangles_local, dtype=np.float64).reshape(-1, 3, 3)
        object.__setattr__(self, "triangles_local", tri)
        object.__setattr__(self, "_lo", tri.reshape(-1, 3).min(axis=0) - 1e-6)
        object.__setattr__(self, "_hi", tri.reshape(-1, 3).max(axis=0) + 1e-6)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        R, p = self.T_world_local[:3, :3], self.T_world_local[:3, 3]
        o_l = (np.broadcast_to(o, d.shape) - p) @ R  # R^T (o - p), row-wise
        d_l = d @ R
        out = np.full(len(d), np.inf)
        cand = np.flatnonzero(np.isfinite(_ray_aabb(o_l, d_l, self._lo, self._hi)))
        if not len(cand):
            return out
        oc, dc = o_l[cand], d_l[cand]
        v0, e1, e2 = self.triangles_local[:, 0], self.triangles_local[:, 1] - self.triangles_local[:, 0], \
            self.triangles_local[:, 2] - self.triangles_local[:, 0]
        # Moller-Trumbore, (rays, triangles) at once; the candidates are few.
        pvec = np.cross(dc[:, None, :], e2[None, :, :])
        det = np.einsum("rtk,tk->rt", pvec, e1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = oc[:, None, :] - v0[None, :, :]
        u = np.einsum("rtk,rtk->rt", tvec, pvec) * inv
        qvec = np.cross(tvec, e1[None, :, :])
        v = np.einsum("rk,rtk->rt", dc, qvec) * inv
        t = np.einsum("tk,rtk->rt", e2, qvec) * inv
        hit = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > _EPS)
        out[cand] = np.where(hit, t, np.inf).min(axis=1)
        return out


class RayCaster:
    """First-hit distances of rays against a set of Plane / Box / Mesh primitives."""

    def __init__(self, primitives: Sequence[Plane | Box | Mesh]) -> None:
        self.primitives = tuple(primitives)

    def cast(self, origin_world: np.ndarray, dirs_world: np.ndarray, *, chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
        """(t, hit_index): (m,) first-hit distance along each unit ray (inf = none) and the primitive hit (-1 = none).

        origin_world : (3,) common origin; dirs_world : (m, 3) unit directions.
        """
        o = np.asarray(origin_world, dtype=np.float64)
        d = np.asarray(dirs_world, dtype=np.float64)
        t = np.full(len(d), np.inf)
        which = np.full(len(d), -1, dtype=np.int64)
        for s in range(0, len(d), chunk):
            dc = d[s : s + chunk]
            best = t[s : s + chunk]
            wb = which[s : s + chunk]
            for k, prim in enumerate(self.primitives):
                tk = prim.intersect(o, dc)
                closer = tk < best
                best[closer] = tk[closer]
                wb[closer] = k
        return t, which


# ------------------------------------------------------------------ the world the scanner sees
#: A crane pose out of the scanner's field of view for the environment scan:
#: slewed back over the base, boom raised, jib folded (rad, rad, rad, m).
PARKED_Q = (math.radians(150.0), 0.6, -1.6, 0.0)


@dataclass(frozen=True, eq=False)
class SimWorld:
    """True geometry: a floor plane, boxes standing on it, and optionally the crane.

    floor_z_m : floor height (world z). boxes : BoxObstacle list (world frame).
    crane : the robot model whose link meshes (meshes.link_mesh) are cast at
        joint state ``crane_q`` ((dof,) rad / m; a callable t_s -> q for a moving
        crane), or None for no crane.
    """

    floor_z_m: float = 0.0
    boxes: tuple[BoxObstacle, ...] = (BoxObstacle(),)
    crane: CraneModel | None = DEFAULT_CRANE
    crane_q: Sequence[float] | Callable[[float], Sequence[float]] = PARKED_Q

    def q_at(self, t_s: float) -> np.ndarray | None:
        if self.crane is None:
            return None
        q = self.crane_q(t_s) if callable(self.crane_q) else self.crane_q
        return np.asarray(q, dtype=np.float64)

    def with_boxes(self, *boxes: BoxObstacle) -> "SimWorld":
        return replace(self, boxes=tuple(boxes))

    def caster(self, q: np.ndarray | None) -> RayCaster:
        prims: list[Plane | Box | Mesh] = [Plane((0.0, 0.0, 1.0), self.floor_z_m)]
        prims += [Box.of(b) for b in self.boxes]
        if self.crane is not None and q is not None:
            poses = link_poses(self.crane, q)
            for link, tris in _link_triangles(self.crane).items():
                prims.append(Mesh(tris, poses[link]))
        return RayCaster(prims)


_TRI_CACHE: dict[int, dict[str, np.ndarray]] = {}


def _link_triangles(model: CraneModel) -> dict[str, np.ndarray]:
    """link -> (k, 3, 3) triangles of its mesh in its link frame (cached per model)."""
    key = id(model)
    got = _TRI_CACHE.get(key)
    if got is None:
        from clearance.server.model.meshes import link_mesh

        got = {link: np.asarray(link_mesh(model, link).triangles, dtype=np.float64) for link in model.link_names}
        _TRI_CACHE[key] = got
    return got


# ------------------------------------------------------------------ the scanner
@dataclass(frozen=True, eq=False)
class ScanLine:
    """One scan line as the scanner reports it.

    index : line number within its sweep; t_s : time stamp, seconds.
    encoder_rad : shaft angle (absolute encoder); ranges_m : (n_beams,) float32,
        metres, NaN = no echo; the beams are at ``ScannerParams.scan_angles_rad``.
    q : (dof,) the crane's joint state at t_s (for the self-filter), or None.
    """

    index: int
    t_s: float
    encoder_rad: float
    ranges_m: np.ndarray
    q: np.ndarray | None = None

    def points_world(self, params: ScannerParams) -> np.ndarray:
        """(m, 3) float64 Cartesian points of the echoes, world frame."""
        return ranges_to_points(self.ranges_m, params.scan_angles_rad, self.encoder_rad, params.T_world_mount)


class SimulatedScanner:
    """Generates scan lines of a ScannerParams scanner looking at a SimWorld.

    rng : seeded generator for the range noise (seed it for reproducible sweeps).
    """

    def __init__(self, params: ScannerParams = ScannerParams(), world: SimWorld = SimWorld(), seed: int = 0) -> None:
        self.params = params
        self.world = world
        self.rng = np.random.default_rng(seed)
        self._angles = params.scan_angles_rad

    def line(self, index: int, encoder_rad: float, t_s: float) -> ScanLine:
        """One scan line at ``encoder_rad`` and time ``t_s`` (the world as it is then)."""
        p = self.params
        q = self.world.q_at(t_s)
        T = p.T_world_mount
        d = beam_directions_world(T, encoder_rad, self._angles)
        t, _ = self.world.caster(q).cast(T[:3, 3], d)
        return ScanLine(index, t_s, encoder_rad, self._ranges(t), q)

    def _ranges(self, t: np.ndarray) -> np.ndarray:
        p = self.params
        r = t + self.rng.normal(0.0, p.range_noise_m, size=t.shape) if p.range_noise_m > 0 else t.copy()
        r[~((t >= p.range_min_m) & (t <= p.range_max_m))] = np.nan
        return r.astype(np.float32)

    def encoder_angles(self, *, reverse: bool = False) -> np.ndarray:
        """(n_lines,) encoder angles of one sweep (start -> end, or back when reverse)."""
        p = self.params
        sgn = 1.0 if p.encoder_end_rad >= p.encoder_start_rad else -1.0
        a = p.encoder_start_rad + sgn * p.encoder_step_rad * np.arange(p.n_lines)
        return a[::-1] if reverse else a

    def sweep(self, t0_s: float = 0.0, *, reverse: bool = False) -> Iterator[ScanLine]:
        """The lines of one sweep, in scan order (a generator: stream them one by one)."""
        dt = 1.0 / self.params.scan_rate_hz
        for i, enc in enumerate(self.encoder_angles(reverse=reverse)):
            yield self.line(i, float(enc), t0_s + i * dt)

    def sweep_points(self, t0_s: float = 0.0) -> np.ndarray:
        """points_world : (m, 3) float64 of a whole sweep in one batched cast (crane fixed at t0_s)."""
        p = self.params
        T = p.T_world_mount
        enc = self.encoder_angles()
        d = np.concatenate([beam_directions_world(T, float(e), self._angles) for e in enc])
        t, _ = self.world.caster(self.world.q_at(t0_s)).cast(T[:3, 3], d)
        r = self._ranges(t).astype(np.float64)
        ok = np.isfinite(r)
        return d[ok] * r[ok, None] + T[:3, 3]


# ------------------------------------------------------------------ the demo's environment cloud
@dataclass(frozen=True, eq=False)
class SimulationParams:
    """Everything simulated_environment_cloud needs: scanner, world, processing.

    crop : cloudproc.Crop (None = the paper's working area); spacing_m : the
    downsampling's minimum spacing (the paper's 3 cm); self_padding_m : padding
    of the crane's self-filter boxes.
    """

    scanner: ScannerParams = ScannerParams()
    world: SimWorld = SimWorld()
    crop: object = None
    spacing_m: float = 0.03
    self_padding_m: float = 0.10


def simulated_environment_cloud(scene_or_params: object = None, seed: int = 0) -> np.ndarray:
    """points_world : (n, 3) float64, metres: one simulated full sweep, cropped, self-filtered, downsampled.

    scene_or_params : None (the paper's set-up), a SimulationParams, or a loaded
    scene (clearance.server.scene.Scene: its first robot is the crane in the
    scan, parked at PARKED_Q). seed : the range noise. The occluded regions
    (the box's back and far side, the floor behind it) have no points. The
    paper's set-up gives about 4000 points at 3 cm (a guaranteed minimum
    spacing packs fewer points than a 3 cm grid)
    in about 0.3-0.4 s (ray casting is 0.3 s of it).
    """
    from clearance.server.scan.cloudproc import Crop, SelfFilter, process_points

    if scene_or_params is None:
        sp = SimulationParams()
    elif isinstance(scene_or_params, SimulationParams):
        sp = scene_or_params
    elif hasattr(scene_or_params, "robots"):
        robots = list(getattr(scene_or_params, "robots").values())
        sp = SimulationParams(world=replace(SimWorld(), crane=robots[0] if robots else None))
    else:
        raise InvalidInput(f"scene_or_params: expected None, a SimulationParams or a Scene, got {type(scene_or_params).__name__}")
    scanner = SimulatedScanner(sp.scanner, sp.world, seed)
    pts = scanner.sweep_points()
    q = sp.world.q_at(0.0)
    sf = SelfFilter(sp.world.crane, padding_m=sp.self_padding_m) if sp.world.crane is not None else None
    return process_points(pts, crop=sp.crop if sp.crop is not None else Crop(), spacing_m=sp.spacing_m,
                          self_filter=sf, q=q)


# ------------------------------------------------------------------ scan lines on the wire
def scan_line_message(line: ScanLine, params: ScannerParams, robot: str | None = None) -> ScanLineMessage:
    """The wire message of one scan line (its joint state goes with it when ``robot`` is named)."""
    q = None if (robot is None or line.q is None) else tuple(float(x) for x in line.q)
    return ScanLineMessage(line.t_s, line.encoder_rad, np.asarray(line.ranges_m, dtype=np.float32), params.scan_min_rad,
                           params.scan_step_rad, params.T_world_mount, robot if q is not None else None, q)


def message_points_world(msg: ScanLineMessage) -> np.ndarray:
    """(m, 3) float64 world points of a scan-line message's echoes (or its points_world)."""
    if msg.points_world is not None:
        return np.asarray(msg.points_world, dtype=np.float64)
    angles = msg.scan_min_rad + msg.scan_step_rad * np.arange(len(msg.ranges_m))
    return ranges_to_points(msg.ranges_m, angles, msg.encoder_rad, msg.T_world_mount)
