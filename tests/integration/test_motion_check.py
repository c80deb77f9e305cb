"""Certified motion checks over real Zenoh (key ``.../motion_check``): the crane of the paper scene
and the 7-DOF arm of the table scene (a URDF robot), each verdict held against brute force at
dense samples of the segment (scipy's exact nearest-neighbour search on the scene's clouds,
loaded in this process), and bad requests answered with the field that is wrong."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest
from integration.conftest import Daemon, wait_for_server
from scipy.spatial import cKDTree

from clearance.client.client import Client
from clearance.client.errors import ServerError
from clearance.proto import keys
from clearance.server.bench.trajectories import random_configurations
from clearance.server.scene import load_scene, resolve_scene_path

pytestmark = pytest.mark.timeout(300)

DENSE = 100  # samples per segment for the oracle


class BruteOracle:
    """Exact pair distances of a scene at a robot configuration, from the scene file itself."""

    def __init__(self, scene, robot: str) -> None:
        self.scene, self.robot = scene, robot
        self.trees = {n: cKDTree(c.points_local) for n, c in scene.clouds.items()}
        # each cloud's enclosing sphere (centre (3,) in its frame, radius): the depth's whole-cloud quick reject
        self.spheres = {}
        for n, c in scene.clouds.items():
            centre = (c.points_local.min(axis=0) + c.points_local.max(axis=0)) / 2.0
            self.spheres[n] = centre, float(np.linalg.norm(c.points_local - centre, axis=1).max())

    def distance(self, q: np.ndarray, a: str, b: str, within_m: float = np.inf) -> float:
        """The pair's exact signed distance at q; with ``within_m``, exact when it is <= within_m and +inf for any
        distance beyond (the nearest-neighbour search bounded there prunes every point farther away)."""
        return self._signed(self._world(q), a, b, within_m)

    def _world(self, q: np.ndarray) -> tuple[dict, dict]:
        """(poses, every cloud's world points (n, 3)) at q, posed once for all the pairs."""
        poses = self.scene.poses_from_joints(self.robot, q)
        world = {}
        for name, cloud in self.scene.clouds.items():
            T = poses.get(name)
            world[name] = cloud.points_local if T is None else cloud.points_local @ T[:3, :3].T + T[:3, 3]
        return poses, world

    def _signed(self, posed: tuple[dict, dict], a: str, b: str, within_m: float) -> float:
        poses, world = posed
        # a side's points inside the other's closed solid: penetrating, -depth of the deepest (the server's signed
        # distance; Solid.depth is held against coal in tests/server/engine/test_penetration.py)
        depth = max(self._depth(world[a], a, b, poses), self._depth(world[b], b, a, poses))
        if depth > 0.0:
            return -depth
        if b in poses and a not in poses:  # query the moving side against the static side's tree
            a, b = b, a
        T = poses.get(b)  # both move: a's points in b's frame, against the tree of b's own (rigid: same distances)
        points = world[a] if T is None else (world[a] - T[:3, 3]) @ T[:3, :3]
        return float(self.trees[b].query(points, distance_upper_bound=within_m)[0].min())

    def _depth(self, points_world: np.ndarray, cloud: str, name: str, poses) -> float:
        """How deep the deepest of points_world (n, 3) (cloud ``cloud``'s) lies inside cloud ``name``'s solid
        (0: none inside)."""
        solid = self.scene.clouds[name].solid
        if solid is None:
            return 0.0
        # a point outside every part's enclosing sphere (the part records' centre and radius) is outside every
        # part, depth 0: a cloud whose enclosing sphere meets none of them has none inside, and of the others
        # only the points in a part's sphere are given to Solid.depth (the same maximum, a fraction of the points)
        centres, radii = solid.parts[:, 16:19], solid.parts[:, 19]  # in name's frame
        T_world_name, T_world_cloud = poses.get(name, np.eye(4)), poses.get(cloud, np.eye(4))
        T_cloud_name = np.linalg.inv(T_world_cloud) @ T_world_name
        c, r = self.spheres[cloud]
        centres_cloud = centres @ T_cloud_name[:3, :3].T + T_cloud_name[:3, 3]
        if (np.linalg.norm(centres_cloud - c, axis=1) > radii + r).all():
            return 0.0
        near = np.unique(np.concatenate([  # the cloud's tree finds the points in each part's sphere
            self.trees[cloud].query_ball_point(ck, rk * (1.0 + 1e-12), return_sorted=False)
            for ck, rk in zip(centres_cloud, radii)]).astype(np.intp))
        if len(near) == 0:
            return 0.0
        local = (points_world[near] - T_world_name[:3, 3]) @ T_world_name[:3, :3]
        return float(solid.depth(local)[0].max(initial=0.0))

    def clearances(self, q0, q1, pairs) -> tuple[np.ndarray, np.ndarray]:
        """(t (DENSE + 1,), (DENSE + 1, m) distance - margin) along the segment, +inf where a pair is farther
        than its margin: the verdicts are held against the sign only, and the search bounded just above the margin
        (exact inside it) skips the metres-wide balls an unbounded search walks in the crane's lattice ground cloud
        (the crane's test on a 2-core machine: 89 s -> 5 s)."""
        t = np.linspace(0.0, 1.0, DENSE + 1)
        c = np.empty((len(t), len(pairs)))
        for i, s in enumerate(t):
            posed = self._world(q0 + s * (q1 - q0))
            c[i] = [self._signed(posed, a, b, within_m=m * (1.0 + 1e-9) + 1e-12) - m for a, b, m in pairs]
        return t, c


def _check_against_brute(c: Client, oracle: BruteOracle, robot: str, Q: np.ndarray, margins: dict) -> set[str]:
    """Each consecutive pair of Q a segment: the server's verdict against the oracle's samples."""
    pairs = [(a, b, m) for (a, b), m in margins.items()]
    seen: set[str] = set()
    log = []
    for i in range(0, len(Q) - 1, 2):
        q0, q1 = Q[i], Q[i + 1]
        r = c.motion_check(robot, q0, q1)
        seen.add(r.status)
        log.append(f"{r.status} ({r.evaluations} evaluations, {r.server_s * 1e3:.1f} ms)")
        t, clear = oracle.clearances(q0, q1, pairs)
        assert r.evaluations >= len(pairs)
        if r.status == "safe":
            assert (clear > 0).all(), f"segment {i}: called safe, brute force finds a pair within its margin " \
                                      f"at t = {t[(clear <= 0).any(axis=1)][0]}"
        elif r.status == "unsafe":
            a, b = r.pair
            d = oracle.distance(q0 + r.t_unsafe * (q1 - q0), a, b)
            m = margins.get((a, b), margins.get((b, a)))
            # a penetrating pair (a link inside another's solid) answers -depth, which the point distances
            # cannot show: then the server's distance is <= 0 and the points are within the margin
            assert d <= m and (abs(d - r.distance_m) <= 1e-9 or r.distance_m <= 0.0), (d, r)
            if r.t_undecided is None:  # every t before the violation is proven clear
                assert (clear[t < r.t_unsafe - 1e-12] > 0).all()
        else:
            assert r.status == "undecided" and r.t_undecided is not None
    print(f"\n{robot}: " + "; ".join(log))
    return seen


def test_crane_segments_are_held_against_brute_force(daemon_factory, client_factory):
    d = daemon_factory()  # the paper scene: the crane and its 6 pairs
    c = client_factory(d)
    scene = load_scene(None)
    margins = {(p.a, p.b): p.margin_m for p in c.objects().pairs}
    Q = random_configurations(scene.robots["crane"], 24, seed=5)
    seen = _check_against_brute(c, BruteOracle(scene, "crane"), "crane", Q, margins)
    assert {"safe", "unsafe"} <= seen, seen  # both verdicts exercised
    # the reply names what it checked: by default every monitored pair (the crane poses all its clouds)
    assert {frozenset(p) for p in c.motion_check("crane", Q[0], Q[1]).pairs} == {frozenset(k) for k in margins}
    # a joint-name map for q, a pair subset named the other way round, a margin of the request's own
    names = scene.robots["crane"].joint_names
    r = c.motion_check("crane", dict(zip(names, Q[0].tolist())), dict(zip(names, Q[1].tolist())),
                       pairs=[(b, a) for a, b in list(margins)[:2]], margin_m=0.0)
    assert r.status in ("safe", "unsafe", "undecided") and r.evaluations >= 2
    assert r.pairs == tuple((b, a) for a, b in list(margins)[:2])  # as asked, in the request's order
    assert d.alive


def test_the_arm_at_the_table_a_urdf_robot(tmp_path):
    scene_path = resolve_scene_path("iiwa_table")
    # the server samples the link clouds and the self pairs at start (cached after the first)
    d = Daemon(tmp_path / "arm.log", "--scene", scene_path).start(timeout_s=180.0)
    try:
        with Client.open(d.transport(), scene=d.scene, timeout_s=5.0) as c:
            wait_for_server(c)
            scene = load_scene(scene_path)
            margins = {(p.a, p.b): p.margin_m for p in c.objects().pairs}
            robot = scene.robots["iiwa"]
            lo, hi = robot.tree.sampling_bounds()
            rng = np.random.default_rng(8)
            # short segments around a ready posture (a planner's local steps) and long random ones
            ready = np.radians([0.0, 30.0, 0.0, -80.0, 0.0, 70.0, 0.0])
            local = [np.clip(ready + rng.normal(scale=s, size=7), lo, hi) for s in (0.3, 0.3, 0.6, 0.6, 0.9, 0.9)]
            wide = [lo + rng.random(7) * (hi - lo) for _ in range(6)]
            seen = _check_against_brute(c, BruteOracle(scene, "iiwa"), "iiwa", np.array(local + wide), margins)
            assert "unsafe" in seen or "safe" in seen, seen
    finally:
        d.stop()


def test_bad_motion_checks_name_the_field(daemon_factory, client_factory):
    d = daemon_factory()
    c = client_factory(d)
    q = np.zeros(4)
    q[2] = 0.3  # inside every limit of the crane (the telescope's too)
    q = [0.0, 0.0, 0.3, 0.0]  # inside every limit of the crane (the telescope's too)
    key = keys.motion_check(d.scene)

    def raw(body) -> tuple[str, str]:
        payload = body if isinstance(body, bytes) else msgpack.packb(body)
        (rep,) = list(c.session.get(key, payload=payload, encoding="application/msgpack", timeout=10.0))
        assert rep.err is not None, body
        err = msgpack.unpackb(rep.err.payload.to_bytes())
        return err["code"], err["message"]

    cases = [  # raw requests: the server's own checks (the Client checks the same fields before sending)
        ({"robot": "crane", "q0": q[:3], "q1": q}, "invalid_argument", "q0: q of robot 'crane': expected shape (4,)"),
        ({"robot": "crane", "q0": q, "q1": [0.0, 0.0, 0.3, 9.0]}, "invalid_argument", "q1: joint"),
        ({"robot": "crane", "q0": q, "q1": q, "resolution": 0.0}, "invalid_argument", "resolution"),
        ({"robot": "crane", "q0": q, "q1": q, "max_evaluations": 0}, "invalid_argument", "max_evaluations"),
        ({"robot": "crane", "q0": q, "q1": q, "pairs": [["nope", "env"]]}, "not_found", "nope"),
        ({"robot": "kuka", "q0": q, "q1": q}, "not_found", "kuka"),
        ({"robot": "crane", "q0": {"slew": 0.0}, "q1": q}, "invalid_argument", "missing joints"),
        ({"robot": "crane", "q0": q}, "invalid_argument", "missing field 'q1'"),
        (b"\x01", "decode_error", "expected"),
    ]
    for body, code, words in cases:
        got_code, message = raw(body)
        assert got_code == code and words in message, (body, got_code, message)
    with pytest.raises(ValueError, match="resolution"):  # the Client refuses it before sending
        c.motion_check("crane", q, q, resolution=0.0)
    # a request over the limit of evaluations: one of the two answers, never a hang
    Q = random_configurations(load_scene(None).robots["crane"], 2, seed=1)
    with pytest.raises(ServerError, match="evaluations"):
        c.motion_check("crane", Q[0], Q[1], max_evaluations=3, resolution=1e-6)
    assert d.alive
