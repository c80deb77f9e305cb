"""The compiled distance hot path (server/service/hotpath.py, server/native/wire.c) against the Python path.

The Python path (DistanceRequest.decode -> engine.query -> DistanceReply.from_table ->
msgpack) is the oracle: for every request the hot path answers, its reply
must be byte-equal to the Python path's (timings aside); every other request
must come back None, so the Python path answers it with its own error. Brute
force checks the distances themselves.
"""
from __future__ import annotations

import math
import os
import time

import msgpack
import numpy as np
import pytest
from helpers import random_pose

from clearance.proto import codec
from clearance.proto.messages import DistanceReply, DistanceRequest, PairResult
from clearance.server.engine import DistanceEngine, PairSpec
from clearance.server.native import _native
from clearance.server.service import hotpath
from clearance.server.service.handlers import Service

M = codec.MSGPACK


def _engine(n_links: int = 3, *, long_names: bool = False, seed: int = 0, range_m: float = 1.0) -> DistanceEngine:
    """n_links moving clouds each paired with a world-frame environment, plus one
    unpaired moving cloud ("spare")."""
    rng = np.random.default_rng(seed)
    e = DistanceEngine(range_m=range_m)
    e.put_cloud("environment", np.c_[rng.uniform(-2, 2, (400, 2)), rng.uniform(-0.1, 0.1, 400)])
    names = []
    for i in range(n_links):
        name = (f"link_{i}_" + "x" * 40) if long_names else f"link{i}"
        e.put_cloud(name, rng.normal(size=(60, 3)) * 0.15, frame=name)
        names.append(name)
    e.put_cloud("spare", rng.normal(size=(10, 3)), frame="spare")
    pairs = [PairSpec(n, "environment", 0.05 + 0.01 * i) for i, n in enumerate(names)]
    pairs += [PairSpec(names[i], names[i + 1], 0.02) for i in range(n_links - 1)]
    e.set_pairs(pairs)
    return e


def _poses(e: DistanceEngine, rng: np.random.Generator, scale: float = 0.6) -> dict[str, np.ndarray]:
    return {n: random_pose(rng, scale) for n, c in e.state.clouds.items() if not c.is_static}


def _python_reply(e: DistanceEngine, data: bytes, compute_s: float, server_s: float) -> bytes:
    """The Python path's reply bytes, with the timings the hot path reported."""
    req = DistanceRequest.decode(data, M)
    res = e.query(req.pose_matrices())
    return DistanceReply.from_table(res.specs, res.table, res.scene_version, compute_s, res.method, server_s).encode(M)


def _check_equal(e: DistanceEngine, data: bytes) -> dict:
    got = hotpath.reply(e, data, time.perf_counter())
    assert got is not None, "the hot path refused a request of the common shape"
    d = msgpack.unpackb(got)
    assert got == _python_reply(e, data, d["compute_s"], d["server_s"])
    return d


@pytest.mark.parametrize("n_links, long_names", [(3, False), (2, True), (20, False), (40, False)])
def test_replies_are_byte_equal_to_the_python_path(n_links, long_names):
    # 20 links: 39 pairs (array16 pair list); 40 links: more posed clouds and
    # pairs than the C stack scratch holds (heap path); long names: str8
    e = _engine(n_links, long_names=long_names)
    rng = np.random.default_rng(n_links)
    clear = near = 0
    for k in range(60):
        scale = 0.3 if k % 3 else 3.0  # some far apart: clear pairs (inf, NaN points)
        d = _check_equal(e, DistanceRequest(_poses(e, rng, scale)).encode())
        clear += sum(math.isinf(p["distance_m"]) for p in d["pairs"])
        near += sum(p["within_margin"] for p in d["pairs"])
    assert clear > 0 and near > 0  # both kinds of rows were written


def test_distances_equal_brute_force():
    e = _engine(3)
    rng = np.random.default_rng(5)
    for _ in range(30):
        poses = _poses(e, rng, 0.4)
        d = msgpack.unpackb(hotpath.reply(e, DistanceRequest(poses).encode(), time.perf_counter()))
        ref = e.query(poses, method="brute")
        got = np.array([p["distance_m"] for p in d["pairs"]])
        want = np.array([p.distance_m for p in ref.pairs])
        assert np.array_equal(np.isinf(got), np.isinf(want))
        fin = np.isfinite(want)
        np.testing.assert_allclose(got[fin], want[fin], rtol=0, atol=1e-12)
        assert d["min_distance_m"] == min(got)


@pytest.mark.parametrize("version_bumps", [0, 130, 300])
def test_scene_versions_of_every_width_are_written_as_msgpack_does(version_bumps):
    e = _engine(2)
    pts = e.state.clouds["spare"].points_local
    for _ in range(version_bumps):  # versions past 127 (uint8) and 255 (uint16)
        e.put_cloud("spare", pts, frame="spare")
    d = _check_equal(e, DistanceRequest(_poses(e, np.random.default_rng(1))).encode())
    assert d["scene_version"] == e.state.version


def test_a_replaced_cloud_is_answered_from_the_new_snapshot():
    e = _engine(2)
    poses = {n: np.eye(4) for n in ("link0", "link1", "spare")}
    data = DistanceRequest(poses).encode()
    before = msgpack.unpackb(hotpath.reply(e, data, time.perf_counter()))
    e.put_cloud("link0", np.array([[0.0, 0.0, 5.0]]), frame="link0")  # far above everything
    after = _check_equal(e, data)
    assert after["scene_version"] == before["scene_version"] + 1
    assert math.isinf(after["pairs"][0]["distance_m"]) and not math.isinf(before["pairs"][0]["distance_m"])


def test_hints_are_shared_with_the_engine_plan():
    e = _engine(2)
    poses = {n: np.eye(4) for n in ("link0", "link1")}
    hotpath.reply(e, DistanceRequest(poses).encode(), time.perf_counter())
    st = e.state
    assert (st.plan(st.pairs).hints >= 0).any()  # the warm starts the Python path will use


def _raw(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _pose_map(T=None, **over):
    m = codec.array_to_wire(np.eye(4) if T is None else T, M)
    m.update(over)
    return {"T": m}


def _base() -> dict:
    return {n: _pose_map() for n in ("link0", "link1")}


FALLBACKS = {
    "json": None,  # handled below
    "robot and q": {"poses": {}, "robot": "crane", "q": [0.0]},
    "pairs": {"poses": _base(), "pairs": [["link0", "environment"]]},
    "margin_m": {"poses": _base(), "margin_m": 0.2},
    "exact": {"poses": _base(), "exact": True},
    "method": {"poses": _base(), "method": "fast"},
    "missing pose": {"poses": {"link0": _pose_map()}},
    "world-frame cloud posed": {"poses": {**_base(), "environment": _pose_map()}},
    "unknown name": {"poses": {**_base(), "nope": _pose_map()}},
    "not rigid": {"poses": {"link0": _pose_map(np.diag([2.0, 1, 1, 1])), "link1": _pose_map()}},
    "NaN": {"poses": {"link0": _pose_map(np.full((4, 4), np.nan)), "link1": _pose_map()}},
    "too far": {"poses": {"link0": _pose_map(np.array([[1, 0, 0, 1e7], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])),
                          "link1": _pose_map()}},
    "float32": {"poses": {"link0": _pose_map(np.eye(4, dtype=np.float32)), "link1": _pose_map()}},
    "shape 16": {"poses": {"link0": _pose_map(shape=[16]), "link1": _pose_map()}},
    "short data": {"poses": {"link0": _pose_map(data=bytes(127)), "link1": _pose_map()}},
    "extra array key": {"poses": {"link0": _pose_map(order="C"), "link1": _pose_map()}},
    "pose as lists": {"poses": {"link0": {"T": np.eye(4).tolist()}, "link1": _pose_map()}},
    "quaternion": {"poses": {"link0": {"quat_xyzw": [0, 0, 0, 1], "t": [0, 0, 0]}, "link1": _pose_map()}},
    "poses not a map": {"poses": [1, 2]},
    "not a map": [1, 2, 3],
    "no poses": {},
}


@pytest.mark.parametrize("case", sorted(FALLBACKS))
def test_other_requests_fall_back_to_the_python_path(case):
    e = _engine(2)
    svc = Service(e, scene_name="t")
    if case == "json":
        assert svc.distance_hot(DistanceRequest({"link0": np.eye(4), "link1": np.eye(4)}).encode(codec.JSON),
                                codec.JSON, time.perf_counter()) is None
        return
    data = _raw(FALLBACKS[case])
    assert hotpath.reply(e, data, time.perf_counter()) is None
    assert svc.distance_hot(data, M, time.perf_counter()) is None
    # ... and the Python path answers it as before: a result or a coded error
    rep = svc.handle("distance", "k", data, M)
    good = {"pairs", "margin_m", "exact", "method", "pose as lists", "quaternion", "float32", "shape 16",
            "extra array key", "world-frame cloud posed"}  # a world-frame cloud's pose is used
    assert rep.ok == (case in good), (case, rep)


def test_unused_moving_clouds_may_be_posed_and_are_ignored():
    e = _engine(2)
    poses = {"link0": np.eye(4), "link1": np.eye(4), "spare": np.diag([3.0, 1, 1, 1])}  # ignored, like Python
    d = _check_equal(e, DistanceRequest(poses).encode())
    assert len(d["pairs"]) == 3


def test_duplicate_names_and_trailing_bytes_fall_back():
    e = _engine(2)
    good = _raw({"poses": _base()})
    assert hotpath.reply(e, good, time.perf_counter()) is not None
    assert hotpath.reply(e, good + b"\x00", time.perf_counter()) is None  # msgpack: extra data
    one = _raw(_pose_map())
    dup = b"\x81\xa5poses\x83" + _raw("link0") + one + _raw("link1") + one + _raw("link0") + one
    assert hotpath.reply(e, dup, time.perf_counter()) is None
    for nonbytes in (bytearray(good), memoryview(good)):
        assert hotpath.reply(e, nonbytes, time.perf_counter()) is None


def _mutations(good: bytes, *, seed: int, count: int, max_flips: int):
    """``count`` copies of ``good`` with 1..max_flips random bytes replaced (seeded)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        b = bytearray(good)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, max_flips + 1))):
            b[i] = int(rng.integers(0, 256))
        yield bytes(b)


def _refused_or_answered_like_python(svc: Service, good: bytes, same, *, seed: int, count: int, max_flips: int) -> int:
    """No crash on any prefix of ``good`` (all refused); each mutation refused (None) or
    answered as the Python path answers it (``same(data, python_reply, hot_reply)``).
    Returns how many mutations the hot path answered."""
    for n in range(len(good)):
        assert svc.distance_hot(good[:n], M, time.perf_counter()) is None
    answered = 0
    for data in _mutations(good, seed=seed, count=count, max_flips=max_flips):
        got = svc.distance_hot(data, M, time.perf_counter())
        if got is None:
            continue
        answered += 1
        rep = svc.handle("distance", "k", data, M)
        assert rep.ok, f"hot path answered a request the Python path refuses: {rep}"
        same(data, rep.payload, got)
    return answered


def test_every_truncation_and_byte_flip_is_refused_or_answered_like_python():
    e = _engine(2)
    good = DistanceRequest({"link0": np.eye(4), "link1": random_pose(np.random.default_rng(2), 0.3)}).encode()

    def byte_equal(data, _py, got):
        d = msgpack.unpackb(got)
        assert got == _python_reply(e, data, d["compute_s"], d["server_s"])

    answered = _refused_or_answered_like_python(Service(e, scene_name="t"), good, byte_equal, seed=3, count=3000,
                                                max_flips=3)
    assert answered > 100  # flips inside the pose data still parse (and mostly fail the rigid check)


def test_wireplan_constructor_checks_its_arguments():
    e = _engine(2)
    st = e.state
    plan = st.plan(st.pairs)
    trees = _native.Tree(np.zeros((1, 3)))
    args = [("link0",), (), [trees], [trees], [0], [1], [1.0], plan.hints[:1], [0.1], ["a"], ["b"], 0, "fast", 1e-6, 1e6]
    _native.WirePlan(*args)  # valid
    bad = list(args)
    bad[5] = [5]  # slot beyond the identity
    with pytest.raises(ValueError, match="pose slot"):
        _native.WirePlan(*bad)
    bad = list(args)
    bad[3] = ["not a tree"]
    with pytest.raises(TypeError, match="Tree"):
        _native.WirePlan(*bad)
    bad = list(args)
    bad[8] = [0.1, 0.2]
    with pytest.raises(ValueError, match="one per pair"):
        _native.WirePlan(*bad)


# ------------------------------------------------------------------ joint requests
@pytest.fixture(scope="module")
def paper():
    from clearance.server.scene import load_scene

    scene = load_scene(None)
    return scene, DistanceEngine.of_scene(scene)


def _assert_same_answer(py: dict, c: dict) -> None:
    """The same reply, timings aside: both paths pose the links by the one C forward
    kinematics (server/native/kinematics.c), so even joint requests are byte-equal."""
    py, c = dict(py), dict(c)
    for d in (py, c):
        d.pop("compute_s")
        d.pop("server_s")
    assert msgpack.packb(py) == msgpack.packb(c)


def test_joint_requests_are_answered_by_forward_kinematics_in_c(paper):
    from clearance.server.bench.trajectories import scene_path_joints

    scene, e = paper
    svc = Service(e, scene_name="paper", scene=scene)
    assert hotpath.wire_plan(e, scene).robot == "crane"
    robot, Q = scene_path_joints(scene, 300, 11)
    for q in Q:
        data = DistanceRequest({}, robot, tuple(q)).encode()
        got = svc.distance_hot(data, M, time.perf_counter())
        assert got is not None
        _assert_same_answer(msgpack.unpackb(svc.handle("distance", "k", data, M).payload), msgpack.unpackb(got))
        # and the same as the poses request of the same configuration
        poses = DistanceRequest(scene.poses_from_joints(robot, q)).encode()
        _assert_same_answer(msgpack.unpackb(hotpath.reply(e, poses, time.perf_counter(), scene)), msgpack.unpackb(got))


def test_joint_values_may_be_integers_or_float32(paper):
    scene, e = paper
    svc = Service(e, scene_name="paper", scene=scene)
    ints = msgpack.packb({"robot": "crane", "q": [0, 1, -1, 1]}, use_bin_type=True)
    singles = msgpack.packb({"robot": "crane", "q": [0.1, 0.5, -0.7, 1.2]}, use_bin_type=True, use_single_float=True)
    assert b"\xca" in singles  # float32 on the wire
    for data in (ints, singles):
        got = svc.distance_hot(data, M, time.perf_counter())
        assert got is not None
        _assert_same_answer(msgpack.unpackb(svc.handle("distance", "k", data, M).payload), msgpack.unpackb(got))


JOINT_FALLBACKS = {
    "another robot": {"robot": "other", "q": [0.0] * 4},
    "short q": {"robot": "crane", "q": [0.0] * 3},
    "NaN in q": {"robot": "crane", "q": [0.0, math.nan, 0.0, 0.0]},
    "inf in q": {"robot": "crane", "q": [0.0, math.inf, 0.0, 0.0]},
    "bool in q": {"robot": "crane", "q": [True, 0.0, 0.0, 0.0]},
    "string in q": {"robot": "crane", "q": [0.0, "0.1", 0.0, 0.0]},
    "bytes in q": {"robot": "crane", "q": [0.0, 0.0, b"0.1", 0.0]},
    "'nan' as a string in q": {"robot": "crane", "q": [0.0, 0.0, 0.0, "nan"]},
    "q as an array map": {"robot": "crane", "q": codec.array_to_wire(np.zeros(4), M)},
    "robot without q": {"robot": "crane"},
    "q without robot": {"q": [0.0] * 4},
    "joints and poses": {"robot": "crane", "q": [0.0] * 4, "poses": {"grabber": _pose_map()}},
    "robot not a string": {"robot": 3, "q": [0.0] * 4},
    "telescope out of the world": {"robot": "crane", "q": [0.0, 0.0, 0.0, 2e6]},
}


@pytest.mark.parametrize("case", sorted(JOINT_FALLBACKS))
def test_other_joint_requests_fall_back(paper, case):
    scene, e = paper
    svc = Service(e, scene_name="paper", scene=scene)
    data = _raw(JOINT_FALLBACKS[case])
    assert svc.distance_hot(data, M, time.perf_counter()) is None
    rep = svc.handle("distance", "k", data, M)
    # the Python path takes array maps; every other one is refused (a bool, a string, bytes are
    # not joint values, and the message says which type came at which index)
    assert rep.ok == (case == "q as an array map"), (case, rep)
    wrong_type = {"bool in q": "q[0]: expected a number (int or float), got bool True",
                  "string in q": "q[1]: expected a number (int or float), got str '0.1'",
                  "bytes in q": "q[2]: expected a number (int or float), got bytes b'0.1'",
                  "'nan' as a string in q": "q[3]: expected a number (int or float), got str 'nan'"}
    if case in wrong_type:
        assert msgpack.unpackb(rep.payload)["message"] == wrong_type[case]


def test_joint_requests_pose_the_clouds_attached_now(paper):
    """A joint request poses every cloud of the current snapshot whose frame is "<robot>.<link>": a
    deleted robot cloud is gone from the answer, a cloud put at run time onto a link (a load in the grabber)
    is posed by the joints -- on both paths, byte-equal."""
    from clearance.proto import keys
    from clearance.proto.messages import CloudRequest, Pair

    scene, _ = paper
    q = [0.0, 0.3, -0.3, 1.0]
    data = _raw({"poses": {}, "robot": "crane", "q": q})
    e = DistanceEngine.of_scene(scene)
    svc = Service(e, scene_name="paper", scene=scene)
    assert hotpath.reply(e, data, time.perf_counter()) is None  # no scene: no robot

    def both() -> dict:
        got = svc.distance_hot(data, M, time.perf_counter())
        assert got is not None
        _assert_same_answer(msgpack.unpackb(svc.handle("distance", "k", data, M).payload), msgpack.unpackb(got))
        return msgpack.unpackb(got)

    e.delete_cloud("base")  # no pair names it: the answer is the same without it
    assert len(both()["pairs"]) == len(e.state.pairs)
    load = np.random.default_rng(3).normal(scale=0.05, size=(50, 3)) + [0.0, 0.0, -0.5]
    put = CloudRequest("put", load, "crane.grabber", (Pair("load", "environment", 0.1),)).encode()
    assert svc.handle("cloud", keys.cloud("paper", "load"), put, M).ok
    d = both()
    got = next(p for p in d["pairs"] if p["a"] == "load")
    T = scene.poses_from_joints("crane", q)["grabber"]
    ref = e.query({"load": T}, pairs=[("load", "environment")], method="brute", exact=True).pairs[0]
    assert abs(got["distance_m"] - ref.distance_m) <= 1e-12, (got["distance_m"], ref.distance_m)
    # a frame naming a robot but none of its links is refused, naming the links
    bad = CloudRequest("put", load, "crane.hook").encode()
    rep = svc.handle("cloud", keys.cloud("paper", "hook"), bad, M)
    assert not rep.ok and b"no link 'hook'" in rep.payload and b"grabber" in rep.payload


def test_mutated_joint_requests_are_refused_or_answered_like_python(paper):
    scene, e = paper
    good = DistanceRequest({}, "crane", (0.2, 0.4, -0.5, 1.1)).encode()
    answered = _refused_or_answered_like_python(
        Service(e, scene_name="paper", scene=scene), good,
        lambda data, py, got: _assert_same_answer(msgpack.unpackb(py), msgpack.unpackb(got)),
        seed=4, count=2000, max_flips=2)
    assert answered > 100


def test_a_failed_constructor_leaves_an_unusable_plan_not_a_crash():
    e = _engine(2)
    plan = e.state.plan(e.state.pairs)
    t = _native.Tree(np.zeros((1, 3)))
    w = _native.WirePlan.__new__(_native.WirePlan)
    with pytest.raises(TypeError):  # the second pair's tree is bad: fails half way through
        w.__init__(("link0",), (), [t, t], [t, "x"], [0, 0], [1, 1], [1.0, 1.0], plan.hints[:2], [0.1, 0.1],
                   ["a", "c"], ["b", "d"], 0, "fast", 1e-6, 1e6)
    with pytest.raises(RuntimeError, match="not initialised"):
        w.reply(_raw({"poses": {"link0": _pose_map()}}), time.perf_counter())
    with pytest.raises(RuntimeError):
        w.set_robot("r", [0.0] * 16, [[1, 0, 0, 0, 1, 0]], [0], 0, 0.0)
    with pytest.raises(RuntimeError, match="already"):  # and it cannot be re-initialised over the debris
        w.__init__(("link0",), (), [t], [t], [0], [1], [1.0], plan.hints[:1], [0.1], ["a"], ["b"], 0, "fast", 1e-6, 1e6)


FALLBACK_EXAMPLES = {"pairs": [["link0", "environment"]], "margin_m": 0.2, "exact": True, "method": "brute",
                     "with_poses": True}


def test_the_hot_path_knows_every_field_of_the_schema():
    """A field added to the distance messages that the compiled path does not know fails here (it would
    otherwise send every request off the hot path, or write a reply without it)."""
    handled, falls_back = set(_native.WIRE_REQUEST_KEYS), set(hotpath.FALLS_BACK)
    assert handled | falls_back == set(DistanceRequest.__struct_fields__) and not handled & falls_back
    # in the schema's (= the wire's) order; the fields only the Python path writes (answers to a
    # FALLS_BACK field) come last, so the compiled reply is the schema's reply without them
    n_python_only = len(hotpath.PYTHON_PATH_REPLY_FIELDS)
    assert DistanceReply.__struct_fields__[len(DistanceReply.__struct_fields__) - n_python_only:] == \
        hotpath.PYTHON_PATH_REPLY_FIELDS
    assert _native.WIRE_REPLY_KEYS == DistanceReply.__struct_fields__[:len(DistanceReply.__struct_fields__) - n_python_only]
    n_pair_python_only = len(hotpath.PYTHON_PATH_PAIR_FIELDS)
    assert PairResult.__struct_fields__[len(PairResult.__struct_fields__) - n_pair_python_only:] == \
        hotpath.PYTHON_PATH_PAIR_FIELDS
    assert _native.WIRE_PAIR_KEYS == PairResult.__struct_fields__[:len(PairResult.__struct_fields__) - n_pair_python_only]
    assert set(FALLBACK_EXAMPLES) == falls_back
    e = _engine(2)
    svc = Service(e, scene_name="paper")
    poses = {n: np.eye(4) for n in ("link0", "link1")}
    base = msgpack.unpackb(DistanceRequest(poses).encode())
    assert svc.distance_hot(msgpack.packb(base), M, time.perf_counter()) is not None
    for field, value in FALLBACK_EXAMPLES.items():  # each one really goes the Python way, which answers it
        data = msgpack.packb({**base, field: value})
        assert svc.distance_hot(data, M, time.perf_counter()) is None, field
        assert svc.handle("distance", "k", data, M).ok, field


# ------------------------------------------------------------------ URDF robots
IIWA_SCENE = os.path.join(os.path.dirname(__file__), "..", "..", "..", "server", "scenes", "iiwa.toml")


@pytest.fixture(scope="module")
def iiwa():
    from clearance.server.scene import load_scene

    scene = load_scene(IIWA_SCENE)
    return scene, DistanceEngine.of_scene(scene)


def _iiwa_configurations(scene, n: int, seed: int) -> np.ndarray:
    tree = scene.robots["iiwa"].tree
    lo, hi = tree.sampling_bounds()
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, tree.dof))


def test_urdf_joint_requests_are_answered_by_the_tree_in_c(iiwa):
    scene, e = iiwa
    svc = Service(e, scene_name="iiwa", scene=scene)
    assert hotpath.wire_plan(e, scene).robot == "iiwa"
    near = 0
    for q in _iiwa_configurations(scene, 200, 1):
        data = DistanceRequest({}, "iiwa", tuple(q)).encode()
        got = svc.distance_hot(data, M, time.perf_counter())
        assert got is not None
        c = msgpack.unpackb(got)
        _assert_same_answer(msgpack.unpackb(svc.handle("distance", "k", data, M).payload), c)
        poses = DistanceRequest(scene.poses_from_joints("iiwa", q)).encode()
        _assert_same_answer(msgpack.unpackb(hotpath.reply(e, poses, time.perf_counter(), scene)), c)
        near += sum(p["within_margin"] for p in c["pairs"])
    assert near > 0  # configurations near the floor and the box were among them


def test_urdf_joints_outside_the_limits_fall_back_and_are_refused_naming_the_joint(iiwa):
    scene, e = iiwa
    svc = Service(e, scene_name="iiwa", scene=scene)
    tree = scene.robots["iiwa"].tree
    q = np.zeros(7)
    q[3] = tree.upper[3] + 1e-9  # within the tolerance: answered
    assert svc.distance_hot(DistanceRequest({}, "iiwa", tuple(q)).encode(), M, time.perf_counter()) is not None
    q[3] = tree.upper[3] + 1e-6
    data = DistanceRequest({}, "iiwa", tuple(q)).encode()
    assert svc.distance_hot(data, M, time.perf_counter()) is None
    rep = svc.handle("distance", "k", data, M)
    assert not rep.ok and rep.code == "invalid_argument"
    assert b"lbr_iiwa_joint_4 = 2.094396" in rep.payload and b"not in [-2.094" in rep.payload, rep.payload


def test_urdf_joints_by_name(iiwa):
    scene, e = iiwa
    svc = Service(e, scene_name="iiwa", scene=scene)
    names = scene.robots["iiwa"].joint_names
    q = _iiwa_configurations(scene, 1, 5)[0]
    by_list = DistanceRequest({}, "iiwa", tuple(q)).encode()
    by_name = _raw({"robot": "iiwa", "q": dict(zip(reversed(names), reversed(q.tolist())))})
    assert svc.distance_hot(by_name, M, time.perf_counter()) is None  # the map form: the Python path
    _assert_same_answer(msgpack.unpackb(svc.handle("distance", "k", by_name, M).payload),
                        msgpack.unpackb(svc.distance_hot(by_list, M, time.perf_counter())))
    for fmt in (M, codec.JSON):  # and in JSON
        rep = svc.handle("distance", "k", DistanceRequest({}, "iiwa", dict(zip(names, q.tolist()))).encode(fmt), fmt)
        assert rep.ok
    wrong = dict(zip(names, q.tolist()))
    wrong["elbow"] = 0.1
    rep = svc.handle("distance", "k", _raw({"robot": "iiwa", "q": wrong}), M)
    assert not rep.ok and rep.code == "invalid_argument"
    msg = msgpack.unpackb(rep.payload)["message"]
    assert "'elbow'" in msg and all(n in msg for n in names), msg


def test_a_tool_attached_to_a_urdf_link_at_run_time_is_posed_by_the_joints(iiwa):
    from clearance.proto import keys
    from clearance.proto.messages import CloudRequest, Pair

    scene, _ = iiwa
    e = DistanceEngine.of_scene(scene)
    svc = Service(e, scene_name="iiwa", scene=scene)
    tool = np.random.default_rng(4).normal(scale=0.02, size=(80, 3)) + [0.0, 0.0, 0.12]  # beyond the flange
    put = CloudRequest("put", tool, "iiwa.lbr_iiwa_link_7", (Pair("tool", "environment", 0.1),)).encode()
    assert svc.handle("cloud", keys.cloud("iiwa", "tool"), put, M).ok
    assert hotpath.wire_plan(e, scene).robot == "iiwa"
    checked = 0
    for q in _iiwa_configurations(scene, 40, 6):
        data = DistanceRequest({}, "iiwa", tuple(q)).encode()
        got = svc.distance_hot(data, M, time.perf_counter())
        assert got is not None
        d = msgpack.unpackb(got)
        _assert_same_answer(msgpack.unpackb(svc.handle("distance", "k", data, M).payload), d)
        T = scene.robots["iiwa"].link_poses(q)["lbr_iiwa_link_7"]
        ref = e.query({"tool": T}, pairs=[("tool", "environment")], method="brute", exact=True).pairs[0]
        p = next(p for p in d["pairs"] if p["a"] == "tool")
        if math.isfinite(p["distance_m"]):
            assert abs(p["distance_m"] - ref.distance_m) <= 1e-12
            checked += 1
        else:
            assert ref.distance_m > e.range_m
    assert checked > 10


def test_mutated_urdf_joint_requests_are_refused_or_answered_like_python(iiwa):
    scene, e = iiwa
    good = DistanceRequest({}, "iiwa", (0.2, 0.4, -0.5, 1.1, 0.3, -0.2, 0.9)).encode()
    answered = _refused_or_answered_like_python(
        Service(e, scene_name="iiwa", scene=scene), good,
        lambda data, py, got: _assert_same_answer(msgpack.unpackb(py), msgpack.unpackb(got)),
        seed=16, count=1500, max_flips=2)
    assert answered > 100  # flips inside the numbers still parse; those outside the limits fall back
